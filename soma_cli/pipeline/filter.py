"""The filter stage: the paper's 3D marker refinement of a tracks store (supplementary, "Marker Refinement").

Parallel work: the frames are cut into tasks of whole output chunks (`chunk_frames`), each read with the
frames of context the filter needs (the halo, computed once here from the settings and carried by the
task). A task (`filter_frames`, on a local worker process or a Dask worker) writes its chunks of the
output store itself and returns only its counts: the chunks are distinct, so tasks never write the same
file, and the points do not travel back through the parent (or the scheduler). Each chunk is computed
exactly as a one-process run computes it, so the store is the same bit for bit whatever the number of
workers. With `resume`, the parent records each finished task and its counts in the partial store
(formats.store.TaskLog) and a rerun with the same input and parameters runs only the others.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from soma_cli.capture.gaps import PAPER_MAX_GAP
from soma_cli.capture.tracks import DEFAULT_MEDIAN_WINDOW, DEFAULT_NEIGHBOURS, DEFAULT_OUTLIER_THRESHOLD_M
from soma_cli.errors import InputError
from soma_cli.runtime import log
from soma_cli.runtime.parallel import OutputTask

DEFAULT_CHUNK_FRAMES = 256
TASK_LANDMARK_FRAMES = 1 << 16
"""Default work of one parallel task: landmark-frames (frames x landmarks), in whole chunks: a fraction of a
second to a second of filtering (benchmarks/results/history-from-docstrings.md), so that the task overhead
is small; the default chunk alone is more for a suit of 60 markers or more, and then every chunk is a task."""

# the option of each FilterSettings field, for messages
OPTION_OF_SETTING = {"window": "--window", "max_gap": "--max-gap", "neighbours": "--neighbours",
                     "outlier_threshold_m": "--outlier-threshold"}


def filter_tracks(tracks: Path | None = None, *, out: Path | None = None, force: bool = False,
                  consensus: bool = True, neighbours: int = DEFAULT_NEIGHBOURS,
                  outlier_threshold: float = DEFAULT_OUTLIER_THRESHOLD_M, gap_fill: bool = True,
                  max_gap: int = PAPER_MAX_GAP, median: bool = True, window: int = DEFAULT_MEDIAN_WINDOW,
                  chunk_frames: int = DEFAULT_CHUNK_FRAMES, task_frames: int | None = None,
                  workers: int | None = None, scheduler: str | None = None, resume: bool = False) -> dict:
    """Refine a tracks store (motion consensus, 3D gap filling, temporal median) into a new one -> its
    manifest record {"kind": "tracks", "path", "frames", "landmarks", "removed_points",
    "removed_marker_frames", "filled_points", "median_changed_points"}.

    tracks: the store (None: the last tracks manifest line on stdin). out: None for shot.filtered.tracks.zarr
    beside it. outlier_threshold: tau_out in metres; max_gap: tau_max in frames; window: the median's odd
    window. task_frames: frames per parallel task (None: about TASK_LANDMARK_FRAMES landmark-frames).
    resume: keep an interrupted run's partial store and continue it. The others are `soma filter`'s options of the same names.
    """
    import numpy as np

    from soma_cli.capture import tracks as tracks_core
    from soma_cli.capture.filters import markers_of_landmarks
    from soma_cli.formats.manifest import default_output, input_path
    from soma_cli.formats.store import create_store, open_store, resume_fingerprint
    from soma_cli.runtime.parallel import (absolute, chunk_tasks, close_output, open_output, run_tasks,
                                           scheduler_address)

    source = input_path(tracks, "tracks", "tracks store")
    try:
        settings = tracks_core.FilterSettings(consensus=consensus, outlier_threshold_m=outlier_threshold,
                                              neighbours=neighbours, gap_fill=gap_fill, max_gap=max_gap,
                                              median=median, window=window)
    except tracks_core.SettingError as error:
        raise InputError(f"{OPTION_OF_SETTING[error.name]} {error.rule}, got {error.value}") from None
    if chunk_frames < 1:
        raise InputError(f"--chunk-frames must be >= 1, got {chunk_frames}")
    store = open_store(source, "tracks")
    n_frames, n_landmarks = store["points"].shape[:2]
    if consensus and n_landmarks % tracks_core.CORNERS_PER_MARKER:
        raise InputError(f"{source}: {n_landmarks} landmarks are not 4 corners per marker; the consensus filter "
                         "needs whole markers (--no-consensus to skip it)")
    halo = tracks_core.refine_tracks_halo(settings)
    marker_of_landmark = markers_of_landmarks(n_landmarks) if consensus else None
    out = Path(out) if out is not None else _default_output(source, default_output)

    steps = []
    if consensus:
        steps.append({"step": "consensus", "outlier_threshold_m": outlier_threshold, "neighbours": neighbours})
    if gap_fill:
        steps.append({"step": "gap_fill", "max_gap": max_gap})
    if median:
        steps.append({"step": "median", "window": window})
    counts = dict.fromkeys(FILTER_COUNTS, 0)

    attrs = {key: value for key, value in store.attrs.items()
             if key not in ("soma_kind", "soma_version", "created_by", "inputs", "soma_complete",
                            "soma_fingerprint", "filter_log")}
    log_entries = list(store.attrs.get("filter_log") or [])
    step = min(chunk_frames, n_frames) or 1
    if task_frames is None:
        task_frames = max(1, TASK_LANDMARK_FRAMES // max(n_landmarks, 1))
    fingerprint = resume_fingerprint({"steps": steps, "chunk_frames": step, "task_frames": task_frames}, [source])
    with create_store(out, "tracks", force=force, resume=resume, inputs=[source], attrs=attrs,
                      fingerprint=fingerprint) as writer:
        chunks = (step, n_landmarks)
        writer.create_array("points", (n_frames, n_landmarks, 3), chunks=chunks + (3,), fill_value=np.nan)
        writer.create_array("reproj_error", (n_frames, n_landmarks), chunks=chunks, fill_value=np.nan)
        writer.create_array("n_views", (n_frames, n_landmarks), chunks=chunks, fill_value=0)
        writer.create_array("changed", (n_frames, n_landmarks), chunks=chunks, fill_value=0)
        token = open_output(writer.partial)
        tasks = [FilterTask(absolute(source), absolute(writer.partial), token, start, stop, step, settings, halo,
                            marker_of_landmark, "changed" in store)
                 for start, stop in chunk_tasks(n_frames, step, task_frames)]
        finished = writer.task_log(len(tasks))
        pending = finished.pending()
        if writer.resumed:
            log.info(f"{out}: resuming, {len(tasks) - len(pending)} of {len(tasks)} tasks already done")
        for task_counts in finished.results.values():
            for name in FILTER_COUNTS:
                counts[name] += task_counts[name]
        with log.progress("filtering", total=sum(tasks[i].stop - tasks[i].start for i in pending),
                          unit="frames") as advance:
            for position, task_counts in run_tasks(filter_frames, [tasks[i] for i in pending], workers=workers,
                                                   scheduler=scheduler_address(scheduler)):
                index = pending[position]
                for name in FILTER_COUNTS:
                    counts[name] += task_counts[name]
                finished.finish(index, task_counts)
                advance(tasks[index].stop - tasks[index].start)
        close_output(writer.partial)
        for entry in steps:
            entry["changed_points"] = {"consensus": counts["removed_points"], "gap_fill": counts["filled_points"],
                                       "median": counts["median_changed_points"]}[entry["step"]]
        writer.attrs["filter_log"] = log_entries + [{"steps": steps}]

    log.info(f"{out}: {counts['removed_marker_frames']} marker-frames removed by consensus, "
             f"{counts['filled_points']} points gap-filled, {counts['median_changed_points']} moved by the median")
    return {"kind": "tracks", "path": str(out), "frames": n_frames, "landmarks": n_landmarks, **counts}



# --- one task: frames [start, stop) (runs in a worker process) ---------------------------------------

FILTER_COUNTS = ("removed_points", "removed_marker_frames", "filled_points", "median_changed_points")


@dataclass(frozen=True)
class FilterTask(OutputTask):
    """Refine frames [start, stop) of the tracks store at `source` into the store being written (OutputTask),
    chunk by chunk (the output's chunks), each read with `halo` (frames before, after: `refine_tracks_halo` of
    `settings`) of context."""

    settings: object
    halo: tuple
    marker_of_landmark: object
    has_changed: bool


def filter_frames(task: FilterTask) -> dict:
    """Worker: refine and write one task's chunks -> {name: count} for FILTER_COUNTS.

    Each chunk is read with the task's halo and trimmed back (as soma_cli.capture.filters.apply_chunked
    does), so the chunks equal filtering the whole capture."""
    import numpy as np

    from soma_cli.capture import tracks as tracks_core
    from soma_cli.capture.filters import apply_chunked
    from soma_cli.formats.store import open_store
    from soma_cli.runtime.parallel import output_array

    store = open_store(task.source, "tracks")
    n_frames = store["points"].shape[0]
    outputs = {name: output_array(task.output, name, task.token)
               for name in ("points", "reproj_error", "n_views", "changed")}
    counts = dict.fromkeys(FILTER_COUNTS, 0)

    def read(start: int, stop: int):
        return store["points"][start:stop]

    def refine(block):
        return tracks_core.refine_tracks(block, task.settings, task.marker_of_landmark)

    for start, stop, (points, changed) in apply_chunked(refine, read, n_frames, task.chunk_frames, task.halo,
                                                         frames=(task.start, task.stop)):
        error = store["reproj_error"][start:stop]
        views = store["n_views"][start:stop]
        no_observation = ~np.all(np.isfinite(points), axis=2) | ((changed & tracks_core.CHANGED_GAP_FILLED) > 0)
        outputs["points"][start:stop] = points.astype(np.float32)
        outputs["reproj_error"][start:stop] = np.where(no_observation, np.nan, error)
        outputs["n_views"][start:stop] = np.where(no_observation, 0, views)
        previous = store["changed"][start:stop] if task.has_changed else 0
        outputs["changed"][start:stop] = changed | previous
        removed = (changed & tracks_core.CHANGED_CONSENSUS) > 0
        counts["removed_points"] += int(np.count_nonzero(removed))
        if task.settings.consensus:
            counts["removed_marker_frames"] += int(np.count_nonzero(
                removed.reshape(removed.shape[0], -1, tracks_core.CORNERS_PER_MARKER).any(axis=2)))
        counts["filled_points"] += int(np.count_nonzero(changed & tracks_core.CHANGED_GAP_FILLED))
        counts["median_changed_points"] += int(np.count_nonzero(changed & tracks_core.CHANGED_MEDIAN))
    return counts


def _default_output(source: Path, default_output) -> Path:
    """shot.tracks.zarr -> shot.filtered.tracks.zarr (the input's name must not be reused)."""
    plain = default_output(source, "tracks")
    return plain.with_name(plain.name[: -len(".tracks.zarr")] + ".filtered.tracks.zarr")
