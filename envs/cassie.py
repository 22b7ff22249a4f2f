"""Cassie (Agility Robotics biped) walking on command, as a batched MJX environment.

The robot is ``xmls/cassie.xml`` (authored from ``shared/reference/cassie_figures.json``; timestep,
integrator and constraint stiffness chosen in ``docs/cassie.md`` from
``benchmarks/cassie_physics.py``). One agent step is one 40 Hz policy step.

Action [10] in [-1, 1]: motor position targets ``stand + action_scale * a`` (left then right leg:
hip roll, hip yaw, hip pitch, knee, foot), not clipped to the joint ranges. ``stand`` is the home pose
plus ``STAND_OFFSET`` (knee +0.43 rad, the ~41 N*m static knee torque over P; foot -0.05 rad, an
ankle bias near balance), so a zero action holds the home pose under load; PD at fixed targets
cannot balance Cassie, so it tips over after ~2.7 s (docs/cassie.md). The targets are tracked by PD at
every physics step with the published Cassie gains P = 100, 100, 88, 96, 50 and D = 10, 10, 8,
9.6, 5 (joint side, N*m/rad and N*m*s/rad); the torque is divided by the gear and clipped to the
motor's torque limit, which holds up to half the motor's no-load speed and falls linearly to zero
at it (Agility's simulator law).

Observation (37 + number of commands; 39 by default, the paper's Table 2):
  [0:4]   pelvis orientation quaternion (w, x, y, z) in the heading frame (yaw removed)
  [4:7]   pelvis angular velocity, body frame (rad/s)
  [7:17]  motor positions (rad, encoder bias added)     [17:27] motor velocities (rad/s)
  [27:31] shin/tarsus positions (left shin, left tarsus, right shin, right tarsus; bias added)
  [31:35] the same joints' velocities
  [35:37] gait clock (sin, cos of 2*pi*phase)            [37:]   the velocity command
``config.commands`` picks the command entries from ("vx", "vy", "yaw_rate") (heading-frame m/s
and world yaw rate rad/s); the default ("vx", "yaw_rate") is what the turning test needs.
Droppable sensors: left_shin, right_shin, left_tarsus, right_tarsus (angle and velocity each).

Reward (:func:`reward_terms`): periodic reward composition (Siekmann et al. 2021) plus command
tracking, orientation and smoothness; every term in [0, 1], weights summing to 1.
Episodes: 400 policy steps (10 s); early termination when the pelvis is below ``min_height`` or
tilts more than ``max_tilt_deg``.

Robustness (the paper's two stages, from config fields; ``stage_overrides(stage)`` gives them,
``train.py --stage N`` / ``eval.py --stage N`` select them):
  stage 1 ``randomize=True``: per-episode link masses (and inertias, same factor), joint damping,
  foot-floor friction and encoder biases. Design: :func:`sample_dynamics` draws the factors from
  the reset key and they live in ``state.info``; every step rebuilds the episode's model with
  :func:`apply_dynamics` (a few ``tree_replace``\\ d arrays, cheap next to the physics), so
  ``jax.vmap(env.reset)`` / ``jax.vmap(env.step)`` need no batched model and no in_axes.
  :func:`randomize` / :func:`randomized_models` are the same draw in the MuJoCo Playground form
  (a batched model plus in_axes) for code that wants one.
  stage 2 adds ``push_force=30``: with probability ``push_prob`` per policy step (when no push is
  running) a horizontal force of that size in a random direction acts on the pelvis for
  ``push_duration`` seconds, through ``xfrc_applied``.
Randomness: the reset key is kept in ``info['rng']`` and never advanced; step t uses
``fold_in(info['rng'], t)``, so a rollout is a pure function of the reset key and the actions.
Commands are drawn per episode and redrawn with probability ``command_resample_prob`` per step.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State
from mujoco import mjx

from envs.base import XML_DIR, EnvConfig, MjxEnv, PhysicsConfig, load_model
from rme_jax.sensors import Sensor, SensorLayout

MOTOR_JOINTS = tuple(f"{side}-{j}" for side in ("left", "right")
                     for j in ("hip-roll", "hip-yaw", "hip-pitch", "knee", "foot"))
ENCODER_JOINTS = ("left-shin", "left-tarsus", "right-shin", "right-tarsus")
KP = np.array([100, 100, 88, 96, 50] * 2, np.float32)
KD = np.array([10, 10, 8, 9.6, 5] * 2, np.float32)
NO_LOAD_RPM = np.array([2900, 2900, 1300, 1300, 5500] * 2, np.float32)
STAND_OFFSET = np.array([0.0, 0.0, 0.0, 0.43, -0.05] * 2, np.float32)
COMMANDS = ("vx", "vy", "yaw_rate")
CONTROL_DT = 0.025  # 40 Hz policy


def make_layout(commands=("vx", "yaw_rate")) -> SensorLayout:
    """Sensor layout of an observation with these command entries."""
    n = 37 + len(commands)
    return SensorLayout(
        sensors=(
            Sensor("pelvis_imu", tuple(range(0, 7)), False, "heading-frame quaternion, gyro"),
            Sensor("motors", tuple(range(7, 27)), False, "10 motor positions and velocities"),
            Sensor("left_shin", (27, 31), True, "left shin (knee spring) angle, velocity"),
            Sensor("left_tarsus", (28, 32), True, "left tarsus angle, velocity"),
            Sensor("right_shin", (29, 33), True, "right shin angle, velocity"),
            Sensor("right_tarsus", (30, 34), True, "right tarsus angle, velocity"),
            Sensor("clock", (35, 36), False, "gait clock sin, cos"),
            Sensor("command", tuple(range(37, n)), False, ", ".join(commands)),
        ),
        obs_size=n,
    )


LAYOUT = make_layout()


# --- reward ---------------------------------------------------------------------------------
TERMS = ("frc_left", "frc_right", "spd_left", "spd_right", "vx", "vy", "yaw_rate", "orientation",
         "action_rate", "torque")


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Gait cycle, term scales and weights (weights sum to 1, so the reward is in [0, 1])."""

    gait_period: float = 0.8  # s, one left + right stride
    swing_ratio: float = 0.4  # fraction of the cycle each foot swings; the right lags by 1/2
    phase_std: float = 0.03  # smoothing of the phase boundaries, in cycles
    force_scale: float = 100.0  # N
    speed_scale: float = 0.25  # m/s
    vel_scale: float = 0.25  # m/s
    yaw_rate_scale: float = 0.25  # rad/s
    tilt_scale: float = 0.02  # 1 - cos(tilt)
    action_rate_scale: float = 0.05  # mean squared action change
    torque_scale: float = 0.1  # mean squared torque / limit
    weights: tuple[float, ...] = (0.1, 0.1, 0.1, 0.1, 0.2, 0.05, 0.1, 0.1, 0.075, 0.075)  # TERMS order

    def __post_init__(self):
        if len(self.weights) != len(TERMS) or abs(sum(self.weights) - 1.0) > 1e-6:
            raise ValueError(f"reward weights must be {len(TERMS)} numbers summing to 1 ({TERMS})")


# Named reward settings (`--env-set reward=NAME`). 'turning' is the reward under which the policy
# of 2026-12-21 was fine-tuned to turn on command (benchmarks/RESULTS.md, "Cassie fine-tuned to
# turn"): the yaw-rate and lateral-velocity weights doubled (from the foot terms and smoothness)
# and both tracking kernels sharpened, so that not turning at 15 deg/s earns 17% of the yaw term
# (35% by default). It has only been used to fine-tune a policy that walks, not from scratch.
REWARD_PRESETS = {
    "default": RewardConfig(),
    "turning": RewardConfig(vel_scale=0.15, yaw_rate_scale=0.15,
                            weights=(0.075, 0.075, 0.075, 0.075, 0.2, 0.1, 0.2, 0.1, 0.05, 0.05)),
}


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class RewardInputs:
    """Everything the reward reads (SI units; feet ordered left, right)."""

    phase: jax.Array  # [] gait phase of the left foot, in cycles [0, 1)
    foot_force: jax.Array  # [2] normal force, N
    foot_speed: jax.Array  # [2] foot speed, m/s
    vel_heading: jax.Array  # [2] pelvis velocity in the heading frame (forward, left), m/s
    yaw_rate: jax.Array  # [] world yaw rate, rad/s
    command: jax.Array  # [3] (vx, vy, yaw_rate)
    up_z: jax.Array  # [] world z of the pelvis z axis (cos tilt)
    action: jax.Array  # [10]
    prev_action: jax.Array  # [10]
    torque_ratio: jax.Array  # [10] motor torque / limit


def swing_indicator(phase, swing_ratio: float, std: float):
    """E[1{phase in [0, swing_ratio)}] on the unit circle with boundaries blurred by N(0, std).

    The smoothed step of Siekmann et al. (their von Mises boundaries are near-Gaussian at the
    concentrations they use): 1 mid-swing, 0.5 at either boundary, 0 mid-stance.
    """
    half = 0.5 * swing_ratio
    d = jnp.mod(phase - half + 0.5, 1.0) - 0.5  # signed distance to the swing centre, cycles
    return jax.scipy.stats.norm.cdf((d + half) / std) - jax.scipy.stats.norm.cdf((d - half) / std)


def reward_params(cfg: RewardConfig) -> dict:
    """``cfg`` as float32 arrays (the form ``reward_terms`` reads inside a program)."""
    return {f.name: np.asarray(getattr(cfg, f.name), np.float32) for f in dataclasses.fields(cfg)}


def reward_terms(x: RewardInputs, cfg) -> dict:
    """Each term in [0, 1] under 'TERMS' names plus their weighted sum under 'reward'.

    ``cfg``: a RewardConfig, or its ``reward_params`` arrays (traced: what the env's step passes).

    Per foot, with s = swing indicator: frc = s * exp(-(F/Fs)^2) + (1 - s) * (1 - exp(-(F/Fs)^2))
    (no load in swing, load in stance) and spd = (1 - s) * exp(-(v/vs)^2) + s * (1 - exp(-(v/vs)^2))
    (still in stance, moving in swing). Tracking terms are exp(-|error| / scale); orientation is
    exp(-(1 - cos tilt) / scale); smoothness is exp(-mean square / scale).
    """
    if isinstance(cfg, RewardConfig):
        cfg = reward_params(cfg)
    phases = jnp.stack([x.phase, jnp.mod(x.phase + 0.5, 1.0)])
    swing = swing_indicator(phases, cfg["swing_ratio"], cfg["phase_std"])
    unloaded = jnp.exp(-(x.foot_force / cfg["force_scale"]) ** 2)
    still = jnp.exp(-(x.foot_speed / cfg["speed_scale"]) ** 2)
    frc = swing * unloaded + (1 - swing) * (1 - unloaded)
    spd = (1 - swing) * still + swing * (1 - still)
    terms = dict(
        frc_left=frc[0], frc_right=frc[1], spd_left=spd[0], spd_right=spd[1],
        vx=jnp.exp(-jnp.abs(x.vel_heading[0] - x.command[0]) / cfg["vel_scale"]),
        vy=jnp.exp(-jnp.abs(x.vel_heading[1] - x.command[1]) / cfg["vel_scale"]),
        yaw_rate=jnp.exp(-jnp.abs(x.yaw_rate - x.command[2]) / cfg["yaw_rate_scale"]),
        orientation=jnp.exp(-(1 - x.up_z) / cfg["tilt_scale"]),
        action_rate=jnp.exp(-jnp.mean((x.action - x.prev_action) ** 2) / cfg["action_rate_scale"]),
        torque=jnp.exp(-jnp.mean(x.torque_ratio ** 2) / cfg["torque_scale"]),
    )
    terms["reward"] = sum(cfg["weights"][i] * terms[t] for i, t in enumerate(TERMS))
    return terms



BIASED_ENCODERS = ("all", "motors", "joints")


@dataclasses.dataclass(frozen=True)
class RandomizationConfig:
    """Ranges of the stage-1 dynamics randomisation (uniform factors / offsets)."""

    mass_scale: tuple[float, float] = (0.8, 1.2)
    damping_scale: tuple[float, float] = (0.5, 1.5)
    friction_scale: tuple[float, float] = (0.6, 1.2)
    encoder_bias: float = 0.02  # rad, +-
    # which encoders carry the bias: "all", "motors" (the 10 the PD loop and the policy read) or
    # "joints" (the 4 shin/tarsus encoders, read by the policy only); the draw is the same
    biased_encoders: str = "all"

    def __post_init__(self):
        if self.biased_encoders not in BIASED_ENCODERS:
            raise ValueError(f"biased_encoders must be one of {BIASED_ENCODERS}, not {self.biased_encoders!r}")


@dataclasses.dataclass(frozen=True)
class CassieConfig(EnvConfig):
    episode_length: int = 400
    action_repeat: int = 1
    physics_dt: float = 0.0025
    physics: PhysicsConfig = PhysicsConfig(iterations=4, ls_iterations=8)
    action_scale: tuple[float, ...] = (0.3, 0.3, 0.8, 0.8, 0.8)  # per leg joint, rad
    motor_speed_limit: bool = True
    commands: tuple[str, ...] = ("vx", "yaw_rate")
    vx_range: tuple[float, float] = (-0.3, 1.0)
    vy_range: tuple[float, float] = (-0.3, 0.3)
    yaw_rate_range: tuple[float, float] = (-0.5, 0.5)
    zero_command_prob: float = 0.1  # per command entry
    command_resample_prob: float = 0.005  # per policy step
    reward: RewardConfig = RewardConfig()
    min_height: float = 0.6
    max_tilt_deg: float = 45.0
    init_vel_noise: float = 0.05
    randomize: bool = False
    randomization: RandomizationConfig = RandomizationConfig()
    push_force: float = 0.0  # N; stage 2 uses 30
    push_prob: float = 0.1
    push_duration: float = 0.2


# config overrides of the paper's training stages (0: nominal, 1: randomised, 2: + pushes)
STAGES = {0: {}, 1: dict(randomize=True), 2: dict(randomize=True, push_force=30.0)}


def stage_overrides(stage: int) -> dict:
    """Config overrides of the paper's training stage ``stage`` (:data:`STAGES`)."""
    if stage not in STAGES:
        raise ValueError(f"unknown Cassie stage {stage}; valid: {', '.join(map(str, STAGES))}")
    return dict(STAGES[stage])


# --- dynamics randomisation (pure functions) --------------------------------------------------
def sample_dynamics(key: jax.Array, nbody: int, nv: int, cfg: RandomizationConfig) -> dict:
    """Per-episode factors: mass_scale [nbody], damping_scale [nv], friction_scale [], encoder_bias [14]."""
    k_mass, k_damp, k_fric, k_bias = jax.random.split(key, 4)
    u = lambda k, shape, r: jax.random.uniform(k, shape, minval=r[0], maxval=r[1])
    mass = u(k_mass, (nbody,), cfg.mass_scale).at[0].set(1.0)
    damping = u(k_damp, (nv,), cfg.damping_scale).at[:6].set(1.0)  # the free joint has none
    bias = u(k_bias, (len(MOTOR_JOINTS) + len(ENCODER_JOINTS),), (-cfg.encoder_bias, cfg.encoder_bias))
    if cfg.biased_encoders == "motors":
        bias = bias.at[len(MOTOR_JOINTS):].set(0.0)
    elif cfg.biased_encoders == "joints":
        bias = bias.at[:len(MOTOR_JOINTS)].set(0.0)
    return dict(mass_scale=mass, damping_scale=damping,
                friction_scale=u(k_fric, (), cfg.friction_scale), encoder_bias=bias)


def nominal_dynamics(nbody: int, nv: int) -> dict:
    return dict(mass_scale=jnp.ones(nbody), damping_scale=jnp.ones(nv), friction_scale=jnp.ones(()),
                encoder_bias=jnp.zeros(len(MOTOR_JOINTS) + len(ENCODER_JOINTS)))


def apply_dynamics(model: mjx.Model, dyn: dict) -> mjx.Model:
    """The nominal ``model`` with a draw of :func:`sample_dynamics` applied (encoder bias aside)."""
    scale = dyn["mass_scale"]
    friction = model.pair_friction.at[:, 0:2].multiply(dyn["friction_scale"])
    return model.tree_replace({
        "body_mass": model.body_mass * scale,
        "body_inertia": model.body_inertia * scale[:, None],
        "dof_damping": model.dof_damping * dyn["damping_scale"],
        "pair_friction": friction,
    })


def randomize(model: mjx.Model, key: jax.Array, cfg: RandomizationConfig = RandomizationConfig()):
    """Playground-style ``randomize(model, key) -> model`` (pass the nominal model)."""
    return apply_dynamics(model, sample_dynamics(key, model.nbody, model.nv, cfg))


def randomized_models(model: mjx.Model, keys: jax.Array, cfg: RandomizationConfig = RandomizationConfig()):
    """A batched model [B] for keys [B] and the in_axes that vmap over it (MuJoCo Playground form)."""
    batched = jax.vmap(lambda k: randomize(model, k, cfg))(keys)
    in_axes = jax.tree.map(lambda _: None, model).tree_replace(
        {f: 0 for f in ("body_mass", "body_inertia", "dof_damping", "pair_friction")})
    return batched, in_axes


# --- small math -------------------------------------------------------------------------------
def yaw_of(quat: jax.Array) -> jax.Array:
    w, x, y, z = quat
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return jnp.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def heading_quat(quat: jax.Array) -> jax.Array:
    """The orientation with its yaw removed, sign-fixed to w >= 0."""
    half = -0.5 * yaw_of(quat)
    q = quat_mul(jnp.array([jnp.cos(half), 0.0, 0.0, jnp.sin(half)]), quat)
    return jnp.where(q[0] < 0, -q, q)


def pd_torque(xp, q, qd, target, gear, limit, omega0, speed_limit: bool):
    """Motor-side torque [10] of the PD law, clipped to the (speed-dependent) motor limit.

    Works on numpy (``xp=np``) and jax (``xp=jnp``) so the CPU tools share the env's law.
    """
    tau = (KP * (target - q) - KD * qd) / gear
    if speed_limit:
        # Agility's simulator law (cassie-mujoco-sim's motor(), their Gazebo plugin alike): the
        # full limit up to half the no-load speed, then linearly down to zero at it, whichever
        # way the torque acts
        limit = limit * xp.clip(2 * (1 - xp.abs(qd * gear) / omega0), 0, 1)
    return xp.clip(tau, -limit, limit)


class Cassie(MjxEnv):
    name = "cassie"

    def __init__(self, config: CassieConfig = CassieConfig()):
        bad = set(config.commands) - set(COMMANDS)
        if bad or len(set(config.commands)) != len(config.commands):
            raise ValueError(f"commands must be distinct entries of {COMMANDS}, got {config.commands}")
        if config.action_repeat != 1:
            raise ValueError("Cassie steps at the 40 Hz policy rate; set physics_dt, not action_repeat")
        mj_model = load_model(os.path.join(XML_DIR, "cassie.xml"), config.physics)
        mj_model.opt.timestep = config.physics_dt
        self.n_substeps = int(round(CONTROL_DT / config.physics_dt))
        if abs(self.n_substeps * config.physics_dt - CONTROL_DT) > 1e-9:
            raise ValueError(f"physics_dt {config.physics_dt} must divide the 25 ms policy step")
        super().__init__(config, mj_model)
        self.layout = make_layout(config.commands)
        self.metric_names = tuple(f"reward/{t}" for t in TERMS) + (
            "vel_x", "vel_y", "yaw_rate", "pelvis_height", "push_active")
        m = mj_model
        jnt = lambda names: [m.joint(n).id for n in names]
        self.motor_qadr = np.array(m.jnt_qposadr[jnt(MOTOR_JOINTS)])
        self.motor_vadr = np.array(m.jnt_dofadr[jnt(MOTOR_JOINTS)])
        self.encoder_qadr = np.array(m.jnt_qposadr[jnt(ENCODER_JOINTS)])
        self.encoder_vadr = np.array(m.jnt_dofadr[jnt(ENCODER_JOINTS)])
        assert [m.actuator(i).name for i in range(m.nu)] == list(MOTOR_JOINTS)
        self.gear = m.actuator_gear[:, 0].astype(np.float32)
        self.ctrl_limit = m.actuator_ctrlrange[:, 1].astype(np.float32)
        self.omega0 = (NO_LOAD_RPM * 2 * np.pi / 60).astype(np.float32)
        self.action_scale = np.tile(np.asarray(config.action_scale, np.float32), 2)
        self.pelvis = m.body("cassie-pelvis").id
        self.foot_sites = np.array([m.site("left-foot-mid").id, m.site("right-foot-mid").id])
        self.foot_efc_rows = self._foot_efc_rows()
        self.command_index = np.array([COMMANDS.index(c) for c in config.commands])
        self.push_steps = int(round(config.push_duration / CONTROL_DT))
        # Episodes start at the home keyframe at rest; the springs take the load in the first
        # ~0.2 s (the pelvis drops ~2.5 cm). A pose pre-settled with the pelvis held level starts
        # less balanced (it fell after 1.1 s instead of 2.7 s in CPU MuJoCo), so none is used.
        self.home_qpos = m.key("home").qpos.astype(np.float32)
        self._stand = self.home_qpos[self.motor_qadr] + STAND_OFFSET

    # --- setup helpers -------------------------------------------------------------------------
    def _foot_efc_rows(self) -> np.ndarray:
        """[2 feet, rows]: constraint rows of each foot's contacts.

        The foot-floor pairs are the model's only condim-3 pairs, listed left then right; each
        capsule-plane pair makes two pyramidal contacts of four rows. MJX orders its contacts by
        condim, then in pair order, at static addresses; the frictionless (condim-1) leg-leg
        pairs come first.
        """
        m = self.mj_model
        names = [m.pair(i).name for i in range(m.npair)]
        assert names[:2] == ["left-foot-floor", "right-foot-floor"], names
        assert all(int(m.pair_dim[i]) == 1 for i in range(2, m.npair)), "leg-leg pairs must be condim 1"
        d = mjx.make_data(self.mjx_model)
        dim = np.asarray(d._impl.contact.dim)
        adr = np.asarray(d._impl.contact.efc_address)[dim == 3]  # static under MJX
        assert adr.shape == (4,), adr
        rows = adr[:, None] + np.arange(4)[None]
        return rows.reshape(2, 8)

    @property
    def control_dt(self) -> float:
        return CONTROL_DT

    @property
    def physics_dt(self) -> float:
        return float(self.mj_model.opt.timestep)

    @property
    def stand_targets(self) -> np.ndarray:
        """[10] motor targets of a zero action: the home keyframe plus STAND_OFFSET."""
        return self._stand

    # --- randomness ----------------------------------------------------------------------------
    def runtime_params(self) -> dict:
        """The reward and the command distribution, as data (see MjxEnv.runtime_params): the
        two-step Cassie recipe's fine-tune changes only these, so it runs the program (and the
        persistent compilation cache) of the run it starts from."""
        c = self.config
        ranges = np.array([c.vx_range, c.vy_range, c.yaw_rate_range], np.float32)  # [3, (lo, hi)]
        return {"reward": reward_params(c.reward), "command_range": ranges,
                "zero_command_prob": np.float32(c.zero_command_prob),
                "command_resample_prob": np.float32(c.command_resample_prob)}

    def sample_command(self, key: jax.Array, params: dict | None = None) -> jax.Array:
        """[3] (vx, vy, yaw_rate); entries not in config.commands are 0. ``params``: the
        episode's ``info['env_params']`` (None: this env's config)."""
        p = self.runtime_params() if params is None else params
        k_u, k_zero = jax.random.split(key)
        rng = jnp.asarray(p["command_range"])
        cmd = jax.random.uniform(k_u, (3,), minval=rng[:, 0], maxval=rng[:, 1])
        keep = ~jax.random.bernoulli(k_zero, p["zero_command_prob"], (3,))
        active = np.isin(np.arange(3), self.command_index)
        return jnp.where(keep & active, cmd, 0.0)

    def _dynamics(self, key: jax.Array) -> dict:
        m = self.mj_model
        if self.config.randomize:
            return sample_dynamics(key, m.nbody, m.nv, self.config.randomization)
        return nominal_dynamics(m.nbody, m.nv)

    def model_for(self, info: dict) -> mjx.Model:
        """The episode's physics model (the nominal one unless config.randomize)."""
        if not self.config.randomize:
            return self.mjx_model
        return apply_dynamics(self.mjx_model, info)

    # --- brax Env hooks ----------------------------------------------------------------------
    def _reset(self, rng, params=None):
        return self.reset_with(rng, params=params)

    def reset_with(self, rng: jax.Array, command: jax.Array | None = None, yaw=None, phase=None,
                   evaluation: bool = False, perturb: bool = False, params: dict | None = None):
        """Reset at the home pose; ``None`` arguments are drawn from ``rng``.

        ``evaluation`` (static) gives a test episode: nominal dynamics, no velocity noise, no
        pushes, and the command held for the whole episode. ``perturb`` (static, with
        ``evaluation``) keeps the training reset's pelvis velocity noise and per-episode dynamics
        (randomised where ``config.randomize``) in the test episode. ``params``: the
        ``runtime_params()`` the episode runs under (None: this env's config), kept in
        ``info['env_params']``. Returns (data, obs, info).
        """
        params = jax.tree.map(jnp.asarray, self.runtime_params() if params is None else params)
        k_cmd, k_yaw, k_phase, k_vel, k_dyn = jax.random.split(rng, 5)
        command = (self.sample_command(k_cmd, params) if command is None
                   else jnp.asarray(command, jnp.float32))
        yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi) if yaw is None else yaw
        phase = jax.random.uniform(k_phase, ()) if phase is None else jnp.asarray(phase, jnp.float32)
        qpos = jnp.asarray(self.home_qpos)
        qpos = qpos.at[3:7].set(jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)]))
        m = self.mj_model
        noise = self.config.init_vel_noise * jax.random.uniform(k_vel, (6,), minval=-1.0, maxval=1.0)
        nominal = evaluation and not perturb
        qvel = jnp.zeros(m.nv).at[:6].set(0.0 if nominal else noise)
        dynamics = nominal_dynamics(m.nbody, m.nv) if nominal else self._dynamics(k_dyn)
        info = dict(
            rng=rng, steps=jnp.zeros((), jnp.int32), phase=phase, command=command,
            command_fixed=jnp.asarray(float(evaluation)), pushes=jnp.asarray(float(not evaluation)),
            last_action=jnp.zeros(self.action_size), push_force=jnp.zeros(3),
            push_left=jnp.zeros((), jnp.int32), env_params=params, **dynamics)
        model = self.model_for(info)
        data = mjx.make_data(model).replace(qpos=qpos, qvel=qvel)
        # Kinematics only (site positions for evaluation): the first step runs the full forward
        # pass anyway, and skipping it here keeps reset's XLA compile short.
        data = mjx.kinematics(model, data)
        return data, self.observe(data, info), info

    def eval_reset(self, rng: jax.Array, command: jax.Array, perturb: bool = False) -> State:
        """A test episode's first state (see ``reset_with(evaluation=True)``), facing +x at gait
        phase 0; ``perturb`` (static): at a gait phase drawn from ``rng``, with the pelvis velocity
        noise and the per-episode dynamics of a training reset (randomised if config.randomize),
        so that repeated trials differ."""
        data, obs, info = self.reset_with(rng, command, yaw=0.0, phase=None if perturb else 0.0,
                                          evaluation=True, perturb=perturb)
        # the same bookkeeping as MjxEnv.reset
        info = dict(info, t=jnp.zeros((), jnp.int32), truncation=jnp.zeros(()), nan=jnp.zeros(()))
        metrics = {k: jnp.zeros(()) for k in self.metric_names}
        return State(data, obs, jnp.zeros(()), jnp.zeros(()), metrics, info)

    def _control_step(self, data, action, info):
        p = info["env_params"]  # reward and commands as data (runtime_params)
        model = self.model_for(info)
        prev_action = info["last_action"]
        key = jax.random.fold_in(info["rng"], info["steps"])
        k_push, k_dir, k_resample, k_cmd = jax.random.split(key, 4)

        push_force, push_left = self._push(info, k_push, k_dir)
        xfrc = jnp.zeros((self.mj_model.nbody, 6)).at[self.pelvis, :3].set(push_force)
        data = data.replace(xfrc_applied=xfrc)

        # not clipped to the joint ranges (the joint limits stop the joint): a target clipped there
        # caps the PD torque near a limit, and the knee's upper limit lies 0.12 rad above its
        # stand target, which left a stance knee too weak to carry the robot (docs/cassie.md)
        target = self.stand_targets + self.action_scale * action
        bias = info["encoder_bias"][:10]
        data = jax.lax.fori_loop(0, self.n_substeps, lambda _, d: self.pd_step(model, d, target, bias), data)

        resample = jax.random.bernoulli(k_resample, p["command_resample_prob"]) & (info["command_fixed"] == 0)
        command = jnp.where(resample, self.sample_command(k_cmd, p), info["command"])
        phase = jnp.mod(info["phase"] + CONTROL_DT / p["reward"]["gait_period"], 1.0)
        info = dict(info, steps=info["steps"] + 1, phase=phase, command=command, last_action=action,
                    push_force=jnp.where(push_left > 0, push_force, 0.0), push_left=push_left)

        signals = self.reward_inputs(data, action, prev_action, info)
        terms = reward_terms(signals, p["reward"])
        metrics = {f"reward/{t}": terms[t] for t in TERMS}
        metrics.update(vel_x=signals.vel_heading[0], vel_y=signals.vel_heading[1],
                       yaw_rate=signals.yaw_rate, pelvis_height=data.qpos[2],
                       push_active=(jnp.abs(push_force).sum() > 0).astype(jnp.float32))
        return data, self.observe(data, info), terms["reward"], self.fallen(data), info, metrics

    def _push(self, info, k_push, k_dir):
        """(force [3] acting this step, push steps left after it)."""
        c = self.config
        if c.push_force <= 0:
            return jnp.zeros(3), jnp.zeros((), jnp.int32)
        start = (info["push_left"] == 0) & jax.random.bernoulli(k_push, c.push_prob * info["pushes"])
        angle = jax.random.uniform(k_dir, (), minval=0.0, maxval=2 * jnp.pi)
        new = c.push_force * jnp.array([jnp.cos(angle), jnp.sin(angle), 0.0])
        force = jnp.where(start, new, info["push_force"])
        left = jnp.where(start, self.push_steps, info["push_left"]) - 1
        force = jnp.where(left >= 0, force, 0.0)
        return force, jnp.maximum(left, 0)

    # --- physics -------------------------------------------------------------------------------
    def pd_step(self, model: mjx.Model, data: mjx.Data, target: jax.Array, bias: jax.Array) -> mjx.Data:
        """One physics step with the PD law on the (biased) motor encoders."""
        q = data.qpos[self.motor_qadr] + bias
        qd = data.qvel[self.motor_vadr]
        ctrl = pd_torque(jnp, q, qd, target, self.gear, self.ctrl_limit, self.omega0,
                         self.config.motor_speed_limit)
        return mjx.step(model, data.replace(ctrl=ctrl))

    def fallen(self, data: mjx.Data) -> jax.Array:
        """1.0 when the pelvis is too low or tilted too far (episode ends)."""
        c = self.config
        w, x, y, _ = data.qpos[3:7]
        up_z = 1 - 2 * (x * x + y * y)  # world z of the pelvis z axis
        bad = (data.qpos[2] < c.min_height) | (up_z < np.cos(np.radians(c.max_tilt_deg)))
        return bad.astype(jnp.float32)

    # --- sensors -------------------------------------------------------------------------------
    def observe(self, data: mjx.Data, info: dict) -> jax.Array:
        """Flat observation [37 + len(commands)] (see the module docstring)."""
        bias = info["encoder_bias"]
        angle = 2 * jnp.pi * info["phase"]
        return jnp.concatenate([
            heading_quat(data.qpos[3:7]),
            data.qvel[3:6],
            data.qpos[self.motor_qadr] + bias[:10],
            data.qvel[self.motor_vadr],
            data.qpos[self.encoder_qadr] + bias[10:],
            data.qvel[self.encoder_vadr],
            jnp.array([jnp.sin(angle), jnp.cos(angle)]),
            info["command"][self.command_index],
        ])

    def foot_forces(self, data: mjx.Data) -> jax.Array:
        """[2] normal force (N) on the left and right foot from the last constraint solve.

        With pyramidal cones a contact's normal force is the sum of its pyramid rows (as
        ``mjx`` decodes it); the rows of the two foot pairs sit at static addresses.
        """
        return data._impl.efc_force[self.foot_efc_rows].sum(-1)

    def reward_inputs(self, data: mjx.Data, action, prev_action, info) -> RewardInputs:
        """What the reward reads, from the data after the control step's last physics step."""
        quat = data.qpos[3:7]
        yaw = yaw_of(quat)
        cy, sy = jnp.cos(yaw), jnp.sin(yaw)
        v = data.qvel[0:3]
        vel_heading = jnp.array([cy * v[0] + sy * v[1], -sy * v[0] + cy * v[1]])
        w, x, y, z = quat
        rot_z_row = jnp.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
        foot_vel = data.sensordata[0:6].reshape(2, 3)
        return RewardInputs(
            phase=info["phase"], foot_force=self.foot_forces(data),
            foot_speed=jnp.linalg.norm(foot_vel, axis=-1), vel_heading=vel_heading,
            yaw_rate=jnp.dot(rot_z_row, data.qvel[3:6]), command=info["command"],
            up_z=rot_z_row[2], action=action, prev_action=prev_action,
            torque_ratio=data.ctrl / self.ctrl_limit)
