"""`soma residuals`: a shot's 3D tracks + the canonical store + its BVH motion -> residuals store (paper 3.4).

The stage is `soma_cli.pipeline.residuals`; this module declares the options.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from soma_cli.commands.options import (bind_option, bvh_units_option, chunk_frames_option, force_option,
                                       motion_option, out_option, resume_option, scheduler_option,
                                       skeleton_tolerance_option, task_frames_option, workers_option)
from soma_cli.pipeline.residuals import DEFAULT_CHUNK_FRAMES, TASK_LANDMARK_FRAMES


def residuals(
    tracks: Optional[Path] = typer.Argument(
        None, metavar="TRACKS", show_default=False,
        help="The shot's tracks store (soma triangulate / soma filter). Omitted: the last tracks manifest line on "
             "stdin."),
    bind: Optional[Path] = bind_option('The canonical store of the subject (soma bind). Omitted: the last canonical manifest line on stdin.'),
    motion: Path = motion_option(
        "The shot's skeletal motion, on the bind skeleton.", required=True),
    bvh_units: str = bvh_units_option('the motion BVH'),
    offset: int = typer.Option(
        0, "--offset", metavar="N",
        help="The motion frame that goes with track frame 0 (motion frames; negative: the tracks start first)."),
    skeleton_tolerance: float = skeleton_tolerance_option("Largest difference (metres) allowed between a joint OFFSET of the motion and the bind skeleton's."),
    shot: Optional[str] = typer.Option(
        None, "--shot", metavar="NAME", show_default=False,
        help="The shot's name in the store. Default: the tracks store's 'shot' attribute, else its file name up to "
             "the first dot."),
    chunk_frames: int = chunk_frames_option(DEFAULT_CHUNK_FRAMES),
    task_frames: Optional[int] = task_frames_option(landmark_frames=TASK_LANDMARK_FRAMES),
    workers: Optional[int] = workers_option("tasks"),
    scheduler: Optional[str] = scheduler_option("tasks", "the tracks store, the motion and the output folder"),
    out: Optional[Path] = out_option('OUT.zarr', "The residuals store to write. Default: the tracks store's name with .residuals.zarr (shot.tracks.zarr -> shot.residuals.zarr)."),
    force: bool = force_option('Replace the output if it exists.'),
    resume: bool = resume_option(),
) -> None:
    """Canonical residuals of a shot: the tracked landmarks against the bind landmarks skinned by the shot's
    skeletal motion (paper 3.4).

    For each frame t and bound landmark k, p_bind is posed by linear blend skinning with its weights w_k,
    p_k(theta_t) = sum_j w_kj (R_j p_k + t_j), where [R_j t_j] is joint j's world transform at frame t
    relative to the bind pose; the residual is the world difference carried back to canonical space,
    delta_kt = (sum_j w_kj R_j)^-1 (p*_kt - p_k(theta_t)). The store also holds the pose: the BVH's local
    rotations in 6D (T, J, 6), the root translation (T, 3), the pose features (R_rest^T R - I of every joint
    but the root, T x 9(J-1)), the relative joint transforms, and the visibility mask (a finite track, a
    bound landmark and an invertible blended rotation); delta is NaN where the mask is False.

    Frame alignment: track frame t goes with motion frame N + t * motion_fps / tracks_fps (N = --offset).
    At equal rates that is frame N + t; at different rates the motion is resampled to the tracks' times
    (local rotations by slerp between the two neighbouring frames, translations linearly). Only the frames
    where both exist are written; attribute track_frames says which track frames they are.

    The motion's skeleton must be the bind skeleton: the same joint names, parents and count, and OFFSETs
    within --skeleton-tolerance (the root's on the axes it has position channels for excepted); posing uses
    the bind skeleton's OFFSETs. Prints one manifest line (kind "residuals") with the number of frames, the
    visible fraction and the median |delta| in millimetres.

    Parallel work. The frames are written `--chunk-frames` at a time; consecutive chunks are grouped into
    tasks (`--task-frames`) that run on local processes (`--workers`) or on a Dask cluster
    (`--scheduler`). Each task writes its own chunks of the output store, so on a cluster the output
    folder must be shared (the same path on every worker), as the tracks store and the motion are (each
    task reads its own frames of both; the template is read here and sent with the tasks). Memory does not
    grow with the length of the shot. The store is the same, bit for bit, whatever the
    number of workers. A run interrupted with `--resume` is continued by the same command with `--resume`.
    """
    from soma_cli.formats.manifest import emit, input_path
    from soma_cli.pipeline import residuals as stage

    source = input_path(tracks, "tracks", "tracks store")
    emit(**stage.residuals(source, input_path(bind, "canonical", "canonical store"), motion, out,
                           bvh_units=bvh_units, offset=offset, skeleton_tolerance=skeleton_tolerance, shot=shot,
                           chunk_frames=chunk_frames, task_frames=task_frames, workers=workers, scheduler=scheduler,
                           force=force, resume=resume))
