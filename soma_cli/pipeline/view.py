"""The view stage: a predictions store, or a model and a motion, in an interactive viewer in the web browser.

The drawing and the controls are `soma_cli.viewer`; this module finds the inputs, runs the infer stage for a
MODEL (into a temporary predictions store, removed at exit: the same code path as `soma infer`, so the
viewer shows exactly what infer would write) and starts the viser server: `viewing` while a `with` block
runs (a notebook can keep working), `view` until interrupted.
"""

from __future__ import annotations

import contextlib
import shutil
import time
from pathlib import Path
from typing import Callable, Iterator, Optional

from soma_cli.errors import InputError
from soma_cli.pipeline.motion import DEFAULT_BVH_UNITS, DEFAULT_SKELETON_TOLERANCE_M
from soma_cli.runtime import log
from soma_cli.runtime.devices import DEFAULT_DEVICE

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 0
DEFAULT_UP = "+y"


def view(source: Path, *, motion: Path | None = None, bvh_units: str = DEFAULT_BVH_UNITS, bind: Path | None = None,
         residuals: Path | None = None, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
         scale_mm: float | None = None, up: str = DEFAULT_UP, skeleton_tolerance: float = DEFAULT_SKELETON_TOLERANCE_M,
         device: str = DEFAULT_DEVICE, on_ready: Optional[Callable[[dict], None]] = None) -> None:
    """Serve the viewer of `source` (a predictions store, or a model folder with `motion`) until interrupted
    (KeyboardInterrupt, e.g. Ctrl-C, propagates after the server is closed and any temporary store removed).
    on_ready(manifest) is called once the page is served, with the manifest (kind "viewer": the URL, the port,
    frames, vertices, muscles). The options are `viewing`'s."""
    with viewing(source, motion=motion, bvh_units=bvh_units, bind=bind, residuals=residuals, host=host, port=port,
                 scale_mm=scale_mm, up=up, skeleton_tolerance=skeleton_tolerance, device=device) as (_, manifest):
        if on_ready is not None:
            on_ready(manifest)
        while True:
            time.sleep(3600)


@contextlib.contextmanager
def viewing(source: Path, *, motion: Path | None = None, bvh_units: str = DEFAULT_BVH_UNITS,
            bind: Path | None = None, residuals: Path | None = None, host: str = DEFAULT_HOST,
            port: int = DEFAULT_PORT, scale_mm: float | None = None, up: str = DEFAULT_UP,
            skeleton_tolerance: float = DEFAULT_SKELETON_TOLERANCE_M,
            device: str = DEFAULT_DEVICE) -> Iterator[tuple[object, dict]]:
    """The viewer of `source` served while the block runs -> (the viewer.server.Viewer, the manifest). bind:
    the canonical store (default the one the predictions record); residuals: a residuals store whose observed
    landmarks are drawn beside the predicted ones; host/port: where to listen (port 0: a free one); scale_mm:
    the colour scale (default from the data); up: the world's up axis (+x ... -z). InputError before
    anything is served when an input is wrong."""
    from soma_cli.formats.store import open_store

    source, motion = Path(source), None if motion is None else Path(motion)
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

        viewer = Viewer(data, host=host, port=port, scale_m=scale_mm / 1000.0 if scale_mm is not None else None,
                        up=up)
        yield viewer, dict(kind="viewer", path=str(source), url=viewer.url, host=host, port=viewer.port,
                           predictions=str(predictions_path), frames=data.n_frames, vertices=data.n_vertices,
                           muscles=[m.name for m in data.muscles],
                           residuals=str(residuals) if residuals is not None else None)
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
    from soma_cli.pipeline.infer import canonical_on_record

    return canonical_on_record(predictions.attrs.get("canonical"), predictions.path, "the store",
                               "its predictions were made with")


def _run_model(model_dir: Path, motion: Path, bvh_units: str, bind: Optional[Path], skeleton_tolerance: float,
               device: str, out: Path) -> Path:
    """soma infer MODEL --motion MOTION [--individual-muscles] -o OUT, in this process (the infer stage)."""
    from soma_cli.formats.residual_source import canonical_arrays
    from soma_cli.formats.store import open_store
    from soma_cli.model.checkpoint import load_config
    from soma_cli.model.inference import has_individual_muscles
    from soma_cli.pipeline import infer as infer_stage

    if not motion.is_file():
        raise InputError(f"{motion}: no such motion file")
    canonical_path = bind or infer_stage.recorded_canonical(load_config(model_dir), model_dir)
    canonical = canonical_arrays(open_store(canonical_path, "canonical"))
    with_muscles = has_individual_muscles(canonical) and "muscle_vertex_offsets" in canonical
    log.info(f"soma view: running {model_dir} on {motion}")
    infer_stage.infer(model_dir, motion, out, bind=canonical_path, muscles=with_muscles, bvh_units=bvh_units,
                      skeleton_tolerance=skeleton_tolerance, device=device)
    return out
