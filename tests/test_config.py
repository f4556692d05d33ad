"""The project file (soma.toml) and `soma config`: defaults reach the commands, flags win, mistakes are one line."""

import json
import tomllib

import numpy as np

from conftest import DATA, run_soma, run_soma_in_process

WALK = DATA / "bvh" / "bvh-toolbox-walk01" / "walk01.bvh"


def _one_error_line(result) -> str:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("soma: error: "), result.stderr
    assert "Traceback" not in result.stderr
    return lines[0]


def test_file_defaults_reach_the_command_and_flags_win(tmp_path):
    (tmp_path / "soma.toml").write_text('[info]\npositions = "from_file.csv"\n')
    r = run_soma("info", WALK, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    written = np.loadtxt(tmp_path / "from_file.csv", delimiter=",", skiprows=1)
    assert written.shape[0] > 10  # one row per frame of walk01
    r = run_soma("info", WALK, "--positions", "from_flag.csv", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "from_flag.csv").exists()
    assert np.array_equal(np.loadtxt(tmp_path / "from_flag.csv", delimiter=",", skiprows=1), written)


def test_defaults_table_applies_to_every_command_with_the_option(tmp_path):
    (tmp_path / "soma.toml").write_text('[defaults]\nworkers = 3\ndevice = "cpu"\n[detect]\nworkers = 1\n')
    r = run_soma("config", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["path"].endswith("soma.toml")
    rows = {(row["command"], row["option"]): row for row in report["settings"]}
    assert rows[("triangulate", "--workers")]["value"] == 3 and rows[("triangulate", "--workers")]["origin"] == "file"
    assert rows[("detect", "--workers")]["value"] == 1  # the command's table wins over [defaults]
    assert rows[("train", "--device")]["value"] == "cpu"
    assert rows[("train", "--arch")]["origin"] == "default"


def test_config_flag_and_environment_choose_the_file(tmp_path):
    project = tmp_path / "elsewhere.toml"
    project.write_text("[train]\nsteps = 123\n")
    for args, env in ((("--config", project), None), ((), {"SOMA_CONFIG": str(project)})):
        r = run_soma(*args, "config", "train", "--json", cwd=tmp_path, env=env)
        assert r.returncode == 0, r.stderr
        rows = {row["option"]: row for row in json.loads(r.stdout)["settings"]}
        assert rows["--steps"]["value"] == 123 and rows["--steps"]["origin"] == "file"
    line = _one_error_line(run_soma("--config", tmp_path / "missing.toml", "config", cwd=tmp_path))
    assert "missing.toml" in line and "--config" in line


def test_printed_settings_are_a_project_file_that_gives_the_same_settings(tmp_path):
    (tmp_path / "soma.toml").write_text("[train]\nsteps = 321\nholdout-markers = 0.1\n")
    printed = run_soma("config", "train", cwd=tmp_path)
    assert printed.returncode == 0, printed.stderr
    document = tomllib.loads(printed.stdout)
    assert document["train"]["steps"] == 321 and document["train"]["holdout-markers"] == 0.1
    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / "soma.toml").write_text(printed.stdout)
    again = run_soma("config", "train", "--json", cwd=copy)
    assert again.returncode == 0, again.stderr
    first = run_soma("config", "train", "--json", cwd=tmp_path)
    values = lambda r: {row["option"]: row["value"] for row in json.loads(r.stdout)["settings"]}  # noqa: E731
    assert values(again) == values(first)


def test_mistakes_in_the_project_file_are_one_line_naming_it(tmp_path):
    cases = {
        "[trian]\nsteps = 1\n": "[trian] is not a soma command",
        "[train]\nstepz = 1\n": "has no option 'stepz'",
        '[train]\nsteps = "many"\n': "--steps",
        "[defaults]\nworkerz = 2\n": "workerz is an option of no soma command",
        "[train\n": "not valid TOML",
        "steps = 1\n": "outside a table",
        '[info]\ntarget = "x"\n': "is an argument of soma info",
    }
    for text, expected in cases.items():
        (tmp_path / "soma.toml").write_text(text)
        line = _one_error_line(run_soma("config", cwd=tmp_path))
        assert "soma.toml" in line and expected in line, (text, line)
        # the check runs before any command, not only `soma config`
        assert _one_error_line(run_soma("info", WALK, cwd=tmp_path)) == line


def test_renamed_options_are_replaced_in_their_command_only(monkeypatch):
    from soma_cli.commands import options

    monkeypatch.setattr(options, "RENAMED_OPTIONS", {("view", "--scale-mm"): "--color-scale"})
    names = ("view", "export")
    args, warnings = options.rename_old_options(
        ["--config", "view", "view", "p.zarr", "--scale-mm", "5", "--scale-mm=6", "--", "--scale-mm"], names)
    # --config's value "view" is not the command; the first "view" after it is
    assert args == ["--config", "view", "view", "p.zarr", "--color-scale", "5", "--color-scale=6", "--",
                    "--scale-mm"]
    assert len(warnings) == 2 and "--color-scale" in warnings[0]
    assert options.rename_old_options(["export", "--scale-mm", "5"], names) == (["export", "--scale-mm", "5"], [])
    assert options.rename_old_options(["-q"], names) == (["-q"], [])


def test_every_renamed_option_still_works_under_its_old_name():
    """Each old name of RENAMED_OPTIONS is accepted by its command (parsed as the new one, with a warning); the
    new name is an option of the command and the old one no longer is."""
    import typer

    from soma_cli.app import app
    from soma_cli.commands.options import RENAMED_OPTIONS

    root = typer.main.get_command(app)
    assert RENAMED_OPTIONS
    for k, ((command, old), new) in enumerate(RENAMED_OPTIONS.items()):
        params = {opt: p for p in root.commands[command].params for opt in getattr(p, "opts", [])}
        assert new in params and old not in params, (command, old, new)
        value = [] if params[new].is_flag else ["x"]
        soma = run_soma if k == 0 else run_soma_in_process  # one real process; the rest without its start
        r = soma(command, old, *value, "--help")
        assert r.returncode == 0, (command, old, r.stderr)
        assert f"soma {command} {old} is now {new}" in r.stderr
        r = soma(command, f"{old}-typo", *value, "--help")
        assert r.returncode == 2  # only the exact old names are rewritten


def test_synth_takes_its_folder_as_o_or_as_the_argument(tmp_path):
    line = _one_error_line(run_soma("synth", tmp_path / "a", "-o", tmp_path / "b"))
    assert "two subject folders" in line and not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    assert "soma synth -o DIR" in _one_error_line(run_soma("synth"))
