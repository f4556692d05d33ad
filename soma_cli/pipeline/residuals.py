"""The residuals stage: a shot's 3D tracks + the canonical store + its BVH motion -> a residuals store (paper 3.4).

The maths, the frame alignment and the resampling are in `soma_cli.body.residuals`; this module reads the
stores and the BVH, checks that they belong together, and writes the residuals store one time chunk at a time.

Parallel work: consecutive chunks are grouped into tasks (`residual_frames`, on local worker processes or
Dask workers). The parent reads only the BVH's header and where each frame line starts
(`BvhStream.frame_index`, 16 bytes a frame); a task reads the motion frames its chunks need from the file
and its frames of the tracks store, writes its chunks of the output store itself and returns only the
|delta| histogram and the visible count: the chunks are distinct files, so tasks never write the same one,
and the arrays do not travel back through the parent (or the scheduler). Each chunk is computed as a
one-process run computes it, so the store is the same bit for bit whatever the number of workers. With
`resume`, the parent records each finished task and its histogram in the partial store
(formats.store.TaskLog) and a rerun with the same inputs and parameters runs only the others.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

from soma_cli.errors import InputError
from soma_cli.pipeline.motion import (DEFAULT_BVH_UNITS, DEFAULT_SKELETON_TOLERANCE_M, check_motion_on_bind_skeleton,
                                     metres_per_unit)
from soma_cli.runtime import log
from soma_cli.runtime.parallel import OutputTask

TASK_LANDMARK_FRAMES = 1 << 17
"""Default work of one parallel task: landmark-frames (frames x landmarks), in whole chunks: a fraction of a
second of shot_residuals for 480 to 4,000 landmarks and 31 joints (benchmarks/results/history-from-docstrings.md)."""

DEFAULT_CHUNK_FRAMES = 256


def residuals(tracks: Path, canonical: Path, motion: Path, out: Path | None = None, *,
              bvh_units: str = DEFAULT_BVH_UNITS, offset: int = 0,
              skeleton_tolerance: float = DEFAULT_SKELETON_TOLERANCE_M, shot: str | None = None,
              chunk_frames: int = DEFAULT_CHUNK_FRAMES, task_frames: int | None = None, workers: int | None = None,
              scheduler: str | None = None, force: bool = False, resume: bool = False) -> dict:
    """Write the residuals store of the shot `tracks` (a tracks store) against `canonical` (the canonical store)
    posed by `motion` (a BVH on the bind skeleton, `bvh_units` a unit) -> the manifest (kind "residuals").
    out: default the tracks store's name with .residuals.zarr. Frame `offset` of the motion goes with track
    frame 0. Tasks of `task_frames` frames (default about TASK_LANDMARK_FRAMES landmark-frames) run on
    `workers` local processes or the Dask `scheduler`; the store is the same whatever their number. resume:
    keep an interrupted run's partial store and continue it.
    InputError (nothing written) when the inputs do not belong together or `out` exists without `force`."""
    import numpy as np

    from soma_cli.body import residuals as core
    from soma_cli.formats.bvh import AUTO_BVH_UNITS, bvh_units_to_metres
    from soma_cli.formats.bvh_stream import open_bvh_stream
    from soma_cli.formats.manifest import default_output
    from soma_cli.formats.store import create_store, open_store, resume_fingerprint
    from soma_cli.runtime.parallel import (absolute, chunk_tasks, close_output, open_output, run_tasks,
                                           scheduler_address)

    source, canonical_path = Path(tracks), Path(canonical)
    out = Path(out) if out is not None else default_output(source, "residuals")
    if out.exists() and not force:  # before the work; create_store checks again
        raise InputError(f"{out}: output exists; pass --force to replace it, or choose another --out")
    if str(bvh_units).strip().lower() != AUTO_BVH_UNITS:
        bvh_units_to_metres(bvh_units)  # a bad unit is an error before any reading
    track_store = open_store(source, "tracks")
    track_fps = _fps(track_store.attrs.get("fps"), source)
    canonical = open_store(canonical_path, "canonical")
    p_bind = canonical.read("p_bind").astype(np.float64)
    marker_weights = canonical.read("marker_weights").astype(np.float64)
    parents = canonical.read("joint_parents").astype(np.int64)
    bind_offsets = canonical.read("joint_offsets").astype(np.float64)
    bind_world = canonical.read("bind_transforms").astype(np.float64)
    joint_names = list(canonical.attrs["joint_names"])
    if len(joint_names) != len(parents):
        raise InputError(f"{canonical_path}: {len(joint_names)} joint names for {len(parents)} joints; rerun soma bind")
    n_track_frames, n_landmarks = track_store["points"].shape[:2]
    if n_landmarks != len(p_bind):
        raise InputError(f"{source}: {n_landmarks} landmarks, but the canonical store {canonical_path} binds "
                         f"{len(p_bind)} ({len(p_bind) // 4} markers); give the tracks and template of one suit")

    # the motion stays on disk: its header is checked here, each task reads its own frames (frame_index)
    stream = open_bvh_stream(motion)
    units_m, units_note = metres_per_unit(stream.header, motion, bvh_units, joint_names, parents, bind_offsets,
                              skeleton_tolerance)
    skeleton = check_motion_on_bind_skeleton(stream.header, motion, units_m, bvh_units, joint_names, parents,
                                             bind_offsets, skeleton_tolerance, canonical_path).skeleton
    root_axes = [k for k, axis in enumerate("XYZ") if f"{axis}position" in skeleton.channels[0]]

    alignment = core.align_frames(n_track_frames, track_fps, stream.n_frames, stream.fps, offset)
    if alignment.n_frames == 0:
        raise InputError(f"{motion}: its {stream.n_frames} frames at {stream.fps:.6g} Hz with --offset "
                         f"{offset} do not overlap the {n_track_frames} track frames at {track_fps:.6g} Hz of {source}")
    if alignment.n_frames < n_track_frames:
        log.info(f"{source}: track frames {alignment.track_start}..{alignment.track_stop - 1} of "
                 f"{n_track_frames} have a motion pose; only they are written")
    if alignment.resampled:
        log.info(f"{motion}: resampled from {stream.fps:.6g} Hz to the tracks' {track_fps:.6g} Hz")

    rest_rotations = core.rest_local_rotations(parents, bind_world)
    shot_name = shot or _shot_name(track_store, source)
    n_frames, n_joints = alignment.n_frames, len(parents)
    attrs = {"fps": track_fps, "shot": shot_name, "joint_names": joint_names,
             "track_frames": [alignment.track_start, alignment.track_stop], "motion": str(motion),
             "motion_fps": stream.fps, "motion_offset": int(offset), "resampled": bool(alignment.resampled),
             "bvh_units_m": units_m, "n_landmarks": int(n_landmarks),
             "canonical_digest": template_digest(canonical)}
    histogram = np.zeros(core.HISTOGRAM_BINS, dtype=np.int64)
    visible = 0
    step = min(chunk_frames, n_frames)
    if task_frames is None:
        task_frames = max(1, TASK_LANDMARK_FRAMES // max(n_landmarks, 1))
    fingerprint = resume_fingerprint({**attrs, "chunk_frames": step, "task_frames": task_frames,
                                      "skeleton_tolerance": skeleton_tolerance}, [source, canonical_path, motion])
    with create_store(out, "residuals", force=force, resume=resume, inputs=[source, canonical_path, motion],
                      attrs=attrs, fingerprint=fingerprint) as writer:
        writer.create_array("pose6d", (n_frames, n_joints, 6), chunks=(step, n_joints, 6))
        writer.create_array("root_translation", (n_frames, 3), chunks=(step, 3))
        writer.create_array("features", (n_frames, 9 * (n_joints - 1)), chunks=(step, max(9 * (n_joints - 1), 1)))
        writer.create_array("transforms", (n_frames, n_joints, 4, 4), chunks=(step, n_joints, 4, 4))
        writer.create_array("delta", (n_frames, n_landmarks, 3), chunks=(step, n_landmarks, 3))
        writer.create_array("mask", (n_frames, n_landmarks), chunks=(step, n_landmarks), fill_value=False)
        bind = BindPose(parents, bind_world, rest_rotations, p_bind, marker_weights, bind_offsets, root_axes)
        frame_index = stream.frame_index()
        token = open_output(writer.partial)
        tasks = []
        for start, stop in chunk_tasks(n_frames, step, task_frames):
            positions = alignment.motion_positions[start:stop]
            first = int(math.floor(positions[0]))
            last = min(int(math.ceil(positions[-1])) + 1, stream.n_frames)
            tasks.append(ResidualTask(absolute(source), absolute(writer.partial), token, start, stop, step,
                                      alignment.track_start, skeleton, stream.frame_time, first,
                                      replace(stream, path=Path(absolute(stream.path))),
                                      frame_index.range(first, last), units_m, positions, bind))
        finished = writer.task_log(len(tasks))
        pending = finished.pending()
        if writer.resumed:
            log.info(f"{out}: resuming, {len(tasks) - len(pending)} of {len(tasks)} tasks already done")
        for record in finished.results.values():
            histogram[np.asarray(record["bins"], dtype=np.int64)] += np.asarray(record["counts"], dtype=np.int64)
            visible += record["visible"]
        with log.progress("residuals", total=sum(tasks[i].stop - tasks[i].start for i in pending),
                          unit="frames") as advance:
            for position, (bins, counts, task_visible) in run_tasks(
                    residual_frames, [tasks[i] for i in pending], workers=workers,
                    scheduler=scheduler_address(scheduler)):
                index = pending[position]
                histogram[bins] += counts
                visible += task_visible
                finished.finish(index, {"bins": np.asarray(bins).tolist(), "counts": np.asarray(counts).tolist(),
                                        "visible": int(task_visible)})
                advance(tasks[index].stop - tasks[index].start)
        close_output(writer.partial)
        visible_fraction = visible / float(n_frames * n_landmarks) if n_landmarks else 0.0
        median_mm = core.histogram_median(histogram)
        writer.attrs.update({"visible_fraction": visible_fraction,
                             "median_delta_mm": None if math.isnan(median_mm) else median_mm})
    if visible == 0:
        log.warn(f"{out}: no landmark is visible in any frame (no track of a bound landmark)")
    if units_note:
        log.info(units_note)
    return dict(kind="residuals", path=str(out), frames=int(n_frames), landmarks=int(n_landmarks), shot=shot_name,
         track_frames=[alignment.track_start, alignment.track_stop], resampled=bool(alignment.resampled),
         visible_fraction=round(visible_fraction, 6),
         median_delta_mm=None if math.isnan(median_mm) else round(median_mm, 3))


# --- one task: frames [start, stop) of the residuals store (runs in a worker process) ------------------


@dataclass(frozen=True)
class BindPose:
    """The canonical template's arrays a task needs (float64; see shot_residuals and bind_local_translations)."""

    parents: object
    bind_world: object
    rest_rotations: object
    p_bind: object
    marker_weights: object
    bind_offsets: object
    root_axes: list


@dataclass(frozen=True)
class ResidualTask(OutputTask):
    """Residual frames [start, stop), chunk by chunk (the output's chunks), from track frames track_start +
    start.. of the tracks store at `source`, into the store being written (OutputTask). The task reads the BVH
    frames first.. that its positions (motion frame positions of its residual frames, `align_frames`) reach:
    `motion_frames` of the file behind `motion`, in file units (`units_m` metres each); `skeleton` is in
    metres."""

    track_start: int
    skeleton: object
    frame_time: float
    first: int
    motion: object
    motion_frames: object
    units_m: float
    positions: object
    bind: BindPose


RESIDUAL_ARRAYS = ("pose6d", "root_translation", "features", "transforms", "delta", "mask")


def residual_frames(task: ResidualTask):
    """Worker: compute and write one task's chunks -> (histogram bins, their counts, visible count): the
    non-empty bins of its `residual_histogram` and the number of visible (landmark, frame) pairs."""
    import numpy as np

    from soma_cli.body import residuals as core
    from soma_cli.formats.bvh import Motion
    from soma_cli.formats.store import open_store
    from soma_cli.runtime.parallel import output_array

    track_store = open_store(task.source, "tracks")
    arrays = {name: output_array(task.output, name, task.token) for name in RESIDUAL_ARRAYS}
    bind = task.bind
    motion_values = task.motion.read_range(task.motion_frames).scaled(task.units_m).values
    histogram = np.zeros(core.HISTOGRAM_BINS, dtype=np.int64)
    visible = 0
    for start in range(task.start, task.stop, task.chunk_frames):
        stop = min(start + task.chunk_frames, task.stop)
        positions = task.positions[start - task.start:stop - task.start]
        # the chunk's window of motion frames, as a one-process run cuts it (the task's values end where the
        # last chunk's window ends: at the BVH's last frame or before)
        first = int(math.floor(positions[0]))
        last = min(int(math.ceil(positions[-1])) + 1, task.first + len(motion_values))
        window = Motion(task.skeleton, task.frame_time, motion_values[first - task.first:last - task.first])
        rotations, translations = core.sample_motion(window.local_rotations(), window.local_translations(),
                                                     positions - first)
        translations = core.bind_local_translations(translations, task.skeleton.offsets, bind.bind_offsets,
                                                    bind.root_axes)
        observed = track_store["points"][task.track_start + start:task.track_start + stop]
        chunk = core.shot_residuals(observed, rotations, translations, bind.parents, bind.bind_world,
                                    bind.rest_rotations, bind.p_bind, bind.marker_weights)
        for name, array in arrays.items():
            array[start:stop] = getattr(chunk, name).astype(array.dtype)
        histogram += core.residual_histogram(chunk.delta, chunk.mask)
        visible += int(chunk.mask.sum())
    bins = np.flatnonzero(histogram)
    return bins, histogram[bins], visible


def template_digest(canonical_store) -> str:
    """The digest of the canonical template (soma_cli.model.checkpoint.canonical_digest), recorded so that
    soma train can refuse residuals made with another subject's template that happens to share the suit and
    the skeleton."""
    from soma_cli.formats.residual_source import canonical_arrays
    from soma_cli.model.checkpoint import canonical_digest

    return canonical_digest(canonical_arrays(canonical_store))


def _fps(value, source: Path) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise InputError(f"{source}: attribute fps is {value!r}; expected the frame rate in Hz (a positive number)")
    return float(value)


def _shot_name(store, source: Path) -> str:
    name = store.attrs.get("shot")
    if isinstance(name, str) and name:
        return name
    return Path(str(source).rstrip("/")).name.split(".")[0] or "shot"
