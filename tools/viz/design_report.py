"""The design report: Markdown with PNG plots (matplotlib, Agg backend, headless).

:func:`write_report` writes into a directory:

- ``report.md``: the fit's summary (takes and how each was aligned, time per stage), the direct
  mapping per DOF like the paper's Table 4 (every selected feature with its beta and each Eq. 1
  error term), feature-type frequencies like Table 3, the classifier (hyper-parameters, CV
  scores, the cross-validated confusion matrix) and the ROM check;
- ``table3.png``: feature-type frequencies as a bar chart;
- ``confusion.png``: the cross-validated confusion matrix as a heatmap (% of each true class);
- ``rom/<nn>-<dof>.png``: per DOF, y_D of the designer's ROM take against the ROM clip over the
  DOF's segment.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: never open a window
import matplotlib.pyplot as plt
import numpy as np

from puppetry.design.fit import FitReport


def _f(v: float, digits: int = 3) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _md_escape(s: str) -> str:
    return s.replace("|", "\\|")


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)[:60]


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def plot_table3(freq: dict[str, float], path: Path) -> None:
    """Horizontal bar chart of feature-type frequencies."""
    items = list(freq.items())
    fig, ax = plt.subplots(figsize=(6.0, 0.3 * max(3, len(items)) + 0.8), dpi=100)
    if items:
        names = [k for k, _ in items][::-1]
        vals = [100.0 * v for _, v in items][::-1]
        ax.barh(names, vals, color="#4c72b0")
        for y, v in enumerate(vals):
            ax.text(v, y, f" {v:.1f}%", va="center", fontsize=7)
    ax.set_xlabel("share of selected features (%)")
    ax.set_title("Feature types selected (Table 3)", fontsize=9)
    ax.tick_params(labelsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_confusion(pct: np.ndarray, counts: np.ndarray, labels: list[str], path: Path, title: str) -> None:
    """Heatmap of a row-normalised confusion matrix with % and counts in the cells."""
    k = len(labels)
    fig, ax = plt.subplots(figsize=(1.0 + 0.9 * k, 0.8 + 0.8 * k), dpi=100)
    shown = np.nan_to_num(pct, nan=0.0)
    im = ax.imshow(shown, vmin=0, vmax=100, cmap="Blues")
    for i in range(k):
        for j in range(k):
            txt = "-" if not np.isfinite(pct[i, j]) else f"{pct[i, j]:.0f}%\n({counts[i, j]})"
            ax.text(j, i, txt, ha="center", va="center", fontsize=7,
                    color="white" if shown[i, j] > 60 else "black")
    ax.set_xticks(range(k), labels, fontsize=8)
    ax.set_yticks(range(k), labels, fontsize=8)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_rom_dof(clip: np.ndarray, mapped: np.ndarray, fps: float, name: str, r: float, path: Path) -> None:
    """One DOF's ROM segment: the creature clip against y_D of the designer's take."""
    t = np.arange(clip.shape[0]) / fps
    fig, ax = plt.subplots(figsize=(3.4, 1.8), dpi=90)
    ax.plot(t, clip, color="black", lw=1.2, label="clip")
    ax.plot(t, mapped, color="#dd8452", lw=1.0, label="y_D")
    ax.set_title(f"{name}  (r = {_f(r)})", fontsize=8)
    ax.tick_params(labelsize=6)
    ax.set_xlabel("s", fontsize=6)
    ax.legend(fontsize=6, loc="best", frameon=False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_report(report: FitReport, out_dir: str | Path, profile_path: str | Path | None = None) -> Path:
    """Write ``report.md`` and its PNGs into ``out_dir``; returns the Markdown file's path."""
    out = Path(out_dir)
    (out / "rom").mkdir(parents=True, exist_ok=True)
    m = report.mapping
    lines: list[str] = [
        f"# Design report: {report.creature} ({report.designer})",
        "",
    ]
    if profile_path is not None:
        lines += [f"Profile: `{profile_path}`", ""]
    lines += [
        f"Classifier recipe **{report.recipe}**; {len(m.dof_names)} DOFs, "
        f"{len(m.feature_names)} input features in A; fit in {report.total_s:.2f} s "
        "(" + ", ".join(f"{k} {v:.2f} s" for k, v in report.timings.items()) + ").",
        "",
        "## Takes",
        "",
    ]
    lines += _table(
        ["file", "mimics", "frames", "fps", "filled joints %", "alignment", "aligned frames", "repetitions", "DTW cost"],
        [[_md_escape(Path(t.file).name), t.mimics, str(t.frames), f"{t.fps:g}", _f(t.missing_pct, 2),
          t.method, str(t.aligned_frames), str(t.repetitions), _f(t.cost)] for t in report.takes],
    )

    # Table 4
    lines += ["", "## Direct mapping per DOF (like Table 4)", "",
              ("Every selected feature (largest beta first; beta 0 = selected by Eq. 1 but given no "
              "weight by Eq. 6) with its Eq. 1 error E = 10 E_MM + 2.5 E_AO + E_SD + 10 E_ST "
              "(E_ST 0 for a DOF no cycle moves); E_select is the error the feature was selected by (the "
              "pair's joint error for a symmetric DOF, else E). First pick marked *."), ""]
    rows = []
    for rep in m.reports:
        feats = sorted(rep.selected, key=lambda s: -s.beta)
        if not feats:
            rows.append([_md_escape(rep.dof), "(none)", "", "", "", "", "", "", "", rep.solver])
            continue
        for k, s in enumerate(feats):
            star = "*" if s.name == rep.first_pick else ""
            rows.append([
                _md_escape(rep.dof) if k == 0 else "",
                f"`{_md_escape(s.name)}`{star}", _f(s.beta), _f(s.E_select), _f(s.E), _f(s.E_MM), _f(s.E_AO),
                _f(s.E_SD), _f(s.E_ST), rep.solver if k == 0 else "",
            ])
    lines += _table(["DOF", "feature", "beta", "E_select", "E", "E_MM", "E_AO", "E_SD", "E_ST", "solver"], rows)

    # Table 3
    freq = m.feature_type_frequencies()
    counts = m.feature_type_counts()
    plot_table3(freq, out / "table3.png")
    lines += ["", "## Feature types (like Table 3)", "",
              "Over all (DOF, selected feature) pairs.", ""]
    lines += _table(["feature type", "count", "frequency"],
                    [[_md_escape(k), str(counts[k]), f"{100 * v:.1f}%"] for k, v in freq.items()])
    lines += ["", "![feature types](table3.png)", ""]

    # classifier
    info = report.classifier_info
    lines += ["## Motion classifier", "",
              (f"Classes: {', '.join(report.classes)} and none. C = {info.get('C')}, "
              f"gamma = {info.get('gamma_per_dim')}/D; {info.get('n_samples')} training samples "
              f"({info.get('n_none')} None), {info.get('n_support')} support vectors; trained in "
              f"{info.get('train_s')} s."), ""]
    scores: dict[str, Any] = info.get("cv_scores", {}) or {}
    if scores:
        lines += ["Grid search (balanced accuracy over contiguous-block folds):", ""]
        lines += _table(["parameters", "CV score"], [[k, _f(float(v))] for k, v in scores.items()])
        lines.append("")
    pct = report.cv_confusion_pct()
    if pct is not None and report.cv_confusion is not None:
        labels = report.cv_labels
        plot_confusion(pct, report.cv_confusion, labels, out / "confusion.png",
                       "Cross-validated confusion (% of true class)")
        lines += [("Cross-validated confusion on the designer's takes (held-out time blocks; "
                  "rows true, columns predicted, % of the row):"), ""]
        lines += _table(["true \\ predicted", *labels],
                        [[lab, *(_f(v, 1) for v in pct[i])] for i, lab in enumerate(labels)])
        lines += ["", "![confusion](confusion.png)", ""]
    else:
        lines += ["(cross-validated confusion not computed)", ""]

    # ROM check
    lines += ["## ROM check", "",
              (f"y_D of the designer's ROM take against the ROM clip, per DOF over its segment; "
              f"median correlation {_f(report.median_rom_correlation())}."), ""]
    for i, name in enumerate(m.dof_names):
        s0, s1 = report.rom_segments[i]
        r = report.rom_correlation.get(name, math.nan)
        fname = f"rom/{i:02d}-{_safe(name)}.png"
        plot_rom_dof(report.rom_values[s0:s1, i], report.rom_mapped[s0:s1, i], report.fps, name, r, out / fname)
        lines.append(f"![{_md_escape(name)}]({fname})")
    lines.append("")
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
