"""Rotation representations: Euler angles (BVH channel orders), axis-angle, unit quaternions, the continuous
6D form, and slerp. Every function takes numpy arrays or torch tensors and returns the same kind.

Conventions (the ones BVH and the paper use):
- Matrices act on column vectors, `x' = R @ x`, and are stored `(..., 3, 3)` with `R[..., row, col]`.
- Euler order is a string of axis letters in BVH channel order, e.g. "ZXY" for
  `Zrotation Xrotation Yrotation`; the matrix is `R = R_Z(a1) @ R_X(a2) @ R_Y(a3)` (intrinsic rotations,
  first angle <-> first letter). This is scipy's `Rotation.from_euler("ZXY", ...)` (upper case).
- Axis-angle is the rotation vector `r = angle * axis` (radians), angle in [0, pi].
- Quaternions are (w, x, y, z), returned with w >= 0.
- 6D is Zhou et al. 2019 ("On the continuity of rotation representations"): the first two COLUMNS of R,
  `[R[:,0], R[:,1]]` -> (..., 6); back by Gram-Schmidt, third column their cross product.

Generic over the array module: `array_module(x)` picks numpy or torch from the inputs' types, so each
formula is written once. torch is imported only when a tensor is passed in.
"""

from __future__ import annotations

import numpy as np

AXES = "XYZ"


def array_module(*arrays):
    """numpy, or torch when any of `arrays` is a torch tensor (torch is not imported otherwise)."""
    for a in arrays:
        if type(a).__module__.split(".")[0] == "torch":
            import torch

            return torch
    return np


def as_float_array(xp, x, like=None):
    """`x` as a floating array of module `xp`: numpy float64 unless already floating; for torch, the dtype
    and device of `like` when given (so numpy weights can meet torch transforms)."""
    if xp is np:
        x = np.asarray(x)
        return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)
    if like is not None:
        return xp.as_tensor(x, dtype=like.dtype, device=like.device)
    x = xp.as_tensor(x)
    return x if x.is_floating_point() else x.to(xp.float64)


def _stack_matrix(xp, entries):
    """3x3 nested list of (...) arrays -> (..., 3, 3)."""
    return xp.stack([xp.stack(row, axis=-1) for row in entries], axis=-2)


def _cross(xp, a, b):
    """(..., 3) x (..., 3) -> (..., 3); written out so numpy and torch agree on broadcasting."""
    return xp.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _norm(xp, v):
    """(..., n) -> (...) Euclidean norm."""
    return xp.sqrt(xp.sum(v * v, axis=-1))


def identity_like(x, batch_shape=None):
    """(..., 3, 3) identity matrices of `x`'s module/dtype/device; batch shape `x.shape[:-2]` by default."""
    xp = array_module(x)
    shape = tuple(x.shape[:-2]) if batch_shape is None else tuple(batch_shape)
    if xp is np:
        return np.broadcast_to(np.eye(3, dtype=x.dtype), shape + (3, 3)).copy()
    return xp.eye(3, dtype=x.dtype, device=x.device).expand(*shape, 3, 3).clone()


def check_order(order: str) -> str:
    """Validate a Tait-Bryan order (3 distinct letters of XYZ, e.g. "ZXY"); returns it upper-cased."""
    upper = str(order).upper()
    if len(upper) != 3 or sorted(upper) != list(AXES):
        raise ValueError(f"Euler order must be 3 distinct letters of XYZ (e.g. 'ZXY'), got {order!r}")
    return upper


def axis_rotation(axis: str, angle):
    """Rotation by `angle` (radians, (...) array) about one coordinate axis "X", "Y" or "Z" -> (..., 3, 3)."""
    xp = array_module(angle)
    angle = as_float_array(xp, angle)
    c, s = xp.cos(angle), xp.sin(angle)
    one, zero = xp.ones_like(angle), xp.zeros_like(angle)
    axis = axis.upper()
    if axis == "X":
        return _stack_matrix(xp, [[one, zero, zero], [zero, c, -s], [zero, s, c]])
    if axis == "Y":
        return _stack_matrix(xp, [[c, zero, s], [zero, one, zero], [-s, zero, c]])
    if axis == "Z":
        return _stack_matrix(xp, [[c, -s, zero], [s, c, zero], [zero, zero, one]])
    raise ValueError(f"axis must be X, Y or Z, got {axis!r}")


def euler_to_matrix(angles, order: str, degrees: bool = False):
    """Euler angles -> rotation matrices.

    angles: (..., k) in `order`'s letter order; order: k axis letters (k = 1..3; a BVH joint may have fewer
    than 3 rotation channels), e.g. "ZXY". Returns (..., 3, 3) = R_{order[0]}(a0) @ R_{order[1]}(a1) @ ...
    """
    xp = array_module(angles)
    angles = as_float_array(xp, angles)
    if not 1 <= len(order) <= 3 or angles.shape[-1] != len(order):
        raise ValueError(f"angles (..., {angles.shape[-1]}) do not match Euler order {order!r}")
    if degrees:
        angles = angles * (np.pi / 180.0)
    matrix = axis_rotation(order[0], angles[..., 0])
    for i in range(1, len(order)):
        matrix = matrix @ axis_rotation(order[i], angles[..., i])
    return matrix


def matrix_to_euler(matrix, order: str, degrees: bool = False):
    """Rotation matrices (..., 3, 3) -> Euler angles (..., 3) with `euler_to_matrix(angles, order) == matrix`.

    For R = R_i(a) R_j(b) R_k(c) with (i, j, k) the axes of `order` and e = +1 for a cyclic order
    (XYZ, YZX, ZXY), -1 otherwise: b = atan2(e R_ik, sqrt(R_ii^2 + R_ij^2)) in [-pi/2, pi/2],
    a = atan2(-e R_jk, R_kk), c = atan2(-e R_ij, R_ii). At gimbal lock (|cos b| < 1e-14) a and c are not
    separable: c = 0 and a = atan2(e R_kj, R_jj), which reproduces the matrix exactly.
    """
    order = check_order(order)
    xp = array_module(matrix)
    m = as_float_array(xp, matrix)
    i, j, k = (AXES.index(a) for a in order)
    e = 1.0 if (j - i) % 3 == 1 else -1.0
    cos_b = xp.sqrt(m[..., i, i] ** 2 + m[..., i, j] ** 2)
    b = xp.arctan2(e * m[..., i, k], cos_b)
    a_regular = xp.arctan2(-e * m[..., j, k], m[..., k, k])
    c_regular = xp.arctan2(-e * m[..., i, j], m[..., i, i])
    locked = cos_b < 1e-14
    a = xp.where(locked, xp.arctan2(e * m[..., k, j], m[..., j, j]), a_regular)
    c = xp.where(locked, xp.zeros_like(c_regular), c_regular)
    angles = xp.stack([a, b, c], axis=-1)
    return angles * (180.0 / np.pi) if degrees else angles


def axis_angle_to_matrix(rotvec):
    """Rotation vectors (..., 3) (radians) -> matrices (..., 3, 3) by Rodrigues' formula
    R = I + A [r]x + B [r]x^2, A = sin(t)/t, B = (1 - cos t)/t^2, t = |r| (Taylor series below t = 1e-4)."""
    xp = array_module(rotvec)
    r = as_float_array(xp, rotvec)
    theta2 = xp.sum(r * r, axis=-1)
    theta = xp.sqrt(theta2)
    small = theta < 1e-4
    safe = xp.where(small, xp.ones_like(theta), theta)
    a = xp.where(small, 1.0 - theta2 / 6.0, xp.sin(safe) / safe)
    b = xp.where(small, 0.5 - theta2 / 24.0, (1.0 - xp.cos(safe)) / (safe * safe))
    zero = xp.zeros_like(theta)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    skew = _stack_matrix(xp, [[zero, -z, y], [z, zero, -x], [-y, x, zero]])
    return identity_like(skew) + a[..., None, None] * skew + b[..., None, None] * (skew @ skew)


def matrix_to_quaternion(matrix):
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) as (w, x, y, z), w >= 0.

    Each of the four standard formulas divides by one component; the one dividing by the largest is used,
    so the result is accurate for every rotation (including 180 degrees).
    """
    xp = array_module(matrix)
    m = as_float_array(xp, matrix)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4 w^2, 4 x^2, 4 y^2, 4 z^2
    squares = xp.stack([1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22,
                        1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22], axis=-1)
    twice = xp.sqrt(xp.clip(squares, 0.0, None))  # 2|w|, 2|x|, 2|y|, 2|z|
    candidates = xp.stack([
        xp.stack([squares[..., 0], m21 - m12, m02 - m20, m10 - m01], axis=-1),
        xp.stack([m21 - m12, squares[..., 1], m10 + m01, m02 + m20], axis=-1),
        xp.stack([m02 - m20, m10 + m01, squares[..., 2], m12 + m21], axis=-1),
        xp.stack([m10 - m01, m20 + m02, m21 + m12, squares[..., 3]], axis=-1),
    ], axis=-2)  # (..., 4 candidates, 4 components), candidate n scaled by 4 q_n
    candidates = candidates / (2.0 * xp.clip(twice, 0.1, None))[..., None]
    best = xp.argmax(twice, axis=-1)
    chosen = xp.stack([best == n for n in range(4)], axis=-1)
    q = xp.sum(xp.where(chosen[..., None], candidates, xp.zeros_like(candidates)), axis=-2)
    q = q / _norm(xp, q)[..., None]
    return xp.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(quaternion):
    """Quaternions (..., 4) as (w, x, y, z) (normalised here) -> rotation matrices (..., 3, 3)."""
    xp = array_module(quaternion)
    q = as_float_array(xp, quaternion)
    q = q / _norm(xp, q)[..., None]
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return _stack_matrix(xp, [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_axis_angle(matrix):
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3), angle in [0, pi].

    Through the quaternion (w, v): angle = 2 atan2(|v|, w), r = angle v / |v|; for |v| < 1e-8 the series
    angle / |v| = (2 / w)(1 - |v|^2 / (3 w^2)) avoids 0/0.
    """
    xp = array_module(matrix)
    q = matrix_to_quaternion(matrix)
    w, v = q[..., 0], q[..., 1:]
    n = _norm(xp, v)
    small = n < 1e-8
    safe = xp.where(small, xp.ones_like(n), n)
    factor = xp.where(small, (2.0 / w) * (1.0 - n * n / (3.0 * w * w)), 2.0 * xp.arctan2(n, w) / safe)
    return v * factor[..., None]


def matrix_to_rot6d(matrix):
    """Rotation matrices (..., 3, 3) -> continuous 6D (..., 6) = [first column, second column]."""
    xp = array_module(matrix)
    m = as_float_array(xp, matrix)
    return xp.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def rot6d_to_matrix(rot6d):
    """Continuous 6D (..., 6) -> rotation matrices (..., 3, 3) by Gram-Schmidt (Zhou et al. 2019):
    b1 = a1/|a1|, b2 = normalise(a2 - (b1.a2) b1), b3 = b1 x b2, R = [b1 b2 b3] as columns.
    Differentiable (torch autograd) wherever a1 and a2 are not parallel."""
    xp = array_module(rot6d)
    x = as_float_array(xp, rot6d)
    a1, a2 = x[..., 0:3], x[..., 3:6]
    b1 = a1 / _norm(xp, a1)[..., None]
    b2 = a2 - xp.sum(b1 * a2, axis=-1)[..., None] * b1
    b2 = b2 / _norm(xp, b2)[..., None]
    b3 = _cross(xp, b1, b2)
    return xp.stack([b1, b2, b3], axis=-1)


def slerp(r0, r1, t):
    """Spherical linear interpolation of rotation matrices along the shortest arc.

    r0, r1: (..., 3, 3); t: scalar or array broadcastable to the batch shape (...), 0 -> r0, 1 -> r1.
    Returns R0 @ exp(t log(R0^T R1)) (..., 3, 3), constant angular speed.
    """
    xp = array_module(r0, r1, t)
    r0 = as_float_array(xp, r0)
    r1 = as_float_array(xp, r1, like=r0 if xp is not np else None)
    t = as_float_array(xp, t, like=r0 if xp is not np else None)
    relative = xp.swapaxes(r0, -1, -2) @ r1
    rotvec = matrix_to_axis_angle(relative)
    return r0 @ axis_angle_to_matrix(t[..., None] * rotvec)


def interpolate_rotations(rotations, frames):
    """Rotations sampled on frames 0..T-1 -> rotations at fractional frame positions (resampling).

    rotations: (T, ..., 3, 3); frames: (S,) positions in frame units (e.g. `new_times / frame_time`),
    clamped to [0, T-1]. Returns (S, ..., 3, 3): slerp between the two neighbouring frames.
    """
    xp = array_module(rotations, frames)
    rotations = as_float_array(xp, rotations)
    frames = as_float_array(xp, frames, like=rotations if xp is not np else None)
    last = rotations.shape[0] - 1
    frames = xp.clip(frames, 0.0, float(last))
    lower = xp.floor(frames)
    frac = frames - lower
    lower_index = lower.astype(np.int64) if xp is np else lower.long()
    upper_index = xp.clip(lower_index + 1, 0, last)
    frac = frac.reshape(frac.shape + (1,) * (rotations.ndim - 3))
    return slerp(rotations[lower_index], rotations[upper_index], frac)
