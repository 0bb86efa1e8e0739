"""Rotation matrices, in one place (issue 15 item 5), vectorised over leading axes.

Right-handed, column vectors (``v' = R @ v``), radians:

- :func:`axis_rotation` / :func:`rot_x`, :func:`rot_y`, :func:`rot_z`: about a coordinate axis;
- :func:`axis_angle_matrix`: about any axis (Rodrigues' formula);
- :func:`rotvec_matrix`: from rotation vectors (axis times angle, one axis per row);
- :func:`quat_to_matrix`: from quaternions in glTF order x, y, z, w;
- :func:`euler_fixed`: about the fixed (world) axes in a given order, ``"XYZ"`` -> ``Rz Ry Rx``
  (scipy's lower-case, extrinsic ``"xyz"``). An intrinsic sequence (BVH's channel order) is the
  product in channel order, ``R1 @ R2 @ R3``.

``tests/test_rotations.py`` checks each against :class:`scipy.spatial.transform.Rotation`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Coordinate axis index of a letter (either case).
AXIS_INDEX = {"x": 0, "y": 1, "z": 2, "X": 0, "Y": 1, "Z": 2}


def axis_rotation(axis: int, angle: ArrayLike) -> FloatArray:
    """Rotations (..., 3, 3) by ``angle`` (...,) about coordinate axis ``axis`` (0, 1, 2 = x, y, z)."""
    ang = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(ang), np.sin(ang)
    m = np.zeros(ang.shape + (3, 3))
    a, b = [(1, 2), (2, 0), (0, 1)][axis]
    m[..., axis, axis] = 1.0
    m[..., a, a] = c
    m[..., a, b] = -s
    m[..., b, a] = s
    m[..., b, b] = c
    return m


def rot_x(a: ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) about +x by angles ``a`` (...,)."""
    return axis_rotation(0, a)


def rot_y(a: ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) about +y by angles ``a`` (...,)."""
    return axis_rotation(1, a)


def rot_z(a: ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) about +z by angles ``a`` (...,)."""
    return axis_rotation(2, a)


def axis_angle_matrix(axis: ArrayLike, angle: ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) about ``axis`` (3,), normalised here, by ``angle`` (...,)."""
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


def rotvec_matrix(rotvec: ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) from rotation vectors (..., 3); a zero vector is identity."""
    v = np.asarray(rotvec, dtype=np.float64)
    ang = np.linalg.norm(v, axis=-1)
    k = v / np.maximum(ang, 1e-300)[..., None]
    c, s = np.cos(ang)[..., None, None], np.sin(ang)[..., None, None]
    kx = np.zeros(v.shape[:-1] + (3, 3))
    kx[..., 0, 1], kx[..., 0, 2] = -k[..., 2], k[..., 1]
    kx[..., 1, 0], kx[..., 1, 2] = k[..., 2], -k[..., 0]
    kx[..., 2, 0], kx[..., 2, 1] = -k[..., 1], k[..., 0]
    out: FloatArray = np.eye(3) + s * kx + (1.0 - c) * (kx @ kx)
    return out


def quat_to_matrix(q: ArrayLike) -> FloatArray:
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


def euler_fixed(angles: ArrayLike, order: str) -> FloatArray:
    """Rotation(s) about the fixed axes in ``order`` (e.g. ``"XYZ"`` -> ``Rz @ Ry @ Rx``).

    ``angles`` is (3,) or (F, 3) radians, one per letter of ``order``; returns (3, 3) or
    (F, 3, 3).
    """
    a = np.asarray(angles, dtype=np.float64)
    flat = a.reshape(-1, len(order))
    r = np.broadcast_to(np.eye(3), (flat.shape[0], 3, 3)).copy()
    for k, letter in enumerate(order):
        r = axis_rotation(AXIS_INDEX[letter], flat[:, k]) @ r
    return r[0] if a.ndim == 1 else r


__all__ = [
    "AXIS_INDEX", "axis_angle_matrix", "axis_rotation", "euler_fixed", "quat_to_matrix",
    "rot_x", "rot_y", "rot_z", "rotvec_matrix",
]
