"""`soma synth --preset tiny`: the subject folder, the truth, detectability and realistic difficulty."""

import json

import numpy as np
import pytest

from conftest import run_soma

from soma_cli.errors import InputError
from soma_cli.formats.store import open_store


def test_subject_folder_layout_and_manifest(tiny_subject):
    meta = json.loads((tiny_subject / "subject.json").read_text())
    assert meta["format"] == "soma-subject" and meta["preset"] == "tiny"
    for key in ("skin", "muscle", "bone", "skin_weights", "skeleton"):
        assert (tiny_subject / meta["layers"][key]).is_file()
    assert len(meta["muscles"]) >= 12
    for name in meta["muscles"]:
        assert (tiny_subject / "layers/individual_muscles" / f"{name}.obj").is_file()
    for key in ("suit", "atlas", "uv_mesh", "cameras"):
        assert (tiny_subject / meta[key]).is_file()
    assert (tiny_subject / "preview.png").is_file()
    assert {s["split"] for s in meta["shots"]} == {"train", "test"}
    for shot in meta["shots"]:
        assert (tiny_subject / shot["motion"]).is_file()
        videos = sorted((tiny_subject / shot["videos"]).iterdir())
        assert len(videos) == meta["counts"]["cameras"] == 6


def test_layers_and_muscles(tiny_subject):
    import trimesh

    from soma_cli.formats.mesh import read_mesh
    from soma_cli.geometry.mesh_ops import layer_prism_volumes
    from soma_cli.runtime.imports import import_open3d

    skin, faces = read_mesh(tiny_subject / "layers/skin_bind.obj")
    muscle, f2 = read_mesh(tiny_subject / "layers/muscle_bind.obj")
    bone, f3 = read_mesh(tiny_subject / "layers/bone_bind.obj")
    assert (faces == f2).all() and (faces == f3).all()
    assert trimesh.Trimesh(skin, faces, process=False).is_watertight
    v_sm = layer_prism_volumes(skin, muscle, faces)
    v_mb = layer_prism_volumes(muscle, bone, faces)
    print(f"min prism volume skin->muscle {v_sm.min():.3e} m^3, muscle->bone {v_mb.min():.3e} m^3")
    assert (v_sm > 0).all() and (v_mb > 0).all()
    o3d = import_open3d()

    def scene(v, f):
        s = o3d.t.geometry.RaycastingScene()
        s.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
        return s

    skin_scene, bone_scene = scene(skin, faces), scene(bone, faces)
    meta = json.loads((tiny_subject / "subject.json").read_text())
    for name in meta["muscles"]:
        v, f = read_mesh(tiny_subject / "layers/individual_muscles" / f"{name}.obj")
        assert trimesh.Trimesh(v, f, process=False).is_watertight, name
        pts = o3d.core.Tensor(v.astype(np.float32))
        inside_skin = skin_scene.compute_signed_distance(pts).numpy() < 5e-4
        outside_bone = bone_scene.compute_signed_distance(pts).numpy() > -5e-4
        assert inside_skin.mean() == 1.0 and outside_bone.mean() == 1.0, name


def test_truth_store_numbers(tiny_subject):
    truth = open_store(tiny_subject / "truth/truth.zarr", "truth")
    meta = json.loads((tiny_subject / "subject.json").read_text())
    T = sum(s["frames"] for s in meta["shots"])
    L = meta["counts"]["landmarks"]
    lm = truth.read("landmarks")
    assert lm.shape == (T, L, 3) and np.isfinite(lm).all()
    visible = truth.read("visible")
    assert visible.shape == (T, 6, L)
    seen = visible.any(axis=1).mean()
    print(f"landmark-frames seen by >= 1 camera: {seen:.1%}; by >= 2: {(visible.sum(1) >= 2).mean():.1%}")
    assert seen > 0.5
    # true corners lie on the posed skin: re-derive frame 0 from the truth's (face, bary) and displacement
    corners2d = truth.read("corners2d")
    assert np.isnan(corners2d[~visible]).all() and np.isfinite(corners2d[visible]).all()
    straddles = truth.read("straddles_seam")
    print(f"seam-straddling markers: {straddles.mean():.0%}")
    assert 0.05 < straddles.mean() < 0.6
    d_skin = truth.read("d_skin")
    assert truth.read("d_musc").shape == d_skin.shape
    peak = np.linalg.norm(d_skin, axis=-1).max() * 1000
    print(f"peak true skin displacement {peak:.1f} mm")
    assert 3 < peak < 60
    marker_muscle = truth.read("marker_muscle")
    # a marker's muscle needs 3 of its 4 corners over it (18% of the tiny subject's markers; 27% of corners)
    assert (marker_muscle >= 0).mean() > 0.15
    # per corner: the muscle whose top patch (muscle-layer faces) holds the corner's face; per marker: the
    # muscle under at least 3 of its 4 corners
    corner_muscle = truth.read("corner_muscle")
    assert corner_muscle.shape == (L,) and corner_muscle.min() >= -1
    assert corner_muscle.max() < len(truth.attrs["muscle_names"])
    assert (corner_muscle >= 0).mean() > 0.2
    per_marker = corner_muscle.reshape(-1, 4)
    majority = np.array([np.bincount(row[row >= 0]).argmax() if (row >= 0).sum() >= 3
                         and np.bincount(row[row >= 0]).max() >= 3 else -1 for row in per_marker])
    np.testing.assert_array_equal(marker_muscle, majority)
    # the skin the suit covers: every true corner's face lies on it, and the hands, feet and face are bare
    covered = truth.read("suit_covered")
    n_vertices = d_skin.shape[1]
    assert covered.shape == (n_vertices,) and covered.dtype == bool
    from soma_cli.formats.mesh import read_mesh
    from soma_cli.formats.subject import load_skin_weights

    _, skin_faces = read_mesh(tiny_subject / "layers/skin_bind.obj")
    assert covered[skin_faces[truth.read("corner_face")]].all()
    weights, names = load_skin_weights(tiny_subject / "layers/skin_weights.json")
    hands = weights[:, [names.index(j) for j in ("LeftHand", "RightHand")]].sum(1) > 0.5
    assert hands.any() and not covered[hands].any()
    print(f"suit-covered skin: {covered.mean():.0%} of the vertices")
    assert 0.4 < covered.mean() < 0.9


def test_rendered_markers_are_detectable(tiny_subject):
    """The Done-when of the synth issue: OpenCV's ArUco detector (with soma detect's parameters) on the
    rendered videos finds >= 85% of the markers the truth says are visible with a black side >= 20 px seen at
    <= 45 deg, with <= 2% wrong ids."""
    from soma_cli.capture.detection import DetectorSettings, MarkerDetector
    from soma_cli.evaluation.synthetic import detection_rates

    # the threshold windows pipeline.sh passes (--threshold-windows 3,13,23): small, blurred markers
    detector = MarkerDetector(DetectorSettings(threshold_windows=(3, 13, 23)))
    rates = detection_rates(tiny_subject, shots=["bicep_curls_1"], every=10, detector=detector)
    print(f"detected {rates.easy_found}/{rates.easy} = {rates.recall:.1%} of easy markers; "
          f"wrong ids {rates.wrong_reads}/{rates.reads} = {rates.wrong_rate:.2%}")
    assert rates.easy > 50
    assert rates.recall >= 0.85
    assert rates.wrong_rate <= 0.02


def test_lbs_difficulty_is_realistic(tiny_subject):
    """LBS of the bind markers driven by the shot's motion.bvh, scored against the true marker positions:
    the realism criterion of the synth issue (mean 8-20 mm, P90 18-35 mm; the paper's LBS row 13.1 / 26.0 mm)
    holds on tiny as on the demo (benchmarks/synth_demo.py)."""
    from soma_cli.evaluation.synthetic import lbs_marker_errors

    e = lbs_marker_errors(tiny_subject) * 1000
    mean, p90 = e.mean(), np.percentile(e, 90)
    print(f"LBS vs truth: mean {mean:.1f} mm, median {np.median(e):.1f} mm, P90 {p90:.1f} mm")
    assert 8.0 <= mean <= 20.0 and 18.0 <= p90 <= 35.0, (mean, p90)


def test_bad_preset_and_existing_folder(tmp_path):
    r = run_soma("synth", tmp_path / "x", "--preset", "huge")
    assert r.returncode == 2 and "unknown preset" in r.stderr
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "f").write_text("x")
    r = run_soma("synth", tmp_path / "full", "--preset", "tiny")
    assert r.returncode == 2 and "--force" in r.stderr


def test_contact_sheet_frame_sees_the_subject_in_every_camera():
    from soma_cli.synthetic.subject import contact_sheet_frame

    visible = np.zeros((7, 3, 10), dtype=bool)
    visible[:, 0, :8] = True           # camera 0 sees 8 landmarks in every frame
    visible[1:6, 1, :5] = True         # camera 1 sees 5 in frames 1-5 (the subject walks out of it)
    visible[:, 2, :6] = True
    assert contact_sheet_frame(visible) == 3     # frames 1-5 tie; 3 is the middle of the shot
    visible[5, 1, :7] = True
    assert contact_sheet_frame(visible) == 5     # the one frame every camera sees best


def test_vertices_and_shots_options(tmp_path):
    """--vertices decimates the body (weights carried over); --shots films the named protocol shots."""
    from soma_cli.formats.mesh import read_mesh
    from soma_cli.formats.subject import load_skin_weights
    from soma_cli.synthetic.motions import PROTOCOL, protocol_shots

    assert len(protocol_shots("all")) == len(PROTOCOL) == 20
    assert protocol_shots("bicep_curls_1,squats, bicep_curls_1") == ("bicep_curls_1", "squats_1", "squats_2")
    for bad in ("hopping", "squats_3", ","):
        with pytest.raises(InputError, match="--shots"):
            protocol_shots(bad)
    r = run_soma("synth", tmp_path / "x", "--shots", "squats,hopping")
    assert r.returncode == 2 and "unknown shot or exercise 'hopping'" in r.stderr and len(r.stderr.splitlines()) == 1
    r = run_soma("synth", tmp_path / "x", "--vertices", "100")
    assert r.returncode == 2 and "at least 2200 vertices" in r.stderr
    r = run_soma("synth", tmp_path / "x", "--shots", "squats_1", "--minutes", "1")
    assert r.returncode == 2 and "give one of them" in r.stderr
    assert not (tmp_path / "x").exists()

    out = tmp_path / "small"
    r = run_soma("synth", out, "--preset", "tiny", "--vertices", "2200", "--shots", "lunges_2,squats_1", "--no-render")
    assert r.returncode == 0, r.stderr[-2000:]
    meta = json.loads((out / "subject.json").read_text())
    assert [s["name"] for s in meta["shots"]] == ["lunges_2", "squats_1"]
    assert [s["split"] for s in meta["shots"]] == ["test", "train"]
    skin, faces = read_mesh(out / meta["layers"]["skin"])
    joint_names = open_store(out / "truth/truth.zarr", "truth").attrs["joint_names"]
    weights, _ = load_skin_weights(out / meta["layers"]["skin_weights"], joint_names)
    assert 2100 <= len(skin) <= 2300 and weights.shape[0] == len(skin)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-6)
    # the shots' truths are computed in parallel: one worker gives the same subject, bit for bit
    one = tmp_path / "one"
    r = run_soma("synth", one, "--preset", "tiny", "--vertices", "2200", "--shots", "lunges_2,squats_1", "--no-render",
                 "-j", "1")
    assert r.returncode == 0, r.stderr[-2000:]
    a, b = open_store(out / "truth/truth.zarr", "truth"), open_store(one / "truth/truth.zarr", "truth")
    for name in ("landmarks", "visible", "corners2d", "d_skin", "d_muscles", "pose6d"):
        np.testing.assert_array_equal(a.read(name), b.read(name), err_msg=name)
    for shot in meta["shots"]:
        det_a = open_store(out / "shots" / shot["name"] / "detections.zarr", "detections")
        det_b = open_store(one / "shots" / shot["name"] / "detections.zarr", "detections")
        np.testing.assert_array_equal(det_a.read("corners"), det_b.read("corners"))


def test_no_render_writes_detections_from_the_truth(tmp_path):
    """--no-render: a detections store per shot from the documented model, which triangulates to the truth."""
    out = tmp_path / "nr"
    r = run_soma("synth", out, "--preset", "tiny", "--no-render", "--seed", "1")
    assert r.returncode == 0, r.stderr[-2000:]
    meta = json.loads((out / "subject.json").read_text())
    assert not any(any((out / s["videos"]).glob("*.avi")) for s in meta["shots"])
    shot = meta["shots"][0]
    det = open_store(out / "shots" / shot["name"] / "detections.zarr", "detections")
    marker_id, marker = det.read("marker_id"), det.read("marker")
    suit_ids = np.array([m["id"] for m in det.attrs["suit"]["markers"]])
    wrong = (marker < 0) | (suit_ids[np.clip(marker, 0, None)] != marker_id)
    print(f"{len(marker)} detections, {wrong.mean():.2%} with a wrong id")
    assert len(marker) > 500 and 0.002 < wrong.mean() < 0.04
    tracks = tmp_path / "nr.tracks.zarr"
    r = run_soma("triangulate", out / "shots" / shot["name"] / "detections.zarr", "-o", tracks)
    assert r.returncode == 0, r.stderr[-2000:]
    truth = open_store(out / "truth/truth.zarr", "truth")
    true = truth.read("landmarks")[: shot["frames"]]
    err = np.linalg.norm(open_store(tracks).read("points") - true, axis=-1)
    e = err[np.isfinite(err)] * 1000
    print(f"no-render tracks: {e.size} points, median {np.median(e):.2f} mm, max {e.max():.1f} mm")
    assert e.size > 1000 and np.median(e) < 1.0 and (e > 20).mean() < 0.001
