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
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

# axis_angle_matrix and quat_to_matrix live in puppetry.rotations; imported from here too.
from puppetry.rotations import axis_angle_matrix, quat_to_matrix  # noqa: F401

if TYPE_CHECKING:
    import scipy.sparse as sp

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

DofKind = Literal["rot", "trans"]
ClipRole = Literal["rom", "cycle"]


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
        local = np.asarray(local)
        levels = self._levels()
        if local.ndim == 3 and len(levels) * 5 > self.num_joints:
            # Single pose: a per-joint loop writing 4x4 products in place has the least
            # overhead (~1 us per joint) unless the tree is very bushy.
            out = np.empty_like(local)
            for j, p in enumerate(self._parent_list()):
                if p < 0:
                    out[j] = local[j]
                else:
                    np.matmul(out[p], local[j], out=out[j])
            return out
        if len(levels) * 2 <= self.num_joints:
            # Batches over bushy trees: one batched matmul per depth level.
            out = np.empty_like(local)
            out[..., levels[0], :, :] = local[..., levels[0], :, :]
            for idx in levels[1:]:
                out[..., idx, :, :] = out[..., self.parents[idx], :, :] @ local[..., idx, :, :]
            return out
        out = np.empty_like(local)
        for j, p in enumerate(self._parent_list()):
            lj = local[..., j, :, :]
            out[..., j, :, :] = lj if p < 0 else out[..., p, :, :] @ lj
        return out

    def _parent_list(self) -> list[int]:
        return [int(p) for p in self.parents]

    def _levels(self) -> list[IntArray]:
        """Joint indices grouped by depth (roots first); cached per parents array."""
        cache = self.__dict__.get("_levels_cache")
        key = self.parents.tobytes()
        if cache is not None and cache[0] == key:
            return cache[1]
        depth = np.zeros(self.num_joints, dtype=np.int64)
        for j, p in enumerate(self.parents):
            depth[j] = 0 if p < 0 else depth[p] + 1
        levels = [np.nonzero(depth == d)[0] for d in range(int(depth.max(initial=0)) + 1)]
        self.__dict__["_levels_cache"] = (key, levels)
        return levels

    def rest_global(self) -> FloatArray:
        """Global transforms of the rest pose (J, 4, 4)."""
        return self.global_transforms(self.rest_local)


@dataclass
class VertexGroup:
    """A named set of mesh vertices: one body part of a generated creature.

    ``rigid`` parts (tusks, horns, claws, teeth) are skinned 100 % to ``joint``, so they keep
    their shape exactly in every pose: they turn with their bone and never bend.
    """

    name: str
    indices: IntArray  # (K,) vertex indices
    joint: int  # the joint the part hangs on
    rigid: bool = False


@dataclass
class Mesh:
    """A skinned triangle mesh in bind (mesh) space."""

    vertices: FloatArray  # (V, 3)
    triangles: IntArray  # (F, 3)
    joints: IntArray  # (V, 4) joint indices
    weights: FloatArray  # (V, 4), rows sum to 1
    normals: FloatArray | None = None  # (V, 3)
    colors: FloatArray | None = None  # (V, 3) or (V, 4), 0..1
    #: Body parts (generated creatures; empty for meshes loaded from glTF).
    groups: list[VertexGroup] = field(default_factory=list)

    def group(self, name: str) -> VertexGroup:
        """The vertex group ``name``; KeyError naming the groups otherwise."""
        for g in self.groups:
            if g.name == name:
                return g
        raise KeyError(
            f"no vertex group {name!r}; groups: {', '.join(g.name for g in self.groups)}"
        )

    @property
    def rigid_groups(self) -> list[VertexGroup]:
        """The groups skinned rigidly to one joint."""
        return [g for g in self.groups if g.rigid]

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
        # DOFs grouped by their rank on their joint (0 = the joint's first DOF, ...): each
        # group touches distinct joints, so a group composes in one batched matmul while the
        # per-joint DOF order is kept.
        rank: dict[int, int] = {}
        groups: list[list[int]] = []
        for i, j in enumerate(self._dof_joint):
            r = rank.get(int(j), 0)
            rank[int(j)] = r + 1
            if r == len(groups):
                groups.append([])
            groups[r].append(i)
        self._dof_groups = [np.array(g, dtype=np.int64) for g in groups]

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
        n = len(self.dofs)
        if n == 0:
            return local
        # All DOF transforms at once: Rodrigues for rotations, a shift for translations.
        rest = np.array([d.rest for d in self.dofs])
        axes = np.array([d.axis for d in self.dofs], dtype=np.float64)
        is_rot = np.array([d.kind == "rot" for d in self.dofs])
        unit = axes / np.where(is_rot, np.linalg.norm(axes, axis=1), 1.0)[:, None]
        off = v - rest  # (..., N)
        x, y, z = unit[:, 0], unit[:, 1], unit[:, 2]
        zero = np.zeros(n)
        k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(n, 3, 3)
        kk = k @ k
        rot_off = np.where(is_rot, off, 0.0)[..., None, None]
        m = np.zeros(batch + (n, 4, 4))
        m[..., :3, :3] = np.eye(3) + np.sin(rot_off) * k + (1.0 - np.cos(rot_off)) * kk
        m[..., :3, 3] = np.where(is_rot, 0.0, off)[..., None] * np.where(is_rot[:, None], 0.0, axes)
        m[..., 3, 3] = 1.0
        for g in self._dof_groups:
            j = self._dof_joint[g]
            local[..., j, :, :] = local[..., j, :, :] @ m[..., g, :, :]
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


def _skin_operator(mesh: Mesh) -> tuple[sp.csr_matrix, int]:
    """Sparse (V, 4 * J) operator ``A`` with ``A[v, 4 j + c] = sum of w_vk [x, y, z, 1]_c`` over
    the influences k of vertex v on joint j, so skinning is ``A @ stack_j(M_j[:3, :].T)``.

    Cached on the mesh. The key holds the arrays' identities and shapes and a weighted checksum
    of their contents, so in-place edits are seen too (the checksum costs ~2% of a skin call).
    """
    key = _skin_key(mesh)
    cached = mesh.__dict__.get("_skin_operator")
    if cached is not None and cached[0] == key:
        return cached[1], cached[2]
    # Imported here: scipy costs ~0.1 s of a service's start (the stage's restart budget is 1 s)
    # and only skinning in Python needs it.
    import scipy.sparse as sp

    v = np.asarray(mesh.vertices, dtype=np.float64)
    j = np.asarray(mesh.joints, dtype=np.int64)
    w = np.asarray(mesh.weights, dtype=np.float64)
    nv, nk = j.shape
    nj = int(j.max(initial=-1)) + 1
    vh = np.concatenate([v, np.ones((nv, 1))], axis=1)
    rows = np.repeat(np.arange(nv), nk * 4)
    cols = (4 * j[:, :, None] + np.arange(4)).reshape(-1)
    vals = (w[:, :, None] * vh[:, None, :]).reshape(-1)
    keep = vals != 0.0  # zero weights cost nothing
    a = sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(nv, 4 * max(nj, 1)))
    a.sum_duplicates()  # a joint listed twice for a vertex: weights add, as in the blend
    a.sort_indices()
    mesh.__dict__["_skin_operator"] = (key, a, nj)
    return a, nj


_CHECK_RNG = np.random.default_rng(20130721)
_check_vectors: dict[tuple[int, bool], np.ndarray] = {}


def _checksum(a: np.ndarray) -> float | int:
    """A weighted sum of ``a`` with fixed pseudo-random weights (order- and value-sensitive).

    Integer arrays use integer weights: converting them to float first would cost 5x more.
    """
    flat = np.ascontiguousarray(a).reshape(-1)
    is_int = flat.dtype.kind in "iu"
    r = _check_vectors.get((flat.size, is_int))
    if r is None:
        r = (
            _CHECK_RNG.integers(1, 1 << 20, flat.size)
            if is_int
            else _CHECK_RNG.random(flat.size) + 0.5
        )
        _check_vectors[(flat.size, is_int)] = r
    if is_int:
        return int(np.dot(flat.astype(np.int64, copy=False), r))
    return float(np.dot(flat.astype(np.float64, copy=False), r))


def _skin_key(mesh: Mesh) -> tuple[object, ...]:
    arrays = (mesh.vertices, mesh.joints, mesh.weights)
    return tuple((id(a), np.shape(a), _checksum(np.asarray(a))) for a in arrays)


def skin_vertices(mesh: Mesh, skin_matrices: FloatArray) -> FloatArray:
    """Deform ``mesh`` by per-joint skinning matrices (..., J, 4, 4) -> (..., V, 3).

    Linear blend skinning ``sum_k w_vk M_{j_vk} [v, 1]`` (weights used as given). Implemented
    as one sparse product with a cached operator (see :func:`_skin_operator`): ~16 nonzeros per
    vertex, all poses of a batch at once.
    """
    m = np.asarray(skin_matrices, dtype=np.float64)
    nj_m = m.shape[-3]
    a, nj = _skin_operator(mesh)
    if nj > nj_m:
        raise IndexError(f"mesh refers to joint {nj - 1} but only {nj_m} skinning matrices given")
    batch = m.shape[:-3]
    b = int(np.prod(batch, dtype=np.int64))
    # rhs[4 j + c, (pose, r)] = M_j[r, c]
    rhs = m[..., :nj, :3, :].reshape((b, nj, 3, 4)).transpose(1, 3, 0, 2).reshape(4 * nj, 3 * b)
    out = a @ np.ascontiguousarray(rhs)  # (V, 3 b)
    return out.reshape(-1, b, 3).transpose(1, 0, 2).reshape(batch + (mesh.num_vertices, 3))
