"""`soma view`: a predictions store, or a model and a motion, in an interactive viewer in the web browser.

The stage is `soma_cli.pipeline.view`; this module declares the options and prints the address.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from soma_cli.commands.options import (bind_option, bvh_units_option, color_scale_option, device_option, host_option,
                                       motion_option, port_option, skeleton_tolerance_option, up_option)
from soma_cli.pipeline.view import DEFAULT_HOST, DEFAULT_PORT, DEFAULT_UP


def view(
    source: Optional[Path] = typer.Argument(
        None, metavar="MODEL|PREDICTIONS", show_default=False,
        help="A predictions store (soma infer), or a model folder (soma train) with --motion. Omitted: the last "
             "predictions or model manifest line on stdin."),
    motion: Optional[Path] = motion_option(
        "With a MODEL: the motion to run it on (as soma infer --motion; on the bind skeleton)."),
    bvh_units: str = bvh_units_option('--motion'),
    bind: Optional[Path] = bind_option("The canonical store (bind-pose layers for the colours' normals, landmarks, muscles). Default: the one the predictions store (or the model) records."),
    residuals: Optional[Path] = typer.Option(
        None, "--residuals", metavar="RESIDUALS.zarr", show_default=False,
        help="A residuals store (soma residuals) of the same motion: its observed landmarks are drawn beside the "
             "predicted ones, with a segment between them, frames matched by its motion_offset and frame rates."),
    host: str = host_option(
        DEFAULT_HOST, "The address to listen on. The default, 127.0.0.1, serves this machine only; any other address "
        "lets every machine that can reach this one see the data (a warning is printed)."),
    port: int = port_option(
        DEFAULT_PORT, "The TCP port; 0 (the default) picks a free one. A PORT that is taken is an error. The URL is "
        "printed in the manifest line and on stderr."),
    scale_mm: Optional[float] = color_scale_option(
        None, "The colour scale: +-MM is full red / blue. Default: the 99th percentile of the displacement over "
        "12 frames spread over the motion (it can be changed in the page)."),
    up: str = up_option(
        "The world's up axis: +x, -x, +y, -y, +z or -z (soma synth and most BVH: +y).", default=DEFAULT_UP, metavar="AXIS"),
    skeleton_tolerance: float = skeleton_tolerance_option("With --motion: largest difference (metres) allowed between a joint OFFSET of the motion and the bind skeleton's."),
    device: str = device_option('With a MODEL: where to run it; auto = cuda when a GPU is available.'),
) -> None:
    """Show skin, muscle and bone layers and the individual muscles of a prediction in the web browser, frame
    by frame, coloured by their canonical displacement: blue inward, red outward.

    The viewer (viser) serves a page at http://HOST:PORT/ until Ctrl-C (exit status 130). It binds
    127.0.0.1 unless --host says otherwise: nothing leaves this machine by default. Each layer and each
    individual muscle has a visibility checkbox and an opacity slider; a frame slider with Play/Pause steps
    through the motion. Colours: the canonical displacement d (D_musc + D_res on the skin, D_musc on the
    muscle layer, D_musc carried by the binding on a muscle) against the outward normal n of the bind-pose
    surface, as |d| sign(d . n) (or d . n), on a scale symmetric about zero, with a legend. Choosing a
    muscle (the dropdown, or a click on it) shows it alone with the landmarks over it (the canonical
    store's muscle_of) and a plot of its mean displacement over the motion. With --residuals the observed
    landmarks of that store are drawn with the predicted ones.

    With a MODEL and --motion the model is run first, as soma infer runs it, into a temporary predictions
    store that is removed at exit. Frames are read from the store a time chunk at a time, so a long motion
    does not have to fit in memory. Prints one manifest line (kind "viewer") with the URL once the page is
    served.
    """
    from soma_cli.formats.manifest import emit, input_path
    from soma_cli.pipeline import view as stage

    def ready(manifest: dict) -> None:
        emit(**manifest)
        # printed even with --quiet: without the address the viewer cannot be used
        print(f"soma view: serving {manifest['url']} (Ctrl-C to stop)", file=sys.stderr, flush=True)

    stage.view(input_path(source, ("predictions", "model"), "predictions store or model folder"), motion=motion,
               bvh_units=bvh_units, bind=bind, residuals=residuals, host=host, port=port, scale_mm=scale_mm, up=up,
               skeleton_tolerance=skeleton_tolerance, device=device, on_ready=ready)
