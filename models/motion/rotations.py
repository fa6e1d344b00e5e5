"""Rotation math, vectorised over any leading shape (frames, joints, ...).

Conventions (the project's one glossary, repeated in docs/ARCHITECTURE.md):

- Quaternions are stored internally as ``(x, y, z, w)`` (scalar last, like scipy,
  Unreal's FQuat and Unity). ``to_wxyz`` / ``from_wxyz`` convert at the edges.
- Rotation matrices act on column vectors: ``v_parent = R @ v_local``.
- Euler angles follow BVH: the channel order names *intrinsic* rotations applied
  left to right, so channels ``Zrotation Xrotation Yrotation`` mean
  ``R = Rz(z) @ Rx(x) @ Ry(y)`` (scipy: ``Rotation.from_euler("ZXY", ...)``).
  Angles are in radians here; BVH files carry degrees (the bvh module converts).
- 6D is the first two columns of the matrix, ``(..., 6)`` as ``[c0, c1]``.
- Axis-angle is a rotation vector: unit axis times angle in radians.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
_AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}
_EPS = 1e-12


def _as_float(a: object) -> FloatArray:
    return np.asarray(a, dtype=np.float64)


# ---------------------------------------------------------------- quaternions


def quat_identity(shape: tuple[int, ...] = ()) -> FloatArray:
    q = np.zeros((*shape, 4))
    q[..., 3] = 1.0
    return q


def _norm_last(v: FloatArray) -> FloatArray:
    """``np.linalg.norm(v, axis=-1, keepdims=True)`` for real ``v``, the same numbers (what
    that function runs for it), without its checks and copies: these arrays are a few
    dozen quaternions, so a call's overhead, not its arithmetic, is the cost."""
    return np.sqrt(np.add.reduce(v * v, axis=-1, keepdims=True))


def quat_normalize(q: object) -> FloatArray:
    q = _as_float(q)
    return q / np.maximum(_norm_last(q), _EPS)


def to_wxyz(q_xyzw: object) -> FloatArray:
    q = _as_float(q_xyzw)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def from_wxyz(q_wxyz: object) -> FloatArray:
    q = _as_float(q_wxyz)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


# The Hamilton product's terms, in the order written out:
#   x = aw bx + ax bw + ay bz - az by      y = aw by - ax bz + ay bw + az bx
#   z = aw bz + ax by - ay bx + az bw      w = aw bw - ax bx - ay by - az bz
# term t of component c is a[_MUL_A[t]] * [b, -b][_MUL_B[t, c]] (index 4 + i is -b_i).
_MUL_A = np.array([3, 0, 1, 2])
_MUL_B = np.array([[0, 1, 2, 3], [3, 6, 1, 4], [2, 3, 4, 5], [5, 0, 3, 6]])


def quat_multiply(a: object, b: object) -> FloatArray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``). All four components'
    terms in one product and their sums in order, left to right: the numbers of the
    written-out formula (x - y is x + (-y) exactly), in 5 numpy calls instead of ~30."""
    a = _as_float(a)
    b = _as_float(b)
    signed = np.concatenate([b, -b], axis=-1)
    terms = a[..., _MUL_A, None] * signed[..., _MUL_B]  # (..., term, component)
    return ((terms[..., 0, :] + terms[..., 1, :]) + terms[..., 2, :]) + terms[..., 3, :]


def quat_conjugate(q: object) -> FloatArray:
    q = _as_float(q).copy()
    q[..., :3] *= -1.0
    return q


def quat_canonical(q: object) -> FloatArray:
    """Pick the sign with w >= 0, so equal rotations compare equal."""
    q = _as_float(q)
    return np.where(q[..., 3:4] < 0.0, -q, q)


def quat_to_matrix(q: object) -> FloatArray:
    x, y, z, w = np.moveaxis(quat_normalize(q), -1, 0)
    m = np.empty((*x.shape, 3, 3))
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


# Shepperd's four candidates (rows: x, y, z, w largest; columns: x, y, z, w), each entry
# of a 3x3 matrix's flat index: an off-diagonal sum or difference ``m[i] + [m, -m][j]``
# (index 9 + k is -m_k), and a diagonal one ``((1 + d_a) + d_b) + d_c`` of the signed
# diagonal; the w row's w is ``1 + trace``, as written out: ``1 + ((m00 + m11) + m22)``.
_SHEPPERD_OFF = {  # (row, column): (i, j)
    (0, 1): (1, 3), (0, 2): (2, 6), (0, 3): (7, 14),
    (1, 0): (1, 3), (1, 2): (5, 7), (1, 3): (2, 15),
    (2, 0): (2, 6), (2, 1): (5, 7), (2, 3): (3, 10),
    (3, 0): (7, 14), (3, 1): (2, 15), (3, 2): (3, 10),
}  # fmt: skip
_OFF_CELLS = np.array([4 * r + c for r, c in _SHEPPERD_OFF])
_OFF_LEFT = np.array([i for i, _ in _SHEPPERD_OFF.values()])
_OFF_RIGHT = np.array([j for _, j in _SHEPPERD_OFF.values()])
# 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22 over [d, -d]:
_DIAG_TERMS = np.array([[0, 4, 5], [3, 1, 5], [3, 4, 2]])


def matrix_to_quat(m: object) -> FloatArray:
    """Shepperd's method: branch on the largest of trace and diagonal, stable everywhere.
    The candidates' entries are computed as written out (the same sums in the same
    order), a few gathers for all sixteen: these are a few dozen matrices a call."""
    m = _as_float(m)
    flat = m.reshape(*m.shape[:-2], 9)
    diagonal = flat[..., [0, 4, 8]]
    m00, m11, m22 = diagonal[..., 0], diagonal[..., 1], diagonal[..., 2]
    trace = m00 + m11 + m22
    candidates = np.empty((*m.shape[:-2], 16))
    candidates[..., _OFF_CELLS] = flat[..., _OFF_LEFT] + np.concatenate([flat, -flat], axis=-1)[..., _OFF_RIGHT]
    signed = np.concatenate([diagonal, -diagonal], axis=-1)[..., _DIAG_TERMS]  # (..., 3, 3)
    candidates[..., [0, 5, 10]] = ((1 + signed[..., 0]) + signed[..., 1]) + signed[..., 2]
    candidates[..., 15] = 1 + trace
    choice = np.argmax(np.stack([m00, m11, m22, trace], -1), axis=-1)
    q = np.take_along_axis(candidates.reshape(*m.shape[:-2], 4, 4), choice[..., None, None], axis=-2)[..., 0, :]
    return quat_canonical(quat_normalize(q))


def _doubled(v: FloatArray) -> FloatArray:
    """``(x, y, z, x, y, z)``: its slices ``[1:4]`` and ``[2:5]`` are v's components
    turned by one and two places (views: cheaper than two gathers)."""
    return np.concatenate([v, v], axis=-1)


def _cross_doubled(a2: FloatArray, b2: FloatArray) -> FloatArray:
    return a2[..., 1:4] * b2[..., 2:5] - a2[..., 2:5] * b2[..., 1:4]


def cross3(a: FloatArray, b: FloatArray) -> FloatArray:
    """``np.cross(a, b)`` of 3-vectors (..., 3), broadcast, as it computes it (each product
    rounded, then their difference: the same numbers) in five calls instead of its ~15."""
    return _cross_doubled(_doubled(a), _doubled(b))


def quat_rotate(q: object, v: object) -> FloatArray:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4):
    ``v + w t + u x t`` with ``t = 2 u x v`` (u the vector part; its doubled form shared)."""
    q = _as_float(q)
    v = _as_float(v)
    u2 = _doubled(q[..., :3])
    t = 2.0 * _cross_doubled(u2, _doubled(v))
    return v + q[..., 3:4] * t + _cross_doubled(u2, _doubled(t))


def slerp(q0: object, q1: object, t: object) -> FloatArray:
    """Spherical interpolation on the shortest arc; ``t`` broadcasts against (...,).

    Antipodal inputs (q and -q, the same rotation) give that rotation; nearly equal
    inputs fall back to normalised lerp where sin(theta) would lose precision.
    """
    q0 = quat_normalize(q0)
    q1 = quat_normalize(q1)
    t = _as_float(t)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0.0, -q1, q1)
    dot = np.abs(dot)
    near = dot > 0.9995
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.where(near, 1.0, np.sin(theta))
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / sin_theta)
    w1 = np.where(near, t, np.sin(t * theta) / sin_theta)
    return quat_normalize(w0 * q0 + w1 * q1)


# ---------------------------------------------------------------- Euler (BVH)


def _check_order(order: str) -> tuple[int, int, int]:
    order = order.upper()
    if order not in EULER_ORDERS:
        raise ValueError(f"Euler order must be one of {EULER_ORDERS}, got {order!r}")
    i, j, k = (_AXIS_INDEX[c] for c in order)
    return i, j, k


def _axis_matrix(axis: int, angle: FloatArray) -> FloatArray:
    c, s = np.cos(angle), np.sin(angle)
    m = np.zeros((*angle.shape, 3, 3))
    a, b = [(1, 2), (2, 0), (0, 1)][axis]
    m[..., axis, axis] = 1.0
    m[..., a, a] = c
    m[..., b, b] = c
    m[..., a, b] = -s
    m[..., b, a] = s
    return m


def euler_to_matrix(angles_rad: object, order: str) -> FloatArray:
    """``angles_rad[..., n]`` is the angle about axis ``order[n]``; intrinsic, left to right."""
    i, j, k = _check_order(order)
    a = _as_float(angles_rad)
    return _axis_matrix(i, a[..., 0]) @ _axis_matrix(j, a[..., 1]) @ _axis_matrix(k, a[..., 2])


def matrix_to_euler(m: object, order: str) -> FloatArray:
    """Inverse of ``euler_to_matrix``; the middle angle lies in [-pi/2, pi/2].

    At gimbal lock (middle angle at +-90 degrees) the first and last angles are not
    unique; the last is set to 0 and the first absorbs the whole rotation.
    """
    i, j, k = _check_order(order)
    m = _as_float(m)
    # Sign of the permutation: +1 for cyclic orders (XYZ, YZX, ZXY).
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    sin_b = np.clip(s * m[..., i, k], -1.0, 1.0)
    b = np.arcsin(sin_b)
    cos_b = np.sqrt(np.maximum(0.0, 1.0 - sin_b * sin_b))
    # Below this the free formulas divide rounding noise; the locked ones err by < cos_b.
    locked = cos_b < 1e-6
    a_free = np.arctan2(-s * m[..., j, k], m[..., k, k])
    c_free = np.arctan2(-s * m[..., i, j], m[..., i, i])
    a_locked = np.arctan2(s * m[..., k, j], m[..., j, j])
    a = np.where(locked, a_locked, a_free)
    c = np.where(locked, 0.0, c_free)
    return np.stack([a, b, c], axis=-1)


def euler_to_quat(angles_rad: object, order: str) -> FloatArray:
    return matrix_to_quat(euler_to_matrix(angles_rad, order))


def quat_to_euler(q: object, order: str) -> FloatArray:
    return matrix_to_euler(quat_to_matrix(q), order)


# ---------------------------------------------------------------- 6D, axis-angle


def matrix_to_6d(m: object) -> FloatArray:
    m = _as_float(m)
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def sixd_to_matrix(d6: object) -> FloatArray:
    """Gram-Schmidt on the two stored columns; the third is their cross product."""
    d6 = _as_float(d6)
    a1, a2 = d6[..., :3], d6[..., 3:6]
    b1 = a1 / np.maximum(_norm_last(a1), _EPS)
    a2 = a2 - np.add.reduce(b1 * a2, axis=-1, keepdims=True) * b1  # np.sum's own reduction
    b2 = a2 / np.maximum(_norm_last(a2), _EPS)
    return np.stack([b1, b2, cross3(b1, b2)], axis=-1)


def quat_to_axis_angle(q: object) -> FloatArray:
    q = quat_canonical(quat_normalize(q))
    xyz = q[..., :3]
    sin_half = _norm_last(xyz)
    angle = 2.0 * np.arctan2(sin_half, q[..., 3:4])
    # angle / sin(angle/2) -> 2 as the angle goes to 0.
    scale = np.where(sin_half > 1e-8, angle / np.maximum(sin_half, _EPS), 2.0)
    return xyz * scale


def axis_angle_to_quat(rotvec: object) -> FloatArray:
    v = _as_float(rotvec)
    angle = _norm_last(v)
    half = 0.5 * angle
    # sin(angle/2) / angle -> 1/2 as the angle goes to 0.
    scale = np.where(angle > 1e-8, np.sin(half) / np.maximum(angle, _EPS), 0.5 - angle * angle / 48.0)
    return np.concatenate([v * scale, np.cos(half)], axis=-1)
