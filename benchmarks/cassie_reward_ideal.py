"""What the Cassie reward pays for idealised behaviours, before any policy exists.

Each behaviour is written directly as reward inputs (no simulation), over one gait cycle and
commands drawn as in training (vx U(-0.3, 1.0) m/s, yaw rate U(-0.5, 0.5) rad/s, each zeroed with
probability 0.1; vy not commanded), upright, with the smoothness and torque terms at their best
(1) for all three, so only the task terms differ:

* stand: both feet loaded with half the weight each, no foot or body motion;
* march: the feet follow the clock (the stance feet share the weight, swing feet move at 1 m/s),
  the body still;
* walk: the same feet, the body at the commanded velocity and yaw rate.

    PYTHONPATH=. python benchmarks/cassie_reward_ideal.py
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp
import mujoco

from envs import cassie
from envs.base import XML_DIR


def ideal_returns(samples: int = 20000, seed: int = 0, env_cfg: cassie.CassieConfig = cassie.CassieConfig()):
    """{behaviour: {"reward": mean per step, "return_400": per 400-step episode, term: mean}}."""
    cfg = env_cfg.reward
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(seed), 4)
    n = samples
    vx = jax.random.uniform(k1, (n,), minval=env_cfg.vx_range[0], maxval=env_cfg.vx_range[1])
    yaw = jax.random.uniform(k2, (n,), minval=env_cfg.yaw_rate_range[0], maxval=env_cfg.yaw_rate_range[1])
    vx = jnp.where(jax.random.uniform(k3, (n,)) < env_cfg.zero_command_prob, 0.0, vx)
    yaw = jnp.where(jax.random.uniform(k4, (n,)) < env_cfg.zero_command_prob, 0.0, yaw)
    command = jnp.stack([vx, jnp.zeros(n), yaw], -1)
    phase = jnp.linspace(0.0, 1.0, n, endpoint=False)
    swing = cassie.swing_indicator(jnp.stack([phase, jnp.mod(phase + 0.5, 1.0)], -1), cfg.swing_ratio,
                                   cfg.phase_std)
    m = mujoco.MjModel.from_xml_path(os.path.join(XML_DIR, "cassie.xml"))
    weight = float(m.body_mass.sum() * -m.opt.gravity[2])
    stance = 1.0 - swing
    on_clock = weight * stance / jnp.clip(stance.sum(-1, keepdims=True), 1e-6)
    still = jnp.zeros((n, 2))  # no foot speed / no body velocity

    def inputs(force, speed, vel, yaw_rate):
        return cassie.RewardInputs(
            phase=phase, foot_force=force, foot_speed=speed, vel_heading=vel, yaw_rate=yaw_rate,
            command=command, up_z=jnp.ones(n), action=jnp.zeros((n, 10)), prev_action=jnp.zeros((n, 10)),
            torque_ratio=jnp.zeros((n, 10)))

    cases = {
        "stand": inputs(jnp.full((n, 2), weight / 2), still, still, jnp.zeros(n)),
        "march": inputs(on_clock, 1.0 * swing, still, jnp.zeros(n)),
        "walk": inputs(on_clock, 1.0 * swing, command[:, :2], command[:, 2]),
    }
    out = {}
    for name, x in cases.items():
        t = jax.vmap(lambda y: cassie.reward_terms(y, cfg))(x)
        row = {k: float(jnp.mean(v)) for k, v in t.items()}
        row["return_400"] = 400 * row["reward"]
        out[name] = row
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", help="write the table as JSON here")
    args = p.parse_args()
    res = ideal_returns()
    for name, row in res.items():
        terms = ", ".join(f"{k} {row[k]:.2f}" for k in cassie.TERMS)
        print(f"{name:6s} reward/step {row['reward']:.3f}  per 400 steps {row['return_400']:.0f}  ({terms})")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
