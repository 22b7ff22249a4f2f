#!/usr/bin/env python
"""The paper's failure tables and figures from trained runs: Figure 3 (left), Table 1, Figure 8.

Each ``--entry`` is one method on one task: ``LABEL=RUN_DIR`` plus optional ``,key=value``
options: ``impute=ARCH:H`` (the learned-imputation baseline on that run's policy, e.g.
``impute=mlp:10``, ``impute=lstm:10``), ``lr=1e-4`` (that imputer's learning-rate candidates,
``/``-separated, instead of the paper's 1e-5/5e-5/1e-4), ``data=RUN_DIR`` (whose policy collects the imputer's
data; the paper uses the RME run's), ``policy_seed=all`` (pool every trained seed), ``best=1``
(the run's best-evaluated policy, ``RUN_DIR/best``, instead of its latest). Imputers are
trained once and cached in the run directory (``imputer_<arch>-h<H>[-data-<data run>]/``).

  python benchmarks/failure_tables.py --out $OUT/tables \\
      --entry "RME=runs/walker-walk-ppo-rme-A" \\
      --entry "Zero imputation=runs/walker-walk-ppo-mlp-B" \\
      --entry "Learned imputation=runs/walker-walk-ppo-mlp-B,impute=mlp:10,data=runs/walker-walk-ppo-rme-A"

Writes to --out: failure_tables.md (every table), failure_tables.json, fig3_<env>.png (per
method: min / max circles, mean square, no failure cross), fig8_<env>.png (imputation error
versus steps after the failure, per imputation entry and sensor), and entries/ (each entry's
result, saved as soon as it is done: a call cut off midway keeps what it finished, and the same
call with ``--resume`` reuses those and computes the rest). Cassie entries also get the
commandability table (Table 1: none, each encoder, both shins, all four).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from rme_jax import evaluation  # noqa: E402
from rme_jax import failure_eval as fe  # noqa: E402
from rme_jax import imputation as imp  # noqa: E402
from rme_jax.runlog import write_json_atomic  # noqa: E402

TABLE1_EXTRA = ("left_shin,right_shin", "all")  # Table 1 rows beyond none and each encoder
ENTRIES_DIR = "entries"  # one saved result per evaluated entry, under --out


def parse_entry(text: str) -> dict:
    head, *opts = text.split(",")
    label, path = head.split("=", 1) if "=" in head else (None, head)
    entry = {"label": label, "run": path.strip(), "impute": None, "data": None, "policy_seed": 0,
             "best": False, "lr": None}
    for opt in opts:
        key, _, value = opt.partition("=")
        key, value = key.strip(), value.strip()
        if key == "impute":
            entry["impute"] = value  # ARCH:H, checked by imputation.parse_imputer
            imp.parse_imputer(value)
        elif key == "data":
            entry["data"] = value
        elif key == "lr":
            try:
                entry["lr"] = tuple(float(v) for v in value.split("/"))
            except ValueError:
                raise SystemExit(f"lr takes learning rates separated by '/', not {value!r}, "
                                 f"in {text!r}") from None
        elif key == "policy_seed":
            entry["policy_seed"] = None if value == "all" else int(value)
        elif key == "best":
            if value not in ("0", "1"):
                raise SystemExit(f"best takes 0 or 1, not {value!r}, in {text!r}")
            entry["best"] = value == "1"
        else:
            raise SystemExit(f"unknown entry option {key!r} in {text!r}; valid: impute, data, lr, "
                             f"policy_seed, best (a label may not contain ',')")
    if entry["lr"] is not None and entry["impute"] is None:
        raise SystemExit(f"lr applies to a learned imputer: give impute=ARCH:H too, in {text!r}")
    return entry


def check_entry(entry: dict) -> None:
    """What can be checked before any evaluation starts, so that a bad last entry does not
    cost the evaluations before it: the run (and imputation data run) directories exist, and
    the run has a best export where ``best=1`` asks for it."""
    from rme_jax import driver

    for key in ("run", "data"):
        if entry[key] is not None:
            try:
                driver.load_spec(entry[key])  # the loader's own check of a run directory
            except FileNotFoundError as e:
                # "A H=50=RUN" splits at its first '=': the label's '=' took part of it as the run
                hint = (" (the entry splits at its first '=': a label may not contain '=')"
                        if key == "run" and "=" in entry[key] else "")
                raise SystemExit(f"entry {entry['label'] or entry['run']!r}: {key} {e}{hint}") from None
    best_dir = os.path.join(entry["run"], driver.BEST_DIR)
    if entry["best"] and not (os.path.isdir(best_dir) and os.listdir(best_dir)):
        raise SystemExit(f"entry {entry['label'] or entry['run']!r}: {entry['run']!r} has no best "
                         f"export ({best_dir}); drop best=1 to use its latest checkpoint")


def entry_key(entry: dict, args) -> dict:
    """What an entry's result depends on: the entry, the checkpoints it reads, the settings."""
    fields = ("label", "run", "impute", "data", "policy_seed", "best")
    # lr only when given: the keys of results saved before the option existed stay valid
    fields += ("lr",) if entry.get("lr") is not None else ()
    return {"entry": {k: entry[k] for k in fields},
            # the steps fe.load_run will restore, read without building the runs
            "run_step": fe.checkpoint_step(entry["run"], best=entry["best"]),
            "data_step": fe.checkpoint_step(entry["data"]) if entry["data"] else None,
            **{k: getattr(args, k) for k in ("episodes", "seeds", "seed", "episode_length",
                                             "imputer_epochs", "imputer_episodes")}}


def saved_entry_path(out: str, key: dict) -> str:
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return os.path.join(out, ENTRIES_DIR, f"{digest}.json")


def evaluate_or_reuse(entry: dict, args, log=print) -> dict:
    """Each entry's result is saved as soon as it is computed (``OUT/entries/``), so a table cut
    off midway keeps the entries it finished; ``--resume`` reuses a saved result whose key (the
    entry, its checkpoint steps, the settings) is the same, and recomputes any other."""
    key = entry_key(entry, args)
    path = saved_entry_path(args.out, key)
    if args.resume and os.path.isfile(path):
        try:
            with open(path) as f:
                saved = json.load(f)
        except (OSError, ValueError) as e:  # unreadable: computed again and rewritten
            log(f"{path}: not reused ({e})")
            saved = {}
        if saved.get("key") == key:
            log(f"{saved['result']['label']}: reused {path}")
            return saved["result"]
    result = json.loads(json.dumps(evaluate_entry(entry, args, log), default=_np))
    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_json_atomic(path, {"key": key, "result": result})
    return result


def evaluate_entry(entry: dict, args, log=print) -> dict:
    run = fe.load_run(entry["run"], best=entry["best"])
    layout = run.env.layout
    spec = "none;each" + (";" + ";".join(TABLE1_EXTRA) if run.spec.env == "cassie" else "")
    failures = fe.parse_failures(layout, spec)
    settings = fe.EvalSettings(episodes=args.episodes, seeds=args.seeds, seed=args.seed,
                               episode_length=args.episode_length, policy_seed=entry["policy_seed"])
    agent = wrap = imputer = params = None
    label = entry["label"] or run.label
    if entry["impute"]:
        lrs = {"learning_rates": entry["lr"]} if entry.get("lr") is not None else {}
        cfg = imp.parse_imputer(entry["impute"], epochs=args.imputer_epochs, **lrs)
        data_run = fe.load_run(entry["data"], env=run.spec.env) if entry["data"] else None
        imputer, params, _ = fe.learned_imputer(run, cfg, None, data_run, args.imputer_episodes,
                                                args.seed, log=log)
        agent = imp.ImputingAgent(run.agent, imputer)
        wrap = lambda p: {"policy": p, "imputer": params}  # noqa: E731
        label = entry["label"] or f"{run.label} + learned imputation ({cfg.name})"
    log(f"{label}: {run.run_dir} ({run.spec.env}), {len(failures)} failures")
    result = fe.evaluate_failures(run, failures, settings, agent, wrap)
    out = {"label": label, "run": run.run_dir, "env": run.spec.env, "checkpoint_step": run.step,
           "checkpoint": "best" if entry["best"] else "latest",
           "rows": result["rows"], "summary": result["summary"], "timing": result["timing"],
           "machine": result["machine"]}
    if run.spec.env == "cassie":
        out["commandability"], out["commandability_note"] = fe.commandability(
            run, failures, settings, agent, wrap)
    if imputer is not None or isinstance(run.agent, imp.ImputingAgent):  # post hoc, or in the loop
        singles = [(n, m) for n, m in failures if n in layout.droppable_names]
        out["imputation_curves"] = fe.imputation_curves(run, imputer, params, singles, settings)
    return out


# --- tables and figures ------------------------------------------------------------------------
def figure3_table(results: list[dict]) -> str:
    rows = []
    for r in results:
        s = r["summary"]
        rows.append({"method": r["label"], "none": s.get("no_failure"),
                     "min": f"{s['min']:.1f} ({s['min_sensor']})", "max": f"{s['max']:.1f} ({s['max_sensor']})",
                     "mean": s["mean"], "retention": f"{s['retention']:.1%}" if "retention" in s else None})
    return evaluation.markdown_table(rows, ["method", "none", "min", "max", "mean", "retention"],
                                     ["method", "no failure", "min (sensor)", "max (sensor)",
                                      "mean", "mean / no failure"])


def table1(results: list[dict]) -> str:
    """Rows: failures; columns: forward and turn time per method."""
    cassie = [r for r in results if r.get("commandability")]
    names = list(next(iter(cassie[0]["commandability"].values())))
    cols, heads, rows = ["failure"], ["sensor failed"], []
    for r in cassie:
        for test in r["commandability"]:
            cols.append(f"{r['label']}/{test}")
            heads.append(f"{r['label']}: {test} (s)")
    for n in names:
        row = {"failure": n}
        for r in cassie:
            for test, per in r["commandability"].items():
                c = per[n]
                row[f"{r['label']}/{test}"] = ("✗" if c["time_mean"] is None else
                                               f"{c['time_mean']:.2f} ± {c['time_std']:.2f}"
                                               + (f" ({c['success_rate']:.0%})" if c["success_rate"] < 1 else ""))
        rows.append(row)
    return evaluation.markdown_table(rows, cols, heads)


def plot_figure3(results: list[dict], path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 0.6 * len(results) + 1.5))
    for i, r in enumerate(results):
        s = r["summary"]
        ax.plot([s["min"], s["max"]], [i, i], color="tab:blue", lw=1.5)
        ax.plot([s["min"], s["max"]], [i, i], "o", color="tab:blue")
        ax.plot([s["mean"]], [i], "s", color="tab:orange", ms=8)
        if "no_failure" in s:
            ax.plot([s["no_failure"]], [i], "x", color="k")
        ax.annotate(s["min_sensor"], (s["min"], i), textcoords="offset points", xytext=(0, 6), fontsize=7, ha="center")
        ax.annotate(s["max_sensor"], (s["max"], i), textcoords="offset points", xytext=(0, 6), fontsize=7, ha="center")
    ax.set_yticks(range(len(results)), [r["label"] for r in results])
    ax.set_xlabel("episode return under a single-sensor failure (■ mean, ● min / max, × no failure)")
    ax.set_title(title)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--entry", action="append", required=True, help="LABEL=RUN_DIR[,impute=ARCH:H][,data=RUN_DIR][,policy_seed=N|all][,best=1]")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episode-length", type=int, default=None)
    p.add_argument("--imputer-epochs", type=int, default=200)
    p.add_argument("--imputer-episodes", type=int, default=200)
    p.add_argument("--resume", action="store_true",
                   help="reuse the results an earlier call with this --out saved for identical "
                        "entries (same run, checkpoint step and settings); compute the rest")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    log = lambda m: print(m, file=sys.stderr)  # noqa: E731
    entries = [parse_entry(e) for e in args.entry]  # every entry checked before the first runs
    for entry in entries:
        check_entry(entry)
    results = [evaluate_or_reuse(entry, args, log) for entry in entries]

    md = ["# Failure tables", "",
          f"{args.episodes} episodes x {args.seeds} evaluation seeds per failure; failures last the "
          "whole episode; dead sensors (zeros, mask tells the policy).", ""]
    for env in dict.fromkeys(r["env"] for r in results):
        group = [r for r in results if r["env"] == env]
        md += [f"## Figure 3 (left): {env}, single-sensor failures", "", figure3_table(group), "",
               f"![fig3](fig3_{env}.png)", ""]
        plot_figure3(group, os.path.join(args.out, f"fig3_{env}.png"), env)
        curves = {f"{r['label']}: {n}": c["mse"] for r in group
                  for n, c in (r.get("imputation_curves") or {}).items()}
        if curves:
            imp.plot_error_curves(curves, os.path.join(args.out, f"fig8_{env}.png"), f"{env}: imputation error")
            md += [f"## Figure 8: {env}, imputation error after a failure", "", f"![fig8](fig8_{env}.png)", ""]
    if any(r.get("commandability") for r in results):
        md += ["## Table 1: Cassie commandability (s; ✗: no successful trial)", "", table1(results), ""]
    for r in results:
        if r.get("commandability_note") not in (None, "ok"):
            md.append(f"- {r['label']}: {r['commandability_note']}")
    md += ["## Per-failure returns", ""]
    for r in results:
        md += [f"### {r['label']} ({r['env']}, {r['run']}, {r.get('checkpoint', 'latest')} step "
               f"{r['checkpoint_step']})", "",
               evaluation.markdown_table(r["rows"], fe.ROW_COLS, fe.ROW_HEADERS), ""]
    with open(os.path.join(args.out, "failure_tables.md"), "w") as f:
        f.write("\n".join(md) + "\n")
    write_json_atomic(os.path.join(args.out, "failure_tables.json"), json.loads(json.dumps(results, default=_np)))
    print("\n".join(md))
    return 0


def _np(x):
    if isinstance(x, (np.generic,)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))


if __name__ == "__main__":
    sys.exit(main())
