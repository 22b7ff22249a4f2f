"""Evaluating a trained run under sensor failure: what eval.py and the benchmark tables share.

* :func:`load_run`: a run directory -> env, trainer and the agent params of every trained seed,
  restored with checks (another env, algorithm or network -> CheckpointError).
* :func:`parse_failures`: '--fail' specs ('none', a sensor, 'a,b', 'all', 'each', several
  joined by ';') -> named masks; unknown names raise UnknownNameError listing the valid ones.
* :func:`evaluate_failures`: the whole request as one compiled sweep (rme_jax.evaluation),
  compile and run timed separately -> a JSON-ready result with per-failure rows and the
  paper's min / max / mean summary.
* :func:`commandability`: Cassie's Table-1 tests through ``envs.cassie_eval`` when present.
* :func:`learned_imputer`: load, or train and cache, a learned imputer for the imputation
  baseline (rme_jax.imputation).
* :func:`write_report`: eval_<tag>.json / .md / .png.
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
from rme_jax.checkpoint import CheckpointError, Checkpointer
from rme_jax.runlog import latest_run_dir, write_json_atomic


# --- loading a run -----------------------------------------------------------------------------
@dataclasses.dataclass
class LoadedRun:
    run_dir: str
    spec: Any  # driver.RunSpec
    env: Any
    trainer: Any
    params: Any  # agent params stacked over the run's trained seeds [P, ...]
    step: int  # checkpoint step (training iteration)

    @property
    def agent(self):
        return self.trainer.agent

    @property
    def num_policies(self) -> int:
        return int(jax.tree.leaves(self.params)[0].shape[0])

    def policy(self, index: int = 0):
        if not 0 <= index < self.num_policies:
            raise ValueError(f"policy seed {index} out of range: the run trained {self.num_policies}")
        return jax.tree.map(lambda x: x[index], self.params)

    @property
    def label(self) -> str:
        cfg = self.spec.algo_config
        enc = getattr(getattr(cfg, "encoder", None), "kind", "?")
        drop = "" if getattr(cfg, "dropout", True) else " w/o dropout"
        impute = f" + in-loop imputer {cfg.impute}" if getattr(cfg, "impute", "") else ""
        return f"{self.spec.algo}-{enc}{drop}{impute}"


def _open_existing(directory: str, max_to_keep: int = 3) -> Checkpointer | None:
    """A Checkpointer creates its directory: open only one that exists."""
    return Checkpointer(directory, max_to_keep=max_to_keep) if os.path.isdir(directory) else None


def choose_checkpoint(run_dir: str, step: int | None = None,
                      best: bool = False) -> tuple[Checkpointer, bool]:
    """Which checkpoint ``load_run`` restores: (its Checkpointer, whether it is an agent export).

    ``best``: the best export (``run_dir/best``). Otherwise the agent export (params and
    normaliser only) when it holds ``step``, or for ``step=None`` when its latest step is not
    older than the full training checkpoint's; else the training checkpoint. Opens no directory
    that does not exist (nothing is created in the run); raises CheckpointError when there is
    nothing to restore.
    """
    from rme_jax import driver

    if best:
        best_dir = os.path.join(run_dir, driver.BEST_DIR)
        best_ckpt = _open_existing(best_dir, max_to_keep=1)
        steps = best_ckpt.steps() if best_ckpt is not None else []
        if not steps:
            raise CheckpointError(f"run {run_dir} has no best export ({best_dir}): it was never "
                                  f"evaluated, or predates best exports; evaluate its latest "
                                  f"checkpoint instead")
        if step is not None and step not in steps:
            raise CheckpointError(f"the best export of {run_dir} is step {steps[-1]}, not {step}")
        return best_ckpt, True
    train_dir = os.path.join(run_dir, "checkpoints")
    ckpt = _open_existing(train_dir)
    export = _open_existing(os.path.join(run_dir, driver.AGENT_DIR), max_to_keep=1)
    train_steps = ckpt.steps() if ckpt is not None else []
    export_steps = export.steps() if export is not None else []
    if export_steps and (step in export_steps if step is not None
                         else not train_steps or export_steps[-1] >= train_steps[-1]):
        return export, True
    if not train_steps:
        raise CheckpointError(f"no checkpoint in {train_dir}" + (
            f" (its agent export holds steps {export_steps}, not {step})" if export_steps else ""))
    return ckpt, False


def checkpoint_step(run_dir: str, step: int | None = None, best: bool = False) -> int:
    """The step ``load_run(run_dir, step, best=best)`` evaluates, read without building the run."""
    ckpt, _ = choose_checkpoint(run_dir, step, best)
    steps = ckpt.steps()
    if step is not None and step not in steps:
        raise CheckpointError(f"no checkpoint at step {step} in {ckpt.directory}; available: {steps}")
    return step if step is not None else steps[-1]


def load_run(run_dir: str | None = None, step: int | None = None, env: str | None = None,
             best: bool = False) -> LoadedRun:
    """Restore the agent params of a run (default: the latest run in runs/).

    ``best``: the export of the run's best no-failure evaluation (``run_dir/best``) instead of
    the latest one (``step`` must then be None or that export's step).

    Raises CheckpointError if ``env`` is given and differs from the run's, or the checkpoint was
    made by another env, algorithm or network than the run's config.json describes.
    """
    from rme_jax import driver  # driver imports this package's evaluation module

    run_dir = run_dir or latest_run_dir()
    spec = driver.load_spec(run_dir)
    if env is not None and env != spec.env:
        raise CheckpointError(f"run {run_dir} was trained on {spec.env!r}, not {env!r}; "
                              f"evaluate it as {spec.env!r} or pick a run of {env!r}")
    ckpt, use_export = choose_checkpoint(run_dir, step, best)
    meta = ckpt.read_meta(step)
    want = driver.checkpoint_meta(spec)
    for key in ("env", "algo", "num_seeds"):  # before building anything
        if meta.get(key) != want[key]:
            raise CheckpointError(f"checkpoint {ckpt.directory}/{meta.get('step')} was made with "
                                  f"{key}={meta.get(key)!r}, but {run_dir}/config.json has "
                                  f"{key}={want[key]!r}")
    _check_network(run_dir, meta.get("network", {}), want["network"])
    env_obj, trainer = driver.build(spec)
    keys = jax.random.split(jax.random.PRNGKey(spec.seed), spec.num_seeds)
    like = jax.eval_shape(jax.vmap(trainer.init), keys)
    expect = {k: want[k] for k in ("env", "algo", "num_seeds")}
    if use_export:
        like = jax.eval_shape(jax.vmap(trainer.agent_params), like)
        params, meta = ckpt.restore(like, step, expect=expect)
    else:
        state, meta = ckpt.restore(like, step, expect=expect)
        params = jax.jit(jax.vmap(trainer.agent_params))(state)
    return LoadedRun(run_dir, spec, env_obj, trainer, params, int(meta["step"]))


def _check_network(run_dir, saved: dict, current: dict) -> None:
    """Fields both records have must agree (JSON turns tuples into lists, so compare as JSON)."""
    norm = lambda v: json.loads(json.dumps(v))  # noqa: E731
    diff = {k: (saved[k], current[k]) for k in set(saved) & set(current)
            if norm(saved[k]) != norm(current[k])}
    if diff:
        lines = [f"  {k}: checkpoint {a!r}, config.json {b!r}" for k, (a, b) in sorted(diff.items())]
        raise CheckpointError(f"the checkpoints of {run_dir} were made by another network than "
                              f"its config.json describes:\n" + "\n".join(lines[:8]))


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

    def __post_init__(self):
        if self.episodes < 1 or self.seeds < 1:
            raise ValueError(f"--episodes and --seeds must be >= 1, got {self.episodes} and {self.seeds}")
        if not (np.isfinite(self.noise_std) and self.noise_std >= 0):
            raise ValueError(f"--noise-std must be a finite number >= 0, got {self.noise_std}")
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(f"--episode-length must be >= 1, got {self.episode_length}")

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
    'arrays' (return/length/fell/fail_step [F, S, E] numpy), 'timing' (compile_s, run_s).
    """
    agent = agent or run.agent
    wrap_params = wrap_params or (lambda p: p)
    names = [n for n, _ in failures]
    masks = jnp.asarray(np.stack([m for _, m in failures]))
    evaluate = evaluation.make_evaluator(run.env, agent, settings.episodes, settings.episode_length,
                                         settings.deterministic, settings.mode)
    sweep = evaluation.make_sweep(evaluate)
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
            "arrays": arrays, "timing": timing,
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
    for test in tests:
        trial = make(run.env, act_fn, test, init_carry=lambda p: agent.init_carry(p, 1))
        res = jax.device_get(jax.jit(jax.vmap(jax.vmap(trial, (None, None, 0)), (None, 0, None)))(
            params, masks, settings.keys()))
        out[test] = {}
        for i, name in enumerate(names):
            ok = np.asarray(res["success"][i], bool)
            times = np.asarray(res["time_s"][i])[ok]
            out[test][name] = {"time_mean": float(times.mean()) if ok.any() else None,
                               "time_std": float(times.std()) if ok.any() else None,
                               "success_rate": float(ok.mean()),
                               "fell_rate": float(np.mean(res["fell"][i])), "trials": int(ok.size)}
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
        check = tuple(requested) + (("arch", "history", "epochs") if default_path else ())
        diffs = [f"{k}: asked {getattr(cfg, k)!r}, it has {have_cfg.get(k)!r}"
                 for k in dict.fromkeys(check) if have_cfg.get(k) != getattr(cfg, k)]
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
    collect = imp.make_collector(data_run.env, data_run.agent, episodes,
                                 dropout_p=getattr(data_run.spec.algo_config, "dropout_p", 0.5))
    data = jax.device_get(jax.jit(collect)(data_run.policy(0), k_data))
    imputer = imp.Imputer(run.env.layout, cfg)
    log(f"imputer: training {cfg.name}, learning rates {cfg.learning_rates}, {cfg.epochs} epochs")
    fit = imp.fit_imputer(imputer, data, k_fit, seed=seed)
    imp.save_imputer(path, imputer, fit, {"env": run.spec.env, "data_run": data_run.run_dir,
                                          **want_meta})
    log(f"imputer: lr {fit.learning_rate:g} (validation {fit.val_loss}), test loss "
        f"{fit.test_loss:.4g}; saved to {path}")
    return imp.load_imputer(path, run.env.layout, run.spec.env)


def imputation_curves(run: LoadedRun, imputer, imputer_params, failures, settings: EvalSettings):
    """Figure 8: {failure: {'mse', 'nmse', 'alive'} lists [T]} for every failure but 'none'.

    ``imputer`` None: the run's own agent imputes (PPO trained with ``--impute``)."""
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
    out = jax.device_get(jax.jit(jax.vmap(curve, (None, 0, None)))(params, masks, settings.keys()[0]))
    return {n: {k: np.asarray(v[i]).tolist() for k, v in out.items()} for i, (n, _) in enumerate(named)}


# --- reports -----------------------------------------------------------------------------------
ROW_COLS = ["failure", "return_mean", "return_std", "seed_std", "fall_rate", "length_mean", "relative"]
ROW_HEADERS = ["failure", "return (mean)", "std (episodes)", "std (seeds)", "fall rate",
               "length", "of no failure"]


def write_report(result: dict[str, Any], out_dir: str, tag: str) -> dict[str, str]:
    """eval_<tag>.json, .md and .png in ``out_dir`` -> {'json', 'md', 'png'} paths."""
    os.makedirs(out_dir, exist_ok=True)
    base = os.path.join(out_dir, f"eval_{tag}")
    paths = {"json": base + ".json", "md": base + ".md", "png": base + ".png"}
    moved = _keep_previous_report(out_dir, f"eval_{tag}")
    data = {k: v for k, v in result.items() if k != "arrays"}
    data["returns"] = np.asarray(result["arrays"]["return"]).tolist()
    write_json_atomic(paths["json"], data)
    def write_md(path):
        with open(path, "w") as f:
            f.write(markdown_report(result))

    _write_atomic(paths["md"], write_md)
    _write_atomic(paths["png"], lambda path: plot_failures(result["rows"], path, result.get("title", "")))
    if result.get("imputation_curves"):
        paths["imputation_png"] = base + "_imputation.png"
        _write_atomic(paths["imputation_png"], lambda path: imp.plot_error_curves(
            {n: c["mse"] for n, c in result["imputation_curves"].items()}, path, result.get("title", "")))
    if moved:
        paths["previous"] = moved
    return paths


REPORT_SUFFIXES = (".json", ".md", ".png", "_imputation.png")


def _keep_previous_report(out_dir: str, name: str) -> str | None:
    """An earlier report of the same tag is moved, whole, to eval_history/<name>-<its time>/
    (never overwritten: its settings may differ). -> that directory, or None."""
    old = [name + s for s in REPORT_SUFFIXES if os.path.exists(os.path.join(out_dir, name + s))]
    if not old:
        return None
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(os.path.getmtime(os.path.join(out_dir, old[0]))))
    dest = os.path.join(out_dir, "eval_history", f"{name}-{stamp}")
    while os.path.exists(dest):
        dest += "+"
    os.makedirs(dest)
    for f in old:
        os.replace(os.path.join(out_dir, f), os.path.join(dest, f))
    return dest


def _write_atomic(path: str, write) -> None:
    """``write(tmp_path)`` then rename onto ``path``: a crash leaves no half-written file."""
    root, ext = os.path.splitext(path)
    tmp = f"{root}.tmp{ext}"  # keeps the extension (matplotlib picks the format from it)
    write(tmp)
    os.replace(tmp, path)


def markdown_report(result: dict[str, Any]) -> str:
    s = result["summary"]
    lines = [f"# Failure evaluation: {result.get('title', '')}", ""]
    for k in ("run", "checkpoint_step", "settings", "impute"):
        if result.get(k) is not None:
            lines.append(f"- {k}: `{json.dumps(result[k]) if isinstance(result[k], dict) else result[k]}`")
    lines += [f"- note: {n}" for n in result.get("notes", [])]
    t = result["timing"]
    lines += [f"- compile {t['compile_s']:.1f} s, run {t['run_s']:.2f} s", "",
              evaluation.markdown_table(result["rows"], ROW_COLS, ROW_HEADERS), ""]
    if "min" in s:
        lines.append(f"Single failures: min {s['min']:.4g} ({s['min_sensor']}), max {s['max']:.4g} "
                     f"({s['max_sensor']}), mean {s['mean']:.4g}"
                     + (f"; mean / no failure = {s['retention']:.1%}" if "retention" in s else ""))
    if result.get("commandability"):
        lines += ["", "## Commandability (Table 1)", "", commandability_table(result["commandability"])]
    if result.get("commandability_note") not in (None, "ok"):  # why tests were skipped
        lines += ["", f"Commandability: {result['commandability_note']}"]
    return "\n".join(lines) + "\n"


def commandability_table(res: dict[str, Any], label: str = "") -> str:
    """Markdown: failure | <test> (s) ... with mean ± std over successful trials, or ✗ for none."""
    tests = list(res)
    names = list(next(iter(res.values())))
    rows = []
    for n in names:
        row = {"failure": n}
        for test in tests:
            c = res[test][n]
            if c["time_mean"] is None:
                row[test] = "✗"
            else:
                row[test] = f"{c['time_mean']:.2f} ± {c['time_std']:.2f}"
                if c["success_rate"] < 1:
                    row[test] += f" ({c['success_rate']:.0%} ok)"
        rows.append(row)
    heads = ["failure"] + [f"{label}{t} (s)" for t in tests]
    return evaluation.markdown_table(rows, ["failure"] + tests, heads)


def plot_failures(rows, path: str, title: str = "") -> None:
    """Bar plot of mean return per failure (error bars: std over episodes), fall rates on top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["failure"] for r in rows]
    mean = np.array([r["return_mean"] for r in rows])
    std = np.array([r["return_std"] for r in rows])
    fig, ax = plt.subplots(figsize=(max(5, 0.8 * len(rows) + 2), 4))
    colors = ["tab:gray" if n == "none" else "tab:blue" for n in names]
    ax.bar(np.arange(len(rows)), mean, yerr=std, color=colors, capsize=3)
    if "none" in names:
        ref = mean[names.index("none")]
        ax.axhline(ref, color="k", lw=0.8, ls="--", label="no failure")
        ax.axhline(0.9 * ref, color="tab:red", lw=0.8, ls=":", label="90% of no failure")
        ax.legend(fontsize=8, loc="lower right")
    for i, r in enumerate(rows):
        if r["fall_rate"] > 0:
            ax.annotate(f"{r['fall_rate']:.0%} fell", (i, mean[i] + std[i]), ha="center",
                        va="bottom", fontsize=7)
    ax.set_xticks(np.arange(len(rows)), names, rotation=30, ha="right")
    ax.set_ylabel("episode return")
    ax.set_title(title, fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)

