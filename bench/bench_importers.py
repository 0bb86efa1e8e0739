"""Import speed of the real BVH files: parse, forward kinematics and conversion per file.

For each BVH file under ``../shared/data`` (CMU subject 131, ReActIdle) the whole
``load_performance`` call (read text, parse, FK of every node, joint map, facing and floor
estimation) is timed, best and median of ``--repeat`` runs, and reported as frames/s; the parse
alone (:func:`puppetry.importers.bvh.read_bvh`) and the rest (FK + conversion) are shown
separately, from the medians. ``to_frames`` (Performance -> Skeleton frames, the CLI's next
step) is timed once per file as well.

Usage: ``.venv/bin/python bench/bench_importers.py [--repeat N]``; writes
``bench/results/importers.json``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import common
from common import print_table, write_result

DATA_DIR = common.REPO_DIR.parent / "shared" / "data"
SETS = ("cmu-131", "reactidle")


def _time(fn: object, repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        out.append(time.perf_counter() - t0)
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the table and write the result file."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs per file (default 5)")
    args = ap.parse_args(argv)

    from puppetry.importers import load_performance
    from puppetry.importers.bvh import read_bvh

    files = sorted(p for s in SETS for p in (DATA_DIR / s).glob("*.bvh"))
    if not files:
        print(f"bench_importers: no BVH files under {DATA_DIR}", file=sys.stderr)
        return 1
    figures: dict[str, dict[str, float]] = {}
    total_frames = 0
    total_s = 0.0
    for path in files:
        perf = load_performance(path)  # warm-up (imports, caches)
        n = len(perf)
        full = _time(lambda p=path: load_performance(p), args.repeat)
        parse = _time(lambda p=path: read_bvh(p), args.repeat)
        frames = _time(perf.to_frames, 1)[0]
        med = statistics.median(full)
        total_frames += n
        total_s += med
        figures[f"{path.parent.name}/{path.name}"] = {
            "frames": n,
            "channels": read_bvh(path).num_channels,
            "import_ms": round(med * 1e3, 1),
            "import_fps": round(n / med),
            "best_fps": round(n / min(full)),
            "parse_fps": round(n / statistics.median(parse)),
            "fk_convert_fps": round(n / max(med - statistics.median(parse), 1e-9)),
            "to_frames_fps": round(n / frames),
        }
    figures["all files"] = {
        "frames": total_frames,
        "import_ms": round(total_s * 1e3, 1),
        "import_fps": round(total_frames / total_s),
    }
    title = (
        f"bench_importers: load_performance per BVH file, median of {args.repeat} runs "
        "(fps = motion frames per second of wall time)"
    )
    print_table(figures, title)
    path = write_result("importers", {"title": title, "repeat": args.repeat, "figures": figures})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
