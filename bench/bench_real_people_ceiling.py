"""The labelled-people ceiling: the shipped features trained on k real people's labelled data.

A diagnostic beside ``bench_real_people.py`` (module :mod:`puppetry.design.people_ceiling` has
the protocol). Every person of UTD-MHAD (arms and legs sets) and HDM05 is scored, leave-one-
person-out, by a plain per-frame RBF SVM on the shipped feature set trained on the fully
labelled sessions of k other people (their cycles, and every other action as None), at each
none bias. It answers whether the gap to the targets (>= 90 % mean per-class at <= 3 % false
triggers) is the features or the one-designer data: with one labelled person the curve is near
the shipped designer-only classifier's; with more people it rises towards the targets.

Usage: ``.venv/bin/python bench/bench_real_people_ceiling.py [--data DIR] [--quick]``
(``--quick``: one and two people, UTD-MHAD arms only); writes
``bench/results/real_people_ceiling.json`` and ``bench/results/real_people_ceiling.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import common
from common import print_table, write_result

DATA_DIR = common.REPO_DIR.parent / "shared" / "data"
#: Per cycle set, the numbers of training people (UTD-MHAD has 8 people, HDM05 5).
PEOPLE = {"utd-arms": (1, 2, 3, 5, 7), "utd-legs": (1, 2, 3, 5, 7), "hdm05": (1, 2, 4)}
MAX_FALSE = 3.0


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the table, write the result and the figure."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA_DIR, help=f"shared data folder (default {DATA_DIR})")
    ap.add_argument("--quick", action="store_true", help="one and two people, UTD-MHAD arms only")
    args = ap.parse_args(argv)

    from puppetry.design import real_people as rp
    from puppetry.design.people_ceiling import BIASES, STRIDE, SVM_C, ceiling_curve
    from tools.viz.real_people import plot_ceiling

    plan = {"utd-arms": (1, 2)} if args.quick else PEOPLE
    t0 = time.monotonic()
    loaded: dict[str, rp.Dataset] = {}
    sets: dict[str, dict[str, object]] = {}
    figures: dict[str, dict[str, object]] = {}
    shipped_doc = None
    shipped_path = common.REPO_DIR / "bench" / "results" / "real_people.json"
    if shipped_path.exists():
        shipped_doc = json.loads(shipped_path.read_text())
    for name, ks in plan.items():
        cset = rp.CYCLE_SETS[name]
        folder = args.data / cset.dataset
        if not folder.exists():
            print(f"bench_real_people_ceiling: {folder} missing (expected the shared data folder; --data DIR)",
                  file=sys.stderr)
            return 1
        if cset.dataset not in loaded:
            loaded[cset.dataset] = rp.load_dataset(cset.dataset, args.data)
        curves = []
        for k in ks:
            t1 = time.monotonic()
            c = ceiling_curve(loaded[cset.dataset], cset, k)
            s = c.summary(MAX_FALSE)
            s["seconds"] = round(time.monotonic() - t1, 1)
            curves.append(s)
            best = c.best_within(MAX_FALSE)
            low = min(c.points, key=lambda p: p.false_trigger_pct)
            figures[f"{name}: {k} labelled"] = {
                f"best mean per-class within {MAX_FALSE:g} % FT": None if best is None else round(best.accuracy, 1),
                "its FT %": None if best is None else round(best.false_trigger_pct, 2),
                "at bias": None if best is None else best.none_bias,
                "least FT %": round(low.false_trigger_pct, 2),
                "s": s["seconds"],
            }
            print(f"{name}: {k} labelled people done ({time.monotonic() - t0:.0f} s)", flush=True)
        entry: dict[str, object] = {"curves": curves}
        if shipped_doc and name in shipped_doc.get("sets", {}):
            sweep = shipped_doc["sets"][name]["pooled"].get("none_bias_sweep") or []
            ok = [r for r in sweep if r["false_trigger_other_pct"] <= MAX_FALSE]
            if ok:
                best_row = max(ok, key=lambda r: r["class_accuracy_raw"])
                entry["shipped_best_within"] = best_row
                figures[f"{name}: shipped (one designer)"] = {
                    f"best mean per-class within {MAX_FALSE:g} % FT": best_row["class_accuracy_raw"],
                    "its FT %": best_row["false_trigger_other_pct"], "at bias": best_row["none_bias"],
                    "least FT %": min(r["false_trigger_other_pct"] for r in sweep), "s": None}
        sets[name] = entry
    title = ("bench_real_people_ceiling: a plain SVM on the shipped features, trained on k other people's "
             "labelled sessions (leave-one-person-out)")
    print_table(figures, title)
    result = {"title": title, "quick": args.quick, "params": {"biases": list(BIASES), "stride": STRIDE,
                                                              "svm_c": SVM_C, "max_false_pct": MAX_FALSE},
              "figures": figures, "sets": sets, "total_s": round(time.monotonic() - t0, 1)}
    path = write_result("real_people_ceiling", result)
    png = plot_ceiling(result, path.with_suffix(".png"), shipped_doc)
    print(f"wrote {path} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
