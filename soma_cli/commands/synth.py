"""`soma synth`: a synthetic marker-suit subject whose truth is known, inside and out."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from soma_cli.commands.options import (force_option, out_option, resume_option, scheduler_option, seed_option,
                                       task_frames_option, workers_option)
from soma_cli.pipeline.synth import DEFAULT_CALIBRATION_FRAMES, DEFAULT_PRESET, DEFAULT_SEED


def synth(
    folder: Optional[Path] = typer.Argument(
        None, metavar="OUT", show_default=False,
        help="The subject folder to create, as -o gives it (the form of soma 0.1; either may be used)."),
    out: Optional[Path] = out_option("DIR", "The subject folder to create."),
    preset: str = typer.Option(DEFAULT_PRESET, "--preset", "-p",
                               help="tiny (tests: 2,500 vertices, 120 markers of 3 cm, 6 upper-body cameras, "
                                    "bicep curls in a training and a test round of 5 s), demo (6,000 vertices, 110 "
                                    "markers of 3.5 cm, 18 cameras, all ten exercises in a training and a test round "
                                    "of 6.5 s: 20 shots) or paper (the paper's capture: 6,000 vertices, 2,310 "
                                    "markers of 8.5 mm, the back of the head included, 120 cameras of 2448x2048 "
                                    "at 25 Hz, the 20 shots; detections from the detection model, no videos "
                                    "unless --shots a few without --no-render; studio is its former name)."),
    seed: int = seed_option(
        DEFAULT_SEED, "Seed of every random choice: the same seed gives the same subject."),
    workers: Optional[int] = workers_option("rendering tasks (a shot's truth, one camera's video)",
                                               "the number of CPUs this process may use"),
    scheduler: Optional[str] = scheduler_option(
        "shots' truth and rendering tasks", "the output folder's parent (the videos are written there)"),
    resume: bool = resume_option(
        "Continue an unfinished run with the same options (interrupted, killed, or failed while running with "
        "--resume): the shots' truths and videos it finished are not made again and the subject is the same "
        "as an uninterrupted run's; with other options the run starts afresh. Not for --minutes or the paper "
        "preset (written in time chunks)."),
    task_frames: Optional[int] = task_frames_option(
        "Frames of one camera per rendering task (a video is written once all its frames are back: they wait "
        "in this process). Default: a task is one camera's whole shot, which writes its video. The videos do "
        "not change."),
    no_render: bool = typer.Option(False, "--no-render", help="Write everything but the videos."),
    preview: bool = typer.Option(False, "--preview", help="Also write preview.png, a contact sheet of every camera."),
    vertices: Optional[int] = typer.Option(
        None, "--vertices", metavar="N",
        help="Decimate the body to N vertices (at least 2,200, the fewest on which every individual muscle has a "
             "region; the skinning weights are carried over; N at or above "
             "the full mesh's 12,262 gives the full mesh). Default: the preset's (2,500 tiny, 6,000 demo and paper)."),
    shots: Optional[str] = typer.Option(
        None, "--shots", metavar="all|NAME[,NAME...]",
        help="The protocol shots to film instead of the preset's: all (the ten exercises, each in its training "
             "round 1 and test round 2: 20 shots), or a comma-separated list of shot names (squats_1, "
             "bicep_curls_2, ...) and exercise names (an exercise stands for both its rounds), filmed in the "
             "order given (a shot's motion is drawn from --seed and its place in that order). Default: the preset's."),
    duration: Optional[float] = typer.Option(None, "--duration", min=0.5,
                                             help="Seconds per shot (default: the preset's: 5 s tiny, 6.5 s demo and paper)."),
    minutes: Optional[float] = typer.Option(
        None, "--minutes", min=0.0, metavar="M",
        help="Instead of the preset's shots, one recording-sized shot `recording` of M minutes at 25 Hz (at least "
             "6.5 s): the protocol's exercises over and over, 30-60 s each with new seeds, joined by glides back "
             "to the start mark; implies --no-render. Everything is written in time chunks, so memory does not "
             "grow with M (scale tests: `--preset paper --no-render --minutes 45` is a SKIM-sized capture)."),
    force: bool = force_option('Replace OUT if it exists.'),
    calibration: bool = typer.Option(
        False, "--calibration",
        help="Also film a calibration shot: a ChArUco board (9x6 squares of 10 cm, 7.5 cm markers, DICT_4X4_50) "
             "waved through the studio by the true cameras, rendered and degraded like the shots' videos, in "
             "OUT/calibration/videos (board.json says how to calibrate from it; the board poses are in "
             "truth/calibration.json). On an existing subject folder (without --force) only the shot is added."),
    calibration_frames: int = typer.Option(DEFAULT_CALIBRATION_FRAMES, "--calibration-frames", metavar="N", min=10,
                                           help="Frames of the calibration shot."),
) -> None:
    """Build a complete synthetic subject in the folder OUT: the MakeHuman body (CC0) rigged with a
    31-joint CMU skeleton in a T-pose bind shape, muscle and bone layers and individual muscles, an ArUco
    marker suit (xatlas atlas, markers drawn in 3D tangent space), a calibrated studio, the paper's
    exercises as BVH motions (the motion.bvh of a shot carries a mocap error of 0.25 deg per joint, jitter
    plus a slow bias; the true motion is in truth/), a pose-driven true soft-tissue deformation (muscle
    bellies bulging with joint angle and the shot's load, fat squeezed in the creases, and flesh posed
    by dual-quaternion skinning with diffused weights: the pose correctives LBS lacks), rendered videos (one per
    camera per shot, MJPG AVI) and the truth store truth/truth.zarr (true landmarks, per-camera visibility
    and 2D corners, true canonical residuals and displacements, marker -> muscle assignment).

    With --no-render each shot gets shots/NAME/detections.zarr instead of videos, the detections soma detect
    would find, made from the truth (soma triangulate reads it): a marker is a candidate in a camera when
    its four corners are visible (in the image, in front, not occluded: ray cast on the posed skin); it is
    detected when its projected black side is at least what ArUco needs at its view angle (16 px up to 30
    deg, 20 px at 45 deg, 32 px at 60 deg, none beyond), and then missed at random 3% of the time; its
    corners are the true distorted pixels plus Gaussian noise of 0.15 px per coordinate (quality 1 / (1 +
    (e / 0.25 px)^2) of the noise e), and 1.5% of the detections report a wrong id, uniformly drawn from
    the dictionary's other ids (DICT_4X4_1000 corrects no bit errors); no gap filling. The paper preset
    makes its shots in bounded memory, a few frames' views at a time: its truth store leaves out the
    per-camera 2D arrays (corners2d, marker_side_px, marker_angle_deg), as a --minutes recording's does.

    --minutes M makes one such shot of M minutes (shots/recording/), for scale tests. Its motion.bvh and
    truth are continuous; subject.json lists its exercise segments ("segments"); the truth store leaves out
    the per-camera 2D arrays (corners2d, marker_side_px, marker_angle_deg: the detections store stands for
    them), and its soft tissue has the muscle bellies, the fat's sliding and the jiggle but not the
    dual-quaternion flesh correctives (they would make a long recording's synth about three times slower). Time chunks of 64
    frames (4 for the studio's 120 cameras) bound the memory.

    The folder layout is described in soma-formats(5), "Subject folder". The pipeline never reads truth/;
    soma eval does, to score against it.
    """
    from soma_cli.errors import InputError
    from soma_cli.formats.manifest import emit
    from soma_cli.pipeline.synth import synth as synth_subject

    if folder is not None and out is not None and Path(folder) != Path(out):
        raise InputError(f"two subject folders given ({folder} and -o {out}); give one")
    out = out if out is not None else folder
    if out is None:
        raise InputError("give the subject folder to create: soma synth -o DIR")
    emit(**synth_subject(out, preset=preset, seed=seed, workers=workers, no_render=no_render, preview=preview,
                         vertices=vertices, shots=shots, duration=duration, minutes=minutes, force=force,
                         calibration=calibration, calibration_frames=calibration_frames, resume=resume,
                         scheduler=scheduler, task_frames=task_frames))
