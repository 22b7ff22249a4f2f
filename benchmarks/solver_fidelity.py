"""Do capped solver settings change the walker's returns?

Runs the same episodes (identical initial states from the same keys) under two physics presets:
open loop with identical random action sequences, and, given ``--run``, closed loop with a
trained policy. Reports mean returns, their standard errors and Welch's t statistic per preset
pair; |t| < 3 means no detectable change at this sample size.

  python benchmarks/solver_fidelity.py --episodes 1024 --run runs/<walker run> --out fid.json

``--batch B`` runs the episodes as episodes / B compiled calls of B worlds each (the keys of
batch i are ``split(key, episodes / B)[i]``, the same for every preset), to bound one call's
memory and time; by default all episodes run in one call.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from benchmarks.common import device_info, table, write  # noqa: E402
from envs.walker import PHYSICS_PRESETS  # noqa: E402


def batch_keys(key, episodes: int, batch: int):
    """The key of each batch of ``batch`` episodes: ``key`` itself when one batch holds them all."""
    if batch <= 0 or episodes % batch:
        raise ValueError(f"--batch {batch} must be positive and divide --episodes {episodes}")
    n = episodes // batch
    return [key] if n == 1 else list(jax.random.split(key, n))


def open_loop_returns(env, episodes: int, steps: int, key, batch: int | None = None) -> np.ndarray:
    batch = batch or episodes

    def run(key):
        k_reset, k_act = jax.random.split(key)
        s = jax.vmap(env.reset)(jax.random.split(k_reset, batch))

        def body(s, k):
            a = jax.random.uniform(k, (batch, env.action_size), minval=-1, maxval=1)
            s = jax.vmap(env.step)(s, a)
            return s, s.reward

        _, r = jax.lax.scan(body, s, jax.random.split(k_act, steps))
        return r.sum(0)

    run = jax.jit(run)
    return np.concatenate([np.asarray(run(k)) for k in batch_keys(key, episodes, batch)])


def closed_loop_returns(env, run_dir: str, episodes: int, key, batch: int | None = None) -> np.ndarray:
    """Returns of the run's first trained policy acting in ``env`` (any physics preset)."""
    from rme_jax.evaluation import make_evaluator
    from rme_jax.failure_eval import load_run

    batch = batch or episodes
    run = load_run(run_dir)  # the agent export or the full checkpoint, checked against config.json
    evaluate = jax.jit(make_evaluator(env, run.agent, batch))
    params, mask = run.policy(0), jnp.ones(env.layout.num_droppable)
    return np.concatenate([np.asarray(evaluate(params, mask, k)["return"])
                           for k in batch_keys(key, episodes, batch)])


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
    p.add_argument("--batch", type=int, default=None, help="episodes per compiled call (default: all)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    args.batch = args.batch or args.episodes
    batch_keys(jax.random.PRNGKey(0), args.episodes, args.batch)  # refuse a bad --batch before compiling
    names = args.presets.split(",")
    key = jax.random.PRNGKey(0)
    rows, results = [], {}
    seconds = {}
    for name in names:
        env = envs.make(args.env, physics=PHYSICS_PRESETS[name])
        t0 = time.perf_counter()
        results[name] = {"open_loop": open_loop_returns(env, args.episodes, args.steps, key, args.batch)}
        seconds[f"{name}/open_loop"] = time.perf_counter() - t0
        if args.run:
            t0 = time.perf_counter()
            results[name]["policy"] = closed_loop_returns(env, args.run, args.episodes, key, args.batch)
            seconds[f"{name}/policy"] = time.perf_counter() - t0
        print(name, {k: round(v, 1) for k, v in seconds.items() if k.startswith(name + "/")}, flush=True)
    for mode in results[names[0]]:
        ref = results[names[0]][mode]
        for name in names:
            r = results[name][mode]
            rows.append({"mode": mode, "physics": name, "episodes": len(r), "mean_return": float(r.mean()),
                         "std_err": float(r.std(ddof=1) / np.sqrt(len(r))),
                         "welch_t_vs_" + names[0]: welch_t(r, ref)})
    info = device_info()
    write(args.out, {"info": info, "args": vars(args), "rows": rows, "seconds_with_compile": seconds})
    print(table(rows, list(rows[0])))
    print(info["device"])


if __name__ == "__main__":
    main()
