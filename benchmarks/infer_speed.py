"""`soma infer` throughput at full size: frames/s into a predictions store, and of the computation alone.

    .venv/bin/python benchmarks/infer_speed.py [--frames N] [--repeats N] [--threads 1,2] [--work DIR]

The template is the full MakeHuman body of `soma synth` (`synthetic.body.load_body()`: 12,262 vertices,
24,520 faces, 31 joints) with muscle and bone layers as inward offsets of 1 and 2 cm along the vertex
normals (nothing is rendered; the layers' shape does not change the cost). The model is the paper's U-Net
(widths 512, 1024, 1024) with seeded random weights, its output layers drawn so that the displacements are
millimetres (an untrained model predicts zeros, which is not what is being timed). The motion is a seeded
`soma synth` squats shot on the body's skeleton (25 fps, --frames frames), written as BVH in metres.

Rows, for each torch thread count of --threads (best of --repeats rounds, the rows interleaved within each
round so that a change in the machine's load hits them alike):
- "soma infer, end to end": the `soma infer` command in this process (torch already imported): reading the
  model, the template and the BVH, forward kinematics and pose features, the networks, LBS of the three
  layers and writing the predictions store (by a second thread);
- "soma infer, new process (once)": the same as `python -m soma_cli infer`, interpreter start and imports
  included, run once after the rounds;
- "predict_batches (compute)": `soma_cli.model.inference.predict_batches` alone on precomputed features and
  transforms, the numpy outputs produced but not stored;
- "reference (compute)": the straightforward formulation soma infer used before: per batch the model, then
  one `body.lbs.linear_blend_skinning` call per layer (the blended transforms computed three times, the
  LBS on (frames, N, 3) memory).
soma infer keeps the memory it frees for reuse (soma_cli.runtime.memory.keep_freed_memory, a process-wide
setting): from the first end-to-end row on, every row of this process runs with it, the reference too.
Each row gives wall seconds and frames/s, and CPU seconds (of this process or the child, all threads) and
frames per CPU second: on a 2-core machine shared with other work, the wall clock measures the others'
load as much as soma, while frames per CPU second of one thread is what an idle core would give.

Individual muscles are excluded (the issue's target is for the layers: >= 200 frames/s into a predictions
store on this machine's CPU); the last lines print the ratios to it and to the reference.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_FPS = 200.0
MUSCLE_DEPTH_M = 0.01
BONE_DEPTH_M = 0.02


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (N, 3)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    face_normals = np.cross(b - a, c - a)
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], face_normals)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def body_template(n_vertices: int | None = None, n_markers: int = 200, seed: int = 0) -> dict:
    """Canonical-store arrays of the synthetic body (module docstring; n_vertices None: the full mesh, else
    decimated as soma synth's presets do): layers, weights, skeleton, and `n_markers` bound markers (4
    landmarks each) at random points of random skin faces."""
    from soma_cli.synthetic.body import load_body

    body = load_body(n_vertices)
    normals = vertex_normals(body.vertices, body.faces)
    rng = np.random.default_rng(seed)
    n_landmarks = 4 * n_markers
    marker_face = rng.integers(0, len(body.faces), n_landmarks)
    marker_bary = rng.dirichlet([2, 2, 2], n_landmarks)
    corners = body.faces[marker_face]
    return {
        "skin": body.vertices, "muscle": body.vertices - MUSCLE_DEPTH_M * normals,
        "bone": body.vertices - BONE_DEPTH_M * normals, "faces": body.faces, "skin_weights": body.weights,
        "joint_parents": body.parents, "joint_offsets": body.offsets, "bind_transforms": body.bind_world,
        "marker_face": marker_face, "marker_bary": marker_bary,
        "p_bind": np.einsum("lk,lkc->lc", marker_bary, body.vertices[corners]),
        "marker_weights": np.einsum("lk,lkj->lj", marker_bary, body.weights[corners]),
        "muscle_of": np.full(n_landmarks, -1),
        "joint_names": list(body.joint_names),
    }


def random_model(template: dict, seed: int = 0, architecture: str = "unet"):
    """A SomaModel for the template with seeded random weights (output layers ~ N(0, 0.05) mm per unit),
    and its ModelConfig."""
    import torch

    from soma_cli.formats.store import SCHEMAS
    from soma_cli.model import checkpoint

    arrays = {k: v for k, v in template.items() if k in SCHEMAS["canonical"].arrays}
    names = template["joint_names"]
    config = checkpoint.ModelConfig(architecture, 9 * (len(names) - 1), int(template["skin"].shape[0]), names,
                                    checkpoint.canonical_digest(arrays))
    model = checkpoint.build_model(config, seed=seed)
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for network in (model.muscle, model.skin_residual):
            network.head.weight.copy_(torch.randn(network.head.weight.shape, generator=generator) * 0.05)
    return model.eval(), config


def squats(template: dict, n_frames: int, seed: int = 0):
    """A seeded soma synth squats shot of `n_frames` frames (25 fps) on the template's skeleton ->
    (formats.bvh Skeleton, synthetic.motions ExerciseMotion)."""
    from soma_cli.formats import bvh
    from soma_cli.synthetic.motions import FPS, make_motion

    skeleton = bvh.make_skeleton(template["joint_names"], template["joint_parents"], template["joint_offsets"])
    return skeleton, make_motion("squats", skeleton, duration_s=n_frames / FPS, fps=FPS, seed=seed)


def squats_pose(template: dict, n_frames: int, seed: int = 0):
    """Pose features (T, P) and transforms relative to the bind pose (T, J, 4, 4) of `squats`, as soma
    residuals and soma infer compute them."""
    from soma_cli.body import residuals as core

    _, shot = squats(template, n_frames, seed)
    parents = np.asarray(template["joint_parents"], np.int64)
    bind_world = np.asarray(template["bind_transforms"], np.float64)
    translations = np.broadcast_to(np.asarray(template["joint_offsets"], np.float64),
                                   shot.local_rotations.shape[:2] + (3,)).copy()
    translations[:, 0] = shot.root_translation
    pose = core.shot_residuals(np.zeros((len(translations), 0, 3)), shot.local_rotations, translations, parents,
                               bind_world, core.rest_local_rotations(parents, bind_world), np.zeros((0, 3)),
                               np.zeros((0, len(parents))))
    return pose.features, pose.transforms


def write_inputs(folder: Path, template: dict, n_frames: int, seed: int = 0) -> dict:
    """The canonical store, the model folder and a squats BVH (metres) of `n_frames` frames in `folder`."""
    from soma_cli.formats import bvh
    from soma_cli.formats.store import SCHEMAS, create_store
    from soma_cli.model import checkpoint

    canonical = folder / "canonical.zarr"
    with create_store(canonical, "canonical", force=True, attrs={"joint_names": template["joint_names"],
                                                                "muscle_names": []}) as w:
        for name in template:
            if name in SCHEMAS["canonical"].arrays:
                w.write(name, template[name])
    model, config = random_model(template, seed)
    config.training = {"canonical": str(canonical.resolve())}
    checkpoint.save_model(folder / "model", model, config)
    skeleton, shot = squats(template, n_frames, seed)
    motion = folder / "squats.bvh"
    bvh.write_bvh(motion, bvh.motion_from_rotations(skeleton, shot.local_rotations, shot.root_translation,
                                                    1 / shot.fps))
    return {"canonical": canonical, "model": folder / "model", "motion": motion, "n_frames": len(shot.local_rotations)}


def reference_predict(model, features, transforms, canonical: dict, batch_size: int = 128):
    """The formulation `soma infer` used before: the model, then one linear_blend_skinning call per layer."""
    import torch

    from soma_cli.body.lbs import linear_blend_skinning

    skin, muscle, bone, weights = (torch.as_tensor(np.asarray(canonical[k]), dtype=torch.float32)
                                   for k in ("skin", "muscle", "bone", "skin_weights"))
    with torch.inference_mode():
        for start in range(0, len(features), batch_size):
            frames = slice(start, min(start + batch_size, len(features)))
            pose = torch.as_tensor(transforms[frames], dtype=torch.float32)
            d_musc, d_res = model(torch.as_tensor(features[frames], dtype=torch.float32))
            out = {"d_musc": d_musc, "d_res": d_res,
                   "skin": linear_blend_skinning(skin + d_musc + d_res, weights, pose),
                   "muscle": linear_blend_skinning(muscle + d_musc, weights, pose),
                   "bone": linear_blend_skinning(bone, weights, pose)}
            yield frames, {k: np.ascontiguousarray(v.numpy()) for k, v in out.items()}


def run_infer_command(paths: dict, out: Path, threads: int) -> None:
    """`soma infer MODEL --motion M --bvh-units m -o OUT --force` in this process: the one call the command
    makes, soma_cli.pipeline.infer.infer (its manifest is not printed)."""
    from soma_cli.pipeline.infer import infer

    infer(paths["model"], paths["motion"], out, bvh_units="m", skeleton_tolerance=0.001, batch_size=128,
          threads=threads, device="cpu", force=True)


def timed(function) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process, all threads) of one call."""
    wall, cpu = time.perf_counter(), time.process_time()
    function()
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=1000, help="frames of the motion (default 1000, 40 s)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", default="1,2", help="torch thread counts to run, comma-separated (default 1,2)")
    parser.add_argument("--work", type=Path, default=None, help="folder for the inputs and the store (default: a "
                                                                "temporary folder)")
    args = parser.parse_args()
    os.environ.setdefault("SOMA_NO_PROGRESS", "1")
    import torch

    from soma_cli.commands.infer import DEFAULT_THREADS
    from soma_cli.model.inference import predict_batches

    thread_counts = [int(t) for t in args.threads.split(",")]
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        folder = Path(tmp)
        started = time.perf_counter()
        template = body_template()
        paths = write_inputs(folder, template, args.frames)
        n_frames, n_vertices = paths["n_frames"], template["skin"].shape[0]
        print(f"inputs: {n_vertices} vertices, {len(template['faces'])} faces, {len(template['joint_names'])} "
              f"joints, {n_frames} frames (built in {time.perf_counter() - started:.0f} s); {os.cpu_count()} CPUs, "
              f"load average {os.getloadavg()[0]:.1f}; soma infer's default --threads {DEFAULT_THREADS}")
        features, transforms = squats_pose(template, n_frames)
        model, _ = random_model(template)
        out = folder / "squats.predictions.zarr"

        def compute(predict):
            def run():
                for _frames, outputs in predict(model, features, transforms, template):
                    assert outputs["skin"].dtype == np.float32
            return run

        rows = []
        for threads in thread_counts:
            rows += [("soma infer, end to end", threads, lambda t=threads: run_infer_command(paths, out, t)),
                     ("predict_batches (compute)", threads,
                      compute(lambda *a: predict_batches(*a, muscles=False))),
                     ("reference (compute)", threads, compute(reference_predict))]
        best = {(name, threads): (np.inf, np.inf) for name, threads, _ in rows}
        for _ in range(args.repeats):
            for name, threads, function in rows:
                torch.set_num_threads(threads)
                wall, cpu = timed(function)
                if wall < best[name, threads][0]:
                    best[name, threads] = (wall, cpu)
        env = {**os.environ, "SOMA_NO_PROGRESS": "1"}
        for threads in thread_counts:
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            wall = time.perf_counter()
            subprocess.run([sys.executable, "-m", "soma_cli", "infer", str(paths["model"]), "--motion",
                            str(paths["motion"]), "--bvh-units", "m", "-o", str(out), "--force", "--threads",
                            str(threads)], check=True, stdout=subprocess.DEVNULL, env=env)
            wall = time.perf_counter() - wall
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            best["soma infer, new process (once)", threads] = (
                wall, after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
        store_mb = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 1e6
        raw_mb = 5 * n_frames * n_vertices * 3 * 4 / 1e6

    order = ("soma infer, end to end", "soma infer, new process (once)", "predict_batches (compute)",
             "reference (compute)")
    print(f"\nbest of {args.repeats} interleaved rounds; frames/CPU-s = frames per CPU second of the process "
          "(all its threads)\n")
    header = f"{'':<32} {'threads':>7} {'wall s':>7} {'CPU s':>7} {'frames/s':>9} {'frames/CPU-s':>13}"
    print(header)
    print("-" * len(header))
    for name in order:
        for threads in thread_counts:
            wall, cpu = best[name, threads]
            print(f"{name:<32} {threads:>7} {wall:>7.2f} {cpu:>7.2f} {n_frames / wall:>9.1f} {n_frames / cpu:>13.1f}")
    print(f"\npredictions store: {store_mb:.0f} MB for {n_frames} frames ({raw_mb / store_mb:.2f}x smaller than raw "
          "float32)")
    for threads in thread_counts:
        fps = {name: n_frames / best[name, threads][0] for name in order}
        print(f"threads {threads}: end to end / {TARGET_FPS:.0f} frames/s target {fps[order[0]] / TARGET_FPS:6.2f}x; "
              f"compute / target {fps[order[2]] / TARGET_FPS:6.2f}x; compute / reference "
              f"{fps[order[2]] / fps[order[3]]:6.2f}x")


if __name__ == "__main__":
    main()
