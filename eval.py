#!/usr/bin/env python
"""Evaluate a trained run with sensors failed: one compiled sweep, a table, JSON/Markdown/PNG.

Examples:
  python eval.py --fail left_shin                       # the latest run in runs/, one failure
  python eval.py --run runs/<run> --fail each           # every single-sensor failure in turn
  python eval.py --fail "none;each;left_shin,right_shin" --episodes 10 --seeds 3
  python eval.py --fail all                             # every droppable sensor at once
  python eval.py --fail each --mode noisy --noise-std 0.2   # undetected noise, mask says "fine"
  python eval.py --fail each --fail-at-step random      # sensors die mid-episode and stay dead
  python eval.py --run runs/<base> --fail each --impute learned --imputer-data runs/<rme>
  python eval.py --fail left_leg --video walker.mp4     # also render one episode
  python eval.py --run runs/<fine-tuned> --env-config default   # scored under the env's default reward
  python eval.py --run runs/<cassie run> --stage 2 --no-commandability   # under stage-2 randomisation and pushes

Writes eval_<tag>.json / .md / .png into the run directory (or --out-dir): per failure the mean
and std of the return, the fall rate, the paper's min / max / mean over single failures, and on
Cassie the commandability times of Table 1. Evaluation keys are
``jax.random.split(PRNGKey(--seed), --seeds)``, each running --episodes episodes.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

import envs as envs_lib
from rme_jax import failure_eval as fe
from rme_jax import imputation as imp
from rme_jax.checkpoint import CheckpointError
from rme_jax.evaluation import MODES, corrupt, fail_steps, markdown_table
from rme_jax.sensors import UnknownNameError

GL_BACKENDS = ("egl", "osmesa")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                allow_abbrev=False)
    p.add_argument("--run", default=None, metavar="RUN_DIR", help="run directory (default: latest in runs/)")
    p.add_argument("--checkpoint-step", type=int, default=None, help="checkpoint step (default: latest)")
    p.add_argument("--best", action="store_true",
                   help="the policy of the run's best no-failure evaluation during training (RUN/best) "
                        "instead of the latest; file tag gets '-best'")
    p.add_argument("--env", default=None, help="expected environment; an error if the run's differs")
    p.add_argument("--fail", default="none;each",
                   help="failures: none | SENSOR | A,B (combined) | all | each, several joined by ';'")
    p.add_argument("--episodes", type=int, default=10, help="episodes per evaluation seed")
    p.add_argument("--seeds", type=int, default=3, help="evaluation seeds")
    p.add_argument("--seed", type=int, default=0, help="base PRNG seed of the evaluation")
    p.add_argument("--policy-seed", default="0",
                   help="which trained seed of a multi-seed run to evaluate, or 'all'")
    p.add_argument("--mode", default="dead", choices=MODES,
                   help="dead: failed sensors read 0 and the mask says so; noisy: they read "
                        "value + N(0, noise-std^2) and the mask says nothing")
    p.add_argument("--noise-std", type=float, default=0.1, help="noise std of --mode noisy (raw units)")
    p.add_argument("--fail-at-step", default="0",
                   help="agent step at which the sensors fail and stay failed, or 'random'")
    p.add_argument("--episode-length", type=int, default=None, help="agent steps (default: the env's)")
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the mean")
    p.add_argument("--impute", default="none", choices=("none", "learned"),
                   help="learned: a learned imputer fills the failed sensors (the imputation baseline)")
    p.add_argument("--imputer", default=None, metavar="PATH",
                   help="imputer directory to load, or where to cache a trained one "
                        "(default: RUN_DIR/imputer_<arch>-h<history>[-data-<data run>])")
    p.add_argument("--imputer-arch", default=None, choices=imp.IMPUTER_ARCHS, help="(default mlp)")
    p.add_argument("--imputer-history", type=int, default=None,
                   help="observations in its window (default 10)")
    p.add_argument("--imputer-data", default=None, metavar="RUN_DIR",
                   help="run whose policy collects the imputer's training data (default: --run)")
    p.add_argument("--imputer-episodes", type=int, default=200, help="episodes of training data")
    p.add_argument("--imputer-epochs", type=int, default=200, help="training epochs")
    p.add_argument("--no-commandability", action="store_true", help="skip Cassie's Table-1 tests")
    p.add_argument("--command-trials", default="fixed", choices=fe.COMMAND_TRIALS,
                   help="Cassie's Table-1 trials: each from the same keyframe ('fixed'; a "
                        "deterministic policy then repeats one trial), or 'perturbed': each at a gait "
                        "phase, pelvis velocity noise and (with --env-set randomize=true) stage-1 "
                        "dynamics drawn from its evaluation seed")
    p.add_argument("--video", default=None, metavar="PATH", help="render one episode to PATH (.mp4/.gif)")
    p.add_argument("--video-fail", default=None, help="failure of the video (default: the first)")
    p.add_argument("--tag", default=None, help="file tag (default: from --fail and the mode)")
    p.add_argument("--out-dir", default=None, help="where to write (default: the run directory)")
    p.add_argument("--env-config", default="run", choices=("run", "default"),
                   help="evaluate in the env as the run trained it ('run') or with the env's default "
                        "config ('default'; e.g. a policy fine-tuned under a reshaped reward, scored "
                        "under the default reward); file tag gets '-envdefault'")
    p.add_argument("--stage", type=int, default=None, metavar="N",
                   help="evaluate under Cassie's robustness stage N of the paper (1: dynamics "
                        "randomisation, 2: that plus 30 N pushes), as the --env-set items it stands "
                        "for (train.py --stage); --env-set items apply on top")
    p.add_argument("--env-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override an env config field on top of --env-config (repeatable; as "
                        "train.py's; a nested FIELD.SUB edits that config as --env-config has it, "
                        "e.g. a fine-tuned run's reward); file tag gets '-envset'. The observation "
                        "layout must stay the trained one")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    gl_note = _choose_gl_backend() if args.video else None
    try:
        return _main(args, gl_note)
    except (CheckpointError, imp.ImputerError, UnknownNameError, FileNotFoundError, ValueError) as e:
        raise SystemExit(f"error: {e}")


def _main(args, gl_note) -> int:
    for flag, path in (("--out-dir", args.out_dir), ("--imputer", args.imputer)):
        if path is not None and os.path.exists(path) and not os.path.isdir(path):
            raise ValueError(f"{flag} {path!r} is a file; it must be a directory (or not exist yet)")
    settings = fe.EvalSettings(
        episodes=args.episodes, seeds=args.seeds, seed=args.seed, mode=args.mode,
        noise_std=args.noise_std, fail_at_step=fe.parse_fail_step(args.fail_at_step),
        episode_length=args.episode_length, deterministic=not args.stochastic,
        policy_seed=None if args.policy_seed == "all" else int(args.policy_seed),
        command_trials=args.command_trials)
    run = fe.load_run(args.run, args.checkpoint_step, args.env, best=args.best,
                      env_overrides=_env_overrides(args))
    settings.check_for(run.env)
    failures = fe.parse_failures(run.env.layout, args.fail)
    print(f"run {run.run_dir} ({run.spec.env}, {run.label}), {'best' if args.best else 'checkpoint'} "
          f"step {run.step}", file=sys.stderr)

    agent, wrap, impute_info, imputer, imputer_params = (
        _learned_imputer(args, run) if args.impute == "learned" else (None,) * 5)

    result = fe.evaluate_failures(run, failures, settings, agent, wrap)
    result.update(run=run.run_dir, env=run.spec.env, checkpoint_step=run.step,
                  env_config=args.env_config, env_overrides=run.spec.to_json()["env_overrides"],
                  checkpoint="best" if args.best else "latest",
                  settings=settings.to_json(), impute=impute_info,
                  title=f"{run.spec.env} {run.label} ({settings.mode}"
                        + (", learned imputation" if impute_info else "")
                        + (", env defaults" if args.env_config == "default" else "")
                        + (", env set " + " ".join(args.env_set) if args.env_set else "") + ")")
    if imputer is not None and settings.mode == "dead":
        result["imputation_curves"] = fe.imputation_curves(run, imputer, imputer_params, failures, settings)
    if run.spec.env == "cassie" and not args.no_commandability:
        result["commandability"], result["commandability_note"] = fe.commandability(
            run, failures, settings, agent, wrap)

    notes = []
    if settings.policy_seed is None and (imputer is not None or result.get("commandability") or args.video):
        notes.append("the imputation curves, commandability tests and video use trained seed 0 only")
    if imputer is not None and settings.mode != "dead":
        notes.append("no imputation curve under --mode noisy: the mask says nothing failed, so the "
                     "imputer fills nothing")
    if settings.fail_at_step and result.get("commandability"):
        notes.append("the commandability tests fail their sensors from the start (--fail-at-step "
                     "applies to the returns only)")
    if notes:
        result["notes"] = notes
        for n in notes:
            print(f"note: {n}", file=sys.stderr)
    tag = args.tag or (fe.report_tag(args.fail, settings, imputer.cfg.name if imputer else None)
                       + ("-best" if args.best else "")
                       + ("-envdefault" if args.env_config == "default" else "")
                       + ("-envset" if args.env_set else ""))
    paths = fe.write_report(result, args.out_dir or run.run_dir, tag)
    if "previous" in paths:
        print(f"an earlier eval with tag {tag!r} was moved to {paths.pop('previous')}", file=sys.stderr)
    _print_result(result, paths)
    if args.video:
        _video(run, failures, settings, agent, wrap, args, gl_note)
    return 0


def _env_overrides(args) -> dict | None:
    """--env-config / --stage / --env-set -> the env overrides to evaluate under (None: the run's
    own). --stage N is expanded here into the --env-set items it stands for (args.env_set), so
    that the result's title and file tag ('-envset') name them as if they had been given."""
    if args.env_config == "run" and not args.env_set and args.stage is None:
        return None
    from rme_jax import driver
    from rme_jax.runlog import latest_run_dir

    spec = driver.load_spec(args.run or latest_run_dir())
    if args.stage is not None:
        args.env_set = envs_lib.stage_env_sets(spec.env, args.stage) + args.env_set
    base = {} if args.env_config == "default" else driver._env_overrides(spec.env, spec.env_overrides)
    return {**base, **envs_lib.parse_env_sets(spec.env, args.env_set, base)}


def _learned_imputer(args, run):
    """--impute learned: the imputer (fitted, or read from --imputer) and the agent that uses it
    -> (agent, params wrap, report info, imputer, imputer params)."""
    given = {k: v for k, v in (("arch", args.imputer_arch), ("history", args.imputer_history))
             if v is not None}
    cfg = imp.ImputerConfig(**given, epochs=args.imputer_epochs)
    data_run = fe.load_run(args.imputer_data, env=run.spec.env) if args.imputer_data else None
    imputer, imputer_params, info = fe.learned_imputer(
        run, cfg, args.imputer, data_run, args.imputer_episodes, args.seed,
        log=lambda m: print(m, file=sys.stderr), requested=tuple(given))
    agent = imp.ImputingAgent(run.agent, imputer)
    wrap = lambda p: {"policy": p, "imputer": imputer_params}  # noqa: E731
    impute_info = {"arch": imputer.cfg.arch, "history": imputer.cfg.history,
                   "learning_rate": info["fit"]["learning_rate"], "test_loss": info["fit"]["test_loss"],
                   "data_run": info["meta"].get("data_run")}
    return agent, wrap, impute_info, imputer, imputer_params


def _print_result(result: dict, paths: dict) -> None:
    print(markdown_table(result["rows"], fe.ROW_COLS, fe.ROW_HEADERS))
    s = result["summary"]
    if "min" in s:
        print(f"single failures: min {s['min']:.4g} ({s['min_sensor']}), max {s['max']:.4g} "
              f"({s['max_sensor']}), mean {s['mean']:.4g}"
              + (f", {s['retention']:.1%} of no failure" if "retention" in s else ""))
    if result.get("commandability"):
        print(fe.commandability_table(result["commandability"]))
    if result.get("commandability_note") not in (None, "ok"):
        print(f"commandability: {result['commandability_note']}")
    t = result["timing"]
    print(f"compile {t['compile_s']:.1f} s, run {t['run_s']:.2f} s; wrote {', '.join(paths.values())}")


# --- video -------------------------------------------------------------------------------------
def _choose_gl_backend() -> str | None:
    """Set MUJOCO_GL to the first backend that renders (tried in a subprocess, before mujoco is
    imported here). Returns a note when none works; the video is then skipped."""
    if os.environ.get("MUJOCO_GL"):
        return None
    probe = ("import mujoco; r = mujoco.Renderer(mujoco.MjModel.from_xml_string("
             "'<mujoco><worldbody><geom size=\".1\"/></worldbody></mujoco>'), 16, 16); r.render()")
    tried = []
    for backend in GL_BACKENDS:
        env = dict(os.environ, MUJOCO_GL=backend)
        try:
            ok = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                                timeout=120).returncode == 0
        except subprocess.TimeoutExpired:
            ok = False
        if ok:
            os.environ["MUJOCO_GL"] = backend
            return None
        tried.append(backend)
    return f"no OpenGL backend renders here (tried MUJOCO_GL={', '.join(tried)})"


def _video(run, failures, settings, agent, wrap, args, gl_note) -> None:
    if not hasattr(run.env, "mj_model"):
        print(f"video skipped: {run.spec.env} has no MuJoCo model to render", file=sys.stderr)
        return
    if gl_note:
        print(f"video skipped: {gl_note}; install EGL (libegl1) or OSMesa (libosmesa6) drivers",
              file=sys.stderr)
        return
    name, mask = (failures[0] if args.video_fail is None
                  else fe.parse_failures(run.env.layout, args.video_fail)[0])
    params = (wrap or (lambda p: p))(run.policy(settings.policy_seed or 0))
    qpos = record_qpos(run, agent or run.agent, params, mask, settings)
    try:
        frames = render_frames(run.env, qpos)
    except Exception as e:  # noqa: BLE001 - GL failures come as many types
        print(f"video skipped: rendering failed ({type(e).__name__}: {e})", file=sys.stderr)
        return
    path = write_video(frames, args.video, fps=round(1.0 / run.env.dt))
    print(f"video ({name}): {path}", file=sys.stderr)


def record_qpos(run: fe.LoadedRun, agent, params, mask, settings: fe.EvalSettings) -> np.ndarray:
    """One episode (the first evaluation key) under ``mask`` -> qpos [T, nq] until it ends."""
    env, layout = run.env, run.env.layout
    length = int(settings.episode_length or env.config.episode_length)
    noise = settings.noise_std if settings.mode == "noisy" else 0.0

    def episode(params, mask, key):
        k_reset, k_onset, k_act = jax.random.split(key, 3)
        state = jax.vmap(env.reset)(k_reset[None])
        onset = fail_steps(k_onset, settings.fail_at_step, 1, length)
        mask = jnp.asarray(mask, jnp.float32)[None]

        def body(c, x):
            state, carry, alive, first = c
            k, t = x
            obs, seen = corrupt(state.obs, mask, t >= onset, layout, settings.mode, noise,
                                jax.random.fold_in(k, 1))
            action, carry = agent.act(params, obs, seen, carry, first, k, settings.deterministic)
            nxt = jax.vmap(env.step)(state, action)
            return (nxt, carry, alive * (1.0 - nxt.done), jnp.zeros_like(first)), (
                state.pipeline_state.qpos[0], alive[0])

        init = (state, agent.init_carry(params, 1), jnp.ones(1), jnp.ones(1, bool))
        _, (qpos, alive) = jax.lax.scan(body, init, (jax.random.split(k_act, length), jnp.arange(length)))
        return qpos, alive

    qpos, alive = jax.device_get(jax.jit(episode)(params, mask, settings.keys()[0]))
    return np.asarray(qpos)[np.asarray(alive) > 0.5]


def render_frames(env, qpos, width: int = 640, height: int = 480, camera: int | str = 0):
    """RGB frames [T, H, W, 3] of qpos [T, nq] with MuJoCo's offscreen renderer (needs GL)."""
    import mujoco

    model = env.mj_model
    width = min(width, model.vis.global_.offwidth)
    height = min(height, model.vis.global_.offheight)
    camera = camera if model.ncam > 0 else -1
    data = mujoco.MjData(model)
    frames = []
    renderer = mujoco.Renderer(model, height, width)
    try:
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return np.stack(frames)


def write_video(frames, path: str, fps: int = 30) -> str:
    """MP4 through imageio or mediapy (the 'video' extra); GIF through Pillow otherwise."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if not path.lower().endswith(".gif"):
        try:
            import imageio.v3 as iio

            iio.imwrite(path, frames, fps=fps)
            return path
        except Exception:  # noqa: BLE001 - no imageio or no ffmpeg plugin
            pass
        try:
            import mediapy

            mediapy.write_video(path, frames, fps=fps)
            return path
        except Exception:  # noqa: BLE001
            path = os.path.splitext(path)[0] + ".gif"
            print(f"MP4 needs imageio-ffmpeg or mediapy (pip install -e '.[video]'); writing {path}")
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path


if __name__ == "__main__":
    sys.exit(main())
