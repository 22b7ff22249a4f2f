"""Helpers shared by the benchmark scripts: device description, timing, peak memory, output."""

from __future__ import annotations

import json
import os
import time

import jax

from rme_jax import runlog


def device_info() -> dict:
    """device, platform, CPU model and library versions: rme_jax.runlog.machine_info, which the
    evaluations record too."""
    return runlog.machine_info()


def peak_bytes() -> int | None:
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def timed(fn, *args):
    """(result, seconds) with the device synchronised."""
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t


def write(path: str | None, data: dict) -> None:
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path + ".tmp", "w") as f:  # renamed into place: a cut-off run leaves no half file
            json.dump(data, f, indent=2)
        os.replace(path + ".tmp", path)


def table(rows: list[dict], cols: list[str]) -> str:
    widths = [max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in cols]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, widths))]
    for r in rows:
        lines.append("  ".join(_fmt(r.get(c)).ljust(w) for c, w in zip(cols, widths)))
    return "\n".join(lines)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:,.1f}" if abs(v) >= 100 else f"{v:.4g}"
    if isinstance(v, int):
        return f"{v:,}"
    return str(v)
