"""`soma triangulate`: 2D detections -> 3D landmark tracks (paper Sec. 3.3, Eq. 1)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from soma_cli.commands.options import (cameras_option, chunk_frames_option, force_option, out_option, resume_option,
                                       scheduler_option, task_frames_option, workers_option)
from soma_cli.pipeline.triangulate import (
    DEFAULT_CHUNK_FRAMES,
    DEFAULT_GATE_PX,
    DEFAULT_MIN_VIEWS,
    DEFAULT_REFINE_ITERATIONS,
)


def triangulate(
    detections: Optional[Path] = typer.Argument(
        None, help="A detections store (from soma detect). Omitted: the last detections manifest line on stdin.",
        show_default=False),
    out: Optional[Path] = out_option(None, "Output tracks store. Default: the input's name with .tracks.zarr (shot.detections.zarr -> shot.tracks.zarr)."),
    force: bool = force_option('Replace the output if it exists.'),
    resume: bool = resume_option(),
    cameras: Optional[Path] = cameras_option(
        "Triangulate with this calibration (any format soma reads; cameras matched by name) instead of "
        "the one embedded in the detections store."),
    canonical: Optional[Path] = typer.Option(
        None, "--canonical", metavar="STORE",
        help="A canonical store (from soma bind) whose bound landmarks tell apart the copies of marker ids "
             "printed more than once on the suit. Without it such detections are not used.", show_default=False),
    undistort: bool = typer.Option(
        True, "--undistort/--no-undistort",
        help="Remove lens distortion before triangulating and refine through it. --no-undistort treats "
             "the pixels as those of a pinhole camera, as Pose2Sim does."),
    gate: float = typer.Option(
        DEFAULT_GATE_PX, "--gate", metavar="PX",
        help="Reprojection gate of the robust view rejection, pixels: views farther than this from the "
             "others' consensus are dropped. inf turns rejection off."),
    min_views: int = typer.Option(DEFAULT_MIN_VIEWS, "--min-views", metavar="N", help="Cameras a point needs (>= 2)."),
    refine_iterations: int = typer.Option(
        DEFAULT_REFINE_ITERATIONS, "--refine-iterations", metavar="N",
        help="Levenberg-Marquardt iterations on the reprojection error; 0 keeps the linear estimate."),
    weighted: bool = typer.Option(
        False, "--weighted",
        help="Weight each view's DLT equations by its corner quality (detection score; 0 drops the view), as "
             "Pose2Sim weights by keypoint likelihood."),
    min_score: Optional[float] = typer.Option(
        None, "--min-score", metavar="Q",
        help="Do not use views whose quality is below Q (0..1; Pose2Sim's likelihood threshold is 0.3). "
             "Views of unknown quality are used.", show_default=False),
    chunk_frames: int = chunk_frames_option(
        DEFAULT_CHUNK_FRAMES, "Frames triangulated at a time (what is in memory) and the output's zarr chunk."),
    task_frames: Optional[int] = task_frames_option(
        "Frames per parallel task (and unit of --resume), rounded up to whole --chunk-frames chunks. Default: "
        "one chunk. The store does not depend on it."),
    workers: Optional[int] = workers_option("tasks"),
    scheduler: Optional[str] = scheduler_option("tasks", "the detections store"),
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

    Time chunks and tasks. The capture is processed `--chunk-frames` frames at a time (default 64): only
    the detections of the chunks being worked on are in memory, and inside a chunk the triangulation
    works on blocks of about two million camera-point slots. Chunks are grouped into tasks of
    `--task-frames` frames (default: one chunk each), which run in parallel on `--workers` local
    processes, or on a Dask cluster (`--scheduler`); every point is triangulated from its own views, so
    the result does not depend on the chunk size, the task size or the number of workers. An
    interrupted run with `--resume` is continued by the same command with `--resume`: its finished tasks
    are not redone. One exception: a point seen by more than 8 cameras whose views disagree draws its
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
    from soma_cli.formats.manifest import emit
    from soma_cli.pipeline.triangulate import triangulate as triangulate_detections

    emit(**triangulate_detections(detections, out=out, force=force, cameras=cameras, canonical=canonical,
                                  undistort=undistort, gate=gate, min_views=min_views,
                                  refine_iterations=refine_iterations, weighted=weighted, min_score=min_score,
                                  chunk_frames=chunk_frames, task_frames=task_frames, workers=workers,
                                  scheduler=scheduler, resume=resume))
