"""Benchmark: the design phase end to end, per creature, from recordings to naive users.

Per creature: ``puppet design example`` recordings (synthetic designer, seed 0), a fit from the
DESIGN.toml with each classifier recipe (``robust``, ``paper``), then:

- the direct mapping's quality on the designer's ROM take: per DOF the correlation of y_D with
  the ROM clip over the DOF's segment (median and minimum);
- the classifier from the *profile file's arrays* (as the runtime loads it) on five naive users
  it never saw (bodies child, tall, short, broad, slim; per segment tempo 0.7-1.4 and amplitude
  0.7-1.3; one spot per session, yaw within +-30 degrees, 2-3.5 m; full sensor noise;
  sessions of rest, cycles and free motion, rest and free motion labelled None), each
  calibrated on its own rest take: frame and class accuracy of the raw SVM decision and of the
  queue-filtered active class under both queue rules, and mean onset/offset latencies.

The same sessions as bench/bench_classifier.py (seeds 100+i), so the figures compare; the
difference is that these classifiers come out of the whole design pipeline (MCAP takes,
alignment, profile file). Writes bench/results/design_e2e.json.

With ``--compare-none`` each creature also gets a ``robust-nofree`` row: the robust fit with the
DESIGN.toml's free-motion (``mimics = "none"``) takes left out, the before/after of that data.
``--free-s S`` sets the example's free-motion seconds (default: ``design example``'s).

    .venv/bin/python bench/bench_design_e2e.py [--quick] [--compare-none] [--free-s S]
        [--recipes robust,paper]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import print_table, write_result
from puppetry.classify.model import MotionClassifier
from puppetry.creatures import CreatureUnavailableError
from puppetry.design.evaluate import Evaluation, evaluate, naive_session
from puppetry.design.example import write_example
from puppetry.design.fit import fit_profile
from puppetry.design.spec import load_design
from puppetry.profile import load_profile

CREATURES = ("dinosaur", "mammoth", "shark", "spider", "fox")
USERS = ("child", "tall", "short", "broad", "slim")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="two users, four creatures")
    ap.add_argument("--compare-none", action="store_true",
                    help="add a robust row without the free-motion (mimics = none) takes")
    ap.add_argument("--free-s", type=float, default=None,
                    help="free-motion take seconds in the example (default: design example's)")
    ap.add_argument("--recipes", default="robust,paper", help="comma-separated recipes")
    ap.add_argument("--creatures", default=None, help="comma-separated creatures")
    args = ap.parse_args()
    users = USERS[:2] if args.quick else USERS
    creatures = CREATURES[:4] if args.quick else CREATURES
    if args.creatures:
        creatures = tuple(args.creatures.split(","))
    variants = [(r, True) for r in args.recipes.split(",")]
    if args.compare_none:
        variants.insert(1, ("robust", False))
    figures: dict[str, dict[str, float]] = {}
    details: dict[str, object] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in creatures:
            try:
                paths = write_example(name, Path(tmp) / name, seed=0, free_s=args.free_s)
            except CreatureUnavailableError as exc:
                print(f"skipping {name}: {exc}")
                continue
            spec0 = load_design(paths["design"])
            sessions = [naive_session(spec0.creature, u, np.random.default_rng(100 + i))
                        for i, u in enumerate(users)]
            for recipe, free in variants:
                spec = spec0.with_recipe(recipe)
                if not free:
                    spec = dataclasses.replace(spec, takes=[t for t in spec.takes if t.kind != "none"])
                t0 = time.perf_counter()
                profile, report = fit_profile(spec)
                fit_s = time.perf_counter() - t0
                tag = recipe if free else f"{recipe}-nofree"
                ppath = profile.save(Path(tmp) / f"{name}-{tag}.puppet")
                arrays = load_profile(ppath).classifier
                ev: Evaluation | None = None
                for s in sessions:
                    clf = MotionClassifier.from_arrays(arrays)
                    clf.calibrate(s.rest)
                    e = evaluate(clf, s.positions, s.segments, fps=s.fps, rules=("paper", "fast"))
                    ev = e if ev is None else ev.merged(e)
                assert ev is not None
                r = [v for v in report.rom_correlation.values() if np.isfinite(v)]
                on_p, off_p = ev.mean_latency("paper")
                on_f, off_f = ev.mean_latency("fast")
                row = f"{name}/{tag}"
                figures[row] = {
                    "dofs": float(spec.creature.num_dofs),
                    "none_take_frames": float(report.classifier_info.get("none_take_frames", 0)),
                    "fit_s": fit_s,
                    "rom_r_median": float(np.median(r)),
                    "rom_r_min": float(np.min(r)),
                    "raw_frame_pct": ev.frame_accuracy("raw"),
                    "raw_class_pct": ev.class_accuracy("raw"),
                    "paperQ_frame_pct": ev.frame_accuracy("paper"),
                    "paperQ_class_pct": ev.class_accuracy("paper"),
                    "fastQ_frame_pct": ev.frame_accuracy("fast"),
                    "fastQ_class_pct": ev.class_accuracy("fast"),
                    "paperQ_on_s": on_p,
                    "paperQ_off_s": off_p,
                    "fastQ_on_s": on_f,
                    "fastQ_off_s": off_f,
                }
                print(f"== {row}: fit {fit_s:.2f} s, ROM r median {np.median(r):.3f}")
                print(ev.format_text())
                print(flush=True)
                details[row] = {
                    "evaluation": ev.to_dict(),
                    "timings_s": report.timings,
                    "table3": report.mapping.feature_type_frequencies(),
                    "table4": report.mapping.format_table4(),
                    "rom_correlation": report.rom_correlation,
                    "cv_confusion": None if report.cv_confusion is None else report.cv_confusion.tolist(),
                }
    print_table(figures, f"Design end to end: {len(users)} naive users per creature")
    path = write_result("design_e2e", {"figures": figures, "users": list(users), "details": details})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
