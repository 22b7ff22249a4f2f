"""TD-MPC2 hyper-parameters: the official 5M-parameter defaults, plus what batching adds.

Official values come from ``tdmpc2/config.yaml`` of nicklashansen/tdmpc2 (model_size 5). What
the official single-env loop does not have is under "batched loop": several envs acting at once
and an integer number of updates per iteration. ``updates_per_iteration == num_envs`` keeps the
official ratio of one update per agent step.
"""

from __future__ import annotations

import dataclasses
import math

from rme_jax.config import field
from rme_jax.encoder import EncoderConfig
from rme_jax.tdmpc2.math import discount_heuristic

MASK_SOURCES = ("fresh", "stored")
# The official TD-MPC2 initialises every Linear layer, its encoder's included, with std 0.02
# (common/init.py); the encoder's layers are followed by LayerNorms, so the weights' scale sets
# how fast Adam moves them relative to their size.
ENCODER = EncoderConfig(kind="rme", init_std=0.02)
EVAL_ACTIONS = ("mean", "elite")


@dataclasses.dataclass(frozen=True)
class Config:
    """TD-MPC2 hyper-parameters (defaults: the official 5M model, batched over envs)."""

    # --- environment (agent steps: one agent step = action_repeat control steps) -------------
    action_repeat: int = field(2, "control steps per agent step (the env must be built with it)")
    episode_length: int = field(500, "agent steps per episode (the env must be built with it)")

    # --- batched loop -----------------------------------------------------------------------
    total_env_steps: int = field(200_000, "agent steps of the whole run, summed over envs")
    num_envs: int = field(16, "parallel environments")
    updates_per_iteration: int = field(16, "gradient updates per iteration (one agent step of "
                                           "every env); num_envs = the official 1 per agent step")
    seed_steps: int | None = field(None, "random-action agent steps before training; None: "
                                         "max(1000, 5 episodes), as official")
    pretrain_updates: int | None = field(None, "updates once the seed data is in; None: "
                                               "seed_steps, as official")
    chunk_iterations: int = field(50, "iterations per compiled chunk; logs and checkpoints "
                                      "between chunks")
    mpc: bool = field(True, "act with MPPI while training (official); False: the policy prior")
    eval_mpc: bool = field(True, "evaluate with MPPI; False: the policy prior's mean")
    eval_envs: int = field(16, "environments per evaluation (0: no evaluation)")
    eval_every: int = field(4, "evaluate every this many chunks (0: only at the end)")
    unroll: bool = field(True, "unroll the horizon loops: faster on a GPU, slower to compile")

    # --- sensors and modality dropout -------------------------------------------------------
    dropout: bool = field(True, "modality dropout in training batches")
    act_dropout: bool = field(False, "also drop sensors in acting episodes (one mask per "
                                     "episode); the paper drops them when sampling a training "
                                     "batch only. Needed by mask_source='stored'")
    dropout_p: float = field(0.5, "drop probability of each sensor in the chosen subset")
    mask_source: str = field("fresh", "training masks: 'fresh' per sample (paper) or 'stored' "
                                      "(the acting episode's)")

    # --- replay -----------------------------------------------------------------------------
    buffer_size: int = field(1_000_000, "replay capacity in transitions, over all envs")
    batch_size: int = field(256, "sequences per update")

    # --- world model (official 5M) ----------------------------------------------------------
    encoder: EncoderConfig = field(ENCODER, "observation encoder (rme: the paper's; mlp: the "
                                   "official TD-MPC2 state encoder)")
    latent_dim: int = field(512, "latent width")
    mlp_dim: int = field(512, "hidden width of dynamics, reward, Q and policy MLPs")
    simnorm_dim: int = field(8, "SimNorm group size")
    num_q: int = field(5, "Q heads")
    q_dropout: float = field(0.01, "dropout after the first layer of each Q head")
    num_bins: int = field(101, "discrete-regression bins (symlog space)")
    vmin: float = field(-10.0, "lowest bin (symlog space)")
    vmax: float = field(10.0, "highest bin (symlog space)")
    log_std_min: float = field(-10.0, "policy log-std lower bound")
    log_std_max: float = field(2.0, "policy log-std upper bound")

    # --- losses -----------------------------------------------------------------------------
    horizon: int = field(3, "model rollout and planning horizon")
    rho: float = field(0.5, "per-step loss weight decay over the horizon")
    consistency_coef: float = field(20.0, "latent consistency loss weight")
    reward_coef: float = field(0.1, "reward loss weight")
    value_coef: float = field(0.1, "value loss weight")
    entropy_coef: float = field(1e-4, "policy entropy weight (times the action dim, official)")
    tau: float = field(0.01, "target-Q EMA rate and running Q-scale EMA rate")
    discount: float | None = field(None, "discount; None: official heuristic from the episode "
                                         "length (0.99 at 500)")
    discount_denom: float = field(5.0, "discount heuristic: (L/denom - 1) / (L/denom)")
    discount_min: float = field(0.95, "discount heuristic lower clip")
    discount_max: float = field(0.995, "discount heuristic upper clip")

    # --- optimisation -----------------------------------------------------------------------
    lr: float = field(3e-4, "Adam learning rate (world model and policy)")
    enc_lr_scale: float = field(0.3, "encoder learning-rate multiplier")
    grad_clip_norm: float = field(20.0, "global gradient-norm clip")
    pi_adam_eps: float = field(1e-5, "the policy optimiser's Adam eps (official)")

    # --- planning (MPPI) --------------------------------------------------------------------
    iterations: int = field(6, "MPPI iterations")
    num_samples: int = field(512, "MPPI action sequences per iteration")
    num_elites: int = field(64, "MPPI elites")
    num_pi_trajs: int = field(24, "of the samples, sequences from the policy prior")
    min_std: float = field(0.05, "MPPI std lower bound")
    max_std: float = field(2.0, "MPPI std upper bound (and initial std)")
    temperature: float = field(0.5, "MPPI elite weighting temperature")
    eval_action: str = field("mean", "deterministic MPPI action: 'mean' of the plan, or "
                                     "'elite' (an elite drawn by weight, official eval mode)")

    def __post_init__(self):
        if self.mask_source not in MASK_SOURCES:
            raise ValueError(f"mask_source must be one of {MASK_SOURCES}, got {self.mask_source!r}")
        if self.mask_source == "stored" and self.dropout and not self.act_dropout:
            raise ValueError("mask_source='stored' trains on the acting episodes' masks, which "
                             "are all present without act_dropout=True")
        if self.eval_action not in EVAL_ACTIONS:
            raise ValueError(f"eval_action must be one of {EVAL_ACTIONS}, got {self.eval_action!r}")
        if self.latent_dim % self.simnorm_dim:
            raise ValueError(f"latent_dim {self.latent_dim} is not a multiple of simnorm_dim "
                             f"{self.simnorm_dim}")
        if not 0 < self.num_elites <= self.num_samples:
            raise ValueError("num_elites must lie in [1, num_samples]")
        if not 0 <= self.num_pi_trajs < self.num_samples:
            raise ValueError("num_pi_trajs must lie in [0, num_samples)")
        if self.num_q < 2:
            raise ValueError("num_q must be at least 2 (targets use two random heads)")

    # --- derived ----------------------------------------------------------------------------
    @property
    def seed_steps_resolved(self) -> int:
        if self.seed_steps is not None:
            return self.seed_steps
        return max(1000, 5 * self.episode_length)

    @property
    def seed_iterations(self) -> int:
        """Iterations of random actions (each advances num_envs agent steps)."""
        return math.ceil(self.seed_steps_resolved / self.num_envs)

    @property
    def pretrain_updates_resolved(self) -> int:
        return self.seed_steps_resolved if self.pretrain_updates is None else self.pretrain_updates

    @property
    def gamma(self) -> float:
        """The discount: ``discount`` if set, else the official episode-length heuristic."""
        if self.discount is not None:
            return self.discount
        return discount_heuristic(self.episode_length, self.discount_denom, self.discount_min,
                                  self.discount_max)

    @property
    def env_steps_per_iteration(self) -> int:
        return self.num_envs

    @property
    def num_iterations(self) -> int:
        return max(1, math.ceil(self.total_env_steps / self.num_envs))

    @property
    def capacity_per_env(self) -> int:
        """Rows of each env's replay stream. Not capped at the run length (the official
        min(buffer_size, steps)) so that a resumed run may change total_env_steps."""
        return max(math.ceil(self.buffer_size / self.num_envs), self.horizon + 1)

    @property
    def updates_per_agent_step(self) -> float:
        return self.updates_per_iteration / self.num_envs

    @property
    def env_overrides(self) -> dict[str, int]:
        """What ``envs.make`` needs for the env this config trains on."""
        return {"action_repeat": self.action_repeat, "episode_length": self.episode_length}

    def make_env(self, env_name: str):
        import envs

        return envs.make(env_name, **self.env_overrides)

    @classmethod
    def preset(cls, env_name: str, small: bool = False, **overrides) -> "Config":
        return preset(env_name, small, **overrides)


def preset(env_name: str, small: bool = False, **overrides) -> Config:
    """Defaults for ``env_name``. DMC tasks (the walker): action repeat 2 and 500-step episodes,
    as the official TD-MPC2; other envs keep their own control rate and time limit. ``small``
    gives a CPU-sized run of the same algorithm (tiny networks and planner)."""
    base: dict = {}
    if not env_name.startswith("walker-"):
        import envs

        env_cfg = envs.default_config(env_name)
        base.update(action_repeat=env_cfg.action_repeat, episode_length=env_cfg.episode_length)
    if small:
        base.update(SMALL)
    return Config(**{**base, **overrides})


# A CPU-sized configuration: the same algorithm with tiny networks, planner and run.
SMALL = dict(
    total_env_steps=20_000, buffer_size=20_000, num_envs=4, updates_per_iteration=4,
    seed_steps=1_000,
    pretrain_updates=200, chunk_iterations=25, eval_envs=4, eval_every=10, batch_size=64,
    latent_dim=64, mlp_dim=64, num_q=2, iterations=3, num_samples=64, num_elites=8,
    num_pi_trajs=4, unroll=False,
    encoder=dataclasses.replace(ENCODER, d_model=32, num_heads=2, ff_dim=32, hidden=(64,)))
