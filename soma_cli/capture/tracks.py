"""From columnar 2D detections to dense 3D landmark tracks (paper Sec. 3.3, Eq. 1), a time chunk at a time.

The detections store is columnar (one row per detected marker: camera, frame, decoded id, four corner
pixels, per-corner quality); the triangulation core (`soma_cli.capture.triangulation`) wants, per
landmark and frame, one 2D point per camera. This module is the glue between the two:

1. `SuitMarkers` says which suit markers carry each dictionary id: one marker for most ids, several
   (instances) for an id printed more than once.
2. `triangulate_frames` turns the detections of a range of frames into tracks: it decides which marker
   each detection is (`resolve_instances` for the ambiguous ones), scatters the corners into per-point
   views and runs `triangulate_view_lists` (undistortion, robust DLT, Levenberg-Marquardt on Eq. 1).
3. `instance_priors` predicts where each copy of a repeated id should be, from a reference shape of the
   suit (the canonical store's bound landmarks) and the markers already reconstructed in the same frame.

Landmark k = 4 m + c is corner c (OpenCV order) of suit marker m. Arrays are numpy, NaN = missing;
frames inside a chunk are numbered from its first frame. Every function here depends only on the
frames it is given, so chunks can be computed in any order, in parallel, with the same result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from soma_cli.capture import camera_model
from soma_cli.capture.camera_model import CameraRig
from soma_cli.capture.gaps import PAPER_MAX_GAP, check_max_gap
from soma_cli.capture.triangulation import (
    DEFAULT_GATE_PX,
    DEFAULT_MIN_VIEWS,
    DEFAULT_REFINE_ITERATIONS,
    assign_instances,
    reprojection_errors,
    triangulate_dlt,
    triangulate_view_lists,
)

CORNERS_PER_MARKER = 4
MARKER_NOT_ON_SUIT = -1
MARKER_REPEATED = -2
DEFAULT_CHUNK_FRAMES = 64
# Markers of the reference shape used to predict where a repeated id's copy is: 6 markers = 24 corners,
# enough for a stable rigid fit while staying local (a few centimetres of skin around the marker).
DEFAULT_REFERENCE_NEIGHBOURS = 6
# A cluster farther than this from the predicted position of the copy it is matched to is not
# identified. The prediction is a local rigid fit of the bind shape, so skin stretch and a joint
# inside the neighbourhood can put it some centimetres off; copies of one id are printed far apart
# (tens of centimetres), so 10 cm keeps every plausible prediction and no wrong copy.
DEFAULT_MAX_PRIOR_DISTANCE_M = 0.1
# Points per call of triangulate_view_lists: this // cameras (17,476 at 120 cameras). The random view subsets
# of its hypothesis step are drawn once per call, so the block size is part of the result, not only of the
# memory (~10 views a point: ~20 MB of views a block).
_VIEW_SLOTS_PER_BLOCK = 1 << 21
_PRIOR_FITS_PER_BLOCK = 1 << 14  # rigid fits of `instance_priors` at a time: ~10 MB per temporary


# --- the suit's markers ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SuitMarkers:
    """The markers of the suit by dictionary id.

    ids: (M,) int dictionary id of each suit marker (marker index = position); instances: (M,) int
    instance number of each (0 for the first copy of an id, 1 for the second, ...).
    Derived: `by_id` (max_id + 1, I) int, the markers carrying each id in increasing instance order,
    -1 padded (I = the most copies of any id); `copies` (max_id + 1,) int, how many markers carry it.
    """

    ids: np.ndarray
    instances: np.ndarray
    by_id: np.ndarray = field(init=False, repr=False)
    copies: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        ids = np.asarray(self.ids, dtype=np.int64)
        instances = np.asarray(self.instances, dtype=np.int64)
        if ids.ndim != 1 or ids.shape != instances.shape or ids.size == 0:
            raise ValueError(f"ids and instances must be (M,) with M >= 1, got {ids.shape} and {instances.shape}")
        if ids.min() < 0:
            raise ValueError("marker ids must be >= 0")
        order = np.lexsort((instances, ids))
        copies = np.bincount(ids, minlength=int(ids.max()) + 1)
        first = np.r_[0, np.cumsum(copies)[:-1]]
        rank = np.arange(ids.size) - first[ids[order]]
        by_id = np.full((copies.size, max(int(copies.max()), 1)), -1, dtype=np.int64)
        by_id[ids[order], rank] = order
        for name, value in (("ids", ids), ("instances", instances), ("by_id", by_id), ("copies", copies)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def n_markers(self) -> int:
        return int(self.ids.size)

    @property
    def n_landmarks(self) -> int:
        return CORNERS_PER_MARKER * self.n_markers

    @property
    def repeated(self) -> np.ndarray:
        """(M,) bool: the marker's id is printed more than once on the suit."""
        return self.copies[self.ids] > 1

    def copies_of(self, marker_id: np.ndarray) -> np.ndarray:
        """marker_id: (R,) int decoded ids -> (R,) int how many suit markers carry each (0 = not on the suit)."""
        marker_id = np.asarray(marker_id, dtype=np.int64)
        inside = (marker_id >= 0) & (marker_id < self.copies.size)
        return np.where(inside, self.copies[np.clip(marker_id, 0, self.copies.size - 1)], 0)


# --- options and results --------------------------------------------------------------------------


@dataclass(frozen=True)
class TriangulationSettings:
    """How `triangulate_frames` reconstructs points.

    undistort: remove lens distortion before the DLT and refine through the distortion model (False:
    treat the pixels as undistorted, a pinhole camera, as Pose2Sim does); gate_px: reprojection gate of
    the robust view rejection (inf turns rejection off); min_views >= 2; refine_iterations >= 0
    (0 = the robust DLT only); weighted: each view's DLT rows are multiplied by its corner quality
    (unknown quality counts as 1); min_score: views whose known quality is below it are not used (None:
    no threshold); reference: (L, 3) bind-pose landmark positions used to tell the copies of a repeated
    id apart (None: such detections are not used); reference_neighbours: markers of the reference per
    rigid fit; max_prior_distance_m: see DEFAULT_MAX_PRIOR_DISTANCE_M; whole_markers: the four
    corners of a detection are right or wrong together (ArUco markers: see `marker_view_sets`); False
    for rows that group unrelated points (imported OpenPose keypoints).
    """

    undistort: bool = True
    gate_px: float = DEFAULT_GATE_PX
    min_views: int = DEFAULT_MIN_VIEWS
    refine_iterations: int = DEFAULT_REFINE_ITERATIONS
    weighted: bool = False
    min_score: float | None = None
    reference: np.ndarray | None = None
    reference_neighbours: int = DEFAULT_REFERENCE_NEIGHBOURS
    max_prior_distance_m: float = DEFAULT_MAX_PRIOR_DISTANCE_M
    whole_markers: bool = True


@dataclass(frozen=True)
class DetectionRows:
    """Detections of some frames, one row per detected marker.

    camera: (R,) int camera index; frame: (R,) int frame index; marker: (R,) int suit marker
    (MARKER_NOT_ON_SUIT = -1: the id is on no marker of the suit; MARKER_REPEATED = -2: the id is
    printed on several markers, which one is for triangulation to find); marker_id: (R,) int decoded
    id; corners: (R, 4, 2) distorted pixels (NaN = corner not found); quality: (R, 4) in [0, 1],
    NaN = unknown. (The columns of a detections store.)
    """

    camera: np.ndarray
    frame: np.ndarray
    marker: np.ndarray
    marker_id: np.ndarray
    corners: np.ndarray
    quality: np.ndarray

    def __post_init__(self):
        n = np.shape(self.camera)[0] if np.ndim(self.camera) else -1
        shapes = {"camera": (n,), "frame": (n,), "marker": (n,), "marker_id": (n,), "corners": (n, 4, 2),
                  "quality": (n, 4)}
        for name, shape in shapes.items():
            value = np.asarray(getattr(self, name))
            if value.shape != shape:
                raise ValueError(f"{name} must be {shape}, got {value.shape}")
            object.__setattr__(self, name, value.astype(np.float64 if name in ("corners", "quality") else np.int64))

    def take(self, rows: np.ndarray) -> "DetectionRows":
        return DetectionRows(self.camera[rows], self.frame[rows], self.marker[rows], self.marker_id[rows],
                             self.corners[rows], self.quality[rows])


@dataclass(frozen=True)
class FrameTracks:
    """Tracks of F frames: points (F, L, 3) metres (NaN = not reconstructed); reproj_error (F, L) RMS
    pixels over the used views (NaN where missing); n_views (F, L) int cameras used (0 where missing);
    counts: what happened to the detections (see `triangulate_frames`)."""

    points: np.ndarray
    reproj_error: np.ndarray
    n_views: np.ndarray
    counts: dict


COUNT_NAMES = (
    "detections",            # rows given
    "not_on_suit",           # decoded id printed nowhere on the suit (a misread): not used
    "ambiguous",             # rows of a (frame, id) needing instance resolution (repeated id, or one
                             # camera reporting the same id twice)
    "unresolved",            # ambiguous rows assigned to no marker (inconsistent, or no reference shape)
    "repeated_without_reference",  # rows of repeated ids skipped: no reference shape (or no suit) given
    "one_view_set_per_marker",     # marker-frames redone with one set of cameras for all corners
    "suit_mismatch",               # rows marked as a repeated id whose id the suit prints at most once
)


# --- the whole chunk ------------------------------------------------------------------------------


def triangulate_frames(rows: DetectionRows, rig: CameraRig, n_landmarks: int, first_frame: int, n_frames: int,
                       settings: TriangulationSettings = TriangulationSettings(),
                       suit: SuitMarkers | None = None) -> FrameTracks:
    """Reconstruct every landmark of frames [first_frame, first_frame + n_frames) (Eq. 1).

    rows: the detections of those frames (camera indices into `rig`); rig: the calibration;
    n_landmarks: L (landmark 4 m + c is corner c of marker m; corners past L are ignored);
    settings: see TriangulationSettings; suit: the suit's markers, needed for rows of repeated ids
    -> FrameTracks.

    1. A row of a suit marker (marker >= 0) that is the only row of that marker in its camera and
       frame is that marker.
    2. The rows of a marker that one camera reports twice in one frame (a misread of another marker
       decoding to this id in the same image) are resolved by `resolve_instances` with one copy: the
       detection that agrees with the other cameras wins, the others are dropped.
    3. Those markers' corners are triangulated (`triangulate_points`), and the markers whose corners
       ended up made from different cameras are redone with one camera set (`marker_view_sets`).
    4. The rows of repeated ids (marker = MARKER_REPEATED) are resolved by `resolve_instances` with
       priors from `instance_priors` (the reference shape fitted to step 3's markers of the same
       frame), then triangulated. Without a reference shape or a suit they are skipped (counted in
       counts["repeated_without_reference"]): nothing else tells the copies apart.
    Misread ids that land on another marker's id in a camera that does not see that marker are left
    to the robust triangulation, which rejects views inconsistent with the others (gate_px).
    """
    points = np.full((n_frames * n_landmarks, 3), np.nan)
    rms = np.full(n_frames * n_landmarks, np.nan)
    n_views = np.zeros(n_frames * n_landmarks, dtype=np.int64)
    counts = dict.fromkeys(COUNT_NAMES, 0)
    counts["detections"] = int(rows.camera.size)
    local_frame = rows.frame - first_frame
    if rows.camera.size and (local_frame.min() < 0 or local_frame.max() >= n_frames):
        raise ValueError(f"rows hold frames outside [{first_frame}, {first_frame + n_frames})")

    counts["not_on_suit"] = int(np.count_nonzero(rows.marker == MARKER_NOT_ON_SUIT))
    known = rows.marker >= 0
    reported_twice = np.zeros(rows.camera.size, dtype=bool)
    reported_twice[known] = _reported_twice(local_frame[known], rows.camera[known], rows.marker[known])
    repeated = rows.marker == MARKER_REPEATED
    counts["ambiguous"] = int(np.count_nonzero(reported_twice | repeated))

    def reconstruct(subset: np.ndarray, marker: np.ndarray) -> None:
        """Triangulate the corners of rows `subset`, row j being suit marker marker[j]; then redo the
        markers whose corners disagree on which detections are right (`marker_view_sets`)."""
        if subset.size == 0:
            return
        camera, key, pixels, quality = corner_views(rows.take(subset), marker, first_frame, n_landmarks)
        done, p, e, v, used = triangulate_points(camera, key, pixels, quality, rig, settings)
        points[done], rms[done], n_views[done] = p, e, v
        if not settings.whole_markers:
            return
        redo, keep = marker_view_sets(camera, key, pixels, used, rig, settings, n_landmarks)
        if redo.size == 0:
            return
        counts["one_view_set_per_marker"] += int(redo.size)
        frame, marker_index = np.divmod(redo, n_landmarks // CORNERS_PER_MARKER + 1)
        corners = (frame * n_landmarks + CORNERS_PER_MARKER * marker_index)[:, None] + np.arange(CORNERS_PER_MARKER)
        corners = corners[CORNERS_PER_MARKER * marker_index[:, None] + np.arange(CORNERS_PER_MARKER) < n_landmarks]
        points[corners], rms[corners], n_views[corners] = np.nan, np.nan, 0
        again = np.isin(key, corners) & keep
        done, p, e, v, _ = triangulate_points(camera[again], key[again], pixels[again], quality[again], rig, settings)
        points[done], rms[done], n_views[done] = p, e, v

    # 1.-3. rows of one marker each
    single = np.flatnonzero(known)
    marker = rows.marker[single].copy()
    clashing = np.flatnonzero(reported_twice[single])
    if clashing.size:
        instance = resolve_instances(rows.take(single[clashing]), rig, np.ones(clashing.size, dtype=np.int64),
                                     np.full((clashing.size, 1, 3), np.nan), settings)
        marker[clashing] = np.where(instance == 0, marker[clashing], -1)
    counts["unresolved"] += int(np.count_nonzero(marker < 0))
    reconstruct(single[marker >= 0], marker[marker >= 0])

    # 4. rows of ids printed several times
    multiple = np.flatnonzero(repeated)
    if multiple.size and (settings.reference is None or suit is None):
        counts["repeated_without_reference"] = int(multiple.size)
        counts["unresolved"] += int(multiple.size)
    elif multiple.size:
        copies = suit.copies_of(rows.marker_id[multiple])
        counts["suit_mismatch"] = int(np.count_nonzero(copies < 2))
        counts["unresolved"] += counts["suit_mismatch"]
        multiple, copies = multiple[copies >= 2], copies[copies >= 2]
        subset = rows.take(multiple)
        candidates = suit.by_id[subset.marker_id]  # (R', I)
        priors = instance_priors(settings.reference, points.reshape(n_frames, n_landmarks, 3),
                                 subset.frame - first_frame, candidates, suit, settings.reference_neighbours)
        instance = resolve_instances(subset, rig, copies, priors, settings)
        marker = np.where(instance >= 0, np.take_along_axis(candidates, np.maximum(instance, 0)[:, None], 1)[:, 0], -1)
        counts["unresolved"] += int(np.count_nonzero(marker < 0))
        reconstruct(multiple[marker >= 0], marker[marker >= 0])

    shape = (n_frames, n_landmarks)
    return FrameTracks(points.reshape(shape + (3,)), rms.reshape(shape), n_views.reshape(shape), counts)


def _reported_twice(frame: np.ndarray, camera: np.ndarray, marker: np.ndarray) -> np.ndarray:
    """(R,) bool: another row has the same (frame, camera, marker)."""
    if frame.size == 0:
        return np.zeros(0, dtype=bool)
    n_cameras, n_markers = int(camera.max()) + 1, int(marker.max()) + 1
    key = (frame * n_cameras + camera) * n_markers + marker
    _, inverse, count = np.unique(key, return_inverse=True, return_counts=True)
    return count[inverse.ravel()] > 1


# The peak memory of a process triangulating one time chunk (reading its rows included), an affine function
# of the chunk's detections: measured on a paper-size shot (120 cameras, 2,310 markers, ~21,500 detections a
# frame: benchmarks/results/synth_paper.md), 0.67 GB at 25 frames and 1.19-1.28 GB at 64; rounded up.
CHUNK_MEMORY_FIXED_BYTES = 500e6
CHUNK_MEMORY_BYTES_PER_ROW = 650.0


def chunk_memory_bytes(n_rows: int) -> float:
    """Estimated peak memory (bytes) of `triangulate_frames` on a chunk of n_rows detections, with the process
    that reads them (see CHUNK_MEMORY_FIXED_BYTES): what a worker count must leave room for."""
    return CHUNK_MEMORY_FIXED_BYTES + CHUNK_MEMORY_BYTES_PER_ROW * max(0, int(n_rows))


# --- rows -> per-point views -> triangulation ----------------------------------------------------


def corner_views(rows: DetectionRows, marker: np.ndarray, first_frame: int, n_landmarks: int):
    """The corner observations of rows whose marker is known.

    rows: R detections; marker: (R,) int suit marker of each -> (camera (V,), key (V,), pixels (V, 2),
    quality (V,)) for every found corner of a landmark < L: key = (frame - first_frame) * L + 4 * marker
    + corner indexes the chunk's flattened (F, L) points.
    """
    landmark = (CORNERS_PER_MARKER * marker)[:, None] + np.arange(CORNERS_PER_MARKER)
    key = (rows.frame - first_frame)[:, None] * n_landmarks + landmark
    camera = np.broadcast_to(rows.camera[:, None], key.shape)
    found = np.all(np.isfinite(rows.corners), axis=-1) & (landmark < n_landmarks)
    return camera[found], key[found], rows.corners[found], rows.quality[found]


def triangulate_points(camera: np.ndarray, key: np.ndarray, pixels: np.ndarray, quality: np.ndarray, rig: CameraRig,
                       settings: TriangulationSettings):
    """Triangulate points given as a list of views.

    camera: (V,) int; key: (V,) int point of each view; pixels: (V, 2) distorted pixels; quality: (V,)
    (NaN = unknown) -> (keys (N,), points (N, 3), rms_error (N,), n_views (N,), used (V,) int8) for the
    N points reconstructed (the others are missing); used: 1 for the views each point was made from,
    0 for views the triangulation rejected, -1 for views never offered to it (see below).
    Views below settings.min_score are dropped; a camera that reports the same point twice loses both
    views (it cannot say which is right); points with fewer than min_views views left are missing. The
    rest go to `triangulate_view_lists` in blocks of 2^21 // C points (see _VIEW_SLOTS_PER_BLOCK).
    """
    n_cameras = len(rig)
    view = np.arange(camera.size)
    usable = np.ones(camera.size, dtype=bool)
    if settings.min_score is not None:
        usable &= ~(quality < settings.min_score)  # unknown (NaN) quality passes
    keys, point = np.unique(key[usable], return_inverse=True)
    view, point = view[usable], point.ravel()
    _, pair_index, pair_count = np.unique(point * n_cameras + camera[view], return_inverse=True, return_counts=True)
    once = pair_count[pair_index.ravel()] == 1
    view, point = view[once], point[once]
    enough = np.bincount(point, minlength=keys.size) >= settings.min_views
    keep = enough[point]
    view, point, keys = view[keep], (np.cumsum(enough) - 1)[point[keep]], keys[enough]
    weight = np.where(np.isfinite(quality[view]), quality[view], 1.0) if settings.weighted else None

    K, R, t = rig.K, rig.R, rig.t
    dist = rig.dist if settings.undistort else np.zeros_like(rig.dist)
    n_points = keys.size
    points = np.full((n_points, 3), np.nan)
    rms = np.full(n_points, np.nan)
    n_views = np.zeros(n_points, dtype=np.int64)
    used = np.full(camera.size, -1, dtype=np.int8)
    block = max(1, _VIEW_SLOTS_PER_BLOCK // n_cameras)
    order = np.argsort(point, kind="stable")
    bounds = np.searchsorted(point[order], np.arange(0, n_points + block, block))
    for b, start in enumerate(range(0, n_points, block)):
        stop = min(n_points, start + block)
        views = order[bounds[b]:bounds[b + 1]]
        result = triangulate_view_lists(pixels[view[views]], point[views] - start, camera[view[views]], stop - start,
                                        K, dist, R, t, None if weight is None else weight[views],
                                        gate_px=settings.gate_px, min_views=settings.min_views,
                                        refine_iterations=settings.refine_iterations)
        points[start:stop], rms[start:stop], n_views[start:stop] = result.points, result.rms_error, result.n_views
        used[view[views]] = result.used
    found = np.all(np.isfinite(points), axis=1)
    return keys[found], points[found], rms[found], n_views[found], used


def marker_view_sets(camera: np.ndarray, key: np.ndarray, pixels: np.ndarray, used: np.ndarray, rig: CameraRig,
                     settings: TriangulationSettings, n_landmarks: int) -> tuple[np.ndarray, np.ndarray]:
    """One view set per marker: a detection is right or wrong as a whole.

    camera, key, pixels: the corner views (as `corner_views` gives them, key = frame * L + landmark);
    used: (V,) int8 as `triangulate_points` returns it -> (markers (Q,) int frame * (L // 4 + 1) +
    marker of the markers to redo, keep (V,) bool the views to redo them with).

    A misread id puts all four corners of a detection where another marker is. With three views of
    which one is such a detection, two pairs can agree within the gate: the right one, and (by chance,
    the wrong corner lying near an epipolar line of a right view) the wrong detection with a right
    view, whose two-view residual can even be smaller. Deciding corner by corner then takes the wrong
    pair at some corners. Deciding for the marker as a whole almost never does, because the wrong
    detection would have to agree at every corner. So wherever the corners of a marker were made
    from different cameras (a detection used at some of its corners, not at others), each corner's
    camera set is a candidate for all four corners: every corner is triangulated (DLT) from the
    candidate's cameras, and the candidate with the smallest truncated squared reprojection error
    over every view of the marker, sum min(e^2, gate^2) (MSAC), wins; its cameras' views are kept.
    """
    n_cameras = len(rig)
    per_marker = n_landmarks // CORNERS_PER_MARKER + 1
    frame, landmark = np.divmod(key, n_landmarks)
    marker_key = frame * per_marker + landmark // CORNERS_PER_MARKER
    corner = landmark % CORNERS_PER_MARKER
    # a detection (marker, camera) is mixed when used at some of its corners and rejected at others
    # (views never offered, below --min-score for instance, do not count)
    detection = marker_key * n_cameras + camera
    offered = np.isin(key, np.unique(key[used == 1])) & (used >= 0)  # views of reconstructed points
    detections, detection_index = np.unique(detection, return_inverse=True)
    used_count = np.bincount(detection_index, weights=offered & (used == 1), minlength=detections.size)
    counted = np.bincount(detection_index, weights=offered, minlength=detections.size)
    mixed = (used_count > 0) & (used_count < counted)
    markers = np.unique(detections[mixed] // n_cameras)
    keep = np.ones(key.size, dtype=bool)
    if markers.size == 0:
        return markers, keep
    # dense per-marker tables: views (Q, 4 corners, C) and the camera sets used at each corner
    in_marker = np.isin(marker_key, markers)
    q = np.searchsorted(markers, marker_key[in_marker])
    K, R, t = rig.K, rig.R, rig.t
    dist = rig.dist if settings.undistort else np.zeros_like(rig.dist)
    view_camera = camera[in_marker]
    undistorted = camera_model.undistort_points(pixels[in_marker][:, None, :], K[view_camera], dist[view_camera],
                                                output="pixels")[:, 0]
    n_markers = markers.size
    table = np.full((n_markers, CORNERS_PER_MARKER, n_cameras, 2), np.nan)
    table[q, corner[in_marker], view_camera] = undistorted
    seen = np.all(np.isfinite(table), axis=-1)  # (Q, 4, C)
    candidate = np.zeros((n_markers, CORNERS_PER_MARKER, n_cameras), dtype=bool)  # (Q, corner j, C)
    candidate[q, corner[in_marker], view_camera] = used[in_marker] == 1
    # every corner c from every candidate j: (Q, j, c) problems of C views
    weights = candidate[:, :, None, :] & seen[:, None, :, :]  # (Q, j, c, C)
    problem_pixels = np.broadcast_to(table[:, None], weights.shape + (2,))
    flat_pixels = problem_pixels.reshape(-1, n_cameras, 2).transpose(1, 0, 2)
    flat_weights = weights.reshape(-1, n_cameras).T.astype(np.float64)
    projections = camera_model.projection_matrices(K, R, t)
    points = triangulate_dlt(projections, np.where(flat_weights[..., None] > 0, flat_pixels, np.nan),
                             min_views=settings.min_views)
    errors = reprojection_errors(projections, points, flat_pixels).T.reshape(weights.shape)  # (Q, j, c, C)
    truncated = np.minimum(np.nan_to_num(errors, nan=np.inf), settings.gate_px) ** 2
    score = np.sum(np.where(seen[:, None], truncated, 0.0), axis=(2, 3))  # (Q, j)
    score[np.count_nonzero(candidate, axis=2) < settings.min_views] = np.inf
    best = candidate[np.arange(n_markers), np.argmin(score, axis=1)]  # (Q, C)
    keep[in_marker] = best[q, view_camera]
    return markers, keep


# --- detections of ambiguous ids -> instances ------------------------------------------------------


def resolve_instances(rows: DetectionRows, rig: CameraRig, copies: np.ndarray, priors: np.ndarray,
                      settings: TriangulationSettings) -> np.ndarray:
    """Which copy of its id each detection is, by multi-view consistency and priors.

    rows: R detections whose markers need resolving, grouped by (frame, marker_id); copies: (R,) int
    how many suit markers carry the row's id; priors: (R, I, 3) expected position (m) of each copy of
    the row's id in the row's frame (NaN = unknown; the same for all rows of one (frame, id))
    -> (R,) int instance rank of each row
    (index into SuitMarkers.by_id[id]), -1 = assigned to no copy.

    The detections of one (frame, id) form a group; `assign_instances` splits each group into
    geometric clusters (view pairs triangulated from the four-corner centres, scored by how many
    views agree within gate_px, at most one detection per camera) and matches the clusters to the
    copies by distance to the priors. A copy of an id printed once needs no prior (it is identified by
    elimination); for repeated ids a cluster far (> max_prior_distance_m) from every prior, or with
    no known prior, is not identified and its detections get -1. Frames are resolved one at a time,
    each with its own random seed (the frame index), so the result of a frame does not depend on
    which other frames are resolved with it.
    """
    instance = np.full(rows.camera.size, -1, dtype=np.int64)
    if rows.camera.size == 0:
        return instance
    K, R, t = rig.K, rig.R, rig.t
    dist = rig.dist if settings.undistort else np.zeros_like(rig.dist)
    projections = camera_model.projection_matrices(K, R, t)
    frames, frame_of_row = np.unique(rows.frame, return_inverse=True)
    order = np.argsort(frame_of_row.ravel(), kind="stable")
    bounds = np.searchsorted(frame_of_row.ravel()[order], np.arange(frames.size + 1))
    for f, frame in enumerate(frames):
        in_frame = order[bounds[f]:bounds[f + 1]]
        # undistorted a frame at a time: the Newton iterations' temporaries of a whole paper-size chunk
        # (64 frames, 4.7 M corners) are ~1.5 GB
        corner_camera = np.repeat(rows.camera[in_frame], CORNERS_PER_MARKER)
        undistorted = camera_model.undistort_points(rows.corners[in_frame].reshape(-1, 1, 2), K[corner_camera],
                                                    dist[corner_camera], output="pixels")
        # NaN when a corner is missing: such a detection joins no cluster
        centre = undistorted.reshape(-1, CORNERS_PER_MARKER, 2).mean(axis=1)
        ids, group = np.unique(rows.marker_id[in_frame], return_inverse=True)
        group = group.ravel()
        first_row = in_frame[np.unique(group, return_index=True)[1]]
        result = assign_instances(projections, centre, rows.camera[in_frame], group,
                                  priors[first_row], gate_px=settings.gate_px, min_views=settings.min_views,
                                  max_prior_distance=settings.max_prior_distance_m,
                                  instance_count=copies[first_row], seed=int(frame))
        instance[in_frame] = result.instance
    return instance


def reference_neighbours(reference: np.ndarray, suit: SuitMarkers, k: int = DEFAULT_REFERENCE_NEIGHBOURS) -> np.ndarray:
    """The markers of the reference shape nearest to each marker, among those whose id is printed once.

    reference: (L, 3) bind-pose landmarks (NaN = not bound); suit; k >= 1 -> (M, k) int marker indices
    (-1 where fewer than k such markers exist). A marker is never its own neighbour.
    """
    from scipy.spatial import cKDTree

    centroids = marker_centroids(reference)
    n_markers = centroids.shape[0]
    result = np.full((n_markers, k), -1, dtype=np.int64)
    eligible = np.flatnonzero(~suit.repeated & np.all(np.isfinite(centroids), axis=1))
    located = np.flatnonzero(np.all(np.isfinite(centroids), axis=1))
    if eligible.size == 0 or located.size == 0:
        return result
    n_query = min(k + 1, eligible.size)
    _, nearest = cKDTree(centroids[eligible]).query(centroids[located], k=n_query)
    nearest = eligible[np.asarray(nearest).reshape(located.size, n_query)]
    others = nearest != located[:, None]
    others &= np.cumsum(others, axis=1) <= k
    for row, marker in enumerate(located):
        chosen = nearest[row][others[row]]
        result[marker, :chosen.size] = chosen
    return result


def marker_centroids(landmarks: np.ndarray) -> np.ndarray:
    """landmarks: (..., L, 3) -> (..., M, 3) mean of each marker's four corners (NaN if any is missing)."""
    landmarks = np.asarray(landmarks, dtype=np.float64)
    shape = landmarks.shape[:-2] + (landmarks.shape[-2] // CORNERS_PER_MARKER, CORNERS_PER_MARKER, 3)
    return landmarks.reshape(shape).mean(axis=-2)


def instance_priors(reference: np.ndarray, current: np.ndarray, frame: np.ndarray, candidates: np.ndarray,
                    suit: SuitMarkers, k: int = DEFAULT_REFERENCE_NEIGHBOURS,
                    neighbours: np.ndarray | None = None) -> np.ndarray:
    """Predicted positions of the copies of repeated ids from the reference shape (the bind pose).

    reference: (L, 3) bind-pose landmarks; current: (F, L, 3) landmarks reconstructed so far in the
    chunk (markers of ids printed once); frame: (R,) int chunk frame of each query; candidates: (R, I)
    int suit markers (copies) to predict, -1 = none; k: reference neighbours per fit; neighbours:
    `reference_neighbours(reference, suit, k)` when already computed -> (R, I, 3) predicted centroids
    (NaN where they cannot be predicted).

    For copy m in frame f: the corners of m's k nearest markers of the reference with unique ids are
    the source points, their reconstruction in frame f the targets; the least-squares rigid motion
    (Kabsch: rotation by SVD of the cross-covariance, with the reflection fixed) of the source onto the
    targets found, over the corners present in both (at least 3), carries m's reference centroid into
    frame f. Skin moves almost rigidly over a few centimetres, so this lands within millimetres to a
    few centimetres of the copy, far nearer than the other copies of its id.
    Every row of one (frame, id) asks for the same copies (a paper-size chunk has ~10 rows per
    (frame, id) and 3 copies each), so each distinct (frame, copy) is fitted once and shared: the
    fits' temporaries are (distinct queries, 4 k, 3), not (R x I, 4 k, 3) (2 GB a 64-frame chunk).
    """
    if neighbours is None:
        neighbours = reference_neighbours(reference, suit, k)
    reference = np.asarray(reference, dtype=np.float64)
    n_rows, n_instances = candidates.shape
    result = np.full((n_rows, n_instances, 3), np.nan)
    query_row, query_instance = np.nonzero(candidates >= 0)
    if query_row.size == 0:
        return result
    n_markers = neighbours.shape[0]
    query_key = np.asarray(frame, dtype=np.int64)[query_row] * n_markers + candidates[query_row, query_instance]
    distinct, of_query = np.unique(query_key, return_inverse=True)
    predicted = np.empty((distinct.size, 3))
    for start in range(0, distinct.size, _PRIOR_FITS_PER_BLOCK):
        block = distinct[start:start + _PRIOR_FITS_PER_BLOCK]
        predicted[start:start + block.size] = _rigid_predictions(reference, current, block // n_markers,
                                                                 block % n_markers, neighbours)
    result[query_row, query_instance] = predicted[of_query.ravel()]
    return result


def _rigid_predictions(reference: np.ndarray, current: np.ndarray, query_frame: np.ndarray,
                       target_marker: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """reference (L, 3); current (F, L, 3); query_frame, target_marker: (Q,) int; neighbours (M, k) ->
    (Q, 3) the reference centroid of each target marker carried into its frame by the rigid fit of its
    neighbours (see `instance_priors`), NaN where fewer than 3 corners are in both."""
    # landmarks of the neighbours: (Q, k * 4)
    neighbour = neighbours[target_marker]  # (Q, k)
    landmark = (CORNERS_PER_MARKER * np.maximum(neighbour, 0))[:, :, None] + np.arange(CORNERS_PER_MARKER)
    landmark = landmark.reshape(neighbour.shape[0], -1)
    exists = np.repeat(neighbour >= 0, CORNERS_PER_MARKER, axis=1)
    source = reference[landmark]  # (Q, n, 3)
    target = current[query_frame[:, None], landmark]
    weight = (exists & np.all(np.isfinite(source), axis=2) & np.all(np.isfinite(target), axis=2)).astype(np.float64)
    source = np.where(weight[..., None] > 0, source, 0.0)
    target = np.where(weight[..., None] > 0, target, 0.0)
    total = weight.sum(axis=1)
    enough = total >= 3
    with np.errstate(invalid="ignore", divide="ignore"):
        source_mean = np.einsum("qn,qni->qi", weight, source) / total[:, None]
        target_mean = np.einsum("qn,qni->qi", weight, target) / total[:, None]
    source_centred = np.where(weight[..., None] > 0, source - source_mean[:, None], 0.0)
    target_centred = np.where(weight[..., None] > 0, target - target_mean[:, None], 0.0)
    covariance = np.einsum("qni,qnj->qij", source_centred, target_centred)  # (Q, 3, 3)
    covariance[~enough] = np.eye(3)
    U, _, Vt = np.linalg.svd(covariance)
    reflection = np.sign(np.linalg.det(np.matmul(np.swapaxes(Vt, 1, 2), np.swapaxes(U, 1, 2))))
    D = np.broadcast_to(np.eye(3), U.shape).copy()
    D[:, 2, 2] = np.where(reflection == 0, 1.0, reflection)
    rotation = np.swapaxes(Vt, 1, 2) @ D @ np.swapaxes(U, 1, 2)  # target = rotation (source - mean) + mean
    centroid = marker_centroids(reference)[target_marker]
    predicted = np.einsum("qij,qj->qi", rotation, centroid - source_mean) + target_mean
    predicted[~enough | ~np.all(np.isfinite(predicted), axis=1)] = np.nan
    return predicted


# --- 3D refinement of tracks (supplementary, "Marker Refinement") ---------------------------------

CHANGED_GAP_FILLED = 1
CHANGED_MEDIAN = 2
CHANGED_CONSENSUS = 4
# tau_out of the motion consensus filter. At 25 Hz (the paper's rate) a marker moves with its
# neighbourhood: the K = 8 nearest markers lie within ~5-8 cm on the same patch of skin, so their
# frame-to-frame displacements differ from the marker's by the patch's rotation (|w| r / fps: 5 rad/s
# x 6 cm / 25 Hz = 1.2 cm for a fast curl) plus triangulation noise (~1 mm). A wrong reconstruction
# (a wrong id or copy, two mixed-up corners) jumps by at least a marker's size, 3-4 cm, and usually
# tens of centimetres. 2 cm sits between the two.
DEFAULT_OUTLIER_THRESHOLD_M = 0.02
DEFAULT_NEIGHBOURS = 8
DEFAULT_MEDIAN_WINDOW = 5


class SettingError(ValueError):
    """A parameter of the refinement out of its range: `name` (the FilterSettings field), `rule`, `value`."""

    def __init__(self, name: str, rule: str, value):
        super().__init__(f"{name} {rule}, got {value}")
        self.name, self.rule, self.value = name, rule, value


@dataclass(frozen=True)
class FilterSettings:
    """Which refinement steps `refine_tracks` runs, and their parameters, checked here once (SettingError).

    consensus: the local motion consensus filter (threshold_m = tau_out in metres, neighbours = K);
    gap_fill: 3D linear interpolation of gaps of at most max_gap frames (the paper's tau_max); median:
    temporal median of an odd `window` of frames.
    """

    consensus: bool = True
    outlier_threshold_m: float = DEFAULT_OUTLIER_THRESHOLD_M
    neighbours: int = DEFAULT_NEIGHBOURS
    gap_fill: bool = True
    max_gap: int = PAPER_MAX_GAP
    median: bool = True
    window: int = DEFAULT_MEDIAN_WINDOW

    def __post_init__(self):
        if self.window < 1 or self.window % 2 == 0:
            raise SettingError("window", "must be an odd number of frames >= 1 (the median is centred)", self.window)
        try:
            check_max_gap(self.max_gap)
        except ValueError:
            raise SettingError("max_gap", "must be >= 0 frames", self.max_gap) from None
        if self.neighbours < 1:
            raise SettingError("neighbours", "must be >= 1", self.neighbours)
        if not self.outlier_threshold_m > 0 or math.isinf(self.outlier_threshold_m):
            raise SettingError("outlier_threshold_m", "must be a positive number of metres", self.outlier_threshold_m)


def refine_tracks_halo(settings: FilterSettings) -> tuple[int, int]:
    """Frames of context (before, after) a time chunk needs for `refine_tracks` to equal the whole-array
    result: the steps run one after the other, so their halos add up.

    Consensus is right from the block's second frame on (it compares each frame with the one before);
    gap filling at frame t reads the frames within max_gap of t, and the median those within
    (window - 1) / 2, of the previous step's output.
    """
    from soma_cli.capture.filters import MOTION_CONSENSUS_HALO, temporal_median_halo
    from soma_cli.capture.gaps import fill_gaps_halo

    before = after = 0
    if settings.consensus:
        before += MOTION_CONSENSUS_HALO[0]
        after += MOTION_CONSENSUS_HALO[1]
    if settings.gap_fill:
        before += fill_gaps_halo(settings.max_gap)
        after += fill_gaps_halo(settings.max_gap)
    if settings.median:
        before += temporal_median_halo(settings.window)
        after += temporal_median_halo(settings.window)
    return before, after


def refine_tracks(points: np.ndarray, settings: FilterSettings = FilterSettings(),
                  marker_of_landmark: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The paper's marker refinement: motion consensus, then 3D gap filling, then the temporal median.

    points: (T, L, 3) metres, NaN = missing; settings; marker_of_landmark: (L,) int (None: landmark k
    is a corner of marker k // 4) -> (points (T, L, 3) float64, changed (T, L) uint8 bit mask:
    CHANGED_CONSENSUS (4) removed as an outlier, CHANGED_GAP_FILLED (1) interpolated, CHANGED_MEDIAN (2)
    moved by the median).

    The order. The supplementary lists interpolation, smoothing and consensus without fixing an
    order; this one lets each step work on clean input:
    1. `filters.motion_consensus_filter` first, on the triangulated points themselves: an outlier is
       then one clean jump against its neighbours. Removing it leaves a hole that the next step can
       close, and keeps it out of the interpolation's end points and the median's windows. (The filter
       also removes the frame after a one-frame spike, whose jump back disagrees too; that frame was
       right and is restored by step 2 when the hole is short.)
    2. `gaps.fill_gaps_linear` (paper's 3D interpolation, gaps <= max_gap frames) closes dropouts and
       the holes of step 1.
    3. `filters.temporal_median` smooths what is left; it runs last so that interpolated frames are
       smoothed like the others and no outlier sits in a window.
    A changed bit is set where the step changed the point: 4 where a valid point was removed, 1 where
    a missing one was filled, 2 where the median moved a point (any coordinate differs).
    """
    from soma_cli.capture.filters import motion_consensus_filter, temporal_median
    from soma_cli.capture.gaps import fill_gaps_linear

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"points must be (T, L, 3), got {points.shape}")
    valid = np.all(np.isfinite(points), axis=2)
    points = np.where(valid[..., None], points, np.nan)
    changed = np.zeros(valid.shape, dtype=np.uint8)
    if settings.consensus:
        points, _ = motion_consensus_filter(points, settings.outlier_threshold_m, marker_of_landmark,
                                            settings.neighbours)
        changed[valid & ~np.all(np.isfinite(points), axis=2)] |= CHANGED_CONSENSUS
    if settings.gap_fill:
        points, filled = fill_gaps_linear(points, settings.max_gap)
        changed[filled] |= CHANGED_GAP_FILLED
    if settings.median:
        smoothed = temporal_median(points, settings.window)
        changed[np.any(smoothed != points, axis=2) & np.all(np.isfinite(points), axis=2)] |= CHANGED_MEDIAN
        points = smoothed
    return points, changed
