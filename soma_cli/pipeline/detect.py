"""The detect stage: videos or image folders (one per camera) -> a detections store (paper Sec. 3.3).

Or, with `openpose`, OpenPose/Pose2Sim keypoint folders imported into the same store. The work is split
into tasks of `task_frames` frames of one camera (`detect_frames_task`, run on local processes or a Dask
cluster); the parent alone writes the store, each finished task's rows staged in it (so `resume` redoes
only unfinished tasks), then per camera gathered, gap-filled, sorted and appended in blocks of frames.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from soma_cli.capture.detection import DEFAULT_THRESHOLD_WINDOWS
from soma_cli.capture.gaps import PAPER_MAX_GAP
from soma_cli.errors import InputError
from soma_cli.formats import recording
from soma_cli.runtime import log

DEFAULT_TASK_FRAMES = 50
DEFAULT_CORNER_REFINEMENT = "edges"
ASSEMBLY_BLOCK_FRAMES = 1024  # frames of one camera gap-filled and written at a time
_PACKED_COLUMNS = 14  # frame, id, 8 corner coordinates, 4 qualities: one staged detection


def detect(inputs: Sequence[Path], *, out: Path | None = None, force: bool = False, resume: bool = False,
           cameras: Path | None = None, suit: Path | None = None, dictionary: str | None = None,
           inverted: bool = False, threshold_windows: str | Sequence[int] = DEFAULT_THRESHOLD_WINDOWS,
           corner_refinement: str = DEFAULT_CORNER_REFINEMENT, max_gap: int = PAPER_MAX_GAP,
           fps: float | None = None, openpose: bool = False, workers: int | None = None,
           scheduler: str | None = None, task_frames: int = DEFAULT_TASK_FRAMES) -> dict:
    """Detect the ArUco markers of every frame of every camera into a detections store -> its manifest
    record {"kind": "detections", "path", "cameras", "frames", "detections", "filled", "corrupt_frames",
    "markers"} (and "keypoints" with `openpose`).

    inputs: one video file or image folder per camera, or one folder of them (OpenPose: keypoint folders).
    out: the store (None: beside the inputs, named after them). cameras: the calibration (None: searched
    beside the inputs, see soma_cli.formats.recording). threshold_windows: "7,15" or (7, 15). The other
    arguments are `soma detect`'s options of the same names, which `soma detect --help` describes.
    """
    from soma_cli.formats.manifest import default_output

    _check_options(task_frames, fps)
    inputs = [Path(p) for p in inputs]
    camera_inputs = recording.camera_inputs(inputs, openpose)
    calibration = recording.find_calibration(None if cameras is None else Path(cameras), [path for _name, path in camera_inputs])
    from soma_cli.formats.cameras import load_cameras

    full_rig = load_cameras(calibration)
    order = recording.match_cameras([name for name, _path in camera_inputs], full_rig, calibration)
    # the store's cameras: the inputs, in calibration order
    ranked = sorted(range(len(camera_inputs)), key=lambda i: order[i])
    camera_inputs = [camera_inputs[i] for i in ranked]
    rig_cameras = tuple(full_rig[order[i]] for i in ranked)
    if out is None:
        out = default_output(recording.output_source(inputs, camera_inputs), "detections")
    if openpose:
        if suit is not None or dictionary is not None or inverted:
            raise InputError("--openpose imports keypoints: --suit, --dictionary and --inverted do not apply")
        return _import_openpose(camera_inputs, rig_cameras, full_rig, calibration, Path(out), force, fps)
    return _detect_videos(camera_inputs, rig_cameras, full_rig, calibration, Path(out), force=force,
                          resume=resume, suit_path=None if suit is None else Path(suit), dictionary=dictionary,
                          inverted=inverted, windows=threshold_windows, corner_refinement=corner_refinement,
                          max_gap=max_gap, fps=fps, workers=workers, scheduler=scheduler, task_frames=task_frames)


# --- options -------------------------------------------------------------------------------------


def _check_options(task_frames: int, fps: float | None) -> None:
    import math

    if task_frames < 1:
        raise InputError(f"--task-frames must be >= 1, got {task_frames}")
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise InputError(f"--fps must be a positive number of frames per second, got {fps}")



def _frame_rate(option: float | None, stream_rates: list, rig_cameras, what: str) -> float:
    if option is not None:
        return float(option)
    rates = [r for r in stream_rates if r] or [c.fps for c in rig_cameras if c.fps]
    if not rates:
        raise InputError(f"the frame rate of the {what} is unknown (not in the files or the calibration); give --fps")
    if max(rates) - min(rates) > 1e-3 * max(rates):
        log.warn(f"the cameras' frame rates differ ({min(rates):g} to {max(rates):g} Hz); the store uses {rates[0]:g} Hz")
    return float(rates[0])



# --- detection -------------------------------------------------------------------------------------


def _settings(dictionary: str | None, suit, inverted: bool, windows, corner_refinement: str):
    from dataclasses import replace

    from soma_cli.capture.detection import (
        CORNER_REFINEMENTS,
        DEFAULT_DICTIONARY,
        DetectorSettings,
        ThresholdWindowsError,
        predefined_dictionary_names,
    )
    from soma_cli.formats.aruco_dictionary import read_dictionary_file

    if corner_refinement not in CORNER_REFINEMENTS:
        raise InputError(f"--corner-refinement must be one of {', '.join(CORNER_REFINEMENTS)}; "
                         f"got {corner_refinement!r}")

    sizes = _window_sizes(windows)
    try:
        checked = DetectorSettings(threshold_windows=sizes, inverted=inverted, corner_refinement=corner_refinement)
    except ThresholdWindowsError as error:
        raise InputError(f"--threshold-windows {error.rule}; got {_shown(windows)}") from None
    name = dictionary or (suit.dictionary if suit is not None else DEFAULT_DICTIONARY)
    if suit is not None and dictionary is not None and _canonical_name(dictionary) != _canonical_name(suit.dictionary):
        raise InputError(f"--dictionary {dictionary} differs from the suit's dictionary {suit.dictionary}; "
                         "leave --dictionary out to use the suit's")
    if name.lower().endswith((".yml", ".yaml", ".json", ".xml")) or Path(name).is_file():
        return replace(checked, dictionary=Path(name).name, custom_bits=read_dictionary_file(Path(name)))
    known = predefined_dictionary_names()
    canonical = {_canonical_name(k): k for k in known}
    if _canonical_name(name) not in canonical:
        raise InputError(f"--dictionary {name!r} is not an OpenCV dictionary name ({', '.join(known[:6])} ...) "
                         "or an existing dictionary file")
    return replace(checked, dictionary=canonical[_canonical_name(name)])


def _canonical_name(name: str) -> str:
    return name.upper()


def _window_sizes(windows) -> tuple[int, ...]:
    """--threshold-windows as given ("7,15", or a sequence of sizes from Python) -> the sizes."""
    if isinstance(windows, str):
        try:
            return tuple(int(w) for w in windows.replace(" ", "").split(",") if w)
        except ValueError:
            raise InputError(f"--threshold-windows must be pixel sizes like 13 or 7,15; got {windows!r}") from None
    try:
        return tuple(int(w) for w in windows)
    except (TypeError, ValueError):
        raise InputError(f"threshold_windows must be pixel sizes like (13,) or (7, 15); got {windows!r}") from None


def _shown(windows) -> str:
    return repr(windows) if isinstance(windows, str) else repr(",".join(str(w) for w in windows))


def _describe_inputs(camera_inputs) -> list:
    """Names, sizes and modification times of every input file (part of the resume fingerprint)."""
    described = []
    for name, path in camera_inputs:
        files = sorted(p for p in path.iterdir() if p.is_file()) if path.is_dir() else [path]
        described.append([name, str(path.resolve()), [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in files]])
    return described


def _detect_videos(camera_inputs, rig_cameras, full_rig, calibration, out, *, force, resume, suit_path, dictionary,
                   inverted, windows, corner_refinement, max_gap, fps, workers, scheduler, task_frames) -> dict:
    import hashlib
    import json

    import numpy as np

    from soma_cli import __version__
    from soma_cli.capture.camera_model import CameraRig
    from soma_cli.capture.detection import MarkerDetector, id_to_marker_table
    from soma_cli.formats.cameras import cameras_to_json_dict
    from soma_cli.formats.store import create_store
    from soma_cli.formats.video import check_same_first_frame, open_video
    from soma_cli.runtime.parallel import absolute, run_tasks, scheduler_address

    scheduler = scheduler_address(scheduler)
    suit = None
    if suit_path is not None:
        from soma_cli.formats.suit import load_suit

        suit = load_suit(suit_path)
    settings = _settings(dictionary, suit, inverted, windows, corner_refinement)
    try:
        detector = MarkerDetector(settings)
    except ValueError as error:
        raise InputError(f"--dictionary: {error}") from None
    if suit is not None and int(suit.ids.max()) >= detector.n_ids:
        raise InputError(f"{suit_path}: id {int(suit.ids.max())} is outside the dictionary ({detector.n_ids} ids)")
    table = id_to_marker_table(detector.n_ids, None if suit is None else suit.ids)
    n_markers = detector.n_ids if suit is None else suit.n_markers

    # 1. open every stream: sizes against the calibration, frame counts, frame rates
    sources = []
    for (name, path), camera in zip(camera_inputs, rig_cameras):
        source = open_video(path)
        if (source.width, source.height) != (camera.width, camera.height):
            raise InputError(f"{path}: frames are {source.width}x{source.height} but camera {camera.name} of "
                             f"{calibration} is {camera.width}x{camera.height}; give the calibration of these videos")
        sources.append(source)
    check_same_first_frame(sources)
    counts = [s.frame_count for s in sources]
    n_frames = max(counts)
    if len(set(counts)) > 1:
        log.warn(f"the cameras have different frame counts ({min(counts)} to {max(counts)}); frames are taken as "
                 "synchronised from frame 0, the shorter cameras have no detections at the end")
    rate = _frame_rate(fps, [s.fps for s in sources], rig_cameras, "inputs")
    rig = CameraRig(rig_cameras, up=full_rig.up, source=full_rig.source)

    # 2. tasks: frame ranges of one camera
    tasks = []
    for camera_index, (source, (name, path)) in enumerate(zip(sources, camera_inputs)):
        for start in range(0, source.frame_count, task_frames):
            tasks.append({"camera": camera_index, "path": absolute(path), "start": start,
                          "stop": min(start + task_frames, source.frame_count), "settings": settings})
    suit_record = None if suit is None else _suit_record(suit)
    fingerprint_source = {
        "soma": __version__, "inputs": _describe_inputs(camera_inputs), "calibration": cameras_to_json_dict(rig),
        "detector": settings.describe(), "suit": suit_record, "max_gap": max_gap, "task_frames": task_frames,
        "fps": rate,
    }
    fingerprint = hashlib.sha256(json.dumps(fingerprint_source, sort_keys=True).encode()).hexdigest()
    attrs = {
        "cameras": [c.name for c in rig_cameras], "image_sizes": [[c.width, c.height] for c in rig_cameras],
        "fps": rate, "n_frames": n_frames, "dictionary": settings.dictionary,
        "calibration": cameras_to_json_dict(rig), "n_markers": n_markers, "n_landmarks": 4 * n_markers,
        "detector": settings.describe(), "max_gap": max_gap, "sources": [str(p) for _n, p in camera_inputs],
        "frame_counts": counts,
    }
    if suit_record is not None:
        attrs["suit"] = suit_record
    inputs = [p for _n, p in camera_inputs] + [calibration] + ([suit_path] if suit_path else [])

    with create_store(out, "detections", force=force, resume=resume, inputs=inputs, attrs=attrs,
                      fingerprint=fingerprint) as writer:
        task_done = writer.create_array("task_done", (len(tasks),), dtype="bool", fill_value=False,
                                        chunks=(max(len(tasks), 1),))
        staging = writer.group.require_group("staging")
        done = np.zeros(len(tasks), dtype=bool)
        if writer.resumed:
            try:
                done = np.asarray(task_done[...], dtype=bool)
            except Exception:  # a kill while the flags were written: redo every task, the result is the same
                log.warn(f"{out}: the list of finished tasks is unreadable; redoing all of them")
                del writer.group["task_done"]
                task_done = writer.create_array("task_done", (len(tasks),), dtype="bool", fill_value=False,
                                                chunks=(max(len(tasks), 1),))
        pending = [i for i in range(len(tasks)) if not done[i]]
        if writer.resumed:
            log.info(f"{out}: resuming, {len(tasks) - len(pending)} of {len(tasks)} tasks already done")
        # 3. run the tasks; the parent alone writes the store (whole task arrays, then the done flag)
        total_frames = sum(tasks[i]["stop"] - tasks[i]["start"] for i in pending)
        with log.progress("detecting", total=total_frames, unit="frames") as advance:
            for position, result in run_tasks(detect_frames_task, [tasks[i] for i in pending], workers=workers,
                                              scheduler=scheduler):
                index = pending[position]
                task = tasks[index]
                packed = result["packed"]
                staging.create_array(f"{index:06d}", shape=packed.shape, dtype="float64",
                                     chunks=(max(packed.shape[0], 1), _PACKED_COLUMNS), overwrite=True)[...] = packed
                staging.create_array(f"{index:06d}_decoded", shape=result["decoded"].shape, dtype="bool",
                                     overwrite=True)[...] = result["decoded"]
                task_done[index] = True
                advance(task["stop"] - task["start"])
        # 4. per camera: gather, gap-fill, sort, append to the columnar arrays
        decoded = np.zeros((len(sources), n_frames), dtype=bool)
        for index, task in enumerate(tasks):
            decoded[task["camera"], task["start"]:task["stop"]] = staging[f"{index:06d}_decoded"][...]
        summary = _assemble(writer, tasks, staging, decoded, table, suit, n_frames, max_gap, len(sources))
        del writer.group["task_done"]
        del writer.group["staging"]
        corrupt = [int(n) for n in summary.pop("corrupt_per_camera")]
        writer.attrs["corrupt_frames"] = corrupt
        for camera_index, ((_name, path), count, source) in enumerate(zip(camera_inputs, corrupt, sources)):
            if count:
                missing = np.flatnonzero(~decoded[camera_index, :source.frame_count])
                shown = ", ".join(map(str, missing[:10])) + (" ..." if missing.size > 10 else "")
                log.warn(f"{path}: {count} frame(s) could not be decoded and have no detections: {shown}")
    log.info(f"{out}: {summary['detections']} detections ({summary['filled']} gap-filled) of "
             f"{summary['markers']} markers in {n_frames} frames of {len(sources)} cameras")
    return {"kind": "detections", "path": str(out), "cameras": len(sources), "frames": n_frames,
            "detections": summary["detections"], "filled": summary["filled"], "corrupt_frames": sum(corrupt),
            "markers": summary["markers"]}


def _suit_record(suit) -> dict:
    return {"format": "soma-suit", "version": 1, "dictionary": suit.dictionary,
            "marker_size_m": float(suit.marker_size_m), "quiet_zone_cells": int(suit.quiet_zone_cells),
            "markers": [{"id": int(i), "instance": int(n)} for i, n in zip(suit.ids, suit.instances)]}


def _assemble(writer, tasks, staging, decoded, table, suit, n_frames, max_gap, n_cameras) -> dict:
    """The store's rows (formats.detections) and `decoded` from the staged tasks.

    Camera by camera, in blocks of >= ASSEMBLY_BLOCK_FRAMES frames (memory bounded by a block's rows):
    each block is gap-filled with max_gap frames of context on both sides and appended.
    """
    import numpy as np

    from soma_cli.capture.detection import fill_marker_gaps
    from soma_cli.formats.detections import DetectionRows

    rows = DetectionRows(writer, n_cameras, n_frames)
    marker_ids = np.arange(table.size) if suit is None else np.asarray(suit.ids)
    n_filled = 0
    seen = np.zeros(0, dtype=np.int64)
    corrupt = []
    for camera in range(n_cameras):
        own = [i for i, t in enumerate(tasks) if t["camera"] == camera]
        end = max((tasks[i]["stop"] for i in own), default=0)
        corrupt.append(int(np.count_nonzero(~decoded[camera, :end])))
        block = max(ASSEMBLY_BLOCK_FRAMES, max((tasks[i]["stop"] - tasks[i]["start"] for i in own), default=1))
        for first in range(0, end, block):
            last = min(first + block, end)
            lo, hi = first - max_gap, last + max_gap          # context for the gaps at the block's ends
            parts = [staging[f"{i:06d}"][...] for i in own if tasks[i]["stop"] > lo and tasks[i]["start"] < hi]
            packed = np.concatenate(parts) if parts else np.zeros((0, _PACKED_COLUMNS))
            frame = packed[:, 0].astype(np.int64)
            packed, frame = packed[(frame >= lo) & (frame < hi)], frame[(frame >= lo) & (frame < hi)]
            ids = packed[:, 1].astype(np.int64)
            corners, quality = packed[:, 2:10].reshape(-1, 4, 2), packed[:, 10:14]
            marker = table[ids].astype(np.int64)
            known = marker >= 0
            extra = fill_marker_gaps(frame[known], marker[known], corners[known], quality[known], n_frames, max_gap)
            mine = (frame >= first) & (frame < last)
            new = (extra.frame >= first) & (extra.frame < last)
            frame = np.concatenate([frame[mine], extra.frame[new]])
            marker = np.concatenate([marker[mine], extra.marker[new]])
            ids = np.concatenate([ids[mine], marker_ids[extra.marker[new]]])
            corners = np.concatenate([corners[mine], extra.corners[new]])
            quality = np.concatenate([quality[mine], extra.quality[new]])
            filled = np.concatenate([np.zeros(np.count_nonzero(mine), bool), np.ones(np.count_nonzero(new), bool)])
            rows.append(np.full(frame.size, camera, dtype=np.int64), frame, marker, ids, corners, quality, filled)
            n_filled += int(np.count_nonzero(new))
            seen = np.union1d(seen, np.unique(marker[marker >= 0]))
    total = rows.finish(decoded)
    return {"detections": total, "filled": n_filled, "markers": int(seen.size), "corrupt_per_camera": corrupt}


def detect_frames_task(task: dict) -> dict:
    """Worker: detect the markers of frames [start, stop) of one camera.

    task: {"path", "start", "stop", "settings": DetectorSettings, ...} -> {"packed": (n, 14) float64
    rows (frame, id, 8 corner coordinates x0 y0 .. x3 y3, 4 qualities), "decoded": (stop - start,)
    bool}. The detector is built once per process and reused by later tasks.
    """
    import numpy as np

    from soma_cli.formats.video import iter_frame_range

    detector = _cached_detector(task["settings"])
    start, stop = task["start"], task["stop"]
    decoded = np.zeros(stop - start, dtype=bool)
    rows = []
    for index, image in iter_frame_range(task["path"], start, stop):
        found = detector.detect(image)
        decoded[index - start] = True
        if len(found):
            block = np.empty((len(found), _PACKED_COLUMNS))
            block[:, 0] = index
            block[:, 1] = found.ids
            block[:, 2:10] = found.corners.reshape(-1, 8)
            block[:, 10:14] = found.quality
            rows.append(block)
    packed = np.concatenate(rows) if rows else np.zeros((0, _PACKED_COLUMNS))
    return {"packed": packed, "decoded": decoded}


_detectors: dict = {}


def _cached_detector(settings):
    from soma_cli.capture.detection import MarkerDetector

    key = (repr(settings), None if settings.custom_bits is None else settings.custom_bits.tobytes())
    if key not in _detectors:
        _detectors[key] = MarkerDetector(settings)
    return _detectors[key]


# --- OpenPose import -------------------------------------------------------------------------------


def _import_openpose(camera_inputs, rig_cameras, full_rig, calibration, out, force, fps) -> dict:
    import numpy as np

    from soma_cli.capture.camera_model import CameraRig
    from soma_cli.formats import openpose as openpose_format
    from soma_cli.formats.cameras import cameras_to_json_dict
    from soma_cli.formats.detections import write_detections
    from soma_cli.formats.store import create_store

    streams = [openpose_format.read_openpose_folder(path) for _name, path in camera_inputs]
    sizes = {s.n_keypoints for s in streams}
    if len(sizes) > 1:
        raise InputError(f"the cameras' keypoint files have different keypoint counts ({sorted(sizes)}); "
                         "give the output of one model")
    n_keypoints = sizes.pop()
    first = min(int(s.frame_numbers[0]) for s in streams)
    n_frames = max(int(s.frame_numbers[-1]) for s in streams) - first + 1
    rate = _frame_rate(fps, [], rig_cameras, "OpenPose folders")
    rig = CameraRig(rig_cameras, up=full_rig.up, source=full_rig.source)
    n_markers = -(-n_keypoints // openpose_format.KEYPOINTS_PER_ROW)
    parts = []
    decoded = np.zeros((len(streams), n_frames), dtype=bool)
    for camera, stream in enumerate(streams):
        frame_row, group, corners, quality = openpose_format.keypoint_rows(stream.keypoints, stream.likelihood)
        frame = stream.frame_numbers[frame_row] - first
        decoded[camera, stream.frame_numbers - first] = True
        parts.append((np.full(frame.size, camera), frame, group, corners, quality))
    camera_column, frame, group, corners, quality = (np.concatenate(column) for column in zip(*parts))
    attrs = {
        "cameras": [c.name for c in rig_cameras], "image_sizes": [[c.width, c.height] for c in rig_cameras],
        "fps": rate, "n_frames": n_frames, "dictionary": "openpose", "calibration": cameras_to_json_dict(rig),
        "n_markers": n_markers, "n_landmarks": n_keypoints, "sources": [str(p) for _n, p in camera_inputs],
        "first_frame_number": first, "corrupt_frames": [0] * len(streams),
    }
    inputs = [p for _n, p in camera_inputs] + [calibration]
    with create_store(out, "detections", force=force, inputs=inputs, attrs=attrs) as writer:
        # a keypoint group (4 keypoints of one person) is both the row's marker and its id
        write_detections(writer, len(streams), n_frames, camera=camera_column, frame=frame, marker=group,
                         marker_id=group, corners=corners, quality=quality, decoded=decoded)
    found = int(np.isfinite(corners).all(axis=-1).sum())
    log.info(f"{out}: {found} keypoints of {n_keypoints} per person in {n_frames} frames of {len(streams)} cameras")
    return {"kind": "detections", "path": str(out), "cameras": len(streams), "frames": n_frames,
            "detections": int(frame.size), "filled": 0, "corrupt_frames": 0, "markers": n_markers, "keypoints": found}
