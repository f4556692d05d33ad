"""Camera calibration from views of a flat board: the array core of `soma calibrate`.

Boards. A board of W x H squares (`Board.squares` = (W, H)) has (W - 1) x (H - 1) inner corners, the points
calibrated on: corner n = r (W - 1) + c (row r, column c) lies at ((c + 1) s, (r + 1) s, 0) in the board
frame (metres, s the square side; x along a row, y down the rows, z into the board, OpenCV's convention).
A ChArUco board (OpenCV's CharucoBoard: ArUco markers in its white squares) names every corner it sees by
its markers, so partial and rotated views are unambiguous; a checkerboard must be seen whole, and its
corner order is only defined up to the board's symmetry, so it serves intrinsics only.

Shapes: N board corners, V views of one camera, C cameras, F synchronised frames. Observations are pixels
(..., N, 2) with NaN for a corner not seen, so a view is a fixed-size array whatever was detected.
Camera poses are world -> camera (x_cam = R x + t, as soma_cli.capture.camera_model), board poses
board -> world (x = R_f p + t_f).

The steps, each a pure function:
  detect:      BoardDetector(board).detect(image) -> (N, 2)
  select:      select_views(pixels (V, N, 2), size, max_views) -> indices covering the image
  intrinsics:  calibrate_intrinsics(board, pixels (V, N, 2), size) -> Intrinsics (OpenCV's calibrateCamera)
  extrinsics:  initial_rig(...) -> camera and board poses chained through the views cameras share, then
               bundle_adjust(...) -> every camera's pose (and intrinsics, unless fixed) and every board pose,
               a sparse least-squares problem (Levenberg-Marquardt on scipy.sparse normal equations)
  world:       board_world(...) -> the poses re-expressed in the frame of the board at one frame.
Problems of the data (a board never seen, too few shared views, degenerate poses) raise CalibrationError
with a message naming the camera; the command turns it into one line and exit 2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from soma_cli.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from soma_cli.capture.camera_model import distort_normalised, distortion_to_8

BOARD_KINDS = ("charuco", "checkerboard")
DISTORTION_MODELS = (4, 5, 8)
MIN_VIEW_CORNERS = 6          # corners a view needs (and they must not lie on one line)
MIN_INTRINSIC_VIEWS = 3       # views calibrateCamera needs for fx, fy, cx, cy and the distortion
MIN_TILT_SPREAD_DEG = 5.0     # views whose board normals all lie within this of their mean: focal length undetermined
MIN_SHARED_FRAMES = 2         # frames a camera must share with the cameras it is chained to
VIEW_OUTLIER_FACTOR = 3.0     # views whose RMS exceeds this times the median (and 1 px) are dropped once
COVERAGE_GRID = 8             # cells per image side used by select_views


class CalibrationError(Exception):
    """The views cannot give a calibration (one line saying which camera and why)."""


@dataclass(frozen=True)
class Board:
    """A flat calibration board.

    kind: "charuco" or "checkerboard"; squares: (W, H) squares along x and y; square_size: side of a
    square in metres; marker_size: side of a ChArUco marker in metres (None for a checkerboard);
    dictionary: the ArUco dictionary name of a ChArUco board (DICT_4X4_50, ...); inverted: markers
    printed white on black; legacy: OpenCV's pre-4.6 pattern for boards with an even number of rows.
    """

    kind: str
    squares: tuple[int, int]
    square_size: float
    marker_size: float | None = None
    dictionary: str = "DICT_4X4_50"
    inverted: bool = False
    legacy: bool = False

    @property
    def corner_grid(self) -> tuple[int, int]:
        """(columns, rows) of inner corners."""
        return self.squares[0] - 1, self.squares[1] - 1

    @property
    def n_corners(self) -> int:
        columns, rows = self.corner_grid
        return columns * rows

    def object_points(self) -> np.ndarray:
        """(N, 3) the inner corners in the board frame, metres (see the module docstring)."""
        columns, rows = self.corner_grid
        r, c = np.divmod(np.arange(columns * rows), columns)
        return np.stack([(c + 1) * self.square_size, (r + 1) * self.square_size, np.zeros(r.size)], axis=1)


def board_problem(board: Board) -> str | None:
    """What is wrong with a board's description (one phrase), or None."""
    if board.kind not in BOARD_KINDS:
        return f"board kind {board.kind!r} is not one of {', '.join(BOARD_KINDS)}"
    if min(board.squares) < 2 or (board.kind == "checkerboard" and min(board.squares) < 3):
        return f"a board of {board.squares[0]}x{board.squares[1]} squares has too few inner corners"
    if not (np.isfinite(board.square_size) and board.square_size > 0):
        return f"the square size must be a positive length in metres, got {board.square_size}"
    if board.kind == "charuco":
        if board.marker_size is None:
            return "a ChArUco board needs its marker size (--marker-size)"
        if not (0 < board.marker_size < board.square_size):
            return (f"the marker size ({board.marker_size:g} m) must be positive and smaller than the square "
                    f"size ({board.square_size:g} m)")
    return None


class BoardDetector:
    """Finds a board's inner corners in images: detect(image uint8 (H, W, 3) or (H, W)) -> (N, 2) pixels,
    NaN for corners not found (a checkerboard: all or none)."""

    def __init__(self, board: Board):
        import cv2

        self.board = board
        if board.kind == "charuco":
            dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
            self._cv_board = cv2.aruco.CharucoBoard(tuple(board.squares), float(board.square_size),
                                                    float(board.marker_size), dictionary)
            if board.legacy:
                self._cv_board.setLegacyPattern(True)
            parameters = cv2.aruco.DetectorParameters()
            parameters.detectInvertedMarker = bool(board.inverted)
            self._detector = cv2.aruco.CharucoDetector(self._cv_board, cv2.aruco.CharucoParameters(), parameters)
            ours = board.object_points()
            theirs = np.asarray(self._cv_board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
            if theirs.shape != ours.shape or not np.allclose(theirs, ours, atol=1e-6 * board.square_size):
                raise ValueError("OpenCV's ChArUco corner layout differs from soma's board model")

    def detect(self, image: np.ndarray) -> np.ndarray:
        import cv2

        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        found = np.full((self.board.n_corners, 2), np.nan)
        if self.board.kind == "charuco":
            corners, ids, _marker_corners, _marker_ids = self._detector.detectBoard(grey)
            if ids is not None and len(ids):
                found[np.asarray(ids).ravel()] = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
            return found
        if self.board.inverted:
            grey = 255 - grey
        pattern = self.board.corner_grid
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        ok, corners = cv2.findChessboardCorners(grey, pattern, flags=flags)
        if not ok:
            return found
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
        corners = cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1), criteria)
        return np.asarray(corners, dtype=np.float64).reshape(-1, 2)


def usable_views(board: Board, pixels: np.ndarray) -> np.ndarray:
    """(V,) bool: views with at least MIN_VIEW_CORNERS corners that do not all lie on one line of the board.

    pixels: (V, N, 2) NaN = not seen.
    """
    seen = np.isfinite(pixels).all(axis=-1)
    points = board.object_points()[:, :2]
    usable = np.zeros(len(pixels), dtype=bool)
    for view in np.flatnonzero(seen.sum(axis=1) >= MIN_VIEW_CORNERS):
        spread = points[seen[view]] - points[seen[view]].mean(axis=0)
        usable[view] = np.linalg.matrix_rank(spread, tol=1e-3 * board.square_size) == 2
    return usable


def select_views(pixels: np.ndarray, size: tuple[int, int], max_views: int, grid: int = COVERAGE_GRID) -> np.ndarray:
    """Pick at most `max_views` views that together cover the image.

    pixels: (V, N, 2) NaN = not seen; size: (width, height) -> (K,) sorted view indices.
    Greedy: the image is cut into grid x grid cells; each step takes the view whose corners fall in the
    most cells no chosen view covers yet, then (ties) the one with the largest sum over its cells of
    1 / (1 + times covered), then the one with more corners, then the earlier view: the first picks
    spread over the image and later ones add to its least covered parts.
    """
    n_views = len(pixels)
    if n_views <= max_views:
        return np.arange(n_views)
    width, height = size
    cells = []
    for view in range(n_views):
        points = pixels[view][np.isfinite(pixels[view]).all(axis=1)]
        column = np.clip((points[:, 0] / width * grid).astype(int), 0, grid - 1)
        row = np.clip((points[:, 1] / height * grid).astype(int), 0, grid - 1)
        cells.append(np.unique(row * grid + column))
    counts = np.array([np.isfinite(pixels[v]).all(axis=1).sum() for v in range(n_views)])
    covered = np.zeros(grid * grid)
    chosen: list[int] = []
    free = np.ones(n_views, dtype=bool)
    for _ in range(max_views):
        best, best_score = -1, None
        for view in np.flatnonzero(free):
            new = int(np.count_nonzero(covered[cells[view]] == 0))
            gain = float(np.sum(1.0 / (1.0 + covered[cells[view]])))
            score = (new, gain, counts[view])
            if best_score is None or score > best_score:
                best, best_score = view, score
        chosen.append(best)
        free[best] = False
        covered[cells[best]] += 1
    return np.sort(np.array(chosen))


@dataclass(frozen=True)
class Intrinsics:
    """One camera's intrinsic calibration.

    K (3, 3); dist (k,) k in DISTORTION_MODELS; rms: reprojection RMS over the views used, pixels;
    views: (U,) indices (into the views given) used; view_rms (U,); rvecs, tvecs (U, 3): board -> camera
    pose of each used view.
    """

    K: np.ndarray
    dist: np.ndarray
    rms: float
    views: np.ndarray
    view_rms: np.ndarray
    rvecs: np.ndarray
    tvecs: np.ndarray


def calibrate_intrinsics(board: Board, pixels: np.ndarray, size: tuple[int, int], *, distortion: int = 5,
                         max_views: int = 40, camera: str = "camera") -> Intrinsics:
    """Intrinsics of one camera from its views of the board (OpenCV's calibrateCamera, Zhang's method).

    pixels: (V, N, 2) NaN = not seen; size: (width, height); distortion: 4 (k1 k2 p1 p2), 5 (+ k3) or 8
    (the rational model). The usable views (`usable_views`) are thinned to `max_views` by `select_views`;
    after a first calibration, views whose RMS exceeds VIEW_OUTLIER_FACTOR times the median (and 1 px) are
    dropped and the camera calibrated again. Raises CalibrationError for fewer than MIN_INTRINSIC_VIEWS
    usable views, or views whose board normals all lie within MIN_TILT_SPREAD_DEG of each other (the
    focal length is then undetermined: tilt the board).
    """
    import cv2

    if distortion not in DISTORTION_MODELS:
        raise ValueError(f"distortion must be one of {DISTORTION_MODELS}, got {distortion}")
    pixels = np.asarray(pixels, dtype=np.float64)
    usable = np.flatnonzero(usable_views(board, pixels))
    if usable.size == 0:
        raise CalibrationError(f"camera {camera}: the board was not found in any of its {len(pixels)} frames "
                               "(check --board, --squares, --dictionary and --inverted)")
    if usable.size < MIN_INTRINSIC_VIEWS:
        raise CalibrationError(f"camera {camera}: the board was found in {usable.size} frame(s); intrinsics need "
                               f"at least {MIN_INTRINSIC_VIEWS} views of it at different angles")
    views = usable[select_views(pixels[usable], size, max_views)]
    flags = {4: cv2.CALIB_FIX_K3, 5: 0, 8: cv2.CALIB_RATIONAL_MODEL}[distortion]
    object_points = board.object_points()

    def run(chosen):
        objects, images = [], []
        for view in chosen:
            seen = np.isfinite(pixels[view]).all(axis=1)
            objects.append(object_points[seen].astype(np.float32))
            images.append(pixels[view][seen].astype(np.float32).reshape(-1, 1, 2))
        try:
            _rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(objects, images, tuple(int(s) for s in size),
                                                              None, None, flags=flags)
        except cv2.error as error:
            raise CalibrationError(f"camera {camera}: OpenCV's calibration failed "
                                   f"({' '.join(str(error).split())[:200]})") from None
        rvecs = np.asarray(rvecs, dtype=np.float64).reshape(-1, 3)
        tvecs = np.asarray(tvecs, dtype=np.float64).reshape(-1, 3)
        dist = np.asarray(dist, dtype=np.float64).ravel()[:8]
        dist = dist[:4] if distortion == 4 else dist[:5] if distortion == 5 else dist
        view_rms = np.array([_view_rms(object_points, pixels[view], K, dist, r, t)
                             for view, r, t in zip(chosen, rvecs, tvecs)])
        return K, dist, rvecs, tvecs, view_rms

    K, dist, rvecs, tvecs, view_rms = run(views)
    keep = view_rms <= max(VIEW_OUTLIER_FACTOR * np.median(view_rms), 1.0)
    if not keep.all() and keep.sum() >= MIN_INTRINSIC_VIEWS:
        views = views[keep]
        K, dist, rvecs, tvecs, view_rms = run(views)
    _check_tilts(rvecs, camera)
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise CalibrationError(f"camera {camera}: the calibration did not converge (degenerate views?)")
    counts = np.isfinite(pixels[views]).all(axis=-1).sum(axis=1)
    rms = float(np.sqrt(np.sum(view_rms ** 2 * counts) / np.sum(counts)))
    return Intrinsics(K=K, dist=dist, rms=rms, views=views, view_rms=view_rms, rvecs=rvecs, tvecs=tvecs)


def _check_tilts(rvecs: np.ndarray, camera: str) -> None:
    normals = axis_angle_to_matrix(rvecs)[:, :, 2]
    mean = normals.mean(axis=0)
    mean /= np.linalg.norm(mean)
    spread = np.degrees(np.arccos(np.clip(normals @ mean, -1, 1))).max()
    if spread < MIN_TILT_SPREAD_DEG:
        raise CalibrationError(f"camera {camera}: degenerate poses: the board is at nearly the same angle in all "
                               f"{len(rvecs)} views (normals within {spread:.1f} deg); tilt it by 20-45 deg in "
                               "different directions so that the focal length is determined")


def _view_rms(object_points, view_pixels, K, dist, rvec, tvec) -> float:
    seen = np.isfinite(view_pixels).all(axis=1)
    projected = project_board(object_points[seen], K, dist, axis_angle_to_matrix(rvec), tvec)
    return float(np.sqrt(np.mean(np.sum((projected - view_pixels[seen]) ** 2, axis=1))))


def project_board(points: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Pixels of points (M, 3) in one camera with board -> camera pose R (3, 3), t (3,) -> (M, 2)."""
    camera = points @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = np.where(camera[:, 2:3] > 0, camera[:, :2] / camera[:, 2:3], np.nan)
    distorted = distort_normalised(xy[None], np.asarray(dist)[None])[0]
    return np.stack([K[0, 0] * distorted[:, 0] + K[0, 1] * distorted[:, 1] + K[0, 2],
                     K[1, 1] * distorted[:, 1] + K[1, 2]], axis=1)


# --- extrinsics -----------------------------------------------------------------------------------------


def board_poses(board: Board, observations: np.ndarray, K: np.ndarray, dist: np.ndarray,
                max_rms_px: float = 3.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The board's pose in every camera and frame it is seen in (solvePnP, IPPE for a planar target).

    observations: (C, F, N, 2) NaN = not seen; K: (C, 3, 3); dist: (C, k) ->
    (R (C, F, 3, 3), t (C, F, 3) board -> camera, NaN where not found; rms (C, F) pixels, NaN likewise).
    A view needs MIN_VIEW_CORNERS corners off one line; a pose whose reprojection RMS exceeds
    `max_rms_px` is left out.
    """
    import cv2

    n_cameras, n_frames = observations.shape[:2]
    R = np.full((n_cameras, n_frames, 3, 3), np.nan)
    t = np.full((n_cameras, n_frames, 3), np.nan)
    rms = np.full((n_cameras, n_frames), np.nan)
    points = board.object_points()
    for c in range(n_cameras):
        for f in np.flatnonzero(usable_views(board, observations[c])):
            seen = np.isfinite(observations[c, f]).all(axis=1)
            ok, rvec, tvec = cv2.solvePnP(points[seen], observations[c, f][seen].reshape(-1, 1, 2), K[c],
                                          np.asarray(dist[c], dtype=np.float64), flags=cv2.SOLVEPNP_IPPE)
            if not ok:
                continue
            rvec, tvec = rvec.ravel(), tvec.ravel()
            error = _view_rms(points, observations[c, f], K[c], dist[c], rvec, tvec)
            if error <= max_rms_px and tvec[2] > 0:
                R[c, f], t[c, f], rms[c, f] = axis_angle_to_matrix(rvec), tvec, error
    return R, t, rms


def initial_rig(board_R: np.ndarray, board_t: np.ndarray, names: list[str], reference: int = 0):
    """Camera poses chained through the frames cameras see together, and board poses, in the frame of
    camera `reference` (identity pose).

    board_R (C, F, 3, 3), board_t (C, F, 3): board -> camera poses, NaN where not seen (`board_poses`).
    -> (R (C, 3, 3), t (C, 3) world -> camera; frame_R (F, 3, 3), frame_t (F, 3) board -> world, NaN for
    frames no camera saw). The cameras are joined along a maximum spanning tree of the number of shared
    frames (Prim's, from `reference`); each relative pose is the robust mean over the shared frames
    (rotations: the chordal mean projected to SO(3), of the frames within 10 deg of a medoid; translations:
    the median). Raises CalibrationError naming a camera that shares fewer than MIN_SHARED_FRAMES frames
    with the cameras already placed.
    """
    n_cameras, n_frames = board_t.shape[:2]
    seen = np.isfinite(board_t).all(axis=-1)  # (C, F)
    for c in range(n_cameras):
        if not seen[c].any():
            raise CalibrationError(f"camera {names[c]}: the board was never found in a usable view "
                                   "(check --board, --squares, --dictionary and --inverted)")
    shared = (seen[:, None, :] & seen[None, :, :]).sum(axis=-1)
    R = np.full((n_cameras, 3, 3), np.nan)
    t = np.full((n_cameras, 3), np.nan)
    R[reference], t[reference] = np.eye(3), np.zeros(3)
    placed = {reference}
    while len(placed) < n_cameras:
        best = max(((shared[a, b], a, b) for a in placed for b in range(n_cameras) if b not in placed))
        count, parent, child = best
        if count < MIN_SHARED_FRAMES:
            others = ", ".join(names[p] for p in sorted(placed))
            raise CalibrationError(f"camera {names[child]}: too few shared views: it sees the board in {count} "
                                   f"frame(s) together with the cameras placed so far ({others}); extrinsics need "
                                   f"at least {MIN_SHARED_FRAMES}: move the board where both see it")
        frames = np.flatnonzero(seen[parent] & seen[child])
        # child <- parent: x_child = R_cb R_pb^T (x_parent - t_pb) + t_cb
        relative_R = board_R[child, frames] @ np.swapaxes(board_R[parent, frames], 1, 2)
        relative_t = board_t[child, frames] - np.einsum("fij,fj->fi", relative_R, board_t[parent, frames])
        rotation, translation = _robust_pose_mean(relative_R, relative_t)
        R[child] = rotation @ R[parent]
        t[child] = rotation @ t[parent] + translation
        placed.add(child)
    frame_R = np.full((n_frames, 3, 3), np.nan)
    frame_t = np.full((n_frames, 3), np.nan)
    for f in np.flatnonzero(seen.any(axis=0)):
        c = int(np.flatnonzero(seen[:, f])[0])
        frame_R[f] = R[c].T @ board_R[c, f]
        frame_t[f] = R[c].T @ (board_t[c, f] - t[c])
    return R, t, frame_R, frame_t


def _robust_pose_mean(rotations: np.ndarray, translations: np.ndarray):
    """(M, 3, 3), (M, 3) estimates of one rigid transform -> its robust mean (R (3, 3), t (3,))."""
    medoid = int(np.argmin([np.sum(_angles(rotations, rotation)) for rotation in rotations]))
    close = _angles(rotations, rotations[medoid]) < np.radians(10.0)
    u, _s, vt = np.linalg.svd(rotations[close].sum(axis=0))
    mean = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    return mean, np.median(translations[close], axis=0)


def _angles(rotations: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Angles (M,) radians between rotations (M, 3, 3) and one rotation (3, 3)."""
    trace = np.einsum("mij,ij->m", rotations, rotation)
    return np.arccos(np.clip((trace - 1) / 2, -1.0, 1.0))


@dataclass(frozen=True)
class BundleResult:
    """The adjusted calibration.

    K (C, 3, 3); dist (C, k); R (C, 3, 3), t (C, 3) world -> camera; frame_R (F, 3, 3), frame_t (F, 3)
    board -> world (NaN for frames not used); camera_rms (C,) pixels; camera_views (C,) frames each camera
    contributed; rms: over all observations; iterations: residual evaluations scipy used.
    """

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    frame_R: np.ndarray
    frame_t: np.ndarray
    camera_rms: np.ndarray
    camera_views: np.ndarray
    rms: float
    iterations: int


def bundle_adjust(board: Board, observations: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray,
                  t: np.ndarray, frame_R: np.ndarray, frame_t: np.ndarray, *, fix_intrinsics: bool = False,
                  reference: int = 0, loss_scale_px: float = 1.0, max_iterations: int = 100) -> BundleResult:
    """Bundle adjustment over all cameras and board poses.

    observations: (C, F, N, 2) pixels, NaN = not seen; K (C, 3, 3), dist (C, k) (all cameras the same k);
    R (C, 3, 3), t (C, 3) world -> camera; frame_R (F, 3, 3), frame_t (F, 3) board -> world, NaN for
    frames left out. Minimises the reprojection error of every observed corner of every used frame,
    sum rho(|pi_c(R_c (R_f p_n + t_f) + t_c) - u_cfn|^2), over each camera's pose (Rodrigues vector and
    translation) and, unless fix_intrinsics, its fx, fy, cx, cy and distortion coefficients, and over
    each frame's board pose; camera `reference` keeps its pose (the gauge: the board's known size fixes
    the scale). rho is the Huber loss at `loss_scale_px`, so a few misdetected corners do not pull the
    solution. Solved by Levenberg-Marquardt (`_levenberg_marquardt`) on the sparse Jacobian (each
    residual depends on one camera and one frame; scipy.sparse), computed analytically: the chain rule
    through OpenCV's distortion model, rotations by Gallego and Yezzi's derivative of the Rodrigues
    formula. (scipy.optimize.least_squares on the same sparse Jacobian, trf with lsmr, had not converged
    after 200 evaluations on a 6-camera, 120-frame problem that this solves in about 10 iterations.)
    """
    from scipy.sparse import csr_matrix

    n_cameras, n_frames = observations.shape[:2]
    n_dist = dist.shape[1]
    used_frames = np.flatnonzero(np.isfinite(frame_t).all(axis=1))
    frame_slot = np.full(n_frames, -1)
    frame_slot[used_frames] = np.arange(used_frames.size)
    seen = np.isfinite(observations).all(axis=-1)
    seen &= (frame_slot >= 0)[None, :, None]
    cam_index, frame_index, corner_index = np.nonzero(seen)
    target = observations[cam_index, frame_index, corner_index]
    slot = frame_slot[frame_index]
    points = board.object_points()[corner_index]
    n_obs = cam_index.size

    n_intrinsic = 0 if fix_intrinsics else 4 + n_dist
    per_camera = 6 + n_intrinsic
    free_cameras = [c for c in range(n_cameras) if c != reference or n_intrinsic]
    camera_offset = {}
    position = 0
    for c in free_cameras:
        camera_offset[c] = position
        position += per_camera if c != reference else n_intrinsic
    frame_offset = position
    n_params = frame_offset + 6 * used_frames.size

    def pack():
        x = np.zeros(n_params)
        for c in free_cameras:
            o = camera_offset[c]
            block = []
            if c != reference:
                block += [matrix_to_axis_angle(R[c]), t[c]]
            if n_intrinsic:
                block += [np.array([K[c, 0, 0], K[c, 1, 1], K[c, 0, 2], K[c, 1, 2]]), dist[c]]
            x[o:o + (per_camera if c != reference else n_intrinsic)] = np.concatenate(block)
        x[frame_offset:] = np.concatenate([matrix_to_axis_angle(frame_R[used_frames]), frame_t[used_frames]],
                                          axis=1).ravel()
        return x

    def unpack(x):
        cam_r = matrix_to_axis_angle(R).copy()
        cam_t = t.copy()
        intrinsic = np.concatenate([np.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], axis=1), dist], axis=1)
        for c in free_cameras:
            o = camera_offset[c]
            if c != reference:
                cam_r[c], cam_t[c] = x[o:o + 3], x[o + 3:o + 6]
                o += 6
            if n_intrinsic:
                intrinsic[c] = x[o:o + n_intrinsic]
        frames = x[frame_offset:].reshape(-1, 6)
        return cam_r, cam_t, intrinsic, frames

    def model(x, with_jacobian: bool):
        cam_r, cam_t, intrinsic, frames = unpack(x)
        cam_R = axis_angle_to_matrix(cam_r)
        board_R = axis_angle_to_matrix(frames[:, :3])
        rotated = np.einsum("mij,mj->mi", board_R[slot], points)           # R_f p
        world = rotated + frames[slot, 3:]
        in_camera = np.einsum("mij,mj->mi", cam_R[cam_index], world)       # R_c X
        camera = in_camera + cam_t[cam_index]
        depth = np.where(camera[:, 2] > 1e-9, camera[:, 2], 1e-9)
        xy = camera[:, :2] / depth[:, None]
        parameters = intrinsic[cam_index]
        coefficients = distortion_to_8(parameters[:, 4:])
        distorted, d_xy, d_coefficients = _distortion_jacobians(xy, coefficients)
        pixels = parameters[:, 0:2] * distorted + parameters[:, 2:4]
        error = (pixels - target).ravel()
        if not with_jacobian:
            return error, None
        # d pixels / d camera point: diag(fx, fy) d_xy d(x, y)/dX_c          (M, 2, 3)
        projection = np.zeros((n_obs, 2, 3))
        projection[:, 0, 0] = projection[:, 1, 1] = 1 / depth
        projection[:, :, 2] = -xy / depth[:, None]
        d_camera = parameters[:, 0:2, None] * np.einsum("mij,mjk->mik", d_xy, projection)
        d_frame = np.concatenate([np.einsum("mij,mjk->mik", d_camera @ cam_R[cam_index],
                                            _rotation_derivative(frames[slot, :3], board_R[slot], points)),
                                  d_camera @ cam_R[cam_index]], axis=2)
        camera_block = [np.einsum("mij,mjk->mik", d_camera,
                                  _rotation_derivative(cam_r[cam_index], cam_R[cam_index], world)), d_camera]
        if n_intrinsic:
            d_intrinsic = np.zeros((n_obs, 2, 4 + n_dist))
            d_intrinsic[:, 0, 0] = distorted[:, 0]
            d_intrinsic[:, 1, 1] = distorted[:, 1]
            d_intrinsic[:, 0, 2] = d_intrinsic[:, 1, 3] = 1
            d_intrinsic[:, :, 4:] = parameters[:, 0:2, None] * d_coefficients[:, :, :n_dist]
            camera_block.append(d_intrinsic)
        camera_block = np.concatenate(camera_block, axis=2)                  # (M, 2, 6 + n_intrinsic)
        row_index, column_index, values = [], [], []
        obs_rows = np.stack([2 * np.arange(n_obs), 2 * np.arange(n_obs) + 1], axis=1)  # (M, 2)
        for c in free_cameras:
            mine = np.flatnonzero(cam_index == c)
            block = camera_block[mine] if c != reference else camera_block[mine][:, :, 6:]
            columns = camera_offset[c] + np.arange(block.shape[2])
            row_index.append(np.repeat(obs_rows[mine][:, :, None], block.shape[2], axis=2).ravel())
            column_index.append(np.broadcast_to(columns, block.shape).ravel())
            values.append(block.ravel())
        columns = frame_offset + 6 * slot[:, None, None] + np.arange(6)[None, None, :]
        row_index.append(np.repeat(obs_rows[:, :, None], 6, axis=2).ravel())
        column_index.append(np.broadcast_to(columns, d_frame.shape).ravel())
        values.append(d_frame.ravel())
        jacobian = csr_matrix((np.concatenate(values), (np.concatenate(row_index), np.concatenate(column_index))),
                              shape=(2 * n_obs, n_params))
        return error, jacobian

    x, iterations = _levenberg_marquardt(model, pack(), loss_scale_px, max_iterations)
    cam_r, cam_t, intrinsic, frames = unpack(x)
    error = model(x, False)[0].reshape(-1, 2)
    squared = np.sum(error ** 2, axis=1)
    camera_rms = np.array([np.sqrt(np.mean(squared[cam_index == c])) if np.any(cam_index == c) else np.nan
                           for c in range(n_cameras)])
    camera_views = np.array([np.unique(frame_index[cam_index == c]).size for c in range(n_cameras)])
    K_out = np.repeat(np.eye(3)[None], n_cameras, axis=0)
    K_out[:, 0, 0], K_out[:, 1, 1], K_out[:, 0, 2], K_out[:, 1, 2] = intrinsic[:, :4].T
    out_R = np.full((n_frames, 3, 3), np.nan)
    out_t = np.full((n_frames, 3), np.nan)
    out_R[used_frames] = axis_angle_to_matrix(frames[:, :3])
    out_t[used_frames] = frames[:, 3:]
    return BundleResult(K=K_out, dist=intrinsic[:, 4:].copy(), R=axis_angle_to_matrix(cam_r), t=cam_t,
                        frame_R=out_R, frame_t=out_t, camera_rms=camera_rms, camera_views=camera_views,
                        rms=float(np.sqrt(np.mean(squared))), iterations=iterations)


def _levenberg_marquardt(model, x: np.ndarray, scale: float, max_iterations: int) -> tuple[np.ndarray, int]:
    """Minimise sum_m rho(|e_m|) (e_m: the 2D residual of observation m, rho: Huber at `scale`).

    model(x, with_jacobian) -> (residuals (2M,), sparse Jacobian (2M, P) or None). Iteratively reweighted
    Gauss-Newton with Marquardt's damping: (J^T W J + lambda diag(J^T W J)) dx = -J^T W e, W the Huber
    weights min(1, scale / |e_m|); a step is kept when it lowers the robust cost (lambda / 3), else
    lambda x 4. Stops when the cost falls by less than 1e-10 relatively, the step is below 1e-12 of |x|,
    or after `max_iterations`. -> (x, iterations).
    """
    from scipy.sparse import diags
    from scipy.sparse.linalg import spsolve

    def cost(error):
        norm = np.sqrt(np.sum(error.reshape(-1, 2) ** 2, axis=1))
        return float(np.sum(np.where(norm <= scale, norm ** 2, 2 * scale * norm - scale ** 2)))

    error, jacobian = model(x, True)
    current = cost(error)
    damping = 1e-3
    iteration = 0
    for iteration in range(1, max_iterations + 1):
        norm = np.sqrt(np.sum(error.reshape(-1, 2) ** 2, axis=1))
        weight = np.repeat(np.minimum(1.0, scale / np.maximum(norm, 1e-300)), 2)
        weighted = jacobian.T.multiply(weight).tocsr()
        normal = (weighted @ jacobian).tocsc()
        gradient = weighted @ error
        diagonal = np.maximum(normal.diagonal(), 1e-12)
        improved = False
        while damping < 1e12:
            step = spsolve((normal + diags(damping * diagonal)).tocsc(), -gradient)
            candidate = x + step
            candidate_error, _ = model(candidate, False)
            candidate_cost = cost(candidate_error)
            if np.isfinite(candidate_cost) and candidate_cost < current:
                improved = True
                break
            damping *= 4
        if not improved:
            break
        decrease = (current - candidate_cost) / max(current, 1e-300)
        x, current = candidate, candidate_cost
        damping = max(damping / 3, 1e-9)
        if decrease < 1e-10 or np.linalg.norm(step) < 1e-12 * max(np.linalg.norm(x), 1.0):
            break
        error, jacobian = model(x, True)
    return x, iteration


def _distortion_jacobians(xy: np.ndarray, k: np.ndarray):
    """OpenCV's distortion of normalised points and its derivatives.

    xy (M, 2); k (M, 8) -> (distorted (M, 2), d distorted / d xy (M, 2, 2), d distorted / d k (M, 2, 8)).
    """
    x, y = xy[:, 0], xy[:, 1]
    k1, k2, p1, p2, k3, k4, k5, k6 = k.T
    r2 = x * x + y * y
    r4, r6 = r2 * r2, r2 * r2 * r2
    numerator = 1 + k1 * r2 + k2 * r4 + k3 * r6
    denominator = 1 + k4 * r2 + k5 * r4 + k6 * r6
    radial = numerator / denominator
    distorted = np.stack([x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                          y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], axis=1)
    g = ((k1 + 2 * k2 * r2 + 3 * k3 * r4) * denominator
         - numerator * (k4 + 2 * k5 * r2 + 3 * k6 * r4)) / (denominator * denominator)  # d radial / d r2
    d_xy = np.empty((xy.shape[0], 2, 2))
    d_xy[:, 0, 0] = radial + 2 * x * x * g + 2 * p1 * y + 6 * p2 * x
    d_xy[:, 0, 1] = d_xy[:, 1, 0] = 2 * x * y * g + 2 * p1 * x + 2 * p2 * y
    d_xy[:, 1, 1] = radial + 2 * y * y * g + 6 * p1 * y + 2 * p2 * x
    d_k = np.empty((xy.shape[0], 2, 8))
    xy_ = np.stack([x, y], axis=1)
    for column, power in ((0, r2), (1, r4), (4, r6)):
        d_k[:, :, column] = xy_ * (power / denominator)[:, None]
    for column, power in ((5, r2), (6, r4), (7, r6)):
        d_k[:, :, column] = -xy_ * (power * numerator / (denominator * denominator))[:, None]
    d_k[:, 0, 2], d_k[:, 1, 2] = 2 * x * y, r2 + 2 * y * y
    d_k[:, 0, 3], d_k[:, 1, 3] = r2 + 2 * x * x, 2 * x * y
    return distorted, d_xy, d_k


def _rotation_derivative(r: np.ndarray, R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """d (R(r) v) / d r for Rodrigues vectors r (M, 3), R = R(r) (M, 3, 3), points v (M, 3) -> (M, 3, 3).

    Gallego and Yezzi (2015): dR/dr_i = (r_i [r]x + [r x ((I - R) e_i)]x) R / |r|^2; near r = 0 the limit
    -[v]x (R ~ I + [r]x).
    """
    Rv = np.einsum("mij,mj->mi", R, v)
    theta2 = np.sum(r * r, axis=1)
    small = theta2 < 1e-16
    safe = np.where(small, 1.0, theta2)
    derivative = np.empty((r.shape[0], 3, 3))
    identity_minus_R = np.eye(3)[None] - R
    for i in range(3):
        w = np.cross(r, identity_minus_R[:, :, i])                 # r x ((I - R) e_i)
        term = r[:, i:i + 1] * np.cross(r, Rv) + np.cross(w, Rv)   # (r_i [r]x + [w]x) R v
        derivative[:, :, i] = term / safe[:, None]
    derivative[small] = -_skew(v[small])
    return derivative


def _skew(v: np.ndarray) -> np.ndarray:
    """[v]x (M, 3, 3) of vectors (M, 3)."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def board_world(R: np.ndarray, t: np.ndarray, frame_R: np.ndarray, frame_t: np.ndarray,
                frame: int, origin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Camera poses re-expressed in the world of the board at `frame`.

    R (C, 3, 3), t (C, 3) world -> camera; frame_R (F, 3, 3), frame_t (F, 3) board -> world -> new
    (R (C, 3, 3), t (C, 3)). The new world's origin is the board point `origin` (3,) (board frame,
    metres; default the board's first inner corner, Board.object_points()[0] must be passed for that:
    None puts it at the board frame's origin), x runs along the board's rows of corners, and z points out
    of its printed face (-z of the board frame; y = z x x, the board's -y), so a board lying face up on
    the floor gives a z-up world. Raises ValueError when the board pose of `frame` is unknown.
    """
    if not np.all(np.isfinite(frame_t[frame])):
        raise ValueError(f"frame {frame} has no board pose")
    flip = np.diag([1.0, -1.0, -1.0])
    shift = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    # x_board = flip x_new + shift, x_old = frame_R x_board + frame_t
    to_old = frame_R[frame] @ flip
    new_R = R @ to_old
    new_t = np.einsum("cij,j->ci", R, frame_R[frame] @ shift + frame_t[frame]) + t
    return new_R, new_t
