"""MPPI planning in the latent space of a world model, for one env (``jax.vmap`` it over envs).

As the official ``TDMPC2._plan``: ``num_pi_trajs`` of the ``num_samples`` action sequences come
from rolling the policy prior through the dynamics, the rest from a Gaussian around the current
mean; each of ``iterations`` rounds scores every sequence by the discounted sum of predicted
rewards over the horizon plus the discounted value Q(z_H, pi(z_H)) (the mean of two random Q
heads), keeps the ``num_elites`` best, and refits mean and std to them with weights
exp(temperature * (value - max)); std stays in [min_std, max_std]. The action is the first step of
an elite drawn by its weight plus std noise (training), or deterministically the first step of the
mean ("mean") or of a weighted elite draw without noise (the official eval mode, "elite").

The plan mean is the only thing carried between steps (``PlannerState``): the next call starts
from it shifted by one step (warm start), or from zeros when the episode has just begun. Every
random draw comes from the ``key`` argument.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from rme_jax.tdmpc2.config import Config


class PlanningModel(NamedTuple):
    """The world model as MPPI sees it; every function takes batches with leading dims."""

    next: Callable  # (z [..., L], a [..., A]) -> z' [..., L]
    reward: Callable  # (z, a) -> predicted reward [...]
    policy: Callable  # (z, key) -> sampled prior action [..., A]
    value: Callable  # (z, a, key) -> Q [...]


@struct.dataclass
class PlannerState:
    mean: jax.Array  # [H, A] the last plan's mean ([N, H, A] for N envs)


def init_state(cfg: Config, action_dim: int, num_envs: int | None = None) -> PlannerState:
    lead = () if num_envs is None else (num_envs,)
    return PlannerState(jnp.zeros(lead + (cfg.horizon, action_dim)))


def estimate_value(model: PlanningModel, z, actions, key, discount: float, unroll: int = 1):
    """Discounted return of action sequences [H, S, A] from latents z [S, L] -> [S]."""
    def step(carry, a):
        z, ret, weight = carry
        ret = ret + weight * model.reward(z, a)
        return (model.next(z, a), ret, weight * discount), None

    init = (z, jnp.zeros(z.shape[:-1]), jnp.ones(()))
    (z, ret, weight), _ = jax.lax.scan(step, init, actions, unroll=unroll)
    k_pi, k_q = jax.random.split(key)
    return ret + weight * model.value(z, model.policy(z, k_pi), k_q)


def policy_trajectories(model: PlanningModel, z, key, cfg: Config):
    """``num_pi_trajs`` sequences [H, P, A] of the prior rolled through the dynamics from z [L].

    (The dynamics step after the last action is wasted work, kept so the loop is one scan.)
    """
    def step(zs, k):
        a = model.policy(zs, k)
        return model.next(zs, a), a

    zs = jnp.broadcast_to(z, (cfg.num_pi_trajs,) + z.shape)
    _, actions = jax.lax.scan(step, zs, jax.random.split(key, cfg.horizon),
                              unroll=_unroll(cfg))
    return actions


def _unroll(cfg: Config) -> int:
    return cfg.horizon if cfg.unroll else 1


def plan(model: PlanningModel, z, state: PlannerState, reset, key, cfg: Config,
         discount: float, deterministic: bool = False):
    """One MPPI decision for one env.

    Args:
      model: the world model's functions (closing over its parameters).
      z: [L] latent of the current observation.
      state: this env's PlannerState (mean [H, A]).
      reset: [] bool, the episode has just started (no warm start).
      key: PRNG key for every draw of this decision.
      discount: per-step discount of the value estimate.
      deterministic: static; no exploration noise (see module docstring).
    Returns:
      (action [A] in [-1, 1], the new PlannerState).
    """
    horizon, action_dim = state.mean.shape
    num_sampled = cfg.num_samples - cfg.num_pi_trajs
    k_pi, k_iter, k_pick, k_noise = jax.random.split(key, 4)

    pi_actions = (policy_trajectories(model, z, k_pi, cfg) if cfg.num_pi_trajs > 0
                  else jnp.zeros((horizon, 0, action_dim)))
    z_all = jnp.broadcast_to(z, (cfg.num_samples,) + z.shape)
    shifted = jnp.concatenate([state.mean[1:], jnp.zeros((1, action_dim))], axis=0)
    mean = jnp.where(reset, jnp.zeros_like(shifted), shifted)
    std = jnp.full((horizon, action_dim), cfg.max_std)

    def refit(carry, k):
        mean, std, _, _ = carry
        k_sample, k_value = jax.random.split(k)
        noise = jax.random.normal(k_sample, (horizon, num_sampled, action_dim))
        sampled = jnp.clip(mean[:, None] + std[:, None] * noise, -1.0, 1.0)
        actions = jnp.concatenate([pi_actions, sampled], axis=1)  # [H, S, A]
        value = estimate_value(model, z_all, actions, k_value, discount, _unroll(cfg))
        value = jnp.nan_to_num(value, nan=0.0)
        elite_value, idx = jax.lax.top_k(value, cfg.num_elites)
        elites = actions[:, idx]  # [H, E, A]
        score = jnp.exp(cfg.temperature * (elite_value - elite_value.max()))
        score = score / score.sum()
        w = score[None, :, None]
        mean = jnp.sum(w * elites, axis=1) / (score.sum() + 1e-9)
        var = jnp.sum(w * (elites - mean[:, None]) ** 2, axis=1) / (score.sum() + 1e-9)
        std = jnp.clip(jnp.sqrt(var), cfg.min_std, cfg.max_std)
        return (mean, std, elites, score), None

    init = (mean, std, jnp.zeros((horizon, cfg.num_elites, action_dim)),
            jnp.zeros((cfg.num_elites,)))
    (mean, std, elites, score), _ = jax.lax.scan(
        refit, init, jax.random.split(k_iter, cfg.iterations))

    pick = jax.random.categorical(k_pick, jnp.log(score))
    if deterministic:
        action = mean[0] if cfg.eval_action == "mean" else elites[0, pick]
    else:
        action = elites[0, pick] + std[0] * jax.random.normal(k_noise, (action_dim,))
    return jnp.clip(action, -1.0, 1.0), PlannerState(mean)
