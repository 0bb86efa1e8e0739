"""Build the shipped None prior (``puppetry/data/none_prior.npz``) from ReActIdle.

Real idle standing of people who are not the designer (weight shifts, fidgeting, looking
around), imported through the BVH importer at 30 Hz, the 15 joints in the stack's convention.
Only ReActIdle persons 000 and 002 go in: persons 003, 007 and 008 stay out for the benchmark's
false-trigger test on idle standing (bench/bench_real_people.py).

ReActIdle: MIT, Copyright (c) 2025 RSAIT (github.com/Enekoassets/ReActIdle); the notice ships
beside the data as ``puppetry/data/none_prior.LICENSE.txt``.

    .venv/bin/python scripts/make_none_prior.py [--data ../shared/data/reactidle]
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from puppetry.importers import load_performance

#: The ReActIdle takes of the prior (persons 000 and 002).
TAKES = ("000_genuine", "002_genuine", "002_acted")
FPS = 30.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "reactidle")
    ap.add_argument("-o", "--out", type=Path, default=REPO / "puppetry" / "data" / "none_prior.npz")
    args = ap.parse_args()
    arrays: dict[str, np.ndarray] = {}
    for name in TAKES:
        perf = load_performance(args.data / f"{name}.bvh", rate=FPS)
        pos = np.where(perf.valid[..., None], perf.positions, np.nan).astype(np.float32)
        arrays[f"reactidle_{name}"] = pos
        print(f"{name}: {pos.shape[0]} frames")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, fps=np.float64(FPS), **arrays)
    shutil.copy(args.data / "LICENSE.txt", args.out.with_name("none_prior.LICENSE.txt"))
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
