"""soma synth --calibration on the tiny subject's studio (6 cameras, 1280x720), then soma calibrate on its videos:
the cameras recovered against the true ones, the reprojection RMS against the corner noise the renderer leaves,
and the tiny shot's truth detections triangulated with the recovered calibration against the true one.

The shot is 150 frames here (about a minute with the calibration); benchmarks/calibrate_accuracy.py films the
default 250 and more, where the Done-when numbers of the issue are measured (benchmarks/results/calibrate.md)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from soma_cli.capture.camera_model import Camera, CameraRig, camera_centres, project
from soma_cli.formats.cameras import load_cameras, save_cameras

from conftest import run_soma

FRAMES = 150


def rotation_error_deg(A, B):
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))))


def rigid_alignment(rig, truth):
    """The rotation A and centroids (m, m_true) that best map the estimated camera centres onto the true ones."""
    centres, centres_true = camera_centres(rig.R, rig.t), camera_centres(truth.R, truth.t)
    mean, mean_true = centres.mean(axis=0), centres_true.mean(axis=0)
    u, _s, vt = np.linalg.svd((centres_true - mean_true).T @ (centres - mean))
    return u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt, mean, mean_true


def in_true_world(rig, frame_R, frame_t, origin):
    """The recovered rig (its world: the board at the origin frame, soma_cli.capture.calibration.board_world)
    moved into the truth's world through the true board pose of that frame."""
    flip = np.diag([1.0, -1.0, -1.0])
    M = flip @ frame_R.T                      # x_new = M x_world + b
    b = -flip @ (frame_R.T @ frame_t + origin)
    cameras = [Camera(name=c.name, width=c.width, height=c.height, K=c.K, dist=c.dist, R=c.R @ M, t=c.R @ b + c.t,
                      fps=c.fps) for c in rig]
    return CameraRig(tuple(cameras), up=None)


@pytest.fixture(scope="module")
def shot(tiny_subject, tmp_path_factory):
    """A subject folder holding the tiny subject's index and cameras, with the calibration shot added."""
    folder = tmp_path_factory.mktemp("calibration-shot") / "tiny"
    folder.mkdir()
    for name in ("subject.json", "cameras.json"):
        shutil.copy(tiny_subject / name, folder / name)
    result = run_soma("synth", folder, "--calibration", "--calibration-frames", FRAMES, timeout=900)
    assert result.returncode == 0, result.stderr
    manifest = json.loads(result.stdout)
    return folder, manifest


def test_calibration_shot_layout(shot):
    folder, manifest = shot
    truth = load_cameras(folder / "cameras.json")
    assert manifest["kind"] == "calibration-shot" and manifest["frames"] == FRAMES
    assert sorted(p.name for p in (folder / "calibration/videos").iterdir()) == [f"{n}.avi" for n in truth.names]
    board = json.loads((folder / "calibration/board.json").read_text())
    assert board["board"]["squares"] == [9, 6] and board["calibrate"].startswith("soma calibrate videos --squares 9x6")
    poses = json.loads((folder / "truth/calibration.json").read_text())
    assert np.asarray(poses["R"]).shape == (FRAMES, 3, 3) and np.asarray(poses["t"]).shape == (FRAMES, 3)
    assert json.loads((folder / "subject.json").read_text())["calibration"]["truth"] == "truth/calibration.json"


@pytest.fixture(scope="module")
def recovered(shot):
    folder, manifest = shot
    out = folder / "recovered.json"
    command = manifest["calibrate"].split()[2:]  # the board options board.json gives
    result = run_soma("calibrate", *command, "-o", out, timeout=900)
    assert result.returncode == 0, result.stderr
    return load_cameras(out), json.loads(result.stdout)


def corner_noise_rms(folder):
    """RMS distance of the board corners soma's detector finds in the videos from their true projections: the
    noise the renderer (texture sampling, blur, sensor noise, MJPG) leaves in the corners."""
    from soma_cli.capture.calibration import BoardDetector
    from soma_cli.formats.video import open_video
    from soma_cli.synthetic.calibration_shot import BOARD, load_truth

    rig = load_cameras(folder / "cameras.json")
    board_R, board_t = load_truth(folder / "truth/calibration.json")
    detector = BoardDetector(BOARD)
    points = BOARD.object_points()
    squared = []
    for camera in rig:
        for frame, image in open_video(folder / "calibration/videos" / f"{camera.name}.avi"):
            found = detector.detect(image)
            seen = np.isfinite(found[:, 0])
            if seen.sum() >= 6:
                true = project(points @ board_R[frame].T + board_t[frame], camera.K[None], camera.dist[None],
                               camera.R[None], camera.t[None])[0]
                squared.append(np.sum((found[seen] - true[seen]) ** 2, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(squared))))


def test_recovered_cameras_match_the_truth(shot, recovered):
    """150 frames, the issue's bounds: focal lengths within 0.5%, principal points within 2 px, camera centres
    within 5 mm and orientations within 0.1 deg of the truth (the rig aligned rigidly onto it), the RMS within
    20% of the corner noise. Measured: focal 0.043%, principal points 1.0 px, centres 0.65 mm, orientations
    0.038 deg (max over the 6 cameras)."""
    folder, _manifest = shot
    rig, manifest = recovered
    truth = load_cameras(folder / "cameras.json")
    assert rig.names == truth.names and manifest["extrinsics"] is True
    A, mean, mean_true = rigid_alignment(rig, truth)
    centres, centres_true = camera_centres(rig.R, rig.t), camera_centres(truth.R, truth.t)
    for c, (estimate, true) in enumerate(zip(rig, truth)):
        assert abs(estimate.K[0, 0] / true.K[0, 0] - 1) < 0.005 and abs(estimate.K[1, 1] / true.K[1, 1] - 1) < 0.005
        assert np.all(np.abs(estimate.K[:2, 2] - true.K[:2, 2]) < 2.0)
        assert np.linalg.norm(A @ (centres[c] - mean) + mean_true - centres_true[c]) < 0.005
        assert rotation_error_deg(rig.R[c] @ A.T, truth.R[c]) < 0.1
    noise = corner_noise_rms(folder)
    assert 0.05 < noise < 0.3
    assert abs(manifest["rms_px"] / noise - 1) < 0.2


def test_tracks_with_the_recovered_calibration(tiny_subject, shot, recovered, tmp_path):
    """The tiny shot's truth detections triangulated with the recovered calibration (moved into the true world
    through the true board pose of its origin frame) and with the true one: median and 95th-percentile errors
    against the true landmarks. At 150 frames the recovered calibration's are within 35% (measured: median
    0.353 against 0.282 mm, p95 0.629 against 0.551 mm; the true calibration's errors are the detections'
    0.15 px noise alone); the issue's 10% is measured on the benchmark's longer shot."""
    from soma_cli.formats.store import open_store
    from soma_cli.formats.suit import load_suit
    from soma_cli.synthetic.calibration_shot import BOARD, load_truth
    from soma_cli.synthetic.subject import write_truth_detections

    folder, _manifest = shot
    rig, manifest = recovered
    truth_rig = load_cameras(folder / "cameras.json")
    board_R, board_t = load_truth(folder / "truth/calibration.json")
    frame = manifest["origin_frame"]
    moved = in_true_world(rig, board_R[frame], board_t[frame], BOARD.object_points()[0])
    save_cameras(tmp_path / "recovered_world.json", moved)
    truth = open_store(tiny_subject / "truth/truth.zarr", "truth")
    start, stop = truth.read("shot_offsets")[:2]
    store = tmp_path / "shot.detections.zarr"
    write_truth_detections(store, truth["corners2d"][start:stop].astype(np.float64),
                           truth["marker_side_px"][start:stop].astype(np.float64),
                           truth["marker_angle_deg"][start:stop].astype(np.float64),
                           load_suit(tiny_subject / "suit/suit.json"), truth_rig, seed=0, inputs=[])
    landmarks = truth["landmarks"][start:stop].astype(np.float64)
    errors = {}
    for label, cameras in (("true", folder / "cameras.json"), ("recovered", tmp_path / "recovered_world.json")):
        out = tmp_path / f"{label}.tracks.zarr"
        result = run_soma("triangulate", store, "--cameras", cameras, "-o", out)
        assert result.returncode == 0, result.stderr
        points = open_store(out, "tracks").read("points").astype(np.float64)
        distance = np.linalg.norm(points - landmarks, axis=-1)
        errors[label] = distance[np.isfinite(distance)]
    assert errors["true"].size == errors["recovered"].size > 1000
    for statistic in (np.median, lambda e: np.percentile(e, 95)):
        true, recovered_error = statistic(errors["true"]), statistic(errors["recovered"])
        assert recovered_error < 1.35 * true, (true, recovered_error)


def test_the_command_s_default_frames_are_the_shot_s():
    from soma_cli.pipeline.synth import DEFAULT_CALIBRATION_FRAMES
    from soma_cli.synthetic.calibration_shot import DEFAULT_FRAMES

    assert DEFAULT_CALIBRATION_FRAMES == DEFAULT_FRAMES
