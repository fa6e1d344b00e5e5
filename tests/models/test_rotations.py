"""Rotation math against scipy.spatial.transform.Rotation, on random and hard inputs."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from gesturestream.models.motion import rotations as rot

pytestmark = pytest.mark.unit

RNG = np.random.default_rng(7)


def random_quats(n: int) -> np.ndarray:
    return Rotation.random(n, random_state=RNG).as_quat()


def same_rotation(q1: np.ndarray, q2: np.ndarray, atol: float = 1e-9) -> bool:
    return bool(np.all(np.abs(np.abs(np.sum(q1 * q2, axis=-1)) - 1.0) < atol))


def hard_quats() -> np.ndarray:
    """180 degrees about axes, identity, and the gimbal-lock poses of every order."""
    cases = [
        Rotation.from_rotvec(np.pi * np.array(axis, float) / np.linalg.norm(axis))
        for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 1, 1])
    ]
    cases.append(Rotation.identity())
    for order in rot.EULER_ORDERS:
        for middle in (90.0, -90.0):
            cases.append(Rotation.from_euler(order, [30.0, middle, -50.0], degrees=True))
    return np.stack([c.as_quat() for c in cases])


def test_quat_matrix_round_trip_matches_scipy():
    q = np.concatenate([random_quats(500), hard_quats()])
    m = rot.quat_to_matrix(q)
    np.testing.assert_allclose(m, Rotation.from_quat(q).as_matrix(), atol=1e-12)
    assert same_rotation(rot.matrix_to_quat(m), q)
    assert np.all(rot.matrix_to_quat(m)[:, 3] >= 0)


def test_quat_multiply_and_rotate_match_scipy():
    a, b = random_quats(200), random_quats(200)
    expected = (Rotation.from_quat(a) * Rotation.from_quat(b)).as_quat()
    assert same_rotation(rot.quat_multiply(a, b), expected)
    v = RNG.normal(size=(200, 3))
    np.testing.assert_allclose(rot.quat_rotate(a, v), Rotation.from_quat(a).apply(v), atol=1e-12)


def test_wxyz_edges():
    q = random_quats(10)
    wxyz = rot.to_wxyz(q)
    np.testing.assert_array_equal(wxyz[:, 0], q[:, 3])
    np.testing.assert_array_equal(rot.from_wxyz(wxyz), q)


@pytest.mark.parametrize("order", rot.EULER_ORDERS)
def test_euler_to_matrix_matches_scipy_intrinsic(order):
    angles = RNG.uniform(-np.pi, np.pi, size=(300, 3))
    expected = Rotation.from_euler(order, angles).as_matrix()  # upper case: intrinsic, like BVH
    np.testing.assert_allclose(rot.euler_to_matrix(angles, order), expected, atol=1e-12)


@pytest.mark.parametrize("order", rot.EULER_ORDERS)
def test_matrix_to_euler_matches_scipy_away_from_lock(order):
    q = random_quats(300)
    ours = rot.quat_to_euler(q, order)
    theirs = Rotation.from_quat(q).as_euler(order)
    away = np.abs(np.abs(theirs[:, 1]) - np.pi / 2) > 1e-3
    np.testing.assert_allclose(ours[away], theirs[away], atol=1e-8)


@pytest.mark.parametrize("order", rot.EULER_ORDERS)
def test_euler_round_trip_through_gimbal_lock_and_180(order):
    q = hard_quats()
    back = rot.euler_to_quat(rot.quat_to_euler(q, order), order)
    assert same_rotation(back, q, atol=1e-9)
    angles = rot.quat_to_euler(q, order)
    assert np.all(np.abs(angles[:, 1]) <= np.pi / 2 + 1e-12)


def test_6d_round_trip_and_gram_schmidt():
    q = np.concatenate([random_quats(300), hard_quats()])
    m = Rotation.from_quat(q).as_matrix()
    d6 = rot.matrix_to_6d(m)
    assert d6.shape == (len(q), 6)
    np.testing.assert_allclose(rot.sixd_to_matrix(d6), m, atol=1e-12)
    # A network's raw output is not orthonormal: Gram-Schmidt must still give a rotation.
    noisy = rot.sixd_to_matrix(d6 * 3.0 + RNG.normal(scale=0.1, size=d6.shape))
    np.testing.assert_allclose(noisy @ np.swapaxes(noisy, -1, -2), np.broadcast_to(np.eye(3), noisy.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(noisy), 1.0, atol=1e-12)


def test_axis_angle_matches_scipy_including_tiny_and_180():
    q = np.concatenate([random_quats(300), hard_quats(), Rotation.from_rotvec([[1e-10, 0, 0]]).as_quat()])
    ours = rot.quat_to_axis_angle(q)
    theirs = Rotation.from_quat(q).as_rotvec()
    # At exactly 180 degrees the axis sign is a free choice: compare rotations.
    assert same_rotation(rot.axis_angle_to_quat(ours), q)
    not_half_turn = np.linalg.norm(theirs, axis=1) < np.pi - 1e-6
    np.testing.assert_allclose(ours[not_half_turn], theirs[not_half_turn], atol=1e-9)
    v = RNG.normal(size=(100, 3))
    assert same_rotation(rot.axis_angle_to_quat(v), Rotation.from_rotvec(v).as_quat())


def test_slerp_matches_scipy_on_shortest_arc():
    a, b = random_quats(200), random_quats(200)
    t = RNG.uniform(0, 1, size=200)
    ours = rot.slerp(a, b, t)
    for i in range(200):
        expected = Slerp([0, 1], Rotation.from_quat([a[i], b[i]]))([t[i]]).as_quat()[0]
        assert same_rotation(ours[i : i + 1], expected[None], atol=1e-9)


def test_slerp_antipodal_and_near_identical_inputs():
    q = random_quats(50)
    # q and -q are one rotation: every point of the interpolation is that rotation.
    for t in (0.0, 0.3, 1.0):
        assert same_rotation(rot.slerp(q, -q, np.full(50, t)), q)
    nearly = rot.quat_normalize(q + 1e-9)
    mid = rot.slerp(q, nearly, np.full(50, 0.5))
    assert np.all(np.isfinite(mid))
    assert same_rotation(mid, q, atol=1e-12)
    # Shortest arc: interpolating toward -b gives the same path as toward b.
    b = random_quats(50)
    assert same_rotation(rot.slerp(q, b, np.full(50, 0.4)), rot.slerp(q, -b, np.full(50, 0.4)))
    # Endpoints are exact.
    assert same_rotation(rot.slerp(q, b, np.zeros(50)), q)
    assert same_rotation(rot.slerp(q, b, np.ones(50)), b)


def _written_out_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def _written_out_shepperd(m: np.ndarray) -> np.ndarray:
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    rows = [
        [1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]],
        [m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]],
        [m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22, m[..., 1, 0] - m[..., 0, 1]],
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + trace],
    ]
    candidates = np.stack([np.stack(row, -1) for row in rows], axis=-2)
    choice = np.argmax(np.stack([m00, m11, m22, trace], -1), axis=-1)
    q = np.take_along_axis(candidates, choice[..., None, None], axis=-2)[..., 0, :]
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    return np.where(q[..., 3:4] < 0.0, -q, q)


def test_the_few_call_forms_give_the_written_out_formulas_numbers_bit_for_bit():
    """quat_multiply, matrix_to_quat, the cross product (cross3: quat_rotate, sixd_to_matrix) and the norms are
    written for few numpy calls (these arrays hold a few dozen joints: call overhead is
    their cost); they must give the plain formulas' numbers exactly, not nearly: a speed
    refactor changes no number (the golden clip sessions are byte-compared)."""
    shapes = [(), (5,), (3, 4, 22), (2, 1)]
    for shape in shapes:
        a, b = RNG.standard_normal((*shape, 4)), RNG.standard_normal((*shape, 4)) * 1e-3
        assert np.array_equal(rot.quat_multiply(a, b), _written_out_multiply(a, b))
        assert np.array_equal(rot.quat_normalize(a), a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12))
        six = RNG.standard_normal((*shape, 6))
        matrix = rot.sixd_to_matrix(six)
        assert np.array_equal(matrix[..., 2], np.cross(matrix[..., 0], matrix[..., 1]))
        for m in (matrix, RNG.standard_normal((*shape, 3, 3)), np.broadcast_to(np.diag([1.0, -1.0, -1.0]), (*shape, 3, 3))):
            assert np.array_equal(rot.matrix_to_quat(m), _written_out_shepperd(m))
        u, v = RNG.standard_normal((*shape, 3)), RNG.standard_normal((*shape, 3)) * 1e3
        assert np.array_equal(rot.cross3(u, v), np.cross(u, v))
        q = rot.quat_normalize(a)
        t = 2.0 * np.cross(q[..., :3], v)
        assert np.array_equal(rot.quat_rotate(q, v), v + q[..., 3:4] * t + np.cross(q[..., :3], t))
    wide = RNG.standard_normal((5, 1, 22, 4)), RNG.standard_normal((1, 3, 22, 4))
    assert np.array_equal(rot.quat_multiply(*wide), _written_out_multiply(*wide))  # broadcasting
    assert np.array_equal(rot.cross3(wide[0][..., :3], wide[1][..., :3]), np.cross(wide[0][..., :3], wide[1][..., :3]))
