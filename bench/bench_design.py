"""Benchmark: the direct feature mapping fit (paper section 4.2.1) per built-in creature.

For each creature: synthetic designer takes (seed 0, the "designer" body), the full 2805-feature
pool evaluated on them, then :func:`puppetry.design.mapping.fit_direct_mapping` (all DOFs, all
features, the QPs), timed over several runs on one core. Also reported: the mapping's quality
on the designer's own ROM take (median / min correlation per DOF over its ROM segment), the
number of features in A, how many DOFs each solver solved, and the Table 3 type frequencies.
Writes bench/results/design_mapping.json.

Run: ``.venv/bin/python bench/bench_design.py``.
"""

from __future__ import annotations

import os

# One-core figures: BLAS/OpenMP thread pools must be pinned before numpy is imported.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import statistics
import time
from collections import Counter

import numpy as np
from common import print_table, write_result

from puppetry.creatures import CreatureUnavailableError, list_creatures, load_creature
from puppetry.design.mapping import cycle_data_from_take, fit_direct_mapping, rom_dof_segments
from puppetry.features.pool import FeaturePool
from puppetry.synth.body import PRESETS
from puppetry.synth.takes import designer_takes

RUNS = 5
BUDGET_S = 5.0


def bench_creature(
    name: str, pool: FeaturePool
) -> tuple[dict[str, float | str], dict[str, object]]:
    creature = load_creature(name)
    rom = creature.rom
    assert rom is not None
    takes = designer_takes(creature, PRESETS["designer"], np.random.default_rng(0))
    t0 = time.perf_counter()
    feats = {k: pool.evaluate(v.filled_positions()) for k, v in takes.items()}
    features_s = time.perf_counter() - t0
    cycles = [cycle_data_from_take(c, feats[c.name]) for c in creature.cycles]
    times = []
    mapping = None
    for _ in range(RUNS):
        t0 = time.perf_counter()
        mapping = fit_direct_mapping(creature, pool, feats["rom"], rom.values, cycles)
        times.append(time.perf_counter() - t0)
    assert mapping is not None
    y = mapping.apply(feats["rom"])
    segs = rom_dof_segments(creature, rom.num_frames)
    r = [
        float(np.corrcoef(y[s0:s1, i], rom.values[s0:s1, i])[0, 1])
        for i, (s0, s1) in enumerate(segs)
    ]
    solvers = Counter(rep.solver for rep in mapping.reports)
    used = [sum(1 for s in rep.selected if s.beta > 0) for rep in mapping.reports]
    row: dict[str, float | str] = {
        "dofs": float(creature.num_dofs),
        "fit_ms": 1000 * statistics.median(times),
        "fit_min_ms": 1000 * min(times),
        "features_ms": 1000 * features_s,
        "K": float(len(mapping.feature_names)),
        "used_per_dof": float(np.mean(used)),
        "rom_r_median": float(np.median(r)),
        "rom_r_min": float(np.min(r)),
        "solvers": ", ".join(f"{k} {v}" for k, v in sorted(solvers.items())),
    }
    extra: dict[str, object] = {
        "table3": mapping.feature_type_frequencies(),
        "table4": mapping.format_table4(),
        "rom_r": dict(zip(creature.dof_names, r)),
    }
    return row, extra


def main() -> None:
    pool = FeaturePool(fps=30.0)
    figures: dict[str, dict[str, float | str]] = {}
    details: dict[str, object] = {}
    for name in list_creatures():
        try:
            figures[name], details[name] = bench_creature(name, pool)
        except CreatureUnavailableError as exc:
            print(f"skipping {name}: {exc}")
    print_table(figures, f"Direct feature mapping fit, {pool.size} features, median of {RUNS} runs")
    slowest = max(float(f["fit_ms"]) for f in figures.values()) / 1000
    print(f"slowest fit {slowest:.3f} s (budget {BUDGET_S:.0f} s)")
    if "mammoth" in details:
        print("\nmammoth, Table 4 style:\n" + str(details["mammoth"]["table4"]))  # type: ignore[index]
    path = write_result(
        "design_mapping",
        {"figures": figures, "budget_s": BUDGET_S, "runs": RUNS, "details": details},
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
