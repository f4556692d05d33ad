"""`soma filter`: the paper's 3D marker refinement of a tracks store (supplementary, "Marker Refinement").

Parallel work: the frames are cut into tasks of whole output chunks (`--chunk-frames`), each read with the
frames of context the filter needs. A task (`filter_frames`, on a local worker process or a Dask worker)
writes its chunks of the output store itself and returns only its counts: the chunks are distinct, so
tasks never write the same file, and the points do not travel back through the parent (or the scheduler).
Each chunk is computed exactly as a one-process run computes it, so the store is the same bit for bit
whatever the number of workers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import typer

from soma_cli.commands.options import scheduler_option, workers_option
from soma_cli.errors import InputError
from soma_cli.runtime import log

TASK_LANDMARK_FRAMES = 1 << 16
"""Default work of one parallel task: landmark-frames (frames x landmarks), in whole chunks. The filter runs
60,000-190,000 landmark-frames/s (480 to 4,000 landmarks, measured), so this is 0.3-1 s, and the default
chunk of 256 frames alone is more for a suit of 60 markers or more: then every chunk is a task."""


def filter(  # noqa: A001 - the subcommand's name
    tracks: Optional[Path] = typer.Argument(
        None, help="A tracks store (from soma triangulate or soma filter). Omitted: the last tracks manifest "
                   "line on stdin.", show_default=False),
    out: Optional[Path] = typer.Option(
        None, "--out", "-o", help="Output tracks store. Default: the input's name with .filtered.tracks.zarr "
                                  "(shot.tracks.zarr -> shot.filtered.tracks.zarr).", show_default=False),
    force: bool = typer.Option(False, "--force", help="Replace the output if it exists."),
    consensus: bool = typer.Option(True, "--consensus/--no-consensus", help="Run the local motion consensus filter."),
    neighbours: int = typer.Option(8, "--neighbours", metavar="K",
                                   help="Neighbouring markers compared by the consensus filter."),
    outlier_threshold: float = typer.Option(
        0.02, "--outlier-threshold", metavar="M",
        help="tau_out, metres: a marker whose frame-to-frame motion differs from its neighbours' median motion "
             "by more is removed from that frame."),
    gap_fill: bool = typer.Option(True, "--gap-fill/--no-gap-fill", help="Fill short gaps by 3D linear interpolation."),
    max_gap: int = typer.Option(2, "--max-gap", metavar="FRAMES", help="Longest gap filled (the paper's tau_max)."),
    median: bool = typer.Option(True, "--median/--no-median", help="Run the temporal median filter."),
    window: int = typer.Option(5, "--window", metavar="FRAMES", help="Median window, an odd number of frames."),
    chunk_frames: int = typer.Option(256, "--chunk-frames", metavar="N",
                                     help="Frames per time chunk (memory, and the output's zarr chunk)."),
    task_frames: Optional[int] = typer.Option(
        None, "--task-frames", metavar="N", min=1, show_default=False,
        help="Frames per parallel task, rounded up to whole chunks. Default: enough chunks for about "
             f"{TASK_LANDMARK_FRAMES:,} landmark-frames (frames x landmarks)."),
    workers: Optional[int] = workers_option("tasks"),
    scheduler: Optional[str] = scheduler_option("tasks", "the input store and the output folder"),
) -> None:
    """Refine 3D landmark tracks as the paper's supplementary material does ("Marker Refinement").

    Three steps, each of which can be switched off, run in this order:

    - Local motion consensus (`--consensus`): for every frame t and marker m, the displacement of
      m's centroid (mean of its corners) since frame t - 1 is compared with the median displacement of
      its K nearest markers in frame t - 1 (`--neighbours`, k-d tree); when they differ by more than
      tau_out (`--outlier-threshold`) all corners of m are removed from frame t. The default, 2 cm,
      is set for 25 Hz captures: neighbours on one patch of skin move together up to its rotation,
      about a centimetre per frame in fast exercises, while a wrong reconstruction (a misread id, a
      wrong copy of a repeated id) jumps by a marker's size or more.
    - 3D linear interpolation (`--gap-fill`): a run of at most tau_max missing frames (`--max-gap`,
      the paper's 2) between two valid frames t1 < t2 is filled with
      x_t = ((t2 - t) x_t1 + (t - t1) x_t2) / (t2 - t1).
    - Temporal median (`--median`): each coordinate becomes the median over a centred window of w
      frames (`--window`, odd, default 5) of the valid samples; the window shrinks symmetrically at
      the ends of the capture and missing samples stay missing.

    Consensus runs first, on the triangulated points, where an outlier is one clean jump; its holes
    are then closed by the interpolation and neither step feeds an outlier to the median, which runs
    last. (The consensus filter also removes the frame after a one-frame spike, whose jump back
    disagrees as well; interpolation restores it when the hole is at most `--max-gap` frames long.)

    The capture is processed `--chunk-frames` frames at a time, each chunk read with the frames of
    context the three steps need (1 + max_gap + (w - 1) / 2 before, max_gap + (w - 1) / 2 after), so
    the result equals filtering the whole capture at once.

    Parallel work. Consecutive chunks are grouped into tasks (`--task-frames`) that run on local
    processes (`--workers`) or on a Dask cluster (`--scheduler`); each task writes its own chunks of
    the output store, so on a cluster the output folder must be shared (the same path on every worker),
    as the input is. The store is the same, bit for bit, whatever the number of workers.

    The output tracks store has the input's arrays with the refined points and a `changed` bit mask
    (T, L): 1 gap filled, 2 moved by the median, 4 removed by the consensus filter (OR-ed with the
    input's mask, when it has one). Interpolated and removed points have no reprojection error (NaN)
    and no views (0); points moved by the median keep those of their triangulation. The attribute
    filter_log lists the steps of every filter run that made the store, with the number of points each
    changed; the manifest line gives the same counts.
    """
    import numpy as np

    from soma_cli.capture import tracks as tracks_core
    from soma_cli.capture.filters import markers_of_landmarks
    from soma_cli.formats.manifest import default_output, emit, input_path
    from soma_cli.formats.store import create_store, open_store
    from soma_cli.runtime.parallel import (absolute, chunk_tasks, close_output, open_output, run_tasks,
                                           scheduler_address)

    source = input_path(tracks, "tracks", "tracks store")
    if window < 1 or window % 2 == 0:
        raise InputError(f"--window must be an odd number of frames >= 1 (the median is centred), got {window}")
    if max_gap < 0:
        raise InputError(f"--max-gap must be >= 0 frames, got {max_gap}")
    if neighbours < 1:
        raise InputError(f"--neighbours must be >= 1, got {neighbours}")
    if not outlier_threshold > 0 or math.isinf(outlier_threshold):
        raise InputError(f"--outlier-threshold must be a positive number of metres, got {outlier_threshold}")
    if chunk_frames < 1:
        raise InputError(f"--chunk-frames must be >= 1, got {chunk_frames}")
    store = open_store(source, "tracks")
    n_frames, n_landmarks = store["points"].shape[:2]
    if consensus and n_landmarks % tracks_core.CORNERS_PER_MARKER:
        raise InputError(f"{source}: {n_landmarks} landmarks are not 4 corners per marker; the consensus filter "
                         "needs whole markers (--no-consensus to skip it)")
    settings = tracks_core.FilterSettings(consensus=consensus, outlier_threshold_m=outlier_threshold,
                                          neighbours=neighbours, gap_fill=gap_fill, max_gap=max_gap,
                                          median=median, window=window)
    marker_of_landmark = markers_of_landmarks(n_landmarks) if consensus else None
    out = out or _default_output(source, default_output)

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
    with create_store(out, "tracks", force=force, inputs=[source], attrs=attrs) as writer:
        chunks = (step, n_landmarks)
        writer.create_array("points", (n_frames, n_landmarks, 3), chunks=chunks + (3,), fill_value=np.nan)
        writer.create_array("reproj_error", (n_frames, n_landmarks), chunks=chunks, fill_value=np.nan)
        writer.create_array("n_views", (n_frames, n_landmarks), chunks=chunks, fill_value=0)
        writer.create_array("changed", (n_frames, n_landmarks), chunks=chunks, fill_value=0)
        token = open_output(writer.partial)
        tasks = [FilterTask(absolute(source), absolute(writer.partial), token, start, stop, step, settings,
                            marker_of_landmark, "changed" in store)
                 for start, stop in chunk_tasks(n_frames, step, task_frames)]
        with log.progress("filtering", total=n_frames, unit="frames") as advance:
            for index, task_counts in run_tasks(filter_frames, tasks, workers=workers,
                                                scheduler=scheduler_address(scheduler)):
                for name in FILTER_COUNTS:
                    counts[name] += task_counts[name]
                advance(tasks[index].stop - tasks[index].start)
        close_output(writer.partial)
        for entry in steps:
            entry["changed_points"] = {"consensus": counts["removed_points"], "gap_fill": counts["filled_points"],
                                       "median": counts["median_changed_points"]}[entry["step"]]
        writer.attrs["filter_log"] = log_entries + [{"steps": steps}]

    log.info(f"{out}: {counts['removed_marker_frames']} marker-frames removed by consensus, "
             f"{counts['filled_points']} points gap-filled, {counts['median_changed_points']} moved by the median")
    emit("tracks", out, frames=n_frames, landmarks=n_landmarks, **counts)


# --- one task: frames [start, stop) (runs in a worker process) ---------------------------------------

FILTER_COUNTS = ("removed_points", "removed_marker_frames", "filled_points", "median_changed_points")


@dataclass(frozen=True)
class FilterTask:
    """Refine frames [start, stop) of the tracks store at `source` into the store being written at `output`
    (its partial path; by the run `token`), chunk by chunk (`chunk_frames`, the output's chunk length; start
    is a multiple)."""

    source: str
    output: str
    token: str
    start: int
    stop: int
    chunk_frames: int
    settings: object
    marker_of_landmark: object
    has_changed: bool


def filter_frames(task: FilterTask) -> dict:
    """Worker: refine and write one task's chunks -> {name: count} for FILTER_COUNTS.

    Each chunk is read with the halo of `refine_tracks_halo` and trimmed back (as
    soma_cli.capture.filters.apply_chunked does), so the chunks equal filtering the whole capture."""
    import numpy as np

    from soma_cli.capture import tracks as tracks_core
    from soma_cli.capture.filters import apply_chunked
    from soma_cli.formats.store import open_store
    from soma_cli.runtime.parallel import output_array

    store = open_store(task.source, "tracks")
    n_frames = store["points"].shape[0]
    halo = tracks_core.refine_tracks_halo(task.settings)
    outputs = {name: output_array(task.output, name, task.token)
               for name in ("points", "reproj_error", "n_views", "changed")}
    counts = dict.fromkeys(FILTER_COUNTS, 0)

    def read(start: int, stop: int):
        return store["points"][start:stop]

    def refine(block):
        return tracks_core.refine_tracks(block, task.settings, task.marker_of_landmark)

    for start, stop, (points, changed) in apply_chunked(refine, read, n_frames, task.chunk_frames, halo,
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
