"""Failure-evaluation reports: eval_<tag>.json / .md / .png beside a run (an earlier report of
the same tag is moved to eval_history/, never overwritten), the Markdown tables and the bar plot."""

from __future__ import annotations

import json
import os
import time
from typing import Any

import numpy as np

from rme_jax import evaluation
from rme_jax import imputation as imp
from rme_jax.runlog import write_json_atomic

ROW_COLS = ["failure", "return_mean", "return_std", "seed_std", "fall_rate", "length_mean", "relative"]
ROW_HEADERS = ["failure", "return (mean)", "std (episodes)", "std (seeds)", "fall rate",
               "length", "of no failure"]


def write_report(result: dict[str, Any], out_dir: str, tag: str) -> dict[str, str]:
    """eval_<tag>.json, .md and .png in ``out_dir`` -> {'json', 'md', 'png'} paths."""
    os.makedirs(out_dir, exist_ok=True)
    base = os.path.join(out_dir, f"eval_{tag}")
    paths = {"json": base + ".json", "md": base + ".md", "png": base + ".png"}
    moved = _keep_previous_report(out_dir, f"eval_{tag}")
    data = {k: v for k, v in result.items() if k != "arrays"}
    data["returns"] = np.asarray(result["arrays"]["return"]).tolist()
    write_json_atomic(paths["json"], data)
    def write_md(path):
        with open(path, "w") as f:
            f.write(markdown_report(result))

    _write_atomic(paths["md"], write_md)
    _write_atomic(paths["png"], lambda path: plot_failures(result["rows"], path, result.get("title", "")))
    if result.get("imputation_curves"):
        paths["imputation_png"] = base + "_imputation.png"
        _write_atomic(paths["imputation_png"], lambda path: imp.plot_error_curves(
            {n: c["mse"] for n, c in result["imputation_curves"].items()}, path, result.get("title", "")))
    if moved:
        paths["previous"] = moved
    return paths


REPORT_SUFFIXES = (".json", ".md", ".png", "_imputation.png")


def _keep_previous_report(out_dir: str, name: str) -> str | None:
    """An earlier report of the same tag is moved, whole, to eval_history/<name>-<its time>/
    (never overwritten: its settings may differ). -> that directory, or None."""
    old = [name + s for s in REPORT_SUFFIXES if os.path.exists(os.path.join(out_dir, name + s))]
    if not old:
        return None
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(os.path.getmtime(os.path.join(out_dir, old[0]))))
    dest = os.path.join(out_dir, "eval_history", f"{name}-{stamp}")
    while os.path.exists(dest):
        dest += "+"
    os.makedirs(dest)
    for f in old:
        os.replace(os.path.join(out_dir, f), os.path.join(dest, f))
    return dest


def _write_atomic(path: str, write) -> None:
    """``write(tmp_path)`` then rename onto ``path``: a crash leaves no half-written file."""
    root, ext = os.path.splitext(path)
    tmp = f"{root}.tmp{ext}"  # keeps the extension (matplotlib picks the format from it)
    write(tmp)
    os.replace(tmp, path)


def markdown_report(result: dict[str, Any]) -> str:
    s = result["summary"]
    lines = [f"# Failure evaluation: {result.get('title', '')}", ""]
    for k in ("run", "checkpoint_step", "env_config", "env_overrides", "settings", "impute", "machine"):
        if result.get(k) is not None:
            lines.append(f"- {k}: `{json.dumps(result[k]) if isinstance(result[k], dict) else result[k]}`")
    lines += [f"- note: {n}" for n in result.get("notes", [])]
    t = result["timing"]
    lines += [f"- compile {t['compile_s']:.1f} s, run {t['run_s']:.2f} s", "",
              evaluation.markdown_table(result["rows"], ROW_COLS, ROW_HEADERS), ""]
    if "min" in s:
        lines.append(f"Single failures: min {s['min']:.4g} ({s['min_sensor']}), max {s['max']:.4g} "
                     f"({s['max_sensor']}), mean {s['mean']:.4g}"
                     + (f"; mean / no failure = {s['retention']:.1%}" if "retention" in s else ""))
    if result.get("commandability"):
        lines += ["", "## Commandability (Table 1)", "", commandability_table(result["commandability"])]
    if result.get("commandability_note") not in (None, "ok"):  # why tests were skipped
        lines += ["", f"Commandability: {result['commandability_note']}"]
    return "\n".join(lines) + "\n"


def commandability_table(res: dict[str, Any], label: str = "") -> str:
    """Markdown: failure | <test> (s) ... with mean ± std over successful trials, or ✗ for none."""
    tests = list(res)
    names = list(next(iter(res.values())))
    rows = []
    for n in names:
        row = {"failure": n}
        for test in tests:
            c = res[test][n]
            if c["time_mean"] is None:
                row[test] = "✗" + _why_failed(test, c)
            else:
                row[test] = f"{c['time_mean']:.2f} ± {c['time_std']:.2f}"
                if c["success_rate"] < 1:
                    row[test] += f" ({c['success_rate']:.0%} ok)"
        rows.append(row)
    heads = ["failure"] + [f"{label}{t} (s)" for t in tests]
    return evaluation.markdown_table(rows, ["failure"] + tests, heads)


def _why_failed(test: str, c: dict[str, Any]) -> str:
    """' (fell 100%)', ' (done 100%, drift 0.52 m)' or ' (190 deg in time, drift 0.12 m)': why no
    trial succeeded, from the means over trials (results written before these fields: '')."""
    if c.get("fell_rate"):
        return f" (fell {c['fell_rate']:.0%})"
    if "progress_mean" not in c:
        return ""
    drift = f"drift {c['max_drift_m_mean']:.2f} m"
    if c.get("completed_rate"):
        return f" (done {c['completed_rate']:.0%}, {drift})"
    unit = "m" if test == "forward" else "deg"
    return f" ({c['progress_mean']:.{2 if unit == 'm' else 0}f} {unit} in time, {drift})"


def plot_failures(rows, path: str, title: str = "") -> None:
    """Bar plot of mean return per failure (error bars: std over episodes), fall rates on top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["failure"] for r in rows]
    mean = np.array([r["return_mean"] for r in rows])
    std = np.array([r["return_std"] for r in rows])
    fig, ax = plt.subplots(figsize=(max(5, 0.8 * len(rows) + 2), 4))
    colors = ["tab:gray" if n == "none" else "tab:blue" for n in names]
    ax.bar(np.arange(len(rows)), mean, yerr=std, color=colors, capsize=3)
    if "none" in names:
        ref = mean[names.index("none")]
        ax.axhline(ref, color="k", lw=0.8, ls="--", label="no failure")
        ax.axhline(0.9 * ref, color="tab:red", lw=0.8, ls=":", label="90% of no failure")
        ax.legend(fontsize=8, loc="lower right")
    for i, r in enumerate(rows):
        if r["fall_rate"] > 0:
            ax.annotate(f"{r['fall_rate']:.0%} fell", (i, mean[i] + std[i]), ha="center",
                        va="bottom", fontsize=7)
    ax.set_xticks(np.arange(len(rows)), names, rotation=30, ha="right")
    ax.set_ylabel("episode return")
    ax.set_title(title, fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)

