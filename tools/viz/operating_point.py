"""The none_bias sweep as a picture (``puppet design evaluate --sweep-none-bias ... --plot``).

Left, the trade curve: false triggers (x) against mean cycle recall (y), one dot per bias,
labelled; the profile's own point and the chosen one are marked. Right, per cycle class its
recall and the false triggers against the bias. Matplotlib, Agg backend, headless.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: never open a window
import matplotlib.pyplot as plt

from puppetry.design.operating_point import OperatingPoint


def plot_sweep(points: Sequence[OperatingPoint], path: str | Path, profile_bias: float | None = None,
               chosen: OperatingPoint | None = None, title: str = "") -> Path:
    """Write the sweep's figure to ``path`` (PNG) and return the path."""
    if not points:
        raise ValueError("no operating points to plot")
    out = Path(path)
    bias = [p.none_bias for p in points]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10.0, 4.2), dpi=100)
    ft = [p.false_trigger_pct for p in points]
    rec = [p.cycle_recall for p in points]
    left.plot(ft, rec, "-o", color="#4c72b0", ms=4)
    step = max(1, math.ceil(len(points) / 12))  # label at most about a dozen dots
    for i, p in enumerate(points):
        if i % step == 0 or i == len(points) - 1:
            left.annotate(f"{p.none_bias:g}", (ft[i], rec[i]), textcoords="offset points",
                          xytext=(4, -10), fontsize=7, color="#333333")
    own = [p for p in points if profile_bias is not None and abs(p.none_bias - profile_bias) < 1e-9]
    if own:
        left.plot([own[0].false_trigger_pct], [own[0].cycle_recall], "s", ms=10, mfc="none",
                  mec="#dd8452", mew=2, label=f"profile's ({own[0].none_bias:g})")
    if chosen is not None:
        left.plot([chosen.false_trigger_pct], [chosen.cycle_recall], "*", ms=14, color="#55a868",
                  label=f"chosen ({chosen.none_bias:g})")
    left.set_xlabel("false triggers (% of None frames given a cycle)")
    left.set_ylabel("mean cycle recall (%)")
    left.set_title("trade curve, labelled by none_bias", fontsize=9)
    left.grid(alpha=0.3)
    if own or chosen is not None:
        left.legend(fontsize=7, loc="lower right")
    for name in points[0].recall:
        right.plot(bias, [p.recall[name] for p in points], "-", label=f"{name} recall")
    right.plot(bias, ft, "--", color="#c44e52", label="false triggers")
    if profile_bias is not None:
        right.axvline(profile_bias, color="#dd8452", lw=1, alpha=0.7)
    if chosen is not None:
        right.axvline(chosen.none_bias, color="#55a868", lw=1, alpha=0.7)
    right.set_xlabel("none_bias")
    right.set_ylabel("%")
    right.set_ylim(-2, 102)
    right.set_title("per class (raw decision)", fontsize=9)
    right.grid(alpha=0.3)
    right.legend(fontsize=7, loc="center right")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
