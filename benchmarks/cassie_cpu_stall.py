"""Reproduce (or rule out) the CPU stall of a vmapped MJX Cassie step at many worlds.

Runs ``jax.jit(jax.vmap(f))`` for ``--worlds`` worlds, where f is one raw ``mjx.step`` or one env
policy step (``--what env``), and prints compile and run times. XLA_FLAGS and the solver are
set from the command line, so each configuration is one process; wrap the call in ``timeout``
to turn a stall into exit code 124:

    PYTHONPATH=. timeout 600 python benchmarks/cassie_cpu_stall.py --worlds 64 --what mjx
    XLA_FLAGS=--xla_cpu_multi_thread_eigen=false PYTHONPATH=. timeout 600 python ...

Findings are in docs/cassie.md.
"""

from __future__ import annotations

import argparse
import os
import threading
import time


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--worlds", type=int, default=64)
    p.add_argument("--steps", type=int, default=3, help="calls of the compiled function")
    p.add_argument("--what", choices=("mjx", "env"), default="mjx")
    p.add_argument("--no-equality", action="store_true", help="disable the 4 connect constraints")
    p.add_argument("--solver", choices=("newton", "cg"), default="newton")
    p.add_argument("--iterations", type=int, default=4)
    args = p.parse_args()

    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx

    import envs
    from envs.base import PhysicsConfig

    print(f"jax {jax.__version__} mujoco {mujoco.__version__} devices {jax.devices()} "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r} cpus={os.cpu_count()}", flush=True)
    env = envs.make("cassie", physics=PhysicsConfig(iterations=args.iterations, ls_iterations=8))
    mj = env.mj_model
    if args.no_equality:
        mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EQUALITY
    mj.opt.solver = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}[args.solver]
    env.mjx_model = mjx.put_model(mj)
    keys = jax.random.split(jax.random.PRNGKey(0), args.worlds)
    states = jax.jit(jax.vmap(env.reset))(keys)
    if args.what == "mjx":
        fn = jax.jit(jax.vmap(lambda d: mjx.step(env.mjx_model, d)))
        arg = states.pipeline_state
    else:
        fn = jax.jit(jax.vmap(env.step))
        arg = (states, jnp.zeros((args.worlds, env.action_size)))

    beat = threading.Event()

    def watchdog():  # prints while the main thread is inside XLA, so a stall is visible in logs
        t0 = time.time()
        while not beat.wait(30):
            print(f"  ... still running after {time.time() - t0:.0f} s", flush=True)

    threading.Thread(target=watchdog, daemon=True).start()
    call = (lambda a: fn(*a)) if isinstance(arg, tuple) else fn
    t0 = time.time()
    out = call(arg)
    jax.block_until_ready(out)
    t1 = time.time()
    print(f"worlds={args.worlds} what={args.what} eq={'off' if args.no_equality else 'on'} "
          f"solver={args.solver}: first call (compile + run) {t1 - t0:.1f} s", flush=True)
    for _ in range(args.steps):
        out = call(arg)
    jax.block_until_ready(out)
    t2 = time.time()
    beat.set()
    per_call = (t2 - t1) / args.steps * 1e3
    print(f"  {args.steps} more calls {t2 - t1:.2f} s ({per_call:.1f} ms each)", flush=True)


if __name__ == "__main__":
    main()
