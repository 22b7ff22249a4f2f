"""A tiny pure-JAX probe task for learning tests that must pass in seconds on a CPU.

Reach: a point on a line moves by ``0.25 * action`` per step towards a target drawn at reset.
Reward per step is ``1 - |x - g| / 2`` in [0, 1]; 20-step episodes. The position is seen by two
redundant sensors, so a policy trained with modality dropout can still reach when one fails,
while failing the target sensor leaves nothing to reach for.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from rme_jax.sensors import Sensor, SensorLayout

LAYOUT = SensorLayout(
    sensors=(Sensor("target", (0,)), Sensor("position", (1,)), Sensor("position_copy", (2,))),
    obs_size=3,
)


@dataclasses.dataclass(frozen=True)
class ProbeConfig:
    episode_length: int = 20
    step_size: float = 0.25
    action_repeat: int = 1


class ProbeReach(Env):
    name = "probe-reach"
    layout = LAYOUT
    metric_names = ("distance",)

    def __init__(self, config: ProbeConfig = ProbeConfig()):
        self.config = config

    @property
    def observation_size(self) -> int:
        return LAYOUT.obs_size

    @property
    def action_size(self) -> int:
        return 1

    @property
    def backend(self) -> str:
        return "jax"

    @property
    def dt(self) -> float:
        return 1.0

    def _obs(self, x, g):
        return jnp.stack([g, x, x])

    def reset(self, rng):
        k_x, k_g = jax.random.split(rng)
        x = jax.random.uniform(k_x, (), minval=-1.0, maxval=1.0)
        g = jax.random.uniform(k_g, (), minval=-1.0, maxval=1.0)
        info = {"t": jnp.zeros((), jnp.int32), "truncation": jnp.zeros(()), "nan": jnp.zeros(()),
                "x": x, "g": g}
        return State(None, self._obs(x, g), jnp.zeros(()), jnp.zeros(()),
                     {"distance": jnp.abs(x - g)}, info)

    def step(self, state, action):
        x = jnp.clip(state.info["x"] + self.config.step_size * jnp.clip(action[0], -1, 1), -1.5, 1.5)
        g = state.info["g"]
        dist = jnp.abs(x - g)
        t = state.info["t"] + 1
        trunc = (t >= self.config.episode_length).astype(jnp.float32)
        info = dict(state.info, t=t, truncation=trunc, x=x)
        return state.replace(obs=self._obs(x, g), reward=1.0 - dist / 2.0, done=trunc,
                             metrics={"distance": dist}, info=info)
