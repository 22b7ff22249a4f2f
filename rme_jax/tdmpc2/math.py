"""Small pure helpers of TD-MPC2: discrete regression in symlog space, SimNorm, the squashed
Gaussian policy, and the running Q scale.

Facts follow the official TD-MPC2 (``tdmpc2/common/math.py``, ``layers.py``, ``scale.py``): 101 bins
evenly spaced over [-10, 10] in symlog space, soft two-hot targets, a cross-entropy against them,
SimNorm over groups of 8, log-std squashed into [-10, 2] by a tanh, and a 5-95 percentile scale
tracked by an EMA with rate tau. Every function works on arbitrary leading dimensions.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

_LOG_SQRT_2PI = 0.9189385332046727  # log(sqrt(2 pi))


@dataclasses.dataclass(frozen=True)
class Bins:
    """Static description of the discrete-regression support (in symlog space)."""

    num: int = 101
    vmin: float = -10.0
    vmax: float = 10.0

    @property
    def size(self) -> float:
        return (self.vmax - self.vmin) / (self.num - 1)

    def centres(self) -> jax.Array:
        return jnp.linspace(self.vmin, self.vmax, self.num)


def symlog(x):
    """sign(x) log(1 + |x|)."""
    return jnp.sign(x) * jnp.log1p(jnp.abs(x))


def symexp(x):
    """Inverse of symlog: sign(x) (exp|x| - 1)."""
    return jnp.sign(x) * jnp.expm1(jnp.abs(x))


def two_hot(x, bins: Bins = Bins()):
    """Scalars [...] -> soft two-hot targets [..., bins.num] over symlog(x), clipped to the support.

    The mass splits between the two neighbouring bins in proportion to closeness, so
    ``sum(two_hot(x) * centres) == clip(symlog(x))`` exactly.
    """
    y = jnp.clip(symlog(x), bins.vmin, bins.vmax)
    pos = (y - bins.vmin) / bins.size
    low = jnp.floor(pos)
    frac = (pos - low)[..., None]
    low = low.astype(jnp.int32)
    # As in the official code the upper neighbour wraps modulo num: at y == vmax frac is 0, so
    # the wrapped bin receives no mass.
    return ((1.0 - frac) * jax.nn.one_hot(low, bins.num)
            + frac * jax.nn.one_hot((low + 1) % bins.num, bins.num))


def two_hot_inv(logits, bins: Bins = Bins()):
    """Logits [..., bins.num] -> scalars [...]: symexp of the softmax-expected bin centre."""
    return symexp(jnp.sum(jax.nn.softmax(logits, axis=-1) * bins.centres(), axis=-1))


def soft_ce(logits, target, bins: Bins = Bins()):
    """Cross-entropy [...] of logits [..., bins.num] against the two-hot encoding of target."""
    return -jnp.sum(two_hot(target, bins) * jax.nn.log_softmax(logits, axis=-1), axis=-1)


def simnorm(x, group: int = 8):
    """Simplicial normalisation: softmax over consecutive groups of ``group`` features."""
    shape = x.shape
    if shape[-1] % group:
        raise ValueError(f"SimNorm groups of {group} do not divide {shape[-1]} features")
    x = x.reshape(shape[:-1] + (shape[-1] // group, group))
    return jax.nn.softmax(x, axis=-1).reshape(shape)


def squash_log_std(x, low: float = -10.0, high: float = 2.0):
    """Unbounded network output -> log-std in [low, high] through a tanh."""
    return low + 0.5 * (high - low) * (jnp.tanh(x) + 1.0)


def gaussian_logprob(eps, log_std):
    """log N(mu + eps * std | mu, std), summed over the last (action) axis -> [...]."""
    return jnp.sum(-0.5 * eps ** 2 - log_std - _LOG_SQRT_2PI, axis=-1)


def squash(mean, action, log_prob):
    """tanh-squash mean and sample, correcting the sample's log-prob by log|d tanh / dx|.

    The 1e-6 and the relu keep the log finite where tanh saturates (as the official code does).
    """
    action = jnp.tanh(action)
    log_prob = log_prob - jnp.sum(jnp.log(jax.nn.relu(1.0 - action ** 2) + 1e-6), axis=-1)
    return jnp.tanh(mean), action, log_prob


def percentile_range(x, low: float = 5.0, high: float = 95.0):
    """Inter-percentile range over the leading axis of x [N, ...] (linear interpolation)."""
    lo, hi = jnp.percentile(x, jnp.array([low, high]), axis=0, method="linear")
    return hi - lo


def update_scale(value, x, tau: float):
    """Running Q scale: EMA (rate tau) of max(1, P95(x) - P5(x)) over a batch of values x [N]."""
    target = jnp.maximum(percentile_range(jax.lax.stop_gradient(x)), 1.0)
    return value + tau * (target - value)


def discount_heuristic(episode_length: int, denom: float = 5.0, low: float = 0.95,
                       high: float = 0.995) -> float:
    """TD-MPC2's discount from the episode length: (L/denom - 1) / (L/denom), clipped."""
    frac = episode_length / denom
    return float(min(max((frac - 1.0) / frac, low), high))
