"""TRC marker files (OpenSim, Pose2Sim; Motion Analysis's Track Row Column), read and written.

The layout is in soma-formats(5), "Marker files". What OpenSim's reader demands decides the writing: the
eight header keys in their order, marker names on line 4 and X1 Y1 Z1 ... on line 5, a row of exactly
2 + 3 M fields per frame. Its tokenizer ends a field at every tab but drops an empty last one, so a row
whose last marker is missing only keeps its length when every field is followed by a tab (OpenSim's own
writer does the same); a missing marker is empty fields, never the text "nan".
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from soma_cli.errors import InputError
from soma_cli.formats.markers import UNITS_M, MarkerTable

HEADER_KEYS = ("DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate", "OrigDataStartFrame",
               "OrigNumFrames")


def _number(value: float) -> str:
    # 9 significant digits give a float32 (the stores' points) back exactly
    return f"{value:.9g}"


class TrcWriter:
    """Stream a TRC file: the header at once, then `add(frame number, time, points (M, 3))` per frame, points
    in the file's axes and units (NaN = missing)."""

    def __init__(self, stream, names: list[str], *, file_name: str, rate: float, n_frames: int, units: str,
                 first_frame: int, note: str):
        if any(not name.strip() or "\t" in name or "\n" in name for name in names):
            raise ValueError("TRC marker names must be non-empty and hold no tab or newline")
        self.stream = stream
        self.n_markers = len(names)
        stream.write(f"PathFileType\t4\t(X/Y/Z)\t{file_name}\t{note}\n")
        stream.write("\t".join(HEADER_KEYS) + "\n")
        values = (_number(rate), _number(rate), str(n_frames), str(len(names)), units, _number(rate),
                  str(first_frame), str(n_frames))
        stream.write("\t".join(values) + "\n")
        stream.write("Frame#\tTime\t" + "".join(f"{name}\t\t\t" for name in names) + "\n")
        stream.write("\t\t" + "".join(f"X{k}\tY{k}\tZ{k}\t" for k in range(1, len(names) + 1)) + "\n")
        stream.write("\n")

    def add(self, number: int, time: float, points: np.ndarray) -> None:
        points = np.asarray(points, np.float64).reshape(self.n_markers, 3)
        present = np.isfinite(points).all(axis=1)
        cells = [f"{_number(x)}\t{_number(y)}\t{_number(z)}\t" if ok else "\t\t\t"
                 for (x, y, z), ok in zip(points.tolist(), present.tolist())]
        self.stream.write(f"{number}\t{time:.15g}\t{''.join(cells)}\n")


def read_trc(path) -> MarkerTable:
    """Read a TRC file -> MarkerTable in the file's (Y-up) axes, metres. One InputError line (with the line
    number) for anything that is not a TRC file soma can read."""
    from soma_cli.formats.textfile import read_text_file

    path = Path(path)
    lines = read_text_file(path, "a TRC marker file", "TRC text").splitlines()
    if not lines or not lines[0].split() or lines[0].split()[0] != "PathFileType":
        raise InputError(f"{path}: not a TRC file (its first line does not start with PathFileType)")
    if len(lines) < 5:
        raise InputError(f"{path}: a TRC file has five header lines; this one has {len(lines)} lines")
    keys = [k.strip() for k in lines[1].split("\t") if k.strip()]
    values = [v.strip() for v in lines[2].split("\t") if v.strip()]
    if len(keys) != len(values):
        raise InputError(f"{path}:3: {len(values)} header values for the {len(keys)} keys of line 2")
    header = dict(zip(keys, values))
    for key in ("DataRate", "NumMarkers", "Units"):
        if key not in header:
            raise InputError(f"{path}:2: the TRC header lacks {key}")
    try:
        fps = float(header["DataRate"])
        n_markers = int(header["NumMarkers"])
    except ValueError:
        raise InputError(f"{path}:3: DataRate {header['DataRate']!r} or NumMarkers {header['NumMarkers']!r} is "
                         "not a number") from None
    if not (np.isfinite(fps) and fps > 0) or n_markers < 1:
        raise InputError(f"{path}:3: DataRate must be a positive rate and NumMarkers at least 1 "
                         f"(got {header['DataRate']}, {header['NumMarkers']})")
    units = header["Units"].lower()
    if units not in UNITS_M:
        raise InputError(f"{path}:3: Units {header['Units']!r}: soma reads TRC in m, cm or mm")
    labels = [name.strip() for name in lines[3].split("\t") if name.strip()]
    if labels[:2] != ["Frame#", "Time"]:
        raise InputError(f"{path}:4: expected Frame# and Time before the marker names")
    names = labels[2:]
    if len(names) != n_markers:
        raise InputError(f"{path}:4: {len(names)} marker names, but NumMarkers says {n_markers}")
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise InputError(f"{path}:4: marker name {repeated[0]!r} appears more than once; names must be unique")

    width = 2 + 3 * n_markers
    numbers, times, rows = [], [], []
    for number, line in enumerate(lines[5:], start=6):
        fields = line.rstrip("\r").split("\t")
        if not line.strip():
            continue
        if len(fields) == width + 1 and not fields[-1].strip():  # every field followed by a tab
            fields = fields[:-1]
        if len(fields) != width:
            raise InputError(f"{path}:{number}: {len(fields)} fields, expected {width} (frame, time and x y z "
                             f"of {n_markers} markers)")
        try:
            numbers.append(int(float(fields[0])))
            times.append(float(fields[1]))
            rows.append([float(v) if v.strip() else np.nan for v in fields[2:]])
        except ValueError:
            raise InputError(f"{path}:{number}: a field is not a number (frame, time and coordinates are numbers; "
                             "a missing marker is empty fields or nan)") from None
    if not rows:
        raise InputError(f"{path}: a TRC file with no frames")
    numbers = np.asarray(numbers)
    if np.any(np.diff(numbers) <= 0):
        at = int(np.argmax(np.diff(numbers) <= 0)) + 1
        raise InputError(f"{path}: frame number {numbers[at]} after {numbers[at - 1]}: frame numbers must increase")
    values = np.asarray(rows, np.float64).reshape(len(rows), n_markers, 3) * UNITS_M[units]
    # a frame number skipped is a frame in which nothing was seen
    points = np.full((int(numbers[-1] - numbers[0]) + 1, n_markers, 3), np.nan)
    points[numbers - numbers[0]] = values
    points[~np.isfinite(points).all(axis=2)] = np.nan
    notes = []
    if "NumFrames" in header and header["NumFrames"] != str(len(rows)):
        notes.append(f"its header says {header['NumFrames']} frames, it holds {len(rows)}")
    return MarkerTable(names=names, points=points, fps=fps, first_frame=int(numbers[0]),
                       start_time=float(times[0]), units=units, notes=notes)
