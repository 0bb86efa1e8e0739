"""Motion classifier benchmark: accuracy on unseen naive users and real mocap, queue latencies.

For each built-in creature (dinosaur, mammoth, shark, spider) and each recipe (``paper``,
``robust``): train on the synthetic designer (body preset "designer"), then test on five naive
users it never saw (child, tall, short, broad, slim), each a session [rest, cycle, free, cycle,
rest, cycle, free] with per-segment tempo 0.7-1.4 and amplitude 0.7-1.3, one spot per session
(yaw within +-30 degrees, 2-3.5 m), full sensor noise; rest and free motion are labelled None.
Prints a Table-5-like confusion table per creature and recipe (raw SVM decision and both queue
rules), onset/offset latencies, training time, and the SvmDecision's per-frame cost.

Real data: a 2-class (walk vs None) classifier trained on CMU 131_01's walking frames and a
ReActIdle idle clip, tested on CMU 131_02 and four other ReActIdle takes.

    OPENBLAS_NUM_THREADS=1 python bench/bench_classifier.py [--quick]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import REPO_DIR, print_table, write_result
from puppetry.creatures import load_creature
from puppetry.design.classifier import ClassifierConfig, train_classifier
from puppetry.design.evaluate import (
    Evaluation,
    evaluate,
    locomotion_segments,
    naive_session,
)
from puppetry.synth import designer_takes, preset, rest_take

CREATURES = ("dinosaur", "mammoth", "shark", "spider")
USERS = ("child", "tall", "short", "broad", "slim")
DATA = REPO_DIR.parent / "shared" / "data"


def designer_data(creature_name: str, seed: int, seconds: float = 10.0):
    """The designer's cycle takes (about ``seconds`` each) and a 10 s rest take."""
    cr = load_creature(creature_name)
    rng = np.random.default_rng(seed)
    des = preset("designer")
    takes = {}
    for clip in cr.cycles:
        reps = max(4, math.ceil(seconds * clip.fps / clip.num_frames))
        takes[clip.name] = designer_takes(cr, des, rng, repetitions=reps)[clip.name].positions
    rest = rest_take(des, 10.0, rng).positions
    return cr, takes, rest


def frame_cost_us(clf, n: int = 2000) -> float:
    feats = clf.features.transform(np.zeros((1, 15, 3)))[0] + 0.01
    x = np.tile(feats, (n, 1)) + np.random.default_rng(0).normal(0, 0.05, (n, feats.size))
    t = time.perf_counter()
    for row in x:
        clf.svm.predict(row)
    return (time.perf_counter() - t) / n * 1e6


def synthetic(quick: bool) -> tuple[dict, dict]:
    figures: dict[str, dict] = {}
    details: dict[str, dict] = {}
    users = USERS[:2] if quick else USERS
    for name in CREATURES:
        cr, takes, rest = designer_data(name, seed=1)
        sessions = [naive_session(cr, u, np.random.default_rng(100 + i)) for i, u in enumerate(users)]
        for recipe in ("paper", "robust"):
            t0 = time.perf_counter()
            clf = train_classifier(takes, rest, 30.0, ClassifierConfig(recipe=recipe),
                                   np.random.default_rng(2))
            train_s = time.perf_counter() - t0
            ev: Evaluation | None = None
            for s in sessions:
                clf.calibrate(s.rest)
                e = evaluate(clf, s.positions, s.segments)
                ev = e if ev is None else ev.merged(e)
            assert ev is not None
            on_p, off_p = ev.mean_latency("paper")
            on_f, off_f = ev.mean_latency("fast")
            row = f"{name}/{recipe}"
            figures[row] = {
                "raw_frame_pct": ev.frame_accuracy("raw"),
                "raw_class_pct": ev.class_accuracy("raw"),
                "paperQ_class_pct": ev.class_accuracy("paper"),
                "fastQ_class_pct": ev.class_accuracy("fast"),
                "paperQ_on_s": on_p,
                "paperQ_off_s": off_p,
                "fastQ_on_s": on_f,
                "fastQ_off_s": off_f,
                "train_s": train_s,
                "n_sv": float(clf.info["n_support"]),
                "frame_us": frame_cost_us(clf),
            }
            print(f"== {row}: C={clf.info['C']:g} gamma={clf.info['gamma_per_dim']:g}/D, "
                  f"{clf.info['n_samples']} samples, {clf.info['n_support']} SVs, "
                  f"train {train_s:.2f} s")
            print(ev.format_text())
            print()
            details[row] = {"evaluation": ev.to_dict(), "train_info": clf.info}
    return figures, details


def real_data() -> tuple[dict, dict]:
    from puppetry.importers import load_performance

    files = {
        "walk_train": DATA / "cmu-131" / "131_01.bvh",
        "walk_test": DATA / "cmu-131" / "131_02.bvh",
        "idle_train": DATA / "reactidle" / "000_genuine.bvh",
    }
    idle_tests = [DATA / "reactidle" / f for f in
                  ("002_acted.bvh", "003_genuine.bvh", "007_acted.bvh", "008_acted.bvh")]
    missing = [p for p in [*files.values(), *idle_tests] if not p.exists()]
    if missing:
        raise SystemExit(f"real data missing: {missing} (expected under {DATA}, see SOURCE.md)")
    walk = load_performance(files["walk_train"], rate=30).positions
    segs = locomotion_segments(walk, 30.0, "walk")
    t = np.arange(walk.shape[0]) / 30.0
    moving = np.zeros(walk.shape[0], dtype=bool)
    for a, b, lab in segs:
        if lab == "walk":
            moving |= (t >= a + 0.5) & (t < b - 0.5)
    idle = load_performance(files["idle_train"], rate=30).positions
    out: dict[str, dict] = {}
    det: dict[str, dict] = {}
    for recipe in ("paper", "robust"):
        # The walker's own first second (standing) is the designer's rest take; the idle clip
        # of another person is extra None data.
        clf = train_classifier({"walk": walk[moving]}, walk[:30], 30.0,
                               ClassifierConfig(recipe=recipe), np.random.default_rng(3),
                               none_takes=[idle])
        test = load_performance(files["walk_test"], rate=30).positions
        clf.calibrate(test[:30])
        e = evaluate(clf, test, locomotion_segments(test, 30.0, "walk"))
        row = {"cmu_131_02_frame_pct": e.frame_accuracy("raw"),
               "cmu_walk_recall_pct": float(e.table_pct("raw")[0, 0]),
               "cmu_none_pct": float(e.table_pct("raw")[1, 1])}
        det[f"real/{recipe}/cmu_131_02"] = e.to_dict()
        accs = []
        for p in idle_tests:
            pos = load_performance(p, rate=30).positions
            clf.calibrate(pos[:60])
            d = clf.predict(pos)
            accs.append(100.0 * float(np.mean(d == -1)))
            row[f"idle_{p.stem}_pct"] = accs[-1]
        row["idle_mean_pct"] = float(np.mean(accs))
        out[f"real/{recipe}"] = row
    return out, det


def main_real() -> None:
    real, _ = real_data()
    print_table(real, "real data")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="two naive users per creature")
    args = ap.parse_args()
    figures, details = synthetic(args.quick)
    print_table(figures, "naive users (unseen): accuracy %, latency s, training s, SVM us/frame")
    real, real_det = real_data()
    print_table(real, "real data (walk vs None), raw per-frame decision, % of frames")
    write_result("classifier", {"figures": {**figures, **real}, "details": {**details, **real_det},
                                "params": {"users": list(USERS), "quick": args.quick}})


if __name__ == "__main__":
    main()
