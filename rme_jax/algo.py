"""What every training algorithm hands to the shared driver (train.py, eval.py, sweeps).

An algorithm module (``rme_jax.ppo``, ``rme_jax.tdmpc2``) exposes

* ``Config``: a frozen dataclass of hyper-parameters (static sizes as ints, sweepable numbers as
  floats), with ``preset(env_name)`` for per-environment defaults;
* ``make_train(cfg, env) -> Trainer``.

A :class:`Trainer` is pure: ``init(key)`` builds the whole training state (parameters, optimiser
state, normaliser, env and rollout state, replay, RNG, counters) as one pytree;
``run_chunk(state)`` advances it by ``cfg.chunk_iterations`` iterations inside one compiled
``lax.scan`` and returns per-iteration metrics; ``train(key)`` runs everything as one scan (so
``jax.vmap(trainer.train)(keys)`` trains several seeds in one program). Python only loops over
chunks, for logs and checkpoints. A trainer may name ``transient_fields`` of its state (PPO:
``("rollout",)``, the env states): the driver then also keeps a small ``portable/`` export
without them, and a resume that finds only that export rebuilds them from ``init``. A module may
set ``CHECKPOINT_MINUTES``, train.py's default for ``--checkpoint-minutes`` (0 when absent: a
save after every chunk); TD-MPC2 sets 1, its state holding the replay.

An :class:`Agent` acts for evaluation: ``act(params, obs, mask, carry, reset, key)`` maps a batch
of raw observations and masks to actions, carrying recurrent or planner state; ``reset`` [B]
marks envs whose episode just started (LSTM state and planner warm starts are cleared there).
"""

from __future__ import annotations

from typing import Any, Callable, Protocol

import jax

Metrics = dict[str, jax.Array]


class Agent(Protocol):
    def init_carry(self, params: Any, num_envs: int) -> Any: ...

    def act(self, params: Any, obs: jax.Array, mask: jax.Array, carry: Any, reset: jax.Array,
            key: jax.Array, deterministic: bool = True) -> tuple[jax.Array, Any]: ...


class Trainer(Protocol):
    cfg: Any
    env: Any
    agent: Agent
    env_steps_per_iteration: int  # agent steps summed over envs, per iteration
    num_iterations: int  # iterations in the whole run
    # optional: transient_fields: tuple[str, ...], state fields a portable export leaves out

    def init(self, key: jax.Array) -> Any: ...

    def run_chunk(self, state: Any) -> tuple[Any, Metrics]: ...

    def train(self, key: jax.Array) -> tuple[Any, Metrics]: ...

    def agent_params(self, state: Any) -> Any: ...

    def iteration(self, state: Any) -> jax.Array: ...


MakeTrain = Callable[[Any, Any], Trainer]
