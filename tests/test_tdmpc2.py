"""TD-MPC2: math by hand, MPPI on a known optimum, replay invariants, the compiled loop.

Compilation dominates on the CPU (a training chunk takes 30-60 s to compile on two cores), so the
probe-env trainer (RME encoder, MPPI acting) is built once (module fixture) and shared by the
learning, determinism and resume tests. The walker run compiles the MJX walker once and acts with
the policy prior (MPPI in the loop is the probe's).
"""

from __future__ import annotations

import dataclasses
import math as pymath
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State

import envs
from envs.base import nan_guard
from rme_jax.checkpoint import Checkpointer
from rme_jax.encoder import EncoderConfig
from rme_jax.evaluation import make_evaluator
from rme_jax.sensors import Sensor, SensorLayout
from rme_jax.tdmpc2 import Config, buffer, make_train, math, mppi, preset
from rme_jax.tdmpc2.world_model import WorldModel, init_params


# --- a probe env: a point on [-1, 1] that must reach a goal ----------------------------------
@dataclasses.dataclass(frozen=True)
class ProbeConfig:
    episode_length: int = 20
    action_repeat: int = 1


class PointMass:
    """x' = clip(x + 0.25 a), reward 1 - |x' - g|; obs [x, g], both sensors can fail.

    Standing still earns 20 (1 - E|x0 - g|) ~ 10 per episode; heading straight for the goal
    earns about 19 (the mean gap of 0.64 closes in ~3 steps).
    """

    layout = SensorLayout((Sensor("position", (0,)), Sensor("goal", (1,))), 2)
    observation_size = 2
    action_size = 1

    def __init__(self, config=ProbeConfig()):
        self.config = config

    def reset(self, key):
        kx, kg = jax.random.split(key)
        obs = jnp.stack([jax.random.uniform(kx, (), minval=-1.0, maxval=1.0),
                         jax.random.uniform(kg, (), minval=-0.8, maxval=0.8)])
        info = {"t": jnp.zeros((), jnp.int32), "truncation": jnp.zeros(()), "nan": jnp.zeros(())}
        return State(obs, obs, jnp.zeros(()), jnp.zeros(()), {}, info)

    def step(self, state, action):
        x, g = state.pipeline_state
        x = jnp.clip(x + 0.25 * jnp.clip(action[0], -1.0, 1.0), -1.0, 1.0)
        t = state.info["t"] + 1
        done = (t >= self.config.episode_length).astype(jnp.float32)
        obs = jnp.stack([x, g])
        info = {"t": t, "truncation": done, "nan": jnp.zeros(())}
        return state.replace(pipeline_state=obs, obs=obs, reward=1.0 - jnp.abs(x - g), done=done,
                             info=info)


TINY = dict(latent_dim=16, mlp_dim=32, num_q=2, iterations=2, num_samples=64, num_elites=8,
            num_pi_trajs=4, batch_size=64, unroll=False,
            encoder=EncoderConfig(kind="rme", d_model=16, num_heads=2, ff_dim=16, hidden=(32,)))


def probe_config(**kw):
    base = dict(action_repeat=1, episode_length=20, num_envs=4, total_env_steps=1600,
                seed_steps=200, updates_per_iteration=4, pretrain_updates=200,
                chunk_iterations=50, buffer_size=1600, dropout=True, act_dropout=True,
                dropout_p=0.0, **TINY)
    return Config(**{**base, **kw})


class Compiled(NamedTuple):
    trainer: Any
    init: Any  # jitted trainer.init
    chunk: Any  # jitted trainer.run_chunk (donates its input)


def compiled(trainer) -> Compiled:
    return Compiled(trainer, jax.jit(trainer.init), jax.jit(trainer.run_chunk, donate_argnums=0))


@pytest.fixture(scope="module")
def probe():
    return compiled(make_train(probe_config(), PointMass()))


# --- math, by hand ---------------------------------------------------------------------------
def test_symlog_symexp():
    # symlog(e - 1) = log(1 + e - 1) = 1; symlog(-(e^2 - 1)) = -2; symexp inverts.
    np.testing.assert_allclose(math.symlog(jnp.array([pymath.e - 1, -(pymath.e ** 2 - 1), 0.0])),
                               [1.0, -2.0, 0.0], rtol=1e-6)
    x = jnp.array([-123.4, -1.0, 0.0, 0.5, 42.0])
    np.testing.assert_allclose(math.symexp(math.symlog(x)), x, rtol=1e-5)


def test_two_hot_by_hand():
    # 101 bins over [-10, 10]: bin size 0.2, centre of bin i = -10 + 0.2 i.
    # symlog(x) = 0.33 -> position (0.33 + 10) / 0.2 = 51.65: bin 51 (centre 0.2) gets 0.35,
    # bin 52 (centre 0.4) gets 0.65, and 0.35 * 0.2 + 0.65 * 0.4 = 0.33.
    enc = math.two_hot(jnp.array(pymath.exp(0.33) - 1.0))
    assert enc.shape == (101,)
    np.testing.assert_allclose(enc[51], 0.35, atol=1e-5)
    np.testing.assert_allclose(enc[52], 0.65, atol=1e-5)
    np.testing.assert_allclose(enc.sum(), 1.0, atol=1e-6)
    # x = 0 -> position 50 exactly: all mass on the middle bin.
    np.testing.assert_allclose(math.two_hot(jnp.array(0.0))[50], 1.0, atol=1e-6)
    # x = 1e6 -> symlog 13.8, clipped to vmax = 10 -> position 100: all mass on the last bin.
    np.testing.assert_allclose(math.two_hot(jnp.array(1e6))[100], 1.0, atol=1e-6)
    # Leading dims are kept.
    assert math.two_hot(jnp.zeros((3, 4))).shape == (3, 4, 101)


def test_two_hot_inv_and_soft_ce_by_hand():
    # Logits 0 everywhere except ln 50 at bins 52 and 53 (centres 0.4, 0.6): softmax = 50/199 at
    # each of them and 1/199 at the 99 others (99 + 2 * 50 = 199). The 101 centres sum to 0, so
    # the 99 others sum to -(0.4 + 0.6) = -1 and E[centre] = (50 * 0.4 + 50 * 0.6 - 1) / 199
    # = 49/199; the prediction is symexp(49/199) = exp(49/199) - 1.
    logits = jnp.zeros(101).at[52].set(pymath.log(50)).at[53].set(pymath.log(50))
    np.testing.assert_allclose(math.two_hot_inv(logits), pymath.expm1(49 / 199), rtol=1e-5)
    # Target symlog 0.5 -> position 52.5: half on bin 52, half on bin 53, so
    # CE = -(0.5 ln(50/199) + 0.5 ln(50/199)) = ln(199/50) = 1.38130.
    target = jnp.array(pymath.exp(0.5) - 1.0)
    np.testing.assert_allclose(math.soft_ce(logits, target), pymath.log(199 / 50), rtol=1e-5)
    # Uniform logits: CE = ln 101 whatever the target.
    np.testing.assert_allclose(math.soft_ce(jnp.zeros(101), jnp.array(3.0)), pymath.log(101),
                               rtol=1e-6)


def test_simnorm_squash_and_scale_by_hand():
    # Group [ln 7, 0 x 7]: softmax = 7/14 = 0.5 for the first entry, 1/14 for the others.
    x = jnp.zeros(16).at[0].set(pymath.log(7))
    out = math.simnorm(x, 8)
    np.testing.assert_allclose(out[:8], [0.5] + [1 / 14] * 7, rtol=1e-6)
    np.testing.assert_allclose(out[8:], [1 / 8] * 8, rtol=1e-6)
    # log-std squash: -10 + 0.5 * 12 * (tanh(0) + 1) = -4; saturates at the bounds.
    np.testing.assert_allclose(math.squash_log_std(jnp.array([0.0, 50.0, -50.0])), [-4, 2, -10])
    # N(0 | 0, 1) in two dims: 2 * -log(sqrt(2 pi)) = -1.837877.
    np.testing.assert_allclose(math.gaussian_logprob(jnp.zeros(2), jnp.zeros(2)), -1.837877,
                               rtol=1e-6)
    # Values 0..100: P5 = 5, P95 = 95, range 90; EMA from 1 at tau 0.01 -> 1 + 0.01 * 89 = 1.89.
    np.testing.assert_allclose(math.update_scale(1.0, jnp.arange(101.0), 0.01), 1.89, rtol=1e-6)
    # A range below 1 counts as 1: the scale stays at 1.
    np.testing.assert_allclose(math.update_scale(1.0, jnp.zeros(8), 0.01), 1.0)
    # Discount heuristic (L/5 - 1)/(L/5): 500 -> 0.99; 50 -> 0.9 clipped to 0.95; 5000 -> 0.995.
    got = [math.discount_heuristic(n) for n in (500, 50, 5000)]
    assert got == pytest.approx([0.99, 0.95, 0.995])


# --- MPPI on a known optimum ----------------------------------------------------------------
def test_mppi_finds_quadratic_optimum():
    target = jnp.array([0.3, -0.6])
    fake = mppi.PlanningModel(
        next=lambda z, a: z,
        reward=lambda z, a: -jnp.sum((a - target) ** 2, axis=-1),
        policy=lambda z, key: jax.random.uniform(key, z.shape[:-1] + (2,), minval=-1, maxval=1),
        value=lambda z, a, key: jnp.zeros(z.shape[:-1]))
    cfg = Config(horizon=3)  # official planner settings
    state = mppi.init_state(cfg, 2)

    @jax.jit
    def decide(state, reset, key):
        return mppi.plan(fake, jnp.zeros(4), state, reset, key, cfg, 0.99, deterministic=True)

    action, state = decide(state, jnp.array(True), jax.random.PRNGKey(0))
    np.testing.assert_allclose(action, target, atol=0.05)
    np.testing.assert_allclose(state.mean, jnp.broadcast_to(target, (3, 2)), atol=0.05)
    # The warm start keeps the optimum; a stochastic decision stays near it.
    action, state = decide(state, jnp.array(False), jax.random.PRNGKey(1))
    np.testing.assert_allclose(action, target, atol=0.05)
    noisy, _ = jax.jit(lambda s, k: mppi.plan(fake, jnp.zeros(4), s, jnp.array(False), k, cfg,
                                              0.99))(state, jax.random.PRNGKey(2))
    assert np.all(np.abs(np.asarray(noisy) - np.asarray(target)) < 0.5)


# --- replay ----------------------------------------------------------------------------------
def _fill(lengths_per_env, capacity, horizon, steps):
    """Replay where obs = global time, episode lengths cycle per env, mask = episode id bits."""
    num_envs = len(lengths_per_env)
    step0 = buffer.Transition(obs=jnp.zeros((num_envs, 1)), action=jnp.zeros((num_envs, 1)),
                              reward=jnp.zeros(num_envs), terminated=jnp.zeros(num_envs),
                              next_obs=jnp.zeros((num_envs, 1)), mask=jnp.zeros((num_envs, 3)),
                              episode=jnp.zeros(num_envs, jnp.int32))
    state = buffer.init(step0, capacity, horizon)
    add = jax.jit(buffer.add)
    ep = np.zeros(num_envs, int)
    left = np.array([lengths[0] for lengths in lengths_per_env])
    for t in range(steps):
        bits = (ep[:, None] >> np.arange(3)) & 1
        state = add(state, buffer.Transition(
            obs=jnp.full((num_envs, 1), float(t)), action=jnp.full((num_envs, 1), float(t)),
            reward=jnp.full(num_envs, float(t)), terminated=jnp.zeros(num_envs),
            next_obs=jnp.full((num_envs, 1), t + 1.0), mask=jnp.asarray(bits, jnp.float32),
            episode=jnp.asarray(ep, jnp.int32)))
        left -= 1
        for j in np.flatnonzero(left == 0):
            ep[j] += 1
            lengths = lengths_per_env[j]
            left[j] = lengths[ep[j] % len(lengths)]
    return state


def test_replay_wraps_around():
    state = _fill([[100], [100]], capacity=5, horizon=2, steps=7)
    assert int(state.head) == 2 and int(state.size) == 5
    # Rows 0, 1 were overwritten by times 5, 6; rows 2..4 still hold times 2..4.
    np.testing.assert_array_equal(state.data.obs[:, 0, 0], [5, 6, 2, 3, 4])
    assert int(buffer.num_windows(state)) == (5 - 2 + 1) * 2


def test_replay_windows_stay_in_one_episode_and_before_the_head():
    horizon, capacity = 3, 23
    state = _fill([[4, 3, 7], [5, 2, 6, 3]], capacity, horizon, steps=61)  # wrapped twice
    batch = buffer.sample(state, jax.random.PRNGKey(0), 2048)
    obs = np.asarray(batch.obs[..., 0])  # [H+1, B] global times
    # Consecutive times: one env stream, no jump across the write head (the oldest time is
    # 61 - 23 = 38, so every window starts at >= 38 and ends by the newest next_obs, 61).
    np.testing.assert_array_equal(np.diff(obs, axis=0), 1.0)
    assert obs.min() >= 61 - capacity and obs.max() <= 61
    np.testing.assert_array_equal(batch.action[..., 0], obs[:-1])
    np.testing.assert_array_equal(batch.reward, obs[:-1])
    # One episode per window: the stored ids over the window's rows agree.
    rows = np.asarray(buffer.window_rows(state, batch.start))
    ids = np.asarray(state.data.episode)[rows, np.asarray(batch.env)[:, None]]
    assert (ids == ids[:, :1]).all()
    # The returned mask is the stored mask of that episode.
    bits = (ids[:, 0][:, None] >> np.arange(3)) & 1
    np.testing.assert_array_equal(batch.mask, bits)
    # Every valid window gets drawn (uniform over valid windows, 2048 draws for < 40 windows).
    starts = set(zip(np.asarray(batch.start).tolist(), np.asarray(batch.env).tolist()))
    oldest = (int(state.head) - int(state.size)) % capacity
    valid = {((oldest + o) % capacity, j) for o in range(capacity - horizon + 1) for j in range(2)
             if bool(buffer.is_valid(state, jnp.array((oldest + o) % capacity), jnp.array(j)))}
    assert starts == valid


# --- world model -----------------------------------------------------------------------------
def test_latent_ignores_failed_sensor_values():
    cfg = probe_config()
    model = WorldModel(cfg, PointMass.layout, 1)
    params = init_params(model, jax.random.PRNGKey(0), 2)
    mask = jnp.array([[1.0, 0.0]])  # goal sensor failed
    enc = jax.jit(lambda o: model.apply({"params": params}, o, mask, method=WorldModel.encode))
    z1, z2 = enc(jnp.array([[0.3, 0.7]])), enc(jnp.array([[0.3, -5.0]]))
    np.testing.assert_array_equal(z1, z2)
    # SimNorm: every group of 8 sums to 1.
    np.testing.assert_allclose(z1.reshape(-1, 8).sum(-1), 1.0, rtol=1e-5)


# --- the compiled loop on the probe ----------------------------------------------------------
def _run(c: Compiled, key, chunks, p=None):
    state = c.init(key)
    if p is not None:
        state = state.replace(dropout_p=jnp.float32(p))
    out = []
    for _ in range(chunks):
        state, m = c.chunk(state)
        out.append(jax.device_get(m))
    return state, {k: np.concatenate([m[k] for m in out]) for k in out[0]}


def test_probe_is_learned(probe):
    cfg = probe.trainer.cfg
    state, m = _run(probe, jax.random.PRNGKey(0), chunks=cfg.num_iterations // 50)
    assert int(state.updates) == cfg.pretrain_updates_resolved + 4 * (400 - 50)
    for k in ("loss/consistency", "loss/reward", "loss/value", "loss/policy", "grad_norm"):
        assert np.isfinite(m[k]).all(), k
    # Random actions (the seed phase) earn ~10 and heading for the goal ~19. The exploring
    # planner of the last quarter must beat the seed phase; the deterministic one must be near
    # the optimum.
    def behaviour_return(rows):
        n = m["train/episodes"][rows]
        return (m["train/episode_return"][rows] * n).sum() / n.sum()

    seed = slice(0, cfg.seed_iterations)
    late = slice(3 * len(m["train/episodes"]) // 4, None)
    assert behaviour_return(late) > behaviour_return(seed) + 3.0
    evaluate = jax.jit(make_evaluator(PointMass(), probe.trainer.agent, 32))
    out = evaluate(probe.trainer.agent_params(state), jnp.ones(2), jax.random.PRNGKey(1))
    assert float(out["return"].mean()) > 16.0, float(out["return"].mean())


def test_acting_masks_are_complete_unless_act_dropout():
    """The paper drops sensors when sampling a training batch: by default acting episodes see
    every sensor and only training masks fail; act_dropout adds per-episode acting masks."""
    for act in (False, True):
        t = make_train(probe_config(act_dropout=act), PointMass())
        acting = np.asarray(t._episode_masks(jax.random.PRNGKey(0), 0.5, 256))
        training = np.asarray(t._masks(jax.random.PRNGKey(0), 0.5, 256))
        assert (training == 0).any() and (training.sum(-1) >= 1).all()
        assert (acting == 0).any() == act
    t = make_train(probe_config(dropout=False, act_dropout=True), PointMass())
    assert (np.asarray(t._episode_masks(jax.random.PRNGKey(0), 0.5, 256)) == 1).all()
    assert Config().act_dropout is False and Config().encoder.init_std == 0.02


def test_same_key_same_run_and_masks_travel(probe):
    a, ma = _run(probe, jax.random.PRNGKey(3), chunks=1, p=0.5)
    b, mb = _run(probe, jax.random.PRNGKey(3), chunks=1, p=0.5)
    c, mc = _run(probe, jax.random.PRNGKey(4), chunks=1, p=0.5)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(ma["train/episode_return"], mc["train/episode_return"])
    # Acting masks (one per episode) are stored with the transitions; with p = 0.5 some fail.
    stored = np.asarray(a.replay.data.mask[: int(a.replay.size)])
    ids = np.asarray(a.replay.data.episode[: int(a.replay.size)])
    assert (stored == 0).any() and (stored.sum(-1) >= 1).all()
    for j in range(stored.shape[1]):
        for e in np.unique(ids[:, j]):
            assert (stored[ids[:, j] == e, j] == stored[ids[:, j] == e, j][0]).all()


def test_resume_from_checkpoint_is_exact(probe, tmp_path):
    straight, _ = _run(probe, jax.random.PRNGKey(5), chunks=2)
    half, _ = _run(probe, jax.random.PRNGKey(5), chunks=1)
    ckpt = Checkpointer(str(tmp_path / "ckpt"))
    ckpt.save(int(half.iteration), half, {"algo": "tdmpc2"})
    restored, meta = ckpt.restore(jax.eval_shape(probe.init, jax.random.PRNGKey(0)))
    assert meta["algo"] == "tdmpc2"
    # Restored arrays are committed to a device, fresh ones are not: through numpy, the chunk
    # compiled above is reused instead of compiled again for the difference.
    restored = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), restored)
    resumed, _ = probe.chunk(restored)
    for x, y in zip(jax.tree.leaves(straight), jax.tree.leaves(resumed)):
        np.testing.assert_array_equal(x, y)


class BlowUpPointMass(PointMass):
    """The probe, but its 'simulator' returns NaN when the point reaches a wall (|x| = 1); the
    step goes through the envs' NaN guard, as an MJX env's does."""

    def step(self, state, action):
        nxt = super().step(state, action)
        blown = jnp.abs(nxt.obs[0]) >= 1.0
        obs, reward, terminated, metrics, nan = nan_guard(
            ~blown, jnp.where(blown, jnp.nan, nxt.obs), nxt.reward, jnp.zeros(()), nxt.metrics)
        trunc = nxt.info["truncation"] * (1.0 - terminated)
        return nxt.replace(obs=obs, reward=reward, done=jnp.maximum(terminated, trunc),
                           metrics=metrics, info=dict(nxt.info, nan=nan, truncation=trunc))


def test_nan_guarded_steps_are_stored_as_terminal_and_never_reach_a_loss():
    cfg = probe_config(total_env_steps=4 * 60, seed_steps=4 * 30, pretrain_updates=4,
                       updates_per_iteration=1, chunk_iterations=60, buffer_size=240, mpc=False,
                       eval_mpc=False, batch_size=16)
    c = compiled(make_train(cfg, BlowUpPointMass()))
    state, m = c.chunk(c.init(jax.random.PRNGKey(0)))
    m, rows = jax.device_get(m), jax.device_get(state.replay.data)
    nans = int(m["train/nan_resets"].sum())
    assert nans > 0 and m["train/updates"].sum() > 0
    for k, v in m.items():
        assert np.isfinite(v).all(), k
    for k, v in dataclasses.asdict(rows).items():
        assert np.isfinite(v).all(), k
    # each guarded step is one stored row: terminal, zero next observation and reward
    guarded = (rows.terminated == 1) & (np.abs(rows.next_obs).sum(-1) == 0)
    assert guarded.sum() == nans and (rows.reward[guarded] == 0).all()
    # ... and the only terminal rows (the probe's other episode ends are time limits)
    assert rows.terminated.sum() == nans
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state.learner.params))


# --- the MJX walker, compiled once -----------------------------------------------------------
@pytest.mark.slow
def test_tiny_walker_run_is_finite():
    tiny = dict(TINY, encoder=EncoderConfig(kind="mlp", hidden=(32,)))
    cfg = preset("walker-walk", num_envs=2, episode_length=6, total_env_steps=40, seed_steps=8,
                 buffer_size=40, updates_per_iteration=2, pretrain_updates=2, chunk_iterations=10,
                 mpc=False,
                 eval_mpc=False, **tiny)
    assert cfg.env_overrides == {"action_repeat": 2, "episode_length": 6}
    with pytest.raises(ValueError, match="action_repeat"):
        make_train(cfg, envs.make("walker-walk", episode_length=6))
    c = compiled(make_train(cfg, envs.make("walker-walk", **cfg.env_overrides)))
    state, m = c.chunk(c.init(jax.random.PRNGKey(0)))
    m = jax.device_get(m)
    assert int(state.iteration) == 10 and m["train/agent_steps"][-1] == 20
    assert m["train/updates"].tolist() == [0, 0, 0, 2, 2, 2, 2, 2, 2, 2]
    assert m["train/episodes"].sum() == 2 * 1 and (m["train/nan_resets"] == 0).all()
    for k, v in m.items():
        assert np.isfinite(v).all(), k
    assert np.isfinite(np.asarray(state.replay.data.obs)).all()
