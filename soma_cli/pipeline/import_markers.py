"""The import stage: a TRC or C3D marker file of another system -> a tracks store (formats.trc, formats.c3d).

The markers become landmarks (by a JSON map, or in file order), the points metres in the tracks' world (TRC's
Y-up axes turned back to the world's up axis), so that the store goes through `soma residuals` like a
triangulated one, and `soma export -f trc|c3d` writes the same numbers back.
"""

from __future__ import annotations

from pathlib import Path

from soma_cli.errors import InputError
from soma_cli.runtime import log

FILE_FORMATS = {".trc": "trc", ".c3d": "c3d"}


def import_markers(source: Path, *, out: Path | None = None, marker_map: Path | None = None,
                   landmarks: int | None = None, up: str | None = None, force: bool = False) -> dict:
    """Read a TRC or C3D marker file into a tracks store -> its manifest record {"kind": "tracks", "path",
    "frames", "landmarks", "markers", "mapped", "format", "up", "reconstructed"}.

    marker_map: a JSON file {marker name: landmark index or null} (None: file marker i is landmark i).
    landmarks: landmarks in the store (None: the largest index + 1). up: the tracks' world's up axis (None:
    y for TRC, C3D's POINT:Y_SCREEN else z). out: None for FILE's name with .tracks.zarr.
    """
    import numpy as np

    from soma_cli.formats.manifest import default_output
    from soma_cli.formats.markers import DEFAULT_UP, check_up, yup_to_world
    from soma_cli.formats.store import create_store

    source = Path(source)
    marker_map = None if marker_map is None else Path(marker_map)
    kind = FILE_FORMATS.get(source.suffix.lower())
    if kind is None:
        raise InputError(f"{source}: not a .trc or .c3d file; soma import reads TRC and C3D marker files")
    chosen_up = check_up(up) if up is not None else None
    mapping = _read_map(marker_map) if marker_map is not None else None
    out = Path(out) if out is not None else default_output(source, "tracks")
    if out.exists() and not force:  # before reading the file; create_store checks again
        raise InputError(f"{out}: output exists; pass --force to replace it, or choose another --out")
    if kind == "trc":
        from soma_cli.formats.trc import read_trc

        table = read_trc(source)
        world_up = chosen_up or DEFAULT_UP
        points = yup_to_world(table.points, world_up)
    else:
        from soma_cli.formats.c3d import read_c3d

        table = read_c3d(source)
        world_up = chosen_up or table.up or "z"
        points = table.points
        if chosen_up is None and table.up is None:
            table.notes.append("no POINT:Y_SCREEN names the up axis; taken as z (pass --up to say otherwise)")
    # file marker -> landmark; every check before anything is said about the markers
    targets = list(range(len(table.names))) if mapping is None else [mapping.get(name) for name in table.names]
    used = [t for t in targets if t is not None]
    if not used:
        raise InputError(f"{marker_map}: maps none of the {len(table.names)} markers of {source} "
                         f"({', '.join(table.names[:5])}, ...) to a landmark")
    n_landmarks = landmarks if landmarks is not None else max(used) + 1
    if max(used) >= n_landmarks:
        raise InputError(f"{marker_map or source}: landmark index {max(used)} is past --landmarks {n_landmarks} "
                         f"(indices 0..{n_landmarks - 1})")
    if mapping is not None:
        absent = [name for name in mapping if name not in table.names]
        if absent:
            log.warn(f"{marker_map}: {len(absent)} marker(s) of the map are not in {source}, their landmarks stay "
                     f"missing: {', '.join(absent[:10])}{' ...' if len(absent) > 10 else ''}")
        left_out = [name for name, target in zip(table.names, targets) if target is None]
        if left_out:
            log.info(f"{source}: {len(left_out)} marker(s) not mapped to a landmark, left out: "
                     f"{', '.join(left_out[:10])}{' ...' if len(left_out) > 10 else ''}")
    for note in table.notes:
        log.warn(f"{source}: {note}")
    n_frames = points.shape[0]
    columns = [k for k, t in enumerate(targets) if t is not None]
    store_points = np.full((n_frames, n_landmarks, 3), np.nan, np.float32)
    store_points[:, [targets[k] for k in columns]] = points[:, columns]
    names = [""] * n_landmarks
    for k in columns:
        names[targets[k]] = table.names[k]
    attrs = {"fps": float(table.fps), "n_markers": -(-n_landmarks // 4), "landmarks": n_landmarks,
             "landmark_names": names, "up_axis": world_up, "first_frame_number": int(table.first_frame),
             "start_time_s": float(table.start_time),
             "imported_from": {"file": str(source), "format": kind, "units": table.units,
                               "markers": len(table.names), "mapped": len(columns)}}
    inputs = [source] + ([marker_map] if marker_map is not None else [])
    chunk = (min(n_frames, 256), n_landmarks)
    with create_store(out, "tracks", force=force, inputs=inputs, attrs=attrs) as writer:
        writer.create_array("points", (n_frames, n_landmarks, 3), chunks=chunk + (3,), fill_value=np.nan,
                            data=store_points)
        writer.create_array("reproj_error", (n_frames, n_landmarks), chunks=chunk, fill_value=np.nan)
        writer.create_array("n_views", (n_frames, n_landmarks), chunks=chunk, fill_value=0)
    present = int(np.isfinite(store_points).all(axis=2).sum())
    log.info(f"{out}: {len(columns)} of the {len(table.names)} markers of {source} as landmarks of {n_landmarks}, "
             f"{n_frames} frames at {table.fps:.6g} Hz, {present} point-frames present, world up {world_up}")
    return {"kind": "tracks", "path": str(out), "frames": n_frames, "landmarks": n_landmarks,
            "markers": len(table.names), "mapped": len(columns), "format": kind, "up": world_up,
            "reconstructed": present}


def _read_map(path: Path) -> dict:
    from soma_cli.formats.textfile import read_json_file

    mapping = read_json_file(path, "a marker map JSON file", "a JSON object {marker name: landmark index}")
    if not isinstance(mapping, dict) or not all(
            isinstance(k, str) and (v is None or (isinstance(v, int) and not isinstance(v, bool) and v >= 0))
            for k, v in mapping.items()):
        raise InputError(f"{path}: a marker map is a JSON object of marker name -> landmark index (an integer >= 0) "
                         "or null to leave the marker out")
    seen: dict[int, str] = {}
    for name, index in mapping.items():
        if index is None:
            continue
        if index in seen:
            raise InputError(f"{path}: markers {seen[index]!r} and {name!r} both map to landmark {index}; a landmark "
                             "is one marker")
        seen[index] = name
    return mapping
