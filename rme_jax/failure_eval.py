"""Evaluating a trained run under sensor failure: what eval.py and the benchmark tables share.

* :func:`load_run` (rme_jax.run_loading): a run directory -> env, trainer and the agent params
  of every trained seed, restored with checks (another env, algorithm or network ->
  CheckpointError).
* :func:`parse_failures`: '--fail' specs ('none', a sensor, 'a,b', 'all', 'each', several
  joined by ';') -> named masks; unknown names raise UnknownNameError listing the valid ones.
* :func:`evaluate_failures`: the whole request as one compiled sweep (rme_jax.evaluation),
  compile and run timed separately -> a JSON-ready result with per-failure rows and the
  paper's min / max / mean summary.
* :func:`commandability`: Cassie's Table-1 tests through ``envs.cassie_eval`` when present.
* :func:`learned_imputer`: load, or train and cache, a learned imputer for the imputation
  baseline (rme_jax.imputation).
* :func:`write_report` (rme_jax.reports): eval_<tag>.json / .md / .png.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rme_jax import evaluation
from rme_jax import imputation as imp
from rme_jax import masks as masks_lib
from rme_jax import runlog
from rme_jax.checkpoint import CheckpointError
# loading and reports live in their own modules; their public names are this module's too
from rme_jax.reports import (ROW_COLS, ROW_HEADERS, commandability_table,  # noqa: F401
                             markdown_report, plot_failures, write_report)
from rme_jax.run_loading import (LoadedRun, checkpoint_step, choose_checkpoint,  # noqa: F401
                                 load_run)


# --- the request -------------------------------------------------------------------------------
def parse_failures(layout, spec: str) -> list[tuple[str, np.ndarray]]:
    """'none;each;left_shin,right_shin' -> [(name, mask [K])], in order, without duplicates."""
    out: dict[str, np.ndarray] = {}
    for part in spec.split(";"):
        if part.strip():
            out.update(masks_lib.failure_set(layout, part))
    if not out:
        raise ValueError(f"empty failure spec; valid: {', '.join(masks_lib.failure_names(layout))}, each")
    return list(out.items())


def parse_fail_step(text) -> int:
    """'--fail-at-step': an agent step (int >= 0) or 'random' (RANDOM_FAIL_STEP)."""
    if isinstance(text, int):
        return text
    if str(text).strip().lower() == "random":
        return evaluation.RANDOM_FAIL_STEP
    step = int(text)
    if step < 0:
        raise ValueError(f"--fail-at-step must be >= 0 or 'random', got {text!r}")
    return step


COMMAND_TRIALS = ("fixed", "perturbed")


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    episodes: int = 10  # per seed
    seeds: int = 3  # evaluation keys: split(PRNGKey(seed), seeds)
    seed: int = 0
    mode: str = "dead"
    noise_std: float = 0.1  # only in 'noisy' mode
    fail_at_step: int = 0  # or evaluation.RANDOM_FAIL_STEP
    episode_length: int | None = None
    deterministic: bool = True
    policy_seed: int | None = 0  # trained seed to evaluate; None: every trained seed
    command_trials: str = "fixed"  # Cassie commandability: 'fixed' start or 'perturbed' per trial

    def __post_init__(self):
        if self.episodes < 1 or self.seeds < 1:
            raise ValueError(f"--episodes and --seeds must be >= 1, got {self.episodes} and {self.seeds}")
        if not (np.isfinite(self.noise_std) and self.noise_std >= 0):
            raise ValueError(f"--noise-std must be a finite number >= 0, got {self.noise_std}")
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(f"--episode-length must be >= 1, got {self.episode_length}")
        if self.command_trials not in COMMAND_TRIALS:
            raise ValueError(f"--command-trials must be one of {', '.join(COMMAND_TRIALS)}, "
                             f"got {self.command_trials!r}")

    def check_for(self, env) -> None:
        """Settings that only make sense against the env: episodes no longer than the env's own
        (it ends them there), and a failure onset inside the episode (else it never happens)."""
        limit = env.config.episode_length
        if self.episode_length is not None and self.episode_length > limit:
            raise ValueError(f"--episode-length {self.episode_length} is longer than the env's "
                             f"episodes ({limit} agent steps), which end there")
        length = self.episode_length or limit
        if self.fail_at_step != evaluation.RANDOM_FAIL_STEP and self.fail_at_step >= length:
            raise ValueError(f"--fail-at-step {self.fail_at_step} is at or past the end of the "
                             f"{length}-step episodes: the failure would never happen")

    def keys(self):
        return jax.random.split(jax.random.PRNGKey(self.seed), self.seeds)

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if d["fail_at_step"] == evaluation.RANDOM_FAIL_STEP:
            d["fail_at_step"] = "random"
        return d


def report_tag(fail: str, settings: EvalSettings, impute: str | None = None) -> str:
    """File tag of an evaluation: 'each', 'none_each', 'left_shin+right_shin_noisy0.1_t50' ..."""
    tag = "".join(c if c.isalnum() or c in "-_" else {";": "_", ",": "+"}.get(c, "") for c in fail.replace(" ", ""))
    if settings.mode == "noisy":
        tag += f"_noisy{settings.noise_std:g}"
    if settings.fail_at_step:
        tag += "_t" + ("random" if settings.fail_at_step == evaluation.RANDOM_FAIL_STEP else str(settings.fail_at_step))
    if impute:
        tag += f"_impute-{impute}"
    if settings.policy_seed != 0:
        tag += "_pall" if settings.policy_seed is None else f"_p{settings.policy_seed}"
    if settings.command_trials != "fixed":
        tag += f"_cmd-{settings.command_trials}"
    return tag


def _policy_indices(run: LoadedRun, settings: EvalSettings) -> list[int]:
    if settings.policy_seed is None:
        return list(range(run.num_policies))
    run.policy(settings.policy_seed)  # range check
    return [settings.policy_seed]


def evaluate_failures(run: LoadedRun, failures, settings: EvalSettings, agent=None,
                      wrap_params=None) -> dict[str, Any]:
    """Every failure x seed x episode as one compiled program.

    ``agent`` defaults to the run's; ``wrap_params(policy_params)`` builds the params that agent
    takes (e.g. adds an imputer's). With ``policy_seed=None`` each trained seed runs the same
    compiled program and the seeds axis holds (trained seed, evaluation seed) pairs.
    Returns a dict: 'names', 'rows' (evaluation.failure_rows), 'summary' (evaluation.summarize),
    'arrays' (return/length/fell/fail_step [F, S, E] numpy), 'timing' (compile_s, run_s),
    'machine' (runlog.machine_info: CPU model, device, library versions).
    """
    agent = agent or run.agent
    wrap_params = wrap_params or (lambda p: p)
    names = [n for n, _ in failures]
    masks = jnp.asarray(np.stack([m for _, m in failures]))
    evaluate = evaluation.make_evaluator(run.env, agent, settings.episodes, settings.episode_length,
                                         settings.deterministic, settings.mode)
    sweep = evaluation.make_sweep(evaluate, evaluation.cpu_masks_per_batch(
        run.spec.env, settings.seeds * settings.episodes))
    noise = settings.noise_std if settings.mode == "noisy" else 0.0
    keys = settings.keys()
    outs, compiled, timing = [], None, {"compile_s": 0.0, "run_s": 0.0}
    for i in _policy_indices(run, settings):
        params = wrap_params(run.policy(i))
        if compiled is None:
            t = time.perf_counter()
            compiled = sweep.lower(params, masks, keys, settings.fail_at_step, noise).compile()
            timing["compile_s"] = time.perf_counter() - t
        t = time.perf_counter()
        outs.append(jax.device_get(jax.block_until_ready(
            compiled(params, masks, keys, settings.fail_at_step, noise))))
        timing["run_s"] += time.perf_counter() - t
    arrays = {k: np.concatenate([o[k] for o in outs], axis=1) for k in outs[0]}
    return {"names": names, "masks": np.asarray(masks).tolist(),
            "rows": evaluation.failure_rows(names, arrays),
            "summary": evaluation.summarize(names, arrays["return"], run.env.layout.droppable_names),
            "arrays": arrays, "timing": timing, "machine": runlog.machine_info(),
            "episode_steps": int(np.prod(arrays["return"].shape)) * int(
                settings.episode_length or run.env.config.episode_length)}


# --- Cassie commandability (envs/cassie_eval.py, when present) --------------------------------
def commandability(run: LoadedRun, failures, settings: EvalSettings, agent=None, wrap_params=None):
    """Table-1 tests per failure -> (results or None, note). Failures start at step 0.

    Results: {test: {failure: {time_mean, time_std (over successful trials), success_rate,
    fell_rate, trials}}}, from ``envs.cassie_eval.make_commandability`` vmapped over failures and
    evaluation seeds (one trial per seed).
    """
    if run.spec.env != "cassie":
        return None, "commandability applies to cassie only"
    try:
        from envs import cassie_eval
    except Exception as e:  # noqa: BLE001 - the module is optional and may be mid-edit
        return None, f"commandability skipped: envs.cassie_eval is not importable ({type(e).__name__}: {e})"
    make = getattr(cassie_eval, "make_commandability", None)
    tests = tuple(getattr(cassie_eval, "TESTS", {"forward": None, "turn": None}))
    if make is None:
        return None, "commandability skipped: envs.cassie_eval has no make_commandability"
    why = getattr(cassie_eval, "unobserved_command", lambda env, test: None)
    skipped = {t: w for t in tests if (w := why(run.env, t))}
    tests = tuple(t for t in tests if t not in skipped)
    note = "ok" if not skipped else "; ".join(f"{t} test skipped: {w}" for t, w in skipped.items())
    if not tests:
        return None, note
    return _commandability(make, tests, run, failures, settings, agent or run.agent,
                           wrap_params or (lambda p: p)), note


def _commandability(make, tests, run, failures, settings, agent, wrap_params):
    layout = run.env.layout
    noise = settings.noise_std if settings.mode == "noisy" else 0.0

    def act_fn(params, obs, mask, carry, reset, key):
        obs, mask = evaluation.corrupt(obs, mask, jnp.ones(obs.shape[:1], bool), layout,
                                       settings.mode, noise, jax.random.fold_in(key, 1))
        return agent.act(params, obs, mask, carry, reset, key, settings.deterministic)

    names = [n for n, _ in failures]
    masks = jnp.asarray(np.stack([m for _, m in failures]))
    params = wrap_params(run.policy(settings.policy_seed or 0))
    out: dict[str, Any] = {}
    keys = settings.keys()
    per_batch = evaluation.cpu_masks_per_batch(run.spec.env, len(keys))  # one world per trial
    for test in tests:
        perturb = {"perturb": True} if settings.command_trials == "perturbed" else {}
        trial = make(run.env, act_fn, test, init_carry=lambda p: agent.init_carry(p, 1), **perturb)
        per_seed = jax.vmap(trial, (None, None, 0))

        def trials(p, ms, ks, per_seed=per_seed):  # batched on a CPU (cpu_masks_per_batch)
            return evaluation.map_rows(lambda m: per_seed(p, m, ks), ms, per_batch)
        res = jax.device_get(jax.jit(trials)(params, masks, keys))
        out[test] = {}
        for i, name in enumerate(names):
            ok = np.asarray(res["success"][i], bool)
            times = np.asarray(res["time_s"][i])[ok]
            out[test][name] = {"time_mean": float(times.mean()) if ok.any() else None,
                               "time_std": float(times.std()) if ok.any() else None,
                               "success_rate": float(ok.mean()),
                               "fell_rate": float(np.mean(res["fell"][i])), "trials": int(ok.size),
                               # why a trial failed: how far it got (m or deg), how far it drifted
                               "completed_rate": float(np.mean(res["completed"][i])),
                               "progress_mean": float(np.mean(res["progress"][i])),
                               "max_drift_m_mean": float(np.mean(res["max_drift_m"][i]))}
    return out


# --- learned imputation ------------------------------------------------------------------------
def learned_imputer(run: LoadedRun, cfg: imp.ImputerConfig, path: str | None = None,
                    data_run: LoadedRun | None = None, episodes: int = 200, seed: int = 0,
                    log=print, requested: tuple[str, ...] = ()):
    """-> (Imputer, params, info): loaded from ``path`` when it holds one, else trained on
    rollouts of ``data_run``'s policy (default: ``run``) and saved to ``path`` (default:
    <run>/imputer_<arch>-h<H>, plus -data-<name>-<hash of its absolute path> when the data
    come from another run).

    A loaded imputer must match what was asked: the ``requested`` fields of ``cfg`` (those the
    user gave, e.g. ('arch', 'history')), and for a default path also the data run, its
    checkpoint step, episodes and seed, else ImputerError (never a silent stand-in)."""
    data_run = data_run or run
    data_abs = os.path.abspath(data_run.run_dir)
    default_path = path is None
    if default_path:
        same = data_abs == os.path.abspath(run.run_dir)
        tag = hashlib.sha1(data_abs.encode()).hexdigest()[:6]
        suffix = "" if same else f"-data-{os.path.basename(data_abs)}-{tag}"
        path = os.path.join(run.run_dir, f"imputer_{cfg.name}{suffix}")
    want_meta = {"data_run_abs": data_abs, "data_step": data_run.step, "episodes": episodes, "seed": seed}
    if os.path.isfile(os.path.join(path, "imputer.json")):
        loaded = imp.load_imputer(path, run.env.layout, run.spec.env)
        have_cfg, meta = loaded[2]["config"], loaded[2]["meta"]
        check = tuple(requested) + (("arch", "history", "epochs", "learning_rates")
                                    if default_path else ())
        # (JSON turns tuples into lists: compare as JSON)
        as_json = lambda v: json.loads(json.dumps(v))  # noqa: E731
        diffs = [f"{k}: asked {getattr(cfg, k)!r}, it has {have_cfg.get(k)!r}"
                 for k in dict.fromkeys(check) if as_json(have_cfg.get(k)) != as_json(getattr(cfg, k))]
        if default_path:  # a cache: it must be the imputer these settings would train
            diffs += [f"{k}: asked {v!r}, it has {meta.get(k)!r}" for k, v in want_meta.items()
                      if meta.get(k) != v]
        if diffs:
            raise imp.ImputerError(f"the imputer in {path} is not the one asked for ("
                                   + "; ".join(diffs) + "); give another --imputer path, or "
                                   "delete it to retrain")
        log(f"imputer: loaded {path} (trained {have_cfg['epochs']} epochs on "
            f"{meta.get('data_run_abs', meta.get('data_run'))}; delete it to retrain)")
        return loaded
    if data_run.spec.env != run.spec.env:
        raise CheckpointError(f"imputer data run {data_run.run_dir} is {data_run.spec.env!r}, "
                              f"the evaluated run is {run.spec.env!r}")
    log(f"imputer: collecting {episodes} episodes of {data_run.run_dir} under modality dropout")
    k_data, k_fit = jax.random.split(jax.random.PRNGKey(seed))
    # (a CPU Cassie collects at most CPU_MAX_WORLDS episodes at a time: docs/cassie.md, section 5)
    per_batch = evaluation.cpu_world_limit(data_run.spec.env)
    collect = imp.make_collector(data_run.env, data_run.agent, episodes,
                                 dropout_p=getattr(data_run.spec.algo_config, "dropout_p", 0.5),
                                 per_batch=per_batch)
    data = jax.device_get(jax.jit(collect)(data_run.policy(0), k_data))
    imputer = imp.Imputer(run.env.layout, cfg)
    log(f"imputer: training {cfg.name}, learning rates {cfg.learning_rates}, {cfg.epochs} epochs")
    fit = imp.fit_imputer(imputer, data, k_fit, seed=seed, log=log)
    imp.save_imputer(path, imputer, fit, {"env": run.spec.env, "data_run": data_run.run_dir,
                                          **want_meta})
    log(f"imputer: lr {fit.learning_rate:g} (validation {fit.val_loss}), test loss "
        f"{fit.test_loss:.4g}; saved to {path}")
    return imp.load_imputer(path, run.env.layout, run.spec.env)


def imputation_curves(run: LoadedRun, imputer, imputer_params, failures, settings: EvalSettings):
    """Figure 8: {failure: {'mse', 'nmse', 'alive', 'episodes'} lists [steps after the failure]}
    for every failure but 'none'; the sensors fail at ``settings.fail_at_step``, as in the sweep.

    ``imputer`` None: the run's own agent imputes (PPO trained with ``--impute``)."""
    if settings.mode != "dead":
        raise ValueError(f"imputation curves are of dead sensors; mode is {settings.mode!r}")
    if imputer is None:
        if not isinstance(run.agent, imp.ImputingAgent):
            raise ValueError(f"run {run.run_dir} has no imputer of its own; give one")
        agent = run.agent
    else:
        agent = imp.ImputingAgent(run.agent, imputer)
    curve = imp.make_error_curve(run.env, agent, settings.episodes, settings.episode_length,
                                 settings.deterministic)
    named = [(n, m) for n, m in failures if n != "none"]
    if not named:
        return {}
    params = run.policy(settings.policy_seed or 0)
    if imputer is not None:
        params = {"policy": params, "imputer": imputer_params}
    masks = jnp.asarray(np.stack([m for _, m in named]))
    # failure rows in batches that keep a CPU Cassie within its safe world count (as the sweep)
    per_batch = evaluation.cpu_masks_per_batch(run.spec.env, settings.episodes)
    rows = jax.jit(lambda p, m, k, t: evaluation.map_rows(lambda row: curve(p, row, k, t), m, per_batch))
    out = jax.device_get(rows(params, masks, settings.keys()[0], settings.fail_at_step))
    curves = {}
    for i, (n, _) in enumerate(named):
        # steps after the failure that some episode's time limit still held (all T when the
        # sensors fail at step 0; T - t_fail for a later fixed step)
        held = int(np.flatnonzero(np.asarray(out["episodes"][i]) > 0).max(initial=-1)) + 1
        curves[n] = {k: np.asarray(v[i][:held]).tolist() for k, v in out.items()}
    return curves
