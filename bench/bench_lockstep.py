"""The puppetry algorithm in-process: lockstep frames/s, against a paper-style baseline.

Both run the process-replay input (``tests/data/puppetry/input.mcap``, 930 frames at 30 Hz)
frame by frame, in one process, in the same run:

- **ours**: the three service cores as the services run them (mapping ``step``, classify
  ``step``, blend ``add_direct`` + ``add_coupled``, frames included) on the frames the capture
  service publishes for the input (conditioned once there, issue 15; made before timing):
  only the profile's selected features, y_D = A x + b with the small dense A, the SVM from
  explicit arrays; **ours+capture** times the capture core (selection, conditioning, the frame)
  in the same loop, i.e. the whole live path from a source record to the creature pose;
- **baseline** (the paper's runtime as described, section 5): per frame, the *whole* Table 1
  pool (2805 features) with the project's evaluators, y_D = A x over the full pool (A widened
  to 2805 columns, zeros where a feature is not selected), the classifier features by the
  design-phase extractor, then scikit-learn ``StandardScaler.transform`` + ``SVC.predict`` on
  that one frame, the same queues, nearest frame and blend. Two pool variants: the compiled
  per-frame evaluator over all 2805 features (``baseline-compiled``, the generous one) and the
  batch evaluator on the last derivative window (``baseline-batch``: ``FeaturePool.evaluate``
  on the last W frames, newest row). The SVC is retrained from the profile's support vectors
  (their class labels, the profile's C and gamma), so it has the profile's size.

Figures: frames/s (best and median of the passes), us/frame (wall clock, and process CPU time),
and the speedups (of the medians, and the median of the per-round ratios). The variants are timed
in interleaved rounds, so the machine's load (other jobs on 2 cores) weighs on all of them alike.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_lockstep.py [--quick]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import common
import numpy as np
from common import print_table, write_result

from tests import process_replay as pr


def ours(frames: list, profile: Path = pr.PROFILE) -> Callable[[], Callable[[], None]]:
    def make() -> Callable[[], None]:
        cores = pr.make_cores(profile)  # profile loading and start-up are not timed
        return lambda: run(*cores)

    conditioned = pr.condition(frames)

    def run(mapping, classify, blend) -> None:
        for sk in conditioned:
            d = mapping.step(sk)
            c, _ = classify.step(sk)
            blend.add_direct(d, sk.t_ns)
            blend.add_coupled(c, sk.t_ns)
    return make


def ours_with_capture(frames: list, profile: Path = pr.PROFILE) -> Callable[[], Callable[[], None]]:
    from hw.sources.replay import raw_from_frame
    from services.capture.node import CaptureConfig, CaptureCore

    raws = [(sk.t_ns, raw_from_frame(sk, sk.t_ns, "replay")) for sk in frames]

    def make() -> Callable[[], None]:
        cores = (CaptureCore(CaptureConfig(source="replay")), *pr.make_cores(profile))
        return lambda: run(*cores)

    def run(capture, mapping, classify, blend) -> None:
        for now, raw in raws:
            for _, sk in capture.step(now, [raw]):
                d = mapping.step(sk)
                c, _ = classify.step(sk)
                blend.add_direct(d, now)
                blend.add_coupled(c, now)
    return make


def baseline(
    frames: list, batch: bool, profile: Path = pr.PROFILE
) -> tuple[Callable[[], Callable[[], None]], dict]:
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    from puppetry.blending import Blender
    from puppetry.classify.model import MotionClassifier
    from puppetry.classify.queues import CycleQueues
    from puppetry.conditioning import JointConditioner
    from puppetry.features.pool import FeaturePool
    from puppetry.profile import load_profile

    prof = load_profile(profile)
    spec = prof.feature_spec
    pool = FeaturePool(float(spec["fps"]), int(spec["window"]), float(spec["floor_y"]),
                       float(spec.get("exp_clip", 20.0)))
    sel = pool.indices(spec["names"])
    a_full = np.zeros((prof.num_dofs, pool.size))
    a_full[:, sel] = prof.a_dense()
    clf = MotionClassifier.from_arrays(prof.classifier)
    svm = clf.svm
    info = json.loads(prof.classifier.get("info_json", "{}"))
    # The profile's support vectors with their classes (standardized space) retrain an SVC of
    # the profile's size; a StandardScaler with the profile's statistics goes in front.
    labels = np.repeat(np.asarray(svm.classes), np.asarray(svm.n_support))
    svc = SVC(kernel="rbf", C=float(info.get("C", 10.0)), gamma=float(svm.gamma))
    svc.fit(svm.support_vectors, labels)
    scaler = StandardScaler()
    scaler.mean_, scaler.scale_ = np.asarray(svm.mean), np.asarray(svm.scale)
    scaler.var_ = scaler.scale_ ** 2
    scaler.n_features_in_ = svm.num_features
    scaler.n_samples_seen_ = 1
    w = pool.window
    full = pool.compile(np.arange(pool.size))
    mean, scale = np.asarray(svm.mean), np.asarray(svm.scale)
    clips = [(c.human_features - mean) / scale for c in prof.cycles]
    meta = {"svc_n_support": int(svc.n_support_.sum()), "pool_size": pool.size,
            "selected": len(sel), "profile_n_support": int(np.sum(svm.n_support))}

    def run() -> None:
        cond = JointConditioner()
        clf.reset()
        full.reset()
        queues = CycleQueues(len(prof.cycles), prof.fps, 2.0, 1.0, 0.5, rule="paper")
        blender = Blender(prof.dof_lower, prof.dof_upper)
        hist: list[np.ndarray] = []
        b = prof.b
        for sk in frames:
            p, _, _ = cond.step(sk.src_t_ns / 1e9, np.asarray(sk.pos).reshape(15, 3), np.asarray(sk.conf))
            if batch:
                hist.append(p)
                del hist[:-w]
                x_all = pool.evaluate(np.stack(hist))[-1]
            else:
                x_all = full.step(p)
            y_d = a_full @ x_all + b
            x = clf.features.step(p)
            label = svc.predict(scaler.transform(x[None]))[0]
            st = queues.update(int(label))
            if st.active >= 0:
                z = (x - mean) / scale
                k = int(np.argmin(np.sum((clips[st.active] - z) ** 2, axis=1)))
                cyc = prof.cycles[st.active]
                blender.step(y_d, cyc.creature_values[k], cyc.mask, st.weight)
            else:
                blender.step(y_d)

    return (lambda: run), meta


def timed_rounds(
    variants: dict[str, tuple[Callable[[], Callable[[], None]], int]], rounds: int, n: int
) -> tuple[dict[str, dict[str, float]], dict[str, list[float]]]:
    """frames/s of every variant, measured in interleaved rounds: (figures, per-round fps).

    ``variants``: name -> (make, passes per round); ``make()`` builds a fresh run (untimed),
    calling it runs the take once (timed). Each variant gets one untimed warm-up pass, then
    every round times each variant's passes in turn, so a change in the machine's load (other
    jobs) hits all of them alike instead of whichever ran last. Wall-clock (``perf_counter``)
    figures, plus the process CPU time (``process_time``: not counting time the scheduler gave
    to other processes) as ``cpu_us_per_frame``. Per round, the median frames/s of the round's
    passes (for paired speedups).
    """
    for make, _ in variants.values():
        make()()
    fps: dict[str, list[float]] = {k: [] for k in variants}
    cpu: dict[str, list[float]] = {k: [] for k in variants}
    per_round: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(rounds):
        for name, (make, passes) in variants.items():
            got = []
            for _ in range(passes):
                run = make()
                t, c = time.perf_counter(), time.process_time()
                run()
                t, c = time.perf_counter() - t, time.process_time() - c
                got.append(n / t)
                cpu[name].append(c / n * 1e6)
            fps[name] += got
            per_round[name].append(statistics.median(got))
    figures = {
        name: {"best_fps": round(max(fps[name]), 1), "median_fps": round(statistics.median(fps[name]), 1),
               "us_per_frame": round(1e6 / statistics.median(fps[name]), 1),
               "cpu_us_per_frame": round(statistics.median(cpu[name]), 1), "passes": len(fps[name])}
        for name in variants
    }
    return figures, per_round


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer rounds")
    ap.add_argument("--profile", type=Path, default=pr.PROFILE,
                    help="a mammoth profile to run (default: the stored test profile); with another "
                         "one the results go to lockstep-<name>.json")
    args = ap.parse_args()
    frames = pr.load_input()
    n = len(frames)
    rounds = 2 if args.quick else 5
    base_c, meta = baseline(frames, batch=False, profile=args.profile)
    base_b, _ = baseline(frames, batch=True, profile=args.profile)
    load_before = os.getloadavg()
    figures, per_round = timed_rounds({
        "ours": (ours(frames, args.profile), 3),
        "ours+capture": (ours_with_capture(frames, args.profile), 3),
        "baseline-compiled": (base_c, 1),
        "baseline-batch": (base_b, 1),
    }, rounds, n)
    ours_fps = figures["ours"]["median_fps"]
    for k in ("baseline-compiled", "baseline-batch"):
        figures[k]["speedup_x"] = round(ours_fps / figures[k]["median_fps"], 1)
        paired = [a / b for a, b in zip(per_round["ours"], per_round[k])]
        figures[k]["paired_speedup_x"] = round(statistics.median(paired), 1)
    load = [round(x, 2) for x in os.getloadavg()]
    print_table(figures, f"lockstep, {n} frames per pass, {rounds} interleaved rounds (frames/s; "
                         f"speedup = ours / baseline); loadavg {load}")
    ratios = {"lockstep_fps": ours_fps,
              "lockstep_speedup_vs_compiled_pool_x": figures["baseline-compiled"]["speedup_x"],
              "lockstep_speedup_vs_batch_pool_x": figures["baseline-batch"]["speedup_x"]}
    stored = args.profile.resolve() == pr.PROFILE.resolve()
    write_result("lockstep" if stored else f"lockstep-{args.profile.stem}", {
        "title": "in-process lockstep (mapping+classify+blend) vs paper-style baseline",
        "figures": figures, "ratios": ratios,
        "params": {"input": str(pr.INPUT.relative_to(common.REPO_DIR)), "frames": n,
                   "profile": str(args.profile),
                   "rounds": rounds, "loadavg_before": [round(x, 2) for x in load_before],
                   "loadavg_after": load, **meta},
    })


if __name__ == "__main__":
    main()
