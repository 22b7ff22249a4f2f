#!/usr/bin/env bash
# keep_policy.sh RUN_DIR NAME: copy what evaluation reads from a trained run (config.json,
# summary.json, metrics.jsonl, agent/, best/, and the imputers failure_tables.py fitted beside it,
# imputer_*/) to benchmarks/policies/NAME, to be kept in git.
# Run directories live in the ignored runs/, which does not outlive a checkout (the Cassie run
# and the capped-rate walker run of 2026-12-20 were lost that way); a kept copy is 0.3-3.6 MB and
# `python eval.py --run benchmarks/policies/NAME` and failure_tables.py read it as a run.
# Training checkpoints and the portable export are left out: a kept policy is evaluated, not resumed.
#
# Where it is kept depends on NAME:
# - cpu-*: committed to the branch `kept-policies` (made here when missing), not to the checked-out
#   branch, whose .gitignore ignores benchmarks/policies/cpu-*/. The `device` tool sends every
#   tracked file and refuses a call past 64 MiB with its carry (2026-12-21: 28.7 MB tracked, 22.5
#   MB of it CPU policies, plus .whl's 38.7 MB); the CPU policies are not needed there.
#   `bash benchmarks/fetch_policy.sh NAME` puts one back in a fresh checkout.
# - anything else (the GPU policies, which the device's `tables` step evaluates in its own tree):
#   left in the working tree for the usual `git add benchmarks/policies/NAME` and commit.
set -eu
[ $# -eq 2 ] || { echo "usage: $0 RUN_DIR NAME" >&2; exit 2; }
src=$1; name=$2; dst=$(dirname "$0")/policies/$name
[ -f "$src/config.json" ] && [ -d "$src/agent" ] || { echo "$src: no config.json and agent/: not a trained run" >&2; exit 1; }
[ ! -e "$dst" ] || { echo "$dst exists; remove it first if it is to be replaced" >&2; exit 1; }
branch=kept-policies
# in a fresh clone the branch is origin's: new policies go on top of it, never on a new root
parent=$(git rev-parse -q --verify "refs/heads/$branch" || git rev-parse -q --verify "refs/remotes/origin/$branch" || true)
case "$name" in
  cpu-*)
    if [ -n "$parent" ] && git ls-tree -d --name-only "$parent" "benchmarks/policies/$name" | grep -q .; then
      echo "$name is already kept on branch $branch; fetch it with benchmarks/fetch_policy.sh" >&2; exit 1
    fi ;;
esac
mkdir -p "$dst"
for f in config.json summary.json metrics.jsonl agent best "$src"/imputer_*; do
  f=$(basename "$f"); [ -e "$src/$f" ] && cp -r "$src/$f" "$dst/"
done
du -sh "$dst"
case "$name" in
  cpu-*)
    # a commit on $branch made through a private index: the checked-out branch, its index and
    # its working tree stay as they are
    top=$(git rev-parse --show-toplevel); rel=benchmarks/policies/$name
    tmp=$(mktemp -d); idx=$tmp/index; trap 'rm -rf "$tmp"' EXIT
    if [ -n "$parent" ]; then GIT_INDEX_FILE=$idx git read-tree "$parent"; fi
    (cd "$top" && GIT_INDEX_FILE=$idx git add -f -- "$rel")
    tree=$(GIT_INDEX_FILE=$idx git write-tree)
    commit=$(git commit-tree "$tree" ${parent:+-p "$parent"} -m "keep policy $name (from $src)")
    git update-ref "refs/heads/$branch" "$commit"
    echo "kept on branch $branch as $rel (commit ${commit:0:7}); ignored in this branch's tree" ;;
  *)
    echo "now: git add $dst && git commit" ;;
esac
