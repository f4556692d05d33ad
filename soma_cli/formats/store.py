"""zarr v3 stores: schemas per kind, validation on open, atomic and locked writing.

Every store is a zarr v3 group whose root attributes hold `soma_kind`, `soma_version`, `created_by`
(the command line), `inputs` (paths it was made from) and `soma_complete` (set last). A store is written
under a hidden partial name beside its final path (`.NAME.partial`) while an exclusive lock file
(`.NAME.lock`) is held, and renamed into place only when complete: a killed writer never leaves a store
that opens as complete, and two writers of the same output never mix (the second fails clearly).
`man soma-formats` is the authority on each kind's arrays; SCHEMAS below is its machine-readable form.

Integrity. Every array soma writes ends its chunk pipeline with zarr's crc32c codec (a CRC-32C of each encoded
chunk appended to it, checked by zarr as it decodes), and `commit` records, in the same root-attribute write
that sets `soma_complete`, `soma_integrity`: per array its chunk grid and which chunks exist (zarr leaves out
chunks that hold only the fill value, so "absent" is a legitimate state and cannot be told from "deleted"
without this record). Stores are read through `CheckedStore`, which turns a recorded chunk that is gone and a
metadata file that is not JSON into an InputError naming the store, the array and the chunk; zarr's codec
pipeline is replaced by `NamingPipeline`, which does the same for a chunk whose checksum fails (flipped bytes,
a truncated file) or that does not decode, whichever code path reads it. Stores written before this record
existed (no `soma_integrity` attribute) are read as before, a chunk that does not decode named all the same;
`verify_store` checks a whole store (`soma info --verify`).
"""

from __future__ import annotations

import asyncio
import base64
import errno
import fcntl
import json
import os
import shutil
import sys
import time
import uuid
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soma_cli import __version__
from soma_cli.errors import InputError

Dim = str | int


@dataclass(frozen=True)
class ArraySpec:
    dtype: str
    dims: tuple[Dim, ...]
    doc: str
    required: bool = True


@dataclass(frozen=True)
class StoreSchema:
    kind: str
    doc: str
    arrays: dict[str, ArraySpec]
    attrs: dict[str, str] = field(default_factory=dict)  # required attribute -> meaning


def _a(dtype, dims, doc, required=True):
    return ArraySpec(dtype, tuple(dims), doc, required)


# Dimension names: T frames, L landmarks (4 per marker), N vertices per layer, F faces, J joints,
# C cameras, D detections, M markers, Nm individual-muscle vertices, Fm their faces, K muscles.
TRUTH_PARTS = {
    "bellies": "muscle bellies", "sliding": "fat and skin sliding over the muscle layer",
    "correctives": "pose correctives of the flesh", "jiggle": "secondary motion (jiggle)",
}
"""The named parts of a synthetic subject's truth (synthetic.tissue.PARTS), stored as truth arrays part_NAME."""

SCHEMAS: dict[str, StoreSchema] = {
    "detections": StoreSchema(
        "detections",
        "2D marker detections (soma detect), columnar: storage grows with the number of detections. Rows are "
        "sorted by camera, frame, detected before gap-filled, id. Imported OpenPose keypoints (soma detect "
        "--openpose) use the same layout with 4 keypoints per row: keypoint k is landmark k.",
        {
            "camera": _a("int16", ["D"], "camera index into attrs.cameras (and into the embedded calibration)"),
            "frame": _a("int32", ["D"], "frame index, 0 = the first frame of every camera"),
            "marker": _a("int32", ["D"], "suit marker index (landmark = 4*marker + corner); -1 = id not on the "
                                         "suit (kept, never gap-filled); -2 = id printed more than once on the "
                                         "suit (triangulation picks the copy; never gap-filled)"),
            "marker_id": _a("int16", ["D"], "decoded dictionary id (OpenPose: the keypoint group, k // 4)"),
            "corners": _a("float32", ["D", 4, 2], "corner pixels (x, y), distorted image coordinates, pixel "
                                                  "centres at integers, OpenCV order (top-left, top-right, "
                                                  "bottom-right, bottom-left of the marker image); NaN = "
                                                  "landmark not seen (OpenPose rows)"),
            "quality": _a("float32", ["D", 4], "per-corner quality in [0, 1]: 1 / (1 + (e / 0.25 px)^2), e the "
                                               "RMS residual of the two edge-line fits meeting at the corner; 0 = "
                                               "sub-pixel refinement failed (OpenCV's contour corner); gap-filled "
                                               "rows interpolate it; OpenPose: the keypoint likelihood; NaN = unknown"),
            "filled": _a("bool", ["D"], "True where the detection was made by 2D gap filling"),
            "offsets": _a("int64", ["C", "T1"], "row offsets: detections of camera c, frame t are rows "
                                                "offsets[c,t]:offsets[c,t+1]"),
            "decoded": _a("bool", ["C", "T"], "True where the camera's frame was read; False: corrupt, "
                                              "unreadable or past the end of that camera's video", False),
        },
        {"cameras": "camera names, in index order", "image_sizes": "[[width, height], ...] per camera",
         "fps": "frame rate (Hz)", "n_frames": "number of frames T",
         "dictionary": "ArUco dictionary name (or custom dictionary file; \"openpose\" for imported keypoints)",
         "calibration": "the cameras JSON this store was detected against (embedded), cameras in store order",
         "n_markers": "markers M: the suit's, or (no suit) the dictionary's size; OpenPose: ceil(K / 4)",
         "n_landmarks": "landmarks L = 4 M (OpenPose: the number of keypoints K)"},
    ),
    "tracks": StoreSchema(
        "tracks",
        "Dense 3D landmark tracks in metres, world frame; NaN = not reconstructed.",
        {
            "points": _a("float32", ["T", "L", 3], "landmark positions (m)"),
            "reproj_error": _a("float32", ["T", "L"], "RMS reprojection error (px); NaN where missing"),
            "n_views": _a("int16", ["T", "L"], "cameras used"),
            "changed": _a("uint8", ["T", "L"], "bit mask of filter steps that changed the point (1 gap, 2 median, 4 consensus)", False),
        },
        {"fps": "frame rate (Hz)", "n_markers": "markers on the suit", "landmarks": "number of landmarks L"},
    ),
    "canonical": StoreSchema(
        "canonical",
        "The subject's canonical template (soma bind): layers, skinning, skeleton, bound markers and muscles. "
        "Landmark k = 4 m + c is corner c (OpenCV order) of suit marker m. Further attributes soma bind writes: "
        "n_markers (M), n_landmarks (L = 4 M), n_bound_markers, n_missing_markers, missing_markers "
        "([[id, instance], ...] not bound), n_landmarks_without_muscle (bound landmarks whose ray reaches no "
        "muscle), dictionary, marker_size_m, annotation (the annotation JSON used, or \"detected\" when the "
        "atlas was searched automatically), skeleton_units_m (metres per unit of the skeleton BVH).",
        {
            "skin": _a("float32", ["N", 3], "skin layer vertices in the bind pose (m)"),
            "muscle": _a("float32", ["N", 3], "muscle layer vertices (same topology)"),
            "bone": _a("float32", ["N", 3], "bone layer vertices (same topology)"),
            "faces": _a("int32", ["F", 3], "triangles shared by the three layers, counter-clockwise from outside"),
            "skin_weights": _a("float32", ["N", "J"], "LBS weights, rows sum to 1, columns in joint order"),
            "joint_parents": _a("int32", ["J"], "parent index, -1 for the root; parents before children"),
            "joint_offsets": _a("float32", ["J", 3], "rest offsets from the parent (m): the skeleton BVH's OFFSETs"),
            "bind_transforms": _a("float32", ["J", 4, 4], "world transforms of the joints in the bind pose: frame 0 "
                                                          "of the skeleton BVH (rest = bind pose)"),
            "p_bind": _a("float32", ["L", 3], "bound landmark positions on the skin, sum_i bary_i v_i (m); NaN = "
                                              "not bound (marker not annotated)"),
            "marker_face": _a("int32", ["L"], "skin face of each landmark; -1 = not bound"),
            "marker_bary": _a("float32", ["L", 3], "barycentric coordinates in that face; NaN = not bound"),
            "marker_weights": _a("float32", ["L", "J"], "landmark LBS weights: the same barycentric blend of the "
                                                        "skin weights; NaN = not bound"),
            "muscle_of": _a("int32", ["L"], "individual muscle under the landmark (first hit of the ray along the "
                                            "negative face normal, the bone layer a barrier); -1 = none"),
            "marker_normal": _a("float32", ["L", 3], "unit outward normal of the landmark's skin face; NaN = not "
                                                     "bound", False),
            "suit_markers": _a("int32", ["M", 2], "(id, instance) of each suit marker, in suit order", False),
            "atlas_corners": _a("float32", ["M", 4, 2], "the marker corners in the texture atlas (pixels x, y) the "
                                                        "binding used; NaN = marker missing", False),
            "marker_source": _a("uint8", ["M"], "0 missing, 1 detected in the atlas, 2 annotated by hand", False),
            "muscle_vertices": _a("float32", ["Nm", 3], "individual-muscle vertices, concatenated", False),
            "muscle_faces": _a("int32", ["Fm", 3], "their triangles (indices local to each muscle)", False),
            "muscle_vertex_offsets": _a("int64", ["K1"], "vertex range of muscle k: offsets[k]:offsets[k+1]", False),
            "muscle_face_offsets": _a("int64", ["K1"], "face range of muscle k", False),
            "muscle_bind_face": _a("int32", ["Nm"], "muscle-layer face each muscle vertex is bound to (closest "
                                                    "point)", False),
            "muscle_bind_bary": _a("float32", ["Nm", 3], "barycentric coordinates of the binding", False),
            "muscle_bind_offset": _a("float32", ["Nm", 3], "offset u - u_proj from the bound point (m), in the bind "
                                                           "pose", False),
        },
        {"joint_names": "joint names in BVH order", "muscle_names": "individual muscle names, in index order"},
    ),
    "residuals": StoreSchema(
        "residuals",
        "Canonical marker residuals of one shot (soma residuals; the paper's inverse-blended residuals, Eq. "
        "inverse residual). Frame i is frame track_frames[0] + i of the tracks store. Further attributes soma "
        "residuals writes: track_frames ([start, stop) in the tracks store), motion (the BVH path), motion_fps, "
        "motion_offset (the motion frame at track frame 0), resampled (the motion was resampled to the tracks' "
        "rate), bvh_units_m, n_landmarks, visible_fraction, median_delta_mm, canonical_digest (of the canonical "
        "template used: soma train refuses residuals of another template).",
        {
            "pose6d": _a("float32", ["T", "J", 6], "local joint rotations of the BVH, continuous 6D (first two "
                                                   "columns of R)"),
            "root_translation": _a("float32", ["T", 3], "root joint world position (m)"),
            "features": _a("float32", ["T", "P"], "pose features (R_rest^T R - I) of the non-root joints, row-major, "
                                                  "P = 9(J-1)"),
            "delta": _a("float32", ["T", "L", 3], "canonical residuals (sum_j w_j R_j)^-1 (p* - p(theta)) (m); NaN "
                                                  "where not visible"),
            "mask": _a("bool", ["T", "L"], "visible: observed (finite track), bound (finite p_bind) and an invertible "
                                           "blended rotation"),
            "transforms": _a("float32", ["T", "J", 4, 4], "joint world transforms relative to the bind pose, "
                                                          "G_j(theta_t) G_j(bind)^-1 (m): the [R_j t_j] of Eq. LBS",
                             False),
        },
        {"fps": "frame rate (Hz)", "shot": "shot name", "joint_names": "joint names"},
    ),
    "predictions": StoreSchema(
        "predictions",
        "Model outputs for a motion: canonical displacements and posed layers.",
        {
            "d_musc": _a("float32", ["T", "N", 3], "canonical muscle-layer displacement (m)"),
            "d_res": _a("float32", ["T", "N", 3], "canonical skin residual displacement (m)"),
            "skin": _a("float32", ["T", "N", 3], "posed skin vertices (m)"),
            "muscle": _a("float32", ["T", "N", 3], "posed muscle-layer vertices (m)"),
            "bone": _a("float32", ["T", "N", 3], "posed bone-layer vertices (m)"),
            "faces": _a("int32", ["F", 3], "triangles of the layers"),
            "muscles": _a("float32", ["T", "Nm", 3], "posed individual-muscle vertices (m)", False),
        },
        {"fps": "frame rate (Hz)"},
    ),
    "truth": StoreSchema(
        "truth",
        "Ground truth of a synthetic subject, all shots concatenated along time (shot s is frames "
        "shot_offsets[s]:shot_offsets[s+1]). Written by soma synth; read only by evaluation and tests.",
        {
            "shot_offsets": _a("int64", ["S1"], "frame range of each shot in the concatenated arrays"),
            "landmarks": _a("float32", ["T", "L", 3], "true world landmark positions (m)"),
            "residuals": _a("float32", ["T", "L", 3], "true canonical residuals of the landmarks (m), true pose"),
            "visible": _a("bool", ["T", "C", "L"], "landmark seen by the camera (in front, in the image, not occluded)"),
            "corners2d": _a("float32", ["T", "C", "L", 2], "true pixel positions (distorted); NaN where not visible", False),
            "marker_side_px": _a("float32", ["T", "C", "M"], "projected black side length of each marker (px); NaN where not visible", False),
            "marker_angle_deg": _a("float32", ["T", "C", "M"], "angle between the marker normal and the view ray (deg)", False),
            "pose6d": _a("float32", ["T", "J", 6], "true local joint rotations (6D)"),
            "root_translation": _a("float32", ["T", 3], "true root position (m)"),
            "d_musc": _a("float32", ["T", "N", 3], "true canonical muscle-layer displacement (m)"),
            "d_skin": _a("float32", ["T", "N", 3], "true canonical skin displacement (m)"),
            "d_muscles": _a("float32", ["T", "Nm", 3], "true canonical individual-muscle displacement (m)", False),
            **{f"part_{name}": _a("float32", ["T", "N", 3], f"the skin's share of the truth's part {name!r}, "
                                  f"{what} (m); the parts sum to d_skin (synthetic.tissue)", False)
               for name, what in TRUTH_PARTS.items()},
            "corner_face": _a("int32", ["L"], "skin face of each true corner"),
            "corner_bary": _a("float32", ["L", 3], "barycentric coordinates of each true corner"),
            "straddles_seam": _a("bool", ["M"], "the marker's printed square crosses a UV seam"),
            "corner_muscle": _a("int32", ["L"], "individual muscle under each true corner (index into attrs."
                                "muscle_names; -1 = none): the muscle whose top (its patch of muscle-layer "
                                "faces) holds the corner's skin face, the layers sharing one topology", False),
            "marker_muscle": _a("int32", ["M"], "individual muscle under each marker: the one under at least 3 "
                                "of its 4 corners (corner_muscle); -1 = none"),
            "load": _a("float32", ["S"], "per-shot load factor (light vs heavy round)"),
            "suit_covered": _a("bool", ["N"], "skin vertex under the suit (markers may lie there); False on the "
                               "bare skin (hands, feet, face): soma eval's regions", False),
        },
        {"shots": "shot names in order", "fps": "frame rate (Hz)", "cameras": "camera names",
         "muscle_names": "individual muscle names", "joint_names": "joint names"},
    ),
}


def _check_kind(kind: str) -> StoreSchema:
    if kind not in SCHEMAS:
        raise ValueError(f"unknown store kind {kind!r}")
    return SCHEMAS[kind]


# File-system refusals of a write (no space, quota, file too large, read-only, no permission): the user's to fix
_WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM)


def _sidecar(path: Path, suffix: str) -> Path:
    return path.parent / f".{path.name}.{suffix}"


def check_output_parent(path: str | Path) -> None:
    """InputError unless the folder that will hold output `path` exists and is a folder: the nearest existing
    ancestor is named, and a file in the way is called a file (not "does not exist")."""
    parent = Path(path).parent
    if parent.is_dir():
        return
    ancestor = parent
    while not os.path.lexists(ancestor) and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if os.path.lexists(ancestor) and not ancestor.is_dir():
        raise InputError(f"{path}: {ancestor} is a file, not a folder; choose an output inside a folder")
    raise InputError(f"{parent}: output folder does not exist; create it or choose another output")


def partial_path(path: str | Path) -> Path:
    """Where the store at `path` is written until it is complete."""
    return _sidecar(Path(path), "partial")


class Lock:
    """An exclusive, non-blocking lock on `.NAME.lock` beside a store (released on close or process death)."""

    def __init__(self, path: Path):
        self.path = _sidecar(path, "lock")
        self._fd = None

    def acquire(self) -> None:
        output = self.path.parent / self.path.name[1:-5]
        check_output_parent(output)
        while True:
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
            except OSError as error:
                if error.errno in _WRITE_ERRNOS:
                    raise InputError(f"{output}: cannot write in its folder {self.path.parent} "
                                     f"({error.strerror or error}); choose an output where this user may "
                                     "write") from None
                raise
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise InputError(f"{self.path.parent / self.path.name[1:-5]}: another soma process is writing "
                                 "this output now; wait for it or choose another --out") from None
            # A holder unlinks the file as it releases the lock: a lock won on the unlinked file guards nothing
            # (the next writer creates a new file and locks that one too). Only the file at the path counts.
            try:
                current = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                current = False
            if current:
                self._fd = fd
                return
            os.close(fd)

    def release(self) -> None:
        if self._fd is not None:
            try:
                self.path.unlink(missing_ok=True)
            finally:
                os.close(self._fd)
                self._fd = None


def _command_line() -> str:
    return " ".join(["soma", *sys.argv[1:]]) if sys.argv and sys.argv[0].endswith("soma") else " ".join(sys.argv)


class StoreWriter:
    """Writes one store atomically. Use as a context manager::

        with create_store(out, "tracks", force=force, inputs=[src]) as w:
            w.create_array("points", shape=(T, L, 3), chunks=(64, L, 3), fill_value=np.nan)
            ...
        # here the store exists at `out`, validated and complete

    On an exception (or Ctrl-C) the partial store is kept only when `resume=True` was asked for (so a
    rerun with --resume can continue it), else removed. The final path is never touched until success.
    """

    def __init__(self, path: Path, kind: str, *, force: bool, resume: bool, inputs, attrs: dict | None,
                 fingerprint: str | None):
        import zarr

        self.path = Path(path)
        self.kind = kind
        self.schema = _check_kind(kind)
        self.resume = resume
        self.partial = partial_path(self.path)
        self.lock = Lock(self.path)
        self.resumed = False
        if self.path.exists() and not force:
            raise InputError(f"{self.path}: output exists; pass --force to replace it, or choose another --out")
        check_output_parent(self.path)
        self.lock.acquire()
        try:
            if self.partial.exists():
                old = _read_root_attrs(self.partial)
                if resume and old.get("soma_kind") == kind and old.get("soma_fingerprint") == fingerprint:
                    self.resumed = True
                else:
                    shutil.rmtree(self.partial)
            if self.resumed:
                self.group = zarr.open_group(zarr.storage.LocalStore(self.partial), mode="r+")
            else:
                self.group = zarr.open_group(zarr.storage.LocalStore(self.partial), mode="w", zarr_format=3)
                self.group.attrs.update({
                    "soma_kind": kind,
                    "soma_version": __version__,
                    "created_by": _command_line(),
                    "inputs": [str(p) for p in (inputs or [])],
                    "soma_complete": False,
                    "soma_fingerprint": fingerprint,
                    **(attrs or {}),
                })
        except BaseException as error:
            if not self.resumed:  # a store begun here is not kept (a resumed one stays for the next --resume)
                _remove_tree(self.partial)
            self.lock.release()
            if isinstance(error, OSError) and error.errno in _WRITE_ERRNOS:
                raise self._write_error(error) from error
            raise

    # -- writing -----------------------------------------------------------------------------------
    @property
    def attrs(self):
        return self.group.attrs

    def create_array(self, name: str, shape, *, chunks=None, fill_value=None, dtype=None, data=None,
                     compressors="auto"):
        """Create (or, when resuming, reopen) array `name`, dtype from the schema unless given; `compressors`
        as zarr's create_array takes them ("auto": zarr's default)."""
        spec = self.schema.arrays.get(name)
        dtype = dtype or (spec.dtype if spec else None)
        if dtype is None:
            raise ValueError(f"array {name!r} is not in the {self.kind!r} schema: give a dtype")
        shape = tuple(int(s) for s in shape)
        if self.resumed and name in self.group:
            arr = self.group[name]
            if tuple(arr.shape) == shape:
                return arr
            del self.group[name]
        if fill_value is None:
            fill_value = np.nan if np.dtype(dtype).kind == "f" else 0
        arr = self.group.create_array(name, shape=shape, dtype=dtype,
                                      chunks=chunks if chunks is not None else "auto",
                                      fill_value=fill_value, compressors=_with_checksum(compressors, dtype),
                                      overwrite=True)
        if data is not None:
            arr[...] = data
        return arr

    def write(self, name: str, data, *, chunks=None, fill_value=None):
        """Create array `name` holding `data` (dtype cast to the schema's)."""
        spec = self.schema.arrays.get(name)
        data = np.asarray(data, dtype=spec.dtype if spec else None)
        return self.create_array(name, data.shape, chunks=chunks, fill_value=fill_value, dtype=str(data.dtype),
                                 data=data)

    # -- finishing ---------------------------------------------------------------------------------
    def task_log(self, n_tasks: int) -> "TaskLog":
        """The record of this run's finished tasks (TaskLog): when resuming, those of the run it continues."""
        return TaskLog(self, n_tasks)

    def commit(self) -> None:
        if TASK_LOG in self.group:  # the finished-task records are the run's, not the store's
            del self.group[TASK_LOG]
        validate(self.group, self.kind, self.partial, complete_check=False)
        # One write: a store is never complete without its record of what complete means
        self.group.attrs.update({"soma_integrity": integrity_record(self.group, self.partial),
                                 "soma_complete": True})
        if self.path.exists():
            aside = _sidecar(self.path, f"old-{uuid.uuid4().hex[:8]}")
            os.rename(self.path, aside)
            os.rename(self.partial, self.path)
            shutil.rmtree(aside, ignore_errors=True)
        else:
            os.rename(self.partial, self.path)

    def abort(self) -> None:
        if not self.resume:
            _remove_tree(self.partial)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None:
                try:
                    self.commit()
                except BaseException as error:
                    self.abort()
                    if isinstance(error, OSError) and error.errno in _WRITE_ERRNOS:
                        raise self._write_error(error) from error
                    raise
            else:
                self.abort()
                if isinstance(exc, OSError) and exc.errno in _WRITE_ERRNOS:
                    raise self._write_error(exc) from exc
        finally:
            self.lock.release()
        return False

    def _write_error(self, error: OSError) -> InputError:
        """The one-line error for a write that the file system refused (full disk, quota, read-only...)."""
        kept = self.resume and self.partial.exists()
        where = f"the unfinished store is kept as {self.partial} for --resume" if kept else \
            "nothing was left behind"
        what_to_do = "free space or choose another --out" if error.errno in (errno.ENOSPC, errno.EDQUOT) else \
            "choose an --out where this user may write"
        return InputError(f"{self.path}: cannot write the store: {error.strerror or error}; {where}; {what_to_do}")


def _remove_tree(path: Path, attempts: int = 20) -> None:
    """Remove a partial store for good. When one chunk write of an array assignment fails, zarr's other writes
    of the same assignment may still be landing (they run in zarr's I/O threads) and recreate folders right
    after a first removal; so remove, wait a moment, and remove again until nothing comes back."""
    for _ in range(attempts):
        shutil.rmtree(path, ignore_errors=True)
        time.sleep(0.01)
        if not os.path.lexists(path):
            return


def create_store(path, kind: str, *, force: bool = False, resume: bool = False, inputs=(), attrs=None,
                 fingerprint: str | None = None) -> StoreWriter:
    """Start writing a store of `kind` at `path` (see StoreWriter). `fingerprint` identifies the inputs and
    parameters: a partial store is resumed only when it was started with the same fingerprint."""
    return StoreWriter(Path(path), kind, force=force, resume=resume, inputs=inputs, attrs=attrs,
                       fingerprint=fingerprint)


TASK_LOG = "soma_tasks"  # the group of a partial store that records its finished tasks (removed at commit)


class TaskLog:
    """Which tasks of a resumable run have finished, and the small result (JSON) each gave, kept in the partial
    store: one array per task, written after the task's part of the store, so a task counts as finished only
    when its part is there. A record a kill cut short reads as not finished: that task runs again and
    writes the same values. The tasks must be the same list in every run that shares a fingerprint."""

    def __init__(self, writer: StoreWriter, n_tasks: int):
        self.group = writer.group.require_group(TASK_LOG)
        self.n_tasks = int(n_tasks)
        self.results: dict[int, object] = {}
        self.recorded = 0
        self.interrupt_after = int(os.environ.get(INTERRUPT_AFTER_ENV) or 0) or None
        if writer.resumed:
            for index in range(self.n_tasks):
                name = f"{index:06d}"
                if name not in self.group:
                    continue
                try:
                    self.results[index] = json.loads(self.group[name][...].tobytes().decode("utf-8"))
                except Exception:  # cut short by a kill: the task runs again
                    continue

    def pending(self) -> list[int]:
        """The indices of the tasks still to run, in order."""
        return [index for index in range(self.n_tasks) if index not in self.results]

    def finish(self, index: int, result=None) -> None:
        """Record task `index` as finished with `result` (JSON-serialisable), after its part is written."""
        data = np.frombuffer(json.dumps(result).encode("utf-8"), dtype=np.uint8)
        self.group.create_array(f"{index:06d}", shape=data.shape, dtype="uint8", chunks=(max(data.size, 1),),
                                overwrite=True)[...] = data
        self.results[index] = result
        self.recorded += 1
        if self.recorded == self.interrupt_after:
            raise KeyboardInterrupt


INTERRUPT_AFTER_ENV = "SOMA_TEST_INTERRUPT_AFTER_TASKS"
"""Tests of --resume set it to N: a run stops as Ctrl-C stops it once it has recorded N finished tasks (the
same place on every run, which a signal sent from outside cannot promise on a tiny input)."""


def resume_fingerprint(parameters: dict, stores=()) -> str:
    """A fingerprint (StoreWriter) of a run's `parameters` (JSON values) and its input files or `stores`: each
    is named by its path, the digest of its (root) metadata and its modification time, so that a rerun over a
    store written again since does not resume."""
    import hashlib

    identities = []
    for path in map(Path, stores):
        meta = path / "zarr.json" if path.is_dir() else path
        try:
            identity = [hashlib.sha256(meta.read_bytes()).hexdigest(), meta.stat().st_mtime_ns]
        except OSError:
            identity = None
        identities.append([str(path.resolve()), identity])
    text = json.dumps({"soma": __version__, "parameters": parameters, "stores": identities}, sort_keys=True,
                      default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _read_root_attrs(path: Path) -> dict:
    meta = path / "zarr.json"
    try:
        return json.loads(meta.read_text()).get("attributes", {}) or {}
    except (OSError, ValueError, AttributeError):
        return {}


# -- integrity: checksummed chunks and the record of which chunks a finished store has -----------------------

INTEGRITY_ATTR = "soma_integrity"
INTEGRITY_VERSION = 1
_ALL_PRESENT = "all"


def _with_checksum(compressors, dtype):
    """The bytes-to-bytes codecs `compressors` (as zarr's create_array takes them) with zarr's crc32c codec
    last, so the checksum covers the bytes on disk."""
    from zarr.codecs import Crc32cCodec
    from zarr.core.array import default_compressors_v3

    if isinstance(compressors, str) and compressors == "auto":
        chosen = list(default_compressors_v3(np.dtype(dtype)))
    elif compressors is None:
        chosen = []
    elif isinstance(compressors, (list, tuple)):
        chosen = list(compressors)
    else:
        chosen = [compressors]
    if not any(isinstance(codec, Crc32cCodec) for codec in chosen):
        chosen.append(Crc32cCodec())
    return tuple(chosen)


def _has_checksum(arr) -> bool:
    from zarr.codecs import Crc32cCodec

    codecs = getattr(arr.metadata, "codecs", ())
    return bool(codecs) and isinstance(codecs[-1], Crc32cCodec)


def _arrays_below(group, prefix: str = ""):
    """(path inside the store, array) of every array of `group` and its subgroups."""
    for name, member in sorted(group.members(), key=lambda kv: kv[0]):
        path = f"{prefix}{name}"
        if hasattr(member, "members"):
            yield from _arrays_below(member, path + "/")
        else:
            yield path, member


def _chunk_key(path: str, coords) -> str:
    return f"{path}/c" + "".join(f"/{int(c)}" for c in coords)


def integrity_record(group, root: Path) -> dict:
    """What a reader needs to know the store at `root` is whole: per array its chunk grid, whether its chunks
    carry a crc32c, and which chunks exist ("all", or a zlib-compressed bit per chunk in C order, base64)."""
    arrays = {}
    for path, arr in _arrays_below(group):
        grid = tuple(int(n) for n in arr.cdata_shape)
        present = np.fromiter((os.path.isfile(root / _chunk_key(path, coords)) for coords in np.ndindex(*grid)),
                              dtype=bool, count=int(np.prod(grid, dtype=np.int64)))
        arrays[path] = {
            "grid": list(grid),
            "crc32c": _has_checksum(arr),
            "n_chunks": int(present.sum()),
            "present": _ALL_PRESENT if present.all() else
            base64.b64encode(zlib.compress(np.packbits(present).tobytes())).decode("ascii"),
        }
    return {"version": INTEGRITY_VERSION, "arrays": arrays}


@dataclass
class _ArrayRecord:
    grid: tuple[int, ...]
    crc32c: bool
    present: np.ndarray | None  # None: every chunk of the grid

    def expects(self, coords: tuple[int, ...]) -> bool:
        if len(coords) != len(self.grid) or any(not 0 <= c < n for c, n in zip(coords, self.grid)):
            return False
        if self.present is None:
            return True
        return bool(self.present[np.ravel_multi_index(coords, self.grid)]) if self.grid else bool(self.present[0])

    def keys(self, path: str):
        for coords in np.ndindex(*self.grid):
            if self.expects(coords):
                yield coords, _chunk_key(path, coords)


def _parse_record(record, store_path: Path) -> dict[str, _ArrayRecord]:
    damaged = InputError(f"{store_path}/zarr.json: its {INTEGRITY_ATTR} attribute is damaged; the store cannot be "
                         "checked: rerun the command that made it")
    if not isinstance(record, dict) or not isinstance(record.get("arrays"), dict):
        raise damaged
    if record.get("version") != INTEGRITY_VERSION:
        raise InputError(f"{store_path}: integrity record version {record.get('version')!r}, this soma reads "
                         f"{INTEGRITY_VERSION}; use the soma that wrote the store or rerun its command")
    arrays = {}
    try:
        for path, entry in record["arrays"].items():
            grid = tuple(int(n) for n in entry["grid"])
            count = int(np.prod(grid, dtype=np.int64))
            if entry["present"] == _ALL_PRESENT:
                present = None
            else:
                bits = np.frombuffer(zlib.decompress(base64.b64decode(entry["present"])), dtype=np.uint8)
                present = np.unpackbits(bits)[:count].astype(bool)
                if present.size != count:
                    raise ValueError("bitmap too short")
            arrays[str(path)] = _ArrayRecord(grid, bool(entry["crc32c"]), present)
    except (KeyError, TypeError, ValueError, zlib.error, base64.binascii.Error):
        raise damaged from None
    return arrays


def _split_chunk_key(key: str) -> tuple[str, tuple[int, ...]] | None:
    """'points/c/1/0/0' -> ('points', (1, 0, 0)); None for a key that is not a chunk's."""
    if key.endswith("/c"):
        return key[:-2], ()
    head, sep, tail = key.rpartition("/c/")
    if not sep:
        return None
    try:
        return head, tuple(int(part) for part in tail.split("/"))
    except ValueError:
        return None


def _rerun_hint() -> str:
    return "the store is damaged: rerun the command that made it"


def check_chunk_bytes(store_path: Path, key: str, data: bytes | memoryview | np.ndarray) -> None:
    """InputError unless the chunk `key` (its bytes as stored) ends with the CRC-32C of the rest."""
    import google_crc32c

    view = data.reshape(-1).view(np.uint8) if isinstance(data, np.ndarray) else np.frombuffer(data, np.uint8)
    if len(view) < 4 or google_crc32c.value(view[:-4]) != int(view[-4:].view("<u4")[0]):
        array = (_split_chunk_key(key) or (key, ()))[0]
        if len(view) < 4:
            raise InputError(f"{store_path}: array {array}: chunk {key} is truncated ({len(view)} bytes); "
                             f"{_rerun_hint()}")
        raise InputError(f"{store_path}: array {array}: chunk {key} fails its checksum (damaged or truncated); "
                         f"{_rerun_hint()}")


def _check_metadata_bytes(store_path: Path, key: str, data) -> None:
    try:
        json.loads(bytes(data))
    except (ValueError, RecursionError) as error:
        where = f"{store_path}/{key}"
        raise InputError(f"{where}: not valid JSON ({' '.join(str(error).split())[:80]}); "
                         f"{_rerun_hint()}") from None


def _checked_store_class():
    """CheckedStore, defined on first use so that importing this module does not import zarr."""
    global _CheckedStore
    if _CheckedStore is not None:
        return _CheckedStore
    from zarr.storage import LocalStore
    from zarr.storage._local import _get

    class CheckedStore(LocalStore):
        """A read-only LocalStore that verifies what it reads against the store's integrity record: a recorded
        chunk that is gone, and metadata that is not JSON, raise InputError naming it (zarr itself would
        return the fill value for a missing chunk, silently). A chunk that fails its checksum or does not
        decode is named by NamingPipeline."""

        def __init__(self, root, records: dict[str, _ArrayRecord] | None):
            super().__init__(root, read_only=True)
            self.records = records or {}
            self.store_path = Path(root)

        def _read(self, key: str, prototype, byte_range):
            try:
                buffer = _get(self.root / key, prototype, byte_range)
            except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
                buffer = None
            if key.endswith("zarr.json"):
                if buffer is not None:
                    _check_metadata_bytes(self.store_path, key, buffer.as_numpy_array())
                return buffer
            parsed = _split_chunk_key(key) if self.records else None
            record = self.records.get(parsed[0]) if parsed else None
            if record is None:
                return buffer
            if buffer is None and record.expects(parsed[1]):
                raise InputError(f"{self.store_path}: array {parsed[0]}: chunk {key} is missing; {_rerun_hint()}")
            # The checksum itself is zarr's crc32c codec's to check, once, as it decodes; NamingPipeline turns
            # its failure into the line naming this chunk.
            return buffer

        async def get(self, key, prototype=None, byte_range=None):
            from zarr.core.buffer import default_buffer_prototype

            if not self._is_open:
                await self._open()
            # in a thread, as LocalStore reads
            return await asyncio.to_thread(self._read, key, prototype or default_buffer_prototype(), byte_range)

    _install_naming_pipeline(CheckedStore)
    _CheckedStore = CheckedStore
    return CheckedStore


def _install_naming_pipeline(checked_store_class) -> None:
    """Make zarr decode chunks with a pipeline that names the chunk a decode error comes from, when the chunk
    was read through a CheckedStore: a chunk that fails its checksum, or one of an array without a checksum
    (a store of an older soma) that is truncated, would otherwise end in zarr's bare ValueError or "Zstd
    decompression error". zarr's own pipeline does the work; only its error path is added. And check crc32c
    without a task per chunk. Per process: zarr picks both classes from its config."""
    import zarr
    from zarr.codecs import Crc32cCodec
    from zarr.core.codec_pipeline import BatchedCodecPipeline
    from zarr.registry import register_codec, register_pipeline

    class NamingPipeline(BatchedCodecPipeline):
        async def read_batch(self, batch_info, out, drop_axes=()):
            batch_info = list(batch_info)
            try:
                await super().read_batch(batch_info, out, drop_axes)
            except InputError:
                raise
            except Exception as error:  # noqa: BLE001 - re-raised unless a chunk of a checked store is at fault
                codecs = self.bytes_bytes_codecs
                checksummed = bool(codecs) and isinstance(codecs[-1], Crc32cCodec)
                for byte_getter, spec, *_ in batch_info:
                    store = getattr(byte_getter, "store", None)
                    if not isinstance(store, checked_store_class):
                        continue
                    data = await byte_getter.get(spec.prototype)
                    if data is None:
                        continue
                    key = str(byte_getter.path)
                    if checksummed:  # "fails its checksum" says more than the codec's bytes-by-bytes message
                        check_chunk_bytes(store.store_path, key, data.as_numpy_array())
                    try:
                        await self.decode_batch([(data, spec)])
                    except Exception as reason:  # noqa: BLE001 - this chunk does not decode: that is the finding
                        array = (_split_chunk_key(key) or (key, ()))[0]
                        said = " ".join(str(reason).split())[:80] or type(reason).__name__
                        raise InputError(f"{store.store_path}: array {array}: chunk {key} does not decode "
                                         f"({said}); {_rerun_hint()}") from None
                raise error

    class InlineCrc32cCodec(Crc32cCodec):
        """zarr's crc32c codec (the same bytes, the same check) with its batch calls done inline: zarr runs
        each codec on each chunk as an asyncio task of its own, which for a checksum of microseconds costs more
        than the checksum (2% of reading a tracks store, benchmarks/verify_cost.py)."""

        async def decode(self, chunks_and_specs):
            return [None if data is None else self._decode_sync(data, spec) for data, spec in chunks_and_specs]

        async def encode(self, chunks_and_specs):
            return [None if data is None else self._encode_sync(data, spec) for data, spec in chunks_and_specs]

    for cls in (NamingPipeline, InlineCrc32cCodec):
        cls.__module__, cls.__qualname__ = __name__, cls.__name__
    register_pipeline(NamingPipeline)
    register_codec("crc32c", InlineCrc32cCodec)
    zarr.config.set({"codec_pipeline.path": f"{__name__}.NamingPipeline",
                     "codecs.crc32c": f"{__name__}.InlineCrc32cCodec"})


_CheckedStore = None


@dataclass
class Store:
    path: Path
    kind: str
    group: object
    records: dict | None = None  # the integrity record, parsed; None: a store written before soma kept one

    @property
    def attrs(self) -> dict:
        return dict(self.group.attrs)

    def __getitem__(self, name):
        return self.group[name]

    def __contains__(self, name) -> bool:
        return name in self.group

    def read(self, name: str) -> np.ndarray:
        return self.group[name][...]


def open_store(path, kind: str | tuple[str, ...] | None = None) -> Store:
    """Open and validate a complete store; `kind` restricts what is accepted. Raises InputError."""
    import zarr

    path = Path(path)
    if not path.exists():
        hint = " (an unfinished write of it exists: rerun that command, with --resume where it has one)" \
            if partial_path(path).exists() else ""
        raise InputError(f"{path}: no such store{hint}")
    if not (path / "zarr.json").is_file():
        raise InputError(f"{path}: not a zarr v3 store (no zarr.json)")
    try:
        _check_metadata_bytes(path, "zarr.json", (path / "zarr.json").read_bytes())
    except OSError as error:
        raise InputError(f"{path / 'zarr.json'}: cannot read: {error.strerror or error}") from None
    attrs = _read_root_attrs(path)
    found = attrs.get("soma_kind")
    if not isinstance(found, str):
        raise InputError(f"{path}: not a soma store (no soma_kind attribute)")
    kinds = (kind,) if isinstance(kind, str) else kind
    if kinds and found not in kinds:
        raise InputError(f"{path} is a {found!r} store, expected {' or '.join(repr(k) for k in kinds)}")
    if attrs.get("soma_complete") is not True:
        raise InputError(f"{path}: store is incomplete (its writer did not finish); rerun the command that makes it")
    records = _parse_record(attrs[INTEGRITY_ATTR], path) if INTEGRITY_ATTR in attrs else None
    try:
        group = zarr.open_group(_checked_store_class()(path, records), mode="r")
    except InputError:
        raise
    except Exception as err:
        raise InputError(f"{path}: cannot open as zarr: {err}") from None
    for name in records or ():
        if not (path / name / "zarr.json").is_file():
            raise InputError(f"{path}: array {name} is gone (no {name}/zarr.json); {_rerun_hint()}")
    if found in SCHEMAS:
        validate(group, found, path)
    return Store(path, found, group, records)


def missing_chunks(store: Store) -> list[str]:
    """Chunk keys the store's integrity record holds that are not on disk (a stat each, nothing read)."""
    return [key for name, record in (store.records or {}).items() for _coords, key in record.keys(name)
            if not os.path.isfile(store.path / key)]


def verify_store(path) -> dict:
    """Read every chunk of every array of the store at `path` and check it: present where the integrity record
    says it must be, its CRC-32C when it has one, and (arrays without a checksum: stores written before soma
    recorded integrity) that it decodes. InputError naming the first damaged chunk; else a summary."""
    store = open_store(path)
    store_path = Path(path)
    checked = checksummed = decoded = size = 0
    for name, arr in _arrays_below(store.group):
        record = (store.records or {}).get(name)
        if record is not None and record.crc32c:
            for _coords, key in record.keys(name):
                try:
                    data = (store_path / key).read_bytes()
                except FileNotFoundError:
                    raise InputError(f"{store_path}: array {name}: chunk {key} is missing; {_rerun_hint()}") \
                        from None
                except OSError as error:
                    raise InputError(f"{store_path / key}: cannot read: {error.strerror or error}") from None
                check_chunk_bytes(store_path, key, data)
                checked += 1
                checksummed += 1
                size += len(data)
            continue
        for coords in np.ndindex(*(int(n) for n in arr.cdata_shape)):
            key = _chunk_key(name, coords)
            if record is not None and record.expects(coords) and not os.path.isfile(store_path / key):
                raise InputError(f"{store_path}: array {name}: chunk {key} is missing; {_rerun_hint()}")
            if not os.path.isfile(store_path / key):
                continue
            try:
                arr.get_block_selection(coords)
            except InputError:
                raise
            except Exception as error:  # noqa: BLE001 - whatever the codec says, the chunk does not decode
                reason = " ".join(str(error).split())[:80] or type(error).__name__
                raise InputError(f"{store_path}: array {name}: chunk {key} does not decode ({reason}); "
                                 f"{_rerun_hint()}") from None
            checked += 1
            decoded += 1
            size += os.path.getsize(store_path / key)
    return {"path": str(store_path), "kind": store.kind, "integrity_record": store.records is not None,
            "chunks": checked, "checksummed_chunks": checksummed, "decoded_chunks": decoded, "bytes": size}


def validate(group, kind: str, path: Path, *, complete_check: bool = True) -> None:
    """Check required arrays, dtypes, shapes (dimension names must agree across arrays) and attributes."""
    schema = _check_kind(kind)
    bound: dict[str, int] = {}
    for name, spec in schema.arrays.items():
        if name not in group:
            if spec.required:
                raise InputError(f"{path}: {kind} store lacks array {name!r}")
            continue
        arr = group[name]
        if np.dtype(arr.dtype) != np.dtype(spec.dtype):
            raise InputError(f"{path}: array {name} has dtype {arr.dtype}, expected {spec.dtype}")
        shape = tuple(arr.shape)
        expected = "(" + ", ".join(str(d) for d in spec.dims) + ")"
        if len(shape) != len(spec.dims):
            raise InputError(f"{path}: array {name} has shape {shape}, expected {expected}")
        for size, dim in zip(shape, spec.dims):
            if isinstance(dim, int):
                if size != dim:
                    raise InputError(f"{path}: array {name} has shape {shape}, expected {expected}")
            elif dim in bound and bound[dim] != size:
                raise InputError(f"{path}: array {name} has shape {shape}, expected {expected} with "
                                 f"{dim}={bound[dim]} as in the other arrays")
            else:
                bound[dim] = size
    attrs = group.attrs
    for key in schema.attrs:
        if key not in attrs:
            raise InputError(f"{path}: {kind} store lacks attribute {key!r}")


def size_on_disk(path: Path) -> int:
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            try:
                total += os.path.getsize(os.path.join(root, f))
            except OSError:
                pass
    return total
