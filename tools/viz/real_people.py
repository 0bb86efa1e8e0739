"""The real-people benchmark's operating curves as a picture (``bench/bench_real_people.py``).

One panel per cycle set: false triggers on the users' other actions (x) against the mean
per-class accuracy of the raw decision (y), one dot per ``none_bias`` of the sweep, labelled,
for the zero-shot classifier and, where the run enrolled the users, the enrolled one. Each
curve's own operating point is ringed: the sweep's point whose figures are the classifier's own
(the run's headline figures, which the sweep repeats exactly at the bias the classifier sits at),
and the issue's target region (>= 90 %, <= 3 %) is shaded, so how far each curve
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


#: One curve: its sweep rows and the classifier's own (accuracy, false triggers), if reported.
Curve = tuple[list[Mapping[str, Any]], tuple[float, float] | None]


def _own(figures: Mapping[str, Any]) -> tuple[float, float] | None:
    acc, ft = figures.get("class_accuracy_raw"), figures.get("false_trigger_other_pct")
    return None if acc is None or ft is None else (float(acc), float(ft))


def curves_of(result: Mapping[str, Any]) -> dict[str, dict[str, Curve]]:
    """Per cycle set of a ``real_people.json`` document, its curves by kind (``zero-shot``,
    ``enrolled``); sets without a sweep are left out."""
    out: dict[str, dict[str, Curve]] = {}
    for name, s in result.get("sets", {}).items():
        kinds: dict[str, Curve] = {}
        pooled = s.get("pooled", {})
        if pooled.get("none_bias_sweep"):
            kinds["zero-shot"] = (pooled["none_bias_sweep"], _own(pooled))
        enrolled = s.get("enrolment", {}).get("enrolled", {})
        if enrolled.get("none_bias_sweep"):
            kinds["enrolled"] = (enrolled["none_bias_sweep"], _own(enrolled))
        if kinds:
            out[name] = kinds
    return out


def own_point(curve: Curve) -> float | None:
    """The bias of the curve's own operating point (None when no sweep point has its figures)."""
    rows, own = curve
    if own is None:
        return None
    for b, ft, acc in zip(*_curve(rows)):
        if abs(acc - own[0]) < 0.006 and abs(ft - own[1]) < 0.006:  # both rounded to 0.01
            return b
    return None


def _panels(n: int) -> tuple[Any, Any]:
    """A figure with ``n`` side-by-side panels (one per cycle set)."""
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 4.2), dpi=100, squeeze=False)
    return fig, axes[0]


def _shade_target(ax: Any) -> None:
    ax.fill_between([0.0, TARGET_FALSE], TARGET_ACC, 100.0, color="#55a868", alpha=0.25, lw=0,
                    label=f"target (>= {TARGET_ACC:g} %, <= {TARGET_FALSE:g} %)")


def _finish_panel(ax: Any, name: str, max_false_pct: float | None = None) -> None:
    ax.set_title(name)
    ax.set_xlabel("false triggers on other actions (% of their frames)")
    ax.set_ylabel("mean per-class accuracy, raw (%)")
    if max_false_pct is None:
        ax.set_xlim(left=0.0)
    else:
        ax.set_xlim(0.0, max_false_pct)
    ax.set_ylim(top=100.0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")


def _save(fig: Any, title: str, out: Path) -> Path:
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_operating_curves(result: Mapping[str, Any], path: str | Path) -> Path:
    """Write the curves of a ``real_people.json`` document to ``path`` (PNG) and return it;
    ValueError when the document holds no sweep (a run older than the sweep)."""
    sets = curves_of(result)
    if not sets:
        raise ValueError("no none_bias sweep in this result (run bench/bench_real_people.py)")
    out = Path(path)
    fig, axes = _panels(len(sets))
    colours = {"zero-shot": "#4c72b0", "enrolled": "#dd8452"}
    for ax, (name, kinds) in zip(axes, sets.items()):
        _shade_target(ax)
        for kind, curve in kinds.items():
            bias, ft, acc = _curve(curve[0])
            colour = colours.get(kind, "#333333")
            mine = own_point(curve)
            label = kind if mine is None else f"{kind} (ringed: its own none_bias {mine:g})"
            ax.plot(ft, acc, "-o", ms=4, color=colour, label=label)
            for b, x, y in zip(bias, ft, acc):
                ax.annotate(f"{b:g}", (x, y), textcoords="offset points", xytext=(4, -10), fontsize=7,
                            color="#333333")
                if b == mine:
                    ax.plot([x], [y], "o", ms=11, mfc="none", mec=colour, mew=1.5)
        _finish_panel(ax, name)
    return _save(fig, "Real people, leave-one-person-out: the operating curves (labels: none_bias)", out)


def plot_ceiling(result: Mapping[str, Any], path: str | Path,
                 zero_shot: Mapping[str, Any] | None = None, max_false_pct: float = 20.0) -> Path:
    """Write the labelled-people ceiling (``real_people_ceiling.json``) to ``path`` (PNG): per
    cycle set, one curve per number of training people, and, from a ``real_people.json``
    document (``zero_shot``), the shipped one-designer curve for comparison; ValueError when the
    document holds no curve."""
    sets = {name: s for name, s in result.get("sets", {}).items() if s.get("curves")}
    if not sets:
        raise ValueError("no ceiling curve in this result (run bench/bench_real_people_ceiling.py)")
    shipped = curves_of(zero_shot) if zero_shot else {}
    out = Path(path)
    fig, axes = _panels(len(sets))
    cmap = plt.get_cmap("viridis")
    for ax, (name, s) in zip(axes, sets.items()):
        _shade_target(ax)
        curves = sorted(s["curves"], key=lambda c: int(c["training_people"]))
        for k, c in enumerate(curves):
            _, ft, acc = _curve(c["curve"])
            n = int(c["training_people"])
            ax.plot(ft, acc, "-o", ms=3, color=cmap(k / max(1, len(curves) - 1) * 0.85),
                    label=f"plain SVM, {n} labelled {'person' if n == 1 else 'people'}")
        if "zero-shot" in shipped.get(name, {}):
            _, ft, acc = _curve(shipped[name]["zero-shot"][0])
            ax.plot(ft, acc, "--s", ms=3, color="#c44e52", label="shipped, one designer (zero-shot)")
        _finish_panel(ax, name, max_false_pct)
    return _save(fig, "The labelled-people ceiling: the shipped features, trained on k other people's "
                 "labelled sessions", out)
