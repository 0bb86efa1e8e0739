"""Limits every importer applies, and the final check of an imported performance.

Each format module keeps its own parsing limits (line length, rows or frames) beside its parser;
the plausibility limits shared by all formats live here, so that every importer refuses the
same nonsense with the same message.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from puppetry.importers.errors import PerformanceImportError
from puppetry.performance import Performance

#: Largest time stamp (seconds) accepted: Unix-epoch seconds fit, and nanoseconds stay in int64.
MAX_TIME_S = 4.0e9
#: Highest frame rate accepted (Hz): beyond it the times are surely not in seconds.
MAX_FPS = 10_000.0
#: Largest |coordinate| accepted after conversion to metres (a sensor sees 0.5-8 m).
MAX_POSITION_M = 1_000.0


def check_performance(perf: Performance, path: str | Path) -> Performance:
    """Refuse an imported performance that no sensor could have produced; returns it."""
    t = perf.times_s
    if t.size and not (np.all(np.isfinite(t)) and float(np.max(np.abs(t))) <= MAX_TIME_S):
        bad = int(np.argmax(~np.isfinite(t) | (np.abs(t) > MAX_TIME_S)))
        raise PerformanceImportError(
            path, None,
            f"time stamp {t[bad]:g} s (frame {bad}) is beyond ±{MAX_TIME_S:g} s "
            "(MAX_TIME_S); times are seconds",
        )
    if not (math.isfinite(perf.fps) and 0 < perf.fps <= MAX_FPS):
        raise PerformanceImportError(
            path, None,
            f"frame rate {perf.fps:g} Hz is not in (0, {MAX_FPS:g}] (MAX_FPS): are the times "
            "in seconds, and do they differ from row to row?",
        )
    valid = perf.valid
    if t.size and not valid.any():
        raise PerformanceImportError(path, None, "no joint has a position in any frame: nothing to import")
    with np.errstate(invalid="ignore"):
        far = valid[..., None] & ~(np.abs(perf.positions) <= MAX_POSITION_M)
    if far.any():
        frame, joint, _ = (int(v) for v in np.argwhere(far)[0])
        raise PerformanceImportError(
            path, None,
            f"frame {frame}: a joint lies {float(np.max(np.abs(perf.positions[frame, joint]))):g} m from the "
            f"sensor, beyond MAX_POSITION_M = {MAX_POSITION_M:g} m (wrong units?)",
        )
    return perf
