"""benchmarks/keep_policy.sh and fetch_policy.sh: a CPU policy kept on the branch kept-policies
(out of the checked-out tree that the device tool sends) comes back byte for byte, and neither
script touches the checked-out branch, its index or another copy."""
import os
import shutil
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GIT_ENV = {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@example.com", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@example.com", "GIT_CONFIG_GLOBAL": os.devnull, "GIT_CONFIG_NOSYSTEM": "1"}


def sh(cwd, *args, ok=True):
    out = subprocess.run(list(args), cwd=cwd, capture_output=True, text=True, env={**os.environ, **GIT_ENV})
    if ok and out.returncode != 0:
        raise AssertionError(f"{args}: rc {out.returncode}\n{out.stdout}\n{out.stderr}")
    return out


def tree_files(d):
    return {os.path.relpath(os.path.join(r, f), d): open(os.path.join(r, f), "rb").read()
            for r, _, fs in os.walk(d) for f in fs}


@pytest.fixture
def repo(tmp_path):
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    r = tmp_path / "repo"
    (r / "benchmarks").mkdir(parents=True)
    for s in ("keep_policy.sh", "fetch_policy.sh"):
        shutil.copy(os.path.join(ROOT, "benchmarks", s), r / "benchmarks" / s)
    (r / ".gitignore").write_text("runs/\n/benchmarks/policies/cpu-*/\n")
    sh(r, "git", "init", "-q", "-b", "main")
    sh(r, "git", "add", ".")
    sh(r, "git", "commit", "-q", "-m", "init")
    run = r / "runs" / "x"
    (run / "agent" / "7").mkdir(parents=True)
    (run / "checkpoints").mkdir()
    (run / "config.json").write_text('{"env": "walker-walk"}')
    (run / "agent" / "7" / "state").write_bytes(bytes(range(256)) * 3)
    (run / "checkpoints" / "big").write_bytes(b"0" * 100)
    (run / "imputer_mlp-h10-data-a").mkdir()
    (run / "imputer_mlp-h10-data-a" / "params.msgpack").write_bytes(b"imp")
    return r


def test_cpu_policy_round_trips_through_the_branch_and_leaves_main_alone(repo):
    head, index = sh(repo, "git", "rev-parse", "HEAD").stdout, (repo / ".git" / "index").read_bytes()
    out = sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "cpu-walker-x")
    assert "kept on branch kept-policies" in out.stdout
    kept = repo / "benchmarks" / "policies" / "cpu-walker-x"
    want = tree_files(kept)
    # training checkpoints left out, a fitted imputer kept
    assert set(want) == {"config.json", "agent/7/state", "imputer_mlp-h10-data-a/params.msgpack"}
    assert sh(repo, "git", "rev-parse", "HEAD").stdout == head
    assert (repo / ".git" / "index").read_bytes() == index
    assert sh(repo, "git", "status", "--porcelain").stdout == ""  # the copy is ignored here
    listed = sh(repo, "git", "ls-tree", "-r", "--name-only", "kept-policies").stdout.split()
    assert sorted(listed) == ["benchmarks/policies/cpu-walker-x/agent/7/state",
                              "benchmarks/policies/cpu-walker-x/config.json",
                              "benchmarks/policies/cpu-walker-x/imputer_mlp-h10-data-a/params.msgpack"]
    # a second policy is added beside the first, on top of the branch's last commit
    sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "cpu-walker-y")
    assert sh(repo, "bash", "benchmarks/fetch_policy.sh", "--list").stdout.split() == ["cpu-walker-x", "cpu-walker-y"]
    assert sh(repo, "git", "rev-list", "--count", "kept-policies").stdout.strip() == "2"

    shutil.rmtree(kept)
    out = sh(repo, "bash", "benchmarks/fetch_policy.sh", "cpu-walker-x")
    assert "fetched" in out.stdout and tree_files(kept) == want
    # a copy already present is left as it is, and keeping the same name again is refused
    (kept / "config.json").write_text("edited")
    assert "left as it is" in sh(repo, "bash", "benchmarks/fetch_policy.sh", "cpu-walker-x").stdout
    assert (kept / "config.json").read_text() == "edited"
    shutil.rmtree(kept)
    again = sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "cpu-walker-x", ok=False)
    assert again.returncode == 1 and "already kept" in again.stderr and not kept.exists()
    # a fresh clone fetches from origin/kept-policies
    clone = repo.parent / "clone"
    sh(repo.parent, "git", "clone", "-q", str(repo), str(clone))
    sh(clone, "bash", "benchmarks/fetch_policy.sh", "cpu-walker-y")
    assert tree_files(clone / "benchmarks" / "policies" / "cpu-walker-y") == want
    # and keeps a new one on top of origin's branch, not on a new root
    shutil.copytree(repo / "runs", clone / "runs")
    sh(clone, "bash", "benchmarks/keep_policy.sh", "runs/x", "cpu-walker-z")
    assert sh(clone, "bash", "benchmarks/fetch_policy.sh", "--list").stdout.split() == [
        "cpu-walker-x", "cpu-walker-y", "cpu-walker-z"]
    assert sh(clone, "git", "rev-parse", "kept-policies~1").stdout == sh(clone, "git", "rev-parse", "origin/kept-policies").stdout


def test_bad_names_and_non_cpu_policies(repo):
    missing = sh(repo, "bash", "benchmarks/fetch_policy.sh", "cpu-walker-x", ok=False)
    assert missing.returncode == 1 and "nothing has been kept" in missing.stderr
    sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "cpu-walker-x")
    unknown = sh(repo, "bash", "benchmarks/fetch_policy.sh", "cpu-walker-nope", ok=False)
    assert unknown.returncode == 1 and "not kept" in unknown.stderr and "cpu-walker-x" in unknown.stderr
    not_run = sh(repo, "bash", "benchmarks/keep_policy.sh", "runs", "cpu-walker-z", ok=False)
    assert not_run.returncode == 1 and "not a trained run" in not_run.stderr
    # a GPU policy stays in the working tree, to be committed on the checked-out branch
    out = sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "ppo-preset")
    assert "git add" in out.stdout
    assert sh(repo, "git", "status", "--porcelain").stdout.split() == ["??", "benchmarks/policies/"]
    assert sh(repo, "bash", "benchmarks/fetch_policy.sh", "--list").stdout.split() == ["cpu-walker-x"]


def test_imputers_fitted_later_join_a_kept_policy(repo):
    sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "cpu-walker-x")
    before = sh(repo, "git", "rev-parse", "kept-policies").stdout
    # nothing new beside the run: refused, branch unchanged
    none = sh(repo, "bash", "benchmarks/keep_policy.sh", "--imputers", "runs/x", "cpu-walker-x", ok=False)
    assert none.returncode == 1 and "lacks" in none.stderr
    assert sh(repo, "git", "rev-parse", "kept-policies").stdout == before
    # a second imputer fitted beside the run later is added; the first is left as kept
    (repo / "runs" / "x" / "imputer_mlp-h10-data-a" / "params.msgpack").write_bytes(b"refit")
    (repo / "runs" / "x" / "imputer_mlp-h50-data-a").mkdir()
    (repo / "runs" / "x" / "imputer_mlp-h50-data-a" / "params.msgpack").write_bytes(b"h50")
    head, index = sh(repo, "git", "rev-parse", "HEAD").stdout, (repo / ".git" / "index").read_bytes()
    out = sh(repo, "bash", "benchmarks/keep_policy.sh", "--imputers", "runs/x", "cpu-walker-x")
    assert "imputer_mlp-h50-data-a" in out.stdout and "imputer_mlp-h10" not in out.stdout
    assert sh(repo, "git", "rev-parse", "kept-policies~1").stdout == before
    assert sh(repo, "git", "rev-parse", "HEAD").stdout == head and (repo / ".git" / "index").read_bytes() == index
    assert sh(repo, "git", "status", "--porcelain").stdout == ""
    kept = repo / "benchmarks" / "policies" / "cpu-walker-x"
    shutil.rmtree(kept)
    sh(repo, "bash", "benchmarks/fetch_policy.sh", "cpu-walker-x")
    got = tree_files(kept)
    # where the kept copy is not checked out, the whole of it comes back with the new imputer,
    # not a directory of imputers alone
    shutil.rmtree(kept)
    (repo / "runs" / "x" / "imputer_lstm-h10-data-a").mkdir()
    (repo / "runs" / "x" / "imputer_lstm-h10-data-a" / "params.msgpack").write_bytes(b"lstm")
    sh(repo, "bash", "benchmarks/keep_policy.sh", "--imputers", "runs/x", "cpu-walker-x")
    assert tree_files(kept) == {**got, "imputer_lstm-h10-data-a/params.msgpack": b"lstm"}
    assert sh(repo, "git", "status", "--porcelain").stdout == ""
    assert got["imputer_mlp-h50-data-a/params.msgpack"] == b"h50"
    assert got["imputer_mlp-h10-data-a/params.msgpack"] == b"imp"
    assert set(got) == {"config.json", "agent/7/state", "imputer_mlp-h10-data-a/params.msgpack",
                        "imputer_mlp-h50-data-a/params.msgpack"}
    # only for a policy already kept, and only for CPU policies
    unkept = sh(repo, "bash", "benchmarks/keep_policy.sh", "--imputers", "runs/x", "cpu-walker-q", ok=False)
    assert unkept.returncode == 1 and "not kept" in unkept.stderr
    gpu = sh(repo, "bash", "benchmarks/keep_policy.sh", "--imputers", "runs/x", "ppo-preset", ok=False)
    assert gpu.returncode == 2 and "git add" in gpu.stderr
