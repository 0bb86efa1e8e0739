"""The direct mapping driven by real people (UTD-MHAD, HDM05): rest offset, limits, amplitude.

The example mammoth profile (``tests/data/puppetry/mammoth.puppet``: ``puppet design example
mammoth --seed 0`` then ``puppet design fit``, the demo's profile) is driven by every person of
the real-people sets, frame by frame as the mapping service does
(:mod:`puppetry.design.real_mapping` has the protocol):

- how far from its rest pose the creature sits while a person stands at rest, with the
  designer's offset b (untuned) and with b re-solved from the person's own rest take (paper
  section 5.1), on standing frames the rest take did not use;
- the share of DOF values the mapping puts beyond the DOF limits during the cycle actions;
- the creature's motion amplitude per cycle action, and how much it differs between people.

Usage: ``.venv/bin/python bench/bench_real_mapping.py [--data DIR] [--quick]`` (``--quick``:
two people per set); writes ``bench/results/real_mapping.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import common
from common import print_table, write_result

DATA_DIR = common.REPO_DIR.parent / "shared" / "data"
PROFILE = common.REPO_DIR / "tests" / "data" / "puppetry" / "mammoth.puppet"
SETS = ("utd-arms", "utd-legs", "hdm05")


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the tables and write the result file."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA_DIR, help=f"shared data folder (default {DATA_DIR})")
    ap.add_argument("--profile", type=Path, default=PROFILE, help="puppet profile to drive (default: the example mammoth)")
    ap.add_argument("--quick", action="store_true", help="two people per set")
    args = ap.parse_args(argv)

    from puppetry.design import real_people as rp
    from puppetry.design.real_mapping import mapping_on_people
    from puppetry.profile import load_profile

    profile = load_profile(args.profile)
    figures: dict[str, dict[str, object]] = {}
    rest: dict[str, dict[str, object]] = {}
    sets: dict[str, object] = {}
    t0 = time.monotonic()
    loaded: dict[str, rp.Dataset] = {}
    for name in SETS:
        cset = rp.CYCLE_SETS[name]
        folder = args.data / cset.dataset
        if not folder.exists():
            print(f"bench_real_mapping: {folder} missing (expected the shared data folder; --data DIR)", file=sys.stderr)
            return 1
        if cset.dataset not in loaded:
            loaded[cset.dataset] = rp.load_dataset(cset.dataset, args.data)
        ds = loaded[cset.dataset]
        people = ds.people[:2] if args.quick else ds.people
        res = mapping_on_people(profile, ds, cset, people=people)
        s = res.summary()
        sets[name] = s
        print(f"{name}: {len(people)} people done ({time.monotonic() - t0:.0f} s)", flush=True)
        if f"{cset.dataset}: at rest" not in rest:  # the same standing frames for every set of a data set
            rest[f"{cset.dataset}: at rest"] = {
                "people": len(people),
                "clips": s["rest_offset_tuned_pct"]["clips"],
                "untuned_median_pct": s["rest_offset_untuned_pct"]["median"],
                "untuned_p90_pct": s["rest_offset_untuned_pct"]["p90"],
                "tuned_median_pct": s["rest_offset_tuned_pct"]["median"],
                "tuned_p90_pct": s["rest_offset_tuned_pct"]["p90"],
            }
        for action, a in s["cycles"].items():
            figures[f"{name}: {action}"] = {k: a[k] for k in ("amplitude_median_pct", "amplitude_max_over_min",
                                                              "beyond_limits_pct")}
    title = (f"bench_real_mapping: {profile.creature} profile ({args.profile.name}) driven by real people; "
             "% of each DOF's range")
    print_table(rest, title + ": standing at rest, designer's offset (untuned) and re-solved (tuned)")
    print_table(figures, title + ": cycle actions, rest-tuned")
    figures = {**rest, **figures}
    path = write_result("real_mapping", {"title": title, "profile": str(args.profile.name), "quick": args.quick,
                                         "figures": figures, "sets": sets,
                                         "total_s": round(time.monotonic() - t0, 1)})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
