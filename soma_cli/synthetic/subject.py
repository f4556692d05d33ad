"""Build a complete synthetic subject: body and layers, suit, studio, motions, true soft tissue, videos, truth.

This module chains the pure parts of soma_cli.synthetic (body, layers, muscles, suit, motions, tissue, studio,
render) and writes the subject folder described in soma-formats(5) ("Subject folder"). Steps, in the order of
`build_subject`:

1. Body (synthetic.body.load_body, decimated to the preset's vertex count), muscle and bone layers
   (synthetic.layers.make_layers), individual muscles (synthetic.muscles.make_muscles).
2. Suit: an xatlas atlas of the bind skin, markers placed away from the hands, feet and head (those
   vertices whose skin weight on the hand, foot and head joints exceeds 0.5 carry none), drawn in 3D tangent
   space; the true corners kept as (face, barycentrics). With Preset.hood the back of the head carries
   markers too (synthetic.suit.suit_coverage).
3. Studio: the preset's camera rig framed on the bind body (synthetic.studio.studio_preset).
4. Motions: the preset's shots of the protocol (synthetic.motions.PROTOCOL); each shot's true motion and the
   mocap-corrupted one that becomes its motion.bvh.
5. True soft tissue per frame (synthetic.tissue), from the true motion and the shot's load.
6. Posing: the deformed canonical skin is posed by LBS with the true motion; true landmarks are the corners'
   (face, barycentrics) on the posed skin, so they follow the tissue exactly.
7. Visibility: a landmark is visible in a camera when it projects inside the image, lies in front of it
   and the ray from the camera centre reaches it before any other part of the posed skin (open3d ray casts,
   1 mm tolerance).
8. Rendering (unless --no-render): every (shot, camera) in a spawn-context process pool: textured, shaded
   render of the posed skin, blur and sensor noise (render.raster.degrade), one video per camera. With
   --no-render each shot gets a detections store made from the truth instead (synthetic.detection_model),
   shots/NAME/detections.zarr, which soma triangulate reads like the output of soma detect.
9. Truth store and subject.json.

With `minutes` (soma synth --minutes) steps 4-9 make one recording-sized shot instead (`write_recording`):
the protocol performed over and over (synthetic.motions.recording_plan), processed in time chunks of
`recording_chunk_frames` frames (`pose_truth` on each chunk, then the chunk's slices of the truth store and
its detections), so memory does not grow with the recording's length.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from soma_cli.errors import InputError
from soma_cli.runtime import log
from soma_cli.synthetic.views import BACK_FACING_COSINE, VISIBILITY_TOLERANCE_M


@dataclass(frozen=True)
class Preset:
    """What a preset builds. shots: names from synthetic.motions.PROTOCOL; duration_s per shot."""

    name: str
    n_vertices: int | None
    n_markers: int
    marker_side_m: float
    atlas_resolution: int
    studio: str
    width: int
    height: int
    shots: tuple[str, ...]
    duration_s: float
    render: bool = True
    video_ext: str = ".avi"
    blur_sigma_px: float = 0.6
    noise_sigma: float = 2.0
    hood: bool = False
    """The suit covers the back of the head (synthetic.suit.suit_coverage), as the paper's does."""
    chunked: bool = False
    """Shots made in bounded memory by synthetic.chunked (large rigs; no per-camera 2D arrays in the truth)."""


def _all_shots() -> tuple[str, ...]:
    from soma_cli.synthetic.motions import PROTOCOL

    return tuple(s.name for s in PROTOCOL)


def presets() -> dict[str, Preset]:
    """The named presets (documented in soma-synth(1))."""
    # demo: the whole protocol, each exercise performed twice (round 1 trains, round 2 tests); the main job
    # (examples/pipeline.sh) films two of its exercises with --shots
    return {
        "tiny": Preset("tiny", 2500, 120, 0.03, 2048, "tiny", 1280, 720,
                       ("bicep_curls_1", "bicep_curls_2"), 5.0),
        "demo": Preset("demo", 6000, 110, 0.035, 4096, "demo", 1280, 720, _all_shots(), 6.5),
        # paper: the paper's capture (benchmarks/results/synth_paper.md says why each number): 2,310 markers
        # of 8.5 mm over the suit, hood included, 120 cameras of 5 MP, the whole protocol; "studio" is its
        # former name, kept as an alias
        "paper": (paper := Preset("paper", 6000, 2310, 0.0085, 8192, "paper", 2448, 2048, _all_shots(), 6.5,
                                  render=False, hood=True, chunked=True)),
        "studio": paper,
    }


MIN_SUBJECT_VERTICES = 2200
"""The fewest body vertices `soma synth --vertices` accepts: below it (measured: 2,000) a muscle's region
rule (synthetic.muscles) selects too few vertices of the decimated body."""

HOOD_JOINTS = ("Head", "Neck1")
"""Of the excluded joints, those whose skin the suit's hood covers at the back of the head (Preset.hood)."""

EXCLUDED_JOINTS = ("Head", "Neck1", "LeftHand", "LeftFingerBase", "LeftHandIndex1", "LThumb", "RightHand",
                   "RightFingerBase", "RightHandIndex1", "RThumb", "LeftFoot", "LeftToeBase", "RightFoot",
                   "RightToeBase")
"""No marker may touch skin driven mostly (weight > 0.5) by these joints: a flat square cannot lie there."""

LOAD_FACTORS = {"bodyweight": 0.6, "light": 0.8, "heavy": 1.2}
"""Tissue load factor of each load name of the protocol (1 = the tissue model's calibration)."""

RECORDING_SHOT = "recording"
"""Name of the one shot of `soma synth --minutes`."""

RECORDING_FLESH = False
"""Whether a --minutes recording's truth has synthetic.tissue's step 4, the dual-quaternion flesh correctives. Off:
they cost ~30 ms a frame on the demo body (two dual-quaternion skinnings and their inversion; measured:
2 ms a frame without them), twice the rest of a recording's frame, and a scale fixture needs the data's
size, not that part of its shape. The bulging muscles and squeezed fat (steps 2-3) are there."""

CHUNK_BUDGET = 8_000_000
"""Frames x cameras x landmarks per time chunk of a recording: ~64 frames for the tiny and demo presets,
4 for the studio's 120 cameras x 9,240 landmarks (its per-chunk 2D corners are then ~70 MB of float64)."""


@dataclass
class Subject:
    """Everything `build_subject` made, in memory (also written to the folder)."""

    body: object
    layers: object
    muscles: list
    atlas: object
    layout: object
    atlas_image: np.ndarray
    straddles: np.ndarray
    corner_face: np.ndarray
    corner_bary: np.ndarray
    rig: object
    shots: list = field(default_factory=list)


def landmark_points(vertices: np.ndarray, faces: np.ndarray, corner_face: np.ndarray, corner_bary: np.ndarray):
    """True landmark positions on a mesh: vertices (..., N, 3), corner_face (M, 4), corner_bary (M, 4, 3)
    -> (..., 4M, 3) in landmark order k = 4 m + c."""
    face = corner_face.reshape(-1)
    bary = corner_bary.reshape(-1, 3)
    tri = vertices[..., faces[face], :]                     # (..., L, 3, 3)
    return np.einsum("...lkd,lk->...ld", tri, bary)


def landmark_visibility(posed_skin: np.ndarray, faces: np.ndarray, points: np.ndarray, rig,
                        point_faces: np.ndarray | None = None) -> np.ndarray:
    """(N,3) posed skin, (L,3) landmarks on it, a CameraRig -> (C, L) bool visible (module docstring, step 7).

    point_faces: (L,) the skin face each landmark lies on; then only landmarks inside the image and not
    turned away from the camera (BACK_FACING_COSINE) are ray cast, which gives the same answer for a closed
    skin at a fraction of the rays (a zoomed studio camera sees a small part of the body)."""
    from soma_cli.capture.camera_model import camera_centres, project
    from soma_cli.runtime.imports import import_open3d

    centres = camera_centres(rig.R, rig.t)                   # (C, 3)
    C, L = len(centres), len(points)
    pixels = project(points, rig.K, rig.dist, rig.R, rig.t)  # (C, L, 2), NaN behind
    sizes = rig.sizes[:, None, :]
    inside = np.isfinite(pixels).all(-1) & (pixels >= -0.5).all(-1) & (pixels <= sizes - 0.5).all(-1)
    inside &= np.isfinite(points).all(-1)[None, :]
    direction = points[None, :, :] - centres[:, None, :]
    distance = np.linalg.norm(direction, axis=-1)
    candidate = inside
    if point_faces is not None:
        tri = posed_skin[faces[point_faces]]                 # (L, 3, 3)
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
        facing = -np.einsum("cld,ld->cl", direction, normal) / np.maximum(distance, 1e-12)
        candidate = inside & (facing > BACK_FACING_COSINE)
    cast = np.nonzero(candidate)
    visible = np.zeros((C, L), dtype=bool)
    if len(cast[0]) == 0:
        return visible
    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(posed_skin.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    d = distance[cast]
    rays = np.concatenate([centres[cast[0]], direction[cast] / d[:, None]], axis=-1)
    hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    visible[cast] = hit >= d - VISIBILITY_TOLERANCE_M
    return visible


def marker_view_geometry(landmarks: np.ndarray, rig) -> tuple[np.ndarray, np.ndarray]:
    """Projected black side (px) and view angle (deg) of every marker: landmarks (T, 4M, 3) -> (T, C, M) x2.

    The side is the mean of the four projected edge lengths; the angle is between the marker's normal (from
    its corners: (c2 - c0) x (c1 - c3) points out of the skin for OpenCV corner order seen from outside) and
    the ray to the camera."""
    from soma_cli.capture.camera_model import camera_centres, project

    T = landmarks.shape[0]
    corners = landmarks.reshape(T, -1, 4, 3)
    M = corners.shape[1]
    pixels = project(landmarks.reshape(-1, 3), rig.K, rig.dist, rig.R, rig.t).reshape(len(rig), T, M, 4, 2)
    edges = np.linalg.norm(pixels - np.roll(pixels, -1, axis=3), axis=-1).mean(-1)  # (C, T, M)
    normal = np.cross(corners[:, :, 2] - corners[:, :, 0], corners[:, :, 1] - corners[:, :, 3])
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    centre = corners.mean(axis=2)                                             # (T, M, 3)
    to_camera = camera_centres(rig.R, rig.t)[:, None, None, :] - centre[None]  # (C, T, M, 3)
    to_camera /= np.linalg.norm(to_camera, axis=-1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(np.einsum("tmd,ctmd->ctm", normal, to_camera), -1, 1)))
    return edges.transpose(1, 0, 2).astype(np.float32), angle.transpose(1, 0, 2).astype(np.float32)


def _plain_tree(value, arrays: dict, path: str):
    """A shot's truth as JSON-able structure with its arrays set aside (no pickle: nothing a file could make
    run): arrays, dicts, tuples, lists, scalars and soma_cli dataclasses."""
    import dataclasses

    if isinstance(value, np.ndarray):
        arrays[path] = value
        return {"array": path}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        kind = type(value)
        return {"dataclass": f"{kind.__module__}:{kind.__qualname__}",
                "fields": {f.name: _plain_tree(getattr(value, f.name), arrays, f"{path}.{f.name}")
                           for f in dataclasses.fields(value)}}
    if isinstance(value, dict):
        return {"dict": [[key, _plain_tree(item, arrays, f"{path}.{key}")] for key, item in value.items()]}
    if isinstance(value, (tuple, list)):
        return {"tuple" if isinstance(value, tuple) else "list":
                [_plain_tree(item, arrays, f"{path}.{i}") for i, item in enumerate(value)]}
    if isinstance(value, np.generic):
        return {"scalar": value.item()}
    if value is None or isinstance(value, (bool, int, float, str)):
        return {"scalar": value}
    raise TypeError(f"cannot keep a {type(value).__name__} for --resume")


def _from_plain_tree(node, arrays):
    import dataclasses
    import importlib

    if "array" in node:
        return arrays[node["array"]]
    if "dataclass" in node:
        module, _, name = node["dataclass"].partition(":")
        if not module.startswith("soma_cli."):
            raise ValueError(f"not a soma dataclass: {node['dataclass']}")
        kind = getattr(importlib.import_module(module), name)
        if not dataclasses.is_dataclass(kind):
            raise ValueError(f"not a dataclass: {node['dataclass']}")
        return kind(**{key: _from_plain_tree(item, arrays) for key, item in node["fields"].items()})
    if "dict" in node:
        return {key: _from_plain_tree(item, arrays) for key, item in node["dict"]}
    if "tuple" in node:
        return tuple(_from_plain_tree(item, arrays) for item in node["tuple"])
    if "list" in node:
        return [_from_plain_tree(item, arrays) for item in node["list"]]
    return node["scalar"]


def _write_plain(path: Path, value) -> None:
    """`value` (`_plain_tree`) into one .npz: its arrays and, as a JSON string, its structure."""
    import json

    arrays: dict = {}
    tree = _plain_tree(value, arrays, "v")
    names = {key: f"a{i}" for i, key in enumerate(arrays)}
    with open(path, "wb") as file:
        np.savez(file, __tree__=np.array(json.dumps({"tree": tree, "names": names})),
                 **{names[key]: array for key, array in arrays.items()})


def _read_plain(path: Path):
    import json

    with np.load(path) as data:  # numpy refuses pickled objects by default
        header = json.loads(str(data["__tree__"]))
        arrays = {key: data[name] for key, name in header["names"].items()}
    return _from_plain_tree(header["tree"], arrays)


def _shot_truth(task):
    """Worker: one shot's true motion, its mocap version and `pose_truth` (module docstring, steps 4-7) ->
    (ExerciseMotion, (seen rotations, seen root), pose_truth's dict). The posed skin, landmarks, residuals and
    displacements come in float32, as the renderer and the truth store take them: half the memory while every
    shot's truth waits to be written."""
    from dataclasses import replace

    from soma_cli.synthetic.motions import FPS, make_motion, mocap_pose_error

    (exercise, load, duration_s, shot_seed, body, tissue, faces, corner_face, corner_bary, rig) = task
    true = make_motion(exercise, body, duration_s=duration_s, fps=FPS, seed=shot_seed)
    seen = mocap_pose_error(true.local_rotations, true.root_translation, seed=shot_seed)
    chunk = pose_truth(body, tissue, faces, corner_face, corner_bary, rig, true.local_rotations,
                       true.root_translation, load)
    for key in ("posed", "landmarks", "residuals"):
        chunk[key] = chunk[key].astype(np.float32)
    truth = chunk["tissue"]
    chunk["tissue"] = replace(truth, d_musc=truth.d_musc.astype(np.float32), d_skin=truth.d_skin.astype(np.float32),
                              d_muscles=truth.d_muscles.astype(np.float32),
                              parts={k: v.astype(np.float32) for k, v in truth.parts.items()})
    return true, seen, chunk


def _render_shot_camera(task) -> tuple[str, int]:
    """Worker: render every frame of one shot from one camera and write the video (module docstring, step 8)."""
    import cv2

    from soma_cli.formats.video import write_video
    from soma_cli.render.raster import atlas_pyramid, degrade, render_textured

    cv2.setNumThreads(1)
    (path, posed, faces, corner_uv, atlas_image, camera, fps, blur, noise, seed) = task
    pyramid = atlas_pyramid(atlas_image)

    def frames():
        for t in range(len(posed)):
            # the skin is closed and every camera is outside it: back faces are never the nearest surface
            image = render_textured(posed[t], faces, corner_uv, pyramid, camera, cull_back_faces=True)
            yield degrade(image, blur_sigma_px=blur, noise_sigma=noise, seed=seed + t)

    n = write_video(path, frames(), fps)
    return str(path), n


def _render_frames(task) -> np.ndarray:
    """Worker: render frames start.. of one shot from one camera (`posed` holds just those frames) -> (T, H, W, 3)
    uint8, the frames `_render_shot_camera` writes at those places (the same noise seeds)."""
    import cv2

    from soma_cli.render.raster import atlas_pyramid, degrade, render_textured

    cv2.setNumThreads(1)
    (posed, faces, corner_uv, atlas_image, camera, blur, noise, seed, start) = task
    pyramid = atlas_pyramid(atlas_image)
    return np.stack([degrade(render_textured(posed[t], faces, corner_uv, pyramid, camera, cull_back_faces=True),
                             blur_sigma_px=blur, noise_sigma=noise, seed=seed + start + t) for t in range(len(posed))])


def _render_in_frame_tasks(render_tasks, pending, task_frames, finished, advance, *, workers, scheduler) -> None:
    """Render the videos `pending` (indices into render_tasks) in tasks of `task_frames` frames of one camera;
    a video is written once all its frames came back (they wait in this process until then)."""
    from soma_cli.formats.video import write_video
    from soma_cli.runtime.parallel import run_tasks

    parts, tasks = [], []
    for i in pending:
        (path, posed, faces, corner_uv, atlas_image, camera, fps, blur, noise, seed) = render_tasks[i]
        for start in range(0, len(posed), task_frames):
            parts.append((i, start))
            tasks.append((posed[start:start + task_frames], faces, corner_uv, atlas_image, camera, blur, noise,
                          seed, start))
    waiting = {i: {} for i in pending}
    expected = {i: -(-len(render_tasks[i][1]) // task_frames) for i in pending}
    for j, frames in run_tasks(_render_frames, tasks, workers=workers, scheduler=scheduler):
        i, start = parts[j]
        waiting[i][start] = frames
        if len(waiting[i]) == expected[i]:
            segments = waiting.pop(i)
            write_video(render_tasks[i][0], (frame for start in sorted(segments) for frame in segments[start]),
                        render_tasks[i][6])
            finished.video_finished(i)
            advance()


TASK_RECORDS = ".soma_tasks"
"""The folder of a partial subject folder that records its finished tasks (soma synth --resume; removed before
the partial folder is renamed into place)."""


class _FinishedTasks:
    """The tasks of a build that have finished (a shot's truth, one camera's video of a shot), recorded in
    out/TASK_RECORDS when `keep` so that a resumed build skips them. A shot's truth is kept whole (its .npz,
    renamed into place once written), as the truth store is written from every shot's truth at the end; a video
    counts as finished by a marker written after the video file was closed. Also the place of the test hook
    that stops a build as Ctrl-C does after N finished tasks (formats.store.INTERRUPT_AFTER_ENV)."""

    def __init__(self, out: Path, keep: bool):
        import os

        from soma_cli.formats.store import INTERRUPT_AFTER_ENV

        self.folder = Path(out) / TASK_RECORDS if keep else None
        self.recorded = 0
        self.interrupt_after = int(os.environ.get(INTERRUPT_AFTER_ENV) or 0) or None
        if self.folder is not None:
            self.folder.mkdir(parents=True, exist_ok=True)

    def count(self) -> int:
        """Finished tasks on record (a file or marker a kill cut short is never renamed into place)."""
        if self.folder is None:
            return 0
        return sum(1 for path in self.folder.iterdir() if path.name.startswith(("truth-", "video-")))

    def shot_truth(self, k: int):
        """Shot k's `_shot_truth` result if a previous run finished it, else None."""
        path = None if self.folder is None else self.folder / f"truth-{k:04d}.npz"
        if path is None or not path.is_file():
            return None
        return _read_plain(path)

    def truth_done(self, k: int, result) -> None:
        if self.folder is not None:
            path = self.folder / f"truth-{k:04d}.npz"
            tmp = path.with_name(path.name + ".partial")
            _write_plain(tmp, result)
            tmp.rename(path)
        self._finished()

    def video_done(self, index: int) -> bool:
        return self.folder is not None and (self.folder / f"video-{index:06d}").is_file()

    def video_finished(self, index: int) -> None:
        if self.folder is not None:
            (self.folder / f"video-{index:06d}").touch()
        self._finished()

    def _finished(self) -> None:
        self.recorded += 1
        if self.recorded == self.interrupt_after:
            raise KeyboardInterrupt


def build_subject(out: Path, preset: Preset, *, seed: int = 0, workers: int = 1, render: bool | None = None,
                  preview: bool = False, minutes: float | None = None, resume: bool = False,
                  scheduler: str | None = None, task_frames: int | None = None) -> dict:
    """Make the subject folder `out` (which must not exist yet or be empty). Returns a summary dict.

    minutes: instead of the preset's shots, one recording-sized shot "recording" of that many minutes (the
    protocol performed over and over, synthetic.motions.recording_plan), never rendered, its truth and
    detections written in time chunks (`write_recording`). resume: record each finished shot truth and video
    in out/TASK_RECORDS and skip those already recorded there (the caller makes sure they come from a run
    with the same options; not for `minutes` or a chunked preset). scheduler: a Dask scheduler address for the
    shots' truth and render tasks (runtime.parallel.run_tasks), else `workers` local processes. task_frames:
    a render task is that many frames of one camera (None: all its frames, the task writing the video)."""
    from soma_cli.body.rotations import matrix_to_rot6d
    from soma_cli.formats import bvh as bvh_format
    from soma_cli.formats.cameras import save_cameras
    from soma_cli.formats.mesh import write_obj
    from soma_cli.formats.store import create_store
    from soma_cli.formats.subject import save_skin_weights, write_subject_json
    from soma_cli.formats.suit import save_suit
    from soma_cli.synthetic.body import load_body
    from soma_cli.synthetic.layers import make_layers
    from soma_cli.synthetic.motions import FPS, PROTOCOL, SPLIT
    from soma_cli.synthetic.muscles import make_muscles
    from soma_cli.synthetic.studio import studio_preset
    from soma_cli.synthetic.suit import (draw_markers, make_atlas, marker_corners, place_markers, suit_coverage,
                                     suit_description)
    from soma_cli.synthetic import tissue as tissue_model

    import cv2

    render = preset.render if render is None else render
    if minutes is not None:
        render = False
        if preview:
            raise InputError("--preview shows a frame of the first shot; a --minutes recording has no shots: drop "
                             "--preview")
    out = Path(out)
    for sub in ("layers/individual_muscles", "suit", "shots", "truth/motions"):
        (out / sub).mkdir(parents=True, exist_ok=True)

    # 1. body, layers, muscles
    log.info(f"synth: body ({preset.n_vertices or 'full'} vertices), layers and muscles")
    body = load_body(preset.n_vertices, seed=0)
    layers = make_layers(body.vertices, body.faces, body.weights, body.joint_names)
    muscles = make_muscles(body, layers)
    faces = body.faces.astype(np.int32)
    tissue = tissue_model.build_tissue(body, layers, muscles)

    # 2. suit
    log.info(f"synth: suit atlas and {preset.n_markers} markers")
    atlas = make_atlas(body.vertices, faces, resolution=preset.atlas_resolution)
    allowed = suit_coverage(body.vertices, faces, body.weights, body.joint_names,
                            [j for j in EXCLUDED_JOINTS if j in body.joint_names],
                            head_joints=HOOD_JOINTS if preset.hood else ())
    layout = place_markers(body.vertices, faces, preset.n_markers, preset.marker_side_m, allowed=allowed, seed=seed)
    atlas_image, straddles = draw_markers(body.vertices, faces, atlas, layout)
    corner_face, corner_bary = marker_corners(body.vertices, faces, layout)
    M = layout.n_markers
    L = 4 * M

    # 3. studio
    ys = body.vertices[:, 1]
    rig = studio_preset(preset.studio, width=preset.width, height=preset.height, subject_height_m=float(np.ptp(ys)),
                        subject_base=(0.0, float(ys.min()), 0.0), fps=FPS, seed=seed)

    # static files of the template
    write_obj(out / "layers/skin_bind.obj", body.vertices, faces)
    write_obj(out / "layers/muscle_bind.obj", layers.muscle, faces)
    write_obj(out / "layers/bone_bind.obj", layers.bone, faces)
    for m in muscles:
        write_obj(out / f"layers/individual_muscles/{m.name}.obj", m.vertices, m.faces)
    save_skin_weights(out / "layers/skin_weights.json", body.weights, body.joint_names)
    skeleton = bvh_format.make_skeleton(list(body.joint_names), body.parents, body.offsets, rotation_order="ZYX")
    J = len(body.joint_names)
    rest = bvh_format.motion_from_rotations(skeleton, np.broadcast_to(np.eye(3), (1, J, 3, 3)),
                                            body.offsets[None, 0], 1.0 / FPS)
    bvh_format.write_bvh(out / "layers/skeleton.bvh", rest)
    write_obj(out / "suit/skin_bind_uv.obj", body.vertices, faces, uv=atlas.atlas_uv, uv_faces=atlas.atlas_faces)
    cv2.imwrite(str(out / "suit/suit_atlas.png"), atlas_image)
    suit = replace(suit_description(layout, atlas, "suit_atlas.png"), mesh="skin_bind_uv.obj",
                   positions=layout.centres(body.vertices, faces))
    save_suit(out / "suit/suit.json", suit)
    save_cameras(out / "cameras.json", rig)

    # 4-7. motions, tissue, posing, visibility
    protocol = {s.name: s for s in PROTOCOL}
    loads = LOAD_FACTORS
    corner_muscle, marker_muscle = _marker_muscles(muscles, corner_face, len(faces))
    static = _static_truth(corner_face, corner_bary, straddles, marker_muscle, corner_muscle, allowed)
    shots_meta, arrays = [], {k: [] for k in ("landmarks", "residuals", "visible", "corners2d", "side", "angle",
                                               "pose6d", "root", "d_musc", "d_skin", "d_muscles",
                                               *(f"part_{name}" for name in tissue_model.PARTS))}
    render_tasks = []
    shots_written = minutes is not None or preset.chunked
    if minutes is not None:
        shots_meta = write_recording(out, minutes, body=body, tissue=tissue, faces=faces, corner_face=corner_face,
                                     corner_bary=corner_bary, rig=rig, suit=suit, skeleton=skeleton, seed=seed,
                                     attrs=_truth_attrs(rig, muscles, body),
                                     static=static)
        preset = replace(preset, shots=())
    elif preset.chunked:
        from soma_cli.synthetic.chunked import write_chunked_shots

        shots_meta, render_tasks, arrays = write_chunked_shots(
            out, preset, body=body, tissue=tissue, faces=faces, corner_face=corner_face, corner_bary=corner_bary,
            rig=rig, suit=suit, skeleton=skeleton, atlas=atlas, atlas_image=atlas_image, seed=seed, workers=workers,
            render=render, attrs=_truth_attrs(rig, muscles, body),
            static=static,
            pose_truth=pose_truth, detections_attrs=_detections_attrs, load_factors=LOAD_FACTORS)
        preset = replace(preset, shots=())
    # the shots' truths are independent: computed in parallel, then written in shot order
    from soma_cli.runtime.parallel import run_tasks

    finished = _FinishedTasks(out, keep=resume)
    n_tasks = len(preset.shots) * (1 + (len(rig) if render else 0))
    if resume and finished.count():
        log.info(f"{out}: resuming, {finished.count()} of {n_tasks} tasks already done")
    truth_tasks = [(protocol[name].exercise, loads[protocol[name].load], preset.duration_s, seed * 1000 + k,
                    body, tissue, faces, corner_face, corner_bary, rig) for k, name in enumerate(preset.shots)]
    shot_truths = [finished.shot_truth(k) for k in range(len(truth_tasks))]
    pending = [k for k, kept in enumerate(shot_truths) if kept is None]
    with log.progress("synth: shots' motions and truth", total=len(truth_tasks), unit="shots") as advance:
        advance(len(truth_tasks) - len(pending))
        for j, result in run_tasks(_shot_truth, [truth_tasks[k] for k in pending], workers=workers,
                                   scheduler=scheduler):
            shot_truths[pending[j]] = result
            finished.truth_done(pending[j], result)
            advance()
    for k, name in enumerate(preset.shots):
        shot = protocol[name]
        log.info(f"synth: shot {name} ({k + 1}/{len(preset.shots)})")
        true, (seen_rot, seen_root), chunk = shot_truths[k]
        shot_truths[k] = None  # written below: its memory goes with it
        load = loads[shot.load]
        posed, landmarks, canon, truth = chunk["posed"], chunk["landmarks"], chunk["residuals"], chunk["tissue"]
        visible, corners2d, side, angle = chunk["visible"], chunk["corners2d"], chunk["side"], chunk["angle"]
        T = len(posed)

        shot_dir = out / "shots" / name
        (shot_dir / "videos").mkdir(parents=True, exist_ok=True)
        bvh_format.write_bvh(shot_dir / "motion.bvh",
                             bvh_format.motion_from_rotations(skeleton, seen_rot, seen_root, 1.0 / FPS))
        bvh_format.write_bvh(out / "truth/motions" / f"{name}.bvh",
                             bvh_format.motion_from_rotations(skeleton, true.local_rotations, true.root_translation,
                                                              1.0 / FPS))
        split = "train" if name in SPLIT["train"] else "test"
        shots_meta.append({"name": name, "exercise": shot.exercise, "round": shot.round, "load": shot.load,
                           "load_factor": load, "split": split, "frames": T,
                           "motion": f"shots/{name}/motion.bvh", "videos": f"shots/{name}/videos"})
        for key, value in (("landmarks", landmarks), ("residuals", canon), ("visible", visible),
                           ("corners2d", corners2d), ("side", side), ("angle", angle),
                           ("pose6d", matrix_to_rot6d(true.local_rotations)), ("root", true.root_translation),
                           ("d_musc", truth.d_musc), ("d_skin", truth.d_skin), ("d_muscles", truth.d_muscles),
                           *((f"part_{name}", truth.parts[name]) for name in tissue_model.PARTS)):
            arrays[key].append(np.asarray(value, dtype=np.float32 if key != "visible" else bool))
        if not render:
            write_truth_detections(shot_dir / "detections.zarr", corners2d, side, angle, suit, rig,
                                   seed=(seed * 1000 + k) * 100, inputs=[out / "cameras.json"])
        if render:
            for c, camera in enumerate(rig):
                # absolute: a Dask worker (--scheduler) may run in another working folder
                render_tasks.append((Path(shot_dir / "videos" / f"{camera.name}{preset.video_ext}").absolute(),
                                     posed, faces, atlas.face_uv, atlas_image, camera, FPS,
                                     preset.blur_sigma_px, preset.noise_sigma, (seed * 1000 + k) * 100 + c))

    # 8. rendering
    if render_tasks:
        from soma_cli.runtime.parallel import run_tasks

        pending = [i for i in range(len(render_tasks)) if not finished.video_done(i)]
        with log.progress("synth: rendering videos", total=len(render_tasks), unit="videos") as advance:
            advance(len(render_tasks) - len(pending))
            if task_frames:
                _render_in_frame_tasks(render_tasks, pending, task_frames, finished, advance, workers=workers,
                                       scheduler=scheduler)
                pending = []
            for j, _ in run_tasks(_render_shot_camera, [render_tasks[i] for i in pending], workers=workers,
                                  scheduler=scheduler):
                finished.video_finished(pending[j])
                advance()
    if preview:
        write_contact_sheet(out / "preview.png", body, faces, atlas, atlas_image, rig, arrays, preset, seed)

    # 9. truth store and index
    if not shots_written:  # (write_recording and synthetic.chunked wrote theirs as they went)
        offsets = np.concatenate([[0], np.cumsum([m["frames"] for m in shots_meta])]).astype(np.int64)
        with create_store(out / "truth" / "truth.zarr", "truth", force=True,
                          attrs={"shots": [m["name"] for m in shots_meta], "fps": FPS, "cameras": rig.names,
                                 "muscle_names": [m.name for m in muscles], "joint_names": list(body.joint_names),
                                 "muscle_vertex_offsets": np.cumsum([0] + [len(m.vertices) for m in muscles]).tolist()}) as w:
            w.write("shot_offsets", offsets)
            chunk_t = 32
            w.write("landmarks", np.concatenate(arrays["landmarks"]), chunks=(chunk_t, L, 3))
            w.write("residuals", np.concatenate(arrays["residuals"]), chunks=(chunk_t, L, 3))
            w.write("visible", np.concatenate(arrays["visible"]), chunks=(chunk_t, len(rig), L))
            w.write("corners2d", np.concatenate(arrays["corners2d"]), chunks=(chunk_t, len(rig), L, 2))
            w.write("marker_side_px", np.concatenate(arrays["side"]), chunks=(chunk_t, len(rig), M))
            w.write("marker_angle_deg", np.concatenate(arrays["angle"]), chunks=(chunk_t, len(rig), M))
            w.write("pose6d", np.concatenate(arrays["pose6d"]), chunks=(chunk_t, J, 6))
            w.write("root_translation", np.concatenate(arrays["root"]))
            N = len(body.vertices)
            w.write("d_musc", np.concatenate(arrays["d_musc"]), chunks=(chunk_t, N, 3))
            w.write("d_skin", np.concatenate(arrays["d_skin"]), chunks=(chunk_t, N, 3))
            w.write("d_muscles", np.concatenate(arrays["d_muscles"]), chunks=(chunk_t, arrays["d_muscles"][0].shape[1], 3))
            # the truth's named parts (synthetic.tissue.PARTS), each on its own, and their sizes for soma info
            sizes = []
            for name in tissue_model.PARTS:
                part = np.concatenate(arrays[f"part_{name}"])
                w.write(f"part_{name}", part, chunks=(chunk_t, N, 3))
                sizes.append(tissue_model.part_sizes({name: part}, corner_face, corner_bary, faces))
            w.attrs["parts"] = tissue_model.combine_part_sizes(sizes)
            for name, value in static.items():
                w.write(name, value)
            w.write("load", np.array([m["load_factor"] for m in shots_meta]))

    meta = {
        "name": out.name, "preset": preset.name, "seed": seed, "fps": FPS, "units": "m", "up": "y",
        "rendered": bool(render),
        "layers": {"skin": "layers/skin_bind.obj", "muscle": "layers/muscle_bind.obj", "bone": "layers/bone_bind.obj",
                   "skin_weights": "layers/skin_weights.json", "skeleton": "layers/skeleton.bvh",
                   "individual_muscles": "layers/individual_muscles"},
        "muscles": [m.name for m in muscles],
        "suit": "suit/suit.json", "atlas": "suit/suit_atlas.png", "uv_mesh": "suit/skin_bind_uv.obj",
        "cameras": "cameras.json", "truth": "truth/truth.zarr", "shots": shots_meta,
        "counts": {"vertices": int(len(body.vertices)), "faces": int(len(faces)), "markers": int(M),
                   "landmarks": int(L), "cameras": len(rig), "muscles": len(muscles),
                   "seam_straddling_markers": int(straddles.sum()), "atlas": [atlas.width, atlas.height]},
    }
    write_subject_json(out, meta)
    return meta


def write_truth_detections(path: Path, corners2d, side, angle, suit, rig, *, seed: int, inputs) -> None:
    """A detections store (the layout soma detect writes) from the truth's corners (synthetic.detection_model)."""
    from soma_cli.formats.suit import DICTIONARY_SIZES
    from soma_cli.synthetic.chunked import write_detection_columns
    from soma_cli.synthetic.detection_model import detections_from_truth

    columns = detections_from_truth(corners2d, side, angle, suit.ids, n_ids=DICTIONARY_SIZES[suit.dictionary],
                                    seed=seed)
    T = corners2d.shape[0]
    write_detection_columns(Path(path), [columns], suit, rig, T, inputs=inputs, attrs=_detections_attrs(rig, suit, T))


def pose_truth(body, tissue, faces, corner_face, corner_bary, rig, local_rotations, root_translation, load,
               *, with_2d: bool = True, flesh: bool = True, jiggle_state=None, with_views: bool = True) -> dict:
    """The truth of T frames of a motion (module docstring, steps 5-7): local_rotations (T, J, 3, 3), root
    translation (T, 3), load scalar or (T,) -> {"tissue": TissueTruth, "posed" (T, N, 3) skin,
    "landmarks", "residuals" (T, L, 3), "visible" (T, C, L) and, with_2d, "corners2d" (T, C, L, 2) (NaN where
    not visible), "side", "angle" (T, C, M) (NaN where the marker is not wholly visible)}.
    flesh: with synthetic.tissue's step 4 (the dual-quaternion flesh correctives); without it the flesh follows LBS.
    jiggle_state: synthetic.tissue's jiggle state after the frame before these (the previous chunk's
    out["tissue"].jiggle_state; None: the subject at rest before the first frame): the jiggle is causal, so
    a motion cut into time chunks, each given the state the last one left, gets the same truth.
    with_views: False leaves out "visible" and the 2D arrays (synthetic.views computes them for large rigs)."""
    from soma_cli.body.kinematics import forward_kinematics
    from soma_cli.body.lbs import linear_blend_skinning, relative_transforms
    from soma_cli.capture.camera_model import project
    from soma_cli.synthetic import tissue as tissue_model

    local_t = np.broadcast_to(body.offsets, local_rotations.shape[:2] + (3,)).copy()
    local_t[:, 0] = root_translation
    world = forward_kinematics(body.parents, local_rotations, local_t)
    transforms = relative_transforms(world, body.bind_world)
    truth = tissue_model.true_displacements(tissue, local_rotations, load, transforms, correctives=flesh,
                                            jiggle_state=jiggle_state)
    posed = linear_blend_skinning(body.vertices[None] + truth.d_skin, body.weights, transforms)
    landmarks = landmark_points(posed, faces, corner_face, corner_bary)          # (T, L, 3)
    canon = landmark_points(truth.d_skin, faces, corner_face, corner_bary)       # true canonical residuals
    if not with_views:
        return {"tissue": truth, "posed": posed, "landmarks": landmarks, "residuals": canon}
    T, L, C = len(posed), landmarks.shape[1], len(rig)
    point_faces = np.asarray(corner_face).reshape(-1)
    visible = np.stack([landmark_visibility(posed[t], faces, landmarks[t], rig, point_faces) for t in range(T)])
    out = {"tissue": truth, "posed": posed, "landmarks": landmarks, "residuals": canon, "visible": visible}
    if with_2d:
        corners2d = project(landmarks.reshape(-1, 3), rig.K, rig.dist, rig.R, rig.t).reshape(C, T, L, 2)
        corners2d = np.where(visible.transpose(1, 0, 2)[..., None], corners2d, np.nan).transpose(1, 0, 2, 3)
        side, angle = marker_view_geometry(landmarks, rig)
        marker_seen = visible.reshape(T, C, L // 4, 4).all(-1)
        out.update(corners2d=corners2d, side=np.where(marker_seen, side, np.nan),
                   angle=np.where(marker_seen, angle, np.nan))
    return out


def _truth_attrs(rig, muscles, body) -> dict:
    return {"fps": 25.0, "cameras": rig.names, "muscle_names": [m.name for m in muscles],
            "joint_names": list(body.joint_names),
            "muscle_vertex_offsets": np.cumsum([0] + [len(m.vertices) for m in muscles]).tolist()}


def _static_truth(corner_face, corner_bary, straddles, marker_muscle, corner_muscle, suit_covered) -> dict:
    """The truth arrays that do not depend on time."""
    return {"corner_face": np.asarray(corner_face).reshape(-1), "corner_bary": np.asarray(corner_bary).reshape(-1, 3),
            "straddles_seam": straddles, "marker_muscle": marker_muscle, "corner_muscle": corner_muscle,
            "suit_covered": np.asarray(suit_covered, bool)}


def recording_chunk_frames(n_cameras: int, n_landmarks: int) -> int:
    """Frames per time chunk of a recording: the power of two (1..64) within CHUNK_BUDGET."""
    frames = CHUNK_BUDGET / max(1, n_cameras * n_landmarks)
    return int(2 ** np.clip(np.floor(np.log2(max(frames, 1.0))), 0, 6))


class _BvhAppender:
    """A BVH file written piece by piece (the HIERARCHY and frame count first), via a temporary file renamed
    into place by `close` (after checking that exactly n_frames frames came)."""

    def __init__(self, path: Path, skeleton, n_frames: int, frame_time: float):
        from soma_cli.formats import bvh as bvh_format

        self.path, self.skeleton, self.n_frames, self.frame_time = Path(path), skeleton, n_frames, frame_time
        self.tmp = self.path.with_name(f".{self.path.name}.partial")
        J = skeleton.n_joints
        rest = bvh_format.motion_from_rotations(skeleton, np.broadcast_to(np.eye(3), (1, J, 3, 3)),
                                                skeleton.offsets[None, 0], frame_time)
        header = bvh_format.format_bvh(rest).splitlines()
        frames_line = header.index("Frames: 1")
        header[frames_line] = f"Frames: {n_frames}"
        self.file = open(self.tmp, "w", encoding="utf-8")
        self.file.write("\n".join(header[:frames_line + 2]) + "\n")
        self.written = 0

    def append(self, local_rotations, root_translation) -> None:
        from soma_cli.formats import bvh as bvh_format

        values = bvh_format.motion_from_rotations(self.skeleton, local_rotations, root_translation,
                                                  self.frame_time).values
        if not np.all(np.isfinite(values)):
            raise ValueError("cannot write non-finite values to BVH")
        self.file.write("".join(" ".join(map(repr, row)) + "\n" for row in values.tolist()))
        self.written += len(values)

    def close(self) -> None:
        self.file.close()
        if self.written != self.n_frames:
            raise RuntimeError(f"{self.path}: {self.written} frames written, {self.n_frames} announced")
        self.tmp.replace(self.path)


class _DetectionRows:
    """The detections of a recording, gathered chunk by chunk in one raw file per camera (inside the partial
    store, removed before it is committed), then copied camera after camera into the store's columns: a
    detections store is sorted by camera first, and the chunks come in time order."""

    ROW = np.dtype([("frame", "<i4"), ("marker", "<i4"), ("marker_id", "<i2"), ("corners", "<f4", (4, 2)),
                    ("quality", "<f4", (4,))])
    BLOCK_ROWS = 1 << 20

    def __init__(self, folder: Path, n_cameras: int, n_frames: int):
        folder.mkdir(parents=True, exist_ok=True)
        self.folder = folder
        self.files = [open(folder / f"{c:04d}.rows", "wb") for c in range(n_cameras)]
        self.n_frames = n_frames

    def add(self, start: int, camera, frame, marker, ids, corners, quality) -> None:
        """Rows of frames start.. (frame relative to start), any order."""
        from soma_cli.capture.detection import row_order

        frame = frame + start
        order = row_order(camera, frame, np.zeros(len(frame), bool), ids, corners)
        rows = np.empty(len(order), dtype=self.ROW)
        camera = camera[order]
        rows["frame"], rows["marker"], rows["marker_id"] = frame[order], marker[order], ids[order]
        rows["corners"], rows["quality"] = corners[order], quality[order]
        bounds = np.searchsorted(camera, np.arange(len(self.files) + 1))
        for c, f in enumerate(self.files):
            if bounds[c + 1] > bounds[c]:
                rows[bounds[c]:bounds[c + 1]].tofile(f)

    def write_columns(self, writer) -> int:
        """Append every camera's rows to the store's columns (formats.detections); write offsets. -> number of
        detections."""
        from soma_cli.formats.detections import DetectionRows

        for f in self.files:
            f.close()
        columns = DetectionRows(writer, len(self.files), self.n_frames)
        for c in range(len(self.files)):
            path = self.folder / f"{c:04d}.rows"
            total = path.stat().st_size // self.ROW.itemsize
            for first in range(0, total, self.BLOCK_ROWS):
                rows = np.fromfile(path, dtype=self.ROW, count=min(self.BLOCK_ROWS, total - first),
                                   offset=first * self.ROW.itemsize)
                # each chunk's rows were sorted by `add`, the chunks come in time order: in row order already
                columns.append(np.full(len(rows), c), rows["frame"], rows["marker"], rows["marker_id"],
                               rows["corners"], rows["quality"], ordered=True)
            path.unlink()
        self.folder.rmdir()
        return columns.finish()


def _detections_attrs(rig, suit, n_frames: int) -> dict:
    """Root attributes of a detections store made by synthetic.detection_model (the layout soma detect writes)."""
    from soma_cli.formats.cameras import cameras_to_json_dict
    from soma_cli.synthetic.detection_model import CORNER_NOISE_PX, MISS_RATE, WRONG_ID_RATE

    C, M = len(rig), len(suit.ids)
    return {
        "cameras": rig.names, "image_sizes": rig.sizes.tolist(), "fps": float(rig[0].fps or 25.0),
        "n_frames": n_frames, "dictionary": suit.dictionary, "calibration": cameras_to_json_dict(rig), "n_markers": M,
        "n_landmarks": 4 * M, "max_gap": 0, "frame_counts": [n_frames] * C, "corrupt_frames": [0] * C,
        "suit": {"format": "soma-suit", "version": 1, "dictionary": suit.dictionary,
                 "marker_size_m": float(suit.marker_size_m), "quiet_zone_cells": int(suit.quiet_zone_cells),
                 "markers": [{"id": int(i), "instance": int(n)} for i, n in zip(suit.ids, suit.instances)]},
        "detector": {"model": "synthetic.detection_model", "miss_rate": MISS_RATE, "corner_noise_px": CORNER_NOISE_PX,
                     "wrong_id_rate": WRONG_ID_RATE},
    }


def write_recording(out: Path, minutes: float, *, body, tissue, faces, corner_face, corner_bary, rig, suit,
                    skeleton, seed: int, attrs: dict, static: dict) -> list[dict]:
    """The one shot of `soma synth --minutes`: shots/recording/{motion.bvh, detections.zarr},
    truth/motions/recording.bvh and truth/truth.zarr, all written in time chunks of
    `recording_chunk_frames` frames, so memory does not grow with the length. The motion is the protocol
    performed over and over (synthetic.motions.recording_plan, recording_motion); the detections come from the
    truth by synthetic.detection_model, seeded per chunk. The soft tissue is synthetic.tissue's without the flesh
    correctives (RECORDING_FLESH). The truth store holds landmarks, residuals, visible,
    pose6d, root_translation and the canonical displacements; the per-camera 2D arrays (corners2d,
    marker_side_px, marker_angle_deg: C x L values per frame) are left out, the detections store stands for
    them. Returns the shot's subject.json entry (with "segments": exercise, shot, load, start, frames)."""
    from soma_cli.body.rotations import matrix_to_rot6d
    from soma_cli.capture.detection import id_to_marker_table
    from soma_cli.formats.store import create_store
    from soma_cli.formats.suit import DICTIONARY_SIZES
    from soma_cli.synthetic.detection_model import detections_from_truth
    from soma_cli.synthetic import tissue as tissue_model
    from soma_cli.synthetic.motions import FPS, recording_motion, recording_plan

    plan = recording_plan(float(minutes) * 60.0, seed=seed, fps=FPS)
    n_frames = sum(segment.n_frames for segment in plan)
    C, L, J, N = len(rig), 4 * len(suit.ids), skeleton.n_joints, len(body.vertices)
    step = recording_chunk_frames(C, L)
    n_ids = DICTIONARY_SIZES[suit.dictionary]
    id_table = id_to_marker_table(n_ids, suit.ids)
    shot_dir = out / "shots" / RECORDING_SHOT
    (shot_dir / "videos").mkdir(parents=True, exist_ok=True)
    log.info(f"synth: recording of {minutes:g} min ({n_frames} frames, {len(plan)} exercise segments) in chunks "
             f"of {step} frames")
    seen_bvh = _BvhAppender(shot_dir / "motion.bvh", skeleton, n_frames, 1.0 / FPS)
    true_bvh = _BvhAppender(out / "truth/motions" / f"{RECORDING_SHOT}.bvh", skeleton, n_frames, 1.0 / FPS)
    segments, loads = [], []
    with create_store(out / "truth" / "truth.zarr", "truth", force=True,
                      attrs={**attrs, "shots": [RECORDING_SHOT], "fps": FPS}) as truth_w, \
            create_store(shot_dir / "detections.zarr", "detections", force=True, inputs=[out / "cameras.json"],
                         attrs=_detections_attrs(rig, suit, n_frames)) as detections_w:
        def array(name, shape, dtype="float32"):
            return truth_w.create_array(name, (n_frames,) + shape, chunks=(step,) + shape, dtype=dtype)

        truth_arrays = {"landmarks": array("landmarks", (L, 3)), "residuals": array("residuals", (L, 3)),
                        "visible": array("visible", (C, L), "bool"), "pose6d": array("pose6d", (J, 6)),
                        "root_translation": array("root_translation", (3,)), "d_musc": array("d_musc", (N, 3)),
                        "d_skin": array("d_skin", (N, 3)),
                        **{f"part_{name}": array(f"part_{name}", (N, 3)) for name in tissue_model.PARTS}}
        rows = _DetectionRows(detections_w.partial / "_rows", C, n_frames)
        dynamics = {"jiggle": None, "sizes": []}  # the jiggle's state between chunks; each chunk's part sizes
        pending: list[tuple] = []          # (rotations, root, load) of frames not processed yet (< step)
        done = 0

        def process(rotations, root, load, start):
            chunk = pose_truth(body, tissue, faces, corner_face, corner_bary, rig, rotations, root, load,
                               flesh=RECORDING_FLESH, jiggle_state=dynamics["jiggle"])
            stop = start + len(rotations)
            truth = chunk["tissue"]
            dynamics["jiggle"] = truth.jiggle_state
            dynamics["sizes"].append(tissue_model.part_sizes(truth.parts, corner_face, corner_bary, faces))
            values = {"landmarks": chunk["landmarks"], "residuals": chunk["residuals"], "visible": chunk["visible"],
                      "pose6d": matrix_to_rot6d(rotations), "root_translation": root,
                      "d_musc": truth.d_musc, "d_skin": truth.d_skin,
                      **{f"part_{name}": part for name, part in truth.parts.items()}}
            if "d_muscles" not in truth_arrays:
                truth_arrays["d_muscles"] = array("d_muscles", (truth.d_muscles.shape[1], 3))
            values["d_muscles"] = truth.d_muscles
            for name, target in truth_arrays.items():
                target[start:stop] = np.asarray(values[name], dtype=target.dtype)
            camera, frame, ids, corners, quality = detections_from_truth(
                chunk["corners2d"], chunk["side"], chunk["angle"], suit.ids, n_ids=n_ids,
                seed=[int(seed), 31337, start])
            rows.add(start, camera, frame, id_table[ids], ids, corners, quality)

        def flush(final: bool) -> int:
            """Process the pending frames in chunks of `step` (and, final, the rest) -> frames processed."""
            nonlocal pending, done
            if not pending:
                return 0
            rot, root, load = (np.concatenate([p[i] for p in pending]) for i in range(3))
            first = done
            while len(rot) >= step or (final and len(rot)):
                take = min(step, len(rot))
                process(rot[:take], root[:take], load[:take], done)
                done += take
                rot, root, load = rot[take:], root[take:], load[take:]
            pending = [(rot, root, load)] if len(rot) else []
            return done - first

        with log.progress("synth: recording", total=n_frames, unit="frames") as advance:
            for piece in recording_motion(skeleton, plan, fps=FPS, error_seed=seed):
                first = done + sum(len(p[0]) for p in pending)
                segments.append({"exercise": piece.shot.exercise if piece.shot else "return",
                                 "shot": piece.shot.name if piece.shot else None, "load": piece.load,
                                 "start": int(first), "frames": piece.n_frames})
                seen_bvh.append(piece.seen_rotations, piece.seen_translation)
                true_bvh.append(piece.local_rotations, piece.root_translation)
                load = np.full(piece.n_frames, LOAD_FACTORS[piece.load])
                loads.append(load.sum())
                pending.append((piece.local_rotations, piece.root_translation, load))
                advance(flush(final=False))
            advance(flush(final=True))
        assert done == n_frames, (done, n_frames)
        seen_bvh.close()
        true_bvh.close()
        truth_w.write("shot_offsets", np.array([0, n_frames], dtype=np.int64))
        load_factor = float(np.sum(loads) / n_frames)
        truth_w.write("load", np.array([load_factor]))
        truth_w.attrs["parts"] = tissue_model.combine_part_sizes(dynamics["sizes"])
        for name, value in static.items():
            truth_w.write(name, value)
        truth_w.attrs["segments"] = segments
        n_detections = rows.write_columns(detections_w)
    log.info(f"synth: recording: {n_detections} detections in {n_frames} frames of {C} cameras")
    return [{"name": RECORDING_SHOT, "exercise": "protocol", "round": 1, "load": "mixed",
             "load_factor": load_factor, "split": "train", "frames": n_frames,
             "motion": f"shots/{RECORDING_SHOT}/motion.bvh", "videos": f"shots/{RECORDING_SHOT}/videos",
             "detections": f"shots/{RECORDING_SHOT}/detections.zarr", "segments": segments}]


def _marker_muscles(muscles, corner_face: np.ndarray, n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """True landmark -> muscle and marker -> muscle maps, known by construction.

    muscles: synthetic.muscles.Muscle list, corner_face (M, 4) skin faces of the true corners, n_faces F ->
    corner_muscle (4M,) int32, marker_muscle (M,) int32, -1 = none.

    An individual muscle's top is the patch of muscle-layer faces `region_faces`, and the muscle layer has
    the skin's topology (its face f lies under skin face f, the two bounding one prism of the fat). So the
    muscle under a corner is the one whose top patch holds the corner's skin face; muscles never share a
    face (a free ring of vertices lies between them), so there is at most one. A marker's muscle is the one
    under at least 3 of its 4 corners (-1 otherwise: a marker over no muscle, or across a muscle's border).
    """
    face_muscle = np.full(n_faces, -1, dtype=np.int32)
    for k, m in enumerate(muscles):
        face_muscle[m.region_faces] = k
    corner_muscle = face_muscle[np.asarray(corner_face, dtype=np.int64).reshape(-1)]
    per_marker = corner_muscle.reshape(-1, 4)
    marker_muscle = np.full(len(per_marker), -1, dtype=np.int32)
    for m, row in enumerate(per_marker):
        values, counts = np.unique(row[row >= 0], return_counts=True)
        if len(values) and counts.max() >= 3:
            marker_muscle[m] = values[counts.argmax()]
    return corner_muscle, marker_muscle


def contact_sheet_frame(visible: np.ndarray) -> int:
    """The frame of a shot that the contact sheet shows, from its visibility (T, C, L) bool: the one in which
    the camera seeing the fewest landmarks sees the most (the subject in every camera's view: a walking
    shot leaves some cameras' frames), the nearest to the middle of the shot among equals."""
    counts = np.asarray(visible).sum(axis=2).min(axis=1)  # (T,)
    best = np.flatnonzero(counts == counts.max())
    return int(best[np.argmin(np.abs(best - (len(counts) - 1) / 2.0))])


def write_contact_sheet(path: Path, body, faces, atlas, atlas_image, rig, arrays, preset, seed) -> None:
    """A PNG grid of every camera's view of one frame of the first shot (what the videos show):
    `contact_sheet_frame`."""
    import cv2

    from soma_cli.render.raster import atlas_pyramid, render_textured

    first = arrays["d_skin"][0]
    t = contact_sheet_frame(arrays["visible"][0])
    # the posed skin of that frame: re-pose here (cheap) rather than keep every frame in memory
    from soma_cli.body.kinematics import forward_kinematics
    from soma_cli.body.lbs import linear_blend_skinning, relative_transforms
    from soma_cli.body.rotations import rot6d_to_matrix

    R = rot6d_to_matrix(arrays["pose6d"][0][t].astype(np.float64))
    local_t = body.offsets.copy()
    local_t[0] = arrays["root"][0][t]
    world = forward_kinematics(body.parents, R[None], local_t[None])
    posed = linear_blend_skinning(body.vertices[None] + first[t][None], body.weights,
                                  relative_transforms(world, body.bind_world))[0]
    pyramid = atlas_pyramid(atlas_image)
    tiles = []
    for camera in rig:
        image = render_textured(posed, faces, atlas.face_uv, pyramid, camera, cull_back_faces=True)
        image = cv2.resize(image, (camera.width // 4, camera.height // 4), interpolation=cv2.INTER_AREA)
        cv2.putText(image, camera.name, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, 255, 1, cv2.LINE_AA)
        tiles.append(image)
    columns = min(4, len(tiles))
    rows = -(-len(tiles) // columns)
    h, w = tiles[0].shape[:2]
    sheet = np.full((rows * h, columns * w), 32, dtype=np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = tile[:h, :w]
    cv2.imwrite(str(path), sheet)
