"""Bad data, not bad syntax: inputs that parse but are wrong, each of which must be detected and named.

- videos with corrupt frames (kept, counted, named, flagged in `decoded`, every other frame's detections
  unchanged), a truncated video (its missing tail flagged), an image sequence with a frame file missing
  (refused: it would shift the later frames);
- cameras with NaN, zero or negative focal lengths (singular intrinsics), a K that is not upper triangular,
  an R that is not a rotation, an image size unlike the videos', and a detections store whose embedded
  calibration holds NaN;
- layers with another topology (a face dropped, faces reordered, another vertex count) or inverted or flat
  prisms (muscle outside the skin, bone on the muscle), skin weights and UV mesh of another mesh;
- motions whose skeleton is not the bind skeleton (a joint renamed, dropped, moved, reparented, the wrong
  units), for soma residuals and soma infer;
- residual stores of another subject (same suit and skeleton, another template), of another suit and of
  another skeleton, for soma train;
- a model used with another template (same mesh, other markers; another vertex count), for soma infer;
- tracks of another suit for soma residuals, detections of another suit for soma triangulate --canonical.

Each case runs through the CLI (in-process soma_cli.app.main) and must exit 2 with one line naming the
problem (the phrase given with the case), or, for corrupt frames, succeed with the damage named and
flagged. The counts go to the reliability table (tests/reliability.py).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import reliability as R

from soma_cli.formats.store import open_store

AREA = "bad data"


@pytest.fixture(scope="module")
def capture(tiny_subject, tmp_path_factory):
    return R.small_capture(tiny_subject, tmp_path_factory.mktemp("capture"))


def refused(what: str, args, *phrases: str, stdin: str = "") -> str:
    """Run soma ARGS in-process: exit 2, one line on stderr holding every phrase -> clean; else unclean."""
    code, out, err = R.run_cli_inprocess(args, stdin)
    outcome, detail = R.cli_outcome(code, out, err, success_ok=False)
    if outcome == "clean_error":
        line = [line for line in err.splitlines() if line.startswith("soma: error:")][0]
        missing = [p for p in phrases if p not in line]
        if missing:
            outcome, detail = "unclean", f"the error does not name {missing}: {line}"
    elif code == 0:
        detail = f"ACCEPTED SILENTLY: {' '.join(map(str, args))[:300]}"
    return R.record(AREA, what, outcome, detail)


# --- videos -------------------------------------------------------------------------------------------------


def jpeg_starts(data: bytes) -> list[int]:
    starts, position = [], data.find(b"\xff\xd8\xff")
    while position >= 0:
        starts.append(position)
        position = data.find(b"\xff\xd8\xff", position + 3)
    return starts


def damaged_videos(capture, folder: Path, camera: str, frames=(), truncate_at: int | None = None) -> Path:
    """A copy of the capture's videos with `frames` of `camera` made undecodable (their JPEG start zeroed) or
    the file cut after frame `truncate_at`."""
    shutil.copytree(capture["videos"], folder)
    path = folder / f"{camera}.avi"
    data = bytearray(path.read_bytes())
    starts = jpeg_starts(bytes(data))
    for frame in frames:
        data[starts[frame]:starts[frame] + 600] = bytes(600)
    if truncate_at is not None:
        data = data[:starts[truncate_at]]
    path.write_bytes(bytes(data))
    return folder


def rows_by_frame(store) -> dict:
    """(camera, frame) -> the sorted (marker_id, corners) rows of a detections store."""
    columns = {name: store.read(name) for name in ("camera", "frame", "marker_id", "corners")}
    found: dict = {}
    for camera, frame, marker, corners in zip(columns["camera"], columns["frame"], columns["marker_id"],
                                              columns["corners"]):
        found.setdefault((int(camera), int(frame)), []).append((int(marker), corners.round(4).tobytes()))
    return {key: sorted(value) for key, value in found.items()}


def test_corrupt_and_truncated_videos_are_named_flagged_and_nothing_shifts(capture, tmp_path):
    what = "videos with corrupt frames or a truncated end"
    clean = open_store(capture["detections"], "detections")
    cameras = list(clean.attrs["cameras"])
    n_frames = clean.attrs["n_frames"]
    cases = [("corrupt", cameras[1], (5,), None), ("corrupt", cameras[0], (0, 11, 12), None),
             ("truncated", cameras[2], (), n_frames - 6)]
    for index, (kind, camera, frames, cut) in enumerate(cases):
        videos = damaged_videos(capture, tmp_path / f"videos{index}", camera, frames, cut)
        out = tmp_path / f"d{index}.zarr"
        code, stdout, stderr = R.run_cli_inprocess(["detect", videos, "--suit", capture["suit"], "--cameras",
                                                    capture["cameras"], "--workers", "1", "--max-gap", "0", "-o", out])
        problem = "" if code == 0 else f"exit {code}: {stderr[-500:]}"
        if not problem:
            store = open_store(out, "detections")
            c = cameras.index(camera)
            bad = set(frames) if kind == "corrupt" else set(range(cut, n_frames))
            decoded = store.read("decoded")
            expected = np.ones_like(decoded)
            expected[c, sorted(bad)] = False
            named = f"{camera}.avi" in stderr and ("could not be decoded" in stderr or "ends after" in stderr)
            rows = rows_by_frame(store)
            reference = rows_by_frame(open_store(reference_without_gap_filling(capture, tmp_path), "detections"))
            shifted = [key for key in set(rows) | set(reference)
                       if not (key[0] == c and key[1] in bad) and rows.get(key) != reference.get(key)]
            lost = [key for key in rows if key[0] == c and key[1] in bad]
            manifest = json.loads(stdout.strip().splitlines()[-1])
            if not np.array_equal(decoded, expected):
                problem = f"decoded flags {np.flatnonzero(~decoded[c])} for damaged frames {sorted(bad)}"
            elif not named:
                problem = f"the damage is not named on stderr: {stderr!r}"
            elif shifted:
                problem = f"detections of undamaged frames changed: {shifted[:5]}"
            elif lost:
                problem = f"damaged frames have detections: {lost[:5]}"
            elif kind == "corrupt" and manifest["corrupt_frames"] != len(bad):
                problem = f"manifest corrupt_frames {manifest['corrupt_frames']}, damaged {len(bad)}"
        R.record(AREA, what, "unclean" if problem else "correct", problem)
    R.assert_clean(AREA, what, at_least=len(cases))


_no_gap_reference: dict = {}


def reference_without_gap_filling(capture, tmp_path) -> Path:
    """The undamaged videos detected with --max-gap 0 (as the damaged ones), once."""
    if "path" not in _no_gap_reference:
        out = tmp_path.parent / "reference_no_gap.detections.zarr"
        code, _, stderr = R.run_cli_inprocess(["detect", capture["videos"], "--suit", capture["suit"], "--workers",
                                               "1", "--max-gap", "0", "-o", out])
        assert code == 0, stderr
        _no_gap_reference["path"] = out
    return _no_gap_reference["path"]


def test_an_image_sequence_with_a_missing_frame_file_is_refused(capture, tmp_path):
    """Frame t of an image folder is its t-th file, so a missing file would shift every later frame of that
    camera against the others: a gap inside the sequence, and first files missing (the camera starting at
    another frame number than the others), are refused naming the folder."""
    import cv2

    what = "image sequences with missing frame files"
    frames = tmp_path / "frames"
    videos = sorted(capture["videos"].iterdir())
    for video in videos:
        (frames / video.stem).mkdir(parents=True)
        source = cv2.VideoCapture(str(video))
        index = 0
        while True:
            ok, image = source.read()
            if not ok:
                break
            cv2.imwrite(str(frames / video.stem / f"frame_{index:04d}.png"), image)
            index += 1
        source.release()
    camera = videos[1].stem
    cases = [((7,), "first: frame 7"), ((20, 21, 22), "first: frame 20..22"), ((0, 1), "start at frame 2")]
    for index, (drop, phrase) in enumerate(cases):
        case = tmp_path / f"case{index}"
        shutil.copytree(frames, case)
        for frame in drop:
            (case / camera / f"frame_{frame:04d}.png").unlink()
        refused(what, ["detect", case, "--suit", capture["suit"], "--cameras", capture["cameras"], "--fps", "25",
                       "--workers", "1", "-o", case / "d.zarr"], f"{camera}", phrase)
    R.assert_clean(AREA, what, at_least=len(cases))


# --- cameras ------------------------------------------------------------------------------------------------


def camera_variants(cameras: dict, name: str):
    """(label, document, the phrases its error must hold): camera `name` made wrong each time."""
    index = [c["name"] for c in cameras["cameras"]].index(name)

    def changed(**fields):
        document = json.loads(json.dumps(cameras))
        document["cameras"][index].update(fields)
        return document

    K = cameras["cameras"][index]["K"]
    R_ = cameras["cameras"][index]["R"]
    yield "NaN focal length", changed(K=[[float("nan"), K[0][1], K[0][2]], K[1], K[2]]), (name,)
    yield "zero focal lengths", changed(K=[[0.0, 0.0, K[0][2]], [0.0, 0.0, K[1][2]], [0.0, 0.0, 1.0]]), (name, "fx")
    yield "negative fy", changed(K=[K[0], [0.0, -abs(K[1][1]), K[1][2]], K[2]]), (name, "fy")
    yield "K not upper triangular", changed(K=[K[0], [5.0, K[1][1], K[1][2]], [0.0, 0.0, 1.0]]), (name, "K")
    yield "K last row not 0 0 1", changed(K=[K[0], K[1], [0.0, 0.0, 2.0]]), (name, "K")
    yield "R a reflection", changed(R=[[-v for v in R_[0]], R_[1], R_[2]]), (name, "R")
    yield "R scaled", changed(R=[[2 * v for v in row] for row in R_]), (name, "R")
    yield "NaN translation", changed(t=[0.0, float("nan"), 1.0]), (name,)
    yield "infinite distortion", changed(dist=[float("inf"), 0.0, 0.0, 0.0]), (name,)
    width, height = cameras["cameras"][index]["size"]
    yield "image size unlike the video's", changed(size=[2 * width, 2 * height]), (name, f"{2 * width}x{2 * height}")


def test_cameras_with_nan_singular_or_non_rotation_values_are_refused(capture, tmp_path):
    what = "cameras with NaN, singular intrinsics, non-rotations"
    cameras = json.loads(capture["cameras"].read_text())
    name = open_store(capture["detections"], "detections").attrs["cameras"][1]
    for index, (label, document, phrases) in enumerate(camera_variants(cameras, name)):
        path = tmp_path / f"cameras{index}.json"
        path.write_text(json.dumps(document, allow_nan=True))
        refused(what, ["detect", capture["videos"], "--cameras", path, "--suit", capture["suit"], "--workers", "1",
                       "-o", tmp_path / f"d{index}.zarr"], str(path), *phrases)
        if label != "image size unlike the video's":
            refused(what, ["triangulate", capture["detections"], "--cameras", path, "-o", tmp_path / f"t{index}.zarr"],
                    str(path), *phrases)
    # a detections store whose embedded calibration holds NaN
    damaged = tmp_path / "nan_calibration.detections.zarr"
    shutil.copytree(capture["detections"], damaged)
    meta = json.loads((damaged / "zarr.json").read_text())
    meta["attributes"]["calibration"]["cameras"][0]["K"][0][0] = float("nan")
    (damaged / "zarr.json").write_text(json.dumps(meta, allow_nan=True))
    refused(what, ["triangulate", damaged, "-o", tmp_path / "t_nan.zarr"], str(damaged), "embedded calibration")
    R.assert_clean(AREA, what, at_least=20)


# --- layers -------------------------------------------------------------------------------------------------


def test_layers_of_another_topology_or_with_inverted_prisms_are_refused(capture, tmp_path):
    from soma_cli.formats.mesh import read_mesh, write_obj

    what = "layers: another topology, inverted or flat prisms"
    layers = capture["subject"] / "layers"
    skin, faces = read_mesh(layers / "skin_bind.obj")
    muscle, _ = read_mesh(layers / "muscle_bind.obj")
    bone, _ = read_mesh(layers / "bone_bind.obj")
    centre = skin.mean(axis=0)
    cases = {
        "muscle_face_dropped": (muscle, faces[:-1], "--muscle", ("faces", "topology")),
        "muscle_faces_reordered": (muscle, np.roll(faces, 1, axis=0), "--muscle", ("differs", "topology")),
        "muscle_face_flipped": (muscle, np.concatenate([faces[:1, ::-1], faces[1:]]), "--muscle", ("face 0",)),
        "muscle_outside_skin": (centre + (skin - centre) * 1.05, faces, "--muscle", ("inverted",)),
        "bone_on_muscle": (muscle, faces, "--bone", ("inverted or flat",)),
        "bone_outside_skin": (centre + (skin - centre) * 1.2, faces, "--bone", ("inverted",)),
        "muscle_other_vertex_count": (np.concatenate([muscle, muscle[:1]]), faces, "--muscle",
                                      ("muscle",)),
    }
    for name, (vertices, mesh_faces, option, phrases) in cases.items():
        path = tmp_path / f"{name}.obj"
        write_obj(path, vertices, mesh_faces)
        refused(what, ["bind", capture["subject"], option, path, "-o", tmp_path / f"{name}.zarr"], *phrases)
    # skin weights and UV mesh of another mesh
    weights = json.loads((layers / "skin_weights.json").read_text())
    weights["n_vertices"] = weights["n_vertices"] - 1
    weights["weights"] = {j: [p for p in pairs if p[0] < weights["n_vertices"]] for j, pairs in
                          weights["weights"].items()}
    (tmp_path / "weights.json").write_text(json.dumps(weights))
    refused(what, ["bind", capture["subject"], "--skin-weights", tmp_path / "weights.json", "-o", tmp_path / "w.zarr"],
            "weights.json", "vertices")
    from soma_cli.formats.mesh import read_obj_uv

    vertices, uv_faces_3d, uv, uv_faces = read_obj_uv(capture["subject"] / "suit" / "skin_bind_uv.obj")
    write_obj(tmp_path / "uv_moved.obj", vertices + [0.0, 0.01, 0.0], uv_faces_3d, uv=uv, uv_faces=uv_faces)
    refused(what, ["bind", capture["subject"], "--uv-mesh", tmp_path / "uv_moved.obj", "-o", tmp_path / "u.zarr"],
            "uv_moved.obj", "differ")
    R.assert_clean(AREA, what, at_least=len(cases) + 2)


# --- motions and skeletons ------------------------------------------------------------------------------------


def motion_variants(path: Path):
    """(label, BVH text, phrases) of motions that are not on the bind skeleton of the tiny subject."""
    from soma_cli.formats.bvh import Motion, Skeleton, format_bvh, read_bvh

    motion = read_bvh(path)
    sk = motion.skeleton
    joint = sk.names[5]

    def with_skeleton(**change):
        fields = dict(names=list(sk.names), parents=sk.parents.copy(), offsets=sk.offsets.copy(),
                      channels=list(sk.channels), end_site_parents=sk.end_site_parents.copy(),
                      end_site_offsets=sk.end_site_offsets.copy())
        fields.update(change)
        return format_bvh(Motion(Skeleton(**fields), motion.frame_time, motion.values))

    renamed = list(sk.names)
    renamed[5] = "NotAJoint"
    yield "a joint renamed", with_skeleton(names=renamed), (joint,)
    offsets = sk.offsets.copy()
    offsets[5] *= 1.5
    yield "a bone 1.5x longer", with_skeleton(offsets=offsets), (joint,)
    parents = sk.parents.copy()
    leaf = int(np.flatnonzero([p not in sk.parents for p in range(len(parents))])[-1])
    parents[leaf] = 0
    yield "a joint reparented", with_skeleton(parents=parents), (sk.names[leaf],)
    # the last leaf joint dropped (with its channels and End Site)
    keep = [j for j in range(len(sk.names)) if j != leaf]
    columns = np.concatenate([np.arange(s, s + len(c)) for j, (s, c) in
                              enumerate(zip(sk.channel_starts, sk.channels)) if j != leaf]).astype(int)
    remap = {old: new for new, old in enumerate(keep)}
    ends = [(remap[p], o) for p, o in zip(sk.end_site_parents, sk.end_site_offsets) if p != leaf]
    dropped = Motion(Skeleton([sk.names[j] for j in keep], np.array([remap.get(sk.parents[j], -1) for j in keep]),
                              sk.offsets[keep], [sk.channels[j] for j in keep],
                              np.array([p for p, _ in ends], dtype=np.int64),
                              np.array([o for _, o in ends]).reshape(-1, 3)), motion.frame_time,
                     motion.values[:, columns])
    yield "a joint dropped", format_bvh(dropped), ("joints",)


def test_motions_not_on_the_bind_skeleton_are_refused(capture, tmp_path):
    what = "motions whose skeleton is not the bind skeleton"
    for index, (label, text, phrases) in enumerate(motion_variants(capture["motion"])):
        path = tmp_path / f"motion{index}.bvh"
        path.write_text(text)
        refused(what, ["residuals", capture["filtered"], "--bind", capture["canonical"], "--motion", path,
                       "--bvh-units", "m", "-o", tmp_path / f"r{index}.zarr"], str(path), "bind skeleton", *phrases)
    # the right skeleton read in the wrong units: named, with the unit that fits
    refused(what, ["residuals", capture["filtered"], "--bind", capture["canonical"], "--motion", capture["motion"],
                   "--bvh-units", "cm", "-o", tmp_path / "units.zarr"], "--bvh-units m")
    R.assert_clean(AREA, what, at_least=5)


# --- stores and models of another subject, suit, skeleton or template ---------------------------------------


def another_subject(canonical: Path, folder: Path) -> Path:
    """The canonical store of "another subject" wearing the same suit on the same skeleton: the capture's
    template with every layer 3% larger about its centre (a complete, valid store)."""
    import zarr

    copy = folder / "another_subject.canonical.zarr"
    shutil.copytree(canonical, copy)
    group = zarr.open_group(zarr.storage.LocalStore(copy), mode="r+")
    skin = group["skin"][...]
    centre = skin.mean(axis=0)
    for name in ("skin", "muscle", "bone", "p_bind"):
        group[name][...] = centre + (group[name][...] - centre) * 1.03
    return copy


@pytest.fixture(scope="module")
def limb(tmp_path_factory):
    """The limb template of test_train_infer_cmd, residuals of it and of a 20-landmark suit, another template
    with the same mesh but other markers, one with another vertex count, and an untrained model of the first."""
    from test_model import limb as limb_template
    from test_train_infer_cmd import write_canonical, write_motion, write_residuals

    from soma_cli.formats.residual_source import canonical_arrays
    from soma_cli.model.checkpoint import ModelConfig, build_model, canonical_digest, save_model

    folder = tmp_path_factory.mktemp("limb")
    canonical = limb_template(8, 8, 24)
    p_bind, weights = write_canonical(folder / "c.zarr", canonical)
    r1 = write_residuals(folder / "r1.residuals.zarr", canonical, p_bind, weights, 1)
    other_suit = write_residuals(folder / "suit20.residuals.zarr", canonical, p_bind, weights, 2, n_landmarks=20)
    write_canonical(folder / "other_markers.zarr", limb_template(8, 8, 24, seed=1))
    write_canonical(folder / "other_mesh.zarr", limb_template(8, 9, 24))
    arrays = canonical_arrays(open_store(folder / "c.zarr", "canonical"))
    config = ModelConfig("linear", 18, int(arrays["skin"].shape[0]), ["root", "elbow", "wrist"],
                         canonical_digest(arrays), training={"canonical": str(folder / "c.zarr")})
    save_model(folder / "model", build_model(config, seed=0), config)
    motion, _ = write_motion(folder / "x.bvh")
    wrong, _ = write_motion(folder / "knee.bvh", names=["root", "knee", "wrist"])
    return {"folder": folder, "bind": folder / "c.zarr", "r1": r1, "other_suit": other_suit,
            "other_markers": folder / "other_markers.zarr", "other_mesh": folder / "other_mesh.zarr",
            "model": folder / "model", "motion": motion, "wrong_motion": wrong}


def test_residuals_of_another_subject_suit_or_skeleton_are_refused_for_training(capture, limb, tmp_path):
    what = "residual stores of another subject, suit or skeleton"
    other = another_subject(capture["canonical"], tmp_path)
    train = ["--epochs", "1", "--batch-size", "8", "--arch", "linear"]
    refused(what, ["train", capture["residuals"], "--bind", other, "-o", tmp_path / "m1", *train],
            str(capture["residuals"]), "another canonical template")
    refused(what, ["train", limb["other_suit"], "--bind", limb["bind"], "-o", tmp_path / "m2", *train],
            "suit20.residuals.zarr", "landmarks")
    refused(what, ["train", capture["residuals"], "--bind", limb["bind"], "-o", tmp_path / "m3", *train],
            str(capture["residuals"]), "landmarks")
    refused(what, ["train", limb["r1"], "--bind", capture["canonical"], "-o", tmp_path / "m4", *train],
            "r1.residuals.zarr")
    # the control: the capture's residuals with their own template train
    code, _, err = R.run_cli_inprocess(["train", capture["residuals"], "--bind", capture["canonical"], "-o",
                                        tmp_path / "ok", *train])
    R.record(AREA, what, "correct" if code == 0 else "unclean", err[-400:])
    assert not any((tmp_path / f"m{k}").exists() for k in range(1, 5))
    R.assert_clean(AREA, what, at_least=5)


def test_a_model_used_with_another_template_or_skeleton_is_refused(limb, tmp_path):
    what = "a model used with another template or skeleton"
    infer = ["--bvh-units", "m", "--device", "cpu"]
    refused(what, ["infer", limb["model"], "--bind", limb["other_markers"], "--motion", limb["motion"], *infer,
                   "-o", tmp_path / "p1.zarr"], "other_markers.zarr", "not the one the model was trained on")
    refused(what, ["infer", limb["model"], "--bind", limb["other_mesh"], "--motion", limb["motion"], *infer,
                   "-o", tmp_path / "p2.zarr"], "other_mesh.zarr")
    refused(what, ["infer", limb["model"], "--motion", limb["wrong_motion"], *infer, "-o", tmp_path / "p3.zarr"],
            "knee.bvh", "bind skeleton")
    code, _, err = R.run_cli_inprocess(["infer", limb["model"], "--motion", limb["motion"], *infer,
                                        "-o", tmp_path / "ok.zarr"])
    R.record(AREA, what, "correct" if code == 0 else "unclean", err[-400:])
    R.assert_clean(AREA, what, at_least=4)


def test_tracks_and_detections_of_another_suit_are_refused(capture, limb, tmp_path):
    what = "tracks or detections of another suit"
    refused(what, ["residuals", capture["filtered"], "--bind", limb["bind"], "--motion", limb["motion"],
                   "--bvh-units", "m", "-o", tmp_path / "r.zarr"], "landmarks")
    refused(what, ["triangulate", capture["detections"], "--canonical", limb["bind"], "-o", tmp_path / "t.zarr"],
            "c.zarr", "landmarks")
    R.assert_clean(AREA, what, at_least=2)
