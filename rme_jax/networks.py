"""Policy and value networks for PPO: encoder -> (LSTM) -> MLP -> tanh-Gaussian.

Shapes: B = batch of sequences, T = time, O = observation size, K = mask size, A = actions.
All networks take sequences [B, T, ...]; acting in an environment uses T = 1.
"""

from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from rme_jax.encoder import EncoderConfig, make_encoder
from rme_jax.sensors import SensorLayout

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class _LSTMStep(nn.Module):
    """One time step of a stack of LSTM cells; the state is zeroed where ``first`` is set."""

    features: int
    num_layers: int

    @nn.compact
    def __call__(self, carry, inputs):
        x, first = inputs  # x [B, F], first [B]
        new_carry = []
        for i in range(self.num_layers):
            state = jax.tree.map(lambda a: jnp.where(first[:, None], 0.0, a), carry[i])
            state, x = nn.OptimizedLSTMCell(self.features, name=f"lstm_{i}")(state, x)
            new_carry.append(state)
        return tuple(new_carry), x


ScanLSTM = nn.scan(_LSTMStep, variable_broadcast="params", split_rngs={"params": False},
                   in_axes=1, out_axes=1)


def lstm_init_carry(batch: int, features: int, num_layers: int):
    zeros = jnp.zeros((batch, features))
    return tuple((zeros, zeros) for _ in range(num_layers))


class Actor(nn.Module):
    """Encoder (RME or a baseline) -> optional LSTM -> MLP -> (loc, scale) of a Gaussian in
    pre-tanh space; actions are tanh of a sample."""

    layout: SensorLayout
    encoder: EncoderConfig
    hidden: Sequence[int]
    action_size: int
    lstm_size: int = 0  # 0: feed-forward policy
    lstm_layers: int = 2
    min_scale: float = 1e-3

    @nn.compact
    def __call__(self, obs, mask, first=None, carry=None, train: bool = False, dropout_key=None):
        """``dropout_key`` [..., 2]: per-sample keys of the network-dropout masks (the
        ``mlp-netdrop`` encoder; see ``encoder.MLP``)."""
        extra = {} if dropout_key is None else {"dropout_key": dropout_key}
        z = make_encoder(self.layout, self.encoder)(obs, mask, train=train, **extra)
        if self.lstm_size:
            carry, z = ScanLSTM(self.lstm_size, self.lstm_layers, name="lstm")(carry, (z, first))
        for h in self.hidden:
            z = nn.swish(nn.Dense(h)(z))
        out = nn.Dense(2 * self.action_size, kernel_init=nn.initializers.variance_scaling(
            0.01, "fan_in", "uniform"))(z)
        loc, raw_scale = jnp.split(out, 2, axis=-1)
        return loc, jax.nn.softplus(raw_scale) + self.min_scale, carry

    def init_carry(self, batch: int):
        return lstm_init_carry(batch, self.lstm_size, self.lstm_layers) if self.lstm_size else ()


class Critic(nn.Module):
    """State-value MLP. Input: the full observation (privileged critic) or [masked obs, mask]."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.swish(nn.Dense(h)(x))
        return nn.Dense(1)(x)[..., 0]


# --- tanh-Gaussian helpers ----------------------------------------------------------------------
def gaussian_log_prob(u, loc, scale):
    """log N(u; loc, scale) summed over the action axis (pre-tanh space)."""
    z = (u - loc) / scale
    return jnp.sum(-0.5 * z * z - jnp.log(scale) - LOG_SQRT_2PI, axis=-1)


def tanh_log_det_jacobian(u):
    """sum log |d tanh(u) / du| = sum 2 (log 2 - u - softplus(-2u)), numerically stable."""
    return jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def tanh_gaussian_log_prob(u, loc, scale):
    """log-density of the action tanh(u)."""
    return gaussian_log_prob(u, loc, scale) - tanh_log_det_jacobian(u)


def gaussian_entropy(scale):
    return jnp.sum(0.5 + LOG_SQRT_2PI + jnp.log(scale), axis=-1)


def tanh_gaussian_entropy(loc, scale, key):
    """One-sample estimate of the entropy of the action tanh(u), u ~ N(loc, scale):
    H[tanh(u)] = H[u] + E[log |d tanh(u)/du|], the expectation taken at a reparameterised sample.

    Unlike the pre-tanh Gaussian entropy, this does not grow without bound as the scale grows:
    a saturated tanh has a log-Jacobian that falls as fast as the Gaussian entropy rises.
    """
    u = loc + scale * jax.random.normal(key, loc.shape)
    return gaussian_entropy(scale) + tanh_log_det_jacobian(u)
