"""Modality masks: the paper's training dropout and named failures for evaluation.

All functions here are pure. A training mask is a function of a PRNG key only (plus the static
layout and a traced drop probability), so the same key always gives the same mask, batches of
masks come from split keys, and the drop probability can be swept under ``vmap``.

Mask convention (see :mod:`rme_jax.sensors`): float32 ``[..., K]``, one entry per droppable
sensor, 1.0 = present, 0.0 = failed.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from rme_jax.sensors import SensorLayout, UnknownNameError


def sample_training_mask(key: jax.Array, layout: SensorLayout, p) -> jax.Array:
    """One modality-dropout mask, as in Sec. 4 of the paper.

    Choose a random subset of the droppable modalities of random size s ~ U{1, ..., M-1}
    (M = layout.num_modalities, which counts the always-present group when there is one), then
    drop each member of the subset independently with probability ``p``. Without an
    always-present group s <= K-1, so at least one sensor always remains; with one, every
    droppable sensor may drop and the always-present group remains.

    Args:
      key: PRNG key.
      layout: static sensor layout.
      p: drop probability of a subset member (float or traced scalar).
    Returns:
      mask [K] float32.
    """
    k_perm, k_size, k_drop = jax.random.split(key, 3)
    num = layout.num_droppable
    size = jax.random.randint(k_size, (), 1, layout.num_modalities)  # in [1, M-1]
    rank = jax.random.permutation(k_perm, num)  # rank[i] = position of sensor i in a shuffle
    in_subset = rank < size
    drop = in_subset & jax.random.bernoulli(k_drop, p, (num,))
    return 1.0 - drop.astype(jnp.float32)


def sample_training_masks(key: jax.Array, layout: SensorLayout, p, num: int) -> jax.Array:
    """``num`` independent masks [num, K], one per split key."""
    keys = jax.random.split(key, num)
    return jax.vmap(lambda k: sample_training_mask(k, layout, p))(keys)


def maybe_sample_masks(key: jax.Array, layout: SensorLayout, p, num: int, enabled: bool):
    """Training masks when modality dropout is ``enabled`` (static), else all-present masks."""
    if not enabled:
        return jnp.ones((num, layout.num_droppable), jnp.float32)
    return sample_training_masks(key, layout, p, num)


# --- named failures ----------------------------------------------------------------------------
def failure_names(layout: SensorLayout) -> tuple[str, ...]:
    """Every name ``failure_mask`` accepts as one item."""
    return ("none", "all") + layout.droppable_names


def failure_mask(layout: SensorLayout, spec: str | Sequence[str]) -> np.ndarray:
    """Mask [K] for a failure spec: 'none', 'all', a sensor name, or a comma-separated list.

    Raises UnknownNameError listing the valid names on anything else (including sensors that
    exist but never fail in this environment).
    """
    items = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else list(spec)
    items = [s for s in items if s]
    if not items:
        raise ValueError(f"empty failure spec; valid: {', '.join(failure_names(layout))}")
    mask = layout.full_mask()
    for item in items:
        if item == "none":
            continue
        if item == "all":
            mask[:] = 0.0
            continue
        if item not in layout.droppable_names:
            raise UnknownNameError("failable sensor", item, failure_names(layout))
        mask[layout.mask_index(item)] = 0.0
    return mask


def failure_set(layout: SensorLayout, spec: str) -> list[tuple[str, np.ndarray]]:
    """Named masks for an evaluation request; 'each' expands to every single-sensor failure.

    A comma-separated spec ('left_shin,right_shin') is one combined failure.
    """
    if spec.strip() == "each":
        return [(n, failure_mask(layout, n)) for n in layout.droppable_names]
    return [(spec.strip(), failure_mask(layout, spec))]


def single_failure_masks(layout: SensorLayout, include_none: bool = True) -> tuple[list[str], np.ndarray]:
    """Names and stacked masks [F, K] of 'none' (optional) and each single-sensor failure."""
    names = (["none"] if include_none else []) + list(layout.droppable_names)
    return names, np.stack([failure_mask(layout, n) for n in names])


# --- applying a mask ---------------------------------------------------------------------------
def apply_mask(obs: jax.Array, mask: jax.Array, layout: SensorLayout) -> tuple[jax.Array, jax.Array]:
    """Zero the entries of failed sensors (the paper's fixed in-distribution imputation).

    Args:
      obs: [..., obs_size]; mask: [..., K] (broadcast against obs's leading dims).
    Returns:
      (masked obs [..., obs_size], the mask).
    """
    if obs.shape[-1] != layout.obs_size:
        raise ValueError(f"observation has {obs.shape[-1]} entries, layout expects {layout.obs_size}")
    if mask.shape[-1] != layout.num_droppable:
        raise ValueError(f"mask has {mask.shape[-1]} entries, layout has {layout.num_droppable} droppable sensors")
    return layout.zero_failed(obs, mask), mask
