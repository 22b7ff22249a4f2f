"""benchmarks/device_session.sh's step limits, dry-run on the CPU (no GPU, no install)."""
import os
import re
import shutil
import subprocess
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _session_env(tmp_path, env):
    if shutil.which("bash") is None or shutil.which("tar") is None:
        pytest.skip("needs bash and tar")
    return {**os.environ, "NO_INSTALL": "1", "OUT": str(tmp_path / "out"),
            "STAGE": str(tmp_path / "stage"), "RUNS": str(tmp_path / "runs"), **env}


def run_session(tmp_path, *steps, **env):
    out = subprocess.run(["bash", "benchmarks/device_session.sh", *steps], cwd=ROOT, capture_output=True,
                         text=True, timeout=120, env=_session_env(tmp_path, env))
    return out.stdout


def run_session_until(tmp_path, printed_line, then, *steps, **env):
    """run_session, but ``then()`` is called once the call has printed ``printed_line`` (so a
    test acts while the call is at that point, not after a guessed delay)."""
    log = tmp_path / "session.out"
    with open(log, "w") as sink:
        proc = subprocess.Popen(["bash", "benchmarks/device_session.sh", *steps], cwd=ROOT,
                                stdout=sink, stderr=subprocess.DEVNULL, text=True,
                                env=_session_env(tmp_path, env))
        try:
            deadline = time.time() + 60
            while printed_line not in log.read_text() and proc.poll() is None and time.time() < deadline:
                time.sleep(0.05)
            then()
            proc.wait(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
    return log.read_text()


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
    path = _stub_python(tmp_path, 'echo "train.py call: $*"\n')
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


def _stub_python(tmp_path, body):
    stub = tmp_path / "bin"
    stub.mkdir(exist_ok=True)
    (stub / "python3").write_text("#!/usr/bin/env bash\n" + body)
    (stub / "python3").chmod(0o755)
    return f"{stub}{os.pathsep}{os.environ['PATH']}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_detached_training_step_outlives_its_call_and_the_next_call_waits_on_it(tmp_path, request):
    """DETACH_MINUTES: the train.py process runs in a session of its own, so the call returns at
    its limit while the run trains on (and what it has saved comes back); the next call naming
    the step waits on that very process (no second start, no resume), and once it has ended a
    call starts nothing again. The stub python3 saves a checkpoint, then trains until told to
    stop (a file), so no timing decides the test."""
    calls, release = tmp_path / "calls.txt", tmp_path / "release"
    request.addfinalizer(release.touch)  # a failed check never leaves the stub training on
    path = _stub_python(tmp_path, f"""echo "train.py call: $*" >> {calls}
while [ $# -gt 0 ]; do [ "$1" = --run-dir ] && rd=$2; shift; done
mkdir -p "$rd/checkpoints/1" && echo 1 > "$rd/metrics.jsonl" && echo "chunk 1 saved"
while [ ! -e {release} ]; do sleep 0.2; done
echo "trained to the end"; exit 7
""")
    env = dict(PATH=path, DETACH_MINUTES="2.5", TRAIN_TOTAL_MINUTES="2.5")
    printed = run_session(tmp_path, "ppo-x:2", **env)
    assert "ppo-x: still training (pid" in printed and "=== ppo-x rc=3" in printed, printed
    pid = int((tmp_path / "runs" / "ppo-x.pid").read_text())
    assert _alive(pid), "the detached run ended with the call that started it"
    # it leads a session of its own: the device tool, which ends the call's processes, spares it
    assert os.getsid(pid) == pid != os.getsid(0)
    started = calls.read_text().splitlines()
    assert len(started) == 1 and "--max-minutes 2.5 --max-total-minutes 2.5" in started[0], started
    assert "--run-dir" in started[0] and "--resume" not in started[0]
    import tarfile
    with tarfile.open(tmp_path / "out" / "results.tgz") as t:  # the run so far came back
        names = t.getnames()
    assert "./runs/ppo-x/metrics.jsonl" in names and "./ppo-x.log" in names, names
    assert os.path.isfile(tmp_path / "out" / "ppo-x-run.tgz")
    # the next call: the run holds a checkpoint now, yet it is neither resumed nor started again
    # (released only once this call waits on it: released before, the stub could end first,
    # seen once in CI on a loaded CPU on 2026-12-24)
    printed = run_session_until(tmp_path, "waiting on the detached run", release.touch, "ppo-x:60", **env)
    assert "waiting on the detached run an earlier call started" in printed, printed
    assert "trained to the end" in printed and "ppo-x: detached run ended, rc 7" in printed
    assert "=== ppo-x rc=7" in printed
    assert len(calls.read_text().splitlines()) == 1
    printed = run_session(tmp_path, "ppo-x:60", **env)
    assert "its detached run ended earlier (rc 7); nothing started" in printed, printed
    assert len(calls.read_text().splitlines()) == 1
    # without DETACH_MINUTES the same step resumes its run as before
    printed = run_session(tmp_path, "ppo-x:60", PATH=path)
    started = calls.read_text().splitlines()
    assert len(started) == 2 and "--resume" in started[1], started


def test_a_detached_step_whose_process_died_starts_afresh_not_on_a_stale_pid(tmp_path):
    path = _stub_python(tmp_path, 'echo "train.py call: $*"; exit 0\n')
    runs = tmp_path / "runs"
    runs.mkdir()
    (runs / "ppo-y.pid").write_text("999999999\n")  # no such process; no exit status kept
    printed = run_session(tmp_path, "ppo-y:30", PATH=path, DETACH_MINUTES="1")
    assert "ppo-y: detached run started (pid" in printed and "ppo-y: detached run ended, rc 0" in printed
    assert int((runs / "ppo-y.pid").read_text()) != 999999999


def test_what_a_still_training_detached_run_returns_holds_whole_saves_only(tmp_path, request):
    """The snapshot of a run that is still writing: a save that lands while the copy is made
    (a newer portable step, the older one deleted as it is read; seen on the CPU on 2026-12-24)
    makes it copy again, so the returned archive holds the newer step whole, not half the old
    one. A stub cp lands that save during the first copy of a portable step."""
    release, mark = tmp_path / "release", tmp_path / "raced"
    request.addfinalizer(release.touch)
    path = _stub_python(tmp_path, f"""while [ $# -gt 0 ]; do [ "$1" = --run-dir ] && rd=$2; shift; done
for st in checkpoints portable agent; do mkdir -p "$rd/$st/1" && echo a > "$rd/$st/1/a" && echo b > "$rd/$st/1/b"; done
echo 1 > "$rd/metrics.jsonl"
while [ ! -e {release} ]; do sleep 0.2; done
""")
    (tmp_path / "bin" / "cp").write_text(f"""#!/usr/bin/env bash
src=${{@: -2:1}}
if [[ $src =~ /portable/([0-9]+)$ ]] && [ ! -e {mark} ]; then
  touch {mark}; n=${{BASH_REMATCH[1]}}; next=${{src%/*}}/$((n + 1))
  mkdir -p "$next" && echo a > "$next/a" && echo b > "$next/b" && rm "$src/b"
fi
PATH=${{PATH#*:}} exec cp "$@"
""")
    (tmp_path / "bin" / "cp").chmod(0o755)
    printed = run_session(tmp_path, "ppo-x:2", PATH=path, DETACH_MINUTES="1")
    assert "ppo-x: still training" in printed and mark.exists(), printed
    import tarfile
    with tarfile.open(tmp_path / "out" / "ppo-x-run.tgz") as t:
        names = set(t.getnames())
    assert {"ppo-x/portable/2/a", "ppo-x/portable/2/b", "ppo-x/agent/1/b", "ppo-x/checkpoints/1/b",
            "ppo-x/metrics.jsonl"} <= names, sorted(names)
    assert not any(n.startswith("ppo-x/portable/1") for n in names), sorted(names)
    # results.tgz holds the run without the stores that ppo-x-run.tgz returns
    with tarfile.open(tmp_path / "out" / "results.tgz") as t:
        small = set(t.getnames())
    assert "./runs/ppo-x/agent/1/b" in small and "./runs/ppo-x/metrics.jsonl" in small, sorted(small)
    assert not any("/portable" in n or "/checkpoints" in n for n in small), sorted(small)
    # the run itself is untouched by the copy
    assert sorted(os.listdir(tmp_path / "runs" / "ppo-x" / "portable")) == ["1", "2"]
