"""2D ArUco marker detection for camera frames (paper Sec. 3.3; supp. "2D and 3D Linear Interpolation").

Per frame, `MarkerDetector.detect` finds the markers, decodes their ids and returns four sub-pixel
corners per marker with a quality per corner; `fill_marker_gaps` then fills short dropouts of each
marker in one camera's stream, as the paper does after 2D detection. Arrays in, arrays out: reading
videos and writing stores is the job of `soma_cli.commands.detect`.

Candidates and ids: OpenCV's detector (cv2.aruco.ArucoDetector) with parameters for small markers
(`detector_parameters`). Measured on renders of DICT_4X4_1000 markers in 1920x1080 frames with
exactly known corners (benchmarks/detect_speed.py and the same renderer; one thread; markers found
of 300, and CPU time per frame including soma's corner refinement, on a busy 2-core machine: the
ratios are what carries over):

    markers            OpenCV defaults   soma, window 13   soma, windows 3,13,23
    30 px, sharp       295, 172 ms       300, 103 ms       300, 199 ms
    20 px, sharp       249               286               298
    16 px, sharp        76               238               283
    25 px, blur 1.5 px 172               148               172 (windows 7,15: 176)

One adaptive-threshold window of 13 px instead of OpenCV's three (3, 13, 23) does most of the saving;
a minMarkerPerimeterRate of 2% of the larger image side (OpenCV: 3%, a 14 px marker in a 1920 px
frame) keeps the small markers seen at an angle. Blurry footage or markers under 20 px are better
served by several windows (`threshold_windows`, e.g. (7, 15) or (3, 13, 23)), at 1.6-2x the time.

Corners: OpenCV's corners come from the contour of the thresholded image, which runs along the dark
side of every edge: on the renders above they lie ~0.8 px inside the marker (RMS error 0.9 px;
CORNER_REFINE_SUBPIX: 0.6 px, CORNER_REFINE_CONTOUR: 0.7 px). `refine_corners` instead finds each
of the four outer edges of the black square to sub-pixel precision from the image gradient across
it, fits a straight line to each and intersects neighbouring lines: RMS error 0.05-0.07 px on sharp
renders of 30-45 px markers, 0.2-0.5 px under heavy blur (see `refine_corners`). A marker's edges
are straight in the image because the marker is flat and its image a homography (lens distortion
bends a 30 px edge by far less than the noise).

Quality (per corner, in [0, 1]): q = 1 / (1 + (e / 0.25 px)^2), with e = sqrt(r_a^2 + r_b^2) and
r_a, r_b the weighted RMS distances of the edge points of the two sides that meet at the corner to
their fitted lines: how straight and sharp the two edges are, which is what the corner's accuracy
depends on (blur, noise, occlusion, a curved or creased print). q = 0.5 at e = 0.25 px. On the
renders, corners with q >= 0.5 have RMS errors of ~0.1 px and those with q < 0.5 of ~0.5 px.
q = 0 marks a corner whose refinement failed (an edge not found, or the refined corner farther from
OpenCV's than one marker cell or 2 px): it is then OpenCV's contour corner, typically 1-2 px off.

Landmarks: marker m of the suit has landmarks 4 m + c, c the corner in OpenCV's order (top-left,
top-right, bottom-right, bottom-left of the marker image).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from soma_cli.capture.gaps import fill_gaps_halo, fill_gaps_linear

DEFAULT_DICTIONARY = "DICT_4X4_1000"
DEFAULT_THRESHOLD_WINDOWS = (13,)
MIN_MARKER_PERIMETER_RATE = 0.02     # of the larger image side: 4 x 10 px sides in a 1920 px frame
MIN_MARKER_DISTANCE_RATE = 0.05      # corner distance (of the perimeter) below which two candidates are one
QUALITY_SCALE_PX = 0.25              # edge-line residual at which a corner's quality is 0.5

# Edge sampling of `refine_corners` (chosen on the renders of benchmarks/detect_speed.py).
EDGE_SAMPLES_ALONG = 12              # points per side, spread over its middle part
EDGE_SPAN_ALONG = (0.15, 0.85)       # fraction of the side: blur rounds the ends of every edge
EDGE_SAMPLES_ACROSS = 9              # intensity samples across the edge at each point
EDGE_REACH_CELLS = 0.9               # half-width of the profile across the edge, in marker cells...
EDGE_REACH_MAX_PX = 4.0              # ...at most this many pixels
MAX_CORNER_SHIFT_CELLS = 1.0         # a refined corner farther than this (or 2 px) from OpenCV's: failed
MAX_CORNER_SHIFT_PX = 2.0

MARKER_NOT_ON_SUIT = -1              # `marker` of a detection whose id the suit does not carry
MARKER_AMBIGUOUS = -2                # `marker` of an id printed several times: triangulation picks the instance


@dataclass(frozen=True)
class DetectorSettings:
    """What the detector needs, picklable so that worker processes can rebuild it.

    dictionary: an OpenCV predefined dictionary name (cv2.aruco.DICT_*) or, with `custom_bits`, a
    label for a custom dictionary; custom_bits: (N, s, s) uint8 0/1 marker bits of a custom
    dictionary (None for a predefined one); threshold_windows: adaptive-threshold window sizes in
    pixels (odd, >= 3); inverted: also find white-on-black markers (detectInvertedMarker).
    """

    dictionary: str = DEFAULT_DICTIONARY
    threshold_windows: tuple[int, ...] = DEFAULT_THRESHOLD_WINDOWS
    inverted: bool = False
    custom_bits: np.ndarray | None = field(default=None, compare=False, repr=False)

    def describe(self) -> dict:
        """The settings as JSON-ready values (stored in the detections store and its fingerprint)."""
        record = {"dictionary": self.dictionary, "threshold_windows": list(self.threshold_windows),
                  "inverted": bool(self.inverted), "min_marker_perimeter_rate": MIN_MARKER_PERIMETER_RATE,
                  "min_marker_distance_rate": MIN_MARKER_DISTANCE_RATE,
                  "corner_refinement": "edge lines (soma)", "quality_scale_px": QUALITY_SCALE_PX}
        if self.custom_bits is not None:
            record["custom_dictionary_sha256"] = _bits_digest(self.custom_bits)
        return record


def _bits_digest(bits: np.ndarray) -> str:
    import hashlib

    bits = np.ascontiguousarray(bits, dtype=np.uint8)
    return hashlib.sha256(np.asarray(bits.shape, dtype=np.int64).tobytes() + bits.tobytes()).hexdigest()


def predefined_dictionary_names() -> list[str]:
    """Names of OpenCV's predefined ArUco dictionaries (both spellings OpenCV has, e.g. 36h11, 36H11)."""
    import cv2

    return sorted(name for name in dir(cv2.aruco) if name.startswith("DICT_"))


def make_dictionary(settings: DetectorSettings):
    """The cv2.aruco.Dictionary of `settings`. Raises ValueError for an unknown predefined name."""
    import cv2

    if settings.custom_bits is not None:
        bits = np.asarray(settings.custom_bits, dtype=np.uint8)
        if bits.ndim != 3 or bits.shape[1] != bits.shape[2] or len(bits) == 0:
            raise ValueError(f"custom_bits must be (N, s, s), got {bits.shape}")
        size = bits.shape[1]
        byte_list = np.concatenate([cv2.aruco.Dictionary.getByteListFromBits(b) for b in bits])
        return cv2.aruco.Dictionary(byte_list, size, 0)
    name = settings.dictionary
    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise ValueError(f"unknown ArUco dictionary {name!r}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def detector_parameters(settings: DetectorSettings):
    """cv2.aruco.DetectorParameters for small markers (see the module docstring for the measurements).

    - adaptiveThreshWinSizeMin..Max = the given windows (default one window of 13 px; several
      windows are min, max and step of an arithmetic series, so give e.g. 7, 15 or 5, 13, 21);
    - minMarkerPerimeterRate = 0.02 (OpenCV: 0.03), markers down to ~10 px sides in a 1920 px frame;
    - minMarkerDistanceRate = 0.05 (OpenCV: 0.125): with OpenCV's value, 1-3 of the 300 benchmark
      markers (those in the first and last rows, next to the image border) are merged away with
      another candidate; at 0.05 all 300 are found in four layouts, none twice;
    - cornerRefinementMethod = CORNER_REFINE_NONE: `refine_corners` does better, and OpenCV's
      refinement would cost time for nothing;
    - perspectiveRemovePixelPerCell = 8 (OpenCV: 4) and maxErroneousBitsInBorderRate = 0.1 (OpenCV:
      0.35): markers of ~20 px have ~3 px cells, which 4 samples per cell misread or miss; a stricter
      black border rejects most of the extra misreads (DICT_4X4_1000 corrects no bit). On the tiny
      synthetic subject's videos (markers of 15-25 px, blur 0.6 px, MJPG) this finds 83% of the markers
      the truth calls easy instead of 76%, at 1.1x the time;
    - detectInvertedMarker = settings.inverted. Everything else is OpenCV's default.
    """
    import cv2

    windows = sorted(int(w) for w in settings.threshold_windows)
    if not windows or windows[0] < 3 or any(w % 2 == 0 for w in windows):
        raise ValueError(f"threshold windows must be odd sizes >= 3 px, got {settings.threshold_windows}")
    steps = {b - a for a, b in zip(windows, windows[1:])}
    if len(steps) > 1:
        raise ValueError(f"threshold windows must be evenly spaced (min, min + step, ...), got {windows}")
    params = cv2.aruco.DetectorParameters()
    params.adaptiveThreshWinSizeMin = windows[0]
    params.adaptiveThreshWinSizeMax = windows[-1]
    params.adaptiveThreshWinSizeStep = steps.pop() if steps else 10
    params.minMarkerPerimeterRate = MIN_MARKER_PERIMETER_RATE
    params.minMarkerDistanceRate = MIN_MARKER_DISTANCE_RATE
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
    params.perspectiveRemovePixelPerCell = 8
    params.maxErroneousBitsInBorderRate = 0.1
    params.detectInvertedMarker = bool(settings.inverted)
    return params


@dataclass
class FrameDetections:
    """The markers found in one image: ids (n,) int32 dictionary ids; corners (n, 4, 2) float32
    pixels (x, y) in OpenCV corner order, distorted image coordinates (pixel centres at integers);
    quality (n, 4) float32 in [0, 1] (module docstring)."""

    ids: np.ndarray
    corners: np.ndarray
    quality: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])


class MarkerDetector:
    """OpenCV's ArUco detector with soma's parameters and corner refinement, built once per process."""

    def __init__(self, settings: DetectorSettings):
        import cv2

        self.settings = settings
        self.dictionary = make_dictionary(settings)
        self.marker_cells = int(self.dictionary.markerSize) + 2  # data bits + the one-cell black border
        self.n_ids = int(self.dictionary.bytesList.shape[0])
        self._detector = cv2.aruco.ArucoDetector(self.dictionary, detector_parameters(settings))

    def detect(self, image: np.ndarray) -> FrameDetections:
        """image: (H, W) grey or (H, W, 3) BGR uint8 -> FrameDetections."""
        import cv2

        image = np.asarray(image)
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        corners, ids, _rejected = self._detector.detectMarkers(gray)
        if ids is None or len(ids) == 0:
            return FrameDetections(np.zeros(0, np.int32), np.zeros((0, 4, 2), np.float32), np.zeros((0, 4), np.float32))
        quads = np.stack([np.asarray(c, dtype=np.float64).reshape(4, 2) for c in corners])
        refined, quality = refine_corners(gray, quads, self.marker_cells)
        return FrameDetections(np.asarray(ids, dtype=np.int32).reshape(-1), refined.astype(np.float32),
                               quality.astype(np.float32))


def refine_corners(gray: np.ndarray, corners: np.ndarray, marker_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel marker corners from straight-line fits to the four outer edges of each black square.

    gray: (H, W) uint8 or float image; corners: (D, 4, 2) approximate corners (OpenCV's, x y, in
    OpenCV order, so side k runs from corner k to corner k+1); marker_cells: cells across a marker
    including its black border (6 for 4x4 dictionaries) -> (refined (D, 4, 2) float64,
    quality (D, 4) float64 in [0, 1]).

    Steps, vectorised over markers and sides:
    1. For each side, EDGE_SAMPLES_ALONG points spread over its middle (15%-85%), and through each a
       profile of EDGE_SAMPLES_ACROSS bilinear samples along the outward normal, reaching
       +-EDGE_REACH_CELLS marker cells across the edge (cells measured across the side: marker area
       / side length / marker_cells), at most EDGE_REACH_MAX_PX. Within one cell the profile crosses
       only the black border's outer edge; the next edge inward (border to a white data bit) has
       the opposite sign and is ignored.
    2. The edge point on each profile: the maximum of the intensity derivative along the normal,
       taken with the marker's polarity (dark inside for printed markers, light for inverted ones,
       from the sign of the summed derivative of each side), located to sub-sample precision by a
       parabola through the peak and its neighbours. Points whose peak lies at the end of the
       profile (the edge is outside it) get weight 0, the others their peak derivative.
    3. A weighted total-least-squares line per side (the eigenvector of the weighted 2x2 scatter
       matrix), refitted once without points farther than 2.5 x the RMS distance (at least 0.2 px).
    4. Corner k = the intersection of the lines of sides k-1 and k. Its quality follows from the two
       lines' RMS residuals (module docstring). A corner fails (quality 0, OpenCV's corner kept) when
       a side has fewer than 4 weighted points, the two lines are within ~11 degrees of parallel, or
       the refined corner moved more than max(1 cell, 2 px).
    """
    import cv2

    corners = np.asarray(corners, dtype=np.float64)
    n_markers = corners.shape[0]
    if corners.ndim != 3 or corners.shape[1:] != (4, 2):
        raise ValueError(f"corners must be (D, 4, 2), got {corners.shape}")
    if n_markers == 0:
        return corners.copy(), np.zeros((0, 4))
    image = np.asarray(gray)
    if image.dtype not in (np.uint8, np.float32):
        image = image.astype(np.float32)
    # 1. geometry of each side: start, direction, outward normal, reach across the edge
    start = corners
    side = np.roll(corners, -1, axis=1) - corners                       # (D, 4, 2) corner k -> k+1
    length = np.maximum(np.linalg.norm(side, axis=-1), 1e-9)            # (D, 4)
    normal = np.stack([side[..., 1], -side[..., 0]], axis=-1) / length[..., None]
    centre = corners.mean(axis=1, keepdims=True)
    outward = np.sign(np.sum((start + 0.5 * side - centre) * normal, axis=-1, keepdims=True))
    normal = normal * np.where(outward == 0, 1.0, outward)
    x, y = corners[..., 0], corners[..., 1]
    area = 0.5 * np.abs(np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1))  # (D,)
    cell = area[:, None] / length / marker_cells                        # (D, 4) cell size across side k
    reach = np.minimum(EDGE_REACH_CELLS * cell, EDGE_REACH_MAX_PX)      # (D, 4) px
    along = np.linspace(*EDGE_SPAN_ALONG, EDGE_SAMPLES_ALONG)           # (S,)
    across = np.linspace(-1.0, 1.0, EDGE_SAMPLES_ACROSS)               # (P,) in units of reach
    base = start[:, :, None, :] + side[:, :, None, :] * along[None, None, :, None]          # (D, 4, S, 2)
    step_across = (normal * reach[..., None]).astype(np.float32)                             # (D, 4, 2)
    across32 = across.astype(np.float32)
    map_x = base[..., 0].astype(np.float32)[..., None] + step_across[:, :, None, None, 0] * across32
    map_y = base[..., 1].astype(np.float32)[..., None] + step_across[:, :, None, None, 1] * across32
    row = EDGE_SAMPLES_ALONG * EDGE_SAMPLES_ACROSS  # one map row per side: remap is ~2x faster on wide maps
    profile = cv2.remap(image, map_x.reshape(-1, row), map_y.reshape(-1, row), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
    profile = profile.reshape(n_markers, 4, EDGE_SAMPLES_ALONG, EDGE_SAMPLES_ACROSS).astype(np.float32)
    # 2. edge points: peak of the polarity-signed derivative (central differences at samples 1..P-2)
    derivative = profile[..., 2:] - profile[..., :-2]                    # (D, 4, S, P-2)
    polarity = np.sign(derivative.sum(axis=(-1, -2), keepdims=True))
    derivative = np.maximum(derivative * polarity, 0.0)
    peak = derivative.argmax(axis=-1)                                     # (D, 4, S)
    n_derivative = EDGE_SAMPLES_ACROSS - 2
    inside = (peak > 0) & (peak < n_derivative - 1)
    centre_index = np.clip(peak, 1, n_derivative - 2)
    flat = derivative.reshape(-1, n_derivative)
    rows, columns = np.arange(flat.shape[0]), centre_index.ravel()
    before = flat[rows, columns - 1].astype(np.float64).reshape(peak.shape)
    at = flat[rows, columns].astype(np.float64).reshape(peak.shape)
    after = flat[rows, columns + 1].astype(np.float64).reshape(peak.shape)
    curvature = before - 2.0 * at + after
    shift = np.where(curvature < 0, 0.5 * (before - after) / np.where(curvature < 0, curvature, -1.0), 0.0)
    step = across[1] - across[0]
    offset = (across[centre_index + 1] + shift * step) * reach[..., None]  # (D, 4, S) px along the normal
    points = base + normal[:, :, None, :] * offset[..., None]              # (D, 4, S, 2)
    weight = np.where(inside, at, 0.0)
    # 3. weighted total-least-squares lines, one robust refit
    line_normal, line_point, distance = _fit_lines(points, weight)
    rms = np.sqrt(np.sum(weight * distance**2, axis=-1) / np.maximum(weight.sum(axis=-1), 1e-12))
    weight = np.where(np.abs(distance) <= np.maximum(2.5 * rms, 0.2)[..., None], weight, 0.0)
    line_normal, line_point, distance = _fit_lines(points, weight)
    total = weight.sum(axis=-1)
    residual = np.sqrt(np.sum(weight * distance**2, axis=-1) / np.maximum(total, 1e-12))   # (D, 4)
    side_ok = (np.count_nonzero(weight > 0, axis=-1) >= 4) & (total > 0)
    # 4. corner k = lines k-1 and k (n1 . x = l1, n2 . x = l2, Cramer's rule)
    level = np.sum(line_normal * line_point, axis=-1)                     # n . x = level
    n1, l1 = np.roll(line_normal, 1, axis=1), np.roll(level, 1, axis=1)
    n2, l2 = line_normal, level
    determinant = n1[..., 0] * n2[..., 1] - n1[..., 1] * n2[..., 0]        # sin of the angle between lines
    ok = side_ok & np.roll(side_ok, 1, axis=1) & (np.abs(determinant) > 0.2)
    safe = np.where(ok, determinant, 1.0)
    refined = np.stack([(l1 * n2[..., 1] - l2 * n1[..., 1]) / safe, (n1[..., 0] * l2 - n2[..., 0] * l1) / safe], axis=-1)
    cell_at_corner = np.minimum(cell, np.roll(cell, 1, axis=1))
    moved = np.linalg.norm(refined - corners, axis=-1)
    ok &= moved <= np.maximum(MAX_CORNER_SHIFT_CELLS * cell_at_corner, MAX_CORNER_SHIFT_PX)
    refined = np.where(ok[..., None], refined, corners)
    corner_residual = np.sqrt(np.roll(residual, 1, axis=1) ** 2 + residual**2)
    quality = np.where(ok, 1.0 / (1.0 + (corner_residual / QUALITY_SCALE_PX) ** 2), 0.0)
    return refined, quality


def _fit_lines(points: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted total-least-squares lines: points (..., S, 2), weight (..., S) >= 0 ->
    (unit normal (..., 2), a point on the line (..., 2), signed distances of the points (..., S))."""
    w = weight / np.maximum(weight.sum(axis=-1, keepdims=True), 1e-12)
    mean = np.stack([np.sum(w * points[..., 0], axis=-1), np.sum(w * points[..., 1], axis=-1)], axis=-1)
    dx = points[..., 0] - mean[..., None, 0]
    dy = points[..., 1] - mean[..., None, 1]
    sxx, syy, sxy = np.sum(w * dx * dx, axis=-1), np.sum(w * dy * dy, axis=-1), np.sum(w * dx * dy, axis=-1)
    # the line runs along the scatter matrix's major axis, at angle 0.5 atan2(2 sxy, sxx - syy)
    angle = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    line_normal = np.stack([-np.sin(angle), np.cos(angle)], axis=-1)
    distance = dx * line_normal[..., None, 0] + dy * line_normal[..., None, 1]
    return line_normal, mean, distance


# --------------------------------------------------------------------------------------- suit ids

def id_to_marker_table(n_ids: int, suit_ids: np.ndarray | None) -> np.ndarray:
    """Lookup dictionary id -> suit marker index: (n_ids,) int32.

    suit_ids: (M,) the id of every suit marker in suit order, or None (no suit: every id of the
    dictionary is one marker, marker = id). An id the suit does not carry maps to MARKER_NOT_ON_SUIT
    (-1); an id printed more than once maps to MARKER_AMBIGUOUS (-2): one camera cannot tell its
    copies apart, triangulation does (`soma_cli.capture.triangulation.assign_instances`).
    """
    if suit_ids is None:
        return np.arange(n_ids, dtype=np.int32)
    suit_ids = np.asarray(suit_ids, dtype=np.int64)
    if suit_ids.size and (suit_ids.min() < 0 or suit_ids.max() >= n_ids):
        raise ValueError(f"suit ids must lie in 0..{n_ids - 1}")
    table = np.full(n_ids, MARKER_NOT_ON_SUIT, dtype=np.int32)
    counts = np.bincount(suit_ids, minlength=n_ids)
    first = np.full(n_ids, -1, dtype=np.int64)
    order = np.arange(suit_ids.size)[::-1]
    first[suit_ids[order]] = order                                          # last write wins: the first index
    table[counts == 1] = first[counts == 1]
    table[counts > 1] = MARKER_AMBIGUOUS
    return table


# ------------------------------------------------------------------------------------ gap filling

@dataclass
class FilledRows:
    """Detections made by gap filling: frame (k,) int64, marker (k,) int64, corners (k, 4, 2) float64,
    quality (k, 4) float64."""

    frame: np.ndarray
    marker: np.ndarray
    corners: np.ndarray
    quality: np.ndarray


def fill_marker_gaps(frame: np.ndarray, marker: np.ndarray, corners: np.ndarray, quality: np.ndarray,
                     n_frames: int, max_gap: int, window_frames: int = 1024) -> FilledRows:
    """The paper's 2D gap filling for the detections of ONE camera, sparse in and out.

    frame (n,) int, marker (n,) int >= 0 (only markers whose identity one camera knows), corners
    (n, 4, 2), quality (n, 4) -> the new rows only (FilledRows): for every marker and every run of
    <= max_gap frames without it between two frames with it, the corners (and qualities) linearly
    interpolated in time (`soma_cli.capture.gaps.fill_gaps_linear`, Eq. of the supplementary).
    A frame in which the marker was detected more than once (a misread copying a visible id) is
    neither used as an end of a gap nor filled: it is NaN for the interpolation and keeps its rows.
    Works in windows of `window_frames` with a halo of max_gap frames on each side (the same result
    as one pass over the whole stream, `fill_gaps_halo`), densifying only the markers seen in each
    window: memory window_frames x markers-in-window x 12 floats.
    """
    frame = np.asarray(frame, dtype=np.int64)
    marker = np.asarray(marker, dtype=np.int64)
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    quality = np.asarray(quality, dtype=np.float64).reshape(-1, 4)
    empty = FilledRows(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4, 2)), np.zeros((0, 4)))
    if frame.size == 0 or max_gap == 0 or n_frames < 3:
        return empty
    if marker.min() < 0:
        raise ValueError("fill_marker_gaps takes markers >= 0 only")
    halo = fill_gaps_halo(max_gap)
    order = np.argsort(frame, kind="stable")
    frame, marker, corners, quality = frame[order], marker[order], corners[order], quality[order]
    values = np.concatenate([corners, quality[..., None]], axis=-1)        # (n, 4, 3): x, y, q per corner
    pieces = []
    for window_start in range(int(frame[0]), min(int(frame[-1]) + 1, n_frames), window_frames):
        window_stop = min(window_start + window_frames, n_frames)
        lo, hi = max(window_start - halo, 0), min(window_stop + halo, n_frames)
        a, b = np.searchsorted(frame, [lo, hi])
        if b - a < 2:
            continue
        columns, column = np.unique(marker[a:b], return_inverse=True)
        t = frame[a:b] - lo
        count = np.zeros((hi - lo, columns.size), dtype=np.int64)
        np.add.at(count, (t, column), 1)
        dense = np.full((hi - lo, columns.size, 4, 3), np.nan)
        single = count[t, column] == 1
        dense[t[single], column[single]] = values[a:b][single]
        filled, mask = fill_gaps_linear(dense, max_gap)                    # mask (Tw, Mw, 4)
        new = mask.all(axis=-1) & (count == 0)
        new[: window_start - lo] = False                                    # halo frames belong to other windows
        new[window_stop - lo:] = False
        rows_t, rows_m = np.nonzero(new)
        if rows_t.size:
            pieces.append((rows_t + lo, columns[rows_m], filled[rows_t, rows_m]))
    if not pieces:
        return empty
    new_frame = np.concatenate([p[0] for p in pieces])
    new_marker = np.concatenate([p[1] for p in pieces])
    new_values = np.concatenate([p[2] for p in pieces])
    return FilledRows(new_frame, new_marker, new_values[..., :2], new_values[..., 2])


# ------------------------------------------------------------------------------- store row layout

def row_order(camera: np.ndarray, frame: np.ndarray, filled: np.ndarray, marker_id: np.ndarray,
              corners: np.ndarray) -> np.ndarray:
    """The order of rows in a detections store: by camera, frame, detected before filled, id, then the
    first corner's y and x (which makes the order total, so every run writes the same store).
    camera, frame, filled, marker_id: (D,); corners: (D, 4, 2) -> permutation (D,) int64."""
    corners = np.asarray(corners)
    keys = (corners[:, 0, 0], corners[:, 0, 1], marker_id, filled, frame, camera)
    return np.lexsort(keys)


def frame_offsets(camera: np.ndarray, frame: np.ndarray, n_cameras: int, n_frames: int) -> np.ndarray:
    """Row offsets of rows sorted by (camera, frame): (C, T+1) int64, the rows of camera c at frame t
    being offsets[c, t]:offsets[c, t+1] (offsets[c, T] == offsets[c+1, 0])."""
    camera = np.asarray(camera, dtype=np.int64)
    frame = np.asarray(frame, dtype=np.int64)
    counts = np.zeros(n_cameras * n_frames, dtype=np.int64)
    np.add.at(counts, camera * n_frames + frame, 1)
    ends = np.cumsum(counts).reshape(n_cameras, n_frames)
    starts = np.concatenate([[0], ends.ravel()[:-1]]).reshape(n_cameras, n_frames)
    return np.concatenate([starts, ends[:, -1:]], axis=1) if n_frames else np.zeros((n_cameras, 1), np.int64)


# ------------------------------------------------------------------------------ synthetic images

def draw_markers(size: tuple[int, int], dictionary, ids, corners, *, background: int = 128, quiet_zone_cells: int = 1,
                 blur_px: float = 0.6, noise: float = 2.0, seed: int = 0, supersampling: int = 4) -> np.ndarray:
    """A synthetic grey image of markers whose corners are known exactly (for tests and benchmarks).

    size: (W, H); dictionary: a cv2.aruco.Dictionary; ids (n,); corners (n, 4, 2) pixels (x, y),
    OpenCV order, pixel centres at integers: where each marker's black square must appear. Each
    marker (with a white quiet zone of `quiet_zone_cells` cells) is warped by the homography of its
    corners into a `supersampling` x finer image, which is area-averaged down (anti-aliased edges),
    blurred (Gaussian, sigma blur_px) and given Gaussian noise (sigma `noise` grey levels)
    -> (H, W) uint8.
    """
    import cv2

    width, height = size
    ss = int(supersampling)
    fine = np.full((height * ss, width * ss), background, dtype=np.uint8)
    cells = int(dictionary.markerSize) + 2
    cell_px = 8
    quiet = cell_px * quiet_zone_cells
    side = cells * cell_px
    for marker_id, quad in zip(np.asarray(ids).ravel(), np.asarray(corners, dtype=np.float64)):
        bitmap = cv2.aruco.generateImageMarker(dictionary, int(marker_id), side)
        printed = cv2.copyMakeBorder(bitmap, quiet, quiet, quiet, quiet, cv2.BORDER_CONSTANT, value=255)
        # pixel-edge coordinates of the black square in the bitmap -> fine-image coordinates of the corners
        source = np.float32([[quiet - 0.5, quiet - 0.5], [quiet + side - 0.5, quiet - 0.5],
                             [quiet + side - 0.5, quiet + side - 0.5], [quiet - 0.5, quiet + side - 0.5]])
        target = np.float32(quad * ss + (ss - 1) / 2.0)
        homography = cv2.getPerspectiveTransform(source, target)
        n = printed.shape[0]
        outline = np.float32([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]])
        box = cv2.perspectiveTransform(outline[None], homography)[0]
        x0, y0 = np.maximum(np.floor(box.min(axis=0)).astype(int) - 1, 0)
        x1 = min(int(np.ceil(box[:, 0].max())) + 2, width * ss)
        y1 = min(int(np.ceil(box[:, 1].max())) + 2, height * ss)
        if x1 <= x0 or y1 <= y0:
            continue
        local = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], dtype=np.float64) @ homography
        inside = cv2.warpPerspective(np.full_like(printed, 255), local, (x1 - x0, y1 - y0), flags=cv2.INTER_NEAREST)
        warped = cv2.warpPerspective(printed, local, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR)
        patch = fine[y0:y1, x0:x1]
        patch[inside > 0] = warped[inside > 0]
    image = cv2.resize(fine, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32)
    if blur_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), blur_px)
    if noise > 0:
        image += np.random.default_rng(seed).normal(0.0, noise, image.shape).astype(np.float32)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)
