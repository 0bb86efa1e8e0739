"""The real-people benchmark's operating curves as a picture (``bench/bench_real_people.py``).

One panel per cycle set: false triggers on the users' other actions (x) against the mean
per-class accuracy of the raw decision (y), one dot per ``none_bias`` of the sweep, labelled,
for the zero-shot classifier and, where the run enrolled the users, the enrolled one. The shipped
bias is ringed, and the issue's target region (>= 90 %, <= 3 %) is shaded, so how far each curve
is from it can be seen at a glance. Matplotlib, Agg backend, headless.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: never open a window
import matplotlib.pyplot as plt

#: The issue's targets: mean per-class accuracy (%) at least, false triggers (%) at most.
TARGET_ACC = 90.0
TARGET_FALSE = 3.0


def _curve(rows: Sequence[Mapping[str, Any]]) -> tuple[list[float], list[float], list[float]]:
    pts = sorted(((float(r["none_bias"]), float(r["false_trigger_other_pct"]), float(r["class_accuracy_raw"]))
                  for r in rows), key=lambda p: p[0])
    return [p[0] for p in pts], [p[1] for p in pts], [p[2] for p in pts]


def curves_of(result: Mapping[str, Any]) -> dict[str, dict[str, list[Mapping[str, Any]]]]:
    """Per cycle set of a ``real_people.json`` document, its sweeps by kind (``zero-shot``,
    ``enrolled``); sets without a sweep are left out."""
    out: dict[str, dict[str, list[Mapping[str, Any]]]] = {}
    for name, s in result.get("sets", {}).items():
        kinds: dict[str, list[Mapping[str, Any]]] = {}
        zero = s.get("pooled", {}).get("none_bias_sweep")
        if zero:
            kinds["zero-shot"] = zero
        enrolled = s.get("enrolment", {}).get("enrolled", {}).get("none_bias_sweep")
        if enrolled:
            kinds["enrolled"] = enrolled
        if kinds:
            out[name] = kinds
    return out


def plot_operating_curves(result: Mapping[str, Any], path: str | Path, shipped_bias: float | None = None) -> Path:
    """Write the curves of a ``real_people.json`` document to ``path`` (PNG); ValueError when the
    document holds no sweep (a run older than the sweep, or ``--quick`` without one)."""
    sets = curves_of(result)
    if not sets:
        raise ValueError("no none_bias sweep in this result (run bench/bench_real_people.py without --quick)")
    out = Path(path)
    fig, axes = plt.subplots(1, len(sets), figsize=(4.6 * len(sets), 4.2), dpi=100, squeeze=False)
    colours = {"zero-shot": "#4c72b0", "enrolled": "#dd8452"}
    for ax, (name, kinds) in zip(axes[0], sets.items()):
        ax.fill_between([0.0, TARGET_FALSE], TARGET_ACC, 100.0, color="#55a868", alpha=0.25, lw=0,
                        label=f"target (>= {TARGET_ACC:g} %, <= {TARGET_FALSE:g} %)")
        for kind, rows in kinds.items():
            bias, ft, acc = _curve(rows)
            ax.plot(ft, acc, "-o", ms=4, color=colours.get(kind, "#333333"), label=kind)
            for b, x, y in zip(bias, ft, acc):
                ax.annotate(f"{b:g}", (x, y), textcoords="offset points", xytext=(4, -10), fontsize=7,
                            color="#333333")
                if shipped_bias is not None and abs(b - shipped_bias) < 1e-9:
                    ax.plot([x], [y], "o", ms=11, mfc="none", mec=colours.get(kind, "#333333"), mew=1.5)
        ax.set_title(name)
        ax.set_xlabel("false triggers on other actions (% of their frames)")
        ax.set_ylabel("mean per-class accuracy, raw (%)")
        ax.set_xlim(left=0.0)
        ax.set_ylim(top=100.0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    note = "labels: none_bias" + ("" if shipped_bias is None else f"; ringed: the shipped {shipped_bias:g}")
    fig.suptitle(f"Real people, leave-one-person-out: the operating curves ({note})", fontsize=10)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
