"""The shots of a large subject (the paper preset: 120 cameras, 9,240 landmarks), in bounded memory.

synthetic.subject's ordinary path keeps every shot's per-camera arrays until the truth store is written; at
the paper's size one shot's true 2D corners alone are 1.4 GB (162 frames x 120 cameras x 9,240
landmarks x 2 float32), the protocol's 29 GB. Here (`write_chunked_shots`, used by presets with
`chunked=True`) each shot is one worker task:

1. its true and mocap motions and its truth without the per-camera part (synthetic.subject.pose_truth with
   with_views=False, the whole shot at once: the jiggle is causal);
2. the views of `VIEW_CHUNK_FRAMES` frames at a time (synthetic.views.landmark_views: visibility, true 2D
   corners, marker side and angle, the same answers as pose_truth's), turned into detections at once
   (synthetic.detection_model) and dropped: shots/NAME/detections.zarr, written by the worker;
3. the rest (landmarks, residuals, visibility, motion, displacements) goes back to the main process,
   which writes it into the truth store at the shot's frames as shots finish.

The truth store then has no corners2d, marker_side_px or marker_angle_deg (optional arrays of the
store; the detections stand for them, as in a --minutes recording). With rendering (not the preset's
default: `--shots` a few and drop --no-render) the posed skin comes back as well and every (shot,
camera) video is rendered as in the ordinary path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from soma_cli.runtime import log

VIEW_CHUNK_FRAMES = 8
"""Frames whose views are held at once: 8 x 120 cameras x 9,240 landmarks of 2D corners is 71 MB."""


def _shot_task(task):
    """Worker: one shot's motions, truth and detections (module docstring, steps 1-2) -> (true motion,
    (seen rotations, seen root), dict of the shot's truth arrays in float32, plus "posed" when asked)."""
    from soma_cli.formats.suit import DICTIONARY_SIZES
    from soma_cli.synthetic.detection_model import detections_from_truth
    from soma_cli.synthetic.motions import FPS, make_motion, mocap_pose_error
    from soma_cli.synthetic.views import shot_views

    (exercise, load, duration_s, shot_seed, body, tissue, faces, corner_face, corner_bary, rig, suit,
     detections_path, detections_seed, inputs, want_posed, pose_truth, detections_attrs) = task
    true = make_motion(exercise, body, duration_s=duration_s, fps=FPS, seed=shot_seed)
    seen = mocap_pose_error(true.local_rotations, true.root_translation, seed=shot_seed)
    chunk = pose_truth(body, tissue, faces, corner_face, corner_bary, rig, true.local_rotations,
                       true.root_translation, load, with_views=False)
    posed, landmarks = chunk["posed"], chunk["landmarks"]
    T, L, C = landmarks.shape[0], landmarks.shape[1], len(rig)
    point_faces = np.asarray(corner_face).reshape(-1)
    n_ids = DICTIONARY_SIZES[suit.dictionary]
    visible = np.zeros((T, C, L), dtype=bool)
    columns = []
    if detections_path is not None:
        for start in range(0, T, VIEW_CHUNK_FRAMES):
            stop = min(T, start + VIEW_CHUNK_FRAMES)
            visible[start:stop], corners2d, side, angle = shot_views(posed[start:stop], faces,
                                                                     landmarks[start:stop], point_faces, rig)
            camera, frame, ids, corners, quality = detections_from_truth(
                corners2d, side, angle, suit.ids, n_ids=n_ids, seed=[int(detections_seed), start])
            columns.append((camera, frame + start, ids, corners, quality))
        write_detection_columns(Path(detections_path), columns, suit, rig, T, inputs=inputs,
                                attrs=detections_attrs(rig, suit, T))
    else:  # rendered: the videos stand for the detections, the truth still needs the visibility
        for start in range(0, T, VIEW_CHUNK_FRAMES):
            stop = min(T, start + VIEW_CHUNK_FRAMES)
            visible[start:stop] = shot_views(posed[start:stop], faces, landmarks[start:stop], point_faces, rig)[0]
    truth = chunk["tissue"]
    result = {"landmarks": landmarks.astype(np.float32), "residuals": chunk["residuals"].astype(np.float32),
              "visible": visible, "d_musc": truth.d_musc.astype(np.float32),
              "d_skin": truth.d_skin.astype(np.float32), "d_muscles": truth.d_muscles.astype(np.float32)}
    for name, part in (getattr(truth, "parts", None) or {}).items():
        result[f"part_{name}"] = np.asarray(part, dtype=np.float32)
    if want_posed:
        result["posed"] = posed.astype(np.float32)
    return true, seen, result


def write_detection_columns(path: Path, columns: list, suit, rig, n_frames: int, *, inputs, attrs: dict) -> int:
    """A detections store (formats.detections' layout) from detection columns of synthetic.detection_model
    gathered chunk by chunk: columns, a list of (camera, frame, marker_id, corners, quality) with frames
    already counted from the shot's start; attrs: the store's (synthetic.subject's detections attributes).
    -> number of detections."""
    from soma_cli.capture.detection import id_to_marker_table
    from soma_cli.formats.detections import write_detections
    from soma_cli.formats.store import create_store
    from soma_cli.formats.suit import DICTIONARY_SIZES

    camera, frame, ids, corners, quality = (np.concatenate([c[i] for c in columns]) if columns else None
                                            for i in range(5))
    if camera is None:
        camera = frame = ids = np.zeros(0, np.int64)
        corners, quality = np.zeros((0, 4, 2), np.float32), np.zeros((0, 4), np.float32)
    marker = id_to_marker_table(DICTIONARY_SIZES[suit.dictionary], suit.ids)[ids]
    with create_store(path, "detections", force=True, inputs=inputs, attrs=attrs) as w:
        return write_detections(w, len(rig), n_frames, camera=camera, frame=frame, marker=marker, marker_id=ids,
                                corners=corners, quality=quality)


def write_chunked_shots(out: Path, preset, *, body, tissue, faces, corner_face, corner_bary, rig, suit, skeleton,
                        atlas, atlas_image, seed: int, workers: int, render: bool, attrs: dict,
                        static: dict, pose_truth, detections_attrs, load_factors: dict
                        ) -> tuple[list[dict], list[tuple], dict]:
    """Every shot of `preset` (module docstring): shots/NAME/{motion.bvh, detections.zarr},
    truth/motions/NAME.bvh and truth/truth.zarr. Returns (the shots' subject.json entries, the render tasks
    of synthetic.subject's step 8 when `render`, the first shot's arrays for the contact sheet (synthetic.subject's
    `arrays` layout: lists of one shot's "d_skin", "visible", "pose6d", "root")). pose_truth,
    detections_attrs, load_factors: synthetic.subject's (given, not imported: synthetic.subject calls this module)."""
    from soma_cli.body.rotations import matrix_to_rot6d
    from soma_cli.formats import bvh as bvh_format
    from soma_cli.formats.store import create_store
    from soma_cli.runtime.parallel import run_tasks
    from soma_cli.synthetic.motions import FPS, PROTOCOL, SPLIT

    protocol = {s.name: s for s in PROTOCOL}
    names = list(preset.shots)
    T = int(round(float(preset.duration_s) * FPS))
    C, L, J = len(rig), 4 * len(suit.ids), skeleton.n_joints
    offsets = np.arange(len(names) + 1, dtype=np.int64) * T
    cameras_json = out / "cameras.json"
    tasks = []
    for k, name in enumerate(names):
        shot = protocol[name]
        (out / "shots" / name / "videos").mkdir(parents=True, exist_ok=True)
        detections = None if render else out / "shots" / name / "detections.zarr"
        tasks.append((shot.exercise, load_factors[shot.load], preset.duration_s, seed * 1000 + k, body, tissue, faces,
                      corner_face, corner_bary, rig, suit, detections, (seed * 1000 + k) * 100, [cameras_json], render,
                      pose_truth, detections_attrs))
    shots_meta = [None] * len(names)
    render_tasks, first = [], {}
    with create_store(out / "truth" / "truth.zarr", "truth", force=True,
                      attrs={**attrs, "shots": names, "fps": FPS}) as w:
        arrays = {}

        def target(name, shape, dtype="float32", chunk=32):
            if name not in arrays:
                arrays[name] = w.create_array(name, (len(names) * T,) + shape, chunks=(chunk,) + shape, dtype=dtype)
            return arrays[name]

        with log.progress("synth: shots' motions, truth and detections", total=len(tasks), unit="shots") as advance:
            for k, (true, (seen_rot, seen_root), result) in run_tasks(_shot_task, tasks, workers=workers):
                name, shot = names[k], protocol[names[k]]
                n = len(result["landmarks"])
                if n != T:
                    raise RuntimeError(f"shot {name}: {n} frames, {T} expected")
                shot_dir = out / "shots" / name
                bvh_format.write_bvh(shot_dir / "motion.bvh",
                                     bvh_format.motion_from_rotations(skeleton, seen_rot, seen_root, 1.0 / FPS))
                bvh_format.write_bvh(out / "truth/motions" / f"{name}.bvh",
                                     bvh_format.motion_from_rotations(skeleton, true.local_rotations,
                                                                      true.root_translation, 1.0 / FPS))
                pose6d = matrix_to_rot6d(true.local_rotations).astype(np.float32)
                root = np.asarray(true.root_translation, dtype=np.float32)
                rows = slice(int(offsets[k]), int(offsets[k + 1]))
                target("landmarks", (L, 3))[rows] = result["landmarks"]
                target("residuals", (L, 3))[rows] = result["residuals"]
                target("visible", (C, L), "bool", chunk=8)[rows] = result["visible"]
                target("pose6d", (J, 6))[rows] = pose6d
                target("root_translation", (3,))[rows] = root
                for key in [key for key in result if key in ("d_musc", "d_skin", "d_muscles")
                            or key.startswith("part_")]:
                    target(key, result[key].shape[1:])[rows] = result[key]
                meta = {"name": name, "exercise": shot.exercise, "round": shot.round, "load": shot.load,
                        "load_factor": load_factors[shot.load],
                        "split": "train" if name in SPLIT["train"] else "test", "frames": n,
                        "motion": f"shots/{name}/motion.bvh", "videos": f"shots/{name}/videos"}
                if not render:
                    meta["detections"] = f"shots/{name}/detections.zarr"
                shots_meta[k] = meta
                if k == 0:
                    first = {"d_skin": [result["d_skin"]], "visible": [result["visible"]], "pose6d": [pose6d],
                             "root": [root]}
                if render:
                    for c, camera in enumerate(rig):
                        render_tasks.append((shot_dir / "videos" / f"{camera.name}{preset.video_ext}",
                                             result["posed"], faces, atlas.face_uv, atlas_image, camera, FPS,
                                             preset.blur_sigma_px, preset.noise_sigma,
                                             (seed * 1000 + k) * 100 + c))
                advance()
        w.write("shot_offsets", offsets)
        w.write("load", np.array([m["load_factor"] for m in shots_meta]))
        for name, value in static.items():
            w.write(name, value)
        _write_part_sizes(w, arrays, corner_face, corner_bary, faces)
    return shots_meta, render_tasks, first


def _write_part_sizes(writer, arrays: dict, corner_face, corner_bary, faces) -> None:
    """The truth's named parts' sizes (attrs "parts", as synthetic.subject writes them), read back one part at a
    time, when the tissue model has named parts (synthetic.tissue.part_sizes)."""
    from soma_cli.synthetic import tissue as tissue_model

    names = [key[len("part_"):] for key in arrays if key.startswith("part_")]
    if not names or not hasattr(tissue_model, "part_sizes"):
        return
    sizes = [tissue_model.part_sizes({name: np.asarray(arrays[f"part_{name}"][:])}, corner_face, corner_bary, faces)
             for name in names]
    writer.attrs["parts"] = tissue_model.combine_part_sizes(sizes)
