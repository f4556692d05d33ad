"""Man pages and completion scripts: fresh, lint-clean, complete, and rendering what the code says."""

from __future__ import annotations

import enum
import json
import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path
from typing import List, Optional, Tuple

import pytest
import typer

from soma_cli import manpages
from soma_cli.app import COMMANDS
from soma_cli.formats import formats_doc
from soma_cli.formats.store import SCHEMAS, create_store

ROOT = Path(__file__).resolve().parent.parent
LINT_ENV = {**os.environ, "LC_ALL": "C.UTF-8", "MANWIDTH": "80"}


@pytest.fixture(scope="module")
def generated() -> dict[str, str]:
    return manpages.render_all()


def _run(cmd, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60, **kw)


def _linters() -> list[list[str]]:
    """The lint commands available here: groff with every warning on (continuous pages as on a terminal,
    and paged as for printing), and man-db's own pipeline."""
    found = []
    if shutil.which("groff"):
        found.append(["groff", "-t", "-man", "-ww", "-z", "-Tutf8", "-rLL=80n", "-rcR=1"])
        found.append(["groff", "-t", "-man", "-ww", "-z", "-Tutf8", "-rLL=80n", "-rcR=0"])
    if shutil.which("man"):
        found.append(["man", "--warnings", "-l", "-Tutf8"])
    return found


def _lint(page: Path) -> list[str]:
    problems = []
    for cmd in _linters():
        result = _run([*cmd, str(page)], env=LINT_ENV)
        output = result.stderr.strip() + (result.stdout.strip() if cmd[0] == "groff" else "")
        if result.returncode != 0 or output:
            problems.append(f"{cmd[0]} on {page.name} (exit {result.returncode}): {output}")
    return problems


def _render_text(page: Path, width: int = 100) -> str:
    """The page as plain text (no bold overstrike), minus signs as ASCII."""
    result = _run(["groff", "-t", "-man", "-Tutf8", "-P", "-cbou", "-rcR=1", f"-rLL={width}n", str(page)],
                  env=LINT_ENV)
    assert result.returncode == 0, result.stderr
    return result.stdout.replace("\u2212", "-").replace("\u2010", "-")


needs_groff = pytest.mark.skipif(shutil.which("groff") is None, reason="groff is not installed")


# -- the committed files ------------------------------------------------------------------------------

def test_committed_files_equal_fresh_ones(generated):
    stale = manpages.stale_files(ROOT, generated)
    assert not stale, (f"stale generated files: {', '.join(stale)}; "
                       "run `python -m soma_cli.manpages` and commit man/ and completions/")


def test_output_is_deterministic(generated, monkeypatch):
    monkeypatch.setenv("COLUMNS", "37")
    monkeypatch.setenv("TERM", "dumb")
    again = manpages.command_pages(manpages.root_command())
    assert again == {k: v for k, v in generated.items() if k in again}
    for rel, text in generated.items():
        if rel.startswith("man/"):
            th = next(line for line in text.splitlines() if line.startswith(".TH "))
            assert f'"" "soma {manpages.__version__}"' in th, f"{rel}: the date field must stay empty: {th}"


def test_every_subcommand_has_a_page_listing_its_options(generated):
    command = manpages.root_command()
    ctx = manpages.make_context(command, "soma")
    main_page = generated["man/soma.1"]
    assert len(COMMANDS) >= 1
    for name, _module, _func in COMMANDS:
        rel = f"man/soma-{name}.1"
        assert rel in generated, f"no page for `soma {name}`"
        assert (ROOT / rel).is_file(), f"{rel} is not committed; run `python -m soma_cli.manpages`"
        assert f".TP\n\\fB{manpages.escape(name)}\\fR\n" in main_page, f"soma.1 does not list {name}"
        page = generated[rel]
        sub = command.get_command(ctx, name)
        assert (sub.help or "").strip(), f"`soma {name}` has no docstring: its page would have no description"
        for param in sub.params:
            if getattr(param, "hidden", False):
                continue
            if param.param_type_name == "option":
                for opt in param.opts:
                    assert f"\\fB{manpages.escape(opt)}\\fR" in page, f"{rel} lacks option {opt}"
            else:
                assert manpages.escape(manpages.argument_name(param)) in page, f"{rel} lacks argument {param.name}"
        for section in ("NAME", "SYNOPSIS", "DESCRIPTION", "OPTIONS", "EXIT STATUS", "SEE ALSO"):
            assert f"\n.SH {section}\n" in page, f"{rel} lacks section {section}"


def test_main_page_sections(generated):
    page = generated["man/soma.1"]
    for section in ("SYNOPSIS", "DESCRIPTION", "OPTIONS", "COMMANDS", "PIPES", "EXIT STATUS", "ENVIRONMENT",
                    "SEE ALSO"):
        assert f"\n.SH {section}\n" in page
    for code in (0, 1, 2, 130):
        assert f".TP\n\\fB{code}\\fR\n" in page
    for var in ("SOMA_DEBUG", "DASK_SCHEDULER_ADDRESS", "SOMA_NO_PROGRESS"):
        assert f".TP\n\\fB{var}\\fR\n" in page
    for opt in ("\\-\\-quiet", "\\-\\-verbose", "\\-\\-debug", "\\-\\-version"):
        assert f"\\fB{opt}\\fR" in page


def test_every_store_kind_and_array_in_formats_page(generated):
    page = generated["man/soma-formats.5"]
    assert page.startswith("'\\\" t\n"), "the first line must ask man to run tbl"
    for kind, schema in SCHEMAS.items():
        assert f"\n.SS {manpages.escape(kind)}\n" in page, f"store kind {kind} missing from soma-formats.5"
        section = page.split(f"\n.SS {manpages.escape(kind)}\n", 1)[1].split("\n.SS ", 1)[0]
        for name, spec in schema.arrays.items():
            row = "\t".join([manpages.escape(name), spec.dtype, manpages.escape(manpages._shape(spec.dims))])
            assert f"\n{row}\tT{{\n" in section, f"{kind}.{name} missing or wrong in soma-formats.5"
        for attr in schema.attrs:
            assert f"\n{manpages.escape(attr)}\tT{{\n" in section, f"{kind} attribute {attr} missing"
    for attr in formats_doc.ROOT_ATTRIBUTES:
        assert f"\n{manpages.escape(attr)}\tT{{\n" in page
    for title in ("Units", "World frame and cameras", "Rotations", "Markers and landmarks", "Missing data",
                  "Files beside a store", "Manifest lines"):
        assert f"\n.SS {title}\n" in page
    for section in formats_doc.json_format_sections():
        assert f"\n.SS {manpages.escape(section.title)}\n" in page


def test_every_dimension_name_is_documented():
    used = {d for s in SCHEMAS.values() for a in s.arrays.values() for d in a.dims if isinstance(d, str)}
    missing = sorted(used - set(formats_doc.DIMENSIONS))
    assert not missing, f"add these dimension names to formats_doc.DIMENSIONS: {missing}"


def test_root_attributes_are_those_a_store_gets(tmp_path):
    out = tmp_path / "x.tracks.zarr"
    kind_attrs = {"fps": 25.0, "n_markers": 1, "landmarks": 4}
    with create_store(out, "tracks", inputs=["a.bvh"], attrs=kind_attrs) as w:
        w.create_array("points", (2, 4, 3))
        w.create_array("reproj_error", (2, 4))
        w.create_array("n_views", (2, 4))
    attrs = json.loads((out / "zarr.json").read_text())["attributes"]
    assert [k for k in attrs if k not in kind_attrs] == list(formats_doc.ROOT_ATTRIBUTES)


# -- lint ---------------------------------------------------------------------------------------------

def test_lint_reports_a_broken_page(tmp_path):
    if not _linters():
        pytest.skip("neither groff nor man is installed")
    bad = tmp_path / "bad.1"
    bad.write_text('.TH BAD 1 "" "x" "x"\n.SH NAME\nbad \\- page\n.SH DESCRIPTION\n.BOGUS x\n\\q\n')
    problems = _lint(bad)
    assert len(problems) == len(_linters()) and all("BOGUS" in p for p in problems)


def test_pages_lint_clean(generated, tmp_path):
    if not _linters():
        pytest.skip("neither groff nor man is installed")
    problems = []
    for rel, text in generated.items():
        if rel.startswith("man/"):
            page = tmp_path / Path(rel).name
            page.write_text(text, encoding="utf-8")
            problems += _lint(page)
    assert not problems, "\n".join(problems)


@needs_groff
def test_formats_tables_render(generated, tmp_path):
    page = tmp_path / "soma-formats.5"
    page.write_text(generated["man/soma-formats.5"], encoding="utf-8")
    text = _render_text(page)
    assert re.search(r"\n +points +float32 +\(T, L, 3\) +landmark positions \(m\)\n", text)
    assert re.search(r"\n +soma_complete +false while", text)
    assert "T{" not in text and ".TS" not in text


# -- the generator on a command with every kind of parameter -----------------------------------------

class Mode(str, enum.Enum):
    fast = "fast"
    exact = "exact"


def _fixture_app() -> typer.Typer:
    app = typer.Typer(add_completion=False, context_settings={"help_option_names": ["-h", "--help"]},
                      rich_markup_mode=None)

    @app.callback()
    def _root(quiet: bool = typer.Option(False, "--quiet", "-q", help="Less output.")):
        """Fixture: a tool.

        Second paragraph of the tool."""

    @app.command("run-it")
    def run_it(
        inputs: Optional[List[Path]] = typer.Argument(None, help="Input stores.", show_default=False),
        out: Path = typer.Option(..., "-o", "--out", help="Output path."),
        mode: Mode = typer.Option(Mode.fast, help="Speed or accuracy."),
        tags: List[str] = typer.Option([], "--tag", help="A tag."),
        size: Tuple[int, int] = typer.Option((640, 480), help="Image size."),
        n: int = typer.Option(3, min=1, max=9, help="How many."),
        color: bool = typer.Option(True, "--color/--no-color", help="Colour output."),
        verbose: int = typer.Option(0, "-v", count=True, help="More logs."),
        scheduler: Optional[str] = typer.Option(None, envvar="DASK_SCHEDULER_ADDRESS", help="Dask scheduler."),
        odd: str = typer.Option("a-b", help=".starts with a dot, 'quotes', back\\slash, ~/x, a^b, "
                                            "a lone ` backtick, caf\u00e9 and \u2211."),
    ):
        """Run it, e.g. twice. Then stop.

        Second paragraph
        spanning lines.

            verbatim   block
              indented
            .dotted line

        - bullet one
          continued
        - bullet two

        kind
            what it is.
        path
            where it is.

        After the list.
        """

    sub = typer.Typer()

    @sub.command("leaf")
    def leaf(name: str = typer.Argument(..., help="A name.")):
        """A leaf command."""

    @sub.command("other")
    def other():
        """Another leaf."""

    app.add_typer(sub, name="grp", help="A group of commands.")
    return app


@pytest.fixture(scope="module")
def fixture_pages() -> dict[str, str]:
    return manpages.command_pages(typer.main.get_command(_fixture_app()))


def test_fixture_tree_gives_a_page_per_command(fixture_pages):
    assert sorted(fixture_pages) == ["man/soma-grp-leaf.1", "man/soma-grp-other.1", "man/soma-grp.1",
                                     "man/soma-run-it.1", "man/soma.1"]
    assert "\n.SH COMMANDS\n" in fixture_pages["man/soma-grp.1"]
    assert "\\fBsoma\\-grp\\-leaf\\fR(1)" in fixture_pages["man/soma.1"]


def test_fixture_page_roff(fixture_pages):
    page = fixture_pages["man/soma-run-it.1"]
    assert "\nsoma\\-run\\-it \\- Run it, e.g. twice\n" in page  # the NAME line: first sentence
    synopsis = page.split(".SY soma\n", 1)[1].split(".YS", 1)[0]
    assert "\\fBrun\\-it\\fR \\fB\\-\\-out\\fR\\~\\fIPATH\\fR [" in synopsis  # required: no brackets
    assert "[\\fB\\-\\-tag\\fR\\~\\fISTR\\fR\\~...]" in synopsis
    assert "[\\fB\\-\\-size\\fR\\~\\fIINT\\fR\\~\\fIINT\\fR]" in synopsis
    assert "[\\fB\\-\\-color\\fR|\\fB\\-\\-no\\-color\\fR]" in synopsis
    assert "[\\fIINPUTS\\fR\\~...]" in synopsis
    assert "\\fB\\-\\-help\\fR" not in synopsis
    assert "\n\\&.dotted line\n" in page  # a verbatim line starting with a dot is not a request
    assert "\\fB\\-\\-mode\\fR {\\fBfast\\fR|\\fBexact\\fR}\nSpeed or accuracy. Default: \\fBfast\\fR.\n" in page
    assert "\\fB\\-o\\fR, \\fB\\-\\-out\\fR \\fIPATH\\fR\nOutput path. Required.\n" in page
    assert "\\fB\\-\\-color\\fR / \\fB\\-\\-no\\-color\\fR\nColour output. Default: \\fB\\-\\-color\\fR.\n" in page
    assert "A tag. May be given more than once.\n" in page
    assert "Image size. Default: \\fB640 480\\fR.\n" in page
    assert "How many. Range: from 1 to 9. Default: \\fB3\\fR.\n" in page
    assert "More logs. May be repeated; each use counts one.\n" in page
    assert "Dask scheduler. Environment variable: \\fBDASK_SCHEDULER_ADDRESS\\fR.\n" in page
    assert "Input stores. Any number of them may be given. Optional.\n" in page
    assert ".IP \\(bu 2\nbullet one continued\n" in page


@needs_groff
def test_fixture_page_renders_every_character(fixture_pages, tmp_path):
    problems, texts = [], {}
    for rel, roff in fixture_pages.items():
        page = tmp_path / Path(rel).name
        page.write_text(roff, encoding="utf-8")
        problems += _lint(page)
        texts[rel] = _render_text(page)
    assert not problems, "\n".join(problems)
    text = texts["man/soma-run-it.1"]
    assert (".starts with a dot, 'quotes', back\\slash, ~/x, a^b, a lone ` backtick, caf\u00e9 and \u2211. "
            "Default: a-b.") in " ".join(text.split())
    lines = text.splitlines()
    verbatim = [line for line in lines if "verbatim   block" in line]
    assert len(verbatim) == 1
    start = verbatim[0].index("verbatim")
    following = lines[lines.index(verbatim[0]) + 1]
    assert following[start:] == "  indented"  # relative indentation kept
    assert "Second paragraph spanning lines." in text
    assert re.search(r"\n +\u2022 bullet one continued\n", text)
    assert re.search(r"\n +kind +what it is\.\n", text)
    assert "Second paragraph of the tool." in texts["man/soma.1"]


def test_escape():
    assert manpages.escape("a-b\\c") == "a\\-b\\ec"
    assert manpages.escape("it's `x` ~/a^b") == "it\\(aqs \\(gax\\(ga \\(ti/a\\(hab"
    assert manpages.escape("\u00e9\U0001F600") == "\\[u00E9]\\[u1F600]"
    assert manpages.text_line(manpages.inline(".hidden")) == "\\&.hidden"
    assert manpages.inline("a `b-c` d") == "a \\fBb\\-c\\fR d"
    long_path = "/" + "/".join(["segment"] * 10)
    assert manpages.escape(long_path).count("\\:") == 10  # break points in a word longer than a line
    assert manpages.escape("short/path") == "short/path"


def test_first_sentence():
    assert manpages.first_sentence("Fit it, e.g. with care. More.") == "Fit it, e.g. with care"
    assert manpages.first_sentence("No period") == "No period"
    assert manpages.first_sentence("Reads a.zarr files.\n\nMore.") == "Reads a.zarr files"


# -- FORMAT_DOC collection ----------------------------------------------------------------------------

def test_format_docs_collected_from_modules(tmp_path, monkeypatch):
    pkg = tmp_path / "fakeformats"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text('FORMAT_DOC = ("Zeta", "body z")\n')
    (pkg / "b.py").write_text('FORMAT_DOC = "plain body"\n')
    (pkg / "c.py").write_text('OTHER_DOC = "not collected"\n')
    (pkg / "d.py").write_text('FORMAT_DOC = [("Alpha", "x"), ("beta", "y")]\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    sections = formats_doc.collect_format_docs("fakeformats")
    assert [(s.title, s.body) for s in sections] == [("Zeta", "body z"), ("b", "plain body"), ("Alpha", "x"),
                                                     ("beta", "y")]
    titles = [s.title for s in formats_doc.json_format_sections("fakeformats")]
    assert titles == ["Alpha", "b", "beta", "Manifest lines", "Zeta"]
    (pkg / "e.py").write_text('FORMAT_DOC = 42\n')
    with pytest.raises(TypeError, match="fakeformats.e.FORMAT_DOC"):
        formats_doc.collect_format_docs("fakeformats")


# -- --check ------------------------------------------------------------------------------------------

def test_check_lists_stale_and_leftover_files(generated, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(manpages, "render_all", lambda: generated)
    assert manpages.main(["--root", str(tmp_path)]) == 0
    assert manpages.main(["--check", "--root", str(tmp_path)]) == 0
    (tmp_path / "man" / "soma-info.1").write_text("old\n")
    (tmp_path / "man" / "soma-gone.1").write_text("a page of a removed command\n")
    (tmp_path / "man" / "README").write_text("not generated: left alone\n")
    capsys.readouterr()
    assert manpages.main(["--check", "--root", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "stale: man/soma-info.1" in err and "stale: man/soma-gone.1" in err
    assert "python -m soma_cli.manpages" in err and "README" not in err
    assert manpages.main(["--root", str(tmp_path)]) == 0
    assert not (tmp_path / "man" / "soma-gone.1").exists() and (tmp_path / "man" / "README").exists()
    assert manpages.main(["--check", "--root", str(tmp_path)]) == 0


# -- completions --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def soma_on_path(tmp_path_factory) -> dict[str, str]:
    """An environment whose PATH has a `soma` that runs this checkout with this interpreter."""
    bin_dir = tmp_path_factory.mktemp("bin")
    shim = bin_dir / "soma"
    shim.write_text(f'#!/bin/sh\nexec "{sys.executable}" -m soma_cli "$@"\n')
    shim.chmod(shim.stat().st_mode | stat.S_IXUSR)
    return {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}",
            "PYTHONPATH": str(ROOT)}


def _bash_complete(script: Path, words: list[str], env) -> list[str]:
    function = re.search(r"^complete .*-F (\S+) soma$", script.read_text(), re.MULTILINE).group(1)
    cword = len(words) - 1
    program = (f"source {script}\nCOMP_WORDS=({' '.join(words)})\nCOMP_CWORD={cword}\n"
               f'{function} soma\nprintf "%s\\n" "${{COMPREPLY[@]}}"\n')
    result = _run(["bash", "--norc", "--noprofile", "-c", program], env=env)
    assert result.returncode == 0, result.stderr
    return result.stdout.split()


@pytest.mark.skipif(shutil.which("bash") is None, reason="bash is not installed")
def test_bash_completion_completes_subcommands_and_options(soma_on_path):
    script = ROOT / "completions" / "soma.bash"
    assert "info" in _bash_complete(script, ["soma", "in"], soma_on_path)
    assert "--json" in _bash_complete(script, ["soma", "info", "--j"], soma_on_path)
    assert _bash_complete(script, ["soma", "zzz"], soma_on_path) == []


def test_zsh_and_fish_scripts_use_the_cli(generated, soma_on_path):
    zsh, fish = generated["completions/soma.zsh"], generated["completions/soma.fish"]
    assert zsh.startswith("#compdef soma\n") and "_SOMA_COMPLETE=complete_zsh soma" in zsh
    assert fish.startswith("#") and "complete --command soma" in fish and "_SOMA_COMPLETE=complete_fish" in fish
    zsh_out = _run(["soma"], env={**soma_on_path, "_SOMA_COMPLETE": "complete_zsh",
                                  "_TYPER_COMPLETE_ARGS": "soma in"})
    assert zsh_out.returncode == 0 and '"info"' in zsh_out.stdout, zsh_out.stderr
    fish_out = _run(["soma"], env={**soma_on_path, "_SOMA_COMPLETE": "complete_fish",
                                   "_TYPER_COMPLETE_FISH_ACTION": "get-args", "_TYPER_COMPLETE_ARGS": "soma in"})
    assert fish_out.returncode == 0 and re.search(r"^info\t", fish_out.stdout, re.MULTILINE), fish_out.stderr
