"""Planar walker (DeepMind Control ``walker``) as a batched MJX environment.

Task, observation, reward, control step and initial-state distribution follow the DeepMind
Control walker (figures in ``shared/reference/walker_facts.md``); the MJCF is ``xmls/walker.xml``.

Observation (24): orientations (xx, xz of each body's world rotation, 7 bodies: 14), torso height
(1), qvel (9). Reward in [0, 1] per 0.025 s control step (10 physics steps of 2.5 ms); episodes of
1000 control steps, no early termination. Tasks: walk (1 m/s), run (8 m/s), and the RME paper's
walk/run backwards (the same with the target velocity along -x).
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs import rewards
from envs.base import XML_DIR, EnvConfig, MjxEnv, PhysicsConfig, load_model
from rme_jax.sensors import Sensor, SensorLayout

STAND_HEIGHT = 1.2
BODIES = ("torso", "right_thigh", "right_leg", "right_foot", "left_thigh", "left_leg", "left_foot")

# Flat observation: orientations [0:14] (2 per body, BODIES order), height [14], qvel [15:24]
# (rootz, rootx, rooty, right hip/knee/ankle, left hip/knee/ankle).
LAYOUT = SensorLayout(
    sensors=(
        Sensor("torso", (0, 1, 14, 15, 16, 17), description="torso orientation, height, root velocities"),
        Sensor("right_thigh", (2, 3, 18), description="orientation + right hip velocity"),
        Sensor("right_leg", (4, 5, 19), description="orientation + right knee velocity"),
        Sensor("right_foot", (6, 7, 20), description="orientation + right ankle velocity"),
        Sensor("left_thigh", (8, 9, 21), description="orientation + left hip velocity"),
        Sensor("left_leg", (10, 11, 22), description="orientation + left knee velocity"),
        Sensor("left_foot", (12, 13, 23), description="orientation + left ankle velocity"),
    ),
    obs_size=24,
)

TASKS = {
    "walk": (1.0, 1.0),
    "run": (8.0, 1.0),
    "walk-backwards": (1.0, -1.0),
    "run-backwards": (8.0, -1.0),
}

# Solver settings. "reference" keeps MuJoCo's defaults (Newton, 100 iterations, 50 line-search
# iterations, implicit joint damping), as dm_control runs the walker; "fast" is MuJoCo
# Playground's walker solver setting (2 iterations, 5 line-search iterations, no Euler damping);
# "fast4", the default, adds Playground's contact limit: of the 14 capsule-floor contacts MJX
# computes, only the 4 deepest enter the solver (a walking walker touches the floor with its two
# feet, two contacts each). 8,192 walkers on one H100: 790,875 control steps/s with fast4,
# 536,713 with fast, 38,050 with reference. Return statistics against dm_control:
# tests/test_walker.py; closed loop with a trained policy: benchmarks/solver_fidelity.py.
PHYSICS_PRESETS = {
    "reference": PhysicsConfig(),
    "fast": PhysicsConfig(iterations=2, ls_iterations=5, eulerdamp=False),
    "fast4": PhysicsConfig(iterations=2, ls_iterations=5, eulerdamp=False,
                           max_contact_points=4, max_geom_pairs=4),
}


@dataclasses.dataclass(frozen=True)
class WalkerConfig(EnvConfig):
    task: str = "walk"
    episode_length: int = 1000
    n_substeps: int = 10
    physics: PhysicsConfig = PHYSICS_PRESETS["fast4"]
    # True: observe the integrated state, as dm_control does (one extra kinematics pass per
    # control step). False: reuse the kinematics mjx.step computed before its last integration,
    # one 2.5 ms physics step stale (what MJX envs commonly do); for throughput comparisons.
    exact_observations: bool = True


class Walker(MjxEnv):
    layout = LAYOUT
    metric_names = ("reward/standing", "reward/upright", "reward/move", "com_velocity")

    def __init__(self, config: WalkerConfig = WalkerConfig()):
        if config.task not in TASKS:
            raise ValueError(f"unknown walker task {config.task!r}; valid: {', '.join(TASKS)}")
        super().__init__(config, load_model(os.path.join(XML_DIR, "walker.xml"), config.physics))
        self.name = f"walker-{config.task}"
        self.move_speed, self.direction = TASKS[config.task]
        m = self.mj_model
        self._torso = m.body("torso").id
        self._limited = np.asarray(m.jnt_limited, bool)
        self._qpos_lo = np.where(self._limited, m.jnt_range[:, 0], -np.pi).astype(np.float32)
        self._qpos_hi = np.where(self._limited, m.jnt_range[:, 1], np.pi).astype(np.float32)
        # Unlimited slide joints (rootz, rootx) are not randomised, as in dm_control.
        self._randomised = (self._limited | (m.jnt_type == 3)).astype(np.float32)  # 3 = hinge
        assert m.njnt == m.nq, "walker joints are all 1-dof"

    @property
    def control_dt(self) -> float:
        return float(self.mj_model.opt.timestep * self.config.n_substeps)

    # --- sensors -----------------------------------------------------------------------------
    def observe(self, data: mjx.Data) -> jax.Array:
        """Flat observation [24] from a data whose kinematics are current."""
        xmat = data.xmat[1:]  # bodies after the world body, in BODIES order
        orient = jnp.stack([xmat[:, 0, 0], xmat[:, 0, 2]], axis=-1).reshape(-1)
        height = data.xpos[self._torso, 2:3]
        return jnp.concatenate([orient, height, data.qvel])

    def reward_terms(self, data: mjx.Data) -> dict[str, jax.Array]:
        height = data.xpos[self._torso, 2]
        standing = rewards.tolerance(height, (STAND_HEIGHT, jnp.inf), margin=STAND_HEIGHT / 2)
        upright = (1.0 + data.xmat[self._torso, 2, 2]) / 2.0
        com_vx = data.sensordata[0]
        move = rewards.tolerance(self.direction * com_vx, (self.move_speed, jnp.inf),
                                 margin=self.move_speed / 2, value_at_margin=0.5, sigmoid="linear")
        stand = (3.0 * standing + upright) / 4.0
        reward = stand * (5.0 * move + 1.0) / 6.0
        return {"reward": reward, "reward/standing": standing, "reward/upright": upright,
                "reward/move": move, "com_velocity": com_vx}

    def _sense(self, data: mjx.Data) -> mjx.Data:
        """Bring kinematics and the subtree-velocity sensor up to date with qpos/qvel.

        ``mjx.step`` integrates after computing kinematics, so its xpos/xmat lag one physics step;
        dm_control reads observations at the integrated state, and so do we.
        """
        m = self.mjx_model
        data = mjx.kinematics(m, data)
        data = mjx.com_pos(m, data)
        data = mjx.com_vel(m, data)
        return mjx.sensor_vel(m, data)

    # --- dynamics ----------------------------------------------------------------------------
    def initial_qpos(self, rng: jax.Array) -> jax.Array:
        u = jax.random.uniform(rng, (self.mj_model.nq,), minval=self._qpos_lo, maxval=self._qpos_hi)
        return u * self._randomised

    def _reset(self, rng, params=None):  # no runtime params
        qpos = self.initial_qpos(rng)
        data = mjx.make_data(self.mjx_model)
        data = data.replace(qpos=qpos, qvel=jnp.zeros(self.mj_model.nv))
        # Kinematics and sensors only, not a whole mjx.forward: the observation needs no more,
        # and the next mjx.step recomputes everything else from qpos / qvel (the solver's warm
        # start, qacc_warmstart, is only written by a step, so it is zero either way). Leaving
        # the constraint solve out of reset takes it out of every program that resets.
        data = self._sense(data)
        return data, self.observe(data), {}

    def _control_step(self, data, action, info):
        data = self._physics_steps(data, action, self.config.n_substeps)
        if self.config.exact_observations:
            data = self._sense(data)
        terms = self.reward_terms(data)
        metrics = {k: terms[k] for k in self.metric_names}
        return data, self.observe(data), terms["reward"], jnp.zeros(()), info, metrics
