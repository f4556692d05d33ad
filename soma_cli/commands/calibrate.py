"""`soma calibrate`: camera intrinsics and extrinsics from videos or image folders of a calibration board."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from soma_cli.commands.options import (dictionary_option, force_option, fps_option, inverted_option, out_option,
                                       scheduler_option, task_frames_option, workers_option)


def calibrate(
    inputs: List[Path] = typer.Argument(
        ..., metavar="INPUT", show_default=False,
        help="One video file or image folder per camera (the camera is the file or folder name without its "
             "extension), or a single folder holding one per camera. Several cameras are calibrated "
             "together (extrinsics too): their frames must be synchronised (frame t of every input filmed "
             "at the same instant)."),
    out: Optional[Path] = out_option(None, 'Output calibration file. Default: beside the inputs, cameras.json (--format soma), calibration.toml (aniposelib, pose2sim) or camera_array.toml (caliscope).'),
    force: bool = force_option('Replace the output if it exists.'),
    output_format: str = typer.Option(
        "soma", "--format", "-f", metavar="soma|aniposelib|caliscope|pose2sim",
        help="Output format: soma cameras JSON, or the calibration TOML of aniposelib, caliscope "
             "(camera_array.toml) or Pose2Sim."),
    board_kind: str = typer.Option("charuco", "--board", metavar="charuco|checkerboard",
                                   help="The board: a ChArUco board or a plain checkerboard."),
    squares: str = typer.Option(
        ..., "--squares", metavar="WxH", show_default=False,
        help="Squares of the board along its width and height (a checkerboard of W x H squares has "
             "(W-1) x (H-1) inner corners: Pose2Sim's 4x7-corner board is --squares 5x8)."),
    square_size: float = typer.Option(..., "--square-size", metavar="M", show_default=False,
                                      help="Side of one square, metres (sets the calibration's scale)."),
    marker_size: Optional[float] = typer.Option(None, "--marker-size", metavar="M", show_default=False,
                                                help="Side of a ChArUco board's markers, metres."),
    dictionary: str = dictionary_option(
        "DICT_4X4_1000", "ArUco dictionary of a ChArUco board (an OpenCV predefined name)."),
    inverted: bool = inverted_option('The board is printed white on black.'),
    legacy_pattern: bool = typer.Option(
        False, "--legacy-pattern",
        help="A ChArUco board with an even number of rows made by OpenCV before 4.6 or calib.io."),
    distortion: int = typer.Option(5, "--distortion", metavar="4|5|8",
                                   help="Distortion coefficients: 4 (k1 k2 p1 p2), 5 (+ k3) or 8 (rational)."),
    max_views: int = typer.Option(40, "--max-views", metavar="N", min=3,
                                  help="Views per camera used for its intrinsics, chosen to cover the image."),
    every: int = typer.Option(1, "--every", metavar="N", min=1, help="Use every N-th frame of the inputs."),
    intrinsics: Optional[Path] = typer.Option(
        None, "--intrinsics", metavar="FILE", show_default=False,
        help="Start from these cameras' intrinsics (any format soma reads; cameras matched by name as in "
             "soma detect) instead of calibrating them from the inputs."),
    fix_intrinsics: bool = typer.Option(False, "--fix-intrinsics",
                                        help="Keep the --intrinsics fixed: only the poses are adjusted."),
    intrinsics_only: bool = typer.Option(
        False, "--intrinsics-only",
        help="Calibrate each camera's intrinsics alone (inputs need not be synchronised); every camera is "
             "placed at the origin."),
    origin_frame: Optional[int] = typer.Option(
        None, "--origin-frame", metavar="N", show_default=False,
        help="The frame whose board defines the world: origin at its first inner corner, x along its rows, z "
             "out of its printed face. Default: the frame in which the most cameras see the board."),
    fps: Optional[float] = fps_option(
        "Frame rate recorded in the calibration (default: the videos')."),
    workers: Optional[int] = workers_option("tasks"),
    scheduler: Optional[str] = scheduler_option("tasks", "the input videos or image folders"),
    task_frames: Optional[int] = task_frames_option(
        "Frames of one camera per parallel task (the board is found in each task's frames by one worker). "
        "Default: all of a camera's frames."),
) -> None:
    """Calibrate cameras from views of a ChArUco board or a checkerboard.

    Intrinsics. The board's inner corners are found in every frame (every --every-th; OpenCV's
    CharucoDetector, or findChessboardCorners and cornerSubPix for a checkerboard, which must be seen
    whole), in tasks of --task-frames frames of one camera on --workers local processes or a Dask
    cluster (--scheduler); the calibration does not depend on how the frames are shared. Of each
    camera's views with at least 6 corners off one line, at most --max-views are chosen to cover the
    image (greedily, on an 8 x 8 grid of cells: the view covering most cells no chosen view covers, then
    most of the least covered ones), and
    OpenCV's calibrateCamera fits K and --distortion coefficients; views whose error is over 3 times
    the median are dropped and the camera calibrated again.

    Extrinsics (several inputs). The board's pose in each view (solvePnP) chains the cameras along
    the pairs that see it in the most frames; a bundle adjustment then refines all camera poses, their
    intrinsics (unless --fix-intrinsics) and every frame's board pose, minimising the reprojection
    error of all corners (Huber loss at 1 px; Levenberg-Marquardt on the sparse analytic Jacobian).
    The world is the board at --origin-frame: origin at its first inner corner, x along its rows, z
    out of its printed face (z up for a board lying face up on the floor), metres; a checkerboard's
    corner order is ambiguous between cameras, so extrinsics need a ChArUco board.

    A table on stderr gives per camera the views used, the reprojection RMS (pixels) and the
    intrinsics; the manifest line (kind "cameras") gives the file, the format, the overall RMS, the
    frame of the world's board (origin_frame, null for intrinsics alone) and per camera its views and
    RMS. Errors (exit 2, one line): a board never found by a camera (check --board, --squares,
    --dictionary, --inverted), too few views, too few frames a camera shares with the others, views
    all at one angle (degenerate poses). A camera whose RMS is over 3 times the others' median (and
    over 1 px) is warned about: out of sync, or moved during the recording.
    """
    from soma_cli.formats.manifest import emit
    from soma_cli.pipeline.calibrate import calibrate as calibrate_cameras

    emit(**calibrate_cameras(
        list(inputs), out=out, force=force, output_format=output_format, board_kind=board_kind, squares=squares,
        square_size=square_size, marker_size=marker_size, dictionary=dictionary, inverted=inverted,
        legacy_pattern=legacy_pattern, distortion=distortion, max_views=max_views, every=every,
        intrinsics=intrinsics, fix_intrinsics=fix_intrinsics, intrinsics_only=intrinsics_only,
        origin_frame=origin_frame, fps=fps, workers=workers, scheduler=scheduler, task_frames=task_frames))
