"""glTF 2.0 import and export of creature rigs (pure: numpy + json + the file system).

Import (:func:`load_rig_and_mesh`, :func:`load_animations`, :func:`load_gltf`):

- ``.glb`` and ``.gltf`` files, with the binary chunk, base64 data URIs or external buffer files;
- one skin: the skin of the first skinned mesh node; every mesh node using that skin contributes
  its triangle primitives, merged into one :class:`~puppetry.rig.model.Mesh` in mesh space (the
  skinned node's own transform is ignored, as the glTF spec prescribes for skinned meshes);
- joints reordered topologically (parents before children, otherwise keeping the skin's order)
  and the vertices' joint indices remapped to that order;
- a joint's parent is its nearest ancestor node that is also a joint of the skin; transforms of
  intermediate (or ancestor) nodes that are not joints are folded into the joint's rest local
  transform, so that joint globals equal the glTF world transforms and skinning is unchanged;
- inverse bind matrices (identity when absent), rest local TRS from the nodes;
- JOINTS_n/WEIGHTS_n of any component type (u8/u16 joints; float or normalized u8/u16 weights);
  the four largest influences are kept and weights are normalised to sum to 1;
- normals (area-weighted vertex normals are computed when a primitive has none), COLOR_0;
- animations sampled at a fixed rate into joint-local transforms (STEP, LINEAR with slerp for
  rotations, and CUBICSPLINE).

Export (:func:`save_creature_glb`): a ``.glb`` with one node per joint (TRS), one skinned mesh
(positions, normals, JOINTS_0, WEIGHTS_0, COLOR_0, indices), inverseBindMatrices and each clip as
an animation with per-joint rotation and translation channels computed from the DOF values via
:meth:`Creature.local_transforms`, sampled at the clip's fps. Optionally the clip's exact DOF
values ride along in the animation's ``extras`` (``include_dof_values``), which lets
:mod:`puppetry.rig.sidecar` restore clips losslessly.

Animation -> DOF values (:func:`fit_dof_values`): see that function for the method.
"""

from __future__ import annotations

import base64
import json
import struct
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from puppetry.rig.model import (
    Clip,
    Creature,
    Dof,
    FloatArray,
    IntArray,
    Mesh,
    Rig,
    trs_matrix,
)
from puppetry.rotations import axis_angle_matrix

__all__ = [
    "GltfAsset",
    "GltfError",
    "SampledAnimation",
    "decompose_trs",
    "fit_dof_values",
    "load_animations",
    "load_gltf",
    "load_rig_and_mesh",
    "matrix_to_quat",
    "save_creature_glb",
    "slerp",
]

#: ``extras`` key under which :func:`save_creature_glb` stores a clip's DOF values.
EXTRAS_KEY = "puppetry"

_GLB_MAGIC = 0x46546C67  # "glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942

_COMPONENT_DTYPE: dict[int, type[np.generic]] = {
    5120: np.int8,
    5121: np.uint8,
    5122: np.int16,
    5123: np.uint16,
    5125: np.uint32,
    5126: np.float32,
}
_TYPE_SIZE = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}

# Sample times closer than this fraction of a key interval to a key are snapped onto it, so
# float32 key times (k / fps rounded) resample to exactly the stored keys.
_SNAP = 1e-3


class GltfError(ValueError):
    """A glTF file that cannot be read (or a creature that cannot be written) as a rig."""


# ---------------------------------------------------------------------------------------------
# Rotation helpers
# ---------------------------------------------------------------------------------------------


def matrix_to_quat(m: FloatArray) -> FloatArray:
    """Unit quaternions (..., 4), glTF order x, y, z, w with w >= 0, from rotations (..., 3, 3).

    Shepperd's method: pick the largest of w, x, y, z to divide by, so it is stable everywhere.
    """
    m = np.asarray(m, dtype=np.float64)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cand = np.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty(m.shape[:-2] + (4,))
    # Each branch gives the quaternion up to sign; computed for all, selected by k.
    s0 = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2.0
    q0 = np.stack(
        [
            (m[..., 2, 1] - m[..., 1, 2]) / s0,
            (m[..., 0, 2] - m[..., 2, 0]) / s0,
            (m[..., 1, 0] - m[..., 0, 1]) / s0,
            0.25 * s0,
        ],
        axis=-1,
    )
    s1 = np.sqrt(np.maximum(1.0 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], 1e-300)) * 2.0
    q1 = np.stack(
        [
            0.25 * s1,
            (m[..., 0, 1] + m[..., 1, 0]) / s1,
            (m[..., 0, 2] + m[..., 2, 0]) / s1,
            (m[..., 2, 1] - m[..., 1, 2]) / s1,
        ],
        axis=-1,
    )
    s2 = np.sqrt(np.maximum(1.0 + m[..., 1, 1] - m[..., 0, 0] - m[..., 2, 2], 1e-300)) * 2.0
    q2 = np.stack(
        [
            (m[..., 0, 1] + m[..., 1, 0]) / s2,
            0.25 * s2,
            (m[..., 1, 2] + m[..., 2, 1]) / s2,
            (m[..., 0, 2] - m[..., 2, 0]) / s2,
        ],
        axis=-1,
    )
    s3 = np.sqrt(np.maximum(1.0 + m[..., 2, 2] - m[..., 0, 0] - m[..., 1, 1], 1e-300)) * 2.0
    q3 = np.stack(
        [
            (m[..., 0, 2] + m[..., 2, 0]) / s3,
            (m[..., 1, 2] + m[..., 2, 1]) / s3,
            0.25 * s3,
            (m[..., 1, 0] - m[..., 0, 1]) / s3,
        ],
        axis=-1,
    )
    q = np.where(
        (k == 0)[..., None],
        q0,
        np.where((k == 1)[..., None], q1, np.where((k == 2)[..., None], q2, q3)),
    )
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0.0, -q, q)


def _nearest_rotation(m: FloatArray) -> FloatArray:
    """The rotation nearest (Frobenius) to each 3x3 matrix (polar decomposition via SVD)."""
    u, _, vt = np.linalg.svd(m)
    r = u @ vt
    # Reflections are turned into the nearest proper rotation.
    det = np.linalg.det(r)
    if np.any(det < 0):
        u = u.copy()
        u[det < 0, :, 2] *= -1.0
        r = u @ vt
    return r


def decompose_trs(m: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Translation (..., 3), quaternion xyzw (..., 4) and scale (..., 3) of 4x4 matrices.

    Scale is the column norms of the linear part (exact for T*R*S matrices without shear; a
    negative determinant flips the sign of the x scale). The rotation is the nearest rotation to
    the unscaled linear part, which is the best TRS approximation when there is shear.
    """
    m = np.asarray(m, dtype=np.float64)
    lin = m[..., :3, :3]
    s = np.linalg.norm(lin, axis=-2)
    det = np.linalg.det(lin)
    s[..., 0] = np.where(det < 0, -s[..., 0], s[..., 0])
    r = _nearest_rotation(lin / np.where(s == 0.0, 1.0, s)[..., None, :])
    return m[..., :3, 3].copy(), matrix_to_quat(r), s


def slerp(q0: FloatArray, q1: FloatArray, u: FloatArray) -> FloatArray:
    """Spherical linear interpolation of unit quaternions (..., 4) along the shorter arc."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0.0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-8
    safe = np.where(small, 1.0, sin_t)
    a = np.where(small, 1.0 - u, np.sin((1.0 - u) * theta) / safe)
    b = np.where(small, u, np.sin(u * theta) / safe)
    q = a * q0 + b * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _rotation_log(r: FloatArray) -> FloatArray:
    """Rotation vectors (..., 3) (axis * angle, angle in [0, pi]) of rotations (..., 3, 3)."""
    q = matrix_to_quat(r)  # w >= 0
    v = q[..., :3]
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(n, q[..., 3:4])
    # angle / n -> 2 as n -> 0; both forms agree there.
    return v * np.where(n > 1e-12, angle / np.where(n > 1e-12, n, 1.0), 2.0)


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


@dataclass
class SampledAnimation:
    """A glTF animation sampled at a fixed rate into joint-local transforms (no DOFs involved).

    ``local[t, j]`` is joint ``j``'s local transform (rig joint order) at ``times[t]``; joints the
    animation does not drive keep their rest local transform. ``dof_names``/``dof_values`` are
    the exact DOF values stored by :func:`save_creature_glb` with ``include_dof_values``, if any.
    """

    name: str
    fps: float
    times: FloatArray  # (T,)
    local: FloatArray  # (T, J, 4, 4)
    animated_joints: list[int]  # joints with at least one channel
    dof_names: list[str] | None = None
    dof_values: FloatArray | None = None  # (M, N) at the stored clip fps
    dof_fps: float | None = None
    role: str | None = None

    @property
    def num_frames(self) -> int:
        return int(self.times.shape[0])


def _read_glb(data: bytes, path: Path) -> tuple[dict[str, Any], bytes | None]:
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != _GLB_MAGIC:
        raise GltfError(f"{path}: not a GLB file (bad magic)")
    if version != 2:
        raise GltfError(f"{path}: GLB version {version} is not supported (need 2)")
    offset, doc, blob = 12, None, None
    while offset + 8 <= min(length, len(data)):
        clen, ctype = struct.unpack_from("<II", data, offset)
        chunk = data[offset + 8 : offset + 8 + clen]
        if ctype == _CHUNK_JSON and doc is None:
            doc = json.loads(chunk.decode("utf-8"))
        elif ctype == _CHUNK_BIN and blob is None:
            blob = bytes(chunk)
        offset += 8 + clen + (-clen % 4)
    if doc is None:
        raise GltfError(f"{path}: GLB without a JSON chunk")
    return doc, blob


class GltfAsset:
    """A parsed glTF document with its buffers, giving typed access to accessors and nodes."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"glTF file not found: {self.path}")
        data = self.path.read_bytes()
        blob: bytes | None = None
        if data[:4] == b"glTF":
            self.doc, blob = _read_glb(data, self.path)
        else:
            try:
                self.doc = json.loads(data.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as e:
                raise GltfError(f"{self.path}: neither GLB nor glTF JSON ({e})") from None
        version = str(self.doc.get("asset", {}).get("version", ""))
        if not version.startswith("2"):
            raise GltfError(f"{self.path}: glTF version {version!r} is not supported (need 2.x)")
        self.buffers: list[bytes] = []
        for i, b in enumerate(self.doc.get("buffers", [])):
            uri = b.get("uri")
            if uri is None:
                if blob is None:
                    raise GltfError(f"{self.path}: buffer {i} has no uri and there is no GLB chunk")
                self.buffers.append(blob)
            elif uri.startswith("data:"):
                self.buffers.append(base64.b64decode(uri.split(",", 1)[1]))
            else:
                ext = self.path.parent / urllib.parse.unquote(uri)
                if not ext.is_file():
                    raise GltfError(f"{self.path}: external buffer {uri!r} not found at {ext}")
                self.buffers.append(ext.read_bytes())
        self.nodes: list[dict[str, Any]] = self.doc.get("nodes", [])
        self.parent_of = [-1] * len(self.nodes)
        for i, n in enumerate(self.nodes):
            for c in n.get("children", []):
                self.parent_of[c] = i

    # -- accessors -----------------------------------------------------------------------------

    def _view_array(
        self, view_index: int, byte_offset: int, dtype: np.dtype[Any], count: int, ncomp: int
    ) -> np.ndarray:
        view = self.doc["bufferViews"][view_index]
        buf = self.buffers[view["buffer"]]
        start = view.get("byteOffset", 0) + byte_offset
        item = dtype.itemsize
        stride = view.get("byteStride") or item * ncomp
        if count == 0:
            return np.zeros((0, ncomp), dtype=dtype)
        end = start + stride * (count - 1) + item * ncomp
        if end > len(buf):
            raise GltfError(f"{self.path}: bufferView {view_index} reads past its buffer")
        arr = np.ndarray(
            shape=(count, ncomp), dtype=dtype, buffer=buf, offset=start, strides=(stride, item)
        )
        return arr.copy()

    def accessor(self, index: int, *, normalize: bool = True) -> np.ndarray:
        """Accessor ``index`` as an array (count, ncomp) (float64 if normalized or float)."""
        acc = self.doc["accessors"][index]
        dtype = np.dtype(_COMPONENT_DTYPE[acc["componentType"]]).newbyteorder("<")
        ncomp = _TYPE_SIZE[acc["type"]]
        count = int(acc["count"])
        if acc["type"] in ("MAT2", "MAT3") and dtype.itemsize < 4:
            # Those layouts pad each column to 4 bytes; no rig data uses them.
            raise GltfError(f"{self.path}: accessor {index}: padded {acc['type']} not supported")
        if "bufferView" in acc:
            arr = self._view_array(acc["bufferView"], acc.get("byteOffset", 0), dtype, count, ncomp)
        else:
            arr = np.zeros((count, ncomp), dtype=dtype)
        sparse = acc.get("sparse")
        if sparse:
            n = int(sparse["count"])
            idt = np.dtype(_COMPONENT_DTYPE[sparse["indices"]["componentType"]]).newbyteorder("<")
            idx = self._view_array(
                sparse["indices"]["bufferView"], sparse["indices"].get("byteOffset", 0), idt, n, 1
            )[:, 0]
            vals = self._view_array(
                sparse["values"]["bufferView"],
                sparse["values"].get("byteOffset", 0),
                dtype,
                n,
                ncomp,
            )
            arr[idx.astype(np.int64)] = vals
        if normalize and acc.get("normalized", False):
            info = np.iinfo(dtype)
            out = arr.astype(np.float64) / float(info.max)
            return np.maximum(out, -1.0) if info.min < 0 else out
        if dtype == np.float32:
            return arr.astype(np.float64)
        return arr

    # -- nodes ---------------------------------------------------------------------------------

    def node_trs(self, i: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Rest translation, rotation (xyzw) and scale of node ``i`` (a matrix is decomposed)."""
        n = self.nodes[i]
        if "matrix" in n:
            m = np.asarray(n["matrix"], dtype=np.float64).reshape(4, 4).T  # column-major
            return decompose_trs(m)
        return (
            np.asarray(n.get("translation", [0.0, 0.0, 0.0]), dtype=np.float64),
            np.asarray(n.get("rotation", [0.0, 0.0, 0.0, 1.0]), dtype=np.float64),
            np.asarray(n.get("scale", [1.0, 1.0, 1.0]), dtype=np.float64),
        )

    def node_matrix(self, i: int) -> FloatArray:
        n = self.nodes[i]
        if "matrix" in n:
            return np.asarray(n["matrix"], dtype=np.float64).reshape(4, 4).T
        return trs_matrix(*self.node_trs(i))


@dataclass
class _Skeleton:
    """How the skin's joints map onto rig joints (shared by mesh and animation loading)."""

    nodes: list[int]  # node index of each rig joint (rig order)
    skin_to_rig: IntArray  # skin joint index -> rig joint index
    parents: IntArray
    prefix: FloatArray  # (J, 4, 4): non-joint nodes between the parent joint and the joint
    names: list[str]


def _skinned_nodes(asset: GltfAsset) -> tuple[int, list[int]]:
    """The skin to use and the mesh nodes skinned with it."""
    skinned = [i for i, n in enumerate(asset.nodes) if "mesh" in n and "skin" in n]
    if not skinned:
        raise GltfError(f"{asset.path}: no skinned mesh node (a node with both mesh and skin)")
    skin = asset.nodes[skinned[0]]["skin"]
    return skin, [i for i in skinned if asset.nodes[i]["skin"] == skin]


def _skeleton(asset: GltfAsset, skin_index: int) -> _Skeleton:
    skin = asset.doc["skins"][skin_index]
    joints: list[int] = list(skin["joints"])
    joint_set = set(joints)

    def joint_parent(node: int) -> int:
        p = asset.parent_of[node]
        while p >= 0 and p not in joint_set:
            p = asset.parent_of[p]
        return p

    # Topological order that keeps the skin's order where it already is one: emit each joint
    # after (recursively) emitting its parent joint.
    order: list[int] = []
    placed: set[int] = set()

    def place(node: int) -> None:
        if node in placed:
            return
        p = joint_parent(node)
        if p >= 0:
            place(p)
        placed.add(node)
        order.append(node)

    for n in joints:
        place(n)
    rig_index = {n: k for k, n in enumerate(order)}
    parents = np.array([rig_index.get(joint_parent(n), -1) for n in order], dtype=np.int64)
    prefix = np.tile(np.eye(4), (len(order), 1, 1))
    for k, n in enumerate(order):
        # Product of the non-joint nodes strictly between the parent joint and this joint (all
        # ancestors for a root joint), so joint globals equal glTF world transforms.
        stop = joint_parent(n)
        p = asset.parent_of[n]
        m = np.eye(4)
        while p >= 0 and p != stop:
            m = asset.node_matrix(p) @ m
            p = asset.parent_of[p]
        prefix[k] = m
    names: list[str] = []
    seen: set[str] = set()
    for n in order:
        base = asset.nodes[n].get("name") or f"node{n}"
        name, c = base, 1
        while name in seen:  # rig.index needs unique names
            c += 1
            name = f"{base}.{c}"
        seen.add(name)
        names.append(name)
    skin_to_rig = np.array([rig_index[n] for n in joints], dtype=np.int64)
    return _Skeleton(order, skin_to_rig, parents, prefix, names)


def _vertex_normals(v: FloatArray, tri: IntArray) -> FloatArray:
    """Area-weighted vertex normals (unit; +y for vertices on no or degenerate triangles)."""
    fn = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, tri[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    out = np.where(length > 1e-20, n / np.where(length > 1e-20, length, 1.0), 0.0)
    out[length[:, 0] <= 1e-20] = (0.0, 1.0, 0.0)
    return out


def _triangles(mode: int, idx: IntArray, path: Path) -> IntArray | None:
    """Triangle list from a primitive's indices; None for points/lines (not a surface)."""
    if mode == 4:
        return idx[: len(idx) // 3 * 3].reshape(-1, 3)
    if mode == 5:  # strip: alternate winding to keep orientation consistent
        k = np.arange(len(idx) - 2)
        even = k % 2 == 0
        a = idx[k]
        b = np.where(even, idx[k + 1], idx[k + 2])
        c = np.where(even, idx[k + 2], idx[k + 1])
        return np.stack([a, b, c], axis=1)
    if mode == 6:  # fan
        k = np.arange(1, len(idx) - 1)
        return np.stack([np.full_like(k, idx[0]), idx[k], idx[k + 1]], axis=1)
    if mode in (0, 1, 2, 3):
        return None
    raise GltfError(f"{path}: unknown primitive mode {mode}")


def _primitive_influences(
    asset: GltfAsset, attrs: dict[str, int], n: int, skel: _Skeleton
) -> tuple[IntArray, FloatArray]:
    """The 4 strongest (rig joint, weight) pairs per vertex, weights normalised."""
    sets = sorted(int(k.split("_")[1]) for k in attrs if k.startswith("JOINTS_"))
    if not sets:
        raise GltfError(f"{asset.path}: a skinned primitive has no JOINTS_0")
    js, ws = [], []
    for s in sets:
        if f"WEIGHTS_{s}" not in attrs:
            raise GltfError(f"{asset.path}: JOINTS_{s} without WEIGHTS_{s}")
        js.append(asset.accessor(attrs[f"JOINTS_{s}"], normalize=False).astype(np.int64))
        ws.append(asset.accessor(attrs[f"WEIGHTS_{s}"]).astype(np.float64))
    j = np.concatenate(js, axis=1)
    w = np.concatenate(ws, axis=1)
    if j.shape[0] != n or w.shape[0] != n:
        raise GltfError(f"{asset.path}: skin attributes disagree with the vertex count")
    nj = len(skel.skin_to_rig)
    if np.any((j < 0) | (j >= nj)):
        raise GltfError(f"{asset.path}: JOINTS_n refers to a joint outside the skin ({nj} joints)")
    w = np.maximum(w, 0.0)
    if j.shape[1] > 4:  # keep the four strongest influences
        top = np.argsort(-w, axis=1, kind="stable")[:, :4]
        j = np.take_along_axis(j, top, axis=1)
        w = np.take_along_axis(w, top, axis=1)
    total = w.sum(axis=1, keepdims=True)
    dead = total[:, 0] <= 0.0
    # A vertex with no weight at all follows its first listed joint rigidly.
    w = np.where(total > 0.0, w / np.where(total > 0.0, total, 1.0), 0.0)
    w[dead, 0] = 1.0
    return skel.skin_to_rig[j], w


def _load_mesh(asset: GltfAsset, skel: _Skeleton, mesh_nodes: list[int]) -> Mesh:
    verts, tris, joints, weights, normals, colors = [], [], [], [], [], []
    any_color = False
    base = 0
    for node in mesh_nodes:
        for prim in asset.doc["meshes"][asset.nodes[node]["mesh"]]["primitives"]:
            attrs = prim["attributes"]
            if "POSITION" not in attrs:
                continue
            v = asset.accessor(attrs["POSITION"]).astype(np.float64)
            n = v.shape[0]
            idx = (
                asset.accessor(prim["indices"], normalize=False)[:, 0].astype(np.int64)
                if "indices" in prim
                else np.arange(n, dtype=np.int64)
            )
            tri = _triangles(int(prim.get("mode", 4)), idx, asset.path)
            if tri is None:
                continue
            if tri.size and (tri.min() < 0 or tri.max() >= n):
                raise GltfError(f"{asset.path}: primitive indices out of range")
            j, w = _primitive_influences(asset, attrs, n, skel)
            nor = (
                asset.accessor(attrs["NORMAL"]).astype(np.float64)
                if "NORMAL" in attrs
                else _vertex_normals(v, tri)
            )
            col = None
            if "COLOR_0" in attrs:
                any_color = True
                col = asset.accessor(attrs["COLOR_0"]).astype(np.float64)
                if col.shape[1] == 3:
                    col = np.concatenate([col, np.ones((n, 1))], axis=1)
            verts.append(v)
            tris.append(tri + base)
            joints.append(j)
            weights.append(w)
            normals.append(nor)
            colors.append(col if col is not None else np.ones((n, 4)))
            base += n
    if not verts:
        raise GltfError(f"{asset.path}: the skinned mesh has no triangle primitives")
    color = np.concatenate(colors) if any_color else None
    if color is not None and np.allclose(color[:, 3], 1.0):
        color = color[:, :3]  # keep RGB when no primitive had alpha
    return Mesh(
        vertices=np.concatenate(verts),
        triangles=np.concatenate(tris),
        joints=np.concatenate(joints),
        weights=np.concatenate(weights),
        normals=np.concatenate(normals),
        colors=color,
    )


def _load_rig(asset: GltfAsset, skin_index: int, skel: _Skeleton) -> Rig:
    skin = asset.doc["skins"][skin_index]
    nj = len(skel.nodes)
    if "inverseBindMatrices" in skin:
        ibm_skin = asset.accessor(skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
        if ibm_skin.shape[0] != nj:
            raise GltfError(f"{asset.path}: inverseBindMatrices count != joint count")
        ibm = np.empty_like(ibm_skin)
        ibm[skel.skin_to_rig] = ibm_skin
    else:
        ibm = np.tile(np.eye(4), (nj, 1, 1))
    rest = np.stack([skel.prefix[k] @ asset.node_matrix(n) for k, n in enumerate(skel.nodes)])
    return Rig(joint_names=skel.names, parents=skel.parents, rest_local=rest, inverse_bind=ibm)


def load_rig_and_mesh(path: str | Path) -> tuple[Rig, Mesh]:
    """The rig (topologically ordered joints) and merged skinned mesh of a glTF file."""
    rig, mesh, _ = load_gltf(path, animations=False)
    return rig, mesh


def _infer_fps(key_times: list[FloatArray]) -> float:
    """The key rate when most key intervals share one step (e.g. 24 fps), else 30 fps.

    A few irregular intervals (the Fox's Run has one 0.2 s gap among 1/24 s steps) do not
    change the rate; they are interpolated like any other time.
    """
    steps = np.concatenate([np.diff(k) for k in key_times if len(k) > 1] or [np.zeros(0)])
    steps = steps[steps > 1e-6]
    if steps.size == 0:
        return 30.0
    dt = float(np.median(steps))
    if np.mean(np.abs(steps - dt) <= 1e-2 * dt) >= 0.75:
        fps = 1.0 / dt
        # float32 key times make 24 fps look like 23.99999: snap near-integers.
        return float(round(fps)) if abs(fps - round(fps)) < 1e-3 * fps else fps
    return 30.0


def _sample(
    keys: FloatArray, values: FloatArray, interp: str, t: FloatArray, is_rot: bool
) -> FloatArray:
    """Sample one channel at times ``t`` (glTF semantics: clamp outside the key range)."""
    k = len(keys)
    if interp == "CUBICSPLINE":
        vals = values.reshape(k, 3, -1)
        a, v, b = vals[:, 0], vals[:, 1], vals[:, 2]
    else:
        v = values
    if k == 1:
        out = np.repeat(v[:1], len(t), axis=0)
        return out / np.linalg.norm(out, axis=-1, keepdims=True) if is_rot else out
    i = np.clip(np.searchsorted(keys, t, side="right") - 1, 0, k - 2)
    dt = keys[i + 1] - keys[i]
    u = np.clip((t - keys[i]) / np.where(dt > 0, dt, 1.0), 0.0, 1.0)
    u = np.where(u < _SNAP, 0.0, np.where(u > 1.0 - _SNAP, 1.0, u))
    if interp == "STEP":
        out = np.where((u >= 1.0)[:, None], v[i + 1], v[i])
    elif interp == "LINEAR":
        out = slerp(v[i], v[i + 1], u) if is_rot else v[i] + u[:, None] * (v[i + 1] - v[i])
    elif interp == "CUBICSPLINE":
        uu = u[:, None]
        d = dt[:, None]
        out = (
            (2 * uu**3 - 3 * uu**2 + 1) * v[i]
            + (uu**3 - 2 * uu**2 + uu) * d * b[i]
            + (-2 * uu**3 + 3 * uu**2) * v[i + 1]
            + (uu**3 - uu**2) * d * a[i + 1]
        )
    else:
        raise GltfError(f"unknown interpolation {interp!r}")
    if is_rot:
        out = out / np.linalg.norm(out, axis=-1, keepdims=True)
    return out


def _load_animations(
    asset: GltfAsset, skel: _Skeleton, rest_local: FloatArray, fps: float | None
) -> dict[str, SampledAnimation]:
    node_to_joint = {n: k for k, n in enumerate(skel.nodes)}
    out: dict[str, SampledAnimation] = {}
    for ai, anim in enumerate(asset.doc.get("animations", [])):
        name = anim.get("name") or f"animation{ai}"
        if name in out:
            name = f"{name}.{ai}"
        # channels per joint: path -> (keys, values, interpolation)
        tracks: dict[int, dict[str, tuple[FloatArray, FloatArray, str]]] = {}
        key_times: list[FloatArray] = []
        for ch in anim.get("channels", []):
            tgt = ch.get("target", {})
            node, path = tgt.get("node"), tgt.get("path")
            if node not in node_to_joint or path not in ("translation", "rotation", "scale"):
                continue  # non-joint nodes and morph weights do not drive the rig
            smp = anim["samplers"][ch["sampler"]]
            keys = asset.accessor(smp["input"])[:, 0].astype(np.float64)
            vals = asset.accessor(smp["output"]).astype(np.float64)
            tracks.setdefault(node_to_joint[node], {})[path] = (
                keys,
                vals,
                smp.get("interpolation", "LINEAR"),
            )
            key_times.append(keys)
        if not key_times:
            continue
        rate = float(fps) if fps is not None else _infer_fps(key_times)
        t0 = min(float(k[0]) for k in key_times)
        t1 = max(float(k[-1]) for k in key_times)
        n = round((t1 - t0) * rate) + 1
        times = t0 + np.arange(n) / rate
        local = np.broadcast_to(rest_local, (n,) + rest_local.shape).copy()
        for j, paths in tracks.items():
            t, r, s = asset.node_trs(skel.nodes[j])
            trs = {
                "translation": np.broadcast_to(t, (n, 3)),
                "rotation": np.broadcast_to(r, (n, 4)),
                "scale": np.broadcast_to(s, (n, 3)),
            }
            for p, (keys, vals, interp) in paths.items():
                trs[p] = _sample(keys, vals, interp, times, p == "rotation")
            local[:, j] = skel.prefix[j] @ trs_matrix(
                trs["translation"], trs["rotation"], trs["scale"]
            )
        extras = (
            anim.get("extras", {}).get(EXTRAS_KEY, {})
            if isinstance(anim.get("extras"), dict)
            else {}
        )
        dof_names = extras.get("dof_names")
        dof_values = extras.get("dof_values")
        out[name] = SampledAnimation(
            name=name,
            fps=rate,
            times=times,
            local=local,
            animated_joints=sorted(tracks),
            dof_names=list(dof_names) if dof_names is not None else None,
            dof_values=np.asarray(dof_values, dtype=np.float64) if dof_values is not None else None,
            dof_fps=float(extras["fps"]) if "fps" in extras else None,
            role=extras.get("role"),
        )
    return out


def load_gltf(
    path: str | Path, *, animations: bool = True, fps: float | None = None
) -> tuple[Rig, Mesh, dict[str, SampledAnimation]]:
    """Rig, mesh and (optionally) sampled animations of a glTF file, parsing it once."""
    asset = GltfAsset(path)
    skin_index, mesh_nodes = _skinned_nodes(asset)
    skel = _skeleton(asset, skin_index)
    rig = _load_rig(asset, skin_index, skel)
    mesh = _load_mesh(asset, skel, mesh_nodes)
    anims = _load_animations(asset, skel, rig.rest_local, fps) if animations else {}
    return rig, mesh, anims


def load_animations(path: str | Path, fps: float | None = None) -> dict[str, SampledAnimation]:
    """Animations of a glTF file sampled into joint-local transforms ``(T, J, 4, 4)``.

    Joints are in the order of :func:`load_rig_and_mesh`. ``fps`` defaults to the key rate when
    the keys lie on a uniform grid (else 30); samples run from the first to the last key.
    """
    return load_gltf(path, animations=True, fps=fps)[2]


# ---------------------------------------------------------------------------------------------
# Animation -> DOF values
# ---------------------------------------------------------------------------------------------


def _vee(m: FloatArray) -> FloatArray:
    return np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        axis=-1,
    )


def _fit_rotations(target: FloatArray, axes: FloatArray, sweeps: int, iters: int) -> FloatArray:
    """Angles (T, k) with R(a_1, t_1) ... R(a_k, t_k) closest to the target rotations (T, 3, 3).

    Block coordinate descent from zero (each angle in closed form given the others), then
    Gauss-Newton on the rotation-vector residual. Exact when the target is reachable.
    """
    t_n, k = target.shape[0], axes.shape[0]
    theta = np.zeros((t_n, k))
    eye = np.broadcast_to(np.eye(3), (t_n, 3, 3))

    def rots(th: FloatArray) -> FloatArray:
        return np.stack([axis_angle_matrix(axes[i], th[:, i]) for i in range(k)], axis=1)

    for _ in range(sweeps if k > 1 else 1):
        r = rots(theta)
        for i in range(k):
            before = eye.copy()
            for m in range(i):
                before = before @ r[:, m]
            after = eye.copy()
            for m in range(i + 1, k):
                after = after @ r[:, m]
            # Best single-axis angle: maximise tr(R(a, t)^T M) = cos t (tr M - a.M.a)
            # + sin t (a . vee(M)) + const, with M = before^T target after^T.
            mm = np.swapaxes(before, -1, -2) @ target @ np.swapaxes(after, -1, -2)
            a = axes[i]
            ama = np.einsum("i,tij,j->t", a, mm, a)
            tr = np.trace(mm, axis1=-2, axis2=-1)
            theta[:, i] = np.arctan2(_vee(mm) @ a, tr - ama)
            r[:, i] = axis_angle_matrix(a, theta[:, i])
    if k == 1:
        return theta
    for _ in range(iters):
        r = rots(theta)
        jac = np.empty((t_n, 3, k))
        acc = eye.copy()
        for i in range(k):
            jac[:, :, i] = acc @ axes[i]  # space-frame angular velocity of angle i
            acc = acc @ r[:, i]
        res = _rotation_log(target @ np.swapaxes(acc, -1, -2))  # (T, 3)
        if np.max(np.abs(res)) < 1e-13:
            break
        jtj = np.swapaxes(jac, -1, -2) @ jac + 1e-9 * np.eye(k)
        step = np.linalg.solve(jtj, (np.swapaxes(jac, -1, -2) @ res[..., None]))[..., 0]
        theta = theta + step
    return theta


def fit_dof_values(
    rig: Rig,
    dofs: list[Dof],
    local: FloatArray,
    *,
    sweeps: int = 12,
    iters: int = 20,
) -> FloatArray:
    """DOF values (T, N) that best reproduce joint-local transforms ``local`` (T, J, 4, 4).

    Method, joint by joint (each joint's DOFs act on ``rest_local[j]`` in DOF order):

    1. ``D = rest_local[j]^-1 @ local[t, j]`` is what the DOFs must produce; its rotation part is
       projected onto SO(3) (nearest rotation) and only the joint's rotation DOFs can make it.
    2. Rotation DOFs with unit axes a_1..a_k: find offsets with ``R(a_1, t_1)...R(a_k, t_k)``
       nearest to ``D``'s rotation. One axis: the closed-form least-squares (Frobenius) angle
       ``atan2(a . vee(M), tr M - a^T M a)`` (the twist of D about a). Several axes (e.g. three
       orthogonal axes, where this equals an Euler decomposition in that axis order, or general
       axes): block coordinate descent with that closed form per angle, started at rest (so the
       branch nearest rest is chosen), then Gauss-Newton on the rotation-vector residual
       ``log(D R(t)^T)``, which converges to the exact solution when one exists and to a local
       least-squares fit otherwise.
    3. Translation DOFs are then linear: ``D``'s translation = sum_i (rotations of the DOFs before
       DOF i) a_i s_i, solved by least squares.
    4. Rotation offsets are unwrapped over time (no 2*pi jumps) and added to the rest values.

    Joints without DOFs are ignored (their motion cannot be reproduced).
    """
    local = np.asarray(local, dtype=np.float64)
    t_n = local.shape[0]
    values = np.tile(np.array([d.rest for d in dofs], dtype=np.float64), (t_n, 1))
    by_joint: dict[int, list[int]] = {}
    for i, d in enumerate(dofs):
        by_joint.setdefault(rig.index(d.joint), []).append(i)
    inv_rest = np.linalg.inv(rig.rest_local)
    for j, ids in by_joint.items():
        dmat = inv_rest[j] @ local[:, j]  # (T, 4, 4)
        rot_ids = [i for i in ids if dofs[i].kind == "rot"]
        offsets = {i: np.zeros(t_n) for i in ids}
        if rot_ids:
            axes = np.array(
                [np.asarray(dofs[i].axis, float) / np.linalg.norm(dofs[i].axis) for i in rot_ids]
            )
            theta = _fit_rotations(_nearest_rotation(dmat[:, :3, :3]), axes, sweeps, iters)
            theta = np.unwrap(theta, axis=0)
            for c, i in enumerate(rot_ids):
                offsets[i] = theta[:, c]
        trans_ids = [i for i in ids if dofs[i].kind == "trans"]
        if trans_ids:
            jac = np.empty((t_n, 3, len(trans_ids)))
            acc = np.broadcast_to(np.eye(3), (t_n, 3, 3)).copy()
            c = 0
            for i in ids:
                d = dofs[i]
                if d.kind == "rot":
                    acc = acc @ axis_angle_matrix(np.asarray(d.axis, float), offsets[i])
                else:
                    jac[:, :, c] = acc @ np.asarray(d.axis, dtype=np.float64)
                    c += 1
            s = (np.linalg.pinv(jac) @ dmat[:, :3, 3, None])[..., 0]
            for c, i in enumerate(trans_ids):
                offsets[i] = s[:, c]
        for i in ids:
            values[:, i] = dofs[i].rest + offsets[i]
    return values


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------


class _BinBuilder:
    """Accumulates a GLB binary chunk, one bufferView per accessor (4-byte aligned)."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.views: list[dict[str, Any]] = []
        self.accessors: list[dict[str, Any]] = []

    def add(
        self,
        array: np.ndarray,
        component: int,
        kind: str,
        *,
        target: int | None = None,
        minmax: bool = False,
        normalized: bool = False,
    ) -> int:
        dtype = np.dtype(_COMPONENT_DTYPE[component]).newbyteorder("<")
        arr = np.ascontiguousarray(np.asarray(array).astype(dtype))
        ncomp = _TYPE_SIZE[kind]
        arr2 = arr.reshape(-1, ncomp)
        self.data.extend(b"\x00" * (-len(self.data) % 4))
        view: dict[str, Any] = {"buffer": 0, "byteOffset": len(self.data), "byteLength": arr.nbytes}
        if target is not None:
            view["target"] = target
        self.data.extend(arr.tobytes())
        self.views.append(view)
        acc: dict[str, Any] = {
            "bufferView": len(self.views) - 1,
            "componentType": component,
            "count": int(arr2.shape[0]),
            "type": kind,
        }
        if normalized:
            acc["normalized"] = True
        if minmax and arr2.shape[0]:
            conv = float if component == 5126 else int
            acc["min"] = [conv(x) for x in arr2.min(axis=0)]
            acc["max"] = [conv(x) for x in arr2.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _trs_json(t: FloatArray, q: FloatArray, s: FloatArray) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if np.any(np.abs(t) > 0.0):
        out["translation"] = [float(x) for x in t]
    if not np.allclose(q, (0.0, 0.0, 0.0, 1.0), rtol=0.0, atol=1e-15):
        out["rotation"] = [float(x) for x in q]
    if not np.allclose(s, 1.0, rtol=0.0, atol=1e-15):
        out["scale"] = [float(x) for x in s]
    return out


def _continuous_quats(q: FloatArray) -> FloatArray:
    """Flip quaternion signs along time (T, 4) so consecutive keys slerp the short way."""
    q = q.copy()
    for t in range(1, q.shape[0]):
        if np.dot(q[t], q[t - 1]) < 0.0:
            q[t] = -q[t]
    return q


def save_creature_glb(
    creature: Creature,
    path: str | Path,
    clips: list[Clip] | None = None,
    include_dof_values: bool = False,
) -> Path:
    """Write ``creature`` as a binary glTF (``.glb``) that Blender and three.js open.

    ``clips`` defaults to all of ``creature.clips`` (pass ``[]`` for none). Each clip becomes an
    animation named after it, keyed at ``k / clip.fps`` (LINEAR), with rotation and translation
    channels for every joint that has DOFs, from :meth:`Creature.local_transforms` decomposed
    into TRS (exact unless a joint's rest transform has non-uniform scale). With
    ``include_dof_values`` the clip's DOF values, names, fps and role are stored in the
    animation's ``extras["puppetry"]`` (JSON numbers, so float64 values survive exactly).
    Returns the path written.
    """
    path = Path(path)
    rig, mesh = creature.rig, creature.mesh
    clips = list(creature.clips) if clips is None else list(clips)
    names = [c.name for c in clips]
    if len(set(names)) != len(names):
        raise GltfError(f"clip names must be unique to become glTF animations: {names}")
    nj = rig.num_joints
    if nj > 65535:
        raise GltfError("more than 65535 joints cannot be stored in JOINTS_0")
    bb = _BinBuilder()

    # Skeleton nodes: node k is joint k; the mesh node comes last.
    t, q, s = decompose_trs(rig.rest_local)
    nodes: list[dict[str, Any]] = []
    for k in range(nj):
        node: dict[str, Any] = {"name": rig.joint_names[k]}
        node.update(_trs_json(t[k], q[k], s[k]))
        children = [int(c) for c in np.nonzero(rig.parents == k)[0]]
        if children:
            node["children"] = children
        nodes.append(node)
    roots = [int(k) for k in np.nonzero(rig.parents < 0)[0]]

    # Mesh.
    v = np.asarray(mesh.vertices, dtype=np.float64)
    attrs: dict[str, int] = {"POSITION": bb.add(v, 5126, "VEC3", target=34962, minmax=True)}
    normals = mesh.normals if mesh.normals is not None else _vertex_normals(v, mesh.triangles)
    nlen = np.linalg.norm(normals, axis=1, keepdims=True)
    # glTF requires unit normals; zero-length ones get +y.
    normals = np.where(nlen > 1e-20, normals / np.where(nlen > 1e-20, nlen, 1.0), (0.0, 1.0, 0.0))
    attrs["NORMAL"] = bb.add(normals, 5126, "VEC3", target=34962)
    w = np.asarray(mesh.weights, dtype=np.float64)
    jidx = np.asarray(mesh.joints, dtype=np.int64)
    attrs["JOINTS_0"] = bb.add(jidx, 5121 if nj <= 256 else 5123, "VEC4", target=34962)
    attrs["WEIGHTS_0"] = bb.add(w, 5126, "VEC4", target=34962)
    if mesh.colors is not None:
        col = np.asarray(mesh.colors, dtype=np.float64)
        attrs["COLOR_0"] = bb.add(col, 5126, "VEC3" if col.shape[1] == 3 else "VEC4", target=34962)
    tri = np.asarray(mesh.triangles, dtype=np.int64).reshape(-1)
    index_type = 5123 if mesh.num_vertices <= 65535 else 5125
    indices = bb.add(tri, index_type, "SCALAR", target=34963, minmax=True)
    ibm = bb.add(np.asarray(rig.inverse_bind).transpose(0, 2, 1).reshape(-1), 5126, "MAT4")

    mesh_node = nj
    nodes.append({"name": creature.name, "mesh": 0, "skin": 0})
    skin: dict[str, Any] = {"joints": list(range(nj)), "inverseBindMatrices": ibm}
    if len(roots) == 1:
        skin["skeleton"] = roots[0]

    # Animations.
    dof_joints = sorted({rig.index(d.joint) for d in creature.dofs})
    animations: list[dict[str, Any]] = []
    for clip in clips:
        vals = np.asarray(clip.values, dtype=np.float64)
        if vals.ndim != 2 or vals.shape[1] != creature.num_dofs:
            raise GltfError(f"clip {clip.name!r}: values must be (frames, {creature.num_dofs})")
        if vals.shape[0] == 0 or not dof_joints:
            continue
        local = creature.local_transforms(vals)  # (M, J, 4, 4)
        times = np.arange(vals.shape[0], dtype=np.float64) / float(clip.fps)
        t_acc = bb.add(times, 5126, "SCALAR", minmax=True)
        samplers: list[dict[str, Any]] = []
        channels: list[dict[str, Any]] = []
        for j in dof_joints:
            tj, qj, _ = decompose_trs(local[:, j])
            for path_name, data, kind in (
                ("rotation", _continuous_quats(qj), "VEC4"),
                ("translation", tj, "VEC3"),
            ):
                samplers.append(
                    {"input": t_acc, "output": bb.add(data, 5126, kind), "interpolation": "LINEAR"}
                )
                channels.append(
                    {"sampler": len(samplers) - 1, "target": {"node": j, "path": path_name}}
                )
        anim: dict[str, Any] = {"name": clip.name, "samplers": samplers, "channels": channels}
        if include_dof_values:
            anim["extras"] = {
                EXTRAS_KEY: {
                    "dof_names": creature.dof_names,
                    "dof_values": vals.tolist(),
                    "fps": float(clip.fps),
                    "role": clip.role,
                }
            }
        animations.append(anim)

    doc: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": "creature-puppetry puppetry.rig.gltf"},
        "scene": 0,
        "scenes": [{"name": creature.name, "nodes": [mesh_node] + roots}],
        "nodes": nodes,
        "meshes": [
            {
                "name": creature.name,
                "primitives": [{"attributes": attrs, "indices": indices, "mode": 4}],
            }
        ],
        "skins": [skin],
        "accessors": bb.accessors,
        "bufferViews": bb.views,
        "buffers": [{"byteLength": 0}],
    }
    if animations:
        doc["animations"] = animations
    bb.data.extend(b"\x00" * (-len(bb.data) % 4))
    doc["buffers"][0]["byteLength"] = len(bb.data)
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(bb.data)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        f.write(struct.pack("<III", _GLB_MAGIC, 2, total))
        f.write(struct.pack("<II", len(js), _CHUNK_JSON))
        f.write(js)
        f.write(struct.pack("<II", len(bb.data), _CHUNK_BIN))
        f.write(bytes(bb.data))
    return path
