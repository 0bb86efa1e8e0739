"""Motion classifier benchmark: accuracy on unseen naive users and real mocap, queue latencies.

For each built-in creature (dinosaur, mammoth, shark, spider) and each recipe (``paper``,
``robust``): train on a synthetic designer (body preset "designer"; three designers, i.e. takes
drawn with seeds 1, 2, 3), then test on a panel of ten naive users none of them is (the
bodies child, tall, short, broad, slim, twice each; one spot per user: yaw within +-30
degrees, 2-3.5 m; per take a tempo 0.7-1.4 and an amplitude 0.7-1.3; full sensor noise), in
two protocols:

- **Table 5** (the paper's): every cycle and the None state as a separate 5 s take, the None
  take being free motion (gestures, weight shifts, turns, walking in place);
- **session** (harder): one take per user [rest, cycle, free, cycle, rest, cycle, free] with
  the transitions scored too; rest and free motion are None.

Prints per creature and recipe the confusion tables (raw SVM decision and both queue rules,
designers merged), onset/offset latencies (session protocol), training time, and the
SvmDecision's per-frame cost; figures are means over the designers.

Real data: a 2-class (walk vs None) classifier trained on CMU 131_01's walking frames and a
ReActIdle idle clip, tested on CMU 131_02 (walk), four other ReActIdle takes (None) and CMU 131_03
(hopping: not a registered cycle, so None).

    OPENBLAS_NUM_THREADS=1 python bench/bench_classifier.py [--quick] [--train-seeds N]

``--train-seeds N`` (results in ``classifier-train-seeds-N.json``) also averages over N seeds of
the training's own randomness, which alone moved the shark's figure by 8 points.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import sys
import time
from collections.abc import Sequence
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
    table5_takes,
)
from puppetry.synth import designer_cycle_takes

CREATURES = ("dinosaur", "mammoth", "shark", "spider")
USERS = ("child", "tall", "short", "broad", "slim")
#: Designers (synthetic takes' random seeds) every figure is averaged over.
DESIGNER_SEEDS = (1, 2, 3)
#: The test panel: every body twice, at two spots with two draws of tempo, amplitude and free
#: motion (user seeds 100+i and 500+i). One None take per user swings a creature's None row by
#: tens of points between draws, so five users alone are too few to compare recipes on.
PANEL: tuple[tuple[str, int], ...] = tuple(
    (body, base + i) for base in (100, 500) for i, body in enumerate(USERS)
)
DATA = REPO_DIR.parent / "shared" / "data"


def designer_data(creature_name: str, seed: int, seconds: float = 10.0):
    """The designer's cycle takes (about ``seconds`` each) and a 10 s rest take."""
    cr = load_creature(creature_name)
    takes, rest = designer_cycle_takes(cr, seed, seconds)
    return cr, takes, rest


def frame_cost_us(clf, n: int = 2000) -> float:
    feats = clf.features.transform(np.zeros((1, 15, 3)))[0] + 0.01
    x = np.tile(feats, (n, 1)) + np.random.default_rng(0).normal(0, 0.05, (n, feats.size))
    t = time.perf_counter()
    for row in x:
        clf.svm.predict(row)
    return (time.perf_counter() - t) / n * 1e6


def _evaluate_all(clf, sessions) -> Evaluation:
    ev: Evaluation | None = None
    for s in sessions:
        clf.calibrate(s.rest)
        e = evaluate(clf, s.positions, s.segments)
        ev = e if ev is None else ev.merged(e)
    assert ev is not None
    return ev


def synthetic(quick: bool, train_seeds: Sequence[int] = (2,)) -> tuple[dict, dict]:
    """Both protocols, every creature and recipe, averaged over the designer seeds.

    - ``t5``: the paper's Table 5 protocol: each user performs every cycle and the None state
      (free motion) as separate 5 s takes (:func:`table5_takes`), scored per frame;
    - ``session``: harder, one continuous session per user with transitions between cycles,
      rest and free motion (:func:`naive_session`).

    A designer's takes decide a lot (one designer seed against another moves a creature's
    figure by up to 5 points), so every figure is the mean over ``DESIGNER_SEEDS`` designers,
    each tested on the same five users; ``t5_min``/``t5_max`` give the spread.

    The training's own randomness (augmentation, gestures, background: ``train_classifier``'s
    rng) moves a figure too: the shark's 3-designer mean was 82.5-91.0 % over 4 seeds.
    Every designer is trained with each of ``train_seeds`` (rng seeds) and the figures average
    over all the fits: several seeds are the way to compare two recipes. The default, one seed
    (2), keeps the published figures comparable.
    """
    figures: dict[str, dict] = {}
    details: dict[str, dict] = {}
    panel = PANEL[:2] if quick else PANEL
    seeds = DESIGNER_SEEDS[:1] if quick else DESIGNER_SEEDS
    for name in CREATURES:
        cr = load_creature(name)
        sessions = [naive_session(cr, u, np.random.default_rng(k)) for u, k in panel]
        t5 = [s for u, k in panel for s in table5_takes(cr, u, np.random.default_rng(k))]
        # Table 5's first row: the designer himself, new takes at a new spot.
        t5_designer = table5_takes(cr, "designer", np.random.default_rng(900))
        for recipe in ("paper", "robust"):
            per_seed: list[dict[str, float]] = []
            ev_t5: Evaluation | None = None
            ev_ses: Evaluation | None = None
            clf = None
            # Each designer's takes once, then one fit per training seed.
            designers = [(seed, designer_data(name, seed=seed)) for seed in seeds]
            fits = [(seed, data, t) for seed, data in designers for t in train_seeds]
            for seed, (_, takes, rest), train_seed in fits:
                t0 = time.perf_counter()
                clf = train_classifier(takes, rest, 30.0, ClassifierConfig(recipe=recipe),
                                       np.random.default_rng(train_seed))
                train_s = time.perf_counter() - t0
                e5 = _evaluate_all(clf, t5)
                es = _evaluate_all(clf, sessions)
                ed = _evaluate_all(clf, t5_designer)
                per_seed.append({"t5": e5.class_accuracy("raw"), "t5_fast": e5.class_accuracy("fast"),
                                 "t5_designer": ed.class_accuracy("raw"),
                                 "ses": es.class_accuracy("raw"), "ses_fast": es.class_accuracy("fast"),
                                 "train_s": train_s, "n_sv": float(clf.info["n_support"]),
                                 "designer_seed": float(seed), "train_seed": float(train_seed)})
                ev_t5 = e5 if ev_t5 is None else ev_t5.merged(e5)
                ev_ses = es if ev_ses is None else ev_ses.merged(es)
                print(f"== {name}/{recipe} designer seed {seed}, training seed {train_seed}: "
                      f"C={clf.info['C']:g} "
                      f"gamma={clf.info['gamma_per_dim']:g}/D, {clf.info['n_samples']} samples, "
                      f"{clf.info['n_support']} SVs, train {train_s:.2f} s; class accuracy (raw) "
                      f"Table-5 protocol {per_seed[-1]['t5']:.1f} %, session {per_seed[-1]['ses']:.1f} %",
                      flush=True)
            assert ev_t5 is not None and ev_ses is not None and clf is not None

            def mean(key: str, rows: list[dict[str, float]] = per_seed) -> float:
                return float(np.mean([r[key] for r in rows]))

            on_p, off_p = ev_ses.mean_latency("paper")
            on_f, off_f = ev_ses.mean_latency("fast")
            row = f"{name}/{recipe}"
            figures[row] = {
                "t5_class_pct": mean("t5"),
                "t5_min": min(r["t5"] for r in per_seed),
                "t5_max": max(r["t5"] for r in per_seed),
                "t5_fastQ_class_pct": mean("t5_fast"),
                "t5_designer_pct": mean("t5_designer"),
                "session_class_pct": mean("ses"),
                "session_fastQ_class_pct": mean("ses_fast"),
                "session_paperQ_class_pct": ev_ses.class_accuracy("paper"),
                "paperQ_on_s": on_p,
                "paperQ_off_s": off_p,
                "fastQ_on_s": on_f,
                "fastQ_off_s": off_f,
                "train_s": mean("train_s"),
                "n_sv": mean("n_sv"),
                "frame_us": frame_cost_us(clf),
            }
            merged = f"{len(seeds)} designers x {len(train_seeds)} training seeds merged"
            print(f"-- {row}, Table-5 protocol, {merged}:")
            print(ev_t5.format_text())
            print(f"-- {row}, sessions with transitions, {merged}:")
            print(ev_ses.format_text())
            print()
            details[row] = {"table5": ev_t5.to_dict(), "session": ev_ses.to_dict(),
                            "per_seed": per_seed, "train_info_last": clf.info}
    return figures, details


def real_data() -> tuple[dict, dict]:
    from puppetry.importers import load_performance

    files = {
        "walk_train": DATA / "cmu-131" / "131_01.bvh",
        "walk_test": DATA / "cmu-131" / "131_02.bvh",
        "hop_test": DATA / "cmu-131" / "131_03.bvh",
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
        # Hopping (131_03, same performer) is not a registered cycle: its hopping stretch should
        # be None, though it travels like the walk does.
        hop = load_performance(files["hop_test"], rate=30).positions
        clf.calibrate(hop[:30])
        d = clf.predict(hop)
        hopping = np.zeros(hop.shape[0], dtype=bool)
        th = np.arange(hop.shape[0]) / 30.0
        for a, b, lab in locomotion_segments(hop, 30.0, "hop"):
            if lab == "hop":
                hopping |= (th >= a + 0.5) & (th < b - 0.5)
        row["cmu_131_03_hop_none_pct"] = 100.0 * float(np.mean(d[hopping] == -1))
        out[f"real/{recipe}"] = row
    return out, det


def main_real() -> None:
    real, _ = real_data()
    print_table(real, "real data")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="two naive users per creature")
    ap.add_argument("--train-seeds", type=int, default=1, metavar="N",
                    help="train every designer with N rng seeds and average (default 1: seed 2); "
                         "compare recipes with 4 or more")
    args = ap.parse_args()
    if args.train_seeds < 1:
        ap.error("--train-seeds must be at least 1")
    train_seeds = [2 + k for k in range(args.train_seeds)]
    figures, details = synthetic(args.quick, train_seeds)
    print_table(figures, "naive users (unseen): accuracy %, latency s, training s, SVM us/frame")
    real, real_det = real_data()
    print_table(real, "real data (walk vs None), raw per-frame decision, % of frames")
    name = "classifier" if args.train_seeds == 1 else f"classifier-train-seeds-{args.train_seeds}"
    write_result(name, {"figures": {**figures, **real}, "details": {**details, **real_det},
                                "params": {"panel": [list(p) for p in PANEL], "designer_seeds": list(DESIGNER_SEEDS),
                                           "train_seeds": train_seeds,
                                           "quick": args.quick}})


if __name__ == "__main__":
    main()
