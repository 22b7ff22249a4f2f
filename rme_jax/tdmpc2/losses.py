"""TD-MPC2's two objectives, as free functions of parameters and a batch of sequences.

World model (official ``TDMPC2._update``), over a window of H steps weighted by rho^t:

* consistency: MSE between the latent rolled through the dynamics from encode(o_0) and the
  encoding of the real o_{t+1} (no gradient), coefficient 20;
* reward: cross-entropy of the reward logits against the two-hot stored reward, 0.1;
* value: cross-entropy of every Q head (dropout on) at the rolled latents against the TD target
  r_t + gamma (1 - terminated_t) min(Q1', Q2')(z_{t+1}, pi(z_{t+1})), where z_{t+1} is the
  encoding of the real next observation, pi's action is sampled, and Q1', Q2' are two random
  *target* heads; 0.1, averaged over heads.

Policy prior (official ``update_pi``): maximise Q_avg(z_t, pi(z_t)) / S + entropy_coef * the
scaled entropy at the rolled latents (detached), weighted by rho^t over H + 1 steps, where S is the
running 5-95 percentile range of Q at t = 0; only the policy's parameters get gradients.

Masks. One mask per sample applies to the whole window: the online encoding of o_0 and the
*target* encodings of o_1..o_H use the same mask. A failed sensor stays failed over the window,
as it does at deployment where the planner rolls forward from an encoding made with the failure;
targets with other masks would ask the dynamics to predict information its input never had.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rme_jax.tdmpc2 import math
from rme_jax.tdmpc2.buffer import Batch
from rme_jax.tdmpc2.config import Config
from rme_jax.tdmpc2.world_model import WorldModel, bins, q_value, sample_policy, with_q

POLICY_KEY = "pi_head"


def split_params(params):
    """-> (world-model params, policy params)."""
    return {k: v for k, v in params.items() if k != POLICY_KEY}, params[POLICY_KEY]


def merge_params(wm_params, pi_params):
    return {**wm_params, POLICY_KEY: pi_params}


def td_target(model: WorldModel, params, target_q, next_z, batch: Batch, key, cfg: Config):
    """TD targets [H, B] from target encodings next_z [H, B, L] (no gradient)."""
    k_pi, k_q = jax.random.split(key)
    action = sample_policy(model, params, next_z, k_pi).action
    q_next = q_value(model, with_q(params, target_q), next_z, action, k_q, "min")
    return jax.lax.stop_gradient(batch.reward + cfg.gamma * (1.0 - batch.terminated) * q_next)


def world_model_loss(wm_params, pi_params, target_q, model: WorldModel, batch: Batch, mask,
                     key, cfg: Config):
    """Weighted consistency + reward + value loss of one batch.

    Args:
      wm_params / pi_params: see :func:`split_params` (only wm_params get gradients).
      target_q: EMA copy of ``wm_params['qs']``.
      batch: sequences (obs [H+1, B, O], action [H, B, A], reward / terminated [H, B]).
      mask: [B, K] one mask per sample, for the whole window (targets included).
    Returns:
      (loss, (latents [H+1, B, L] of the rollout, metrics)).
    """
    horizon = cfg.horizon
    params = merge_params(wm_params, jax.lax.stop_gradient(pi_params))
    k_td, k_enc, k_q = jax.random.split(key, 3)
    apply = lambda method, *args, **kw: model.apply({"params": params}, *args, method=method, **kw)

    seq_mask = jnp.broadcast_to(mask, (horizon,) + mask.shape)
    next_z = jax.lax.stop_gradient(apply(WorldModel.encode, batch.obs[1:], seq_mask))
    td = td_target(model, jax.lax.stop_gradient(params), target_q, next_z, batch, k_td, cfg)

    def roll(z, inputs):
        action, target = inputs
        z = apply(WorldModel.next, z, action)
        return z, (z, jnp.mean((z - target) ** 2))

    z0 = apply(WorldModel.encode, batch.obs[0], mask, True, rngs={"dropout": k_enc})
    _, (z_rest, errors) = jax.lax.scan(roll, z0, (batch.action, next_z),
                                       unroll=horizon if cfg.unroll else 1)
    zs = jnp.concatenate([z0[None], z_rest])  # [H+1, B, L]

    weights = cfg.rho ** jnp.arange(horizon)  # [H]
    consistency = jnp.sum(weights * errors)
    b = bins(cfg)
    reward_logits = apply(WorldModel.reward, zs[:-1], batch.action)  # [H, B, bins]
    q_logits = apply(WorldModel.q, zs[:-1], batch.action, True, rngs={"dropout": k_q})
    reward_ce = math.soft_ce(reward_logits, batch.reward, b).mean(axis=-1)  # [H]
    value_ce = math.soft_ce(q_logits, td[None], b).mean(axis=-1)  # [Q, H]

    consistency = consistency / horizon
    reward_loss = jnp.sum(weights * reward_ce) / horizon
    value_loss = jnp.sum(weights * value_ce) / (horizon * cfg.num_q)
    total = (cfg.consistency_coef * consistency + cfg.reward_coef * reward_loss
             + cfg.value_coef * value_loss)
    metrics = {"loss/consistency": consistency, "loss/reward": reward_loss,
               "loss/value": value_loss, "loss/total": total, "q/td_target": td.mean()}
    return total, (zs, metrics)


def policy_loss(pi_params, wm_params, model: WorldModel, zs, q_scale, key, cfg: Config):
    """Maximum-entropy policy objective at latents zs [T, B, L] (detached by the caller).

    Returns (loss, (the updated running Q scale, metrics)).
    """
    params = merge_params(jax.lax.stop_gradient(wm_params), pi_params)
    k_pi, k_q, k_drop = jax.random.split(key, 3)
    sample = sample_policy(model, params, zs, k_pi)
    qs = q_value(model, params, zs, sample.action, k_q, "avg", train=True, dropout_key=k_drop)
    q_scale = math.update_scale(q_scale, qs[0], cfg.tau)
    objective = (cfg.entropy_coef * sample.scaled_entropy + qs / q_scale).mean(axis=-1)  # [T]
    loss = -jnp.mean(cfg.rho ** jnp.arange(zs.shape[0]) * objective)
    metrics = {"loss/policy": loss, "pi/entropy": -sample.log_prob.mean(),
               "pi/scaled_entropy": sample.scaled_entropy.mean(), "pi/q_scale": q_scale,
               "q/mean": qs.mean()}
    return loss, (q_scale, metrics)
