"""The import rule of soma_cli (soma_cli/pipeline/__init__.py): an AST import graph of every module, every
import counted (those inside functions too), checked against the layers; no package circles; no command
module importing another."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import soma_cli

PACKAGE = Path(soma_cli.__file__).parent

# top to bottom; a package may import its own layer or a lower one
LAYERS = (
    ("<root>", "app", "manpages", "__main__"),
    ("commands",),
    ("pipeline",),
    ("synthetic", "viewer"),
    ("formats", "render", "evaluation", "web"),
    ("capture", "body", "anatomy", "geometry", "model"),
    ("runtime",),
    ("errors",),
)
LEVEL = {package: level for level, packages in enumerate(LAYERS) for package in packages}
SHARED_COMMAND_MODULES = {"soma_cli.commands.options", "soma_cli.commands"}


def _module_names() -> dict[str, Path]:
    modules = {}
    for path in PACKAGE.rglob("*.py"):
        parts = ("soma_cli",) + path.relative_to(PACKAGE).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    return modules


MODULES = _module_names()


def _imports(name: str, path: Path) -> list[tuple[str, int]]:
    """(imported soma_cli module, line) for every import statement of the module; `from X import y` counts
    as importing X.y where that is a module, else X."""
    is_package = path.name == "__init__.py"
    here = name.split(".") if is_package else name.split(".")[:-1]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(here[: len(here) - node.level + 1] + ([node.module] if node.module else []))
            targets = []
            for alias in node.names:
                target = f"{base}.{alias.name}"
                if target == "soma_cli.__version__":
                    continue  # the root's constant, allowed anywhere
                targets.append(target if target in MODULES else base)
        else:
            continue
        for target in targets:
            if target.split(".")[0] != "soma_cli":
                continue
            while target not in MODULES and "." in target:
                target = target.rsplit(".", 1)[0]
            if target != name:
                found.append((target, node.lineno))
    return found


@pytest.fixture(scope="module")
def graph() -> dict[str, list[tuple[str, int]]]:
    return {name: _imports(name, path) for name, path in MODULES.items()}


def _package(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "<root>"


def test_every_package_has_a_layer():
    assert {_package(m) for m in MODULES} - set(LEVEL) == set()


def test_nothing_imports_upward(graph):
    upward = [f"{MODULES[a].relative_to(PACKAGE.parent)}:{line} imports {b} ({_package(a)} -> {_package(b)})"
              for a, imports in sorted(graph.items()) for b, line in imports
              if LEVEL[_package(b)] < LEVEL[_package(a)]]
    assert not upward, "imports against the layers:\n" + "\n".join(upward)


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one node (Tarjan, iterative)."""
    index, low, on_stack, stack, components, counter = {}, {}, set(), [], [], 0
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges.get(root, ()))))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    components.append(sorted(component))
    return components


def test_no_package_imports_in_a_circle(graph):
    edges: dict[str, set[str]] = {}
    for a, imports in graph.items():
        for b, _line in imports:
            if _package(a) != _package(b):
                edges.setdefault(_package(a), set()).add(_package(b))
    circles = _cycles(edges)
    detail = []
    for circle in circles:
        for a, imports in sorted(graph.items()):
            detail += [f"  {a} -> {b}" for b, _ in imports
                       if _package(a) in circle and _package(b) in circle and _package(a) != _package(b)]
    assert not circles, f"package circles {circles}:\n" + "\n".join(detail)


def test_no_module_imports_in_a_circle(graph):
    circles = _cycles({a: {b for b, _ in imports} for a, imports in graph.items()})
    assert not circles, f"module circles: {circles}"


def test_no_command_imports_another(graph):
    crossing = [f"{a} imports {b} (line {line})" for a, imports in sorted(graph.items()) if _package(a) == "commands"
                for b, line in imports
                if _package(b) == "commands" and b not in SHARED_COMMAND_MODULES and a not in SHARED_COMMAND_MODULES]
    assert not crossing, "\n".join(crossing)


@pytest.mark.parametrize("source, expected", [
    ("from soma_cli.formats import store\nimport soma_cli.capture.gaps\n",
     {"soma_cli.formats.store", "soma_cli.capture.gaps"}),
    ("def f():\n    from soma_cli.commands.detect import detect\n", {"soma_cli.commands.detect"}),
    ("from ..formats.store import create_store\nfrom . import options\n",
     {"soma_cli.formats.store", "soma_cli.commands.options"}),
    ("from soma_cli import __version__\nimport numpy\n", set()),
])
def test_the_graph_sees_every_kind_of_import(tmp_path, source, expected):
    """The checks above are only as good as the graph: absolute, relative, nested and package imports."""
    module = tmp_path / "probe.py"
    module.write_text(source)
    assert {target for target, _line in _imports("soma_cli.commands.probe", module)} == expected


def _stdout_calls(source: str) -> list[tuple[str, int]]:
    """(call, line) of every print without file=, emit(...) and sys.stdout.write(...) in the source."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Call):
            continue
        function = node.func
        called = function.id if isinstance(function, ast.Name) else \
            function.attr if isinstance(function, ast.Attribute) else None
        if (called == "print" and not any(k.arg == "file" for k in node.keywords)) or called == "emit" \
                or (called == "write" and isinstance(function.value, ast.Attribute) and function.value.attr == "stdout"):
            found.append((called, node.lineno))
    return sorted(found, key=lambda call: call[1])


def test_no_stage_prints_on_stdout():
    """A pipeline stage returns its manifest; stdout is the command's (progress and warnings go to stderr)."""
    printing = [f"{path.relative_to(PACKAGE.parent)}:{line}: {called}" for name, path in sorted(MODULES.items())
                if _package(name) == "pipeline" for called, line in _stdout_calls(path.read_text())]
    assert not printing, "\n".join(printing)


def test_stdout_calls_are_seen():
    source = ("import sys\nprint('x')\nprint('y', file=sys.stderr)\nemit('tracks', 'p')\n"
              "sys.stdout.write('z')\nsys.stderr.write('w')\n")
    assert _stdout_calls(source) == [("print", 2), ("emit", 4), ("write", 5)]


# command module -> its stage function (pipeline/<module>.py); the command function is named after the command
STAGES = {"synth": "synth", "info": "info", "detect": "detect", "triangulate": "triangulate",
          "filter": "filter_tracks", "import_markers": "import_markers", "annotate": "annotate", "bind": "bind"}
PRINTING_ONLY = {("info", "as_json")}  # options of how the command prints, which the stage does not take
COMMAND_LINE_ONLY = {("synth", "folder")}  # the 0.1 spelling of an option (synth's OUT argument, now -o)


@pytest.mark.parametrize("module", sorted(STAGES))
def test_a_stage_takes_its_command_options_with_the_same_defaults(module):
    """The command passes every option to its stage, and a Python caller gets the command's defaults."""
    import importlib
    import inspect

    from typer.models import ArgumentInfo, OptionInfo

    command_module = importlib.import_module(f"soma_cli.commands.{module}")
    command = getattr(command_module, "filter" if module == "filter" else module)
    stage = getattr(importlib.import_module(f"soma_cli.pipeline.{module}"), STAGES[module])
    stage_parameters = inspect.signature(stage).parameters
    for name, parameter in inspect.signature(command).parameters.items():
        if (module, name) in PRINTING_ONLY | COMMAND_LINE_ONLY:
            continue
        assert name in stage_parameters, f"soma_cli.pipeline.{module}.{STAGES[module]} lacks {name}"
        declared = parameter.default
        default = declared.default if isinstance(declared, (OptionInfo, ArgumentInfo)) else declared
        stage_default = stage_parameters[name].default
        if default is ... or stage_default is inspect.Parameter.empty:
            continue  # required
        if module == "detect" and name == "threshold_windows":  # text on the command line, sizes in Python
            default = tuple(int(w) for w in default.split(","))
        assert default == stage_default, (name, default, stage_default)
