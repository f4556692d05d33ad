"""`soma residuals` on tracks made from a known truth: the synthetic subject of tests/test_bind_cmd.py, bound with
its true annotation (so p_bind is the true corners), a smooth analytic motion and a planted displacement.

Truth: local rotations R_j(t) of nine joints (elbows, shoulders, knees, hips, spine) and a drifting root,
sampled at any time t (`pose_at`); tracks p*_kt = LBS(p_k + d_kt) at 25 Hz, d the planted canonical
displacement (a few mm, smooth in time, different per landmark), 15% of the points missing. The residuals
must give d back wherever the landmark is seen and bound (1e-6 m), and the pose arrays the truth's.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import DATA, run_soma
from test_bind_cmd import bound_canonical, manifest, one_line_error, synthetic_subject

from soma_cli.body import residuals as core
from soma_cli.formats.store import create_store, open_store

N_FRAMES = 40
TRACK_FPS = 25.0
MISSING_FRACTION = 0.15
MOVING = {  # joint -> (rotation axis, amplitude in radians, frequency in Hz)
    "LeftForeArm": ((0.0, 1.0, 0.3), 1.2, 0.6), "RightForeArm": ((0.0, -1.0, 0.2), 0.9, 0.5),
    "LeftArm": ((0.0, 0.0, 1.0), 0.7, 0.4), "RightArm": ((1.0, 0.0, 0.0), 0.5, 0.7),
    "LeftLeg": ((1.0, 0.0, 0.0), 1.0, 0.5), "RightLeg": ((1.0, 0.1, 0.0), 0.8, 0.6),
    "LeftUpLeg": ((1.0, 0.0, 0.2), -0.6, 0.45), "Spine": ((0.0, 1.0, 0.0), 0.4, 0.3),
    "Hips": ((0.0, 1.0, 0.0), 0.3, 0.2),
}


def pose_at(times, body):
    """The true motion at `times` (S,) seconds -> local rotations (S, J, 3, 3), root translation (S, 3) metres."""
    from soma_cli.body.rotations import axis_angle_to_matrix

    times = np.asarray(times, dtype=np.float64)
    rotations = np.broadcast_to(np.eye(3), (len(times), len(body.joint_names), 3, 3)).copy()
    for name, (axis, amplitude, frequency) in MOVING.items():
        axis = np.asarray(axis) / np.linalg.norm(axis)
        angle = amplitude * np.sin(2 * np.pi * frequency * times + 0.3)
        rotations[:, body.joint_names.index(name)] = axis_angle_to_matrix(angle[:, None] * axis)
    root = body.offsets[0] + np.stack([0.2 * np.sin(times), 0.02 * np.cos(3 * times), 0.3 * times], axis=1)
    return rotations, root


def relative_transforms_at(rotations, root, body):
    from soma_cli.body.kinematics import forward_kinematics
    from soma_cli.body.lbs import relative_transforms

    translations = np.broadcast_to(body.offsets, rotations.shape[:2] + (3,)).copy()
    translations[:, 0] = root
    return relative_transforms(forward_kinematics(body.parents, rotations, translations), body.bind_world)


def write_motion(path, body, times, *, metres_per_unit: float, first=None):
    """The true motion at `times` as BVH in the given units (offsets and root translation scaled)."""
    from soma_cli.formats import bvh

    rotations, root = pose_at(times, body)
    scale = 1.0 / metres_per_unit
    skeleton = bvh.make_skeleton(list(body.joint_names), body.parents, body.offsets * scale, rotation_order="ZYX")
    bvh.write_bvh(path, bvh.motion_from_rotations(skeleton, rotations, root * scale, float(times[1] - times[0])))
    return path


def write_tracks(path, points, fps=TRACK_FPS):
    n_landmarks = points.shape[1]
    valid = np.isfinite(points).all(axis=2)
    with create_store(path, "tracks", attrs={"fps": fps, "n_markers": n_landmarks // 4, "landmarks": n_landmarks}) as w:
        w.write("points", points.astype(np.float32), chunks=(16, n_landmarks, 3))
        w.write("reproj_error", np.where(valid, 0.2, np.nan))
        w.write("n_views", np.where(valid, 4, 0))


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    from soma_cli.body.lbs import linear_blend_skinning

    subject = synthetic_subject()
    canonical = bound_canonical(subject)
    body = subject["body"]
    folder = tmp_path_factory.mktemp("residuals")
    times = np.arange(N_FRAMES) / TRACK_FPS
    rotations, root = pose_at(times, body)
    transforms = relative_transforms_at(rotations, root, body)
    rng = np.random.default_rng(11)
    n_landmarks = len(subject["true_corners"])
    amplitude = rng.uniform(-0.006, 0.006, (1, n_landmarks, 3))
    phase = rng.uniform(0, 2 * np.pi, (1, n_landmarks, 3))
    planted = amplitude * np.sin(2 * np.pi * 0.8 * times[:, None, None] + phase)             # (T, L, 3)
    observed = linear_blend_skinning(subject["true_corners"][None] + planted, subject["true_weights"], transforms)
    seen = rng.random((N_FRAMES, n_landmarks)) >= MISSING_FRACTION
    observed[~seen] = np.nan
    tracks = folder / "shot.tracks.zarr"
    write_tracks(tracks, observed)
    bound = np.isfinite(open_store(canonical, "canonical").read("p_bind")).all(axis=1)
    return {"subject": subject, "body": body, "canonical": canonical, "folder": folder, "tracks": tracks,
            "observed": observed, "planted": planted, "visible": seen & bound[None], "rotations": rotations,
            "root": root, "transforms": transforms, "times": times,
            "motion_cm": write_motion(folder / "motion_cm.bvh", body, times, metres_per_unit=0.01)}


@pytest.fixture(scope="module")
def piped(shot):
    """`soma filter TRACKS (all steps off) | soma residuals --bind CANONICAL --motion motion_cm.bvh` (cm default)."""
    python = f"{sys.executable} -m soma_cli"
    filtered = shot["folder"] / "shot.passed.tracks.zarr"
    pipe = (f"{python} filter {shot['tracks']} --no-consensus --no-gap-fill --no-median -o {filtered} | "
            f"{python} residuals --bind {shot['canonical']} --motion {shot['motion_cm']}")
    result = subprocess.run(pipe, shell=True, capture_output=True, text=True, timeout=120,
                            env={**os.environ, "SOMA_NO_PROGRESS": "1"})
    record = manifest(result)
    return record, open_store(record["path"], "residuals")


def test_piped_residuals_recover_the_planted_displacement(shot, piped):
    from soma_cli.body.lbs import pose_features
    from soma_cli.body.rotations import matrix_to_rot6d

    record, store = piped
    assert record["kind"] == "residuals" and record["path"].endswith("shot.passed.residuals.zarr")
    assert record["frames"] == N_FRAMES and record["track_frames"] == [0, N_FRAMES] and not record["resampled"]
    assert store.attrs["fps"] == TRACK_FPS and store.attrs["shot"] == "shot"
    assert store.attrs["joint_names"] == list(shot["body"].joint_names)
    assert store.attrs["bvh_units_m"] == 0.01

    mask = store.read("mask")
    np.testing.assert_array_equal(mask, shot["visible"])
    delta = store.read("delta").astype(np.float64)
    assert np.isnan(delta[~mask]).all() and np.isfinite(delta[mask]).all()
    error = np.abs(delta[mask] - shot["planted"][mask]).max()
    assert error < 1e-6, error

    np.testing.assert_allclose(store.read("pose6d"), matrix_to_rot6d(shot["rotations"]), atol=1e-6)
    np.testing.assert_allclose(store.read("features"), pose_features(shot["rotations"]), atol=1e-6)
    np.testing.assert_allclose(store.read("root_translation"), shot["root"], atol=1e-6)
    np.testing.assert_allclose(store.read("transforms"), shot["transforms"], atol=1e-6)
    assert store.read("features").shape == (N_FRAMES, 9 * (len(shot["body"].joint_names) - 1))

    assert record["visible_fraction"] == pytest.approx(shot["visible"].mean(), abs=1e-6)
    median_mm = np.median(np.linalg.norm(shot["planted"][shot["visible"]], axis=1)) * 1e3
    assert record["median_delta_mm"] == pytest.approx(median_mm, abs=0.011)


def test_two_workers_write_the_same_store(shot, piped, tmp_path):
    """Tasks of one 16-frame chunk on two local processes, each writing its chunks, with a resampled motion
    (the motion windows cut per chunk): the one-process store bit for bit."""
    motion = write_motion(tmp_path / "motion_60hz.bvh", shot["body"], np.arange(int(N_FRAMES * 60 / TRACK_FPS)) / 60.0,
                          metres_per_unit=1.0)
    stores = {}
    for workers in ("1", "2"):
        out = tmp_path / f"w{workers}.residuals.zarr"
        record = manifest(run_soma("residuals", shot["tracks"], "--bind", shot["canonical"], "--motion", motion,
                                   "--bvh-units", "m", "--chunk-frames", "16", "--task-frames", "16",
                                   "--workers", workers, "-o", out))
        stores[workers] = (record, open_store(out, "residuals"))
    (one, first), (two, second) = stores["1"], stores["2"]
    assert first["delta"].shape[0] > 16 * 2 and first.attrs["resampled"]
    for name in ("pose6d", "root_translation", "features", "transforms", "delta", "mask"):
        assert np.array_equal(first.read(name), second.read(name), equal_nan=True), name
    assert {k: v for k, v in one.items() if k != "path"} == {k: v for k, v in two.items() if k != "path"}
    assert first.attrs["median_delta_mm"] == second.attrs["median_delta_mm"]


def test_a_50hz_motion_is_resampled_to_the_25hz_tracks(shot, piped):
    """The same motion sampled at 50 Hz (in metres), in time chunks of 7 frames, gives the 25 Hz residuals;
    at 60 Hz (most track frames between two motion frames: slerp) it gives them within 0.2 mm (taking the
    nearest motion frame instead would be off by millimetres: the elbow turns ~4 rad/s)."""
    _, reference = piped
    body, folder = shot["body"], shot["folder"]
    expected = reference.read("delta").astype(np.float64)
    mask = reference.read("mask")
    for fps, tolerance in ((50.0, 1e-6), (60.0, 2e-4)):  # measured at 60 Hz: 0.08 mm
        n_motion = int(N_FRAMES * fps / TRACK_FPS)  # one frame short of the last track frame at 60 Hz
        motion = write_motion(folder / f"motion_{fps:.0f}.bvh", body, np.arange(n_motion) / fps, metres_per_unit=1.0)
        out = folder / f"resampled_{fps:.0f}.residuals.zarr"
        record = manifest(run_soma("residuals", shot["tracks"], "--bind", shot["canonical"], "--motion", motion,
                                   "--bvh-units", "m", "--chunk-frames", "7", "-o", out))
        store = open_store(out, "residuals")
        stop = record["track_frames"][1]
        assert record["resampled"] and record["track_frames"][0] == 0
        assert stop == int(np.floor((n_motion - 1) * TRACK_FPS / fps + 1e-9)) + 1
        np.testing.assert_array_equal(store.read("mask"), mask[:stop])
        error = np.nanmax(np.abs(store.read("delta") - expected[:stop]))
        assert error < tolerance, (fps, error)
        pose_error = np.abs(store.read("pose6d") - reference.read("pose6d")[:stop]).max()
        assert pose_error < (1e-6 if fps == 50.0 else 1e-3), (fps, pose_error)


def test_offset_aligns_a_motion_that_starts_earlier(shot):
    """A motion that starts 5 frames before the tracks: --offset 5 gives the planted displacement back."""
    body, folder = shot["body"], shot["folder"]
    times = (np.arange(N_FRAMES + 5) - 5) / TRACK_FPS
    motion = write_motion(folder / "motion_early.bvh", body, times, metres_per_unit=0.01)
    out = folder / "early.residuals.zarr"
    record = manifest(run_soma("residuals", shot["tracks"], "--bind", shot["canonical"], "--motion", motion,
                               "--offset", "5", "-o", out))
    assert record["track_frames"] == [0, N_FRAMES]
    store = open_store(out, "residuals")
    mask = store.read("mask")
    assert np.abs(store.read("delta")[mask] - shot["planted"][mask]).max() < 1e-6
    # without the offset the poses are 5 frames off: the residuals are not the planted ones
    out = folder / "late.residuals.zarr"
    record = manifest(run_soma("residuals", shot["tracks"], "--bind", shot["canonical"], "--motion", motion,
                               "-o", out))
    assert record["track_frames"] == [0, N_FRAMES]
    store = open_store(out, "residuals")
    assert np.abs(store.read("delta")[mask] - shot["planted"][mask]).max() > 0.01


def test_a_skeleton_that_is_not_the_bind_skeleton_is_refused(shot):
    folder, canonical = shot["folder"], shot["canonical"]

    def refused(motion, *args):
        result = run_soma("residuals", shot["tracks"], "--bind", canonical, "--motion", motion, *args,
                          "-o", folder / "refused.residuals.zarr")
        assert not (folder / "refused.residuals.zarr").exists()
        return result

    makehuman = DATA / "bvh/makehuman-hm08/tpose.bvh"
    one_line_error(refused(makehuman, "--bvh-units", "dm"), "tpose.bvh", "not the bind skeleton", "joint 0",
                   "'Hips'")
    # one bone 2 cm longer
    from soma_cli.formats import bvh

    motion = bvh.read_bvh(shot["motion_cm"])
    forearm = motion.skeleton.names.index("LeftForeArm")
    motion.skeleton.offsets[forearm] *= 1.0 + 2.0 / np.linalg.norm(motion.skeleton.offsets[forearm])
    longer = folder / "longer_forearm.bvh"
    bvh.write_bvh(longer, motion)
    one_line_error(refused(longer), "longer_forearm.bvh", "'LeftForeArm'", "tolerance")
    # a file in metres read as centimetres: the message says which unit fits
    metres = write_motion(folder / "motion_m.bvh", shot["body"], shot["times"], metres_per_unit=1.0)
    one_line_error(refused(metres, "--bvh-units", "cm"), "motion_m.bvh", "--bvh-units m")
    # ... and by default (--bvh-units auto) it is read in metres, the choice said on stderr
    out = folder / "auto.residuals.zarr"
    result = run_soma("residuals", shot["tracks"], "--bind", canonical, "--motion", metres, "-o", out)
    assert result.returncode == 0, result.stderr
    assert "motion_m.bvh: --bvh-units auto: m" in result.stderr
    assert open_store(out, "residuals").attrs["bvh_units_m"] == 1.0


def test_tracks_and_motion_that_do_not_fit_are_refused(shot, tmp_path):
    one_line_error(run_soma("residuals", shot["tracks"], "--bind", shot["canonical"], "--motion", shot["motion_cm"],
                            "--offset", "1000", "-o", tmp_path / "a.zarr"), "do not overlap")
    other = tmp_path / "other.tracks.zarr"
    write_tracks(other, shot["observed"][:, :-4])
    one_line_error(run_soma("residuals", other, "--bind", shot["canonical"], "--motion", shot["motion_cm"],
                            "-o", tmp_path / "b.zarr"), "other.tracks.zarr", "landmarks")
    one_line_error(run_soma("residuals", "--bind", shot["canonical"], "--motion", shot["motion_cm"], input=""),
                   "tracks")


# ------------------------------------------------------------------------------------- pure functions

def test_align_frames_keeps_the_overlap_only():
    a = core.align_frames(40, 25.0, 40, 25.0)
    assert (a.track_start, a.track_stop, a.resampled) == (0, 40, False)
    np.testing.assert_array_equal(a.motion_positions, np.arange(40.0))
    a = core.align_frames(40, 25.0, 40, 25.0, offset=5)          # motion frame 5 at track frame 0
    assert (a.track_start, a.track_stop) == (0, 35) and a.motion_positions[0] == 5.0
    a = core.align_frames(40, 25.0, 40, 25.0, offset=-3)         # the tracks start 3 frames earlier
    assert (a.track_start, a.track_stop) == (3, 40) and a.motion_positions[0] == 0.0
    a = core.align_frames(40, 25.0, 79, 50.0)
    assert (a.track_start, a.track_stop, a.resampled) == (0, 40, True)
    np.testing.assert_array_equal(a.motion_positions, 2.0 * np.arange(40))
    a = core.align_frames(40, 25.0, 96, 60.0)
    assert (a.track_start, a.track_stop) == (0, 40) and a.motion_positions[-1] == pytest.approx(93.6)
    assert core.align_frames(40, 25.0, 10, 25.0, offset=20).n_frames == 0
    assert not core.align_frames(10, 25.0, 10, 25.0 * (1 + 1e-9)).resampled


def test_sample_motion_slerps_and_interpolates():
    from soma_cli.body.rotations import axis_angle_to_matrix

    angles = np.array([0.0, 0.4, 1.0])
    rotations = axis_angle_to_matrix(angles[:, None, None] * np.array([0.0, 0.0, 1.0]))   # (3, 1, 3, 3)
    translations = np.array([[[0.0, 0.0, 0.0]], [[1.0, 2.0, 3.0]], [[3.0, 2.0, 1.0]]])
    same_r, same_t = core.sample_motion(rotations, translations, np.array([2.0, 0.0]))
    assert np.array_equal(same_r, rotations[[2, 0]]) and np.array_equal(same_t, translations[[2, 0]])
    r, t = core.sample_motion(rotations, translations, np.array([0.5, 1.25]))
    np.testing.assert_allclose(r, axis_angle_to_matrix(np.array([[[0, 0, 0.2]], [[0, 0, 0.55]]])), atol=1e-12)
    np.testing.assert_allclose(t, [[[0.5, 1.0, 1.5]], [[1.5, 2.0, 2.5]]], atol=1e-12)


def test_skeleton_mismatch_names_the_first_joint():
    names, parents = ["Hips", "Spine", "Head"], [-1, 0, 1]
    offsets = np.array([[0.0, 1.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.3, 0.0]])
    assert core.skeleton_mismatch(names, parents, offsets, names, parents, offsets, 1e-3) is None
    moved_root = offsets.copy()
    moved_root[0] = [5.0, 5.0, 5.0]
    assert core.skeleton_mismatch(names, parents, moved_root, names, parents, offsets, 1e-3, (0, 1, 2)) is None
    assert "'Hips'" in core.skeleton_mismatch(names, parents, moved_root, names, parents, offsets, 1e-3, (0, 2))
    assert "joint 1 is 'Chest'" in core.skeleton_mismatch(["Hips", "Chest", "Head"], parents, offsets, names, parents,
                                                          offsets, 1e-3)
    assert "parent" in core.skeleton_mismatch(names, [-1, 0, 0], offsets, names, parents, offsets, 1e-3)
    assert "'Head' is only in the bind skeleton" in core.skeleton_mismatch(names[:2], parents[:2], offsets[:2], names,
                                                                           parents, offsets, 1e-3)
    longer = offsets.copy()
    longer[2, 1] += 0.002
    assert "'Head'" in core.skeleton_mismatch(names, parents, longer, names, parents, offsets, 1e-3)


def test_residual_histogram_median():
    delta = np.zeros((2, 3, 3))
    delta[..., 0] = [[0.001, 0.002, 0.010], [0.003, 0.5, np.nan]]
    mask = np.isfinite(delta).all(axis=2)
    histogram = core.residual_histogram(delta, mask) + core.residual_histogram(delta[:1], mask[:1])
    values = np.concatenate([[1.0, 2.0, 10.0, 3.0, 500.0], [1.0, 2.0, 10.0]])
    assert core.histogram_median(histogram) == pytest.approx(np.median(values), abs=0.006)
    assert np.isnan(core.histogram_median(np.zeros(core.HISTOGRAM_BINS, dtype=np.int64)))



def test_an_interrupted_run_resumes_to_the_same_store(shot, tmp_path):
    """Stopped after 1 of its 3 tasks and resumed: the uninterrupted store and manifest (visible fraction, median
    from the recorded histograms); --resume with another --offset starts afresh."""
    from resume_checks import check_resume

    args = ["residuals", shot["tracks"], "--bind", shot["canonical"], "--motion", shot["motion_cm"],
            "--chunk-frames", "16", "--task-frames", "16", "--workers", "1"]
    check_resume(args, tmp_path / "resumed.residuals.zarr", tasks=1, kind="residuals", changed_args=["--offset", "1"])
