"""The suit JSON file: which ArUco markers the suit carries, in the fixed order that numbers landmarks.

The true corner positions of a synthetic suit are not stored here (they are ground truth, kept in the
synthetic subject's truth folder); a suit file is what a real capture also has.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from soma_cli.capture.dictionaries import DICTIONARY_SIZES
from soma_cli.errors import InputError
from soma_cli.formats.textfile import check_header, read_json_file, write_text_atomic

FORMAT = "soma-suit"
VERSION = 1

FORMAT_DOC = ("suit JSON", """\
A suit file (suit.json) describes the ArUco marker suit: the dictionary, the marker size, and the
list of markers in a fixed order. Marker index m is the marker's position in that list (0-based);
landmark k = 4*m + c, where c is the corner in OpenCV order: 0 top-left, 1 top-right,
2 bottom-right, 3 bottom-left of the marker image, as the detector reports them.

A suit may carry more markers than the dictionary has ids: an id is then printed several times,
told apart by its instance number (0 for the first copy, 1 for the second, ...). Detections only
see the id; triangulation decides which instance a detection belongs to.

Top-level fields (one JSON object):
  format          the string "soma-suit".
  version         1.
  dictionary      an OpenCV predefined dictionary name, e.g. "DICT_4X4_1000".
  marker_size_m   side of the black square (the square the detector finds), in metres; > 0.
  quiet_zone_cells  width of the white border printed around the black square, in marker cells
                  (one cell = marker_size_m / 6 for 4x4 markers); optional, default 1.
  markers         a non-empty list of objects, one per printed marker:
                    id        integer dictionary id, 0 <= id < dictionary size.
                    instance  integer >= 0; each (id, instance) pair appears once.
                    position  optional [x, y, z]: the marker centre on the bind skin, in metres,
                              approximate (given for every marker or for none). Binding uses it to
                              tell the instances of a printed-twice id apart.
  atlas           optional object describing the suit's texture atlas image:
                    width, height  atlas size in pixels (positive integers).
                    image          path of the atlas image (PNG), relative to the suit file.
  mesh            optional path of the mesh (OBJ with UVs) the atlas belongs to, relative to the
                  suit file.

Unknown fields are ignored on reading. A file with a newer version
than the reader knows is refused.""")


@dataclass(frozen=True)
class SuitAtlas:
    width: int
    height: int
    image: str          # relative to the suit file's folder


@dataclass(frozen=True)
class Suit:
    """A marker suit. ids, instances: (M,) int64 in suit order (marker index = position)."""

    dictionary: str
    marker_size_m: float
    ids: np.ndarray
    instances: np.ndarray
    quiet_zone_cells: int = 1
    atlas: SuitAtlas | None = None
    mesh: str | None = None
    source: Path | None = None   # the file it was read from (for resolving relative paths)
    positions: np.ndarray | None = None  # (M, 3) approximate marker centres on the bind skin (m), or None

    @property
    def n_markers(self) -> int:
        return int(self.ids.shape[0])

    @property
    def n_landmarks(self) -> int:
        return 4 * self.n_markers

    def resolve(self, relative: str) -> Path:
        """A path from the file (atlas image, mesh), relative to the suit file's folder."""
        base = self.source.parent if self.source is not None else Path(".")
        return base / relative


def save_suit(path: str | Path, suit: Suit) -> Path:
    """Write `suit` as JSON at `path` (written to a temporary name, then renamed into place)."""
    path = Path(path)
    _check_markers(str(path), suit.dictionary, suit.ids, suit.instances)
    record = {
        "format": FORMAT,
        "version": VERSION,
        "dictionary": suit.dictionary,
        "marker_size_m": float(suit.marker_size_m),
        "quiet_zone_cells": int(suit.quiet_zone_cells),
        "markers": [{"id": int(i), "instance": int(n)} for i, n in zip(suit.ids, suit.instances)],
    }
    if suit.positions is not None:
        positions = np.asarray(suit.positions, dtype=np.float64).reshape(-1, 3)
        if len(positions) != len(suit.ids) or not np.isfinite(positions).all():
            raise ValueError("suit positions must be (M, 3) finite")
        for marker, position in zip(record["markers"], positions):
            marker["position"] = [round(float(c), 6) for c in position]
    if suit.atlas is not None:
        record["atlas"] = {"width": int(suit.atlas.width), "height": int(suit.atlas.height),
                           "image": str(suit.atlas.image)}
    if suit.mesh is not None:
        record["mesh"] = str(suit.mesh)
    # one marker per line keeps the file short and diffable
    fields = [f" {json.dumps(key)}: {json.dumps(value)}" for key, value in record.items() if key != "markers"]
    marker_lines = ",\n".join(f"  {json.dumps(marker)}" for marker in record["markers"])
    fields.append(f' "markers": [\n{marker_lines}\n ]')
    text = "{\n" + ",\n".join(fields) + "\n}"
    write_text_atomic(path, text + "\n")
    return path


def load_suit(path: str | Path) -> Suit:
    """Read and validate a suit file. Raises InputError('FILE: ...; what to do') on any problem."""
    path = Path(path)
    name = str(path)
    record = check_header(read_json_file(path, "a suit file", "suit JSON"), name, FORMAT, VERSION, "a suit file")
    dictionary = record.get("dictionary")
    if not isinstance(dictionary, str) or dictionary not in DICTIONARY_SIZES:
        raise InputError(f"{name}: unknown 'dictionary' {_short(dictionary)}; use an OpenCV name such as 'DICT_4X4_1000'")
    size = record.get("marker_size_m")
    if not _is_finite(size) or size <= 0:
        raise InputError(f"{name}: 'marker_size_m' must be a positive number of metres, got {_short(size)}")
    quiet = record.get("quiet_zone_cells", 1)
    if not _is_int(quiet) or quiet < 0:
        raise InputError(f"{name}: 'quiet_zone_cells' must be an integer >= 0, got {_short(quiet)}")

    markers = record.get("markers")
    if not isinstance(markers, list) or not markers:
        raise InputError(f"{name}: 'markers' must be a non-empty list of {{\"id\", \"instance\"}} objects")
    ids = np.empty(len(markers), dtype=np.int64)
    instances = np.empty(len(markers), dtype=np.int64)
    positions = np.full((len(markers), 3), np.nan)
    for index, marker in enumerate(markers):
        if not isinstance(marker, dict):
            raise InputError(f"{name}: marker {index}: must be an object with 'id' and 'instance'")
        for field in ("id", "instance"):
            if field not in marker:
                raise InputError(f"{name}: marker {index}: missing field {field!r}")
            if not _is_int(marker[field]):
                raise InputError(f"{name}: marker {index}: {field!r} must be an integer, got "
                                 f"{_short(marker[field])}")
            if not -_INT64_LIMIT <= marker[field] < _INT64_LIMIT:
                raise InputError(f"{name}: marker {index}: {field!r} {_short(marker[field])} is out of range")
        ids[index], instances[index] = marker["id"], marker["instance"]
        if "position" in marker:
            position = marker["position"]
            if not isinstance(position, list) or len(position) != 3 or not all(_is_finite(c) for c in position):
                raise InputError(f"{name}: marker {index}: 'position' must be [x, y, z] in metres, got "
                                 f"{_short(position)}")
            positions[index] = position
    _check_markers(name, dictionary, ids, instances)

    atlas = None
    if "atlas" in record:
        block = record["atlas"]
        if not isinstance(block, dict):
            raise InputError(f"{name}: 'atlas' must be an object with 'width', 'height' and 'image'")
        for field in ("width", "height"):
            if not _is_int(block.get(field)) or block[field] <= 0:
                raise InputError(f"{name}: atlas: {field!r} must be a positive integer, got "
                                 f"{_short(block.get(field))}")
        if not isinstance(block.get("image"), str) or not block["image"]:
            raise InputError(f"{name}: atlas: 'image' must be the atlas image's path, got "
                             f"{_short(block.get('image'))}")
        atlas = SuitAtlas(block["width"], block["height"], block["image"])
    mesh = record.get("mesh")
    if mesh is not None and (not isinstance(mesh, str) or not mesh):
        raise InputError(f"{name}: 'mesh' must be a path, got {_short(mesh)}")
    has_position = ~np.isnan(positions[:, 0])
    if has_position.any() and not has_position.all():
        raise InputError(f"{name}: marker {int(np.argmin(has_position))}: 'position' missing; give it for every "
                         "marker or for none")
    return Suit(dictionary, float(size), ids, instances, int(quiet), atlas, mesh, path,
                positions if has_position.all() else None)


def _check_markers(name: str, dictionary: str, ids: np.ndarray, instances: np.ndarray) -> None:
    if dictionary not in DICTIONARY_SIZES:
        raise InputError(f"{name}: unknown dictionary {dictionary!r}")
    n_ids = DICTIONARY_SIZES[dictionary]
    ids = np.asarray(ids)
    instances = np.asarray(instances)
    if ids.shape != instances.shape or ids.ndim != 1 or len(ids) == 0:
        raise InputError(f"{name}: need as many marker ids as instances, at least one")
    bad = np.flatnonzero((ids < 0) | (ids >= n_ids))
    if len(bad):
        raise InputError(f"{name}: marker {bad[0]}: id {ids[bad[0]]} is outside {dictionary} (0..{n_ids - 1})")
    bad = np.flatnonzero(instances < 0)
    if len(bad):
        raise InputError(f"{name}: marker {bad[0]}: instance {instances[bad[0]]} must be >= 0")
    first_of = {}
    for index, key in enumerate(zip(ids.tolist(), instances.tolist())):
        if key in first_of:
            raise InputError(f"{name}: marker {index}: (id {key[0]}, instance {key[1]}) repeats marker "
                             f"{first_of[key]}; each (id, instance) may appear once")
        first_of[key] = index


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


_INT64_LIMIT = 1 << 63


def _is_finite(value) -> bool:
    """A number that is finite as a float (an integer too large for a float is not)."""
    if not _is_number(value):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _short(value, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def read_atlas_image(path: str | Path) -> tuple[np.ndarray, bytes]:
    """A suit's atlas image (8-bit grey, RGB or RGBA, any format OpenCV reads) -> (image (H, W) or (H, W, 3|4)
    uint8 in OpenCV's channel order, the file's bytes). InputError naming the file otherwise."""
    import cv2

    from soma_cli.formats.textfile import read_file_bytes

    data = read_file_bytes(path, "an atlas image")
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if image is None:
        raise InputError(f"{path}: not an image OpenCV can read; give the atlas as PNG or JPEG")
    if image.dtype != np.uint8:
        raise InputError(f"{path}: a {image.dtype} image; the atlas must be 8-bit per channel")
    if image.ndim == 3 and image.shape[2] not in (3, 4):
        raise InputError(f"{path}: an image with {image.shape[2]} channels; give a grey, RGB or RGBA atlas")
    return image, data


def marker_index(suit: Suit) -> dict[tuple[int, int], int]:
    """(id, instance) -> marker index."""
    return {(int(i), int(n)): index for index, (i, n) in enumerate(zip(suit.ids, suit.instances))}


def markers_by_id(suit: Suit) -> dict[int, list[int]]:
    """id -> marker indices carrying that id, in increasing instance order (the candidates a detected
    id can belong to; more than one where the suit repeats the id)."""
    order = np.lexsort((suit.instances, suit.ids))
    result: dict[int, list[int]] = {}
    for index in order.tolist():
        result.setdefault(int(suit.ids[index]), []).append(index)
    return result
