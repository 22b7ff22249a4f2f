"""Learned imputation: windows and splits by hand, a known linear relation learned, learning-rate
selection by validation loss, the imputing agent's plumbing, saving, and the error curve."""

import json
import os
import shutil
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from rme_jax import evaluation
from rme_jax import imputation as imp
from rme_jax.masks import failure_mask


class RandomAgent:
    """Uniform random actions: enough state coverage for the probe's imputation data."""

    def init_carry(self, params, num_envs):
        return ()

    def act(self, params, obs, mask, carry, reset, key, deterministic=True):
        return jax.random.uniform(key, (obs.shape[0], 1), minval=-1.0, maxval=1.0), carry


class EchoAgent:
    """Returns what it was given (observation and mask) as its 'action'."""

    def init_carry(self, params, num_envs):
        return ()

    def act(self, params, obs, mask, carry, reset, key, deterministic=True):
        return jnp.concatenate([obs, mask], -1), carry


@pytest.fixture(scope="module")
def probe_data():
    env = envs.make("probe-reach")
    collect = jax.jit(imp.make_collector(env, RandomAgent(), 64))
    return env, jax.device_get(collect(None, jax.random.PRNGKey(0)))


def test_a_batched_collector_is_unbatched_calls_of_its_groups():
    """per_batch (a CPU Cassie's 48-world limit): groups of that size, each the unbatched
    collector's output under its own key, the surplus of the last group dropped."""
    env = envs.make("probe-reach")
    key = jax.random.PRNGKey(3)
    batched = jax.device_get(jax.jit(imp.make_collector(env, RandomAgent(), 10, per_batch=4))(None, key))
    assert batched.obs.shape == (10, 20, 3) and batched.mask.shape == (10, env.layout.num_droppable)
    assert batched.valid.shape == (10, 20)
    one = jax.jit(imp.make_collector(env, RandomAgent(), 4))
    groups = [jax.device_get(one(None, k)) for k in jax.random.split(key, 3)]
    for field in ("obs", "valid", "mask"):
        want = np.concatenate([getattr(g, field) for g in groups])[:10]
        np.testing.assert_array_equal(getattr(batched, field), want)
    # the groups differ from one another (their own keys), so none is a copy of the first
    assert not np.array_equal(groups[0].obs, groups[1].obs)
    # a per_batch of at least the episode count is the unbatched collector itself
    whole = jax.jit(imp.make_collector(env, RandomAgent(), 4, per_batch=8))(None, key)
    np.testing.assert_array_equal(jax.device_get(whole).obs, jax.device_get(one(None, key)).obs)


def test_windows_repeat_the_first_observation_before_the_episode_start():
    obs = jnp.arange(2 * 4 * 1, dtype=jnp.float32).reshape(2, 4, 1)  # episode e, step t: 4e + t
    win, tgt = imp.gather_windows(obs, jnp.array([[0, 1], [1, 3]]), history=3)
    np.testing.assert_array_equal(win[..., 0], [[0, 0, 1], [5, 6, 7]])
    np.testing.assert_array_equal(tgt[:, 0], [1, 7])


def test_split_is_by_episode_80_10_10():
    valid = np.ones((10, 5), bool)
    valid[3, 2:] = False  # an episode that ended early contributes only its valid steps
    train, val, test = imp.split_samples(valid, (0.8, 0.1, 0.1), seed=1)
    eps = [set(s[:, 0].tolist()) for s in (train, val, test)]
    assert [len(e) for e in eps] == [8, 1, 1]
    assert not (eps[0] & eps[1] or eps[0] & eps[2] or eps[1] & eps[2])
    assert len(train) + len(val) + len(test) == 10 * 5 - 3


def test_mlp_imputer_learns_position_copy_from_the_position(probe_data):
    """position_copy = position exactly, so a failed copy is a linear function of the window."""
    env, data = probe_data
    assert data.obs.shape == (64, 20, 3) and data.valid.all()
    cfg = imp.ImputerConfig(history=3, hidden=(32, 32), learning_rates=(3e-3,), epochs=30, batch_size=64)
    fit = imp.fit_imputer(imp.Imputer(env.layout, cfg), data, jax.random.PRNGKey(1),
                          mask_set=failure_mask(env.layout, "position_copy")[None])
    var = float(np.var(data.obs[..., 2]))
    print("position_copy test MSE", fit.test_mse_per_sensor["position_copy"], "variance", var)
    assert fit.test_mse_per_sensor["position_copy"] < 0.01 * var
    assert fit.test_loss < 0.01  # normalised units: 1 = predicting the mean
    # 80/10/10 of 64 episodes: validation and test round 6.4 to 6 whole episodes, train the rest
    assert fit.num_samples == {"train": (64 - 2 * round(0.1 * 64)) * 20, "val": round(0.1 * 64) * 20,
                               "test": round(0.1 * 64) * 20}


def test_learning_rate_is_chosen_by_validation_loss(probe_data):
    env, data = probe_data
    cfg = imp.ImputerConfig(history=2, hidden=(16, 16), learning_rates=(1e-5, 5e-5, 1e-4, 3e-3),
                            epochs=3, batch_size=64, train_masks="single")
    fit = imp.fit_imputer(imp.Imputer(env.layout, cfg), data, jax.random.PRNGKey(2))
    val = fit.val_loss
    assert list(val) == list(cfg.learning_rates)
    assert fit.learning_rate == min(val, key=val.get)
    assert fit.learning_rate == 3e-3  # 3 short epochs: the largest step size gets furthest
    assert fit.curves["val"].shape == (4, 3)
    np.testing.assert_allclose(fit.curves["val"].min(1), list(val.values()), rtol=1e-6)  # best epoch kept
    # the epochs in blocks of compiled calls, each reported: the same fit up to float rounding
    lines = []
    blocks = imp.fit_imputer(imp.Imputer(env.layout, cfg), data, jax.random.PRNGKey(2),
                             log=lines.append, epochs_per_call=2)
    assert cfg.name == "mlp-h2-lr1e-05_5e-05_0.0001_0.003"  # a grid other than the paper's is named
    assert [ln.split(",")[0] for ln in lines] == [f"imputer {cfg.name}: epoch {e}/3" for e in (2, 3)]
    np.testing.assert_allclose(blocks.curves["val"], fit.curves["val"], rtol=1e-5)
    for a, b in zip(jax.tree.leaves(blocks.params), jax.tree.leaves(fit.params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_imputing_agent_fills_only_failed_entries_and_hides_the_failure(probe_data, tmp_path):
    env, data = probe_data
    cfg = imp.ImputerConfig(arch="lstm", history=4, lstm_size=8, learning_rates=(1e-3,), epochs=1, batch_size=64)
    imputer = imp.Imputer(env.layout, cfg)
    fit = imp.fit_imputer(imputer, data, jax.random.PRNGKey(3))
    imp.save_imputer(str(tmp_path / "imp"), imputer, fit, {"env": "probe-reach"})
    loaded, params, info = imp.load_imputer(str(tmp_path / "imp"), env.layout, "probe-reach")
    assert loaded.cfg == cfg and info["fit"]["learning_rate"] == 1e-3
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(fit.params)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(imp.ImputerError, match="trained on 'probe-reach', not 'walker-walk'"):
        imp.load_imputer(str(tmp_path / "imp"), env.layout, "walker-walk")
    with pytest.raises(imp.ImputerError, match="sensors"):
        imp.load_imputer(str(tmp_path / "imp"), envs.layout("walker-walk"))
    # damaged or mismatched files name the path instead of a msgpack / flax traceback
    info = json.load(open(tmp_path / "imp" / "imputer.json"))
    info["config"]["lstm_size"] = 16
    os.makedirs(tmp_path / "other")
    json.dump(info, open(tmp_path / "other" / "imputer.json", "w"))
    shutil.copy(tmp_path / "imp" / "params.msgpack", tmp_path / "other" / "params.msgpack")
    with pytest.raises(imp.ImputerError, match="do not fit the config|cannot read"):
        imp.load_imputer(str(tmp_path / "other"), env.layout)
    open(tmp_path / "other" / "params.msgpack", "wb").write(b"\x00\x01garbage")
    with pytest.raises(imp.ImputerError, match="cannot read the imputer parameters .*params.msgpack"):
        imp.load_imputer(str(tmp_path / "other"), env.layout)

    agent = imp.ImputingAgent(EchoAgent(), loaded)
    p = {"policy": None, "imputer": params}
    obs = jnp.array([[0.3, -0.2, -0.2], [0.1, 0.5, 0.5]])
    mask = jnp.array([[1.0, 1.0, 0.0], [1.0, 1.0, 1.0]])
    out, carry = agent.act(p, obs, mask, agent.init_carry(p, 2), jnp.array([True, True]), jax.random.PRNGKey(0))
    window = jnp.broadcast_to((obs * env.layout.expand(mask))[:, None], (2, 4, 3))
    want = loaded.predict(params, window, mask)
    np.testing.assert_allclose(out[0, 2], want[0, 2], rtol=1e-6)  # failed entry: the prediction
    np.testing.assert_array_equal(out[:, :2], obs[:, :2])  # present entries untouched
    np.testing.assert_array_equal(out[1, :3], obs[1])
    np.testing.assert_array_equal(out[:, 3:], 1.0)  # the base policy is told nothing failed
    np.testing.assert_array_equal(carry.history[:, -1], obs * env.layout.expand(mask))
    # a failed sensor that reads NaN changes nothing: it is never seen
    broken = obs.at[0, 2].set(jnp.nan)
    out2, carry2 = agent.act(p, broken, mask, agent.init_carry(p, 2), jnp.array([True, True]),
                             jax.random.PRNGKey(0))
    np.testing.assert_array_equal(out2, out)
    np.testing.assert_array_equal(carry2.history, carry.history)


@pytest.fixture(scope="module")
def error_curve(probe_data):
    """(env, jitted curve of a random agent with a small fitted imputer over 16 episodes, params)."""
    env, data = probe_data
    cfg = imp.ImputerConfig(history=3, hidden=(16, 16), learning_rates=(1e-3,), epochs=2, batch_size=64)
    imputer = imp.Imputer(env.layout, cfg)
    fit = imp.fit_imputer(imputer, data, jax.random.PRNGKey(4))
    curve = jax.jit(imp.make_error_curve(env, imp.ImputingAgent(RandomAgent(), imputer), 16))
    return env, curve, {"policy": None, "imputer": fit.params}


def test_error_curve_is_per_step_and_zero_without_failure(error_curve):
    env, curve, p = error_curve
    failed = curve(p, jnp.asarray(failure_mask(env.layout, "position")), jax.random.PRNGKey(0))
    clean = curve(p, jnp.ones(3), jax.random.PRNGKey(0))
    assert failed["mse"].shape == (20,) and np.all(np.asarray(failed["mse"]) > 0)
    np.testing.assert_array_equal(clean["mse"], 0.0)
    np.testing.assert_array_equal(failed["alive"], 1.0)
    np.testing.assert_array_equal(failed["episodes"], 16.0)


def test_error_curve_counts_steps_after_a_mid_episode_failure(error_curve):
    env, curve, p = error_curve
    mask = jnp.asarray(failure_mask(env.layout, "position"))
    key = jax.random.PRNGKey(0)
    at0 = curve(p, mask, key, 0)
    np.testing.assert_array_equal(at0["mse"], curve(p, mask, key)["mse"])  # 0 is the default
    # failed at step 5 of 20: index s is 5 + s of the episode, and only 15 such steps exist
    at5 = curve(p, mask, key, 5)
    np.testing.assert_array_equal(at5["episodes"][:15], 16.0)
    np.testing.assert_array_equal(at5["episodes"][15:], 0.0)
    np.testing.assert_array_equal(at5["mse"][15:], 0.0)
    assert np.all(np.asarray(at5["mse"][:15]) > 0)
    # the first steps after the failure are not the episode's first steps: the imputer had seen
    # the sensor for 5 steps, so its window differs from the failure-at-0 one
    assert not np.allclose(at5["mse"][:15], at0["mse"][:15])
    # random onsets: as the failure sweep draws them from the same key
    onset = np.asarray(evaluation.fail_steps(jax.random.fold_in(key, 7), evaluation.RANDOM_FAIL_STEP, 16, 20))
    rnd = curve(p, mask, key, evaluation.RANDOM_FAIL_STEP)
    np.testing.assert_array_equal(rnd["episodes"], [(onset + s < 20).sum() for s in range(20)])
    np.testing.assert_array_equal(rnd["alive"][rnd["episodes"] > 0], 1.0)
