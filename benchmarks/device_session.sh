#!/usr/bin/env bash
# Runs a list of benchmark steps on the GPU device machine, each under its own time limit,
# writing compact results to $OUT. Usage (from the repo root, on the device):
#   bash benchmarks/device_session.sh STEP[:SECONDS] ...
# Steps: throughput, encoder, ppo, ppo-mlp, brax, cassie-throughput, tdmpc2, sweep
set -u
FINAL=${OUT:-/tmp/out}
OUT=/tmp/stage   # everything is staged here and returned as one archive (the tool returns <= 8 files)
mkdir -p "$OUT" "$FINAL"
trap 'tar czf "$FINAL/results.tgz" -C "$OUT" . && ls -la "$OUT"' EXIT
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
RUNS=/tmp/runs
copy_run() {  # copy_run NAME RUN_DIR: the run without its (large) training checkpoints
  [ -d "$2" ] || return
  mkdir -p "$OUT/runs/$1" && (cd "$2" && tar cf - --exclude=./checkpoints .) | tar xf - -C "$OUT/runs/$1"
}
# EVAL_RUN: a run directory to evaluate (e.g. one brought back by an earlier call and carried)
EVAL_RUN=${EVAL_RUN:-$RUNS/ppo}
for item in "$@"; do
  step=${item%%:*}; limit=${item#*:}; [ "$limit" = "$item" ] && limit=300
  echo "=== $step (limit ${limit}s) $(date +%T)"
  case $step in
    throughput)
      timeout "$limit" python3 benchmarks/env_throughput.py --env walker-walk --worlds 1024,4096,8192 \
        --physics fast --out "$OUT/env_throughput.json"
      timeout "$limit" python3 benchmarks/env_throughput.py --env walker-walk --worlds 8192 \
        --physics reference --out "$OUT/env_throughput_reference.json" ;;
    throughput-stale)
      timeout "$limit" python3 benchmarks/env_throughput.py --env walker-walk --worlds 8192 \
        --physics fast --stale-observations --out "$OUT/env_throughput_stale.json" ;;
    encoder)
      # the full-iteration timing uses the fast PPO settings of the ppo-fast runs
      timeout "$limit" python3 benchmarks/encoder_bench.py --batch 4096 --ppo-envs 8192 --ppo-reps 3 \
        --ppo-set unroll_length=20 --ppo-set rollouts_per_iteration=2 --ppo-set num_minibatches=16 \
        --ppo-set update_epochs=4 --out "$OUT/encoder.json" ;;
    ppo|ppo-*)
      # ppo-NAME takes its extra train.py flags from the variable PPO_NAME (upper case)
      var=PPO_$(echo "${step#ppo-}" | tr 'a-z-' 'A-Z_'); [ "$step" = ppo ] && var=PPO_FLAGS
      echo "flags: ${!var:-}"
      timeout "$limit" python3 train.py --env walker-walk --algo ppo --preset default --quiet \
        --max-minutes $(awk "BEGIN{print ($limit - 45) / 60}") --run-dir $RUNS/$step ${!var:-}
      copy_run "$step" $RUNS/$step ;;
    brax)
      timeout "$limit" python3 benchmarks/brax_ppo_walker.py --steps ${BRAX_STEPS:-60000000} --evals 20 \
        --out "$OUT/brax_ppo.json" ;;
    fidelity)
      timeout "$limit" python3 benchmarks/solver_fidelity.py --episodes 1024 \
        $( [ -d $EVAL_RUN ] && echo --run $EVAL_RUN ) --out "$OUT/solver_fidelity.json" ;;
    sweep)
      timeout "$limit" python3 benchmarks/sweep_speed.py --env walker-walk \
        $( [ -d $EVAL_RUN ] && echo --run $EVAL_RUN ) --out "$OUT/sweep_speed.json" ;;
    eval)
      timeout "$limit" python3 eval.py --run $EVAL_RUN --fail "none;each" --out-dir "$OUT/eval" ;;
    cassie-throughput)
      timeout "$limit" python3 benchmarks/cassie_throughput.py --worlds ${CASSIE_WORLDS:-1024 4096 8192} --steps 200 --out "$OUT/cassie_throughput.json" ;;
    *) echo "unknown step $step" ;;
  esac
  echo "=== $step rc=$? $(date +%T)"
done
