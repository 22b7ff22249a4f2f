"""Cassie: the authored MJCF against its figures, the env contract, the reward by hand, and the
randomisation's purity.

MJX Cassie takes about a minute per jitted function to compile on the 2-core CPU, so every MJX
test shares two module-scope programs (a vmapped reset and a 40-step vmapped rollout of B = 4
worlds); the reward, layout, model and randomisation tests compile nothing heavy. Tolerances:
* stand: 1 s of zero actions (= the stand targets) from the home keyframe: the springs take the
  load (the pelvis sinks ~2.5 cm), then the height varies by less than 2 cm and the pelvis stays
  within 15 deg of upright (it pitches ~4 deg at once on the compliant hips, then starts to
  fall). PD at fixed targets cannot balance Cassie for long (the CPU physics study in
  docs/cassie.md measures the fall at ~2.7 s), so 1 s is the honest horizon;
* loop closure: every connect constraint within 5 mm (the CPU study settles at 0.7 mm; float32
  and the capped solver leave more room);
* the feet carry the weight: summed normal force within 10 % of m*g.
"""

import json
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import cassie
from envs.cassie import LAYOUT, RewardConfig, RewardInputs, reward_terms, swing_indicator

B = 4
STEPS = 40  # 1 s of policy steps
# The reference figures the MJCF was authored from live outside the repository (the team's
# shared material, next to the checkout); RME_JAX_CASSIE_FIGURES points elsewhere.
FIGURES = os.environ.get("RME_JAX_CASSIE_FIGURES", os.path.join(
    os.path.dirname(__file__), "..", "..", "shared", "reference", "cassie_figures.json"))


@pytest.fixture(scope="module")
def env():
    return envs.make("cassie")


@pytest.fixture(scope="module")
def rollout(env):
    """B worlds reset, then STEPS zero-action policy steps: (first states, per-step outputs, last)."""
    reset = jax.jit(jax.vmap(env.reset))
    zeros = jnp.zeros((B, env.action_size))

    @jax.jit
    def run(states):
        def body(s, _):
            s = jax.vmap(env.step)(s, zeros)
            d = s.pipeline_state
            return s, dict(z=d.qpos[:, 2], up=jax.vmap(_up_z)(d.qpos[:, 3:7]), reward=s.reward,
                           done=s.done, viol=jax.vmap(lambda x: _connect_violation(env, x))(d),
                           load=jax.vmap(env.foot_forces)(d).sum(-1))
        return jax.lax.scan(body, states, None, length=STEPS)

    first = reset(jax.random.split(jax.random.PRNGKey(0), B))
    last, trace = run(first)
    return first, jax.tree.map(np.asarray, trace), last


def _up_z(q):
    return 1 - 2 * (q[1] ** 2 + q[2] ** 2)


def _connect_violation(env, d):
    m = env.mjx_model
    p1 = d.xpos[m.eq_obj1id] + jnp.einsum("nij,nj->ni", d.xmat[m.eq_obj1id], m.eq_data[:, 0:3])
    p2 = d.xpos[m.eq_obj2id] + jnp.einsum("nij,nj->ni", d.xmat[m.eq_obj2id], m.eq_data[:, 3:6])
    return jnp.linalg.norm(p1 - p2, axis=-1).max()


# --- the MJCF against the figures (CPU MuJoCo, no compile) -----------------------------------
def test_model_matches_figures():
    if not os.path.isfile(FIGURES):
        pytest.skip(f"reference figures not found at {FIGURES} (set RME_JAX_CASSIE_FIGURES)")
    fig = json.load(open(FIGURES))
    m = mujoco.MjModel.from_xml_path(os.path.join(envs.base.XML_DIR, "cassie.xml"))
    assert (m.nq, m.nv, m.nu) == (fig["nq"], fig["nv"], fig["nu"])
    assert m.body_mass.sum() == pytest.approx(fig["total_mass_kg"], abs=1e-3)
    for b in fig["bodies"]:
        i = m.body(b["name"]).id
        np.testing.assert_allclose(m.body_pos[i], b["pos_in_parent"], atol=1e-6)
        q = np.asarray(b["quat_in_parent_wxyz"]) / np.linalg.norm(b["quat_in_parent_wxyz"])
        assert min(np.abs(m.body_quat[i] - q).max(), np.abs(m.body_quat[i] + q).max()) < 1e-5, b["name"]
        assert m.body_mass[i] == pytest.approx(b["mass_kg"])
        np.testing.assert_allclose(m.body_ipos[i], b["com_in_body"], atol=1e-6)
        np.testing.assert_allclose(m.body_inertia[i], b["principal_inertia"], atol=1e-6)
        for j in b["joints"]:
            if j["type"] == "free":
                continue
            jj = m.joint(j["name"])
            assert (jj.qposadr[0], jj.dofadr[0]) == (j["qpos_index"], j["qvel_index"])
            dof = jj.dofadr[0]
            assert m.dof_damping[dof] == pytest.approx(j["damping"])
            assert m.dof_armature[dof] == pytest.approx(j["armature"])
            assert m.jnt_stiffness[jj.id] == pytest.approx(j["stiffness"])
            assert bool(m.jnt_limited[jj.id]) == j["limited"]
            if j["limited"]:
                np.testing.assert_allclose(m.jnt_range[jj.id], j["range_rad"], atol=1e-6)
            if j["qpos0_rad"] is not None:
                assert m.qpos0[jj.qposadr[0]] == pytest.approx(j["qpos0_rad"], abs=1e-7)
    for a in fig["actuators"]:
        i = m.actuator(a["name"]).id
        assert m.actuator_trnid[i, 0] == m.joint(a["joint"]).id
        assert m.actuator_gear[i, 0] == a["gear"]
        np.testing.assert_allclose(m.actuator_ctrlrange[i], a["motor_torque_limit_Nm"])
        assert m.actuator_gear[i, 0] * m.actuator_ctrlrange[i, 1] == pytest.approx(a["joint_torque_limit_Nm"])
    assert m.neq == len(fig["loop_closures"]) == 4
    for lc in fig["loop_closures"]:
        i = [k for k in range(m.neq) if m.eq_obj1id[k] == m.body(lc["body1"]).id][0]
        assert m.eq_type[i] == mujoco.mjtEq.mjEQ_CONNECT and m.eq_obj2id[i] == m.body(lc["body2"]).id
        np.testing.assert_allclose(m.eq_data[i, 0:3], lc["anchor_in_body1"])


def test_model_structure():
    """What holds without the reference figures (so a clean clone checks it too): sizes, mass,
    the four loop closures, the torque limits' symmetry and the two foot contacts."""
    m = mujoco.MjModel.from_xml_path(os.path.join(envs.base.XML_DIR, "cassie.xml"))
    assert (m.nq, m.nv, m.nu) == (35, 32, 10)  # free base + 14 joints per leg, 5 motors per leg
    assert m.body_mass.sum() == pytest.approx(33.312, abs=1e-3)
    assert m.neq == 4 and (m.eq_type == mujoco.mjtEq.mjEQ_CONNECT).all()
    names = [m.actuator(i).name for i in range(m.nu)]
    for i, n in enumerate(names):  # left and right motors alike
        if n.startswith("left"):
            j = names.index("right" + n[len("left"):])
            assert m.actuator_gear[i, 0] == m.actuator_gear[j, 0]
            np.testing.assert_allclose(m.actuator_ctrlrange[i], m.actuator_ctrlrange[j])
    assert sum(n.startswith("left") for n in names) == 5
    # contacts: only explicit pairs, the two foot-floor pairs first (condim 3), then frictionless
    # leg-leg pairs between the lower legs
    assert (m.geom_contype == 0).all() and (m.geom_conaffinity == 0).all()
    pairs = [tuple(sorted(m.geom(g).name for g in p)) for p in zip(m.pair_geom1, m.pair_geom2)]
    assert pairs[:2] == [("floor", "left-foot"), ("floor", "right-foot")]
    assert set(pairs[2:]) == {("left-foot", "right-foot"), ("left-foot", "right-tarsus"),
                              ("left-tarsus", "right-foot"), ("left-tarsus", "right-tarsus"),
                              ("left-shin", "right-shin")}
    assert list(m.pair_dim) == [3, 3] + [1] * 5


def test_one_leg_carries_the_robot():
    """Single support (80 % of the gait cycle): on the gantry, with the left leg lifted and the right
    knee at full extension action, the right leg alone holds the pelvis up. Targets clipped to the
    joint ranges (the knee's upper limit is 0.12 rad above stand) left the knee folding to -1.75
    rad and the pelvis at 0.75 m."""
    from benchmarks import cassie_physics

    r = cassie_physics.single_support(1.0)
    assert r["pelvis_z_m"] > 1.0 and r["pelvis_z_min_m"] > 0.95, r
    assert r["right_knee_rad"] > -0.9 and r["left_foot_N"] < 1.0, r
    assert r["right_foot_N"] == pytest.approx(r["weight_N"], rel=0.05), r


def test_legs_do_not_pass_through_each_other():
    """Hip rolls and yaws driven inward (pelvis fixed high): without the leg-leg pairs the feet,
    tarsi and shins overlap by their full radii; with them no pair sinks in by more than 1 cm."""
    from benchmarks import cassie_physics

    free = cassie_physics.legs_cross(leg_contacts=False)
    assert min(free.values()) < -0.03, free  # the scenario does make the legs cross
    held = cassie_physics.legs_cross(leg_contacts=True)
    assert min(held.values()) > -0.01, held


def test_motor_torque_speed_law():
    """Agility's law: the full motor limit up to half the no-load speed, then linearly to zero,
    whichever way the torque acts (braking too)."""
    gear, limit, omega0 = np.full(10, 16.0), np.full(10, 12.2), np.full(10, 136.0)
    big = np.full(10, 100.0)  # a target error far beyond the limit, either sign
    for frac, expect in ((0.0, 1.0), (0.4, 1.0), (0.75, 0.5), (1.0, 0.0), (1.3, 0.0)):
        qd = np.full(10, frac * 136.0 / 16.0)  # joint speed giving motor speed frac * omega0
        for sign in (1.0, -1.0):
            tau = cassie.pd_torque(np, np.zeros(10), qd, sign * big + cassie.KD * qd / cassie.KP,
                                   gear, limit, omega0, speed_limit=True)
            np.testing.assert_allclose(np.abs(tau), expect * limit, atol=1e-9)
    unlimited = cassie.pd_torque(np, np.zeros(10), np.full(10, 8.5), big, gear, limit, omega0, False)
    np.testing.assert_allclose(unlimited, limit)


def test_loops_close_at_the_model_configuration():
    m = mujoco.MjModel.from_xml_path(os.path.join(envs.base.XML_DIR, "cassie.xml"))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert np.abs(d.efc_pos[d.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY]).max() < 1e-9


# --- registry and layout (no compile) --------------------------------------------------------
def test_registry_builds_cassie_with_the_paper_layout(env):
    assert isinstance(env, cassie.Cassie) and envs.layout("cassie") is LAYOUT
    assert env.observation_size == LAYOUT.obs_size == 39 and env.action_size == 10
    assert LAYOUT.droppable_names == ("left_shin", "left_tarsus", "right_shin", "right_tarsus")
    assert LAYOUT.num_modalities == 5 and env.dt == pytest.approx(0.025) and env.n_substeps == 10
    assert set(LAYOUT.sensor("left_shin").indices) == {27, 31}
    assert cassie.make_layout(("vx", "vy", "yaw_rate")).obs_size == 40
    assert cassie.make_layout(("vx",)).obs_size == 38
    with pytest.raises(ValueError, match=r"commands must be distinct entries of \('vx'"):
        envs.make("cassie", commands=("vx", "spin"))
    assert envs.default_config("cassie").episode_length == 400


# --- the env under MJX (two shared compiles) -------------------------------------------------
def test_reset_shapes_and_observation(env, rollout):
    first, _, _ = rollout
    obs, info, data = np.asarray(first.obs), first.info, first.pipeline_state
    assert obs.shape == (B, 39) and np.isfinite(obs).all()
    np.testing.assert_allclose(np.linalg.norm(obs[:, 0:4], axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(obs[:, 0:4], [[1, 0, 0, 0]] * B, atol=1e-3)  # level, yaw removed
    qpos = np.asarray(data.qpos)
    np.testing.assert_allclose(obs[:, 7:17], qpos[:, env.motor_qadr], atol=1e-6)  # no bias: nominal
    np.testing.assert_allclose(obs[:, 27:31], qpos[:, env.encoder_qadr], atol=1e-6)
    phase = np.asarray(info["phase"])
    np.testing.assert_allclose(obs[:, 35:37], np.c_[np.sin(2 * np.pi * phase), np.cos(2 * np.pi * phase)],
                               atol=1e-5)
    np.testing.assert_allclose(obs[:, 37:39], np.asarray(info["command"])[:, [0, 2]])


def test_stands_under_pd_for_one_second(env, rollout):
    first, trace, last = rollout
    z0, z = float(env.home_qpos[2]), trace["z"]
    assert (z < z0 + 0.005).all() and (z > z0 - 0.04).all()
    assert (z[10:].max(0) - z[10:].min(0)).max() < 0.02  # after the first 0.25 s
    assert trace["up"].min() > np.cos(np.radians(15))
    assert trace["done"].max() == 0.0
    assert trace["viol"].max() < 5e-3
    weight = env.mj_model.body_subtreemass[1] * 9.81
    np.testing.assert_allclose(trace["load"][-10:], weight, rtol=0.1)
    assert ((trace["reward"] >= 0) & (trace["reward"] <= 1)).all()
    for k in ("reward/frc_left", "reward/vx", "reward/torque", "vel_x"):
        assert k in last.metrics and np.isfinite(np.asarray(last.metrics[k])).all()
    assert (np.asarray(last.info["steps"]) == STEPS).all()


def test_a_low_or_tilted_pelvis_ends_the_episode_as_termination(env, rollout):
    first, _, _ = rollout
    d = jax.tree.map(lambda x: x[0], first.pipeline_state)
    assert float(env.fallen(d)) == 0.0
    low = d.replace(qpos=d.qpos.at[2].set(env.config.min_height - 0.05))
    assert float(env.fallen(low)) == 1.0
    for deg, want in ((env.config.max_tilt_deg - 5, 0.0), (env.config.max_tilt_deg + 5, 1.0)):
        half = np.radians(deg) / 2  # a rotation about the pelvis x axis, from upright
        tilted = d.replace(qpos=d.qpos.at[3:7].set(jnp.array([np.cos(half), np.sin(half), 0, 0])))
        assert float(env.fallen(tilted)) == want, deg
    # through step: a pelvis dropped below min_height ends the episode as a termination
    state = jax.tree.map(lambda x: x[:2], first)
    qpos = state.pipeline_state.qpos.at[0, 2].set(env.config.min_height - 0.2)
    state = state.replace(pipeline_state=state.pipeline_state.replace(qpos=qpos))
    out = jax.jit(jax.vmap(env.step))(state, jnp.zeros((2, env.action_size)))
    np.testing.assert_array_equal(np.asarray(out.done), [1.0, 0.0])
    np.testing.assert_array_equal(np.asarray(out.info["truncation"]), [0.0, 0.0])


def test_foot_forces_equal_mjx_contact_forces(env, rollout):
    from mujoco.mjx._src import support

    d = jax.tree.map(lambda x: x[0], rollout[2].pipeline_state)
    geoms = np.asarray(d._impl.contact.geom)
    feet = [env.mj_model.geom("left-foot").id, env.mj_model.geom("right-foot").id]
    per_foot = []
    for foot in feet:  # the foot's floor contacts, wherever MJX put them
        idx = [i for i, g in enumerate(geoms) if (g == [0, foot]).all()]
        assert len(idx) == 2, geoms
        per_foot.append(sum(float(support.contact_force(env.mjx_model, d, i)[0]) for i in idx))
    assert min(per_foot) > 50.0, per_foot  # both feet carry load at this point of the rollout
    np.testing.assert_allclose(np.asarray(env.foot_forces(d)), per_foot, rtol=1e-5)


# --- reward on hand-built inputs (no MJX) ------------------------------------------------------
def _inputs(**kw):
    base = dict(phase=0.2, foot_force=jnp.array([0.0, 300.0]), foot_speed=jnp.array([1.0, 0.0]),
                vel_heading=jnp.array([0.25, 0.0]), yaw_rate=0.0, command=jnp.array([0.25, 0.0, 0.0]),
                up_z=1.0, action=jnp.zeros(10), prev_action=jnp.zeros(10), torque_ratio=jnp.zeros(10))
    base.update(kw)
    return RewardInputs(**{k: jnp.asarray(v, jnp.float32) for k, v in base.items()})


def test_swing_indicator_by_hand():
    # swing is [0, 0.4) of the cycle, boundaries blurred by N(0, 0.03):
    # mid-swing 0.2 -> Phi(0.2/0.03) - Phi(-0.2/0.03) = 1 - 2.6e-11; mid-stance 0.7 -> ~0;
    # on a boundary (0.0 or 0.4) -> Phi(0) - Phi(-0.4/0.03) = 0.5
    s = np.asarray(swing_indicator(jnp.array([0.2, 0.7, 0.0, 0.4, 0.999]), 0.4, 0.03))
    np.testing.assert_allclose(s[:4], [1.0, 0.0, 0.5, 0.5], atol=1e-6)
    # 0.001 cycles before the swing starts: Phi(-0.001/0.03) = 0.4867 (wrapping around the cycle)
    assert s[4] == pytest.approx(0.4867, abs=1e-3)


def test_reward_terms_on_a_hand_built_walking_state():
    cfg = RewardConfig()
    # left mid-swing (phase 0.2), right mid-stance (0.7); left unloaded and moving 1 m/s, right
    # carrying 300 N and still; pelvis at the commanded 0.25 m/s, level; no action change or torque.
    t = {k: float(v) for k, v in reward_terms(_inputs(), cfg).items()}
    assert t["frc_left"] == pytest.approx(1.0, abs=1e-6)  # exp(-0) in swing
    assert t["frc_right"] == pytest.approx(1 - np.exp(-9.0), abs=1e-6)  # (300/100)^2 = 9
    assert t["spd_left"] == pytest.approx(1 - np.exp(-16.0), abs=1e-6)  # (1/0.25)^2 = 16
    assert t["spd_right"] == pytest.approx(1.0, abs=1e-6)
    for k in ("vx", "vy", "yaw_rate", "orientation", "action_rate", "torque"):
        assert t[k] == pytest.approx(1.0, abs=1e-6)
    assert t["reward"] == pytest.approx(sum(w * t[k] for w, k in zip(cfg.weights, cassie.TERMS)), abs=1e-6)
    assert t["reward"] == pytest.approx(1.0, abs=1e-3)

    # the same legs swapped: force in swing and speed in stance are what the gait punishes
    bad = {k: float(v) for k, v in reward_terms(
        _inputs(foot_force=jnp.array([300.0, 0.0]), foot_speed=jnp.array([0.0, 1.0])), cfg).items()}
    assert bad["frc_left"] == pytest.approx(np.exp(-9.0), abs=1e-6)
    assert bad["frc_right"] == pytest.approx(0.0, abs=1e-6)
    assert bad["spd_left"] == pytest.approx(0.0, abs=1e-6)
    assert bad["spd_right"] == pytest.approx(np.exp(-16.0), abs=1e-6)

    # tracking and posture, each at one scale of error: exp(-1)
    one = {k: float(v) for k, v in reward_terms(_inputs(
        vel_heading=jnp.array([0.5, -0.25]), yaw_rate=0.25, up_z=1 - cfg.tilt_scale,
        action=jnp.full(10, np.sqrt(cfg.action_rate_scale)),
        torque_ratio=jnp.full(10, np.sqrt(cfg.torque_scale))), cfg).items()}
    for k in ("vx", "vy", "yaw_rate", "orientation", "action_rate", "torque"):
        assert one[k] == pytest.approx(np.exp(-1.0), rel=1e-5), k


def test_reward_ranks_walking_above_marching_above_standing():
    """On idealised inputs under training commands: walking on command earns clearly more than
    marching in place, which earns more than standing (so the periodic terms and the tracking
    terms both pull towards the gait; a return alone cannot tell marching from walking)."""
    from benchmarks.cassie_reward_ideal import ideal_returns

    r = ideal_returns(samples=4000)
    assert r["walk"]["reward"] - r["march"]["reward"] > 0.1, r
    assert r["march"]["reward"] - r["stand"]["reward"] > 0.05, r
    assert r["walk"]["vx"] > 0.99 and r["stand"]["vx"] < 0.5, r


def test_reward_terms_stay_in_unit_interval():
    key = jax.random.PRNGKey(3)
    ks = jax.random.split(key, 8)
    n = 256
    x = RewardInputs(
        phase=jax.random.uniform(ks[0], (n,)),
        foot_force=jax.random.uniform(ks[1], (n, 2), maxval=2000.0),
        foot_speed=jax.random.uniform(ks[2], (n, 2), maxval=5.0),
        vel_heading=jax.random.normal(ks[3], (n, 2)), yaw_rate=jax.random.normal(ks[4], (n,)),
        command=jax.random.normal(ks[5], (n, 3)),
        up_z=jax.random.uniform(ks[6], (n,), minval=-1.0, maxval=1.0),
        action=jax.random.uniform(ks[7], (n, 10), minval=-1, maxval=1), prev_action=jnp.zeros((n, 10)),
        torque_ratio=jax.random.uniform(ks[0], (n, 10), minval=-1, maxval=1))
    terms = jax.vmap(lambda i: reward_terms(i, RewardConfig()))(x)
    for k, v in terms.items():
        v = np.asarray(v)
        assert ((v >= 0) & (v <= 1)).all(), k
    with pytest.raises(ValueError, match="reward weights must be 10 numbers summing to 1"):
        RewardConfig(weights=(0.5,) * 10)


# --- randomisation (no MJX step) -------------------------------------------------------------
def test_randomize_is_a_pure_function_of_the_key(env):
    m = env.mjx_model
    rnd = jax.jit(cassie.randomize)
    a, b, c = rnd(m, jax.random.PRNGKey(1)), rnd(m, jax.random.PRNGKey(1)), rnd(m, jax.random.PRNGKey(2))
    fields = ("body_mass", "body_inertia", "dof_damping", "pair_friction")
    for f in fields:
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
        assert not np.allclose(np.asarray(getattr(a, f)), np.asarray(getattr(c, f))), f
    scale = np.asarray(a.body_mass[1:]) / env.mj_model.body_mass[1:]
    assert (scale >= 0.8 - 1e-6).all() and (scale <= 1.2 + 1e-6).all()
    np.testing.assert_allclose(np.asarray(a.dof_damping[:6]), 0.0)  # the free joint stays undamped
    models, in_axes = cassie.randomized_models(m, jax.random.split(jax.random.PRNGKey(0), 3))
    assert models.body_mass.shape == (3, m.nbody) and jax.tree.leaves(in_axes) == [0, 0, 0, 0]
    total = jax.vmap(lambda mm: mm.body_mass.sum(), in_axes=(in_axes,))(models)
    np.testing.assert_allclose(np.asarray(total), np.asarray(models.body_mass).sum(-1), rtol=1e-6)


def test_the_encoder_bias_can_be_put_on_the_motor_or_the_joint_encoders_alone():
    key, n_motor = jax.random.PRNGKey(3), len(cassie.MOTOR_JOINTS)
    bias = {b: np.asarray(cassie.sample_dynamics(key, 5, 8, cassie.RandomizationConfig(biased_encoders=b))
                          ["encoder_bias"]) for b in cassie.BIASED_ENCODERS}
    assert bias["all"].shape == (n_motor + len(cassie.ENCODER_JOINTS),) and (bias["all"] != 0).all()
    np.testing.assert_array_equal(bias["motors"], np.r_[bias["all"][:n_motor], np.zeros(4)])
    np.testing.assert_array_equal(bias["joints"], np.r_[np.zeros(n_motor), bias["all"][n_motor:]])
    with pytest.raises(ValueError, match="biased_encoders must be one of"):
        envs.parse_env_sets("cassie", ["randomization.biased_encoders=imu"])


def test_stage_overrides_and_push_schedule():
    assert cassie.stage_overrides(2) == dict(randomize=True, push_force=30.0)
    env2 = envs.make("cassie", **cassie.stage_overrides(2), push_prob=1.0)
    info = dict(push_left=jnp.zeros((), jnp.int32), push_force=jnp.zeros(3), pushes=jnp.ones(()))
    forces, lefts = [], []
    for t in range(10):  # a push of 0.2 s = 8 policy steps, then a new one starts
        f, left = env2._push(info, jax.random.PRNGKey(t), jax.random.PRNGKey(100 + t))
        forces.append(float(jnp.linalg.norm(f)))
        lefts.append(int(left))
        info = dict(info, push_left=left, push_force=jnp.where(left > 0, f, 0.0))
    np.testing.assert_allclose(forces, 30.0, rtol=1e-5)
    assert lefts == [7, 6, 5, 4, 3, 2, 1, 0, 7, 6]


# --- commandability (one compile) --------------------------------------------------------------
def test_the_turn_test_needs_an_observed_yaw_rate_command(env):
    from envs.cassie_eval import make_commandability, unobserved_command

    def policy(params, obs, mask, carry, reset, key):
        return jnp.zeros((1, 10)), carry

    assert unobserved_command(env, "turn") is None and unobserved_command(env, "forward") is None
    vx_only = envs.make("cassie", commands=("vx",))
    assert vx_only.observation_size == 38
    assert unobserved_command(vx_only, "forward") is None
    with pytest.raises(ValueError, match="yaw_rate, which this env does not observe"):
        make_commandability(vx_only, policy, "turn")
    make_commandability(vx_only, policy, "forward")  # builds (nothing is compiled here)


def test_commandability_times_a_scripted_robot_from_any_start_heading():
    """A kinematic stand-in that moves exactly as commanded: the tests time it from its own start
    yaw (progress along its initial heading; turning counted from its initial yaw)."""
    from brax.envs.base import State
    from flax import struct

    from envs.cassie_eval import make_commandability

    @struct.dataclass
    class Pose:
        qpos: jax.Array
        site_xpos: jax.Array
        t: jax.Array

    class Scripted:
        dt, foot_sites = 0.025, np.array([0, 1])

        def __init__(self, speed, yaw_rate, yaw0):
            self.speed, self.yaw_rate, self.yaw0 = speed, yaw_rate, yaw0

        def pose(self, t):
            yaw = self.yaw0 + self.yaw_rate * t
            xy = self.speed * t * jnp.array([np.cos(self.yaw0), np.sin(self.yaw0)])
            qpos = jnp.concatenate([xy, jnp.array([1.0, jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])])
            feet = jnp.stack([jnp.append(xy, 0.0) + jnp.array([0.0, d, 0.0]) for d in (0.1, -0.1)])
            return Pose(qpos, feet, t)

        def eval_reset(self, key, command):
            return State(self.pose(jnp.zeros(())), jnp.zeros(39), jnp.zeros(()), jnp.zeros(()), {},
                         {"nan": jnp.zeros(())})

        def step(self, state, action):
            return state.replace(pipeline_state=self.pose(state.pipeline_state.t + self.dt))

        def fallen(self, pose):
            return jnp.zeros(())

    def still(params, obs, mask, carry, reset, key):
        return jnp.zeros((1, 10)), carry

    def trial(robot, test):
        out = jax.jit(make_commandability(robot, still, test))(None, jnp.ones(4), jax.random.PRNGKey(0))
        return {k: float(v) for k, v in out.items()}

    for yaw0 in (0.0, 1.0, 3.0):  # 3.0 rad: the yaw wraps past pi early in the turn
        fwd = trial(Scripted(0.25, 0.0, yaw0), "forward")
        assert fwd["success"] and abs(fwd["time_s"] - 9.725) < 1e-3, (yaw0, fwd)
        turn = trial(Scripted(0.0, np.radians(15.0), yaw0), "turn")
        assert turn["success"] and abs(turn["time_s"] - 24.025) < 1e-3, (yaw0, turn)
    backwards = trial(Scripted(-0.25, 0.0, 1.0), "forward")
    assert not backwards["success"] and backwards["progress"] < -2.4


def test_commandability_runs_vmapped_over_masks(env):
    from envs.cassie_eval import make_commandability

    def zero_policy(params, obs, mask, carry, reset, key):
        assert obs.shape == (1, env.observation_size) and mask.shape == (1, LAYOUT.num_droppable)
        return jnp.zeros((1, env.action_size)) + params, carry

    run = make_commandability(env, zero_policy, "forward", max_seconds=0.5)
    masks = jnp.array([[1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 0.0, 0.0]])
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    out = jax.jit(jax.vmap(run, in_axes=(None, 0, 0)))(jnp.zeros(()), masks, keys)
    out = {k: np.asarray(v) for k, v in out.items()}
    assert out["time_s"].shape == (2,)
    # standing still for 0.5 s: no fall, nowhere near 2.43 m, so not completed
    np.testing.assert_allclose(out["time_s"], 0.5)
    assert not out["success"].any() and not out["fell"].any() and not out["completed"].any()
    assert (np.abs(out["progress"]) < 0.1).all() and (out["max_drift_m"] < 0.05).all()


def test_a_perturbed_eval_reset_differs_per_key_and_a_fixed_one_does_not(env):
    """Commandability trials (``--command-trials perturbed``): each start draws its gait phase,
    pelvis velocity noise and (where the env randomises) dynamics from its key; the fixed start
    is the same keyframe whatever the key. Both hold their command and never push."""
    cmd = jnp.array([0.0, 0.0, 0.26])
    k1, k2 = jax.random.split(jax.random.PRNGKey(5))
    fixed = [env.eval_reset(k, cmd) for k in (k1, k2)]
    for s in fixed:
        assert float(s.info["phase"]) == 0.0 and not np.any(np.asarray(s.pipeline_state.qvel))
    np.testing.assert_array_equal(np.asarray(fixed[0].obs), np.asarray(fixed[1].obs))
    pert = [env.eval_reset(k, cmd, perturb=True) for k in (k1, k2)]
    phases = [float(s.info["phase"]) for s in pert]
    assert phases[0] != phases[1] and all(0.0 <= p < 1.0 for p in phases)
    for s in pert:
        v = np.asarray(s.pipeline_state.qvel[:6])
        assert np.any(v != 0) and np.all(np.abs(v) <= env.config.init_vel_noise)
        assert not np.any(np.asarray(s.pipeline_state.qvel[6:]))
        assert float(s.info["command_fixed"]) == 1.0 and float(s.info["pushes"]) == 0.0
        np.testing.assert_array_equal(np.asarray(s.info["command"]), np.asarray(cmd))
        np.testing.assert_array_equal(np.asarray(s.info["mass_scale"]), 1.0)  # env not randomised
    assert not np.allclose(np.asarray(pert[0].obs), np.asarray(pert[1].obs))
    randomised = envs.make("cassie", randomize=True)
    masses = np.asarray(randomised.eval_reset(k1, cmd, perturb=True).info["mass_scale"])
    assert np.any(masses != 1.0) and np.all((masses >= 0.8) & (masses <= 1.2))
    np.testing.assert_array_equal(np.asarray(randomised.eval_reset(k1, cmd).info["mass_scale"]), 1.0)
