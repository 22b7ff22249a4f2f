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
# - cpu-*: in the checked-out branch's history but not in its tree. Two commits are made on top of
#   HEAD: one adding the copy, and one taking it out of the tree again while recording, in the
#   tracked benchmarks/policies/KEPT.tsv, the commit that holds it. The `device` tool sends every
#   tracked file and refuses a call past 64 MiB with its carry (2026-12-21: 28.7 MB tracked, 22.5
#   MB of it CPU policies, plus .whl's 38.7 MB), and the CPU policies are not needed there; the
#   working copy stays, ignored (.gitignore: /benchmarks/policies/cpu-*/).
#   `bash benchmarks/fetch_policy.sh NAME` puts one back in a fresh checkout.
#   (Until 2026-12-21 they were kept on a side branch, kept-policies, which a new checkout holding
#   main alone did not have: the policies kept there after 10:16 that day were lost with it.)
# - gpu-*: a GPU policy kept the same way, in history and out of the tree (since 2026-12-22: a
#   4.6 MB Cassie policy in the tree would leave no room beside .whl for a 9.9 MB Cassie export
#   carried to resume); ignored in the tree as /benchmarks/policies/gpu-*/.
# - anything else (the GPU policies, which the device's `tables` step evaluates in its own tree):
#   left in the working tree for the usual `git add benchmarks/policies/NAME` and commit.
#
# keep_policy.sh --imputers RUN_DIR NAME: add to a policy already kept in history (cpu-NAME or
# gpu-NAME) the imputers fitted beside RUN_DIR since (imputer_*/ that the kept copy lacks), as one
# more KEPT.tsv line for NAME; one already kept is never replaced. (For a policy left in the
# tree: copy the imputer_*/ and git add.)
#
# keep_policy.sh --resumable RUN_DIR resume-NAME: a run to resume on another machine (config.json,
# summary.json, metrics.jsonl and its portable/ export, about 10 MB for Cassie), kept in history
# out of the tree as the cpu-* ones (a GPU run outlives its checkout only in git). Back with
# `bash benchmarks/fetch_policy.sh resume-NAME`, then copy it to runs/gpu/STEP and carry that.
#
# Staged changes of other files stay staged; KEPT.tsv must be as HEAD has it.
set -eu
usage() { echo "usage: $0 [--imputers | --resumable] RUN_DIR NAME" >&2; exit 2; }
mode=keep
if [ "${1:-}" = --imputers ]; then mode=imputers; shift; fi
if [ "${1:-}" = --resumable ]; then mode=resumable; shift; fi
[ $# -eq 2 ] || usage
src=$1; name=$2; dst=$(dirname "$0")/policies/$name
if [ "$mode" = resumable ]; then
  case "$name" in resume-*) ;; *) echo "--resumable keeps resume-NAME (got $name)" >&2; exit 2 ;; esac
  [ -f "$src/config.json" ] && [ -d "$src/portable" ] || { echo "$src: no config.json and portable/: nothing to resume" >&2; exit 1; }
else
  [ -f "$src/config.json" ] && [ -d "$src/agent" ] || { echo "$src: no config.json and agent/: not a trained run" >&2; exit 1; }
fi
top=$(git rev-parse --show-toplevel); rel=benchmarks/policies/$name
kept=benchmarks/policies/KEPT.tsv
# the commits KEPT.tsv names for $name, oldest first
commits_of() { [ -f "$top/$kept" ] && awk -F'\t' -v n="$1" '$1 == n {print $2}' "$top/$kept" || true; }

# keep_in_history MESSAGE WHAT PATH...: commit PATHs (relative to the top) on top of HEAD, then a
# commit without them that adds "NAME<TAB>COMMIT<TAB>WHAT" to KEPT.tsv; both through private
# indexes, so the real index keeps what it had staged (plus the new KEPT.tsv)
keep_in_history() {
  msg=$1; what=$2; shift 2
  git symbolic-ref -q HEAD >/dev/null || { echo "HEAD is detached: check out a branch to keep $name on" >&2; exit 1; }
  if [ -e "$top/$kept" ] && ! git ls-files --error-unmatch -- "$top/$kept" >/dev/null 2>&1; then
    echo "$kept exists but is not tracked: commit or remove it first" >&2; exit 1; fi
  git diff --quiet HEAD -- "$top/$kept" || { echo "$kept differs from HEAD's: commit or restore it first" >&2; exit 1; }
  head=$(git rev-parse HEAD)
  tmp=$(mktemp -d); saved=$tmp/kept.tsv
  [ -e "$top/$kept" ] && cp "$top/$kept" "$saved"
  # on any failure before HEAD moves, KEPT.tsv goes back to what it was
  restore() { if [ -e "$saved" ]; then cp "$saved" "$top/$kept"; else rm -f "$top/$kept"; fi; }
  trap 'rc=$?; [ "$rc" -eq 0 ] || restore; rm -rf "$tmp"' EXIT
  GIT_INDEX_FILE=$tmp/i1 git read-tree "$head"
  (cd "$top" && GIT_INDEX_FILE=$tmp/i1 git add -f -- "$@")
  with=$(git commit-tree "$(GIT_INDEX_FILE=$tmp/i1 git write-tree)" -p "$head" -m "$msg")
  [ -e "$top/$kept" ] || printf '# NAME\tCOMMIT holding benchmarks/policies/NAME (or part of it)\tWHAT; written by keep_policy.sh, read by fetch_policy.sh\n' > "$top/$kept"
  printf '%s\t%s\t%s\n' "$name" "$with" "$what" >> "$top/$kept"
  GIT_INDEX_FILE=$tmp/i2 git read-tree "$head"
  (cd "$top" && GIT_INDEX_FILE=$tmp/i2 git add -- "$kept")
  after=$(git commit-tree "$(GIT_INDEX_FILE=$tmp/i2 git write-tree)" -p "$with" \
    -m "$rel: out of the tree again, kept in history at ${with:0:12} (benchmarks/policies/KEPT.tsv)")
  git update-ref -m "keep_policy.sh $name" HEAD "$after" "$head"
  (cd "$top" && git reset -q -- "$kept")
  echo "kept in history as $rel (commit ${with:0:7}, recorded in $kept by ${after:0:7}); ignored in the tree"
}

if [ "$mode" = imputers ]; then
  case "$name" in cpu-*|gpu-*) ;; *) echo "--imputers is for policies kept in history (cpu-*, gpu-*); for $name copy the imputer_*/ into $dst and git add" >&2; exit 2 ;; esac
  have=$(commits_of "$name")
  [ -n "$have" ] || { echo "$name is not kept (no line in $kept); keep it first (without --imputers)" >&2; exit 1; }
  new=()
  for d in "$src"/imputer_*; do
    [ -d "$d" ] || continue; b=$(basename "$d"); found=
    for c in $have; do git ls-tree -d --name-only "$c" "$rel/$b" | grep -q . && found=1; done
    [ -n "$found" ] || new+=("$b")
  done
  [ ${#new[@]} -gt 0 ] || { echo "$src has no imputer_*/ that $name lacks" >&2; exit 1; }
  # a checkout without the kept copy gets all of it first, never a copy of the imputers alone
  # (which eval.py could not read and fetch_policy.sh would leave as it is)
  [ -e "$dst" ] || bash "$(dirname "$0")/fetch_policy.sh" "$name"
  for b in "${new[@]}"; do
    [ ! -e "$dst/$b" ] || { echo "$dst/$b exists but is not kept; remove it first" >&2; exit 1; }
  done
  paths=()
  for b in "${new[@]}"; do cp -r "$src/$b" "$dst/"; paths+=("$rel/$b"); echo "adding $b"; done
  keep_in_history "keep ${new[*]} with policy $name (from $src)" "imputers: ${new[*]}" "${paths[@]}"
  exit 0
fi

[ ! -e "$dst" ] || { echo "$dst exists; remove it first if it is to be replaced" >&2; exit 1; }
if [ "$mode" = resumable ]; then
  [ -z "$(commits_of "$name")" ] || { echo "$name is already kept; fetch it with benchmarks/fetch_policy.sh" >&2; exit 1; }
  mkdir -p "$dst"
  for f in config.json summary.json metrics.jsonl portable; do [ -e "$src/$f" ] && cp -r "$src/$f" "$dst/"; done
  du -sh "$dst"
  keep_in_history "keep resumable run $name (from $src)" "resumable export from $src" "$rel"
  exit 0
fi
case "$name" in
  cpu-*|gpu-*)
    [ -z "$(commits_of "$name")" ] || { echo "$name is already kept; fetch it with benchmarks/fetch_policy.sh" >&2; exit 1; } ;;
esac
mkdir -p "$dst"
for f in config.json summary.json metrics.jsonl agent best "$src"/imputer_*; do
  f=$(basename "$f"); [ -e "$src/$f" ] && cp -r "$src/$f" "$dst/"
done
du -sh "$dst"
case "$name" in
  cpu-*|gpu-*)
    keep_in_history "keep policy $name (from $src)" "policy from $src" "$rel" ;;
  *)
    echo "now: git add $dst && git commit" ;;
esac
