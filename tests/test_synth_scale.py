"""`soma synth --no-render --minutes M`: a recording-sized shot written in time chunks, memory flat in M."""

import json
import tracemalloc

import numpy as np
import pytest

from conftest import run_soma

from soma_cli.formats.store import open_store


def test_minutes_too_short_is_refused_before_any_work(tmp_path):
    r = run_soma("synth", tmp_path / "s", "--preset", "tiny", "--minutes", "0.05")
    assert r.returncode == 2, r.stderr
    assert "too short" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "s").exists()


def test_minutes_and_duration_conflict(tmp_path):
    r = run_soma("synth", tmp_path / "s", "--preset", "tiny", "--minutes", "1", "--duration", "8")
    assert r.returncode == 2 and "--minutes" in r.stderr


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """The tiny subject built in this process at 0.2 and 0.6 minutes, with the peak of the memory allocated
    by write_recording (tracemalloc, started when it starts: numpy's arrays included)."""
    import soma_cli.synthetic.subject as subject_module
    from soma_cli.synthetic.subject import build_subject, presets

    peaks = {}
    original = subject_module.write_recording

    def traced(out, minutes, **kwargs):
        tracemalloc.start()
        try:
            return original(out, minutes, **kwargs)
        finally:
            peaks[minutes] = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()

    subject_module.write_recording = traced
    try:
        folders = {}
        for minutes in (0.2, 0.6):
            out = tmp_path_factory.mktemp("recording") / "tiny"
            build_subject(out, presets()["tiny"], seed=3, workers=1, minutes=minutes)
            folders[minutes] = out
    finally:
        subject_module.write_recording = original
    return folders, peaks


@pytest.mark.slow  # the recordings fixture builds the tiny subject twice (~1.5 min on 2 cores)
def test_recording_frames_and_stores(recordings):
    folders, _ = recordings
    for minutes, out in folders.items():
        n_frames = int(round(minutes * 60 * 25))
        meta = json.loads((out / "subject.json").read_text())
        assert [s["name"] for s in meta["shots"]] == ["recording"] and meta["rendered"] is False
        shot = meta["shots"][0]
        assert shot["frames"] == n_frames
        segments = shot["segments"]
        assert segments[0]["start"] == 0 and sum(s["frames"] for s in segments) == n_frames
        assert all(a["start"] + a["frames"] == b["start"] for a, b in zip(segments, segments[1:]))
        truth = open_store(out / "truth/truth.zarr", "truth")
        assert truth["landmarks"].shape[0] == n_frames and truth["d_skin"].shape[0] == n_frames
        assert list(truth.read("shot_offsets")) == [0, n_frames]
        detections = open_store(out / "shots/recording/detections.zarr", "detections")
        assert detections.attrs["n_frames"] == n_frames
        offsets = detections.read("offsets")
        C = len(detections.attrs["cameras"])
        assert offsets.shape == (C, n_frames + 1)
        assert offsets[0, 0] == 0 and offsets[-1, -1] == detections["frame"].shape[0]
        assert (np.diff(offsets.ravel()) >= 0).all() and (offsets[1:, 0] == offsets[:-1, -1]).all()
        camera, frame = detections.read("camera"), detections.read("frame")
        # rows sorted by camera then frame, and the offsets say where each (camera, frame) is
        key = camera.astype(np.int64) * n_frames + frame
        assert (np.diff(key) >= 0).all()
        c, t = 2, n_frames // 2
        assert (camera[offsets[c, t]:offsets[c, t + 1]] == c).all() and (frame[offsets[c, t]:offsets[c, t + 1]] == t).all()
        text = (out / "shots/recording/motion.bvh").read_text()
        assert f"Frames: {n_frames}\n" in text and len(text.rstrip("\n").split("MOTION\n", 1)[1].splitlines()) == n_frames + 2


@pytest.mark.slow  # the recordings fixture builds the tiny subject twice (~1.5 min on 2 cores)
def test_recording_detections_follow_the_model(recordings):
    """Corners within the documented noise of the projected true landmarks, wrong ids at ~1.5%."""
    from soma_cli.capture.camera_model import project
    from soma_cli.formats.cameras import load_cameras

    folders, _ = recordings
    out = folders[0.6]
    truth = open_store(out / "truth/truth.zarr", "truth")
    detections = open_store(out / "shots/recording/detections.zarr", "detections")
    rig = load_cameras(out / "cameras.json")
    suit_ids = np.array([m["id"] for m in detections.attrs["suit"]["markers"]])
    camera, frame = detections.read("camera").astype(int), detections.read("frame").astype(int)
    marker, marker_id = detections.read("marker").astype(int), detections.read("marker_id").astype(int)
    corners = detections.read("corners")
    assert len(frame) > 1000
    right = (marker >= 0) & (suit_ids[np.maximum(marker, 0)] == marker_id)
    wrong = 1 - right.mean()
    print(f"{len(frame)} detections, wrong ids {wrong:.2%}")
    assert 0.005 < wrong < 0.03
    landmarks = truth["landmarks"]
    errors = []
    for t in np.unique(frame[right])[::25]:
        rows = np.flatnonzero(right & (frame == t))
        pixels = project(np.asarray(landmarks[t], np.float64), rig.K, rig.dist, rig.R, rig.t)   # (C, L, 2)
        true = pixels[camera[rows][:, None], 4 * marker[rows][:, None] + np.arange(4)]      # (n, 4, 2)
        errors.append((corners[rows] - true).ravel())
    errors = np.concatenate(errors)
    # a wrong id that is another suit marker's reads as that marker, far from its corners: left out
    inliers = np.abs(errors) < 2.0
    rms = float(np.sqrt(np.mean(errors[inliers] ** 2)))
    print(f"corner error RMS {rms:.3f} px per coordinate over {errors.size // 2} corners, "
          f"{1 - inliers.mean():.2%} farther than 2 px")
    assert inliers.mean() > 0.99
    assert 0.12 < rms < 0.18        # the model's 0.15 px


@pytest.mark.slow  # the recordings fixture builds the tiny subject twice (~1.5 min on 2 cores)
def test_recording_memory_does_not_grow_with_its_length(recordings):
    _, peaks = recordings
    short, long = peaks[0.2], peaks[0.6]
    print(f"write_recording peak allocations: {short / 2**20:.1f} MiB at 0.2 min, {long / 2**20:.1f} MiB at 0.6 min")
    # three times the frames: a writer that held the recording (truth arrays, 2D corners) would need
    # several times the memory; a chunked one needs the same
    assert long < 1.2 * short + 2 * 2**20


def test_recording_motion_is_continuous_and_exactly_long():
    """The protocol over and over: exact frame count, every exercise in order, no jump at the joins (walking
    ends away from the start mark and glides back)."""
    from soma_cli.synthetic.body import load_body
    from soma_cli.synthetic.motions import PROTOCOL, recording_motion, recording_plan

    body = load_body(2500, seed=0)
    plan = recording_plan(130.0, seed=1)
    assert sum(s.n_frames for s in plan) == 130 * 25
    assert [s.shot for s in plan] == list(PROTOCOL[:len(plan)])
    pieces = list(recording_motion(body, plan))
    assert sum(p.n_frames for p in pieces) == 130 * 25
    assert any(p.shot is None for p in pieces)              # at least the glide after walking
    root = np.concatenate([p.root_translation for p in pieces])
    rotations = np.concatenate([p.local_rotations for p in pieces])
    step = np.linalg.norm(np.diff(root, axis=0), axis=1)
    turn = np.degrees(np.arccos(np.clip((np.trace(np.swapaxes(rotations[:-1], -1, -2) @ rotations[1:],
                                                  axis1=-2, axis2=-1) - 1) / 2, -1, 1)))
    print(f"largest root step {step.max() * 1000:.0f} mm/frame, joint turn {turn.max():.1f} deg/frame")
    assert step.max() < 0.08 and turn.max() < 20.0
    seen = np.concatenate([p.seen_rotations for p in pieces])
    error = np.degrees(np.arccos(np.clip((np.trace(np.swapaxes(seen, -1, -2) @ rotations, axis1=-2, axis2=-1) - 1) / 2,
                                         -1, 1)))
    assert 0.2 < float(np.sqrt(np.mean(error ** 2))) < 1.0    # the mocap error of 0.25 + 0.25 deg per joint
