"""puppetry/rotations.py against scipy.spatial.transform.Rotation, and the names the rig,
creature builder, importers and synthetic performer keep using are the same functions."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from puppetry import rotations as r

RNG = np.random.default_rng(15)
ANGLES = RNG.uniform(-4, 4, size=(7,))


@pytest.mark.parametrize(("axis", "fn"), [(0, r.rot_x), (1, r.rot_y), (2, r.rot_z)])
def test_axis_rotations(axis: int, fn: object) -> None:
    vec = np.zeros((len(ANGLES), 3))
    vec[:, axis] = ANGLES
    want = Rotation.from_rotvec(vec).as_matrix()
    assert np.allclose(r.axis_rotation(axis, ANGLES), want, atol=1e-12)
    assert np.allclose(fn(ANGLES), want, atol=1e-12)  # type: ignore[operator]
    assert r.axis_rotation(axis, 0.3).shape == (3, 3)  # a scalar angle gives one matrix


def test_axis_angle_and_rotvec() -> None:
    axis = RNG.normal(size=3)
    unit = axis / np.linalg.norm(axis)
    want = Rotation.from_rotvec(unit[None] * ANGLES[:, None]).as_matrix()
    assert np.allclose(r.axis_angle_matrix(axis, ANGLES), want, atol=1e-12)
    vecs = RNG.normal(size=(4, 5, 3))
    vecs[0, 0] = 0.0
    got = r.rotvec_matrix(vecs)
    assert got.shape == (4, 5, 3, 3)
    assert np.allclose(got, Rotation.from_rotvec(vecs.reshape(-1, 3)).as_matrix().reshape(got.shape))
    assert np.array_equal(got[0, 0], np.eye(3))


def test_quaternions_in_gltf_order() -> None:
    q = RNG.normal(size=(9, 4))  # not unit: normalised inside
    assert np.allclose(r.quat_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)


@pytest.mark.parametrize("order", ["XYZ", "ZXY", "YZX", "xzy", "ZYX"])
def test_euler_fixed_is_scipys_extrinsic(order: str) -> None:
    a = RNG.uniform(-3, 3, size=(6, 3))
    want = Rotation.from_euler(order.lower(), a).as_matrix()
    assert np.allclose(r.euler_fixed(a, order), want, atol=1e-12)
    assert np.allclose(r.euler_fixed(a[0], order), want[0], atol=1e-12)
    # The intrinsic reading (BVH's channel order) is the same rotation with the order reversed.
    assert np.allclose(Rotation.from_euler(order.upper()[::-1], a[:, ::-1]).as_matrix(), want)


def test_callers_use_this_module() -> None:
    from puppetry.importers import asf_amc, bvh
    from puppetry.rig import gltf, model
    from puppetry.synth import body

    assert model.quat_to_matrix is r.quat_to_matrix
    assert model.axis_angle_matrix is gltf.axis_angle_matrix is r.axis_angle_matrix
    assert asf_amc.euler_fixed is r.euler_fixed
    assert asf_amc.axis_rotation is bvh.axis_rotation is r.axis_rotation
    assert (body.rot_x, body.rot_y, body.rot_z) == (r.rot_x, r.rot_y, r.rot_z)
