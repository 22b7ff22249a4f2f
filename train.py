#!/usr/bin/env python
"""Train a sensor-failure-robust policy on a batched MJX environment.

Examples:
  python train.py                                    # walker-walk, PPO, RME + modality dropout
  python train.py --env cassie --algo ppo            # Cassie, LSTM policy, RME
  python train.py --env walker-walk --algo tdmpc2 --encoder rme
  python train.py --encoder mlp --no-dropout         # zero-imputation baseline
  python train.py --num-seeds 4 --steps 20000000     # four seeds in one program
  python train.py --resume runs/walker-walk-ppo-rme-20261212-101500
  python train.py --env-set episode_length=500 --lr 3e-4 --encoder.d-model 256
  python train.py --env cassie --stage 1 --init-from runs/<cassie run>   # the paper's stage 1 (2: + pushes)

Every field of the algorithm's config has a flag (see --help with --algo); --preset picks the
per-environment defaults those flags edit ('auto' picks a small config on a CPU-only machine).
"""

from __future__ import annotations

import time

_STARTED = time.time()  # before the heavy imports: a script run's clock includes them

import argparse
import dataclasses
import os
import signal
import sys
import threading

import envs as envs_lib
from rme_jax import config as config_lib
from rme_jax import driver, evaluation
from rme_jax.runlog import new_run_dir


def _base_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                allow_abbrev=False, add_help=False)
    p.add_argument("--env", default="walker-walk", help=f"environment: {', '.join(envs_lib.names())}")
    p.add_argument("--algo", default="ppo", help=f"algorithm: {', '.join(driver.ALGOS)}")
    p.add_argument("--preset", default="auto", choices=("auto", "default", "cpu"),
                   help="hyper-parameter preset: 'default' (GPU scale), 'cpu' (small, minutes on a "
                        "CPU), 'auto' (cpu when JAX sees no accelerator)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the run")
    p.add_argument("--num-seeds", type=int, default=1, help="seeds trained side by side (vmap)")
    p.add_argument("--run-dir", default=None, help="run directory (default: runs/<env>-<algo>-...)")
    p.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue this run")
    p.add_argument("--resume-step", type=int, default=None, help="with --resume: checkpoint step")
    p.add_argument("--init-from", default=None, metavar="RUN_DIR",
                   help="a new run whose policy/value parameters and normaliser start as this "
                        "run's (fine-tuning, e.g. Cassie stage 2 from stage 1; same env, algo "
                        "and network; optimiser and counters start afresh)")
    p.add_argument("--init-step", type=int, default=None, help="with --init-from: its checkpoint step")
    p.add_argument("--no-dropout", action="store_true", help="disable modality dropout")
    p.add_argument("--checkpoint-every", type=int, default=1, help="checkpoint every N chunks")
    p.add_argument("--checkpoint-minutes", type=float, default=None,
                   help="... and no sooner than M minutes after the last save (the session's last "
                        "chunk is always saved). Default: 1 for tdmpc2, whose state holds the "
                        "replay buffer (a save can take as long as a chunk), 0 for ppo")
    p.add_argument("--env-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override an environment config field (repeatable); FIELD.SUB=VALUE "
                        "sets a field of a nested config, e.g. reward.weights=0.1,0.1,...")
    p.add_argument("--stage", type=int, default=None, metavar="N",
                   help="Cassie's robustness stage of the paper: 0 nominal, 1 dynamics randomisation "
                        "(--env-set randomize=true), 2 that plus 30 N pushes (and push_force=30); "
                        "--env-set items given as well apply on top")
    p.add_argument("--max-chunks", type=int, default=None, help="stop after N chunks (resumable)")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="stop after this much wall-clock time, at a chunk boundary (resumable)")
    p.add_argument("--max-total-minutes", type=float, default=None,
                   help="stop before the run's wall-clock summed over all its sessions (its time_s) "
                        "would pass this, at a chunk boundary (resumable)")
    p.add_argument("--stop-at-return", type=float, default=None, metavar="R",
                   help="stop after the first evaluation (no failure) whose return reaches R, at "
                        "that chunk (resumable): time to a target return")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--devices", type=int, default=1,
                   help="shard the env batch over this many local devices (0: all)")
    p.add_argument("--unsafe-cpu-worlds", action="store_true",
                   help="run a Cassie config of more than 48 vmapped worlds on a CPU anyway (it can "
                        "deadlock XLA:CPU: docs/cassie.md, section 5)")
    return p


def _full_parser(algo_mod) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(parents=[_base_parser()], description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                allow_abbrev=False)
    short = p.add_argument_group("shortcuts")
    short.add_argument("--encoder", dest="encoder.kind", default=None,
                       help="encoder kind (= --encoder.kind): rme, rme-tokens, mlp, mlp-sd, mlp-netdrop")
    short.add_argument("--steps", dest="total_env_steps", type=int, default=None,
                       help="total environment steps (= --total-env-steps)")
    names = config_lib.flatten_names(algo_mod.Config)
    if "lr" not in names and "learning_rate" in names:
        short.add_argument("--lr", dest="learning_rate", type=float, default=None,
                           help="learning rate (= --learning-rate)")
    config_lib.add_arguments(p, algo_mod.Config)
    return p


def _parse_env_sets(env_name: str, items: list[str]) -> dict:
    """envs.parse_env_sets, its errors (unknown fields, failed nested checks) as usage errors."""
    try:
        return envs_lib.parse_env_sets(env_name, items)
    except ValueError as e:
        raise SystemExit(str(e)) from None


def _given(argv, flag: str) -> bool:
    """Whether ``flag`` appears on the command line (as ``--flag V`` or ``--flag=V``)."""
    return any(a == flag or a.startswith(flag + "=") for a in argv)


def _check_resume_flags(argv, args, spec) -> None:
    """A resumed run keeps the run's env, algorithm, seeds and env settings (they define its
    state); a flag that would change one is refused rather than ignored."""
    stored = {"--env": spec.env, "--algo": spec.algo, "--seed": spec.seed, "--num-seeds": spec.num_seeds}
    given = {"--env": args.env, "--algo": args.algo, "--seed": args.seed, "--num-seeds": args.num_seeds}
    bad = [f"{f} (run has {stored[f]!r}, given {given[f]!r})" for f in stored
           if _given(argv, f) and given[f] != stored[f]]
    if args.env_set:
        asked = dataclasses.replace(spec, env_overrides={**spec.env_overrides,
                                                         **_parse_env_sets(spec.env, args.env_set)})
        if asked.to_json()["env_overrides"] != spec.to_json()["env_overrides"]:
            bad.append(f"--env-set (run has {spec.env_overrides or 'no overrides'})")
    if bad:
        raise SystemExit(f"cannot change {'; '.join(bad)} when resuming {args.resume}: they define "
                         f"the run; start a new run instead")


def _init_from(args) -> dict | None:
    """--init-from RUN: checked up front (a run directory of the same env and algorithm)."""
    if not args.init_from:
        return None
    src = driver.load_spec(args.init_from)  # FileNotFoundError: not a run directory
    if (src.env, src.algo) != (args.env, args.algo):
        raise SystemExit(f"--init-from {args.init_from} is a {src.env} {src.algo} run; this run is "
                         f"{args.env} {args.algo}")
    return {"run": os.path.abspath(args.init_from), "step": args.init_step}


def _pick_preset(algo_mod, env: str, preset: str):
    if preset == "auto":
        import jax

        preset = "cpu" if jax.default_backend() == "cpu" else "default"
        print(f"preset: {preset} (JAX backend: {jax.default_backend()})", file=sys.stderr)
    return algo_mod.preset(env, small=(preset == "cpu"))


def main(argv=None, started_at: float | None = None) -> int:
    """``started_at``: when the run's wall-clock starts (the script passes its process start,
    so --max-minutes and the logged time_s include imports and setup); default now."""
    try:
        spec, run_dir, args = _setup(sys.argv[1:] if argv is None else argv)
    except (ValueError, FileNotFoundError) as e:  # bad names, fields or paths: say what is valid
        raise SystemExit(f"error: {e}")
    print(f"run directory: {run_dir}", file=sys.stderr)
    stop = threading.Event()
    restore = _stop_on_sigterm(stop)
    try:
        driver.run(spec, run_dir, resume=bool(args.resume), resume_step=args.resume_step,
                   max_chunks=args.max_chunks, progress=not args.quiet,
                   devices=None if args.devices == 0 else args.devices,
                   max_seconds=None if args.max_minutes is None else 60 * args.max_minutes,
                   started_at=started_at, stop=stop, stop_at_return=args.stop_at_return,
                   max_total_seconds=None if args.max_total_minutes is None else 60 * args.max_total_minutes)
    except KeyboardInterrupt:
        return 130
    except (driver.CheckpointError, driver.TrainingDiverged, driver.RunLogError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        restore()
    if stop.is_set():
        return 128 + signal.SIGTERM  # stopped (and saved) on request: resumable, not finished
    print(f"done: {run_dir}", file=sys.stderr)
    return 0


def _stop_on_sigterm(stop: threading.Event):
    """SIGTERM (``timeout``, a job scheduler) asks the run to stop after the chunk in flight and
    save it, instead of killing it (which loses every chunk since the last checkpoint). A second
    SIGTERM kills at once. The handler only sets a flag: raising from a signal handler could land
    inside a checkpoint write. Returns a function that puts the previous handler back."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None  # signal handlers can only be set from the main thread

    def handler(signum, frame):
        stop.set()
        print("\nSIGTERM: stopping after the chunk in flight (it is saved); a second SIGTERM "
              "kills at once", file=sys.stderr)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    previous = signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, previous)


def _check_stop_at_return(args, spec) -> None:
    if args.stop_at_return is not None and not getattr(spec.algo_config, "eval_envs", 0):
        raise SystemExit("--stop-at-return needs evaluations during training (--eval-envs > 0)")


def _check_cpu_worlds(args, spec) -> None:
    """Refuse, with the way out, a CPU run whose vmapped env batch can hang XLA:CPU (more than
    ``evaluation.cpu_world_limit`` worlds of that env: docs/cassie.md, section 5), instead of
    starting a process that stalls silently after compiling."""
    limit = evaluation.cpu_world_limit(spec.env)
    if limit is None or args.unsafe_cpu_worlds:
        return
    cfg = spec.algo_config
    over = [f"{flag} {n} x {spec.num_seeds} seed(s) = {n * spec.num_seeds}"
            for flag, n in (("--num-envs", getattr(cfg, "num_envs", 0)),
                            ("--eval-envs", getattr(cfg, "eval_envs", 0)))
            if n * spec.num_seeds > limit]
    if over:
        raise SystemExit(f"{'; '.join(over)} vmapped {spec.env} worlds: more than {limit} can "
                         f"deadlock XLA:CPU (docs/cassie.md, section 5). Use fewer (--preset cpu "
                         f"has 32 envs and 8 evaluation episodes), a GPU, or --unsafe-cpu-worlds "
                         f"to run it anyway")


def _setup(argv):
    base, _ = _base_parser().parse_known_args(argv)
    if base.resume and not _given(argv, "--algo") and os.path.exists(os.path.join(base.resume, "config.json")):
        base.algo = driver.load_spec(base.resume).algo  # its flags are the resumed run's
    if base.env not in envs_lib.names():
        raise SystemExit(f"unknown environment {base.env!r}; valid: {', '.join(envs_lib.names())}")
    if base.algo not in driver.ALGOS:
        raise SystemExit(f"unknown algorithm {base.algo!r}; valid: {', '.join(driver.ALGOS)}")
    algo_mod = driver.algo_module(base.algo)
    args = _full_parser(algo_mod).parse_args(argv)
    if args.stage is not None:  # as the --env-set items it stands for, before the given ones
        if args.resume:
            raise SystemExit("--stage sets a new run's env (fine-tune one stage from another with "
                             "--init-from); a resumed run keeps the env of its config.json")
        try:
            args.env_set = envs_lib.stage_env_sets(args.env, args.stage) + args.env_set
        except ValueError as e:
            raise SystemExit(str(e)) from None
    if args.checkpoint_minutes is not None and not args.checkpoint_minutes >= 0:
        raise SystemExit(f"--checkpoint-minutes must be >= 0, got {args.checkpoint_minutes}")
    for flag, value, least in (("--checkpoint-every", args.checkpoint_every, 1),
                               ("--num-seeds", args.num_seeds, 1), ("--devices", args.devices, 0)):
        if value < least:
            raise SystemExit(f"{flag} must be >= {least}, got {value}")
    overrides = {k: v for k, v in vars(args).items()
                 if k in config_lib.flatten_names(algo_mod.Config) and v is not None}
    if args.no_dropout:
        overrides["dropout"] = False

    if args.resume and args.init_from:
        raise SystemExit("--init-from starts a new run; it cannot be combined with --resume")
    if args.init_step is not None and not args.init_from:
        raise SystemExit("--init-step needs --init-from")
    if args.resume:
        spec = driver.load_spec(args.resume)
        changed = {k: v for k, v in overrides.items()
                   if config_lib.flatten(spec.algo_config).get(k) != v}
        frozen = sorted(k for k in changed if k not in driver.RESUMABLE_CHANGES)
        if frozen:
            raise SystemExit(f"cannot change {frozen} when resuming (they define the network or "
                             f"the data); allowed: {', '.join(driver.RESUMABLE_CHANGES)}")
        spec = dataclasses.replace(spec, algo_config=config_lib.apply_overrides(spec.algo_config, changed))
        _check_resume_flags(argv, args, spec)
        if _given(argv, "--checkpoint-every"):
            spec = dataclasses.replace(spec, checkpoint_every=args.checkpoint_every)
        if args.checkpoint_minutes is not None:
            spec = dataclasses.replace(spec, checkpoint_minutes=args.checkpoint_minutes)
        _check_stop_at_return(args, spec)
        _check_cpu_worlds(args, spec)
        run_dir = args.resume
    else:
        cfg = config_lib.apply_overrides(_pick_preset(algo_mod, args.env, args.preset), overrides)
        spec = driver.RunSpec(env=args.env, algo=args.algo, algo_config=cfg,
                              env_overrides=_parse_env_sets(args.env, args.env_set),
                              seed=args.seed, num_seeds=args.num_seeds,
                              checkpoint_every=args.checkpoint_every,
                              checkpoint_minutes=(args.checkpoint_minutes
                                                  if args.checkpoint_minutes is not None
                                                  else getattr(algo_mod, "CHECKPOINT_MINUTES", 0.0)),
                              init_from=_init_from(args))
        _check_stop_at_return(args, spec)
        _check_cpu_worlds(args, spec)
        run_dir = args.run_dir or new_run_dir(args.env, args.algo, cfg.encoder.kind)
        os.makedirs(run_dir, exist_ok=True)
    return spec, run_dir, args


if __name__ == "__main__":
    sys.exit(main(started_at=_STARTED))
