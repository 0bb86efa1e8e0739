"""Input feature pool (paper Table 1): batch evaluation of all 2805 features, per-frame runtime.

Figures, on one core:

- ``batch_full``: :meth:`FeaturePool.evaluate` of the whole pool over a 300-frame take (the
  design phase), total milliseconds and microseconds per frame;
- ``compiled_<K>``: :meth:`CompiledFeatures.step` for K = 30 and 60 selected features, per frame
  in microseconds (the puppetry phase). Two selections each: ``typical`` (the kinds the paper's
  Table 3 reports being selected: absolute and root-coordinate positions, displacements, squares
  and exponentials of root-coordinate positions) and ``random`` (uniform over the pool, so every
  base kind, the angles and the derivatives are computed: the worst case);
- ``compiled_all``: the compiled evaluator over the whole pool, per frame.

The take is the real CMU 131_01 BVH resampled to 30 Hz if ``../shared/data`` is present,
extended to 300 frames by playing it back and forth, else a synthetic free-motion take.

Run: ``.venv/bin/python bench/bench_features.py [--quick]``; writes bench/results/features.json.
"""

from __future__ import annotations

import os

# One-core figures: BLAS/OpenMP thread pools must be pinned before numpy is imported.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from puppetry.features.pool import CompiledFeatures, FeaturePool

DATA = REPO.parent / "shared" / "data" / "cmu-131" / "131_01.bvh"
FRAMES = 300


def _take(frames: int) -> tuple[np.ndarray, str]:
    """(frames, 15, 3) positions: the real take (back and forth) or a synthetic one."""
    if DATA.is_file():
        from puppetry.importers import load_performance

        p = load_performance(DATA, rate=30).positions
        src = f"cmu-131/131_01.bvh @30Hz ({len(p)} frames, played back and forth)"
        while len(p) < frames:
            p = np.concatenate([p, p[::-1]])
        return p[:frames], src
    from puppetry.synth.body import preset
    from puppetry.synth.noise import NoiseConfig
    from puppetry.synth.takes import free_motion_take

    perf = free_motion_take(preset("designer"), frames / 30.0, np.random.default_rng(0),
                            noise=NoiseConfig.light())
    return perf.positions[:frames], "synthetic free motion (shared data missing)"


def _typical(pool: FeaturePool, k: int, rng: np.random.Generator) -> list[str]:
    kinds = ("abs_pos", "root_pos", "parent_disp", "ee_disp")
    cand = [d.name for d in pool.defs if not d.constant and (
        d.kind in kinds or (d.kind in ("sq", "exp") and d.base == "root_pos"))]
    return [cand[i] for i in rng.choice(len(cand), size=k, replace=False)]


def _time_step(c: CompiledFeatures, take: np.ndarray, repeat: int) -> dict[str, float]:
    """Per-frame step time (us): median and min over ``repeat`` passes of the take."""
    per: list[float] = []
    for _ in range(repeat):
        c.reset()
        t0 = time.perf_counter()
        for x in take:
            c.step(x)
        per.append((time.perf_counter() - t0) / len(take) * 1e6)
    return {"per_frame_us": round(statistics.median(per), 1), "min_us": round(min(per), 1)}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the figures and write the result file."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = ap.parse_args(argv)
    repeat = 3 if args.quick else 15

    take, source = _take(FRAMES)
    pool = FeaturePool()
    pool.evaluate(take[:10])  # warm up
    batch: list[float] = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        pool.evaluate(take)
        batch.append(time.perf_counter() - t0)
    med = statistics.median(batch)
    figures: dict[str, dict[str, Any]] = {
        "batch_full": {
            "features": pool.size,
            "frames": len(take),
            "total_ms": round(med * 1e3, 2),
            "per_frame_us": round(med / len(take) * 1e6, 1),
            "min_total_ms": round(min(batch) * 1e3, 2),
        }
    }
    rng = np.random.default_rng(1)
    for k in (30, 60):
        for label, names in (
            ("typical", _typical(pool, k, rng)),
            ("random", [pool.names[i] for i in rng.choice(pool.size, size=k, replace=False)]),
        ):
            c = pool.compile(names)
            figures[f"compiled_{k}_{label}"] = {"features": k, **_time_step(c, take, repeat)}
    figures["compiled_all"] = {
        "features": pool.size,
        **_time_step(pool.compile(range(pool.size)), take, max(1, repeat // 3)),
    }

    result = {"figures": figures, "params": {"take": source, "fps": pool.fps,
                                             "window": pool.window, "repeat": repeat}}
    try:
        from bench.common import print_table, write_result
    except ImportError:  # bench/common.py absent: print and write the JSON here
        print(json.dumps(figures, indent=2))
        out = REPO / "bench" / "results" / "features.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"name": "features", **result}, indent=2) + "\n")
    else:
        print_table(figures, title=f"feature pool ({source})")
        out = write_result("features", result)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
