"""The training driver shared by every algorithm: build, resume, loop over compiled chunks.

Python only loops over chunks of ``cfg.chunk_iterations`` iterations (each one compiled
``lax.scan``); between chunks it logs, evaluates, and checkpoints. Seeds are a leading batch
axis of the whole training state (``jax.vmap`` of ``init`` and ``run_chunk``), so
``--num-seeds 4`` trains four seeds in one program.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import importlib
import json
import os
import shutil
import sys
import threading
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import envs as envs_lib
from rme_jax import config as config_lib
from rme_jax.checkpoint import CheckpointError, Checkpointer, SignatureMismatch
from rme_jax.evaluation import make_evaluator
from rme_jax import sharding
from rme_jax.runlog import MetricsLog, RunLogError, read_json, write_json_atomic  # noqa: F401
from rme_jax.sensors import UnknownNameError

ALGOS = {"ppo": "rme_jax.ppo", "tdmpc2": "rme_jax.tdmpc2"}
AGENT_DIR = "agent"  # per run: the latest agent export (rme_jax.failure_eval loads it)
# per run, for trainers with transient state (PPO's env states): the latest training state
# without it, small enough to copy to another machine and resume from there
PORTABLE_DIR = "portable"
# per run: the agent export of the best evaluation so far (eval.py --best); a run whose policy
# later degrades keeps its best one
BEST_DIR = "best"
# Fields that may change when a run is resumed (they do not change the network or the data).
RESUMABLE_CHANGES = ("total_env_steps", "eval_every", "eval_envs", "checkpoint_every",
                     "checkpoint_minutes")


def algo_module(name: str):
    if name not in ALGOS:
        raise UnknownNameError("algorithm", name, tuple(ALGOS))
    return importlib.import_module(ALGOS[name])


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """Everything that defines a run; stored as the run directory's config.json."""

    env: str
    algo: str
    algo_config: Any  # the algorithm's Config dataclass
    env_overrides: dict = dataclasses.field(default_factory=dict)
    seed: int = 0
    num_seeds: int = 1
    checkpoint_every: int = 1  # chunks
    # ... and no sooner than this many minutes of wall clock after the session's last save (0:
    # every checkpoint_every chunks). A session's last chunk is saved whatever these say (at the
    # end, on --max-minutes, --max-chunks, SIGTERM or Ctrl-C), so only a killed process loses
    # what it trained since the last save
    checkpoint_minutes: float = 0.0
    # fine-tuning: {"run": abs path, "step": int or None}: a fresh run whose parameters and
    # normaliser start as that run's (e.g. Cassie's stage 2 from a stage-1 policy)
    init_from: dict | None = None

    def to_json(self) -> dict[str, Any]:
        return {"env": self.env, "algo": self.algo, "seed": self.seed,
                "num_seeds": self.num_seeds, "checkpoint_every": self.checkpoint_every,
                "checkpoint_minutes": self.checkpoint_minutes,
                "init_from": self.init_from,
                "env_overrides": {k: dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
                                  for k, v in self.env_overrides.items()},
                "algo_config": config_lib.to_dict(self.algo_config)}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "RunSpec":
        mod = algo_module(data["algo"])
        return cls(env=data["env"], algo=data["algo"],
                   algo_config=config_lib.from_dict(mod.Config, data["algo_config"]),
                   env_overrides=dict(data.get("env_overrides", {})), seed=int(data["seed"]),
                   num_seeds=int(data["num_seeds"]),
                   checkpoint_every=int(data.get("checkpoint_every", 1)),
                   checkpoint_minutes=float(data.get("checkpoint_minutes", 0.0)),
                   init_from=data.get("init_from"))


def load_spec(run_dir: str) -> RunSpec:
    path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{run_dir!r} is not a run directory (no config.json)")
    return RunSpec.from_json(read_json(path))


def build(spec: RunSpec):
    """-> (env, trainer) for a spec; env overrides are applied through the registry.

    An algorithm config may require env settings (TD-MPC2: action repeat and episode length,
    ``cfg.env_overrides``); explicit ``spec.env_overrides`` come on top of them.
    """
    required = dict(getattr(spec.algo_config, "env_overrides", {}) or {})
    env = envs_lib.make(spec.env, **{**required, **_env_overrides(spec.env, spec.env_overrides)})
    trainer = algo_module(spec.algo).make_train(spec.algo_config, env)
    return env, trainer


def _env_overrides(name: str, overrides: dict) -> dict:
    """JSON-decoded overrides back into the config's field types (nested dataclasses)."""
    default = envs_lib.default_config(name)
    out = {}
    for key, value in overrides.items():
        current = getattr(default, key, None)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            value = config_lib.from_dict(type(current), value)
        out[key] = value
    return out


def checkpoint_meta(spec: RunSpec) -> dict[str, Any]:
    return {"env": spec.env, "algo": spec.algo, "num_seeds": spec.num_seeds,
            "network": _network_fields(spec)}


def _network_fields(spec: RunSpec) -> dict[str, Any]:
    skip = set(RESUMABLE_CHANGES) | {"chunk_iterations"}
    return {k: v for k, v in config_lib.flatten(spec.algo_config).items() if k not in skip}


def _refuse_to_overwrite(run_dir: str) -> None:
    """A fresh run never writes into a directory that already holds one (its config, metrics
    and checkpoints would be overwritten or mixed with the new run's)."""
    held = [name for name in ("config.json", "metrics.jsonl", "checkpoints", AGENT_DIR, PORTABLE_DIR)
            if os.path.exists(os.path.join(run_dir, name))]
    if held:
        raise CheckpointError(f"{run_dir} already holds a run ({', '.join(held)}); continue it with "
                              f"`python train.py --resume {run_dir}` or choose another --run-dir")


class TrainingDiverged(RuntimeError):
    pass


def run(spec: RunSpec, run_dir: str, resume: bool = False, resume_step: int | None = None,
        max_chunks: int | None = None, max_seconds: float | None = None, progress: bool = True,
        devices: int | None = 1, log=print, started_at: float | None = None,
        stop: threading.Event | None = None, stop_at_return: float | None = None,
        max_total_seconds: float | None = None) -> Any:
    """Train (or resume) the run in ``run_dir``; returns the final stacked training state.

    ``stop``: once set (train.py sets it on SIGTERM), the run stops at the end of the chunk in
    flight, saves and evaluates it as ``max_chunks`` would, and returns (the run is resumable).
    Nothing is interrupted mid-save: the flag is only read between chunks. A request that comes
    during the last chunk is cleared on return (the run finished), so ``stop.is_set()`` after the
    call says whether the run was cut short.

    ``max_chunks`` / ``max_seconds`` stop after that many chunks / that much wall-clock time
    (the run stays resumable), as an interruption would. Under ``max_seconds`` a chunk is only
    started when the last chunk's duration (its compile excluded; metrics ``time/chunk_s``,
    ``time/compile_s``) and the last evaluation's still fit (with the last compile's time too when
    the next chunk is of a new length, a shorter last chunk), so the run
    ends inside its budget rather than one chunk after it; a run stopped early whose last chunk
    was not evaluated is evaluated once more at the end (still inside the budget). Ctrl-C saves
    the last completed chunk before exiting. Metrics' ``time_s`` is wall-clock time of the run (compilation, evaluation
    and checkpointing included), summed over resumed sessions. ``devices`` > 1 (None: all local
    devices) shards the env batch over that many devices (rme_jax.sharding); the result is the
    single-device result up to floating-point reassociation. ``started_at`` (a ``time.time()``)
    is when this session's wall-clock starts (default: now); train.py passes its process start.
    ``max_total_seconds`` budgets the run's wall-clock summed over its sessions (the ``time_s``
    of its metrics) the same way; a resumed session starts its first chunk only if the run's
    last chunk, evaluation and compile, as logged, still fit (a 30-minute figure that spans
    several 10-minute calls stays within its 30 minutes by construction).
    """
    start = time.time() if started_at is None else started_at
    if not resume:
        _refuse_to_overwrite(run_dir)
    cfg = spec.algo_config
    env, trainer = build(spec)
    transient = tuple(getattr(trainer, "transient_fields", ()))
    keys = jax.random.split(jax.random.PRNGKey(spec.seed), spec.num_seeds)
    initial = None  # --init-from: read (and refused) before anything is written to run_dir
    if not resume and spec.init_from is not None:
        initial = _initial_weights(spec, jax.eval_shape(jax.vmap(trainer.init), keys), transient, log)
    stores = _Stores.open(run_dir, transient)
    ckpt = stores.ckpt
    agent_params = jax.jit(jax.vmap(trainer.agent_params))
    metrics_log = MetricsLog(run_dir)
    if metrics_log.torn:
        log(f"the last line of {metrics_log.jsonl} was cut off (a killed process); it was moved to "
            f"{metrics_log.torn} (the iterations after the latest checkpoint are trained again)")
    meta_base = checkpoint_meta(spec)
    mesh = sharding.make_mesh(devices)
    shardings = None
    if mesh is not None:
        trainer.use_mesh(mesh)
        shardings = sharding.state_shardings(jax.eval_shape(jax.vmap(trainer.init), keys), mesh,
                                             trainer.shard_axes)
    init = jax.jit(jax.vmap(trainer.init), out_shardings=shardings)

    title = f"{spec.env} {spec.algo} {cfg.encoder.kind}"
    steps_per_it = trainer.env_steps_per_iteration
    if resume:
        state, prior, iteration = _restore(stores, init, keys, resume_step, meta_base, shardings,
                                           metrics_log, title, log)
        log(f"resumed {run_dir} at iteration {iteration} ({iteration * steps_per_it:,} env steps)")
    else:
        state = init(keys)
        if initial is not None:
            state = state.replace(**initial)
        state = jax.block_until_ready(_place(state, shardings))
        prior, iteration = 0.0, 0
    write_json_atomic(os.path.join(run_dir, "config.json"), spec.to_json())
    elapsed = lambda: prior + time.time() - start  # noqa: E731

    saved_at = [time.time()]  # wall clock of the session's last save (its start before any)

    def save(it, st):
        stores.save(it, st, agent_params(st), dict(meta_base, iteration=it, elapsed_s=elapsed()))
        saved_at[0] = time.time()

    def save_due() -> bool:
        return (chunks_done % spec.checkpoint_every == 0
                and time.time() - saved_at[0] >= 60.0 * spec.checkpoint_minutes)

    evaluator = (_Evaluator(env, trainer, spec, state, background=shardings is None)
                 if cfg.eval_envs else None)
    # the best evaluation so far (of this run's kept rows: a branch set aside takes its own along)
    best_return = max((r["eval/return"] for r in metrics_log.rows if "eval/return" in r),
                      default=-np.inf)

    def evaluate(st, it) -> dict[str, Any]:
        nonlocal best_return
        t_eval = time.time()
        out = evaluator(st, it)
        if out["eval/return"] > best_return:  # NaN never wins
            best_return = out["eval/return"]
            stores.best.save(it, agent_params(st), dict(meta_base, iteration=it, elapsed_s=elapsed(),
                                                        kind="agent", eval_return=best_return))
        out["eval/seconds"] = time.time() - t_eval
        return out

    def publish() -> None:  # summary, CSV and curve from the rows so far
        _write_summary(run_dir, metrics_log.rows, iteration, steps_per_it, elapsed())
        metrics_log.refresh_views(title)
    chunk_fns: dict[int, Any] = {}
    total = trainer.num_iterations
    bar = _progress(total * steps_per_it, iteration * steps_per_it, progress)
    chunks_done = 0
    chunk_s = eval_s = 0.0  # the latest chunk's (its compile excluded) and evaluation's wall-clock
    last_compile_s = 0.0    # the latest chunk compile: what a chunk of a new length will cost too
    evaluated_at = None     # the iteration last evaluated
    reached = False         # an evaluation reached stop_at_return

    def fits_another() -> bool:
        # a last chunk shorter than the others is a new program: its compile is planned for
        new_length = min(cfg.chunk_iterations, total - iteration) not in chunk_fns
        compile_next = last_compile_s if new_length else 0.0
        fits = max_seconds is None or fits_next_chunk(max_seconds - (time.time() - start),
                                                      chunks_done, chunk_s, eval_s, compile_next)
        if fits and max_total_seconds is not None:
            left = max_total_seconds - elapsed()
            if chunks_done == 0:  # nothing timed in this session yet: the run's last logged figures
                fits = left > 0 and left >= sum(_last_logged(metrics_log.rows, k) for k in
                                                ("time/chunk_s", "eval/seconds", "time/compile_s"))
            else:
                fits = fits_next_chunk(left, chunks_done, chunk_s, eval_s, compile_next)
        return fits

    try:
        while iteration < total and (max_chunks is None or chunks_done < max_chunks) \
                and not reached and fits_another() and not (stop is not None and stop.is_set()):
            n = min(cfg.chunk_iterations, total - iteration)
            compile_s = None
            if n not in chunk_fns:
                # compiled ahead of its first call, so that its duration is kept out of the chunk's
                # (the time budget plans with the chunk's own duration, not with the compile's)
                t_compile = time.time()
                chunk_fns[n] = _compile_chunk(trainer, state, n, shardings)
                compile_s = last_compile_s = time.time() - t_compile
            t_chunk = time.time()
            new_state, metrics = chunk_fns[n](state)
            metrics = jax.device_get(metrics)
            _refuse_non_finite(metrics, run_dir, iteration, n, steps_per_it, elapsed(), ckpt)
            state = new_state
            rows = _rows(metrics, iteration, steps_per_it, elapsed())
            iteration += n
            chunks_done += 1
            last = iteration >= total
            chunk_s = time.time() - t_chunk
            rows[-1]["time/chunk_s"] = chunk_s
            if compile_s is not None:
                rows[-1]["time/compile_s"] = compile_s
            if cfg.eval_envs and (last or (cfg.eval_every and chunks_done % cfg.eval_every == 0)):
                rows[-1].update(evaluate(state, iteration))
                eval_s, evaluated_at = rows[-1]["eval/seconds"], iteration
                reached = stop_at_return is not None and rows[-1]["eval/return"] >= stop_at_return
            metrics_log.append(rows)
            if last or save_due():
                save(iteration, state)
            publish()
            _update_bar(bar, n * steps_per_it, metrics_log.rows)
        if chunks_done and cfg.eval_envs and evaluated_at != iteration:
            # stopped early between evaluations: evaluate the final state too
            metrics_log.update_last(evaluate(state, iteration))
            publish()
        if chunks_done and ckpt.latest_step() != iteration:  # stopped early: keep the last chunk
            save(iteration, state)
        if reached:
            log(f"eval return {metrics_log.rows[-1]['eval/return']:.1f} >= {stop_at_return} at iteration "
                f"{iteration}: stopped (checkpoint {ckpt.latest_step()}); continue with "
                f"python train.py --resume {run_dir}")
        if stop is not None and stop.is_set():
            if iteration < total:
                log(f"stopped on request at iteration {iteration} (checkpoint {ckpt.latest_step()}); "
                    f"continue with python train.py --resume {run_dir}")
            else:  # the request came during the last chunk: the run finished, nothing was cut short
                stop.clear()
    except KeyboardInterrupt:
        saved = ckpt.latest_step()
        if saved != iteration:
            try:  # the state of the chunk in flight was donated; the last completed one is kept
                ckpt.save(iteration, state, dict(meta_base, iteration=iteration, elapsed_s=elapsed()))
                saved = iteration
            except RuntimeError:
                pass
        log(f"\ninterrupted; the latest checkpoint is iteration {saved}; continue with "
            f"python train.py --resume {run_dir}")
        raise
    finally:
        if bar is not None:
            bar.close()
        metrics_log.close()
    return state


@dataclasses.dataclass(frozen=True)
class _Stores:
    """A run directory's checkpoint stores: the full training state (``checkpoints``), the agent
    export, the portable state (trainers with transient state only) and the best export."""

    ckpt: Checkpointer
    export: Checkpointer
    portable: Checkpointer | None
    best: Checkpointer
    transient: tuple[str, ...]

    @classmethod
    def open(cls, run_dir: str, transient: tuple[str, ...]) -> "_Stores":
        portable = Checkpointer(os.path.join(run_dir, PORTABLE_DIR), max_to_keep=1) if transient else None
        return cls(Checkpointer(os.path.join(run_dir, "checkpoints")),
                   Checkpointer(os.path.join(run_dir, AGENT_DIR), max_to_keep=1), portable,
                   Checkpointer(os.path.join(run_dir, BEST_DIR), max_to_keep=1), transient)

    def save(self, it: int, state, agent_params, meta: dict[str, Any]) -> None:
        self.ckpt.save(it, state, meta)
        # the agent alone (policy params + normaliser), small enough to copy around for eval
        self.export.save(it, agent_params, dict(meta, kind="agent"))
        if self.portable is not None:
            self.portable.save(it, _portable(state, self.transient), dict(meta, kind="portable"))


def _restore(stores: _Stores, init, keys, resume_step, meta_base, shardings,
             metrics_log: MetricsLog, title: str, log):
    """The state to resume from -> (state, elapsed_s before this session, iteration). Saves and
    metric rows past that iteration (``--resume-step``) are set aside."""
    like = jax.eval_shape(init, keys)
    expect = {k: meta_base[k] for k in ("env", "algo", "num_seeds")}
    portable = stores.portable
    if stores.ckpt.latest_step() is None and portable is not None and portable.latest_step() is not None:
        # only the portable export came along (a run copied from another machine): the
        # training state without its transient part, which starts afresh
        part, meta = portable.restore(_portable(like, stores.transient), resume_step, expect=expect)
        state = init(keys).replace(**part)
        log(f"resumed from {portable.directory} (no full checkpoint here): "
            f"the {', '.join(stores.transient)} state starts afresh")
    else:
        try:
            state, meta = stores.ckpt.restore(like, resume_step, expect=expect)
        except SignatureMismatch:
            # e.g. a full checkpoint of an earlier version whose episode state had other fields
            # (Cassie's env_params, 2026-12-22): the portable export of the same iteration, if
            # kept, resumes it with fresh episodes; where the rest differs too, it raises
            step = stores.ckpt.resolve_step(resume_step)
            if portable is None or step not in portable.steps():
                raise
            part, meta = portable.restore(_portable(like, stores.transient), step, expect=expect)
            state = init(keys).replace(**part)
            log(f"the full checkpoint of iteration {step} does not match this version's "
                f"{', '.join(stores.transient)} state; resumed from {portable.directory}, "
                "whose episodes start afresh")
    # Restored arrays are committed to a device; a fresh state is not. Re-place them as a
    # fresh state is placed, so resuming runs the very same compiled program (and its cache).
    state = _place(state, shardings)
    iteration = int(meta["iteration"])
    aside = _set_aside_later(os.path.dirname(stores.ckpt.directory), iteration,
                             (stores.ckpt, stores.export, stores.portable, stores.best), metrics_log)
    if aside:
        log(f"the saves and metric rows after iteration {iteration} were moved (not "
            f"deleted) to {aside}")
    metrics_log.truncate_after(iteration)
    if aside:
        metrics_log.restart_tensorboard(aside)
        metrics_log.refresh_views(title)
    return state, float(meta.get("elapsed_s", 0.0)), iteration


def _chunk_program(trainer, n: int, shardings):
    """``n`` iterations of every seed as one jitted program; the state argument is donated."""
    return jax.jit(jax.vmap(functools.partial(trainer.run_chunk, num_iterations=n)), donate_argnums=0,
                   out_shardings=None if shardings is None else (shardings, None))


def _compile_chunk(trainer, state, n: int, shardings):
    """``_chunk_program``, compiled before its first call (so that the compile is kept out of the
    chunk's duration). With ``RME_PROGRAM_DIR`` set, the lowered program (StableHLO, without
    locations) is also written there as ``chunk-<sha256[:16]>.mlir.gz`` and its hash printed: two
    processes that should share a persistent-cache entry can then be compared."""
    lowered = _chunk_program(trainer, n, shardings).lower(state)
    out_dir = os.environ.get("RME_PROGRAM_DIR")
    if out_dir:
        try:
            _keep_program(lowered.as_text(), out_dir, f"chunk of {n} iterations")
        except OSError as e:  # a diagnostic: never the reason a run stops
            print(f"program not kept in {out_dir}: {e}", file=sys.stderr)
    return lowered.compile()


def _keep_program(text: str, out_dir: str, what: str) -> str:
    import gzip
    import hashlib

    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, f"chunk-{digest}.mlir.gz")
    if not os.path.exists(path):
        with gzip.open(path + ".tmp", "wt") as f:
            f.write(text)
        os.replace(path + ".tmp", path)
    print(f"program: {what}, sha256 {digest} ({len(text):,} chars) in {path}", file=sys.stderr)
    return digest


def _last_logged(rows, key: str) -> float:
    """The latest value of ``key`` in the metric rows (0 where none has it)."""
    return next((float(r[key]) for r in reversed(rows) if key in r), 0.0)


def _refuse_non_finite(metrics, run_dir: str, iteration: int, n: int, steps_per_it: int,
                       elapsed_s: float, ckpt: Checkpointer) -> None:
    """TrainingDiverged if a chunk's losses are not all finite; its metrics then go to
    diverged.jsonl (not metrics.jsonl: the chunk's state is dropped)."""
    if all(np.isfinite(v).all() for k, v in metrics.items() if k.startswith("loss/")):
        return
    with open(os.path.join(run_dir, "diverged.jsonl"), "a") as f:
        for row in _rows(metrics, iteration, steps_per_it, elapsed_s):
            f.write(json.dumps(row, allow_nan=True) + "\n")
    raise TrainingDiverged(
        f"non-finite losses in iterations {iteration + 1}..{iteration + n}; the last good "
        f"checkpoint is kept in {ckpt.directory} (step {ckpt.latest_step()}); the "
        f"chunk's metrics are in diverged.jsonl")


def _set_aside_later(run_dir: str, iteration: int, checkpointers, metrics_log: MetricsLog) -> str | None:
    """Resuming from a step before the latest (``--resume-step``) starts a branch: the saves and
    metric rows past ``iteration`` belong to the abandoned continuation. They are moved, whole,
    to ``run_dir/set_aside/<time>/`` (nothing is deleted), so the run's checkpoints and rows
    stay consistent and the new saves of those steps do not collide with the old ones. The
    TensorBoard files and the summary follow (see ``MetricsLog.restart_tensorboard``); the CSV
    and PNG are copied as they were.
    Returns that directory, or None when nothing lay past ``iteration``."""
    later = [(c, s) for c in checkpointers if c is not None for s in c.steps() if s > iteration]
    rows_later = any(r["iteration"] > iteration for r in metrics_log.rows)
    if not later and not rows_later:
        return None
    dest = os.path.join(run_dir, "set_aside", time.strftime("%Y%m%d-%H%M%S"))
    while os.path.exists(dest):
        dest += "+"
    os.makedirs(dest)
    # the rows and their views as they were, before the truncation (the views are rewritten);
    # the summary described the abandoned end, so it moves (the next chunk writes a new one)
    for f in ("metrics.jsonl", "metrics.csv", "curve.png", "summary.json"):
        if os.path.exists(os.path.join(run_dir, f)):
            move = os.replace if f == "summary.json" else shutil.copy2
            move(os.path.join(run_dir, f), os.path.join(dest, f))
    for c, step in later:  # (Checkpointer.save re-reads its directory: no stale step lists)
        sub = os.path.join(dest, os.path.relpath(c.directory, run_dir))
        os.makedirs(sub, exist_ok=True)
        os.replace(os.path.join(c.directory, str(step)), os.path.join(sub, str(step)))
    return dest


INIT_FIELDS = ("params", "normalizer")  # what --init-from carries over


def _initial_weights(spec: RunSpec, like, transient: tuple[str, ...], log) -> dict[str, Any]:
    """The ``INIT_FIELDS`` of the run ``spec.init_from`` names, at its step (None: the latest),
    from its portable export (any env batch size) or else its full checkpoints. The network must
    be the same (the tree signatures are compared); the optimiser, counters, keys and episodes
    start afresh."""
    src, step = spec.init_from["run"], spec.init_from.get("step")
    if not all(hasattr(like, f) for f in INIT_FIELDS):
        raise CheckpointError(f"--init-from needs a state with {INIT_FIELDS} ({spec.algo} has none)")
    expect = {"env": spec.env, "algo": spec.algo, "num_seeds": spec.num_seeds}
    port_dir, full_dir = os.path.join(src, PORTABLE_DIR), os.path.join(src, "checkpoints")
    port = Checkpointer(port_dir, max_to_keep=1) if transient and os.path.isdir(port_dir) else None
    full = Checkpointer(full_dir) if os.path.isdir(full_dir) else None
    if port is not None and port.steps() and (step is None or step in port.steps()):
        part, meta = port.restore(_portable(like, transient), step, expect=expect)
    elif full is not None and full.steps():
        restored, meta = full.restore(like, step, expect=expect)
        part = {f: getattr(restored, f) for f in INIT_FIELDS}
    else:
        raise CheckpointError(f"no checkpoint in {src} to initialise from")
    log(f"initialised the {' and '.join(INIT_FIELDS)} from {src} (iteration {meta['iteration']}); "
        f"the optimiser, counters and episodes start afresh")
    return {f: part[f] for f in INIT_FIELDS}


def _portable(state, transient: tuple[str, ...]) -> dict[str, Any]:
    """The fields of a training state (a dataclass) other than the ``transient`` ones."""
    return {f.name: getattr(state, f.name) for f in dataclasses.fields(state)
            if f.name not in transient}


def fits_next_chunk(seconds_left: float, chunks_done: int, chunk_s: float, eval_s: float,
                    compile_s: float = 0.0) -> bool:
    """Whether a time-budgeted run starts another chunk: some time must be left and, once a
    chunk has run, enough for one more like it plus an evaluation like the last one, plus
    ``compile_s`` when the next chunk's program is not compiled yet."""
    return seconds_left > 0 and (chunks_done == 0 or seconds_left >= chunk_s + eval_s + compile_s)


def _write_summary(run_dir, rows, iteration, steps_per_it, elapsed_s) -> None:
    stats = jax.devices()[0].memory_stats() or {}
    evals = [r for r in rows if "eval/return" in r]
    write_json_atomic(os.path.join(run_dir, "summary.json"), {
        "iteration": iteration, "env_steps": iteration * steps_per_it, "elapsed_s": elapsed_s,
        "env_steps_per_s": iteration * steps_per_it / max(elapsed_s, 1e-9),
        "peak_bytes_in_use": stats.get("peak_bytes_in_use"), "device": str(jax.devices()[0]),
        # XLA compiles of the training chunks, summed over the kept rows (resumed sessions too)
        "compile_s": sum(r.get("time/compile_s", 0.0) for r in rows),
        "last_eval": evals[-1] if evals else None,
        "best_eval_return": max((r["eval/return"] for r in evals), default=None)})


def _place(state, shardings):
    """Place a fresh or a restored state the same way (through host memory: no weak types, no
    committed-device or empty-mesh annotations), so both compile to the very same program and
    a resumed run reuses the compilation cache."""
    state = jax.tree.map(np.asarray, state)
    if shardings is not None:
        return jax.device_put(state, shardings)
    return jax.tree.map(jnp.asarray, state)


def _env_params(env):
    """The env's runtime params (envs.base.MjxEnv.runtime_params; None where it has none)."""
    get = getattr(env, "runtime_params", None)
    return None if get is None else get()


def _make_eval(env, trainer):
    """jit(vmap over seeds) of ``(agent params, mask, key, env params) -> episode outputs``: the
    env's runtime params (e.g. Cassie's reward) are an argument, so a fine-tune under another
    reward evaluates with the program its source run compiled (and cached)."""
    cfg = trainer.cfg
    evaluate = make_evaluator(env, trainer.agent, cfg.eval_envs)
    run = lambda params, mask, key, env_params: evaluate(params, mask, key, env_params=env_params)  # noqa: E731
    return jax.jit(jax.vmap(run, in_axes=(0, None, 0, None)))


class _Evaluator:
    """The no-failure evaluation between chunks.

    With ``background`` its program is compiled in a worker thread from the start, while the
    first training chunk compiles (XLA compiles release the GIL), so the first evaluation does
    not add its own compile time to the run's wall-clock. Any failure there falls back to the
    plain jitted function, which compiles on first use.
    """

    def __init__(self, env, trainer, spec: RunSpec, state, background: bool = True):
        self.trainer, self.spec = trainer, spec
        self.fn = _make_eval(env, trainer)
        self.env_params = _env_params(env)
        self._future = None
        if background:
            params = jax.eval_shape(jax.vmap(trainer.agent_params), state)
            mask = jax.ShapeDtypeStruct((trainer.env.layout.num_droppable,), jnp.float32)
            keys = jax.eval_shape(lambda: jax.random.split(jax.random.PRNGKey(0), spec.num_seeds))
            env_params = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype),
                                      self.env_params)
            pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="eval-compile")
            self._future = pool.submit(lambda: self.fn.lower(params, mask, keys, env_params).compile())
            pool.shutdown(wait=False)

    def __call__(self, state, iteration: int) -> dict[str, float]:
        params = jax.vmap(self.trainer.agent_params)(state)
        mask = jnp.ones((self.trainer.env.layout.num_droppable,), jnp.float32)
        keys = jax.random.split(jax.random.PRNGKey(10_000 + iteration), self.spec.num_seeds)
        out = None
        if self._future is not None:
            try:
                out = self._future.result()(params, mask, keys, self.env_params)
            except Exception as e:  # noqa: BLE001 -- e.g. argument placement: use the jitted path
                print(f"background-compiled evaluation unusable ({type(e).__name__}: {e}); "
                      "evaluating through jit", file=sys.stderr)
                self._future = None
        if out is None:
            out = self.fn(params, mask, keys, self.env_params)
        return _eval_row(jax.device_get(out))


def _eval_row(out) -> dict[str, float]:
    per_seed = out["return"].mean(-1)
    return {"eval/return": float(per_seed.mean()), "eval/return_std": float(out["return"].std()),
            "eval/return_seed_std": float(per_seed.std()), "eval/fall_rate": float(out["fell"].mean())}


def _rows(metrics, iteration: int, steps_per_it: int, elapsed: float) -> list[dict[str, Any]]:
    n = next(iter(metrics.values())).shape[1]  # metrics leaves [seeds, n]
    rows = []
    for i in range(n):
        it = iteration + i + 1
        row = {"iteration": it, "env_steps": it * steps_per_it, "time_s": elapsed}
        row.update({k: float(np.mean(v[:, i])) for k, v in metrics.items()})
        rows.append(row)
    return rows


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="step", unit_scale=True, dynamic_ncols=True,
                file=sys.stderr, desc="train")


def _update_bar(bar, n: int, rows) -> None:
    if bar is None:
        return
    bar.update(n)
    last_eval = next((r["eval/return"] for r in reversed(rows) if "eval/return" in r), float("nan"))
    # the latest iteration in which training episodes ended (in the others none did: the
    # metric's 0 there means nothing)
    last_ret = next((r["train/episode_return"] for r in reversed(rows)
                     if "train/episode_return" in r and r.get("train/episodes", 1) > 0), float("nan"))
    bar.set_postfix(ret=f"{last_ret:.1f}", eval=f"{last_eval:.1f}", refresh=False)
