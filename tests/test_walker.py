"""The MJX walker against dm_control's walker (the oracle), plus the env contract.

Tolerances, and why:
* identical states -> observation and reward to 1e-5 (float32 kinematics of the same model);
* identical start and actions -> the first 10 control steps (0.25 s: the walker falls from its
  random pose, contacts begin) stay within 1e-3 of the float64 reference. Later, contact
  impacts amplify float32 rounding chaotically (seen: errors of O(1) after ~50 steps under random
  actions, for MuJoCo's own solver settings too), so long trajectories are compared through
  their return statistics instead: mean returns over 16 random-action episodes of 200 steps
  agree within 4 standard errors.
"""

import dataclasses
import os
import numpy as np
import pytest
import jax
import jax.numpy as jnp

import envs
from envs.walker import LAYOUT, PHYSICS_PRESETS, TASKS
from rme_jax.sensors import UnknownNameError

try:  # the oracle; the test extra installs it. Without it only the oracle tests are skipped
    from dm_control import suite
    from dm_control.utils import rewards as dm_rewards
except ImportError:
    if os.environ.get("CI"):  # CI installs the test extra: a missing oracle is an error there
        raise
    suite = dm_rewards = None
oracle = pytest.mark.skipif(suite is None, reason="dm_control (the oracle) is not installed")

B = 4


def _dm_obs(ts):
    return np.concatenate([np.ravel(ts.observation[k]) for k in ("orientations", "height", "velocity")])


def _fns(env):
    return {"reset": jax.jit(jax.vmap(env.reset)), "step": jax.jit(jax.vmap(env.step)),
            "sense": jax.jit(jax.vmap(lambda d: (env.observe(env._sense(d)),
                                                 env.reward_terms(env._sense(d)))))}


@pytest.fixture(scope="module")
def env():
    """MuJoCo's own solver settings, as dm_control runs the walker."""
    return envs.make("walker-walk", physics=PHYSICS_PRESETS["reference"])


@pytest.fixture(scope="module")
def fns(env):
    return _fns(env)


@pytest.fixture(scope="module")
def fast():
    """The capped-solver walker with all 14 floor contacts and its compiled functions."""
    env = envs.make("walker-walk", physics=PHYSICS_PRESETS["fast"])
    return env, _fns(env)


def _put_states(env, fns, qpos, qvel):
    state = fns["reset"](jax.random.split(jax.random.PRNGKey(0), len(qpos)))
    data = state.pipeline_state.replace(qpos=jnp.asarray(qpos, jnp.float32),
                                        qvel=jnp.asarray(qvel, jnp.float32))
    obs, terms = fns["sense"](data)
    return state.replace(pipeline_state=data, obs=obs), obs, terms


def _dm_states(n, steps, seed=0):
    """States visited by dm_control's walker under random actions (contacts included)."""
    ref = suite.load("walker", "walk", task_kwargs={"random": seed})
    rng = np.random.RandomState(seed)
    out = []
    ts = ref.reset()
    for i in range(n * steps):
        ts = ref.step(rng.uniform(-1, 1, 6))
        if i % steps == steps - 1:
            out.append((ref.physics.data.qpos.copy(), ref.physics.data.qvel.copy(),
                        _dm_obs(ts), ref.physics.horizontal_velocity(), ref.physics.torso_height(),
                        ref.physics.torso_upright()))
    return out


@oracle
def test_model_matches_reference_figures(env):
    ref = suite.load("walker", "walk").physics.model
    m = env.mj_model
    np.testing.assert_allclose(m.body_mass, ref.body_mass, rtol=1e-6)
    np.testing.assert_allclose(m.jnt_range, ref.jnt_range, rtol=1e-6)
    np.testing.assert_allclose(m.actuator_gear[:, 0], ref.actuator_gear[:, 0])
    assert m.opt.timestep == ref.opt.timestep and env.control_dt == pytest.approx(0.025)


@oracle
@pytest.mark.parametrize("task", list(TASKS))
def test_obs_and_reward_equal_dm_control_on_identical_states(env, fns, task):
    states = _dm_states(B, 25, seed=1)
    state, obs, _ = _put_states(env, fns, [s[0] for s in states], [s[1] for s in states])
    np.testing.assert_allclose(np.asarray(obs), np.stack([s[2] for s in states]), atol=1e-5)
    sensed = jax.vmap(env._sense)(state.pipeline_state)
    got = jax.vmap(envs.make(f"walker-{task}").reward_terms)(sensed)["reward"]
    speed, direction = TASKS[task]
    for i, (_, _, _, vx, height, upright) in enumerate(states):
        # dm_control's own reward formula on its own physics quantities (mirrored for backwards)
        standing = dm_rewards.tolerance(height, bounds=(1.2, float("inf")), margin=0.6)
        stand = (3 * standing + (1 + upright) / 2) / 4
        move = dm_rewards.tolerance(direction * vx, bounds=(speed, float("inf")), margin=speed / 2,
                                    value_at_margin=0.5, sigmoid="linear")
        assert float(got[i]) == pytest.approx(stand * (5 * move + 1) / 6, abs=1e-5)


@oracle
def test_dm_control_walk_reward_matches_on_identical_states(env, fns):
    ref = suite.load("walker", "walk", task_kwargs={"random": 2})
    states = _dm_states(B, 30, seed=2)
    _, _, terms = _put_states(env, fns, [s[0] for s in states], [s[1] for s in states])
    for i, s in enumerate(states):
        with ref.physics.reset_context():
            ref.physics.data.qpos[:] = s[0]
            ref.physics.data.qvel[:] = s[1]
        assert float(terms["reward"][i]) == pytest.approx(ref.task.get_reward(ref.physics), abs=1e-5)


@oracle
def test_trajectories_match_dm_control_from_identical_starts(env, fns):
    refs = [suite.load("walker", "walk", task_kwargs={"random": 10 + i}) for i in range(B)]
    starts = [r.reset() for r in refs]
    state, obs, _ = _put_states(env, fns, [r.physics.data.qpos.copy() for r in refs],
                                [r.physics.data.qvel.copy() for r in refs])
    np.testing.assert_allclose(np.asarray(obs), np.stack([_dm_obs(t) for t in starts]), atol=1e-5)
    rng = np.random.RandomState(0)
    for t in range(10):
        a = rng.uniform(-1, 1, (B, 6)).astype(np.float32)
        ts = [r.step(a[i]) for i, r in enumerate(refs)]
        state = fns["step"](state, jnp.asarray(a))
        np.testing.assert_allclose(np.asarray(state.obs), np.stack([_dm_obs(x) for x in ts]), atol=1e-3)
        np.testing.assert_allclose(np.asarray(state.reward), [x.reward for x in ts], atol=1e-4)


@pytest.fixture(scope="module")
def fast4():
    """The default walker: capped solver and Playground's contact limit (4 of 14 floor contacts)."""
    env = envs.make("walker-walk")
    assert env.config.physics == PHYSICS_PRESETS["fast4"]
    return env, _fns(env)


def test_contact_limit_reaches_the_solver(fast, fast4):
    from mujoco.mjx._src.collision_driver import make_condim

    assert len(make_condim(fast[0].mj_model)) == 14  # 7 capsules x 2 floor contacts
    assert len(make_condim(fast4[0].mj_model)) == 4
    state = fast4[1]["reset"](jax.random.split(jax.random.PRNGKey(0), B))
    state = fast4[1]["step"](state, jnp.zeros((B, 6)))
    assert state.pipeline_state._impl.contact.dist.shape == (B, 4)
    with pytest.raises(ValueError, match="max_contact_points must be >= 1"):
        envs.make("walker-walk", physics=dataclasses.replace(PHYSICS_PRESETS["fast4"], max_contact_points=0))


@oracle
@pytest.mark.parametrize("physics", ["reference", "fast", "fast4"])
def test_return_statistics_match_dm_control(request, physics):
    env, fns = (request.getfixturevalue("env"), request.getfixturevalue("fns")) \
        if physics == "reference" else request.getfixturevalue(physics)
    n, steps = 16, 200
    rng = np.random.RandomState(1)
    actions = rng.uniform(-1, 1, (steps, n, 6)).astype(np.float32)
    ref_returns = []
    starts = []
    for i in range(n):
        r = suite.load("walker", "walk", task_kwargs={"random": 100 + i})
        r.reset()
        starts.append((r.physics.data.qpos.copy(), r.physics.data.qvel.copy()))
        ref_returns.append(sum(r.step(actions[t, i]).reward for t in range(steps)))
    mjx_returns = np.zeros(n)
    for j in range(0, n, B):
        state, _, _ = _put_states(env, fns, [s[0] for s in starts[j:j + B]], [s[1] for s in starts[j:j + B]])
        for t in range(steps):
            state = fns["step"](state, jnp.asarray(actions[t, j:j + B]))
            mjx_returns[j:j + B] += np.asarray(state.reward)
    se = np.sqrt(np.var(ref_returns) / n + np.var(mjx_returns) / n)
    assert abs(np.mean(ref_returns) - np.mean(mjx_returns)) < 4 * se + 1e-6, (np.mean(ref_returns), np.mean(mjx_returns))


def test_reset_distribution(env, fns):
    state = fns["reset"](jax.random.split(jax.random.PRNGKey(7), B))
    q = np.asarray(state.pipeline_state.qpos)
    assert np.all(q[:, :2] == 0.0)  # rootz, rootx not randomised
    assert np.all(np.abs(q[:, 2]) <= np.pi) and np.std(q[:, 2]) > 0.1
    lo, hi = env.mj_model.jnt_range[3:, 0], env.mj_model.jnt_range[3:, 1]
    assert np.all((q[:, 3:] >= lo) & (q[:, 3:] <= hi))
    again = fns["reset"](jax.random.split(jax.random.PRNGKey(7), B))
    np.testing.assert_array_equal(q, np.asarray(again.pipeline_state.qpos))
    assert state.obs.shape == (B, LAYOUT.obs_size) == (B, env.observation_size)


def test_step_runs_finite_and_limits_time(fast):
    env, fns = fast
    state = fns["reset"](jax.random.split(jax.random.PRNGKey(0), B))
    state = state.replace(info=dict(state.info, t=state.info["t"] + env.config.episode_length - 3))
    for t in range(3):
        state = fns["step"](state, jnp.zeros((B, 6)))
        assert np.isfinite(np.asarray(state.obs)).all()
        assert float(state.done.max()) == (1.0 if t == 2 else 0.0)
    np.testing.assert_array_equal(state.info["truncation"], np.ones(B))


@pytest.mark.parametrize("where,bad_value", [("qvel", np.nan), ("qvel", 1e12),  # beyond mjMAXVAL
                                              ("action", np.nan)])  # a diverged policy's output
def test_simulator_nan_ends_the_episode_safely(fast, where, bad_value):
    env, fns = fast
    state = fns["reset"](jax.random.split(jax.random.PRNGKey(0), B))
    action = jnp.zeros((B, 6))
    if where == "qvel":
        bad = state.pipeline_state.qvel.at[1, 4].set(bad_value)
        state = state.replace(pipeline_state=state.pipeline_state.replace(qvel=bad))
    else:
        action = action.at[1, 2].set(bad_value)
    nxt = fns["step"](state, action)
    assert np.isfinite(np.asarray(nxt.obs)).all() and np.isfinite(np.asarray(nxt.reward)).all()
    np.testing.assert_array_equal(nxt.info["nan"], [0, 1, 0, 0])
    np.testing.assert_array_equal(nxt.done, [0, 1, 0, 0])
    assert float(nxt.reward[1]) == 0.0 and float(nxt.info["truncation"][1]) == 0.0


def test_registry_errors_list_valid_names():
    with pytest.raises(UnknownNameError) as e:
        envs.make("walker-fly")
    assert "walker-walk" in str(e.value) and "cassie" in str(e.value)
    with pytest.raises(ValueError, match="valid"):
        envs.make("walker-walk", episode_lenght=5)
    cfg = envs.default_config("walker-run")
    assert cfg.task == "run" and cfg.episode_length == 1000
    assert envs.layout("walker-run") is LAYOUT


def test_reset_without_a_full_forward_gives_the_same_episode(fast):
    """Reset computes kinematics and sensors only; an episode from it is the episode from a
    reset that ran the whole mjx.forward (same observation, same trajectory bit for bit)."""
    from mujoco import mjx

    env, fns = fast
    keys = jax.random.split(jax.random.PRNGKey(3), B)
    state = fns["reset"](keys)
    full = jax.jit(jax.vmap(lambda d: mjx.forward(env.mjx_model, d)))(state.pipeline_state)
    other = state.replace(pipeline_state=full, obs=jax.vmap(env.observe)(full))
    np.testing.assert_allclose(np.asarray(other.obs), np.asarray(state.obs), atol=1e-6)
    actions = jax.random.uniform(jax.random.PRNGKey(4), (5, B, 6), minval=-1.0, maxval=1.0)
    for a in actions:
        state, other = fns["step"](state, a), fns["step"](other, a)
        np.testing.assert_array_equal(np.asarray(state.obs), np.asarray(other.obs))
        np.testing.assert_array_equal(np.asarray(state.reward), np.asarray(other.reward))
    assert np.abs(np.asarray(state.pipeline_state.qvel)).max() > 0.1  # the walker did move


def test_brax_training_wrappers_see_whole_episodes():
    """brax's own trainers wrap the env (EpisodeWrapper + AutoResetWrapper); its auto-reset
    restores pipeline state and observation only. The env made for it leaves the time limit to
    brax, so every episode runs its full length; the env's own limit would truncate every step
    after the first episode (what the brax baseline runs before 2026-12-16 trained on)."""
    from brax.envs.wrappers.training import wrap

    def done_steps(env):
        wrapped = wrap(env, episode_length=4, action_repeat=1)
        state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
        step = jax.jit(wrapped.step)
        out = []
        for t in range(10):
            state = step(state, jnp.zeros((2, 6)))
            out.append(int(state.done[0]))
        return out

    assert done_steps(envs.make_for_brax_training("walker-walk")) == [0, 0, 0, 1, 0, 0, 0, 1, 0, 0]
    assert done_steps(envs.make("walker-walk", episode_length=4)) == [0, 0, 0, 1, 1, 1, 1, 1, 1, 1]
    with pytest.raises(ValueError, match="give the episode length to brax"):
        envs.make_for_brax_training("walker-walk", episode_length=4)
