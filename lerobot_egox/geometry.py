"""Rigid-body geometry used everywhere in EgoX: SE(3), rotation representations and frame changes into F_u.

All functions are NumPy, batched over leading dimensions. Homogeneous transforms are ``(..., 4, 4)``;
``T_a_b`` maps points in frame b to frame a. Quaternions are ``(w, x, y, z)`` (MuJoCo's order). The 6D rotation
is the first two columns of the rotation matrix, column 0 then column 1 (Zhou et al., 2019). The rotation
conversions and slerp are written out rather than taken from scipy's ``Rotation``, which the tests check them
against: scipy's results differ from these by an ulp, and the Scoop experts' particle contacts turn an ulp into
different episodes (10 of the 24 rows of the 50-seed expert table differ, 4 in the success count by 1 or 2 of
50), while replays must stay bit-identical.
"""

from __future__ import annotations

import numpy as np


def se3(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Build ``(..., 4, 4)`` transforms from ``(..., 3, 3)`` rotations and ``(..., 3)`` translations."""
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    batch = np.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    out = np.zeros((*batch, 4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def se3_inverse(transform: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms, using the transpose of the rotation."""
    rotation_t = np.swapaxes(transform[..., :3, :3], -1, -2)
    return se3(rotation_t, -np.einsum("...ij,...j->...i", rotation_t, transform[..., :3, 3]))


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``(..., 4, 4)`` transforms to ``(..., N, 3)`` points."""
    return np.einsum("...ij,...nj->...ni", transform[..., :3, :3], points) + transform[..., None, :3, 3]


def _elementary(angle: float | np.ndarray, axis: int) -> np.ndarray:
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros((*angle.shape, 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[..., axis, axis] = 1.0
    out[..., i, i], out[..., i, j], out[..., j, i], out[..., j, j] = c, -s, s, c
    return out


def rot_x(angle: float | np.ndarray) -> np.ndarray:
    """Rotation(s) about x by ``angle`` (scalar or array) radians."""
    return _elementary(angle, 0)


def rot_y(angle: float | np.ndarray) -> np.ndarray:
    """Rotation(s) about y by ``angle`` (scalar or array) radians."""
    return _elementary(angle, 1)


def rot_z(angle: float | np.ndarray) -> np.ndarray:
    """Rotation(s) about z by ``angle`` (scalar or array) radians."""
    return _elementary(angle, 2)


def slerp(r0: np.ndarray, r1: np.ndarray, fraction: float) -> np.ndarray:
    """The rotation ``fraction`` of the way from ``r0`` to ``r1`` along the shortest arc (3x3 matrices)."""
    q0, q1 = quat_from_matrix(r0), quat_from_matrix(r1)
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + fraction * (q1 - q0)
    else:
        theta = np.arccos(dot)
        q = (np.sin((1 - fraction) * theta) * q0 + np.sin(fraction * theta) * q1) / np.sin(theta)
    return matrix_from_quat(q)


def rot6d_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` -> ``(..., 6)``: column 0 then column 1."""
    return np.concatenate([rotation[..., :, 0], rotation[..., :, 1]], axis=-1)


def matrix_from_rot6d(rot6d: np.ndarray) -> np.ndarray:
    """``(..., 6)`` -> ``(..., 3, 3)`` by Gram-Schmidt; exact inverse of :func:`rot6d_from_matrix` on rotations."""
    a, b = rot6d[..., :3], rot6d[..., 3:6]
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(x * b, axis=-1, keepdims=True) * x
    y = b / np.linalg.norm(b, axis=-1, keepdims=True)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


ROT6D_MIN_NORM = 1e-6  # shorter 6D columns have no reliable direction (and underflow when squared)
ROT6D_MAX_NORM = 1e6  # longer ones are not a rotation anyone meant (and overflow when squared, from ~1e154)
ROT6D_MIN_SINE = 1e-3  # columns closer to parallel (about 0.06 degrees) leave the second axis to rounding noise


def rot6d_is_degenerate(rot6d: np.ndarray) -> np.ndarray:
    """``(..., 6)`` -> ``(...)`` bool: True where :func:`matrix_from_rot6d` has no well-defined answer.

    That is where a column is not finite, shorter than :data:`ROT6D_MIN_NORM` or longer than
    :data:`ROT6D_MAX_NORM`, or where the sine of the angle between the columns is below :data:`ROT6D_MIN_SINE`
    (zero, parallel or anti-parallel columns). Any 6D rotation written by :func:`rot6d_from_matrix` passes.
    """
    a, b = rot6d[..., :3], rot6d[..., 3:6]
    with np.errstate(all="ignore"):
        norm_a, norm_b = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
        sine = np.linalg.norm(np.cross(a, b), axis=-1) / (norm_a * norm_b)
    # Written as "not (all fine)" so that NaN, which fails every comparison, counts as degenerate.
    fine = (norm_a >= ROT6D_MIN_NORM) & (norm_a <= ROT6D_MAX_NORM) & (norm_b >= ROT6D_MIN_NORM)
    fine &= (norm_b <= ROT6D_MAX_NORM) & (sine >= ROT6D_MIN_SINE)
    return ~fine


def rot6d_error(rot6d: np.ndarray) -> np.ndarray:
    """How far ``(..., 6)`` is from a valid 6D rotation: max of |norm - 1| of both columns and |their dot|."""
    a, b = rot6d[..., :3], rot6d[..., 3:6]
    return np.maximum.reduce(
        [np.abs(np.linalg.norm(a, axis=-1) - 1), np.abs(np.linalg.norm(b, axis=-1) - 1), np.abs(np.sum(a * b, -1))]
    )


def rotation_error(rotation: np.ndarray) -> np.ndarray:
    """``max |R^T R - I|`` plus ``|det R - 1|``: zero for proper rotations."""
    eye = np.eye(3)
    ortho = np.abs(np.swapaxes(rotation, -1, -2) @ rotation - eye).max(axis=(-1, -2))
    return ortho + np.abs(np.linalg.det(rotation) - 1.0)


def matrix_from_quat(quat: np.ndarray) -> np.ndarray:
    """``(..., 4)`` quaternions (w, x, y, z), normalised first, -> ``(..., 3, 3)``."""
    q = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` -> ``(..., 4)`` unit quaternions (w, x, y, z) with w >= 0 (Shepperd's method)."""
    m = np.asarray(rotation, dtype=np.float64)
    r = {(i, j): m[..., i, j] for i in range(3) for j in range(3)}
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    # 4*q_i^2 for each component; the largest gives the numerically stable branch.
    cands = np.stack([1 + trace, 1 + 2 * r[0, 0] - trace, 1 + 2 * r[1, 1] - trace, 1 + 2 * r[2, 2] - trace], -1)
    s = 2.0 * np.sqrt(np.maximum(cands, 1e-12))
    s0, s1, s2, s3 = (s[..., i] for i in range(4))
    branches = np.stack(
        [
            np.stack([s0 / 4, (r[2, 1] - r[1, 2]) / s0, (r[0, 2] - r[2, 0]) / s0, (r[1, 0] - r[0, 1]) / s0], -1),
            np.stack([(r[2, 1] - r[1, 2]) / s1, s1 / 4, (r[0, 1] + r[1, 0]) / s1, (r[0, 2] + r[2, 0]) / s1], -1),
            np.stack([(r[0, 2] - r[2, 0]) / s2, (r[0, 1] + r[1, 0]) / s2, s2 / 4, (r[1, 2] + r[2, 1]) / s2], -1),
            np.stack([(r[1, 0] - r[0, 1]) / s3, (r[0, 2] + r[2, 0]) / s3, (r[1, 2] + r[2, 1]) / s3, s3 / 4], -1),
        ],
        -2,
    )
    best = np.argmax(cands, axis=-1)
    q = np.take_along_axis(branches, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def pose9_from_transform(transform: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` -> ``(..., 9)`` EgoX pose (xyz + 6D rotation)."""
    return np.concatenate([transform[..., :3, 3], rot6d_from_matrix(transform[..., :3, :3])], axis=-1)


def transform_from_pose9(pose: np.ndarray) -> np.ndarray:
    """``(..., 9)`` EgoX pose -> ``(..., 4, 4)``."""
    return se3(matrix_from_rot6d(pose[..., 3:9]), pose[..., :3])


def relative_transform(reference: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """``inv(T_w_ref) @ T_w_x``: the pose of x expressed in the reference frame."""
    return se3_inverse(reference) @ transform


def chunk_relative(chunk: np.ndarray) -> np.ndarray:
    """EgoScale's relative chunk ``dW_t = inv(W_0) W_t`` for a ``(..., H, 4, 4)`` pose chunk."""
    return se3_inverse(chunk[..., :1, :, :]) @ chunk


def gravity_aligned_frame(
    world_from_camera: np.ndarray,
    camera_forward: np.ndarray,
    world_up: tuple[float, float, float] = (0.0, 0.0, 1.0),
) -> np.ndarray:
    """The F_u pose in the world for a camera pose: origin at the camera, z = world up, x = camera forward
    projected onto the horizontal plane, y = z x x (left).

    ``camera_forward`` is the viewing direction in the camera's own axes (``[0, 0, 1]`` for OpenCV cameras,
    ``[0, 0, -1]`` for MuJoCo/OpenGL cameras). Raises if the camera looks straight up or down.
    """
    rotation = world_from_camera[..., :3, :3]
    forward = np.einsum("...ij,j->...i", rotation, np.asarray(camera_forward, dtype=np.float64))
    up = np.asarray(world_up, dtype=np.float64) / np.linalg.norm(world_up)
    forward = forward - np.sum(forward * up, axis=-1, keepdims=True) * up
    norm = np.linalg.norm(forward, axis=-1, keepdims=True)
    if np.any(norm < 1e-6):
        raise ValueError("camera looks straight along gravity: F_u's forward axis is undefined")
    x = forward / norm
    z = np.broadcast_to(up, x.shape)
    y = np.cross(z, x)
    return se3(np.stack([x, y, z], axis=-1), world_from_camera[..., :3, 3])
