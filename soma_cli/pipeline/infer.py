"""The infer stage: a trained model + a BVH motion -> a predictions store (paper section 4.1), and the prediction
setup that soma export, figure and view share.

The maths is `soma_cli.model.inference` (LBS of the displaced layers, the individual-muscle transfer);
the pose features and joint transforms of the motion are computed as soma residuals computes them
(`soma_cli.body.residuals.shot_residuals`, with no landmarks), so a model sees at inference the inputs it
was trained on. The store is written one time chunk at a time, by a second thread while the next chunk is
computed; the float layers are compressed with Blosc LZ4 + byte shuffle, smaller than raw at a fraction of the
CPU of zarr's default Zstd, which would cost about as much as the networks (benchmarks/infer_speed.py).

Every input check that needs no torch (the model folder and its config file, the canonical store, the muscle
names, the BVH header and its skeleton) runs before torch is imported (seconds), so bad input fails at once.
The BVH's frames are read a chunk at a time (formats.bvh_stream), so memory does not grow with the motion's
length; a bad frame line found on the way fails the stage and leaves no store. With `resume`, each written
chunk is recorded in the partial store (formats.store.TaskLog) and a rerun with the same model, template,
motion and options predicts only the others.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from soma_cli.errors import InputError
from soma_cli.pipeline.motion import (DEFAULT_BVH_UNITS, DEFAULT_SKELETON_TOLERANCE_M, check_motion_on_bind_skeleton,
                                     metres_per_unit, plan_motion_retarget, retargeted_pose)
from soma_cli.runtime import log
from soma_cli.runtime.devices import DEFAULT_DEVICE, DEVICES
from soma_cli.runtime.devices import torch_device as torch_device_of
from soma_cli.runtime.memory import keep_freed_memory

DEFAULT_BATCH = 128
DEFAULT_THREADS = 1


def infer(model_dir: Path, motion: Path, out: Path | None = None, *, bind: Path | None = None, muscles: bool = False,
          muscle: str | None = None, bvh_units: str = DEFAULT_BVH_UNITS, retarget: bool = False,
          joint_map: Path | None = None, motion_up: str = "y", skeleton_tolerance: float = DEFAULT_SKELETON_TOLERANCE_M, batch_size: int = DEFAULT_BATCH,
          threads: int = DEFAULT_THREADS, device: str = DEFAULT_DEVICE, force: bool = False,
          resume: bool = False) -> dict:
    """Predict the layers of `motion` (a BVH on the bind skeleton, `bvh_units` a unit) with the model folder
    `model_dir` into the predictions store `out` (default: the motion's name with .predictions.zarr) ->
    the manifest (kind "predictions"). bind: the canonical store (default the one the model records);
    muscles/muscle: also move all individual muscles, or only the one named. retarget: the motion is on another
    skeleton (joint_map, motion_up: pipeline.motion.plan_motion_retarget; the subject's world is y up).
    resume: keep an interrupted run's partial store and continue it. InputError before any work
    when the inputs do not belong together; ComputeError (nothing kept) when a prediction is not finite."""
    from soma_cli.body import residuals as core
    from soma_cli.formats.bvh_stream import open_bvh_stream
    from soma_cli.formats.manifest import default_output
    from soma_cli.formats.store import create_store, resume_fingerprint

    # 1. Options, the template, the motion: every check that needs no torch, before any work.
    model_dir = Path(model_dir)
    out = Path(out) if out is not None else default_output(motion, "predictions")
    if out.exists() and not force:
        raise InputError(f"{out}: output exists; pass --force to replace it, or choose another --out")
    if device not in DEVICES:
        raise InputError(f"--device {device!r}: choose one of {', '.join(DEVICES)}")
    if joint_map is not None and not retarget:
        raise InputError("--joint-map is for --retarget; add --retarget")
    if str(motion_up).lower() not in ("x", "y", "z"):
        raise InputError(f"--motion-up {motion_up!r}: not an axis; use x, y or z")
    setup = prepare_template(model_dir, bind, muscles or muscle is not None, muscle)
    canonical, selected = setup.canonical, setup.selected
    stream = open_bvh_stream(motion)  # the frames are read a chunk at a time, as they are predicted
    units_m, units_note = metres_per_unit(stream.header, motion, bvh_units, setup.joint_names, setup.parents,
                              setup.bind_offsets, skeleton_tolerance)
    plan = retarget_record = None
    if retarget:
        plan, retarget_record = plan_motion_retarget(
            stream.header.scaled(units_m).skeleton, motion, joint_map, str(motion_up).lower(), "y",
            setup.joint_names, setup.parents, setup.bind_offsets, setup.bind_world)
    else:
        try:
            skeleton = check_motion_on_bind_skeleton(stream.header, motion, units_m, bvh_units, setup.joint_names,
                                                     setup.parents, setup.bind_offsets, skeleton_tolerance,
                                                     setup.canonical_path).skeleton
        except InputError as err:
            raise InputError(f"{err}; or pass --retarget to map it onto the subject's skeleton") from None
        root_axes = [k for k, axis in enumerate("XYZ") if f"{axis}position" in skeleton.channels[0]]

    # 2. The model (validating its config imports torch) against the template.
    check_model(setup)
    torch_device = torch_device_of(device)
    import torch
    from zarr.codecs import BloscCodec

    from soma_cli.model.checkpoint import load_model
    from soma_cli.model.inference import LAYER_KEYS

    torch.set_num_threads(threads)
    keep_freed_memory()
    model, _ = load_model(model_dir, device=torch_device)

    # 3. Pose and prediction, one time chunk of `batch_size` frames at a time; a chunk is written by the
    # background thread while the next is computed (at most two chunks' outputs are held).
    n_frames, n_vertices = stream.n_frames, int(canonical["skin"].shape[0])
    attrs = {"fps": stream.fps, "motion": str(motion), "bvh_units_m": units_m, "model": str(model_dir),
             "canonical": str(setup.canonical_path), "joint_names": setup.joint_names,
             "architecture": setup.config.architecture}
    if selected:
        attrs["muscle_names"] = selected["names"]
    if retarget_record is not None:
        attrs["retarget"] = retarget_record
    step = max(1, min(batch_size, n_frames))
    codecs = [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")]
    from soma_cli.model.checkpoint import CONFIG_FILE, WEIGHTS_FILE

    fingerprint = resume_fingerprint({**attrs, "step": step, "device": str(torch_device), "threads": threads},
                                     [model_dir / CONFIG_FILE, model_dir / WEIGHTS_FILE, setup.canonical_path, motion])
    with create_store(out, "predictions", force=force, resume=resume, inputs=[model_dir, setup.canonical_path, motion],
                      attrs=attrs, fingerprint=fingerprint) as writer, ThreadPoolExecutor(max_workers=1) as background:
        layers = {name: writer.create_array(name, (n_frames, n_vertices, 3), chunks=(step, n_vertices, 3),
                                            compressors=codecs)
                  for name in LAYER_KEYS}
        if selected:
            n_muscle = int(selected["arrays"]["muscle_vertices"].shape[0])
            layers["muscles"] = writer.create_array("muscles", (n_frames, n_muscle, 3), chunks=(step, n_muscle, 3),
                                                    compressors=codecs)
            writer.write("muscle_faces", selected["faces"])
            writer.write("muscle_vertex_offsets", selected["offsets"])
        writer.write("faces", canonical["faces"])

        finished = writer.task_log(-(-n_frames // step))  # one task a chunk of `step` frames
        if writer.resumed:
            log.info(f"{out}: resuming, {finished.n_tasks - len(finished.pending())} of {finished.n_tasks} tasks "
                     "already done")

        def write(frames: slice, outputs: dict) -> int:
            for name, array in layers.items():
                array[frames] = outputs[name]
            finished.finish(frames.start // step)
            return frames.stop - frames.start

        pending = None
        with log.progress("infer", total=n_frames, unit="frames") as advance:
            start = 0
            for raw in stream.chunks(step):  # to the file's end: a frame count that does not match is an error
                if start // step in finished.results:  # written by the run this one resumes
                    advance(raw.n_frames)
                    start += raw.n_frames
                    continue
                window = raw.scaled(units_m)
                if plan is None:
                    rotations = window.local_rotations()
                    translations = core.bind_local_translations(window.local_translations(), skeleton.offsets,
                                                                setup.bind_offsets, root_axes)
                else:
                    rotations, translations = retargeted_pose(plan, window.local_rotations(),
                                                              window.local_translations(), setup.bind_offsets)
                for frames, outputs in predict_poses(model, setup, rotations, translations,
                                                     batch_size=step, device=torch_device):
                    require_finite(outputs, start + frames.start, model_dir)
                    if pending is not None:
                        advance(pending.result())  # the previous write's error, if any, surfaces here
                    pending = background.submit(write, slice(start + frames.start, start + frames.stop), outputs)
                start += window.n_frames
            if pending is not None:
                advance(pending.result())
    if units_note:
        log.info(units_note)
    return dict(kind="predictions", path=str(out), frames=int(n_frames), vertices=int(n_vertices),
         muscle_vertices=int(layers["muscles"].shape[1]) if selected else 0,
         muscles=selected["names"] if selected else [])


@dataclass
class InferenceSetup:
    """The checked inputs of a prediction (what `prepare_inference` loads): the model folder and its config,
    the canonical store (path, arrays), its joint names, parents (J,), OFFSETs (J, 3) and bind transforms
    (J, 4, 4) in metres, the rest local rotations (J, 3, 3), the individual muscles to move (None, or
    `select_muscles`'s result) and the names of all the template's muscles. Shared by soma infer and soma
    export --model."""

    model_dir: Path
    config: object
    canonical_path: Path
    canonical: dict
    joint_names: list
    parents: object
    bind_offsets: object
    bind_world: object
    rest_rotations: object
    selected: Optional[dict]
    muscle_names: list

    @property
    def template(self) -> dict:
        """The canonical arrays the model runs on (the chosen muscles' binding in place of all muscles')."""
        return dict(self.canonical, **self.selected["arrays"]) if self.selected else self.canonical


def prepare_inference(model_dir: Path, bind: Optional[Path], with_muscles: bool,
                      muscle: Optional[str]) -> InferenceSetup:
    """Load and check a model's config and its canonical template (the digest, the joints, the muscles):
    InputError on any mismatch, before any work. `prepare_template` then `check_model`."""
    setup = prepare_template(model_dir, bind, with_muscles, muscle)
    check_model(setup)
    return setup


def prepare_template(model_dir: Path, bind: Optional[Path], with_muscles: bool,
                     muscle: Optional[str]) -> InferenceSetup:
    """The checks and loading that need no torch: the model folder and its config file (parsed, not yet
    validated), the canonical store (`bind`, else the one the model records) and the muscles to move
    -> an InferenceSetup whose config is None until `check_model`."""
    import numpy as np

    from soma_cli.body import residuals as core
    from soma_cli.formats.residual_source import canonical_arrays
    from soma_cli.formats.store import open_store

    record = model_record(model_dir)
    canonical_path = bind or recorded_canonical(record, model_dir)
    canonical_store = open_store(canonical_path, "canonical")
    canonical = canonical_arrays(canonical_store)
    joint_names = list(canonical_store.attrs["joint_names"])
    muscle_names = list(canonical_store.attrs.get("muscle_names") or [])
    selected = select_muscles(canonical, muscle_names, muscle, canonical_path) if with_muscles else None
    parents = canonical["joint_parents"].astype(np.int64)
    bind_world = canonical["bind_transforms"].astype(np.float64)
    return InferenceSetup(model_dir, None, Path(canonical_path), canonical, joint_names, parents,
                          canonical["joint_offsets"].astype(np.float64), bind_world,
                          core.rest_local_rotations(parents, bind_world), selected, muscle_names)


def check_model(setup: InferenceSetup) -> None:
    """Validate the model's config (load_config; imports torch) against the template: the digest and the
    joints; InputError on a mismatch. Sets setup.config."""
    from soma_cli.model.checkpoint import check_canonical, load_config

    config = load_config(setup.model_dir)
    check_canonical(config, setup.canonical, str(setup.canonical_path))
    if setup.joint_names != list(config.joint_names):
        raise InputError(f"{setup.canonical_path}: joints {setup.joint_names} are not the model's "
                         f"{config.joint_names}")
    setup.config = config


def model_record(model_dir: Path) -> dict:
    """The model folder's config file parsed as JSON, not yet validated (load_config does that, with
    torch): enough to find the recorded canonical store. InputError when the folder or the file is missing
    or the file is not a JSON object."""
    from soma_cli.model.checkpoint import CONFIG_FILE, _read_json

    if not model_dir.is_dir():
        raise InputError(f"{model_dir}: no such model folder; give the folder soma train wrote (its -o)")
    path = model_dir / CONFIG_FILE
    if not path.is_file():
        raise InputError(f"{model_dir}: not a model folder (no {CONFIG_FILE}); give the folder soma train wrote "
                         "(its -o)")
    record = _read_json(path)
    if not isinstance(record, dict):
        raise InputError(f"{path}: not a soma model config (not a JSON object)")
    return record


def predict_poses(model, setup: InferenceSetup, local_rotations, local_translations, *, batch_size: int, device):
    """The model on S frames of a motion on the bind skeleton: local_rotations (S, J, 3, 3), local_translations
    (S, J, 3) metres (bind OFFSETs, the root's translation) -> yields (frame slice, outputs) as
    `model.inference.predict_batches`, with the pose features and joint transforms soma residuals computes."""
    import numpy as np

    from soma_cli.body import residuals as core
    from soma_cli.model.inference import predict_batches

    n_joints = len(setup.parents)
    pose = core.shot_residuals(np.zeros((len(local_rotations), 0, 3)), local_rotations, local_translations,
                               setup.parents, setup.bind_world, setup.rest_rotations, np.zeros((0, 3)),
                               np.zeros((0, n_joints)))
    yield from predict_batches(model, pose.features, pose.transforms, setup.template, batch_size=batch_size,
                               device=device, muscles=bool(setup.selected))


def require_finite(outputs: dict, first_frame: int, source, names=None) -> None:
    """ComputeError unless every value of the chosen `outputs` arrays (frames first, from frame `first_frame`)
    is finite: a NaN or an infinity in a mesh is never written (a weights file that is damaged but parses, a
    pose far outside the training data, a store of an older soma)."""
    import numpy as np

    from soma_cli.errors import ComputeError

    for name in names if names is not None else sorted(outputs):
        values = np.asarray(outputs[name])
        finite = np.isfinite(values)
        if not finite.all():
            bad = np.flatnonzero(~finite.reshape(len(values), -1).all(axis=1))
            raise ComputeError(f"{source}: {name} of frame {first_frame + int(bad[0])} is not finite "
                               f"({int((~finite).sum())} NaN or infinite values in frames {first_frame + int(bad[0])}-"
                               f"{first_frame + int(bad[-1])}); nothing was written; check the model (soma eval) "
                               "and the motion")


def recorded_canonical(config, model_dir: Path) -> Path:
    """The canonical store the model records: `config` a ModelConfig or its parsed JSON (`model_record`)."""
    training = config.get("training") if isinstance(config, dict) else config.training
    return canonical_on_record(training.get("canonical") if isinstance(training, dict) else None, model_dir,
                               "the model", "it was trained on")


def canonical_on_record(recorded, owner: Path, what: str, how: str) -> Path:
    """The canonical store `recorded` (a path string, or anything else when none is recorded) by `owner` (`what`
    it is; the store is the one `how` it came from), which must still exist: else the InputError asking for
    --bind."""
    if not isinstance(recorded, str) or not recorded:
        raise InputError(f"{owner}: {what} records no canonical store; pass --bind CANONICAL.zarr")
    path = Path(recorded)
    if not path.exists():
        raise InputError(f"{owner}: the canonical store {how}, {path}, is gone; pass --bind "
                         "CANONICAL.zarr (the same template, elsewhere)")
    return path


def select_muscles(canonical: dict, names: list[str], only: str | None, source: Path) -> dict:
    """The individual muscles to move -> {"names", "arrays" (muscle_vertices, muscle_bind_face,
    muscle_bind_bary of those muscles), "faces" (local to each muscle), "offsets" (vertex ranges, K+1)}."""
    import numpy as np

    from soma_cli.model.inference import has_individual_muscles

    if not has_individual_muscles(canonical) or "muscle_vertex_offsets" not in canonical:
        raise InputError(f"{source}: the template has no individual muscles bound (rerun soma bind with the "
                         "atlas's muscles), so --individual-muscles/--only-muscle cannot be done")
    vertex_offsets = np.asarray(canonical["muscle_vertex_offsets"], np.int64)
    face_offsets = np.asarray(canonical.get("muscle_face_offsets", np.zeros(len(vertex_offsets))), np.int64)
    if len(names) != len(vertex_offsets) - 1:
        raise InputError(f"{source}: {len(names)} muscle names for {len(vertex_offsets) - 1} muscles; rerun soma bind")
    keep = list(range(len(names)))
    if only is not None:
        if only not in names:
            raise InputError(f"--only-muscle {only!r}: not a muscle of {source}; its muscles are {', '.join(names)}")
        keep = [names.index(only)]
    vertices = np.concatenate([np.arange(vertex_offsets[k], vertex_offsets[k + 1]) for k in keep])
    faces = np.concatenate([np.asarray(canonical["muscle_faces"])[face_offsets[k]:face_offsets[k + 1]]
                            for k in keep]) if "muscle_faces" in canonical else np.zeros((0, 3), np.int32)
    sizes = [int(vertex_offsets[k + 1] - vertex_offsets[k]) for k in keep]
    return {"names": [names[k] for k in keep],
            "arrays": {"muscle_vertices": canonical["muscle_vertices"][vertices],
                       "muscle_bind_face": canonical["muscle_bind_face"][vertices],
                       "muscle_bind_bary": canonical["muscle_bind_bary"][vertices]},
            "faces": np.asarray(faces, np.int32), "offsets": np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)}
