"""PPO with modality dropout, compiled into one training scan.

The data path of one iteration, top to bottom in this file:

1. ``_unroll``: ``rollouts_per_iteration`` unrolls of ``unroll_length`` steps of all envs.
   Every env carries the modality mask it drew (from a key) when its episode began; the mask
   travels with each transition. Finished episodes restart from reset states drawn once per
   unroll (new initial state, mask, command and dynamics draw). An env that finishes two
   episodes within one unroll restarts both from the same draw: never on the walker (1,000-step
   episodes, unrolls of 20-30 steps), possible on Cassie early in training (falls inside a
   32-step unroll); a fresh reset per step would cost one more MJX forward pass per step.
2. ``compute_gae`` on the scaled rewards, bootstrapping from the value of the true next
   observation (also at time-limit truncations). GAE and SGD normalise observations with the
   statistics the rollouts acted with; the statistics take in the iteration's observations
   after the update, so the first minibatch sees exactly the behaviour policy (ratio 1).
3. ``update_epochs`` passes of minibatch SGD on ``ppo_loss`` over whole sequences (so an LSTM
   policy re-runs each sequence from the carry stored at its start).

``make_train(cfg, env)`` returns a :class:`PPOTrainer` (the contract in :mod:`rme_jax.algo`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from brax.training.acme import running_statistics, specs
from flax import struct

from rme_jax import imputation
from rme_jax import masks as masks_lib
from rme_jax import sharding
from rme_jax.config import field
from rme_jax.encoder import EncoderConfig
from rme_jax.networks import Actor, Critic, gaussian_log_prob, tanh_gaussian_entropy


@dataclasses.dataclass(frozen=True)
class Config:
    """PPO hyper-parameters (defaults: MuJoCo Playground's DM Control PPO settings)."""

    total_env_steps: int = field(60_000_000, "environment steps of the whole run (all envs)")
    num_envs: int = field(2048, "parallel environments")
    unroll_length: int = field(30, "steps per env per unroll (the sequence length of an update)")
    rollouts_per_iteration: int = field(16, "unrolls collected before each update phase")
    num_minibatches: int = field(32, "minibatches per epoch (split over sequences)")
    update_epochs: int = field(16, "passes over the collected data per iteration")
    chunk_iterations: int = field(4, "iterations per compiled chunk; logs and checkpoints between chunks")
    discount: float = field(0.995, "discount factor")
    gae_lambda: float = field(0.95, "GAE lambda")
    clip_eps: float = field(0.3, "PPO ratio clip")
    learning_rate: float = field(1e-3, "Adam learning rate (the initial one under --lr-schedule adaptive)")
    lr_schedule: str = field("constant", "'constant', or 'adaptive': after each minibatch's KL "
                                         "(before its step) the learning rate is divided by 1.5 "
                                         "above 2 x desired_kl and multiplied by 1.5 below "
                                         "desired_kl / 2, within [lr_min, lr_max] (rsl_rl's rule)")
    desired_kl: float = field(0.01, "the KL that --lr-schedule adaptive aims at")
    lr_min: float = field(1e-5, "lower bound of the --lr-schedule adaptive rate (rsl_rl: 1e-5)")
    lr_max: float = field(1e-2, "upper bound of the --lr-schedule adaptive rate (rsl_rl: 1e-2; "
                                "on an H200 walker run at 1e-2 the rate swung between the bounds, "
                                "benchmarks/RESULTS.md, 2026-12-20)")
    entropy_cost: float = field(1e-2, "entropy bonus weight")
    value_cost: float = field(0.5, "value loss weight")
    max_grad_norm: float = field(1.0, "global gradient-norm clip")
    clip_per_network: bool = field(False, "clip the actor's and the critic's gradients to "
                                          "max_grad_norm each rather than jointly (jointly, the "
                                          "critic's norm, up to 13,000 in an H100 walker run "
                                          "against the actor's 0.1-3.7, sets the actor's step)")
    kl_guard: float = field(0.0, "early stop of the SGD epochs (stable-baselines3's target_kl "
                                 "rule): once a minibatch's approx KL between the current and the "
                                 "behaviour policy exceeds this, measured before its step and after "
                                 "at least one step of the iteration, that step and the iteration's "
                                 "remaining steps are skipped; the steps taken stay; 0: off")
    reward_scaling: float = field(10.0, "rewards are multiplied by this before GAE")
    normalize_observations: bool = field(True, "running mean/std normalisation of observations")
    encoder: EncoderConfig = field(
        EncoderConfig(kind="rme", d_model=128, num_heads=4, ff_dim=256, hidden=(256,)),
        "policy observation encoder")
    policy_hidden: tuple[int, ...] = field((128, 128), "policy MLP after the encoder")
    value_hidden: tuple[int, ...] = field((256, 256, 256, 256, 256), "value MLP")
    lstm_size: int = field(0, "LSTM width of a recurrent policy (2 layers); 0 = feed-forward")
    privileged_critic: bool = field(True, "critic sees the unmasked observation (training only)")
    dropout: bool = field(True, "modality dropout during training")
    dropout_p: float = field(0.5, "drop probability of each sensor in the chosen subset")
    eval_envs: int = field(128, "environments per evaluation (0: no evaluation)")
    eval_every: int = field(1, "evaluate every this many chunks (0: only at the end)")
    impute: str = field("", "learned imputation inside the training loop (paper Sec. 8.10 b): '' "
                            "off, or ARCH:H (mlp:10, mlp:50, lstm:10): an imputer trained "
                            "alongside the policy fills the failed sensors from the last H "
                            "observations; the policy gets the filled observation and an all-ones mask")
    impute_lr: float = field(1e-4, "Adam learning rate of the in-loop imputer")

    @property
    def env_steps_per_iteration(self) -> int:
        return self.num_envs * self.unroll_length * self.rollouts_per_iteration

    @property
    def num_iterations(self) -> int:
        return max(1, -(-self.total_env_steps // self.env_steps_per_iteration))

    def __post_init__(self):
        if self.impute:
            imputation.parse_imputer(self.impute)  # raises on a bad spec
        if self.lr_schedule not in ("constant", "adaptive"):
            raise ValueError(f"lr_schedule must be 'constant' or 'adaptive', not {self.lr_schedule!r}")
        if self.lr_schedule == "adaptive" and not self.desired_kl > 0:
            raise ValueError(f"lr_schedule 'adaptive' needs desired_kl > 0, not {self.desired_kl}")
        if self.lr_schedule == "adaptive" and not 0 < self.lr_min <= self.learning_rate <= self.lr_max:
            raise ValueError("lr_schedule 'adaptive' needs 0 < lr_min <= learning_rate <= lr_max, not "
                             f"{self.lr_min}, {self.learning_rate}, {self.lr_max}")
        seqs = self.num_envs * self.rollouts_per_iteration
        if seqs % self.num_minibatches:
            raise ValueError(f"num_envs * rollouts_per_iteration = {seqs} is not divisible by "
                             f"num_minibatches = {self.num_minibatches}")


def preset(env_name: str, small: bool = False) -> Config:
    """Per-environment defaults; ``small`` gives a CPU-sized run of the same algorithm."""
    if env_name == "cassie":
        cfg = Config(total_env_steps=200_000_000, num_envs=4096, unroll_length=32,
                     rollouts_per_iteration=4, num_minibatches=16, update_epochs=4,
                     discount=0.99, learning_rate=3e-4, entropy_cost=1e-3, reward_scaling=1.0,
                     clip_eps=0.2, lstm_size=128, policy_hidden=(128,), chunk_iterations=10)
    elif env_name.startswith("walker-"):
        # Playground's losses and rates, with 4x the envs and 1/8 of the gradient steps per env
        # step: walker-walk reached eval return 933.7 at 31.5M env steps, 166.8 s after process
        # start, on one H200 (benchmarks/RESULTS.md, 2026-12-16).
        # An H100 run of these settings reached 928.8 at 23.6M env steps (137.0 s), then one
        # iteration's update left the trust region (mean approx KL 5.2, then 18) and the policy
        # collapsed to return 22; the best evaluation is exported to RUN/best for that reason.
        # No KL guard by default: at kl_guard=0.1 a guard that undid the step crossing it
        # stalled (623.2 at 31.5M, H100, 2026-12-17), and one that keeps the steps taken
        # (stable-baselines3's rule) learned too slowly (best 669.2 in 55.1M env steps, H200,
        # 2026-12-19); benchmarks/RESULTS.md has both runs. On the CPU preset the KL-adaptive
        # rate (--lr-schedule adaptive --desired-kl 0.02) removed the KL spikes, which were large
        # actor steps, on two seeds (RESULTS.md, 2026-12-20); on an H200 the same rule, between
        # rsl_rl's bounds [1e-5, 1e-2], swung from bound to bound within iterations and learned
        # too slowly (best 366.3 in 39.3M env steps, 2026-12-20). Capped at the constant rate's
        # 1e-3 (floor 1e-4), the rate can only come down when the KL passes 0.04: on an H200 it
        # learned as fast per env step as the constant rate (936.6 at 23.6M env steps, 911.7 at
        # 31.5M) with no iteration's mean KL above 0.075 (2026-12-20), and on three CPU seeds it
        # did as well or better, so it is the preset since then.
        cfg = Config(num_envs=8192, unroll_length=20, rollouts_per_iteration=2, num_minibatches=16,
                     update_epochs=4, chunk_iterations=8, eval_every=3, lr_schedule="adaptive",
                     desired_kl=0.02, lr_min=1e-4, lr_max=1e-3)
    else:
        cfg = Config()
    if small:
        cfg = dataclasses.replace(cfg, total_env_steps=2_000_000, num_envs=32, unroll_length=30,
                                  rollouts_per_iteration=4, num_minibatches=4, update_epochs=4,
                                  chunk_iterations=4, eval_envs=8, eval_every=4)
    return cfg


# --- state -------------------------------------------------------------------------------------
@struct.dataclass
class RolloutState:
    env_state: Any  # brax State, batched [B]
    mask: jax.Array  # [B, K] mask of each env's current episode
    first: jax.Array  # [B] bool: the current observation starts an episode
    carry: Any  # LSTM carry [B, ...] or ()
    episode_return: jax.Array  # [B] undiscounted return so far
    episode_length: jax.Array  # [B]
    history: Any = None  # in-loop imputation: [B, H, O] observations seen (failed entries zeroed)


@struct.dataclass
class TrainState:
    params: dict  # {'actor': ..., 'critic': ...}
    opt_state: Any
    normalizer: running_statistics.RunningStatisticsState
    rollout: RolloutState
    key: jax.Array
    iteration: jax.Array
    imputer: Any = None  # in-loop imputation: the imputer network's params
    imputer_opt: Any = None


@struct.dataclass
class Transition:
    obs: jax.Array  # raw observation [.., O]
    next_obs: jax.Array  # raw observation after the step (before any auto-reset) [.., O]
    mask: jax.Array  # [.., K] mask the behaviour policy saw
    first: jax.Array  # [..] obs starts an episode
    u: jax.Array  # pre-tanh action sample [.., A]
    log_prob: jax.Array  # behaviour log-prob of u [..]
    reward: jax.Array
    terminated: jax.Array  # episode ended by the task (no bootstrap)
    done: jax.Array  # terminated or truncated (GAE does not cross it)
    nan: jax.Array  # the step blew up in the simulator
    policy_obs: Any = None  # in-loop imputation: what the policy was given (imputed where failed)
    window: Any = None  # in-loop imputation: the imputer's input window [.., H, O]
    dropout_key: Any = None  # network dropout (mlp-netdrop): the key of the acting masks [.., 2]


# --- pure math ---------------------------------------------------------------------------------
def compute_gae(rewards, values, next_values, terminated, done, discount, lam):
    """Generalised advantage estimation along axis 0 (time).

    delta_t = r_t + discount * (1 - terminated_t) * V(s'_t) - V(s_t)
    A_t = delta_t + discount * lam * (1 - done_t) * A_{t+1},   A_T = 0.
    Args: all [T, ...]. Returns (advantages, value targets = advantages + values), [T, ...].
    """
    deltas = rewards + discount * (1.0 - terminated) * next_values - values

    def backward(adv_next, x):
        delta, d = x
        adv = delta + discount * lam * (1.0 - d) * adv_next
        return adv, adv

    _, adv = jax.lax.scan(backward, jnp.zeros_like(deltas[0]), (deltas, done), reverse=True)
    return adv, adv + values


def learning_rate_of(opt_state) -> jax.Array:
    """The current rate of an --lr-schedule adaptive optimiser state (apply_if_finite around
    inject_hyperparams)."""
    return opt_state.inner_state.hyperparams["learning_rate"]


def adapt_learning_rate(opt_state, kl, desired_kl, low=1e-5, high=1e-2):
    """rsl_rl's adaptive schedule: the rate / 1.5 when ``kl`` > 2 desired, x 1.5 when below half
    of it, kept in [low, high]; a non-finite ``kl`` leaves it alone."""
    lr = learning_rate_of(opt_state)
    new = jnp.where(kl > 2.0 * desired_kl, jnp.maximum(lr / 1.5, low),
                    jnp.where(kl < 0.5 * desired_kl, jnp.minimum(lr * 1.5, high), lr))
    inner = opt_state.inner_state
    inner = inner._replace(hyperparams=dict(inner.hyperparams, learning_rate=new.astype(lr.dtype)))
    return opt_state._replace(inner_state=inner)


def gradient_clip(max_norm: float, per_network: bool) -> optax.GradientTransformation:
    """Clip {'actor', 'critic'} gradients to ``max_norm``: their joint global norm, or each
    network's own (``per_network``)."""
    clip = optax.clip_by_global_norm(max_norm)
    if not per_network:
        return clip
    return optax.multi_transform(
        {"actor": clip, "critic": clip},
        lambda params: {part: jax.tree.map(lambda _, p=part: p, sub) for part, sub in params.items()})


def ppo_policy_loss(log_prob, old_log_prob, advantages, clip_eps):
    """Clipped surrogate, -mean(min(r A, clip(r, 1 - eps, 1 + eps) A)), r = exp(lp - lp_old).

    The log-ratio is clamped to +-20 before exp (r within [2e-9, 5e8]): such samples sit far
    outside the clip range either way, and an overflow to inf would turn the loss and gradient
    into NaN (inf x 0)."""
    ratio = jnp.exp(jnp.clip(log_prob - old_log_prob, -20.0, 20.0))
    unclipped = ratio * advantages
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages
    return -jnp.mean(jnp.minimum(unclipped, clipped)), ratio


# --- trainer -----------------------------------------------------------------------------------
class PPOAgent:
    """Acting interface (rme_jax.algo.Agent); params = {'actor', 'normalizer'}."""

    def __init__(self, actor: Actor, normalize: bool):
        self.actor, self.normalize = actor, normalize

    def init_carry(self, params, num_envs: int):
        return self.actor.init_carry(num_envs)

    def act(self, params, obs, mask, carry, reset, key, deterministic: bool = True):
        if self.normalize:
            obs = running_statistics.normalize(obs, params["normalizer"])
        loc, scale, carry = self.actor.apply(params["actor"], obs[:, None], mask[:, None],
                                             reset[:, None], carry)
        loc, scale = loc[:, 0], scale[:, 0]
        u = loc if deterministic else loc + scale * jax.random.normal(key, loc.shape)
        return jnp.tanh(u), carry


class PPOTrainer:
    shard_axes = {"rollout": 0}  # env-batched fields of TrainState (see rme_jax.sharding)
    # fields a portable checkpoint leaves out: a resume from it restarts the episodes
    transient_fields = ("rollout",)

    def __init__(self, cfg: Config, env):
        self.cfg, self.env = cfg, env
        self.layout = env.layout
        self.actor = Actor(self.layout, cfg.encoder, cfg.policy_hidden, env.action_size,
                           lstm_size=cfg.lstm_size)
        self.critic = Critic(cfg.value_hidden)
        # network dropout (the mlp-netdrop baseline) is part of the training policy: rollouts act
        # with it, each sample on masks from its own stored key, and the update re-draws the same
        # masks; evaluation acts without it (the mean network)
        self.netdrop = cfg.encoder.kind == "mlp-netdrop" and cfg.encoder.netdrop_rate > 0
        self.agent = PPOAgent(self.actor, cfg.normalize_observations)
        self.imputer = None
        if cfg.impute:
            self.imputer = imputation.Imputer(self.layout, imputation.parse_imputer(cfg.impute))
            self.imputer_optimizer = optax.apply_if_finite(optax.adam(cfg.impute_lr),
                                                           max_consecutive_errors=cfg.num_minibatches)
            # acting (evaluation, eval.py) goes through the same fill as the training rollouts
            self.agent = imputation.ImputingAgent(self.agent, self.imputer)
        # A minibatch whose gradient is not finite is skipped (params and Adam moments kept) and
        # counted in train/skipped_updates; only when a whole iteration's worth of updates in a
        # row fails do the NaNs go through, and the driver then stops at the last good checkpoint.
        make_opt = lambda learning_rate: optax.chain(  # noqa: E731
            gradient_clip(cfg.max_grad_norm, cfg.clip_per_network), optax.adam(learning_rate))
        if cfg.lr_schedule == "adaptive":  # the rate lives in the optimiser state (checkpointed)
            make_opt = optax.inject_hyperparams(make_opt)
        self.optimizer = optax.apply_if_finite(
            make_opt(learning_rate=cfg.learning_rate),
            max_consecutive_errors=cfg.num_minibatches * cfg.update_epochs)
        self.env_steps_per_iteration = cfg.env_steps_per_iteration
        self.num_iterations = cfg.num_iterations
        self._reset = jax.vmap(env.reset)
        self._step = jax.vmap(env.step)
        self.mesh = None

    def use_mesh(self, mesh) -> None:
        """Shard the env batch over ``mesh`` (None: one device); see rme_jax.sharding."""
        sharding.check_divisible(self.cfg.num_envs, mesh)
        self.mesh = mesh

    # --- helpers -----------------------------------------------------------------------------
    def _normalize(self, normalizer, obs):
        if not self.cfg.normalize_observations:
            return obs
        return running_statistics.normalize(obs, normalizer)

    def _critic_input(self, obs_n, mask):
        if self.cfg.privileged_critic:
            return obs_n
        masked, _ = masks_lib.apply_mask(obs_n, mask, self.layout)
        return jnp.concatenate([masked, mask], axis=-1)

    def _draw_masks(self, key, num):
        return masks_lib.maybe_sample_masks(key, self.layout, self.cfg.dropout_p, num,
                                            self.cfg.dropout)

    def agent_params(self, state: TrainState):
        params = {"actor": state.params["actor"], "normalizer": state.normalizer}
        if self.imputer is None:
            return params
        return {"policy": params, "imputer": self._imputer_params(state.imputer, state.normalizer)}

    @staticmethod
    def _imputer_params(net, normalizer):
        """The imputer works in the units of the policy's observation normaliser."""
        return {"net": net, "mean": normalizer.mean, "std": normalizer.std}

    def iteration(self, state: TrainState):
        return state.iteration

    # --- init --------------------------------------------------------------------------------
    def init(self, key: jax.Array) -> TrainState:
        n = self.cfg.num_envs
        key, k_env, k_mask, k_actor, k_critic = jax.random.split(key, 5)
        env_state = self._reset(jax.random.split(k_env, n))
        mask = self._draw_masks(k_mask, n)
        obs = env_state.obs
        carry = self.actor.init_carry(n)
        actor_params = self.actor.init(k_actor, obs[:1, None], mask[:1, None],
                                       jnp.ones((1, 1), bool), self.actor.init_carry(1))
        critic_params = self.critic.init(k_critic, self._critic_input(obs[:1], mask[:1]))
        params = {"actor": actor_params, "critic": critic_params}
        rollout = RolloutState(env_state=env_state, mask=mask, first=jnp.ones((n,), bool),
                               carry=carry, episode_return=jnp.zeros((n,)),
                               episode_length=jnp.zeros((n,)))
        normalizer = running_statistics.init_state(specs.Array((self.layout.obs_size,), jnp.float32))
        imputer = imputer_opt = None
        if self.imputer is not None:
            key, k_imp = jax.random.split(key)
            hist = self.imputer.cfg.history
            imputer = self.imputer.net.init(k_imp, jnp.zeros((1, hist, self.layout.obs_size)),
                                            jnp.ones((1, self.layout.num_droppable)))
            imputer_opt = self.imputer_optimizer.init(imputer)
            rollout = rollout.replace(history=jnp.zeros((n, hist, self.layout.obs_size)))
        return TrainState(params=params, opt_state=self.optimizer.init(params),
                          normalizer=normalizer, rollout=rollout, key=key,
                          iteration=jnp.zeros((), jnp.int32), imputer=imputer, imputer_opt=imputer_opt)

    # --- acting ------------------------------------------------------------------------------
    def _policy_input(self, imputer, normalizer, rs: RolloutState):
        """-> (observation and mask the policy is given, new imputation history)."""
        obs = rs.env_state.obs
        if self.imputer is None:
            return obs, rs.mask, rs.history
        history, filled = imputation.fill_step(self.imputer, self._imputer_params(imputer, normalizer),
                                               rs.history, obs, rs.mask, rs.first)
        return jax.lax.stop_gradient(filled), jnp.ones_like(rs.mask), history

    def _env_step(self, params, normalizer, reset_pool, rs: RolloutState, key, imputer=None):
        obs = rs.env_state.obs
        pol_obs, pol_mask, history = self._policy_input(imputer, normalizer, rs)
        obs_n = self._normalize(normalizer, pol_obs)
        drop_key = None
        if self.netdrop:  # act with network dropout, on masks the update re-draws from drop_key
            key, k_drop = jax.random.split(key)
            drop_key = jax.random.split(k_drop, obs.shape[0])
        loc, scale, carry = self.actor.apply(
            params["actor"], obs_n[:, None], pol_mask[:, None], rs.first[:, None], rs.carry,
            train=self.netdrop, dropout_key=None if drop_key is None else drop_key[:, None])
        loc, scale = loc[:, 0], scale[:, 0]
        u = loc + scale * jax.random.normal(key, loc.shape)
        nxt = self._step(rs.env_state, jnp.tanh(u))
        done = nxt.done
        truncation = nxt.info["truncation"]
        tr = Transition(obs=obs, next_obs=nxt.obs, mask=rs.mask, first=rs.first, u=u,
                        log_prob=gaussian_log_prob(u, loc, scale), reward=nxt.reward,
                        terminated=done * (1.0 - truncation), done=done, nan=nxt.info["nan"],
                        policy_obs=None if self.imputer is None else pol_obs,
                        window=None if self.imputer is None else history, dropout_key=drop_key)
        ep_ret = rs.episode_return + nxt.reward
        ep_len = rs.episode_length + 1
        finished = {"return": jnp.sum(ep_ret * done), "length": jnp.sum(ep_len * done),
                    "count": jnp.sum(done)}
        pool_state, pool_mask = reset_pool
        is_done = done > 0.5
        env_state = jax.tree.map(
            lambda a, b: jnp.where(is_done.reshape((-1,) + (1,) * (a.ndim - 1)), a, b),
            pool_state, nxt)
        rs = RolloutState(env_state=env_state,
                          mask=jnp.where(is_done[:, None], pool_mask, rs.mask),
                          first=is_done, carry=carry,
                          episode_return=ep_ret * (1.0 - done),
                          episode_length=ep_len * (1.0 - done), history=history)
        step_metrics = {k: jnp.mean(v) for k, v in nxt.metrics.items()}
        return rs, (tr, finished, step_metrics)

    def _unroll(self, params, normalizer, rs: RolloutState, key, imputer=None):
        """One unroll of ``unroll_length`` steps; returns transitions [T, B] and the carry at
        the unroll's start (for recurrent policies)."""
        cfg = self.cfg
        k_reset, k_mask, k_steps = jax.random.split(key, 3)
        reset_keys = jax.random.split(k_reset, cfg.num_envs)
        # the env's runtime params (reward weights, command ranges: envs.base.MjxEnv.reset) come
        # from the episodes running, which got them at init: they are data of this program, not
        # constants, so a run under other params compiles the very same program
        env_params = rs.env_state.info.get("env_params")
        fresh = (self._reset(reset_keys) if env_params is None
                 else jax.vmap(self.env.reset)(reset_keys, env_params))
        pool = sharding.constrain_envs((fresh, self._draw_masks(k_mask, cfg.num_envs)), self.mesh)
        rs = sharding.constrain_envs(rs, self.mesh)
        carry0 = rs.carry
        step = functools.partial(self._env_step, params, normalizer, pool, imputer=imputer)
        rs, (tr, finished, step_metrics) = jax.lax.scan(
            step, rs, jax.random.split(k_steps, cfg.unroll_length))
        return rs, (tr, carry0, finished, step_metrics)

    # --- learning ----------------------------------------------------------------------------
    def _loss(self, params, normalizer, mb, key):
        tr, carry0, adv, targets = mb  # tr leaves [Bm, T, ...]
        cfg = self.cfg
        obs_n = self._normalize(normalizer, tr.obs)
        k_drop, k_ent = jax.random.split(key)
        # the policy is evaluated on exactly what it was given while acting
        if self.imputer is None:
            pol_n, pol_mask = obs_n, tr.mask
        else:
            pol_n, pol_mask = self._normalize(normalizer, tr.policy_obs), jnp.ones_like(tr.mask)
        # network dropout on the acting masks (tr.dropout_key), so the ratio starts at 1
        loc, scale, _ = self.actor.apply(params["actor"], pol_n, pol_mask, tr.first, carry0,
                                         train=self.netdrop, dropout_key=tr.dropout_key,
                                         rngs={"dropout": k_drop})
        log_prob = gaussian_log_prob(tr.u, loc, scale)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        pg_loss, ratio = ppo_policy_loss(log_prob, tr.log_prob, adv, cfg.clip_eps)
        values = self.critic.apply(params["critic"], self._critic_input(obs_n, tr.mask))
        v_loss = 0.5 * jnp.mean((values - targets) ** 2)
        entropy = jnp.mean(tanh_gaussian_entropy(loc, scale, k_ent))
        total = pg_loss + cfg.value_cost * v_loss - cfg.entropy_cost * entropy
        return total, {"loss/policy": pg_loss, "loss/value": v_loss, "loss/entropy": entropy,
                       "loss/approx_kl": jnp.mean((ratio - 1.0) - jnp.log(ratio)),
                       "loss/clip_frac": jnp.mean(jnp.abs(ratio - 1.0) > cfg.clip_eps)}

    def _advantages(self, params, normalizer, tr: Transition):
        """tr leaves [N, T, ...] -> advantages, targets [N, T]."""
        cfg = self.cfg
        v_in = self._critic_input(self._normalize(normalizer, tr.obs), tr.mask)
        nv_in = self._critic_input(self._normalize(normalizer, tr.next_obs), tr.mask)
        values = self.critic.apply(params["critic"], v_in)
        next_values = self.critic.apply(params["critic"], nv_in)
        swap = lambda x: jnp.swapaxes(x, 0, 1)  # GAE runs over time on axis 0
        adv, targets = compute_gae(swap(tr.reward * cfg.reward_scaling), swap(values),
                                   swap(next_values), swap(tr.terminated), swap(tr.done),
                                   cfg.discount, cfg.gae_lambda)
        return swap(adv), swap(targets)

    def _iteration(self, ts: TrainState, _):
        cfg = self.cfg
        key, k_roll, k_update = jax.random.split(ts.key, 3)
        rs, (tr, carry0, finished, step_metrics) = jax.lax.scan(
            lambda rs, k: self._unroll(ts.params, ts.normalizer, rs, k, imputer=ts.imputer),
            ts.rollout, jax.random.split(k_roll, cfg.rollouts_per_iteration))
        # tr leaves [R, T, B, ...] -> sequences [R * B, T, ...]; carry0 [R, B, ...] -> [R * B, ...]
        tr = jax.tree.map(lambda x: jnp.swapaxes(x, 1, 2).reshape((-1,) + x.shape[1:2] + x.shape[3:]), tr)
        carry0 = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), carry0)
        # GAE and the SGD epochs normalise with the statistics the rollouts acted with, so the
        # update sees the behaviour policy's inputs (ratio 1 before the first step); the
        # statistics take in this iteration's observations afterwards
        normalizer = ts.normalizer
        adv, targets = self._advantages(ts.params, normalizer, tr)

        if self.imputer is not None:
            imputer_tr, tr = tr, tr.replace(window=None)  # the PPO minibatches need no windows
        params, opt_state, losses, guard_metrics = self._update(ts.params, ts.opt_state, normalizer,
                                                                (tr, carry0, adv, targets), k_update)

        imputer, imputer_opt = ts.imputer, ts.imputer_opt
        if self.imputer is not None:
            key, k_imp = jax.random.split(key)
            imputer, imputer_opt, imp_loss = self._update_imputer(imputer, imputer_opt, normalizer,
                                                                  imputer_tr, k_imp)

        count = finished["count"].sum()
        # Loss means over the minibatches with a finite gradient (the others were skipped by
        # apply_if_finite); NaN when there was none, which the driver treats as divergence.
        ok = jnp.isfinite(losses["grad_norm"])
        metrics = {k: jnp.sum(jnp.where(ok, v, 0.0)) / jnp.where(ok.any(), ok.sum(), jnp.nan)
                   for k, v in losses.items()}
        # the size of this iteration's change of each network's parameters (on the CPU preset
        # the KL spikes were large actor steps: benchmarks/RESULTS.md, 2026-12-20)
        for part in ("actor", "critic"):
            metrics[f"train/{part}_step_norm"] = optax.global_norm(
                jax.tree.map(jnp.subtract, params[part], ts.params[part]))
        metrics["train/approx_kl_max"] = jnp.where(  # the largest minibatch KL (before its step)
            ok.any(), jnp.max(jnp.where(ok, losses["loss/approx_kl"], -jnp.inf)), jnp.nan)
        metrics.update(guard_metrics)
        if cfg.lr_schedule == "adaptive":
            metrics["train/learning_rate"] = learning_rate_of(opt_state)
        metrics["train/skipped_updates"] = (opt_state.total_notfinite
                                            - ts.opt_state.total_notfinite).astype(jnp.float32)
        metrics.update({k: v.mean() for k, v in step_metrics.items()})
        metrics.update({
            "train/episode_return": finished["return"].sum() / jnp.maximum(count, 1.0),
            "train/episode_length": finished["length"].sum() / jnp.maximum(count, 1.0),
            "train/episodes": count,
            "train/reward": tr.reward.mean(),
            "train/nan_resets": tr.nan.sum(),
            "train/mask_present": tr.mask.mean(),
        })
        if self.imputer is not None:
            metrics["imputer/loss"] = imp_loss
        if cfg.normalize_observations:
            normalizer = running_statistics.update(normalizer, tr.obs.reshape(-1, tr.obs.shape[-1]))
        ts = TrainState(params=params, opt_state=opt_state, normalizer=normalizer, rollout=rs,
                        key=key, iteration=ts.iteration + 1, imputer=imputer, imputer_opt=imputer_opt)
        return ts, metrics

    def _update(self, params, opt_state, normalizer, data, k_update):
        """The SGD epochs of one iteration over ``data`` = (transitions [N, T, ...], initial
        recurrent carries [N, ...], advantages [N, T], value targets [N, T]) in minibatches of
        sequences; with ``kl_guard`` the iteration stops taking steps once the KL leaves the trust
        region. -> (params, opt_state, per-step losses [E, M], guard metrics)."""
        cfg = self.cfg
        tr, carry0, adv, targets = data
        num_seq = tr.reward.shape[0]
        grad_fn = jax.grad(self._loss, has_aux=True)

        guard = cfg.kl_guard > 0
        keep = lambda c, a, b: jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)  # noqa: E731

        def sgd_step(carry, mb_and_key):
            params, opt_state, stopped, kept = carry
            active = ~stopped  # no step was refused yet this iteration
            mb, k = mb_and_key
            grads, metrics = grad_fn(params, normalizer, mb, k)
            metrics["grad_norm"] = optax.global_norm(grads)  # what the clip sees (before it)
            for part in ("actor", "critic"):
                metrics[f"grad_norm/{part}"] = optax.global_norm(grads[part])
            if guard:
                # the steps taken so far left the trust region on this minibatch: they stay, this
                # and the remaining steps of the iteration are skipped. Before the first step the
                # KL is 0 up to numerics, so every iteration takes at least one step: the state
                # (params and Adam moments) always moves on, never repeating a refused step.
                over = active & (kept > 0) & (metrics["loss/approx_kl"] > cfg.kl_guard)
                stopped = stopped | over
            if cfg.lr_schedule == "adaptive":  # once more on the refusing step, then no longer
                opt_state = keep(active, adapt_learning_rate(opt_state, metrics["loss/approx_kl"],
                                                             cfg.desired_kl, cfg.lr_min,
                                                             cfg.lr_max), opt_state)
            updates, new_opt = self.optimizer.update(grads, opt_state, params)
            new_params = optax.apply_updates(params, updates)
            if guard:
                new_params, new_opt = keep(stopped, params, new_params), keep(stopped, opt_state, new_opt)
                kept = kept + (~stopped)
            return (new_params, new_opt, stopped, kept), metrics

        def epoch(carry, k):
            k_perm, k_drop = jax.random.split(k)
            perm = jax.random.permutation(k_perm, num_seq)
            shuffled = jax.tree.map(lambda x: x[perm].reshape((cfg.num_minibatches, -1) + x.shape[1:]),
                                    (tr, carry0, adv, targets))
            return jax.lax.scan(sgd_step, carry, (shuffled, jax.random.split(k_drop, cfg.num_minibatches)))

        sgd0 = (params, opt_state, jnp.array(False), jnp.array(0))
        (params, opt_state, stopped, kept), losses = jax.lax.scan(
            epoch, sgd0, jax.random.split(k_update, cfg.update_epochs))
        guard_metrics = {}
        if guard:
            # where the iteration's update ended, on a minibatch-sized share of the sequences
            share = jax.tree.map(lambda x: x[:num_seq // cfg.num_minibatches], data)
            kl_end = self._loss(params, normalizer, share, jax.random.fold_in(k_update, 1))[1]["loss/approx_kl"]
            guard_metrics = {"train/sgd_steps": kept.astype(jnp.float32),
                             "train/kl_guard_stop": stopped.astype(jnp.float32),
                             "train/kl_end": kl_end}
        return params, opt_state, losses, guard_metrics

    def _update_imputer(self, net, opt_state, normalizer, tr: Transition, key):
        """One epoch of Adam over this iteration's steps: predict each step's true observation
        from the window the rollout fed the imputer, on the failed entries (paper Sec. 8.10 b:
        the imputer trained simultaneously with the policy). -> (net, opt_state, mean loss)."""
        cfg = self.cfg
        flat = lambda x: x.reshape((-1,) + x.shape[2:])  # [N, T, ...] -> [N * T, ...]
        windows, targets, mask = flat(tr.window), flat(tr.obs), flat(tr.mask)
        stats = self._imputer_params(None, normalizer)  # imputation_loss puts each net in
        n = windows.shape[0] - windows.shape[0] % cfg.num_minibatches
        perm = jax.random.permutation(key, windows.shape[0])[:n].reshape(cfg.num_minibatches, -1)

        def loss_fn(net, idx):
            sse, count = imputation.imputation_loss(self.imputer, net, stats, windows[idx],
                                                    targets[idx], mask[idx])
            return sse / jnp.maximum(count, 1.0)

        def step(carry, idx):
            net, opt_state = carry
            loss, grads = jax.value_and_grad(loss_fn)(net, idx)
            updates, opt_state = self.imputer_optimizer.update(grads, opt_state, net)
            return (optax.apply_updates(net, updates), opt_state), loss

        (net, opt_state), losses = jax.lax.scan(step, (net, opt_state), perm)
        return net, opt_state, jnp.mean(losses)

    # --- the contract of rme_jax.algo.Trainer ------------------------------------------------
    def run_chunk(self, state: TrainState, num_iterations: int | None = None):
        n = num_iterations or self.cfg.chunk_iterations
        return jax.lax.scan(self._iteration, state, None, length=n)

    def train(self, key: jax.Array):
        return self.run_chunk(self.init(key), self.num_iterations)


def make_train(cfg: Config, env) -> PPOTrainer:
    return PPOTrainer(cfg, env)
