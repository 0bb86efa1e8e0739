"""Rig model and glTF import on small rigs: SimpleSkin, synthetic rigs, model internals."""

from __future__ import annotations

import base64
import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from puppetry.rig.gltf import (
    GltfError,
    decompose_trs,
    load_animations,
    load_gltf,
    matrix_to_quat,
    slerp,
)
from puppetry.rig.model import (
    Creature,
    Dof,
    Mesh,
    Rig,
    axis_angle_matrix,
    quat_to_matrix,
    skin_vertices,
    trs_matrix,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _data_file(*parts: str) -> Path:
    path = DATA.joinpath(*parts)
    if not path.is_file():
        pytest.fail(f"shared test data missing: {path} (expected at <repo>/../shared/data)")
    return path


@pytest.fixture(scope="module")
def simple_skin() -> Path:
    return _data_file("fox", "SimpleSkin.gltf")


# -- reference implementations (the model's original, obviously-correct formulas) ------------


def ref_skin(mesh: Mesh, skin_m: np.ndarray) -> np.ndarray:
    m = skin_m[..., mesh.joints, :3, :]
    blended = np.einsum("vk,...vkij->...vij", mesh.weights, m)
    return np.einsum("...vij,vj->...vi", blended[..., :3], mesh.vertices) + blended[..., 3]


def ref_global(rig: Rig, local: np.ndarray) -> np.ndarray:
    out = np.empty_like(local)
    for j, p in enumerate(rig.parents):
        out[..., j, :, :] = (
            local[..., j, :, :] if p < 0 else out[..., p, :, :] @ local[..., j, :, :]
        )
    return out


def ref_local(c: Creature, values: np.ndarray) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    batch = v.shape[:-1]
    local = np.broadcast_to(c.rig.rest_local, batch + c.rig.rest_local.shape).copy()
    for d in c.dofs:
        j = c.rig.index(d.joint)
        off = v[..., c.dof_index(d.name)] - d.rest
        m = np.zeros(batch + (4, 4))
        if d.kind == "rot":
            m[..., :3, :3] = axis_angle_matrix(np.array(d.axis), off)
        else:
            m[..., :3, :3] = np.eye(3)
            m[..., :3, 3] = np.asarray(d.axis) * off[..., None]
        m[..., 3, 3] = 1.0
        local[..., j, :, :] = local[..., j, :, :] @ m
    return local


def random_creature(seed: int, nj: int = 12, nv: int = 300) -> Creature:
    """A random tree rig in its bind pose (IBM = inverse rest global), random DOFs and weights."""
    rng = np.random.default_rng(seed)
    parents = np.array([-1] + [int(rng.integers(0, j)) for j in range(1, nj)])
    q = rng.normal(size=(nj, 4))
    rest = trs_matrix(rng.normal(scale=0.3, size=(nj, 3)), q, np.ones((nj, 3)))
    rig0 = Rig([f"j{k}" for k in range(nj)], parents, rest, np.tile(np.eye(4), (nj, 1, 1)))
    rig = Rig(rig0.joint_names, parents, rest, np.linalg.inv(rig0.rest_global()))
    joints = rng.integers(0, nj, size=(nv, 4))
    w = rng.random((nv, 4))
    w[:, 2:] *= rng.random((nv, 1)) < 0.5  # some vertices with fewer influences
    w /= w.sum(axis=1, keepdims=True)
    mesh = Mesh(rng.normal(size=(nv, 3)), rng.integers(0, nv, size=(nv, 3)), joints, w)
    dofs = []
    for k in range(nj):
        for a in range(int(rng.integers(0, 4))):
            kind = "trans" if rng.random() < 0.2 else "rot"
            rest_v = float(rng.uniform(-0.2, 0.2))
            dofs.append(
                Dof(
                    f"j{k}_{a}",
                    f"j{k}",
                    kind,
                    tuple(rng.normal(size=3)),
                    rest_v - 1,
                    rest_v + 1,
                    rest_v,
                )
            )
    return Creature("random", rig, mesh, dofs)


# -- SimpleSkin: known results -------------------------------------------------------------------


def test_simple_skin_loads(simple_skin: Path) -> None:
    rig, mesh, anims = load_gltf(simple_skin)
    assert rig.num_joints == 2
    assert list(rig.parents) == [-1, 0]
    assert mesh.num_vertices == 10 and mesh.triangles.shape == (8, 3)
    np.testing.assert_allclose(mesh.weights.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(mesh.weights[[0, 4, 9], :2], [[1, 0], [0.5, 0.5], [0, 1]])
    np.testing.assert_allclose(rig.inverse_bind[:, :3, 3], [[-0.5, -1, 0], [-0.5, -1, 0]])
    np.testing.assert_allclose(rig.rest_global()[:, :3, 3], [[0, 1, 0], [0, 1, 0]])
    assert mesh.normals is not None and np.allclose(np.abs(mesh.normals[:, 2]), 1.0)
    assert list(anims) == ["animation0"] and anims["animation0"].fps == 2.0
    assert anims["animation0"].num_frames == 12


def test_simple_skin_known_skinning(simple_skin: Path) -> None:
    """glTF skinning: joint world @ IBM. SimpleSkin's IBMs put the bind at x = 0.5 while the
    joints sit at x = 0, so the rest pose shows the strip shifted by -0.5 in x (as in any viewer);
    at t = 1 s joint 1 is turned 90 degrees about z."""
    rig, mesh, anims = load_gltf(simple_skin)
    rest = skin_vertices(mesh, rig.rest_global() @ rig.inverse_bind)
    np.testing.assert_allclose(rest, mesh.vertices - [0.5, 0.0, 0.0], atol=1e-7)
    a = anims["animation0"]
    k = int(np.argmin(np.abs(a.times - 1.0)))
    np.testing.assert_allclose(
        a.local[k, 1, :3, :3], axis_angle_matrix(np.array([0, 0, 1.0]), np.pi / 2), atol=1e-3
    )
    posed = skin_vertices(mesh, rig.global_transforms(a.local[k]) @ rig.inverse_bind)
    # vertex 9 (1, 2, 0) follows joint 1 only: Rz90 (0.5, 1, 0) + (0, 1, 0)
    np.testing.assert_allclose(posed[9], [-1.0, 1.5, 0.0], atol=1e-3)
    # vertex 4 (0, 1, 0), half/half: mean of (-0.5, 1, 0) and Rz90 (-0.5, 0, 0) + (0, 1, 0)
    np.testing.assert_allclose(posed[4], [-0.25, 0.75, 0.0], atol=1e-3)
    # vertices on joint 0 only do not move
    np.testing.assert_allclose(posed[:2], rest[:2], atol=1e-12)


def _gltf_variant(src: Path, dst: Path, edit: Any) -> Path:
    """Rewrite SimpleSkin with ``edit(doc, buffers)`` and write it with data URIs to ``dst``."""
    doc = json.loads(src.read_text())
    buffers = [bytearray(base64.b64decode(b["uri"].split(",", 1)[1])) for b in doc["buffers"]]
    edit(doc, buffers)
    for b, data in zip(doc["buffers"], buffers):
        b["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bytes(data)).decode()
        b["byteLength"] = len(data)
    dst.write_text(json.dumps(doc))
    return dst


def test_external_buffers_and_quantized_skin_attributes(simple_skin: Path, tmp_path: Path) -> None:
    rig, mesh, _ = load_gltf(simple_skin)

    def external(doc: dict[str, Any], buffers: list[bytearray]) -> None:
        for i, data in enumerate(buffers):
            (tmp_path / f"buf {i}.bin").write_bytes(bytes(data))

    path = _gltf_variant(simple_skin, tmp_path / "ext.gltf", external)
    doc = json.loads(path.read_text())
    for i, b in enumerate(doc["buffers"]):
        b["uri"] = f"buf%20{i}.bin"  # URI-encoded relative path
    path.write_text(json.dumps(doc))
    rig2, mesh2, _ = load_gltf(path)
    np.testing.assert_array_equal(mesh2.vertices, mesh.vertices)
    np.testing.assert_array_equal(rig2.inverse_bind, rig.inverse_bind)

    def quantize(doc: dict[str, Any], buffers: list[bytearray]) -> None:
        # JOINTS_0 as u8 VEC4 and WEIGHTS_0 as normalized u8 (x255, not summing exactly to 1).
        j = np.zeros((10, 4), np.uint8)
        j[:, 1] = 1
        w = np.round(mesh.weights * 255 * 0.9).astype(np.uint8)  # scaled: must renormalise
        buffers.append(bytearray(j.tobytes() + w.tobytes()))
        doc["buffers"].append({"byteLength": 80})
        doc["bufferViews"].append({"buffer": 4, "byteOffset": 0, "byteLength": 80})
        doc["accessors"][2] = {"bufferView": 5, "componentType": 5121, "count": 10, "type": "VEC4"}
        doc["accessors"][3] = {
            "bufferView": 5,
            "byteOffset": 40,
            "componentType": 5121,
            "count": 10,
            "type": "VEC4",
            "normalized": True,
        }

    _, mesh3, _ = load_gltf(_gltf_variant(simple_skin, tmp_path / "q.gltf", quantize))
    np.testing.assert_allclose(mesh3.weights.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(mesh3.weights, mesh.weights, atol=2 / 255)
    assert mesh3.joints.dtype == np.int64 and set(np.unique(mesh3.joints)) <= {0, 1}


def test_joint_order_is_topological_and_indices_remapped(simple_skin: Path, tmp_path: Path) -> None:
    rig, mesh, anims = load_gltf(simple_skin)

    def reverse(doc: dict[str, Any], buffers: list[bytearray]) -> None:
        # Skin lists the child first; JOINTS_0 and the IBMs follow the skin's order.
        doc["skins"][0]["joints"] = [2, 1]
        j = np.frombuffer(bytes(buffers[1][:160]), np.uint16).reshape(10, 8)[:, :4].copy()
        j[:, :2] = 1 - j[:, :2]
        flat = np.frombuffer(bytes(buffers[1][:160]), np.uint16).reshape(10, 8).copy()
        flat[:, :4] = j
        buffers[1][:160] = flat.tobytes()
        ibm = np.frombuffer(bytes(buffers[2]), np.float32).reshape(2, 16)[::-1].copy()
        buffers[2][:] = ibm.tobytes()

    rig2, mesh2, anims2 = load_gltf(_gltf_variant(simple_skin, tmp_path / "rev.gltf", reverse))
    assert list(rig2.parents) == [-1, 0] and rig2.joint_names == rig.joint_names
    a, a2 = anims["animation0"], anims2["animation0"]
    for k in (0, 2, 5):
        s1 = skin_vertices(mesh, rig.global_transforms(a.local[k]) @ rig.inverse_bind)
        s2 = skin_vertices(mesh2, rig2.global_transforms(a2.local[k]) @ rig2.inverse_bind)
        np.testing.assert_allclose(s2, s1, atol=1e-12)


def test_step_and_linear_interpolation(simple_skin: Path, tmp_path: Path) -> None:
    lin = load_animations(simple_skin, fps=4.0)["animation0"]
    # keys every 0.5 s: 0, 45, 90 degrees...; at 0.25 s LINEAR (slerp) gives 22.5 degrees
    k = int(np.argmin(np.abs(lin.times - 0.25)))
    np.testing.assert_allclose(
        lin.local[k, 1, :3, :3], axis_angle_matrix(np.array([0, 0, 1.0]), np.pi / 8), atol=2e-3
    )

    def step(doc: dict[str, Any], buffers: list[bytearray]) -> None:
        doc["animations"][0]["samplers"][0]["interpolation"] = "STEP"

    st = load_animations(_gltf_variant(simple_skin, tmp_path / "s.gltf", step), fps=4.0)[
        "animation0"
    ]
    np.testing.assert_allclose(st.local[k, 1], lin.local[k - 1, 1], atol=1e-12)  # holds the 0 s key
    np.testing.assert_allclose(st.local[k + 1, 1], lin.local[k + 1, 1], atol=1e-12)  # on a key


def test_not_gltf_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"not a gltf")
    with pytest.raises(GltfError, match="bad.glb"):
        load_gltf(bad)
    with pytest.raises(FileNotFoundError, match="missing.glb"):
        load_gltf(tmp_path / "missing.glb")


# -- properties --------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_rest_pose_reproduces_bind_mesh(seed: int) -> None:
    c = random_creature(seed)
    np.testing.assert_allclose(c.skin(c.rest_values()), c.mesh.vertices, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_rigid_root_rotation_rotates_every_vertex(seed: int) -> None:
    c = random_creature(seed)
    rng = np.random.default_rng(100 + seed)
    values = rng.uniform(c.lower(), c.upper())
    r = np.eye(4)
    r[:3, :3] = axis_angle_matrix(rng.normal(size=3), rng.uniform(-3, 3))
    local = c.local_transforms(values)
    rotated = local.copy()
    rotated[0] = r @ local[0]
    v0 = skin_vertices(c.mesh, c.rig.global_transforms(local) @ c.rig.inverse_bind)
    v1 = skin_vertices(c.mesh, c.rig.global_transforms(rotated) @ c.rig.inverse_bind)
    np.testing.assert_allclose(v1, v0 @ r[:3, :3].T, atol=1e-10)
    # distances between vertices are preserved by the rigid motion
    np.testing.assert_allclose(
        np.linalg.norm(v1[1:] - v1[:-1], axis=1),
        np.linalg.norm(v0[1:] - v0[:-1], axis=1),
        atol=1e-10,
    )


@pytest.mark.parametrize("seed", range(4))
def test_optimised_kinematics_match_reference(seed: int) -> None:
    c = random_creature(seed, nj=30, nv=500)
    rng = np.random.default_rng(seed)
    for shape in [(c.num_dofs,), (3, c.num_dofs), (2, 2, c.num_dofs)]:
        vals = rng.uniform(-1.5, 1.5, size=shape)
        local = c.local_transforms(vals)
        np.testing.assert_allclose(local, ref_local(c, vals), atol=1e-12)
        glob = c.rig.global_transforms(local)
        np.testing.assert_allclose(glob, ref_global(c.rig, local), atol=1e-12)
        skin_m = glob @ c.rig.inverse_bind
        np.testing.assert_allclose(
            skin_vertices(c.mesh, skin_m), ref_skin(c.mesh, skin_m), atol=1e-10
        )


def test_skinning_cache_sees_in_place_edits() -> None:
    c = random_creature(7)
    vals = c.rest_values() + 0.3
    before = c.skin(vals)
    c.mesh.vertices[5] += 1.0
    c.mesh.weights[7] = c.mesh.weights[7, ::-1].copy()
    c.mesh.joints[9, 0] = (c.mesh.joints[9, 0] + 1) % c.rig.num_joints
    after = c.skin(vals)
    skin_m = c.global_transforms(vals) @ c.rig.inverse_bind
    np.testing.assert_allclose(after, ref_skin(c.mesh, skin_m), atol=1e-10)
    assert not np.allclose(after, before)
    mesh2 = copy.deepcopy(c.mesh)  # a fresh mesh object gets its own operator
    np.testing.assert_allclose(skin_vertices(mesh2, skin_m), after, atol=1e-12)


def test_weights_sum_to_one_on_loaded_meshes(simple_skin: Path) -> None:
    for path in (simple_skin, _data_file("fox", "Fox.glb")):
        _, mesh, _ = load_gltf(path, animations=False)
        np.testing.assert_allclose(mesh.weights.sum(axis=1), 1.0, atol=1e-9)
        assert np.all(mesh.weights >= 0.0)


def test_rotation_helpers_round_trip() -> None:
    rng = np.random.default_rng(3)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    np.testing.assert_allclose(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-12)
    t, s = rng.normal(size=(200, 3)), rng.uniform(0.5, 2.0, size=(200, 3))
    t2, q2, s2 = decompose_trs(trs_matrix(t, q, s))
    np.testing.assert_allclose(t2, t, atol=1e-12)
    np.testing.assert_allclose(s2, s, atol=1e-12)
    np.testing.assert_allclose(q2, q, atol=1e-10)
    # slerp: the midpoint of two rotations about one axis is the half angle
    a = np.array([0, 0, np.sin(0.1), np.cos(0.1)])
    b = np.array([0, 0, np.sin(0.7), np.cos(0.7)])
    np.testing.assert_allclose(slerp(a, -b, 0.5), [0, 0, np.sin(0.4), np.cos(0.4)], atol=1e-12)
