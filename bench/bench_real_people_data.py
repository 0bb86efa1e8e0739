"""What the design data hold: more kinds of free motion, and a crew, on real people.

Beside ``bench_real_people.py`` (the issue's protocol: the designer's cycles, rest and a few
other actions as none takes) and ``bench_real_people_ceiling.py`` (a plain SVM on k people's
labelled sessions), this runs the shipped design phase (``train_classifier``, the default
recipe) leave-one-person-out with richer design data:

- **shipped**: the issue's protocol (the set's few ``designer_none`` actions);
- **more free motion**: the designer's none takes are half of the set's other actions (every
  other one in the data set's order) besides those few;
- **+ crew of 2**: the same, and the two people after the designer join as performers (their
  cycles, rest and the same kinds of free motion: ``puppet design enrol --take ... --none``);
  they are nobody's user;
- **+ background of 2**: the same two people give only their rest and the same kinds of free
  motion, never the cycles (``puppet design enrol --rest ... --none``): a background library
  of other people, which needs nothing of them for this creature.

False triggers are counted **only on the other actions no variant's takes showed** (the other
half, less the few), so the variants are compared on motion none of their design data held.
Each variant's curve is the same sessions re-decided at each ``none_bias``. Nothing here was
chosen on these figures: the split is fixed by the data set's action order.

Usage: ``.venv/bin/python bench/bench_real_people_data.py [--data DIR] [--quick]`` (``--quick``:
UTD-MHAD arms, people s1-s4); writes ``bench/results/real_people_data.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import common
from common import print_table, write_result

DATA_DIR = common.REPO_DIR.parent / "shared" / "data"
SETS = ("utd-arms", "utd-legs", "hdm05")
BIASES = (-1.0, -0.5, -0.25, 0.0, 0.3, 0.6)
MAX_FALSE = 3.0


def split(ds: Any, cset: Any) -> tuple[list[str], list[str]]:
    """(seen, unseen) other actions: every other non-cycle action in the data set's order (and
    the set's own designer_none actions) is seen, the rest unseen."""
    order = list(dict.fromkeys(c.action for c in ds.clips))
    others = [a for a in order if a not in cset.cycles]
    seen = list(dict.fromkeys([*others[0::2], *cset.designer_none]))
    return seen, [a for a in others if a not in seen]


def run_set(name: str, data: Path, quick: bool) -> dict[str, Any]:
    """The variants of one cycle set."""
    from puppetry.design import real_people as rp

    cset = rp.CYCLE_SETS[name]
    ds = rp.load_dataset(cset.dataset, data)
    people = ds.people[:4] if quick else ds.people
    seen, unseen = split(ds, cset)
    more = dataclasses.replace(cset, designer_none=tuple(seen))
    out: dict[str, Any] = {"seen_other_actions": seen, "unseen_other_actions": unseen, "variants": {}}
    variants = (("shipped", cset, 0, True), ("more free motion", more, 0, True), ("+ crew of 2", more, 2, True),
                ("+ background of 2", more, 2, False))
    for label, cs, crew, crew_cycles in variants:
        t0 = time.monotonic()
        r = rp.run_lopo(ds, cs, designers=people, users=people, rules=("fast",), biases=BIASES,
                        false_actions=set(unseen), crew=crew, crew_cycles=crew_cycles)
        s = r.summary(rules=("fast",))["pooled"]
        out["variants"][label] = {
            "class_accuracy_raw": s["class_accuracy_raw"], "per_class_raw": s["per_class_raw"],
            "false_trigger_unseen_pct": s["false_trigger_other_pct"],
            "none_bias_sweep": s["none_bias_sweep"], "train_s_mean": s["train_s_mean"],
            "seconds": round(time.monotonic() - t0, 1)}
        print(f"{name}: {label} done ({time.monotonic() - t0:.0f} s)", flush=True)
    return out


def cycle_recall(per_class: dict[str, float]) -> float:
    """Mean recall (%) of the cycle classes: the None row also holds the seen kinds of other
    motion, which the richer variants trained on, so the variants are compared on this."""
    v = [x for k, x in per_class.items() if k != "none"]
    return round(sum(v) / len(v), 2)


def figures_of(sets: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The printed table: per set and variant, the own point and the best cycle recall within
    the false-trigger budget (on the unseen other actions)."""
    figures: dict[str, dict[str, Any]] = {}
    for name, s in sets.items():
        for label, v in s["variants"].items():
            ok = [r for r in v["none_bias_sweep"] if r["false_trigger_other_pct"] <= MAX_FALSE]
            best = max(ok, key=lambda r: cycle_recall(r["per_class_raw"])) if ok else None
            figures[f"{name}: {label}"] = {
                "mean per-class %": v["class_accuracy_raw"], "cycle recall %": cycle_recall(v["per_class_raw"]),
                "FT unseen %": v["false_trigger_unseen_pct"],
                f"best cycle recall within {MAX_FALSE:g} % FT": None if best is None else cycle_recall(best["per_class_raw"]),
                "its FT %": None if best is None else best["false_trigger_other_pct"],
                "at bias": None if best is None else best["none_bias"], "fit s": v["train_s_mean"]}
    return figures


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark (one process per core), print the table and write the result."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA_DIR, help=f"shared data folder (default {DATA_DIR})")
    ap.add_argument("--quick", action="store_true", help="UTD-MHAD arms, people s1-s4")
    args = ap.parse_args(argv)
    from puppetry.design import real_people as rp

    names = ("utd-arms",) if args.quick else SETS
    for name in names:
        folder = args.data / rp.CYCLE_SETS[name].dataset
        if not folder.exists():
            print(f"bench_real_people_data: {folder} missing (expected the shared data folder; --data DIR)",
                  file=sys.stderr)
            return 1
    t0 = time.monotonic()
    with ProcessPoolExecutor(max_workers=2) as pool:
        futures = {n: pool.submit(run_set, n, args.data, args.quick) for n in names}
        sets = {n: f.result() for n, f in futures.items()}
    figures = figures_of(sets)
    title = ("bench_real_people_data: the shipped design phase with more kinds of free motion, a crew "
             "and a background "
             "(false triggers on other actions no take showed)")
    print_table(figures, title)
    path = write_result("real_people_data", {"title": title, "quick": args.quick, "biases": list(BIASES),
                                             "figures": figures, "sets": sets,
                                             "total_s": round(time.monotonic() - t0, 1)})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
