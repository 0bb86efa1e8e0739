"""Range-of-motion (calisthenics) clip generation from DOF ranges.

The paper's designer records a ROM take that moves every DOF through its range (section 4.1).
The generated clip visits, for each DOF group in turn, rest -> upper -> rest -> lower -> rest with
a smooth (cosine) ease, everything else held at rest. Symmetric DOF pairs move together, so a
designer mimics both sides at once, as one would by hand.
"""

from __future__ import annotations

import numpy as np

from puppetry.rig.model import Clip, Dof, FloatArray


def dof_groups(dofs: list[Dof]) -> list[list[int]]:
    """DOF indices grouped so that symmetric partners share a group, in DOF order."""
    index = {d.name: i for i, d in enumerate(dofs)}
    seen: set[int] = set()
    groups: list[list[int]] = []
    for i, d in enumerate(dofs):
        if i in seen:
            continue
        group = [i]
        if d.symmetric is not None and d.symmetric in index and index[d.symmetric] not in seen:
            group.append(index[d.symmetric])
        seen.update(group)
        groups.append(group)
    return groups


def _ease(n: int) -> FloatArray:
    """0 -> 1 -> 0 -> -1 -> 0 over n samples, smooth at the ends and extremes."""
    t = np.linspace(0.0, 1.0, n)
    return np.sin(2.0 * np.pi * t)


def generate_rom(
    dofs: list[Dof], fps: float = 30.0, seconds_per_group: float = 2.0, name: str = "rom"
) -> Clip:
    """A ROM clip moving each DOF group through rest, upper, rest, lower, rest in turn.

    The segment of group ``g`` spans frames ``[g * n, (g + 1) * n)`` with
    ``n = round(seconds_per_group * fps)``; :func:`rom_segments` returns those spans.
    """
    n = max(8, round(seconds_per_group * fps))
    groups = dof_groups(dofs)
    rest = np.array([d.rest for d in dofs])
    values = np.tile(rest, (n * len(groups), 1))
    s = _ease(n)
    for g, group in enumerate(groups):
        for i in group:
            d = dofs[i]
            up, lo = d.upper - d.rest, d.rest - d.lower
            seg = np.where(s >= 0.0, d.rest + s * up, d.rest + s * lo)
            values[g * n : (g + 1) * n, i] = seg
    return Clip(name=name, role="rom", fps=fps, values=values, mask=None)


def rom_segments(dofs: list[Dof], fps: float = 30.0, seconds_per_group: float = 2.0) -> list[tuple[list[int], int, int]]:
    """(dof indices, first frame, end frame) of each group's segment in :func:`generate_rom`."""
    n = max(8, round(seconds_per_group * fps))
    return [(g, k * n, (k + 1) * n) for k, g in enumerate(dof_groups(dofs))]
