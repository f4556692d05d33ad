"""`soma train` and `soma infer` through the real CLI, on a synthetic limb whose truth is known.

The template: test_model's 0.6 m 'arm' tube (64 vertices, muscle and bone layers as inward offsets at 4 and
2 cm, a root / elbow / wrist skeleton along x, 24 landmarks = 6 markers on the skin) and two individual
muscles bound to the muscle layer. Residual stores: random elbow flexion and wrist roll; the observed
landmarks are LBS(p_bind + planted bulge), the bulge a radial muscle thickening growing with sin^2(elbow),
and `soma_cli.body.residuals.shot_residuals` (what soma residuals runs) turns them into the store's arrays.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import run_soma
from test_model import at_markers, limb, planted_bulge

from soma_cli.formats.store import create_store, open_store

JOINTS = ["root", "elbow", "wrist"]
FRAMES = 48
FAST = ["--epochs", "3", "--batch-size", "32", "--lr", "1e-3", "--seed", "3"]
MUSCLES = ["biceps", "triceps"]


def run_together(*calls):
    """Run soma command lines at once (each CLI start imports torch for seconds; the machine has 2 cores)
    -> their CompletedProcess results, in order."""
    env = {**os.environ, "SOMA_NO_PROGRESS": "1"}
    started = []
    for args, stdin in calls:
        process = subprocess.Popen([sys.executable, "-m", "soma_cli", *map(str, args)], stdin=subprocess.PIPE,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        started.append((process, args, stdin))
    results = []
    for process, args, stdin in started:
        out, err = process.communicate(stdin or "", timeout=120)
        results.append(subprocess.CompletedProcess(args, process.returncode, out, err))
    return results


def one_line_error(result, *fragments):
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    assert result.stdout == ""
    lines = [line for line in result.stderr.strip().splitlines() if line]
    assert len(lines) == 1 and lines[0].startswith("soma: error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def manifest(result) -> dict:
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1, result.stdout
    return json.loads(lines[0])


def bind_world(canonical):
    from soma_cli.body.kinematics import forward_kinematics

    return forward_kinematics(canonical["joint_parents"], np.eye(3)[None, None].repeat(3, 1),
                              canonical["joint_offsets"][None])[0]


def write_canonical(path, canonical):
    """The limb as a canonical store, with two individual muscles under the upper arm's muscle layer."""
    faces = canonical["faces"]
    corners = faces[canonical["marker_face"]]
    bary = canonical["marker_bary"]
    p_bind = np.einsum("lk,lkc->lc", bary, canonical["skin"][corners])
    marker_weights = np.einsum("lk,lkj->lj", bary, canonical["skin_weights"][corners])
    rng = np.random.default_rng(4)
    bind_face = rng.integers(0, len(faces), 20)
    bind_bary = rng.dirichlet([1, 1, 1], 20)
    muscle_vertices = np.einsum("mk,mkc->mc", bind_bary, canonical["muscle"][faces[bind_face]]) * [1, 0.9, 0.9]
    local_faces = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 7, 8]])
    with create_store(path, "canonical", attrs={"joint_names": JOINTS, "muscle_names": MUSCLES}) as w:
        for name in ("skin", "muscle", "bone", "faces", "skin_weights", "joint_parents", "joint_offsets",
                     "marker_face", "marker_bary"):
            w.write(name, canonical[name])
        w.write("bind_transforms", bind_world(canonical))
        w.write("p_bind", p_bind)
        w.write("marker_weights", marker_weights)
        w.write("muscle_of", np.full(len(p_bind), -1))
        w.write("muscle_vertices", muscle_vertices)
        w.write("muscle_faces", np.concatenate([local_faces, local_faces + 1]))
        w.write("muscle_vertex_offsets", np.array([0, 10, 20]))
        w.write("muscle_face_offsets", np.array([0, 4, 8]))
        w.write("muscle_bind_face", bind_face)
        w.write("muscle_bind_bary", bind_bary)
        w.write("muscle_bind_offset", np.zeros((20, 3)))
    return p_bind, marker_weights


def limb_rotations(n_frames, seed):
    """Elbow flexion 0-90 deg about z, wrist roll; frame 0 is the bind pose. -> theta (T,), (T, 3, 3, 3)."""
    from soma_cli.body.rotations import axis_rotation

    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, np.pi / 2, n_frames)
    roll = rng.uniform(-0.5, 0.5, n_frames)
    theta[0] = roll[0] = 0.0
    local = np.tile(np.eye(3), (n_frames, 3, 1, 1))
    local[:, 1] = axis_rotation("Z", theta)
    local[:, 2] = axis_rotation("X", roll)
    return theta, local


def write_residuals(path, canonical, p_bind, marker_weights, seed, n_landmarks=None):
    """A residuals store of the planted bulge (0.3 mm noise, 20% missing), made as soma residuals makes it."""
    from soma_cli.body.kinematics import forward_kinematics
    from soma_cli.body.lbs import linear_blend_skinning, relative_transforms
    from soma_cli.body.residuals import rest_local_rotations, shot_residuals

    theta, local = limb_rotations(FRAMES, seed)
    translations = np.broadcast_to(canonical["joint_offsets"], (FRAMES, 3, 3)).astype(float)
    world = bind_world(canonical)
    truth = at_markers(canonical, planted_bulge(canonical, theta))
    rng = np.random.default_rng(seed + 100)
    transforms = relative_transforms(forward_kinematics(canonical["joint_parents"], local, translations), world)
    observed = linear_blend_skinning(p_bind + truth, marker_weights, transforms)
    observed += rng.normal(0, 0.0003, observed.shape)
    observed[rng.random(observed.shape[:2]) < 0.2] = np.nan
    chunk = shot_residuals(observed, local, translations, canonical["joint_parents"], world,
                           rest_local_rotations(canonical["joint_parents"], world), p_bind, marker_weights)
    keep = slice(None) if n_landmarks is None else slice(0, n_landmarks)
    with create_store(path, "residuals", attrs={"fps": 30.0, "shot": path.name.split(".")[0],
                                                "joint_names": JOINTS}) as w:
        for name in ("pose6d", "root_translation", "features", "transforms"):
            w.write(name, getattr(chunk, name), chunks=(16,) + getattr(chunk, name).shape[1:])
        w.write("delta", chunk.delta[:, keep], chunks=(16,) + chunk.delta[:, keep].shape[1:])
        w.write("mask", chunk.mask[:, keep], chunks=(16,) + chunk.mask[:, keep].shape[1:])
    return path


def write_motion(path, names=JOINTS, offsets=None, seed=9):
    from soma_cli.formats import bvh

    canonical = limb(8, 8, 24)
    _, local = limb_rotations(12, seed)
    skeleton = bvh.make_skeleton(names, canonical["joint_parents"],
                                 canonical["joint_offsets"] if offsets is None else offsets)
    bvh.write_bvh(path, bvh.motion_from_rotations(skeleton, local, np.zeros((12, 3)), 1 / 30))
    return path, local


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    folder = tmp_path_factory.mktemp("train")
    canonical = limb(8, 8, 24)
    p_bind, marker_weights = write_canonical(folder / "c.zarr", canonical)
    stores = {name: write_residuals(folder / f"{name}.residuals.zarr", canonical, p_bind, marker_weights, seed)
              for name, seed in (("r1", 1), ("r2", 2), ("held", 3))}
    other = write_residuals(folder / "other.residuals.zarr", canonical, p_bind, marker_weights, 4, n_landmarks=20)
    motion, local = write_motion(folder / "x.bvh")
    wrong, _ = write_motion(folder / "wrong.bvh", names=["root", "knee", "wrist"])
    write_canonical(folder / "c2.zarr", limb(8, 8, 24, seed=1))  # same mesh and skeleton, other markers
    return {"folder": folder, "canonical": canonical, "bind": folder / "c.zarr", **stores, "other": other,
            "motion": motion, "local": local, "wrong": wrong}


@pytest.fixture(scope="module")
def piped(data):
    """`soma train r1 r2 --bind c -o m ... | soma infer --motion x.bvh` (the model from the manifest)."""
    f = data["folder"]
    python = f"{sys.executable} -m soma_cli"
    pipe = (f"{python} train {data['r1']} {data['r2']} --bind {data['bind']} -o {f / 'm'} {' '.join(FAST)} | "
            f"{python} infer --motion {data['motion']} --bvh-units m --individual-muscles -o {f / 'p.predictions.zarr'}")
    result = subprocess.run(pipe, shell=True, capture_output=True, text=True, timeout=120,
                            env={**os.environ, "SOMA_NO_PROGRESS": "1"})
    return manifest(result)


def test_train_pipe_infer_writes_a_model_and_predictions(data, piped):
    import torch

    from soma_cli.body.lbs import linear_blend_skinning
    from soma_cli.model.checkpoint import load_model
    from soma_cli.model.inference import predict

    torch.set_num_threads(1)
    assert piped["kind"] == "predictions" and piped["frames"] == 12 and piped["vertices"] == 64
    model, config = load_model(data["folder"] / "m")
    assert config.architecture == "unet" and config.joint_names == JOINTS and config.n_features == 18
    history = config.training["history"]
    data_loss = [h["train"]["data"] for h in history]
    assert len(history) == 3 and data_loss[0] > data_loss[1] > data_loss[2] and data_loss[2] < 0.85 * data_loss[0], \
        data_loss
    assert config.training["canonical"] == str(data["bind"].resolve())
    assert sorted(p.name for p in (data["folder"] / "m" / "checkpoints").iterdir()) == ["epoch-0003"]

    store = open_store(piped["path"], "predictions")
    canonical = data["canonical"]
    d_musc, d_res, skin = store.read("d_musc"), store.read("d_res"), store.read("skin")
    assert np.abs(d_musc).max() > 1e-4  # the model learnt something: the checks below are not about zeros
    # frame 0 is the bind pose: posed skin = canonical skin + D_musc + D_res, bone = bone
    np.testing.assert_allclose(skin[0], canonical["skin"] + d_musc[0] + d_res[0], atol=1e-6)
    np.testing.assert_allclose(store.read("bone")[0], canonical["bone"], atol=1e-6)
    np.testing.assert_array_equal(store.read("faces"), canonical["faces"])
    # every frame: the model on the BVH's pose (features R - I, rest = identity; transforms by FK), skinned
    from soma_cli.body.kinematics import forward_kinematics
    from soma_cli.body.lbs import pose_features, relative_transforms

    local = data["local"]
    translations = np.broadcast_to(canonical["joint_offsets"], (12, 3, 3))
    transforms = relative_transforms(forward_kinematics(canonical["joint_parents"], local, translations),
                                     bind_world(canonical))
    expected = predict(model, pose_features(local), transforms, canonical, muscles=False)
    for name in ("d_musc", "d_res", "skin", "muscle", "bone"):
        np.testing.assert_allclose(store.read(name), expected[name], atol=2e-5, err_msg=name)
    np.testing.assert_allclose(skin, linear_blend_skinning(canonical["skin"] + d_musc + d_res,
                                                           canonical["skin_weights"], transforms), atol=2e-5)
    assert store.read("muscles").shape == (12, 20, 3)
    assert store.attrs["muscle_names"] == MUSCLES
    np.testing.assert_array_equal(store.read("muscle_vertex_offsets"), [0, 10, 20])


def test_resume_after_a_finished_epoch_equals_the_uninterrupted_run(data, piped):
    from safetensors.numpy import load_file

    f = data["folder"]
    args = [data["r1"], data["r2"], "--bind", data["bind"], "-o", f / "m2"]
    first = manifest(run_soma("train", *args, *FAST[:1], "1", *FAST[2:]))
    assert first["epochs"] == 1
    one_line_error(run_soma("train", *args, *FAST), "--resume")  # the folder holds a model
    record = manifest(run_soma("train", *args, *FAST, "--resume"))
    assert record["epochs"] == 3
    straight = load_file(str(f / "m" / "weights.safetensors"))
    resumed = load_file(str(f / "m2" / "weights.safetensors"))
    assert straight.keys() == resumed.keys()
    for name in straight:
        np.testing.assert_array_equal(straight[name], resumed[name], err_msg=name)


def test_mlp_and_linear_with_ablation_validation_and_stdin_inputs(data):
    f = data["folder"]
    stdin = "".join(json.dumps({"kind": "residuals", "path": str(data[k])}) + "\n" for k in ("r1", "r2"))
    stdin += json.dumps({"kind": "canonical", "path": str(data["bind"])}) + "\n"
    mlp, linear = map(manifest, run_together(
        (["train", "-o", f / "mlp", "--arch", "mlp", "--ablate", "bi-stretch", "--ablate", "vol", "--validation",
          data["held"], "--epochs", "2", "--batch-size", "32", "--lr", "1e-3"], stdin),
        (["train", data["r1"], "--bind", data["bind"], "-o", f / "lin", "--arch", "linear", "--lambda-data", "80",
          "--epochs", "2", "--batch-size", "32", "--lr", "1e-3"], None)))
    assert mlp["kind"] == "model" and mlp["epochs"] == 2 and mlp["ablation"] == "physics"
    assert mlp["frames"] == 2 * FRAMES and 0 < mlp["validation_marker_error_mm"] < 20
    config = json.loads((f / "mlp" / "config.json").read_text())
    assert config["architecture"] == "mlp" and config["ablation"] == "physics"
    weights = config["loss_weights"]
    assert weights["vol_muscle"] == weights["stretch_skin"] == weights["bi_muscle"] == 0.0
    assert weights["smooth_skin"] == 200.0 and weights["data"] == 5000.0 and weights["tang_skin"] == 0.1
    # the linear model is fitted in closed form: no steps, its ridge weight chosen on every fifth block of frames
    assert linear["steps"] == 0 and linear["converged"] is True and linear["loss"] == {}
    assert 0 < linear["validation_marker_error_mm"] < 20
    config = json.loads((f / "lin" / "config.json").read_text())
    assert config["architecture"] == "linear" and config["loss_weights"]["data"] == 80.0
    fit = config["training"]["fit"]
    assert fit["alpha"] in [float(a) for a in fit["validation_mm_by_alpha"]] and fit["chosen_on"].startswith("every")


def test_one_muscle(data, piped):
    f = data["folder"]
    out = f / "one.predictions.zarr"
    record = manifest(run_soma("infer", f / "m", "--motion", data["motion"], "--bvh-units", "m",
                               "--only-muscle", "triceps", "-o", out))
    assert record["muscles"] == ["triceps"] and record["muscle_vertices"] == 10
    store = open_store(out, "predictions")
    both = open_store(f / "p.predictions.zarr", "predictions")
    np.testing.assert_allclose(store.read("muscles"), both.read("muscles")[:, 10:], atol=1e-6)
    np.testing.assert_array_equal(store.read("muscle_faces"), np.array([[1, 2, 3], [3, 4, 5], [5, 6, 7], [7, 8, 9]]))


def test_bad_inputs_exit_2_with_one_line_and_no_output(data, piped):
    f = data["folder"]
    out = f / "bad.predictions.zarr"
    infer = ["infer", f / "m", "--bvh-units", "m", "-o", out, "--motion"]
    other_template, bad_ablation, wrong_skeleton, unknown_muscle, other_bind = run_together(
        (["train", data["r1"], data["other"], "--bind", data["bind"], "-o", f / "bad1"], None),
        (["train", data["r1"], "--bind", data["bind"], "-o", f / "bad2", "--ablate", "muscles"], None),
        ([*infer, data["wrong"]], None),
        ([*infer, data["motion"], "--only-muscle", "deltoid"], None),
        ([*infer, data["motion"], "--bind", f / "c2.zarr"], None))
    one_line_error(other_template, "other.residuals.zarr", "20 landmarks", "binds 24")
    one_line_error(bad_ablation, "--ablate 'muscles'", "physics")
    one_line_error(wrong_skeleton, "wrong.bvh", "'knee'", "'elbow'")
    one_line_error(unknown_muscle, "'deltoid'", "biceps, triceps")
    one_line_error(other_bind, "c2.zarr", "not the one the model was trained on")
    assert not (f / "bad1").exists() and not (f / "bad2").exists() and not out.exists()


def test_infer_retargets_a_motion_on_another_skeleton(data, piped):
    """The motion of x.bvh on a skeleton with other joint names (wrong.bvh, the same rotations): without
    --retarget it is refused with a hint; with --retarget and a joint map it gives the predictions of x.bvh
    (the same skeleton up to names: world bone directions kept, root scale 1) and records the mapping."""
    f = data["folder"]
    one_line_error(run_soma("infer", f / "m", "--motion", data["wrong"], "-o", f / "no.zarr"),
                   "wrong.bvh", "--retarget")
    joint_map = f / "map.json"
    joint_map.write_text(json.dumps(dict(zip(["root", "knee", "wrist"], JOINTS))))
    out = f / "retargeted.predictions.zarr"
    record = manifest(run_soma("infer", f / "m", "--motion", data["wrong"], "--retarget", "--joint-map", joint_map,
                               "--individual-muscles", "-o", out))
    assert record["frames"] == 12
    store, plain = open_store(out, "predictions"), open_store(piped["path"], "predictions")
    for name in ("skin", "muscle", "bone", "muscles"):
        np.testing.assert_allclose(store.read(name), plain.read(name), atol=1e-5, err_msg=name)
    assert store.attrs["retarget"]["pairs"] == [[a, b] for a, b in zip(["root", "knee", "wrist"], JOINTS)]
    one_line_error(run_soma("infer", f / "m", "--motion", data["motion"], "--joint-map", joint_map,
                            "-o", f / "no2.zarr"), "--joint-map is for --retarget")


def test_an_interrupted_infer_resumes_to_the_same_store(data, piped):
    """Batches of 4 of the motion's 12 frames: stopped after the first and resumed, the uninterrupted store and
    manifest; --resume with another --batch-size starts afresh."""
    from resume_checks import check_resume

    f = data["folder"]
    args = ["infer", f / "m", "--motion", data["motion"], "--bvh-units", "m", "--individual-muscles",
            "--batch-size", "4", "--device", "cpu"]
    check_resume(args, f / "resumed.predictions.zarr", tasks=1, kind="predictions", changed_args=["--batch-size", "3"])
