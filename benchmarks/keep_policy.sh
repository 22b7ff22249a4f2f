#!/usr/bin/env bash
# keep_policy.sh RUN_DIR NAME: copy what evaluation reads from a trained run (config.json,
# summary.json, metrics.jsonl, agent/, best/) to benchmarks/policies/NAME, to be committed.
# Run directories live in the ignored runs/, which does not outlive a checkout (the Cassie run
# and the capped-rate walker run of 2026-12-20 were lost that way); a kept copy is 1-3 MB and
# `python eval.py --run benchmarks/policies/NAME` and failure_tables.py read it as a run.
# Training checkpoints and the portable export are left out: a kept policy is evaluated, not resumed.
set -eu
[ $# -eq 2 ] || { echo "usage: $0 RUN_DIR NAME" >&2; exit 2; }
src=$1; dst=$(dirname "$0")/policies/$2
[ -f "$src/config.json" ] && [ -d "$src/agent" ] || { echo "$src: no config.json and agent/: not a trained run" >&2; exit 1; }
[ ! -e "$dst" ] || { echo "$dst exists; remove it first if it is to be replaced" >&2; exit 1; }
mkdir -p "$dst"
for f in config.json summary.json metrics.jsonl agent best; do
  [ -e "$src/$f" ] && cp -r "$src/$f" "$dst/"
done
du -sh "$dst"
