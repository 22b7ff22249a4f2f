"""Modality masks: determinism, the paper's marginals, named failures, applying a mask."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.walker import LAYOUT as WALKER
from rme_jax import masks
from rme_jax.sensors import Sensor, SensorLayout, UnknownNameError

# A Cassie-like layout: 4 droppable encoders and an always-present group (IMU, motors).
CASSIE_LIKE = SensorLayout(
    sensors=(Sensor("imu", (0, 1, 2), droppable=False), Sensor("left_shin", (3, 4)),
             Sensor("right_shin", (5, 6)), Sensor("left_tarsus", (7, 8)),
             Sensor("right_tarsus", (9, 10)), Sensor("motors", (11, 12), droppable=False)),
    obs_size=13,
)
N = 20_000


def _many(layout, p, n=N, seed=0):
    return np.asarray(jax.jit(lambda k: masks.sample_training_masks(k, layout, p, n))(
        jax.random.PRNGKey(seed)))


def test_layout_validation():
    with pytest.raises(ValueError, match="exactly once"):
        SensorLayout((Sensor("a", (0, 1)), Sensor("b", (1, 2))), 3)
    with pytest.raises(ValueError, match="exactly once"):
        SensorLayout((Sensor("a", (0,)), Sensor("b", (2,))), 3)
    with pytest.raises(ValueError, match="duplicate"):
        SensorLayout((Sensor("a", (0,)), Sensor("a", (1,))), 2)
    with pytest.raises(ValueError, match="droppable"):
        SensorLayout((Sensor("a", (0,), droppable=False),), 1)


def test_walker_layout_matches_the_paper():
    assert WALKER.droppable_names == ("torso", "right_thigh", "right_leg", "right_foot",
                                      "left_thigh", "left_leg", "left_foot")
    assert [s.dims for s in WALKER.sensors] == [6, 3, 3, 3, 3, 3, 3]
    assert WALKER.num_modalities == 7 and not WALKER.has_fixed_group
    assert CASSIE_LIKE.num_modalities == 5 and CASSIE_LIKE.num_droppable == 4


def test_unknown_sensor_lists_valid_names():
    with pytest.raises(UnknownNameError) as e:
        masks.failure_mask(WALKER, "left_knee")
    assert "left_foot" in str(e.value) and "torso" in str(e.value) and "none" in str(e.value)
    with pytest.raises(UnknownNameError):
        masks.failure_mask(CASSIE_LIKE, "imu")  # exists, but never fails


def test_same_key_same_mask_different_keys_differ():
    k = jax.random.PRNGKey(3)
    a = masks.sample_training_mask(k, WALKER, 0.5)
    b = masks.sample_training_mask(k, WALKER, 0.5)
    np.testing.assert_array_equal(a, b)
    many = _many(WALKER, 0.5, n=200)
    assert len({tuple(m) for m in many}) > 20


def test_subset_size_is_uniform_on_1_to_m_minus_1():
    # With p = 1 every member of the subset drops, so #dropped = subset size s ~ U{1..M-1}.
    for layout in (WALKER, CASSIE_LIKE):
        dropped = (1 - _many(layout, 1.0)).sum(-1).astype(int)
        m = layout.num_modalities
        counts = np.bincount(dropped, minlength=m + 1)
        assert counts[0] == 0 and counts[m:].sum() == 0
        expected = N / (m - 1)
        sigma = np.sqrt(N * (1 / (m - 1)) * (1 - 1 / (m - 1)))
        assert np.all(np.abs(counts[1:m] - expected) < 5 * sigma), counts


@pytest.mark.parametrize("p", [0.2, 0.5, 0.9])
def test_per_sensor_drop_rate(p):
    # P(sensor i dropped) = P(i in subset) * p = E[s] / K * p, with E[s] = M / 2.
    for layout in (WALKER, CASSIE_LIKE):
        rate = (1 - _many(layout, p, seed=int(p * 10))).mean(0)
        k, m = layout.num_droppable, layout.num_modalities
        expected = (m / 2) / k * p
        sigma = np.sqrt(expected * (1 - expected) / N)
        np.testing.assert_array_less(np.abs(rate - expected), 5 * sigma)


def test_at_least_one_modality_remains():
    walker = _many(WALKER, 1.0)
    assert walker.sum(-1).min() >= 1  # no always-present group: a droppable one stays
    cassie = _many(CASSIE_LIKE, 1.0)
    # With an always-present group every droppable sensor may drop (s = M - 1 = K).
    assert np.isclose((cassie.sum(-1) == 0).mean(), 1 / 4, atol=0.02)


def test_p_is_traced_and_vmappable():
    ps = jnp.array([0.0, 0.5, 1.0])
    f = jax.jit(jax.vmap(lambda p: masks.sample_training_masks(jax.random.PRNGKey(0), WALKER, p, 4000)))
    out = np.asarray(f(ps))
    assert out[0].min() == 1.0  # p = 0 never drops
    assert out[1].mean() > out[2].mean()


def test_failure_masks_from_names():
    np.testing.assert_array_equal(masks.failure_mask(WALKER, "none"), np.ones(7))
    np.testing.assert_array_equal(masks.failure_mask(WALKER, "all"), np.zeros(7))
    m = masks.failure_mask(WALKER, "left_foot, torso")
    assert m.tolist() == [0, 1, 1, 1, 1, 1, 0]
    names = [n for n, _ in masks.failure_set(WALKER, "each")]
    assert names == list(WALKER.droppable_names)
    with pytest.raises(ValueError, match="empty failure spec; valid: none, all, torso"):
        masks.failure_mask(WALKER, "")


def test_apply_mask_zeroes_exactly_the_failed_entries():
    obs = jnp.arange(1.0, 25.0)
    masked, _ = masks.apply_mask(obs, jnp.asarray(masks.failure_mask(WALKER, "torso,left_leg")), WALKER)
    zero = set(WALKER.sensor("torso").indices) | set(WALKER.sensor("left_leg").indices)
    for i in range(24):
        assert (masked[i] == 0) == (i in zero)
    # a failed sensor that reads NaN / inf is zeroed too (a product would keep the NaN)
    broken = obs.at[jnp.array(sorted(zero))].set(jnp.nan).at[0].set(jnp.inf)
    np.testing.assert_array_equal(masks.apply_mask(broken, jnp.asarray(
        masks.failure_mask(WALKER, "torso,left_leg")), WALKER)[0], masked)
    np.testing.assert_array_equal(WALKER.zero_failed(np.asarray(broken), masks.failure_mask(
        WALKER, "torso,left_leg")), masked)  # numpy in, numpy out
    with pytest.raises(ValueError, match="mask has 6 entries"):
        masks.apply_mask(obs, jnp.ones(6), WALKER)
    with pytest.raises(ValueError, match="layout expects"):
        masks.apply_mask(jnp.ones(23), jnp.ones(7), WALKER)
