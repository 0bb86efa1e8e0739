"""The creature rig model (pure, numpy).

A :class:`Creature` is what the paper's designer builds in Maya (section 4.1):

- a :class:`Rig`: joints with parents and rest (bind) local transforms;
- a skinned :class:`Mesh` (bind-space vertices, triangles, up to 4 joint weights per vertex);
- active :class:`Dof` s, the control handles: a rotation of one joint about an axis, or a
  translation along one, each with lower/upper/rest values, a tag (the most similar human joint,
  paper section 4.1) and an optional symmetric partner;
- :class:`Clip` s: one range-of-motion clip (role ``"rom"``) and 2-3 cyclic clips (role
  ``"cycle"``), each a matrix of DOF values over frames; a cycle has a DOF mask (1 = this DOF
  plays the cycle; paper Eq. 7's m).

DOF semantics: the local transform of a joint is its rest local transform followed by its DOFs'
transforms, in DOF order, each applied with the offset ``value - rest``. So the DOF vector
``creature.rest_values()`` reproduces the bind pose exactly, whatever the rest values are.
Rotation axes and translation directions are in the joint's own (rest local) frame; rotations
are in radians, translations in metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

DofKind = Literal["rot", "trans"]
ClipRole = Literal["rom", "cycle"]


def quat_to_matrix(q: FloatArray) -> FloatArray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) in glTF order x, y, z, w."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def axis_angle_matrix(axis: FloatArray, angle: FloatArray) -> FloatArray:
    """Rotation matrices (..., 3, 3) about the unit ``axis`` (3,) by ``angle`` (...,) radians."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    ang = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(ang), np.sin(ang)
    t = 1.0 - c
    x, y, z = a
    m = np.empty(ang.shape + (3, 3))
    m[..., 0, 0] = t * x * x + c
    m[..., 0, 1] = t * x * y - s * z
    m[..., 0, 2] = t * x * z + s * y
    m[..., 1, 0] = t * x * y + s * z
    m[..., 1, 1] = t * y * y + c
    m[..., 1, 2] = t * y * z - s * x
    m[..., 2, 0] = t * x * z - s * y
    m[..., 2, 1] = t * y * z + s * x
    m[..., 2, 2] = t * z * z + c
    return m


def trs_matrix(t: FloatArray, r: FloatArray, s: FloatArray) -> FloatArray:
    """4x4 matrices from translation (...,3), quaternion xyzw (...,4) and scale (...,3)."""
    t = np.asarray(t, dtype=np.float64)
    m = np.zeros(t.shape[:-1] + (4, 4))
    m[..., :3, :3] = quat_to_matrix(r) * np.asarray(s, dtype=np.float64)[..., None, :]
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


@dataclass
class Rig:
    """Joint hierarchy with rest (bind) local transforms.

    ``parents[j]`` < ``j`` for every non-root joint (topological order; loaders reorder), -1 for
    roots. ``rest_local`` is (J, 4, 4); ``inverse_bind`` is (J, 4, 4), mapping mesh space to the
    joint's bind space (as glTF's inverseBindMatrices).
    """

    joint_names: list[str]
    parents: IntArray
    rest_local: FloatArray
    inverse_bind: FloatArray

    def __post_init__(self) -> None:
        self.parents = np.asarray(self.parents, dtype=np.int64)
        j = len(self.joint_names)
        if self.parents.shape != (j,) or self.rest_local.shape != (j, 4, 4):
            raise ValueError("rig arrays disagree with the number of joints")
        for i, p in enumerate(self.parents):
            if p >= i:
                raise ValueError(f"joint {self.joint_names[i]!r}: parent must precede it")

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def index(self, name: str) -> int:
        """Index of joint ``name``; KeyError naming the known joints otherwise."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"no joint {name!r}; joints: {', '.join(self.joint_names)}") from None

    def global_transforms(self, local: FloatArray) -> FloatArray:
        """Global (model-space) transforms (..., J, 4, 4) from local ones (..., J, 4, 4)."""
        out = np.empty_like(local)
        for j, p in enumerate(self.parents):
            out[..., j, :, :] = local[..., j, :, :] if p < 0 else out[..., p, :, :] @ local[..., j, :, :]
        return out

    def rest_global(self) -> FloatArray:
        """Global transforms of the rest pose (J, 4, 4)."""
        return self.global_transforms(self.rest_local)


@dataclass
class Mesh:
    """A skinned triangle mesh in bind (mesh) space."""

    vertices: FloatArray  # (V, 3)
    triangles: IntArray  # (F, 3)
    joints: IntArray  # (V, 4) joint indices
    weights: FloatArray  # (V, 4), rows sum to 1
    normals: FloatArray | None = None  # (V, 3)
    colors: FloatArray | None = None  # (V, 3) or (V, 4), 0..1

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])


@dataclass
class Dof:
    """One active degree of freedom (a control handle, paper section 4.1)."""

    name: str
    joint: str
    kind: DofKind
    axis: tuple[float, float, float]
    lower: float
    upper: float
    rest: float = 0.0
    tag: str = "torso"  # the most similar human joint (puppetry.human.JOINTS)
    symmetric: str | None = None  # name of the mirrored partner DOF

    def __post_init__(self) -> None:
        if not self.lower <= self.rest <= self.upper:
            raise ValueError(
                f"DOF {self.name!r}: rest {self.rest} must lie within [{self.lower}, {self.upper}]"
            )
        if self.kind not in ("rot", "trans"):
            raise ValueError(f"DOF {self.name!r}: kind must be 'rot' or 'trans', not {self.kind!r}")


@dataclass
class Clip:
    """DOF values over time: the ROM clip or a cyclic clip with its DOF mask."""

    name: str
    role: ClipRole
    fps: float
    values: FloatArray  # (M, N) DOF values
    mask: FloatArray | None = None  # (N,) in 0..1; required for cycles

    @property
    def num_frames(self) -> int:
        return int(self.values.shape[0])

    @property
    def duration_s(self) -> float:
        return self.num_frames / self.fps


@dataclass
class Creature:
    """A rigged creature with its DOFs and clips; FK and skinning from DOF vectors."""

    name: str
    rig: Rig
    mesh: Mesh
    dofs: list[Dof]
    clips: list[Clip] = field(default_factory=list)
    ground_contact: bool = True  # False for a swimming shark

    def __post_init__(self) -> None:
        self._dof_joint = np.array([self.rig.index(d.joint) for d in self.dofs], dtype=np.int64)
        self._skin_cache: tuple[object, FloatArray] | None = None

    # -- DOF bookkeeping --------------------------------------------------------------------

    @property
    def num_dofs(self) -> int:
        return len(self.dofs)

    @property
    def dof_names(self) -> list[str]:
        return [d.name for d in self.dofs]

    def dof_index(self, name: str) -> int:
        for i, d in enumerate(self.dofs):
            if d.name == name:
                return i
        raise KeyError(f"no DOF {name!r}; DOFs: {', '.join(self.dof_names)}")

    def rest_values(self) -> FloatArray:
        return np.array([d.rest for d in self.dofs])

    def lower(self) -> FloatArray:
        return np.array([d.lower for d in self.dofs])

    def upper(self) -> FloatArray:
        return np.array([d.upper for d in self.dofs])

    def clip(self, name: str) -> Clip:
        for c in self.clips:
            if c.name == name:
                return c
        raise KeyError(f"no clip {name!r}; clips: {', '.join(c.name for c in self.clips)}")

    @property
    def rom(self) -> Clip | None:
        return next((c for c in self.clips if c.role == "rom"), None)

    @property
    def cycles(self) -> list[Clip]:
        return [c for c in self.clips if c.role == "cycle"]

    # -- kinematics ---------------------------------------------------------------------------

    def local_transforms(self, values: FloatArray) -> FloatArray:
        """Local joint transforms (..., J, 4, 4) for DOF vectors ``values`` (..., N)."""
        v = np.asarray(values, dtype=np.float64)
        batch = v.shape[:-1]
        local = np.broadcast_to(self.rig.rest_local, batch + self.rig.rest_local.shape).copy()
        for i, d in enumerate(self.dofs):
            j = self._dof_joint[i]
            off = v[..., i] - d.rest
            m = np.zeros(batch + (4, 4))
            if d.kind == "rot":
                m[..., :3, :3] = axis_angle_matrix(np.array(d.axis), off)
            else:
                m[..., :3, :3] = np.eye(3)
                m[..., :3, 3] = np.asarray(d.axis, dtype=np.float64) * off[..., None]
            m[..., 3, 3] = 1.0
            local[..., j, :, :] = local[..., j, :, :] @ m
        return local

    def global_transforms(self, values: FloatArray) -> FloatArray:
        """Global joint transforms (..., J, 4, 4) for DOF vectors (..., N)."""
        return self.rig.global_transforms(self.local_transforms(values))

    def joint_positions(self, values: FloatArray) -> FloatArray:
        """Joint positions (..., J, 3) for DOF vectors (..., N)."""
        return self.global_transforms(values)[..., :3, 3]

    def skin(self, values: FloatArray) -> FloatArray:
        """Linear blend skinning: deformed vertices (..., V, 3) for DOF vectors (..., N)."""
        skin_m = self.global_transforms(values) @ self.rig.inverse_bind  # (..., J, 4, 4)
        return skin_vertices(self.mesh, skin_m)


def skin_vertices(mesh: Mesh, skin_matrices: FloatArray) -> FloatArray:
    """Deform ``mesh`` by per-joint skinning matrices (..., J, 4, 4) -> (..., V, 3)."""
    m = skin_matrices[..., mesh.joints, :3, :]  # (..., V, 4, 3, 4)
    blended = np.einsum("vk,...vkij->...vij", mesh.weights, m)  # (..., V, 3, 4)
    return np.einsum("...vij,vj->...vi", blended[..., :3], mesh.vertices) + blended[..., 3]
