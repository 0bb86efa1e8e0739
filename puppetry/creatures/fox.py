"""The Khronos glTF sample Fox as a puppetry creature.

The mesh, rig and animations come from ``Fox.glb`` (CC0 model by PixelMannen, CC-BY 4.0 rigging
and animation by @tomkranis, glTF conversion by @AsoboStudio and @scurest; see the data's
SOURCE.md), which is *not* shipped with the package: it is looked up in ``data_dir`` or in the
development layout's shared data, ``<repo>/../shared/data/fox``. The creature definition (26
DOFs, tags, symmetric pairs, the walk and run cycles and the generated ROM) is the sidecar
``fox.toml`` next to this module.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from puppetry.rig.gltf import load_animations
from puppetry.rig.model import Creature, FloatArray
from puppetry.rig.sidecar import load_creature, read_sidecar

__all__ = [
    "FOX_GLB",
    "SIDECAR",
    "default_data_dir",
    "find_fox_glb",
    "load_fox",
    "reproduction_error",
]

FOX_GLB = "Fox.glb"
#: The Fox's sidecar, shipped with the package.
SIDECAR = Path(__file__).with_name("fox.toml")


def default_data_dir() -> Path:
    """``<repo>/../shared/data/fox``: where the development layout keeps Fox.glb."""
    repo_root = Path(__file__).resolve().parents[2]
    return repo_root.parent / "shared" / "data" / "fox"


def find_fox_glb(data_dir: str | Path | None = None) -> Path:
    """Path of Fox.glb in ``data_dir`` (default :func:`default_data_dir`); clear error if absent."""
    base = Path(data_dir) if data_dir is not None else default_data_dir()
    path = base / FOX_GLB if base.is_dir() or base.suffix != ".glb" else base
    if not path.is_file():
        raise FileNotFoundError(
            f"Fox.glb not found at {path}. The Fox is not shipped with the package: put the "
            f"Khronos glTF sample Fox.glb there (see shared/data/fox/SOURCE.md) or pass "
            f"load_fox(data_dir=...)."
        )
    return path


def load_fox(data_dir: str | Path | None = None) -> Creature:
    """The Fox creature: Fox.glb (from ``data_dir`` or the shared data) with ``fox.toml``."""
    return load_creature(find_fox_glb(data_dir), SIDECAR)


def reproduction_error(
    creature: Creature, clip_name: str, data_dir: str | Path | None = None
) -> dict[str, float]:
    """How well a cycle's DOF values reproduce its source glTF animation.

    Forward kinematics of the clip's DOF values against the original animation's joint
    positions (all joints, same frames, metres after the sidecar's scale). Returns the maximum
    and mean joint position error, the maximum relative to the creature's size (the bind
    mesh's bounding-box diagonal), and the worst joint's index.
    """
    glb = find_fox_glb(data_dir)
    side = read_sidecar(SIDECAR)
    spec = next((c for c in side.cycles if c.name == clip_name), None)
    if spec is None or spec.animation is None:
        raise KeyError(f"{SIDECAR}: no cycle {clip_name!r} made from an animation")
    clip = creature.clip(clip_name)
    anim = load_animations(glb, fps=clip.fps)[spec.animation]
    a, b = spec.frames if spec.frames is not None else (0, anim.num_frames)
    local = anim.local[a:b].copy()
    local[..., :3, 3] *= side.scale  # the sidecar's unit scale (rigid joints: translations only)
    original = creature.rig.global_transforms(local)[..., :3, 3]
    reproduced: FloatArray = creature.joint_positions(clip.values)
    err = np.linalg.norm(original - reproduced, axis=-1)  # (frames, joints)
    size = float(np.linalg.norm(creature.mesh.vertices.max(0) - creature.mesh.vertices.min(0)))
    return {
        "max_m": float(err.max()),
        "mean_m": float(err.mean()),
        "max_relative": float(err.max() / size),
        "worst_joint": float(np.argmax(err.max(axis=0))),
    }
