"""`soma filter`: the paper's 3D marker refinement of a tracks store (supplementary, "Marker Refinement")."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from soma_cli.commands.options import (chunk_frames_option, force_option, max_gap_option, out_option, resume_option,
                                       scheduler_option, task_frames_option, workers_option)
from soma_cli.pipeline.filter import (
    DEFAULT_CHUNK_FRAMES,
    DEFAULT_MEDIAN_WINDOW,
    DEFAULT_NEIGHBOURS,
    DEFAULT_OUTLIER_THRESHOLD_M,
    TASK_LANDMARK_FRAMES,
)


def filter(  # noqa: A001 - the subcommand's name
    tracks: Optional[Path] = typer.Argument(
        None, help="A tracks store (from soma triangulate or soma filter). Omitted: the last tracks manifest "
                   "line on stdin.", show_default=False),
    out: Optional[Path] = out_option(None, "Output tracks store. Default: the input's name with .filtered.tracks.zarr (shot.tracks.zarr -> shot.filtered.tracks.zarr)."),
    force: bool = force_option('Replace the output if it exists.'),
    resume: bool = resume_option(),
    consensus: bool = typer.Option(True, "--consensus/--no-consensus", help="Run the local motion consensus filter."),
    neighbours: int = typer.Option(DEFAULT_NEIGHBOURS, "--neighbours", metavar="K",
                                   help="Neighbouring markers compared by the consensus filter."),
    outlier_threshold: float = typer.Option(
        DEFAULT_OUTLIER_THRESHOLD_M, "--outlier-threshold", metavar="M",
        help="tau_out, metres: a marker whose frame-to-frame motion differs from its neighbours' median motion "
             "by more is removed from that frame."),
    gap_fill: bool = typer.Option(True, "--gap-fill/--no-gap-fill", help="Fill short gaps by 3D linear interpolation."),
    max_gap: int = max_gap_option("Longest gap filled (the paper's tau_max)."),
    median: bool = typer.Option(True, "--median/--no-median", help="Run the temporal median filter."),
    window: int = typer.Option(DEFAULT_MEDIAN_WINDOW, "--window", metavar="FRAMES", help="Median window, an odd number of frames."),
    chunk_frames: int = chunk_frames_option(DEFAULT_CHUNK_FRAMES),
    task_frames: Optional[int] = task_frames_option(landmark_frames=TASK_LANDMARK_FRAMES),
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
    from soma_cli.formats.manifest import emit
    from soma_cli.pipeline.filter import filter_tracks

    emit(**filter_tracks(tracks, out=out, force=force, consensus=consensus, neighbours=neighbours,
                         outlier_threshold=outlier_threshold, gap_fill=gap_fill, max_gap=max_gap, median=median,
                         window=window, chunk_frames=chunk_frames, task_frames=task_frames, workers=workers,
                         scheduler=scheduler, resume=resume))
