"""benchmarks/device_session.sh's step limits, dry-run on the CPU (no GPU, no install)."""
import os
import re
import shutil
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_session(tmp_path, *steps, **env):
    if shutil.which("bash") is None or shutil.which("tar") is None:
        pytest.skip("needs bash and tar")
    out = subprocess.run(["bash", "benchmarks/device_session.sh", *steps], cwd=ROOT, capture_output=True,
                         text=True, timeout=120,
                         env={**os.environ, "NO_INSTALL": "1", "OUT": str(tmp_path / "out"),
                              "STAGE": str(tmp_path / "stage"), "RUNS": str(tmp_path / "runs"), **env})
    return out.stdout


def test_a_rest_limit_gets_what_is_left_of_the_call(tmp_path):
    printed = run_session(tmp_path, "nosuch:7", "nosuch2:rest", CALL_SECONDS="100")
    assert "=== nosuch (limit 7s)" in printed
    limit = int(re.search(r"=== nosuch2 \(limit (\d+)s\)", printed).group(1))
    assert 90 <= limit <= 100
    printed = run_session(tmp_path, "nosuch:rest", CALL_SECONDS="20")
    assert "=== nosuch skipped: " in printed and "(limit" not in printed
    assert os.path.isfile(tmp_path / "out" / "results.tgz")  # the archive is still written


def test_no_step_is_shadowed_by_an_earlier_pattern():
    # 2026-12-22 06:16: `cassie-throughput` sat after `cassie|cassie-*)` and so ran as a Cassie
    # training run named cassie-throughput (killed at its limit, no throughput measured)
    import fnmatch
    text = open(os.path.join(ROOT, "benchmarks", "device_session.sh")).read()
    block = text[text.index("  case $step in"):]
    block = block[:block.index("\n  esac")]
    patterns = [m.group(1).split("|") for m in re.finditer(r"^    ([a-z0-9*|-]+)\)", block, re.M)]
    assert len(patterns) >= 10 and any("cassie-throughput" in p for p in patterns)
    for i, alts in enumerate(patterns):
        for lit in (a for a in alts if "*" not in a):
            earlier = [g for prev in patterns[:i] for g in prev if fnmatch.fnmatchcase(lit, g)]
            assert not earlier, f"step {lit!r} is taken by the earlier pattern {earlier[0]!r}"


def test_a_train_step_passes_the_runs_total_budget_to_train_py(tmp_path):
    """TRAIN_TOTAL_MINUTES reaches train.py as --max-total-minutes, fresh and resumed (a stub
    python3 records the command line instead of training)."""
    stub = tmp_path / "bin"
    stub.mkdir()
    (stub / "python3").write_text('#!/usr/bin/env bash\necho "train.py call: $*"\n')
    (stub / "python3").chmod(0o755)
    path = f"{stub}{os.pathsep}{os.environ['PATH']}"
    printed = run_session(tmp_path, "ppo-x:100", PATH=path, TRAIN_TOTAL_MINUTES="15.5")
    call = next(line for line in printed.splitlines() if line.startswith("train.py call:"))
    assert "--max-total-minutes 15.5" in call and "--max-minutes 0.916667" in call, call
    printed = run_session(tmp_path, "ppo-x:100", PATH=path)
    call = next(line for line in printed.splitlines() if line.startswith("train.py call:"))
    assert "--max-total-minutes" not in call and "--run-dir" in call, call
    # a run with a saved state is resumed, with the budget too
    (tmp_path / "runs" / "ppo-x" / "checkpoints" / "3").mkdir(parents=True)
    printed = run_session(tmp_path, "ppo-x:100", PATH=path, TRAIN_TOTAL_MINUTES="15.5")
    call = next(line for line in printed.splitlines() if line.startswith("train.py call:"))
    assert "--resume" in call and "--max-total-minutes 15.5" in call, call
