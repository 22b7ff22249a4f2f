#!/usr/bin/env bash
# fetch_policy.sh NAME [NAME ...]: put kept CPU policies back at benchmarks/policies/NAME from the
# branch `kept-policies` (see keep_policy.sh for why they live there), e.g.
#   bash benchmarks/fetch_policy.sh cpu-walker-rme cpu-walker-base
# `bash benchmarks/fetch_policy.sh --list` names what the branch holds. A copy already present is
# left alone (the fetch would not know which is right); fetched copies are ignored by git here.
set -eu
branch=kept-policies
top=$(git rev-parse --show-toplevel)
[ $# -ge 1 ] || { echo "usage: $0 NAME [NAME ...] | --list" >&2; exit 2; }
if git rev-parse -q --verify "refs/heads/$branch" >/dev/null; then ref=$branch
elif git rev-parse -q --verify "refs/remotes/origin/$branch" >/dev/null; then ref=origin/$branch
else echo "no branch $branch here (nor origin/$branch): nothing has been kept" >&2; exit 1; fi
if [ "$1" = --list ]; then
  git ls-tree -d --name-only "$ref" benchmarks/policies/ | sed 's|benchmarks/policies/||'; exit 0
fi
for name in "$@"; do
  git ls-tree -d --name-only "$ref" "benchmarks/policies/$name" | grep -q . ||
    { echo "$name: not kept on $ref; it holds: $(git ls-tree -d --name-only "$ref" benchmarks/policies/ | sed 's|benchmarks/policies/||' | tr '\n' ' ')" >&2; exit 1; }
done
for name in "$@"; do
  if [ -e "$top/benchmarks/policies/$name" ]; then
    echo "$name: benchmarks/policies/$name exists; left as it is"; continue
  fi
  git archive "$ref" "benchmarks/policies/$name" | tar xf - -C "$top"
  echo "$name: fetched to benchmarks/policies/$name ($(du -sh "$top/benchmarks/policies/$name" | cut -f1))"
done
