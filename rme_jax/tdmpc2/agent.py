"""Acting with a trained TD-MPC2 world model: MPPI (default) or the policy prior alone.

:class:`Agent` follows the contract of :mod:`rme_jax.algo` (so ``rme_jax.evaluation`` runs it
under failures); its carry is the per-env :class:`~rme_jax.tdmpc2.mppi.PlannerState` (the
warm-start plan mean), cleared where ``reset``.
"""

from __future__ import annotations

import jax

from rme_jax.tdmpc2 import math, mppi
from rme_jax.tdmpc2.config import Config
from rme_jax.tdmpc2.world_model import WorldModel, bins, q_value, sample_policy


def planning_model(model: WorldModel, params, cfg: Config) -> mppi.PlanningModel:
    """The world model's functions MPPI needs, closing over ``params`` (no dropout)."""

    def apply(method, *args):
        return model.apply({"params": params}, *args, method=method)

    return mppi.PlanningModel(
        next=lambda z, a: apply(WorldModel.next, z, a),
        reward=lambda z, a: math.two_hot_inv(apply(WorldModel.reward, z, a), bins(cfg)),
        policy=lambda z, key: sample_policy(model, params, z, key).action,
        value=lambda z, a, key: q_value(model, params, z, a, key, "avg"),
    )


class Agent:
    """``act(params, obs, mask, carry, reset, key, deterministic)`` for a batch of envs."""

    def __init__(self, model: WorldModel, cfg: Config, action_dim: int, use_mpc: bool = True):
        self.model, self.cfg, self.action_dim, self.use_mpc = model, cfg, action_dim, use_mpc

    def init_carry(self, params, num_envs: int) -> mppi.PlannerState:
        return mppi.init_state(self.cfg, self.action_dim, num_envs)

    def encode(self, params, obs, mask):
        return self.model.apply({"params": params}, obs, mask, method=WorldModel.encode)

    def act(self, params, obs, mask, carry: mppi.PlannerState, reset, key,
            deterministic: bool = True):
        """obs [B, O], mask [B, K], reset [B] -> (action [B, A], carry).

        ``deterministic`` (static): MPPI without exploration noise (``cfg.eval_action``), or the
        prior's mean; otherwise MPPI's noisy elite or a prior sample.
        """
        z = self.encode(params, obs, mask)
        if not self.use_mpc:
            sample = sample_policy(self.model, params, z, key)
            return (sample.mean if deterministic else sample.action), carry
        pm = planning_model(self.model, params, self.cfg)
        gamma = self.cfg.gamma

        def one(z_i, state_i, reset_i, key_i):
            return mppi.plan(pm, z_i, state_i, reset_i, key_i, self.cfg, gamma, deterministic)

        keys = jax.random.split(key, obs.shape[0])
        return jax.vmap(one)(z, carry, reset, keys)
