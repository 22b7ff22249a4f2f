"""RME vs MLP encoders: forward+backward time at a fixed batch, and the overhead of RME on a
full PPO training iteration (env stepping, acting and SGD) on the walker.

  python benchmarks/encoder_bench.py --batch 4096 --ppo-envs 2048 --out results.json
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from benchmarks.common import device_info, table, write  # noqa: E402
from rme_jax import masks, ppo  # noqa: E402
from rme_jax.encoder import EncoderConfig, make_encoder, param_count  # noqa: E402

ENCODERS = {
    "rme (paper: d512, 16 heads)": EncoderConfig(kind="rme"),
    "mlp-sd (paper width 512)": EncoderConfig(kind="mlp-sd"),
    "rme (PPO default: d128, 4 heads)": ppo.Config().encoder,
    "mlp (PPO width 128)": dataclasses.replace(ppo.Config().encoder, kind="mlp"),
}


def median_time(fn, *args, reps: int) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def encoder_rows(batch: int, reps: int) -> list[dict]:
    layout = envs.layout("walker-walk")
    obs = jax.random.normal(jax.random.PRNGKey(0), (batch, layout.obs_size))
    mask = masks.sample_training_masks(jax.random.PRNGKey(1), layout, 0.5, batch)
    rows = []
    for name, cfg in ENCODERS.items():
        enc = make_encoder(layout, cfg)
        params = enc.init(jax.random.PRNGKey(2), obs[:1], mask[:1])
        loss = lambda p: jnp.mean(enc.apply(p, obs, mask) ** 2)
        fwd = jax.jit(lambda p: enc.apply(p, obs, mask))
        fwd_bwd = jax.jit(jax.value_and_grad(loss))
        rows.append({"encoder": name, "params": param_count(params),
                     "fwd_ms": 1e3 * median_time(fwd, params, reps=reps),
                     "fwd_bwd_ms": 1e3 * median_time(fwd_bwd, params, reps=reps)})
    return rows


def ppo_rows(num_envs: int, reps: int, overrides: dict, on_row=None) -> list[dict]:
    env = envs.make("walker-walk")
    rows = []
    for kind in ("mlp", "rme"):
        cfg = ppo.preset("walker-walk")
        cfg = dataclasses.replace(cfg, num_envs=num_envs, **overrides,
                                  encoder=dataclasses.replace(cfg.encoder, kind=kind))
        trainer = ppo.make_train(cfg, env)
        state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
        step = jax.jit(lambda s: trainer.run_chunk(s, 1))
        t = time.perf_counter()
        state, _ = jax.block_until_ready(step(state))
        compile_s = time.perf_counter() - t
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            state, _ = jax.block_until_ready(step(state))
            times.append(time.perf_counter() - t)
        it = float(np.median(times))
        rows.append({"encoder": kind, "num_envs": num_envs, "iteration_s": it, "compile_s": compile_s,
                     "env_steps_per_s": cfg.env_steps_per_iteration / it, **overrides})
        if on_row:
            on_row(rows)
    base = rows[0]["iteration_s"]
    for r in rows:
        r["overhead_vs_mlp"] = r["iteration_s"] / base - 1.0
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--ppo-envs", type=int, default=2048, help="0 skips the PPO iteration timing")
    p.add_argument("--ppo-reps", type=int, default=3)
    p.add_argument("--ppo-set", action="append", default=[], metavar="FIELD=INT",
                   help="override an integer PPO config field of the timed iteration (repeatable)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    enc = encoder_rows(args.batch, args.reps)
    print(table(enc, ["encoder", "params", "fwd_ms", "fwd_bwd_ms"]), flush=True)
    info = device_info()
    write(args.out, {"info": info, "batch": args.batch, "encoders": enc, "ppo_iteration": []})
    overrides = {k: int(v) for k, v in (item.split("=", 1) for item in args.ppo_set)}
    partial = lambda rows: write(args.out, {"info": info, "batch": args.batch,  # noqa: E731
                                            "encoders": enc, "ppo_iteration": rows})
    full = ppo_rows(args.ppo_envs, args.ppo_reps, overrides, partial) if args.ppo_envs else []
    if full:
        print(table(full, ["encoder", "num_envs", "iteration_s", "env_steps_per_s", "overhead_vs_mlp", "compile_s"]))
    write(args.out, {"info": info, "batch": args.batch, "encoders": enc, "ppo_iteration": full})
    print(f"{info['device']} ({info['platform']}, jax {info['jax']}), batch {args.batch}")


if __name__ == "__main__":
    main()
