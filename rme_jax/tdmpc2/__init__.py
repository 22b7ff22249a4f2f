"""TD-MPC2 (Hansen et al., 2024) in JAX, with the RME as its encoder.

>>> import envs
>>> from rme_jax import tdmpc2
>>> cfg = tdmpc2.preset("walker-walk")                    # official 5M model, RME encoder
>>> env = envs.make("walker-walk", **cfg.env_overrides)    # action repeat 2, 500-step episodes
>>> trainer = tdmpc2.make_train(cfg, env)
>>> state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
>>> state, metrics = jax.jit(trainer.run_chunk)(state)    # cfg.chunk_iterations iterations

Modules, in data-path order: ``buffer`` (replay on the device), ``world_model`` (encoder,
dynamics, reward, Q heads, policy prior), ``math`` (two-hot, SimNorm, squashing), ``losses`` and
``update`` (one gradient step), ``mppi`` (the planner), ``agent`` (acting), ``train`` (the
compiled loop). See docs/tdmpc2.md.
"""

from rme_jax.tdmpc2.agent import Agent
from rme_jax.tdmpc2.config import Config, preset
from rme_jax.tdmpc2.train import Trainer, TrainState, make_train

# train.py's default --checkpoint-minutes (rme_jax.algo): the training state holds the replay, a
# save of which (25.5 MB at the CPU preset's 120k transitions) took as long as a chunk on the
# 2-core CPU (benchmarks/RESULTS.md, "What a checkpoint costs")
CHECKPOINT_MINUTES = 1.0

__all__ = ["Agent", "Config", "Trainer", "TrainState", "make_train", "preset"]
