"""The triangulate stage: a detections store -> a tracks store of 3D landmarks (paper Sec. 3.3, Eq. 1).

The capture is cut into time chunks (`chunk_frames`: what is in memory at a time, and the output's zarr
chunk), grouped into tasks of whole chunks (`task_frames`, `ChunkTask`), each triangulated chunk by chunk
by `triangulate_chunk` on a local worker process or a Dask worker from the rows the store's offsets give
for its frames; the parent writes the points and sums the counts. Reprojection errors are summarised with
a histogram, as the median of a long capture's errors would not fit in memory. With `resume`, each
finished task is recorded in the partial store (formats.store.TaskLog, with its counts and histogram) and
a rerun with the same inputs and parameters redoes only the others.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from soma_cli.capture.tracks import DEFAULT_CHUNK_FRAMES
from soma_cli.capture.triangulation import DEFAULT_GATE_PX, DEFAULT_MIN_VIEWS, DEFAULT_REFINE_ITERATIONS
from soma_cli.errors import InputError
from soma_cli.runtime import log

_ERROR_BIN_PX = 0.01  # the histogram's bins: 0.01 px up to 1000 px
_ERROR_BINS = 100_000
OPENPOSE_DICTIONARY = "openpose"  # the dictionary attribute of imported OpenPose keypoints (soma detect --openpose)


def triangulate(detections: Path | None = None, *, out: Path | None = None, force: bool = False,
                cameras: Path | None = None, canonical: Path | None = None, undistort: bool = True,
                gate: float = DEFAULT_GATE_PX, min_views: int = DEFAULT_MIN_VIEWS,
                refine_iterations: int = DEFAULT_REFINE_ITERATIONS, weighted: bool = False,
                min_score: float | None = None, chunk_frames: int = DEFAULT_CHUNK_FRAMES,
                task_frames: int | None = None, workers: int | None = None, scheduler: str | None = None,
                resume: bool = False) -> dict:
    """Triangulate a detections store into a tracks store -> its manifest record {"kind": "tracks", "path",
    "frames", "landmarks", "landmarks_in_play", "reconstructed", "reconstructed_fraction",
    "median_reproj_error_px"}; the fraction is over the landmarks in play (the suit's, else the ids detected).

    detections: the store (None: the last detections manifest line on stdin). out: None for beside it
    (shot.detections.zarr -> shot.tracks.zarr). cameras: a calibration to use instead of the embedded one.
    canonical: a canonical store whose bind-pose landmarks tell apart the copies of repeated ids. gate:
    pixels (inf: no view rejection). task_frames: frames per parallel task, rounded up to whole chunks
    (None: one chunk); the store does not depend on it. resume: keep an interrupted run's partial store and
    continue it. The others are `soma triangulate`'s options of the same names.
    """
    import numpy as np

    from soma_cli.capture import tracks as tracks_core
    from soma_cli.formats.manifest import default_output, input_path
    from soma_cli.formats.store import create_store, open_store, resume_fingerprint
    from soma_cli.runtime.parallel import absolute, chunk_tasks, run_tasks, scheduler_address

    source = input_path(detections, "detections", "detections store")
    cameras = None if cameras is None else Path(cameras)
    canonical = None if canonical is None else Path(canonical)
    _check_options(gate, min_views, refine_iterations, min_score, chunk_frames)
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    if task_frames is not None and task_frames < 1:
        raise InputError(f"--task-frames must be >= 1, got {task_frames}")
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
    out = Path(out) if out is not None else default_output(source, "tracks")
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
    tasks = [ChunkTask(absolute(source), start, stop, offsets[:, start:stop + 1], rig, n_landmarks, settings, suit,
                       chunk_frames)
             for start, stop in chunk_tasks(n_frames, chunk_frames, task_frames or chunk_frames)]
    fingerprint = resume_fingerprint({**parameters, "task_frames": task_frames or chunk_frames},
                                     [p for p in (source, cameras, canonical) if p is not None])
    with create_store(out, "tracks", force=force, resume=resume, inputs=inputs, attrs=store_attrs,
                      fingerprint=fingerprint) as writer:
        chunks = (min(chunk_frames, n_frames), n_landmarks)
        points_out = writer.create_array("points", (n_frames, n_landmarks, 3), chunks=chunks + (3,),
                                         fill_value=np.nan)
        error_out = writer.create_array("reproj_error", (n_frames, n_landmarks), chunks=chunks, fill_value=np.nan)
        views_out = writer.create_array("n_views", (n_frames, n_landmarks), chunks=chunks, fill_value=0)
        finished = writer.task_log(len(tasks))
        pending = finished.pending()
        if writer.resumed:
            log.info(f"{out}: resuming, {len(tasks) - len(pending)} of {len(tasks)} tasks already done")
        for record in finished.results.values():
            for name, value in record["counts"].items():
                counts[name] += value
            histogram[np.asarray(record["bins"], dtype=np.int64)] += np.asarray(record["bin_counts"], dtype=np.int64)
            reconstructed += sum(record["bin_counts"])
        if workers is None and scheduler_address(scheduler) is None and pending:
            workers = _workers_for_memory(offsets, n_frames, chunk_frames, len(pending))
        with log.progress("triangulating", total=sum(tasks[i].stop - tasks[i].start for i in pending),
                          unit="frames") as advance:
            for position, result in run_tasks(triangulate_chunk, [tasks[i] for i in pending], workers=workers,
                                              scheduler=scheduler_address(scheduler)):
                index = pending[position]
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
                task_histogram = np.bincount(np.minimum((errors / _ERROR_BIN_PX).astype(np.int64), _ERROR_BINS),
                                             minlength=_ERROR_BINS + 1)
                histogram += task_histogram
                bins = np.flatnonzero(task_histogram)
                finished.finish(index, {"counts": {name: int(value) for name, value in result.counts.items()},
                                        "bins": bins.tolist(), "bin_counts": task_histogram[bins].tolist()})
                advance(stop - start)
        writer.attrs["triangulation_counts"] = counts

    if counts["repeated_without_reference"]:
        why = "pass --canonical to tell their copies apart" if suit is not None else \
            "the store embeds no suit (attribute suit) saying which markers carry them; rerun soma detect with --suit"
        log.warn(f"{source}: {counts['repeated_without_reference']} detections of marker ids printed more than "
                 f"once on the suit were not used: {why}")
    # the landmarks in play: the suit's, or without a suit the ids ever detected (not the whole dictionary)
    if suit is not None:
        in_play, of_what = n_landmarks, "of the suit's landmarks"
    else:
        marker = store.read("marker")
        in_play, of_what = 4 * int(np.unique(marker[marker >= 0]).size), "of the ids ever detected (no suit)"
    total = n_frames * in_play
    median = _histogram_median(histogram) if reconstructed else None
    log.info(f"{out}: {reconstructed} of {total} point-frames {of_what} reconstructed "
             f"({100 * reconstructed / max(total, 1):.1f}%), median reprojection error "
             f"{'-' if median is None else f'{median:.2f} px'}")
    return {"kind": "tracks", "path": str(out), "frames": n_frames, "landmarks": n_landmarks,
            "landmarks_in_play": in_play, "reconstructed": reconstructed,
            "reconstructed_fraction": round(reconstructed / max(total, 1), 6),
            "median_reproj_error_px": None if median is None else round(median, 3)}



def _workers_for_memory(offsets, n_frames: int, chunk_frames: int, n_tasks: int) -> int | None:
    """The default worker count (None) unless fewer workers must share the memory available: each holds one
    chunk at a time, the largest estimated by capture.tracks.chunk_memory_bytes (runtime.memory's rule)."""
    import numpy as np

    from soma_cli.capture.tracks import chunk_memory_bytes
    from soma_cli.runtime.memory import available_memory_bytes, workers_within_memory
    from soma_cli.runtime.parallel import default_workers

    bounds = np.r_[np.arange(0, n_frames, chunk_frames), n_frames]
    largest = int(np.max(np.sum(np.diff(offsets[:, bounds], axis=1), axis=0)))
    wanted, available = default_workers(n_tasks), available_memory_bytes()
    count = workers_within_memory(wanted, chunk_memory_bytes(largest), available)
    if count == wanted:
        return None
    log.info(f"triangulating with {count} workers, not {wanted}: a chunk of {largest} detections takes "
             f"~{chunk_memory_bytes(largest) / 1e9:.1f} GB and {available / 1e9:.1f} GB are available")
    return count


# --- one time chunk (runs in a worker process) -------------------------------------------------------


@dataclass(frozen=True)
class ChunkTask:
    """Frames [start, stop) of the detections store at `source`, triangulated `chunk_frames` at a time (start
    is a multiple); offsets: the store's offsets[:, start:stop+1]."""

    source: str
    start: int
    stop: int
    offsets: object
    rig: object
    n_landmarks: int
    settings: object
    suit: object
    chunk_frames: int


def triangulate_chunk(task: ChunkTask):
    """Read one task's detections and triangulate them chunk by chunk (so that the result is the same whatever
    the chunks per task) -> FrameTracks with float32/int16 arrays."""
    import numpy as np

    from soma_cli.capture.tracks import COUNT_NAMES, FrameTracks, triangulate_frames
    from soma_cli.formats.store import open_store

    store = open_store(task.source, "detections")
    offsets = np.asarray(task.offsets)
    parts, counts = [], dict.fromkeys(COUNT_NAMES, 0)
    for start in range(task.start, task.stop, task.chunk_frames):
        stop = min(start + task.chunk_frames, task.stop)
        rows = read_rows(store, offsets, start - task.start, stop - task.start, len(task.rig), Path(task.source),
                         first_frame=task.start)
        result = triangulate_frames(rows, task.rig, task.n_landmarks, start, stop - start, task.settings, task.suit)
        parts.append(result)
        for name, value in result.counts.items():
            counts[name] += value
    return FrameTracks(np.concatenate([r.points for r in parts]).astype(np.float32),
                       np.concatenate([r.reproj_error for r in parts]).astype(np.float32),
                       np.concatenate([r.n_views for r in parts]).astype(np.int16), counts)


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
