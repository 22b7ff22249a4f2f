"""Run directories: resolved config, metrics (JSONL, CSV, TensorBoard) and a learning-curve PNG.

Layout of a run directory::

    runs/<env>-<algo>-<encoder>-<time>/
        config.json        everything needed to rebuild the trainer (env, algo, configs, seeds)
        metrics.jsonl      one row per iteration (mean over seeds), eval rows carry 'eval/...'
        metrics.csv        the same rows as CSV (rewritten after every chunk)
        events.out.tfevents.*  TensorBoard
        curve.png          eval return vs env steps and vs wall-clock seconds
        checkpoints/<step>/    orbax checkpoints (see rme_jax.checkpoint)
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import time
from typing import Any

RUNS_DIR = "runs"


def new_run_dir(env: str, algo: str, encoder: str, root: str = RUNS_DIR) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = os.path.join(root, f"{env}-{algo}-{encoder}-{stamp}")
    n = 1
    while os.path.exists(path):
        path = os.path.join(root, f"{env}-{algo}-{encoder}-{stamp}-{n}")
        n += 1
    os.makedirs(path)
    return path


class RunLogError(RuntimeError):
    """A metrics log that cannot be read safely (a damaged line inside it)."""


def _read_rows(path: str) -> tuple[list[dict[str, Any]], str | None]:
    """The rows of a metrics JSONL. A last line cut off mid-write (a killed process) is kept in
    ``<path>.torn`` (the caller rewrites the log without it); a damaged line before the end is
    an error (rows after it would be misread). -> (rows, path of the torn line or None)."""
    with open(path) as f:
        lines = [line for line in f.read().split("\n") if line.strip()]
    rows = []
    for i, line in enumerate(lines):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            if i < len(lines) - 1:
                raise RunLogError(f"{path}: line {i + 1} of {len(lines)} is damaged ({e}); "
                                  f"repair or remove it to continue this run") from e
            torn = path + ".torn"
            with open(torn, "a") as t:
                t.write(line + "\n")
            return rows, torn
    return rows, None


def machine_info() -> dict[str, Any]:
    """What a result was computed on. The same policy, keys and code give other returns on another
    CPU model or library version: XLA's code differs and the walker's closed loop amplifies the
    rounding (benchmarks/RESULTS.md, "The same policy on another CPU")."""
    import importlib.metadata as md

    import jax

    d = jax.devices()[0]
    info: dict[str, Any] = {"platform": d.platform, "device": getattr(d, "device_kind", str(d)),
                            "cpu": _cpu_model(), "python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "brax"):
        try:
            info[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            info[pkg] = None
    return info


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def latest_run_dir(root: str = RUNS_DIR) -> str:
    if not os.path.isdir(root):
        raise FileNotFoundError(f"no runs directory {root!r}; train first (python train.py)")
    runs = [os.path.join(root, d) for d in os.listdir(root)
            if os.path.isfile(os.path.join(root, d, "config.json"))]
    if not runs:
        raise FileNotFoundError(f"no run in {root!r}; train first (python train.py)")
    return max(runs, key=lambda p: os.path.getmtime(os.path.join(p, "config.json")))


def write_json_atomic(path: str, data: Any) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, sort_keys=True)
    os.replace(tmp, path)


def read_json(path: str) -> Any:
    with open(path) as f:
        return json.load(f)


class MetricsLog:
    """Appends metric rows to JSONL / TensorBoard and keeps CSV and PNG views current."""

    def __init__(self, run_dir: str, tensorboard: bool = True):
        self.run_dir = run_dir
        self.jsonl = os.path.join(run_dir, "metrics.jsonl")
        self.rows: list[dict[str, Any]] = []
        self.torn: str | None = None  # where a cut-off last line was kept, if there was one
        if os.path.exists(self.jsonl):
            self.rows, self.torn = _read_rows(self.jsonl)
            if self.torn:
                self._rewrite()
        self._tb = None
        # the TensorBoard files of earlier sessions of this run (a resume adds its own file)
        self.earlier_events = sorted(f for f in (os.listdir(run_dir) if os.path.isdir(run_dir) else ())
                                     if f.startswith("events.out.tfevents"))
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter

                self._tb = SummaryWriter(run_dir)
            except ImportError:  # optional: the run still logs JSONL/CSV
                self._tb = None

    def truncate_after(self, iteration: int) -> None:
        """Drop rows past ``iteration`` (rows logged after the checkpoint a resume starts from)."""
        keep = [r for r in self.rows if r["iteration"] <= iteration]
        if len(keep) != len(self.rows):
            self.rows = keep
            self._rewrite()

    def restart_tensorboard(self, dest: str) -> None:
        """A resume that drops rows (see ``truncate_after``) would leave their TensorBoard points
        in the earlier event files, where they overlap the new ones. Move those files to ``dest``
        (nothing is deleted) and write the kept rows again into this session's file."""
        for f in self.earlier_events:
            os.replace(os.path.join(self.run_dir, f), os.path.join(dest, f))
        self.earlier_events = []
        if self._tb is not None:
            self._add_scalars(self.rows)

    def _add_scalars(self, rows: list[dict[str, Any]]) -> None:
        for r in rows:
            for k, v in r.items():
                if k not in ("iteration", "env_steps") and _is_number(v):
                    self._tb.add_scalar(k, v, r["env_steps"])
        self._tb.flush()

    def _rewrite(self) -> None:
        """Write all rows to the JSONL atomically (a crash leaves the old file)."""
        with open(self.jsonl + ".tmp", "w") as f:
            for r in self.rows:
                f.write(json.dumps(r) + "\n")
        os.replace(self.jsonl + ".tmp", self.jsonl)

    def append(self, rows: list[dict[str, Any]]) -> None:
        with open(self.jsonl, "a") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
        self.rows.extend(rows)
        if self._tb is not None:
            self._add_scalars(rows)

    def update_last(self, fields: dict[str, Any]) -> None:
        """Merge ``fields`` into the last row (e.g. a final evaluation) and rewrite the JSONL."""
        if not self.rows:
            raise ValueError("no row to update")
        self.rows[-1] = {**self.rows[-1], **fields}
        self._rewrite()
        if self._tb is not None:
            for k, v in fields.items():
                if _is_number(v):
                    self._tb.add_scalar(k, v, self.rows[-1]["env_steps"])
            self._tb.flush()

    def refresh_views(self, title: str = "") -> None:
        keys = sorted({k for r in self.rows for k in r})
        with open(os.path.join(self.run_dir, "metrics.csv"), "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(self.rows)
        plot_curve(self.rows, os.path.join(self.run_dir, "curve.png"), title)

    def close(self):
        if self._tb is not None:
            self._tb.close()


def plot_curve(rows, path: str, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ev = [r for r in rows if "eval/return" in r]
    tr = [r for r in rows if "train/episode_return" in r and r.get("train/episodes", 1) > 0]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, x in zip(axes, ("env_steps", "time_s")):
        if tr:
            ax.plot([r[x] for r in tr], [r["train/episode_return"] for r in tr], alpha=0.5,
                    label="train episodes")
        if ev:
            xs = [r[x] for r in ev]
            m = [r["eval/return"] for r in ev]
            s = [r.get("eval/return_std", 0.0) for r in ev]
            ax.plot(xs, m, "o-", label="eval (no failure)")
            ax.fill_between(xs, [a - b for a, b in zip(m, s)], [a + b for a, b in zip(m, s)], alpha=0.2)
        ax.set_xlabel("environment steps" if x == "env_steps" else "wall-clock seconds")
        ax.set_ylabel("episode return")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
