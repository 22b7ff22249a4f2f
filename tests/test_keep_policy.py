"""benchmarks/keep_policy.sh and fetch_policy.sh: a CPU policy kept in the branch's history but out
of its tree (which the device tool sends) comes back byte for byte, in a clone holding that branch
alone too (a side branch did not survive into a new checkout, 2026-12-21), while the index's other
staged changes and the working tree's other files are left as they were."""
import os
import shutil
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GIT_ENV = {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@example.com", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@example.com", "GIT_CONFIG_GLOBAL": os.devnull, "GIT_CONFIG_NOSYSTEM": "1"}
KEPT = "benchmarks/policies/KEPT.tsv"


def sh(cwd, *args, ok=True):
    out = subprocess.run(list(args), cwd=cwd, capture_output=True, text=True, env={**os.environ, **GIT_ENV})
    if ok and out.returncode != 0:
        raise AssertionError(f"{args}: rc {out.returncode}\n{out.stdout}\n{out.stderr}")
    return out


def tree_files(d):
    return {os.path.relpath(os.path.join(r, f), d): open(os.path.join(r, f), "rb").read()
            for r, _, fs in os.walk(d) for f in fs}


def head_tree(repo):
    return sorted(sh(repo, "git", "ls-tree", "-r", "--name-only", "HEAD").stdout.split())


def kept_lines(repo):
    return [line.split("\t") for line in (repo / KEPT).read_text().splitlines() if not line.startswith("#")]


@pytest.fixture
def repo(tmp_path):
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    r = tmp_path / "repo"
    (r / "benchmarks").mkdir(parents=True)
    for s in ("keep_policy.sh", "fetch_policy.sh"):
        shutil.copy(os.path.join(ROOT, "benchmarks", s), r / "benchmarks" / s)
    (r / ".gitignore").write_text("runs/\n/benchmarks/policies/cpu-*/\n/benchmarks/policies/gpu-*/\n")
    (r / "notes.txt").write_text("a\n")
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


def test_cpu_policy_kept_in_history_out_of_the_tree_and_back(repo):
    init = sh(repo, "git", "rev-parse", "HEAD").stdout.strip()
    # a change staged beforehand stays staged, and one not staged stays in the working tree
    (repo / "notes.txt").write_text("a\nstaged\n")
    sh(repo, "git", "add", "notes.txt")
    (repo / "notes.txt").write_text("a\nstaged\nunstaged\n")
    out = sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "cpu-walker-x")
    assert "kept in history" in out.stdout
    kept = repo / "benchmarks" / "policies" / "cpu-walker-x"
    want = tree_files(kept)
    # training checkpoints left out, a fitted imputer kept
    assert set(want) == {"config.json", "agent/7/state", "imputer_mlp-h10-data-a/params.msgpack"}
    # two commits on the branch: the copy, then the tree without it and a KEPT.tsv line naming the first
    assert sh(repo, "git", "rev-parse", "HEAD~2").stdout.strip() == init
    (name, commit, what), = kept_lines(repo)
    assert name == "cpu-walker-x" and what == "policy from runs/x"
    assert sh(repo, "git", "rev-parse", "HEAD~1").stdout.strip() == commit
    assert sorted(sh(repo, "git", "ls-tree", "-r", "--name-only", commit).stdout.split()) == [
        ".gitignore", "benchmarks/fetch_policy.sh", "benchmarks/keep_policy.sh", "benchmarks/policies/cpu-walker-x/agent/7/state",
        "benchmarks/policies/cpu-walker-x/config.json", "benchmarks/policies/cpu-walker-x/imputer_mlp-h10-data-a/params.msgpack",
        "notes.txt"]
    assert head_tree(repo) == [".gitignore", "benchmarks/fetch_policy.sh", "benchmarks/keep_policy.sh", KEPT, "notes.txt"]
    assert sh(repo, "git", "show", "HEAD:notes.txt").stdout == "a\n"
    assert sh(repo, "git", "status", "--porcelain").stdout.splitlines() == ["MM notes.txt"]
    assert sh(repo, "git", "diff", "--cached").stdout.count("+staged") == 1
    sh(repo, "git", "commit", "-q", "-m", "notes")
    # a second policy is added after the first
    sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "cpu-walker-y")
    assert sh(repo, "bash", "benchmarks/fetch_policy.sh", "--list").stdout.split() == ["cpu-walker-x", "cpu-walker-y"]

    shutil.rmtree(kept)
    out = sh(repo, "bash", "benchmarks/fetch_policy.sh", "cpu-walker-x")
    assert "fetched" in out.stdout and tree_files(kept) == want
    # a copy already present is left as it is, and keeping the same name again is refused
    (kept / "config.json").write_text("edited")
    assert "left as it is" in sh(repo, "bash", "benchmarks/fetch_policy.sh", "cpu-walker-x").stdout
    assert (kept / "config.json").read_text() == "edited"
    shutil.rmtree(kept)
    before = sh(repo, "git", "rev-parse", "HEAD").stdout
    again = sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "cpu-walker-x", ok=False)
    assert again.returncode == 1 and "already kept" in again.stderr and not kept.exists()
    assert sh(repo, "git", "rev-parse", "HEAD").stdout == before
    # a fresh clone of this branch alone (no other ref) fetches both
    clone = repo.parent / "clone"
    sh(repo.parent, "git", "clone", "-q", "--single-branch", "-b", "main", str(repo), str(clone))
    assert sh(clone, "git", "for-each-ref", "refs/heads").stdout.count("\n") == 1
    sh(clone, "bash", "benchmarks/fetch_policy.sh", "cpu-walker-y", "cpu-walker-x")
    assert tree_files(clone / "benchmarks" / "policies" / "cpu-walker-y") == want
    assert tree_files(clone / "benchmarks" / "policies" / "cpu-walker-x") == want
    assert sh(clone, "git", "status", "--porcelain").stdout == ""
    # and keeps a new one on top of its HEAD
    shutil.copytree(repo / "runs", clone / "runs")
    sh(clone, "bash", "benchmarks/keep_policy.sh", "runs/x", "cpu-walker-z")
    assert sh(clone, "bash", "benchmarks/fetch_policy.sh", "--list").stdout.split() == [
        "cpu-walker-x", "cpu-walker-y", "cpu-walker-z"]
    assert sh(clone, "git", "rev-parse", "HEAD~2").stdout == sh(clone, "git", "rev-parse", "origin/main").stdout


def test_kept_tsv_must_match_head_and_a_failure_leaves_it(repo):
    sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "cpu-walker-x")
    head, text = sh(repo, "git", "rev-parse", "HEAD").stdout, (repo / KEPT).read_text()
    (repo / KEPT).write_text(text + "hand-edited\n")
    shutil.copytree(repo / "runs" / "x", repo / "runs" / "y")
    out = sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/y", "cpu-walker-y", ok=False)
    assert out.returncode == 1 and "differs from HEAD" in out.stderr
    assert sh(repo, "git", "rev-parse", "HEAD").stdout == head and (repo / KEPT).read_text() == text + "hand-edited\n"
    # detached HEAD: refused, KEPT.tsv as it was
    (repo / KEPT).write_text(text)
    shutil.rmtree(repo / "benchmarks" / "policies" / "cpu-walker-y")
    sh(repo, "git", "checkout", "-q", "--detach")
    out = sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/y", "cpu-walker-y", ok=False)
    assert out.returncode == 1 and "detached" in out.stderr
    assert (repo / KEPT).read_text() == text and sh(repo, "git", "rev-parse", "HEAD").stdout == head


def test_bad_names_and_non_cpu_policies(repo):
    missing = sh(repo, "bash", "benchmarks/fetch_policy.sh", "cpu-walker-x", ok=False)
    assert missing.returncode == 1 and "nothing has been kept" in missing.stderr
    sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "cpu-walker-x")
    unknown = sh(repo, "bash", "benchmarks/fetch_policy.sh", "cpu-walker-nope", ok=False)
    assert unknown.returncode == 1 and "not kept" in unknown.stderr and "cpu-walker-x" in unknown.stderr
    not_run = sh(repo, "bash", "benchmarks/keep_policy.sh", "runs", "cpu-walker-z", ok=False)
    assert not_run.returncode == 1 and "not a trained run" in not_run.stderr
    # a KEPT.tsv line whose commit this clone lacks is named, not half-fetched
    (repo / KEPT).write_text((repo / KEPT).read_text() + "cpu-walker-gone\t" + "0" * 40 + "\tpolicy\n")
    gone = sh(repo, "bash", "benchmarks/fetch_policy.sh", "cpu-walker-gone", ok=False)
    assert gone.returncode == 1 and "not in this clone" in gone.stderr
    assert not (repo / "benchmarks" / "policies" / "cpu-walker-gone").exists()
    sh(repo, "git", "checkout", "-q", "--", KEPT)
    # a GPU policy stays in the working tree, to be committed on the checked-out branch
    out = sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "ppo-preset")
    assert "git add" in out.stdout
    assert sh(repo, "git", "status", "--porcelain").stdout.split() == ["??", "benchmarks/policies/ppo-preset/"]
    assert sh(repo, "bash", "benchmarks/fetch_policy.sh", "--list").stdout.split() == ["cpu-walker-x"]


def test_a_gpu_policy_named_gpu_is_kept_in_history_out_of_the_tree_too(repo):
    out = sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "gpu-cassie-x")
    assert "kept in history" in out.stdout
    kept = repo / "benchmarks" / "policies" / "gpu-cassie-x"
    want = tree_files(kept)
    assert set(want) == {"config.json", "agent/7/state", "imputer_mlp-h10-data-a/params.msgpack"}
    assert head_tree(repo) == [".gitignore", "benchmarks/fetch_policy.sh", "benchmarks/keep_policy.sh", KEPT, "notes.txt"]
    assert sh(repo, "git", "status", "--porcelain").stdout == ""  # the working copy is ignored
    (name, commit, what), = kept_lines(repo)
    assert name == "gpu-cassie-x" and what == "policy from runs/x"
    shutil.rmtree(kept)
    assert "fetched" in sh(repo, "bash", "benchmarks/fetch_policy.sh", "gpu-cassie-x").stdout
    assert tree_files(kept) == want
    shutil.rmtree(kept)
    again = sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "gpu-cassie-x", ok=False)
    assert again.returncode == 1 and "already kept" in again.stderr


def test_imputers_fitted_later_join_a_kept_policy(repo):
    sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/x", "cpu-walker-x")
    before = sh(repo, "git", "rev-parse", "HEAD").stdout
    # nothing new beside the run: refused, branch unchanged
    none = sh(repo, "bash", "benchmarks/keep_policy.sh", "--imputers", "runs/x", "cpu-walker-x", ok=False)
    assert none.returncode == 1 and "lacks" in none.stderr
    assert sh(repo, "git", "rev-parse", "HEAD").stdout == before
    # a second imputer fitted beside the run later is added; the first is left as kept
    (repo / "runs" / "x" / "imputer_mlp-h10-data-a" / "params.msgpack").write_bytes(b"refit")
    (repo / "runs" / "x" / "imputer_mlp-h50-data-a").mkdir()
    (repo / "runs" / "x" / "imputer_mlp-h50-data-a" / "params.msgpack").write_bytes(b"h50")
    out = sh(repo, "bash", "benchmarks/keep_policy.sh", "--imputers", "runs/x", "cpu-walker-x")
    assert "imputer_mlp-h50-data-a" in out.stdout and "imputer_mlp-h10" not in out.stdout
    assert sh(repo, "git", "rev-parse", "HEAD~2").stdout == before
    assert [line[2] for line in kept_lines(repo)] == ["policy from runs/x", "imputers: imputer_mlp-h50-data-a"]
    assert sh(repo, "git", "status", "--porcelain").stdout == ""
    assert head_tree(repo) == [".gitignore", "benchmarks/fetch_policy.sh", "benchmarks/keep_policy.sh", KEPT, "notes.txt"]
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
    shutil.rmtree(kept)
    sh(repo, "bash", "benchmarks/fetch_policy.sh", "cpu-walker-x")
    assert tree_files(kept) == {**got, "imputer_lstm-h10-data-a/params.msgpack": b"lstm"}
    # only for a policy already kept in history: cpu-* or gpu-*, not one left in the tree
    unkept = sh(repo, "bash", "benchmarks/keep_policy.sh", "--imputers", "runs/x", "cpu-walker-q", ok=False)
    assert unkept.returncode == 1 and "not kept" in unkept.stderr
    intree = sh(repo, "bash", "benchmarks/keep_policy.sh", "--imputers", "runs/x", "ppo-preset", ok=False)
    assert intree.returncode == 2 and "git add" in intree.stderr
    # a GPU policy kept in history takes a later imputer the same way
    (repo / "runs" / "y").mkdir()
    shutil.copy(repo / "runs" / "x" / "config.json", repo / "runs" / "y" / "config.json")
    shutil.copytree(repo / "runs" / "x" / "agent", repo / "runs" / "y" / "agent")
    sh(repo, "bash", "benchmarks/keep_policy.sh", "runs/y", "gpu-cassie-y")
    (repo / "runs" / "y" / "imputer_mlp-h10-data-s0").mkdir()
    (repo / "runs" / "y" / "imputer_mlp-h10-data-s0" / "params.msgpack").write_bytes(b"s0")
    out = sh(repo, "bash", "benchmarks/keep_policy.sh", "--imputers", "runs/y", "gpu-cassie-y")
    assert "imputer_mlp-h10-data-s0" in out.stdout
    assert [line[2] for line in kept_lines(repo) if line[0] == "gpu-cassie-y"] == [
        "policy from runs/y", "imputers: imputer_mlp-h10-data-s0"]
    assert sh(repo, "git", "status", "--porcelain").stdout == ""
    gkept = repo / "benchmarks" / "policies" / "gpu-cassie-y"
    shutil.rmtree(gkept)
    sh(repo, "bash", "benchmarks/fetch_policy.sh", "gpu-cassie-y")
    assert tree_files(gkept) == {"config.json": (repo / "runs" / "y" / "config.json").read_bytes(),
                                 "agent/7/state": tree_files(repo / "runs" / "y")["agent/7/state"],
                                 "imputer_mlp-h10-data-s0/params.msgpack": b"s0"}


def test_the_kept_policies_of_this_repository_are_in_its_history():
    """Every KEPT.tsv line of this repository names a commit it holds, with that policy in it."""
    if shutil.which("git") is None or not os.path.isdir(os.path.join(ROOT, ".git")):
        pytest.skip("not a git checkout")
    if sh(ROOT, "git", "rev-parse", "--is-shallow-repository").stdout.strip() == "true":
        pytest.skip("a shallow clone lacks the history")
    lines = [line.split("\t") for line in open(os.path.join(ROOT, KEPT)).read().splitlines() if not line.startswith("#")]
    assert len(lines) >= 13
    for name, commit, _ in lines:
        held = sh(ROOT, "git", "ls-tree", "-r", "--name-only", commit, f"benchmarks/policies/{name}").stdout.split()
        assert f"benchmarks/policies/{name}/config.json" in held or any("/imputer_" in h for h in held), name


def test_a_resumable_run_is_kept_in_history_with_its_portable_export(repo):
    run = repo / "runs" / "x"
    (run / "portable" / "7").mkdir(parents=True)
    (run / "portable" / "7" / "state").write_bytes(b"portable" * 50)
    (run / "metrics.jsonl").write_text('{"iteration": 7}\n')
    assert sh(repo, "bash", "benchmarks/keep_policy.sh", "--resumable", "runs/x", "cpu-x", ok=False).returncode == 2
    sh(repo, "bash", "benchmarks/keep_policy.sh", "--resumable", "runs/x", "resume-x")
    kept = repo / "benchmarks" / "policies" / "resume-x"
    # what a resume reads; the evaluation exports and training checkpoints stay behind
    assert set(tree_files(kept)) == {"config.json", "metrics.jsonl", "portable/7/state"}
    (name, commit, what), = kept_lines(repo)
    assert name == "resume-x" and what == "resumable export from runs/x"
    assert "benchmarks/policies/resume-x/portable/7/state" not in head_tree(repo)
    (repo / ".gitignore").write_text((repo / ".gitignore").read_text() + "/benchmarks/policies/resume-*/\n")
    shutil.rmtree(kept)
    sh(repo, "bash", "benchmarks/fetch_policy.sh", "resume-x")
    assert tree_files(kept)["portable/7/state"] == b"portable" * 50
    out = sh(repo, "bash", "benchmarks/keep_policy.sh", "--resumable", "runs/x", "resume-x", ok=False)
    assert out.returncode != 0 and "exists" in out.stderr
