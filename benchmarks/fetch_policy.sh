#!/usr/bin/env bash
# fetch_policy.sh NAME [NAME ...]: put kept CPU policies back at benchmarks/policies/NAME from the
# commits of this branch's history that benchmarks/policies/KEPT.tsv names for them (see
# keep_policy.sh for why they are out of the tree), e.g.
#   bash benchmarks/fetch_policy.sh cpu-walker-rme cpu-walker-base
# `bash benchmarks/fetch_policy.sh --list` names what is kept. A copy already present is left alone
# (the fetch would not know which is right); fetched copies are ignored by git here.
set -eu
top=$(git rev-parse --show-toplevel)
kept=$top/benchmarks/policies/KEPT.tsv
[ $# -ge 1 ] || { echo "usage: $0 NAME [NAME ...] | --list" >&2; exit 2; }
[ -f "$kept" ] || { echo "no benchmarks/policies/KEPT.tsv here: nothing has been kept" >&2; exit 1; }
names() { awk -F'\t' '!/^#/ && NF >= 2 && !seen[$1]++ {print $1}' "$kept"; }
commits_of() { awk -F'\t' -v n="$1" '$1 == n {print $2}' "$kept"; }  # oldest first
if [ "$1" = --list ]; then names; exit 0; fi
for name in "$@"; do
  cs=$(commits_of "$name")
  [ -n "$cs" ] || { echo "$name: not kept; kept are: $(names | tr '\n' ' ')" >&2; exit 1; }
  for c in $cs; do
    git cat-file -e "$c^{commit}" 2>/dev/null ||
      { echo "$name: commit $c (KEPT.tsv) is not in this clone's history (a shallow clone? git fetch --unshallow)" >&2; exit 1; }
    git ls-tree -d --name-only "$c" "benchmarks/policies/$name" | grep -q . ||
      { echo "$name: commit $c holds no benchmarks/policies/$name" >&2; exit 1; }
  done
done
for name in "$@"; do
  if [ -e "$top/benchmarks/policies/$name" ]; then
    echo "$name: benchmarks/policies/$name exists; left as it is"; continue
  fi
  # the policy, then any imputers kept with it later (never the same file twice)
  for c in $(commits_of "$name"); do
    git archive "$c" "benchmarks/policies/$name" | tar xf - -C "$top"
  done
  echo "$name: fetched to benchmarks/policies/$name ($(du -sh "$top/benchmarks/policies/$name" | cut -f1))"
done
