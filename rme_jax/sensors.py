"""Sensor layouts: the one place where an environment says what its observation is made of.

Every environment declares its flat observation vector once, as an ordered list of named
sensors (a *modality* in the paper's words). Masks, encoders, ``--fail`` names, sweeps and plots
all read that declaration; nothing else in the project hard-codes observation indices.

A mask over a layout is a float vector with one entry per *droppable* sensor, in declaration
order: 1.0 = present, 0.0 = failed. Sensors that never fail (Cassie's IMU and motor encoders)
have no mask entry; together they form the layout's *always-present group*, which counts as one
modality when the paper's dropout scheme picks how many modalities may drop.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np


class UnknownNameError(ValueError):
    """A name (sensor, environment, algorithm ...) that is not registered; lists the valid ones."""

    def __init__(self, kind: str, name: str, valid: Sequence[str]):
        self.kind, self.name, self.valid = kind, name, tuple(valid)
        super().__init__(f"unknown {kind} {name!r}; valid {kind}s: {', '.join(self.valid)}")


@dataclasses.dataclass(frozen=True)
class Sensor:
    """One named sensor: which entries of the flat observation it owns and whether it can fail."""

    name: str
    indices: tuple[int, ...]
    droppable: bool = True
    description: str = ""

    @property
    def dims(self) -> int:
        return len(self.indices)


@dataclasses.dataclass(frozen=True)
class SensorLayout:
    """An ordered, validated set of sensors that exactly covers an observation of ``obs_size``."""

    sensors: tuple[Sensor, ...]
    obs_size: int

    def __post_init__(self):
        names = [s.name for s in self.sensors]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate sensor names in layout: {names}")
        owned = sorted(i for s in self.sensors for i in s.indices)
        if owned != list(range(self.obs_size)):
            raise ValueError(
                f"sensor indices must cover 0..{self.obs_size - 1} exactly once, got {owned}")
        if not any(s.droppable for s in self.sensors):
            raise ValueError("a layout needs at least one droppable sensor")
        reserved = {"none", "all", "each"}
        if reserved & set(names):
            raise ValueError(f"sensor names may not be one of {sorted(reserved)}")

    # --- names -------------------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.sensors)

    @property
    def droppable(self) -> tuple[Sensor, ...]:
        return tuple(s for s in self.sensors if s.droppable)

    @property
    def droppable_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.droppable)

    @property
    def num_droppable(self) -> int:
        """K: the length of a mask vector."""
        return len(self.droppable)

    @property
    def has_fixed_group(self) -> bool:
        return any(not s.droppable for s in self.sensors)

    @property
    def num_modalities(self) -> int:
        """M of the paper: droppable sensors plus one for the always-present group, if any."""
        return self.num_droppable + int(self.has_fixed_group)

    def sensor(self, name: str) -> Sensor:
        for s in self.sensors:
            if s.name == name:
                return s
        raise UnknownNameError("sensor", name, self.names)

    def mask_index(self, name: str) -> int:
        """Position of a droppable sensor in a mask vector."""
        s = self.sensor(name)
        if not s.droppable:
            raise ValueError(
                f"sensor {name!r} never fails in this environment; droppable sensors: "
                f"{', '.join(self.droppable_names)}")
        return self.droppable_names.index(name)

    # --- static index helpers (numpy, so they stay constants under jit) ----------------------
    @property
    def dim_owner(self) -> np.ndarray:
        """[obs_size] int: mask position owning each observation entry, K for always-present."""
        owner = np.full(self.obs_size, self.num_droppable, dtype=np.int32)
        for k, s in enumerate(self.droppable):
            owner[list(s.indices)] = k
        return owner

    def expand(self, mask):
        """Per-sensor mask [..., K] -> per-entry mask [..., obs_size] (works on numpy and jax)."""
        if mask.shape[-1] != self.num_droppable:  # a gather would clamp, not fail
            raise ValueError(f"mask has {mask.shape[-1]} entries; this layout has "
                             f"{self.num_droppable} droppable sensors "
                             f"({', '.join(self.droppable_names)})")
        xp = _array_module(mask)
        ones = xp.ones(mask.shape[:-1] + (1,), dtype=mask.dtype)
        return xp.concatenate([mask, ones], axis=-1)[..., self.dim_owner]

    def zero_failed(self, obs, mask):
        """obs [..., obs_size] with the entries of failed sensors set to 0 (``mask`` [..., K]).

        A select, not a product: a failed sensor may read NaN or inf, and NaN * 0 is NaN."""
        keep = self.expand(mask) > 0.5
        xp = _array_module(obs) if isinstance(keep, np.ndarray) else _array_module(keep)
        return xp.where(keep, obs, xp.zeros((), obs.dtype))

    def full_mask(self, dtype=np.float32) -> np.ndarray:
        return np.ones((self.num_droppable,), dtype=dtype)

    def slices(self) -> dict[str, np.ndarray]:
        return {s.name: np.asarray(s.indices, dtype=np.int32) for s in self.sensors}

    def describe(self) -> str:
        rows = [f"{'sensor':<16}{'dims':>5}  {'droppable':<10}indices"]
        for s in self.sensors:
            rows.append(f"{s.name:<16}{s.dims:>5}  {str(s.droppable):<10}{list(s.indices)}")
        return "\n".join(rows)


def _array_module(x):
    if isinstance(x, np.ndarray):
        return np
    import jax.numpy as jnp

    return jnp
