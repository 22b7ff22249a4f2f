"""Throughput of the batched MJX Cassie: policy steps per second under random actions.

For each world count: ``jax.vmap`` of reset and step, a jitted ``lax.scan`` of ``--steps`` policy
steps with uniform random actions and brax-style auto-reset (a done world goes back to its first
state, as in training). Compile time is measured apart (``lower().compile()``); the rollout then
runs once to warm up and is timed on a second run.

    PYTHONPATH=. python benchmarks/cassie_throughput.py --worlds 1024 4096 8192 --out cassie_tp.json
    PYTHONPATH=. python benchmarks/cassie_throughput.py --worlds 4 --steps 5      # CPU smoke test

Options select the training stage (randomisation and pushes cost a little) and the physics
settings, so solver or timestep trade-offs can be measured on the GPU directly.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp
import mujoco

import envs
from benchmarks.common import write
from envs.base import PhysicsConfig
from envs.cassie import stage_overrides

INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER,
               "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST}


def make_rollout(env, num_worlds: int, steps: int):
    """jittable (states, key) -> (states, mean reward, done count)."""
    step = jax.vmap(env.step)

    def rollout(first, key):
        def body(carry, t):
            s, reward_sum, dones = carry
            a = jax.random.uniform(jax.random.fold_in(key, t), (num_worlds, env.action_size),
                                   minval=-1.0, maxval=1.0)
            s = step(s, a)
            done = s.done
            reward_sum = reward_sum + s.reward.sum()
            dones = dones + done.sum()
            where = lambda x, y: jnp.where(done.reshape((-1,) + (1,) * (x.ndim - 1)) > 0, x, y)
            s = s.replace(pipeline_state=jax.tree.map(where, first.pipeline_state, s.pipeline_state),
                          obs=where(first.obs, s.obs),
                          info=jax.tree.map(where, first.info, s.info))
            return (s, reward_sum, dones), None

        (s, reward_sum, dones), _ = jax.lax.scan(body, (first, jnp.zeros(()), jnp.zeros(())),
                                                 jnp.arange(steps))
        return s, reward_sum / (steps * num_worlds), dones

    return rollout


def bench(env, num_worlds: int, steps: int, seed: int = 0) -> dict:
    keys = jax.random.split(jax.random.PRNGKey(seed), num_worlds)
    t0 = time.perf_counter()
    reset = jax.jit(jax.vmap(env.reset)).lower(keys).compile()
    first = jax.block_until_ready(reset(keys))
    t1 = time.perf_counter()
    key = jax.random.PRNGKey(seed + 1)
    rollout = jax.jit(make_rollout(env, num_worlds, steps)).lower(first, key).compile()
    t2 = time.perf_counter()
    jax.block_until_ready(rollout(first, key))  # warm-up run
    t3 = time.perf_counter()
    _, mean_reward, dones = jax.block_until_ready(rollout(first, jax.random.PRNGKey(seed + 2)))
    t4 = time.perf_counter()
    run_s = t4 - t3
    sps = num_worlds * steps / run_s
    return dict(worlds=num_worlds, steps=steps, reset_compile_s=t1 - t0, rollout_compile_s=t2 - t1,
                warmup_s=t3 - t2, run_s=run_s, policy_steps_per_s=sps,
                physics_steps_per_s=sps * env.n_substeps, mean_reward=float(mean_reward),
                dones=int(dones))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--worlds", type=int, nargs="+", default=[1024, 4096, 8192])
    p.add_argument("--steps", type=int, default=200, help="policy steps per timed rollout")
    p.add_argument("--stage", type=int, default=0, choices=(0, 1, 2), help="training stage of the env")
    p.add_argument("--physics-dt", type=float, default=None)
    p.add_argument("--integrator", choices=tuple(INTEGRATORS), default=None)
    p.add_argument("--iterations", type=int, default=None)
    p.add_argument("--ls-iterations", type=int, default=None)
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args()

    overrides = dict(stage_overrides(args.stage))
    base = envs.default_config("cassie")
    physics = PhysicsConfig(
        iterations=args.iterations if args.iterations is not None else base.physics.iterations,
        ls_iterations=args.ls_iterations if args.ls_iterations is not None else base.physics.ls_iterations,
        eulerdamp=base.physics.eulerdamp, impl=base.physics.impl)
    overrides["physics"] = physics
    if args.physics_dt is not None:
        overrides["physics_dt"] = args.physics_dt
    env = envs.make("cassie", **overrides)
    if args.integrator is not None:
        from mujoco import mjx

        env.mj_model.opt.integrator = INTEGRATORS[args.integrator]
        env.mjx_model = mjx.put_model(env.mj_model, impl=physics.impl)
    opt = env.mj_model.opt
    meta = dict(device=str(jax.devices()[0]), device_kind=jax.devices()[0].device_kind,
                jax=jax.__version__, mujoco=mujoco.__version__, python=platform.python_version(),
                stage=args.stage, physics_dt=env.physics_dt, n_substeps=env.n_substeps,
                integrator=mujoco.mjtIntegrator(opt.integrator).name, iterations=int(opt.iterations),
                ls_iterations=int(opt.ls_iterations), solver=mujoco.mjtSolver(opt.solver).name)
    print(json.dumps(meta))
    rows = []
    print(f"{'worlds':>7} {'compile s':>10} {'run s':>8} {'policy steps/s':>15} {'physics steps/s':>16} "
          f"{'reward':>7} {'dones':>6}")
    for n in args.worlds:
        r = bench(env, n, args.steps)
        rows.append(r)
        print(f"{n:7d} {r['reset_compile_s'] + r['rollout_compile_s']:10.1f} {r['run_s']:8.3f} "
              f"{r['policy_steps_per_s']:15,.0f} {r['physics_steps_per_s']:16,.0f} {r['mean_reward']:7.3f} "
              f"{r['dones']:6d}", flush=True)
        if args.out:  # after each size: a run cut off by its limit keeps the sizes done
            write(args.out, dict(meta=meta, results=rows))


if __name__ == "__main__":
    main()
