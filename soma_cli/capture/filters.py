"""3D track refinement (supplementary, "Marker Refinement"): temporal median, local motion consensus.

Tracks are time-major arrays `points (T, L, 3)` in metres, NaN = missing; landmark k is corner k % 4
of marker k // 4 unless the caller gives another landmark -> marker map. The 3D linear interpolation
of the same section is `soma_cli.capture.gaps.fill_gaps_linear`.

Every filter here only looks a few frames back and ahead, so a long capture can be filtered in time
chunks with bounded memory: `apply_chunked` gives each chunk the extra frames ("halo") the filter
needs (`temporal_median_halo`, `MOTION_CONSENSUS_HALO`, `gaps.fill_gaps_halo`) and the result is
exactly the whole-array result.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

CORNERS_PER_MARKER = 4
DEFAULT_NEIGHBOURS = 8
MOTION_CONSENSUS_HALO = (1, 0)  # one frame before each chunk, none after
_MEDIAN_BLOCK_ELEMENTS = 1 << 20  # frames per step of `temporal_median`: its working copies stay ~100 MB


# --- NaN-aware median -----------------------------------------------------------------------------


def nanmedian_last_axis(values: np.ndarray) -> np.ndarray:
    """Median over the last axis of the finite entries only; NaN where there are none.

    values: (..., n) -> (...). With m finite entries sorted as v_0 <= ... <= v_{m-1}, the median is
    (v_{(m-1)//2} + v_{m//2}) / 2 (the middle one for odd m, the mean of the two middle ones for even
    m), as numpy's nanmedian, which is much slower on many short rows.
    """
    values = np.asarray(values, dtype=np.float64)
    return median_of_samples([values[..., i] for i in range(values.shape[-1])])


def median_of_samples(samples: list[np.ndarray]) -> np.ndarray:
    """Element-wise NaN-aware median of n arrays of one shape (see `nanmedian_last_axis`). -> that shape

    The n samples are sorted element-wise by an odd-even transposition network (n rounds of
    min/max on whole arrays, NaN treated as +inf so it sorts last), which for the short windows and
    neighbourhoods used here is far faster than a sort along a tiny axis.
    """
    n = len(samples)
    if n == 0:
        raise ValueError("the median of no samples is undefined")
    finite = [np.isfinite(sample) for sample in samples]
    count = np.sum(finite, axis=0)
    ordered = [np.where(ok, sample, np.inf) for ok, sample in zip(finite, samples)]
    for round_index in range(n):
        for i in range(round_index % 2, n - 1, 2):
            low = np.minimum(ordered[i], ordered[i + 1])
            ordered[i + 1] = np.maximum(ordered[i], ordered[i + 1])
            ordered[i] = low
    lower_rank, upper_rank = (count - 1) // 2, count // 2
    lower = np.full(count.shape, np.nan)
    upper = np.full(count.shape, np.nan)
    for rank, value in enumerate(ordered):
        lower = np.where(lower_rank == rank, value, lower)
        upper = np.where(upper_rank == rank, value, upper)
    return np.where(count > 0, 0.5 * (lower + upper), np.nan)


# --- temporal median -----------------------------------------------------------------------------


def _check_window(window: int) -> None:
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1 or window % 2 == 0:
        raise ValueError(f"the median window must be an odd whole number of frames >= 1, got {window!r}")


def temporal_median_halo(window: int) -> int:
    """Frames of context each side of a time chunk for `temporal_median`: (window - 1) / 2."""
    _check_window(window)
    return (window - 1) // 2


def temporal_median(x: np.ndarray, window: int) -> np.ndarray:
    """Centred, component-wise temporal median filter (supplementary, "Temporal Smoothing").

    x: (T, ..., D) float, time first (tracks: (T, L, 3)); window: odd int >= 1 -> (T, ..., D) float64.
    For every sample, each coordinate becomes the median of that coordinate over the frames
    t - h .. t + h, h = (window - 1) / 2, as in the paper; choices the paper leaves open:
    - Missing data (a sample with any NaN coordinate counts as missing): the window shrinks
      symmetrically to the largest radius r <= h whose frames t - r .. t + r are all valid, and a missing
      sample stays missing (the filter smooths, it does not fill; that is `gaps.fill_gaps_linear`'s job).
      A median over the valid samples of a lopsided window would lag a moving marker by a frame or more
      (a squat moves the hips ~2 cm per frame at 25 Hz): kept centred, a monotone stretch is unchanged.
    - Edges: the same rule (frames outside the shot are missing), so the window stays centred and the
      first and last frames are kept as they are.
    window = 1 returns the input (with partly-NaN samples made fully NaN).
    """
    _check_window(window)
    x = np.asarray(x, dtype=np.float64)
    if x.ndim < 2:
        raise ValueError(f"x must be (T, ..., D), got {x.shape}")
    n_frames = x.shape[0]
    valid = np.all(np.isfinite(x), axis=-1)
    x = np.where(valid[..., None], x, np.nan)
    half = (window - 1) // 2
    if half == 0 or n_frames == 0:
        return x
    padding = [(half, half)] + [(0, 0)] * (x.ndim - 1)
    padded = np.pad(x, padding, constant_values=np.nan)
    # frame t + offset of the input sits at padded index t + half + offset; the shrinking edge window
    # drops offsets beyond min(t, T - 1 - t), which only the first and last `half` frames have
    valid_padded = np.pad(valid, padding[:-1], constant_values=False)
    radius = np.zeros(valid.shape, dtype=np.int64)
    centred = valid.copy()
    for offset in range(1, half + 1):  # the run of valid frames on both sides, outwards from t
        centred &= valid_padded[half - offset: half - offset + n_frames] & valid_padded[half + offset: half + offset + n_frames]
        radius += centred
    radius = radius[..., None]
    result = np.empty_like(x)
    block = max(1, _MEDIAN_BLOCK_ELEMENTS // max(x[0].size, 1))
    for start in range(0, n_frames, block):
        stop = min(n_frames, start + block)
        samples = [np.where(abs(offset) <= radius[start:stop], padded[start + half + offset : stop + half + offset],
                            np.nan) for offset in range(-half, half + 1)]
        result[start:stop] = median_of_samples(samples)
    return np.where(valid[..., None], result, np.nan)


# --- local motion consensus ----------------------------------------------------------------------


def _sum_per_marker(values: np.ndarray, marker_of_landmark: np.ndarray, n_markers: int) -> np.ndarray:
    """values: (T, L) or (T, L, D) -> (T, M) or (T, M, D) sums over each marker's landmarks."""
    n_frames = values.shape[0]
    flat_index = (np.arange(n_frames)[:, None] * n_markers + marker_of_landmark[None, :]).ravel()
    columns = values.reshape(n_frames * values.shape[1], -1)
    sums = np.stack([np.bincount(flat_index, weights=columns[:, j], minlength=n_frames * n_markers)
                     for j in range(columns.shape[1])], axis=-1)
    return sums.reshape((n_frames, n_markers) + values.shape[2:])


def markers_of_landmarks(n_landmarks: int) -> np.ndarray:
    """The default landmark -> marker map: landmark k is a corner of marker k // 4. -> (L,) int."""
    if n_landmarks % CORNERS_PER_MARKER:
        raise ValueError(f"{n_landmarks} landmarks are not 4 corners per marker; give the landmark -> marker map")
    return np.arange(n_landmarks) // CORNERS_PER_MARKER


def motion_consensus_filter(
    points: np.ndarray,
    threshold_m: float,
    marker_of_landmark: np.ndarray | None = None,
    neighbours: int = DEFAULT_NEIGHBOURS,
) -> tuple[np.ndarray, np.ndarray]:
    """Remove markers whose motion disagrees with their neighbours' (supplementary, "Local Motion
    Consensus Filtering").

    points: (T, L, 3) metres, NaN = missing; threshold_m: tau_out > 0 in metres; marker_of_landmark:
    (L,) int in [0, M) (None: landmark k belongs to marker k // 4); neighbours: K >= 1
    -> (filtered points (T, L, 3) float64, outlier (T, M) bool).

    For every frame t >= 1 and marker m, as in the paper: the centroid displacement
    dc_m = c_m(t) - c_m(t - 1); the K markers nearest to m among the centroids of frame t - 1
    (scipy's cKDTree); their median displacement v_med (component-wise); m is an outlier, and all its
    corners are removed from frame t, when d_m = |dc_m - v_med| > tau_out. Choices the paper leaves
    open:
    - Missing corners: dc_m is the mean displacement of the corners valid in both frames, i.e. the
      displacement of the centroid of those common corners, so a corner that appears or disappears
      does not move the centroid (with all four corners it is exactly the paper's c_m(t) - c_m(t-1)).
      A marker with no common corner has no displacement: it is not tested and is nobody's neighbour.
      Neighbours are searched among the markers that have a displacement, by the centroid of their
      valid corners in frame t - 1.
    - Fewer than K other markers with a displacement: all of them are used; none: not tested.
    - The previous frame is the input's frame t - 1 (not the filtered one), so every frame pair is
      independent and the filter runs chunk by chunk with one frame of halo. A consequence: after a
      one-frame spike at t, the marker's return at t + 1 also disagrees and is removed too; run the
      temporal median (which removes one-frame spikes) first, as the paper orders the steps.
    Frame 0 is never tested.
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"points must be (T, L, 3), got {points.shape}")
    n_frames, n_landmarks, _ = points.shape
    if marker_of_landmark is None:
        marker_of_landmark = markers_of_landmarks(n_landmarks)
    marker_of_landmark = np.asarray(marker_of_landmark, dtype=np.int64)
    if marker_of_landmark.shape != (n_landmarks,) or (n_landmarks and marker_of_landmark.min() < 0):
        raise ValueError(f"marker_of_landmark must be (L,) = ({n_landmarks},) with values >= 0")
    if not threshold_m > 0:
        raise ValueError(f"threshold_m must be > 0 metres, got {threshold_m!r}")
    if neighbours < 1:
        raise ValueError(f"neighbours must be >= 1, got {neighbours}")
    n_markers = int(marker_of_landmark.max()) + 1 if n_landmarks else 0

    valid = np.all(np.isfinite(points), axis=2)  # (T, L)
    points = np.where(valid[..., None], points, np.nan)
    outlier = np.zeros((n_frames, n_markers), dtype=bool)
    if n_frames < 2 or n_markers == 0:
        return points, outlier

    # 1. for every frame pair (t - 1, t): centroid displacement over the common corners and the
    #    centroid of frame t - 1, all frames at once -> (T - 1, M) and (T - 1, M, 3)
    common = valid[1:] & valid[:-1]
    n_common = _sum_per_marker(common.astype(np.float64), marker_of_landmark, n_markers)
    moved = _sum_per_marker(np.where(common[..., None], points[1:] - points[:-1], 0.0), marker_of_landmark,
                            n_markers)
    n_before = _sum_per_marker(valid[:-1].astype(np.float64), marker_of_landmark, n_markers)
    sum_before = _sum_per_marker(np.where(valid[:-1, :, None], points[:-1], 0.0), marker_of_landmark, n_markers)
    for t in range(1, n_frames):
        testable = np.flatnonzero(n_common[t - 1] > 0)
        if testable.size < 2:
            continue
        displacement = moved[t - 1, testable] / n_common[t - 1, testable, None]
        centroid_before = sum_before[t - 1, testable] / n_before[t - 1, testable, None]
        # 2. K nearest other markers in frame t - 1 (an unbalanced tree builds and queries faster here)
        k = min(neighbours, testable.size - 1)
        tree = cKDTree(centroid_before, balanced_tree=False, compact_nodes=False)
        _, nearest = tree.query(centroid_before, k=k + 1)
        nearest = nearest.reshape(testable.size, k + 1)
        others = nearest != np.arange(testable.size)[:, None]
        others &= np.cumsum(others, axis=1) <= k  # drop self (or the farthest, if self tied elsewhere)
        neighbour_index = nearest[others].reshape(testable.size, k)
        # 3. median neighbour displacement, discrepancy, removal
        median = median_of_samples([displacement[neighbour_index[:, j]] for j in range(k)])  # (n, 3)
        discrepancy = np.linalg.norm(displacement - median, axis=1)
        outlier[t, testable[discrepancy > threshold_m]] = True
    filtered = np.where(outlier[:, marker_of_landmark, None], np.nan, points)
    return filtered, outlier


# --- chunked application --------------------------------------------------------------------------


def apply_chunked(
    fn: Callable[[np.ndarray], np.ndarray | tuple[np.ndarray, ...]],
    read: Callable[[int, int], np.ndarray],
    n_frames: int,
    chunk: int,
    halo: int | tuple[int, int],
    frames: tuple[int, int] | None = None,
) -> Iterator[tuple[int, int, np.ndarray | tuple[np.ndarray, ...]]]:
    """Run a time filter chunk by chunk with bounded memory.

    fn: block (B, ...) -> array (B, ...) or tuple of arrays with time first; read(start, stop): frames
    [start, stop) of the input; n_frames: T; chunk: frames per chunk >= 1; halo: frames of context
    before and after each chunk (an int for both, or (before, after)); frames: (first, last), only the
    chunks of frames [first, last) (None: all; first a multiple of chunk gives the chunks of a whole
    run, so parallel tasks can each take some and together equal it)
    -> yields (start, stop, output of fn for frames [start, stop)) for consecutive chunks.
    Each call of fn sees frames [start - before, stop + after) clipped to [0, T), and its output is
    trimmed back to [start, stop). With the halo the filter needs (`temporal_median_halo`,
    `gaps.fill_gaps_halo`, `MOTION_CONSENSUS_HALO`), the chunks concatenated equal fn on the whole
    array, because those filters treat the ends of their block as the ends of the data only where
    the block ends at the data's ends.
    """
    before, after = (halo, halo) if isinstance(halo, (int, np.integer)) else halo
    if before < 0 or after < 0:
        raise ValueError(f"halo must be >= 0 frames, got {halo!r}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1 frame, got {chunk}")
    first, last = (0, n_frames) if frames is None else (max(0, int(frames[0])), min(n_frames, int(frames[1])))
    for start in range(first, last, chunk):
        stop = min(last, start + chunk)
        block_start, block_stop = max(0, start - before), min(n_frames, stop + after)
        output = fn(read(block_start, block_stop))
        core = slice(start - block_start, stop - block_start)
        if isinstance(output, tuple):
            yield start, stop, tuple(item[core] for item in output)
        else:
            yield start, stop, output[core]
