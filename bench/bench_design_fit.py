"""Benchmark: a full design-phase fit per built-in creature, time split by stage.

For each creature: ``puppet design example`` recordings (synthetic designer takes, seed 0,
about 10 s per cycle, 10 s rest), then :func:`puppetry.design.fit.fit_profile` from the
DESIGN.toml: reading the MCAP takes, alignment, the whole 2805-feature pool, the direct mapping
of every DOF (Eq. 6 QPs), the SVM with its cross-validated grid search (robust recipe), the
cross-validated confusion matrix of the report, and the profile arrays. Median of ``RUNS``
runs, BLAS pinned to one thread. The goal: at most 10 s for a 30-DOF creature.

Writes bench/results/design_fit.json. Run: ``.venv/bin/python bench/bench_design_fit.py``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import print_table, write_result
from puppetry.creatures import CreatureUnavailableError, list_creatures
from puppetry.design.example import write_example
from puppetry.design.fit import fit_profile
from puppetry.design.spec import load_design

BUDGET_S = 10.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    figures: dict[str, dict[str, float]] = {}
    details: dict[str, object] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in list_creatures():
            try:
                paths = write_example(name, Path(tmp) / name, seed=0)
            except CreatureUnavailableError as exc:
                print(f"skipping {name}: {exc}")
                continue
            for recipe in ("robust", "paper"):
                spec = load_design(paths["design"]).with_recipe(recipe)
                runs = []
                for _ in range(args.runs):
                    t0 = time.perf_counter()
                    _, report = fit_profile(spec)
                    runs.append((time.perf_counter() - t0, report))
                runs.sort(key=lambda r: r[0])
                total, report = runs[len(runs) // 2]
                row: dict[str, float] = {
                    "dofs": float(spec.creature.num_dofs),
                    "total_s": total,
                    **{f"{k}_s": v for k, v in report.timings.items()},
                    "without_cv_s": total - report.timings.get("cv", 0.0),
                    "K": float(len(report.mapping.feature_names)),
                }
                figures[f"{name}/{recipe}"] = row
                details[f"{name}/{recipe}"] = {
                    "runs_s": [r[0] for r in runs],
                    "classifier": {k: v for k, v in report.classifier_info.items() if k != "config"},
                    "takes": [t.__dict__ for t in report.takes],
                }
                print(f"{name}/{recipe}: {total:.2f} s", flush=True)
    print_table(figures, f"Design fit (median of {args.runs} runs, 1 BLAS thread)")
    slowest = max(f["total_s"] for f in figures.values())
    print(f"slowest full fit {slowest:.2f} s (budget {BUDGET_S:.0f} s for 30 DOFs)")
    path = write_result(
        "design_fit",
        {"figures": figures, "budget_s": BUDGET_S, "runs": args.runs,
         "median_total_s": statistics.median(f["total_s"] for f in figures.values()),
         "details": details},
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
