"""`soma config`: the settings in effect for each command: built-in defaults, the project file, the environment.

Also turns a project file (soma_cli.formats.project_file) into click's `default_map`, checking every table against the
commands and every key against the command's options, so that a misspelt setting is an error, not ignored.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import List, Optional

import typer

from soma_cli.commands.options import RENAMED_OPTIONS, json_option
from soma_cli.errors import InputError
from soma_cli.runtime import log
from soma_cli.formats.project_file import CONFIG_NAME, DEFAULTS_TABLE

ORIGIN_DEFAULT, ORIGIN_FILE, ORIGIN_ENV = "default", "file", "environment"


def _options(command) -> dict:
    """The command's options by every spelling a project file may use: `bvh-units`, `bvh_units`."""
    spellings: dict = {}
    for param in command.params:
        if param.param_type_name == "option" and not param.hidden and param.name not in ("help",):
            spellings[param.name] = param
            spellings[param.name.replace("_", "-")] = param
            for opt in param.opts:
                if opt.startswith("--"):
                    spellings[opt[2:]] = param
    return spellings


def _long(param) -> str:
    """The option's first long spelling (`--out` of `-o/--out`)."""
    return next((opt for opt in param.opts if opt.startswith("--")), param.opts[0])


def _checked(path: Path, table: str, key: str, value: object, name: str, command, param, context_class) -> object:
    try:  # the option's own conversion, without its callback (which may act, as --version does)
        param.get_runtime_param().coerce(value, param=param, ctx=context_class(command, info_name=name))
    except typer.BadParameter as err:
        raise InputError(f"{path}: [{table}] {key} = {value!r} is not a valid value of soma {name} "
                         f"{_long(param)}: {err.format_message()}") from None
    return value


def default_map(root, tables: dict[str, dict[str, object]], path: Path, context_class) -> dict[str, dict]:
    """click's default_map for the group `root`'s subcommands from a project file's tables (contexts for the
    checks made with `context_class`, the running app's).

    [defaults] keys go to every command that has the option (a key no command has is an error); a command's
    table overrides them. Values are checked by the option's own type here, so the error names the file."""
    commands = root.commands
    for table in tables:
        if table != DEFAULTS_TABLE and table not in commands:
            raise InputError(f"{path}: [{table}] is not a soma command; tables are [{DEFAULTS_TABLE}] and "
                             f"the commands: {', '.join(commands)}")
    defaults = tables.get(DEFAULTS_TABLE, {})
    used_defaults: set[str] = set()
    mapping: dict[str, dict] = {}
    for name, command in commands.items():
        spellings = _options(command)
        entries: dict[str, object] = {}
        for key, value in defaults.items():
            if key in spellings:
                param = spellings[key]
                entries[param.name] = _checked(path, DEFAULTS_TABLE, key, value, name, command, param, context_class)
                used_defaults.add(key)
        for key, value in tables.get(name, {}).items():
            renamed = RENAMED_OPTIONS.get((name, "--" + key.replace("_", "-")))
            if renamed is not None and renamed[2:] in spellings:
                log.warn(f"{path}: [{name}] {key} is now {renamed[2:]}; the old name goes in the next release")
                key = renamed[2:]
            if key not in spellings:
                if any(p.param_type_name == "argument" and p.name == key.replace("-", "_") for p in command.params):
                    raise InputError(f"{path}: [{name}] {key} is an argument of soma {name}, not an option; "
                                     f"give it on the command line")
                known = sorted({_long(p)[2:] for p in set(spellings.values())})
                raise InputError(f"{path}: [{name}] has no option {key!r} (soma {name}'s options: "
                                 f"{', '.join(known)})")
            param = spellings[key]
            entries[param.name] = _checked(path, name, key, value, name, command, param, context_class)
        if entries:
            mapping[name] = entries
    unused = sorted(set(defaults) - used_defaults)
    if unused:
        raise InputError(f"{path}: [{DEFAULTS_TABLE}] {unused[0]} is an option of no soma command; check its "
                         f"spelling (soma COMMAND --help lists the options)")
    return mapping


def effective_settings(root, mapping: dict[str, dict], names: list[str]) -> list[dict]:
    """One row per option of the named commands: command, option, value, origin (default, file, environment)."""
    rows = []
    for name in names:
        command = root.commands[name]
        for param in command.params:
            if param.param_type_name != "option" or param.hidden or param.name == "help":
                continue
            origin, value = ORIGIN_DEFAULT, param.default
            if param.name in mapping.get(name, {}):
                origin, value = ORIGIN_FILE, mapping[name][param.name]
            envvar = param.envvar if isinstance(param.envvar, str) else None
            if envvar and os.environ.get(envvar):
                origin, value = ORIGIN_ENV, os.environ[envvar]
            if callable(value):
                value = value()
            rows.append({"command": name, "option": _long(param), "value": _plain(value), "origin": origin})
    return rows


def _plain(value: object) -> object:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    return value


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value) if value == value and value not in (float("inf"), float("-inf")) else (
            "nan" if value != value else ("inf" if value > 0 else "-inf"))
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(item) for item in value) + "]"
    return json.dumps(str(value))


def config(
    ctx: typer.Context,
    commands: Optional[List[str]] = typer.Argument(
        None, metavar="[COMMAND]...", show_default=False,
        help="Commands to show (default: all)."),
    as_json: bool = json_option("Print one JSON object on stdout instead of TOML."),
) -> None:
    """Print the settings in effect: every option's value and where it comes from.

    The output is a project file (TOML): each command's table lists its options with the value in effect, a
    comment saying whether it is the built-in default, set by the project file or by an environment variable;
    options without a value are commented out. `soma config train > soma.toml` starts a project file. The
    project file is `soma --config FILE`, else $SOMA_CONFIG, else soma.toml in the working folder (soma-formats(5),
    "Project file"); an option given on the command line wins over all of them.
    """
    root = ctx.find_root()
    group = root.command
    names = list(commands or [name for name in group.commands if name != "config"])
    for name in names:
        if name not in group.commands:
            raise InputError(f"{name!r} is not a soma command (the commands: {', '.join(group.commands)})")
    mapping = root.default_map or {}
    source = root.meta.get("soma.config_path")
    rows = effective_settings(group, mapping, names)
    if as_json:
        print(json.dumps({"kind": "config", "path": str(source) if source else None, "settings": rows}))
        return
    lines = [f"# soma settings in effect; project file: {source or f'none ({CONFIG_NAME} not found)'}"]
    for name in names:
        lines.append(f"\n[{name}]")
        for row in (r for r in rows if r["command"] == name):
            key = row["option"].lstrip("-")
            origin = {ORIGIN_FILE: str(source), ORIGIN_ENV: "environment"}.get(row["origin"], "default")
            if row["value"] is None:
                lines.append(f"# {key} =   (no value; {origin})")
            else:
                lines.append(f"{key} = {_toml_value(row['value'])}   # {origin}")
    print("\n".join(lines))
