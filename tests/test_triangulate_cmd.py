"""`soma triangulate` (and `soma triangulate | soma filter`) on a synthetic capture whose truth is known,
and on Pose2Sim's demo (real OpenPose keypoints with Pose2Sim's own 3D result).

Synthetic capture: 8 cameras (1920 x 1080, f = 1400 px, OpenCV distortion k1 = -0.12) on a 3 m circle at
two heights; 150 square 4 cm markers on a 25 cm cylinder (a torso) that turns and drifts with a small
per-marker wobble, 48 frames at 25 Hz. A camera sees a marker when it faces the camera (the far side
of the cylinder is hidden) and 10% of the rest are dropped at random; corners get 0.3 px Gaussian
noise; 2% of the detections decode the id of another suit marker (corners stay where the real marker
is); one id is printed twice, on opposite sides of the cylinder; 3 markers vanish from all cameras
for 1-2 frames.
"""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys

import numpy as np
import pytest
from conftest import DATA, run_soma

from soma_cli.capture import camera_model
from soma_cli.capture.camera_model import Camera, CameraRig
from soma_cli.formats.cameras import cameras_to_json_dict
from soma_cli.formats.store import create_store, open_store

WIDTH, HEIGHT = 1920, 1080
N_CAMERAS = 8
N_MARKERS = 150
N_FRAMES = 48
FPS = 25.0
NOISE_PX = 0.3
WRONG_ID = 0.02
DUPLICATE = (0, N_MARKERS - 1)  # marker N-1 carries marker 0's id (instance 1)
GAPS = [(20, [10, 11]), (35, [30]), (70, [5, 6]), (90, [40, 41, 42])]  # (marker, frames) missing in every camera


# --- the synthetic capture -----------------------------------------------------------------------


def look_at(centre, target):
    forward = (target - centre) / np.linalg.norm(target - centre)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ centre


def make_rig() -> CameraRig:
    cameras = []
    for i, angle in enumerate(np.linspace(0, 2 * np.pi, N_CAMERAS, endpoint=False)):
        centre = np.array([3 * np.cos(angle), 3 * np.sin(angle), 0.6 if i % 2 else 1.8])
        R, t = look_at(centre, np.array([0.0, 0.0, 1.2]))
        K = np.array([[1400.0, 0, 960 + 2 * i], [0, 1400, 540 - i], [0, 0, 1]])
        dist = np.array([-0.12, 0.03, 2e-4, -1e-4, 0.0])
        cameras.append(Camera(f"cam{i + 1:02d}", WIDTH, HEIGHT, K, dist, R, t, FPS))
    return CameraRig(tuple(cameras), up="z")


def make_markers(rng):
    """Bind-pose corners (L, 3) and outward normals (M, 3) of markers on a cylinder around the z axis."""
    angle = rng.uniform(0, 2 * np.pi, N_MARKERS)
    height = rng.uniform(0.5, 1.9, N_MARKERS)
    angle[DUPLICATE[1]] = angle[DUPLICATE[0]] + np.pi  # the second copy on the far side
    height[DUPLICATE[1]] = 2.4 - height[DUPLICATE[0]]
    normal = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], axis=1)
    centre = 0.25 * normal + height[:, None] * [0, 0, 1.0]
    along = np.cross([0, 0, 1.0], normal)
    offsets = 0.02 * np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]])  # OpenCV corner order, 4 cm side
    corners = centre[:, None] + offsets[None, :, 0, None] * along[:, None] + offsets[None, :, 1, None] * [0, 0, 1.0]
    return corners.reshape(-1, 3), normal


def make_motion(reference, normals, rng):
    """Truth (T, L, 3) and normals (T, M, 3): a turn and a drift of the whole body plus a smooth
    per-marker wobble of up to 2 mm."""
    phase = rng.uniform(0, 2 * np.pi, (N_MARKERS, 3))
    frames = np.arange(N_FRAMES)
    angle = 0.015 * frames
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros((N_FRAMES, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1
    drift = np.stack([0.004 * frames, 0.002 * frames, 0.01 * np.sin(frames / 6)], axis=1)
    wobble = 0.002 * np.sin(frames[:, None, None] / 4 + phase[None])  # (T, M, 3)
    truth = np.einsum("tij,lj->tli", R, reference) + drift[:, None] + np.repeat(wobble, 4, axis=1)
    return truth, np.einsum("tij,mj->tmi", R, normals)


def observe(rig, truth, normals, rng):
    """Detection rows (camera-major, then frame): camera, frame, marker, corners (D, 4, 2)."""
    centres = camera_model.camera_centres(rig.R, rig.t)
    rows = []
    for f in range(N_FRAMES):
        pixels = camera_model.project(truth[f], rig.K, rig.dist, rig.R, rig.t).reshape(N_CAMERAS, N_MARKERS, 4, 2)
        centroid = truth[f].reshape(N_MARKERS, 4, 3).mean(axis=1)
        towards = centres[:, None] - centroid[None]
        towards /= np.linalg.norm(towards, axis=2, keepdims=True)
        seen = np.einsum("cmi,mi->cm", towards, normals[f]) > 0.3
        seen &= np.all((pixels >= 0) & (pixels < [WIDTH, HEIGHT]), axis=(2, 3))
        seen &= rng.random(seen.shape) > 0.1
        for marker, frames in GAPS:
            if f in frames:
                seen[:, marker] = False
        camera, marker = np.nonzero(seen)
        rows.append((camera, np.full(camera.size, f), marker, pixels[camera, marker]))
    camera, frame, marker, corners = (np.concatenate(parts) for parts in zip(*rows))
    corners = corners + rng.normal(0, NOISE_PX, corners.shape)
    order = np.lexsort((marker, frame, camera))
    return camera[order], frame[order], marker[order], corners[order]


def suit_ids():
    ids = np.arange(N_MARKERS)
    instances = np.zeros(N_MARKERS, dtype=np.int64)
    ids[DUPLICATE[1]], instances[DUPLICATE[1]] = ids[DUPLICATE[0]], 1
    return ids, instances


def write_detections(path, rig, camera, frame, marker, marker_id, corners, quality=None, n_frames=N_FRAMES,
                     calibration=None):
    """A detections store as soma detect writes it (rows camera-major, then frame)."""
    ids, instances = suit_ids()
    marker_of_id = np.full(ids.max() + 1, -1)  # id -> marker index, -2 for the repeated id
    marker_of_id[ids] = np.arange(ids.size)
    marker_of_id[ids[DUPLICATE[0]]] = -2
    marker_column = marker_of_id[marker_id] if marker_id.size else marker_id
    offsets = np.zeros((N_CAMERAS, n_frames + 1), dtype=np.int64)
    counts = np.zeros((N_CAMERAS, n_frames), dtype=np.int64)
    np.add.at(counts, (camera, frame), 1)
    flat = np.r_[0, np.cumsum(counts.ravel())]
    offsets[:, :n_frames] = flat[:-1].reshape(N_CAMERAS, n_frames)
    offsets[:, n_frames] = flat[1:].reshape(N_CAMERAS, n_frames)[:, -1] if n_frames else 0
    attrs = {"cameras": rig.names, "image_sizes": [[WIDTH, HEIGHT]] * N_CAMERAS, "fps": FPS, "n_frames": n_frames,
             "dictionary": "DICT_4X4_1000", "calibration": calibration or cameras_to_json_dict(rig),
             "n_markers": N_MARKERS, "n_landmarks": 4 * N_MARKERS,
             "suit": {"format": "soma-suit", "version": 1, "dictionary": "DICT_4X4_1000", "marker_size_m": 0.04,
                      "markers": [{"id": int(i), "instance": int(n)} for i, n in zip(ids, instances)]}}
    with create_store(path, "detections", attrs=attrs) as w:
        w.write("camera", camera)
        w.write("frame", frame)
        w.write("marker", marker_column)
        w.write("marker_id", marker_id)
        w.write("corners", corners)
        w.write("quality", np.full((camera.size, 4), np.nan) if quality is None else quality)
        w.write("filled", np.zeros(camera.size, dtype=bool))
        w.write("offsets", offsets)


def write_canonical(path, reference):
    """A canonical store holding the bind-pose landmarks (the suit's squares as the skin, one joint)."""
    n = reference.shape[0]
    quads = np.arange(n).reshape(-1, 4)
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]).astype(np.int32)
    face_of_corner = np.concatenate([np.arange(n // 4)[:, None].repeat(3, 1), (np.arange(n // 4) + n // 4)[:, None]],
                                    axis=1).ravel()
    corner_in_face = np.array([0, 1, 2, 2])
    bary = np.eye(3)[np.tile(corner_in_face, n // 4)]
    with create_store(path, "canonical", attrs={"joint_names": ["root"], "muscle_names": []}) as w:
        for layer in ("skin", "muscle", "bone"):
            w.write(layer, reference)
        w.write("faces", faces)
        w.write("skin_weights", np.ones((n, 1)))
        w.write("joint_parents", [-1])
        w.write("joint_offsets", np.zeros((1, 3)))
        w.write("bind_transforms", np.eye(4)[None])
        w.write("p_bind", reference)
        w.write("marker_face", face_of_corner)
        w.write("marker_bary", bary)
        w.write("marker_weights", np.ones((n, 1)))
        w.write("muscle_of", np.full(n, -1))


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    folder = tmp_path_factory.mktemp("capture")
    rng = np.random.default_rng(7)
    rig = make_rig()
    reference, normals = make_markers(rng)
    truth, moving_normals = make_motion(reference, normals, rng)
    camera, frame, marker, corners = observe(rig, truth, moving_normals, rng)
    ids, _ = suit_ids()
    marker_id = ids[marker].copy()
    wrong = rng.random(marker.size) < WRONG_ID
    marker_id[wrong] = (marker_id[wrong] + rng.integers(1, N_MARKERS - 1, int(wrong.sum()))) % (N_MARKERS - 1)
    wrong = marker_id != ids[marker]
    write_detections(folder / "shot.detections.zarr", rig, camera, frame, marker, marker_id, corners)
    write_canonical(folder / "bind.canonical.zarr", reference)
    # landmark-frames seen by >= 2 cameras with the right id
    correct_views = np.zeros((N_FRAMES, N_MARKERS), dtype=np.int64)
    np.add.at(correct_views, (frame[~wrong], marker[~wrong]), 1)
    return {"folder": folder, "rig": rig, "truth": truth, "reference": reference,
            "detections": folder / "shot.detections.zarr", "canonical": folder / "bind.canonical.zarr",
            "seen_twice": np.repeat(correct_views >= 2, 4, axis=1), "n_wrong": int(wrong.sum())}


def manifest(result) -> dict:
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1, result.stdout
    return json.loads(lines[0])


@pytest.fixture(scope="module")
def triangulated(capture):
    """soma triangulate DETECTIONS | soma filter through a real pipe (filter reads the manifest line on
    stdin); tee keeps triangulate's line -> (its manifest, the tracks store, filter's manifest)."""
    folder = capture["folder"]
    soma = f"{shlex.quote(sys.executable)} -m soma_cli"
    pipeline = (f"set -o pipefail; {soma} triangulate {shlex.quote(str(capture['detections']))} --canonical "
                f"{shlex.quote(str(capture['canonical']))} | tee triangulate.json | {soma} filter")
    result = subprocess.run(["bash", "-c", pipeline], cwd=folder, capture_output=True, text=True, timeout=300)
    filtered = manifest(result)
    record = json.loads((folder / "triangulate.json").read_text())
    assert record["path"] == str(folder / "shot.tracks.zarr")
    return record, open_store(record["path"], "tracks"), filtered


# --- synthetic capture ------------------------------------------------------------------------------


def test_accuracy_on_the_synthetic_capture(capture, triangulated):
    record, store, _ = triangulated
    points = store.read("points").astype(np.float64)
    error_mm = 1000 * np.linalg.norm(points - capture["truth"], axis=2)
    found = np.isfinite(error_mm)
    assert capture["n_wrong"] > 200  # the wrong ids are really there
    print(f"\nmedian error {np.median(error_mm[found]):.3f} mm, > 20 mm: {np.mean(error_mm[found] > 20):.5f}, "
          f"reconstructed {found[capture['seen_twice']].mean():.4f} of those seen twice")
    assert np.median(error_mm[found]) < 1.0
    assert np.mean(error_mm[found] > 20) < 0.001
    assert found[capture["seen_twice"]].mean() >= 0.95
    # points not seen by two cameras with the right id are (almost) never made up from wrong ids
    assert found[~capture["seen_twice"]].mean() < 0.02
    n_views = store.read("n_views")
    assert np.all(n_views[found] >= 2) and np.all(n_views[~found] == 0)
    error_px = store.read("reproj_error")
    assert np.all(np.isfinite(error_px[found])) and np.all(np.isnan(error_px[~found]))
    assert np.median(error_px[found]) < 0.5  # 0.3 px noise
    # the manifest summarises the store
    assert record["kind"] == "tracks" and record["frames"] == N_FRAMES and record["landmarks"] == 4 * N_MARKERS
    assert record["reconstructed"] == int(found.sum())
    assert record["reconstructed_fraction"] == pytest.approx(found.mean(), abs=1e-6)
    assert record["median_reproj_error_px"] == pytest.approx(np.median(error_px[found]), abs=0.01)
    assert store.attrs["fps"] == FPS and store.attrs["n_markers"] == N_MARKERS


def test_repeated_id_goes_to_the_right_copy(capture, triangulated):
    store = triangulated[1]
    points = store.read("points").astype(np.float64)
    for marker in DUPLICATE:
        corners = slice(4 * marker, 4 * marker + 4)
        error_mm = 1000 * np.linalg.norm(points[:, corners] - capture["truth"][:, corners], axis=2)
        found = np.isfinite(error_mm)
        assert found.mean() > 0.8, (marker, found.mean())
        assert np.max(error_mm[found]) < 5.0, marker
    # the copies are far apart, so a mix-up could not hide in the tolerance above
    apart = np.linalg.norm(capture["truth"][:, 4 * DUPLICATE[0]] - capture["truth"][:, 4 * DUPLICATE[1]], axis=1)
    assert apart.min() > 0.4


def test_without_canonical_repeated_ids_are_skipped_with_a_warning(capture, triangulated, tmp_path):
    out = tmp_path / "plain.tracks.zarr"
    result = run_soma("triangulate", capture["detections"], "-o", out)
    manifest(result)
    assert "--canonical" in result.stderr and "warning" in result.stderr
    plain = open_store(out, "tracks").read("points")
    with_reference = triangulated[1].read("points")
    for marker in DUPLICATE:
        assert np.isnan(plain[:, 4 * marker:4 * marker + 4]).all()
    others = np.ones(4 * N_MARKERS, dtype=bool)
    for marker in DUPLICATE:
        others[4 * marker:4 * marker + 4] = False
    np.testing.assert_array_equal(plain[:, others], with_reference[:, others])


def test_chunks_and_workers_do_not_change_the_result(capture, triangulated, tmp_path):
    """10 chunks of 5 frames on 2 worker processes == one chunk of 48 frames in this process."""
    out = tmp_path / "chunked.tracks.zarr"
    manifest(run_soma("triangulate", capture["detections"], "--canonical", capture["canonical"],
                      "--chunk-frames", "5", "--workers", "2", "-o", out))
    chunked = open_store(out, "tracks")
    assert chunked["points"].chunks[0] == 5 and triangulated[1]["points"].chunks[0] == N_FRAMES
    for name in ("points", "reproj_error", "n_views"):
        np.testing.assert_array_equal(chunked.read(name), triangulated[1].read(name), err_msg=name)


def test_pipe_into_filter_fills_the_planted_gaps(capture, triangulated):
    """The filter at the end of the pipe fills the short dropouts the detector never saw."""
    record = triangulated[2]
    assert record["kind"] == "tracks" and record["path"] == str(capture["folder"] / "shot.filtered.tracks.zarr")
    filtered = open_store(record["path"], "tracks")
    points = filtered.read("points").astype(np.float64)
    changed = filtered.read("changed")
    raw = triangulated[1].read("points")
    for marker, frames in GAPS:
        corners = slice(4 * marker, 4 * marker + 4)
        assert np.isnan(raw[frames, corners]).all()  # the detector never saw them...
        if len(frames) <= 2:  # ...and the paper's interpolation (tau_max = 2) restores them
            error_mm = 1000 * np.linalg.norm(points[frames, corners] - capture["truth"][frames, corners], axis=-1)
            assert np.all(error_mm < 3.0), (marker, error_mm)
            assert np.all(changed[frames, corners] & 1)
        else:  # a longer gap stays a gap
            assert np.isnan(points[frames, corners]).all()
    error_mm = 1000 * np.linalg.norm(points - capture["truth"], axis=2)
    assert np.nanmedian(error_mm) < 1.0
    assert filtered.attrs["filter_log"][-1]["steps"][1]["step"] == "gap_fill"


# --- bad input ---------------------------------------------------------------------------------------


def one_line_error(result, pattern):
    assert result.returncode == 2, (result.returncode, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert re.search(pattern, lines[0]), lines[0]


def test_store_with_no_frames(tmp_path):
    rig = make_rig()
    path = tmp_path / "empty.detections.zarr"
    empty = np.zeros(0, dtype=np.int64)
    write_detections(path, rig, empty, empty, empty, empty, np.zeros((0, 4, 2)), n_frames=0)
    one_line_error(run_soma("triangulate", path), r"empty.detections.zarr: .*no frames")
    assert not (tmp_path / "empty.tracks.zarr").exists()


def test_nan_in_embedded_calibration(tmp_path):
    rig = make_rig()
    calibration = cameras_to_json_dict(rig)
    calibration["cameras"][3]["K"][0][0] = float("nan")
    path = tmp_path / "nan.detections.zarr"
    one = np.zeros(1, dtype=np.int64)
    write_detections(path, rig, one, one, one, one, np.ones((1, 4, 2)), calibration=calibration)
    one_line_error(run_soma("triangulate", path), r"nan.detections.zarr: embedded calibration: camera cam04: .*NaN")
    assert not (tmp_path / "nan.tracks.zarr").exists()


def test_tracks_store_is_not_detections(triangulated, tmp_path):
    one_line_error(run_soma("triangulate", triangulated[1].path, "-o", tmp_path / "x.tracks.zarr"),
                   r"shot.tracks.zarr is a 'tracks' store, expected 'detections'")
    assert not (tmp_path / "x.tracks.zarr").exists()


def test_bad_options(capture, tmp_path):
    out = tmp_path / "never.tracks.zarr"
    one_line_error(run_soma("triangulate", capture["detections"], "--min-views", "1", "-o", out), r"--min-views")
    one_line_error(run_soma("triangulate", capture["detections"], "--gate", "0", "-o", out), r"--gate")
    assert not out.exists()


# --- Pose2Sim's demo: real keypoints, the peer's own 3D result -----------------------------------------

POSE2SIM = DATA / "pose2sim"
# TRC marker -> BODY_25B keypoint (the SOURCE.md of Pose2Sim's demo data)
TRC_KEYPOINT = {"RHip": 12, "RKnee": 14, "RAnkle": 16, "RBigToe": 22, "RSmallToe": 23, "RHeel": 24, "LHip": 11,
                "LKnee": 13, "LAnkle": 15, "LBigToe": 19, "LSmallToe": 20, "LHeel": 21, "Neck": 17, "Head": 18,
                "Nose": 0, "RShoulder": 6, "RElbow": 8, "RWrist": 10, "LShoulder": 5, "LElbow": 7, "LWrist": 9}


def read_trc(path):
    """-> marker names, (T, n, 3) positions in the TRC's axes."""
    lines = path.read_text().splitlines()
    names = [n for n in lines[3].split("\t")[2:] if n]
    rows = np.array([[float(v) for v in line.split("\t")[2:2 + 3 * len(names)]] for line in lines[5:] if line.strip()])
    return names, rows.reshape(len(rows), len(names), 3)


def test_reproduces_pose2sim_on_its_demo(tmp_path):
    """Pose2Sim's demo: OpenPose JSON of 4 cameras imported by `soma detect --openpose`, triangulated with
    Pose2Sim's settings, gives Pose2Sim's TRC to 1e-6 m wherever Pose2Sim used every camera above its
    likelihood threshold (its mean reprojection error < 15 px; elsewhere it excluded cameras)."""
    detections = tmp_path / "demo.detections.zarr"
    manifest(run_soma("detect", "--openpose", POSE2SIM / "pose-associated", "--cameras",
                      DATA / "calibration" / "Calib_qualisys.toml", "--fps", "60", "-o", detections))
    out = tmp_path / "demo.tracks.zarr"
    record = manifest(run_soma("triangulate", detections, "--no-undistort", "--weighted", "--min-score", "0.3",
                               "--refine-iterations", "0", "--gate", "inf", "-o", out))
    assert record["landmarks"] == 25  # BODY_25B: keypoint k is landmark k
    points = open_store(out, "tracks").read("points").astype(np.float64)
    names, trc = read_trc(POSE2SIM / "S00_P00_T01_BalancingTrial_0-100.trc")
    trc_world = trc[..., [2, 0, 1]]  # TRC (X, Y, Z) = world (y, z, x)
    keypoints = np.array([TRC_KEYPOINT[n] for n in names])
    ours = points[:, keypoints]
    mean_error = _mean_reprojection_error(detections, points)[:, keypoints]
    used_all = mean_error < 15
    difference = np.abs(ours[used_all] - trc_world[used_all])
    print(f"\n{used_all.sum()} of {used_all.size} point-frames with every camera; max difference "
          f"{difference.max():.2e} m")
    assert used_all.sum() >= 1292  # 61.5% of the 2,100 point-frames (tests/data/pose2sim/SOURCE.md)
    assert difference.max() < 1e-6
    # where Pose2Sim excluded a camera the all-camera result differs, by far more than the tolerance
    assert np.nanmax(np.abs(ours[~used_all] - trc_world[~used_all])) > 1e-3


def _mean_reprojection_error(detections, points):
    """Pose2Sim's criterion per (frame, landmark): the mean over the cameras it uses (likelihood >= 0.3)
    of the pixel distance between the keypoint and the projection of the 3D point (pinhole, distorted
    pixels as they are); inf where the point is missing. points: (T, L, 3) -> (T, L)."""
    from soma_cli.capture.triangulation import reprojection_errors
    from soma_cli.formats.cameras import cameras_from_json_dict

    store = open_store(detections, "detections")
    rig = cameras_from_json_dict(store.attrs["calibration"], "calibration")
    n_frames, n_landmarks, _ = points.shape
    camera, frame, marker = store.read("camera"), store.read("frame"), store.read("marker")
    corners, quality = store.read("corners"), store.read("quality")
    views = np.full((len(rig), n_frames, 4 * (-(-n_landmarks // 4)), 2), np.nan)
    for corner in range(4):
        used = quality[:, corner] >= 0.3
        views[camera[used], frame[used], 4 * marker[used] + corner] = corners[used, corner]
    views = views[:, :, :n_landmarks].reshape(len(rig), -1, 2)
    P = camera_model.projection_matrices(rig.K, rig.R, rig.t)
    errors = reprojection_errors(P, points.reshape(-1, 3), views)
    seen = np.isfinite(errors)
    with np.errstate(invalid="ignore"):
        mean = np.where(seen, errors, 0.0).sum(axis=0) / seen.sum(axis=0)
    return np.where(np.all(np.isfinite(points.reshape(-1, 3)), axis=1), mean, np.inf).reshape(n_frames, n_landmarks)


def test_task_frames_and_resume_leave_the_store_as_it_is(capture, triangulated, tmp_path):
    """Tasks of 3 chunks of 5 frames give the store of one chunk per task; a run stopped after 2 of its 10
    tasks and resumed gives the uninterrupted run's store and manifest, and --resume with another --gate
    starts afresh."""
    from resume_checks import assert_same_store, check_resume

    base = ["triangulate", capture["detections"], "--canonical", capture["canonical"], "--chunk-frames", "5",
            "--workers", "1"]
    one, grouped = tmp_path / "one.tracks.zarr", tmp_path / "grouped.tracks.zarr"
    expected = manifest(run_soma(*base, "-o", one))
    manifest(run_soma(*base, "--task-frames", "12", "-o", grouped))
    assert_same_store(one, grouped, "tracks", ignored=("created_by", "soma_fingerprint"))  # the run's identity
    np.testing.assert_array_equal(open_store(one, "tracks").read("points"), triangulated[1].read("points"))
    check_resume(base, tmp_path / "resumed.tracks.zarr", tasks=2, kind="tracks", changed_args=["--gate", "5"],
                 reference=(one, expected))
