"""Marker files of other tools (TRC, C3D, CSV): what they share, and writing one of them atomically.

A tracks store's points are in its world frame (the calibration's), metres. The marker files put them in the
frame their tools expect: OpenSim's TRC is Y-up, so the store's up axis (`up_axis`, see UP_AXES) is turned
onto Y by a cyclic permutation of the axes (a rotation: handedness is kept); for a Z-up world that is
Pose2Sim's "zup2yup", TRC (X, Y, Z) = world (y, z, x). C3D and CSV keep the world frame and say which axis
is up. The formats themselves are formats.trc, formats.c3d and the CSV writer below.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soma_cli.errors import InputError

UP_AXES = ("x", "y", "z")
DEFAULT_UP = "y"  # soma synth's world, and the TRC convention itself
UNITS_M = {"m": 1.0, "cm": 0.01, "mm": 0.001}

FORMAT_DOC = ("Marker files", """
`soma export TRACKS -f trc|c3d|csv -o FILE` writes the landmarks of a tracks store as one marker file, and
`soma import FILE.trc|FILE.c3d -o X.tracks.zarr` reads one into a tracks store. The file is written under
the hidden name `.FILE.partial` (C3D: `.FILE.partial.c3d`) beside FILE and renamed when complete.

Markers
    one per landmark, in landmark order, named by the store's `landmark_names` attribute (soma import
    records the file's names there), else Lk for landmark k (k = 4 m + c: corner c of suit marker m). A
    landmark missing in every frame is still written, empty.
Axes
    the tracks store's world has an up axis: `--up` of soma export, by default the store's `up_axis`
    attribute (soma import records it), else y (soma synth's world). TRC is written Y-up as OpenSim
    and Pose2Sim expect: the axes are permuted cyclically so that the up axis becomes Y, file (X, Y, Z) =
    world (a, u, b) with u the up axis, a the one before it and b the one after it in x, y, z (up z:
    world (y, z, x), Pose2Sim's conversion; up y: unchanged). C3D and CSV keep the world axes.
Units and frames
    `--units m|cm|mm` (default: m for TRC and CSV, mm for C3D, the customary units). Frame f of the store
    is file frame number first + f, where first is the store's `first_frame_number` attribute (soma
    import records the file's; default 1), at time start + f / fps seconds (`start_time_s`, default 0).
    With --frames START:STOP:STEP the rate becomes fps / STEP.

trc
    OpenSim's Track Row Column text: tab-separated, the five header lines (PathFileType 4 (X/Y/Z);
    the keys DataRate CameraRate NumFrames NumMarkers Units OrigDataRate OrigDataStartFrame
    OrigNumFrames and their values; Frame# Time and the marker names, each followed by two empty
    cells; X1 Y1 Z1 X2 ...), then a blank line and one row per frame: frame number, time (s), x y z
    per marker (9 significant digits), every field followed by a tab, as OpenSim's own writer does. A
    missing marker is three empty fields (OpenSim reads them as NaN; the text "nan" is never written).
    The first header line carries, after the file name, what TRC has no field for: "soma export of
    STORE: UNITS, Y up (world up U: file X Y Z = world ...), RATE Hz, empty = missing"; OpenSim reads
    only its first word.
c3d
    a C3D file written by ezc3d: POINT:LABELS the marker names (LABELS2... beyond 255), POINT:RATE the
    frame rate, POINT:UNITS, floating-point data, POINT:X_SCREEN and POINT:Y_SCREEN the world axes that
    a viewer shows to the right and up (Y_SCREEN = +U: +Y for a Y-up world, +Z for Z-up; X_SCREEN the
    axis before it, as in the TRC), MANUFACTURER:COMPANY and SOFTWARE "soma" with VERSION_LABEL "VERSION
    export of STORE", the header's first frame the first frame number. A present point has residual 0 (no 3D residual in the point units is
    known; the reprojection error is in pixels) and an empty camera mask; a missing point is (0, 0, 0)
    with residual -1, the C3D convention of an invalid point. ezc3d holds the whole capture in memory
    (32 bytes per point and frame) while it writes.
csv
    comma-separated text: lines starting with "#" first, saying the source store, units, axes and up
    axis, rate and the missing-value rule (pandas: read_csv(FILE, comment="#")); then a header row
    frame,time_s,NAME_x,NAME_y,NAME_z,... and one row per frame; a missing marker has three empty fields.

soma import reads TRC (tab-separated; units m, cm or mm; empty fields or nan for missing; a blank line
after the header or not; frame numbers increasing, a frame number skipped becomes a missing frame) and
C3D (any C3D that ezc3d reads: a point with a negative residual is missing; POINT:UNITS m, cm or mm;
its up axis from POINT:Y_SCREEN, else z, or --up). Without --map, file marker i becomes landmark i.
`--map MAP.json` is a JSON object {marker name: landmark index, or null to leave the marker out}:
markers the map does not name are left out (and listed on stderr), a named marker the file lacks leaves
its landmark missing. The store has L landmarks (`--landmarks L`, default: the largest index + 1), so
that `soma residuals` can compare it with a canonical store of L landmarks. It records attributes fps,
n_markers (ceil(L / 4)), landmarks (L), landmark_names (the file's name of each landmark, "" for none),
up_axis, first_frame_number, start_time_s and imported_from ({"file", "format", "units", "markers",
"mapped"}); reproj_error is NaN (unknown) and n_views 0 (unknown) everywhere.
""")


@dataclass
class MarkerTable:
    """Markers of a file in the file's own axes: points (T, M, 3) float64 metres, NaN = missing."""

    names: list
    points: np.ndarray
    fps: float
    first_frame: int = 1
    start_time: float = 0.0
    units: str = "m"  # the file's units, before conversion to metres
    up: str | None = None  # the world up axis the file states (C3D's POINT:Y_SCREEN), if any
    notes: list = field(default_factory=list)


def axis_order(up: str) -> list[int]:
    """The world axes that become file X, Y, Z for a world whose up axis is `up` (a cyclic permutation)."""
    u = UP_AXES.index(up)
    return [(u - 1) % 3, u, (u + 1) % 3]


def world_to_yup(points: np.ndarray, up: str) -> np.ndarray:
    """World points (..., 3) -> the Y-up axes of TRC."""
    return np.asarray(points)[..., axis_order(up)]


def yup_to_world(points: np.ndarray, up: str) -> np.ndarray:
    """TRC's Y-up points (..., 3) -> the world whose up axis is `up` (inverse of world_to_yup)."""
    world = np.empty_like(np.asarray(points))
    world[..., axis_order(up)] = points
    return world


def axes_text(up: str) -> str:
    """'file X Y Z = world y z x' for the TRC header."""
    return "file X Y Z = world " + " ".join(UP_AXES[k] for k in axis_order(up))


def check_up(value: str, option: str = "--up") -> str:
    up = value.lower()
    if up not in UP_AXES:
        raise InputError(f"{option} {value!r}: not an axis; use x, y or z")
    return up


def check_units(value: str) -> str:
    units = value.lower()
    if units not in UNITS_M:
        raise InputError(f"--units {value!r}: use m, cm or mm")
    return units


def landmark_names(attrs: dict, n_landmarks: int) -> list[str]:
    """The name of every landmark of a tracks store: its landmark_names attribute where it names one, else Lk."""
    recorded = attrs.get("landmark_names")
    if not isinstance(recorded, list) or len(recorded) != n_landmarks:
        recorded = [""] * n_landmarks
    # tabs and newlines would break TRC's and CSV's rows
    names = [" ".join(name.split()) if isinstance(name, str) and name.strip() else f"L{k}"
             for k, name in enumerate(recorded)]
    seen: dict[str, int] = {}
    for k, name in enumerate(names):  # marker files address markers by name: two with one name would merge
        if name in seen:
            names[k] = f"{name}_L{k}"
        seen[names[k]] = k
    return names


class OutputFile:
    """One output file written atomically: into a hidden partial file beside it, renamed into place when
    complete (with force, over an existing file), under the store lock of that path; removed on failure.

        with OutputFile(out, force=force, suffix=".c3d") as partial:
            write(partial)
    """

    def __init__(self, path, *, force: bool, suffix: str = ""):
        from soma_cli.formats.store import Lock, check_output_parent

        self.path = Path(path)
        if self.path.is_dir():
            raise InputError(f"{self.path}: is a folder; -o names the file to write")
        if self.path.exists() and not force:
            raise InputError(f"{self.path}: output exists; pass --force to replace it, or choose another -o")
        check_output_parent(self.path)
        # ezc3d appends ".c3d" to a name without it: the partial name ends in the suffix the writer wants
        self.partial = self.path.parent / f".{self.path.name}.partial{suffix}"
        self.lock = Lock(self.path)

    def __enter__(self) -> Path:
        self.lock.acquire()
        try:
            self.partial.unlink(missing_ok=True)
        except BaseException:
            self.lock.release()
            raise
        return self.partial

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None:
                try:
                    os.replace(self.partial, self.path)
                except OSError as error:
                    raise InputError(f"{self.path}: cannot write: {error.strerror or error}") from None
            elif isinstance(exc, OSError) and not isinstance(exc, InputError):
                raise InputError(f"{self.path}: cannot write: {exc.strerror or exc}; nothing was left behind") \
                    from None
        finally:
            self.partial.unlink(missing_ok=True)
            self.lock.release()
        return False


def write_csv(stream, names: list[str], frames, header: list[str]) -> None:
    """CSV of markers: `header` as "# " lines, the column row, then each (frame number, time, points (M, 3)
    in the file's axes and units) of the iterable `frames`; a missing marker is three empty fields."""
    for line in header:
        stream.write(f"# {line}\n")
    writer = csv.writer(stream, lineterminator="\n")
    writer.writerow(["frame", "time_s"] + [f"{name}_{axis}" for name in names for axis in "xyz"])
    for number, time, points in frames:
        values = np.asarray(points, np.float64).reshape(-1)
        cells = ["" if not np.isfinite(v) else f"{v:.9g}" for v in values]
        writer.writerow([str(number), f"{time:.9g}"] + cells)
