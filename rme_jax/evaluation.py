"""Evaluation under sensor failure, as pure compiled programs.

``make_evaluator(env, agent, num_episodes)`` returns ``evaluate(params, mask, key)``: it runs
``num_episodes`` episodes in parallel (one per env, no auto-reset) with the given failure mask
[K] held fixed for the whole episode, and returns per-episode returns, lengths and whether the
episode ended early (a fall). Because ``evaluate`` is pure, a full failure sweep is one program:

>>> sweep = jax.jit(jax.vmap(jax.vmap(evaluate, (None, None, 0)), (None, 0, None)))
>>> out = sweep(params, masks, keys)     # masks [F, K], keys [S, 2] -> leaves [F, S, episodes]

:func:`sweep` wraps exactly that.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def make_evaluator(env, agent, num_episodes: int, episode_length: int | None = None,
                   deterministic: bool = True):
    """Build ``evaluate(params, mask [K] or [E, K], key) -> dict of [E] arrays``."""
    length = int(episode_length or env.config.episode_length)
    reset = jax.vmap(env.reset)
    step = jax.vmap(env.step)

    def evaluate(params, mask, key) -> dict[str, jax.Array]:
        k_reset, k_act = jax.random.split(key)
        state = reset(jax.random.split(k_reset, num_episodes))
        mask = jnp.broadcast_to(jnp.asarray(mask, jnp.float32),
                                (num_episodes, env.layout.num_droppable))
        carry = agent.init_carry(params, num_episodes)

        def body(c, k):
            state, carry, ret, alive, length_, first = c
            action, carry = agent.act(params, state.obs, mask, carry, first, k, deterministic)
            nxt = step(state, action)
            ret = ret + alive * nxt.reward
            length_ = length_ + alive
            fell = alive * nxt.done * (1.0 - nxt.info["truncation"])
            alive = alive * (1.0 - nxt.done)
            return (nxt, carry, ret, alive, length_, jnp.zeros_like(first)), fell

        init = (state, carry, jnp.zeros(num_episodes), jnp.ones(num_episodes),
                jnp.zeros(num_episodes), jnp.ones(num_episodes, bool))
        (state, _, ret, alive, length_, _), fell = jax.lax.scan(
            body, init, jax.random.split(k_act, length))
        return {"return": ret, "length": length_, "fell": fell.sum(0)}

    return evaluate


def sweep(evaluate, params, masks, keys):
    """All masks [F, K] x all seeds [S] in one program -> dict of [F, S, episodes] arrays."""
    per_seed = jax.vmap(evaluate, in_axes=(None, None, 0))
    return jax.jit(jax.vmap(per_seed, in_axes=(None, 0, None)))(params, masks, keys)


def summarize(names, returns) -> dict[str, Any]:
    """Paper-style summary of single-failure returns [F, ...] (entry 0 may be 'none')."""
    per = {n: float(np.mean(r)) for n, r in zip(names, np.asarray(returns))}
    failed = {n: v for n, v in per.items() if n != "none"}
    out: dict[str, Any] = {"per_failure": per}
    if failed:
        lo = min(failed, key=failed.get)
        hi = max(failed, key=failed.get)
        out.update(min=failed[lo], min_sensor=lo, max=failed[hi], max_sensor=hi,
                   mean=float(np.mean(list(failed.values()))))
    if "none" in per:
        out["no_failure"] = per["none"]
    return out
