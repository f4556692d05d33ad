"""Annotation JSON: the suit's markers located in the texture atlas of the bind scan (`soma annotate` writes
it, `soma bind` reads it), and the same format for hand-made corners, which may be partial.

`load_annotation(path)` reads a complete annotation; `load_annotation(path, partial=True)` reads manual
corners (null corners, one marker over several records) for `soma_cli.anatomy.atlas.merge_annotations`.
Every problem is an InputError with one line "FILE: marker ID/INSTANCE: what is wrong" (or "FILE: ..."
when it is not about one marker). `save_annotation` writes the file atomically; loading it gives back
an equal annotation, every number bit for bit.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from soma_cli.anatomy.atlas import AtlasMarkers, marker_label
from soma_cli.capture.dictionaries import DEFAULT_DICTIONARY, DICTIONARY_SIZES
from soma_cli.errors import InputError
from soma_cli.formats.textfile import check_header, describe_value, read_json_file, write_text_atomic

FORMAT_NAME = "soma-annotation"
FORMAT_VERSION = 1
SOURCES = ("detected", "manual")
MAX_INTEGER = (1 << 31) - 1  # instances and atlas sizes are stored as 32/64-bit integers and compared as floats

ANNOTATION_JSON_FIELDS = """
An annotation JSON file says where the suit's ArUco markers lie in the texture atlas of the bind scan
(paper 3.2): `soma annotate` writes it from the markers it detects in the atlas and the corners given
by hand, and `soma bind` reads it to place every marker corner on the skin mesh. Pixel coordinates
are atlas pixels: x the column, y the row, (0, 0) the centre of the top-left texel, so a point of UV
(u, v) (v up) lies at x = u W - 0.5, y = (1 - v) H - 0.5. All numbers must be finite (NaN and
Infinity are refused); fields not listed here are ignored.

format
    "soma-annotation" (string, required): how the file is recognised, whatever its name.
version
    1 (integer, required); a file of a newer version is refused.
atlas
    the texture atlas the corners refer to, an object (required).
atlas.path
    the atlas image file, as a path relative to the folder of the annotation file or absolute
    (string, required).
atlas.width, atlas.height
    the atlas size in pixels, positive integers (required). Every corner lies in
    -0.5 <= x <= width - 0.5, -0.5 <= y <= height - 0.5.
dictionary
    the ArUco dictionary of the markers, an OpenCV name such as "DICT_4X4_1000" (string, required).
markers
    the markers found, an array of objects (required, possibly empty), each (id, instance) at most
    once. Their order carries no meaning: the suit's order gives the landmark numbers.
markers[].id
    the marker's dictionary id, an integer from 0 to the dictionary size minus one (required).
markers[].instance
    which of the suit's markers with this id it is, an integer from 0 (required): ids may be
    printed more than once on a suit (paper: instances 0 and 1).
markers[].corners
    the four corners [[x, y], [x, y], [x, y], [x, y]] in atlas pixels, in OpenCV order: top-left,
    top-right, bottom-right, bottom-left of the marker image (required). Corners of a marker cut by a
    texture seam may lie on different UV islands.
markers[].source
    "detected" (found by the ArUco detector) or "manual" (given by hand) (required).
missing
    the suit's markers found neither way, an array of {"id": ID, "instance": I} (optional, default
    empty); none of them is also in markers.

Corners given by hand (the manual input of `soma annotate`) use the same format with these
differences: atlas and dictionary are optional (with atlas.width and atlas.height, corners must lie
inside the atlas; without them soma annotate checks them against the atlas it reads);
markers[].source is optional ("manual"); a corner may be null (not given in this record); and one
(id, instance) may appear in several records, each giving some of its corners, for example two
corners on one UV island and two on another. When the records are merged with the detections, every
marker given by hand must end with each of its four corners given exactly once, and replaces the
detection of the same (id, instance).

For example:

    {"format": "soma-annotation", "version": 1,
     "atlas": {"path": "skin_atlas.png", "width": 4096, "height": 3890},
     "dictionary": "DICT_4X4_1000",
     "markers": [
       {"id": 12, "instance": 0, "source": "detected",
        "corners": [[101.2, 50.3], [140.8, 51.0], [140.1, 90.6], [100.5, 89.9]]},
       {"id": 12, "instance": 1, "source": "manual",
        "corners": [[2301.0, 77.5], [2330.2, 80.1], [3012.4, 1400.0], [2985.0, 1398.2]]}],
     "missing": [{"id": 513, "instance": 0}]}
"""

FORMAT_DOC = ("Annotation JSON", ANNOTATION_JSON_FIELDS)

__doc__ = f"{__doc__}\nAnnotation JSON\n{ANNOTATION_JSON_FIELDS}"


@dataclass(frozen=True)
class Annotation:
    """An annotation file in memory.

    atlas_path: str, or None (manual corners may omit the atlas). width, height: int or None.
    dictionary: ArUco dictionary name. markers: AtlasMarkers (manual = source "manual"; NaN corners
    only when read with partial=True). missing: (K, 2) int64 (id, instance) pairs.
    """

    atlas_path: str | None
    width: int | None
    height: int | None
    dictionary: str
    markers: AtlasMarkers
    missing: np.ndarray

    @classmethod
    def make(cls, markers: AtlasMarkers, atlas_path: str | None = None, width: int | None = None,
             height: int | None = None, dictionary: str = DEFAULT_DICTIONARY, missing=None) -> "Annotation":
        missing = np.asarray([] if missing is None else missing, dtype=np.int64).reshape(-1, 2)
        return cls(atlas_path, width, height, dictionary, markers, missing)


class _Problem(Exception):
    """One phrase saying what is wrong; the caller adds the file and the marker."""


# --- public API ---------------------------------------------------------------------------------


def load_annotation(path: str | Path, partial: bool = False) -> Annotation:
    """Read an annotation JSON file (`partial`: manual corners, see the format). InputError naming the file."""
    path = Path(path)
    source = str(path)
    document = read_json_file(path, "an annotation JSON file", "annotation JSON", finite=True)
    return annotation_from_json_dict(document, source, partial=partial)


def save_annotation(path: str | Path, annotation: Annotation) -> None:
    """Write `annotation` as annotation JSON (atomically: a reader never sees a half-written file).

    The annotation is validated first (as a complete one), so what is written always loads."""
    path = Path(path)
    document = annotation_to_json_dict(annotation)
    annotation_from_json_dict(document, str(path))
    text = _json_text(document)
    write_text_atomic(path, text)


def annotation_to_json_dict(annotation: Annotation) -> dict:
    """The annotation JSON document, as plain dicts, lists, floats and ints (markers sorted by id, instance)."""
    markers = annotation.markers
    order = np.lexsort((markers.instances, markers.ids))
    entries = []
    for m in order:
        entries.append({
            "id": int(markers.ids[m]), "instance": int(markers.instances[m]),
            "source": "manual" if markers.manual[m] else "detected",
            "corners": [None if not np.isfinite(c).all() else [float(c[0]), float(c[1])] for c in markers.corners[m]],
        })
    document = {"format": FORMAT_NAME, "version": FORMAT_VERSION}
    document["atlas"] = {"path": annotation.atlas_path,
                         "width": None if annotation.width is None else int(annotation.width),
                         "height": None if annotation.height is None else int(annotation.height)}
    document["dictionary"] = annotation.dictionary
    document["markers"] = entries
    document["missing"] = [{"id": int(i), "instance": int(j)} for i, j in np.asarray(annotation.missing).reshape(-1, 2)]
    return document


def annotation_from_json_dict(document, source: str, partial: bool = False) -> Annotation:
    """Parse an annotation JSON document (already decoded); `source` names it in error messages."""
    check_header(document, source, FORMAT_NAME, FORMAT_VERSION, "an annotation file")
    try:
        atlas_path, width, height = _atlas(document.get("atlas"), required=not partial)
        dictionary = _dictionary(document.get("dictionary", None if not partial else DEFAULT_DICTIONARY))
    except _Problem as problem:
        raise InputError(f"{source}: {problem}") from None
    entries = document.get("markers")
    if not isinstance(entries, list):
        raise InputError(f"{source}: \"markers\" must be an array of marker objects, got {describe_value(entries)}")
    n_ids = DICTIONARY_SIZES[dictionary]
    ids = np.zeros(len(entries), dtype=np.int64)
    instances = np.zeros(len(entries), dtype=np.int64)
    corners = np.full((len(entries), 4, 2), np.nan)
    manual = np.zeros(len(entries), dtype=bool)
    seen: dict[tuple[int, int], int] = {}
    for position, entry in enumerate(entries):
        try:
            ids[position], instances[position] = _key(entry, n_ids, dictionary)
        except _Problem as problem:
            raise InputError(f"{source}: markers[{position}]: {problem}") from None
        label = marker_label(ids[position], instances[position])
        try:
            corners[position], manual[position] = _marker(entry, partial, width, height)
        except _Problem as problem:
            raise InputError(f"{source}: marker {label}: {problem}") from None
        key = (int(ids[position]), int(instances[position]))
        if not partial and key in seen:
            raise InputError(f"{source}: marker {label}: given twice (markers[{seen[key]}] and markers[{position}]); "
                             "each (id, instance) at most once")
        seen.setdefault(key, position)
    try:
        missing = _missing(document.get("missing", []), n_ids, dictionary)
    except _Problem as problem:
        raise InputError(f"{source}: {problem}") from None
    if not partial:
        for i, j in missing:
            if (int(i), int(j)) in seen:
                raise InputError(f"{source}: marker {marker_label(i, j)}: listed both in markers and in missing")
    markers = AtlasMarkers(ids, instances, corners, manual)
    return Annotation(atlas_path, width, height, dictionary, markers, missing)


# --- fields -------------------------------------------------------------------------------------


def _finite(number) -> bool:
    """math.isfinite, False for an integer too large for a float."""
    try:
        return math.isfinite(number)
    except OverflowError:
        return False


def _integer(value, what: str, low: int, high: int | None = None) -> int:
    if type(value) is not int or value < low or (high is not None and value > high):
        span = f"{low}..{high}" if high is not None else f">= {low}"
        raise _Problem(f"{what} must be an integer {span}, got {describe_value(value)}")
    return value


def _atlas(atlas, required: bool) -> tuple[str | None, int | None, int | None]:
    if atlas is None:
        if required:
            raise _Problem("\"atlas\" is missing: give {\"path\": ..., \"width\": W, \"height\": H}")
        return None, None, None
    if not isinstance(atlas, dict):
        raise _Problem(f"\"atlas\" must be an object {{\"path\": ..., \"width\": W, \"height\": H}}, "
                       f"got {describe_value(atlas)}")
    path = atlas.get("path")
    if not isinstance(path, str) or not path:
        if required or path is not None:
            raise _Problem(f"atlas.path must be a non-empty string, got {describe_value(path)}")
        path = None
    width, height = atlas.get("width"), atlas.get("height")
    if not required and width is None and height is None:
        return path, None, None
    return path, _integer(width, "atlas.width", 1, MAX_INTEGER), _integer(height, "atlas.height", 1, MAX_INTEGER)


def _dictionary(name) -> str:
    if not isinstance(name, str) or name not in DICTIONARY_SIZES:
        raise _Problem(f"\"dictionary\" must be an OpenCV ArUco dictionary name such as \"{DEFAULT_DICTIONARY}\", "
                       f"got {describe_value(name)}")
    return name


def _key(entry, n_ids: int, dictionary: str) -> tuple[int, int]:
    if not isinstance(entry, dict):
        raise _Problem(f"must be an object with id, instance, corners, source; got {describe_value(entry)}")
    for field in ("id", "instance"):
        if field not in entry:
            raise _Problem(f"missing \"{field}\"")
    marker_id = _integer(entry["id"], f"\"id\" (a {dictionary} id)", 0, n_ids - 1)
    return marker_id, _integer(entry["instance"], "\"instance\"", 0, MAX_INTEGER)


def _marker(entry: dict, partial: bool, width: int | None, height: int | None) -> tuple[np.ndarray, bool]:
    if "corners" not in entry:
        raise _Problem("missing \"corners\"")
    corners = entry["corners"]
    if not isinstance(corners, list):
        raise _Problem(f"\"corners\" must be an array of 4 [x, y] pairs, got {describe_value(corners)}")
    given = sum(c is not None for c in corners)
    if partial and len(corners) != 4:
        raise _Problem(f"\"corners\" must have 4 entries, [x, y] or null, got {len(corners)}")
    if not partial and (len(corners) != 4 or given != 4):
        raise _Problem(f"has {given} corners; each marker needs exactly 4")
    out = np.full((4, 2), np.nan)
    for index, corner in enumerate(corners):
        if corner is None and partial:
            continue
        if not isinstance(corner, list) or len(corner) != 2 \
                or not all(type(c) in (int, float) and _finite(c) for c in corner):
            raise _Problem(f"corner {index} must be [x, y], two finite numbers, got {describe_value(corner)}")
        x, y = float(corner[0]), float(corner[1])
        if width is not None and not (-0.5 <= x <= width - 0.5 and -0.5 <= y <= height - 0.5):
            raise _Problem(f"corner {index} at ({x:g}, {y:g}) lies outside the {width}x{height} atlas")
        out[index] = x, y
    if partial and not np.isfinite(out).any():
        raise _Problem("gives no corner; a record needs at least one")
    source = entry.get("source", "manual" if partial else None)
    if source not in SOURCES:
        raise _Problem(f"\"source\" must be \"detected\" or \"manual\", got {describe_value(source)}")
    return out, source == "manual"


def _missing(value, n_ids: int, dictionary: str) -> np.ndarray:
    if not isinstance(value, list):
        raise _Problem(f"\"missing\" must be an array of {{\"id\": ID, \"instance\": I}}, got {describe_value(value)}")
    out = np.zeros((len(value), 2), dtype=np.int64)
    for position, entry in enumerate(value):
        try:
            out[position] = _key(entry, n_ids, dictionary)
        except _Problem as problem:
            raise _Problem(f"missing[{position}]: {problem}") from None
    return out


def _json_text(document: dict) -> str:
    """The document with one marker per line (readable, diffable, and short)."""
    head = {k: v for k, v in document.items() if k not in ("markers", "missing")}
    lines = ["{" + ", ".join(f"{json.dumps(k)}: {json.dumps(v, allow_nan=False)}" for k, v in head.items()) + ","]
    for field in ("markers", "missing"):
        items = [json.dumps(item, allow_nan=False) for item in document[field]]
        if not items:
            lines.append(f' "{field}": [],')
            continue
        lines.append(f' "{field}": [')
        lines.extend(f"  {item}," for item in items[:-1])
        lines.append(f"  {items[-1]}],")
    lines[-1] = lines[-1].rstrip(",") + "}"
    return "\n".join(lines) + "\n"
