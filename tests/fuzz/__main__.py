"""``python -m tests.fuzz [--n 100000] [--seed 0] [--jobs 2] [--targets frames,profile,...]``

Runs every target with ``--n`` seeded inputs (split over ``--jobs`` processes, each shard with its
own seed), prints one table (target, inputs, accepted, rejections by reason, crashes) and writes
``bench/results/fuzz.json`` through ``bench.common.write_result``. Inputs that crashed are saved
under ``bench/results/fuzz-crashes/`` for reproduction. Exit code 1 if anything crashed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.common import RESULTS_DIR, print_table, write_result
from tests.fuzz.targets import TARGETS, Stats, run_target


def _shard(args: tuple[str, int, int]) -> Stats:
    name, n, seed = args
    return run_target(name, n, seed)


def _report(args: argparse.Namespace, jobs: int, totals: dict[str, Stats], wall: float, quiet: bool) -> None:
    """Print the table (unless ``quiet``) and write bench/results/fuzz.json (unless --no-write)."""
    figures: dict[str, dict[str, object]] = {}
    detail: dict[str, dict[str, object]] = {}
    crash_dir = RESULTS_DIR / "fuzz-crashes"
    for name, st in totals.items():
        rejected = st.rejected
        figures[name] = {
            "inputs": st.inputs,
            "accepted": st.accepted,
            "rejected": sum(rejected.values()),
            "reasons": len(rejected),
            "crashes": len(st.crashes),
            "cpu_s": round(st.seconds, 1),
        }
        kinds = Counter(f"{c.error.split(':')[0]} at {c.where}" for c in st.crashes)
        detail[name] = {
            "outcomes": dict(sorted(st.outcomes.items())),
            "rejected_by_reason": rejected,
            "strategies": dict(sorted(st.strategies.items())),
            "extra": dict(sorted(st.extra.items())),
            "crash_kinds": dict(kinds),
            "crash_examples": [
                {"index": c.index, "strategy": c.strategy, "error": c.error, "where": c.where}
                for c in st.crashes[:20]
            ],
        }
        if st.crashes:
            crash_dir.mkdir(parents=True, exist_ok=True)
            for c in st.crashes[:20]:
                (crash_dir / f"{name}-{c.index}-{c.strategy}.bin").write_bytes(c.data)
    if not quiet:
        print()
        print_table(figures, f"fuzz: {args.n} inputs per target, seed {args.seed}, {wall:.0f} s wall")
        for name, d in detail.items():
            print(f"{name}: rejected by reason:")
            for reason, count in d["rejected_by_reason"].items():  # type: ignore[attr-defined]
                print(f"    {reason:<24} {count}")
            for k, v in d["extra"].items():  # type: ignore[attr-defined]
                print(f"    ({k}: {v})")
            for k, v in d["crash_kinds"].items():  # type: ignore[attr-defined]
                print(f"    CRASH {v} x {k}")
    if not args.no_write:
        path = write_result("fuzz", {
            "figures": figures,
            "params": {"n": args.n, "seed": args.seed, "jobs": jobs, "targets": list(totals),
                       "wall_s": round(wall, 1)},
            "targets": detail,
        })
        if not quiet:
            print(f"wrote {path}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.fuzz", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000, help="inputs per target (default 100000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--targets", default=",".join(TARGETS))
    ap.add_argument("--no-write", action="store_true", help="do not write bench/results/fuzz.json")
    args = ap.parse_args(argv)
    names = [t for t in args.targets.split(",") if t]
    jobs = max(1, args.jobs)
    # Shards of at most 10k inputs: balanced over the workers, each reproducible from its seed.
    tasks = []
    for ti, name in enumerate(names):
        shards = max(1, -(-args.n // 10_000))
        for s in range(shards):
            n = args.n // shards + (1 if s < args.n % shards else 0)
            tasks.append((name, n, args.seed * 1_000_003 + ti * 1009 + s))
    t0 = time.perf_counter()
    totals = {name: Stats(name) for name in names}
    left = Counter(name for name, _, _ in tasks)
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for (name, _, _), st in zip(tasks, pool.map(_shard, tasks)):
            totals[name].merge(st)
            left[name] -= 1
            print(f"  {name}: {totals[name].inputs} inputs, {len(totals[name].crashes)} crashes", flush=True)
            if not left[name] and not args.no_write:
                # Written after every finished target, so a time-bounded run keeps what it did.
                _report(args, jobs, {k: v for k, v in totals.items() if not left[k]},
                        time.perf_counter() - t0, quiet=True)
    _report(args, jobs, totals, time.perf_counter() - t0, quiet=False)
    return 1 if any(st.crashes for st in totals.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
