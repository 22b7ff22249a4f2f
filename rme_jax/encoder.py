"""Observation encoders: the Robust Multimodal Encoder (RME) and the paper's baselines.

Every encoder has the same call: ``encoder.apply(params, obs, mask, images=..., train=...)`` with

* ``obs``   [..., obs_size] flat proprioception (already normalised, if the trainer normalises),
* ``mask``  [..., K] per droppable sensor, 1 = present, 0 = failed (see :mod:`rme_jax.sensors`),
* ``images`` optional dict name -> [..., H, W, C] and ``image_mask`` [..., n_images],
* ``train`` enables network dropout (the ``mlp-netdrop`` baseline; needs a 'dropout' rng, or
  its ``dropout_key`` argument: one key per sample, as PPO's rollouts and update pass it),

and returns features [..., out_dim]. Every encoder zeroes failed entries itself, so a failed
sensor's raw values can never reach the features, whatever the caller passes.

Kinds (``EncoderConfig.kind``):

``rme``         The paper's encoder. Proprioception goes through one MLP fed
                ``[o, mask_1..mask_K]`` to a d-dim token; each image through its own TD-MPC2 conv
                stack to a token; tokens plus learned modality-type embeddings and a learned
                [CLS] token pass a transformer without positional encoding; failed image tokens
                are removed through the attention mask. Output: the CLS vector.
``rme-tokens``  Ablation (paper Sec. 8.7): one token per low-dimensional sensor, failed sensors
                left out through the attention mask.
``mlp``         Zero imputation: an MLP on the masked observation, no mask input.
``mlp-sd``      Sensor Dropout: an MLP on ``[o, mask]`` (no transformer).
``mlp-netdrop`` MLP with network dropout (rate ``netdrop_rate``) during training only.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from rme_jax.config import field
from rme_jax.sensors import SensorLayout

ENCODER_KINDS = ("rme", "rme-tokens", "mlp", "mlp-sd", "mlp-netdrop")


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """Encoder hyper-parameters; defaults are the paper's RME (Sec. 8.4)."""

    kind: str = field("rme", "encoder: " + " | ".join(ENCODER_KINDS))
    hidden: tuple[int, ...] = field((256,), "hidden widths of the token / baseline MLPs")
    d_model: int = field(512, "token, [CLS] and output width")
    num_blocks: int = field(2, "transformer blocks")
    num_heads: int = field(16, "attention heads (the paper uses 4 and 16)")
    ff_dim: int = field(256, "transformer feed-forward width")
    netdrop_rate: float = field(0.2, "dropout rate of the mlp-netdrop baseline (training only)")
    out_dim: int | None = field(None, "output width of the MLP baselines (None: d_model)")
    init_std: float | None = field(None, "weights of every dense, attention and conv layer: "
                                         "None: Flax's default (LeCun normal); a number: normal "
                                         "with this std and zero biases (TD-MPC2's 0.02)")

    def __post_init__(self):
        if self.kind not in ENCODER_KINDS:
            raise ValueError(f"unknown encoder {self.kind!r}; valid: {', '.join(ENCODER_KINDS)}")
        if self.init_std is not None and not self.init_std > 0:
            raise ValueError(f"init_std must be > 0 or None, got {self.init_std}")
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model {self.d_model} is not divisible by num_heads {self.num_heads}")

    @property
    def features(self) -> int:
        return self.d_model if self.kind.startswith("rme") or self.out_dim is None else self.out_dim


@dataclasses.dataclass(frozen=True)
class ImageSpec:
    """An image modality: name and [H, W, C] shape."""

    name: str
    shape: tuple[int, int, int]


def _kernel(init_std: float | None) -> dict:
    """Dense/Conv keyword arguments for ``EncoderConfig.init_std`` (empty: Flax's defaults)."""
    return {} if init_std is None else {"kernel_init": nn.initializers.normal(init_std)}


def sample_dropout(x, rate: float, keys, layer: int):
    """Inverted dropout of ``x`` [..., F] with one key per sample (``keys`` [..., 2])."""
    lead = x.shape[:-1]
    flat = jnp.reshape(keys, (-1, keys.shape[-1]))
    if flat.shape[0] != math.prod(lead):
        raise ValueError(f"dropout keys {keys.shape} do not match the batch {lead}")
    keep = jax.vmap(lambda k: jax.random.bernoulli(jax.random.fold_in(k, layer), 1.0 - rate,
                                                   x.shape[-1:]))(flat).reshape(x.shape)
    return jnp.where(keep, x / (1.0 - rate), 0.0)


class MLP(nn.Module):
    """Dense -> LayerNorm -> Mish hidden layers, then a linear (or normed) output layer."""

    hidden: Sequence[int]
    out: int
    dropout: float = 0.0
    norm_output: bool = False
    init_std: float | None = None

    @nn.compact
    def __call__(self, x, train: bool = False, dropout_key=None):
        """``dropout_key`` (optional, [..., 2] uint32, one key per sample): each sample's dropout
        masks are then a pure function of its own key (layer i: ``fold_in(key, i)``), so a
        policy acting with dropout can be re-evaluated later on the very same masks (PPO's
        ratio). Without it, training-mode dropout draws from the module's 'dropout' rng."""
        kw = _kernel(self.init_std)
        for i, h in enumerate(self.hidden):
            x = nn.Dense(h, **kw)(x)
            if self.dropout > 0 and train and dropout_key is not None:
                x = sample_dropout(x, self.dropout, dropout_key, i)
            elif self.dropout > 0:
                x = nn.Dropout(self.dropout, deterministic=not train)(x)
            x = mish(nn.LayerNorm()(x))
        x = nn.Dense(self.out, **kw)(x)
        return nn.LayerNorm()(x) if self.norm_output else x


class ConvStack(nn.Module):
    """TD-MPC2's image encoder (4 conv layers, ReLU), flattened, projected to ``out``."""

    out: int
    init_std: float | None = None

    @nn.compact
    def __call__(self, img):
        kw = _kernel(self.init_std)
        x = img.astype(jnp.float32) / 255.0 - 0.5 if img.dtype == jnp.uint8 else img
        for feat, k, s in ((32, 7, 2), (32, 5, 2), (32, 3, 2), (32, 3, 1)):
            x = nn.relu(nn.Conv(feat, (k, k), (s, s), padding="VALID", **kw)(x))
        x = x.reshape(x.shape[:-3] + (-1,))
        return nn.LayerNorm()(nn.Dense(self.out, **kw)(x))


class TransformerBlock(nn.Module):
    """Pre-LayerNorm encoder block. With ``cls_only`` only token 0 is updated (and returned)."""

    num_heads: int
    ff_dim: int
    cls_only: bool = False
    init_std: float | None = None

    @nn.compact
    def __call__(self, tokens, valid):
        # tokens [B, N, d]; valid [B, N] bool: which tokens may be attended to.
        kw = _kernel(self.init_std)
        d = tokens.shape[-1]
        x = nn.LayerNorm()(tokens)
        q = x[:, :1] if self.cls_only else x
        attn_mask = valid[:, None, None, :]  # [B, heads=1, q, kv]
        h = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, qkv_features=d, **kw)(
            q, x, mask=attn_mask)
        y = (tokens[:, :1] if self.cls_only else tokens) + h
        f = nn.Dense(d, **kw)(nn.gelu(nn.Dense(self.ff_dim, **kw)(nn.LayerNorm()(y))))
        return y + f


class TokenTransformer(nn.Module):
    """Set transformer over [CLS] + tokens (no positional encoding); returns the CLS output."""

    num_blocks: int
    num_heads: int
    ff_dim: int
    init_std: float | None = None

    @nn.compact
    def __call__(self, tokens, valid):
        # tokens [B, N, d] (type embeddings already added); valid [B, N] bool.
        d = tokens.shape[-1]
        cls = self.param("cls", nn.initializers.normal(0.02), (d,))
        x = jnp.concatenate([jnp.broadcast_to(cls, tokens[:, :1].shape), tokens], axis=1)
        valid = jnp.concatenate([jnp.ones_like(valid[:, :1]), valid], axis=1)
        for i in range(self.num_blocks):
            last = i == self.num_blocks - 1
            x = TransformerBlock(self.num_heads, self.ff_dim, cls_only=last,
                                 init_std=self.init_std)(x, valid)
        return nn.LayerNorm()(x[:, 0])


class RME(nn.Module):
    layout: SensorLayout
    cfg: EncoderConfig
    image_specs: tuple[ImageSpec, ...] = ()

    @nn.compact
    def __call__(self, obs, mask, images: Mapping[str, jax.Array] | None = None,
                 image_mask=None, train: bool = False):
        lead = obs.shape[:-1]
        obs, mask = _flatten(obs, lead), _flatten(mask, lead)
        masked = self.layout.zero_failed(obs, mask)
        d, std = self.cfg.d_model, self.cfg.init_std
        if self.cfg.kind == "rme":
            tokens = [MLP(self.cfg.hidden, d, norm_output=True, init_std=std, name="proprio")(
                jnp.concatenate([masked, mask], -1))]
            valid = [jnp.ones(mask.shape[:1] + (1,), bool)]
        else:  # one token per sensor; always-present sensors share one token
            tokens, valid = [], []
            for k, s in enumerate(self.layout.droppable):
                tokens.append(MLP(self.cfg.hidden, d, norm_output=True, init_std=std,
                                  name=f"sensor_{s.name}")(
                    masked[:, list(s.indices)]))
                valid.append(mask[:, k:k + 1] > 0.5)
            fixed = [i for s in self.layout.sensors if not s.droppable for i in s.indices]
            if fixed:
                tokens.append(MLP(self.cfg.hidden, d, norm_output=True, init_std=std,
                                  name="always_present")(
                    obs[:, fixed]))
                valid.append(jnp.ones(mask.shape[:1] + (1,), bool))
        if self.image_specs:
            if images is None:
                raise ValueError(f"encoder expects images {[s.name for s in self.image_specs]}")
            image_mask = (jnp.ones(mask.shape[:1] + (len(self.image_specs),))
                          if image_mask is None else _flatten(image_mask, lead))
            for j, spec in enumerate(self.image_specs):
                img = images[spec.name].reshape((-1,) + spec.shape)
                tokens.append(ConvStack(d, init_std=std, name=f"image_{spec.name}")(img))
                valid.append(image_mask[:, j:j + 1] > 0.5)
        tokens = jnp.stack(tokens, axis=1)  # [B, N, d]
        type_emb = self.param("type_embedding", nn.initializers.normal(0.02), tokens.shape[1:])
        out = TokenTransformer(self.cfg.num_blocks, self.cfg.num_heads, self.cfg.ff_dim, std)(
            tokens + type_emb, jnp.concatenate(valid, axis=1))
        return out.reshape(lead + (d,))


class MaskedMLP(nn.Module):
    """Baselines: zero imputation (``mlp``), Sensor Dropout (``mlp-sd``), network dropout."""

    layout: SensorLayout
    cfg: EncoderConfig

    @nn.compact
    def __call__(self, obs, mask, images=None, image_mask=None, train: bool = False,
                 dropout_key=None):
        if images:
            raise ValueError(f"encoder {self.cfg.kind!r} takes no images; use 'rme'")
        x = self.layout.zero_failed(obs, mask)
        if self.cfg.kind == "mlp-sd":
            x = jnp.concatenate([x, mask], -1)
        rate = self.cfg.netdrop_rate if self.cfg.kind == "mlp-netdrop" else 0.0
        return MLP(self.cfg.hidden, self.cfg.features, dropout=rate, norm_output=True,
                   init_std=self.cfg.init_std)(x, train, dropout_key)


def make_encoder(layout: SensorLayout, cfg: EncoderConfig,
                 image_specs: Sequence[ImageSpec] = ()) -> nn.Module:
    """The encoder module for ``cfg.kind`` (see the module docstring)."""
    if cfg.kind.startswith("rme"):
        return RME(layout, cfg, tuple(image_specs))
    if image_specs:
        raise ValueError(f"encoder {cfg.kind!r} takes no images; use 'rme'")
    return MaskedMLP(layout, cfg)


def mish(x):
    """Mish activation, x * tanh(softplus(x))."""
    return x * jnp.tanh(jax.nn.softplus(x))


def param_count(params) -> int:
    return int(sum(x.size for x in jax.tree.leaves(params)))


def _flatten(x, lead):
    return x.reshape((-1,) + x.shape[len(lead):])
