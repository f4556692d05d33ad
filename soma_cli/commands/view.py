"""`soma view`: a predictions store, or a model and a motion, in an interactive viewer in the web browser.

The drawing and the controls are `soma_cli.viewer`; this module finds the inputs, runs soma infer for a
MODEL (into a temporary predictions store, removed at exit: the same code path as `soma infer`, so the
viewer shows exactly what infer would write), starts the viser server and waits for Ctrl-C.
"""

from __future__ import annotations

import contextlib
import io
import shutil
import sys
import time
from pathlib import Path
from typing import Optional

import typer

from soma_cli.errors import InputError
from soma_cli.runtime import log

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 0


def view(
    source: Optional[Path] = typer.Argument(
        None, metavar="MODEL|PREDICTIONS", show_default=False,
        help="A predictions store (soma infer), or a model folder (soma train) with --motion. Omitted: the last "
             "predictions or model manifest line on stdin."),
    motion: Optional[Path] = typer.Option(
        None, "--motion", metavar="MOTION.bvh", show_default=False,
        help="With a MODEL: the motion to run it on (as soma infer --motion; on the bind skeleton)."),
    bvh_units: str = typer.Option(
        "cm", "--bvh-units", metavar="UNIT",
        help="With --motion: what one unit of the BVH is (mm, cm, dm, m, in or metres per unit; soma synth "
             "writes m)."),
    bind: Optional[Path] = typer.Option(
        None, "--bind", metavar="CANONICAL.zarr", show_default=False,
        help="The canonical store (bind-pose layers for the colours' normals, landmarks, muscles). Default: the "
             "one the predictions store (or the model) records."),
    residuals: Optional[Path] = typer.Option(
        None, "--residuals", metavar="RESIDUALS.zarr", show_default=False,
        help="A residuals store (soma residuals) of the same motion: its observed landmarks are drawn beside the "
             "predicted ones, with a segment between them, frames matched by its motion_offset and frame rates."),
    host: str = typer.Option(
        DEFAULT_HOST, "--host", metavar="ADDRESS",
        help="The address to listen on. The default, 127.0.0.1, serves this machine only; any other address "
             "lets every machine that can reach this one see the data (a warning is printed)."),
    port: int = typer.Option(
        DEFAULT_PORT, "--port", metavar="PORT", min=0, max=65535,
        help="The TCP port; 0 (the default) picks a free one. A PORT that is taken is an error. The URL is "
             "printed in the manifest line and on stderr."),
    scale_mm: Optional[float] = typer.Option(
        None, "--scale-mm", metavar="MM", min=0.001, show_default=False,
        help="The colour scale: +-MM is full red / blue. Default: the 99th percentile of the displacement over "
             "12 frames spread over the motion (it can be changed in the page)."),
    up: str = typer.Option("+y", "--up", metavar="AXIS",
                           help="The world's up axis: +x, -x, +y, -y, +z or -z (soma synth and most BVH: +y)."),
    skeleton_tolerance: float = typer.Option(
        0.001, "--skeleton-tolerance", metavar="M", min=0.0,
        help="With --motion: largest difference (metres) allowed between a joint OFFSET of the motion and the "
             "bind skeleton's."),
    device: str = typer.Option("auto", "--device", metavar="auto|cpu|cuda",
                               help="With a MODEL: where to run it; auto = cuda when a GPU is available."),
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
    from soma_cli.formats.store import open_store

    source = input_path(source, ("predictions", "model"), "predictions store or model folder")
    from soma_cli.viewer.server import UP_DIRECTIONS

    if up not in UP_DIRECTIONS:
        raise InputError(f"--up {up}: expected one of {', '.join(UP_DIRECTIONS)}")
    is_model = source.is_dir() and (source / "config.json").is_file()
    if is_model and motion is None:
        raise InputError(f"{source}: a model folder needs --motion MOTION.bvh to run on (or give a predictions store)")
    if not is_model and motion is not None:
        raise InputError(f"--motion applies to a MODEL folder; {source} is not one (no config.json)")
    if not is_model and not source.exists():
        raise InputError(f"{source}: no such predictions store or model folder")

    _check_address(host)
    temporary = None
    viewer = None
    try:
        if is_model:
            import tempfile

            temporary = Path(tempfile.mkdtemp(prefix="soma-view-"))
            predictions_path = _run_model(source, motion, bvh_units, bind, skeleton_tolerance, device,
                                          temporary / f"{motion.stem}.predictions.zarr")
        else:
            predictions_path = source
        predictions = open_store(predictions_path, "predictions")
        canonical_path = bind or _recorded_canonical(predictions)
        canonical = open_store(canonical_path, "canonical")
        residual_store = open_store(residuals, "residuals") if residuals is not None else None

        from soma_cli.viewer.frames import ViewerData

        data = ViewerData(predictions, canonical, residual_store)
        from soma_cli.web.annotate_server import is_loopback

        if not is_loopback(host):
            log.warn(f"serving on {host}: every machine that can reach this one can see the predictions")
        from soma_cli.viewer.server import Viewer

        viewer = Viewer(data, host=host, port=port, scale_m=scale_mm / 1000.0 if scale_mm is not None else None, up=up)
        emit("viewer", source, url=viewer.url, host=host, port=viewer.port, predictions=str(predictions_path),
             frames=data.n_frames, vertices=data.n_vertices, muscles=[m.name for m in data.muscles],
             residuals=str(residuals) if residuals is not None else None)
        # printed even with --quiet: without the address the viewer cannot be used
        print(f"soma view: serving {viewer.url} (Ctrl-C to stop)", file=sys.stderr, flush=True)
        while True:
            time.sleep(3600)
    finally:
        if viewer is not None:
            viewer.close()
        if temporary is not None:
            shutil.rmtree(temporary, ignore_errors=True)


def _check_address(host: str) -> None:
    """InputError unless this machine can listen on `host` (viser would retry port after port forever)."""
    import socket

    try:
        infos = socket.getaddrinfo(host.strip("[]"), 0, type=socket.SOCK_STREAM)
        family, kind, proto, _, address = infos[0]
        with socket.socket(family, kind, proto) as probe:
            probe.bind(address)
    except OSError as err:
        raise InputError(f"--host {host}: cannot listen on this address ({err}); give an address of this "
                         f"machine, e.g. {DEFAULT_HOST}") from None


def _recorded_canonical(predictions) -> Path:
    recorded = predictions.attrs.get("canonical")
    if not isinstance(recorded, str) or not recorded:
        raise InputError(f"{predictions.path}: the store records no canonical store; pass --bind CANONICAL.zarr")
    path = Path(recorded)
    if not path.exists():
        raise InputError(f"{predictions.path}: its canonical store {path} is gone; pass --bind CANONICAL.zarr (the "
                         "same template, elsewhere)")
    return path


def _run_model(model_dir: Path, motion: Path, bvh_units: str, bind: Optional[Path], skeleton_tolerance: float,
               device: str, out: Path) -> Path:
    """soma infer MODEL --motion MOTION [--muscles] -o OUT, in this process; its manifest line is not ours."""
    from soma_cli.commands import infer as infer_command
    from soma_cli.formats.residual_source import canonical_arrays
    from soma_cli.formats.store import open_store
    from soma_cli.model.checkpoint import load_config
    from soma_cli.model.inference import has_individual_muscles

    if not motion.is_file():
        raise InputError(f"{motion}: no such motion file")
    canonical_path = bind or infer_command._recorded_canonical(load_config(model_dir), model_dir)
    canonical = canonical_arrays(open_store(canonical_path, "canonical"))
    with_muscles = has_individual_muscles(canonical) and "muscle_vertex_offsets" in canonical
    log.info(f"soma view: running {model_dir} on {motion}")
    with contextlib.redirect_stdout(io.StringIO()):
        infer_command.infer(model_dir=model_dir, motion=motion, bvh_units=bvh_units, bind=canonical_path, out=out,
                            muscles=with_muscles, muscle=None, skeleton_tolerance=skeleton_tolerance,
                            batch_size=infer_command.DEFAULT_BATCH, threads=1, device=device, force=False)
    return out
