"""One row per method over several training seeds, from the JSON that failure_tables.py writes.

Each training seed of a method is trained into its own run directory and evaluated by
``failure_tables.py`` (any ``--out``; entries of one method may sit in different files). This
script joins them: for each method, the per-seed figures of Figure 3 (no failure, worst sensor,
single-failure mean, mean / no failure) and their mean and standard deviation across training seeds.

    python benchmarks/seed_table.py --out benchmarks/results/NAME \\
        --method "RME + modality dropout" "runs/cpu/tables/failure_tables.json:RME + modality dropout" \\
                 "runs/cpu/tables-s1/failure_tables.json:RME + modality dropout (seed 1)"

``--method LABEL FILE.json:ENTRY [FILE.json:ENTRY ...]``, repeated per method: ENTRY is the entry's
label in that file, each source one shell word. The sources of a method must share env and
failures (checked) and should share episodes and evaluation seeds (the JSON does not record them:
not checked). A missing file or label is an error. Writes NAME.md and NAME.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from rme_jax import evaluation  # noqa: E402
from rme_jax.runlog import write_json_atomic  # noqa: E402


def parse_method(words: list[str]) -> tuple[str, list[tuple[str, str]]]:
    """``[LABEL, FILE.json:ENTRY, ...]``: one shell word per source, so labels may hold any character."""
    if len(words) < 2 or not words[0].strip():
        raise SystemExit(f"--method {words!r}: expected LABEL FILE.json:ENTRY [FILE.json:ENTRY ...]")
    sources = []
    for word in words[1:]:
        path, sep, entry = word.partition(".json:")
        if not sep or not entry:
            raise SystemExit(f"--method {words[0]!r}: source {word!r} is not FILE.json:ENTRY_LABEL")
        sources.append((path + ".json", entry))
    return words[0].strip(), sources


def load_entry(path: str, entry: str) -> dict:
    if not os.path.isfile(path):
        raise SystemExit(f"{path}: no such file (a failure_tables.py --out directory's failure_tables.json)")
    with open(path) as f:
        results = json.load(f)
    found = [r for r in results if r["label"] == entry]
    if not found:
        raise SystemExit(f"{path}: no entry labelled {entry!r}; it has {[r['label'] for r in results]}")
    if len(found) > 1:
        raise SystemExit(f"{path}: {len(found)} entries are labelled {entry!r}; which seed is meant is unclear")
    return found[0]


def combine(label: str, entries: list[dict]) -> dict:
    """Per-seed Figure-3 figures of one method and their mean / std (ddof 1) over seeds."""
    failures = [sorted(e["summary"]["per_failure"]) for e in entries]
    if any(f != failures[0] for f in failures) or len({e["env"] for e in entries}) != 1:
        raise SystemExit(f"{label}: its seeds were evaluated on different envs or failures")
    per_seed = [{"run": e["run"], "no_failure": e["summary"].get("no_failure"),
                 "min": e["summary"]["min"], "min_sensor": e["summary"]["min_sensor"],
                 "mean": e["summary"]["mean"], "retention": e["summary"].get("retention")}
                for e in entries]
    out = {"label": label, "env": entries[0]["env"], "seeds": len(entries), "per_seed": per_seed}
    for key in ("no_failure", "min", "mean", "retention"):
        vals = [s[key] for s in per_seed]
        if any(v is None for v in vals):
            continue
        out[key] = float(np.mean(vals))
        out[key + "_std"] = float(np.std(vals, ddof=1)) if len(vals) > 1 else None
    out["per_failure"] = {n: float(np.mean([e["summary"]["per_failure"][n] for e in entries]))
                          for n in failures[0]}
    return out


def _fmt(row: dict, key: str, pct: bool = False) -> str:
    if key not in row:
        return "-"
    m, s = row[key], row.get(key + "_std")
    f = (lambda v: f"{v:.1%}") if pct else (lambda v: f"{v:.1f}")
    return f(m) + ("" if s is None else f" ± {f(s)}")


def markdown(rows: list[dict]) -> str:
    table = [{"method": r["label"], "seeds": r["seeds"], "none": _fmt(r, "no_failure"),
              "min": _fmt(r, "min") + " (" + ", ".join(s["min_sensor"] for s in r["per_seed"]) + ")",
              "mean": _fmt(r, "mean"), "retention": _fmt(r, "retention", pct=True),
              "per_seed": " / ".join(f"{s['mean']:.1f}" for s in r["per_seed"])} for r in rows]
    return evaluation.markdown_table(
        table, ["method", "seeds", "none", "min", "mean", "retention", "per_seed"],
        ["method", "training seeds", "no failure", "min (worst sensor per seed)",
         "single-failure mean", "mean / no failure", "single-failure mean per seed"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", action="append", nargs="+", required=True, metavar="WORD",
                   help="LABEL FILE.json:ENTRY [FILE.json:ENTRY ...] (one method; repeat per method)")
    p.add_argument("--out", required=True, help="output path without extension (writes .md and .json)")
    args = p.parse_args(argv)
    methods = [parse_method(m) for m in args.method]
    rows = [combine(label, [load_entry(path, e) for path, e in sources]) for label, sources in methods]
    md = ("Mean ± standard deviation over training seeds (ddof 1) of each seed's Figure-3 figures.\n\n"
          + markdown(rows) + "\n")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out + ".md", "w") as f:
        f.write(md)
    write_json_atomic(args.out + ".json", rows)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
