"""Control steps per second of a vmapped MJX environment under random actions.

One jitted ``lax.scan`` of ``--steps`` control steps over ``--worlds`` environments; compile
time is measured separately (``lower().compile()``), then the compiled program is timed twice
and the faster run is reported.

  python benchmarks/env_throughput.py --env walker-walk --worlds 1024,4096,8192 --out results.json
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import envs  # noqa: E402
from benchmarks.common import device_info, peak_bytes, table, write  # noqa: E402


def physics_presets(env_name: str) -> dict:
    return envs.physics_presets(env_name) or {"default": None}


def measure(env, worlds: int, steps: int) -> dict:
    def rollout(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, worlds))

        def body(s, k):
            a = jax.random.uniform(k, (worlds, env.action_size), minval=-1.0, maxval=1.0)
            s = jax.vmap(env.step)(s, a)
            return s, s.reward.mean()

        state, r = jax.lax.scan(body, state, jax.random.split(k_act, steps))
        return r.mean(), state.info["nan"].sum()

    return _time_rollout(rollout, worlds, steps)


def _time_rollout(rollout, worlds: int, steps: int, reward: bool = True) -> dict:
    """Compile ``rollout(key) -> (mean reward, NaN count)`` apart, then time it twice (best)."""
    t = time.perf_counter()
    compiled = jax.jit(rollout).lower(jax.random.PRNGKey(0)).compile()
    compile_s = time.perf_counter() - t
    best = float("inf")
    for i in range(2):
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(jax.random.PRNGKey(i + 1)))
        best = min(best, time.perf_counter() - t)
    return {"worlds": worlds, "steps": steps, "compile_s": compile_s, "run_s": best,
            "steps_per_s": worlds * steps / best,
            "mean_reward": float(out[0]) if reward else float("nan"), "nan_resets": int(out[1])}


def measure_bare(env, worlds: int, steps: int) -> dict:
    """The physics alone: ``n_substeps`` vmapped ``mjx.step`` calls of the env's model per control
    step from the env's reset states, random controls, no observation, reward, NaN guard or
    auto-reset. The gap to :func:`measure` is what the env wrapper costs."""
    from mujoco import mjx

    if not env.name.startswith("walker"):
        raise SystemExit("--bare is for the walker (Cassie's substeps also run its PD law)")
    m, n = env.mjx_model, env.config.n_substeps

    def rollout(key):
        k_reset, k_act = jax.random.split(key)
        data = jax.vmap(env.reset)(jax.random.split(k_reset, worlds)).pipeline_state

        def body(d, k):
            d = d.replace(ctrl=jax.random.uniform(k, (worlds, env.action_size), minval=-1.0, maxval=1.0))
            d = jax.lax.fori_loop(0, n, lambda _, x: jax.vmap(lambda y: mjx.step(m, y))(x), d)
            return d, None

        d, _ = jax.lax.scan(body, data, jax.random.split(k_act, steps))
        return jnp.zeros(()), jnp.isnan(d.qpos).any(axis=-1).sum()

    return _time_rollout(rollout, worlds, steps, reward=False)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="walker-walk")
    p.add_argument("--worlds", default="1024,4096,8192")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--physics", default=None, help="comma-separated presets (walker: fast,reference)")
    p.add_argument("--stale-observations", action="store_true",
                   help="walker: skip the post-step kinematics pass (observations one physics step stale)")
    p.add_argument("--bare", action="store_true",
                   help="also time the physics alone (mjx.step x substeps, no env wrapper)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    presets = physics_presets(args.env)
    names = args.physics.split(",") if args.physics else list(presets)
    rows = []
    for name in names:
        kwargs = {} if presets.get(name) is None else {"physics": presets[name]}
        if args.stale_observations:
            kwargs["exact_observations"] = False
        env = envs.make(args.env, **kwargs)
        for w in [int(x) for x in args.worlds.split(",")]:
            row = {"env": args.env, "physics": name,
                   "observations": "stale" if args.stale_observations else "exact",
                   **measure(env, w, args.steps)}
            rows.append(row)
            print(table([row], list(row)), flush=True)
            if args.bare:
                row = {"env": args.env, "physics": name, "observations": "bare mjx.step",
                       **measure_bare(env, w, args.steps)}
                rows.append(row)
                print(table([row], list(row)), flush=True)
    info = device_info()
    info["peak_bytes"] = peak_bytes()
    write(args.out, {"info": info, "rows": rows})
    print(f"\n{info['device']} ({info['platform']}, jax {info['jax']})")
    print(table(rows, ["env", "physics", "observations", "worlds", "compile_s", "run_s", "steps_per_s", "nan_resets"]))


if __name__ == "__main__":
    main()
