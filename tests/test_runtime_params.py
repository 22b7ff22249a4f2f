"""Env settings that enter the compiled programs as data (envs.base.MjxEnv.runtime_params).

Cassie's reward and command distribution live in each episode's ``info['env_params']``, so the
two-step recipe's fine-tune (``--init-from ... --env-set reward=turning --env-set
zero_command_prob=0.25``) compiles the very program its source run compiled, and a persistent
compilation cache serves it (the H100 fine-tune of 2026-12-22 spent 181.5 s compiling what the
run before it had just compiled).
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import cassie
from rme_jax import driver, ppo

TURNING = dict(reward=cassie.REWARD_PRESETS["turning"], zero_command_prob=0.25)


@pytest.fixture(scope="module")
def pair():
    return envs.make("cassie"), envs.make("cassie", **TURNING)


def _equal(a, b) -> bool:
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    return ta == tb and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def test_an_env_run_under_another_configs_params_is_that_config(pair):
    default, turning = pair
    key = jax.random.PRNGKey(3)
    action = 0.3 * jnp.sin(jnp.arange(default.action_size, dtype=jnp.float32))
    reset, step = jax.jit(default.reset), jax.jit(default.step)
    # the default env given the turning config's params: the turning env, step for step
    mine = reset(key, turning.runtime_params())
    theirs = jax.jit(turning.reset)(key)
    assert _equal(mine, theirs)
    mine, theirs = step(mine, action), jax.jit(turning.step)(theirs, action)
    assert _equal(mine, theirs)
    # and not the default env: the params are read (reward and command sampling differ)
    plain = step(reset(key), action)
    assert float(plain.reward) != pytest.approx(float(mine.reward), abs=1e-4)
    p = turning.runtime_params()
    assert float(p["zero_command_prob"]) == 0.25
    assert np.allclose(p["reward"]["weights"], cassie.REWARD_PRESETS["turning"].weights)
    # params without a field the step reads are refused where the program is built
    broken = {k: v for k, v in p.items() if k != "command_resample_prob"}
    with pytest.raises(KeyError, match="command_resample_prob"):
        step(reset(key, broken), action)


def _programs(env):
    """The StableHLO text of one PPO training chunk and of the training-time evaluation."""
    cfg = dataclasses.replace(ppo.preset("cassie", small=True), num_envs=2, unroll_length=2,
                              rollouts_per_iteration=1, num_minibatches=1, update_epochs=1,
                              eval_envs=2)
    trainer = ppo.make_train(cfg, env)
    keys = jax.random.split(jax.random.PRNGKey(0), 1)  # one seed
    like = jax.eval_shape(jax.vmap(trainer.init), keys)
    chunk = driver._chunk_program(trainer, 1, None).lower(like).as_text()
    shape = lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype)  # noqa: E731
    params = jax.eval_shape(jax.vmap(trainer.agent_params), like)
    mask = jax.ShapeDtypeStruct((env.layout.num_droppable,), jnp.float32)
    evaluate = driver._make_eval(env, trainer).lower(
        params, mask, jax.eval_shape(lambda: keys), jax.tree.map(shape, driver._env_params(env)))
    return chunk, evaluate.as_text()


def test_a_fine_tune_under_another_reward_compiles_the_same_programs(pair):
    default, turning = pair
    chunk, evaluate = _programs(default)
    chunk_t, evaluate_t = _programs(turning)
    assert chunk == chunk_t
    assert evaluate == evaluate_t
    # the comparison sees a setting that is still a constant of the program
    chunk_h, _ = _programs(envs.make("cassie", min_height=0.55))
    assert chunk_h != chunk
