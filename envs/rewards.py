"""Shaped-reward helpers (the DeepMind Control ``tolerance`` family), in jax.numpy."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def _sigmoid(x, value_at_1: float, sigmoid: str):
    """Maps a distance x >= 0 (in units of the margin) to (0, 1], equal to value_at_1 at x = 1."""
    if sigmoid == "gaussian":
        scale = np.sqrt(-2.0 * np.log(value_at_1))
        return jnp.exp(-0.5 * (x * scale) ** 2)
    if sigmoid == "linear":
        scaled = x * (1.0 - value_at_1)
        return jnp.where(jnp.abs(scaled) < 1.0, 1.0 - scaled, 0.0)
    if sigmoid == "quadratic":
        scaled = x * np.sqrt(1.0 - value_at_1)
        return jnp.where(jnp.abs(scaled) < 1.0, 1.0 - scaled**2, 0.0)
    if sigmoid == "long_tail":
        scale = np.sqrt(1.0 / value_at_1 - 1.0)
        return 1.0 / ((x * scale) ** 2 + 1.0)
    raise ValueError(f"unknown sigmoid {sigmoid!r}; valid: gaussian, linear, quadratic, long_tail")


def tolerance(x, bounds=(0.0, 0.0), margin: float = 0.0, sigmoid: str = "gaussian",
              value_at_margin: float = 0.1):
    """1 inside ``bounds``; outside, decays with the distance to the nearest bound over ``margin``.

    Same definition as dm_control.utils.rewards.tolerance.
    """
    lower, upper = bounds
    if lower > upper:
        raise ValueError("lower bound must be <= upper bound")
    if margin < 0:
        raise ValueError("margin must be non-negative")
    x = jnp.asarray(x)
    in_bounds = (lower <= x) & (x <= upper)
    if margin == 0:
        return jnp.where(in_bounds, 1.0, 0.0)
    d = jnp.where(x < lower, lower - x, x - upper) / margin
    return jnp.where(in_bounds, 1.0, _sigmoid(d, value_at_margin, sigmoid))
