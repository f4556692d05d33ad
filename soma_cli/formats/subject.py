"""The subject folder: a person's canonical template and recorded shots, laid out like the paper's dataset.

`soma synth` writes one; `soma bind`, `soma residuals` and `soma eval` read one (or the same files given
one by one). Paths in subject.json are relative to the folder.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soma_cli.errors import InputError
from soma_cli.formats.textfile import check_header, read_json_file, write_text_atomic

SUBJECT_FORMAT = "soma-subject"
SKIN_WEIGHTS_FORMAT = "soma-skin-weights"

FORMAT_DOC = [
    ("Subject folder", """
        A subject folder holds one person's canonical template and shots. `soma synth` writes it; `soma bind`
        reads the template from it and `soma residuals` finds a shot's motion in it. Layout (every path is
        also listed in subject.json, relative to the folder):

            subject.json                   the index below
            layers/skin_bind.obj           skin S_bind in the bind (T-)pose, metres
            layers/muscle_bind.obj         muscle layer M_bind (same vertex order and faces)
            layers/bone_bind.obj           bone layer B_bind (same vertex order and faces)
            layers/skin_weights.json       LBS weights of the skin (shared by the three layers)
            layers/skeleton.bvh            the bind skeleton: one frame, identity rotations, metres
            layers/individual_muscles/     one closed OBJ per individual muscle, NAME.obj
            suit/suit.json                 the marker list (see "suit JSON")
            suit/suit_atlas.png            the suit texture atlas
            suit/skin_bind_uv.obj          the skin mesh with the atlas UVs (vt) and per-face UV indices
            cameras.json                   the studio calibration (see "Cameras JSON")
            shots/NAME/motion.bvh          the skeletal motion of the shot (as a mocap system reports it)
            shots/NAME/videos/CAMERA.mkv   one video per camera
            truth/truth.zarr               synthetic subjects only: the ground truth (store kind 'truth')
            truth/motions/NAME.bvh         synthetic subjects only: the true motion of each shot

        subject.json fields:

        format
            "soma-subject"
        version
            1
        name, preset, seed
            the subject's name; for synthetic subjects the preset and seed that made it
        fps
            frame rate of every shot (Hz)
        layers
            object with the paths skin, muscle, bone, skin_weights, skeleton, individual_muscles (a folder)
        muscles
            list of individual muscle names; NAME.obj in the individual_muscles folder
        suit, atlas, uv_mesh, cameras, truth
            paths as in the layout above (truth only for synthetic subjects)
        shots
            list of objects: name, exercise, round, load ("bodyweight", "light" or "heavy"), split ("train" or
            "test"), frames, motion (path), videos (path of the folder)
        """),
    ("Skin weights JSON", """
        Sparse linear-blend-skinning weights of a mesh, one entry per joint:

            {"format": "soma-skin-weights", "version": 1, "n_vertices": 13380,
             "joints": ["Hips", "LHipJoint", ...],
             "weights": {"Hips": [[vertex, weight], ...], ...}}

        Every vertex's weights sum to 1 (within 1e-4, renormalised on reading). Joints are named as in the
        skeleton BVH; a joint missing from `weights` has no influence. Vertex indices are 0-based.
        """),
]


@dataclass
class ShotInfo:
    name: str
    exercise: str
    round: int
    load: str
    split: str
    frames: int
    motion: Path
    videos: Path


@dataclass
class Subject:
    root: Path
    meta: dict
    shots: list[ShotInfo] = field(default_factory=list)

    def path(self, *keys: str) -> Path:
        node = self.meta
        for key in keys:
            if not isinstance(node, dict) or key not in node:
                raise InputError(f"{self.root / 'subject.json'}: missing field {'.'.join(keys)!r}")
            node = node[key]
        if not isinstance(node, str):
            raise InputError(f"{self.root / 'subject.json'}: field {'.'.join(keys)!r} must be a path string")
        return self.root / node

    @property
    def muscle_names(self) -> list[str]:
        return list(self.meta.get("muscles", []))

    def shot(self, name: str) -> ShotInfo:
        for s in self.shots:
            if s.name == name:
                return s
        raise InputError(f"{self.root}: no shot named {name!r} (shots: {', '.join(s.name for s in self.shots)})")


def write_subject_json(root: Path, meta: dict) -> None:
    write_text_atomic(root / "subject.json", json.dumps({"format": SUBJECT_FORMAT, "version": 1, **meta}, indent=1) + "\n")


def load_subject(root: str | Path) -> Subject:
    """Read subject.json of a subject folder (InputError when it is not one)."""
    root = Path(root)
    index = root / "subject.json"
    if not index.is_file():
        raise InputError(f"{root}: not a subject folder (no subject.json); make one with `soma synth` or pass "
                         "the files one by one")
    meta = check_header(read_json_file(index, "a subject index", "soma subject JSON"), index, SUBJECT_FORMAT, 1,
                        "a soma subject index")
    shots = []
    for k, s in enumerate(meta.get("shots", [])):
        try:
            shots.append(ShotInfo(name=str(s["name"]), exercise=str(s.get("exercise", "")), round=int(s.get("round", 1)),
                                  load=str(s.get("load", "")), split=str(s.get("split", "")),
                                  frames=int(s.get("frames", 0)), motion=root / s["motion"],
                                  videos=root / s.get("videos", f"shots/{s['name']}/videos")))
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"{index}: shot {k}: bad or missing field ({err})") from None
    return Subject(root=root, meta=meta, shots=shots)


def save_skin_weights(path: str | Path, weights: np.ndarray, joint_names, *, threshold: float = 1e-6) -> None:
    """Write (N, J) weights sparsely (entries <= threshold dropped, rows renormalised on reading)."""
    weights = np.asarray(weights, dtype=np.float64)
    out = {"format": SKIN_WEIGHTS_FORMAT, "version": 1, "n_vertices": int(weights.shape[0]),
           "joints": list(joint_names), "weights": {}}
    for j, name in enumerate(joint_names):
        idx = np.nonzero(weights[:, j] > threshold)[0]
        if len(idx):
            out["weights"][name] = [[int(i), float(w)] for i, w in zip(idx, weights[idx, j])]
    write_text_atomic(path, json.dumps(out, separators=(",", ":")))


def load_skin_weights(path: str | Path, joint_names=None) -> tuple[np.ndarray, list[str]]:
    """Read skin weights -> ((N, J) float64 rows summing to 1, joint names). With `joint_names` the columns
    follow that order and a joint of the file that is not in it is an error."""
    path = Path(path)
    doc = check_header(read_json_file(path, "a skin weights file", "skin weights JSON"), path, SKIN_WEIGHTS_FORMAT, 1,
                       "a skin weights file")
    try:
        n = int(doc["n_vertices"])
        names = [str(j) for j in doc["joints"]]
        entries = doc["weights"]
    except (KeyError, TypeError, ValueError, OverflowError) as err:
        raise InputError(f"{path}: missing or bad field ({err})") from None
    if not isinstance(entries, dict) or not all(isinstance(pairs, list) for pairs in entries.values()):
        raise InputError(f"{path}: \"weights\" must be an object of joint name: [[vertex, weight], ...]")
    # every vertex needs a weight, so a count above the number of pairs is wrong (and is not allocated)
    if not 0 < n <= sum(len(pairs) for pairs in entries.values()):
        raise InputError(f"{path}: n_vertices is {n}, but the file gives "
                         f"{sum(len(pairs) for pairs in entries.values())} weights; every vertex needs one")
    order = list(joint_names) if joint_names is not None else names
    column = {name: k for k, name in enumerate(order)}
    W = np.zeros((n, len(order)))
    for name, pairs in entries.items():
        if name not in column:
            raise InputError(f"{path}: joint {name!r} is not in the skeleton ({len(order)} joints)")
        try:
            arr = np.asarray(pairs, dtype=np.float64).reshape(-1, 2)
        except (TypeError, ValueError, OverflowError):
            raise InputError(f"{path}: joint {name!r}: weights must be [vertex, weight] pairs") from None
        idx = arr[:, 0].astype(np.int64)
        if len(idx) and (idx.min() < 0 or idx.max() >= n or not np.isfinite(arr[:, 1]).all()):
            raise InputError(f"{path}: joint {name!r}: vertex index out of range or non-finite weight")
        W[idx, column[name]] = arr[:, 1]
    sums = W.sum(axis=1)
    if (sums <= 0).any():
        raise InputError(f"{path}: {int((sums <= 0).sum())} vertices have no weight (first: {int(np.argmax(sums <= 0))})")
    return W / sums[:, None], order
