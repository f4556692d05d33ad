"""Build a complete synthetic subject: body and layers, suit, studio, motions, true soft tissue, videos, truth.

This module chains the pure parts of soma_cli.synth (body, layers, muscles, suit, motions, tissue, studio,
render) and writes the subject folder described in soma-formats(5) ("Subject folder"). Steps, in the order of
`build_subject`:

1. Body (synth.body.load_body, decimated to the preset's vertex count), muscle and bone layers
   (synth.layers.make_layers), individual muscles (synth.muscles.make_muscles).
2. Suit: an xatlas atlas of the bind skin, markers placed away from the hands, feet and head (those
   vertices whose skin weight on the hand, foot and head joints exceeds 0.5 carry none), drawn in 3D tangent
   space; the true corners kept as (face, barycentrics).
3. Studio: the preset's camera rig framed on the bind body (synth.studio.studio_preset).
4. Motions: the preset's shots of the protocol (synth.motions.PROTOCOL); each shot's true motion and the
   mocap-corrupted one that becomes its motion.bvh.
5. True soft tissue per frame (synth.tissue), from the true motion and the shot's load.
6. Posing: the deformed canonical skin is posed by LBS with the true motion; true landmarks are the corners'
   (face, barycentrics) on the posed skin, so they follow the tissue exactly.
7. Visibility: a landmark is visible in a camera when it projects inside the image, lies in front of it
   and the ray from the camera centre reaches it before any other part of the posed skin (open3d ray casts,
   1 mm tolerance).
8. Rendering (unless --no-render): every (shot, camera) in a spawn-context process pool: textured, shaded
   render of the posed skin, blur and sensor noise (synth.render.degrade), one video per camera. With
   --no-render each shot gets a detections store made from the truth instead (synth.detection_model),
   shots/NAME/detections.zarr, which soma triangulate reads like the output of soma detect.
9. Truth store and subject.json.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from soma_cli.runtime import log


@dataclass(frozen=True)
class Preset:
    """What a preset builds. shots: names from synth.motions.PROTOCOL; duration_s per shot."""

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


def _all_shots() -> tuple[str, ...]:
    from soma_cli.synth.motions import PROTOCOL

    return tuple(s.name for s in PROTOCOL)


def presets() -> dict[str, Preset]:
    """The named presets (documented in soma-synth(1))."""
    # demo: two exercises, each performed twice (round 1 trains, round 2 tests): rendering time bounds it
    demo_shots = ("bicep_curls_1", "squats_1", "bicep_curls_2", "squats_2")
    return {
        "tiny": Preset("tiny", 2500, 120, 0.03, 2048, "tiny", 1280, 720,
                       ("bicep_curls_1", "bicep_curls_2"), 5.0),
        "demo": Preset("demo", 6000, 110, 0.035, 4096, "demo", 1280, 720, demo_shots, 6.5),
        "studio": Preset("studio", None, 2310, 0.0085, 8192, "studio", 1280, 720, _all_shots(), 6.5,
                         render=False),
    }


EXCLUDED_JOINTS = ("Head", "Neck1", "LeftHand", "LeftFingerBase", "LeftHandIndex1", "LThumb", "RightHand",
                   "RightFingerBase", "RightHandIndex1", "RThumb", "LeftFoot", "LeftToeBase", "RightFoot",
                   "RightToeBase")
"""No marker may touch skin driven mostly (weight > 0.5) by these joints: a flat square cannot lie there."""

VISIBILITY_TOLERANCE_M = 0.001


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


def landmark_visibility(posed_skin: np.ndarray, faces: np.ndarray, points: np.ndarray, rig) -> np.ndarray:
    """(N,3) posed skin, (L,3) landmarks on it, a CameraRig -> (C, L) bool visible (module docstring, step 7)."""
    from soma_cli.capture.camera_model import camera_centres, project
    from soma_cli.runtime.imports import import_open3d

    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(posed_skin.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    centres = camera_centres(rig.R, rig.t)                   # (C, 3)
    C, L = len(centres), len(points)
    direction = points[None, :, :] - centres[:, None, :]
    distance = np.linalg.norm(direction, axis=-1)
    rays = np.concatenate([np.broadcast_to(centres[:, None, :], (C, L, 3)), direction / distance[..., None]], axis=-1)
    hit = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6).astype(np.float32)))["t_hit"].numpy().reshape(C, L)
    unoccluded = hit >= distance - VISIBILITY_TOLERANCE_M
    pixels = project(points, rig.K, rig.dist, rig.R, rig.t)  # (C, L, 2), NaN behind
    sizes = rig.sizes[:, None, :]
    inside = np.isfinite(pixels).all(-1) & (pixels >= -0.5).all(-1) & (pixels <= sizes - 0.5).all(-1)
    return unoccluded & inside & np.isfinite(points).all(-1)[None, :]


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


def _render_shot_camera(task) -> tuple[str, int]:
    """Worker: render every frame of one shot from one camera and write the video (module docstring, step 8)."""
    import cv2

    from soma_cli.formats.video import write_video
    from soma_cli.synth.render import atlas_pyramid, degrade, render_textured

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


def build_subject(out: Path, preset: Preset, *, seed: int = 0, workers: int = 1, render: bool | None = None,
                  preview: bool = False) -> dict:
    """Make the subject folder `out` (which must not exist yet or be empty). Returns a summary dict."""
    from soma_cli.body.kinematics import forward_kinematics
    from soma_cli.body.lbs import linear_blend_skinning, relative_transforms
    from soma_cli.body.rotations import matrix_to_rot6d
    from soma_cli.formats import bvh as bvh_format
    from soma_cli.formats.cameras import save_cameras
    from soma_cli.formats.mesh import write_obj
    from soma_cli.formats.store import create_store
    from soma_cli.formats.subject import save_skin_weights, write_subject_json
    from soma_cli.formats.suit import save_suit
    from soma_cli.synth.body import load_body
    from soma_cli.synth.layers import make_layers
    from soma_cli.synth.motions import FPS, PROTOCOL, SPLIT, make_motion, mocap_pose_error
    from soma_cli.synth.muscles import make_muscles
    from soma_cli.synth.studio import studio_preset
    from soma_cli.synth.suit import draw_markers, make_atlas, marker_corners, place_markers, suit_description
    from soma_cli.synth import tissue as tissue_model

    import cv2

    render = preset.render if render is None else render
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
    excluded = [body.joint_names.index(j) for j in EXCLUDED_JOINTS if j in body.joint_names]
    allowed = body.weights[:, excluded].sum(axis=1) <= 0.5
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
    loads = {"bodyweight": 0.6, "light": 0.8, "heavy": 1.2}
    marker_muscle = _marker_muscles(body, layers, muscles, corner_face, corner_bary, faces)
    shots_meta, arrays = [], {k: [] for k in ("landmarks", "residuals", "visible", "corners2d", "side", "angle",
                                               "pose6d", "root", "d_musc", "d_skin", "d_muscles")}
    render_tasks = []
    for k, name in enumerate(preset.shots):
        shot = protocol[name]
        log.info(f"synth: shot {name} ({k + 1}/{len(preset.shots)})")
        true = make_motion(shot.exercise, body, duration_s=preset.duration_s, fps=FPS, seed=seed * 1000 + k)
        seen_rot, seen_root = mocap_pose_error(true.local_rotations, true.root_translation, seed=seed * 1000 + k)
        load = loads[shot.load]
        local_t = np.broadcast_to(body.offsets, true.local_rotations.shape[:2] + (3,)).copy()
        local_t[:, 0] = true.root_translation
        world = forward_kinematics(body.parents, true.local_rotations, local_t)
        transforms = relative_transforms(world, body.bind_world)
        truth = tissue_model.true_displacements(tissue, true.local_rotations, load, transforms)
        posed = linear_blend_skinning(body.vertices[None] + truth.d_skin, body.weights, transforms)
        landmarks = landmark_points(posed, faces, corner_face, corner_bary)          # (T, L, 3)
        canon = landmark_points(truth.d_skin, faces, corner_face, corner_bary)       # true canonical residuals
        T = len(posed)
        visible = np.stack([landmark_visibility(posed[t], faces, landmarks[t], rig) for t in range(T)])
        from soma_cli.capture.camera_model import project

        corners2d = project(landmarks.reshape(-1, 3), rig.K, rig.dist, rig.R, rig.t).reshape(len(rig), T, L, 2)
        corners2d = np.where(visible.transpose(1, 0, 2)[..., None], corners2d, np.nan).transpose(1, 0, 2, 3)
        side, angle = marker_view_geometry(landmarks, rig)
        marker_seen = visible.reshape(T, len(rig), M, 4).all(-1)
        side = np.where(marker_seen, side, np.nan)
        angle = np.where(marker_seen, angle, np.nan)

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
                           ("d_musc", truth.d_musc), ("d_skin", truth.d_skin), ("d_muscles", truth.d_muscles)):
            arrays[key].append(np.asarray(value, dtype=np.float32 if key != "visible" else bool))
        if not render:
            write_truth_detections(shot_dir / "detections.zarr", corners2d, side, angle, suit, rig,
                                   seed=(seed * 1000 + k) * 100, inputs=[out / "cameras.json"])
        if render:
            for c, camera in enumerate(rig):
                render_tasks.append((shot_dir / "videos" / f"{camera.name}{preset.video_ext}",
                                     posed.astype(np.float32), faces, atlas.face_uv, atlas_image, camera, FPS,
                                     preset.blur_sigma_px, preset.noise_sigma, (seed * 1000 + k) * 100 + c))

    # 8. rendering
    if render_tasks:
        from soma_cli.runtime.parallel import run_tasks

        with log.progress("synth: rendering videos", total=len(render_tasks), unit="videos") as advance:
            for _ in run_tasks(_render_shot_camera, render_tasks, workers=workers):
                advance()
    if preview:
        write_contact_sheet(out / "preview.png", body, faces, atlas, atlas_image, rig, arrays, preset, seed)

    # 9. truth store and index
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
        w.write("corner_face", corner_face.reshape(-1))
        w.write("corner_bary", corner_bary.reshape(-1, 3))
        w.write("straddles_seam", straddles)
        w.write("marker_muscle", marker_muscle)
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
    """A detections store (the layout soma detect writes) from the truth's corners (synth.detection_model)."""
    from soma_cli.capture.detection import frame_offsets, id_to_marker_table, row_order
    from soma_cli.formats.cameras import cameras_to_json_dict
    from soma_cli.formats.store import create_store
    from soma_cli.formats.suit import DICTIONARY_SIZES
    from soma_cli.synth.detection_model import (CORNER_NOISE_PX, MISS_RATE, WRONG_ID_RATE,
                                                detections_from_truth)

    n_ids = DICTIONARY_SIZES[suit.dictionary]
    camera, frame, ids, corners, quality = detections_from_truth(corners2d, side, angle, suit.ids, n_ids=n_ids,
                                                                 seed=seed)
    marker = id_to_marker_table(n_ids, suit.ids)[ids]
    filled = np.zeros(len(frame), dtype=bool)
    order = row_order(camera, frame, filled, ids, corners)
    T, C = corners2d.shape[:2]
    M = len(suit.ids)
    attrs = {
        "cameras": rig.names, "image_sizes": rig.sizes.tolist(), "fps": float(rig[0].fps or 25.0), "n_frames": T,
        "dictionary": suit.dictionary, "calibration": cameras_to_json_dict(rig), "n_markers": M,
        "n_landmarks": 4 * M, "max_gap": 0, "frame_counts": [T] * C, "corrupt_frames": [0] * C,
        "suit": {"format": "soma-suit", "version": 1, "dictionary": suit.dictionary,
                 "marker_size_m": float(suit.marker_size_m), "quiet_zone_cells": int(suit.quiet_zone_cells),
                 "markers": [{"id": int(i), "instance": int(n)} for i, n in zip(suit.ids, suit.instances)]},
        "detector": {"model": "synth.detection_model", "miss_rate": MISS_RATE, "corner_noise_px": CORNER_NOISE_PX,
                     "wrong_id_rate": WRONG_ID_RATE},
    }
    with create_store(path, "detections", force=True, inputs=inputs, attrs=attrs) as w:
        chunk = (max(1, min(len(order), 65536)),)
        w.write("camera", camera[order], chunks=chunk)
        w.write("frame", frame[order], chunks=chunk)
        w.write("marker", marker[order], chunks=chunk)
        w.write("marker_id", ids[order], chunks=chunk)
        w.write("corners", corners[order], chunks=chunk + (4, 2))
        w.write("quality", quality[order], chunks=chunk + (4,))
        w.write("filled", filled, chunks=chunk)
        w.write("offsets", frame_offsets(camera[order], frame[order], C, T), chunks=(1, T + 1))


def _marker_muscles(body, layers, muscles, corner_face, corner_bary, faces) -> np.ndarray:
    """True marker -> muscle assignment: the muscle whose layer region contains most of the marker's corner
    triangle vertices (-1 when none): the muscle lying under the marker, known by construction."""
    owner = np.full(len(body.vertices), -1, dtype=np.int64)
    for k, m in enumerate(muscles):
        owner[m.region] = k
    tri = faces[corner_face.reshape(-1)]                        # (L, 3)
    votes = owner[tri].reshape(len(corner_face), -1)            # (M, 12)
    result = np.full(len(corner_face), -1, dtype=np.int32)
    for m_index in range(len(corner_face)):
        v = votes[m_index][votes[m_index] >= 0]
        if len(v) * 2 > votes.shape[1]:
            result[m_index] = np.bincount(v).argmax()
    return result


def write_contact_sheet(path: Path, body, faces, atlas, atlas_image, rig, arrays, preset, seed) -> None:
    """A PNG grid of every camera's view of the middle frame of the first shot (what the videos show)."""
    import cv2

    from soma_cli.synth.render import atlas_pyramid, render_textured

    first = arrays["d_skin"][0]
    t = len(first) // 2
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
