"""Pinhole cameras with OpenCV lens distortion: the data model and the projection maths.

Conventions (the same as OpenCV's, so calibrations from OpenCV-based tools apply unchanged):

- World -> camera: `x_cam = R @ x_world + t` (R, t are the extrinsics, world to camera).
- Camera axes: x right, y down, z forward (the viewing direction); points with z <= 0 are behind the
  camera and project to NaN.
- Normalised coordinates: `(x, y) = (x_cam / z, y_cam / z)`.
- Distortion (OpenCV's rational model), coefficients `dist = (k1, k2, p1, p2[, k3[, k4, k5, k6]])`,
  4, 5 or 8 of them (missing ones are 0, which gives the same model with fewer terms), r^2 = x^2 + y^2:

      radial = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)
      x_d = x radial + 2 p1 x y + p2 (r^2 + 2 x^2)
      y_d = y radial + p1 (r^2 + 2 y^2) + 2 p2 x y

- Pixels: `u = fx x_d + s y_d + cx`, `v = fy y_d + cy`, with K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
  OpenCV itself ignores the skew s; with s = 0 (what every OpenCV calibration gives) the two agree.
  Pixel (0, 0) is the centre of the top-left pixel.

Shapes: C cameras, N points, k distortion coefficients (4, 5 or 8). Every function is batched over
cameras; NaN in gives NaN out. Array functions raise ValueError for arrays of the wrong shape (a bug in
the caller); `CameraRig` raises InputError for camera values that are wrong (a bad calibration).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from soma_cli.errors import InputError

DISTORTION_SIZES = (4, 5, 8)
ROTATION_TOLERANCE = 1e-6  # max |R^T R - I| and |det R - 1| accepted for a rotation matrix
WORLD_UP_AXES = ("y", "z")
UNDISTORT_MAX_ITERATIONS = 30
UNDISTORT_BATCH = 8192  # points per batch of `undistort_normalised`
UNDISTORT_STEP_TOLERANCE = 1e-7  # normalised units, 1e-4 px at f = 1000 px: the error left is ~ its square


# --- the data model -----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera.

    name: str; width, height: image size in pixels; K: (3, 3) intrinsics; dist: (k,) distortion
    coefficients, k in {4, 5, 8}; R: (3, 3) and t: (3,) world -> camera (t in metres);
    fps: frame rate in Hz, or None when the calibration does not say.
    Arrays are stored as read-only float64 copies. Equality is exact (every number equal).
    Values are checked when the camera is put into a `CameraRig`.
    """

    name: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    fps: float | None = None

    def __post_init__(self):
        for attribute in ("K", "dist", "R", "t"):
            array = np.array(getattr(self, attribute), dtype=np.float64)
            array.setflags(write=False)
            object.__setattr__(self, attribute, array)

    def __eq__(self, other):
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            self.name == other.name
            and self.width == other.width
            and self.height == other.height
            and self.fps == other.fps
            and all(np.array_equal(getattr(self, a), getattr(other, a)) for a in ("K", "dist", "R", "t"))
        )

    __hash__ = None


@dataclass(frozen=True)
class CameraRig:
    """The calibrated cameras of one capture, in a fixed order (camera index = position).

    cameras: tuple of Camera; up: the world's up axis ("y" or "z"), None when the calibration does not
    say; source: where the rig came from (a file path), used in error messages, not compared.
    Checked on construction: raises InputError("SOURCE: camera NAME: what is wrong") for NaN/inf values,
    a K that is not [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, an R that is not a rotation
    (max |R^T R - I| or |det R - 1| above 1e-6), wrong array sizes, a non-positive image size or frame
    rate, duplicate names, or no cameras at all.

    The stacked arrays (`K` (C, 3, 3), `dist` (C, 8) zero-padded, `R` (C, 3, 3), `t` (C, 3),
    `sizes` (C, 2) int [width, height]) are what the array functions below take.
    """

    cameras: tuple[Camera, ...]
    up: str | None = None
    source: str = field(default="cameras", compare=False)

    def __post_init__(self):
        object.__setattr__(self, "cameras", tuple(self.cameras))
        _check_rig(self)

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self):
        return iter(self.cameras)

    def __getitem__(self, index: int) -> Camera:
        return self.cameras[index]

    @property
    def names(self) -> list[str]:
        return [camera.name for camera in self.cameras]

    def index(self, name: str) -> int:
        """Position of the camera called `name`; KeyError when there is none."""
        for position, camera in enumerate(self.cameras):
            if camera.name == name:
                return position
        raise KeyError(name)

    @cached_property
    def K(self) -> np.ndarray:
        return _read_only(np.stack([camera.K for camera in self.cameras]))

    @cached_property
    def dist(self) -> np.ndarray:
        return _read_only(np.stack([distortion_to_8(camera.dist) for camera in self.cameras]))

    @cached_property
    def R(self) -> np.ndarray:
        return _read_only(np.stack([camera.R for camera in self.cameras]))

    @cached_property
    def t(self) -> np.ndarray:
        return _read_only(np.stack([camera.t for camera in self.cameras]))

    @cached_property
    def sizes(self) -> np.ndarray:
        return _read_only(np.array([[camera.width, camera.height] for camera in self.cameras], dtype=np.int64))


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _check_rig(rig: CameraRig) -> None:
    if len(rig.cameras) == 0:
        raise InputError(f"{rig.source}: no cameras")
    if rig.up is not None and rig.up not in WORLD_UP_AXES:
        raise InputError(f"{rig.source}: world up axis is {rig.up!r}; it must be one of {', '.join(WORLD_UP_AXES)}")
    seen = set()
    for position, camera in enumerate(rig.cameras):
        if not isinstance(camera, Camera):
            raise InputError(f"{rig.source}: camera {position}: not a Camera")
        label = camera.name if isinstance(camera.name, str) and camera.name else f"#{position}"
        problem = camera_problem(camera)
        if problem is not None:
            raise InputError(f"{rig.source}: camera {label}: {problem}")
        if camera.name in seen:
            raise InputError(f"{rig.source}: camera {label}: the name is used by two cameras; names must be unique")
        seen.add(camera.name)


def camera_problem(camera: Camera) -> str | None:
    """What is wrong with one camera's values (one phrase), or None when it is valid."""
    if not isinstance(camera.name, str) or not camera.name.strip():
        return "the name must be a non-empty string"
    for what, value in (("width", camera.width), ("height", camera.height)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
            return f"image {what} is {value!r}; it must be a positive whole number of pixels"
    if camera.fps is not None:
        if isinstance(camera.fps, bool) or not isinstance(camera.fps, (int, float)) or not np.isfinite(camera.fps) \
                or camera.fps <= 0:
            return f"fps is {camera.fps!r}; it must be a positive number (Hz)"
    for what, array, shape in (("K", camera.K, (3, 3)), ("R", camera.R, (3, 3)), ("t", camera.t, (3,))):
        if array.shape != shape:
            return f"{what} has shape {array.shape}; it must be {'x'.join(map(str, shape))}"
    if camera.dist.ndim != 1 or camera.dist.shape[0] not in DISTORTION_SIZES:
        return (f"{camera.dist.size} distortion coefficients; give 4, 5 or 8 "
                "(k1 k2 p1 p2 [k3 [k4 k5 k6]])")
    for what, array in (("K", camera.K), ("distortion", camera.dist), ("R", camera.R), ("t", camera.t)):
        if not np.all(np.isfinite(array)):
            return f"{what} has NaN or infinite values"
    K = camera.K
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        return "K must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        return f"K has focal lengths fx={K[0, 0]:g}, fy={K[1, 1]:g}; both must be positive (pixels)"
    orthogonality = float(np.max(np.abs(camera.R.T @ camera.R - np.eye(3))))
    determinant = float(np.linalg.det(camera.R))
    if orthogonality > ROTATION_TOLERANCE or abs(determinant - 1) > ROTATION_TOLERANCE:
        return (f"R is not a rotation matrix (max |R^T R - I| = {orthogonality:.3g}, det = {determinant:.6g}); "
                f"it must be orthonormal with det +1 within {ROTATION_TOLERANCE:g}")
    return None


# --- array functions ----------------------------------------------------------------------------


def distortion_to_8(dist: np.ndarray) -> np.ndarray:
    """Zero-pad distortion coefficients to the full rational model.

    dist: (..., k) with k in {4, 5, 8} -> (..., 8) float64 (k1 k2 p1 p2 k3 k4 k5 k6). The padded model
    is identical: missing k3 adds 0 to the numerator, missing k4..k6 leave the denominator 1.
    """
    dist = np.asarray(dist, dtype=np.float64)
    if dist.ndim == 0 or dist.shape[-1] not in DISTORTION_SIZES:
        raise ValueError(f"distortion coefficients must have 4, 5 or 8 entries, got shape {dist.shape}")
    padding = np.zeros(dist.shape[:-1] + (8 - dist.shape[-1],))
    return np.concatenate([dist, padding], axis=-1)


def _per_camera_coefficients(dist: np.ndarray, n_cameras: int) -> list[np.ndarray]:
    """(C, k) coefficients -> eight (C, 1) columns, ready to broadcast against (C, N) arrays."""
    dist8 = distortion_to_8(dist)
    if dist8.ndim != 2 or dist8.shape[0] != n_cameras:
        raise ValueError(f"distortion must be (C, k) with C={n_cameras}, got {np.shape(dist)}")
    return [dist8[:, i : i + 1] for i in range(8)]


def _check_cameras_points(points: np.ndarray, n_cameras: int | None, what: str) -> None:
    if points.ndim != 3 or points.shape[2] != 2 or (n_cameras is not None and points.shape[0] != n_cameras):
        expected = "(C, N, 2)" if n_cameras is None else f"(C, N, 2) with C={n_cameras}"
        raise ValueError(f"{what} must be {expected}, got {points.shape}")


def distort_normalised(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Apply lens distortion to normalised coordinates (the model in the module docstring).

    xy: (C, N, 2) undistorted normalised coordinates; dist: (C, k) -> (C, N, 2) distorted normalised.
    """
    return _distort_with_jacobian(xy, dist, jacobian=False)[0]


def _distort_with_jacobian(xy: np.ndarray, dist: np.ndarray, jacobian: bool):
    """Distorted coordinates (C, N, 2) and, when asked, their Jacobian d(x_d, y_d)/d(x, y) (C, N, 2, 2).

    With g = d radial / d r^2 = (num' den - num den') / den^2:
      dx_d/dx = radial + 2 x^2 g + 2 p1 y + 6 p2 x     dx_d/dy = 2 x y g + 2 p1 x + 2 p2 y
      dy_d/dx = dx_d/dy                                dy_d/dy = radial + 2 y^2 g + 6 p1 y + 2 p2 x
    """
    xy = np.asarray(xy, dtype=np.float64)
    _check_cameras_points(xy, None, "xy")
    k1, k2, p1, p2, k3, k4, k5, k6 = _per_camera_coefficients(dist, xy.shape[0])
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    numerator = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    denominator = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    radial = numerator / denominator
    x_d = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    y_d = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    distorted = np.stack([x_d, y_d], axis=-1)
    if not jacobian:
        return distorted, None
    d_numerator = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    d_denominator = k4 + r2 * (2 * k5 + 3 * k6 * r2)
    g = (d_numerator * denominator - numerator * d_denominator) / (denominator * denominator)
    dxd_dx = radial + 2 * x * x * g + 2 * p1 * y + 6 * p2 * x
    dxd_dy = 2 * x * y * g + 2 * p1 * x + 2 * p2 * y
    dyd_dy = radial + 2 * y * y * g + 6 * p1 * y + 2 * p2 * x
    J = np.stack([np.stack([dxd_dx, dxd_dy], axis=-1), np.stack([dxd_dy, dyd_dy], axis=-1)], axis=-2)
    return distorted, J


def undistort_normalised(
    xy_distorted: np.ndarray, dist: np.ndarray, max_iterations: int = UNDISTORT_MAX_ITERATIONS,
    tolerance: float = UNDISTORT_STEP_TOLERANCE,
) -> np.ndarray:
    """Invert the lens distortion: distorted normalised coordinates -> undistorted ones.

    xy_distorted: (C, N, 2); dist: (C, k) -> (C, N, 2).
    The model has no closed-form inverse, so this runs Newton's method x <- x - J(x)^-1 (distort(x) - x_d)
    from x = x_d (J: the 2x2 Jacobian of `distort_normalised`), vectorised over the finite points of all
    cameras together (each point carries its camera's coefficients), in batches of UNDISTORT_BATCH
    points so that the temporaries stay in the CPU cache. A point is done when its Newton step is
    below `tolerance` (normalised units; 1e-7 is 1e-4 px at f = 1000 px): Newton converges
    quadratically, so the error left after that step is ~ c step^2 with c = |distort''| / 2|distort'|
    (< 1 for real lenses), ~1e-14 (measured on the benchmark rig: at most 1e-15 from the fully converged
    inverse). Points that are done leave the batch (compacted once a quarter of it is done), so the
    stragglers near the image corners cost extra iterations only for themselves; on a typical lens
    (k1 = -0.12, 1920 x 1080) 97% of the points are done after two Newton steps and all after three.
    OpenCV's undistortPoints iterates the fixed point x <- (x_d - tangential(x)) / radial(x), 5 times
    by default: that stops short or diverges near the image corners under strong distortion (290 of
    3185 grid points of the 640x480 ChArUco tutorial calibration do not converge even in 100
    iterations); Newton converges there in a few steps.
    Points that do not converge in `max_iterations`, or whose solution lies where the model folds over
    (Jacobian determinant <= 0, so the inverse is not unique), become NaN rather than a wrong answer.
    """
    xy_distorted = np.asarray(xy_distorted, dtype=np.float64)
    _check_cameras_points(xy_distorted, None, "xy_distorted")
    coefficients = distortion_to_8(dist)
    if coefficients.ndim != 2 or coefficients.shape[0] != xy_distorted.shape[0]:
        raise ValueError(f"distortion must be (C, k) with C={xy_distorted.shape[0]}, got {np.shape(dist)}")
    undistorted = np.full(xy_distorted.shape, np.nan)
    flat = xy_distorted.reshape(-1, 2)
    found = np.flatnonzero(np.isfinite(flat[:, 0]) & np.isfinite(flat[:, 1]))  # flat (camera, point) index
    if found.size == 0:
        return undistorted
    target = np.ascontiguousarray(np.take(flat, found, axis=0).T)  # (2, M) x_d, y_d
    # (8, M) the coefficients of each point's camera, row-contiguous (a strided gather is 4x slower)
    k = np.take(np.ascontiguousarray(coefficients.T), found // xy_distorted.shape[1], axis=1)
    rational = bool(np.any(coefficients[:, 5:] != 0))            # k4..k6 = 0: skip the denominator
    solved = np.empty_like(target)
    # in batches that keep the ~30 temporaries in the CPU cache (3-4x faster than whole arrays)
    for start in range(0, found.size, UNDISTORT_BATCH):
        batch = slice(start, start + UNDISTORT_BATCH)
        solved[:, batch] = _undistort_batch(target[:, batch], k[:, batch], rational, max_iterations, tolerance)
    undistorted.reshape(-1, 2)[found] = solved.T
    return undistorted


def _undistort_batch(target: np.ndarray, k: np.ndarray, rational: bool, max_iterations: int,
                     tolerance: float) -> np.ndarray:
    """Newton's method of `undistort_normalised` on flat arrays: target (2, M) distorted normalised
    points, k (8, M) their cameras' coefficients -> (2, M) undistorted, NaN where it failed."""
    solved = np.full(target.shape, np.nan)
    xy = target.copy()                                           # the iterate, starting at x_d
    where = np.arange(target.shape[1])                           # column of each iterate in `solved`
    with np.errstate(all="ignore"):
        for iteration in range(max_iterations + 1):
            step, determinant = _newton_step(xy, target, k, rational)
            xy -= step
            done = np.maximum(np.abs(step[0]), np.abs(step[1])) <= tolerance
            n_done = np.count_nonzero(done)
            if n_done == done.size or iteration == max_iterations:
                ok = done & (determinant > 0)
                solved[:, where[ok]] = xy[:, ok]
                return solved
            if 4 * n_done >= done.size:  # compact: drop the points that are done (and those gone to inf/NaN)
                ok = done & (determinant > 0)
                solved[:, where[ok]] = xy[:, ok]
                keep = ~done & np.all(np.isfinite(xy), axis=0)
                where, xy, target, k = where[keep], xy[:, keep], target[:, keep], k[:, keep]
    return solved


def _newton_step(xy: np.ndarray, target: np.ndarray, k: np.ndarray, rational: bool):
    """One Newton step for distort(x) = target: xy, target (2, M), k (8, M) -> (step (2, M) to subtract,
    Jacobian determinant (M,)). The same model and derivatives as `_distort_with_jacobian`, on flat
    per-point arrays (each point carries its camera's coefficients)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = k
    x, y = xy
    x2, y2, xy_ = x * x, y * y, x * y
    r2 = x2 + y2
    numerator = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    d_numerator = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    if rational:
        denominator = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        radial = numerator / denominator
        g = (d_numerator - radial * (k4 + r2 * (2 * k5 + 3 * k6 * r2))) / denominator
    else:
        radial, g = numerator, d_numerator
    residual_x = x * radial + 2 * p1 * xy_ + p2 * (r2 + 2 * x2) - target[0]
    residual_y = y * radial + p1 * (r2 + 2 * y2) + 2 * p2 * xy_ - target[1]
    a = radial + 2 * x2 * g + 2 * p1 * y + 6 * p2 * x          # d x_d / d x
    b = 2 * xy_ * g + 2 * p1 * x + 2 * p2 * y                  # d x_d / d y = d y_d / d x
    d = radial + 2 * y2 * g + 6 * p1 * y + 2 * p2 * x          # d y_d / d y
    determinant = a * d - b * b
    step = np.stack([d * residual_x - b * residual_y, a * residual_y - b * residual_x]) / determinant
    return step, determinant


def world_to_camera(points_world: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rigid transform into each camera's frame: x_cam = R x_world + t.

    points_world: (N, 3) seen by every camera, or (C, N, 3) per camera; R: (C, 3, 3); t: (C, 3)
    -> (C, N, 3).
    """
    points_world = np.asarray(points_world, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (R.shape[0], 3):
        raise ValueError(f"R must be (C, 3, 3) and t (C, 3), got {R.shape} and {t.shape}")
    if points_world.ndim == 2 and points_world.shape[1] == 3:
        return np.einsum("cij,nj->cni", R, points_world) + t[:, None, :]
    if points_world.ndim == 3 and points_world.shape[0] == R.shape[0] and points_world.shape[2] == 3:
        return np.einsum("cij,cnj->cni", R, points_world) + t[:, None, :]
    raise ValueError(f"points_world must be (N, 3) or (C, N, 3) with C={R.shape[0]}, got {points_world.shape}")


def normalised_to_pixels(xy: np.ndarray, K: np.ndarray) -> np.ndarray:
    """xy: (C, N, 2) (distorted) normalised coordinates; K: (C, 3, 3) -> (C, N, 2) pixels."""
    K = _check_K(K, xy)
    x, y = xy[..., 0], xy[..., 1]
    u = K[:, 0:1, 0] * x + K[:, 0:1, 1] * y + K[:, 0:1, 2]
    v = K[:, 1:2, 1] * y + K[:, 1:2, 2]
    return np.stack([u, v], axis=-1)


def pixels_to_normalised(pixels: np.ndarray, K: np.ndarray) -> np.ndarray:
    """pixels: (C, N, 2); K: (C, 3, 3) -> (C, N, 2) normalised (still distorted) coordinates."""
    K = _check_K(K, pixels)
    y = (pixels[..., 1] - K[:, 1:2, 2]) / K[:, 1:2, 1]
    x = (pixels[..., 0] - K[:, 0:1, 2] - K[:, 0:1, 1] * y) / K[:, 0:1, 0]
    return np.stack([x, y], axis=-1)


def _check_K(K: np.ndarray, points: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.ndim != 3 or K.shape[1:] != (3, 3):
        raise ValueError(f"K must be (C, 3, 3), got {K.shape}")
    _check_cameras_points(points, K.shape[0], "points")
    return K


def project(points_world: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Project world points into every camera (distorted pixel coordinates, as OpenCV's projectPoints).

    points_world: (N, 3) or (C, N, 3) metres; K: (C, 3, 3); dist: (C, k); R: (C, 3, 3); t: (C, 3)
    -> pixels (C, N, 2). NaN points and points on or behind a camera's image plane (z <= 0) give NaN.
    Points far outside the field of view are still projected through the polynomial model, which can
    fold them back into the image for strong distortion: test visibility on the undistorted side.
    """
    # 1. into each camera's frame
    points_camera = world_to_camera(points_world, R, t)
    depth = points_camera[..., 2:3]
    # 2. perspective division; behind the camera -> NaN
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = np.where(depth > 0, points_camera[..., :2] / depth, np.nan)
    # 3. lens distortion, 4. intrinsics
    return normalised_to_pixels(distort_normalised(xy, dist), K)


def undistort_points(pixels: np.ndarray, K: np.ndarray, dist: np.ndarray, output: str = "normalised") -> np.ndarray:
    """Remove lens distortion from pixel coordinates.

    pixels: (C, N, 2) distorted pixels; K: (C, 3, 3); dist: (C, k)
    -> (C, N, 2) undistorted normalised coordinates (output="normalised", as cv2.undistortPoints without P)
    or undistorted pixels of the same camera without distortion (output="pixels", as P = K).
    NaN in, or a point the distortion model cannot invert (see `undistort_normalised`), gives NaN.
    """
    if output not in ("normalised", "pixels"):
        raise ValueError(f"output must be 'normalised' or 'pixels', got {output!r}")
    pixels = np.asarray(pixels, dtype=np.float64)
    undistorted = undistort_normalised(pixels_to_normalised(pixels, K), dist)
    return undistorted if output == "normalised" else normalised_to_pixels(undistorted, K)


def projection_matrices(K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """P = K [R | t] per camera (the linear part of the model, no distortion).

    K: (C, 3, 3); R: (C, 3, 3); t: (C, 3) -> (C, 3, 4). For undistorted pixels u: [u, 1] ~ P [X, 1];
    with K = I it maps to normalised coordinates (use those with `undistort_points`).
    """
    K = np.asarray(K, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if K.ndim != 3 or K.shape[1:] != (3, 3) or R.shape != K.shape or t.shape != (K.shape[0], 3):
        raise ValueError(f"K, R must be (C, 3, 3) and t (C, 3), got {K.shape}, {R.shape}, {t.shape}")
    return K @ np.concatenate([R, t[:, :, None]], axis=2)


def camera_centres(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera centres in world coordinates, c = -R^T t. R: (C, 3, 3); t: (C, 3) -> (C, 3)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    return -np.einsum("cji,cj->ci", R, t)
