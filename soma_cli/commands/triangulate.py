"""`soma triangulate`: 2D detections -> 3D landmark tracks (paper Sec. 3.3, Eq. 1)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import typer

from soma_cli.commands.options import scheduler_option, workers_option
from soma_cli.errors import InputError
from soma_cli.runtime import log

# Reprojection errors are summarised with a histogram (the median of a long capture's errors would
# not fit in memory): bins of 0.01 px up to 1000 px.
_ERROR_BIN_PX = 0.01
_ERROR_BINS = 100_000
OPENPOSE_DICTIONARY = "openpose"  # the dictionary attribute of imported OpenPose keypoints (soma detect --openpose)


def triangulate(
    detections: Optional[Path] = typer.Argument(
        None, help="A detections store (from soma detect). Omitted: the last detections manifest line on stdin.",
        show_default=False),
    out: Optional[Path] = typer.Option(
        None, "--out", "-o", help="Output tracks store. Default: the input's name with .tracks.zarr "
                                  "(shot.detections.zarr -> shot.tracks.zarr).", show_default=False),
    force: bool = typer.Option(False, "--force", help="Replace the output if it exists."),
    cameras: Optional[Path] = typer.Option(
        None, "--cameras", metavar="FILE",
        help="Triangulate with this calibration (any format soma reads; cameras matched by name) instead of "
             "the one embedded in the detections store.", show_default=False),
    canonical: Optional[Path] = typer.Option(
        None, "--canonical", metavar="STORE",
        help="A canonical store (from soma bind) whose bound landmarks tell apart the copies of marker ids "
             "printed more than once on the suit. Without it such detections are not used.", show_default=False),
    undistort: bool = typer.Option(
        True, "--undistort/--no-undistort",
        help="Remove lens distortion before triangulating and refine through it. --no-undistort treats "
             "the pixels as those of a pinhole camera, as Pose2Sim does."),
    gate: float = typer.Option(
        4.0, "--gate", metavar="PX",
        help="Reprojection gate of the robust view rejection, pixels: views farther than this from the "
             "others' consensus are dropped. inf turns rejection off."),
    min_views: int = typer.Option(2, "--min-views", metavar="N", help="Cameras a point needs (>= 2)."),
    refine_iterations: int = typer.Option(
        10, "--refine-iterations", metavar="N",
        help="Levenberg-Marquardt iterations on the reprojection error; 0 keeps the linear estimate."),
    weighted: bool = typer.Option(
        False, "--weighted",
        help="Weight each view's DLT equations by its corner quality (detection score; 0 drops the view), as "
             "Pose2Sim weights by keypoint likelihood."),
    min_score: Optional[float] = typer.Option(
        None, "--min-score", metavar="Q",
        help="Do not use views whose quality is below Q (0..1; Pose2Sim's likelihood threshold is 0.3). "
             "Views of unknown quality are used.", show_default=False),
    chunk_frames: int = typer.Option(
        64, "--chunk-frames", metavar="N", help="Frames per time chunk (memory and parallel work unit)."),
    workers: Optional[int] = workers_option("time chunks"),
    scheduler: Optional[str] = scheduler_option("time chunks", "the detections store"),
) -> None:
    """Triangulate every camera's 2D marker detections into 3D landmark tracks.

    This is the marker tracking of the paper's section 3.3. For every frame t and landmark k (corner c
    of suit marker m, k = 4 m + c) the output point solves the paper's Eq. (1), the least-squares
    reprojection error over the cameras V that see it,
    p = argmin sum_{j in V} |Pi_j(p) - d_j|^2, in three steps:

    - Undistortion: each corner pixel is mapped through the inverse of its camera's lens distortion
      (Newton iterations on OpenCV's model), so that a linear pinhole model holds.
    - Robust linear triangulation: the DLT of all views at once (the eigenvector of the 4x4 normal
      matrix, batched over points); views whose reprojection error exceeds `--gate` pixels are
      rejected: the worst view is dropped while it is beyond the gate, and every point that failed
      the gate is hypothesised and verified (two-view candidates from pairs of cameras, scored by how
      many views agree within the gate), so a wrong view cannot drag the estimate far enough to make a
      good one look worst. A point keeps the largest set of views that agree, and is dropped (left
      missing) when fewer than `--min-views` do; a two-view point that fails the gate is dropped, as
      nothing tells which view is wrong.
    - Refinement: Levenberg-Marquardt on Eq. (1) through the full camera model, distortion
      included, over the kept views (`--refine-iterations`).

    Wrong ids. About 1-2% of ArUco detections decode the wrong id. Such a detection puts the four
    corners of one marker where another is: its views disagree with the other cameras' and the robust
    step rejects them. A detection is right or wrong as a whole, so where the corners of one marker
    end up made from different cameras (with three views, a wrong corner can agree with one right
    view by chance), the marker is redone with one camera set for all four corners: each corner's
    set is tried on all of them and the one with the smallest truncated reprojection error over all
    the marker's views wins. An id the suit does not carry is ignored. When one camera reports the
    same id twice in one frame, the two detections are resolved by multi-view consistency (see below,
    with one copy): the one that agrees with the other cameras is kept. (Imported OpenPose keypoints
    are independent points: none of this marker logic applies to them.)

    Repeated ids. A suit with more markers than its dictionary has ids prints some ids several times
    (instances). All detections of such an id in one frame are split into physical markers by
    sequential RANSAC over view pairs: the centres of the detections (mean of the four undistorted
    corners) of every pair of cameras are triangulated into candidate positions, each scored by the
    number of detections that reproject within the gate (truncated squared error, MSAC); the best is
    kept with its inliers (at most one detection per camera), refitted, and the search repeats on the
    remaining detections, once per printed copy. Each cluster is then matched to a copy by its
    distance to that copy's predicted position. The prediction needs the suit's shape: `--canonical`
    gives the bind-pose landmarks, and in every frame the bind-pose corners of the six nearest markers
    with unique ids are fitted rigidly (Kabsch) to their reconstruction in that frame, which carries
    the copy's bind-pose centre into the frame. Because copies of an id are printed far apart, the
    prediction falls much nearer to the right copy; a cluster more than 10 cm from the prediction it
    is matched to is not used. Frames are resolved independently, so chunks give the same result
    whatever their size. Without `--canonical` nothing tells the copies apart: their detections
    are not used, and a warning says how many.

    Time chunks. The capture is processed `--chunk-frames` frames at a time (default 64): only the
    detections of the chunks being worked on are in memory, and inside a chunk the triangulation works
    on blocks of about two million camera-point slots. Chunks are independent: they run in parallel
    on `--workers` local processes, or on a Dask cluster (`--scheduler`), and every point is
    triangulated from its own views, so the result does not depend on the chunk size or the number
    of workers. One exception: a point seen by more than 8 cameras whose views disagree draws its
    hypotheses from a random subset of 8 of them, seeded per batch of points, so it can come out
    differently with other chunks.

    Peers. `--no-undistort --weighted --min-score 0.3 --refine-iterations 0 --gate inf` is Pose2Sim's
    triangulation (likelihood-weighted DLT on the raw pixels, cameras below the likelihood threshold
    dropped) without its camera-exclusion loop.

    The output tracks store holds `points` (T, L, 3) in metres (NaN = not reconstructed),
    `reproj_error` (T, L) (RMS over the used views, pixels) and `n_views` (T, L); the manifest line
    gives frames, landmarks, the number and fraction of point-frames reconstructed and the median
    reprojection error (to 0.01 px).
    """
    import numpy as np

    from soma_cli.capture import tracks as tracks_core
    from soma_cli.formats.manifest import default_output, emit, input_path
    from soma_cli.formats.store import create_store, open_store
    from soma_cli.runtime.parallel import absolute, run_tasks, scheduler_address

    source = input_path(detections, "detections", "detections store")
    _check_options(gate, min_views, refine_iterations, min_score, chunk_frames)
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    store = open_store(source, "detections")
    attrs = store.attrs
    n_frames = _frame_count(store, source)
    rig = _calibration(store, source, cameras)
    n_landmarks = _landmark_count(store, source)
    suit = _suit(store, source)
    reference = _reference(canonical, n_landmarks) if canonical is not None else None
    settings = tracks_core.TriangulationSettings(
        undistort=undistort, gate_px=gate, min_views=min_views, refine_iterations=refine_iterations,
        weighted=weighted, min_score=min_score, reference=reference,
        whole_markers=attrs.get("dictionary") != OPENPOSE_DICTIONARY)
    out = out or default_output(source, "tracks")
    n_markers = -(-n_landmarks // 4)
    offsets = store.read("offsets")
    if offsets.shape[1] != n_frames + 1:
        raise InputError(f"{source}: offsets has {offsets.shape[1]} columns for {n_frames} frames; expected "
                         f"n_frames + 1; the store is damaged, rerun soma detect")

    parameters = {"undistort": undistort, "gate_px": gate, "min_views": min_views,
                  "refine_iterations": refine_iterations, "weighted": weighted, "min_score": min_score,
                  "chunk_frames": chunk_frames, "cameras": str(cameras) if cameras else "embedded",
                  "canonical": str(canonical) if canonical else None}
    inputs = [source] + [p for p in (cameras, canonical) if p is not None]
    counts = dict.fromkeys(tracks_core.COUNT_NAMES, 0)
    histogram = np.zeros(_ERROR_BINS + 1, dtype=np.int64)
    reconstructed = 0
    store_attrs = {"fps": attrs.get("fps"), "n_markers": n_markers, "landmarks": n_landmarks,
                   "cameras": [c.name for c in rig.cameras], "triangulation": parameters}
    tasks = [ChunkTask(absolute(source), start, min(n_frames, start + chunk_frames),
                       offsets[:, start:min(n_frames, start + chunk_frames) + 1], rig, n_landmarks, settings, suit)
             for start in range(0, n_frames, chunk_frames)]
    with create_store(out, "tracks", force=force, inputs=inputs, attrs=store_attrs) as writer:
        chunks = (min(chunk_frames, n_frames), n_landmarks)
        points_out = writer.create_array("points", (n_frames, n_landmarks, 3), chunks=chunks + (3,),
                                         fill_value=np.nan)
        error_out = writer.create_array("reproj_error", (n_frames, n_landmarks), chunks=chunks, fill_value=np.nan)
        views_out = writer.create_array("n_views", (n_frames, n_landmarks), chunks=chunks, fill_value=0)
        with log.progress("triangulating", total=n_frames, unit="frames") as advance:
            for index, result in run_tasks(triangulate_chunk, tasks, workers=workers,
                                           scheduler=scheduler_address(scheduler)):
                start, stop = tasks[index].start, tasks[index].stop
                if result.counts["suit_mismatch"]:
                    raise InputError(f"{source}: detections of frames {start}..{stop - 1} are marked as ids printed "
                                     "more than once (marker -2) but the embedded suit prints them once; the store "
                                     "is damaged, rerun soma detect")
                points_out[start:stop] = result.points
                error_out[start:stop] = result.reproj_error
                views_out[start:stop] = result.n_views
                for name, value in result.counts.items():
                    counts[name] += value
                errors = result.reproj_error[np.isfinite(result.reproj_error)].astype(np.float64)
                reconstructed += errors.size
                histogram += np.bincount(np.minimum((errors / _ERROR_BIN_PX).astype(np.int64), _ERROR_BINS),
                                         minlength=_ERROR_BINS + 1)
                advance(stop - start)
        writer.attrs["triangulation_counts"] = counts

    if counts["repeated_without_reference"]:
        why = "pass --canonical to tell their copies apart" if suit is not None else \
            "the store embeds no suit (attribute suit) saying which markers carry them; rerun soma detect with --suit"
        log.warn(f"{source}: {counts['repeated_without_reference']} detections of marker ids printed more than "
                 f"once on the suit were not used: {why}")
    total = n_frames * n_landmarks
    median = _histogram_median(histogram) if reconstructed else None
    log.info(f"{out}: {reconstructed} of {total} point-frames reconstructed "
             f"({100 * reconstructed / max(total, 1):.1f}%), median reprojection error "
             f"{'-' if median is None else f'{median:.2f} px'}")
    emit("tracks", out, frames=n_frames, landmarks=n_landmarks, reconstructed=reconstructed,
         reconstructed_fraction=round(reconstructed / max(total, 1), 6),
         median_reproj_error_px=None if median is None else round(median, 3))


# --- one time chunk (runs in a worker process) -------------------------------------------------------


@dataclass(frozen=True)
class ChunkTask:
    """Frames [start, stop) of the detections store at `source`; offsets: the store's offsets[:, start:stop+1]."""

    source: str
    start: int
    stop: int
    offsets: object
    rig: object
    n_landmarks: int
    settings: object
    suit: object


def triangulate_chunk(task: ChunkTask):
    """Read one chunk's detections and triangulate them -> FrameTracks with float32/int16 arrays."""
    import numpy as np

    from soma_cli.capture.tracks import FrameTracks, triangulate_frames
    from soma_cli.formats.store import open_store

    store = open_store(task.source, "detections")
    offsets = np.asarray(task.offsets)
    rows = read_rows(store, offsets, 0, offsets.shape[1] - 1, len(task.rig), Path(task.source), first_frame=task.start)
    result = triangulate_frames(rows, task.rig, task.n_landmarks, task.start, task.stop - task.start, task.settings,
                                task.suit)
    return FrameTracks(result.points.astype(np.float32), result.reproj_error.astype(np.float32),
                       result.n_views.astype(np.int16), result.counts)


# --- reading the detections store ------------------------------------------------------------------


def _check_options(gate, min_views, refine_iterations, min_score, chunk_frames) -> None:
    if not gate > 0 or math.isnan(gate):
        raise InputError(f"--gate must be a positive number of pixels (inf turns view rejection off), got {gate}")
    if min_views < 2:
        raise InputError(f"--min-views must be >= 2 (a point needs two cameras), got {min_views}")
    if refine_iterations < 0:
        raise InputError(f"--refine-iterations must be >= 0, got {refine_iterations}")
    if min_score is not None and not 0 <= min_score <= 1:
        raise InputError(f"--min-score must be between 0 and 1, got {min_score}")
    if chunk_frames < 1:
        raise InputError(f"--chunk-frames must be >= 1, got {chunk_frames}")


def _frame_count(store, source: Path) -> int:
    n_frames = store.attrs.get("n_frames")
    if isinstance(n_frames, bool) or not isinstance(n_frames, int) or n_frames < 0:
        raise InputError(f"{source}: attribute n_frames is {n_frames!r}; expected a whole number of frames")
    if n_frames == 0:
        raise InputError(f"{source}: the detections store has no frames; nothing to triangulate")
    return n_frames


def _calibration(store, source: Path, cameras: Path | None):
    """The rig in the store's camera order (the embedded calibration, or `cameras` matched by name)."""
    from soma_cli.capture.camera_model import CameraRig
    from soma_cli.formats.cameras import cameras_from_json_dict, load_cameras

    names = store.attrs.get("cameras")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise InputError(f"{source}: attribute cameras must be the list of camera names")
    if cameras is not None:
        rig = load_cameras(cameras)
        label = str(cameras)
    else:
        rig = cameras_from_json_dict(store.attrs.get("calibration"), f"{source}: embedded calibration")
        label = f"{source}: embedded calibration"
    missing = [n for n in names if n not in rig.names]
    if missing:
        raise InputError(f"{label}: has no camera {missing[0]!r} of the detections store; give a calibration of "
                         "the cameras that were detected (--cameras)")
    offsets_cameras = store["offsets"].shape[0]
    if offsets_cameras != len(names):
        raise InputError(f"{source}: {len(names)} camera names but offsets for {offsets_cameras} cameras; "
                         "the store is damaged, rerun soma detect")
    return CameraRig(tuple(rig[rig.index(n)] for n in names), up=rig.up, source=rig.source)


def _suit(store, source: Path):
    """The suit's markers from the embedded suit (attribute suit: the suit JSON object), or None."""
    import numpy as np

    from soma_cli.capture.tracks import SuitMarkers

    suit = store.attrs.get("suit")
    if suit is None:
        return None
    markers = suit.get("markers") if isinstance(suit, dict) else None
    try:
        ids = np.array([int(m["id"]) for m in markers], dtype=np.int64)
        instances = np.array([int(m.get("instance", 0)) for m in markers], dtype=np.int64)
    except (TypeError, KeyError, ValueError):
        raise InputError(f"{source}: the embedded suit (attribute suit) has no valid markers list of "
                         "{id, instance} objects; rerun soma detect") from None
    if ids.size == 0 or ids.min() < 0:
        raise InputError(f"{source}: the embedded suit has no markers, or a negative id; rerun soma detect")
    if 4 * ids.size != _landmark_count(store, source):
        raise InputError(f"{source}: the embedded suit has {ids.size} markers but the store "
                         f"{store.attrs.get('n_landmarks')} landmarks (4 per marker); the store is damaged, "
                         "rerun soma detect")
    return SuitMarkers(ids, instances)


def _landmark_count(store, source: Path) -> int:
    n_landmarks = store.attrs.get("n_landmarks")
    if isinstance(n_landmarks, bool) or not isinstance(n_landmarks, int) or n_landmarks < 1:
        raise InputError(f"{source}: attribute n_landmarks is {n_landmarks!r}; expected a positive whole number")
    return n_landmarks


def _reference(canonical: Path, n_landmarks: int):
    import numpy as np

    from soma_cli.formats.store import open_store

    store = open_store(canonical, "canonical")
    p_bind = store.read("p_bind").astype(np.float64)
    if p_bind.shape != (n_landmarks, 3):
        raise InputError(f"{canonical}: p_bind has {p_bind.shape[0]} landmarks, the detections {n_landmarks}; "
                         "give the canonical store of this suit")
    return p_bind


def read_rows(store, offsets, start: int, stop: int, n_cameras: int, source: Path, first_frame: int = 0):
    """The detections of frames [start, stop) of `offsets` (whose column 0 is frame `first_frame`): per
    camera, rows offsets[c, start]:offsets[c, stop]."""
    import numpy as np

    from soma_cli.capture.tracks import DetectionRows

    spans = [(int(offsets[c, start]), int(offsets[c, stop])) for c in range(n_cameras)]
    spans = [(a, b) for a, b in spans if b > a]
    merged: list[list[int]] = []
    for a, b in sorted(spans):
        if merged and merged[-1][1] == a:
            merged[-1][1] = b
        else:
            merged.append([a, b])

    def column(name, empty_shape):
        if not merged:
            return np.zeros(empty_shape)
        return np.concatenate([store[name][a:b] for a, b in merged])

    corners = column("corners", (0, 4, 2))
    rows = DetectionRows(camera=column("camera", (0,)), frame=column("frame", (0,)), marker=column("marker", (0,)),
                         marker_id=column("marker_id", (0,)), corners=corners, quality=column("quality", (0, 4)))
    first, last = first_frame + start, first_frame + stop - 1
    if rows.frame.size and (rows.frame.min() < first or rows.frame.max() > last):
        raise InputError(f"{source}: the rows offsets gives for frames {first}..{last} hold other frames; "
                         "the store is damaged, rerun soma detect")
    return rows


def _histogram_median(histogram) -> float:
    import numpy as np

    cumulative = np.cumsum(histogram)
    half = cumulative[-1] / 2
    index = int(np.searchsorted(cumulative, half))
    return (index + 0.5) * _ERROR_BIN_PX
