"""`soma filter` on synthetic tracks whose truth is known: planted gaps, a planted outlier, chunking.

Tracks: a 10 x 6 grid of 4 cm markers (5 cm apart) on a gently bending sheet that turns and moves
~2 mm per frame, 60 frames at 25 Hz, 0.5 mm Gaussian noise per coordinate.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from conftest import run_soma

from soma_cli.formats.store import create_store, open_store

N_FRAMES = 60
GRID = (10, 6)
N_MARKERS = GRID[0] * GRID[1]
NOISE_M = 0.0005
OUTLIER = (27, 30, np.array([0.1, -0.05, 0.03]))  # marker, frame, offset (m) of all its corners
SHORT_GAPS = [(list(range(8, 12)), [15, 16]), ([41], [22]), ([100, 101], [40, 41])]  # (landmarks, frames)
LONG_GAP = ([200, 201, 202, 203], [45, 46, 47])  # 3 frames > tau_max: stays missing
SPIKE = (150, 50, np.array([0.012, 0.0, 0.0]))  # one corner, one frame: too small for consensus, the median's job
START_GAP = ([120], [0, 1])  # nothing before it to interpolate from


def make_truth():
    """(T, L, 3): marker corners on a sheet z = 0.02 sin(x / 0.2) that turns about z and drifts."""
    u, v = np.meshgrid(np.arange(GRID[0]) * 0.05, np.arange(GRID[1]) * 0.05, indexing="ij")
    centres = np.stack([u.ravel(), v.ravel()], axis=1)
    offsets = 0.02 * np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]])
    xy = (centres[:, None] + offsets[None]).reshape(-1, 2)
    frames = np.arange(N_FRAMES)[:, None]
    bend = 0.02 * np.sin(xy[None, :, 0] / 0.2 + frames / 10)
    angle = 0.004 * frames
    x = np.cos(angle) * xy[None, :, 0] - np.sin(angle) * xy[None, :, 1] + 0.002 * frames
    y = np.sin(angle) * xy[None, :, 0] + np.cos(angle) * xy[None, :, 1]
    return np.stack([x, y, 1.0 + bend], axis=-1)


def write_tracks(path, points, **extra):
    n_landmarks = points.shape[1]
    valid = np.all(np.isfinite(points), axis=2)
    with create_store(path, "tracks", attrs={"fps": 25.0, "n_markers": n_landmarks // 4, "landmarks": n_landmarks,
                                             **extra}) as w:
        w.write("points", points, chunks=(16, n_landmarks, 3))
        w.write("reproj_error", np.where(valid, 0.3, np.nan))
        w.write("n_views", np.where(valid, 5, 0))


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    folder = tmp_path_factory.mktemp("filter")
    truth = make_truth()
    points = truth + np.random.default_rng(3).normal(0, NOISE_M, truth.shape)
    marker, frame, offset = OUTLIER
    points[frame, 4 * marker:4 * marker + 4] += offset
    landmark, frame, offset = SPIKE
    points[frame, landmark] += offset
    for landmarks, frames in SHORT_GAPS + [LONG_GAP, START_GAP]:
        points[np.ix_(frames, landmarks)] = np.nan
    path = folder / "shot.tracks.zarr"
    write_tracks(path, points.astype(np.float32))
    return {"folder": folder, "truth": truth, "points": points.astype(np.float32).astype(np.float64), "input": path}


def manifest(result) -> dict:
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1, result.stdout
    return json.loads(lines[0])


@pytest.fixture(scope="module")
def filtered(planted):
    record = manifest(run_soma("filter", planted["input"]))
    assert record["path"] == str(planted["folder"] / "shot.filtered.tracks.zarr")
    return record, open_store(record["path"], "tracks")


def test_planted_gaps_are_filled_and_long_ones_kept(planted, filtered):
    _, store = filtered
    points = store.read("points").astype(np.float64)
    changed = store.read("changed")
    for landmarks, frames in SHORT_GAPS:
        index = np.ix_(frames, landmarks)
        error_mm = 1000 * np.linalg.norm(points[index] - planted["truth"][index], axis=-1)
        assert np.all(error_mm < 2.0), error_mm
        assert np.all(changed[index] & 1)
        assert np.all(np.isnan(store.read("reproj_error")[index])) and np.all(store.read("n_views")[index] == 0)
    for landmarks, frames in (LONG_GAP, START_GAP):
        assert np.isnan(points[np.ix_(frames, landmarks)]).all()
        assert not np.any(changed[np.ix_(frames, landmarks)])


def test_planted_outlier_is_removed(planted, filtered):
    record, store = filtered
    points = store.read("points").astype(np.float64)
    changed = store.read("changed")
    marker, frame, _ = OUTLIER
    corners = slice(4 * marker, 4 * marker + 4)
    # removed by the consensus filter (with the frame after it, whose jump back disagrees too) ...
    assert np.all(changed[frame, corners] & 4) and np.all(changed[frame + 1, corners] & 4)
    # ... and nothing else: the grid's own motion (1 cm/frame, turning, bending) is consistent
    removed_markers = (changed & 4).reshape(N_FRAMES, N_MARKERS, 4).any(axis=2)
    assert np.flatnonzero(removed_markers.any(axis=0)).tolist() == [marker]
    assert np.flatnonzero(removed_markers[:, marker]).tolist() == [frame, frame + 1]
    # ... then restored by interpolation, near the truth instead of 12 cm off
    error_mm = 1000 * np.linalg.norm(points[frame, corners] - planted["truth"][frame, corners], axis=-1)
    assert np.all(error_mm < 2.0), error_mm
    assert np.all(changed[frame, corners] & 1)
    assert record["removed_marker_frames"] == 2 and record["removed_points"] == 8


def test_median_removes_a_spike_and_counts_are_logged(planted, filtered):
    record, store = filtered
    points = store.read("points").astype(np.float64)
    landmark, frame, _ = SPIKE
    before_mm = 1000 * np.linalg.norm(planted["points"][frame, landmark] - planted["truth"][frame, landmark])
    after_mm = 1000 * np.linalg.norm(points[frame, landmark] - planted["truth"][frame, landmark])
    print(f"\nspike {before_mm:.1f} mm -> {after_mm:.1f} mm")
    assert before_mm > 10 and after_mm < 4  # the median of 5 frames picks a neighbour, ~2 mm of motion away
    assert store.read("changed")[frame, landmark] == 2
    changed = store.read("changed")
    assert record["filled_points"] == int(np.count_nonzero(changed & 1))
    assert record["median_changed_points"] == int(np.count_nonzero(changed & 2))
    # the short gaps, and the outlier's 2 frames
    expected_fill = sum(len(landmarks) * len(frames) for landmarks, frames in SHORT_GAPS) + 8
    assert record["filled_points"] == expected_fill
    steps = store.attrs["filter_log"][-1]["steps"]
    assert [s["step"] for s in steps] == ["consensus", "gap_fill", "median"]
    assert [s["changed_points"] for s in steps] == [8, expected_fill, record["median_changed_points"]]
    assert steps[0]["outlier_threshold_m"] == 0.02 and steps[2]["window"] == 5
    # unchanged points keep their triangulation's quality
    kept = np.all(np.isfinite(points), axis=2) & ~(changed & 1).astype(bool)
    assert np.all(store.read("reproj_error")[kept] == np.float32(0.3)) and np.all(store.read("n_views")[kept] == 5)
    assert store.attrs["fps"] == 25.0 and store.attrs["landmarks"] == 4 * N_MARKERS


def test_chunked_equals_whole(planted, filtered, tmp_path):
    out = tmp_path / "chunked.tracks.zarr"
    manifest(run_soma("filter", planted["input"], "--chunk-frames", "7", "-o", out))
    chunked = open_store(out, "tracks")
    for name in ("points", "reproj_error", "n_views", "changed"):
        np.testing.assert_array_equal(chunked.read(name), filtered[1].read(name), err_msg=name)


def test_two_workers_write_the_same_store(planted, filtered, tmp_path):
    """Tasks of 2 chunks of 7 frames (5 tasks) on two local processes, each writing its chunks: the store of
    one process with the default chunks (the same numbers, bit for bit) and the same counts."""
    out = tmp_path / "parallel.tracks.zarr"
    record = manifest(run_soma("filter", planted["input"], "--chunk-frames", "7", "--task-frames", "14",
                               "--workers", "2", "-o", out))
    parallel = open_store(out, "tracks")
    for name in ("points", "reproj_error", "n_views", "changed"):
        np.testing.assert_array_equal(parallel.read(name), filtered[1].read(name), err_msg=name)
    assert parallel["points"].chunks[0] == 7
    counts = ("removed_points", "removed_marker_frames", "filled_points", "median_changed_points")
    assert {k: record[k] for k in counts} == {k: filtered[0][k] for k in counts}
    assert parallel.attrs["filter_log"] == filtered[1].attrs["filter_log"]


def test_steps_can_be_switched_off_and_read_from_stdin(planted, tmp_path):
    line = json.dumps({"kind": "tracks", "path": str(planted["input"])}) + "\n"
    out = tmp_path / "none.tracks.zarr"
    record = manifest(run_soma("filter", "--no-consensus", "--no-gap-fill", "--no-median", "-o", out, input=line))
    store = open_store(out, "tracks")
    np.testing.assert_array_equal(store.read("points"), open_store(planted["input"]).read("points"))
    assert not store.read("changed").any() and record["filled_points"] == 0
    # gap filling alone fills the short gaps and the outlier stays
    out = tmp_path / "gaps.tracks.zarr"
    manifest(run_soma("filter", planted["input"], "--no-consensus", "--no-median", "-o", out))
    store = open_store(out, "tracks")
    marker, frame, offset = OUTLIER
    np.testing.assert_allclose(store.read("points")[frame, 4 * marker], planted["points"][frame, 4 * marker])
    assert set(np.unique(store.read("changed"))) == {0, 1}
    # filtering a filtered store keeps the first run's marks and log
    again = tmp_path / "again.tracks.zarr"
    manifest(run_soma("filter", out, "--no-gap-fill", "-o", again))
    store = open_store(again, "tracks")
    assert len(store.attrs["filter_log"]) == 2
    assert np.all(store.read("changed")[15, 8:12] & 1)


def test_even_window_is_a_usage_error(planted, tmp_path):
    out = tmp_path / "even.tracks.zarr"
    result = run_soma("filter", planted["input"], "--window", "4", "-o", out)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and re.search(r"--window must be an odd number", lines[0]), result.stderr
    assert not out.exists()


def test_detections_store_is_not_tracks(tmp_path):
    with create_store(tmp_path / "d.detections.zarr", "detections", attrs={
            "cameras": ["a"], "image_sizes": [[10, 10]], "fps": 25.0, "n_frames": 1, "dictionary": "DICT_4X4_50",
            "calibration": {}, "n_markers": 1, "n_landmarks": 4}) as w:
        for name, value in (("camera", []), ("frame", []), ("marker", []), ("marker_id", []), ("filled", []),
                            ("corners", np.zeros((0, 4, 2))), ("quality", np.zeros((0, 4))),
                            ("offsets", np.zeros((1, 2)))):
            w.write(name, value)
    result = run_soma("filter", tmp_path / "d.detections.zarr")
    assert result.returncode == 2 and "is a 'detections' store, expected 'tracks'" in result.stderr


def test_an_interrupted_run_resumes_to_the_same_store(planted, tmp_path):
    """Stopped after 2 of its 5 tasks (workers write their own chunks) and resumed: the uninterrupted store and
    counts; --resume with another --window starts afresh."""
    from resume_checks import check_resume

    args = ["filter", planted["input"], "--chunk-frames", "7", "--task-frames", "14", "--workers", "1"]
    check_resume(args, tmp_path / "resumed.tracks.zarr", tasks=2, kind="tracks", changed_args=["--window", "3"])
