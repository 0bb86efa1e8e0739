"""Per-frame compute of each puppetry service core (mapping, classify, blend), in microseconds.

The process-replay input (``tests/data/puppetry/input.mcap``: a naive user's 31 s mammoth take
at 30 Hz, with noise and dropped joints) is driven through fresh cores in lockstep, several
passes; every ``step`` call is timed on its own (``perf_counter_ns``): mapping ``step``
(conditioning, selected features, y = A x + b, the DirectPose), classify ``step``
(conditioning, classifier features, SVM, queues, nearest frame, both frames), blend
``add_direct`` + ``add_coupled`` (join, Eq. 7, smoothing, clamp, the CreaturePose). No bus
and no codec: what a service spends per frame besides its socket I/O.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_services.py [--quick] [--profile P]

``--profile``: another mammoth profile (a fresh ``puppet design fit`` of the example, say, to
time the classifier options the stored one predates, such as the template gate); its results
go to ``services-<name>.json``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import time
from pathlib import Path

import common
from common import print_table, summarize, write_result

from tests import process_replay as pr


def measure(passes: int, profile: Path = pr.PROFILE) -> dict[str, list[float]]:
    """Per-call times (us) of each core over ``passes`` lockstep passes of the input."""
    frames = pr.load_input()
    times: dict[str, list[float]] = {"mapping": [], "classify": [], "blend": []}
    clock = time.perf_counter_ns
    for _ in range(passes):
        mapping, classify, blend = pr.make_cores(profile)
        for sk in frames:
            t0 = clock()
            d = mapping.step(sk)
            t1 = clock()
            c, _ = classify.step(sk)
            t2 = clock()
            out = blend.add_direct(d, sk.t_ns)
            out += blend.add_coupled(c, sk.t_ns)
            t3 = clock()
            assert len(out) == 1
            times["mapping"].append((t1 - t0) / 1e3)
            times["classify"].append((t2 - t1) / 1e3)
            times["blend"].append((t3 - t2) / 1e3)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 passes instead of 8")
    ap.add_argument("--profile", type=Path, default=pr.PROFILE,
                    help="a mammoth profile to run (default: the stored test profile)")
    args = ap.parse_args()
    passes = 2 if args.quick else 8
    measure(1, args.profile)  # warm-up: imports, caches, the classifier's start-up self-check
    times = measure(passes, args.profile)
    figures = {}
    for name, t in times.items():
        s = summarize(t)
        figures[name] = {"p50_us": s["p50"], "p90_us": s["p90"], "p99_us": s["p99"], "mean_us": s["mean"],
                         "max_us": s["max"]}
    total = [a + b + c for a, b, c in zip(times["mapping"], times["classify"], times["blend"])]
    s = summarize(total)
    figures["all three"] = {"p50_us": s["p50"], "p90_us": s["p90"], "p99_us": s["p99"], "mean_us": s["mean"],
                            "max_us": s["max"]}
    print_table(figures, f"per-frame compute of the service cores ({len(total)} frames, us)")
    stored = args.profile.resolve() == pr.PROFILE.resolve()
    write_result("services" if stored else f"services-{args.profile.stem}", {
        "title": "per-frame compute of mapping, classify and blend cores (us)",
        "figures": figures,
        "params": {"input": str(pr.INPUT.relative_to(common.REPO_DIR)), "profile": str(args.profile),
                   "passes": passes,
                   "frames_per_pass": len(total) // passes},
    })


if __name__ == "__main__":
    main()
