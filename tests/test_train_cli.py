"""train.py end to end: run directory contents, resume identical to an uninterrupted run."""

import dataclasses
import json
import os
import re
import shutil
import threading

import jax
import numpy as np
import pytest

import train
from rme_jax import driver, ppo, runlog
from rme_jax.encoder import EncoderConfig

TINY_FLAGS = ["--num-envs", "8", "--unroll-length", "10", "--rollouts-per-iteration", "2",
              "--num-minibatches", "2", "--update-epochs", "2", "--chunk-iterations", "2",
              "--encoder.d-model", "16", "--encoder.num-heads", "2", "--encoder.hidden", "16",
              "--policy-hidden", "16", "--value-hidden", "16", "--eval-envs", "4", "--quiet"]


def tiny_ppo(num_envs: int, unroll_length: int, iterations: int, chunk_iterations: int):
    """A tiny RME-PPO config without evaluation: ``iterations`` iterations of 2 unrolls."""
    return ppo.Config(total_env_steps=num_envs * unroll_length * 2 * iterations, num_envs=num_envs,
                      unroll_length=unroll_length, rollouts_per_iteration=2, num_minibatches=2,
                      update_epochs=1, chunk_iterations=chunk_iterations, eval_envs=0,
                      encoder=EncoderConfig(kind="rme", d_model=16, num_heads=2, ff_dim=16, hidden=(16,)),
                      policy_hidden=(16,), value_hidden=(16,))


def test_cli_writes_a_complete_run_directory_and_resumes(tmp_path):
    run = str(tmp_path / "run")
    args = ["--env", "probe-reach", "--run-dir", run, "--steps", str(8 * 10 * 2 * 6)] + TINY_FLAGS
    assert train.main(args + ["--max-chunks", "1"]) == 0
    assert Checkpointed(run) == [2]
    # --checkpoint-every is honoured on resume: chunks end at 4 and 6, only every 2nd is saved
    assert train.main(["--resume", run, "--quiet", "--checkpoint-every", "2"]) == 0
    assert Checkpointed(run) == [2, 6]
    for f in ("config.json", "metrics.jsonl", "metrics.csv", "curve.png"):
        assert os.path.getsize(os.path.join(run, f)) > 0, f
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(run))
    rows = Rows(run)
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert "eval/return" in rows[-1] and np.isfinite(rows[-1]["eval/return"])
    cfg = json.load(open(os.path.join(run, "config.json")))
    assert cfg["env"] == "probe-reach" and cfg["algo_config"]["encoder"]["d_model"] == 16
    assert cfg["checkpoint_every"] == 2

    # resuming from an earlier step branches: the later saves and rows are moved aside, whole,
    # and the branch (deterministic) repeats iterations 3-4 exactly
    assert train.main(["--resume", run, "--resume-step", "2", "--quiet", "--max-chunks", "1"]) == 0
    assert Checkpointed(run) == [2, 4]
    (aside,) = [os.path.join(run, "set_aside", d) for d in os.listdir(os.path.join(run, "set_aside"))]
    assert sorted(os.listdir(os.path.join(aside, "checkpoints"))) == ["6"]
    assert sorted(os.listdir(os.path.join(aside, "agent"))) == ["6"]
    assert [r["iteration"] for r in Rows(aside)] == [1, 2, 3, 4, 5, 6]
    # the abandoned end's TensorBoard points and summary go along; the run keeps one point per
    # step (the kept rows are written again, so its curve does not overlap the old one)
    assert json.load(open(os.path.join(aside, "summary.json")))["iteration"] == 6
    assert [s for s, _ in EventSteps(aside)] == [r["env_steps"] for r in rows]
    assert [s for s, _ in EventSteps(run)] == [r["env_steps"] for r in Rows(run)][:4]
    branch = Rows(run)
    assert [r["iteration"] for r in branch] == [1, 2, 3, 4]
    losses = lambda r: {k: v for k, v in r.items() if k.startswith("loss/")}  # noqa: E731
    for old, new in zip(rows[2:4], branch[2:4]):
        assert losses(old) and np.allclose(list(losses(old).values()), list(losses(new).values()))
    assert train.main(["--resume", run, "--quiet"]) == 0
    assert Checkpointed(run) == [2, 4, 6]
    assert [r["iteration"] for r in Rows(run)] == [1, 2, 3, 4, 5, 6]
    assert np.allclose(list(losses(rows[5]).values()), list(losses(Rows(run)[5]).values()))
    assert [s for s, _ in EventSteps(run)] == [r["env_steps"] for r in Rows(run)]


def EventSteps(run, tag="loss/value"):
    """(step, value) of one scalar over all TensorBoard event files in ``run`` (TFRecord:
    length u64, its crc u32, an Event proto, its crc u32), sorted by step."""
    import struct

    from tensorboardX.proto import event_pb2

    out = []
    for f in sorted(f for f in os.listdir(run) if f.startswith("events.out.tfevents")):
        data = open(os.path.join(run, f), "rb").read()
        at = 0
        while at < len(data):
            (n,) = struct.unpack("<Q", data[at:at + 8])
            ev = event_pb2.Event.FromString(data[at + 12:at + 12 + n])
            at += 12 + n + 4
            out += [(ev.step, v.simple_value) for v in ev.summary.value if v.tag == tag]
    return sorted(out)


def Rows(run):
    return [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]


def Checkpointed(run):
    from rme_jax.checkpoint import Checkpointer

    return Checkpointer(os.path.join(run, "checkpoints")).steps()


def test_checkpoint_minutes_spaces_saves_but_every_session_ends_saved(tmp_path):
    """--checkpoint-minutes M: no save sooner than M minutes after the last one, except a
    session's last chunk (finished, or stopped by --max-chunks), so a stop never loses a chunk."""
    run = str(tmp_path / "run")
    args = ["--env", "probe-reach", "--run-dir", run, "--steps", str(8 * 10 * 2 * 6)] + TINY_FLAGS
    # 3 chunks in the first session, 2 of them run: only the chunk it stopped after is saved
    assert train.main(args + ["--checkpoint-minutes", "60", "--max-chunks", "2"]) == 0
    assert Checkpointed(run) == [4]
    cfg = json.load(open(os.path.join(run, "config.json")))
    assert cfg["checkpoint_minutes"] == 60.0 and cfg["checkpoint_every"] == 1
    # resumed with 0 (every chunk) and more steps: chunks end at 6, 8 and 10, each saved
    assert train.main(["--resume", run, "--quiet", "--checkpoint-minutes", "0",
                       "--steps", str(8 * 10 * 2 * 10)]) == 0
    assert Checkpointed(run) == [6, 8, 10]
    assert json.load(open(os.path.join(run, "config.json")))["checkpoint_minutes"] == 0.0
    # resumed with a long interval, to the end: only the finished run's last chunk is saved
    assert train.main(["--resume", run, "--quiet", "--checkpoint-minutes", "60",
                       "--steps", str(8 * 10 * 2 * 16)]) == 0
    assert Checkpointed(run) == [8, 10, 16]
    assert [r["iteration"] for r in Rows(run)] == list(range(1, 17))
    # the default depends on the algorithm (TD-MPC2's state holds its replay); a spec written
    # before the field existed reads as 0
    spec_ppo = train._setup(["--env", "probe-reach", "--run-dir", str(tmp_path / "p")] + TINY_FLAGS)[0]
    spec_td = train._setup(["--env", "probe-reach", "--algo", "tdmpc2", "--run-dir", str(tmp_path / "t"),
                            "--quiet"])[0]
    assert spec_ppo.checkpoint_minutes == 0.0 and spec_td.checkpoint_minutes == 1.0
    old = {k: v for k, v in spec_ppo.to_json().items() if k != "checkpoint_minutes"}
    assert driver.RunSpec.from_json(old).checkpoint_minutes == 0.0
    for bad in ("-1", "nan"):
        with pytest.raises(SystemExit, match="--checkpoint-minutes must be >= 0"):
            train.main(args[:4] + ["--checkpoint-minutes", bad, "--run-dir", str(tmp_path / "v")])
    assert not os.path.exists(tmp_path / "v")


def test_cli_rejects_bad_input(tmp_path, capsys):
    with pytest.raises(SystemExit, match="unknown environment 'walker-fly'.*walker-walk"):
        train.main(["--env", "walker-fly"])
    with pytest.raises(SystemExit, match="--stop-at-return needs evaluations"):
        train._setup(["--env", "probe-reach", "--run-dir", str(tmp_path / "noeval"), "--eval-envs", "0",
                      "--stop-at-return", "1"])
    assert not os.path.exists(tmp_path / "noeval")  # refused before anything is written
    with pytest.raises(SystemExit, match="unknown algorithm"):
        train.main(["--algo", "sac"])
    with pytest.raises(SystemExit, match="unknown encoder 'transformer-xl'; valid: rme"):
        train.main(["--env", "probe-reach", "--encoder", "transformer-xl", "--run-dir", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="unknown imputer 'gru'; valid: mlp, lstm"):
        train.main(["--env", "probe-reach", "--impute", "gru:10", "--run-dir", str(tmp_path / "y")])
    with pytest.raises(SystemExit, match="history after ':' must be an integer"):
        train.main(["--env", "probe-reach", "--impute", "mlp:ten", "--run-dir", str(tmp_path / "z")])
    with pytest.raises(SystemExit, match="not a run directory"):
        train.main(["--resume", str(tmp_path)])
    for flag, least in (("--checkpoint-every", 1), ("--num-seeds", 1), ("--devices", 0)):
        with pytest.raises(SystemExit, match=f"{flag} must be >= {least}, got -1"):
            train.main(["--env", "probe-reach", flag, "-1", "--run-dir", str(tmp_path / "v")])
    assert not os.path.exists(tmp_path / "v")  # refused before a run directory is made
    run = str(tmp_path / "r")
    assert train.main(["--env", "probe-reach", "--run-dir", run, "--steps", "160", "--max-chunks", "1"] + TINY_FLAGS) == 0
    with pytest.raises(SystemExit, match="cannot change"):
        train.main(["--resume", run, "--encoder.d-model", "32"])
    # flags that define the run are refused on resume, not silently ignored
    with pytest.raises(SystemExit, match=r"cannot change --seed \(run has 0, given 1\)"):
        train.main(["--resume", run, "--seed", "1"])
    with pytest.raises(SystemExit, match="cannot change --env .*'probe-reach'.*'walker-walk'"):
        train.main(["--resume", run, "--env", "walker-walk"])
    with pytest.raises(SystemExit, match="cannot change --num-seeds"):
        train.main(["--resume", run, "--num-seeds=2"])
    with pytest.raises(SystemExit, match="cannot change --env-set"):
        train.main(["--resume", run, "--env-set", "episode_length=7"])
    capsys.readouterr()
    assert train.main(["--resume", run, "--resume-step", "5", "--quiet"]) == 2
    assert "no checkpoint at step 5" in capsys.readouterr().err and Checkpointed(run) == [1]
    # a fresh run into a directory that holds one is refused, and the saved run is untouched
    before = {f: os.path.getmtime(os.path.join(run, f)) for f in ("config.json", "metrics.jsonl")}
    steps = Checkpointed(run)
    assert train.main(["--env", "probe-reach", "--run-dir", run, "--steps", "160"] + TINY_FLAGS) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert Checkpointed(run) == steps
    assert before == {f: os.path.getmtime(os.path.join(run, f)) for f in before}


def test_stage_selects_a_robustness_stage_of_the_paper_for_a_new_cassie_run(tmp_path):
    """--stage N = the --env-set items of Cassie's stage N (stored in config.json as any
    --env-set), --env-set on top; refused for an env without stages, an unknown stage and a
    resumed run (which keeps its env)."""
    setup = lambda name, *flags: train._setup(["--env", "cassie", "--preset", "cpu", "--run-dir",  # noqa: E731
                                                str(tmp_path / name), *flags])[0]
    assert setup("s0").env_overrides == {}
    assert setup("n0", "--stage", "0").env_overrides == {"randomize": False, "push_force": 0.0}
    assert setup("s1", "--stage", "1").env_overrides == {"randomize": True, "push_force": 0.0}
    assert setup("s2", "--stage", "2").env_overrides == {"randomize": True, "push_force": 30.0}
    assert setup("s2b", "--stage", "2", "--env-set", "push_force=10").env_overrides["push_force"] == 10.0
    with pytest.raises(SystemExit, match="unknown Cassie stage 3; valid: 0, 1, 2"):
        setup("s3", "--stage", "3")
    with pytest.raises(SystemExit, match="--stage N is Cassie's .*'walker-walk' has no stages"):
        train._setup(["--env", "walker-walk", "--stage", "1", "--run-dir", str(tmp_path / "w")])
    with pytest.raises(SystemExit, match="--stage sets a new run's env .*--init-from"):
        train._setup(["--resume", str(tmp_path / "s2"), "--stage", "1"])


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the limit is a CPU one")
def test_a_cpu_cassie_batch_that_can_deadlock_is_refused_before_anything_is_written(tmp_path):
    # more than 48 vmapped Cassie worlds can hang XLA:CPU silently (docs/cassie.md, section 5)
    with pytest.raises(SystemExit, match=r"--num-envs 64 x 1 seed\(s\) = 64 vmapped cassie worlds: "
                                         r"more than 48 .*docs/cassie.md"):
        train._setup(["--env", "cassie", "--preset", "cpu", "--num-envs", "64", "--run-dir", str(tmp_path / "a")])
    assert not os.path.exists(tmp_path / "a")
    # seeds are vmapped too: 8 seeds of the CPU preset's 8 evaluation episodes are 64 worlds
    with pytest.raises(SystemExit, match=r"--eval-envs 8 x 8 seed\(s\) = 64"):
        train._setup(["--env", "cassie", "--preset", "cpu", "--num-seeds", "8", "--run-dir", str(tmp_path / "b")])
    spec, _, _ = train._setup(["--env", "cassie", "--preset", "cpu", "--run-dir", str(tmp_path / "c")])
    assert (spec.algo_config.num_envs, spec.algo_config.eval_envs) == (32, 8)  # the preset passes
    spec, _, _ = train._setup(["--env", "cassie", "--preset", "cpu", "--num-envs", "64", "--unsafe-cpu-worlds",
                               "--run-dir", str(tmp_path / "d")])
    assert spec.algo_config.num_envs == 64
    # other envs have no such limit
    spec, _, _ = train._setup(["--env", "walker-walk", "--preset", "cpu", "--num-envs", "64",
                               "--run-dir", str(tmp_path / "e")])
    assert spec.algo_config.num_envs == 64


def test_walker_run_resumed_equals_uninterrupted(tmp_path):
    """A tiny MJX walker run: finite metrics, checkpoints, and resume == uninterrupted."""
    cfg = tiny_ppo(num_envs=4, unroll_length=5, iterations=2, chunk_iterations=1)
    spec = driver.RunSpec(env="walker-walk", algo="ppo", algo_config=cfg)
    a = driver.run(spec, str(tmp_path / "a"), progress=False)
    b_dir = str(tmp_path / "b")
    driver.run(spec, b_dir, max_chunks=1, progress=False)
    b = driver.run(spec, b_dir, resume=True, progress=False)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    rows = [json.loads(line) for line in open(os.path.join(b_dir, "metrics.jsonl"))]
    assert [r["iteration"] for r in rows] == [1, 2]
    for r in rows:
        assert all(np.isfinite(v) for v in r.values() if isinstance(v, float)), r
    assert Checkpointed(b_dir) == [1, 2]


def test_ctrl_c_saves_the_last_completed_chunk_and_the_run_resumes(tmp_path, monkeypatch):
    cfg = tiny_ppo(num_envs=8, unroll_length=5, iterations=6, chunk_iterations=1)
    spec = driver.RunSpec(env="probe-reach", algo="ppo", algo_config=cfg, checkpoint_every=3)
    run = str(tmp_path / "run")
    calls = []
    real = driver._update_bar

    def interrupt_at_the_second_chunk(*a):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a)

    monkeypatch.setattr(driver, "_update_bar", interrupt_at_the_second_chunk)
    logged = []
    with pytest.raises(KeyboardInterrupt):
        driver.run(spec, run, progress=False, log=logged.append)
    # no save was due (every 3rd chunk): the handler saved iteration 2 and says how to go on
    assert Checkpointed(run) == [2]
    assert "latest checkpoint is iteration 2" in logged[-1] and "--resume" in logged[-1]
    monkeypatch.setattr(driver, "_update_bar", real)
    driver.run(spec, run, resume=True, progress=False, log=logged.append)
    assert [r["iteration"] for r in Rows(run)] == [1, 2, 3, 4, 5, 6]
    assert Checkpointed(run) == [2, 5, 6]


def test_a_cut_off_metrics_line_is_kept_aside_and_the_run_resumes(tmp_path):
    cfg = tiny_ppo(num_envs=8, unroll_length=5, iterations=3, chunk_iterations=1)
    spec = driver.RunSpec(env="probe-reach", algo="ppo", algo_config=cfg)
    run = str(tmp_path / "run")
    driver.run(spec, run, max_chunks=2, progress=False)
    path = os.path.join(run, "metrics.jsonl")
    text = open(path).read()
    open(path, "w").write(text[:-40])  # killed while writing row 2, so before its save
    shutil.rmtree(os.path.join(run, "checkpoints", "2"))
    logged = []
    driver.run(spec, run, resume=True, progress=False, log=logged.append)
    assert any("was cut off" in m for m in logged)
    assert [r["iteration"] for r in Rows(run)] == [1, 2, 3]
    assert open(path + ".torn").read() == text.splitlines()[1][:-39] + "\n"
    # a damaged line inside the log is an error that names it; nothing is rewritten
    lines = open(path).read().splitlines()
    open(path, "w").write("\n".join([lines[0], "{oops", *lines[1:]]) + "\n")
    before = open(path).read()
    with pytest.raises(runlog.RunLogError, match="line 2 of 4 is damaged"):
        driver.run(spec, run, resume=True, progress=False)
    assert open(path).read() == before


def test_background_compiled_evaluation_equals_the_jitted_one():
    cfg = ppo.Config(num_envs=8, unroll_length=10, rollouts_per_iteration=2, num_minibatches=2,
                     update_epochs=2, eval_envs=4,
                     encoder=EncoderConfig(kind="rme", d_model=16, num_heads=2, ff_dim=16, hidden=(16,)),
                     policy_hidden=(16,), value_hidden=(16,))
    spec = driver.RunSpec(env="probe-reach", algo="ppo", algo_config=cfg, num_seeds=2)
    env, trainer = driver.build(spec)
    state = jax.jit(jax.vmap(trainer.init))(jax.random.split(jax.random.PRNGKey(0), 2))
    background = driver._Evaluator(env, trainer, spec, state, background=True)
    plain = driver._Evaluator(env, trainer, spec, state, background=False)
    a, b = background(state, 3), plain(state, 3)
    assert background._future is not None, "the background-compiled program was not used"
    assert a == b and np.isfinite(a["eval/return"])


def test_a_run_stopped_between_evaluations_evaluates_its_final_state(tmp_path):
    run = str(tmp_path / "run")
    args = ["--env", "probe-reach", "--run-dir", run, "--steps", str(8 * 10 * 2 * 6)] + TINY_FLAGS
    assert train.main(args + ["--eval-every", "3", "--max-chunks", "2"]) == 0
    rows = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]
    assert ["eval/return" in r for r in rows] == [False, False, False, True]
    assert np.isfinite(rows[-1]["eval/return"]) and rows[-1]["eval/seconds"] > 0
    summary = json.load(open(os.path.join(run, "summary.json")))
    assert summary["last_eval"]["iteration"] == 4
    assert train.main(["--resume", run, "--quiet"]) == 0  # chunk 3 is the last: evaluated
    rows = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert ["eval/return" in r for r in rows] == [False, False, False, True, False, True]


def test_a_chunks_duration_excludes_its_compile(tmp_path):
    """The time budget plans with ``time/chunk_s``: the first chunk's compile is timed apart
    (``time/compile_s``), or a run whose compile takes most of its budget stops after one chunk."""
    run = str(tmp_path / "run")
    args = ["--env", "probe-reach", "--run-dir", run, "--steps", str(8 * 10 * 2 * 6)] + TINY_FLAGS
    assert train.main(args + ["--max-chunks", "2"]) == 0
    rows = Rows(run)
    assert ["time/chunk_s" in r for r in rows] == [False, True, False, True]
    assert ["time/compile_s" in r for r in rows] == [False, True, False, False]
    first, second = rows[1], rows[3]
    assert first["time/compile_s"] > 0 and second["time/chunk_s"] > 0
    # a chunk of 2 tiny iterations runs in well under its compile
    assert first["time/chunk_s"] < 0.5 * first["time/compile_s"], first
    # and the rows' wall-clock holds both
    assert first["time_s"] >= first["time/compile_s"] + first["time/chunk_s"]
    summary = json.load(open(os.path.join(run, "summary.json")))
    assert summary["compile_s"] == pytest.approx(first["time/compile_s"])


def test_time_budget_starts_a_chunk_only_when_it_and_an_evaluation_fit():
    assert driver.fits_next_chunk(10.0, 0, 0.0, 0.0)        # the first chunk always starts
    assert not driver.fits_next_chunk(0.0, 0, 0.0, 0.0)     # unless no time is left
    assert driver.fits_next_chunk(20.0, 3, 14.0, 6.0)       # 14 + 6 fit in 20
    assert not driver.fits_next_chunk(19.9, 3, 14.0, 6.0)
    # a chunk of a new length compiles first: the last compile's time must fit as well
    assert not driver.fits_next_chunk(20.0, 3, 14.0, 6.0, 0.5)
    assert driver.fits_next_chunk(20.5, 3, 14.0, 6.0, 0.5)
    assert not driver.fits_next_chunk(-1.0, 3, 0.0, 0.0)


def test_resume_from_the_portable_export_alone(tmp_path):
    """A PPO run copied without its full checkpoints (too big to move: they hold every env's
    state) resumes from the portable export: learned state restored exactly, episodes afresh."""
    import shutil

    cfg = tiny_ppo(num_envs=8, unroll_length=10, iterations=4, chunk_iterations=2)
    spec = driver.RunSpec(env="probe-reach", algo="ppo", algo_config=cfg)
    run = str(tmp_path / "run")
    a = driver.run(spec, run, max_chunks=1, progress=False)
    assert os.path.isdir(os.path.join(run, driver.PORTABLE_DIR))
    shutil.rmtree(os.path.join(run, "checkpoints"))
    logs = []
    b = driver.run(spec, run, resume=True, max_chunks=0, progress=False, log=logs.append)
    assert any("starts afresh" in m and "rollout" in m for m in logs), logs
    for field in ("params", "opt_state", "normalizer", "key", "iteration"):
        for x, y in zip(jax.tree.leaves(getattr(a, field)), jax.tree.leaves(getattr(b, field))):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=field)
    fresh = jax.vmap(driver.build(spec)[1].init)(jax.random.split(jax.random.PRNGKey(spec.seed), 1))
    np.testing.assert_array_equal(np.asarray(b.rollout.env_state.obs), np.asarray(fresh.rollout.env_state.obs))
    driver.run(spec, run, resume=True, progress=False)  # and it trains on to the end
    rows = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]
    assert Checkpointed(run) == [4]
    shutil.rmtree(os.path.join(run, "checkpoints"))
    shutil.rmtree(os.path.join(run, driver.PORTABLE_DIR))
    from rme_jax.checkpoint import CheckpointError
    with pytest.raises(CheckpointError, match="no checkpoint"):
        driver.run(spec, run, resume=True, progress=False)


def _edit_signature(ckpt_dir: str, step: int, field: str) -> None:
    """Make the saved tree signature of checkpoint ``step`` differ in one leaf of ``field``."""
    path = os.path.join(ckpt_dir, str(step), "meta", "metadata")
    with open(path) as f:
        meta = json.load(f)
    # leaves are '.field...' in a full checkpoint, "['field']..." in a portable export
    i = next(i for i, s in enumerate(meta["signature"])
             if s.startswith(f".{field}") or s.startswith(f"['{field}']"))
    meta["signature"][i] = meta["signature"][i].replace("float32", "float16").replace("int32", "int16")
    assert meta["signature"][i] != json.load(open(path))["signature"][i]
    with open(path, "w") as f:
        json.dump(meta, f)


def test_a_full_checkpoint_whose_episode_state_changed_resumes_from_the_portable_export(tmp_path):
    """A full checkpoint of an earlier version whose env state had other fields (Cassie's
    info['env_params'], 2026-12-22) no longer restores; the portable export of the same
    iteration does, with fresh episodes. A change in what the export holds still refuses."""
    from rme_jax.checkpoint import SignatureMismatch

    cfg = tiny_ppo(num_envs=8, unroll_length=10, iterations=4, chunk_iterations=2)
    spec = driver.RunSpec(env="probe-reach", algo="ppo", algo_config=cfg)
    run = str(tmp_path / "run")
    a = driver.run(spec, run, max_chunks=1, progress=False)
    ckpts = os.path.join(run, "checkpoints")
    _edit_signature(ckpts, 2, "rollout")
    logs = []
    b = driver.run(spec, run, resume=True, max_chunks=0, progress=False, log=logs.append)
    assert any("does not match this version's rollout state" in m and driver.PORTABLE_DIR in m
               for m in logs), logs
    for field in ("params", "opt_state", "normalizer", "iteration"):
        for x, y in zip(jax.tree.leaves(getattr(a, field)), jax.tree.leaves(getattr(b, field))):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=field)
    # the network changed too: the export refuses as well, and says what differs
    _edit_signature(os.path.join(run, driver.PORTABLE_DIR), 2, "params")
    with pytest.raises(SignatureMismatch, match="does not match this network/config"):
        driver.run(spec, run, resume=True, max_chunks=0, progress=False)
    assert Checkpointed(run) == [2]  # nothing was lost or overwritten


def test_a_resumed_run_compiles_the_very_program_of_the_run_it_continues(tmp_path, monkeypatch, capsys):
    """RME_PROGRAM_DIR keeps each process's lowered training chunk: a resume (from the full
    checkpoint, or from the portable export alone) lowers the same program as the fresh start,
    so a persistent compilation cache serves it (on the H100 on 2026-12-22 two resumes compiled
    for 82-86 s instead of about 27 s from the cache; these files show where programs differ)."""
    import shutil

    programs = tmp_path / "programs"
    monkeypatch.setenv("RME_PROGRAM_DIR", str(programs))
    run = str(tmp_path / "run")
    args = ["--env", "probe-reach", "--run-dir", run, "--steps", str(8 * 10 * 2 * 6)] + TINY_FLAGS
    assert train.main(args + ["--max-chunks", "1"]) == 0
    assert train.main(["--resume", run, "--quiet", "--max-chunks", "1"]) == 0
    shutil.rmtree(os.path.join(run, "checkpoints"))
    assert train.main(["--resume", run, "--quiet", "--max-chunks", "1"]) == 0
    digests = re.findall(r"program: chunk of 2 iterations, sha256 ([0-9a-f]{16})", capsys.readouterr().err)
    assert len(digests) == 3 and len(set(digests)) == 1, digests
    assert [p.name for p in programs.iterdir()] == [f"chunk-{digests[0]}.mlir.gz"]


def test_the_wall_clock_starts_when_the_caller_says(tmp_path):
    """train.py passes its process start, so time_s and --max-minutes include imports and setup."""
    import time

    run = str(tmp_path / "run")
    args = ["--env", "probe-reach", "--run-dir", run, "--steps", str(8 * 10 * 2 * 2)] + TINY_FLAGS
    assert train.main(args, started_at=time.time() - 1000.0) == 0
    rows = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    assert rows and all(1000.0 <= r["time_s"] < 1000.0 + 600.0 for r in rows), rows
    assert train.main(["--resume", run, "--quiet", "--steps", str(8 * 10 * 2 * 4),
                       "--max-minutes", "10"], started_at=time.time() - 601.0) == 0
    rows = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    assert [r["iteration"] for r in rows] == [1, 2]  # no time was left: no chunk started


def test_max_total_minutes_budgets_the_run_over_all_its_sessions(tmp_path):
    """--max-total-minutes counts every session's wall-clock (time_s): a resumed session starts
    no chunk that the run's last logged chunk, evaluation and compile would take past it."""
    import time

    run = str(tmp_path / "run")
    args = ["--env", "probe-reach", "--run-dir", run, "--steps", str(8 * 10 * 2 * 6)] + TINY_FLAGS
    total = ["--max-total-minutes", "10"]
    assert train.main(args + total + ["--max-chunks", "1"], started_at=time.time() - 500.0) == 0
    rows = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    assert [r["iteration"] for r in rows] == [1, 2]
    need = sum(driver._last_logged(rows, k) for k in ("time/chunk_s", "eval/seconds", "time/compile_s"))
    assert need > 0
    prior = driver.Checkpointer(os.path.join(run, "checkpoints")).read_meta()["elapsed_s"]
    assert 500.0 <= prior < 600.0
    # a session that starts with half of what a chunk took left of the 600 s: no chunk
    left = need / 2
    assert train.main(["--resume", run, "--quiet"] + total,
                      started_at=time.time() - (600.0 - prior - left)) == 0
    rows = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    assert [r["iteration"] for r in rows] == [1, 2]
    # without the total budget the same session trains on (its own --max-minutes has room)
    assert train.main(["--resume", run, "--quiet", "--max-minutes", "10", "--max-chunks", "1"],
                      started_at=time.time() - (600.0 - prior - left)) == 0
    rows = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]
    # and a later budget with room left trains to the end
    assert train.main(["--resume", run, "--quiet", "--max-total-minutes", "30"]) == 0
    rows = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4, 5, 6]


def test_env_set_physics_takes_a_named_preset():
    from envs.walker import PHYSICS_PRESETS

    assert train._parse_env_sets("walker-walk", ["physics=fast4", "episode_length=500"]) == \
        {"physics": PHYSICS_PRESETS["fast4"], "episode_length": 500}
    with pytest.raises(SystemExit, match="unknown physics preset 'turbo' for walker-walk; valid: reference, fast, fast4"):
        train._parse_env_sets("walker-walk", ["physics=turbo"])
    # the run directory's config.json keeps it, and a resume rebuilds the same env config
    spec = driver.RunSpec(env="walker-walk", algo="ppo", algo_config=ppo.Config(),
                          env_overrides={"physics": PHYSICS_PRESETS["fast4"]})
    again = driver.RunSpec.from_json(json.loads(json.dumps(spec.to_json())))
    assert driver._env_overrides("walker-walk", again.env_overrides) == {"physics": PHYSICS_PRESETS["fast4"]}


def test_a_diverged_run_stops_with_its_last_good_checkpoint_and_says_why(tmp_path, capsys):
    run = str(tmp_path / "run")
    args = ["--env", "probe-reach", "--run-dir", run, "--steps", str(8 * 10 * 2 * 4)] + TINY_FLAGS
    assert train.main(args + ["--max-chunks", "1"]) == 0  # iterations 1-2, checkpointed
    # a learning rate of 1e30 sends the parameters to inf: every gradient is then NaN, the
    # skipped updates pile up past one iteration's worth, and the NaNs reach the losses
    with open(os.path.join(run, "config.json")) as f:
        cfg = json.load(f)
    cfg["algo_config"]["learning_rate"] = 1e30
    with open(os.path.join(run, "config.json"), "w") as f:
        json.dump(cfg, f)
    assert train.main(["--resume", run, "--quiet"]) != 0
    assert "non-finite losses in iterations 3..4" in capsys.readouterr().err
    assert Checkpointed(run) == [2]
    rows = [json.loads(line) for line in open(os.path.join(run, "diverged.jsonl"))]
    assert [r["iteration"] for r in rows] == [3, 4]
    assert not np.isfinite(rows[-1]["loss/policy"]) and rows[0]["train/skipped_updates"] > 0


def test_a_run_with_in_loop_imputation_resumes_exactly_and_evaluates(tmp_path):
    """The imputer's params and Adam state are part of the training state (resume == one run);
    eval.py loads the run and acts through its imputer."""
    import eval as eval_cli

    cfg = dataclasses.replace(tiny_ppo(num_envs=8, unroll_length=5, iterations=2, chunk_iterations=1),
                              impute="mlp:3", encoder=EncoderConfig(kind="mlp", hidden=(16,)))
    spec = driver.RunSpec(env="probe-reach", algo="ppo", algo_config=cfg)
    a = driver.run(spec, str(tmp_path / "a"), progress=False)
    b_dir = str(tmp_path / "b")
    driver.run(spec, b_dir, max_chunks=1, progress=False)
    b = driver.run(spec, b_dir, resume=True, progress=False)
    assert a.imputer is not None
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert eval_cli.main(["--run", b_dir, "--fail", "position", "--episodes", "2", "--seeds", "1"]) == 0
    report = json.load(open(os.path.join(b_dir, "eval_position.json")))
    assert "in-loop imputer mlp:3" in report["title"], report["title"]
    assert np.isfinite(report["rows"][0]["return_mean"])
    # the paper's tables take it as an entry like any run, Figure 8 from its own imputer
    from benchmarks import failure_tables

    out = str(tmp_path / "tables")
    assert failure_tables.main(["--out", out, "--episodes", "2", "--seeds", "1",
                                "--entry", f"In-loop imputation={b_dir}"]) == 0
    curves = json.load(open(os.path.join(out, "failure_tables.json")))[0]["imputation_curves"]
    assert set(curves) == {"target", "position", "position_copy"}
    assert os.path.getsize(os.path.join(out, "fig8_probe-reach.png")) > 0


def test_sigterm_stops_after_the_chunk_in_flight_and_saves_it(tmp_path):
    """`timeout` and job schedulers send SIGTERM: the run saves its last chunk (no save was due,
    --checkpoint-every 1000) and exits 143; a second run resumes from it."""
    import signal
    import subprocess
    import sys
    import time

    run = str(tmp_path / "run")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    flags = list(TINY_FLAGS)
    flags[flags.index("--chunk-iterations") + 1] = "1"
    cmd = [sys.executable, os.path.join(root, "train.py"), "--env", "probe-reach", "--run-dir", run,
           "--steps", str(160 * 400), "--checkpoint-every", "1000"] + flags
    proc = subprocess.Popen(cmd, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            if os.path.exists(os.path.join(run, "metrics.jsonl")) and len(Rows(run)) >= 2:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.stdout.read()
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, out
    assert "stopped on request" in out
    rows = Rows(run)
    assert 2 <= len(rows) < 400 and Checkpointed(run) == [rows[-1]["iteration"]]
    assert train.main(["--resume", run, "--quiet", "--max-chunks", "1"]) == 0
    assert [r["iteration"] for r in Rows(run)] == list(range(1, len(rows) + 2))


def test_a_stop_request_during_the_last_chunk_leaves_a_finished_run(tmp_path, monkeypatch):
    """SIGTERM's flag set while the last chunk runs: the run ends finished (flag cleared, exit 0
    from train.py) with its final save; set during an earlier chunk, the run stops there."""
    cfg = tiny_ppo(num_envs=4, unroll_length=5, iterations=3, chunk_iterations=1)
    spec = driver.RunSpec(env="probe-reach", algo="ppo", algo_config=cfg)
    write_summary = driver._write_summary
    for when, expect_rows, expect_set in ((3, 3, False), (2, 2, True)):
        stop = threading.Event()

        def summary(run_dir, rows, iteration, *a, when=when, stop=stop):  # runs after each chunk
            write_summary(run_dir, rows, iteration, *a)
            if iteration == when:
                stop.set()

        monkeypatch.setattr(driver, "_write_summary", summary)
        run = str(tmp_path / f"stop{when}")
        driver.run(spec, run, progress=False, stop=stop, log=lambda *a, **k: None)
        assert stop.is_set() == expect_set
        assert len(Rows(run)) == expect_rows and Checkpointed(run)[-1] == expect_rows


def test_init_from_starts_a_new_run_from_another_runs_weights(tmp_path, capsys):
    """Fine-tuning (Cassie's stage 2 from stage 1): a new run whose parameters and normaliser are
    the source run's, with a fresh optimiser and counters; mismatches are refused up front."""
    src = str(tmp_path / "stage1")
    assert train.main(["--env", "probe-reach", "--run-dir", src, "--steps", "320", "--max-chunks", "1"]
                      + TINY_FLAGS) == 0
    trained = driver.load_spec(src)
    like = jax.eval_shape(jax.vmap(driver.build(trained)[1].init), jax.random.split(jax.random.PRNGKey(0), 1))
    saved, _ = driver.Checkpointer(os.path.join(src, "checkpoints")).restore(like)
    # a new run (other env batch size, other seed) from it: before any update, its weights are
    # the source's, its optimiser and iteration fresh
    spec = dataclasses.replace(trained, seed=3, init_from={"run": src, "step": None},
                               algo_config=dataclasses.replace(trained.algo_config, num_envs=4))
    new = str(tmp_path / "stage2")
    logged = []
    state = driver.run(spec, new, max_chunks=0, progress=False, log=logged.append)
    for a, b in zip(jax.tree.leaves((saved.params, saved.normalizer)),
                    jax.tree.leaves((state.params, state.normalizer))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(state.iteration[0]) == 0 and int(saved.iteration[0]) == 2
    assert any("initialised the params and normalizer from" in m for m in logged)
    assert json.load(open(os.path.join(new, "config.json")))["init_from"]["run"] == src
    fresh = state.opt_state
    assert any(np.asarray(x).dtype.kind == "i" and (np.asarray(x) == 0).all() for x in jax.tree.leaves(fresh))

    # through the CLI: it trains, and bad sources are refused
    ok = str(tmp_path / "cli")
    assert train.main(["--env", "probe-reach", "--run-dir", ok, "--steps", "320", "--max-chunks", "1",
                       "--init-from", src] + TINY_FLAGS) == 0
    assert [r["iteration"] for r in Rows(ok)] == [1, 2]
    with pytest.raises(SystemExit, match="not a run directory"):
        train.main(["--env", "probe-reach", "--init-from", str(tmp_path)] + TINY_FLAGS)
    with pytest.raises(SystemExit, match="is a probe-reach ppo run; this run is walker-walk ppo"):
        train.main(["--env", "walker-walk", "--init-from", src] + TINY_FLAGS)
    with pytest.raises(SystemExit, match="cannot be combined with --resume"):
        train.main(["--resume", src, "--init-from", src])
    with pytest.raises(SystemExit, match="--init-step needs --init-from"):
        train.main(["--env", "probe-reach", "--init-step", "2"] + TINY_FLAGS)
    other = str(tmp_path / "wider")
    capsys.readouterr()
    assert train.main(["--env", "probe-reach", "--run-dir", other, "--init-from", src, "--steps", "320"]
                      + TINY_FLAGS + ["--encoder.d-model", "32"]) == 2
    assert "does not match this network" in capsys.readouterr().err
    assert os.listdir(other) == []  # refused before anything was written


def test_the_best_evaluation_is_kept_and_eval_loads_it(tmp_path):
    from rme_jax import failure_eval as fe
    from rme_jax.checkpoint import CheckpointError
    run = str(tmp_path / "run")
    args = ["--env", "probe-reach", "--run-dir", run, "--steps", str(8 * 10 * 2 * 8)] + TINY_FLAGS
    assert train.main(args + ["--eval-every", "1"]) == 0
    rows = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    evals = {r["iteration"]: r["eval/return"] for r in rows if "eval/return" in r}
    best_it = max(evals, key=evals.get)
    loaded = fe.load_run(run, best=True)
    assert loaded.step == best_it
    meta = driver.Checkpointer(os.path.join(run, driver.BEST_DIR)).read_meta()
    assert meta["eval_return"] == evals[best_it]
    # the kept params score what the training-time evaluation saw (same program, same keys)
    fn = driver._make_eval(loaded.env, loaded.trainer)
    keys = jax.random.split(jax.random.PRNGKey(10_000 + best_it), loaded.spec.num_seeds)
    out = fn(loaded.params, jax.numpy.ones((loaded.env.layout.num_droppable,)), keys,
             driver._env_params(loaded.env))
    assert driver._eval_row(jax.device_get(out))["eval/return"] == pytest.approx(evals[best_it], rel=1e-6)
    with pytest.raises(CheckpointError, match="best export"):
        fe.load_run(run, step=best_it + 1, best=True)
    shutil.rmtree(os.path.join(run, driver.BEST_DIR))
    with pytest.raises(CheckpointError, match="no best export"):
        fe.load_run(run, best=True)


def test_stop_at_return_ends_the_run_at_the_first_evaluation_that_reaches_it(tmp_path, capsys):
    run = str(tmp_path / "run")
    args = ["--env", "probe-reach", "--run-dir", run, "--steps", str(8 * 10 * 2 * 6)] + TINY_FLAGS
    # every return reaches -1e9: the run stops after its first evaluated chunk, saved there
    assert train.main(args + ["--eval-every", "1", "--stop-at-return=-1e9"]) == 0
    rows = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    assert [r["iteration"] for r in rows] == [1, 2]
    assert "eval/return" in rows[-1]
    assert driver.Checkpointer(os.path.join(run, "checkpoints")).latest_step() == 2
    assert "stopped (checkpoint 2)" in capsys.readouterr().out
    # resumed with a return no run reaches, it trains to its end
    assert train.main(["--resume", run, "--quiet", "--stop-at-return", "1e9"]) == 0
    rows = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4, 5, 6]
