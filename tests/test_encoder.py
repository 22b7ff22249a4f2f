"""Encoders: failed sensors cannot leak, token order does not matter, shapes, parameter counts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.walker import LAYOUT
from rme_jax import masks
from rme_jax.encoder import (ENCODER_KINDS, EncoderConfig, ImageSpec, TokenTransformer,
                             make_encoder, param_count)

SMALL = dict(d_model=32, num_heads=4, ff_dim=16, hidden=(16,))


def _init(kind, **kw):
    enc = make_encoder(LAYOUT, EncoderConfig(kind=kind, **{**SMALL, **kw}))
    obs = jax.random.normal(jax.random.PRNGKey(0), (6, 24))
    mask = masks.sample_training_masks(jax.random.PRNGKey(1), LAYOUT, 0.7, 6)
    return enc, enc.init(jax.random.PRNGKey(2), obs, mask), obs, mask


@pytest.mark.parametrize("kind", ENCODER_KINDS)
def test_failed_sensor_values_never_reach_the_output(kind):
    enc, params, obs, _ = _init(kind)
    mask = jnp.asarray(np.stack([masks.failure_mask(LAYOUT, "left_leg,torso")] * 6))
    noise = 100.0 * jax.random.normal(jax.random.PRNGKey(5), obs.shape)
    failed = LAYOUT.expand(mask) == 0
    out = enc.apply(params, obs, mask)
    out_failed_changed = enc.apply(params, jnp.where(failed, obs + noise, obs), mask)
    np.testing.assert_array_equal(out, out_failed_changed)
    for bad in (jnp.nan, jnp.inf):  # a broken sensor may read NaN or inf: NaN * 0 would leak
        np.testing.assert_array_equal(out, enc.apply(params, jnp.where(failed, bad, obs), mask))
    # ... while a change in a present sensor does change it (the check above can fail).
    out_present_changed = enc.apply(params, jnp.where(failed, obs, obs + noise), mask)
    assert np.abs(out - out_present_changed).max() > 1e-3


@pytest.mark.parametrize("kind", ENCODER_KINDS)
def test_shapes_and_batch_dims(kind):
    enc, params, _, _ = _init(kind)
    obs = jnp.ones((3, 5, 24))
    mask = jnp.ones((3, 5, 7))
    assert enc.apply(params, obs, mask).shape == (3, 5, 32)
    assert enc.apply(params, obs[0, 0], mask[0, 0]).shape == (32,)


@pytest.mark.parametrize("kind", ENCODER_KINDS)
def test_a_mask_of_the_wrong_length_is_refused(kind):
    # (an index gather would clamp a short mask and treat the missing sensor as present)
    enc, params, obs, _ = _init(kind)
    for k in (6, 8):
        with pytest.raises(ValueError, match=f"mask has {k} entries; this layout has 7 droppable"):
            enc.apply(params, obs, jnp.ones((6, k)))
    with pytest.raises(ValueError, match="mask has 6 entries"):
        LAYOUT.expand(np.ones((6,), np.float32))


def test_mask_input_changes_rme_output():
    # RME sees the mask: zeroed values with mask=0 differ from genuinely zero values with mask=1.
    enc, params, obs, _ = _init("rme")
    m0 = jnp.asarray(masks.failure_mask(LAYOUT, "torso"))[None].repeat(6, 0)
    obs0 = obs * LAYOUT.expand(m0)
    assert np.abs(enc.apply(params, obs0, m0) - enc.apply(params, obs0, jnp.ones_like(m0))).max() > 1e-4


def test_token_order_does_not_matter():
    tf = TokenTransformer(num_blocks=2, num_heads=4, ff_dim=16)
    tokens = jax.random.normal(jax.random.PRNGKey(0), (4, 6, 32))
    valid = jnp.array([[1, 1, 0, 1, 1, 0]] * 4, bool)
    params = tf.init(jax.random.PRNGKey(1), tokens, valid)
    out = tf.apply(params, tokens, valid)
    perm = jnp.array([3, 0, 5, 1, 4, 2])
    np.testing.assert_allclose(out, tf.apply(params, tokens[:, perm], valid[:, perm]), atol=1e-5)
    # Left-out tokens do not matter at all.
    scrambled = jnp.where(valid[..., None], tokens, 1e3 * tokens)
    np.testing.assert_allclose(out, tf.apply(params, scrambled, valid), atol=1e-5)
    # But present tokens do.
    assert np.abs(out - tf.apply(params, tokens * 2.0, valid)).max() > 1e-3


def test_image_tokens_are_left_out_when_failed():
    spec = ImageSpec("front", (64, 64, 3))
    enc = make_encoder(LAYOUT, EncoderConfig(kind="rme", **SMALL), image_specs=[spec])
    obs, mask = jnp.ones((2, 24)), jnp.ones((2, 7))
    img = jax.random.uniform(jax.random.PRNGKey(0), (2, 64, 64, 3))
    params = enc.init(jax.random.PRNGKey(1), obs, mask, images={"front": img})
    off, on = jnp.zeros((2, 1)), jnp.ones((2, 1))
    a = enc.apply(params, obs, mask, images={"front": img}, image_mask=off)
    b = enc.apply(params, obs, mask, images={"front": 1 - img}, image_mask=off)
    np.testing.assert_allclose(a, b, atol=1e-6)
    c = enc.apply(params, obs, mask, images={"front": img}, image_mask=on)
    d = enc.apply(params, obs, mask, images={"front": 1 - img}, image_mask=on)
    assert np.abs(c - d).max() > 1e-4


def test_network_dropout_only_in_training():
    enc, params, obs, mask = _init("mlp-netdrop", netdrop_rate=0.5)
    # outside training the dropout rng is ignored: two different keys give the same output
    e1 = enc.apply(params, obs, mask, rngs={"dropout": jax.random.PRNGKey(0)})
    np.testing.assert_array_equal(e1, enc.apply(params, obs, mask, rngs={"dropout": jax.random.PRNGKey(1)}))
    np.testing.assert_array_equal(e1, enc.apply(params, obs, mask))
    t1 = enc.apply(params, obs, mask, train=True, rngs={"dropout": jax.random.PRNGKey(0)})
    t2 = enc.apply(params, obs, mask, train=True, rngs={"dropout": jax.random.PRNGKey(1)})
    assert np.abs(t1 - t2).max() > 1e-4


def test_jit_and_vmap_over_a_batch_of_masks():
    enc, params, obs, _ = _init("rme")
    ms = masks.sample_training_masks(jax.random.PRNGKey(9), LAYOUT, 0.5, 8)
    f = jax.jit(jax.vmap(lambda m: enc.apply(params, obs, jnp.broadcast_to(m, (6, 7)))))
    out = f(ms)
    assert out.shape == (8, 6, 32) and np.isfinite(np.asarray(out)).all()
    np.testing.assert_allclose(out[3], enc.apply(params, obs, jnp.broadcast_to(ms[3], (6, 7))), atol=1e-5)


def test_default_parameter_counts():
    """Parameter counts of the paper-size encoders (d = 512, 2 blocks, ff 256) on the walker.

    Transformer per block: LN 2*512, attention 4*(512*512 + 512), LN 2*512, FF
    512*256 + 256 + 256*512 + 512 = 1,315,584; two blocks + final LN (1,024) + CLS (512) +
    type embedding (512) = 2,633,216. Proprio token MLP: (31*256 + 256) + LN 512 +
    (256*512 + 512) + LN 1,024 = 141,312. RME total 2,774,528 (the paper: TD-MPC2 5M -> 7.2M).
    """
    counts = {}
    for kind in ENCODER_KINDS:
        enc = make_encoder(LAYOUT, EncoderConfig(kind=kind))
        p = jax.eval_shape(enc.init, jax.random.PRNGKey(0), jnp.ones((1, 24)), jnp.ones((1, 7)))
        counts[kind] = param_count(p)
    print("encoder parameter counts (walker, defaults):", counts)
    assert counts["rme"] == 2_774_528
    assert counts["mlp-sd"] - counts["mlp"] == 7 * 256  # the mask inputs
    assert counts["rme"] - counts["mlp-sd"] == 2_633_216


@pytest.mark.parametrize("kind", ENCODER_KINDS)
def test_init_std_sets_every_weight_matrix(kind):
    """init_std (TD-MPC2's 0.02): every dense, attention and conv kernel is drawn with that std,
    biases at zero; None keeps Flax's LeCun normal (std 1/sqrt(fan_in), far from 0.02 here)."""
    big = dict(d_model=64, num_heads=4, ff_dim=64, hidden=(64,))
    _, params, _, _ = _init(kind, init_std=0.02, **big)
    _, default, _, _ = _init(kind, **big)
    flat = jax.tree_util.tree_flatten_with_path(params)[0]
    kernels = [(jax.tree_util.keystr(p), np.asarray(v)) for p, v in flat if "kernel" in jax.tree_util.keystr(p)]
    assert len(kernels) >= 2
    for name, k in kernels:
        assert abs(k.std() - 0.02) < 0.004, (name, k.std())
    for p, v in flat:
        if "bias" in jax.tree_util.keystr(p):
            assert (np.asarray(v) == 0).all()
    first = [np.asarray(v) for p, v in jax.tree_util.tree_flatten_with_path(default)[0]
             if "kernel" in jax.tree_util.keystr(p)]
    assert max(k.std() for k in first) > 0.1  # the default differs, so the check above can fail
