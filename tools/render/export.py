"""A recorded performance as a glTF animation on the creature's rig, for editing in Blender.

:func:`take_clip` resamples the take's ``creature.pose`` values onto a constant-rate clock
(``t0 + k / fps`` from the first pose to the last, on the recorder's log time) and
:func:`export_take` writes it with :func:`puppetry.rig.gltf.save_creature_glb`: the
creature's mesh and skeleton plus one animation of per-joint rotation/translation keys at every
frame (LINEAR), which Blender imports as editable keyframes. The exact DOF values ride along in
the animation's ``extras`` so the take comes back losslessly into the stack.

Decisions:

- Resampling is linear between the two recorded poses around a keyframe time, and exact (no
  interpolation) when a pose lies within 1 us of it, so exporting at the recording's own rate
  reproduces the recorded values bit for bit. Poses are creature DOF values (angles within
  their limits), so linear interpolation of the values is the natural in-between.
- The default rate is the recording's pose rate (the median pose interval, rounded to a whole
  fps when within 0.1 %), so the keys coincide with the recorded poses.
- DOFs that the recorded profile does not drive are keyed at their rest value.
- :class:`~puppetry.rig.model.Clip` knows only the roles ``rom`` and ``cycle``: the take is
  stored as a ``cycle`` with an all-ones mask (every DOF plays), and its extras say so.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from puppetry.rig.gltf import save_creature_glb
from puppetry.rig.model import Clip
from tools.render.take import RigBinding, Take, frame_times

FloatArray = NDArray[np.float64]

_EXACT_NS = 1e3


def pose_rate(take: Take) -> float:
    """The take's pose rate in Hz (median interval; whole numbers within 0.1 % snapped)."""
    if take.num_poses < 2:
        return 30.0
    dt = float(np.median(np.diff(take.pose_t_ns))) / 1e9
    if dt <= 0:
        return 30.0
    fps = 1.0 / dt
    return float(round(fps)) if abs(fps - round(fps)) < 1e-3 * fps else fps


def resample(t_ns: NDArray[np.int64], values: FloatArray, at_ns: FloatArray) -> FloatArray:
    """Values (len(at), N) linearly interpolated at times ``at_ns`` (see module decisions)."""
    t = np.asarray(t_ns, dtype=np.float64)
    at = np.asarray(at_ns, dtype=np.float64)
    n = len(t)
    if n == 1:
        return np.repeat(values[:1], len(at), axis=0)
    i = np.clip(np.searchsorted(t, at, side="right") - 1, 0, n - 2)
    u = np.clip((at - t[i]) / (t[i + 1] - t[i]), 0.0, 1.0)
    out = values[i] + u[:, None] * (values[i + 1] - values[i])
    # Exact where a recorded pose is (within 1 us) at the key time.
    nearest = np.where(np.abs(at - t[i]) <= np.abs(at - t[i + 1]), i, i + 1)
    exact = np.abs(at - t[nearest]) <= _EXACT_NS
    out[exact] = values[nearest[exact]]
    return out


def take_clip(
    take: Take, binding: RigBinding, fps: float | None = None, name: str = "take"
) -> Clip:
    """The take as a :class:`Clip` of creature DOF values at a constant ``fps``."""
    rate = pose_rate(take) if fps is None else float(fps)
    if not rate > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    times = frame_times(int(take.pose_t_ns[0]), int(take.pose_t_ns[-1]), rate)
    values = resample(take.pose_t_ns, binding.full_values(take.pose_values), times)
    return Clip(
        name=name,
        role="cycle",
        fps=rate,
        values=values,
        mask=np.ones(binding.creature.num_dofs),
    )


def export_take(
    take: Take,
    binding: RigBinding,
    path: str | Path,
    *,
    fps: float | None = None,
    name: str | None = None,
    with_clips: bool = False,
) -> tuple[Path, Clip]:
    """Write the take as ``path`` (.glb); with ``with_clips`` the creature's own clips too.

    Returns the path and the exported clip. The animation is named ``name`` (default: the
    recording's file stem).
    """
    clip = take_clip(take, binding, fps, name or take.path.stem or "take")
    clips = [clip]
    if with_clips:
        clips += [c for c in binding.creature.clips if c.name != clip.name]
    out = save_creature_glb(binding.creature, Path(path), clips=clips, include_dof_values=True)
    return out, clip
