import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from lerobot_egox import geometry

finite = st.floats(-10, 10, allow_nan=False, width=64)
quats = arrays(np.float64, 4, elements=st.floats(-1, 1, width=64)).filter(lambda q: np.linalg.norm(q) > 0.1)
vec3 = arrays(np.float64, 3, elements=finite)


def random_transforms(rng: np.random.Generator, n: int) -> np.ndarray:
    return geometry.se3(geometry.matrix_from_quat(rng.normal(size=(n, 4))), rng.normal(size=(n, 3)))


@given(quats)
def test_quaternion_matrix_round_trip(quat):
    rotation = geometry.matrix_from_quat(quat)
    assert geometry.rotation_error(rotation) < 1e-9
    back = geometry.quat_from_matrix(rotation)
    expected = quat / np.linalg.norm(quat) * np.sign(quat[0] if abs(quat[0]) > 1e-12 else 1.0)
    # q and -q are the same rotation; the canonical form has w >= 0.
    assert np.allclose(geometry.matrix_from_quat(back), rotation, atol=1e-9)
    if abs(quat[0]) / np.linalg.norm(quat) > 1e-6:
        assert np.allclose(back, expected, atol=1e-7)


@given(quats)
def test_rot6d_round_trip_and_orthonormality(quat):
    rotation = geometry.matrix_from_quat(quat)
    rot6d = geometry.rot6d_from_matrix(rotation)
    assert rot6d.shape == (6,)
    assert geometry.rot6d_error(rot6d) < 1e-9
    assert np.allclose(geometry.matrix_from_rot6d(rot6d), rotation, atol=1e-9)


@given(arrays(np.float64, 6, elements=finite).filter(lambda v: np.linalg.norm(np.cross(v[:3], v[3:])) > 1e-2))
def test_gram_schmidt_gives_rotations(rot6d):
    rotation = geometry.matrix_from_rot6d(rot6d)
    assert geometry.rotation_error(rotation) < 1e-9
    # The first column keeps the direction of the first vector.
    assert np.allclose(rotation[:, 0], rot6d[:3] / np.linalg.norm(rot6d[:3]))


@settings(max_examples=50)
@given(quats, vec3, quats, vec3)
def test_se3_inverse_and_composition(q1, t1, q2, t2):
    a = geometry.se3(geometry.matrix_from_quat(q1), t1)
    b = geometry.se3(geometry.matrix_from_quat(q2), t2)
    assert np.allclose(a @ geometry.se3_inverse(a), np.eye(4), atol=1e-9)
    assert np.allclose(geometry.se3_inverse(a @ b), geometry.se3_inverse(b) @ geometry.se3_inverse(a), atol=1e-9)
    assert np.allclose(geometry.relative_transform(a, a @ b), b, atol=1e-9)
    pose = geometry.pose9_from_transform(a)
    assert np.allclose(geometry.transform_from_pose9(pose), a, atol=1e-9)


def test_batched_shapes_and_points():
    rng = np.random.default_rng(0)
    transforms = random_transforms(rng, 5)
    points = rng.normal(size=(5, 7, 3))
    moved = geometry.transform_points(transforms, points)
    back = geometry.transform_points(geometry.se3_inverse(transforms), moved)
    assert moved.shape == (5, 7, 3)
    assert np.allclose(back, points)
    assert geometry.quat_from_matrix(transforms[:, :3, :3]).shape == (5, 4)


def test_chunk_relative_cancels_a_common_frame():
    rng = np.random.default_rng(1)
    chunk = random_transforms(rng, 6)
    egomotion = random_transforms(rng, 1)[0]
    relative = geometry.chunk_relative(chunk)
    assert np.allclose(relative[0], np.eye(4), atol=1e-9)
    assert np.allclose(geometry.chunk_relative(egomotion @ chunk), relative, atol=1e-9)


def test_gravity_aligned_frame_from_a_pitched_opencv_camera():
    # A camera 1.5 m up, looking along world +y and pitched 40 degrees down, in OpenCV axes.
    pitch = np.deg2rad(40)
    forward = np.array([0.0, np.cos(pitch), -np.sin(pitch)])
    right = np.array([1.0, 0.0, 0.0])
    down = np.cross(forward, right)
    camera = geometry.se3(np.stack([right, down, forward], axis=-1), [0.2, 0.0, 1.5])
    frame = geometry.gravity_aligned_frame(camera, camera_forward=(0, 0, 1))
    assert np.allclose(frame[:3, 3], [0.2, 0.0, 1.5])
    assert np.allclose(frame[:3, 0], [0, 1, 0], atol=1e-12)  # x: forward, horizontal
    assert np.allclose(frame[:3, 1], [-1, 0, 0], atol=1e-12)  # y: left of the camera
    assert np.allclose(frame[:3, 2], [0, 0, 1])  # z: up
    # A point straight ahead of the camera is in front (x > 0) and below (z < 0) in F_u.
    point = camera[:3, 3] + 1.0 * forward
    local = geometry.transform_points(geometry.se3_inverse(frame), point[None])[0]
    assert local[0] > 0 and local[2] < 0 and abs(local[1]) < 1e-12


def test_camera_looking_down_has_no_forward_axis():
    down = geometry.se3(np.diag([1.0, -1.0, -1.0]), np.zeros(3))
    with pytest.raises(ValueError, match="forward axis"):
        geometry.gravity_aligned_frame(down, camera_forward=(0, 0, 1))


def test_elementary_rotations_and_slerp():
    angles = np.array([0.3, -1.2])
    for rot, axis in ((geometry.rot_x, 0), (geometry.rot_y, 1), (geometry.rot_z, 2)):
        r = rot(angles)
        assert r.shape == (2, 3, 3) and geometry.rotation_error(r).max() < 1e-12
        assert np.allclose(r[:, :, axis], np.eye(3)[axis])  # the axis is fixed
        assert np.allclose(rot(0.3) @ rot(0.5), rot(0.8))
    assert np.allclose(geometry.rot_z(np.pi / 2) @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(geometry.rot_y(np.pi / 2) @ [0, 0, 1], [1, 0, 0])
    r0, r1 = geometry.rot_z(0.2), geometry.rot_z(1.0)
    assert np.allclose(geometry.slerp(r0, r1, 0.25), geometry.rot_z(0.4))
    assert np.allclose(geometry.slerp(r0, r1, 0.0), r0) and np.allclose(geometry.slerp(r0, r1, 1.0), r1)


def test_rotations_agree_with_scipy():
    """The rotation conversions are written out (so that expert replays stay bit-identical; scipy's differ from them
    by an ulp, which Scoop's particle contacts turn into different outcomes) and checked against scipy's Rotation."""
    from scipy.spatial.transform import Rotation, Slerp

    rng = np.random.default_rng(0)
    angles = rng.uniform(-np.pi, np.pi, 200)
    for rot, axis in ((geometry.rot_x, "x"), (geometry.rot_y, "y"), (geometry.rot_z, "z")):
        np.testing.assert_allclose(rot(angles), Rotation.from_euler(axis, angles[:, None]).as_matrix(), atol=1e-12)
    quat = rng.normal(size=(200, 4))
    reference = Rotation.from_quat(quat[:, [1, 2, 3, 0]])
    np.testing.assert_allclose(geometry.matrix_from_quat(quat), reference.as_matrix(), atol=1e-12)
    expected = reference.as_quat(canonical=True)[:, [3, 0, 1, 2]]
    expected *= np.where(expected[:, :1] < 0, -1.0, 1.0)  # w >= 0
    np.testing.assert_allclose(geometry.quat_from_matrix(reference.as_matrix()), expected, atol=1e-12)
    matrices = reference.as_matrix()
    for i, fraction in enumerate(rng.uniform(0, 1, 50)):
        pair = Rotation.from_matrix(matrices[i : i + 2])
        np.testing.assert_allclose(
            geometry.slerp(matrices[i], matrices[i + 1], fraction), Slerp([0, 1], pair)(fraction).as_matrix(), atol=1e-9
        )


@given(quats)
def test_rot6d_of_every_rotation_is_not_degenerate(quat):
    rot6d = geometry.rot6d_from_matrix(geometry.matrix_from_quat(quat))
    assert not geometry.rot6d_is_degenerate(rot6d)
    assert not geometry.rot6d_is_degenerate(rot6d.astype(np.float32))  # as stored in datasets and actions


@given(vec3.filter(lambda v: np.linalg.norm(v) > 1e-3), st.sampled_from([1.0, -1.0, 1e-3, 7.0]))
def test_zero_parallel_and_out_of_range_columns_are_degenerate(column, scale):
    degenerate = [
        np.zeros(6),
        np.concatenate([column, scale * column]),  # parallel or anti-parallel
        np.concatenate([column, np.zeros(3)]),
        np.concatenate([np.zeros(3), column]),
        np.concatenate([column * 1e-300, np.cross(column, [1.0, 2.0, 3.0]) * 1e-300]),  # underflows when squared
        np.concatenate([column * 1e300, np.cross(column, [1.0, 2.0, 3.0]) * 1e300]),  # overflows when squared
        np.concatenate([column, [np.nan, 0.0, 1.0]]),
    ]
    assert geometry.rot6d_is_degenerate(np.stack(degenerate)).all()


def test_rot6d_degeneracy_thresholds():
    x, y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    tilt = geometry.ROT6D_MIN_SINE * 2
    assert not geometry.rot6d_is_degenerate(np.concatenate([x, x + tilt * y]))
    assert geometry.rot6d_is_degenerate(np.concatenate([x, x + tilt / 4 * y]))
    assert not geometry.rot6d_is_degenerate(np.concatenate([x, y]) * geometry.ROT6D_MAX_NORM / 2)
    assert geometry.rot6d_is_degenerate(np.concatenate([x, y]) * geometry.ROT6D_MAX_NORM * 2)
    assert geometry.rot6d_is_degenerate(np.concatenate([x, y]) * geometry.ROT6D_MIN_NORM / 2)


@given(arrays(np.float64, 6, elements=st.floats(-1e8, 1e8, allow_nan=False, allow_subnormal=False, width=64)))
def test_every_non_degenerate_rot6d_gives_a_rotation(rot6d):
    if not geometry.rot6d_is_degenerate(rot6d):
        assert geometry.rotation_error(geometry.matrix_from_rot6d(rot6d)) < 1e-9
