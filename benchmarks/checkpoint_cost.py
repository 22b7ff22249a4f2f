"""What one checkpoint save costs, measured on a run's own training state.

    python benchmarks/checkpoint_cost.py --run runs/RUN [--repeats 5] [--out FILE.json]

Restores the run's latest full checkpoint, then saves it ``--repeats`` times into a scratch
directory the way a training chunk does (the full state, the agent export and, for trainers
with transient state, the portable export: ``driver._Stores.save``) and reports the seconds per
save and the bytes written. ``driver.run`` saves after every ``checkpoint_every`` chunks; set
against the run's logged ``time/chunk_s`` this says what fraction of a run's wall-clock goes to
checkpointing (TD-MPC2 keeps its replay in the state).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from rme_jax import driver  # noqa: E402


def _dir_bytes(path: str) -> int:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)


def measure(run_dir: str, repeats: int = 5) -> dict:
    spec = driver.load_spec(run_dir)
    _, trainer = driver.build(spec)
    transient = tuple(getattr(trainer, "transient_fields", ()))
    keys = jax.random.split(jax.random.PRNGKey(spec.seed), spec.num_seeds)
    like = jax.eval_shape(jax.vmap(trainer.init), keys)
    source = driver._Stores.open(run_dir, transient)
    if source.ckpt.latest_step() is None:
        raise SystemExit(f"{run_dir}: no full checkpoint to measure (checkpoints/ is empty)")
    state, meta = source.ckpt.restore(like)
    agent_params = jax.jit(jax.vmap(trainer.agent_params))
    scratch = tempfile.mkdtemp(prefix="ckpt_cost_", dir=os.path.dirname(os.path.abspath(run_dir)))
    try:
        stores = driver._Stores.open(scratch, transient)
        seconds = []
        for i in range(repeats):
            t = time.time()
            stores.save(i + 1, state, agent_params(state), dict(meta, iteration=i + 1))
            seconds.append(time.time() - t)
        written = _dir_bytes(os.path.join(scratch, "checkpoints")) / len(stores.ckpt.steps())
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    rows = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))]
    chunk_s = [r["time/chunk_s"] for r in rows if "time/chunk_s" in r]
    return {"run": run_dir, "env": spec.env, "algo": spec.algo,
            "checkpoint_every": spec.checkpoint_every,
            "chunk_iterations": spec.algo_config.chunk_iterations,
            "save_s": seconds, "save_s_median": float(np.median(seconds)),
            "full_checkpoint_bytes": int(written),
            "state_bytes": int(sum(np.asarray(x).nbytes for x in jax.tree.leaves(state))),
            "logged_chunk_s_median": float(np.median(chunk_s)) if chunk_s else None,
            "machine": {"device": str(jax.devices()[0]), "jax": jax.__version__}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    out = measure(args.run, args.repeats)
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
