"""Run every ``bench/bench_*.py`` (each in its own subprocess, one after another), then print one
combined table from ``bench/results/*.json`` and write ``bench/results/summary.json``.

New benchmarks are picked up by name: any ``bench/bench_<name>.py`` that writes its result with
``common.write_result`` (a ``"figures"`` mapping of row -> {column: value}) joins the table.

Usage: ``.venv/bin/python bench/run_all.py [--quick] [--only bus,codec] [--no-run]``
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import common
from common import BENCH_DIR, RESULTS_DIR, machine_info, print_table

#: Columns of the combined table that are one concept under two names.
ALIASES = {"e2e_p50_us": "p50_us", "e2e_p90_us": "p90_us", "e2e_p99_us": "p99_us"}
#: Per-row bookkeeping left out of the combined table (still in each result file).
SKIP = {"trials"}
TIMEOUT_S = 900.0  # the classifier bench (3 designers x 10 users x 4 creatures) takes minutes


def bench_scripts(only: set[str] | None = None) -> list[Path]:
    """Every bench/bench_*.py, sorted; restricted to ``only`` names (``bus`` = bench_bus.py)."""
    scripts = sorted(BENCH_DIR.glob("bench_*.py"))
    if only:
        scripts = [s for s in scripts if s.stem.removeprefix("bench_") in only]
    return scripts


def run_script(script: Path, quick: bool) -> dict[str, Any]:
    """Run one benchmark as a subprocess with this interpreter; its output streams through."""
    cmd = [sys.executable, str(script)] + (["--quick"] if quick else [])
    print(f"=== {script.name} {'--quick' if quick else ''}".rstrip(), flush=True)
    t0 = time.monotonic()
    try:
        rc = subprocess.run(cmd, check=False, cwd=common.REPO_DIR, timeout=TIMEOUT_S).returncode
    except subprocess.TimeoutExpired:
        rc = -1
        print(f"{script.name}: timed out after {TIMEOUT_S:.0f} s", file=sys.stderr)
    elapsed = round(time.monotonic() - t0, 1)
    print(f"=== {script.name}: rc={rc} in {elapsed} s\n", flush=True)
    return {"script": script.name, "rc": rc, "elapsed_s": elapsed, "date": machine_info()["date"]}


def load_results() -> dict[str, dict[str, Any]]:
    """Every result file except the summary, by name."""
    out: dict[str, dict[str, Any]] = {}
    for p in sorted(RESULTS_DIR.glob("*.json")):
        if p.name == "summary.json":
            continue
        try:
            doc = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            print(f"run_all: skipping {p.name}: {exc}", file=sys.stderr)
            continue
        if isinstance(doc, dict):
            out[str(doc.get("name", p.stem))] = doc
    return out


def combined_figures(results: dict[str, dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """Per bench, one row per figure row: numeric columns only, aliases merged."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for name, doc in results.items():
        figs = doc.get("figures")
        if not isinstance(figs, dict):
            continue
        rows: dict[str, dict[str, Any]] = {}
        for row, cols in figs.items():
            if not isinstance(cols, dict):
                continue
            merged: dict[str, Any] = {}
            for col, v in cols.items():
                if col in SKIP or not isinstance(v, (int, float)) or isinstance(v, bool):
                    continue
                merged[ALIASES.get(col) or col] = v
            rows[str(row)] = merged
        out[name] = rows
    return out


def print_combined(figures: dict[str, dict[str, dict[str, Any]]], results: dict[str, dict[str, Any]]) -> None:
    """One block: a section per benchmark (columns differ between benchmarks)."""
    print("=" * 30 + " combined benchmark figures (us unless a column says otherwise) " + "=" * 30)
    for name, rows in figures.items():
        print_table(rows, f"[{name}] {results[name].get('title', '')}")
    for name in results:
        if name not in figures:
            print(f"[{name}] no 'figures' table in bench/results/{name}.json (see the file)\n")


def previous_runs() -> list[dict[str, Any]]:
    """The run records of the last summary.json (empty if there is none or it does not parse)."""
    try:
        runs = json.loads((RESULTS_DIR / "summary.json").read_text()).get("runs") or []
    except (OSError, ValueError, AttributeError):
        return []
    return [r for r in runs if isinstance(r, dict) and "script" in r]


def merge_runs(old: list[dict[str, Any]], new: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One record per script: this run's where it ran one, the previous one otherwise.

    So ``--only bus`` or ``--no-run`` keep the record of the benchmarks they did not run (each
    result file carries its own date in ``machine``).
    """
    by_script = {r["script"]: r for r in old}
    by_script.update({r["script"]: r for r in new})
    return [by_script[k] for k in sorted(by_script)]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmarks, print the combined table, write summary.json; rc 1 if any failed."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="pass --quick to every benchmark")
    ap.add_argument("--only", default="", help="comma-separated bench names (bus,chain,codec,...)")
    ap.add_argument("--no-run", action="store_true", help="only combine existing results")
    args = ap.parse_args(argv)
    only = {s.strip() for s in args.only.split(",") if s.strip()} or None
    ran = [run_script(s, args.quick) for s in ([] if args.no_run else bench_scripts(only))]
    runs = merge_runs(previous_runs(), ran)

    results = load_results()
    figures = combined_figures(results)
    print_combined(figures, results)
    ratios = {k: v for doc in results.values() for k, v in (doc.get("ratios") or {}).items()}
    for k, v in ratios.items():
        print(f"{k}: {v}")
    summary = {
        "name": "summary",
        "machine": machine_info(),
        "runs": runs,
        "ratios": ratios,
        "figures": figures,
        "results": {
            n: {
                "date": d["machine"].get("date") if isinstance(d.get("machine"), dict) else None,
                "title": d.get("title"),
                "figures": d.get("figures"),
            }
            for n, d in results.items()
        },
    }
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    path = RESULTS_DIR / "summary.json"
    path.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {path.relative_to(common.REPO_DIR)}")
    failed = [r["script"] for r in ran if r["rc"] != 0]
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
