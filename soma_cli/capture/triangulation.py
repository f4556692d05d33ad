"""Multi-view triangulation of 2D detections (paper Sec. 3.3, "Marker Tracking").

The paper's estimate of landmark k at frame t is

    p*_{k,t} = argmin_p  sum_{j in V_{k,t}} || Pi_j(p) - d^(j)_{k,t} ||^2            (1)

with Pi_j the projection of camera j (lens distortion included) and V_{k,t} the cameras that see the
landmark. Eq. (1) has no closed form, so it is solved in three steps, each a function below:

1. `triangulate_dlt`: the linear (DLT) estimate from undistorted coordinates and the linear projection
   matrices P_j = K_j [R_j | t_j]; every point at once.
2. `triangulate_robust` (`triangulate_robust_views`): the DLT with rejection of views that disagree with
   the others (misread marker ids, false detections), which picks the view set V_{k,t} of Eq. (1).
3. `refine_reprojection`: Levenberg-Marquardt on Eq. (1) itself, through the full distortion model of
   `soma_cli.capture.camera_model.project`, started from step 2.

`triangulate_views` (`triangulate_view_lists`) chains the three for distorted pixel detections and a
calibrated rig. `assign_instances` separates the detections of a marker id printed more than once on the
suit.

Shapes follow aniposelib's cameras.py: C cameras, N points; 2D points are (C, N, 2), 3D points
(N, 3); NaN means "not seen" / "not triangulated". A capture's points are each seen by a few of many
cameras (~10 of the paper's 120), so the work is done on lists of views instead: view v is camera[v]
(V,) seeing point[v] (V,) at points2d[v] (V, 2) (`triangulate_view_lists`, `triangulate_robust_views`;
the (C, N, 2) functions turn their arrays into such lists), and time and memory go with V, not C x N.
Coordinates of 2D points must match P: undistorted pixels with P = K [R | t] (the default everywhere
here, so error gates are in pixels), or undistorted normalised coordinates with P = [R | t]. Array
functions raise ValueError for arrays of the wrong shape (a bug in the caller).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations

import numpy as np

from soma_cli.capture import camera_model

DEFAULT_GATE_PX = 4.0
DEFAULT_MIN_VIEWS = 2
DEFAULT_REJECTION_PASSES = 3
DEFAULT_REFINE_ITERATIONS = 10
DEFAULT_HYPOTHESIS_VIEWS = 8
# Forward-difference step for the Jacobian of the projection (metres): the projection bends on the scale
# of the depth (metres), so 1 um is far inside its linear range and far above rounding.
JACOBIAN_STEP_M = 1e-6
_DLT_BLOCK_ROWS = 1 << 21  # rows (views x points) per step of `_solve_dlt`: temporaries stay ~100 MB
_REFINE_VIEWS_PER_BLOCK = 1 << 15  # views per block of `_refine_views`: temporaries ~1 MB each
_SLOT_ERRORS_PER_BLOCK = 1 << 20  # (slot, candidate) pairs per step of `_slot_errors`: ~25 MB a temporary


# --- checks -------------------------------------------------------------------------------------


def _check_projections(projections: np.ndarray) -> np.ndarray:
    projections = np.asarray(projections, dtype=np.float64)
    if projections.ndim != 3 or projections.shape[1:] != (3, 4):
        raise ValueError(f"projection matrices must be (C, 3, 4), got {projections.shape}")
    return projections


def _check_points2d(points2d: np.ndarray, n_cameras: int) -> np.ndarray:
    points2d = np.asarray(points2d, dtype=np.float64)
    if points2d.ndim != 3 or points2d.shape[0] != n_cameras or points2d.shape[2] != 2:
        raise ValueError(f"points2d must be (C, N, 2) with C={n_cameras}, got {points2d.shape}")
    return points2d


def _check_weights(weights: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray:
    if weights is None:
        return np.ones(shape)
    weights = np.asarray(weights, dtype=np.float64)
    if weights.shape != shape:
        raise ValueError(f"weights must be (C, N) = {shape}, got {weights.shape}")
    if np.any(weights < 0):
        raise ValueError("weights must be >= 0 (0 or NaN = do not use the view)")
    return np.where(np.isfinite(weights), weights, 0.0)


def _check_min_views(min_views: int) -> None:
    if min_views < 2:
        raise ValueError(f"min_views must be >= 2 (a point needs two views), got {min_views}")


def observed_views(points2d: np.ndarray) -> np.ndarray:
    """points2d: (C, N, 2) -> (C, N) bool, True where both coordinates are finite."""
    return np.all(np.isfinite(points2d), axis=-1)


# --- 1. linear triangulation ----------------------------------------------------------------------


def _solve_dlt(projections: np.ndarray, points2d: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted DLT for points that each have their own cameras.

    projections: (V, N, 3, 4); points2d: (V, N, 2) with no NaN where weights > 0; weights: (V, N),
    0 = view not used -> (N, 3).
    Each view gives the rows w (x P_3 - P_1) and w (y P_3 - P_2) of A, so A X = 0 for the homogeneous
    point X. The minimiser of |A X| with |X| = 1 is the eigenvector of the smallest eigenvalue of the
    4x4 normal matrix A^T A (`_smallest_eigenvectors`), in blocks of points so the temporaries stay
    bounded. A solution at infinity (|X_4| tiny) is NaN. (Points seen by cameras of one rig go
    through `_solve_dlt_views`, which needs no per-view projection matrices.)
    """
    n_views, n_points = points2d.shape[:2]
    points = np.empty((n_points, 3))
    block = max(1, _DLT_BLOCK_ROWS // max(n_views, 1))
    for start in range(0, n_points, block):
        stop = min(n_points, start + block)
        w = weights[:, start:stop, None]
        x = np.where(w > 0, points2d[:, start:stop], 0.0)
        P = projections[:, start:stop]
        rows_x = (x[..., 0:1] * P[..., 2, :] - P[..., 0, :]) * w  # (V, n, 4)
        rows_y = (x[..., 1:2] * P[..., 2, :] - P[..., 1, :]) * w
        rows = np.concatenate([rows_x, rows_y], axis=0).transpose(1, 0, 2)  # (n, 2V, 4)
        points[start:stop] = _dehomogenise(_smallest_eigenvectors(np.matmul(rows.transpose(0, 2, 1), rows)))
    return points


def _dehomogenise(homogeneous: np.ndarray) -> np.ndarray:
    """(n, 4) -> (n, 3), NaN for a point at infinity (|X_4| tiny against the largest component)."""
    h = homogeneous[:, 3:4]
    scale = np.max(np.abs(homogeneous), axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.abs(h) > 1e-12 * scale, homogeneous[:, :3] / h, np.nan)


def _dlt_basis(projections: np.ndarray) -> np.ndarray:
    """projections: (C, 3, 4) -> (4 C, 16): row 4 c + i is the i-th constant 4x4 matrix of camera c (see
    `_solve_dlt_views`), flattened."""
    P1, P2, P3 = projections[:, 0, :], projections[:, 1, :], projections[:, 2, :]
    outer = lambda a, b: a[:, :, None] * b[:, None, :]  # noqa: E731 - (C, 4) x (C, 4) -> (C, 4, 4)
    return np.stack([outer(P3, P3), -(outer(P3, P1) + outer(P1, P3)), -(outer(P3, P2) + outer(P2, P3)),
                     outer(P1, P1) + outer(P2, P2)], axis=1).reshape(4 * projections.shape[0], 16)


def _solve_dlt_views(basis: np.ndarray, point: np.ndarray, camera: np.ndarray, xy: np.ndarray, weight: np.ndarray,
                     n_points: int) -> np.ndarray:
    """Weighted DLT of points given as lists of views of one rig.

    basis: `_dlt_basis` of the rig's (C, 3, 4) projections; point: (V,) int in [0, n_points), sorted
    ascending; camera: (V,) int; xy: (V, 2), finite where weight > 0; weight: (V,) >= 0, 0 = view not
    used -> (n_points, 3), NaN at infinity (every point needs views of weight > 0).
    One view adds to the normal matrix A^T A of `_solve_dlt`
        w^2 [(x^2 + y^2) P_3 P_3^T - x (P_3 P_1^T + P_1 P_3^T) - y (P_3 P_2^T + P_2 P_3^T) + P_1 P_1^T + P_2 P_2^T],
    four constant 4x4 matrices of its camera weighted by (w^2 (x^2 + y^2), -w^2 x, -w^2 y, w^2). So all
    the normal matrices are one product of a sparse (n_points, 4 C) matrix, four entries per view, with
    the dense (4 C, 16) basis: the work and memory go with the views, not with points x cameras (a
    point of a 120-camera rig has ~10 views).
    """
    if n_points == 0:
        return np.empty((0, 3))
    from scipy.sparse import csr_array

    seen = weight > 0
    point, camera, xy, w2 = point[seen], camera[seen], xy[seen], weight[seen] ** 2
    x, y = xy[:, 0], xy[:, 1]
    features = np.stack([w2 * (x ** 2 + y ** 2), w2 * x, w2 * y, w2], axis=1)  # (V, 4)
    columns = (4 * camera)[:, None] + np.arange(4)
    row_starts = np.r_[0, np.cumsum(4 * np.bincount(point, minlength=n_points))]
    design = csr_array((features.ravel(), columns.ravel(), row_starts), shape=(n_points, basis.shape[0]))
    return _dehomogenise(_smallest_eigenvectors((design @ basis).reshape(n_points, 4, 4)))


def _smallest_eigenvectors(normal: np.ndarray) -> np.ndarray:
    """The eigenvector of the smallest eigenvalue of each symmetric positive semi-definite 4x4 matrix.

    normal: (n, 4, 4) -> (n, 4), scaled to max |component| = 1 (the sign is arbitrary).
    Inverse iteration, written out on the ten distinct entries so that it is vectorised over the
    matrices (numpy's batched `eigh` calls LAPACK once per matrix, ~4 us each, ~20x this): factor
    M + delta I = L D L^T once (delta = 1e-12 trace M keeps it positive definite despite rounding),
    then v <- (M + delta I)^-1 v, rescaled, three times from v = (1, 1, 1, 1). Each solve shrinks the
    other eigenvectors' share by (lambda_1 + delta) / (lambda_j + delta): for a DLT of consistent views
    lambda_1 comes from the detection noise and lambda_2 from the geometry, a ratio of ~1e-6 or less,
    so three solves leave the eigenvector exact to rounding. Where the last solve still changed v by
    more than 1e-10 (the two smallest eigenvalues are close: a gross outlier among the views, or
    nearly parallel rays), `numpy.linalg.eigh` decides for those matrices alone.
    """
    m = normal.reshape(-1, 16)
    m11, m12, m13, m14 = m[:, 0], m[:, 1], m[:, 2], m[:, 3]
    m22, m23, m24 = m[:, 5], m[:, 6], m[:, 7]
    m33, m34, m44 = m[:, 10], m[:, 11], m[:, 15]
    delta = 1e-12 * (m11 + m22 + m33 + m44)
    tiny = np.finfo(np.float64).tiny
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # L D L^T, L unit lower triangular
        d1 = np.maximum(m11 + delta, tiny)
        l21, l31, l41 = m12 / d1, m13 / d1, m14 / d1
        d2 = np.maximum(m22 + delta - l21 * m12, tiny)
        a32, a42 = m23 - l31 * m12, m24 - l41 * m12
        l32, l42 = a32 / d2, a42 / d2
        d3 = np.maximum(m33 + delta - l31 * m13 - l32 * a32, tiny)
        a43 = m34 - l41 * m13 - l42 * a32
        l43 = a43 / d3
        d4 = np.maximum(m44 + delta - l41 * m14 - l42 * a42 - l43 * a43, tiny)
        v = np.ones((4, m.shape[0]))
        for _ in range(3):
            previous = v
            v1, v2, v3, v4 = v
            z2 = v2 - l21 * v1                                  # forward: L z = v
            z3 = v3 - l31 * v1 - l32 * z2
            z4 = v4 - l41 * v1 - l42 * z2 - l43 * z3
            v4 = z4 / d4                                        # back: L^T v = D^-1 z
            v3 = z3 / d3 - l43 * v4
            v2 = z2 / d2 - l32 * v3 - l42 * v4
            v1 = v1 / d1 - l21 * v2 - l31 * v3 - l41 * v4
            v = np.stack([v1, v2, v3, v4])
            v /= np.max(np.abs(v), axis=0)
    unsettled = np.flatnonzero(~(np.max(np.abs(v - previous), axis=0) <= 1e-10))
    if unsettled.size:
        exact = np.linalg.eigh(normal.reshape(-1, 4, 4)[unsettled])[1][:, :, 0]
        v[:, unsettled] = (exact / np.max(np.abs(exact), axis=1, keepdims=True)).T
    return v.T


def triangulate_dlt(
    projections: np.ndarray,
    points2d: np.ndarray,
    weights: np.ndarray | None = None,
    min_views: int = DEFAULT_MIN_VIEWS,
) -> np.ndarray:
    """Linear (DLT) triangulation of many points at once.

    projections: (C, 3, 4) P = K [R | t]; points2d: (C, N, 2) undistorted coordinates consistent with
    P, NaN = not seen; weights: (C, N) >= 0 or None (all 1); min_views: int >= 2 -> points (N, 3),
    NaN where fewer than `min_views` views are seen with weight > 0.

    Solves min |A X| subject to |X| = 1 for each point, where camera j adds the two rows
    w_j (x_j P_j3 - P_j1) and w_j (y_j P_j3 - P_j2) (P_ji = row i of P_j): so a weight scales a camera's
    algebraic residual, as in Pose2Sim's score-weighted triangulation, and equal weights give exactly
    the unweighted solution. The minimiser is the eigenvector of the smallest eigenvalue of the 4x4
    matrix A^T A (`_solve_dlt_views`), then X[:3] / X[3].
    """
    projections = _check_projections(projections)
    points2d = _check_points2d(points2d, projections.shape[0])
    _check_min_views(min_views)
    weights = _check_weights(weights, points2d.shape[:2])
    seen = observed_views(points2d) & (weights > 0)
    points = np.full((points2d.shape[1], 3), np.nan)
    enough = np.flatnonzero(np.count_nonzero(seen, axis=0) >= min_views)
    point, camera = np.nonzero(seen[:, enough].T)
    points[enough] = _solve_dlt_views(_dlt_basis(projections), point, camera, points2d[camera, enough[point]],
                                      weights[camera, enough[point]], enough.size)
    return points


def reprojection_errors(projections: np.ndarray, points3d: np.ndarray, points2d: np.ndarray) -> np.ndarray:
    """Distance between each observation and the projection of its 3D point.

    projections: (C, 3, 4); points3d: (N, 3); points2d: (C, N, 2) in the coordinates of P (pixels for
    P = K [R | t]) -> (C, N) distances in those units. NaN where the observation or the point is missing;
    +inf where the point is on or behind the camera (a view that cannot have seen it).
    """
    projections = _check_projections(projections)
    points2d = _check_points2d(points2d, projections.shape[0])
    points3d = np.asarray(points3d, dtype=np.float64)
    if points3d.shape != (points2d.shape[1], 3):
        raise ValueError(f"points3d must be (N, 3) with N={points2d.shape[1]}, got {points3d.shape}")
    return _reprojection_errors(projections[:, None], points3d, points2d)


def _reprojection_errors(projections: np.ndarray, points3d: np.ndarray, points2d: np.ndarray) -> np.ndarray:
    """projections: (V, N, 3, 4) or (V, 1, 3, 4); points3d: (N, 3); points2d: (V, N, 2) -> (V, N)."""
    image = np.matmul(projections[..., :3], points3d[None, :, :, None])[..., 0] + projections[..., 3]
    depth = image[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        projected = image[..., :2] / depth[..., None]
        errors = np.sqrt(np.sum((projected - points2d) ** 2, axis=-1))
    return np.where(depth > 0, errors, np.where(np.isnan(errors) | np.isnan(depth), np.nan, np.inf))


# --- 2. robust view selection -------------------------------------------------------------------


@dataclass(frozen=True)
class Triangulation:
    """Triangulated points and the views they were made from.

    points: (N, 3) (NaN = not triangulated); rms_error: (N,) root-mean-square reprojection error over
    the used views (the units of the 2D points; NaN where not triangulated); n_views: (N,) int views
    used (0 where not triangulated); used: the view set V of Eq. (1), (C, N) bool from the functions
    taking (C, N, 2) arrays, (V,) bool (one per given view) from those taking lists of views.
    """

    points: np.ndarray
    rms_error: np.ndarray
    n_views: np.ndarray
    used: np.ndarray


def triangulate_robust(
    projections: np.ndarray,
    points2d: np.ndarray,
    weights: np.ndarray | None = None,
    gate_px: float = DEFAULT_GATE_PX,
    min_views: int = DEFAULT_MIN_VIEWS,
    passes: int = DEFAULT_REJECTION_PASSES,
    hypothesis_views: int = DEFAULT_HYPOTHESIS_VIEWS,
) -> Triangulation:
    """DLT triangulation that rejects views inconsistent with the others.

    projections: (C, 3, 4); points2d: (C, N, 2) undistorted coordinates consistent with P, NaN = not
    seen; weights: (C, N) or None; gate_px: largest accepted reprojection error (units of points2d:
    pixels for P = K [R | t]); min_views >= 2; passes >= 0; hypothesis_views >= 2 -> Triangulation
    with used (C, N). The (C, N, 2) form of `triangulate_robust_views` (the method is described there).
    """
    projections = _check_projections(projections)
    points2d = _check_points2d(points2d, projections.shape[0])
    weights = _check_weights(weights, points2d.shape[:2])
    seen = observed_views(points2d) & (weights > 0)
    point, camera = np.nonzero(seen.T)
    result = triangulate_robust_views(projections, point, camera, points2d[camera, point], points2d.shape[1],
                                      weights[camera, point], gate_px, min_views, passes, hypothesis_views)
    used = np.zeros(seen.shape, dtype=bool)
    used[camera, point] = result.used
    return Triangulation(result.points, result.rms_error, result.n_views, used)


def _check_view_lists(point: np.ndarray, camera: np.ndarray, xy: np.ndarray, n_points: int, n_cameras: int,
                      weights: np.ndarray | None):
    """The lists of views as arrays -> (point, camera, xy, weights, seen, order): `order` sorts the
    views by (point, camera); seen: (V,) finite xy and weight > 0. ValueError for wrong shapes, indices
    out of range or two views of one point by one camera (a bug in the caller)."""
    point = np.asarray(point, dtype=np.int64)
    camera = np.asarray(camera, dtype=np.int64)
    xy = np.asarray(xy, dtype=np.float64)
    n_views = point.shape[0] if point.ndim == 1 else -1
    if point.ndim != 1 or camera.shape != (n_views,) or xy.shape != (n_views, 2):
        raise ValueError(f"point and camera must be (V,), the 2D points (V, 2); got {point.shape}, {camera.shape}, "
                         f"{xy.shape}")
    if n_views and (point.min() < 0 or point.max() >= n_points or camera.min() < 0 or camera.max() >= n_cameras):
        raise ValueError(f"point indices must be in [0, {n_points}) and camera indices in [0, {n_cameras})")
    if weights is None:
        weights = np.ones(n_views)
    weights = np.asarray(weights, dtype=np.float64)
    if weights.shape != (n_views,):
        raise ValueError(f"weights must be (V,) = ({n_views},), got {weights.shape}")
    if np.any(weights < 0):
        raise ValueError("weights must be >= 0 (0 or NaN = do not use the view)")
    weights = np.where(np.isfinite(weights), weights, 0.0)
    order = np.lexsort((camera, point))
    if np.any((point[order][1:] == point[order][:-1]) & (camera[order][1:] == camera[order][:-1])):
        raise ValueError("a camera has two views of one point")
    seen = np.all(np.isfinite(xy), axis=1) & (weights > 0)
    return point, camera, xy, weights, seen, order


def triangulate_robust_views(
    projections: np.ndarray,
    point: np.ndarray,
    camera: np.ndarray,
    points2d: np.ndarray,
    n_points: int,
    weights: np.ndarray | None = None,
    gate_px: float = DEFAULT_GATE_PX,
    min_views: int = DEFAULT_MIN_VIEWS,
    passes: int = DEFAULT_REJECTION_PASSES,
    hypothesis_views: int = DEFAULT_HYPOTHESIS_VIEWS,
) -> Triangulation:
    """DLT triangulation that rejects views inconsistent with the others, on lists of views.

    projections: (C, 3, 4); point: (V,) int in [0, n_points), camera: (V,) int in [0, C): view v is
    camera[v] seeing point[v] at points2d[v] ((V, 2) undistorted coordinates consistent with P, NaN =
    not seen), in any order, at most one view per (point, camera); weights: (V,) or None; gate_px:
    largest accepted reprojection error (units of points2d: pixels for P = K [R | t]); min_views >= 2;
    passes >= 0; hypothesis_views >= 2 -> Triangulation with used (V,).
    Lists rather than (C, N, 2) arrays: a marker of a 120-camera rig is seen by ~10 cameras, so the
    arrays would be ~90% NaN, and every step below would pay for the cameras that do not see the point.

    A wrong 2D point (a misread marker id puts a detection of id X where another marker is; a false
    detection) disagrees with the other views. Method:
    1. DLT from all seen views; points whose used views all reproject within gate_px are done.
    2. `passes` times: for every point whose worst used view has an error > gate_px and which has more
       than `min_views` used views, drop that worst view and redo the DLT of those points only.
    3. Hypothesise and verify every point that failed the gate in step 1, as `assign_instances` does:
       step 2 alone is not enough, because one gross error can drag the linear DLT metres away so that
       a good view looks worst, and then step 2 ends on a small wrong view set that happens to agree
       (measured: 5% of the points lost or wrong with 5% gross outliers). Candidates: the midpoint of
       the two viewing rays of every pair of distinct cameras among `hypothesis_views` of the point's
       seen views (all of them when there are fewer; otherwise a random subset, drawn once per call
       with seed 0 for all the call's points that failed step 1, in camera order), and step 2's
       result. The candidate with the smallest truncated error sum(min(e^2, gate^2)) over all seen
       views (MSAC: the largest consistent view set) wins; its views within the gate become the used
       views (if at least min_views), DLT, and the views within the gate of that point once more, DLT.
    4. Final gate: drop every remaining view with an error > gate_px, redo the DLT of the points that
       lost a view, and drop the point (NaN, no used views) if fewer than `min_views` views remain or
       a remaining view still exceeds the gate. With two views nothing tells which of them is wrong,
       so a two-view point that fails the gate is dropped, never guessed.
    """
    projections = _check_projections(projections)
    point, camera, points2d, weights, seen, order = _check_view_lists(point, camera, points2d, n_points,
                                                                      projections.shape[0], weights)
    _check_min_views(min_views)
    if not gate_px > 0:
        raise ValueError(f"gate_px must be > 0, got {gate_px}")
    if passes < 0:
        raise ValueError(f"passes must be >= 0, got {passes}")
    if hypothesis_views < 2:
        raise ValueError(f"hypothesis_views must be >= 2, got {hypothesis_views}")
    order = order[seen[order]]
    points, errors, used = _robust_views(projections, point[order], camera[order], points2d[order], weights[order],
                                         n_points, gate_px, min_views, passes, hypothesis_views)
    used_views = np.zeros(point.size, dtype=bool)
    used_views[order] = used
    n_used = np.bincount(point[order][used], minlength=n_points)
    squared = np.bincount(point[order], weights=np.where(used, errors, 0.0) ** 2, minlength=n_points)
    with np.errstate(divide="ignore", invalid="ignore"):
        rms = np.where(n_used > 0, np.sqrt(squared / np.maximum(n_used, 1)), np.nan)
    return Triangulation(points=points, rms_error=rms, n_views=n_used, used=used_views)


def _robust_views(projections: np.ndarray, point: np.ndarray, camera: np.ndarray, points2d: np.ndarray,
                  weights: np.ndarray, n_points: int, gate_px: float, min_views: int, passes: int,
                  hypothesis_views: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The steps of `triangulate_robust_views` on seen views sorted by (point, camera): point, camera
    (V,) int, points2d (V, 2), weights (V,) > 0 -> (points (N, 3), errors (V,) reprojection error of
    each view from its point's last solve (NaN where never solved), used (V,) bool)."""
    basis = _dlt_basis(projections)
    used = np.ones(point.size, dtype=bool)
    points = np.full((n_points, 3), np.nan)
    errors = np.full(point.size, np.nan)

    def views_of(index: np.ndarray) -> np.ndarray:
        """Positions of the views of the points `index` (sorted), in view order."""
        chosen = np.zeros(n_points, dtype=bool)
        chosen[index] = True
        return np.flatnonzero(chosen[point])

    def solve(index: np.ndarray) -> None:
        """Redo DLT and errors of the points `index` (sorted) with their current `used` views."""
        if index.size == 0:
            return
        views = views_of(index)
        w = np.where(used[views], weights[views], 0.0)
        points[index] = _solve_dlt_views(basis, np.searchsorted(index, point[views]), camera[views],
                                         points2d[views], w, index.size)
        errors[views] = _view_errors(projections, camera[views], points[point[views]], points2d[views])

    def per_point(mask: np.ndarray) -> np.ndarray:
        """(V,) bool -> (N,) int how many of each point's views are in `mask`."""
        return np.bincount(point[mask], minlength=n_points)

    def beyond_gate(index: np.ndarray) -> np.ndarray:
        """(len(index),) True where a used view's error exceeds the gate (NaN counts as beyond)."""
        return per_point(used & ~(errors <= gate_px))[index] > 0

    active = np.flatnonzero(per_point(used) >= min_views)
    solve(active)

    # 2. drop the worst view while it is beyond the gate
    suspects = active[beyond_gate(active)]
    remaining = suspects
    for _ in range(passes):
        if remaining.size == 0:
            break
        views = views_of(remaining)
        starts = np.flatnonzero(np.r_[True, point[views][1:] != point[views][:-1]])  # each has used views
        score = np.where(used[views], np.nan_to_num(errors[views], nan=np.inf), -np.inf)
        worst_error = np.maximum.reduceat(score, starts)
        is_worst = score == np.repeat(worst_error, np.diff(np.r_[starts, views.size]))
        worst = views[np.minimum.reduceat(np.where(is_worst, np.arange(views.size), views.size), starts)]
        bad = (worst_error > gate_px) & (np.add.reduceat(used[views].astype(np.int64), starts) > min_views)
        if not bad.any():
            break
        used[worst[bad]] = False
        solve(remaining[bad])
        remaining = remaining[beyond_gate(remaining)]

    # 3. hypothesise and verify every point that failed the first gate
    if suspects.size:
        views = views_of(suspects)
        group = np.searchsorted(suspects, point[views])
        counts = np.bincount(group, minlength=suspects.size)
        slot_view = np.full((suspects.size, max(int(counts.max()), 1)), -1)
        slot_view[group, np.arange(views.size) - (np.cumsum(counts) - counts)[group]] = views
        slot_valid = slot_view >= 0
        slot_camera = np.where(slot_valid, camera[slot_view], 0)
        slot_points = np.where(slot_valid[..., None], points2d[slot_view], np.nan)
        rng = np.random.default_rng(0)
        candidate, _ = _best_pair_candidate(projections, slot_camera, slot_points, slot_valid, gate_px,
                                            hypothesis_views, rng, extra_candidates=points[suspects])
        for _ in range(2):
            slot_errors = _slot_errors(projections, slot_camera, slot_points, candidate[:, None, :],
                                       slot_valid)[:, 0, :]
            inliers = slot_valid & (slot_errors <= gate_px)
            found = np.count_nonzero(inliers, axis=1) >= min_views
            index = suspects[found]
            used[views_of(index)] = False
            used[slot_view[found][inliers[found]]] = True
            solve(index)
            candidate = points[suspects]

    # 4. final gate
    beyond = used & ~(errors <= gate_px)
    lost = np.flatnonzero(per_point(beyond) > 0)
    used[beyond] = False
    solve(lost[per_point(used)[lost] >= min_views])
    failed = per_point(used) < min_views
    failed |= per_point(used & ~(errors <= gate_px)) > 0
    failed |= ~np.all(np.isfinite(points), axis=1)
    used &= ~failed[point]
    points[failed] = np.nan
    return points, errors, used


def _view_errors(projections: np.ndarray, camera: np.ndarray, points3d: np.ndarray, points2d: np.ndarray
                 ) -> np.ndarray:
    """Reprojection error of each view: projections (C, 3, 4); camera (V,) int; points3d (V, 3) the
    view's point; points2d (V, 2) -> (V,), NaN where a point is missing, +inf behind the camera."""
    return _reprojection_errors(projections[camera][None], points3d, points2d[None])[0]


# --- hypothesise-and-verify over view pairs (robust triangulation, duplicate ids) ----------------


def _slot_errors(projections: np.ndarray, slot_camera: np.ndarray, slot_points: np.ndarray,
                 candidates: np.ndarray, needed: np.ndarray) -> np.ndarray:
    """Reprojection errors of candidates in the slots of their group.

    projections: (C, 3, 4); slot_camera: (G, S) int; slot_points: (G, S, 2); candidates: (G, Q, 3);
    needed: (G, S) bool the slots whose errors are wanted -> (G, Q, S), inf behind the camera and in
    the slots not needed. Only the needed slots are computed: a group's slots are padded to the largest
    group's (at the paper's size a repeated id's groups hold 2-60 detections), in blocks of
    _SLOT_ERRORS_PER_BLOCK (slot, candidate) pairs so that no (G, S, 3, 4) gather is stored.
    """
    n_groups, n_candidates, _ = candidates.shape
    errors = np.full((n_groups, n_candidates, slot_camera.shape[1]), np.inf)
    group, slot = np.nonzero(needed)
    block = max(1, _SLOT_ERRORS_PER_BLOCK // max(n_candidates, 1))
    for start in range(0, group.size, block):
        g, s = group[start:start + block], slot[start:start + block]
        P = projections[slot_camera[g, s]][:, None]  # (n, 1, 3, 4), broadcast over candidates
        x, y, z = candidates[g, :, 0], candidates[g, :, 1], candidates[g, :, 2]  # (n, Q) each
        u, v, depth = (P[..., i, 0] * x + P[..., i, 1] * y + P[..., i, 2] * z + P[..., i, 3] for i in range(3))
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.hypot(u / depth - slot_points[g, s, 0][:, None], v / depth - slot_points[g, s, 1][:, None])
        errors[g, :, s] = np.where(depth > 0, e, np.inf)
    return errors


def _two_view_midpoints(projections: np.ndarray, camera_a: np.ndarray, xy_a: np.ndarray, camera_b: np.ndarray,
                        xy_b: np.ndarray) -> np.ndarray:
    """Midpoint of the common perpendicular of two viewing rays: a closed-form two-view candidate.

    projections: (C, 3, 4) P = [M | p]; camera_a, camera_b: (Q,) int; xy_a, xy_b: (Q, 2) -> (Q, 3),
    NaN for parallel rays. The ray of camera P through x starts at the centre -M^-1 p with direction
    M^-1 [x, y, 1]. Only used to make candidates (it needs no eigen-decomposition, so all view pairs
    of many points are cheap); the points themselves always come from `_solve_dlt`.
    """
    M_inverse = np.linalg.inv(projections[:, :, :3])
    centres = -np.einsum("cij,cj->ci", M_inverse, projections[:, :, 3])

    def ray(camera, xy):
        homogeneous = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        return centres[camera], np.einsum("qij,qj->qi", M_inverse[camera], homogeneous)

    origin_a, direction_a = ray(camera_a, xy_a)
    origin_b, direction_b = ray(camera_b, xy_b)
    offset = origin_a - origin_b
    aa = np.sum(direction_a * direction_a, axis=-1)
    ab = np.sum(direction_a * direction_b, axis=-1)
    bb = np.sum(direction_b * direction_b, axis=-1)
    a_offset = np.sum(direction_a * offset, axis=-1)
    b_offset = np.sum(direction_b * offset, axis=-1)
    denominator = aa * bb - ab * ab
    with np.errstate(divide="ignore", invalid="ignore"):
        parallel = ~(denominator > 1e-12 * aa * bb)
        s = np.where(parallel, np.nan, (ab * b_offset - bb * a_offset) / denominator)
        u = np.where(parallel, np.nan, (aa * b_offset - ab * a_offset) / denominator)
    return 0.5 * (origin_a + s[:, None] * direction_a + origin_b + u[:, None] * direction_b)


def _best_pair_candidate(projections: np.ndarray, slot_camera: np.ndarray, slot_points: np.ndarray,
                         available: np.ndarray, gate_px: float, hypothesis_views: int,
                         rng: np.random.Generator, extra_candidates: np.ndarray | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The best two-view candidate position per group (MSAC).

    projections: (C, 3, 4); slot_camera: (G, S) int; slot_points: (G, S, 2); available: (G, S) bool
    -> (candidate (G, 3), score (G,)); score = sum over available slots of min(e^2, gate^2), inf (and
    a NaN candidate) where no pair of distinct cameras is available.
    Candidates: two-view ray midpoints of every pair of distinct cameras among `hypothesis_views`
    available slots taken in a random order, plus `extra_candidates` (G, 3) when given (NaN = none).
    """
    n_groups, n_slots = available.shape
    group_index = np.arange(n_groups)[:, None]
    n_take = min(hypothesis_views, n_slots)
    pair_a, pair_b = np.triu_indices(n_take, k=1)
    keys = np.where(available, rng.random(available.shape), np.inf)
    shuffled = np.argsort(keys, axis=1)[:, :n_take]  # (G, H) slot positions, available ones first
    a, b = shuffled[:, pair_a], shuffled[:, pair_b]  # (G, Q)
    pair_ok = available[group_index, a] & available[group_index, b] \
        & (slot_camera[group_index, a] != slot_camera[group_index, b])
    g = np.broadcast_to(group_index, a.shape)
    candidates = _two_view_midpoints(projections, slot_camera[g, a].ravel(), slot_points[g, a].reshape(-1, 2),
                                     slot_camera[g, b].ravel(), slot_points[g, b].reshape(-1, 2))
    candidates = candidates.reshape(n_groups, pair_a.size, 3)
    pair_ok &= np.all(np.isfinite(candidates), axis=2)
    if extra_candidates is not None:
        candidates = np.concatenate([candidates, extra_candidates[:, None, :]], axis=1)
        pair_ok = np.concatenate([pair_ok, np.all(np.isfinite(extra_candidates), axis=1)[:, None]], axis=1)
    errors = _slot_errors(projections, slot_camera, slot_points, candidates, available)  # (G, Q, S)
    truncated = np.minimum(np.nan_to_num(errors, nan=np.inf), gate_px) ** 2
    score = np.where(pair_ok, np.sum(np.where(available[:, None, :], truncated, 0.0), axis=2), np.inf)
    best = np.argmin(score, axis=1)
    candidate = candidates[np.arange(n_groups), best]
    best_score = score[np.arange(n_groups), best]
    candidate[~np.isfinite(best_score)] = np.nan
    return candidate, best_score


# --- 3. nonlinear refinement of Eq. (1) ------------------------------------------------------------


def refine_reprojection(
    points3d: np.ndarray,
    pixels: np.ndarray,
    used: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    iterations: int = DEFAULT_REFINE_ITERATIONS,
) -> tuple[np.ndarray, np.ndarray]:
    """Minimise Eq. (1) through the full camera model, for all points at once.

    points3d: (N, 3) start (e.g. `triangulate_robust`'s points; NaN rows are left alone); pixels:
    (C, N, 2) distorted pixel detections; used: (C, N) bool the view set V of each point; K (C, 3, 3),
    dist (C, k), R (C, 3, 3), t (C, 3) the rig (see camera_model); iterations >= 0
    -> (points (N, 3), rms_error (N,) distorted pixels over the used views; NaN where < 2 views).

    Levenberg-Marquardt per point, batched over the points still moving: residuals
    r_j = project_j(p) - d_j over the used views (camera_model.project, distortion included),
    Jacobian J_j = d r_j / d p by forward differences of `project` (step 1 um: relative error ~1e-7,
    which only affects the convergence rate, not the minimum; and there is one camera model, no second
    copy of its derivatives), step (J^T J + lambda diag(J^T J)) dp = -J^T r, accepted only where it
    lowers the point's sum of squared residuals (then lambda /= 10, else lambda *= 10; lambda starts at
    1e-3). So the result is never worse than the start. A point stops when its accepted step is below
    10 nm or lambda exceeds 1e8. Points with fewer than 2 used views are returned unchanged.
    """
    points3d = np.asarray(points3d, dtype=np.float64)
    pixels = np.asarray(pixels, dtype=np.float64)
    used = np.asarray(used, dtype=bool)
    n_cameras, n_points = used.shape
    if points3d.shape != (n_points, 3) or pixels.shape != (n_cameras, n_points, 2):
        raise ValueError(f"points3d must be (N, 3), pixels (C, N, 2) and used (C, N); got {points3d.shape}, "
                         f"{pixels.shape}, {used.shape}")
    K = np.asarray(K, dtype=np.float64)
    dist = camera_model.distortion_to_8(dist)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if K.shape != (n_cameras, 3, 3) or dist.shape != (n_cameras, 8) or R.shape != (n_cameras, 3, 3) \
            or t.shape != (n_cameras, 3):
        raise ValueError(f"K, dist, R, t must describe C={n_cameras} cameras")
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")

    point, camera = np.nonzero((used & observed_views(pixels)).T)
    return _refine_views(points3d, point, camera, pixels[camera, point], (K, dist, R, t), iterations)


def _refine_views(points3d: np.ndarray, point: np.ndarray, camera: np.ndarray, pixels: np.ndarray, rig: tuple,
                  iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """`refine_reprojection` on lists of the used views: points3d (N, 3); point (V,) int sorted by
    (point, camera), camera (V,) int, pixels (V, 2) distorted, finite; rig: (K, dist (C, 8), R, t)
    -> (points (N, 3), rms_error (N,))."""
    n_points = points3d.shape[0]
    refined = points3d.copy()
    rms = np.full(n_points, np.nan)
    refinable = (np.bincount(point, minlength=n_points) >= 2) & np.all(np.isfinite(points3d), axis=1)
    candidates = np.flatnonzero(refinable)
    if candidates.size == 0:
        return refined, rms
    # views in point-major order, so each point's views are one contiguous segment, and blocks of whole
    # points of at most _REFINE_VIEWS_PER_BLOCK views (the points are independent)
    views = np.flatnonzero(refinable[point])
    view_point = np.searchsorted(candidates, point[views])
    view_starts = np.searchsorted(view_point, np.arange(candidates.size + 1))
    block_starts = np.unique(np.searchsorted(view_starts, np.arange(0, views.size, _REFINE_VIEWS_PER_BLOCK),
                                             side="right") - 1)
    for a, b in zip(block_starts, np.r_[block_starts[1:], candidates.size]):
        v = views[view_starts[a]:view_starts[b]]
        block = _ViewSet(view_point[view_starts[a]:view_starts[b]] - a, camera[v], pixels[v], *rig)
        refined[candidates[a:b]], rms[candidates[a:b]] = _levenberg_marquardt(refined[candidates[a:b]], block,
                                                                              iterations)
    return refined, rms


def _levenberg_marquardt(current: np.ndarray, views: "_ViewSet", iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """The iterations of `refine_reprojection` for points current (M, 3) (a copy is refined) seen by `views`
    (every point has >= 2) -> (points (M, 3), rms_error (M,))."""
    current = current.copy()
    residual = views.residuals(current)
    current_cost = views.cost(residual)
    damping = np.full(current.shape[0], 1e-3)
    active = np.ones(current.shape[0], dtype=bool)
    for _ in range(iterations):
        moving = np.flatnonzero(active)
        if moving.size == 0:
            break
        sub = views.subset(moving)
        p, r = current[moving], residual[sub.view_index]
        # 1. Jacobian (V, 2, 3) by forward differences through the camera model, the three steps projected
        # in one call
        shifted = sub.residuals(p[:, None, :] + JACOBIAN_STEP_M * np.eye(3))  # (V, 3 steps, 2)
        jacobian = ((shifted - r[:, None, :]) / JACOBIAN_STEP_M).transpose(0, 2, 1)
        # 2. damped normal equations per point
        hessian = sub.sum(np.einsum("vki,vkj->vij", jacobian, jacobian))  # (M, 3, 3)
        gradient = sub.sum(np.einsum("vki,vk->vi", jacobian, r))  # (M, 3)
        diagonal = np.maximum(np.einsum("mii->mi", hessian), 1e-12)
        damped = hessian + (damping[moving, None] * diagonal)[:, :, None] * np.eye(3)
        finite = np.all(np.isfinite(damped), axis=(1, 2)) & np.all(np.isfinite(gradient), axis=1)
        delta = np.zeros_like(p)
        if finite.any():
            delta[finite] = np.linalg.solve(damped[finite], -gradient[finite][:, :, None])[:, :, 0]
        # 3. accept where the cost goes down
        trial = p + delta
        trial_r = sub.residuals(trial)
        trial_cost = sub.cost(trial_r)
        better = finite & (trial_cost < current_cost[moving])
        current[moving[better]] = trial[better]
        current_cost[moving[better]] = trial_cost[better]
        accepted_views = better[sub.point_of_view]
        residual[sub.view_index[accepted_views]] = trial_r[accepted_views]
        damping[moving] = np.where(better, damping[moving] / 10, damping[moving] * 10)
        small_step = np.max(np.abs(delta), axis=1) < 1e-8
        active[moving] = finite & ~(better & small_step) & (damping[moving] <= 1e8)
    return current, np.sqrt(current_cost / views.counts)


class _ViewSet:
    """The used views of a set of points, point-major, with their cameras gathered once.

    point_of_view: (V,) sorted point positions 0..M-1 (every point has >= 1 view); camera_of_view: (V,);
    observed: (V, 2) distorted pixels; K, dist (C, 8), R, t: the rig.
    """

    def __init__(self, point_of_view, camera_of_view, observed, K, dist, R, t, view_index=None):
        self.point_of_view = point_of_view
        self.camera_of_view = camera_of_view
        self.observed = observed
        self.rig = (K, dist, R, t)
        self.view_K, self.view_dist = K[camera_of_view], dist[camera_of_view]
        self.view_R, self.view_t = R[camera_of_view], t[camera_of_view]
        self.view_index = np.arange(point_of_view.size) if view_index is None else view_index
        self.starts = np.flatnonzero(np.r_[True, point_of_view[1:] != point_of_view[:-1]])
        self.counts = np.diff(np.r_[self.starts, point_of_view.size])

    def subset(self, points: np.ndarray) -> "_ViewSet":
        """The views of the points `points` (sorted positions), renumbered 0..len(points)-1."""
        if points.size == self.counts.size:
            return self
        keep = np.zeros(self.counts.size, dtype=bool)
        keep[points] = True
        views = np.flatnonzero(keep[self.point_of_view])
        renumber = np.cumsum(keep) - 1
        return _ViewSet(renumber[self.point_of_view[views]], self.camera_of_view[views], self.observed[views],
                        *self.rig, view_index=self.view_index[views])

    def residuals(self, points: np.ndarray) -> np.ndarray:
        """points: (M, 3) -> (V, 2), or (M, Q, 3) -> (V, Q, 2): projection minus observation, distorted
        pixels."""
        several = points.ndim == 3
        per_view = points[self.point_of_view] if several else points[self.point_of_view][:, None, :]
        projected = camera_model.project(per_view, self.view_K, self.view_dist, self.view_R, self.view_t)
        residual = projected - self.observed[:, None, :]
        return residual if several else residual[:, 0, :]

    def sum(self, per_view: np.ndarray) -> np.ndarray:
        """(V, ...) -> (M, ...) sums over each point's views."""
        return np.add.reduceat(per_view, self.starts, axis=0)

    def cost(self, residual: np.ndarray) -> np.ndarray:
        """(V, 2) -> (M,) sum of squared residuals (NaN, e.g. behind a camera, stays NaN)."""
        return self.sum(np.sum(residual * residual, axis=1))


def triangulate_views(
    pixels: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    weights: np.ndarray | None = None,
    gate_px: float = DEFAULT_GATE_PX,
    min_views: int = DEFAULT_MIN_VIEWS,
    passes: int = DEFAULT_REJECTION_PASSES,
    refine_iterations: int = DEFAULT_REFINE_ITERATIONS,
) -> Triangulation:
    """Eq. (1) for distorted pixel detections of a calibrated rig: undistort, robust DLT, refine.

    pixels: (C, N, 2) distorted pixels (NaN = not seen); K (C, 3, 3), dist (C, k), R (C, 3, 3),
    t (C, 3); weights (C, N) or None -> Triangulation with rms_error in distorted pixels and used
    (C, N). The (C, N, 2) form of `triangulate_view_lists`.
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    _check_points2d(pixels, np.shape(K)[0])
    weights = _check_weights(weights, pixels.shape[:2])
    seen = observed_views(pixels) & (weights > 0)
    point, camera = np.nonzero(seen.T)
    result = triangulate_view_lists(pixels[camera, point], point, camera, pixels.shape[1], K, dist, R, t,
                                    weights[camera, point], gate_px, min_views, passes, refine_iterations)
    used = np.zeros(seen.shape, dtype=bool)
    used[camera, point] = result.used
    return Triangulation(result.points, result.rms_error, result.n_views, used)


def triangulate_view_lists(
    pixels: np.ndarray,
    point: np.ndarray,
    camera: np.ndarray,
    n_points: int,
    K: np.ndarray,
    dist: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    weights: np.ndarray | None = None,
    gate_px: float = DEFAULT_GATE_PX,
    min_views: int = DEFAULT_MIN_VIEWS,
    passes: int = DEFAULT_REJECTION_PASSES,
    refine_iterations: int = DEFAULT_REFINE_ITERATIONS,
) -> Triangulation:
    """Eq. (1) for distorted pixel detections given as lists of views: undistort, robust DLT, refine.

    pixels: (V, 2) distorted pixels (NaN = not seen) of camera camera[v] ((V,) int) seeing point
    point[v] ((V,) int in [0, n_points)), any order, at most one view per (point, camera); K (C, 3, 3),
    dist (C, k), R (C, 3, 3), t (C, 3); weights (V,) or None -> Triangulation with rms_error in
    distorted pixels and used (V,).
    1. `camera_model.undistort_points(..., output="pixels")` of each view through its camera: the same
       camera without distortion, so the gate stays in (undistorted) pixels; 2. `triangulate_robust_views`
       with P = K [R | t]; 3. `refine_reprojection`'s Levenberg-Marquardt over the views kept by step 2
       (refine_iterations = 0 skips it). Work and memory go with the number of views V.
    """
    K = np.asarray(K, dtype=np.float64)
    dist8 = camera_model.distortion_to_8(dist)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    n_cameras = K.shape[0] if K.ndim == 3 else -1
    if K.shape != (n_cameras, 3, 3) or dist8.shape != (n_cameras, 8) or R.shape != (n_cameras, 3, 3) \
            or t.shape != (n_cameras, 3):
        raise ValueError(f"K (C, 3, 3), dist (C, k), R (C, 3, 3), t (C, 3) must describe one rig; got {K.shape}, "
                         f"{np.shape(dist)}, {R.shape}, {t.shape}")
    if refine_iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {refine_iterations}")
    point, camera, pixels, weights, seen, order = _check_view_lists(point, camera, pixels, n_points, n_cameras,
                                                                    weights)
    undistorted = np.full(pixels.shape, np.nan)
    undistorted[seen] = camera_model.undistort_points(pixels[seen][:, None, :], K[camera[seen]],
                                                      dist8[camera[seen]], output="pixels")[:, 0]
    robust = triangulate_robust_views(camera_model.projection_matrices(K, R, t), point, camera, undistorted,
                                      n_points, weights, gate_px, min_views, passes)
    used = order[robust.used[order]]  # the used views, sorted by (point, camera)
    points, rms = _refine_views(robust.points, point[used], camera[used], pixels[used], (K, dist8, R, t),
                                refine_iterations)
    return Triangulation(points=points, rms_error=rms, n_views=robust.n_views, used=robust.used)


# --- duplicate marker ids ------------------------------------------------------------------------


@dataclass(frozen=True)
class InstanceAssignment:
    """Which physical marker each detection of a duplicated id belongs to.

    cluster: (V,) int geometric cluster of each detection within its group, numbered in the order the
    clusters were found (0 = the best-supported one), -1 = consistent with no cluster;
    instance: (V,) int instance of each detection, -1 = no cluster or a cluster that could not be
    identified; positions: (G, I, 3) triangulated position of each instance (NaN = not found);
    cluster_positions: (G, I, 3) position of each cluster (NaN = no such cluster).
    """

    cluster: np.ndarray
    instance: np.ndarray
    positions: np.ndarray
    cluster_positions: np.ndarray


def assign_instances(
    projections: np.ndarray,
    points2d: np.ndarray,
    camera: np.ndarray,
    group: np.ndarray,
    priors: np.ndarray,
    gate_px: float = DEFAULT_GATE_PX,
    min_views: int = DEFAULT_MIN_VIEWS,
    max_prior_distance: float | None = None,
    instance_count: np.ndarray | None = None,
    hypothesis_views: int = DEFAULT_HYPOTHESIS_VIEWS,
    seed: int = 0,
) -> InstanceAssignment:
    """Split the detections of marker ids printed several times into their physical markers.

    projections: (C, 3, 4) P = K [R | t]; points2d: (V, 2) one undistorted point per detection (the
    mean of its four corners), consistent with P; camera: (V,) int camera of each detection; group:
    (V,) int in [0, G), the detections that share one id in one frame (one group per (frame, id));
    priors: (G, I, 3) expected position of each of the I instances of the group's id (previous frame's
    reconstruction or a prediction; NaN = unknown); gate_px: reprojection gate (units of points2d);
    min_views >= 2 views per cluster; max_prior_distance: metres, a cluster farther than this from
    the prior of the instance it is matched to is not identified (None = no limit);
    instance_count: (G,) int in [1, I], how many times the group's id is printed on the suit (None =
    I for every group; instances >= the count do not exist, unlike a NaN prior, which is unknown);
    hypothesis_views: views per group used to make hypotheses; seed: of the random view order
    -> InstanceAssignment.

    Method (sequential multi-model RANSAC over view pairs, vectorised over all groups):
    1. Up to instance_count rounds; in each, among the group's detections not yet assigned, take
       `hypothesis_views` of them in a seeded random order (all of them when there are fewer) and
       triangulate every pair seen by two different cameras (midpoint of the two viewing rays): each
       is a candidate position of one physical marker.
    2. Score each candidate by the truncated squared reprojection error over the group's unassigned
       detections, sum min(e^2, gate^2) (MSAC): many views that agree win, and a misread or a detection
       of the other instance costs the same gate^2 whatever it is.
    3. Keep the best candidate if at least `min_views` detections from distinct cameras are within
       the gate (one per camera: the one with the smallest error), re-triangulate it from them (DLT),
       take the inliers again around that position, and assign them to this round's cluster.
    4. Clusters are matched to instances by the permutation (all I! are tried) that minimises the total
       distance between cluster positions and instance priors; an instance with an unknown prior costs
       a constant larger than any real distance, a missing cluster costs nothing. A cluster matched to
       an instance with a known prior is identified (if within max_prior_distance); one matched to an
       instance with an unknown prior is identified only when that is the group's single instance
       with an unknown prior (identified by elimination). Unidentified clusters keep their `cluster`
       label and get instance -1: without priors, two copies of one id cannot be told apart.
    Because two instances of one id are placed far apart on the suit, a candidate made from views of
    different instances (or a misread) projects far from most detections and loses in step 2.
    Cost per round is G x hypothesis_views^2 / 2 candidates x (views per group) reprojections.
    """
    projections = _check_projections(projections)
    points2d = np.asarray(points2d, dtype=np.float64)
    camera = np.asarray(camera, dtype=np.int64)
    group = np.asarray(group, dtype=np.int64)
    priors = np.asarray(priors, dtype=np.float64)
    n_detections = points2d.shape[0]
    if points2d.shape != (n_detections, 2) or camera.shape != (n_detections,) or group.shape != (n_detections,):
        raise ValueError(f"points2d must be (V, 2), camera and group (V,); got {points2d.shape}, {camera.shape}, "
                         f"{group.shape}")
    if priors.ndim != 3 or priors.shape[2] != 3:
        raise ValueError(f"priors must be (G, I, 3), got {priors.shape}")
    n_groups, n_instances, _ = priors.shape
    if n_detections and (group.min() < 0 or group.max() >= n_groups):
        raise ValueError(f"group indices must be in [0, {n_groups})")
    if n_detections and (camera.min() < 0 or camera.max() >= projections.shape[0]):
        raise ValueError(f"camera indices must be in [0, {projections.shape[0]})")
    _check_min_views(min_views)
    if hypothesis_views < 2:
        raise ValueError(f"hypothesis_views must be >= 2, got {hypothesis_views}")
    if n_instances > 6:
        raise ValueError(f"at most 6 instances per id are supported, got {n_instances}")
    if instance_count is None:
        instance_count = np.full(n_groups, n_instances)
    instance_count = np.asarray(instance_count, dtype=np.int64)
    if instance_count.shape != (n_groups,) or np.any(instance_count < 1) or np.any(instance_count > n_instances):
        raise ValueError(f"instance_count must be (G,) = ({n_groups},) with values in [1, {n_instances}]")

    cluster_of = np.full(n_detections, -1)
    cluster_positions = np.full((n_groups, n_instances, 3), np.nan)
    if n_detections == 0 or n_groups == 0:
        return InstanceAssignment(cluster_of, cluster_of.copy(), cluster_positions.copy(), cluster_positions)

    # padded per-group table of detections: slots (G, S), -1 = empty
    valid_point = np.all(np.isfinite(points2d), axis=1)
    order = np.argsort(group, kind="stable")
    counts = np.bincount(group, minlength=n_groups)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    n_slots = int(counts.max())
    slot = np.full((n_groups, n_slots), -1)
    slot[group[order], np.arange(n_detections) - starts[group[order]]] = order
    filled = slot >= 0
    safe = np.where(filled, slot, 0)
    slot_camera = camera[safe]
    slot_points = points2d[safe]
    slot_valid = filled & valid_point[safe]
    rng = np.random.default_rng(seed)

    for round_index in range(n_instances):
        available = slot_valid & (cluster_of[safe] < 0) & (round_index < instance_count)[:, None]
        if not np.any(np.count_nonzero(available, axis=1) >= min_views):
            break
        # 1.-2. candidates from view pairs, MSAC score
        best_position, _ = _best_pair_candidate(projections, slot_camera, slot_points, available, gate_px,
                                                hypothesis_views, rng)
        # 3. inliers, one per camera, refit, inliers again
        for _ in range(2):
            errors = _slot_errors(projections, slot_camera, slot_points, best_position[:, None, :],
                                  available)[:, 0, :]
            inliers = _one_per_camera(available & (errors <= gate_px), errors, slot_camera)
            found = np.count_nonzero(inliers, axis=1) >= min_views
            refit = _solve_dlt(projections[slot_camera].transpose(1, 0, 2, 3), slot_points.transpose(1, 0, 2),
                               inliers.T.astype(float)) if found.any() else best_position
            best_position = np.where(found[:, None], refit, np.nan)
        errors = _slot_errors(projections, slot_camera, slot_points, best_position[:, None, :], available)[:, 0, :]
        inliers = _one_per_camera(available & (errors <= gate_px), errors, slot_camera)
        found = (np.count_nonzero(inliers, axis=1) >= min_views) & np.all(np.isfinite(best_position), axis=1)
        inliers &= found[:, None]
        cluster_of[slot[inliers]] = round_index
        cluster_positions[found, round_index] = best_position[found]

    # 4. clusters -> instances through the priors
    instance_of_cluster = _match_clusters_to_priors(cluster_positions, priors, instance_count,
                                                    max_prior_distance)  # (G, I)
    instance = np.full(n_detections, -1)
    assigned = cluster_of >= 0
    instance[assigned] = instance_of_cluster[group[assigned], cluster_of[assigned]]
    positions = np.full_like(cluster_positions, np.nan)
    g_index, c_index = np.nonzero(instance_of_cluster >= 0)
    positions[g_index, instance_of_cluster[g_index, c_index]] = cluster_positions[g_index, c_index]
    return InstanceAssignment(cluster=cluster_of, instance=instance, positions=positions,
                              cluster_positions=cluster_positions)


def _one_per_camera(inliers: np.ndarray, errors: np.ndarray, slot_camera: np.ndarray) -> np.ndarray:
    """Keep, per group and camera, only the inlier slot with the smallest error. (G, S) -> (G, S)."""
    g, s = np.nonzero(inliers)
    if g.size == 0:
        return inliers
    order = np.lexsort((errors[g, s], slot_camera[g, s], g))
    g, s = g[order], s[order]
    first = np.r_[True, (g[1:] != g[:-1]) | (slot_camera[g[1:], s[1:]] != slot_camera[g[:-1], s[:-1]])]
    kept = np.zeros_like(inliers)
    kept[g[first], s[first]] = True
    return kept


def _match_clusters_to_priors(cluster_positions: np.ndarray, priors: np.ndarray, instance_count: np.ndarray,
                              max_prior_distance: float | None) -> np.ndarray:
    """cluster_positions, priors: (G, I, 3); instance_count: (G,) -> (G, I) instance of each cluster
    (-1 = no cluster or not identified). See `assign_instances`, step 4."""
    n_groups, n_instances, _ = priors.shape
    distance = np.linalg.norm(cluster_positions[:, :, None, :] - priors[:, None, :, :], axis=-1)  # (G, cl, inst)
    exists = np.arange(n_instances)[None, :] < instance_count[:, None]  # (G, I)
    prior_known = np.all(np.isfinite(priors), axis=2) & exists
    cluster_found = np.all(np.isfinite(cluster_positions), axis=2)
    finite = distance[np.isfinite(distance)]
    unknown_cost = 10.0 * (1.0 + (finite.max() if finite.size else 0.0))
    cost = np.where(prior_known[:, None, :], distance, unknown_cost)
    cost = np.where(exists[:, None, :], cost, 100.0 * unknown_cost)  # never match a missing instance
    cost = np.where(cluster_found[:, :, None], cost, 0.0)
    perms = np.array(list(permutations(range(n_instances))))  # (P, I): cluster j -> instance perms[p, j]
    total = cost[:, np.arange(n_instances)[None, :], perms].sum(axis=2)  # (G, P)
    best = perms[np.argmin(total, axis=1)]  # (G, I)
    known = np.take_along_axis(prior_known, best, axis=1)
    n_unknown = np.count_nonzero(exists & ~prior_known, axis=1)
    identified = cluster_found & np.take_along_axis(exists, best, axis=1) & (known | (n_unknown == 1)[:, None])
    if max_prior_distance is not None:
        matched_distance = np.take_along_axis(distance, best[:, :, None], axis=2)[:, :, 0]
        identified &= ~known | (matched_distance <= max_prior_distance)
    return np.where(identified, best, -1)
