#!/usr/bin/env bash
# Runs a list of benchmark steps on the GPU device machine, each under its own time limit,
# writing compact results to $OUT. Usage (from the repo root, on the device):
#   bash benchmarks/device_session.sh STEP[:SECONDS] ...
# Steps: throughput, throughput-stale, throughput-contacts, encoder, ppo / ppo-NAME, brax, fidelity, sweep, eval, tables,
#        cassie-throughput, cassie / cassie-NAME, tdmpc2 / tdmpc2-NAME
# The archive $OUT/results.tgz is rewritten after every step, so a call cut off by its limit
# still returns the steps that finished. A limit of `rest` gives the step what is left of
# CALL_SECONDS (default 585) since this script started, e.g. `ppo-presetc:300 brax:rest` after a
# run that stops early (train.py --stop-at-return) leaves brax the time it did not use.
set -u
CALL_START=$(date +%s)
FINAL=${OUT:-/tmp/out}
OUT=${STAGE:-/tmp/stage}   # everything is staged here and returned as one archive (the tool returns <= 8 files)
# a fresh stage per call: on a warm machine the last call's files must not come back as this one's
rm -rf "$OUT"; mkdir -p "$OUT" "$FINAL"
pack() { tar czf "$FINAL/results.tgz.tmp" -C "$OUT" . && mv "$FINAL/results.tgz.tmp" "$FINAL/results.tgz"; }
trap 'pack; ls -la "$OUT"' EXIT
# NO_INSTALL=1: use the installed packages (a dry run of the steps on a CPU machine)
# A warm machine keeps /tmp/site from its first call, but a call that does not carry .whl finds
# none (2026-12-21 23:31): then the packages installed there by the earlier call are used.
if [ -z "${NO_INSTALL:-}" ]; then
  if compgen -G ".whl/*.whl" > /dev/null; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || exit 1
    # the carried wheels may be slimmed (benchmarks/slim_wheels.py): fail here, in seconds, if what
    # a run imports is missing, rather than in each step
    if ! err=$(PYTHONPATH=/tmp/site:$PWD python3 -c "import mujoco, mujoco.mjx, brax, envs, rme_jax" 2>&1); then
      echo "$err" | tail -n 5 >&2
      echo "the carried packages do not import (slimmed wheels: mv .whl-full/*.whl .whl/ and carry again)" >&2
      exit 1
    fi
  elif [ -d /tmp/site/jax ] && [ -d /tmp/site/mujoco ]; then
    echo "no .whl carried: using the packages an earlier call installed in /tmp/site"
  else
    echo "no .whl/*.whl here and nothing installed in /tmp/site: carry .whl" >&2; exit 1
  fi
fi
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
# Run directories live in the repo's ignored runs/device/: they survive between calls for as long
# as the machine stays warm (a call made right after the last one), so a run resumes there.
RUNS=${RUNS:-$PWD/runs/device}
# JAX_CACHE=1: XLA's persistent compilation cache in $RUNS/jax_cache, so a run resumed on the
# still-warm machine skips XLA's compile, not its tracing (Cassie's first chunk, 10 iterations of
# about 6 s each plus compilation, took 236.9 s on an H200, 2026-12-20). Off by default: a cached
# compile would shorten the "including compilation" times that the side-by-side figures report.
if [ -n "${JAX_CACHE:-}" ]; then
  export JAX_COMPILATION_CACHE_DIR=$RUNS/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
  mkdir -p "$JAX_COMPILATION_CACHE_DIR"; echo "compilation cache: $JAX_COMPILATION_CACHE_DIR ($(du -sh "$JAX_COMPILATION_CACHE_DIR" | cut -f1))"
  # each process's training chunk, lowered (about 0.5 MB gzipped for Cassie), comes back as
  # programs/chunk-<sha>.mlir.gz beside results.tgz (not in it: that one is near the 16 MB a
  # returned file may have): a resume that misses the cache can be diffed against the process
  # before it (driver._compile_chunk)
  export RME_PROGRAM_DIR=$FINAL/programs
fi
copy_run() {  # copy_run NAME RUN_DIR: the run without its (large) training checkpoints and
  # portable export, which come back in $FINAL/NAME-run.tgz (resumable_run): with them, three
  # walker runs of one call made results.tgz too large to return (2026-12-25), logs included
  [ -d "$2" ] || return
  mkdir -p "$OUT/runs/$1" && (cd "$2" && tar cf - --exclude=./checkpoints --exclude='./set_aside/*/checkpoints' \
    --exclude=./portable --exclude='./set_aside/*/portable' .) | tar xf - -C "$OUT/runs/$1"
}
resumable_run() {  # resumable_run NAME RUN_DIR: $FINAL/NAME-run.tgz, the run without its
  # checkpoints but with its portable export (PPO: the state minus env states), plus the latest
  # full checkpoint when the archive stays under the tool's 16 MiB a file. Unpack it under
  # runs/gpu/ here and carry runs/gpu/NAME to resume on another machine.
  [ -d "$2" ] || return
  local last b tmp=/tmp/resumable.tar
  last=$(latest_ckpt "$2"); b=$(basename "$2")
  # each archive is written under a .tmp name and renamed in place: a call cut off mid-write
  # never returns a truncated NAME-run.tgz (whose unpacking would damage runs/gpu/NAME)
  local part="$FINAL/$1-run.tgz.tmp"
  (cd "$2/.." && tar cf $tmp --exclude="$b/checkpoints" --exclude="$b/set_aside/*/checkpoints" "$b" &&
   gzip -c $tmp > "$part" && mv "$part" "$FINAL/$1-run.tgz" &&
   if [ -n "$last" ]; then
     tar rf $tmp "$b/checkpoints/$last" && gzip -c $tmp > "$part" &&
     if [ "$(stat -c %s "$part")" -le ${MAX_RETURN_BYTES:-16000000} ]; then
       mv "$part" "$FINAL/$1-run.tgz"
     else
       echo "$1: full checkpoint too large to return; the archive holds the portable export"
     fi
   fi); rm -f $tmp "$part"
  if [ -f "$FINAL/$1-run.tgz" ] && [ "$(stat -c %s "$FINAL/$1-run.tgz")" -gt ${MAX_RETURN_BYTES:-16000000} ]; then
    echo "$1: even without checkpoints the run is too large to return; it resumes only on this" \
      "warm machine ($RUNS/$1)"; rm -f "$FINAL/$1-run.tgz"
  fi
}
# snapshot_run SRC DST: a copy of a run that a detached process is still writing, of finished
# saves only. Orbax renames a step into place once it is written and deletes an older one only
# after a newer one is in place, so a step that is still each store's latest once the copy is
# done was whole all through it; a copy during which a store's latest changed (a save, then the
# deletion of the step being read: seen on the CPU on 2026-12-24, half of portable/80 copied) is
# made again, up to 5 times. Each store (checkpoints, portable, agent, best) comes with its
# latest step only, as resumable_run returns it.
STORES="checkpoints portable agent best"
latest_step() { ls -1 "$1" 2>/dev/null | grep -E '^[0-9]+$' | sort -n | tail -1; }
latest_steps() { local st; for st in $STORES; do echo "$st/$(latest_step "$1/$st")"; done; }
snapshot_run() {
  local src=$1 dst=$2 st n want
  for _ in 1 2 3 4 5; do
    rm -rf "$dst"; mkdir -p "$dst"
    (cd "$src" && tar cf - $(for st in $STORES; do echo "--exclude=./$st"; done) . 2>/dev/null) |
      tar xf - -C "$dst" 2>/dev/null
    want=$(latest_steps "$src")
    for st in $STORES; do
      n=$(latest_step "$src/$st")
      [ -z "$n" ] || { mkdir -p "$dst/$st" && cp -a "$src/$st/$n" "$dst/$st/" 2>/dev/null; }
    done
    [ "$want" = "$(latest_steps "$src")" ] && [ "$want" = "$(latest_steps "$dst")" ] && return 0
    sleep 1
  done
  echo "snapshot of $src: a save came during each of 5 copies; the copy may hold a step in part" >&2
  return 1
}
move_aside() { [ ! -e "$1" ] || mv "$1" "$1.unfinished-$(date +%s)"; }  # never rm a run dir
latest_ckpt() { latest_step "$1/checkpoints"; }
saved_state() { latest_ckpt "$1"; latest_step "$1/portable"; }
# DETACH_MINUTES=M: a training step runs as a process of its own session (setsid), which outlives
# the call and trains on while the machine stays warm, for M minutes of wall-clock in all (its
# --max-minutes; tdmpc2-bench steps: --max-seconds). The call waits for it up to the step's limit
# and returns what the run has saved so far; the next call on the warm machine naming the same
# step waits on that very process, so a run longer than one 10-minute call pays for one start, one
# compile and one final evaluation, not one per call (a resume compiled for 82-86 s on an H100
# on 2026-12-22). Its output goes to $RUNS/STEP.log (returned as STEP.log), its exit status to
# $RUNS/STEP.rc once it ends; a step whose detached run has ended starts nothing again.
# Several runs can share the GPU this way: start each with a short limit, then name them again
# to wait on them, e.g. `ppo-a:2 ppo-b:2 ppo-a:rest ppo-b:20`, with
# XLA_PYTHON_CLIENT_PREALLOCATE=false so that no process takes most of the GPU's memory up front
# (2026-12-25: three 60M walker runs, 1.5 GB each, ended about 10 minutes after their start on
# one H100, each compiling while the others trained).
detach_known() {  # a detached run of STEP has ended or is still running
  [ -f "$RUNS/$1.rc" ] || { [ -f "$RUNS/$1.pid" ] && kill -0 "$(cat "$RUNS/$1.pid")" 2>/dev/null; }
}
detached() {  # detached STEP LIMIT [CMD...]: 0 once CMD has ended, 3 while it still runs; CMD is
  # started only where no detached run of STEP is known
  local step=$1 limit=$2; shift 2
  local pidf=$RUNS/$step.pid rcf=$RUNS/$step.rc log=$RUNS/$step.log t0 pid
  mkdir -p "$RUNS"
  if ! detach_known "$step" && [ $# -eq 0 ]; then
    echo "$step: no detached run to wait on" >&2; return 1
  elif [ -f "$rcf" ]; then
    echo "$step: its detached run ended earlier (rc $(cat "$rcf")); nothing started"
    [ -f "$log" ] && cp "$log" "$OUT/$step.log"; return "$(cat "$rcf")"
  elif [ -f "$pidf" ] && kill -0 "$(cat "$pidf")" 2>/dev/null; then
    echo "$step: waiting on the detached run an earlier call started (pid $(cat "$pidf"))"
  else
    rm -f "$pidf"  # (a stale one: its process is gone)
    # every descriptor off the call's: the tool waits for nothing but this script
    setsid bash -c 'echo $$ > "$1"; rcf=$2; shift 2; "$@"; echo $? > "$rcf"' _ "$pidf" "$rcf" "$@" \
      > "$log" 2>&1 < /dev/null &
    for _ in $(seq 50); do [ -s "$pidf" ] && break; sleep 0.1; done
    echo "$step: detached run started (pid $(cat "$pidf" 2>/dev/null)): $*"
  fi
  pid=$(cat "$pidf" 2>/dev/null); t0=$(date +%s)
  while [ ! -f "$rcf" ] && kill -0 "$pid" 2>/dev/null && [ $(( $(date +%s) - t0 )) -lt "$limit" ]; do
    sleep 1
  done
  [ -f "$log" ] && { cp "$log" "$OUT/$step.log"; tail -n 25 "$log"; }
  if [ -f "$rcf" ]; then echo "$step: detached run ended, rc $(cat "$rcf")"; return "$(cat "$rcf")"; fi
  if kill -0 "$pid" 2>/dev/null; then
    echo "$step: still training (pid $pid) after ${limit}s; the next call on this warm machine" \
      "naming $step waits on it (what it has saved so far comes back now)"
    return 3
  fi
  echo "$step: the detached run (pid $pid) is gone without an exit status" >&2; return 1
}
# train_step STEP LIMIT ENV ALGO: a train.py run named STEP; flags from $PPO_NAME / $CASSIE_NAME /
# $TDMPC2_NAME (upper case; the bare step reads PPO_FLAGS / CASSIE_FLAGS / TDMPC2_FLAGS). If
# $RUNS/STEP (a warm machine) or runs/gpu/STEP (carried here) holds a checkpoint, the run resumes
# from it (RESUME_FLAGS: extra flags of the resumed run, e.g. --max-chunks 1).
train_step() {
  local step=$1 limit=$2 env=$3 algo=$4 prefix var rd
  prefix=$(echo "${step%%-*}" | tr 'a-z' 'A-Z')
  var=${prefix}_$(echo "${step#*-}" | tr 'a-z-' 'A-Z_'); [ "${step#*-}" = "$step" ] && var=${prefix}_FLAGS
  echo "flags: ${!var:-}"
  local mins=$(awk "BEGIN{print ($limit - 45) / 60}") cmd
  [ -n "${DETACH_MINUTES:-}" ] && mins=$DETACH_MINUTES
  # TRAIN_TOTAL_MINUTES: the run's wall-clock over all its processes (train.py --max-total-minutes)
  local total=(); [ -n "${TRAIN_TOTAL_MINUTES:-}" ] && total=(--max-total-minutes "$TRAIN_TOTAL_MINUTES")
  if [ -n "${DETACH_MINUTES:-}" ] && detach_known "$step"; then
    :  # a detached run of this step is training (or has ended): no other is started or resumed
  elif [ -n "$(saved_state "$RUNS/$step")" ] || [ -n "$(saved_state "runs/gpu/$step")" ]; then
    if [ -z "$(saved_state "$RUNS/$step")" ]; then
      # (a device copy without a saved state is moved aside, never deleted)
      mkdir -p $RUNS && move_aside "$RUNS/$step" && cp -r "runs/gpu/$step" "$RUNS/$step"
    fi
    cmd=(python3 train.py --resume $RUNS/$step --quiet --max-minutes $mins ${total[@]+"${total[@]}"} ${RESUME_FLAGS:-})
  else
    # a dir without any checkpoint (a run cut off before its first save) is moved aside, not
    # reused: train.py refuses to start a fresh run in a directory that holds one
    move_aside "$RUNS/$step"
    cmd=(python3 train.py --env $env --algo $algo --preset default --quiet \
      --max-minutes $mins ${total[@]+"${total[@]}"} --run-dir $RUNS/$step ${!var:-})
  fi
  if [ -n "${DETACH_MINUTES:-}" ]; then
    if [ -n "${cmd+x}" ]; then  # its own cap: the run's budget and two minutes for the last save
      detached "$step" "$limit" timeout -k 60 "$(awk "BEGIN{print int($DETACH_MINUTES * 60 + 120)}")" "${cmd[@]}"
    else
      detached "$step" "$limit"
    fi
  else
    timeout -k 60 "$limit" "${cmd[@]}"
  fi
  local rc=$?
  if [ -n "${JAX_CACHE:-}" ]; then  # which chunk programs the cache holds: a new name = a miss
    echo "compilation cache after $step: $(ls "$JAX_COMPILATION_CACHE_DIR" | grep -o '^jit_run_chunk-[0-9a-f]\{12\}' | tr '\n' ' ')"
  fi
  local from=$RUNS/$step
  if [ $rc -eq 3 ] && [ -n "${DETACH_MINUTES:-}" ]; then  # still training: a consistent copy
    from=/tmp/snapshots/$step; snapshot_run "$RUNS/$step" "$from"
  fi
  copy_run "$step" "$from"
  resumable_run "$step" "$from"
  return $rc
}
# EVAL_RUN: a run directory to evaluate (e.g. one brought back by an earlier call and carried)
EVAL_RUN=${EVAL_RUN:-$RUNS/ppo}
for item in "$@"; do
  step=${item%%:*}; limit=${item#*:}; [ "$limit" = "$item" ] && limit=300
  if [ "$limit" = rest ]; then
    limit=$(( ${CALL_SECONDS:-585} - ($(date +%s) - CALL_START) ))
    if [ "$limit" -lt 30 ]; then echo "=== $step skipped: ${limit}s of the call left"; continue; fi
  fi
  echo "=== $step (limit ${limit}s) $(date +%T)"
  case $step in
    throughput)
      timeout "$limit" python3 benchmarks/env_throughput.py --env walker-walk --worlds 1024,4096,8192 \
        --physics fast4 --out "$OUT/env_throughput.json"
      timeout "$limit" python3 benchmarks/env_throughput.py --env walker-walk --worlds 8192 \
        --physics fast,reference --out "$OUT/env_throughput_reference.json" ;;
    throughput-stale)
      timeout "$limit" python3 benchmarks/env_throughput.py --env walker-walk --worlds 8192 \
        --physics fast4 --stale-observations --out "$OUT/env_throughput_stale.json" ;;
    throughput-bare)  # the env against the physics alone (mjx.step x 10), same model
      timeout "$limit" python3 benchmarks/env_throughput.py --env walker-walk --worlds ${WORLDS:-8192} \
        --physics fast4 --bare --out "$OUT/env_throughput_bare.json" ;;
    throughput-contacts)  # Playground's contact limit (fast4: 4 of 14 floor contacts) vs fast
      timeout "$limit" python3 benchmarks/env_throughput.py --env walker-walk --worlds ${WORLDS:-1024,4096,8192} \
        --physics fast4 --out "$OUT/env_throughput_fast4.json"
      timeout "$limit" python3 benchmarks/env_throughput.py --env walker-walk --worlds 8192 \
        --physics fast --out "$OUT/env_throughput_fast.json" ;;
    encoder)
      # the full-iteration timing uses the fast PPO settings of the ppo-fast runs
      timeout "$limit" python3 benchmarks/encoder_bench.py --batch 4096 --ppo-envs 8192 --ppo-reps 3 \
        --ppo-set unroll_length=20 --ppo-set rollouts_per_iteration=2 --ppo-set num_minibatches=16 \
        --ppo-set update_epochs=4 --out "$OUT/encoder.json" ;;
    ppo|ppo-*)  # every train step also leaves $FINAL/STEP-run.tgz to resume from (resumable_run)
      train_step "$step" "$limit" walker-walk ppo ;;
    cassie-throughput)  # before cassie-*, which would otherwise take it for a training run
      timeout "$limit" python3 benchmarks/cassie_throughput.py --worlds ${CASSIE_WORLDS:-1024 4096 8192} --steps 200 --out "$OUT/cassie_throughput.json" ;;
    cassie|cassie-*)
      train_step "$step" "$limit" cassie ppo ;;
    tdmpc2|tdmpc2-*)
      # a full TD-MPC2 walker run through the training driver (runs/<step>); the curve benchmark
      # with updates/s and memory is benchmarks/tdmpc2_walker.py (step tdmpc2-bench)
      if [ "$step" = tdmpc2-bench ] || [ "${step#tdmpc2-bench-}" != "$step" ]; then
        # flags from $TDMPC2_BENCH (tdmpc2-bench-run: $TDMPC2_BENCH_RUN, and so on); checkpoints
        # in $RUNS/STEP: the same step on a still-warm machine resumes there
        var=$(echo "$step" | tr 'a-z-' 'A-Z_'); out=tdmpc2_walker.json
        [ "$step" = tdmpc2-bench ] || out=$step.json
        if [ -z "${DETACH_MINUTES:-}" ]; then
          timeout "$limit" python3 benchmarks/tdmpc2_walker.py ${!var:-} --ckpt-dir $RUNS/$step \
            --max-seconds $(( limit - 40 )) --out "$OUT/$out"
        else  # (a known detached run of the step is waited on, not started again)
          detached "$step" "$limit" timeout -k 60 "$(awk "BEGIN{print int($DETACH_MINUTES * 60 + 60)}")" \
            python3 benchmarks/tdmpc2_walker.py ${!var:-} --ckpt-dir $RUNS/$step \
            --max-seconds "$(awk "BEGIN{print int($DETACH_MINUTES * 60 - 40)}")" --out "$RUNS/$out"
        fi
        rc=$?; [ -n "${DETACH_MINUTES:-}" ] && [ -f "$RUNS/$out" ] && cp "$RUNS/$out" "$OUT/$out"; (exit $rc)
      else
        train_step "$step" "$limit" walker-walk tdmpc2
      fi ;;
    tables)
      # TABLE_ENTRIES: ';'-separated LABEL=RUN_DIR[,impute=..][,data=..] (run dirs of this call
      # are under /tmp/runs/STEP)
      IFS=';' read -ra ents <<< "${TABLE_ENTRIES:-RME=$RUNS/ppo}"; args=()
      for e in "${ents[@]}"; do args+=(--entry "$e"); done
      timeout "$limit" python3 benchmarks/failure_tables.py --out "$OUT/tables" "${args[@]}" ;;
    brax)
      timeout "$limit" python3 benchmarks/brax_ppo_walker.py --steps ${BRAX_STEPS:-60000000} --evals 20 \
        ${BRAX_FLAGS:-} --out "$OUT/brax_ppo.json" ;;
    fidelity)
      timeout "$limit" python3 benchmarks/solver_fidelity.py --episodes ${FIDELITY_EPISODES:-1024} --presets ${FIDELITY_PRESETS:-reference,fast,fast4} \
        $( [ -d $EVAL_RUN ] && echo --run $EVAL_RUN ) --out "$OUT/solver_fidelity.json" ;;
    sweep)
      timeout "$limit" python3 benchmarks/sweep_speed.py --env walker-walk \
        $( [ -d $EVAL_RUN ] && echo --run $EVAL_RUN ) --out "$OUT/sweep_speed.json" ;;
    eval)
      timeout "$limit" python3 eval.py --run $EVAL_RUN --fail "none;each" --out-dir "$OUT/eval" ;;
    *) echo "unknown step $step" ;;
  esac
  echo "=== $step rc=$? $(date +%T)"
  pack
done
