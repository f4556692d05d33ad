"""`soma info`: what is in a store, a BVH file, or any other file or folder soma writes (formats/describe.py)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from soma_cli.errors import InputError


def info(
    target: Optional[Path] = typer.Argument(
        None, help="A soma store (.zarr), a BVH file, or any file or folder soma writes (a model or export folder, a "
                   "training checkpoint, an evaluation report, an annotation, suit, subject or cameras file, a "
                   "marker file, a mesh, an image or video, a manifest line). Omitted: the last manifest line on "
                   "stdin.",
        show_default=False),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout instead of text."),
    positions: Optional[Path] = typer.Option(
        None, "--positions", metavar="OUT.csv",
        help="BVH only: write the world position of every joint and End Site (named PARENT_End) in every frame to OUT.csv (one row per frame, "
             "columns JOINT_x, JOINT_y, JOINT_z in file order, in the file's own units)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing --positions file."),
    verify: bool = typer.Option(
        False, "--verify",
        help="Stores: read every chunk and check it against the store's integrity record (present, "
             "checksum); a missing or damaged chunk is an error naming it. Without it only the presence of "
             "every recorded chunk is checked. Model folders: check the weights against the sha256 config.json "
             "records."),
) -> None:
    """Describe a store, a BVH file, or any other file or folder soma writes.

    A store: kind, arrays (shape, dtype, chunks, unit where the format knows it, size on disk), attributes,
    inputs. A BVH file: joints, parents, channel orders, frame count and rate. A model folder: architecture,
    ablation, template digest, output basis (vertices, controls), joints, loss weights and the training record
    (steps, epochs, convergence, stop reason, frames, validation error, held-out markers, the last loss terms);
    a training checkpoint: epoch, step, files. An export folder: format, layers, frames, files, units, up axis.
    An evaluation report, JSON (-o) or CSV (--csv): models, shots with their coverage, and the table of all
    shots (MPME, MedPME, P90, DRE > 25 mm per method and landmark set). Annotation, suit, subject, cameras and
    skin-weights files: what they hold (markers, dictionary, sizes, counts). TRC, C3D and CSV marker files,
    OBJ, PLY, PC2 and GLB meshes, images and videos: sizes, counts, units and rates; a saved manifest line: its
    fields. Anything else is one line naming it (exit 2)."""
    from soma_cli.formats import describe
    from soma_cli.formats.manifest import input_path
    from soma_cli.formats.store import SCHEMAS, check_output_parent

    target = input_path(target, (*SCHEMAS, "model", "export", "annotation", "evaluation"), "store")
    if str(target) == "-":
        raise InputError("-: the evaluation report was printed, not written to a file; rerun soma eval with "
                         "-o REPORT.json and give soma info that file")
    if not target.exists() and not target.is_symlink():
        if target.suffix.lower() != ".zarr":  # a store keeps its own "missing" line (open_store)
            raise InputError(f"{target}: no such file or folder; give a store, a BVH file or another file or "
                             "folder soma writes")
    if target.suffix.lower() == ".bvh":
        from soma_cli.formats import bvh

        if verify:
            raise InputError(f"{target}: --verify applies to stores only")
        if positions is not None:
            if positions.exists() and not force:
                raise InputError(f"{positions}: output exists; pass --force to replace it, or choose another "
                                 "--positions file")
            if positions.is_dir():
                raise InputError(f"{positions}: is a folder; give a file name for --positions")
            check_output_parent(positions)
        summary = bvh.describe_bvh(target)
        if positions is not None:
            bvh.write_positions_csv(target, positions)
            summary["positions_csv"] = str(positions)
        _print(summary, as_json, _bvh_text)
        return
    if positions is not None:
        raise InputError(f"{target}: --positions applies to BVH files only")
    is_store = target.suffix.lower() == ".zarr" or (target.is_dir() and (target / "zarr.json").exists())
    if target.name == "zarr.json" and target.is_file():
        target, is_store = target.parent, True
    kind = None if is_store else describe.identify(target)
    if kind is None:
        if not is_store:
            raise InputError(f"{target}: not a file or folder soma writes ({describe.hint(target)})")
        summary = describe_store(target, verify=verify)
        _print(summary, as_json, _store_text)
        return
    if verify and kind != "model":
        raise InputError(f"{target}: --verify applies to stores and model folders only")
    summary = describe.describe(target, kind, verify=verify)
    _print(summary, as_json, describe.text)


def describe_store(path: Path, verify: bool = False) -> dict:
    from soma_cli.formats.store import INTEGRITY_ATTR, missing_chunks, open_store, size_on_disk, verify_store

    store = open_store(path)
    # A store that opens is not yet a whole one: a deleted chunk only shows when it is read, so info (which
    # people ask "is this complete?") checks at least that every recorded chunk is there.
    missing = missing_chunks(store)
    if missing:
        name = missing[0].split("/c/")[0].removesuffix("/c")
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise InputError(f"{path}: array {name}: chunk {missing[0]} is missing{more}; the store is damaged: "
                         "rerun the command that made it")
    verified = verify_store(path) if verify else None
    from soma_cli.formats.describe import array_unit

    arrays = {}
    for name, arr in sorted(store.group.arrays(), key=lambda kv: kv[0]):
        arrays[name] = {
            "shape": list(arr.shape),
            "dtype": str(arr.dtype),
            "chunks": list(arr.chunks),
            "unit": array_unit(store.kind, name),
            "bytes_on_disk": size_on_disk(path / name),
        }
    attrs = {k: v for k, v in store.attrs.items() if k not in ("inputs", INTEGRITY_ATTR)}
    integrity = "recorded" if store.records is not None else "none (written before soma recorded it)"
    summary = {"kind": store.kind, "path": str(path), "arrays": arrays, "attrs": attrs,
               "inputs": store.attrs.get("inputs", []), "bytes_on_disk": size_on_disk(path),
               "integrity": integrity}
    if verified is not None:
        summary["verified"] = {k: verified[k] for k in ("chunks", "checksummed_chunks", "decoded_chunks", "bytes")}
    return summary


def _print(summary: dict, as_json: bool, text) -> None:
    if as_json:
        print(json.dumps(summary))
    else:
        print(text(summary))


def _human(n: int) -> str:
    from soma_cli.formats.describe import human

    return human(n)


def _short(value, limit=100) -> str:
    s = json.dumps(value) if not isinstance(value, str) else value
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _store_text(s: dict) -> str:
    lines = [f"{s['path']}: {s['kind']} store, {_human(s['bytes_on_disk'])} on disk", "arrays:"]
    width = max([len(n) for n in s["arrays"]] + [4])
    for name, a in s["arrays"].items():
        shape = "x".join(map(str, a["shape"])) or "scalar"
        chunks = "x".join(map(str, a["chunks"]))
        unit = a.get("unit") or ""
        lines.append(f"  {name:<{width}}  {shape:>16} {a['dtype']:<8} {unit:<4} chunks {chunks:<14} "
                     f"{_human(a['bytes_on_disk'])}")
    lines.append("attributes:")
    for key, value in s["attrs"].items():
        lines.append(f"  {key}: {_short(value)}")
    lines.append("inputs:" + ("" if s["inputs"] else " (none)"))
    lines.extend(f"  {p}" for p in s["inputs"])
    lines.append(f"integrity: {s['integrity']}")
    if "verified" in s:
        v = s["verified"]
        how = f"{v['checksummed_chunks']} by checksum, {v['decoded_chunks']} decoded"
        lines.append(f"verified: {v['chunks']} chunks ({how}), {_human(v['bytes'])}: all whole")
    return "\n".join(lines)


def _bvh_text(s: dict) -> str:
    lines = [f"{s['path']}: BVH, {s['n_joints']} joints, {s['n_end_sites']} end sites, "
             f"{s['n_frames']} frames at {s['fps']:.4g} Hz ({s['duration_s']:.2f} s)", "joints:"]
    width = max(len(j["name"]) for j in s["joints"])
    for j in s["joints"]:
        lines.append(f"  {j['name']:<{width}}  parent {j['parent'] or '-':<{width}}  channels {' '.join(j['channels'])}")
    if "positions_csv" in s:
        lines.append(f"positions written to {s['positions_csv']}")
    return "\n".join(lines)
