"""PPO: hand-worked GAE and loss numbers, a probe task learned in seconds, NaN safety."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import envs
from envs.base import nan_guard
from envs.probe import ProbeReach
from rme_jax import masks, ppo
from rme_jax.encoder import EncoderConfig
from rme_jax.evaluation import make_evaluator
from rme_jax.networks import gaussian_entropy, gaussian_log_prob, tanh_gaussian_log_prob

PROBE_CFG = ppo.Config(
    total_env_steps=64 * 20 * 4 * 30, num_envs=64, unroll_length=20, rollouts_per_iteration=4,
    num_minibatches=8, update_epochs=4, chunk_iterations=30, reward_scaling=1.0, discount=0.9,
    learning_rate=3e-3, entropy_cost=1e-3, dropout_p=0.5, eval_envs=0,
    encoder=EncoderConfig(kind="rme", d_model=32, num_heads=2, ff_dim=32, hidden=(32,)),
    policy_hidden=(32,), value_hidden=(64, 64))


def test_gae_hand_worked():
    # gamma 0.9, lambda 0.8 (gamma * lambda = 0.72); the episode terminates at t = 2.
    # delta0 = 1 + 0.9 * 1.0 - 0.5 = 1.4; delta1 = 2 + 0.9 * 1.5 - 1.0 = 2.35; delta2 = 3 - 1.5 = 1.5
    # A2 = 1.5; A1 = 2.35 + 0.72 * 1.5 = 3.43; A0 = 1.4 + 0.72 * 3.43 = 3.8696
    r, v, nv = jnp.array([1.0, 2.0, 3.0]), jnp.array([0.5, 1.0, 1.5]), jnp.array([1.0, 1.5, 2.0])
    adv, tgt = ppo.compute_gae(r, v, nv, jnp.array([0.0, 0, 1]), jnp.array([0.0, 0, 1]), 0.9, 0.8)
    np.testing.assert_allclose(adv, [3.8696, 3.43, 1.5], rtol=1e-6)
    np.testing.assert_allclose(tgt, [4.3696, 4.43, 3.0], rtol=1e-6)
    # A time-limit truncation after t = 1 bootstraps from V(final obs) = 1.5 and cuts the trace:
    # delta2 = 3 + 0.9 * 2.0 - 1.5 = 3.3; A2 = 3.3; A1 = 2.35; A0 = 1.4 + 0.72 * 2.35 = 3.092
    adv, _ = ppo.compute_gae(r, v, nv, jnp.zeros(3), jnp.array([0.0, 1, 0]), 0.9, 0.8)
    np.testing.assert_allclose(adv, [3.092, 2.35, 3.3], rtol=1e-6)


def test_ppo_policy_loss_hand_worked():
    # ratios 1, 1.5, 0.5; advantages 1, 1, -1; clip 0.2 -> clipped 1, 1.2, 0.8
    # min(rA, clip(r)A) = 1, 1.2, -0.8 -> loss = -(1.4 / 3)
    loss, ratio = ppo.ppo_policy_loss(jnp.log(jnp.array([1.0, 1.5, 0.5])), jnp.zeros(3),
                                      jnp.array([1.0, 1.0, -1.0]), 0.2)
    np.testing.assert_allclose(ratio, [1.0, 1.5, 0.5], rtol=1e-6)
    assert float(loss) == pytest.approx(-1.4 / 3, rel=1e-6)


def test_an_extreme_ratio_gives_a_finite_loss_and_gradient():
    # log-ratio 100 overflows exp in float32; clamped at 20 the sample is simply clipped
    f = lambda lp: ppo.ppo_policy_loss(lp, jnp.zeros(2), jnp.array([-1.0, 1.0]), 0.2)[0]
    lp = jnp.array([100.0, 0.0])
    assert np.isfinite(float(f(lp))) and np.isfinite(np.asarray(jax.grad(f)(lp))).all()
    assert float(f(lp)) == pytest.approx(-(-math.exp(20.0) + 1.0) / 2, rel=1e-5)


def test_a_non_finite_minibatch_gradient_is_skipped_and_counted():
    trainer = ppo.make_train(dataclasses.replace(PROBE_CFG, num_minibatches=2, update_epochs=1),
                             envs.make("probe-reach"))
    params = {"w": jnp.ones(3)}
    opt = trainer.optimizer.init(params)
    upd, opt = trainer.optimizer.update({"w": jnp.array([1.0, jnp.nan, 0.0])}, opt, params)
    np.testing.assert_array_equal(upd["w"], np.zeros(3))
    assert int(opt.total_notfinite) == 1
    upd, opt = trainer.optimizer.update({"w": jnp.ones(3)}, opt, params)
    assert np.all(np.asarray(upd["w"]) < 0) and int(opt.notfinite_count) == 0
    # a whole iteration's worth (2 x 1) in a row lets the NaN through, so the driver stops the run
    for _ in range(3):
        upd, opt = trainer.optimizer.update({"w": jnp.full(3, jnp.nan)}, opt, params)
    assert np.isnan(np.asarray(upd["w"])).all()


def test_tanh_gaussian_density_by_hand():
    u, loc, scale = 0.3, 0.1, 0.5
    normal = math.exp(-0.5 * ((u - loc) / scale) ** 2) / (scale * math.sqrt(2 * math.pi))
    want = math.log(normal / (1 - math.tanh(u) ** 2))  # change of variables a = tanh(u)
    got = tanh_gaussian_log_prob(jnp.array([u]), jnp.array([loc]), jnp.array([scale]))
    assert float(got) == pytest.approx(want, rel=1e-5)
    assert float(gaussian_log_prob(jnp.array([u]), jnp.array([loc]), jnp.array([scale]))) == \
        pytest.approx(math.log(normal), rel=1e-6)
    assert float(gaussian_entropy(jnp.array([scale]))) == pytest.approx(
        0.5 * math.log(2 * math.pi * math.e * scale**2), rel=1e-6)


@pytest.fixture(scope="module")
def probe_run():
    env = envs.make("probe-reach")
    trainer = ppo.make_train(PROBE_CFG, env)
    state, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
    return env, trainer, state, jax.device_get(metrics)


def test_ppo_learns_the_probe_task_and_survives_a_failed_sensor(probe_run):
    env, trainer, state, metrics = probe_run
    assert np.isfinite(np.stack([v for k, v in metrics.items() if k.startswith("loss/")])).all()
    evaluate = jax.jit(make_evaluator(env, trainer.agent, 256))
    params = trainer.agent_params(state)
    ret = {name: float(evaluate(params, jnp.asarray(masks.failure_mask(env.layout, name)),
                                jax.random.PRNGKey(1))["return"].mean())
           for name in ("none", "position", "position_copy", "target")}
    print("probe returns by failure:", ret)
    # A random policy scores about 13; reaching and holding the target about 19.
    assert ret["none"] > 17.5, ret
    assert ret["position"] > 17.0 and ret["position_copy"] > 17.0, ret  # redundant sensor used
    assert ret["target"] < ret["none"] - 1.0, ret  # without the target there is nothing to reach
    assert metrics["train/episode_return"][-5:].mean() > metrics["train/episode_return"][:2].mean() + 2


class _BlowUpProbe(ProbeReach):
    """A probe whose 'simulator' returns NaN when the point leaves [-1.2, 1.2]."""

    def step(self, state, action):
        nxt = super().step(state, action)
        blown = jnp.abs(nxt.info["x"]) > 1.2
        obs = jnp.where(blown, jnp.nan, nxt.obs)
        obs, reward, terminated, metrics, nan = nan_guard(~blown, obs, nxt.reward, nxt.done * 0.0,
                                                          nxt.metrics)
        trunc = nxt.info["truncation"] * (1.0 - terminated)
        info = dict(nxt.info, nan=nan, truncation=trunc)
        return nxt.replace(obs=obs, reward=reward, done=jnp.maximum(terminated, trunc),
                           metrics=metrics, info=info)


def test_simulator_nans_never_reach_the_loss():
    env = _BlowUpProbe()
    cfg = dataclasses.replace(PROBE_CFG, total_env_steps=64 * 20 * 4 * 3, chunk_iterations=3,
                              entropy_cost=0.5)  # a wide policy leaves the safe range often
    trainer = ppo.make_train(cfg, env)
    state, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
    assert metrics["train/nan_resets"].sum() > 0
    for k, v in metrics.items():
        assert np.isfinite(np.asarray(v)).all(), k
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state.params))
    assert np.isfinite(np.asarray(state.rollout.env_state.obs)).all()


@pytest.mark.parametrize("kind,lstm", [("rme", 0), ("rme", 8), ("mlp-netdrop", 0), ("mlp-netdrop", 8)])
def test_the_update_starts_from_the_behaviour_policy(kind, lstm):
    """With a zero learning rate the parameters never move, so every minibatch's ratio must be 1:
    the update normalises with the statistics the rollouts acted with (not the ones updated with
    this iteration's data) and, for network dropout, re-draws the acting dropout masks. Before,
    approx_kl was 4e-8..3e-4 (rme) and 4e-5..2e-3 (mlp-netdrop at rate 0.5)."""
    cfg = ppo.Config(total_env_steps=8 * 10 * 2 * 3, num_envs=8, unroll_length=10, rollouts_per_iteration=2,
                     num_minibatches=2, update_epochs=1, chunk_iterations=3, reward_scaling=1.0,
                     discount=0.9, learning_rate=0.0, entropy_cost=1e-3, eval_envs=0, lstm_size=lstm,
                     encoder=EncoderConfig(kind=kind, d_model=16, num_heads=2, ff_dim=16, hidden=(16,),
                                           netdrop_rate=0.5),
                     policy_hidden=(16,), value_hidden=(16,))
    trainer = ppo.make_train(cfg, envs.make("probe-reach"))
    state = trainer.init(jax.random.PRNGKey(0))
    state, m = jax.jit(lambda s: trainer.run_chunk(s, 3))(state)
    assert np.abs(np.asarray(m["loss/approx_kl"])).max() < 1e-7, m["loss/approx_kl"]
    assert (np.asarray(m["loss/clip_frac"]) == 0).all()
    assert np.abs(np.asarray(state.normalizer.mean)).max() > 0  # the statistics were still updated


def test_sample_dropout_is_a_pure_function_of_each_samples_key():
    from rme_jax.encoder import sample_dropout

    x = jnp.ones((6, 5, 400))
    keys = jax.random.split(jax.random.PRNGKey(3), 30).reshape(6, 5, 2)
    a = sample_dropout(x, 0.25, keys, 0)
    np.testing.assert_array_equal(a, sample_dropout(x, 0.25, keys, 0))
    # a sample's mask depends on its key alone, not on the batch it sits in
    np.testing.assert_array_equal(a[2, 3], sample_dropout(x[2, 3][None], 0.25, keys[2, 3][None], 0)[0])
    assert not np.array_equal(a, sample_dropout(x, 0.25, keys, 1))  # another layer, other masks
    kept = np.asarray(a) > 0
    assert abs(kept.mean() - 0.75) < 0.02 and np.allclose(np.asarray(a)[kept], 1 / 0.75)
    with pytest.raises(ValueError, match="do not match"):
        sample_dropout(x, 0.25, keys[:3], 0)


def test_masks_are_kept_for_the_episode_and_redrawn_on_reset():
    env = envs.make("probe-reach", episode_length=5)
    cfg = dataclasses.replace(PROBE_CFG, num_envs=16, unroll_length=12, rollouts_per_iteration=1,
                              num_minibatches=1, update_epochs=1)
    trainer = ppo.make_train(cfg, env)
    ts = trainer.init(jax.random.PRNGKey(0))
    pool = (trainer._reset(jax.random.split(jax.random.PRNGKey(1), 16)),
            trainer._draw_masks(jax.random.PRNGKey(2), 16))
    rs, m = ts.rollout, []
    step = jax.jit(lambda rs, k: trainer._env_step(ts.params, ts.normalizer, pool, rs, k))
    for k in jax.random.split(jax.random.PRNGKey(3), 12):
        rs, (tr, _, _) = step(rs, k)
        m.append((np.asarray(tr.mask), np.asarray(tr.first)))
    for t in range(1, 12):
        mask, first = m[t]
        same = (mask == m[t - 1][0]).all(-1)
        assert np.all(same[~first])  # within an episode the mask never changes
        if t == 5:  # first reset: every env starts a new episode with the pool's mask
            np.testing.assert_array_equal(mask, np.asarray(pool[1]))


def test_learned_imputation_in_the_training_loop():
    """Paper Sec. 8.10 b: an imputer trained alongside the policy fills the failed sensors; the
    policy gets the filled observation and an all-ones mask, in the rollout and in the update."""
    from rme_jax import imputation
    from rme_jax.networks import gaussian_log_prob as glp

    env = envs.make("probe-reach")
    cfg = dataclasses.replace(PROBE_CFG, impute="mlp:4", impute_lr=1e-3, chunk_iterations=20,
                              total_env_steps=64 * 20 * 4 * 20, encoder=EncoderConfig(kind="mlp", hidden=(32,)))
    trainer = ppo.make_train(cfg, env)
    assert isinstance(trainer.agent, imputation.ImputingAgent)
    ts = trainer.init(jax.random.PRNGKey(0))
    rs, (tr, carry0, _, _) = jax.jit(lambda ts, k: trainer._unroll(ts.params, ts.normalizer, ts.rollout, k,
                                                                     imputer=ts.imputer))(ts, jax.random.PRNGKey(1))
    keep = np.asarray(env.layout.expand(tr.mask)) > 0.5
    obs, filled = np.asarray(tr.obs), np.asarray(tr.policy_obs)
    np.testing.assert_array_equal(filled[keep], obs[keep])  # present sensors pass through
    assert (~keep).any() and np.abs(filled[~keep] - obs[~keep]).max() > 1e-3  # failed ones: imputed
    assert tr.window.shape == tr.obs.shape[:2] + (4, env.layout.obs_size)
    # the behaviour log-probs are those of the filled observation with an all-ones mask
    pol_n = trainer._normalize(ts.normalizer, tr.policy_obs)
    loc, scale, _ = trainer.actor.apply(ts.params["actor"], jnp.swapaxes(pol_n, 0, 1),
                                        jnp.ones_like(jnp.swapaxes(tr.mask, 0, 1)),
                                        jnp.swapaxes(tr.first, 0, 1), carry0)
    np.testing.assert_allclose(glp(jnp.swapaxes(tr.u, 0, 1), loc, scale), jnp.swapaxes(tr.log_prob, 0, 1),
                               rtol=1e-4, atol=1e-4)

    state, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
    loss = np.asarray(metrics["imputer/loss"])
    assert np.isfinite(loss).all()
    # 'position' is copied in 'position_copy': with it failed, the trained imputer recovers it
    params = trainer.agent_params(state)
    mask = jnp.asarray(masks.failure_mask(env.layout, "position"))[None].repeat(256, 0)
    targets = tr.obs.reshape(-1, env.layout.obs_size)[:256]
    windows = jnp.broadcast_to(targets[:, None], (256, 4, env.layout.obs_size))  # as at an episode start

    def err(net):
        p = dict(params["imputer"], net=net)
        return float(jnp.mean((imputation.Imputer.predict(trainer.imputer, p, windows, mask)[:, 1]
                               - targets[:, 1]) ** 2))
    print("imputation error of position, trained vs initial:", err(state.imputer), err(ts.imputer))
    assert err(state.imputer) < 0.25 * err(ts.imputer), (err(state.imputer), err(ts.imputer))
    # evaluation acts through the same imputation (ImputingAgent with the trained imputer)
    out = make_evaluator(env, trainer.agent, 8)(params, mask[0], jax.random.PRNGKey(2))
    assert np.isfinite(np.asarray(out["return"])).all()


def _guard_run(kl_guard, iterations=2, lr=3e-2):
    cfg = dataclasses.replace(PROBE_CFG, total_env_steps=64 * 20 * 4 * iterations,
                              chunk_iterations=iterations, learning_rate=lr, kl_guard=kl_guard)
    trainer = ppo.make_train(cfg, envs.make("probe-reach"))
    state0 = trainer.init(jax.random.PRNGKey(0))
    state, m = jax.jit(lambda s: trainer.run_chunk(s, iterations))(state0)
    return state0, state, jax.device_get(m)


def test_the_kl_guard_stops_the_epochs_and_keeps_the_steps_taken():
    leaves = lambda t: [np.asarray(x) for x in jax.tree.leaves(t)]  # noqa: E731
    adam_steps = lambda s: int(optax.tree_utils.tree_get(s.opt_state, "count"))  # noqa: E731
    full = PROBE_CFG.num_minibatches * PROBE_CFG.update_epochs
    # a guard below any real KL: each iteration takes its first step (before it the KL is 0)
    # and no other; the state moves on every iteration, so no refused step is repeated (an H100
    # run whose guard undid the crossing step stalled: the restored Adam moments proposed the
    # same refused step iteration after iteration)
    s0, s, m = _guard_run(1e-12, iterations=3)
    assert m["train/sgd_steps"].tolist() == [1.0, 1.0, 1.0], m["train/sgd_steps"]
    assert m["train/kl_guard_stop"].tolist() == [1.0, 1.0, 1.0]
    assert adam_steps(s0) == 0 and adam_steps(s) == 3
    assert not any(np.array_equal(a, b) for a, b in zip(leaves(s0.params["actor"]), leaves(s.params["actor"])))
    assert (m["train/kl_end"] > 0).all() and np.isfinite(m["train/kl_end"]).all()
    # a guard no step reaches changes nothing against no guard at all
    _, off, m_off = _guard_run(0.0)
    _, high, m_high = _guard_run(1e9)
    for a, b in zip(leaves(off.params), leaves(high.params)):
        np.testing.assert_array_equal(a, b)
    assert (m_high["train/sgd_steps"] == full).all() and adam_steps(high) == 2 * full
    assert "train/sgd_steps" not in m_off
    # in between, the guard stops some iterations part-way and the kept steps are the Adam steps
    _, mid, m_mid = _guard_run(0.05, iterations=4, lr=3e-3)
    steps = m_mid["train/sgd_steps"]
    print("kept steps per iteration at guard 0.05:", steps)
    assert (steps < full).any() and (steps >= 1).all(), steps
    assert adam_steps(mid) == int(steps.sum())
    # a stopped iteration stopped on a KL above the guard, measured before the skipped step
    stopped = m_mid["train/kl_guard_stop"] > 0.5
    assert (m_mid["train/approx_kl_max"][stopped] > 0.05).all()


def test_per_network_clipping_keeps_the_critic_from_scaling_the_actor_step():
    grads = {"actor": {"w": jnp.array([0.3, 0.4])}, "critic": {"w": jnp.array([600.0, 800.0])}}
    joint, per = ppo.gradient_clip(1.0, False), ppo.gradient_clip(1.0, True)
    out_joint, _ = joint.update(grads, joint.init(grads))
    out_per, _ = per.update(grads, per.init(grads))
    # jointly the norm is ~1000, so the actor's 0.5 is scaled by 1/1000
    np.testing.assert_allclose(out_joint["actor"]["w"], grads["actor"]["w"] / math.hypot(0.5, 1000.0), rtol=1e-5)
    # per network: the actor's 0.5 passes unchanged, the critic is clipped to norm 1
    np.testing.assert_allclose(out_per["actor"]["w"], grads["actor"]["w"], rtol=1e-6)
    np.testing.assert_allclose(out_per["critic"]["w"], [0.6, 0.8], rtol=1e-5)
    # in training: finite, and a different path from the joint clip
    runs = {}
    for flag in (False, True):
        cfg = dataclasses.replace(PROBE_CFG, clip_per_network=flag, total_env_steps=64 * 20 * 4 * 2,
                                  chunk_iterations=2)
        t = ppo.make_train(cfg, envs.make("probe-reach"))
        state, m = jax.jit(lambda s: t.run_chunk(s, 2))(t.init(jax.random.PRNGKey(0)))
        assert np.isfinite(np.asarray(m["loss/policy"])).all()
        runs[flag] = [np.asarray(x) for x in jax.tree.leaves(state.params["actor"])]
    assert not all(np.allclose(a, b) for a, b in zip(runs[False], runs[True]))


def test_the_step_norms_are_each_networks_parameter_change_over_an_iteration():
    t = ppo.make_train(dataclasses.replace(PROBE_CFG, total_env_steps=64 * 20 * 4 * 2),
                       envs.make("probe-reach"))
    s0 = t.init(jax.random.PRNGKey(0))
    s1, m = jax.jit(lambda s: t.run_chunk(s, 1))(s0)
    for part in ("actor", "critic"):
        change = [np.asarray(a, np.float64) - np.asarray(b, np.float64) for a, b in
                  zip(jax.tree.leaves(s1.params[part]), jax.tree.leaves(s0.params[part]))]
        expected = math.sqrt(sum(float(np.sum(c * c)) for c in change))
        assert expected > 0
        np.testing.assert_allclose(float(m[f"train/{part}_step_norm"][0]), expected, rtol=1e-4)


def test_the_adaptive_learning_rate_follows_the_kl():
    cfg = dataclasses.replace(PROBE_CFG, lr_schedule="adaptive", desired_kl=0.01, learning_rate=1e-3)
    trainer = ppo.make_train(cfg, envs.make("probe-reach"))
    opt = trainer.optimizer.init({"w": jnp.ones(3)})
    lr = lambda o: float(ppo.learning_rate_of(o))  # noqa: E731
    assert lr(opt) == pytest.approx(1e-3)
    assert lr(ppo.adapt_learning_rate(opt, jnp.float32(0.05), 0.01)) == pytest.approx(1e-3 / 1.5)
    assert lr(ppo.adapt_learning_rate(opt, jnp.float32(0.001), 0.01)) == pytest.approx(1.5e-3)
    assert lr(ppo.adapt_learning_rate(opt, jnp.float32(0.01), 0.01)) == pytest.approx(1e-3)
    assert lr(ppo.adapt_learning_rate(opt, jnp.float32(jnp.nan), 0.01)) == pytest.approx(1e-3)
    high = ppo.adapt_learning_rate(opt, jnp.float32(0.0), 0.01, high=1.2e-3)
    assert lr(high) == pytest.approx(1.2e-3)
    # in training: too high a rate comes down, too low a rate goes up, and the rate is used
    # (first iteration's end for "up": once an iteration's KL, measured against the behaviour
    # policy, passes 2 x desired it stays there for the iteration's remaining minibatches, so a
    # rate that rose can fall to its floor by the end of the next iteration). The bounds
    # configured are the ones used: equal bounds hold the rate, and a low cap stops its rise.
    for start, bounds, moves in ((3e-2, (1e-5, 1e-1), "down"), (1e-6, (1e-7, 1e-2), "up"),
                                 (1e-3, (1e-3, 1e-3), "held"), (1e-6, (1e-7, 2e-6), "capped")):
        c = dataclasses.replace(cfg, learning_rate=start, lr_min=bounds[0], lr_max=bounds[1],
                                total_env_steps=64 * 20 * 4 * 2, chunk_iterations=2)
        t = ppo.make_train(c, envs.make("probe-reach"))
        state, m = jax.jit(lambda s: t.run_chunk(s, 2))(t.init(jax.random.PRNGKey(0)))
        first, end = (float(x) for x in m["train/learning_rate"][jnp.array([0, -1])])
        assert {"down": end < start, "up": first > start,
                "held": first == pytest.approx(start, rel=1e-6) and end == pytest.approx(start, rel=1e-6),
                "capped": end == pytest.approx(2e-6, rel=1e-6)}[moves], (start, bounds, first, end)
    with pytest.raises(ValueError, match="lr_schedule"):
        dataclasses.replace(cfg, lr_schedule="cosine")
    with pytest.raises(ValueError, match="lr_min <= learning_rate <= lr_max"):
        dataclasses.replace(cfg, learning_rate=1e-3, lr_max=5e-4)


def test_the_adaptive_rate_stops_adapting_once_the_guard_stops_the_iteration():
    # a guard below any KL refuses the second step; the rate changes on the first step and on
    # the refusing one (at most x1.5 each), not on each of the 30 skipped minibatches (there the
    # KL of the restored start params is ~0, so an unchecked rule would raise the rate to its
    # 1e-2 ceiling)
    cfg = dataclasses.replace(PROBE_CFG, lr_schedule="adaptive", learning_rate=1e-4, kl_guard=1e-12,
                              total_env_steps=64 * 20 * 4, chunk_iterations=1)
    t = ppo.make_train(cfg, envs.make("probe-reach"))
    _, m = jax.jit(lambda s: t.run_chunk(s, 1))(t.init(jax.random.PRNGKey(0)))
    lr = float(m["train/learning_rate"][-1])
    assert any(lr == pytest.approx(1e-4 * 1.5**a, rel=1e-5) for a in range(-2, 3)), lr
