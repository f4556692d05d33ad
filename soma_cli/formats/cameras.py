"""Camera calibration files: soma's cameras JSON (read and written), calibration TOML and OpenCV files (read).

`load_cameras` recognises the format by the file's content, not its name:
  1. a JSON object with "format": "soma-cameras"  -> soma's own format (CAMERAS_JSON_FIELDS below);
  2. an OpenCV FileStorage file (YAML starting with %YAML, XML, or JSON with a "camera_matrix" entry)
     -> one camera (CAMERA_IMPORT_FORMATS below);
  3. anything else is read as TOML: the calibration.toml of aniposelib, Pose2Sim or caliscope.
Every problem is an InputError with one line "FILE: camera NAME: what is wrong" (or "FILE: ..." when it
is not about one camera). `save_cameras` writes soma's JSON; loading what it wrote gives back an equal
rig, every number bit for bit. `save_cameras_as` also writes the TOML of aniposelib, Pose2Sim and caliscope.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path

import numpy as np

from soma_cli.body.rotations import axis_angle_to_matrix
from soma_cli.capture.camera_model import Camera, CameraRig
from soma_cli.errors import InputError
from soma_cli.formats.textfile import check_header, describe_value, parse_json, read_text_file, write_text_atomic

FORMAT_NAME = "soma-cameras"
FORMAT_VERSION = 1

CAMERAS_JSON_FIELDS = """
A cameras JSON file holds the calibration of the cameras of one capture: `soma` reads it wherever
cameras are needed and writes it when it makes or converts a calibration; the detections store
embeds the same object in its `calibration` attribute. Cameras follow OpenCV's model
(see "World frame and cameras"): x_cam = R x + t, then the distortion, then u = fx x + s y + cx,
v = fy y + cy. All numbers must be finite (NaN and Infinity are refused); fields not listed here are
ignored.

format
    "soma-cameras" (string, required): how the file is recognised, whatever its name.
version
    1 (integer, required); a file of a newer version is refused.
cameras
    the cameras, a non-empty array of objects (required). Their order gives the camera index used by
    every store made with these cameras.
cameras[].name
    the camera's name, a non-empty string unique among the cameras (required).
cameras[].size
    [width, height], the image size in pixels, positive integers (required).
cameras[].K
    the 3x3 intrinsic matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in pixels, fx > 0, fy > 0
    (required).
cameras[].dist
    the distortion coefficients in OpenCV's order, 4, 5 or 8 of them: [k1, k2, p1, p2],
    [k1, k2, p1, p2, k3] or [k1, k2, p1, p2, k3, k4, k5, k6] (the rational model; required).
cameras[].R
    the 3x3 world-to-camera rotation matrix, orthonormal with determinant +1 within 1e-6 (required).
cameras[].t
    [tx, ty, tz], the world-to-camera translation in metres (required); the camera centre in the
    world is -R^T t.
cameras[].fps
    the frame rate in hertz, a positive number (optional; absent or null when unknown).
world
    an object describing the world frame (optional).
world.up
    "y" or "z": the world axis that points up (optional; absent or null when unknown).
world.units
    "m" (optional): the unit of t and of every 3D result; no other unit is accepted.

For example (one camera):

    {"format": "soma-cameras", "version": 1,
     "cameras": [{"name": "cam_01", "size": [1920, 1080],
                  "K": [[1400.0, 0.0, 959.5], [0.0, 1400.0, 539.5], [0.0, 0.0, 1.0]],
                  "dist": [-0.1, 0.02, 0.0, 0.0],
                  "R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                  "t": [0.0, 0.0, 3.0], "fps": 25.0}],
     "world": {"up": "y", "units": "m"}}
"""

CAMERA_IMPORT_FORMATS = """
Wherever soma reads cameras it also reads, recognised by their content rather than their names, the
calibration TOML files of aniposelib, Pose2Sim and caliscope, and OpenCV FileStorage camera files.
Their translations are taken as metres (the files do not say; a warning is printed when they exceed
50). The world's up axis is unknown for these files.

calibration TOML
    the cameras are the top-level tables with any of the keys matrix, distortions, rotation,
    translation, size ([cam_1], [cam_2], ...; other tables such as [metadata] or [charuco] are
    skipped), or, when the file has a [cameras] table, its sub-tables ([cameras.0], [cameras.1],
    ...). They are ordered by their table keys with numbers compared as numbers (cam_2 before
    cam_10). In each: name (optional, default the table key); size [width, height] (whole numbers,
    1088.0 is accepted); matrix (K); distortions (4, 5 or 8 coefficients); rotation, world to
    camera, a Rodrigues vector [rx, ry, rz] in radians or a 3x3 matrix; translation, world to
    camera. fisheye = true is refused (the fisheye model is not supported); a camera with
    ignore = true (caliscope) is skipped with a warning. Other keys are ignored.
OpenCV FileStorage
    YAML (starting with %YAML, or without the header), XML or JSON as written by cv2.FileStorage, for
    example by OpenCV's calibration samples: one camera. camera_matrix (3x3 !!opencv-matrix);
    distortion_coefficients (4, 5 or 8 values, or 12 or 14 whose extra values are 0);
    image_width and image_height (integers; when both are absent the image size must be given
    separately); camera_name (optional, default the file name without its extension); R (3x3 or a
    Rodrigues vector) and T (3 values), world to camera, both or neither (default: the camera at the
    world origin looking along +z).
Written by `soma calibrate --format`
    aniposelib: [cam_0], [cam_1], ... in camera order with name, size, matrix, distortions, rotation
    (Rodrigues) and translation, and [metadata]; pose2sim: the same tables keyed by the camera names,
    with fisheye = false; caliscope (camera_array.toml): [cameras.N] with port = N (the number in the
    camera's name, else its position), rotation as a 3x3 matrix, error (the reprojection RMS) and
    ignore = false. Numbers are written in full (shortest round-trip form), so soma reads them back
    equal (a Rodrigues rotation within 1e-15); caliscope's cameras come back named by their numbers.
"""

FORMAT_DOC = [("Cameras JSON", CAMERAS_JSON_FIELDS), ("Camera calibrations of other tools", CAMERA_IMPORT_FORMATS)]

__doc__ = f"{__doc__}\nCameras JSON\n{CAMERAS_JSON_FIELDS}\nCamera calibrations of other tools\n{CAMERA_IMPORT_FORMATS}"

_TOML_CAMERA_KEYS = ("matrix", "distortions", "rotation", "translation", "size")
_OPENCV_ONE_CHANNEL_TYPES = ("u", "c", "w", "s", "i", "f", "d", "h")
_MAX_IMAGE_SIDE = (1 << 31) - 1  # OpenCV's image sizes are 32-bit
_LARGE_TRANSLATION_M = 50.0  # a studio is smaller: bigger translations suggest millimetres


class _Problem(Exception):
    """One phrase saying what is wrong with a field; the caller adds the file and camera."""


# --- public API ---------------------------------------------------------------------------------


def load_cameras(path: str | Path, *, default_size: tuple[int, int] | None = None) -> CameraRig:
    """Read a camera calibration file of any supported format (recognised by content).

    default_size: (width, height) used for an OpenCV file that gives no image size; ignored otherwise.
    Raises InputError naming the file (and the camera) for every problem.
    """
    path = Path(path)
    source = str(path)
    text = read_text_file(path, "a camera calibration file",
                          "soma cameras JSON, calibration TOML or OpenCV YAML")
    head = text.lstrip()
    if head.startswith(("%YAML", "<?xml", "<opencv_storage")):
        return _rig_from_opencv(text, source, path.stem, default_size)
    if head.startswith("{"):
        document = parse_json(text, source, "soma cameras JSON, calibration TOML or OpenCV YAML")
        if isinstance(document, dict) and "format" not in document and "camera_matrix" in document:
            return _rig_from_opencv(text, source, path.stem, default_size)
        return cameras_from_json_dict(document, source)
    try:
        document = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, RecursionError) as error:
        if re.search(r"^\s*camera_matrix\s*:", text, flags=re.MULTILINE):
            return _rig_from_opencv(text, source, path.stem, default_size)  # OpenCV YAML without its header
        raise InputError(f"{source}: not soma cameras JSON, OpenCV YAML, or valid TOML ({error})") from None
    return _rig_from_calibration_toml(document, source)


def save_cameras(path: str | Path, rig: CameraRig) -> None:
    """Write `rig` as soma cameras JSON (atomically: a reader never sees a half-written file)."""
    path = Path(path)
    text = _json_text(cameras_to_json_dict(rig)) + "\n"
    write_text_atomic(path, text)


WRITE_FORMATS = ("soma", "aniposelib", "caliscope", "pose2sim")


def save_cameras_as(path: str | Path, rig: CameraRig, format: str = "soma", *, errors: list[float] | None = None) -> None:
    """Write `rig` in one of WRITE_FORMATS (atomically).

    soma: soma cameras JSON (`save_cameras`). aniposelib: [cam_0], [cam_1], ... tables in rig order with
    name, size, matrix, distortions, rotation (Rodrigues vector) and translation, and a [metadata] table.
    pose2sim: the same tables keyed by the camera names (Pose2Sim's own files have [cam_01] ... keyed by
    name), with fisheye = false. caliscope: camera_array.toml, [cameras.N] tables (N: the number in the
    camera's name when every name has exactly one, all different, else its position) with port = N,
    rotation as a 3x3 matrix, error, ignore = false (caliscope's cameras have no names: read back they
    are called N). errors: per camera the reprojection RMS in pixels (written by the TOML formats as
    caliscope's error / aniposelib's metadata error; optional). Numbers are written as Python's repr of
    the float64 (shortest round-trip), so K, distortions and translations read back bit for bit; a
    Rodrigues rotation reads back within ~1e-15.
    """
    if format not in WRITE_FORMATS:
        raise ValueError(f"format must be one of {WRITE_FORMATS}, got {format!r}")
    if format == "soma":
        save_cameras(path, rig)
        return
    write_text_atomic(Path(path), calibration_toml_text(rig, format, errors=errors))


def calibration_toml_text(rig: CameraRig, format: str, *, errors: list[float] | None = None) -> str:
    """The calibration TOML of `rig` for format "aniposelib", "pose2sim" or "caliscope" (see `save_cameras_as`)."""
    from soma_cli.body.rotations import matrix_to_axis_angle

    if errors is not None and len(errors) != len(rig):
        raise ValueError(f"errors must have one value per camera ({len(rig)}), got {len(errors)}")
    blocks = []
    if format == "caliscope":
        ports = _caliscope_ports(rig.names)
        for camera, port, index in zip(rig.cameras, ports, range(len(rig))):
            lines = [f"[cameras.{port}]", f"port = {port}", f"size = {_toml_list([camera.width, camera.height])}",
                     "rotation_count = 0"]
            if errors is not None:
                lines.append(f"error = {_toml_float(errors[index])}")
            lines += [f"matrix = {_toml_list(camera.K)}", f"distortions = {_toml_list(camera.dist)}",
                      "ignore = false", f"translation = {_toml_list(camera.t)}", f"rotation = {_toml_list(camera.R)}"]
            if camera.fps is not None:
                lines.append(f"fps = {_toml_float(camera.fps)}")
            blocks.append("\n".join(lines))
    elif format in ("aniposelib", "pose2sim"):
        for index, camera in enumerate(rig.cameras):
            key = f"cam_{index}" if format == "aniposelib" else camera.name
            lines = [f"[{_toml_key(key)}]", f"name = {json.dumps(camera.name)}",
                     f"size = {_toml_list([camera.width, camera.height])}",
                     f"matrix = {_toml_list(camera.K)}", f"distortions = {_toml_list(camera.dist)}",
                     f"rotation = {_toml_list(matrix_to_axis_angle(camera.R))}",
                     f"translation = {_toml_list(camera.t)}"]
            if format == "pose2sim":
                lines.append("fisheye = false")
            if camera.fps is not None:
                lines.append(f"fps = {_toml_float(camera.fps)}")
            blocks.append("\n".join(lines))
        error = 0.0 if not errors else float(np.sqrt(np.mean(np.square(errors))))
        blocks.append(f"[metadata]\nadjusted = false\nerror = {_toml_float(error)}")
    else:
        raise ValueError(f"no TOML layout for format {format!r}")
    return "\n\n".join(blocks) + "\n"


def _caliscope_ports(names: list[str]) -> list[int]:
    numbers = [re.findall(r"\d+", name) for name in names]
    if all(len(found) == 1 for found in numbers):
        ports = [int(found[0]) for found in numbers]
        if len(set(ports)) == len(ports):
            return ports
    return list(range(len(names)))


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _toml_float(value) -> str:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"cannot write {value} in a calibration file")
    return repr(value)


def _toml_list(value) -> str:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_list(item) for item in value) + "]"
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return str(int(value))
    return _toml_float(value)


def cameras_to_json_dict(rig: CameraRig) -> dict:
    """The soma cameras JSON document of `rig`, as plain dicts, lists, floats and ints."""
    cameras = []
    for camera in rig.cameras:
        entry = {
            "name": camera.name,
            "size": [int(camera.width), int(camera.height)],
            "K": camera.K.tolist(),
            "dist": camera.dist.tolist(),
            "R": camera.R.tolist(),
            "t": camera.t.tolist(),
        }
        if camera.fps is not None:
            entry["fps"] = float(camera.fps)
        cameras.append(entry)
    return {"format": FORMAT_NAME, "version": FORMAT_VERSION, "cameras": cameras,
            "world": {"up": rig.up, "units": "m"}}


def cameras_from_json_dict(document, source: str) -> CameraRig:
    """Parse a soma cameras JSON document (already decoded); `source` names it in error messages."""
    check_header(document, source, FORMAT_NAME, FORMAT_VERSION, "a soma cameras file")
    up = _parse_world(document.get("world"), source)
    entries = document.get("cameras")
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{source}: \"cameras\" must be a non-empty array of camera objects, got {describe_value(entries)}")
    cameras = []
    for position, entry in enumerate(entries):
        label = _label(entry.get("name") if isinstance(entry, dict) else None, position)
        try:
            cameras.append(_camera_from_json(entry))
        except _Problem as problem:
            raise InputError(f"{source}: camera {label}: {problem}") from None
    return CameraRig(tuple(cameras), up=up, source=source)


# --- soma JSON ----------------------------------------------------------------------------------


def _parse_world(world, source: str) -> str | None:
    if world is None:
        return None
    if not isinstance(world, dict):
        raise InputError(f"{source}: \"world\" must be an object like {{\"up\": \"z\", \"units\": \"m\"}}, got {describe_value(world)}")
    units = world.get("units", "m")
    if units != "m":
        raise InputError(f"{source}: world units are {describe_value(units)}; soma works in metres: "
                         "give t in metres and \"units\": \"m\"")
    up = world.get("up")
    if up is not None and up not in ("y", "z"):
        raise InputError(f"{source}: world up is {describe_value(up)}; it must be \"y\", \"z\" or null")
    return up


def _camera_from_json(entry) -> Camera:
    if not isinstance(entry, dict):
        raise _Problem(f"must be an object with name, size, K, dist, R, t; got {describe_value(entry)}")
    for field in ("name", "size", "K", "dist", "R", "t"):
        if field not in entry:
            raise _Problem(f"missing \"{field}\"")
    name = entry["name"]
    if not isinstance(name, str) or not name.strip():
        raise _Problem(f"\"name\" must be a non-empty string, got {describe_value(name)}")
    width, height = _image_size(entry["size"], "size")
    fps = entry.get("fps")
    if fps is not None:
        fps = _number(fps, "fps")
    return Camera(
        name=name, width=width, height=height,
        K=_array(entry["K"], (3, 3), "K"),
        dist=_array(entry["dist"], (None,), "dist"),
        R=_array(entry["R"], (3, 3), "R"),
        t=_array(entry["t"], (3,), "t"),
        fps=fps,
    )


def _json_text(value, indent: int = 0) -> str:
    """JSON with one line per matrix row (json.dumps(indent=2) puts every number on its own line)."""
    pad, inner = " " * indent, " " * (indent + 2)
    if isinstance(value, dict):
        if not value:
            return "{}"
        items = [f"{inner}{json.dumps(key)}: {_json_text(item, indent + 2)}" for key, item in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(value, list):
        if all(not isinstance(item, (dict, list)) for item in value):
            return "[" + ", ".join(json.dumps(item, allow_nan=False) for item in value) + "]"
        return "[\n" + ",\n".join(inner + _json_text(item, indent + 2) for item in value) + "\n" + pad + "]"
    return json.dumps(value, allow_nan=False)


# --- calibration TOML ---------------------------------------------------------------------------


def _rig_from_calibration_toml(document: dict, source: str) -> CameraRig:
    from soma_cli.runtime import log

    if "cameras" in document:
        tables = document["cameras"]
        if not isinstance(tables, dict):
            raise InputError(f"{source}: \"cameras\" must be a table of camera tables ([cameras.NAME]), "
                             f"got {describe_value(tables)}")
    else:
        tables = document
    keys = [key for key, table in tables.items()
            if isinstance(table, dict) and any(k in table for k in _TOML_CAMERA_KEYS)]
    if not keys:
        raise InputError(f"{source}: no camera tables (expected [cam_N] or [cameras.N] tables with "
                         "matrix, distortions, rotation, translation, size)")
    cameras = []
    for key in sorted(keys, key=_natural_key):
        table = tables[key]
        label = _label(table.get("name", key), key)
        try:
            if table.get("ignore", False) is True:
                log.warn(f"{source}: camera {label}: skipped (ignore = true)")
                continue
            cameras.append(_camera_from_toml(table, key))
        except _Problem as problem:
            raise InputError(f"{source}: camera {label}: {problem}") from None
    if not cameras:
        raise InputError(f"{source}: every camera has ignore = true")
    _warn_large_translation(cameras, source)
    return CameraRig(tuple(cameras), up=None, source=source)


def _camera_from_toml(table: dict, key: str) -> Camera:
    for field in ("size", "matrix", "distortions", "rotation", "translation"):
        if field not in table:
            raise _Problem(f"missing \"{field}\"")
    fisheye = table.get("fisheye", False)
    if fisheye is True:
        raise _Problem("fisheye = true: the fisheye lens model is not supported (only OpenCV's pinhole model)")
    if fisheye is not False:
        raise _Problem(f"\"fisheye\" must be true or false, got {describe_value(fisheye)}")
    name = table.get("name", key)
    if not isinstance(name, str) or not name.strip():
        raise _Problem(f"\"name\" must be a non-empty string, got {describe_value(name)}")
    width, height = _image_size(table["size"], "size")
    fps = table.get("fps")
    return Camera(
        name=name, width=width, height=height,
        K=_array(table["matrix"], (3, 3), "matrix"),
        dist=_array(table["distortions"], (None,), "distortions"),
        R=_rotation(table["rotation"], "rotation"),
        t=_array(table["translation"], (3,), "translation"),
        fps=None if fps is None else _number(fps, "fps"),
    )


def _natural_key(key: str) -> tuple:
    """'cam_10' -> ('cam_', 10, ''): numbers compare as numbers (the split alternates text, number)."""
    return tuple(int(part) if index % 2 else part for index, part in enumerate(re.split(r"(\d+)", key)))


def _warn_large_translation(cameras: list[Camera], source: str) -> None:
    from soma_cli.runtime import log

    largest = max(float(np.max(np.abs(camera.t))) for camera in cameras)
    if largest > _LARGE_TRANSLATION_M:
        log.warn(f"{source}: translations up to {largest:g} are read as metres; "
                 "if the calibration is in millimetres, convert it (soma works in metres)")


# --- OpenCV FileStorage -------------------------------------------------------------------------


def _rig_from_opencv(text: str, source: str, stem: str, default_size: tuple[int, int] | None) -> CameraRig:
    import cv2

    storage = cv2.FileStorage()
    try:
        storage.open(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        if not storage.isOpened() or not storage.root().isMap():
            raise InputError(f"{source}: OpenCV read no entries from the file")
        name = stem
        name_node = storage.getNode("camera_name")
        if not name_node.empty():
            if not name_node.isString() or not name_node.string().strip():
                raise InputError(f"{source}: camera_name must be a non-empty string")
            name = name_node.string()
        label = _label(name, stem)
        try:
            camera = _camera_from_opencv(storage, name, default_size)
        except _Problem as problem:
            raise InputError(f"{source}: camera {label}: {problem}") from None
    except cv2.error as error:
        raise InputError(f"{source}: OpenCV could not read it: {_opencv_message(error)}") from None
    finally:
        storage.release()
    _warn_large_translation([camera], source)
    return CameraRig((camera,), up=None, source=source)


def _camera_from_opencv(storage, name: str, default_size: tuple[int, int] | None) -> Camera:
    K = _opencv_matrix(storage, "camera_matrix", required=True)
    dist = _opencv_matrix(storage, "distortion_coefficients", required=True)
    if K.shape != (3, 3):
        raise _Problem(f"camera_matrix is {K.shape[0]}x{K.shape[1]}; it must be 3x3")
    if 1 not in dist.shape:
        raise _Problem(f"distortion_coefficients is {dist.shape[0]}x{dist.shape[1]}; it must be one row or column")
    dist = dist.ravel()
    if dist.size in (12, 14) and not np.any(dist[8:]):
        dist = dist[:8]  # thin-prism / tilt terms that are all zero: the same model
    width_node, height_node = storage.getNode("image_width"), storage.getNode("image_height")
    if width_node.empty() and height_node.empty():
        if default_size is None:
            raise _Problem("no image_width/image_height in the file; give the image size")
        width, height = _image_size(list(default_size), "the given image size")
    else:
        if not (width_node.isInt() and height_node.isInt()):
            raise _Problem("image_width and image_height must both be integers")
        width, height = _image_size([int(width_node.real()), int(height_node.real())], "image_width, image_height")
    R_node_given = not storage.getNode("R").empty()
    T_node_given = not storage.getNode("T").empty()
    if R_node_given != T_node_given:
        raise _Problem("R and T must be given together (world -> camera) or not at all")
    if R_node_given:
        R = _opencv_matrix(storage, "R", required=True)
        T = _opencv_matrix(storage, "T", required=True)
        if R.size == 3:
            R = axis_angle_to_matrix(R.ravel())
        elif R.shape != (3, 3):
            raise _Problem(f"R is {R.shape[0]}x{R.shape[1]}; it must be 3x3 or a Rodrigues vector of 3")
        if T.size != 3:
            raise _Problem(f"T has {T.size} values; it must have 3")
        T = T.ravel()
    else:
        R, T = np.eye(3), np.zeros(3)
    return Camera(name=name, width=width, height=height, K=K, dist=dist, R=R, t=T)


def _opencv_matrix(storage, key: str, required: bool) -> np.ndarray | None:
    """An !!opencv-matrix node read field by field. FileNode.mat() is not used: in OpenCV 5.1 a matrix
    node without `cols` (or with too few data values) makes it write past its buffer and corrupt the
    heap, which aborts the process later."""
    node = storage.getNode(key)
    if node.empty():
        if required:
            raise _Problem(f"missing {key}")
        return None
    malformed = _Problem(f"{key} must be an OpenCV matrix (!!opencv-matrix with rows, cols, dt and data)")
    if not node.isMap():
        raise malformed
    rows, cols, dt, data = (node.getNode(field) for field in ("rows", "cols", "dt", "data"))
    if not (rows.isInt() and cols.isInt() and dt.isString() and data.isSeq()):
        raise malformed
    if dt.string() not in _OPENCV_ONE_CHANNEL_TYPES:
        raise _Problem(f"{key} has element type {dt.string()!r}; it must be one channel (d, f, i, ...)")
    n_rows, n_cols = int(rows.real()), int(cols.real())
    values = [data.at(index) for index in range(data.size())]
    if not all(value.isReal() or value.isInt() for value in values):
        raise _Problem(f"{key} has data that are not numbers")
    if n_rows < 0 or n_cols < 0 or n_rows * n_cols != len(values):
        raise _Problem(f"{key} has {len(values)} data values for {n_rows} rows and {n_cols} columns")
    return np.array([value.real() for value in values], dtype=np.float64).reshape(n_rows, n_cols)


def _opencv_message(error) -> str:
    text = " ".join(str(error).split())
    match = re.search(r"error: \(-?\d+:([^)]*)\) (.*)", text)
    return f"{match.group(1)}: {match.group(2)}" if match else text


# --- field helpers ------------------------------------------------------------------------------


def _array(value, shape: tuple, what: str) -> np.ndarray:
    """Nested lists of numbers of exactly `shape` (None = any length) -> float64 array."""

    def walk(item, dims):
        if not dims:
            return _number(item, what)
        if not isinstance(item, list) or (dims[0] is not None and len(item) != dims[0]):
            raise ValueError
        return [walk(element, dims[1:]) for element in item]

    try:
        return np.array(walk(value, shape), dtype=np.float64)
    except ValueError:
        expected = "a list of numbers" if shape == (None,) else f"a {'x'.join(map(str, shape))} array of numbers"
        raise _Problem(f"\"{what}\" must be {expected}, got {describe_value(value)}") from None


def _number(value, what: str) -> float:
    if type(value) not in (int, float):
        raise _Problem(f"\"{what}\" must contain numbers, got {describe_value(value)}")
    try:
        number = float(value)
    except OverflowError:
        raise _Problem(f"\"{what}\" has a number too large for a float") from None
    if not math.isfinite(number):
        raise _Problem(f"\"{what}\" has NaN or infinite values")
    return number


def _image_size(value, what: str) -> tuple[int, int]:
    if not isinstance(value, list) or len(value) != 2:
        raise _Problem(f"\"{what}\" must be [width, height] in pixels, got {describe_value(value)}")
    sizes = []
    for item in value:
        if type(item) is int:
            size = item
        else:  # Pose2Sim writes sizes as floats (1088.0)
            number = _number(item, what)
            size = int(number) if number == int(number) else 0
        if not 0 < size <= _MAX_IMAGE_SIDE:
            raise _Problem(f"\"{what}\" must be two positive whole numbers of pixels (at most {_MAX_IMAGE_SIDE}), "
                           f"got {describe_value(value)}")
        sizes.append(size)
    return sizes[0], sizes[1]


def _rotation(value, what: str) -> np.ndarray:
    if isinstance(value, list) and len(value) == 3 and all(not isinstance(item, list) for item in value):
        return axis_angle_to_matrix(_array(value, (3,), what))
    if isinstance(value, list) and len(value) == 3:
        return _array(value, (3, 3), what)
    raise _Problem(f"\"{what}\" must be a Rodrigues vector [rx, ry, rz] or a 3x3 matrix, got {describe_value(value)}")


def _label(name, fallback) -> str:
    """How a camera is named in messages: its name when that is a usable string, else its position/key."""
    if isinstance(name, str) and name.strip():
        return name if len(name) <= 40 else name[:37] + "..."
    return f"#{fallback}" if isinstance(fallback, int) else str(fallback)
