"""C3D marker files (Vicon, Qualisys, OpenSim's C3D reader, Mokka), read and written through ezc3d.

The parameters written are in soma-formats(5), "Marker files". ezc3d's conventions decide the missing
points: given NaN coordinates it writes (0, 0, 0) with residual -1 (C3D's invalid point), and on reading it
returns NaN for every point whose residual is negative.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from soma_cli import __version__
from soma_cli.errors import InputError
from soma_cli.formats.markers import UNITS_M, UP_AXES, MarkerTable, axis_order


def screen_axes(up: str) -> tuple[str, str]:
    """POINT:X_SCREEN and Y_SCREEN for a world whose up axis is `up`: the same view as the Y-up TRC
    (file X = the axis before the up axis, cyclically)."""
    order = axis_order(up)
    return f"+{UP_AXES[order[0]].upper()}", f"+{UP_AXES[order[1]].upper()}"


def write_c3d(path: Path, names: list[str], points: np.ndarray, *, rate: float, units: str, first_frame: int,
              up: str, source: str) -> None:
    """Write points (T, M, 3) in `units` of the world frame (NaN = missing) as a C3D file at `path` (which
    must end in .c3d: ezc3d appends it otherwise)."""
    import ezc3d

    n_frames, n_markers = points.shape[:2]
    data = np.ones((4, n_markers, n_frames))
    data[:3] = np.transpose(np.asarray(points, np.float64), (2, 1, 0))
    missing = ~np.isfinite(data[:3]).all(axis=0)
    data[:3, missing] = np.nan
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [float(rate)]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = list(names)
    c3d.add_parameter("POINT", "UNITS", units)
    x_screen, y_screen = screen_axes(up)
    c3d.add_parameter("POINT", "X_SCREEN", x_screen)
    c3d.add_parameter("POINT", "Y_SCREEN", y_screen)
    c3d.add_parameter("MANUFACTURER", "COMPANY", "soma")
    c3d.add_parameter("MANUFACTURER", "SOFTWARE", "soma")
    c3d.add_parameter("MANUFACTURER", "VERSION_LABEL", f"{__version__} export of {source}")
    c3d["header"]["points"]["first_frame"] = int(first_frame) - 1  # ezc3d counts the header's frames from 0
    c3d["data"]["points"] = data
    residuals = np.zeros((1, n_markers, n_frames))
    residuals[0, missing] = -1.0
    c3d["data"]["meta_points"]["residuals"] = residuals
    c3d.write(str(path))


def _parameter(c3d, group: str, name: str):
    try:
        return c3d["parameters"][group][name]["value"]
    except KeyError:
        return None


def read_c3d(path) -> MarkerTable:
    """Read the 3D points of a C3D file -> MarkerTable in the file's (world) axes, metres."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file" if not path.exists() else f"{path}: is a folder, not a C3D file")
    import ezc3d

    try:
        c3d = ezc3d.c3d(str(path))
    except Exception as err:  # ezc3d raises plain RuntimeErrors/IOErrors for files it cannot parse
        raise InputError(f"{path}: not a C3D file ezc3d can read ({str(err).strip() or type(err).__name__})") \
            from None
    points = np.asarray(c3d["data"]["points"], np.float64)
    if points.ndim != 3 or points.shape[1] == 0 or points.shape[2] == 0:
        raise InputError(f"{path}: the C3D file holds no 3D points")
    labels = [str(name).strip() for name in _labels(c3d)]
    if len(labels) != points.shape[1]:
        labels = [f"P{k + 1}" for k in range(points.shape[1])]
    labels = [name or f"P{k + 1}" for k, name in enumerate(labels)]
    repeated = sorted({name for name in labels if labels.count(name) > 1})
    if repeated:
        raise InputError(f"{path}: point label {repeated[0]!r} appears more than once; labels must be unique")
    units_value = _parameter(c3d, "POINT", "UNITS")
    units = (str(units_value[0]).strip().lower() if units_value else "") or "mm"
    if units not in UNITS_M:
        raise InputError(f"{path}: POINT:UNITS {units!r}: soma reads C3D points in m, cm or mm")
    rate_value = _parameter(c3d, "POINT", "RATE")
    rate = float(np.asarray(rate_value).reshape(-1)[0]) if rate_value is not None and np.size(rate_value) else 0.0
    if not (np.isfinite(rate) and rate > 0):
        raise InputError(f"{path}: POINT:RATE is not a positive frame rate")
    xyz = np.transpose(points[:3], (2, 1, 0)) * UNITS_M[units]
    residuals = np.asarray(c3d["data"]["meta_points"]["residuals"], np.float64)
    if residuals.shape == (1,) + points.shape[1:]:
        xyz[np.transpose(residuals[0]) < 0] = np.nan
    xyz[~np.isfinite(xyz).all(axis=2)] = np.nan
    y_screen = _parameter(c3d, "POINT", "Y_SCREEN")
    up = None
    if y_screen:
        text = str(y_screen[0]).strip().upper()
        up = {"+X": "x", "+Y": "y", "+Z": "z"}.get(text)
    first = int(c3d["header"]["points"]["first_frame"]) + 1
    return MarkerTable(names=labels, points=xyz, fps=rate, first_frame=first, start_time=(first - 1) / rate,
                       units=units, up=up)


def _labels(c3d) -> list:
    """POINT:LABELS, LABELS2, ... (C3D keeps 255 labels a parameter)."""
    point = c3d["parameters"]["POINT"]
    labels = list(point["LABELS"]["value"]) if "LABELS" in point else []
    k = 2
    while f"LABELS{k}" in point:
        labels += list(point[f"LABELS{k}"]["value"])
        k += 1
    return labels
