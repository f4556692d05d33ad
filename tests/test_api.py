"""The Python API (soma-api(3)): `import soma_cli` runs the tiny main job and writes what the CLI writes."""

import inspect
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, SESSION_ENV


def test_import_is_light_and_every_exported_name_resolves():
    """`import soma_cli` loads no pipeline, torch or OpenCV (so `soma --help` stays fast); each name of
    __all__ then imports its module on first use and has a docstring for soma-api(3)."""
    code = ("import sys, soma_cli; heavy = [m for m in ('torch', 'cv2', 'zarr', 'soma_cli.pipeline') if m in sys.modules]; "
            "print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    import soma_cli

    import soma_cli.synthetic.body  # noqa: F401 - a subpackage import must not hide the function of its name

    for name in soma_cli.__all__:
        if name == "__version__":
            continue
        function = getattr(soma_cli, name)
        assert callable(function) and function.__name__ == soma_cli.location(name)[1], name
        assert (function.__doc__ or "").strip(), name
    assert not set(soma_cli.__all__) & {"synthetic", "model", "body", "capture", "formats", "evaluation", "render"}
    with pytest.raises(AttributeError):
        soma_cli.no_such_function  # noqa: B018


def test_pipeline_functions_take_their_commands_options():
    """Each pipeline function's keyword parameters are options of its command, with the command's defaults, so
    that the two stay one interface."""
    import typer

    import soma_cli
    from soma_cli.app import COMMANDS, app

    root = typer.main.get_command(app)
    command_of = {"filter_tracks": "filter", "import_markers": "import", "evaluate": "eval", "check_store": "check",
                  }
    checked = 0
    for name in soma_cli.PIPELINE:
        command = root.commands[command_of.get(name, name)]
        options = {p.name: p for p in command.params}
        for param in inspect.signature(getattr(soma_cli, name)).parameters.values():
            if param.kind is not param.KEYWORD_ONLY or param.name not in options:
                continue
            default = options[param.name].default
            if default is not None and not callable(default) and param.default is not None:
                expected = list(default) if isinstance(default, tuple) else default
                actual = list(param.default) if isinstance(param.default, tuple) else param.default
                if isinstance(expected, str) and not isinstance(actual, str):
                    continue  # a parsed form of the option's text (e.g. threshold windows)
                assert actual == expected, (name, param.name, param.default, default)
                checked += 1
    assert checked > 40
    assert {c for c, _m, _f in COMMANDS} >= {command_of.get(n, n) for n in soma_cli.PIPELINE}


def _arrays(store_path: Path) -> dict:
    from soma_cli.formats.store import open_store

    import zarr

    group = open_store(store_path).group
    return {name: member[...] for name, member in group.members(max_depth=None) if isinstance(member, zarr.Array)}


@pytest.mark.slow
def test_the_main_job_from_python_writes_the_clis_stores(tiny_subject, pipeline_run, tmp_path):
    """examples/api_pipeline.py (the main job through the Python API) on the tiny subject writes what
    examples/pipeline.sh (the CLI) writes: bit-identical arrays in every store, the same annotation, the same
    closed-form linear model, and the same evaluation rows."""
    cli = pipeline_run[0]
    api = tmp_path / "api"
    env = {**SESSION_ENV, "SOMA_SUBJECT": str(tiny_subject), "SOMA_MODELS": "linear"}  # as pipeline_run's
    r = subprocess.run([sys.executable, str(REPO / "examples/api_pipeline.py"), "tiny", str(api)], env=env,
                       capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "MPME" in r.stderr and "reconstructed" in r.stdout  # the tables, as soma eval prints them
    shots = [s["name"] for s in json.loads((tiny_subject / "subject.json").read_text())["shots"]]
    stores = ["canonical.zarr"] + [f"{s}.{k}.zarr" for s in shots for k in ("detections", "tracks", "filtered",
                                                                            "residuals")]
    for store in stores:
        ours, theirs = _arrays(api / store), _arrays(cli / store)
        assert ours.keys() == theirs.keys(), store
        for name in ours:
            assert np.array_equal(ours[name], theirs[name], equal_nan=ours[name].dtype.kind == "f"), (store, name)
    assert json.loads((api / "annotation.json").read_text())["markers"] == \
        json.loads((cli / "annotation.json").read_text())["markers"]
    from safetensors.numpy import load_file

    ours, theirs = load_file(api / "linear/weights.safetensors"), load_file(cli / "linear/weights.safetensors")
    assert ours.keys() == theirs.keys() and all(np.array_equal(ours[k], theirs[k]) for k in ours)
    # the CLI scored soma and linear together; the linear rows do not depend on the other model
    rows = lambda path: [{k: v for k, v in row.items() if k != "shot_path"}  # noqa: E731
                         for row in json.loads(path.read_text())["rows"] if row["method"] in ("LBS", "linear")]
    ours, theirs = rows(api / "eval.json"), rows(cli / "eval.json")
    assert ours and len(ours) <= len(theirs)
    held_out_of_linear = [row for row in theirs if row["landmarks"] in ("all", "held-out of linear")]
    assert ours == held_out_of_linear
