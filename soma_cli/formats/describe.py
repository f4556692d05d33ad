"""What `soma info` says about the files and folders soma writes, other than stores and BVH files.

`identify(path)` tells which kind of soma output a path is (by content: a "format" field, the files of a
folder; names only where the format has no marker of its own, such as export.json); `describe(path, kind)`
reads it defensively (an older soma's file lacks some fields: they are left out of the summary, never an
error) and returns a JSON-able summary whose "kind" and "path" come first; `text(summary)` is its text form,
in the style of the store summary: a headline "PATH: what it is, the main numbers", then indented sections.
Anything that is not a soma output is one InputError line naming the file.

Units of store arrays (`array_unit`) come from the store schemas (SCHEMAS: an array's description ends its
quantity with "(m)", "(px)", "(deg)") and from soma-formats(5)'s Units convention (lengths are metres in every
store, image coordinates pixels) for the arrays whose description names the quantity without the unit.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from pathlib import Path

from soma_cli.errors import InputError

SOMA_READS = ("a store (.zarr), a BVH file, a model or export folder, a training checkpoint, an evaluation "
              "report (JSON or CSV), an annotation, suit, subject, cameras or skin-weights JSON file, a TRC, C3D or "
              "CSV marker file, an OBJ, PLY, PC2 or GLB mesh, a USD stage, an image or a video, or a manifest line")
NOT_SOMA = f"expected {SOMA_READS}"

# ---------------------------------------------------------------------------------------------- units

_UNIT_IN_DOC = re.compile(r"\((m|mm|px|deg|s|Hz)\)")
# Arrays whose description names a length or an image position without the unit: soma-formats(5), "Units":
# lengths are metres in every store, image coordinates pixels.
_CONVENTION_UNITS = {
    ("canonical", "muscle"): "m", ("canonical", "bone"): "m", ("canonical", "muscle_vertices"): "m",
    ("canonical", "atlas_corners"): "px", ("detections", "corners"): "px", ("truth", "corners2d"): "px",
}


def array_unit(kind: str, name: str) -> str | None:
    """The unit of array `name` of a store of `kind`, or None where the schema does not say one."""
    from soma_cli.formats.store import SCHEMAS

    if (kind, name) in _CONVENTION_UNITS:
        return _CONVENTION_UNITS[(kind, name)]
    spec = SCHEMAS[kind].arrays.get(name) if kind in SCHEMAS else None
    if spec is None:
        return None
    match = _UNIT_IN_DOC.search(spec.doc)
    return match.group(1) if match else None


# ---------------------------------------------------------------------------------------------- reading

def _read_json(path: Path, what: str):
    from soma_cli.formats.textfile import parse_json, read_text_file

    return parse_json(read_text_file(path, what, "JSON"), path, f"JSON: {SOMA_READS}")


def _dict(value) -> dict:
    return value if isinstance(value, dict) else {}


def _list(value) -> list:
    return value if isinstance(value, list) else []


def _number(value):
    """A finite number, or None (a field missing, null, or of another type)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return value


def _drop_none(d: dict) -> dict:
    return {k: v for k, v in d.items() if v is not None}


def _size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


EVAL_KEYS = ("shot", "method", "mpme_mm")


def identify(path: Path) -> str | None:
    """The kind of soma output at `path` ("model", "checkpoint", "export", "evaluation", ...), None if none."""
    if path.is_dir():
        if (path / "config.json").is_file():  # the weights are checked by _model (missing: incomplete folder)
            return "model"
        if (path / "state.json").is_file() and (path / "weights.safetensors").exists():
            return "checkpoint"
        if (path / "export.json").is_file():
            return "export"
        if (path / "subject.json").is_file():
            return "subject"
        return None
    if not path.is_file():
        return None
    suffix = path.suffix.lower()
    if suffix == ".trc":
        return "trc"
    if suffix == ".c3d":
        return "c3d"
    if suffix == ".csv":
        from soma_cli.formats.textfile import read_text_file

        head = read_text_file(path, "a CSV file", "CSV text")[:4096]
        return "markers-csv" if head.startswith("# ") or head.startswith("frame,time_s,") else "evaluation"
    if suffix in MEDIA_KINDS:
        return MEDIA_KINDS[suffix]
    if suffix != ".json":
        return None
    data = _read_json(path, "a JSON file")
    if not isinstance(data, dict):
        return None
    fmt = data.get("format")
    if fmt == "soma-model":
        return "model" if path.name == "config.json" else "model-config"
    kinds = {"soma-annotation": "annotation", "soma-suit": "suit", "soma-subject": "subject",
             "soma-cameras": "cameras", "soma-skin-weights": "skin-weights"}
    if fmt in kinds:
        return kinds[fmt]
    if path.name == "export.json" and ("layers" in data or "drawn" in data) and "frames" in data:
        return "export"
    if path.name == "state.json" and "config" in data and "step" in data:
        return "checkpoint"
    if data.get("kind") == "evaluation" or (isinstance(data.get("rows"), list) and "shots" in data):
        return "evaluation"
    if isinstance(data.get("kind"), str) and isinstance(data.get("path"), str):
        return "manifest"
    return None


def describe(path: Path, kind: str, verify: bool = False) -> dict:
    """The summary of `path`, a soma output of `kind` (from `identify`)."""
    if kind in ("model", "checkpoint", "export", "subject") and path.is_file():
        path = path.parent  # config.json, state.json, export.json, subject.json: the folder they describe
    return _DESCRIBERS[kind](path, verify)


# ---------------------------------------------------------------------------------------------- models

def _model(path: Path, verify: bool) -> dict:
    config = _read_json(path / "config.json", "a model config")
    if not isinstance(config, dict) or config.get("format") != "soma-model":
        raise InputError(f"{path / 'config.json'}: not a soma model config (no \"format\": \"soma-model\"); "
                         "give a folder written by soma train")
    summary = {"kind": "model", "path": str(path)}
    summary.update(_model_config(config))
    summary["weights"] = _weights(path / "weights.safetensors", config.get("weights_sha256"), verify)
    training = _dict(config.get("training"))
    summary["training"] = _training(training)
    checkpoints = path / "checkpoints"
    if checkpoints.is_dir():
        done = sorted(p.name for p in checkpoints.iterdir() if (p / "state.json").is_file())
        summary["checkpoints"] = {"count": len(done), "latest": done[-1] if done else None}
    summary["bytes_on_disk"] = _size(path)
    return summary


def _model_config(config: dict) -> dict:
    from soma_cli.model.checkpoint import MODEL_FORMAT_VERSION

    joints = _list(config.get("joint_names"))
    out = {
        "format_version": config.get("format_version"),
        "architecture": config.get("architecture"),
        "ablation": config.get("ablation"),
        "canonical_digest": config.get("canonical_digest"),
        "vertices": config.get("n_vertices"),
        "controls": config.get("n_controls"),
        "basis_nnz": config.get("basis_nnz"),
        "joints": len(joints) if joints else None,
        "features": config.get("n_features"),
        "widths": config.get("widths"),
        "dropout": config.get("dropout"),
        "linear_path": config.get("linear_path"),
        "loss_weights": _dict(config.get("loss_weights")) or None,
    }
    if config.get("format_version") != MODEL_FORMAT_VERSION:
        out["note"] = (f"model format version {config.get('format_version')!r}; this soma reads "
                       f"{MODEL_FORMAT_VERSION}: retrain the model to use it")
    return _drop_none(out)


def _training(t: dict) -> dict:
    history = [h for h in _list(t.get("history")) if isinstance(h, dict)]
    last = history[-1] if history else {}
    fit = _dict(t.get("fit")) or _dict(t.get("linear_start"))
    validation_mm = _number(_dict(last.get("validation")).get("marker_error_mm"))
    if validation_mm is None and _dict(t.get("fit")):
        validation_mm = _number(t["fit"].get("validation_marker_error_mm"))
    holdout = t.get("holdout_landmarks")
    out = {
        "steps": t.get("steps"), "epochs": t.get("epochs"), "converged": t.get("converged"),
        "stop": t.get("stop"), "frames": t.get("frames"),
        "validation_marker_error_mm": validation_mm,
        "validation_frames": t.get("validation_frames"),
        "holdout_markers": t.get("holdout_markers"),
        "holdout_landmarks": len(holdout) if isinstance(holdout, list) else None,
        "landmarks": t.get("landmarks"),
        "device": t.get("device"), "seed": t.get("seed"), "lr": t.get("lr"), "batch_size": t.get("batch_size"),
        "schedule": _dict(t.get("schedule")).get("kind"),
        "basis": _dict(t.get("basis")) or None,
        "linear_fit": _drop_none({"alpha": fit.get("alpha"), "chosen_on": fit.get("chosen_on"),
                                  "validation_marker_error_mm": _number(fit.get("validation_marker_error_mm"))})
        or None,
        "loss": {k: v for k, v in _dict(last.get("train")).items() if _number(v) is not None} or None,
        "residuals": _list(t.get("residuals")) or None, "canonical": t.get("canonical"),
    }
    return _drop_none(out)


def _weights(path: Path, recorded, verify: bool) -> dict:
    import hashlib

    if not path.is_file():
        raise InputError(f"{path}: missing; the model folder is incomplete: retrain the model or restore the file")
    out = {"bytes": path.stat().st_size, "sha256": recorded if isinstance(recorded, str) else None}
    if verify:
        if out["sha256"] is None:
            raise InputError(f"{path.parent / 'config.json'}: records no sha256 of {path.name} (written by an older "
                             "soma), so --verify cannot check it; retrain the model to record it")
        digest = hashlib.sha256()
        with open(path, "rb") as stream:
            for block in iter(lambda: stream.read(1 << 20), b""):
                digest.update(block)
        if digest.hexdigest() != out["sha256"]:
            raise InputError(f"{path}: its sha256 ({digest.hexdigest()[:12]}) is not the one config.json records "
                             f"({out['sha256'][:12]}): the file is damaged or was replaced; restore it or retrain "
                             "the model")
        out["verified"] = True
    return out


def _checkpoint(path: Path, verify: bool) -> dict:
    state = _read_json(path / "state.json", "a checkpoint state file")
    if not isinstance(state, dict):
        raise InputError(f"{path / 'state.json'}: not a training checkpoint state (not a JSON object); give a "
                         "folder written by soma train under MODEL/checkpoints")
    config = _dict(state.get("config"))
    hyper = _dict(state.get("hyper"))
    summary = {"kind": "checkpoint", "path": str(path), "epoch": state.get("epoch"), "step": state.get("step"),
               "frames": hyper.get("frames"), "architecture": config.get("architecture"),
               "ablation": config.get("ablation"), "canonical_digest": config.get("canonical_digest"),
               "history": len(_list(state.get("history"))),
               "files": sorted(p.name for p in path.iterdir() if p.is_file()), "bytes_on_disk": _size(path)}
    last = next((h for h in reversed(_list(state.get("history"))) if isinstance(h, dict)), {})
    summary["validation_marker_error_mm"] = _number(_dict(last.get("validation")).get("marker_error_mm"))
    return _drop_none(summary)


# ---------------------------------------------------------------------------------------------- exports

def _export(path: Path, verify: bool) -> dict:
    record = _read_json(path / "export.json", "an export record")
    if not isinstance(record, dict):
        raise InputError(f"{path / 'export.json'}: not an export record (not a JSON object); give a folder "
                         "written by soma export")
    if "drawn" in record and "layers" not in record:
        return _overlay_export(path, record)
    layers = {name: _drop_none({"vertices": _dict(v).get("vertices"), "faces": _dict(v).get("faces"),
                                "files": _dict(v).get("files")})
              for name, v in _dict(record.get("layers")).items()}
    frames = _dict(record.get("frames"))
    files = sorted(p.name for p in path.iterdir() if p.is_file())
    summary = {"kind": "export", "path": str(path), "format": record.get("format"), "layers": layers,
               "frames": frames.get("count"), "first_frame": frames.get("first"), "last_frame": frames.get("last"),
               "frame_step": frames.get("step"), "fps": record.get("fps"), "files": len(files),
               # soma-formats(5), "Export folders": vertices in metres; the up axis is the one the headers state
               "units": record.get("units", "m"), "up": record.get("up"), "colors": record.get("colors"),
               "muscles": [m.get("name") for m in _list(record.get("muscles")) if isinstance(m, dict)] or None,
               "views": record.get("views"), "retargeted": "retarget" in record or None,
               "source": record.get("source"), "rig": _export_rig(record.get("rig")),
               "bytes_on_disk": _size(path)}
    return _drop_none(summary)


def _export_rig(rig) -> dict | None:
    """export.json's "rig" (soma export --rig): the stated morph error and, per layer, the morph targets, the
    largest error after skinning and the joints per vertex; None for an export without one."""
    rig = _dict(rig)
    layers = {str(name): _drop_none({"morph_targets": _number(v.get("morph_targets")),
                                     "max_error_mm": _number(v.get("max_error_mm")),
                                     "influences": _number(v.get("influences"))})
              for name, v in rig.items() if isinstance(v, dict)}
    out = _drop_none({"morph_error_mm": _number(rig.get("morph_error_mm")), "layers": layers or None,
                      "bytes": _number(rig.get("bytes"))})
    return out or None


def _overlay_export(path: Path, record: dict) -> dict:
    """An overlay folder (soma export DETECTIONS|TRACKS --videos): what was drawn, on which cameras' frames."""
    frames = _dict(record.get("frames"))
    files = sorted(p.name for p in path.iterdir() if p.is_file())
    drawn = {str(k): v for k, v in _dict(record.get("drawn")).items() if _number(v) is not None}
    fmt = record.get("format")
    media = {}
    first = next((name for name in files if name.lower().endswith(f".{fmt}")), None) if isinstance(fmt, str) else None
    if first is not None:  # the size (and rate) of what was drawn on: the first image or video
        try:
            seen = (_video if fmt == "mp4" else _image)(path / first, False)
            media = {"image_size": [seen["width"], seen["height"]], "fps": seen.get("fps") if fmt == "mp4" else None}
        except InputError:
            media = {}
    return _drop_none({"kind": "export", "path": str(path), "format": fmt,
                       "overlay": record.get("kind") if isinstance(record.get("kind"), str) else "capture",
                       "cameras": [str(c) for c in _list(record.get("cameras"))], "drawn": drawn,
                       "frames": frames.get("count"), "first_frame": frames.get("first"),
                       "last_frame": frames.get("last"), "frame_step": frames.get("step"),
                       "error_scale_px": _number(record.get("error_scale_px")), **media,
                       "source": record.get("source"), "detections": record.get("detections"),
                       "tracks": record.get("tracks"), "videos": record.get("videos"), "files": len(files),
                       "file_names": files if len(files) <= 12 else None, "bytes_on_disk": _size(path)})


def _markers_file(path: Path, verify: bool) -> dict:
    import numpy as np

    if path.suffix.lower() == ".trc":
        from soma_cli.formats.trc import read_trc as read
    else:
        from soma_cli.formats.c3d import read_c3d as read
    table = read(path)
    points = np.asarray(table.points)
    seen = np.isfinite(points).all(axis=-1)
    return _drop_none({"kind": path.suffix.lower()[1:], "path": str(path), "markers": len(table.names),
                       "frames": int(points.shape[0]), "fps": table.fps, "first_frame": table.first_frame,
                       "units": table.units, "up": table.up,
                       "present_pct": round(100.0 * float(seen.mean()), 2) if seen.size else None,
                       "names": list(table.names), "bytes_on_disk": _size(path)})


def _markers_csv(path: Path, verify: bool) -> dict:
    from soma_cli.formats.textfile import read_text_file

    lines = read_text_file(path, "a marker CSV file", "CSV text").splitlines()
    header = [line[2:] for line in lines if line.startswith("# ")]
    body = [line for line in lines if not line.startswith("#")]
    rows = list(csv.reader(body))
    if not rows or rows[0][:2] != ["frame", "time_s"] or (len(rows[0]) - 2) % 3:
        raise InputError(f"{path}: not a file soma writes: a marker CSV starts its columns with frame, time_s and "
                         "three columns per marker (soma export TRACKS -f csv)")
    names = [c[:-2] for c in rows[0][2::3]]
    data = rows[1:]
    cells = sum(len(r) - 2 for r in data)
    filled = sum(1 for r in data for c in r[2:] if c != "")
    notes = {}
    for line in header:
        if line.startswith("units:"):
            parts = [p.strip() for p in line.split(";")]
            notes["units"] = parts[0].split(":", 1)[1].strip()
            if len(parts) > 1 and parts[1].startswith("axes:"):
                notes["axes"] = parts[1].split(":", 1)[1].strip()
        elif line.startswith("frame rate:"):
            match = re.match(r"frame rate:\s*([0-9.eE+-]+)", line)
            notes["fps"] = float(match.group(1)) if match else None
    return _drop_none({"kind": "csv", "path": str(path), "markers": len(names), "frames": len(data),
                       "fps": notes.get("fps"), "units": notes.get("units"), "axes": notes.get("axes"),
                       "first_frame": int(data[0][0]) if data and data[0][0].isdigit() else None,
                       "present_pct": round(100.0 * filled / cells, 2) if cells else None, "names": names,
                       "header": header, "bytes_on_disk": _size(path)})


# ---------------------------------------------------------------------------------------------- meshes, images, videos

MEDIA_KINDS = {".obj": "obj", ".ply": "ply", ".pc2": "pc2", ".glb": "glb", ".png": "image", ".jpg": "image",
               ".jpeg": "image", ".mp4": "video", ".mkv": "video", ".avi": "video", ".usdc": "usd", ".usda": "usd",
               ".usd": "usd"}
_HEADER_FACTS = re.compile(r"units: (\w+); up axis: (\w)")


def _header_facts(comments: list[str]) -> dict:
    """units and up axis from the header comment soma writes ("units: metres; up axis: y ...")."""
    for line in comments:
        match = _HEADER_FACTS.search(line)
        if match:
            return {"units": {"metres": "m"}.get(match.group(1), match.group(1)), "up": match.group(2)}
    return {}


def _obj(path: Path, verify: bool) -> dict:
    counts = {"v": 0, "vn": 0, "vt": 0, "f": 0}
    comments, parts, colours = [], [], False
    try:
        with open(path, encoding="utf-8", errors="replace") as stream:
            for line in stream:
                tag, _, rest = line.partition(" ")
                if tag in counts:
                    counts[tag] += 1
                    if tag == "v" and counts["v"] == 1:
                        colours = len(rest.split()) >= 6
                elif tag == "#" and not any(counts.values()):
                    comments.append(rest.strip())
                elif tag == "o":
                    parts.append(rest.strip())
    except OSError as error:
        raise InputError(f"{path}: cannot read: {error.strerror or error}") from None
    if counts["v"] == 0:
        raise InputError(f"{path}: not a file or folder soma writes (an OBJ file without vertices); give a mesh "
                         "soma exported or a subject's layer")
    return _drop_none({"kind": "obj", "path": str(path), "vertices": counts["v"], "faces": counts["f"],
                       "normals": counts["vn"], "uvs": counts["vt"], "colors": colours, "parts": parts or None,
                       **_header_facts(comments), "header": comments, "bytes_on_disk": _size(path)})


def _ply(path: Path, verify: bool) -> dict:
    with open(path, "rb") as stream:
        head = stream.read(65536)
    if not head.startswith(b"ply") or b"end_header" not in head:
        raise InputError(f"{path}: not a PLY file (no ply ... end_header header)")
    lines = head[: head.index(b"end_header")].decode("ascii", "replace").splitlines()
    elements, comments, fmt, properties = {}, [], None, {}
    current = None
    for line in lines[1:]:
        words = line.split()
        if not words:
            continue
        if words[0] == "format" and len(words) > 1:
            fmt = words[1]
        elif words[0] == "comment":
            comments.append(line[len("comment"):].strip())
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            current = words[1]
            elements[current] = int(words[2])
            properties[current] = []
        elif words[0] == "property" and current is not None:
            properties[current].append(words[-1])
    parts = [c.split(" ", 2)[2] for c in comments if c.startswith("part ") and len(c.split(" ", 2)) == 3]
    return _drop_none({"kind": "ply", "path": str(path), "format": fmt, "vertices": elements.get("vertex"),
                       "faces": elements.get("face"), "properties": properties.get("vertex"),
                       "parts": parts or None, **_header_facts(comments), "header": comments,
                       "bytes_on_disk": _size(path)})


def _pc2(path: Path, verify: bool) -> dict:
    import struct

    from soma_cli.formats.pc2 import HEADER_BYTES, MAGIC

    with open(path, "rb") as stream:
        head = stream.read(HEADER_BYTES)
    if len(head) < HEADER_BYTES or head[:12] != MAGIC:
        raise InputError(f"{path}: not a PC2 point cache (no POINTCACHE2 header)")
    _, version, points, start, rate, samples = struct.unpack("<12siiffi", head)
    size = _size(path)
    if size != HEADER_BYTES + 12 * points * samples:
        raise InputError(f"{path}: PC2 header ({points} points, {samples} samples) does not match the file's "
                         f"{size} bytes: the file is truncated or damaged; export it again")
    return {"kind": "pc2", "path": str(path), "version": version, "points": points, "samples": samples,
            "start_frame": start, "sample_rate": rate, "units": "m", "bytes_on_disk": size}


def _glb(path: Path, verify: bool) -> dict:
    import struct

    with open(path, "rb") as stream:
        head = stream.read(20)
        if len(head) < 20 or head[:4] != b"glTF":
            raise InputError(f"{path}: not a GLB file (no glTF binary header)")
        version, _total, length, chunk = struct.unpack("<IIII", head[4:20])
        if chunk != 0x4E4F534A or length > 256 << 20:
            raise InputError(f"{path}: GLB without a JSON chunk first; export it again")
        try:
            document = json.loads(stream.read(length))
        except (ValueError, UnicodeDecodeError):
            raise InputError(f"{path}: the GLB's JSON chunk is not valid JSON; export it again") from None
    document = _dict(document)
    meshes = _list(document.get("meshes"))
    return _drop_none({"kind": "glb", "path": str(path), "version": version,
                       "generator": _dict(document.get("asset")).get("generator"),
                       "nodes": len(_list(document.get("nodes"))), "meshes": len(meshes),
                       "morph_targets": max((len(_list(_dict(p).get("targets"))) for m in meshes
                                             for p in _list(_dict(m).get("primitives"))), default=0),
                       "skins": len(_list(document.get("skins"))),
                       "animations": len(_list(document.get("animations"))),
                       "bytes_on_disk": _size(path)})


_USD_UNITS = {1.0: "m", 0.01: "cm", 0.001: "mm"}


def _usd(path: Path, verify: bool) -> dict:
    """A USD stage (soma export -f usd: time-sampled meshes; with --rig a UsdSkel skeleton, its animation and
    blend shapes): the stage's units, up axis and time codes, every mesh, every skeleton."""
    try:
        from pxr import Tf, Usd, UsdGeom, UsdSkel
    except ImportError:
        raise InputError(f"{path}: reading a USD stage needs the USD library: pip install 'soma-cli[usd]' (or "
                         "usd-core)") from None
    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException:
        stage = None
    if stage is None:
        raise InputError(f"{path}: not a USD stage the USD library can open (not a USD file, or a damaged one); "
                         "export it again")
    meters = float(UsdGeom.GetStageMetersPerUnit(stage))
    meshes, skeletons, animations = [], [], {}
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Mesh):
            mesh = UsdGeom.Mesh(prim)
            points = mesh.GetPointsAttr()
            samples = points.GetTimeSamples()
            value = points.Get(samples[0]) if samples else points.Get()
            counts = mesh.GetFaceVertexCountsAttr().Get()
            binding = UsdSkel.BindingAPI(prim)
            shapes = binding.GetBlendShapesAttr().Get() if prim.HasAPI(UsdSkel.BindingAPI) else None
            skeleton = binding.GetSkeletonRel().GetTargets() if prim.HasAPI(UsdSkel.BindingAPI) else []
            meshes.append(_drop_none({"path": str(prim.GetPath()), "points": len(value) if value is not None else 0,
                                      "faces": len(counts) if counts is not None else 0,
                                      "time_samples": len(samples), "blend_shapes": len(shapes) if shapes else None,
                                      "skeleton": str(skeleton[0]) if skeleton else None}))
        elif prim.IsA(UsdSkel.Skeleton):
            skeleton = UsdSkel.Skeleton(prim)
            joints = skeleton.GetJointsAttr().Get()
            source = UsdSkel.BindingAPI(prim).GetAnimationSourceRel().GetTargets() \
                if prim.HasAPI(UsdSkel.BindingAPI) else []
            skeletons.append(_drop_none({"path": str(prim.GetPath()), "joints": len(joints) if joints else 0,
                                         "animation": str(source[0]) if source else None}))
        elif prim.IsA(UsdSkel.Animation):
            animation = UsdSkel.Animation(prim)
            shapes = animation.GetBlendShapesAttr().Get()
            animations[str(prim.GetPath())] = {
                "time_samples": max(animation.GetRotationsAttr().GetNumTimeSamples(),
                                    animation.GetTranslationsAttr().GetNumTimeSamples()),
                "blend_shapes": len(shapes) if shapes else 0}
    for skeleton in skeletons:
        if skeleton.get("animation") in animations:
            skeleton.update({k: v for k, v in animations[skeleton["animation"]].items()})
    frames = max([m["time_samples"] for m in meshes] + [a["time_samples"] for a in animations.values()], default=0)
    default = stage.GetDefaultPrim()
    fps = float(stage.GetTimeCodesPerSecond())
    return _drop_none({"kind": "usd", "path": str(path), "format": path.suffix.lower()[1:],
                       "units": _USD_UNITS.get(meters, f"{meters:g} m"), "meters_per_unit": meters,
                       "up": str(UsdGeom.GetStageUpAxis(stage)).lower(), "fps": fps if frames else None,
                       "frames": frames, "start_time": stage.GetStartTimeCode() if stage.HasAuthoredTimeCodeRange()
                       else None, "end_time": stage.GetEndTimeCode() if stage.HasAuthoredTimeCodeRange() else None,
                       "default_prim": str(default.GetPath()) if default else None,
                       "comment": stage.GetRootLayer().comment or None, "meshes": meshes,
                       "skeletons": skeletons or None, "bytes_on_disk": _size(path)})


def _image(path: Path, verify: bool) -> dict:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(f"{path}: not an image OpenCV can read; give a PNG or JPEG file")
    return {"kind": "image", "path": str(path), "width": int(image.shape[1]), "height": int(image.shape[0]),
            "channels": int(image.shape[2]) if image.ndim == 3 else 1, "dtype": str(image.dtype),
            "bytes_on_disk": _size(path)}


def _video(path: Path, verify: bool) -> dict:
    import cv2

    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise InputError(f"{path}: not a video OpenCV can read")
        fps = float(capture.get(cv2.CAP_PROP_FPS))
        return {"kind": "video", "path": str(path), "width": int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)),
                "height": int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)),
                "frames": int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), "fps": fps if math.isfinite(fps) else None,
                "codec": _fourcc(capture.get(cv2.CAP_PROP_FOURCC)), "bytes_on_disk": _size(path)}
    finally:
        capture.release()


def _fourcc(value) -> str | None:
    code = int(value)
    text = "".join(chr((code >> (8 * k)) & 0xFF) for k in range(4))
    return text if code and text.isprintable() else None


# ---------------------------------------------------------------------------------------------- reports

TABLE_COLUMNS = ("frames", "observations", "mpme_mm", "medpme_mm", "p90_mm", "dre25_mm")


def _evaluation(path: Path, verify: bool) -> dict:
    if path.suffix.lower() == ".csv":
        rows = _csv_rows(path)  # the rows, then the --by-muscle rows (muscle other than "all")
        by_muscle = [r for r in rows if r.get("muscle") not in (None, "all")]
        rows = [r for r in rows if r.get("muscle") in (None, "all")]
        report = {"models": [], "shots": [], "by_muscle": by_muscle}
        source = "csv"
    else:
        report = _read_json(path, "an evaluation report")
        if not isinstance(report, dict) or not isinstance(report.get("rows"), list):
            raise InputError(f"{path}: not an evaluation report (no \"rows\" list); give a file written by soma "
                             "eval -o REPORT.json")
        rows = [r for r in report["rows"] if isinstance(r, dict)]
        source = "json"
    labels = ("shot", "muscle", "landmarks", "method", "architecture", "ablation")
    rows = [{k: (json.dumps(v) if k in labels and v is not None and not isinstance(v, str) else v)
             for k, v in r.items()} for r in rows]
    shots = []
    for s in _list(report.get("shots")):
        if isinstance(s, dict):
            shots.append(_drop_none({"name": s.get("name"), "frames": s.get("frames"),
                                     "coverage_pct": _number(s.get("coverage_pct")), "truth": s.get("truth_shot")
                                     if s.get("truth") else None, "path": s.get("path")}))
    if not shots:  # a CSV report: the shots of its rows
        for name in dict.fromkeys(r.get("shot") for r in rows if r.get("shot") not in (None, "all")):
            frames = next((r.get("frames") for r in rows if r.get("shot") == name), None)
            shots.append(_drop_none({"name": name, "frames": frames}))
    models = [_drop_none({"name": m.get("name"), "architecture": m.get("architecture"),
                          "ablation": m.get("ablation"), "path": m.get("path")})
              for m in _list(report.get("models")) if isinstance(m, dict)]
    if not models:
        for row in rows:
            if row.get("method") not in (None, "", "LBS") and row.get("method") not in [m["name"] for m in models]:
                models.append(_drop_none({"name": row["method"], "architecture": row.get("architecture") or None,
                                          "ablation": row.get("ablation") or None}))
    table = [{"method": r.get("method"), "landmarks": r.get("landmarks", "all"),
              **{c: r.get(c) for c in TABLE_COLUMNS}}
             for r in rows if r.get("shot") == "all" and r.get("muscle", "all") == "all"]
    summary = {"kind": "evaluation", "path": str(path), "format": source, "models": models, "shots": shots,
               "rows": len(rows), "all": table}
    if report.get("canonical"):
        summary["canonical"] = report["canonical"]
    if _list(report.get("truth_regions")):
        summary["truth_regions"] = len(report["truth_regions"])
    if _list(report.get("by_muscle")):
        summary["by_muscle"] = len(report["by_muscle"])
    return summary


def _csv_rows(path: Path) -> list[dict]:
    from soma_cli.formats.textfile import read_text_file

    text = read_text_file(path, "an evaluation CSV", "CSV text")
    reader = csv.DictReader(io.StringIO(text))
    header = reader.fieldnames or []
    if not all(k in header for k in EVAL_KEYS):
        raise InputError(f"{path}: not a file soma writes: a CSV without the columns {', '.join(EVAL_KEYS)} of an "
                         f"evaluation report (soma eval --csv); {NOT_SOMA}")
    rows = []
    for row in reader:
        rows.append({k: _csv_value(v) for k, v in row.items() if k is not None})
    return rows


def _csv_value(text):
    if text is None or text == "":
        return None
    try:
        value = float(text)
    except ValueError:
        return text
    return int(value) if value.is_integer() and "." not in text and "e" not in text.lower() else value


# ---------------------------------------------------------------------------------------------- small JSON files

def _annotation(path: Path, verify: bool) -> dict:
    import numpy as np

    from soma_cli.formats.annotation import load_annotation

    a = load_annotation(path)
    manual = int(np.count_nonzero(a.markers.manual))
    ids = a.markers.ids
    return _drop_none({"kind": "annotation", "path": str(path), "dictionary": a.dictionary,
                       "atlas": a.atlas_path, "atlas_size": [a.width, a.height] if a.width else None,
                       "markers": int(len(ids)), "detected": int(len(ids)) - manual, "manual": manual,
                       "missing": int(len(a.missing)), "landmarks": 4 * int(len(ids)),
                       "ids": [int(ids.min()), int(ids.max())] if len(ids) else None,
                       "repeated_ids": int(np.count_nonzero(a.markers.instances > 0))})


def _suit(path: Path, verify: bool) -> dict:
    import numpy as np

    from soma_cli.formats.suit import DICTIONARY_SIZES, load_suit

    s = load_suit(path)
    return _drop_none({"kind": "suit", "path": str(path), "dictionary": s.dictionary,
                       "dictionary_size": DICTIONARY_SIZES.get(s.dictionary), "markers": int(len(s.ids)),
                       "landmarks": 4 * int(len(s.ids)), "marker_size_m": s.marker_size_m,
                       "quiet_zone_cells": s.quiet_zone_cells,
                       "repeated_ids": int(np.count_nonzero(s.instances > 0)),
                       "atlas": (s.atlas.image if s.atlas else None),
                       "atlas_size": [s.atlas.width, s.atlas.height] if s.atlas else None, "mesh": s.mesh})


def _subject(path: Path, verify: bool) -> dict:
    meta = _read_json(path / "subject.json", "a subject index")
    if not isinstance(meta, dict):
        raise InputError(f"{path / 'subject.json'}: not a subject index (not a JSON object); give a folder "
                         "written by soma synth")
    shots = [_drop_none({"name": s.get("name"), "split": s.get("split"), "frames": s.get("frames"),
                         "load": s.get("load")}) for s in _list(meta.get("shots")) if isinstance(s, dict)]
    return _drop_none({"kind": "subject", "path": str(path), "name": meta.get("name"), "preset": meta.get("preset"),
                       "seed": meta.get("seed"), "fps": meta.get("fps"), "units": meta.get("units"),
                       "up": meta.get("up"), "counts": meta.get("counts"),
                       "muscles": len(_list(meta.get("muscles"))), "shots": shots,
                       "truth": meta.get("truth"), "truth_parts": _subject_truth_parts(path, meta)})


def truth_parts(attrs: dict) -> list[dict]:
    """The named parts of a synthetic subject's truth (synthetic.tissue.PARTS) from its truth store's attributes:
    [{"name", "what", "markers_mm", "body_mm"}] (RMS size at the markers' true corners and over the body's
    vertices, all frames), [] for a truth written before soma synth recorded them."""
    parts = attrs.get("parts") if isinstance(attrs, dict) else None
    if not isinstance(parts, dict):
        return []
    return [{"name": str(name), "what": _dict(p).get("what"), "markers_mm": _number(_dict(p).get("markers_mm")),
             "body_mm": _number(_dict(p).get("body_mm"))} for name, p in parts.items()]


def truth_parts_text(parts: list[dict]) -> list[str]:
    """Lines of `truth_parts`: one per part, its RMS size at the markers and over the body."""
    if not parts:
        return []
    width = max(len(p["name"]) for p in parts)
    lines = ["truth parts (RMS, mm: at the markers / over the body; they sum to d_skin):"]
    def mm(value):
        return f"{value:.2f}" if isinstance(value, (int, float)) else "-"

    lines += [f"  {p['name']:<{width}}  {mm(p['markers_mm']):>6} / {mm(p['body_mm']):<6}  {p.get('what') or ''}"
              for p in parts]
    return lines


def _subject_truth_parts(path: Path, meta: dict) -> list[dict] | None:
    truth = path / str(meta.get("truth") or "truth/truth.zarr")
    if not (truth / "zarr.json").is_file():
        return None
    from soma_cli.formats.store import open_store

    return truth_parts(open_store(truth, "truth").attrs) or None


def _cameras(path: Path, verify: bool) -> dict:
    from soma_cli.formats.cameras import load_cameras

    rig = load_cameras(path)
    cameras = [{"name": c.name, "size": [int(c.width), int(c.height)]} for c in rig.cameras]
    return {"kind": "cameras", "path": str(path), "count": len(cameras), "cameras": cameras}


def _skin_weights(path: Path, verify: bool) -> dict:
    data = _read_json(path, "a skin weights file")
    weights = _dict(data.get("weights"))
    return _drop_none({"kind": "skin-weights", "path": str(path), "vertices": data.get("n_vertices"),
                       "joints": len(_list(data.get("joints"))),
                       "influences": sum(len(_list(v)) for v in weights.values()),
                       "joints_with_weights": sum(1 for v in weights.values() if _list(v))})


def _manifest(path: Path, verify: bool) -> dict:
    data = _read_json(path, "a manifest line")
    return {"kind": "manifest", "path": str(path), "of": data["kind"], "result": data["path"],
            "fields": {k: v for k, v in data.items() if k not in ("kind", "path")}}


def _model_config_file(path: Path, verify: bool) -> dict:
    # a model config not named config.json (copied aside): its fields, without the folder's weights
    config = _read_json(path, "a model config")
    return {"kind": "model", "path": str(path), **_model_config(config),
            "training": _training(_dict(config.get("training")))}


_DESCRIBERS = {"model": _model, "model-config": _model_config_file, "checkpoint": _checkpoint, "export": _export,
               "evaluation": _evaluation, "annotation": _annotation, "suit": _suit, "subject": _subject,
               "cameras": _cameras, "skin-weights": _skin_weights, "manifest": _manifest, "trc": _markers_file,
               "c3d": _markers_file, "markers-csv": _markers_csv, "obj": _obj, "ply": _ply,
               "pc2": _pc2, "glb": _glb, "usd": _usd, "image": _image, "video": _video}


def hint(path: Path) -> str:
    """For a path soma does not describe: where the thing that describes it is, or the list of kinds."""
    for folder in (path.parent, path.parent.parent):
        for marker, what in (("export.json", "export folder"), ("config.json", "model folder"),
                             ("state.json", "training checkpoint"), ("subject.json", "subject folder")):
            if folder != path and (folder / marker).is_file():
                return f"it is part of the {what} {folder}: soma info {folder} describes it"
    if path.is_dir() and any((p / "state.json").is_file() for p in path.iterdir() if p.is_dir()):
        return "a folder of training checkpoints: soma info one of them, or the model folder above"
    return f"{'a folder' if path.is_dir() else 'a file'} of no kind soma knows; {NOT_SOMA}"


# ---------------------------------------------------------------------------------------------- text

def human(n) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def _fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, dict)):
        s = json.dumps(value)
        return s if len(s) <= 100 else s[:97] + "..."
    return str(value)


def _pairs(d: dict, keys, indent="  ") -> list[str]:
    """"key: value" lines of the keys present; a key's unit suffix (_mm, _m, _pct) goes after the value."""
    lines = []
    for k in keys:
        if k not in d:
            continue
        label, unit = k, ""
        for suffix, shown in (("_mm", " mm"), ("_pct", " %"), ("_m", " m")):
            if k.endswith(suffix):
                label, unit = k[: -len(suffix)], shown
                break
        lines.append(f"{indent}{label.replace('_', ' ')}: {_fmt(d[k])}{unit if d[k] is not None else ''}")
    return lines


def text(s: dict) -> str:
    return _TEXT[s["kind"]](s)


def _model_text(s: dict) -> str:
    t = s.get("training", {})
    head = [f"{s['architecture']} model" if s.get("architecture") else "model"]
    if s.get("ablation") not in (None, "none"):
        head.append(f"ablation {s['ablation']}")
    if "steps" in t:
        head.append(f"{t['steps']} steps" + (f", {t['epochs']} epochs" if "epochs" in t else ""))
    if "converged" in t:
        head.append("converged" if t["converged"] else "not converged")
    lines = [f"{s['path']}: " + ", ".join(head) + (f", {human(s['bytes_on_disk'])} on disk" if "bytes_on_disk" in s
                                                  else "")]
    if "note" in s:
        lines.append(f"note: {s['note']}")
    lines.append("model:")
    lines += _pairs(s, ["architecture", "ablation", "format_version", "canonical_digest"])
    basis = []
    if "vertices" in s:
        basis.append(f"{s['vertices']} vertices")
    if "controls" in s:
        basis.append(f"{s['controls']} controls" if s["controls"] else "one output per vertex")
    if "basis_nnz" in s:
        basis.append(f"{s['basis_nnz']} basis entries")
    if basis:
        lines.append("  output basis: " + ", ".join(basis))
    lines += _pairs(s, ["joints", "features", "widths", "dropout", "linear_path"])
    if "weights" in s:
        w = s["weights"]
        state = "sha256 " + (w["sha256"][:12] if w.get("sha256") else "not recorded (an older soma)")
        if w.get("verified"):
            state += ", verified"
        lines.append(f"  weights: {human(w['bytes'])}, {state}")
    if s.get("loss_weights"):
        lines.append("loss weights:")
        lines.append("  " + ", ".join(f"{k} {_fmt(v)}" for k, v in s["loss_weights"].items()))
    lines.append("training:" + ("" if t else " (no training record)"))
    lines += _pairs(t, ["steps", "epochs", "converged", "stop", "frames", "validation_marker_error_mm",
                        "validation_frames"])
    if "holdout_markers" in t or "holdout_landmarks" in t:
        fraction = _number(t.get("holdout_markers"))
        share = f"{100 * fraction:.4g} % of the markers" if fraction is not None else "markers"
        lines.append(f"  held-out markers: {share}" + (f", {t['holdout_landmarks']} landmarks"
                                                        if "holdout_landmarks" in t else ""))
    lines += _pairs(t, ["landmarks", "schedule", "lr", "batch_size", "device", "seed"])
    if isinstance(t.get("basis"), dict):
        lines.append("  basis: " + ", ".join(f"{k.replace('_', ' ')} {_fmt(v)}" for k, v in t["basis"].items()))
    if "linear_fit" in t:
        fit = t["linear_fit"]
        lines.append("  linear fit: " + ", ".join(
            ([f"alpha {_fmt(fit['alpha'])}"] if "alpha" in fit else [])
            + ([f"chosen on {fit['chosen_on']}"] if "chosen_on" in fit else [])
            + ([f"validation marker error {_fmt(fit['validation_marker_error_mm'])} mm"]
               if "validation_marker_error_mm" in fit else [])))
    if t.get("loss"):
        lines.append("  last loss terms: " + ", ".join(f"{k} {_fmt(v)}" for k, v in t["loss"].items()))
    if t.get("residuals"):
        lines.append("  residuals: " + ", ".join(map(str, t["residuals"])))
    lines += _pairs(t, ["canonical"])
    if "checkpoints" in s:
        c = s["checkpoints"]
        lines.append(f"checkpoints: {c['count']}" + (f", latest {c['latest']}" if c.get("latest") else ""))
    return "\n".join(lines)


def _checkpoint_text(s: dict) -> str:
    lines = [f"{s['path']}: training checkpoint of a {s.get('architecture', '?')} model, epoch {_fmt(s.get('epoch'))}, "
             f"step {_fmt(s.get('step'))}, {human(s['bytes_on_disk'])} on disk"]
    lines += _pairs(s, ["ablation", "frames", "validation_marker_error_mm", "history", "canonical_digest"], "")
    lines.append("files: " + ", ".join(s["files"]))
    return "\n".join(lines)


def _export_text(s: dict) -> str:
    if "overlay" in s:
        return _overlay_text(s)
    layers = ", ".join(s["layers"]) or "no layers"
    lines = [f"{s['path']}: {s.get('format', '?')} export, {layers}, {_fmt(s.get('frames'))} frames, {s['files']} "
             f"files, {human(s['bytes_on_disk'])} on disk"]
    frames = (f"{_fmt(s.get('first_frame'))} to {_fmt(s.get('last_frame'))} step {_fmt(s.get('frame_step'))}"
              + (f" at {_fmt(s['fps'])} Hz" if "fps" in s else ""))
    lines.append(f"frames: {frames}")
    lines += _pairs(s, ["units", "up", "colors"], "")
    lines.append("layers:")
    for name, layer in s["layers"].items():
        lines.append(f"  {name}: {_fmt(layer.get('vertices'))} vertices, {_fmt(layer.get('faces'))} faces, files "
                     f"{_fmt(layer.get('files'))}")
    if s.get("muscles"):
        lines.append(f"muscles: {len(s['muscles'])} ({', '.join(map(str, s['muscles']))})")
    if "rig" in s:
        rig = s["rig"]
        lines.append("rig: one skinned mesh per layer with morph targets"
                     + (f", stated error {_fmt(rig['morph_error_mm'])} mm" if "morph_error_mm" in rig else "")
                     + (f", {human(rig['bytes'])}" if "bytes" in rig else ""))
        for name, layer in rig.get("layers", {}).items():
            lines.append(f"  {name}: {_fmt(layer.get('morph_targets'))} morph targets, "
                         f"{_fmt(layer.get('max_error_mm'))} mm reached after skinning (max over vertices and frames), "
                         f"{_fmt(layer.get('influences'))} joints per vertex")
    lines += _pairs(s, ["views", "retargeted"], "")
    if isinstance(s.get("source"), dict):
        lines.append("source:")
        lines += [f"  {k}: {_fmt(v)}" for k, v in s["source"].items()]
    elif "source" in s:
        lines.append(f"source: {_fmt(s['source'])}")
    return "\n".join(lines)


def _overlay_text(s: dict) -> str:
    cameras = s.get("cameras", [])
    lines = [f"{s['path']}: {s.get('format', '?')} overlay of a {s['overlay']} store, {len(cameras)} camera(s), "
             f"{_fmt(s.get('frames'))} frames, {s['files']} files, {human(s['bytes_on_disk'])} on disk"]
    lines.append(f"frames: {_fmt(s.get('first_frame'))} to {_fmt(s.get('last_frame'))} step "
                 f"{_fmt(s.get('frame_step'))}" + (f", videos at {_fmt(s['fps'])} Hz" if "fps" in s else ""))
    if "image_size" in s:
        lines.append(f"{'video' if s.get('format') == 'mp4' else 'images'}: {s['image_size'][0]}x"
                     f"{s['image_size'][1]} px (the cameras' own frames)")
    drawn = s.get("drawn", {})
    lines.append("cameras: " + (", ".join(f"{c} ({_fmt(drawn.get(c))} frames)" for c in cameras) or "none"))
    # what render.overlay draws (soma-formats(5), "Export folders", overlays)
    if s.get("detections"):
        lines.append(f"drawn: the detected markers of {s['detections']}: outline, id and corners, light blue "
                     "(magenta where 2D gap filling made the row)")
    if s.get("tracks") or s["overlay"] == "tracks":
        scale = s.get("error_scale_px")
        stops = (f"green 0, yellow {scale / 2:.4g}, red {scale:.4g} px and more" if scale is not None
                 else "green to red")
        lines.append(f"drawn: the points of {s.get('tracks') or s.get('source')} reprojected as rings coloured by "
                     f"their reprojection error ({stops}; grey unknown)")
        if scale is not None:
            lines.append(f"error scale: {scale:.4g} px (drawn red)")
    lines += _pairs(s, ["videos"], "")
    if s.get("file_names"):
        lines.append("files: " + ", ".join(s["file_names"]))
    return "\n".join(lines)


def _usd_text(s: dict) -> str:
    meshes, skeletons = s.get("meshes", []), s.get("skeletons", [])
    rate = f" at {s['fps']:.4g} Hz" if isinstance(s.get("fps"), (int, float)) else ""
    times = (f" (time codes {_fmt(s['start_time'])} to {_fmt(s['end_time'])})" if "start_time" in s else "")
    lines = [f"{s['path']}: USD stage ({s['format']}), {len(meshes)} mesh(es), {len(skeletons)} skeleton(s), "
             f"{s['frames']} frames{rate}{times}, {human(s['bytes_on_disk'])}"]
    lines.append(f"units: {s['units']} (metersPerUnit {s['meters_per_unit']:g})")
    lines += _pairs(s, ["up", "default_prim", "comment"], "")
    for skeleton in skeletons:
        animated = (f", animated by {skeleton['animation']}" + (f" ({skeleton['time_samples']} time samples"
                    + (f", {skeleton['blend_shapes']} blend-shape weights" if skeleton.get("blend_shapes") else "")
                    + ")" if "time_samples" in skeleton else "")) if "animation" in skeleton else ", not animated"
        lines.append(f"skeleton {skeleton['path']}: {skeleton['joints']} joints{animated}")
    lines.append("meshes:" + ("" if meshes else " none"))
    groups: dict[str, list] = {}
    for mesh in meshes:  # the parts of one layer (the individual muscles) share a parent: one line for them
        groups.setdefault(mesh["path"].rsplit("/", 1)[0], []).append(mesh)

    def detail(m):
        out = f"{m['points']} points, {m['faces']} faces, "
        out += (f"{m['time_samples']} time samples" if m["time_samples"] else
                "rest points" if "skeleton" in m else "static points")
        if "skeleton" in m:
            out += f", skinned by {m['skeleton']}"
        if "blend_shapes" in m:
            out += f", {m['blend_shapes']} blend shapes"
        return out

    for parent, members in groups.items():
        if len(members) <= 3:
            lines += [f"  {m['path']}: {detail(m)}" for m in members]
            continue
        names = [m["path"].rsplit("/", 1)[1] for m in members]
        samples = sorted({m["time_samples"] for m in members})
        lines.append(f"  {parent}: {len(members)} meshes, {sum(m['points'] for m in members)} points, "
                     f"{sum(m['faces'] for m in members)} faces, "
                     + (f"{samples[0]} time samples each" if len(samples) == 1 and samples[0] else
                        "static points" if samples == [0] else f"{samples[0]} to {samples[-1]} time samples")
                     + f" ({', '.join(names[:8])}{', ...' if len(names) > 8 else ''})")
    return "\n".join(lines)


def _evaluation_text(s: dict) -> str:
    lines = [f"{s['path']}: evaluation report ({s['format'].upper()}), {len(s['models'])} model(s), "
             f"{len(s['shots'])} shot(s), {s['rows']} rows"]
    lines.append("models:" + ("" if s["models"] else " (none)"))
    for m in s["models"]:
        lines.append(f"  {m.get('name')}: {m.get('architecture', '-')}, ablation {m.get('ablation', '-')}"
                     + (f", {m['path']}" if "path" in m else ""))
    lines.append("shots:")
    for shot in s["shots"]:
        extra = f", coverage {shot['coverage_pct']:.2f} %" if "coverage_pct" in shot else ""
        extra += f", truth {shot['truth']}" if "truth" in shot else ""
        lines.append(f"  {shot.get('name')}: {_fmt(shot.get('frames'))} frames{extra}")
    lines.append("all shots (mm):")
    width = max([len(str(r["method"])) for r in s["all"]] + [6])
    lwidth = max([len(str(r["landmarks"])) for r in s["all"]] + [9])
    lines.append(f"  {'method':<{width}}  {'landmarks':<{lwidth}}  {'MPME':>8} {'MedPME':>8} {'P90':>8} "
                 f"{'DRE>25':>8} {'obs':>9}")
    for r in s["all"]:
        nums = " ".join(f"{_fmt(r.get(c)):>8}" for c in ("mpme_mm", "medpme_mm", "p90_mm", "dre25_mm"))
        lines.append(f"  {r['method']!s:<{width}}  {r['landmarks']!s:<{lwidth}}  {nums} "
                     f"{_fmt(r.get('observations')):>9}")
    lines += _pairs(s, ["canonical", "truth_regions", "by_muscle"], "")
    return "\n".join(lines)


def _annotation_text(s: dict) -> str:
    size = f" ({s['atlas_size'][0]}x{s['atlas_size'][1]} px)" if "atlas_size" in s else ""
    lines = [f"{s['path']}: annotation, {s['markers']} markers ({s['detected']} detected, {s['manual']} by hand), "
             f"{s['missing']} missing, dictionary {s['dictionary']}"]
    lines.append(f"atlas: {_fmt(s.get('atlas'))}{size}")
    lines += _pairs(s, ["landmarks", "ids", "repeated_ids"], "")
    return "\n".join(lines)


def _suit_text(s: dict) -> str:
    lines = [f"{s['path']}: suit, {s['markers']} markers ({s['landmarks']} landmarks), dictionary {s['dictionary']}"
             + (f" ({s['dictionary_size']} ids)" if "dictionary_size" in s else "")
             + f", markers {s['marker_size_m'] * 1000:.4g} mm"]
    lines += _pairs(s, ["repeated_ids", "quiet_zone_cells"], "")
    if "atlas" in s:
        size = f" ({s['atlas_size'][0]}x{s['atlas_size'][1]} px)" if "atlas_size" in s else ""
        lines.append(f"atlas: {s['atlas']}{size}")
    lines += _pairs(s, ["mesh"], "")
    return "\n".join(lines)


def _subject_text(s: dict) -> str:
    lines = [f"{s['path']}: subject {_fmt(s.get('name'))}, {len(s['shots'])} shots, {s['muscles']} muscles"
             + (f", {s['fps']:.4g} Hz" if isinstance(s.get("fps"), (int, float)) else "")]
    lines += _pairs(s, ["preset", "seed", "units", "up", "counts", "truth"], "")
    lines.append("shots:")
    lines += [f"  {sh.get('name')}: {_fmt(sh.get('split'))}, {_fmt(sh.get('frames'))} frames" for sh in s["shots"]]
    lines += truth_parts_text(s.get("truth_parts") or [])
    return "\n".join(lines)


def _cameras_text(s: dict) -> str:
    lines = [f"{s['path']}: cameras, {s['count']} cameras"]
    lines += [f"  {c['name']}: {c['size'][0]}x{c['size'][1]} px" for c in s["cameras"]]
    return "\n".join(lines)


def _skin_weights_text(s: dict) -> str:
    return (f"{s['path']}: skin weights, {_fmt(s.get('vertices'))} vertices, {s['joints']} joints "
            f"({s['joints_with_weights']} with weights), {s['influences']} influences")


def _manifest_text(s: dict) -> str:
    lines = [f"{s['path']}: manifest line of a {s['of']} result, {s['result']}"]
    lines += [f"  {k}: {_fmt(v)}" for k, v in s["fields"].items()]
    return "\n".join(lines)


def _markers_text(s: dict) -> str:
    rate = f" at {s['fps']:.4g} Hz" if isinstance(s.get("fps"), (int, float)) else ""
    lines = [f"{s['path']}: {s['kind'].upper()} marker file, {s['markers']} markers, {s['frames']} frames{rate}, "
             f"units {s.get('units', 'not stated')}"]
    lines += _pairs(s, ["first_frame", "up", "axes", "present_pct"], "")
    names = s["names"]
    lines.append("markers: " + ", ".join(names[:12]) + (f", ... ({len(names)} in all)" if len(names) > 12 else ""))
    return "\n".join(lines)


def _mesh_text(s: dict) -> str:
    counts = [f"{s['vertices']} vertices" if s.get("vertices") is not None else None,
              f"{s['faces']} faces" if s.get("faces") is not None else None]
    lines = [f"{s['path']}: {s['kind'].upper()} mesh, " + ", ".join(c for c in counts if c)
             + (f", {human(s['bytes_on_disk'])}" if "bytes_on_disk" in s else "")]
    lines += _pairs(s, ["format", "normals", "uvs", "colors", "units", "up"], "")
    if s.get("properties"):
        lines.append("vertex properties: " + " ".join(s["properties"]))
    if s.get("parts"):
        lines.append(f"parts: {len(s['parts'])} ({', '.join(s['parts'])})")
    lines += [f"header: {line}" for line in s.get("header", [])]
    return "\n".join(lines)


def _pc2_text(s: dict) -> str:
    return (f"{s['path']}: PC2 point cache, {s['points']} points, {s['samples']} samples from frame "
            f"{s['start_frame']:.6g} every {s['sample_rate']:.6g} frames, units {s['units']}, "
            f"{human(s['bytes_on_disk'])}")


def _glb_text(s: dict) -> str:
    lines = [f"{s['path']}: GLB (glTF {s['version']}), {s['nodes']} nodes, {s['meshes']} meshes, {s['skins']} skins, "
             f"{s['morph_targets']} morph targets, {s['animations']} animations, {human(s['bytes_on_disk'])}"]
    lines += _pairs(s, ["generator"], "")
    return "\n".join(lines)


def _image_text(s: dict) -> str:
    return (f"{s['path']}: image, {s['width']}x{s['height']} px, {s['channels']} channel(s) of {s['dtype']}, "
            f"{human(s['bytes_on_disk'])}")


def _video_text(s: dict) -> str:
    rate = f" at {s['fps']:.4g} Hz" if s.get("fps") else ""
    return (f"{s['path']}: video, {s['width']}x{s['height']} px, {s['frames']} frames{rate}"
            + (f", codec {s['codec']}" if s.get("codec") else "") + f", {human(s['bytes_on_disk'])}")


_TEXT = {"model": _model_text, "checkpoint": _checkpoint_text, "export": _export_text,
         "evaluation": _evaluation_text, "annotation": _annotation_text, "suit": _suit_text,
         "subject": _subject_text, "cameras": _cameras_text, "skin-weights": _skin_weights_text,
         "manifest": _manifest_text, "trc": _markers_text, "c3d": _markers_text, "csv": _markers_text,
         "obj": _mesh_text, "ply": _mesh_text, "pc2": _pc2_text, "glb": _glb_text, "image": _image_text,
         "usd": _usd_text, "video": _video_text}
