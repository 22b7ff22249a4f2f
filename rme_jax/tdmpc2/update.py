"""One TD-MPC2 gradient update: world model, then policy prior, then the target-Q EMA.

Optimisers as the official agent: Adam at lr 3e-4 for the world model (encoder at lr * 0.3,
through ``optax.multi_transform``) and Adam at lr 3e-4 with eps 1e-5 for the policy, each after
clipping its gradient's global norm at 20. The policy step uses the world model's *updated*
parameters (as the official code, whose detached Q heads share storage with the online ones).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from rme_jax.tdmpc2.buffer import Batch
from rme_jax.tdmpc2.config import Config
from rme_jax.tdmpc2.losses import merge_params, policy_loss, split_params, world_model_loss
from rme_jax.tdmpc2.world_model import WorldModel


@struct.dataclass
class Learner:
    """Everything an update changes."""

    params: Any  # world model + policy prior (see world_model.py for the groups)
    target_q: Any  # EMA of params['qs']
    wm_opt: optax.OptState
    pi_opt: optax.OptState
    q_scale: jax.Array  # [] running 5-95 percentile range of Q


@struct.dataclass
class Optimisers:
    wm: optax.GradientTransformation = struct.field(pytree_node=False)
    pi: optax.GradientTransformation = struct.field(pytree_node=False)


def make_optimisers(cfg: Config) -> Optimisers:
    def labels(wm_params):
        return {k: jax.tree.map(lambda _: "encoder" if k == "encoder" else "rest", v)
                for k, v in wm_params.items()}

    wm = optax.chain(
        optax.clip_by_global_norm(cfg.grad_clip_norm),
        optax.multi_transform({"encoder": optax.adam(cfg.lr * cfg.enc_lr_scale),
                               "rest": optax.adam(cfg.lr)}, labels))
    pi = optax.chain(optax.clip_by_global_norm(cfg.grad_clip_norm),
                     optax.adam(cfg.lr, eps=cfg.pi_adam_eps))
    return Optimisers(wm, pi)


def init_learner(params, opt: Optimisers) -> Learner:
    wm, pi = split_params(params)
    return Learner(params=params, target_q=jax.tree.map(lambda x: x, params["qs"]),
                   wm_opt=opt.wm.init(wm), pi_opt=opt.pi.init(pi),
                   q_scale=jnp.ones(()))


def update(learner: Learner, batch: Batch, mask, key, model: WorldModel, opt: Optimisers,
           cfg: Config) -> tuple[Learner, dict[str, jax.Array]]:
    """One update on ``batch`` with per-sample masks [B, K]; returns the learner and metrics."""
    k_wm, k_pi = jax.random.split(key)
    wm, pi = split_params(learner.params)

    grad_wm = jax.value_and_grad(world_model_loss, has_aux=True)
    (_, (zs, metrics)), grads = grad_wm(wm, pi, learner.target_q, model, batch, mask, k_wm, cfg)
    updates, wm_opt = opt.wm.update(grads, learner.wm_opt, wm)
    wm = optax.apply_updates(wm, updates)

    grad_pi = jax.value_and_grad(policy_loss, has_aux=True)
    (_, (q_scale, pi_metrics)), pi_grads = grad_pi(
        pi, wm, model, jax.lax.stop_gradient(zs), learner.q_scale, k_pi, cfg)
    pi_updates, pi_opt = opt.pi.update(pi_grads, learner.pi_opt, pi)
    pi = optax.apply_updates(pi, pi_updates)

    target_q = jax.tree.map(lambda t, o: t + cfg.tau * (o - t), learner.target_q, wm["qs"])
    metrics = dict(metrics, **pi_metrics)
    metrics.update({"grad_norm": optax.global_norm(grads),
                    "pi/grad_norm": optax.global_norm(pi_grads)})
    return Learner(merge_params(wm, pi), target_q, wm_opt, pi_opt, q_scale), metrics
