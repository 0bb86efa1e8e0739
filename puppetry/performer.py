"""Performer files: a performer's rest pose, for rest-pose tuning (paper section 5.1).

A new performer stands at rest for under a second; the median of those frames (robust to jitter
and to a frame or two of a swapped limb) is their rest pose. It is stored per performer as a
small versioned JSON file, and services select it at launch (``performer = "NAME"`` or a path):
mapping re-solves its offsets from it, classify uses it for body-size and rest normalisation.

Where files live: ``$PUPPET_PERFORMERS`` or ``~/.local/share/creature-puppetry/performers``.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from puppetry.human import INDEX, JOINTS, NUM_JOINTS

FORMAT = "creature-puppetry-performer"
VERSION = 1
FloatArray = NDArray[np.float64]


class PerformerError(ValueError):
    """A performer file or rest capture that cannot be used; the message says why."""


def performers_dir() -> Path:
    """Where named performer files are kept."""
    env = os.environ.get("PUPPET_PERFORMERS")
    return Path(env) if env else Path.home() / ".local" / "share" / "creature-puppetry" / "performers"


def performer_path(name_or_path: str) -> Path:
    """A performer name (``alice``) or a path (``./alice.json``) -> the file path."""
    p = Path(name_or_path)
    if p.suffix == ".json" or "/" in name_or_path:
        return p
    return performers_dir() / f"{name_or_path}.json"


def rest_pose_from_frames(positions: FloatArray, conf: FloatArray, min_conf: float = 0.3, min_frames: int = 5) -> FloatArray:
    """The rest pose (15, 3) from frames (T, 15, 3) of a performer standing still."""
    p = np.asarray(positions, dtype=np.float64)
    c = np.asarray(conf, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (NUM_JOINTS, 3):
        raise PerformerError(f"rest capture needs frames of shape (T, 15, 3), got {p.shape}")
    good = (c >= min_conf) & np.all(np.isfinite(p), axis=2)
    rest = np.empty((NUM_JOINTS, 3))
    for j in range(NUM_JOINTS):
        n = int(good[:, j].sum())
        if n < min_frames:
            raise PerformerError(
                f"rest capture: joint {JOINTS[j]} was tracked in only {n} of {len(p)} frames "
                f"(need {min_frames}); stand fully in view of the sensor and try again"
            )
        rest[j] = np.median(p[good[:, j], j], axis=0)
    motion = float(np.max(np.std(p[:, INDEX['torso']], axis=0)))
    if motion > 0.05:
        raise PerformerError(
            f"rest capture: the torso moved {motion * 100:.1f} cm (std); stand still and try again"
        )
    return rest


def save_performer(path: str | Path, name: str, rest_pose: FloatArray, extra: dict[str, Any] | None = None) -> Path:
    """Write a performer file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rest = np.asarray(rest_pose, dtype=np.float64)
    data = {
        "format": FORMAT,
        "version": VERSION,
        "name": name,
        "captured": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "joints": list(JOINTS),
        "rest_pose": rest.round(6).tolist(),
        "height_m": float(rest[:, 1].max() - rest[:, 1].min()),
        **(extra or {}),
    }
    path.write_text(json.dumps(data, indent=1))
    return path


def load_rest_pose(name_or_path: str) -> FloatArray:
    """The rest pose (15, 3) stored for a performer; :class:`PerformerError` otherwise."""
    path = performer_path(name_or_path)
    if not path.is_file():
        raise PerformerError(
            f"no performer file {path}; capture one with `puppet rest capture --performer NAME`"
        )
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise PerformerError(f"{path}: unreadable performer file ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise PerformerError(f"{path}: not a creature-puppetry performer file")
    if not isinstance(data.get("version"), int) or data["version"] > VERSION:
        raise PerformerError(f"{path}: performer file version {data.get('version')} is newer than this build reads")
    try:
        rest = np.asarray(data["rest_pose"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise PerformerError(f"{path}: rest_pose missing or not numeric") from None
    if rest.shape != (NUM_JOINTS, 3) or not np.all(np.isfinite(rest)):
        raise PerformerError(f"{path}: rest_pose must be 15 finite [x, y, z] rows")
    return rest
