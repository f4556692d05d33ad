"""OpenPose keypoint JSON (as written by OpenPose and used by Pose2Sim): one folder per camera.

A camera's folder holds one JSON file per frame, e.g. `cam01_json/cam01.0000.json` (Pose2Sim) or
`video_000000000000_keypoints.json` (OpenPose). The frame number of a file is the last run of
digits in its name (after removing `_keypoints` and the `.json` suffix); files are ordered by it, and
two files with the same number are an error. Each file is an object with a `people` list; each
person has `pose_keypoints_2d`, a flat list of K x (x, y, likelihood), x and y in pixels of the
(distorted) image, likelihood in [0, 1]. OpenPose writes (0, 0, 0) for a keypoint it did not find.

soma takes `people[0]`, the first person of each file (Pose2Sim's `pose-associated` output puts the
tracked person there); an empty `people` list, or an empty first person `{}` (what Pose2Sim's
association writes where it found nobody), is a frame without keypoints. A keypoint with
likelihood 0 is missing (NaN). K must be the same in every file (25 for BODY_25 / BODY_25B).

`read_openpose_folder(folder)` -> OpenPoseCamera; `keypoint_rows` turns its keypoints into the rows
of a detections store, 4 keypoints per row (see its docstring), so that landmark k is keypoint k.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from soma_cli.errors import InputError

FOLDER_SUFFIX = "_json"       # Pose2Sim names camera folders cam01_json: the camera is cam01
KEYPOINTS_PER_ROW = 4         # a detections row holds the 4 corners of a marker, here 4 keypoints

_TRAILING_NUMBER = re.compile(r"(\d+)(?!.*\d)")

FORMAT_DOC = ("OpenPose keypoint JSON", """\
Read by `soma detect --openpose`: the 2D keypoints of OpenPose (and of Pose2Sim, which uses the same
files) in one folder per camera. The camera is the folder's name without a trailing `_json`
(cam01_json is camera cam01, matched to the calibration's names as `soma detect` matches video
names: cam01 is cam_01).

Each folder holds one JSON file per frame, e.g. cam01.0000.json, cam01.0001.json, ... (Pose2Sim) or
NAME_000000000000_keypoints.json (OpenPose). The frame number of a file is the last number in its
name; files are ordered by it, and two files with the same number are an error. Frame 0 of the
store is the smallest frame number of all cameras.

Each file is an object with a `people` list. soma reads `people[0]`, the first person (Pose2Sim's
pose-associated files put the tracked person there); an empty list, or an empty first person {}
(what Pose2Sim's association writes where it found nobody), is a frame without keypoints. The
person's `pose_keypoints_2d` is a flat list of K x (x, y, likelihood): pixels of the distorted
image and a likelihood in [0, 1]. A keypoint with likelihood 0 is missing. K must be the same in
every file (25 for BODY_25 and BODY_25B). Other fields are ignored.

In the detections store keypoint k is landmark k: row group k // 4 (stored as marker and
marker_id), corner k % 4, its likelihood in quality; missing keypoints are NaN.""")


@dataclass
class OpenPoseCamera:
    """One camera's keypoints: frame_numbers (F,) int64 the files' frame numbers, increasing;
    keypoints (F, K, 2) float64 pixels (x, y), NaN where missing; likelihood (F, K) float64, NaN
    where missing; files: the F file paths."""

    folder: Path
    frame_numbers: np.ndarray
    keypoints: np.ndarray
    likelihood: np.ndarray
    files: list

    @property
    def n_keypoints(self) -> int:
        return int(self.keypoints.shape[1])


def camera_name(folder: Path) -> str:
    """The camera name of a keypoint folder: its name without a trailing `_json` (cam01_json -> cam01)."""
    name = Path(folder).name
    return name[: -len(FOLDER_SUFFIX)] if name.lower().endswith(FOLDER_SUFFIX) and len(name) > len(FOLDER_SUFFIX) else name


def frame_number(path: Path) -> int | None:
    """The frame number in a keypoint file's name, None when the name has no digits."""
    stem = path.name[: -len(".json")] if path.name.lower().endswith(".json") else path.name
    if stem.endswith("_keypoints"):
        stem = stem[: -len("_keypoints")]
    match = _TRAILING_NUMBER.search(stem)
    return int(match.group(1)) if match else None


def is_keypoint_folder(folder: Path) -> bool:
    """A folder holding at least one .json file."""
    folder = Path(folder)
    return folder.is_dir() and any(p.suffix.lower() == ".json" and p.is_file() for p in folder.iterdir())


def read_openpose_folder(folder: str | Path) -> OpenPoseCamera:
    """Read every JSON file of one camera's keypoint folder. Raises InputError naming the file."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder; give one folder of OpenPose JSON files per camera")
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() == ".json" and not p.name.startswith(".")]
    if not files:
        raise InputError(f"{folder}: no .json files; give a folder of OpenPose keypoint files (NAME.0000.json ...)")
    numbered = []
    for path in files:
        number = frame_number(path)
        if number is None:
            raise InputError(f"{path}: no frame number in the file name; OpenPose files are named like NAME.0000.json")
        numbered.append((number, path))
    numbered.sort()
    for (a, first), (b, second) in zip(numbered, numbered[1:]):
        if a == b:
            raise InputError(f"{second}: frame number {b} repeats {first.name}; keep one file per frame")
    people = [_first_person(path) for _number, path in numbered]
    sizes = {len(p) for p in people if p is not None}
    if len(sizes) > 1:
        first_size = next(len(p) for p in people if p is not None)
        for (_number, path), values in zip(numbered, people):
            if values is not None and len(values) != first_size:
                raise InputError(f"{path}: {len(values) // 3} keypoints, other files of {folder.name} have "
                                 f"{first_size // 3}; all files of a camera must use the same model")
    n_keypoints = (sizes.pop() // 3) if sizes else 0
    if n_keypoints == 0:
        raise InputError(f"{folder}: no file has a person with keypoints")
    table = np.full((len(numbered), n_keypoints, 3), np.nan)
    for row, values in enumerate(people):
        if values is not None:
            table[row] = np.asarray(values, dtype=np.float64).reshape(n_keypoints, 3)
    missing = ~(table[..., 2] > 0)                  # likelihood 0 (or NaN): not found
    table[missing] = np.nan
    return OpenPoseCamera(folder, np.array([n for n, _p in numbered], dtype=np.int64), table[..., :2],
                          table[..., 2], [p for _n, p in numbered])


def _first_person(path: Path) -> list | None:
    """people[0].pose_keypoints_2d of one file (validated), None when the file has no person."""
    from soma_cli.formats.textfile import read_json_file

    record = read_json_file(path, "an OpenPose JSON file", "OpenPose JSON")
    if not isinstance(record, dict) or not isinstance(record.get("people"), list):
        raise InputError(f"{path}: not OpenPose JSON (no 'people' list)")
    if not record["people"]:
        return None
    person = record["people"][0]
    if person == {}:
        return None  # Pose2Sim's association writes an empty person where it found nobody
    values = person.get("pose_keypoints_2d") if isinstance(person, dict) else None
    if not isinstance(values, list):
        raise InputError(f"{path}: people[0] has no 'pose_keypoints_2d' list")
    if len(values) % 3 or not values:
        raise InputError(f"{path}: pose_keypoints_2d has {len(values)} numbers; expected 3 per keypoint (x, y, likelihood)")
    for value in values:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise InputError(f"{path}: pose_keypoints_2d holds {value!r}; expected finite numbers")
    return values


def keypoint_rows(keypoints: np.ndarray, likelihood: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Keypoints of one camera as detections rows, keypoint k in row group k // 4, corner k % 4.

    keypoints (F, K, 2), likelihood (F, K), NaN where missing -> (frame_row (R,) int64 index into F,
    group (R,) int64 in [0, ceil(K / 4)), corners (R, 4, 2) float32, quality (R, 4) float32): one row
    per frame and group with at least one keypoint; the places of missing keypoints (and of the
    padding past K) are NaN. So landmark 4 * group + corner of the store is keypoint k.
    """
    keypoints = np.asarray(keypoints, dtype=np.float64)
    likelihood = np.asarray(likelihood, dtype=np.float64)
    n_frames, n_keypoints = likelihood.shape
    n_groups = -(-n_keypoints // KEYPOINTS_PER_ROW)
    padded = n_groups * KEYPOINTS_PER_ROW
    points = np.full((n_frames, padded, 2), np.nan)
    points[:, :n_keypoints] = keypoints
    scores = np.full((n_frames, padded), np.nan)
    scores[:, :n_keypoints] = likelihood
    points = points.reshape(n_frames, n_groups, KEYPOINTS_PER_ROW, 2)
    scores = scores.reshape(n_frames, n_groups, KEYPOINTS_PER_ROW)
    present = np.isfinite(points).all(axis=-1).any(axis=-1)           # (F, G)
    frame_row, group = np.nonzero(present)
    return (frame_row.astype(np.int64), group.astype(np.int64), points[frame_row, group].astype(np.float32),
            scores[frame_row, group].astype(np.float32))
