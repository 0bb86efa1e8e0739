"""Contact sheets of a creature: its skinned mesh and skeleton in key poses, as one PNG.

One row of rest-pose views (three-quarter, side, front, top), rows of range-of-motion extremes
(lower and upper of the DOF groups that move the body most) and one row per cycle with frames
evenly spaced through it. Rendering is a small painter's-algorithm projector on matplotlib's
Agg backend rather than mplot3d: sorting and shading the triangles ourselves is several times
faster and gives orthographic views with one scale across panels, so poses compare by eye.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: no display, files only

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection, PolyCollection

from puppetry.rig.model import Creature, FloatArray
from puppetry.rig.rom import dof_groups

#: Light direction in camera space (from the upper left, towards the viewer).
_LIGHT = np.array([-0.45, 0.65, 0.62]) / np.linalg.norm([-0.45, 0.65, 0.62])
_AMBIENT = 0.38
_GROUND_COLOR = (0.80, 0.80, 0.78)
_SHADOW_COLOR = (0.62, 0.62, 0.60)
_BONE_COLOR = (0.10, 0.10, 0.12)


@dataclass(frozen=True)
class View:
    """An orthographic camera: azimuth about y from the creature's front (+z), elevation."""

    label: str
    azim_deg: float
    elev_deg: float

    def basis(self) -> FloatArray:
        """Rows: screen right, screen up, towards the viewer (model-space unit vectors)."""
        az, el = np.radians(self.azim_deg), np.radians(self.elev_deg)
        d = np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
        right = np.cross([0.0, 1.0, 0.0], d)
        if np.linalg.norm(right) < 1e-9:  # straight down: keep the creature's front up-screen
            right = np.array([-1.0, 0.0, 0.0]) if el > 0 else np.array([1.0, 0.0, 0.0])
        right = right / np.linalg.norm(right)
        return np.stack([right, np.cross(d, right), d])


THREE_QUARTER = View("three-quarter", 50.0, 22.0)
HIGH_THREE_QUARTER = View("high three-quarter", 40.0, 55.0)
SIDE = View("left side", 90.0, 0.0)
FRONT = View("front", 0.0, 0.0)
TOP = View("top", 180.0, 89.9)  # from above, the creature's front up-screen


@dataclass
class _Panel:
    title: str
    values: FloatArray  # (N,) DOF vector
    view: View
    row: int  # panels of a row share one framing, so motion within a row stays visible


def _rom_extremes(creature: Creature, n_groups: int) -> list[tuple[list[int], float]]:
    """Up to ``n_groups`` DOF groups whose extremes move the mesh most, one per joint.

    Ranked by the largest vertex displacement (deterministic, and it is what the eye sees).
    DOFs of the root joint are left out while others remain: they only move the whole body
    rigidly. One group per joint keeps, e.g., a leg's swing from hiding the trunk.
    """
    rest = creature.rest_values()
    base = creature.skin(rest)
    root = int(np.flatnonzero(creature.rig.parents < 0)[0])
    scored: list[tuple[list[int], float]] = []
    for group in dof_groups(creature.dofs):
        if creature.rig.index(creature.dofs[group[0]].joint) == root:
            continue
        moved = 0.0
        for attr in ("lower", "upper"):
            v = rest.copy()
            for i in group:
                v[i] = getattr(creature.dofs[i], attr)
            moved = max(moved, float(np.linalg.norm(creature.skin(v) - base, axis=1).max()))
        scored.append((group, moved))
    top: list[tuple[list[int], float]] = []
    joints: set[str] = set()
    for group, moved in sorted(scored, key=lambda s: -s[1]):
        joint = creature.dofs[group[0]].joint
        if joint not in joints and len(top) < n_groups:
            top.append((group, moved))
            joints.add(joint)
    return sorted(top, key=lambda s: s[0][0])  # back in DOF order, reads like the rig


def _panels(creature: Creature, frames_per_cycle: int, ncols: int) -> list[list[_Panel]]:
    rest = creature.rest_values()
    rows: list[list[_Panel]] = [
        [_Panel(f"rest ({v.label})", rest, v, 0) for v in (THREE_QUARTER, SIDE, FRONT, TOP)]
    ]
    extremes = _rom_extremes(creature, n_groups=ncols)  # two rows of lower/upper pairs
    for r in range(2):
        row: list[_Panel] = []
        for group, _ in extremes[r * ncols // 2 : (r + 1) * ncols // 2]:
            for attr in ("lower", "upper"):
                v = rest.copy()
                for i in group:
                    v[i] = getattr(creature.dofs[i], attr)
                d = creature.dofs[group[0]]
                name = d.name if len(group) == 1 else f"{d.name} (+pair)"
                row.append(
                    _Panel(
                        f"ROM {name}\n{attr} {getattr(d, attr):+.2f}", v, THREE_QUARTER, len(rows)
                    )
                )
        if row:
            rows.append(row)
    for clip in creature.cycles:
        frames = np.linspace(0, clip.num_frames, frames_per_cycle, endpoint=False).astype(int)
        # A swimmer's motion is mostly in the horizontal plane: look down on it more steeply.
        view = THREE_QUARTER if creature.ground_contact else HIGH_THREE_QUARTER
        rows.append(
            [
                _Panel(f"{clip.name} {k / frames_per_cycle:.2f}", clip.values[f], view, len(rows))
                for k, f in enumerate(frames)
            ]
        )
    return rows


def _dof_listing(creature: Creature) -> list[str]:
    """One line per DOF: name, tag, range."""
    return [f"{d.name} \u2192 {d.tag}  [{d.lower:+.2f}, {d.upper:+.2f}]" for d in creature.dofs]


def _draw(
    ax: Axes,
    creature: Creature,
    verts: FloatArray,
    joints: FloatArray,
    panel: _Panel,
) -> None:
    """Shaded mesh, ground shadow and skeleton of one pose, projected for ``panel.view``."""
    basis = panel.view.basis()
    tris = creature.mesh.triangles
    p = verts @ basis.T  # (V, 3): screen x, screen y, depth (bigger = nearer)
    tri_p = p[tris]  # (F, 3, 3)
    tri_w = verts[tris]
    normal = np.cross(tri_w[:, 1] - tri_w[:, 0], tri_w[:, 2] - tri_w[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    n_cam = normal @ basis.T
    facing = n_cam[:, 2] > -1e-6  # parts are closed, outward-wound: back faces are hidden
    if creature.ground_contact and panel.view.elev_deg > 1.0:
        # The shadow is the body's silhouette squashed onto y = 0, drawn under everything.
        flat = tri_w.copy()
        flat[..., 1] = 0.0
        shadow = (flat @ basis.T)[..., :2]
        ax.add_collection(
            PolyCollection(list(shadow), facecolors=_SHADOW_COLOR, edgecolors="none", zorder=1)
        )
    order = np.argsort(tri_p[facing, :, 2].mean(axis=1), kind="stable")  # far to near
    colors = creature.mesh.colors
    base = np.ones((len(tris), 3)) * 0.6 if colors is None else colors[tris][..., :3].mean(axis=1)
    shade = _AMBIENT + (1.0 - _AMBIENT) * np.clip(n_cam @ _LIGHT, 0.0, 1.0)
    face = np.clip(base * shade[:, None], 0.0, 1.0)
    ax.add_collection(
        PolyCollection(
            list(tri_p[facing][order][..., :2]),
            facecolors=face[facing][order],
            edgecolors=face[facing][order],
            linewidths=0.15,
            zorder=2,
        )
    )
    # The skeleton over the mesh, so the rig reads through the skin.
    jp = joints @ basis.T
    segs = [(jp[p_, :2], jp[j, :2]) for j, p_ in enumerate(creature.rig.parents) if p_ >= 0]
    ax.add_collection(
        LineCollection(segs, colors=_BONE_COLOR, linewidths=0.9, alpha=0.75, zorder=3)
    )
    ax.scatter(jp[:, 0], jp[:, 1], s=3, color=_BONE_COLOR, alpha=0.75, zorder=4, linewidths=0)


def _ground(ax: Axes, view: View, extent: float, center: FloatArray) -> None:
    """A faint ground grid at y = 0 around the creature, for scale and contact."""
    basis = view.basis()
    ticks = np.arange(-2, 3) * extent / 2.0
    lines = []
    for t in ticks:
        for p0, p1 in (
            ((center[0] + t, 0.0, center[2] - extent), (center[0] + t, 0.0, center[2] + extent)),
            ((center[0] - extent, 0.0, center[2] + t), (center[0] + extent, 0.0, center[2] + t)),
        ):
            lines.append(((np.array(p0) @ basis.T)[:2], (np.array(p1) @ basis.T)[:2]))
    ax.add_collection(LineCollection(lines, colors=_GROUND_COLOR, linewidths=0.6, zorder=0))


def draw_contact_sheet(
    creature: Creature,
    path: str | Path,
    frames_per_cycle: int = 6,
    dpi: int = 110,
) -> Path:
    """Render ``creature``'s contact sheet to ``path`` (PNG); returns the path."""
    out = Path(path)
    ncols = max(frames_per_cycle, 4)
    rows = _panels(creature, frames_per_cycle, ncols)
    values = np.stack([p.values for row in rows for p in row])
    verts = creature.skin(values)  # (P, V, 3), one batch for every panel
    joints = creature.joint_positions(values)
    # One scale for the whole sheet (the largest extent seen in any view), framing per row.
    extent = 0.0
    k = 0
    frames: list[tuple[FloatArray, FloatArray]] = []
    for row in rows:
        for p in row:
            q = verts[k] @ p.view.basis().T
            frames.append((q.min(axis=0), q.max(axis=0)))
            extent = max(extent, float((q.max(axis=0) - q.min(axis=0))[:2].max()))
            k += 1
    half = 0.56 * extent
    fig, axes = plt.subplots(
        len(rows), ncols, figsize=(2.5 * ncols, 2.55 * len(rows) + 0.6), squeeze=False
    )
    cycles = ", ".join(c.name for c in creature.cycles) or "none"
    fig.suptitle(
        f"{creature.name}: {creature.num_dofs} DOFs, {creature.rig.num_joints} joints, "
        f"{creature.mesh.num_vertices} vertices; cycles: {cycles}",
        fontsize=13,
        fontweight="bold",
    )
    # The rest row leaves panels free: list the DOFs there (name -> tag [range]).
    spare = ncols - len(rows[0])
    listing = _dof_listing(creature)
    per_col = int(np.ceil(len(listing) / max(spare, 1)))
    for c in range(spare):
        chunk = listing[c * per_col : (c + 1) * per_col]
        axes[0][len(rows[0]) + c].text(
            0.0,
            1.0,
            "\n".join(chunk),
            va="top",
            ha="left",
            fontsize=6.2,
            family="monospace",
            transform=axes[0][len(rows[0]) + c].transAxes,
        )
    k = 0
    for r, row in enumerate(rows):
        # Panels of one row share the row's framing (the union of their boxes).
        first = k
        lo = np.min([frames[first + i][0] for i in range(len(row))], axis=0)
        hi = np.max([frames[first + i][1] for i in range(len(row))], axis=0)
        for c in range(ncols):
            ax = axes[r][c]
            ax.set_axis_off()
            if c >= len(row):
                continue
            panel = row[c]
            if r == 0:  # rest views differ in direction: frame each on its own content
                lo_p, hi_p = frames[k]
            else:
                lo_p, hi_p = lo, hi
            center = 0.5 * (lo_p + hi_p)
            if creature.ground_contact:
                _ground(ax, panel.view, extent, joints[k][0])
            _draw(ax, creature, verts[k], joints[k], panel)
            ax.set_xlim(center[0] - half, center[0] + half)
            ax.set_ylim(center[1] - half, center[1] + half)
            ax.set_aspect("equal")
            ax.set_title(panel.title, fontsize=8)
            k += 1
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
