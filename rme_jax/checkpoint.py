"""Checkpoints of the whole training state (orbax), with clear errors on bad input.

A checkpoint holds the full ``TrainState`` pytree (parameters, optimiser state, normaliser,
env and rollout state, replay, RNG key, counters), so a resumed run continues the *same* run,
plus a JSON ``meta`` record (environment, algorithm, config, a signature of the state's tree
structure). Saves are synchronous and atomic: orbax writes into a temporary directory and
renames it when complete, so a save interrupted midway leaves the previous checkpoints usable
and is ignored on restore.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable, or belongs to another env / network."""


class SignatureMismatch(CheckpointError):
    """The checkpoint holds a state of another structure (network, config or code version)."""


def tree_signature(tree) -> list[str]:
    """'path: shape dtype' for every leaf: two states restore into each other iff equal."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return [f"{jax.tree_util.keystr(p)}: {tuple(np.shape(x))} {np.dtype(x.dtype).name}"
            for p, x in leaves]


class Checkpointer:
    def __init__(self, directory: str, max_to_keep: int = 3):
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                               enable_async_checkpointing=False)
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def steps(self) -> list[int]:
        self._manager.reload()
        return sorted(self._manager.all_steps())

    def latest_step(self) -> int | None:
        steps = self.steps()
        return steps[-1] if steps else None

    def save(self, step: int, state: Any, meta: dict[str, Any]) -> None:
        meta = dict(meta, signature=tree_signature(state), step=int(step))
        self._manager.reload()  # the directory may have changed since (a resume sets steps aside)
        self._manager.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(_payload(state)), meta=ocp.args.JsonSave(meta)), force=True)
        self._manager.wait_until_finished()

    def read_meta(self, step: int | None = None) -> dict[str, Any]:
        step = self.resolve_step(step)
        try:
            out = self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        except Exception as e:  # orbax raises many types for damaged files
            raise self._unreadable(step, e) from e
        return dict(out["meta"])

    def restore(self, like: Any, step: int | None = None,
                expect: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Restore into the structure of ``like`` (a state or its abstract shapes).

        ``expect`` maps meta keys (e.g. 'env', 'algo', 'network') to required values; any
        difference, or a different tree signature, raises CheckpointError saying what differs.
        """
        step = self.resolve_step(step)
        meta = self.read_meta(step)
        for key, want in (expect or {}).items():
            have = meta.get(key)
            if have != want:
                raise CheckpointError(
                    f"checkpoint {self._path(step)} was made with {key}={_short(have)}, but this "
                    f"run has {key}={_short(want)}; use a matching run or start a new one")
        sig = tree_signature(like)
        saved = meta.get("signature")
        if saved is not None and saved != sig:
            diffs = [f"  saved {a!r} vs expected {b!r}" for a, b in zip(saved, sig) if a != b]
            if len(saved) != len(sig):
                diffs.insert(0, f"  {len(saved)} arrays saved vs {len(sig)} expected")
            raise SignatureMismatch(
                f"checkpoint {self._path(step)} does not match this network/config:\n"
                + "\n".join(diffs[:8]))
        abstract = jax.tree.map(_restore_target, _payload(like))
        try:
            out = self._manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract)))
        except Exception as e:
            raise self._unreadable(step, e) from e
        return _unpayload(like, out["state"]), meta

    # --- helpers -----------------------------------------------------------------------------
    def _path(self, step: int) -> str:
        return os.path.join(self.directory, str(step))

    def resolve_step(self, step: int | None) -> int:
        """``step`` if this directory holds it (None: the latest), else CheckpointError."""
        steps = self.steps()
        if not steps:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        if step is None:
            return steps[-1]
        if step not in steps:
            raise CheckpointError(f"no checkpoint at step {step} in {self.directory}; "
                                  f"available: {steps}")
        return step

    def _unreadable(self, step: int, err: Exception) -> CheckpointError:
        others = [s for s in self.steps() if s != step]
        hint = (f" Earlier checkpoints kept: {others}; resume from one with --resume-step."
                if others else "")
        return CheckpointError(f"checkpoint {self._path(step)} is unreadable "
                               f"({type(err).__name__}: {str(err)[:200]}).{hint}")


def _restore_target(x) -> jax.ShapeDtypeStruct:
    """Where a leaf is restored: the sharding of ``like``'s leaf if it has one, else the default
    device. Never the sharding recorded in the checkpoint, so a run saved on a GPU (or on more
    devices) restores on a CPU-only machine."""
    sharding = getattr(x, "sharding", None)
    if sharding is None:
        sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=sharding)


def _payload(tree) -> dict[str, Any]:
    """The non-empty leaves by position (orbax refuses zero-size arrays, which MJX data has)."""
    leaves = jax.tree.leaves(tree)
    return {f"leaf_{i:05d}": x for i, x in enumerate(leaves) if np.size(x) > 0}


def _unpayload(like, payload: dict[str, Any]):
    leaves, treedef = jax.tree.flatten(like)
    out = [payload[f"leaf_{i:05d}"] if np.size(x) > 0 else jnp.zeros(np.shape(x), x.dtype)
           for i, x in enumerate(leaves)]
    return jax.tree.unflatten(treedef, out)


def _short(x, n: int = 120) -> str:
    s = repr(x)
    return s if len(s) <= n else s[:n] + "..."
