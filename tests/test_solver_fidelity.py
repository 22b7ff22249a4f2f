"""benchmarks/solver_fidelity.py: episodes run in batches are the same episodes as one batch per key."""

import numpy as np
import pytest
import jax

import envs
from benchmarks.solver_fidelity import batch_keys, open_loop_returns


def test_batch_keys_refuse_a_batch_that_does_not_divide_the_episodes():
    key = jax.random.PRNGKey(0)
    assert len(batch_keys(key, 8, 8)) == 1 and np.array_equal(batch_keys(key, 8, 8)[0], key)
    assert len(batch_keys(key, 8, 2)) == 4
    for bad in (3, 0, -2):
        with pytest.raises(ValueError, match="must be positive and divide"):
            batch_keys(key, 8, bad)


def test_batched_open_loop_returns_are_the_batches_run_one_by_one():
    env = envs.make("walker-walk")
    key = jax.random.PRNGKey(3)
    batched = open_loop_returns(env, 4, 3, key, batch=2)
    one_by_one = np.concatenate([open_loop_returns(env, 2, 3, k) for k in jax.random.split(key, 2)])
    assert batched.shape == (4,)
    np.testing.assert_array_equal(batched, one_by_one)
    assert len(np.unique(batched)) > 1  # the batches hold different episodes, not one repeated
