#!/usr/bin/env python
"""Speed of a full single-sensor failure sweep as one compiled program (issue 7's target).

Every droppable sensor plus 'none', ``--seeds`` evaluation seeds, ``--episodes`` episodes each,
whole episodes (1000 steps on the walker): one ``jax.jit`` of rme_jax.evaluation.make_sweep.
Compilation and execution are timed separately (``lower().compile()``, then two runs: the
first and a repeat). Target: compile + run under 60 s on one H100.

  python benchmarks/sweep_speed.py --env walker-walk --out $OUT/sweep_speed.json
  python benchmarks/sweep_speed.py --run runs/<run> --out $OUT/sweep_speed_run.json
  python benchmarks/sweep_speed.py --env probe-reach --preset cpu      # a CPU smoke test

Without ``--run`` the policy is freshly initialised from the algorithm's preset for the env
(the timing does not depend on what the weights are).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import device_info, peak_bytes, table, write  # noqa: E402
from rme_jax import driver, evaluation  # noqa: E402
from rme_jax import failure_eval as fe  # noqa: E402
from rme_jax.masks import single_failure_masks  # noqa: E402


def policy(args):
    """-> (env, agent, params, description)."""
    if args.run:
        run = fe.load_run(args.run)
        return run.env, run.agent, run.policy(0), {"run": run.run_dir, "encoder": run.label}
    mod = driver.algo_module(args.algo)
    if hasattr(mod, "preset"):
        cfg = mod.preset(args.env, small=args.preset == "cpu")
    else:  # an algorithm whose Config carries its own presets
        cfg = mod.Config.preset(args.env)
    env, trainer = driver.build(driver.RunSpec(env=args.env, algo=args.algo, algo_config=cfg))
    params = trainer.agent_params(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
    return env, trainer.agent, params, {"run": None, "encoder": getattr(cfg.encoder, "kind", "?")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="walker-walk")
    p.add_argument("--algo", default="ppo")
    p.add_argument("--run", default=None, help="a trained run (default: a fresh policy)")
    p.add_argument("--preset", default="default", choices=("default", "cpu"))
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--episode-length", type=int, default=None)
    p.add_argument("--out", default=None, help="JSON output path")
    args = p.parse_args(argv)

    env, agent, params, desc = policy(args)
    names, masks = single_failure_masks(env.layout)
    length = int(args.episode_length or env.config.episode_length)
    evaluate = evaluation.make_evaluator(env, agent, args.episodes, length)
    sweep = evaluation.make_sweep(evaluate)
    keys = jax.random.split(jax.random.PRNGKey(0), args.seeds)
    masks = jnp.asarray(masks)

    t = time.perf_counter()
    compiled = sweep.lower(params, masks, keys).compile()
    compile_s = time.perf_counter() - t
    runs = []
    for _ in range(2):
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(params, masks, keys))
        runs.append(time.perf_counter() - t)
    ret = np.asarray(out["return"])
    steps = int(ret.size) * length
    result = {**device_info(), **desc, "env": args.env if not args.run else env.name, "algo": args.algo,
              "failures": names, "num_failures": len(names), "seeds": args.seeds,
              "episodes": args.episodes, "episode_length": length, "agent_steps": steps,
              "compile_s": compile_s, "run_s": runs[0], "run_s_repeat": runs[1],
              "total_s": compile_s + runs[0], "agent_steps_per_s": steps / runs[1],
              "target_met": compile_s + runs[0] < 60.0, "peak_bytes": peak_bytes(),
              "return_shape": list(ret.shape), "mean_return_per_failure": dict(zip(names, ret.mean((1, 2)).tolist())),
              "summary": evaluation.summarize(names, list(ret))}
    print(table([dict(result, target_met=str(result["target_met"]))], ["device", "env", "num_failures", "seeds", "episodes", "episode_length",
                           "compile_s", "run_s", "run_s_repeat", "agent_steps_per_s", "target_met"]))
    summ = result["summary"]
    if "retention" in summ:
        print(f"no failure {summ['no_failure']:.1f}; single failures: min {summ['min']:.1f} "
              f"({summ['min_sensor']}), max {summ['max']:.1f} ({summ['max_sensor']}), mean "
              f"{summ['mean']:.1f} = {100 * summ['retention']:.1f}% of no failure")
    write(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
