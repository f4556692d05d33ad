"""`soma figure`: one picture of a model on several motions, in the style of the SOMA paper's "Predicted
muscle and skin meshes across various activities".

The stage is `soma_cli.pipeline.figure`; this module declares the options.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from soma_cli.commands.options import (PREDICTED_CHUNK_HELP, bind_option, bvh_units_option, chunk_frames_option,
                                       color_scale_option, device_option, force_option, frames_option,
                                       joint_map_option, layer_option, motion_option, out_option, size_option,
                                       skeleton_tolerance_option, threads_option)
from soma_cli.pipeline.figure import (DEFAULT_CHUNK_FRAMES, DEFAULT_COLOR_SCALE_MM, DEFAULT_PANEL, DEFAULT_POSE,
                                      DEFAULT_THREADS, FIGURE_LAYERS)  # noqa: F401 - app.py completes FIGURE_LAYERS


def figure(
    model_dir: Optional[Path] = typer.Argument(
        None, metavar="MODEL", show_default=False,
        help="A model folder (soma train). Omitted: the last model manifest line on stdin."),
    motions: List[Path] = motion_option(
        "A motion to show (one column per motion, in the order given); repeat for several.", required=True),
    out: Path = out_option('FIGURE.png', 'The PNG file to write (it must not exist, unless --force).', required=True),
    labels: Optional[List[str]] = typer.Option(
        None, "--label", metavar="TEXT", show_default=False,
        help="The title of a motion's column; repeat once per --motion, in the same order. Default: the "
             "file's stem, or its folder's name for a file named motion.bvh (soma synth's "
             "shots/NAME/motion.bvh) or when several motions share a stem."),
    frame: Optional[List[str]] = typer.Option(
        None, "--frame", metavar="N|auto", show_default=False,
        help="The frame to show (numbers from 0), or auto: the frame of largest muscle-layer displacement. "
             "Give it once for every motion or once per --motion. Default: auto."),
    frames: Optional[str] = frames_option(
        "With auto: search only these frames (a Python slice of the frame numbers, e.g. 30: or ::2). "
        "Default: all."),
    layers: Optional[List[str]] = layer_option(
        "The rows: skin, muscle, bone or muscles (the individual muscles); repeat for several. Default: "
        "skin and muscle."),
    views: Optional[List[str]] = typer.Option(
        None, "--view", metavar="VIEW", show_default=False,
        help="The viewpoint: front-quarter (45 degrees towards the body's left), front, left, back, "
             "back-quarter or right; repeat for several (side by side under each motion). Default: "
             "front-quarter."),
    pose: str = typer.Option(
        DEFAULT_POSE, "--pose", metavar="posed|bind",
        help="posed: the layers as the motion poses them; bind: displaced in the bind pose (S_bind + D_musc + "
             "D_res, M_bind + D_musc), as the paper's figure draws them."),
    color_scale: float = color_scale_option(DEFAULT_COLOR_SCALE_MM),
    size: str = size_option(DEFAULT_PANEL, "The size in pixels of each panel."),
    bvh_units: str = bvh_units_option('the motions'),
    bind: Optional[Path] = bind_option('The canonical store. Default: the one the model records.'),
    retarget: bool = typer.Option(
        False, "--retarget",
        help="Map motions on another skeleton onto the subject's (as soma export --retarget; y up)."),
    joint_map: Optional[Path] = joint_map_option(),
    skeleton_tolerance: float = skeleton_tolerance_option("Without --retarget: largest difference (metres) allowed between a joint OFFSET of a motion and the bind skeleton's."),
    chunk_frames: int = chunk_frames_option(DEFAULT_CHUNK_FRAMES, PREDICTED_CHUNK_HELP),
    threads: int = threads_option(DEFAULT_THREADS, "CPU threads of torch."),
    device: str = device_option('Where to run; auto = cuda when a GPU is available.'),
    force: bool = force_option('Replace the output file if it exists.'),
) -> None:
    """Render a model's predicted skin and muscle on several motions as one labelled figure.

    The figure of the SOMA paper's "Predicted muscle and skin meshes across various activities": one
    posed body per activity, its layers coloured by their displacement. Each motion is predicted as soma
    export --model --motion predicts it (read --chunk-frames frames at a
    time, so memory does not grow with its length). Of each motion one frame is shown: with --frame auto
    (the default) the frame of largest muscle-layer displacement, the largest root mean square over the
    muscle layer's vertices of s = D_musc . n (n the outward unit normal of the bind muscle layer: the value
    the colours show), the first such frame on a tie, searched over --frames.

    The grid: one column per motion and view (the views of a motion side by side under its label), one row
    per layer (skin, then muscle by default), each panel --size pixels, white, the posed layer drawn by the
    OpenCV rasteriser of soma synth and soma export -f png (Lambert shading, light at the camera) with the
    colours of soma export --colors: t = clip(s / --color-scale, -1, 1) blends near-white (232, 232, 232)
    towards blue (33, 102, 172) inward or red (178, 24, 43) outward, s = D . n along the bind layer's outward
    normal (D_musc + D_res for skin, D_musc for the muscle layer and the individual muscles, zero for bone).
    A colour legend in millimetres is at the bottom.

    With --pose bind the layers are drawn as the paper's figure draws them: displaced in the bind pose
    (S_bind + D_musc + D_res, M_bind + D_musc, the individual muscles moved by D_musc), not posed.

    Viewpoints: a distortion-free pinhole camera with a 30-degree vertical field of view, 10 degrees above
    the horizontal, at an azimuth about the world's +Y (up) axis from the body's front (+Z) towards +X (the
    body's left): front-quarter 45, front 0, left 90, back 180, back-quarter 225, right 270 degrees. It looks
    at the centre of the bounding box of the panel's column (all its layers at that frame) from the least
    distance at which every column of the view fits its panels with 8% to spare, one distance for all
    motions so the bodies are drawn at one scale.

    Size: width = 76 + C W, height = 36 + R H + 64 pixels (22 more with several views), C columns and R
    rows of W x H panels: a 76-pixel strip of layer names at the left, a 36-pixel strip of motion labels at
    the top (and a 22-pixel line of view names under it), a 64-pixel legend at the bottom.

    A missing or invalid model or motion, or an existing output without --force, exits 2 with one line
    before anything is written; the PNG is written to a hidden temporary beside the output and renamed into
    place, so an interrupted run leaves no partial figure. Prints one manifest line (kind "figure") with the
    file, its size, the layers, views and colour scale, and per motion its label, the frame shown and its
    muscle-layer displacement (root mean square, mm).
    """
    from soma_cli.formats.manifest import emit, input_path
    from soma_cli.pipeline import figure as stage

    emit(**stage.figure(input_path(model_dir, "model", "model folder"), motions, out, labels=labels, frame=frame,
                        frames=frames, layers=layers, views=views, pose=pose, color_scale=color_scale, size=size,
                        bvh_units=bvh_units, bind=bind, retarget=retarget, joint_map=joint_map,
                        skeleton_tolerance=skeleton_tolerance, chunk_frames=chunk_frames, threads=threads,
                        device=device, force=force))
