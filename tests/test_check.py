"""soma check: per-camera and per-marker reports of detections and tracks stores of the tiny subject's truth
(synthetic.detection_model's detections of its first shot), a camera shifted by one frame found with the right
offset, a camera with a wrong calibration found far worse, no markers found, and fractions over the landmarks in
play; the time-offset core on projected points with known offsets."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from soma_cli.capture import sync
from soma_cli.capture.camera_model import CameraRig, project, undistort_points
from soma_cli.formats.cameras import load_cameras

from conftest import run_soma


def truth_shot(subject: Path):
    """The first shot's true corners (T, C, L, 2), marker sides and angles (T, C, M), the suit and the rig."""
    from soma_cli.formats.store import open_store
    from soma_cli.formats.suit import load_suit

    truth = open_store(subject / "truth/truth.zarr", "truth")
    start, stop = truth.read("shot_offsets")[:2]
    corners = truth["corners2d"][start:stop].astype(np.float64)
    side = truth["marker_side_px"][start:stop].astype(np.float64)
    angle = truth["marker_angle_deg"][start:stop].astype(np.float64)
    return corners, side, angle, load_suit(subject / "suit/suit.json"), load_cameras(subject / "cameras.json")


def write_detections(path: Path, corners, side, angle, suit, rig, seed=0):
    from soma_cli.synthetic.subject import write_truth_detections

    write_truth_detections(path, corners, side, angle, suit, rig, seed=seed, inputs=[])
    return path


@pytest.fixture(scope="module")
def shot(tiny_subject):
    return truth_shot(tiny_subject)


def run_check(path, *options):
    result = run_soma("check", path, *options)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout), result.stderr


def warnings_of(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("soma: warning:")]


def test_check_detections_of_a_synchronised_capture(shot, tmp_path):
    """Truth detections (0.15 px corner noise, 3% misses, 1.5% wrong ids): every camera at offset 0, median
    reprojection error under 1 px, no warning; coverage over the suit's markers."""
    corners, side, angle, suit, rig = shot
    store = write_detections(tmp_path / "shot.detections.zarr", corners, side, angle, suit, rig)
    report, stderr = run_check(store)
    assert report["kind"] == "check" and report["store"] == "detections"
    assert report["in_play"] == "suit" and report["markers_in_play"] == len(suit.ids)
    assert [row["offset_frames"] for row in report["per_camera"]] == [0] * len(rig)
    for row in report["per_camera"]:
        assert row["detections"] > 0 and row["reproj_median_px"] < 1.0
    assert warnings_of(stderr) == [], stderr
    # coverage: the fraction of frames two or more cameras see the marker, from the truth's own detectability
    markers = report["markers"]
    assert len(markers) == len(suit.ids) and all(0 <= m["coverage"] <= 1 for m in markers)
    assert report["triangulable_fraction"] == pytest.approx(np.mean([m["coverage"] for m in markers]), abs=1e-3)
    assert "marker coverage: median" in stderr and "offset" in stderr


def test_a_camera_one_frame_late_is_found(shot, tmp_path):
    """Camera 2's frame t holds the truth of frame t + 1: it is reported at offset +1 with a warning, the
    other cameras at 0."""
    corners, side, angle, suit, rig = shot
    late = corners.copy(), side.copy(), angle.copy()
    for array in late:
        array[:-1, 2] = array[1:, 2]
        array[-1, 2] = np.nan
    store = write_detections(tmp_path / "late.detections.zarr", *late, suit, rig)
    report, stderr = run_check(store)
    offsets = [row["offset_frames"] for row in report["per_camera"]]
    assert offsets == [0, 0, 1, 0, 0, 0]
    zero, shifted = report["per_camera"][2]["offset_error_px"]
    assert shifted < 0.5 * zero
    lines = warnings_of(stderr)
    assert any(f"camera {rig.names[2]}: likely 1 frame(s) late" in line for line in lines), stderr
    assert not any(f"camera {rig.names[0]}: likely" in line for line in lines)


def test_a_camera_with_a_wrong_calibration_is_far_worse(tiny_subject, tmp_path):
    """Markers every camera sees (moving points through the tiny rig): camera 4 detected through its true pose
    but calibrated tilted by 1 degree (~30 px in its image). Its median reprojection error is over 3 times the
    others' and the warning names it alone. (In the tiny shot most landmarks have two views, where a pair
    shares its error: a camera can be singled out only where points have three views or more.)"""
    from soma_cli.body.rotations import axis_angle_to_matrix
    from soma_cli.capture.camera_model import Camera
    from soma_cli.formats.cameras import cameras_to_json_dict
    from soma_cli.formats.suit import load_suit

    rig = load_cameras(tiny_subject / "cameras.json")
    suit = load_suit(tiny_subject / "suit/suit.json")
    n_markers = 20
    pixels = moving_points(rig, n_frames=40, n_points=4 * n_markers, noise_px=0.0)     # (C, T, L, 2)
    corners = pixels.transpose(1, 0, 2, 3)
    side = np.full(corners.shape[:2] + (n_markers,), 60.0)
    angle = np.zeros_like(side)
    subset = replace(suit, ids=suit.ids[:n_markers], instances=suit.instances[:n_markers])
    store = write_detections(tmp_path / "moved.detections.zarr", corners, side, angle, subset, rig)
    cameras = list(rig)
    moved = cameras[4]
    cameras[4] = Camera(name=moved.name, width=moved.width, height=moved.height, K=moved.K, dist=moved.dist,
                        R=axis_angle_to_matrix(np.radians([1.0, 0.0, 0.0])) @ moved.R, t=moved.t, fps=moved.fps)
    import zarr

    group = zarr.open_group(str(store), mode="r+")
    group.attrs["calibration"] = cameras_to_json_dict(CameraRig(tuple(cameras), up=rig.up))
    report, stderr = run_check(store)
    errors = [row["reproj_median_px"] for row in report["per_camera"]]
    assert errors[4] > 3 * np.median(np.delete(errors, 4)) and errors[4] > 2.0  # measured 2.9 px, theirs 0.6-0.8
    far_worse = [line for line in warnings_of(stderr) if "reprojection error" in line]
    assert len(far_worse) == 1 and f"camera {rig.names[4]}:" in far_worse[0], stderr


def test_tracks_report_uses_the_landmarks_in_play(shot, tmp_path):
    """soma triangulate's tracks of the truth detections: soma check counts point-frames over the suit's
    landmarks, carries the detections' per-camera report (the store named in the tracks' inputs) and the
    per-marker coverage; the fraction is soma triangulate's own (its store has the suit's landmarks)."""
    corners, side, angle, suit, rig = shot
    store = write_detections(tmp_path / "shot.detections.zarr", corners, side, angle, suit, rig)
    tracks = tmp_path / "shot.tracks.zarr"
    result = run_soma("triangulate", store, "-o", tracks)
    assert result.returncode == 0, result.stderr
    triangulated = json.loads(result.stdout)
    report, stderr = run_check(tracks)
    assert report["store"] == "tracks" and report["in_play"] == "suit"
    assert report["landmarks_in_play"] == 4 * len(suit.ids)
    assert report["reconstructed_point_frames"] == triangulated["reconstructed"]
    assert report["reconstructed_fraction"] == pytest.approx(triangulated["reconstructed_fraction"], abs=1e-6)
    assert report["detections"]["store"] == "detections" and len(report["detections"]["per_camera"]) == len(rig)
    assert report["reproj_median_px"] < 0.5
    assert sum(report["views"].values()) == report["reconstructed_point_frames"]
    assert "point-frames reconstructed" in stderr


def test_no_markers_found_and_ids_in_play_without_a_suit(shot, tmp_path):
    """A detections store without a suit on DICT_4X4_1000: the landmarks in play are the ids detected, not
    the dictionary's 4000; a store with almost nothing detected warns to try --inverted or the dictionary."""
    import zarr

    corners, side, angle, suit, rig = shot
    store = write_detections(tmp_path / "nosuit.detections.zarr", corners, side, angle, suit, rig)
    group = zarr.open_group(str(store), mode="r+")
    del group.attrs["suit"]
    report, _stderr = run_check(store)
    from soma_cli.formats.store import open_store

    detected = open_store(store, "detections").read("marker")
    assert report["in_play"] == "detected"
    # the markers detected at least once (the tiny shot films the upper body: about half the suit)
    assert report["markers_in_play"] == np.unique(detected[detected >= 0]).size < len(suit.ids)
    assert report["landmarks_in_play"] == 4 * report["markers_in_play"]
    assert all(m["cameras"] >= 1 for m in report["markers"])  # every marker in play was seen
    # soma triangulate's summary counts over the same landmarks in play, not the whole dictionary
    result = run_soma("triangulate", store, "-o", tmp_path / "nosuit.tracks.zarr")
    assert result.returncode == 0, result.stderr
    triangulated = json.loads(result.stdout)
    assert triangulated["landmarks_in_play"] == report["landmarks_in_play"] < triangulated["landmarks"]
    assert "of the ids ever detected (no suit)" in result.stderr
    n_frames = open_store(tmp_path / "nosuit.tracks.zarr", "tracks").read("points").shape[0]
    assert triangulated["reconstructed_fraction"] == pytest.approx(
        triangulated["reconstructed"] / (n_frames * report["landmarks_in_play"]), abs=1e-6)
    sparse = np.full_like(corners, np.nan)
    sparse[10, 0, :8] = corners[10, 0, :8]  # at most two markers in one frame of one camera
    empty = write_detections(tmp_path / "empty.detections.zarr", sparse, side, angle, suit, rig)
    report, stderr = run_check(empty)
    lines = warnings_of(stderr)
    assert any("--inverted" in line and "--dictionary" in line for line in lines), stderr
    assert report["detections"] <= 2


def test_check_refuses_other_stores(tiny_subject):
    result = run_soma("check", tiny_subject / "truth/truth.zarr")
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "expected 'detections' or 'tracks'" in result.stderr


# --- the core on projected points ----------------------------------------------------------------------------


def moving_points(rig, n_frames=80, n_points=40, seed=0, noise_px=0.15):
    """Points wandering in front of the tiny rig, projected with `noise_px` noise -> pixels (C, T, N, 2)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(0, 0.25, (n_points, 3)) + [0.0, 1.2, 0.0]
    phase = rng.uniform(0, 2 * np.pi, (1, n_points, 3))
    time = np.arange(n_frames)[:, None, None] / 25.0
    world = base[None] + 0.12 * np.sin(2 * np.pi * 0.6 * time + phase)
    pixels = np.stack([project(world[f], rig.K, rig.dist, rig.R, rig.t) for f in range(n_frames)], axis=1)
    return pixels + rng.normal(0, noise_px, pixels.shape)


@pytest.mark.parametrize("camera, offset", [(1, 2), (3, -1)])
def test_estimate_offsets_finds_a_shifted_camera(tiny_subject, camera, offset):
    rig = load_cameras(tiny_subject / "cameras.json")
    pixels = moving_points(rig)
    shifted = np.full_like(pixels[camera], np.nan)
    # offset o: the camera's frame t shows the others' frame t + o
    if offset > 0:
        shifted[:-offset] = pixels[camera, offset:]
    else:
        shifted[-offset:] = pixels[camera, :offset]
    pixels[camera] = shifted
    flat = undistort_points(pixels.reshape(len(rig), -1, 2), rig.K, rig.dist, output="pixels")
    estimate = sync.estimate_offsets(flat.reshape(pixels.shape), sync.fundamental_matrices(rig.K, rig.R, rig.t))
    expected = np.zeros(len(rig), dtype=int)
    expected[camera] = offset
    assert np.array_equal(estimate.offsets, expected)
    assert estimate.significant[camera] and estimate.significant.sum() == 1
    assert estimate.error_at_offset[camera] < 0.3  # the noise's Sampson error: ~0.15 px


def test_sampson_error_is_zero_on_true_correspondences_and_grows_off_the_line(tiny_subject):
    rig = load_cameras(tiny_subject / "cameras.json")
    noiseless = project(np.array([[0.1, 1.3, 0.05]]), rig.K, rig.dist, rig.R, rig.t)
    F = sync.fundamental_matrices(rig.K, rig.R, rig.t)
    flat = undistort_points(noiseless, rig.K, rig.dist, output="pixels")
    assert sync.sampson_errors(F[0, 1], flat[0], flat[1])[0] < 1e-6
    moved = flat[1] + [3.0, 0.0]
    assert 0.1 < sync.sampson_errors(F[0, 1], flat[0], moved)[0] <= 3.0 + 1e-9
