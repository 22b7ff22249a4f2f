"""Replay on the device: per-env streams of transitions, sampled as windows within one episode.

Layout. Every field is stored ``[capacity, num_envs, ...]``: all envs step together, so one write
head (a row index) serves every stream and ``add`` writes one row. A row of env j holds one
transition of that env: the observation before the action, the action, the reward, whether the
episode terminated (a true end, not a time limit), the observation after the action, the mask
the behaviour policy acted with, and the env's episode id (a counter per env).

Storing ``next_obs`` beside ``obs`` keeps the last observation of every episode (auto-reset
would otherwise replace it), so a window of ``horizon`` rows gives the ``horizon + 1``
observations of a TD-MPC2 sequence, and an episode of L steps gives L - horizon + 1 windows --
the same as the official buffer, which stores L + 1 observations per episode.

Sampling draws windows uniformly among the valid ones: start offsets are drawn uniformly from the
written rows with room for ``horizon`` rows before the write head (so no window crosses the head,
before or after wrap-around), and a window is valid when its first and last rows carry the same
episode id (ids only grow along a stream, so equal ends mean one episode). Invalid draws are
replaced by valid ones from an oversampled candidate set: the accepted draws are i.i.d. uniform
over valid windows.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """One step of every env (leading axis num_envs), or one stored row."""

    obs: jax.Array  # [N, obs_size]
    action: jax.Array  # [N, A]
    reward: jax.Array  # [N]
    terminated: jax.Array  # [N] 1.0 when the episode truly ended (no bootstrap)
    next_obs: jax.Array  # [N, obs_size]
    mask: jax.Array  # [N, K] the mask the behaviour policy acted with
    episode: jax.Array  # [N] int32 episode id within the env's stream


@struct.dataclass
class ReplayState:
    data: Transition  # every field [capacity, N, ...]
    head: jax.Array  # int32: next row to write
    size: jax.Array  # int32: rows written so far, at most capacity
    capacity: int = struct.field(pytree_node=False)
    horizon: int = struct.field(pytree_node=False)


@struct.dataclass
class Batch:
    """Training sequences, time-major."""

    obs: jax.Array  # [H+1, B, obs_size]
    action: jax.Array  # [H, B, A]
    reward: jax.Array  # [H, B]
    terminated: jax.Array  # [H, B]
    mask: jax.Array  # [B, K] behaviour mask (constant within an episode)
    env: jax.Array  # [B] int32 stream the window came from
    start: jax.Array  # [B] int32 first row of the window


def init(example: Transition, capacity: int, horizon: int) -> ReplayState:
    """Empty replay shaped after ``example`` (one step of every env)."""
    if capacity < horizon:
        raise ValueError(f"capacity {capacity} per env cannot hold a window of {horizon} rows")
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape, x.dtype), example)
    return ReplayState(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), capacity, horizon)


def add(state: ReplayState, step: Transition) -> ReplayState:
    """Write one step of every env at the head; the oldest row is overwritten once full."""
    data = jax.tree.map(lambda buf, x: jax.lax.dynamic_update_index_in_dim(
        buf, x.astype(buf.dtype), state.head, 0), state.data, step)
    return state.replace(data=data, head=(state.head + 1) % state.capacity,
                         size=jnp.minimum(state.size + 1, state.capacity))


def num_windows(state: ReplayState) -> jax.Array:
    """Count of start rows (over all envs) whose window lies in written data before the head."""
    return jnp.maximum(state.size - state.horizon + 1, 0) * state.data.episode.shape[1]


def window_rows(state: ReplayState, start: jax.Array) -> jax.Array:
    """Rows [..., H] of the windows beginning at ``start`` [...]."""
    return (start[..., None] + jnp.arange(state.horizon)) % state.capacity


def is_valid(state: ReplayState, start: jax.Array, env: jax.Array) -> jax.Array:
    """Whether windows (start, env) lie inside one episode (given they lie before the head)."""
    last = (start + state.horizon - 1) % state.capacity
    ep = state.data.episode
    return ep[start, env] == ep[last, env]


def sample(state: ReplayState, key: jax.Array, batch_size: int, oversample: int = 2) -> Batch:
    """``batch_size`` windows drawn uniformly among valid ones.

    Needs at least one valid window (training starts after the seed steps). If fewer than
    ``batch_size`` of the ``oversample * batch_size`` candidates are valid (only when most of the
    buffer is episode ends), valid candidates are reused.
    """
    num_envs = state.data.episode.shape[1]
    k_off, k_env = jax.random.split(key)
    n = oversample * batch_size
    room = jnp.maximum(state.size - state.horizon + 1, 1)
    offset = jax.random.randint(k_off, (n,), 0, room)
    oldest = (state.head - state.size) % state.capacity
    start = (oldest + offset) % state.capacity
    env = jax.random.randint(k_env, (n,), 0, num_envs)
    valid = is_valid(state, start, env)
    order = jnp.argsort(~valid, stable=True)  # valid candidates first, in draw order
    pick = order[jnp.arange(batch_size) % jnp.maximum(valid.sum(), 1)]
    start, env = start[pick], env[pick]

    rows = window_rows(state, start)  # [B, H]
    d = state.data

    def seq(x):  # [C, N, ...] -> [H, B, ...]
        return jnp.swapaxes(x[rows, env[:, None]], 0, 1)

    obs = jnp.concatenate([seq(d.obs), d.next_obs[rows[:, -1], env][None]], axis=0)
    return Batch(obs=obs, action=seq(d.action), reward=seq(d.reward),
                 terminated=seq(d.terminated), mask=d.mask[start, env], env=env, start=start)
