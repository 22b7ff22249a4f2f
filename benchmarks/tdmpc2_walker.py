"""Train TD-MPC2 (RME encoder, modality dropout) on an MJX walker task and record its curve.

Prints and writes (``--out``, JSON) the evaluation return (no failure; optionally under each
single-sensor failure) against agent steps and against seconds, training-episode returns,
updates/s, agent steps/s, compile time and peak device memory (``peak_bytes_in_use``).

    # GPU (defaults: 16 envs, 16 updates per iteration = 1 update per agent step, as official)
    python3 benchmarks/tdmpc2_walker.py --steps 200000 --out $OUT/tdmpc2_walker.json
    # CPU smoke test at tiny scale
    python3 benchmarks/tdmpc2_walker.py --tiny --out /tmp/tdmpc2_tiny.json

``--ckpt-dir DIR`` saves the whole TrainState (rme_jax.checkpoint) and the curve every
``--ckpt-every`` seconds and at the end, and resumes from DIR when it holds a checkpoint, so an
interrupted run continues the same run. ``--max-seconds`` stops training (and checkpoints) at a
wall-clock budget.

Throughput. Each iteration advances every env by one agent step and then runs ``--utd``
updates; updates are sequential, so wall-clock is about iterations x (env step + MPPI + utd x
update). More envs for the same update ratio cost little per iteration (batched MPPI and MJX)
but lag the data behind the policy by ``num_envs`` steps; fewer updates per agent step (--utd
below --num-envs) trade sample efficiency for speed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import envs  # noqa: E402
from benchmarks.common import write  # noqa: E402
from rme_jax.checkpoint import Checkpointer  # noqa: E402
from rme_jax.evaluation import make_evaluator  # noqa: E402
from rme_jax.masks import single_failure_masks  # noqa: E402
from rme_jax.tdmpc2 import config as td_config  # noqa: E402
from rme_jax.tdmpc2 import make_train, preset  # noqa: E402

TINY = dict(latent_dim=16, mlp_dim=32, num_q=2, iterations=2, num_samples=32, num_elites=4,
            num_pi_trajs=4, batch_size=16, unroll=False,
            encoder=dataclasses.replace(td_config.ENCODER, d_model=16, num_heads=2, ff_dim=16,
                                        hidden=(32,)))


# --- the run ---------------------------------------------------------------------------------
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="walker-walk")
    p.add_argument("--steps", type=int, default=200_000, help="agent steps over all envs")
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--utd", type=int, default=None, help="updates per iteration (default num-envs)")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--buffer-size", type=int, default=None,
                   help="replay capacity (default --steps, the official min(1M, steps); a "
                        "resumed run needs the same value)")
    p.add_argument("--encoder", default="rme", help="rme, rme-tokens, mlp, mlp-sd, mlp-netdrop")
    p.add_argument("--no-dropout", action="store_true", help="train without modality dropout")
    p.add_argument("--dropout-p", type=float, default=0.5)
    p.add_argument("--act-dropout", action="store_true",
                   help="also drop sensors in acting episodes (default: training batches only)")
    p.add_argument("--policy-acting", action="store_true", help="act with the prior, not MPPI")
    p.add_argument("--chunk", type=int, default=50, help="iterations per compiled chunk")
    p.add_argument("--eval-every", type=int, default=10_000, help="agent steps between evals")
    p.add_argument("--eval-envs", type=int, default=8, help="episodes per evaluated mask")
    p.add_argument("--eval-failures", action="store_true",
                   help="at the end (all steps done, or stopped by --max-seconds), also evaluate "
                        "under each single-sensor failure")
    p.add_argument("--failures-reserve", type=float, default=90.0,
                   help="with --eval-failures and --max-seconds: seconds of the budget kept for "
                        "that sweep (its compile included; training stops this much earlier)")
    p.add_argument("--max-seconds", type=float, default=None)
    p.add_argument("--ckpt-dir", default=None)
    p.add_argument("--ckpt-every", type=float, default=300.0, help="seconds between checkpoints")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tiny", action="store_true", help="tiny networks and run, for the CPU")
    p.add_argument("--out", default=None, help="JSON results path")
    return p.parse_args(argv)


def build_config(args):
    kw = dict(num_envs=args.num_envs, total_env_steps=args.steps, batch_size=args.batch_size,
              buffer_size=args.buffer_size or min(args.steps, 1_000_000),
              updates_per_iteration=args.utd or args.num_envs, dropout=not args.no_dropout,
              act_dropout=args.act_dropout, dropout_p=args.dropout_p, mpc=not args.policy_acting,
              chunk_iterations=args.chunk)
    if args.tiny:
        kw.update(TINY, num_envs=min(args.num_envs, 2), updates_per_iteration=args.utd or 2,
                  total_env_steps=min(args.steps, 120), buffer_size=args.buffer_size or 120,
                  seed_steps=20, pretrain_updates=4,
                  episode_length=30, chunk_iterations=min(args.chunk, 10),
                  batch_size=min(args.batch_size, 16))
    kw["encoder"] = dataclasses.replace(kw.get("encoder", td_config.ENCODER), kind=args.encoder)
    return preset(args.env, **kw)


def peak_memory_bytes():
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


class Run:
    """The training state, its compiled chunk and evaluation, and the record being written."""

    def __init__(self, args):
        self.args, self.t_start = args, time.time()
        self.cfg = cfg = build_config(args)
        self.env = envs.make(args.env, **cfg.env_overrides)
        self.trainer = make_train(cfg, self.env)
        self.names, self.fail = single_failure_masks(self.trainer.layout)
        evaluate = make_evaluator(self.env, self.trainer.agent, args.eval_envs)
        self.evaluate = jax.jit(evaluate)
        self.sweep = jax.jit(jax.vmap(evaluate, in_axes=(None, 0, None)))
        self.ckpt = Checkpointer(args.ckpt_dir) if args.ckpt_dir else None
        # The config's eval_envs/eval_every are train.py's (episodes, chunks); this script
        # evaluates on its own schedule (args: --eval-envs episodes every --eval-every agent
        # steps), so they are left out of the record rather than written with values unused.
        cfg_record = {k: v for k, v in dataclasses.asdict(cfg).items()
                      if k not in ("eval_envs", "eval_every")}
        self.record = dict(config=_jsonable(cfg_record), args=vars(args), curve=[],
                           train_episodes=[], resumed_from=None)
        self.prior_wall, self.prior_train, self.train_s, self.eval_compile_s = 0.0, 0.0, 0.0, None
        key = jax.random.PRNGKey(args.seed)
        k_init, self.k_eval = jax.random.split(key)
        if self.ckpt is not None and self.ckpt.latest_step() is not None:
            like = jax.eval_shape(self.trainer.init, k_init)
            state, meta = self.ckpt.restore(like, expect={"env": args.env, "algo": "tdmpc2"})
            self.state = state
            self.record.update(curve=meta["curve"], train_episodes=meta["train_episodes"],
                               resumed_from=int(self.state.iteration))
            self.prior_wall, self.prior_train = meta["wall_s"], meta["train_s"]
            print(f"resumed at iteration {int(self.state.iteration)}", flush=True)
        else:
            self.state = jax.jit(self.trainer.init)(k_init)
        # A fresh and a restored state both go through host memory (no weak types, no committed
        # device), so they compile to the same program and a resumed run hits the XLA cache
        # (JAX_CACHE=1 in device_session.sh); before, only the restored one did, and missed.
        self.state = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), self.state)
        t = time.time()
        self.chunk = jax.jit(self.trainer.run_chunk, donate_argnums=0).lower(self.state).compile()
        self.compile_s = time.time() - t

    def wall(self):
        return self.prior_wall + time.time() - self.t_start

    def steps(self):
        return int(self.state.iteration) * self.cfg.num_envs

    def eval_point(self):
        """Evaluation return without failure (the curve)."""
        steps, t = self.steps(), time.time()
        out = self.evaluate(self.trainer.agent_params(self.state), jnp.ones(self.fail.shape[1]),
                            jax.random.fold_in(self.k_eval, steps))
        ret = np.asarray(out["return"])
        if self.eval_compile_s is None:
            self.eval_compile_s = time.time() - t
        point = dict(agent_steps=steps, wall_s=self.wall(), train_s=self.prior_train + self.train_s,
                     eval_return=float(ret.mean()), eval_return_std=float(ret.std()),
                     updates=int(self.state.updates), eval_s=time.time() - t)
        self.record["curve"].append(point)
        print(f"[eval] steps {steps:>8d}  return {point['eval_return']:7.1f}  wall "
              f"{point['wall_s']:7.1f} s  train {point['train_s']:7.1f} s", flush=True)

    def eval_failures(self):
        """Mean return under no failure and under each single-sensor failure (same episodes)."""
        t = time.time()
        out = self.sweep(self.trainer.agent_params(self.state), jnp.asarray(self.fail),
                         jax.random.fold_in(self.k_eval, self.steps()))
        per_mask = np.asarray(out["return"]).mean(axis=1)
        res = dict(agent_steps=self.steps(), returns=dict(zip(self.names, map(float, per_mask))),
                   failure_mean=float(per_mask[1:].mean()), failure_min=float(per_mask[1:].min()),
                   seconds=time.time() - t)
        self.record["failures"] = res
        print("[failures] " + "  ".join(f"{n} {v:.1f}" for n, v in res["returns"].items()),
              flush=True)

    def save(self):
        meta = dict(env=self.args.env, algo="tdmpc2", iteration=int(self.state.iteration),
                    curve=self.record["curve"], train_episodes=self.record["train_episodes"],
                    wall_s=self.wall(), train_s=self.prior_train + self.train_s)
        self.ckpt.save(int(self.state.iteration), self.state, meta)


def main(argv=None):
    args = parse_args(argv)
    run = Run(args)
    cfg = run.cfg
    print(f"device {jax.devices()[0].device_kind}; {args.env}: {cfg.num_envs} envs, "
          f"{cfg.updates_per_iteration} updates/iteration ({cfg.updates_per_agent_step:g} per "
          f"agent step), batch {cfg.batch_size}, encoder {cfg.encoder.kind}, dropout "
          f"{cfg.dropout} (p={cfg.dropout_p}), seed steps {cfg.seed_steps_resolved}, "
          f"{cfg.num_iterations} iterations; chunk compiled in {run.compile_s:.1f} s", flush=True)
    updates0, steps0 = int(run.state.updates), run.steps()
    next_eval = (steps0 // args.eval_every + 1) * args.eval_every
    last_ckpt = time.time()
    # training stops here; with --eval-failures the sweep's reserve is kept out of --max-seconds
    budget = args.max_seconds and args.max_seconds - (args.failures_reserve if args.eval_failures else 0)
    while int(run.state.iteration) < cfg.num_iterations:
        t = time.time()
        run.state, m = run.chunk(run.state)
        m = jax.device_get(m)
        run.train_s += time.time() - t
        steps, n_ep = run.steps(), m["train/episodes"]
        if n_ep.sum() > 0:
            ret = float((m["train/episode_return"] * n_ep).sum() / n_ep.sum())
            run.record["train_episodes"].append(dict(agent_steps=steps, train_return=ret))
        trained = m["train/updates"] > 0
        losses = ({k: float(np.mean(m[k][trained])) for k in
                   ("loss/consistency", "loss/reward", "loss/value", "loss/policy", "pi/q_scale")}
                  if trained.any() else {})
        rate = max(run.train_s, 1e-9)
        print(f"steps {steps:>8d}  updates {int(run.state.updates):>8d}  "
              f"{(int(run.state.updates) - updates0) / rate:7.1f} upd/s  "
              f"{(steps - steps0) / rate:7.1f} steps/s  "
              + " ".join(f"{k} {v:.3g}" for k, v in losses.items()), flush=True)
        finished = int(run.state.iteration) >= cfg.num_iterations
        if steps >= next_eval or finished:
            run.eval_point()
            next_eval = (steps // args.eval_every + 1) * args.eval_every
        out_of_time = bool(args.max_seconds) and time.time() - run.t_start > budget
        if run.ckpt is not None and (time.time() - last_ckpt > args.ckpt_every or out_of_time
                                     or finished):
            run.save()
            last_ckpt = time.time()
        if out_of_time:
            print(f"stopping at the {budget:.0f} s budget", flush=True)
            break

    if args.eval_failures:  # on the state reached, whether or not all steps were done
        run.eval_failures()
    rate = max(run.train_s, 1e-9)
    rec = run.record
    rec.update(
        device=jax.devices()[0].device_kind, compile_s=run.compile_s,
        eval_compile_s=run.eval_compile_s, train_s=run.prior_train + run.train_s,
        wall_s=run.wall(), agent_steps=run.steps(), updates=int(run.state.updates),
        updates_per_s=(int(run.state.updates) - updates0) / rate,
        agent_steps_per_s=(run.steps() - steps0) / rate, peak_bytes_in_use=peak_memory_bytes(),
        final_eval_return=rec["curve"][-1]["eval_return"] if rec["curve"] else None)
    keys = ("device", "agent_steps", "updates", "updates_per_s", "agent_steps_per_s", "compile_s",
            "train_s", "wall_s", "peak_bytes_in_use", "final_eval_return")
    print(json.dumps({k: rec[k] for k in keys}), flush=True)
    write(args.out, rec)
    return rec


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x if isinstance(x, (int, float, str, bool, type(None))) else str(x)


if __name__ == "__main__":
    main()
