"""soma: from surface observations (ArUco marker suits) to muscle anatomy.

The Python API (soma-api(3)). Every `soma` subcommand is one function of `soma_cli.pipeline` (stores in, stores
out, the manifest it would print returned as a dict); the main array functions of the core are exported too.
They are imported when first used, so `import soma_cli` stays as light as `soma --help`:

    import soma_cli as soma
    soma.synth("tiny", preset="tiny")
    soma.detect(["tiny/shots/bicep_curls_1/videos"], suit="tiny/suit/suit.json", out="curls.detections.zarr")
    tracks = soma.triangulate("curls.detections.zarr", out="curls.tracks.zarr")
    print(tracks["reconstructed_fraction"])

examples/api_pipeline.py runs the whole main job this way.

Errors are soma_cli.errors.InputError (bad input: the message names the file) and ComputeError.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

PIPELINE: dict[str, str] = {
    # name: "module" under soma_cli.pipeline (the function of that name), or "module:function"; in the order
    # of the main job.
    "synth": "synth", "calibrate": "calibrate", "detect": "detect", "triangulate": "triangulate",
    "filter_tracks": "filter", "import_markers": "import_markers", "annotate": "annotate", "bind": "bind",
    "residuals": "residuals", "train": "train", "infer": "infer", "evaluate": "evaluate", "export": "export",
    "figure": "figure", "check_store": "check", "info": "info",
}
PIPELINE_DOC = """Each takes the command's arguments as positional parameters and its options as keyword parameters with
the same defaults (named as below: mostly the option's name with underscores), writes what the command writes and returns its manifest (the
JSON line the command prints, as a dict; soma-formats(5)). Nothing is printed on stdout; progress bars and logs
go to stderr as the commands' do (soma_cli.runtime.log.settings.quiet silences them). The stages that work in
parallel (workers=None: as many as the CPUs allow) start worker processes by spawning, which import the
calling script again: in a script, call them under `if __name__ == "__main__":` (a notebook needs nothing),
or pass workers=1."""

ARRAYS: dict[str, str] = {
    # name: module of the core (pure functions on arrays, shape contracts in their docstrings)
    "linear_blend_skinning": "body.lbs", "dual_quaternion_skinning": "body.lbs", "pose_features": "body.lbs",
    "inverse_residual": "body.lbs", "landmark_residuals": "body.residuals",
    "triangulate_dlt": "capture.triangulation", "triangulate_robust": "capture.triangulation",
    "reprojection_errors": "capture.triangulation",
    "marker_errors": "evaluation.metrics", "displacement_errors": "evaluation.metrics",
    "read_bvh": "formats.bvh", "open_store": "formats.store",
}
ARRAYS_DOC = """Pure functions on numpy arrays (NaN means missing), their shape contracts in the text; the stores'
reader for what the pipeline functions write."""

__all__ = ["__version__", *PIPELINE, *ARRAYS]


def location(name: str) -> tuple[str, str]:
    """(module, function) of an exported name: soma_cli.<name> is <module>.<function>."""
    if name in PIPELINE:
        module, _, function = PIPELINE[name].partition(":")
        return f"soma_cli.pipeline.{module}", function or name
    if name in ARRAYS:
        return f"soma_cli.{ARRAYS[name]}", name
    raise AttributeError(f"module 'soma_cli' has no attribute {name!r}")


def __getattr__(name: str):
    module, function = location(name)
    value = getattr(importlib.import_module(module), function)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
