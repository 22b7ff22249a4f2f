"""TD-MPC2 training as one compiled scan: batched envs act, replay fills, the model updates.

One *iteration* advances every env by one agent step and then runs a number of updates:

1. start episodes: envs whose episode ended in the previous iteration (time limit, or the env's
   NaN guard), and every env in the first iteration, are reset, draw the mask they keep for the
   whole episode (a pure function of the key, as a sensor failed for a whole episode; all
   present unless ``cfg.act_dropout``: the paper drops sensors in training batches) and clear
   their planner warm start. (Resetting here rather than at the end of an iteration keeps
   ``env.reset`` out of ``init``, so the MJX reset compiles once, inside the chunk.)
2. act: random actions during the first ``cfg.seed_iterations`` iterations, then MPPI (or the
   policy prior, ``cfg.mpc=False``) under each env's mask, with exploration noise;
3. step the envs; store (obs, action, reward, terminated, next_obs, mask, episode id) in replay;
4. update: none while seeding, ``cfg.pretrain_updates`` once the seed data is complete (the
   official pretraining burst), then ``cfg.updates_per_iteration`` per iteration. Each update
   samples a batch of windows and one training mask per window (``cfg.mask_source``).

Steps are agent steps (``action_repeat`` control steps each), summed over envs. The whole run is
one pytree :class:`TrainState`, so a checkpoint of it resumes the identical run. The trainer's
functions are pure and un-jitted (the driver jits and vmaps them over seeds).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from rme_jax import sharding
from rme_jax.masks import maybe_sample_masks
from rme_jax.tdmpc2 import buffer, mppi
from rme_jax.tdmpc2.agent import Agent
from rme_jax.tdmpc2.config import Config
from rme_jax.tdmpc2.update import Learner, init_learner, make_optimisers, update
from rme_jax.tdmpc2.world_model import WorldModel, init_params


@struct.dataclass
class EnvBatch:
    """Everything per env (leading axis num_envs)."""

    state: Any  # brax State (placeholder zeros before the first reset)
    planner: mppi.PlannerState  # [N, H, A] warm starts
    mask: jax.Array  # [N, K] mask of each env's current episode
    episode: jax.Array  # [N] int32 id of each env's current episode
    episode_return: jax.Array  # [N] return so far of the current episode
    needs_reset: jax.Array  # [N] bool: start a new episode before acting


@struct.dataclass
class TrainState:
    learner: Learner
    replay: buffer.ReplayState
    envs: EnvBatch
    key: jax.Array
    iteration: jax.Array  # int32 iterations done
    updates: jax.Array  # int32 gradient updates done
    dropout_p: jax.Array  # traced, so a sweep over p can vmap


class Trainer:
    """TD-MPC2 trainer, following the contract of :mod:`rme_jax.algo`."""

    shard_axes = {"envs": 0}  # env-batched fields of TrainState (see rme_jax.sharding)

    def __init__(self, cfg: Config, env):
        self.cfg, self.env, self.layout = cfg, env, env.layout
        self.action_dim = env.action_size
        self.model = WorldModel(cfg, env.layout, self.action_dim)
        self.opt = make_optimisers(cfg)
        self.behaviour = Agent(self.model, cfg, self.action_dim, use_mpc=cfg.mpc)
        self.agent = Agent(self.model, cfg, self.action_dim, use_mpc=cfg.eval_mpc)
        self.env_steps_per_iteration = cfg.env_steps_per_iteration
        self.num_iterations = cfg.num_iterations
        self.mesh = None

    def use_mesh(self, mesh) -> None:
        """Shard the env batch over ``mesh`` (updates stay replicated); see rme_jax.sharding."""
        sharding.check_divisible(self.cfg.num_envs, mesh)
        self.mesh = mesh

    def agent_params(self, state: TrainState):
        return state.learner.params

    def iteration(self, state: TrainState):
        return state.iteration

    # --- init --------------------------------------------------------------------------------
    def init(self, key) -> TrainState:
        cfg, n = self.cfg, self.cfg.num_envs
        k_params, key = jax.random.split(key)
        learner = init_learner(init_params(self.model, k_params, self.env.observation_size),
                               self.opt)
        shapes = jax.eval_shape(jax.vmap(self.env.reset), jax.random.split(key, n))
        env_state = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
        mask = jnp.ones((n, self.layout.num_droppable))
        example = buffer.Transition(
            obs=env_state.obs, action=jnp.zeros((n, self.action_dim)), reward=jnp.zeros(n),
            terminated=jnp.zeros(n), next_obs=env_state.obs, mask=mask,
            episode=jnp.zeros(n, jnp.int32))
        envs = EnvBatch(state=env_state, planner=mppi.init_state(cfg, self.action_dim, n),
                        mask=mask, episode=jnp.zeros(n, jnp.int32), episode_return=jnp.zeros(n),
                        needs_reset=jnp.ones(n, bool))
        return TrainState(
            learner=learner, replay=buffer.init(example, cfg.capacity_per_env, cfg.horizon),
            envs=envs, key=key, iteration=jnp.zeros((), jnp.int32),
            updates=jnp.zeros((), jnp.int32), dropout_p=jnp.asarray(cfg.dropout_p, jnp.float32))

    # --- acting ------------------------------------------------------------------------------
    def _masks(self, key, p, num):
        """Training-batch masks (all present without ``cfg.dropout``)."""
        return maybe_sample_masks(key, self.layout, p, num, self.cfg.dropout)

    def _episode_masks(self, key, p, num):
        """Acting masks, one per episode (all present without ``cfg.act_dropout``)."""
        return maybe_sample_masks(key, self.layout, p, num, self.cfg.dropout and self.cfg.act_dropout)

    def _start_episodes(self, envs: EnvBatch, p, key) -> EnvBatch:
        """Reset the envs flagged ``needs_reset`` and give them their episode's mask."""
        k_env, k_mask = jax.random.split(key)
        flag = envs.needs_reset

        def reset(_):
            fresh = jax.vmap(self.env.reset)(jax.random.split(k_env, self.cfg.num_envs))
            fresh = sharding.constrain_envs(fresh, self.mesh)
            pick = lambda a, b: jnp.where(flag.reshape(flag.shape + (1,) * (a.ndim - 1)), a, b)
            return jax.tree.map(pick, fresh, envs.state)

        state = jax.lax.cond(flag.any(), reset, lambda _: envs.state, None)
        mask = jnp.where(flag[:, None], self._episode_masks(k_mask, p, self.cfg.num_envs), envs.mask)
        return envs.replace(state=state, mask=mask)

    def _act(self, s: TrainState, envs: EnvBatch, key):
        def random(_):
            shape = (self.cfg.num_envs, self.action_dim)
            return jax.random.uniform(key, shape, minval=-1.0, maxval=1.0), envs.planner

        def planned(_):
            return self.behaviour.act(s.learner.params, envs.state.obs, envs.mask, envs.planner,
                                      envs.needs_reset, key, deterministic=False)

        return jax.lax.cond(s.iteration < self.cfg.seed_iterations, random, planned, None)

    # --- learning ----------------------------------------------------------------------------
    def _num_updates(self, iteration):
        """Updates after collecting in ``iteration`` (0 while seeding, a burst at its end)."""
        cfg = self.cfg
        collected = iteration + 1
        return jnp.where(collected < cfg.seed_iterations, 0,
                         jnp.where(collected == cfg.seed_iterations, cfg.pretrain_updates_resolved,
                                   cfg.updates_per_iteration))

    def _one_update(self, learner: Learner, replay, p, key):
        k_sample, k_mask, k_update = jax.random.split(key, 3)
        batch = buffer.sample(replay, k_sample, self.cfg.batch_size)
        mask = (batch.mask if self.cfg.mask_source == "stored"
                else self._masks(k_mask, p, self.cfg.batch_size))
        return update(learner, batch, mask, k_update, self.model, self.opt, self.cfg)

    def _updates(self, learner: Learner, replay, p, num, key):
        """``num`` (traced) updates; returns the learner and metrics averaged over them."""
        shapes = jax.eval_shape(self._one_update, learner, replay, p, key)[1]
        zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

        def body(u, carry):
            learner, sums = carry
            learner, m = self._one_update(learner, replay, p, jax.random.fold_in(key, u))
            return learner, jax.tree.map(jnp.add, sums, m)

        learner, sums = jax.lax.fori_loop(0, num, body, (learner, zeros))
        return learner, jax.tree.map(lambda x: x / jnp.maximum(num, 1), sums)

    # --- one iteration -----------------------------------------------------------------------
    def _iteration(self, s: TrainState, _=None):
        key, k_start, k_act, k_update = jax.random.split(s.key, 4)
        envs = self._start_episodes(sharding.constrain_envs(s.envs, self.mesh), s.dropout_p,
                                    k_start)
        action, planner = self._act(s, envs, k_act)
        nxt = jax.vmap(self.env.step)(envs.state, action)
        terminated = nxt.done * (1.0 - nxt.info["truncation"])
        replay = buffer.add(s.replay, buffer.Transition(
            obs=envs.state.obs, action=action, reward=nxt.reward, terminated=terminated,
            next_obs=nxt.obs, mask=envs.mask, episode=envs.episode))

        num = self._num_updates(s.iteration)
        learner, losses = self._updates(s.learner, replay, s.dropout_p, num, k_update)

        done = nxt.done > 0
        ret = envs.episode_return + nxt.reward
        count = done.sum()
        metrics = dict(losses, **{f"env/{k}": v.mean() for k, v in nxt.metrics.items()})
        metrics.update({
            "train/episode_return": jnp.where(done, ret, 0.0).sum() / jnp.maximum(count, 1),
            "train/episodes": count, "train/reward": nxt.reward.mean(),
            "train/nan_resets": nxt.info["nan"].sum(), "train/mask_present": envs.mask.mean(),
            "train/updates": num, "train/agent_steps": (s.iteration + 1) * self.cfg.num_envs})
        envs = envs.replace(state=nxt, planner=planner, episode=envs.episode + done,
                            episode_return=jnp.where(done, 0.0, ret), needs_reset=done)
        state = s.replace(learner=learner, replay=replay, envs=envs, key=key,
                          iteration=s.iteration + 1, updates=s.updates + num)
        return state, metrics

    # --- the contract of rme_jax.algo.Trainer ------------------------------------------------
    def run_chunk(self, state: TrainState, num_iterations: int | None = None):
        n = num_iterations or self.cfg.chunk_iterations
        return jax.lax.scan(self._iteration, state, None, length=n)

    def train(self, key):
        return self.run_chunk(self.init(key), self.num_iterations)


def make_train(cfg: Config, env) -> Trainer:
    """Trainer for ``cfg`` on ``env``, which must be built with ``cfg.env_overrides``."""
    env_cfg = getattr(env, "config", None)
    for name, want in cfg.env_overrides.items():
        have = getattr(env_cfg, name, want)
        if have != want:
            raise ValueError(
                f"the env has {name}={have} but this TD-MPC2 config expects {name}={want}; build "
                f"it with envs.make(name, **cfg.env_overrides) (CLI: --env-set {name}={want}) "
                f"or set the config's {name} to {have}")
    return Trainer(cfg, env)
