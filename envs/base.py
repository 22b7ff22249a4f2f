"""Shared machinery of the MJX environments: brax's ``Env`` interface over MuJoCo MJX.

An environment subclass supplies the model, its sensor layout, ``_reset`` and one control step
(``_control_step``); this base adds what every task needs the same way:

* action repeat (rewards summed, the observation taken after the last repeat),
* the episode time limit, reported as brax does (``done`` plus ``info['truncation']``),
* a guard against simulator blow-ups: a non-finite state ends the episode with a zero
  observation and reward and sets ``info['nan']``, so NaNs never reach a loss; the trainer's
  auto-reset then starts a fresh episode.

``reset(key) -> State`` and ``step(state, action) -> State`` are pure and vmappable.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import Env, State
from mujoco import mjx

from rme_jax.sensors import SensorLayout

XML_DIR = os.path.join(os.path.dirname(__file__), "xmls")


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Solver settings applied on top of the MJCF (None keeps the MJCF's own value)."""

    iterations: int | None = None
    ls_iterations: int | None = None
    eulerdamp: bool | None = None
    # MJX's contact limits (custom numerics of the model, read by mjx's collision driver):
    # keep only the ``max_contact_points`` deepest contacts of each contact dimension, and run
    # at most ``max_geom_pairs`` geom pairs per collision function (planes are never culled).
    # Fewer contacts = fewer constraint rows for the solver.
    max_contact_points: int | None = None
    max_geom_pairs: int | None = None
    impl: str = "jax"


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    episode_length: int = 1000
    action_repeat: int = 1
    physics: PhysicsConfig = PhysicsConfig()


def load_model(xml_path: str, physics: PhysicsConfig) -> mujoco.MjModel:
    limits = {"max_contact_points": physics.max_contact_points,
              "max_geom_pairs": physics.max_geom_pairs}
    if any(v is not None for v in limits.values()):
        spec = mujoco.MjSpec.from_file(xml_path)
        for name, value in limits.items():
            if value is None:
                continue
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
            if any(n.name == name for n in spec.numerics):
                raise ValueError(f"{xml_path} already sets the numeric {name!r}")
            numeric = spec.add_numeric()
            numeric.name, numeric.data = name, [float(value)]
        model = spec.compile()
    else:
        model = mujoco.MjModel.from_xml_path(xml_path)
    if physics.iterations is not None:
        model.opt.iterations = physics.iterations
    if physics.ls_iterations is not None:
        model.opt.ls_iterations = physics.ls_iterations
    if physics.eulerdamp is not None:
        flag = mujoco.mjtDisableBit.mjDSBL_EULERDAMP
        if physics.eulerdamp:
            model.opt.disableflags &= ~flag
        else:
            model.opt.disableflags |= flag
    return model


# MuJoCo's own bound for a diverged simulation (mjMAXVAL, used by mj_checkPos / mj_checkVel):
# a state beyond it is as broken as a NaN one. Huge finite values matter too: squared in the
# observation normaliser's variance they overflow float32 (|x| > 1.8e19 -> inf).
MAX_STATE_VALUE = 1e10


def state_is_finite(data: mjx.Data) -> jax.Array:
    """False where qpos or qvel holds a NaN, an inf or a magnitude above MuJoCo's mjMAXVAL."""
    ok = lambda x: (jnp.abs(x) <= MAX_STATE_VALUE).all()  # NaN compares False
    return ok(data.qpos) & ok(data.qvel)


def nan_guard(finite, obs, reward, terminated, metrics):
    """Where ``finite`` is False: zero observation, reward and metrics, end the episode.

    Returns (obs, reward, terminated, metrics, nan flag). The trainer's auto-reset then replaces
    the broken state, so no NaN reaches a loss.
    """
    finite = finite & jnp.isfinite(obs).all() & jnp.isfinite(reward)
    obs = jnp.where(finite, obs, 0.0)
    reward = jnp.where(finite, reward, 0.0)
    metrics = jax.tree.map(lambda m: jnp.where(finite, m, 0.0), metrics)
    terminated = jnp.where(finite, terminated, 1.0)
    return obs, reward, terminated, metrics, 1.0 - finite.astype(jnp.float32)


class MjxEnv(Env):
    """Base of every rme_jax environment (brax ``Env`` interface, MJX physics)."""

    name: str = "mjx-env"
    layout: SensorLayout

    def __init__(self, config: EnvConfig, mj_model: mujoco.MjModel):
        self.config = config
        self.mj_model = mj_model
        self.mjx_model = mjx.put_model(mj_model, impl=config.physics.impl)

    # --- brax Env interface ------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return self.layout.obs_size

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        """Seconds of simulated time per agent step (action repeat included)."""
        return float(self.control_dt * self.config.action_repeat)

    @property
    def control_dt(self) -> float:
        raise NotImplementedError

    def runtime_params(self) -> dict[str, Any]:
        """The task's numeric settings that enter its programs as data, not as constants.

        ``reset(rng, params)`` stores them in ``info['env_params']`` and every step reads them
        there, so settings such as reward weights change nothing in the compiled program: a
        fine-tune under another reward (``train.py --init-from ... --env-set reward=...``)
        reuses the persistent compilation cache of the run it starts from. Default: none.
        """
        return {}

    def reset(self, rng: jax.Array, params: dict[str, Any] | None = None) -> State:
        """``params``: a ``runtime_params()``-shaped pytree (None: this env's config)."""
        params = self.runtime_params() if params is None else params
        data, obs, info = self._reset(rng, params)
        info = dict(info, env_params=jax.tree.map(jnp.asarray, params),
                    t=jnp.zeros((), jnp.int32), truncation=jnp.zeros(()), nan=jnp.zeros(()))
        metrics = {k: jnp.zeros(()) for k in self.metric_names}
        return State(data, obs, jnp.zeros(()), jnp.zeros(()), metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.clip(action, -1.0, 1.0)

        def repeat(carry, _):
            data, info, reward, done, metrics = carry
            data2, obs, r, terminated, info2, m = self._control_step(data, action, info)
            live = 1.0 - done
            reward = reward + live * r
            metrics = jax.tree.map(lambda a, b: a + live * b, metrics, m)
            done = jnp.maximum(done, terminated.astype(jnp.float32))
            return (data2, info2, reward, done, metrics), obs

        zeros = {k: jnp.zeros(()) for k in self.metric_names}
        init = (state.pipeline_state, state.info, jnp.zeros(()), jnp.zeros(()), zeros)
        (data, info, reward, terminated, metrics), obs = jax.lax.scan(
            repeat, init, None, length=self.config.action_repeat)
        obs = obs[-1]

        obs, reward, terminated, metrics, nan = nan_guard(
            state_is_finite(data), obs, reward, terminated, metrics)

        t = state.info["t"] + 1
        truncation = ((t >= self.config.episode_length) & (terminated == 0)).astype(jnp.float32)
        done = jnp.maximum(terminated, truncation)
        info = dict(info, t=t, truncation=truncation, nan=nan)
        # Keep metrics that wrappers (e.g. brax's training wrappers) added to the state.
        metrics = {**state.metrics, **metrics}
        return state.replace(pipeline_state=data, obs=obs, reward=reward, done=done,
                             metrics=metrics, info=info)

    # --- what a task supplies ----------------------------------------------------------------
    metric_names: tuple[str, ...] = ()

    def _reset(self, rng: jax.Array, params: dict[str, Any]) -> tuple[mjx.Data, jax.Array, dict[str, Any]]:
        raise NotImplementedError

    def _control_step(self, data: mjx.Data, action: jax.Array, info: dict[str, Any]):
        """One control step -> (data, obs, reward, terminated, info, metrics)."""
        raise NotImplementedError

    # --- helpers for tasks -------------------------------------------------------------------
    def _physics_steps(self, data: mjx.Data, ctrl: jax.Array, n: int) -> mjx.Data:
        data = data.replace(ctrl=ctrl)
        return jax.lax.fori_loop(0, n, lambda _, d: mjx.step(self.mjx_model, d), data)
