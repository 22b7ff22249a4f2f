"""Do capped solver settings change the walker's returns?

Runs the same episodes (identical initial states from the same keys) under two physics presets:
open loop with identical random action sequences, and, given ``--run``, closed loop with a
trained policy. Reports mean returns, their standard errors and Welch's t statistic per preset
pair; |t| < 3 means no detectable change at this sample size.

  python benchmarks/solver_fidelity.py --episodes 1024 --run runs/<walker run> --out fid.json
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from benchmarks.common import device_info, table, write  # noqa: E402
from envs.walker import PHYSICS_PRESETS  # noqa: E402


def open_loop_returns(env, episodes: int, steps: int, key) -> np.ndarray:
    def run(key):
        k_reset, k_act = jax.random.split(key)
        s = jax.vmap(env.reset)(jax.random.split(k_reset, episodes))

        def body(s, k):
            a = jax.random.uniform(k, (episodes, env.action_size), minval=-1, maxval=1)
            s = jax.vmap(env.step)(s, a)
            return s, s.reward

        _, r = jax.lax.scan(body, s, jax.random.split(k_act, steps))
        return r.sum(0)

    return np.asarray(jax.jit(run)(key))


def closed_loop_returns(env, run_dir: str, episodes: int, key) -> np.ndarray:
    """Returns of the run's first trained policy acting in ``env`` (any physics preset)."""
    from rme_jax.evaluation import make_evaluator
    from rme_jax.failure_eval import load_run

    run = load_run(run_dir)  # the agent export or the full checkpoint, checked against config.json
    evaluate = jax.jit(make_evaluator(env, run.agent, episodes))
    return np.asarray(evaluate(run.policy(0), jnp.ones(env.layout.num_droppable), key)["return"])


def welch_t(a, b) -> float:
    se = np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    return float((a.mean() - b.mean()) / max(se, 1e-12))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="walker-walk")
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--steps", type=int, default=1000, help="open-loop episode length")
    p.add_argument("--presets", default="reference,fast,fast4")
    p.add_argument("--run", default=None, help="run directory of a trained policy (closed loop)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    names = args.presets.split(",")
    key = jax.random.PRNGKey(0)
    rows, results = [], {}
    for name in names:
        env = envs.make(args.env, physics=PHYSICS_PRESETS[name])
        results[name] = {"open_loop": open_loop_returns(env, args.episodes, args.steps, key)}
        if args.run:
            results[name]["policy"] = closed_loop_returns(env, args.run, args.episodes, key)
    for mode in results[names[0]]:
        ref = results[names[0]][mode]
        for name in names:
            r = results[name][mode]
            rows.append({"mode": mode, "physics": name, "episodes": len(r), "mean_return": float(r.mean()),
                         "std_err": float(r.std(ddof=1) / np.sqrt(len(r))),
                         "welch_t_vs_" + names[0]: welch_t(r, ref)})
    info = device_info()
    write(args.out, {"info": info, "args": vars(args), "rows": rows})
    print(table(rows, list(rows[0])))
    print(info["device"])


if __name__ == "__main__":
    main()
