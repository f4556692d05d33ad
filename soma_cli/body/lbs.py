"""Linear blend skinning, the inverse blended residual and pose features (paper sections 3.4 and 4).

Symbols: J joints, N points (markers or vertices), T frames. Transforms are (.., 4, 4) rigid [R t; 0 1].
- Eq. (LBS, marker): p_k(theta) = sum_j w_kj (R_j p_k + t_j), with (R_j, t_j) the transform that carries the
  bind pose to pose theta, G_j(theta) G_j(bind)^-1 (`relative_transforms`); the paper calls them the
  joints' global rotation and translation, which is this product once the bind pose is factored out.
- Eq. (inverse residual): delta_kt = (sum_j w_kj R_j)^-1 (p*_kt - p_k(theta_t)), a canonical-space
  displacement. LBS is linear in the point, so LBS(p + delta) = LBS(p) + (sum_j w_j R_j) delta: the residual
  is exactly the canonical offset that, skinned, lands on the observation.
- Pose features r*(theta) = flatten(R_rel_j - I) over every joint but the root (SMPL's pose blend-shape
  input), R_rel_j = R_rest_j^T R_j: 9 (J - 1) numbers per frame, joints in skeleton order, each matrix
  row-major.

Every function takes numpy arrays or torch tensors (weights may be numpy when transforms are torch) and
returns the kind of its transforms/rotations. Work is done in time chunks so no (T, N, J, ...) array is built;
the largest temporary is the (chunk, N, 3, 4) blended transform.
"""

from __future__ import annotations

import numpy as np

from soma_cli.body.rotations import array_module, as_float_array, identity_like

CHUNK_ELEMENTS = 8_000_000  # blended-transform floats per time chunk (~64 MB in float64)


def relative_transforms(world, bind_world):
    """G_t G_bind^-1 per joint: world (T, J, 4, 4), bind_world (J, 4, 4) rigid -> (T, J, 4, 4).

    The inverse of the rigid bind transform is taken exactly as [R^T, -R^T t]."""
    xp = array_module(world, bind_world)
    world = as_float_array(xp, world)
    bind_world = as_float_array(xp, bind_world, like=world if xp is not np else None)
    rotation_t = xp.swapaxes(bind_world[..., :3, :3], -1, -2)
    translation = -(rotation_t @ bind_world[..., :3, 3:4])
    top = xp.concatenate([rotation_t, translation], axis=-1)
    inverse = xp.concatenate([top, bind_world[..., 3:4, :]], axis=-2)
    return world @ inverse


def _time_chunks(n_frames: int, n_points: int):
    step = max(1, CHUNK_ELEMENTS // max(1, 12 * n_points))
    return [slice(s, min(s + step, n_frames)) for s in range(0, n_frames, step)]


def _blend(weights, transforms):
    """(N, J) weights and (t, J, 4, 4) transforms -> (t, N, 3, 4) blended sum_j w_j [R_j t_j]."""
    top = transforms[..., :3, :]
    t, n_joints = top.shape[0], top.shape[1]
    # one (N, J) x (J, 12 t) GEMM: a broadcast batched matmul over t was ~8x slower
    columns = top.reshape(t, n_joints, 12).swapaxes(0, 1).reshape(n_joints, 12 * t)
    blended = (weights @ columns).reshape(weights.shape[0], t, 12).swapaxes(0, 1)
    return blended.reshape(t, weights.shape[0], 3, 4)


def _inputs(points, weights, transforms):
    xp = array_module(points, weights, transforms)
    transforms = as_float_array(xp, transforms)
    like = transforms if xp is not np else None
    points = as_float_array(xp, points, like=like)
    weights = as_float_array(xp, weights, like=like)
    n_points, n_joints = weights.shape
    if transforms.ndim != 4 or tuple(transforms.shape[-3:]) != (n_joints, 4, 4):
        raise ValueError(f"transforms must be (T, {n_joints}, 4, 4) to match weights {tuple(weights.shape)}, "
                         f"got {tuple(transforms.shape)}")
    if tuple(points.shape[-2:]) != (n_points, 3) or points.ndim not in (2, 3):
        raise ValueError(f"points must be ({n_points}, 3) or (T, {n_points}, 3), got {tuple(points.shape)}")
    if points.ndim == 3 and points.shape[0] != transforms.shape[0]:
        raise ValueError(f"points have {points.shape[0]} frames but transforms {transforms.shape[0]}")
    return xp, points, weights, transforms


def _empty(xp, like, shape):
    return np.zeros(shape, dtype=like.dtype) if xp is np else like.new_zeros(shape)


def _skin(blended, points):
    """(t, N, 3, 4) blended transforms applied to (N, 3) or (t, N, 3) points -> (t, N, 3)."""
    return (blended[..., :3] @ points[..., None])[..., 0] + blended[..., 3]


def linear_blend_skinning(points, weights, transforms):
    """Eq. (LBS): points (N, 3) or (T, N, 3) canonical, weights (N, J), transforms (T, J, 4, 4) relative to
    the bind pose -> posed points (T, N, 3) = sum_j w_j (R_j p + t_j)."""
    xp, points, weights, transforms = _inputs(points, weights, transforms)
    out = []
    for chunk in _time_chunks(transforms.shape[0], weights.shape[0]):
        p = points if points.ndim == 2 else points[chunk]
        out.append(_skin(_blend(weights, transforms[chunk]), p))
    if not out:
        return _empty(xp, transforms, (0, weights.shape[0], 3))
    return xp.concatenate(out, axis=0)


def blended_rotation(weights, rotations):
    """sum_j w_j R_j: weights (N, J), rotations (T, J, 3, 3) -> (T, N, 3, 3) (not a rotation in general)."""
    xp = array_module(weights, rotations)
    rotations = as_float_array(xp, rotations)
    weights = as_float_array(xp, weights, like=rotations if xp is not np else None)
    n_frames, n_joints = rotations.shape[0], rotations.shape[1]
    blended = weights @ rotations.reshape(n_frames, n_joints, 9)
    return blended.reshape(n_frames, weights.shape[0], 3, 3)


def _solve3(matrix, rhs, min_det: float):
    """Solve matrix x = rhs for (..., 3, 3) and (..., 3) by the adjugate (no exception on singular
    systems, which numpy's batched solve would raise for the whole batch); NaN where |det| < min_det."""
    xp = array_module(matrix)
    c0, c1, c2 = matrix[..., :, 0], matrix[..., :, 1], matrix[..., :, 2]

    def cross(a, b):
        return xp.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                         a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                         a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)

    r0, r1, r2 = cross(c1, c2), cross(c2, c0), cross(c0, c1)  # rows of the adjugate
    det = xp.sum(c0 * r0, axis=-1)
    ok = xp.abs(det) >= min_det
    safe_det = xp.where(ok, det, xp.ones_like(det))
    x = xp.stack([xp.sum(r0 * rhs, axis=-1), xp.sum(r1 * rhs, axis=-1), xp.sum(r2 * rhs, axis=-1)], axis=-1)
    x = x / safe_det[..., None]
    return xp.where(ok[..., None], x, xp.full_like(x, float("nan")))


def inverse_residual(observed, points, weights, transforms, min_det: float = 1e-6):
    """Eq. (inverse residual): canonical displacements delta (T, N, 3).

    observed: (T, N, 3) world positions p*, NaN where missing; points: (N, 3) canonical p (or (T, N, 3));
    weights: (N, J); transforms: (T, J, 4, 4) relative to the bind pose.
    delta = (sum_j w_j R_j)^-1 (p* - sum_j w_j (R_j p + t_j)). A missing observation (any NaN coordinate)
    gives an all-NaN delta; so does a blended rotation with |det| < min_det (opposed rotations blended
    into a near-singular matrix), which has no meaningful inverse.
    """
    xp, points, weights, transforms = _inputs(points, weights, transforms)
    observed = as_float_array(xp, observed, like=transforms if xp is not np else None)
    if tuple(observed.shape) != (transforms.shape[0], weights.shape[0], 3):
        raise ValueError(f"observed must be ({transforms.shape[0]}, {weights.shape[0]}, 3), "
                         f"got {tuple(observed.shape)}")
    out = []
    for chunk in _time_chunks(transforms.shape[0], weights.shape[0]):
        blended = _blend(weights, transforms[chunk])
        p = points if points.ndim == 2 else points[chunk]
        target = observed[chunk]
        missing = xp.any(xp.isnan(target), axis=-1)
        difference = xp.where(missing[..., None], xp.zeros_like(target), target) - _skin(blended, p)
        delta = _solve3(blended[..., :3], difference, min_det)
        out.append(xp.where(missing[..., None], xp.full_like(delta, float("nan")), delta))
    if not out:
        return _empty(xp, transforms, (0, weights.shape[0], 3))
    return xp.concatenate(out, axis=0)


def pose_features(local_rotations, rest_local_rotations=None):
    """Pose features r*: local_rotations (T, J, 3, 3), rest_local_rotations (J, 3, 3) or None (identity rest)
    -> (T, 9 (J - 1)) = flatten(R_rest_j^T R_j - I) for joints 1..J-1 (joint 0, the root, is left out)."""
    xp = array_module(local_rotations, rest_local_rotations)
    rotations = as_float_array(xp, local_rotations)[:, 1:]
    if rest_local_rotations is not None:
        rest = as_float_array(xp, rest_local_rotations, like=rotations if xp is not np else None)[1:]
        rotations = xp.swapaxes(rest, -1, -2) @ rotations
    relative = rotations - identity_like(rotations)
    return relative.reshape(relative.shape[0], -1)


def _quaternion_product(a, b):
    """Hamilton products of (..., 4) quaternions (w, x, y, z)."""
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    return np.concatenate([aw * bw - np.sum(av * bv, axis=-1, keepdims=True),
                           aw * bv + bw * av + np.cross(av, bv)], axis=-1)


def dual_quaternion_skinning(points, weights, transforms):
    """Dual-quaternion skinning (Kavan et al. 2007), numpy: points (N, 3) canonical, weights (N, J),
    transforms (T, J, 4, 4) rigid, relative to the bind pose -> posed points (T, N, 3).

    Each joint's [R t] becomes a unit dual quaternion (q, q_e), q_e = 1/2 (0, t) q; every point blends them
    with its weights after flipping each q into the hemisphere of the point's most weighted joint (q and -q
    are the same rotation), normalises by |sum w q| and applies the rigid motion that results. Unlike LBS it
    never shrinks a bent or twisted joint (no candy wrapper): soma synth poses its true flesh this way, so
    the template's LBS misses what real flesh does and the model has pose correctives to learn."""
    from soma_cli.body.rotations import matrix_to_quaternion

    points = np.asarray(points, dtype=np.float64)
    weights = np.asarray(weights, dtype=np.float64)
    transforms = np.asarray(transforms, dtype=np.float64)
    real = matrix_to_quaternion(transforms[..., :3, :3])  # (T, J, 4)
    translation = np.concatenate([np.zeros(transforms.shape[:2] + (1,)), transforms[..., :3, 3]], axis=-1)
    dual = 0.5 * _quaternion_product(translation, real)
    dominant = np.argmax(weights, axis=1)  # (N,)
    out = np.empty((transforms.shape[0], points.shape[0], 3))
    for chunk in _time_chunks(transforms.shape[0], 3 * weights.shape[0]):
        q, qe = real[chunk], dual[chunk]  # (t, J, 4)
        signs = np.sign(np.einsum("tjk,tnk->tnj", q, q[:, dominant]))
        signs[signs == 0] = 1.0
        signed = weights[None] * signs  # (t, N, J)
        b0 = signed @ q  # (t, N, 4)
        be = signed @ qe
        norm = np.linalg.norm(b0, axis=-1, keepdims=True)
        b0, be = b0 / norm, be / norm
        w0, v0, we, ve = b0[..., :1], b0[..., 1:], be[..., :1], be[..., 1:]
        rotated = points + 2.0 * np.cross(v0, np.cross(v0, points) + w0 * points)
        out[chunk] = rotated + 2.0 * (w0 * ve - we * v0 + np.cross(v0, ve))
    return out
