"""`soma detect`: videos or image folders (one per camera) -> a detections store (paper Sec. 3.3)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from soma_cli.commands.options import (cameras_option, dictionary_option, force_option, fps_option, inverted_option,
                                       max_gap_option, out_option, resume_option, scheduler_option, suit_option,
                                       task_frames_option, workers_option)
from soma_cli.pipeline.detect import DEFAULT_CORNER_REFINEMENT, DEFAULT_TASK_FRAMES, DEFAULT_THRESHOLD_WINDOWS


def detect(
    inputs: List[Path] = typer.Argument(
        ..., metavar="INPUT", show_default=False,
        help="One video file or image folder per camera (the camera is the file or folder name without "
             "its extension), or a single folder holding one video file or image folder per camera. With "
             "--openpose: one OpenPose JSON folder per camera, or a folder of them."),
    out: Optional[Path] = out_option(None, 'Output detections store. Default: beside the input, named after it (videos/ -> videos.detections.zarr; several files: after their folder).'),
    force: bool = force_option('Replace the output if it exists.'),
    resume: bool = resume_option(
        "Continue an unfinished run with the same inputs and options (killed, or interrupted while "
        "running with --resume): finished tasks are not redone and the store is the same as an "
        "uninterrupted run's."),
    cameras: Optional[Path] = cameras_option(
        "Camera calibration (soma cameras JSON, calibration TOML or OpenCV YAML). Default: the first "
        "cameras.json, calibration.toml or camera_array.toml (caliscope) in the inputs' folder or up to "
        "three folders above it, or in their calibration/ folder (anipose's calibration.toml, Pose2Sim's "
        "Calib*.toml)."),
    suit: Optional[Path] = suit_option(
        "The suit's marker list (soma-suit JSON); its dictionary is the default --dictionary. Without "
        "it every id of the dictionary is one marker (landmark 4 id + corner)."),
    dictionary: Optional[str] = dictionary_option(
        None, "ArUco dictionary: an OpenCV predefined name (DICT_4X4_1000, DICT_6X6_250, ...) or a custom "
        "dictionary file written by OpenCV (nmarkers, markersize, marker_0 ...). Default: the suit's, "
        "else DICT_4X4_1000.", metavar="NAME|FILE.yml"),
    inverted: bool = inverted_option('Also find white-on-black markers.'),
    threshold_windows: str = typer.Option(
        ",".join(map(str, DEFAULT_THRESHOLD_WINDOWS)), "--threshold-windows", metavar="PX[,PX...]",
        help="Adaptive-threshold window sizes in pixels, odd and evenly spaced. One window (13) suits "
             "sharp markers of 20-200 px; blurry footage and smaller markers give a few percent more "
             "detections with two or three (7,15, or 3,13,23 as OpenCV's default), at up to twice the time."),
    corner_refinement: str = typer.Option(
        DEFAULT_CORNER_REFINEMENT, "--corner-refinement", metavar="edges|none",
        help="edges: sub-pixel corners from straight-line fits to the marker's four outer edges, and ids "
             "read again from them (see Detection). none: OpenCV's detections as they are (its ids and "
             "integer contour corners, ~0.5 px inside the edges, quality unknown), e.g. to reproduce "
             "OpenCV's or a peer's numbers."),
    max_gap: int = max_gap_option(
        "Fill dropouts of a marker of at most this many frames in each camera by linear "
        "interpolation (the paper's tau_max = 2); 0 turns gap filling off."),
    fps: Optional[float] = fps_option(
        "Frame rate. Default: the videos', else the calibration's; needed for image folders and "
        "OpenPose folders when the calibration does not say."),
    openpose: bool = typer.Option(
        False, "--openpose",
        help="The inputs are OpenPose/Pose2Sim keypoint JSON folders (cam01_json/cam01.0000.json ...): "
             "import them instead of detecting markers."),
    workers: Optional[int] = workers_option("tasks"),
    scheduler: Optional[str] = scheduler_option("tasks", "the input videos or image folders"),
    task_frames: int = task_frames_option(
        "Frames per task: the unit of parallel work and of --resume.", default=DEFAULT_TASK_FRAMES),
) -> None:
    """Detect the ArUco markers of every frame of every camera into a detections store (paper Sec. 3.3).

    Inputs and cameras. Each camera is one video file (any format OpenCV decodes) or one folder of
    numbered images, named after the camera: cam_01.mkv or cam_01/ is camera cam_01. A single folder
    argument holding such files (videos/) takes every video file and image folder in it. Camera names
    are matched to the calibration's: exactly, else ignoring case, separators and leading zeros of
    numbers (cam1, CAM-01 and cam_01 are the same camera; a name that matches two calibration cameras
    is an error), else, for calibrations whose camera names are bare numbers (caliscope's
    [cameras.0], [cameras.1], ...), by the number in the input's name (caliscope's cam_0.mp4 is camera
    0). The calibration is `--cameras FILE`, else the first cameras.json, calibration.toml or
    camera_array.toml found in the inputs' folder, then in the folders above it, nearest first, up to
    three levels (so subject/shots/walk/videos/ finds subject/cameras.json), in that order in each folder,
    then its calibration/ subfolder (anipose's calibration.toml, else Pose2Sim's one Calib*.toml). It is embedded in the store (cameras in the store's order), so `soma
    triangulate` needs no --cameras. A camera the calibration lacks, a calibration with NaN, an image
    size that differs from the calibration's, or a file that is not a video: one error line, exit 2,
    no store.

    Detection. OpenCV's ArUco detector finds candidate markers, with parameters for small markers: one
    adaptive-threshold window of 13 px (OpenCV's default tries 3, 13 and 23 px) and a minimum marker
    perimeter of 2% of the larger image side (OpenCV: 3%, which misses 16 px markers seen at an angle).
    Corners are then refined to sub-pixel precision by fitting a straight line to each of the four outer
    edges of the black square (sub-pixel edge points from the image gradient across the edge) and
    intersecting them: OpenCV's own corners lie about half a pixel inside the marker, these a small
    fraction of a pixel from the truth on sharp synthetic frames. Then the id of every candidate, those OpenCV identified and
    those it rejected, is read again from the refined corners: each cell's brightness between the black
    border and the white quiet zone, and the dictionary id that best explains all cells, kept only when
    it is clearly better than every other id (soft decoding; OpenCV reads its cells from its inaccurate
    corners and takes any exact pattern, so it rejects small markers it could read and misreads others
    as another valid id). A near miss is read again from slightly shifted and scaled corners, and kept
    when two of those readings agree. This finds many more small, blurred and oblique markers than
    OpenCV's defaults and its own reading, with fewer wrong ids (measured by benchmarks/detect_speed.py;
    the numbers are in benchmarks/results/). Blurry footage and markers under 20 px gain a few percent more with
    `--threshold-windows 7,15` or `3,13,23`, at up to twice the time. `--inverted` also finds white-on-black markers.
    `--corner-refinement none` gives OpenCV's detections as they are (its ids and integer contour
    corners, as OpenCV's own tests expect them; on its tutorial photos within 1 px of its gold corners).

    Quality. Each corner gets a quality in [0, 1], 1 / (1 + (e / 0.25 px)^2), where e is the RMS
    distance of the edge points of the two sides meeting at the corner from their fitted lines (how
    straight and sharp the edges are: blur, noise, occlusion, creases): 0.5 at e = 0.25 px. 0 means
    the refinement failed and the corner is OpenCV's; NaN (unknown) with `--corner-refinement none`.

    Suit. With `--suit`, marker m of the suit is landmark 4 m + c (c: OpenCV's corner order). A
    detected id that the suit does not carry is kept with marker -1; an id the suit prints more than
    once gets marker -2 (one camera cannot tell the copies apart; triangulation does). Without a suit
    every dictionary id is a marker (marker = id). The suit is embedded in the store (attribute suit).

    Gap filling. A marker missing from a camera for at most `--max-gap` frames between two frames that
    see it is filled by linear interpolation of its corners (and qualities) in time, as the paper does
    after 2D detection; such rows have filled = true. Markers -1 and -2, and frames in which one
    camera saw the same marker twice, are not filled.

    Damaged input. A frame that cannot be decoded is skipped, counted and reported (a warning and
    corrupt_frames in the manifest) and marked in the store's decoded array; it does not stop the run.

    Parallel work. The work is split into tasks of `--task-frames` frames of one camera; they run on
    local processes (`--workers`) or on a Dask cluster (`--scheduler`). The result does not depend on
    the number of workers. An interrupted run can be continued with `--resume`.

    OpenPose. `--openpose` reads OpenPose/Pose2Sim keypoint folders instead (one per camera; the
    camera is the folder name without a trailing _json, cam01_json -> cam01, matched to the
    calibration as above). Keypoint k of people[0] is landmark k (4 keypoints per row, row group k //
    4 as marker and marker_id), its likelihood is the quality, a likelihood of 0 is a missing
    keypoint; nothing is gap-filled. Frame t is the t-th frame number after the smallest one.

    The manifest line gives cameras, frames, detections, filled (gap-filled rows), corrupt_frames and
    markers (distinct markers seen).
    """
    from soma_cli.formats.manifest import emit
    from soma_cli.pipeline.detect import detect as detect_markers

    emit(**detect_markers(inputs, out=out, force=force, resume=resume, cameras=cameras, suit=suit,
                          dictionary=dictionary, inverted=inverted, threshold_windows=threshold_windows,
                          corner_refinement=corner_refinement, max_gap=max_gap, fps=fps, openpose=openpose,
                          workers=workers, scheduler=scheduler, task_frames=task_frames))
