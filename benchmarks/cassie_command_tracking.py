"""How closely a trained Cassie policy tracks fixed commands: the velocities it actually walks at.

A diagnosis beside the commandability tests (which only say pass / fail): for each command
(vx m/s, yaw rate deg/s), one deterministic episode from the home keyframe (``env.eval_reset``,
as the tests start), no failure unless ``--fail`` names sensors, and the mean heading-frame
forward and lateral velocity and the yaw rate over the second half of the episode (after the
start-up), next to what was commanded.

    PYTHONPATH=. python benchmarks/cassie_command_tracking.py --run benchmarks/policies/ppo-cassie-turn \\
        --seconds 24 --out results.json

All commands run vmapped in one program (one world each; on a CPU keep them at 48 or fewer).
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from rme_jax import failure_eval as fe
from rme_jax import runlog

DEFAULT_COMMANDS = "0.25,0;0,0;0,15;0,-15;0,30;0.5,0;0.5,15;-0.2,0"


def parse_commands(text: str) -> np.ndarray:
    """'vx,yaw_deg;...' -> [C, 3] (vx, vy = 0, yaw rate rad/s)."""
    out = []
    for item in text.split(";"):
        try:
            vx, yaw = (float(v) for v in item.split(","))
        except ValueError:
            raise SystemExit(f"bad command {item!r}: expected 'vx,yaw_deg' (m/s, deg/s)") from None
        out.append((vx, 0.0, math.radians(yaw)))
    return np.asarray(out, np.float32)


def track(run, commands: np.ndarray, seconds: float, mask) -> np.ndarray:
    """[C, steps, 3] heading-frame forward and lateral velocity (m/s) and world yaw rate (rad/s)."""
    env, agent, params = run.env, run.agent, run.policy(0)
    steps = int(round(seconds / env.dt))

    def episode(cmd, key):
        state = env.eval_reset(key, cmd)

        def body(c, t):
            st, carry = c
            action, carry = agent.act(params, st.obs[None], mask[None], carry, (t == 0)[None],
                                      jax.random.fold_in(key, t), True)
            st = env.step(st, action[0])
            # the env's own per-step signals, the ones its reward tracks
            m = st.metrics
            return (st, carry), jnp.stack([m["vel_x"], m["vel_y"], m["yaw_rate"]])

        _, out = jax.lax.scan(body, (state, agent.init_carry(params, 1)), jnp.arange(steps))
        return out

    fn = jax.jit(jax.vmap(episode, (0, None)))
    return np.asarray(fn(jnp.asarray(commands), jax.random.PRNGKey(0)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, help="a Cassie run directory (or kept policy)")
    p.add_argument("--commands", default=DEFAULT_COMMANDS, help="'vx,yaw_deg;...' (m/s, deg/s)")
    p.add_argument("--seconds", type=float, default=24.0, help="episode length, simulated seconds")
    p.add_argument("--fail", default="none", help="sensors failed for the whole episode (eval.py's syntax, one failure)")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    run = fe.load_run(args.run, env="cassie")
    failures = fe.parse_failures(run.env.layout, args.fail)
    if len(failures) != 1:
        raise SystemExit(f"--fail must name one failure, got {len(failures)}")
    commands = parse_commands(args.commands)
    t = time.perf_counter()
    out = track(run, commands, args.seconds, jnp.asarray(failures[0][1]))
    wall = time.perf_counter() - t
    half = out[:, out.shape[1] // 2:]
    rows = []
    print(f"{args.run} (step {run.step}), failure {failures[0][0]}, {args.seconds:g} s per episode, "
          f"second-half means ({wall:.1f} s wall, compile included)")
    print("| command vx (m/s) | command yaw (deg/s) | forward (m/s) | lateral (m/s) | yaw rate (deg/s) |")
    print("|---:|---:|---:|---:|---:|")
    for c, h in zip(commands, half):
        row = {"vx_cmd": float(c[0]), "yaw_cmd_deg": math.degrees(float(c[2])),
               "forward": float(h[:, 0].mean()), "lateral": float(h[:, 1].mean()),
               "yaw_rate_deg": math.degrees(float(h[:, 2].mean()))}
        rows.append(row)
        print(f"| {row['vx_cmd']:.2f} | {row['yaw_cmd_deg']:.0f} | {row['forward']:.3f} | "
              f"{row['lateral']:.3f} | {row['yaw_rate_deg']:.1f} |")
    if args.out:
        runlog.write_json_atomic(args.out, {"run": args.run, "step": run.step, "failure": failures[0][0],
                                            "seconds": args.seconds, "wall_s": wall, "rows": rows,
                                            "machine": runlog.machine_info()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
