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
#
# keep_policy.sh --imputers RUN_DIR cpu-NAME: add to a CPU policy already kept on the branch the
# imputers fitted beside RUN_DIR since (imputer_*/ that the kept copy lacks); one already kept is
# never replaced. (For a GPU policy on the checked-out branch: copy the imputer_*/ and git add.)
set -eu
usage() { echo "usage: $0 [--imputers] RUN_DIR NAME" >&2; exit 2; }
mode=keep
if [ "${1:-}" = --imputers ]; then mode=imputers; shift; fi
[ $# -eq 2 ] || usage
src=$1; name=$2; dst=$(dirname "$0")/policies/$name
[ -f "$src/config.json" ] && [ -d "$src/agent" ] || { echo "$src: no config.json and agent/: not a trained run" >&2; exit 1; }
branch=kept-policies
# in a fresh clone the branch is origin's: new policies go on top of it, never on a new root
parent=$(git rev-parse -q --verify "refs/heads/$branch" || git rev-parse -q --verify "refs/remotes/origin/$branch" || true)
top=$(git rev-parse --show-toplevel); rel=benchmarks/policies/$name

# commit_paths MESSAGE PATH...: a commit on $branch adding PATHs (relative to the top), made
# through a private index: the checked-out branch, its index and its working tree stay as they are
commit_paths() {
  msg=$1; shift
  tmp=$(mktemp -d); idx=$tmp/index; trap 'rm -rf "$tmp"' EXIT
  if [ -n "$parent" ]; then GIT_INDEX_FILE=$idx git read-tree "$parent"; fi
  (cd "$top" && GIT_INDEX_FILE=$idx git add -f -- "$@")
  tree=$(GIT_INDEX_FILE=$idx git write-tree)
  commit=$(git commit-tree "$tree" ${parent:+-p "$parent"} -m "$msg")
  git update-ref "refs/heads/$branch" "$commit"
  echo "kept on branch $branch as $rel (commit ${commit:0:7}); ignored in this branch's tree"
}

if [ "$mode" = imputers ]; then
  case "$name" in cpu-*) ;; *) echo "--imputers is for CPU policies (cpu-*) kept on $branch; for $name copy the imputer_*/ into $dst and git add" >&2; exit 2 ;; esac
  if [ -z "$parent" ] || ! git ls-tree -d --name-only "$parent" "$rel" | grep -q .; then
    echo "$name is not kept on branch $branch; keep it first (without --imputers)" >&2; exit 1
  fi
  new=()
  for d in "$src"/imputer_*; do
    [ -d "$d" ] || continue; b=$(basename "$d")
    git ls-tree -d --name-only "$parent" "$rel/$b" | grep -q . || new+=("$b")
  done
  [ ${#new[@]} -gt 0 ] || { echo "$src has no imputer_*/ that $name lacks on $branch" >&2; exit 1; }
  # a checkout without the kept copy gets all of it first, never a copy of the imputers alone
  # (which eval.py could not read and fetch_policy.sh would leave as it is)
  [ -e "$dst" ] || { git archive "$parent" "$rel" | tar xf - -C "$top"; echo "fetched $name from $branch"; }
  for b in "${new[@]}"; do
    [ ! -e "$dst/$b" ] || { echo "$dst/$b exists but is not kept; remove it first" >&2; exit 1; }
  done
  paths=()
  for b in "${new[@]}"; do cp -r "$src/$b" "$dst/"; paths+=("$rel/$b"); echo "adding $b"; done
  commit_paths "keep ${new[*]} with policy $name (from $src)" "${paths[@]}"
  exit 0
fi

[ ! -e "$dst" ] || { echo "$dst exists; remove it first if it is to be replaced" >&2; exit 1; }
case "$name" in
  cpu-*)
    if [ -n "$parent" ] && git ls-tree -d --name-only "$parent" "$rel" | grep -q .; then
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
    commit_paths "keep policy $name (from $src)" "$rel" ;;
  *)
    echo "now: git add $dst && git commit" ;;
esac
