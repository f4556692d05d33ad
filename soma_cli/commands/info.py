"""`soma info`: what is in a store, a BVH file, or any other file or folder soma writes (formats/describe.py)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from soma_cli.commands.options import force_option, json_option



def info(
    target: Optional[Path] = typer.Argument(
        None, help="A soma store (.zarr), a BVH file, or any file or folder soma writes (a model or export folder, a "
                   "training checkpoint, an evaluation report, an annotation, suit, subject or cameras file, a "
                   "marker file, a mesh, a USD stage, an image or video, a manifest line). Omitted: the last manifest line on "
                   "stdin.",
        show_default=False),
    as_json: bool = json_option("Print one JSON object on stdout instead of text."),
    positions: Optional[Path] = typer.Option(
        None, "--positions", metavar="OUT.csv",
        help="BVH only: write the world position of every joint and End Site (named PARENT_End) in every frame to OUT.csv (one row per frame, "
             "columns JOINT_x, JOINT_y, JOINT_z in file order, in the file's own units)."),
    force: bool = force_option('Replace an existing --positions file.'),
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
    a training checkpoint: epoch, step, files. An export folder: format, layers, frames, files, units, up axis,
    and with --rig the morph targets and the error reached per layer; an overlay folder (--videos): cameras,
    frames, image size and what was drawn in which colours. A USD stage (motion.usdc; needs usd-core, the
    usd extra): meshes, time samples, skeleton, animation and blend shapes, units and up axis.
    An evaluation report, JSON (-o) or CSV (--csv): models, shots with their coverage, and the table of all
    shots (MPME, MedPME, P90, DRE > 25 mm per method and landmark set). Annotation, suit, subject, cameras and
    skin-weights files: what they hold (markers, dictionary, sizes, counts). TRC, C3D and CSV marker files,
    OBJ, PLY, PC2 and GLB meshes, images and videos: sizes, counts, units and rates; a saved manifest line: its
    fields. Anything else is one line naming it (exit 2)."""
    from soma_cli.pipeline.info import info as describe_target

    summary = describe_target(target, positions=positions, force=force, verify=verify)
    if as_json:
        print(json.dumps(summary))
    else:
        print(_text(summary))


def _text(summary: dict) -> str:
    """The description as `soma info` prints it: by what it describes (see pipeline.info.info)."""
    if "kind" not in summary:
        return _bvh_text(summary)
    if "arrays" in summary and "integrity" in summary:
        return _store_text(summary)
    from soma_cli.formats import describe

    return describe.text(summary)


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
    if s.get("parts"):
        from soma_cli.formats.describe import truth_parts_text

        lines += truth_parts_text(s["parts"])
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
