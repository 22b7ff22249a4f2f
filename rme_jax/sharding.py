"""Data parallelism over local devices through JAX's SPMD partitioner (no pmap).

A 1-D mesh with axis ``'env'`` spans the devices. Every leaf of the training state that is
batched over environments is sharded along its env axis; everything else (parameters,
optimiser state, normaliser, keys, counters) is replicated. The compiler then partitions the
jitted training chunk: each device steps its slice of the environments, and the gradient means
over minibatches become all-reduces over NCCL (GPU) or the host (CPU). With one device this is
a no-op and the program is the single-device program.

A trainer declares which top-level fields of its state are env-batched, and on which axis, in
``trainer.shard_axes`` (e.g. PPO: ``{'rollout': 0}``); inside its step it may call
``trainer.constrain_envs(x)`` on freshly built env-batched arrays so they are created sharded.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = "env"


def make_mesh(num_devices: int | None = None) -> Mesh | None:
    """A mesh over the first ``num_devices`` local devices (all when None); None for one."""
    devices = jax.local_devices()
    n = len(devices) if num_devices is None else num_devices
    if n > len(devices):
        raise ValueError(f"asked for {n} devices, {len(devices)} present: {devices}")
    return None if n <= 1 else Mesh(np.asarray(devices[:n]), (AXIS,))


def check_divisible(num_envs: int, mesh: Mesh | None) -> None:
    if mesh is not None and num_envs % mesh.size:
        raise ValueError(f"num_envs = {num_envs} must be divisible by the {mesh.size} devices")


def state_shardings(state, mesh: Mesh, shard_axes: dict[str, int], lead: int = 1):
    """NamedShardings for a (seed-stacked) state: env axes sharded, the rest replicated.

    ``lead`` is the number of leading axes added in front of the trainer's own state (the seed
    axis of rme_jax.driver).
    """
    replicated = NamedSharding(mesh, P())

    def for_field(name, value):
        if name not in shard_axes:
            return jax.tree.map(lambda _: replicated, value)
        axis = lead + shard_axes[name]

        def spec(x):
            parts = [None] * np.ndim(x)
            parts[axis] = AXIS
            return NamedSharding(mesh, P(*parts))

        return jax.tree.map(spec, value)

    fields = {f.name: for_field(f.name, getattr(state, f.name)) for f in dataclasses.fields(state)}
    return state.replace(**fields)


def constrain_envs(x, mesh: Mesh | None, axis: int = 0):
    """Constrain env-batched leaves of ``x`` (env axis ``axis``) to be sharded over the mesh."""
    if mesh is None:
        return x

    def one(a):
        parts = [None] * a.ndim
        parts[axis] = AXIS
        return jax.lax.with_sharding_constraint(a, NamedSharding(mesh, P(*parts)))

    return jax.tree.map(one, x)
