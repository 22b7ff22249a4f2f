"""Baseline: brax's own PPO trainer on this project's MJX walker, Playground DM Control settings.

2,048 envs, unroll 30, batch 1024, 32 minibatches, 16 updates per batch, discount 0.995,
lr 1e-3, entropy 1e-2, reward scaling 10, observation normalisation, policy MLP (32,)*4 and
value MLP (256,)*5 (brax defaults). Records eval return vs env steps and wall-clock seconds.

brax 0.14.2 calls ``jax.device_put_replicated``, which jax 0.11 removed; a one-line shim
restores it for a single device.

  python benchmarks/brax_ppo_walker.py --steps 60000000 --evals 20 --out brax.json
"""

from __future__ import annotations

import time

_STARTED = time.time()  # the clock starts at process start, imports included, as train.py's

import argparse  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

if not hasattr(jax, "device_put_replicated"):
    def _device_put_replicated(x, devices):
        stacked = jax.tree.map(lambda a: jnp.stack([jnp.asarray(a)] * len(devices)), x)
        return jax.device_put(stacked, devices[0]) if len(devices) == 1 else jax.device_put_sharded(
            [x] * len(devices), devices)

    jax.device_put_replicated = _device_put_replicated

from brax.training.agents.ppo import train as brax_ppo  # noqa: E402

import envs  # noqa: E402
from benchmarks.common import device_info, peak_bytes, table, write  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="walker-walk")
    p.add_argument("--steps", type=int, default=60_000_000)
    p.add_argument("--evals", type=int, default=20)
    p.add_argument("--num-envs", type=int, default=2048)
    p.add_argument("--batch-size", type=int, default=1024)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--physics", default=None, help="a named solver preset of the env (default: the env's)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    # brax's EpisodeWrapper owns the 1,000-step limit (runs before 2026-12-16 left the env's own
    # limit on as well, which brax's auto-reset does not reset: see envs.make_for_brax_training)
    env = envs.make_for_brax_training(
        args.env, **({"physics": envs.physics_presets(args.env)[args.physics]} if args.physics else {}))
    curve = []
    t0 = _STARTED

    def progress(step, metrics):
        row = {"env_steps": int(step), "time_s": time.time() - t0,
               "eval/return": float(metrics["eval/episode_reward"]),
               "eval/return_std": float(metrics.get("eval/episode_reward_std", 0.0))}
        curve.append(row)
        print(table([row], list(row)), flush=True)
        write(args.out, {"info": device_info(), "args": vars(args), "curve": curve})

    brax_ppo.train(
        environment=env, num_timesteps=args.steps, num_evals=args.evals, reward_scaling=10.0,
        episode_length=1000, normalize_observations=True, action_repeat=1, unroll_length=30,
        num_minibatches=32, num_updates_per_batch=16, discounting=0.995, learning_rate=1e-3,
        entropy_cost=1e-2, num_envs=args.num_envs, batch_size=args.batch_size, seed=args.seed,
        progress_fn=progress)
    info = device_info()
    info["peak_bytes"] = peak_bytes()
    info["total_s"] = time.time() - t0
    write(args.out, {"info": info, "args": vars(args), "curve": curve})
    print(table(curve, ["env_steps", "time_s", "eval/return"]))
    print(f"{info['device']}: total {info['total_s']:.1f} s")


if __name__ == "__main__":
    main()
