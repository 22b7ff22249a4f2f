"""TD-MPC2's implicit world model as one Flax module, with a replaceable (RME) encoder.

Vocabulary as the official ``common/world_model.py``: ``encode`` (obs, mask -> latent z),
``next`` (z, a -> z'), ``reward`` (z, a -> reward logits), ``pi`` (z -> Gaussian prior), ``q``
(z, a -> logits of every Q head). Layers are Dense -> LayerNorm -> Mish (official
``NormedLinear``); latents end in LayerNorm + SimNorm (groups of 8); reward and Q heads predict
logits over 101 symlog bins and start at zero weights; the 5 Q heads are one ``nn.vmap``-ed MLP
with dropout 0.01 after the first layer. Dense weights start at N(0, 0.02), biases at zero, as the
official ``weight_init`` (its trunc_normal truncates at +-2 absolute, so effectively untruncated).

Parameter groups (top-level keys of ``params``): ``encoder``, ``dynamics``, ``reward_head``,
``qs`` (the world-model optimiser, encoder at a scaled learning rate) and ``pi_head`` (the policy
optimiser). Target Q heads are a copy of ``params['qs']`` swapped in with :func:`with_q`.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from rme_jax.encoder import make_encoder, mish
from rme_jax.masks import apply_mask
from rme_jax.sensors import SensorLayout
from rme_jax.tdmpc2 import math
from rme_jax.tdmpc2.config import Config

_W_INIT = nn.initializers.normal(0.02)
_LN_EPS = 1e-5  # torch's LayerNorm default, which the official model uses


class MLP(nn.Module):
    """TD-MPC2's ``mlp``: hidden Dense -> [Dropout on the first] -> LayerNorm -> Mish, then a
    linear output, or Dense -> LayerNorm -> SimNorm when ``simnorm_dim`` is set."""

    hidden: Sequence[int]
    out: int
    dropout: float = 0.0
    simnorm_dim: int | None = None
    zero_output: bool = False

    @nn.compact
    def __call__(self, x, train: bool = False):
        for i, h in enumerate(self.hidden):
            x = nn.Dense(h, kernel_init=_W_INIT)(x)
            if i == 0 and self.dropout > 0:
                x = nn.Dropout(self.dropout, deterministic=not train)(x)
            x = mish(nn.LayerNorm(epsilon=_LN_EPS)(x))
        init = nn.initializers.zeros if self.zero_output else _W_INIT
        x = nn.Dense(self.out, kernel_init=init)(x)
        if self.simnorm_dim:
            x = math.simnorm(nn.LayerNorm(epsilon=_LN_EPS)(x), self.simnorm_dim)
        return x


class LatentEncoder(nn.Module):
    """Observation + mask -> latent on the simplex product.

    ``mlp`` kinds with ``hidden=(256,)`` are the official TD-MPC2 state encoder (obs -> 256 ->
    latent, LayerNorm) on the zero-imputed observation, then SimNorm. ``rme`` kinds run the RME
    (rme_jax.encoder) and project its CLS features to the latent: Dense -> LayerNorm -> SimNorm.
    """

    layout: SensorLayout
    cfg: Config

    @nn.compact
    def __call__(self, obs, mask, train: bool = False):
        c = self.cfg
        if c.encoder.kind.startswith("rme"):
            features = make_encoder(self.layout, c.encoder)(obs, mask, train=train)
            x = nn.Dense(c.latent_dim, kernel_init=_W_INIT)(features)
            return math.simnorm(nn.LayerNorm(epsilon=_LN_EPS)(x), c.simnorm_dim)
        enc = dataclasses.replace(c.encoder, out_dim=c.latent_dim)
        return math.simnorm(make_encoder(self.layout, enc)(obs, mask, train=train), c.simnorm_dim)


class WorldModel(nn.Module):
    cfg: Config
    layout: SensorLayout
    action_dim: int

    def setup(self):
        c = self.cfg
        hidden = (c.mlp_dim, c.mlp_dim)
        self.encoder = LatentEncoder(self.layout, c)
        self.dynamics = MLP(hidden, c.latent_dim, simnorm_dim=c.simnorm_dim)
        self.reward_head = MLP(hidden, c.num_bins, zero_output=True)
        self.pi_head = MLP(hidden, 2 * self.action_dim)
        ensemble = nn.vmap(MLP, variable_axes={"params": 0},
                           split_rngs={"params": True, "dropout": True},
                           in_axes=None, out_axes=0, axis_size=c.num_q)
        self.qs = ensemble(hidden, c.num_bins, dropout=c.q_dropout, zero_output=True)

    def encode(self, obs, mask, train: bool = False):
        """obs [..., obs_size], mask [..., K] -> z [..., latent]. Failed sensors read as zeros."""
        obs, mask = apply_mask(obs, mask, self.layout)
        return self.encoder(obs, mask, train)

    def next(self, z, a):
        """Latent dynamics: z [..., latent], a [..., A] -> z' [..., latent]."""
        return self.dynamics(jnp.concatenate([z, a], -1))

    def reward(self, z, a):
        """Reward logits [..., num_bins] of taking a in z."""
        return self.reward_head(jnp.concatenate([z, a], -1))

    def pi(self, z):
        """Policy prior before squashing: (mean [..., A], log_std [..., A] in [min, max])."""
        mu, log_std = jnp.split(self.pi_head(z), 2, axis=-1)
        return mu, math.squash_log_std(log_std, self.cfg.log_std_min, self.cfg.log_std_max)

    def q(self, z, a, train: bool = False):
        """Logits of every Q head: [num_q, ..., num_bins]. ``train`` enables dropout."""
        return self.qs(jnp.concatenate([z, a], -1), train)

    def __call__(self, obs, mask, a):
        """Touches every sub-module (for ``init``); returns the Q logits at (encode(obs), a)."""
        z = self.encode(obs, mask)
        self.reward(z, a)
        self.pi(z)
        return self.q(self.next(z, a), a)


@struct.dataclass
class PolicySample:
    action: jax.Array  # [..., A] squashed sample
    mean: jax.Array  # [..., A] squashed mean
    log_prob: jax.Array  # [...] of the squashed sample
    scaled_entropy: jax.Array  # [...] the official entropy term (see sample_policy)


def sample_policy(model: WorldModel, params, z, key) -> PolicySample:
    """Reparameterised tanh-Gaussian sample of the prior at z [..., latent].

    ``scaled_entropy`` is the official term: the squashed log-prob rescaled so it equals the
    *pre-squash* Gaussian log-prob times the action dimension, negated; the official policy loss
    weighs it by entropy_coef (1e-4).
    """
    mu, log_std = model.apply({"params": params}, z, method=WorldModel.pi)
    eps = jax.random.normal(key, mu.shape)
    log_prob = math.gaussian_logprob(eps, log_std)
    scaled_log_prob = log_prob * mu.shape[-1]
    mean, action, log_prob = math.squash(mu, mu + eps * jnp.exp(log_std), log_prob)
    scale = scaled_log_prob / (log_prob + 1e-8)
    return PolicySample(action, mean, log_prob, -log_prob * scale)


def with_q(params, q_params):
    """``params`` with the Q heads replaced (e.g. by the target heads)."""
    return {**params, "qs": q_params}


def q_value(model: WorldModel, params, z, a, key, reduce: str, train: bool = False,
            dropout_key=None):
    """Scalar Q [...] from two distinct random heads, reduced by 'min' or 'avg' (official).

    Only the two drawn heads are evaluated (their parameters are gathered from the stacked
    ensemble), which is the official result at 2/num_q of the cost.
    """
    c = model.cfg
    pair = jax.random.choice(key, c.num_q, (2,), replace=False)
    heads = jax.tree.map(lambda x: x[pair], params["qs"])
    head = MLP((c.mlp_dim, c.mlp_dim), c.num_bins, dropout=c.q_dropout, zero_output=True)
    za = jnp.concatenate([z, a], -1)

    def one(p, k):
        return head.apply({"params": p}, za, train, rngs={"dropout": k} if train else {})

    keys = jax.random.split(dropout_key if train else key, 2)
    values = math.two_hot_inv(jax.vmap(one)(heads, keys), bins(c))
    return values.min(0) if reduce == "min" else values.mean(0)


def bins(cfg: Config) -> math.Bins:
    return math.Bins(cfg.num_bins, cfg.vmin, cfg.vmax)


def init_params(model: WorldModel, key, obs_size: int):
    """Parameters of ``model`` for a single (unbatched) observation layout."""
    k_params, k_drop = jax.random.split(key)
    obs = jnp.zeros((1, obs_size))
    mask = jnp.ones((1, model.layout.num_droppable))
    a = jnp.zeros((1, model.action_dim))
    return jax.jit(model.init)({"params": k_params, "dropout": k_drop}, obs, mask, a)["params"]
