"""Procedural protocol motions and the markerless-mocap error model (soma_cli/synthetic/motions.py).

The skeleton is the real bind skeleton of the synthetic subject: joints of the bundled MakeHuman hm08 mesh
placed by MPFB2's cmu_mb rig, arms straightened into the T-pose by synthetic.body (no mesh pipeline needed).
Run with `-s` to see the range-of-motion table and the error-model numbers.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from soma_cli.body.kinematics import forward_kinematics
from soma_cli.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from soma_cli.errors import InputError
from soma_cli.synthetic import motions as M

DURATION_S = 9.0
SEEDS = (0, 1)


@pytest.fixture(scope="module")
def skeleton():
    from soma_cli.synthetic import body

    vertices, _ = body.read_base_mesh()
    parents, heads, _, knuckles = body.read_rig(vertices)
    a_pose = heads - np.where(parents[:, None] >= 0, heads[np.maximum(parents, 0)], 0.0)
    bind = forward_kinematics(parents, body.t_pose_local_rotations(parents, heads, knuckles), a_pose)[:, :3, 3]
    offsets = bind - np.where(parents[:, None] >= 0, bind[np.maximum(parents, 0)], 0.0)
    return SimpleNamespace(joint_names=body.JOINT_NAMES, parents=parents, offsets=offsets, vertices=vertices)


@pytest.fixture(scope="module")
def motions(skeleton):
    return {(e, s): M.make_motion(e, skeleton, duration_s=DURATION_S, seed=s) for e in M.EXERCISES for s in SEEDS}


def _index(skeleton, name):
    return list(skeleton.joint_names).index(name)


def _positions(skeleton, rotations, root):
    translations = np.broadcast_to(skeleton.offsets, rotations.shape[:2] + (3,)).copy()
    translations[:, 0] = root
    return forward_kinematics(skeleton.parents, rotations, translations)[:, :, :3, 3]


def _angles(motion, skeleton, joint):
    return M.joint_angles(motion.local_rotations, skeleton)[:, _index(skeleton, joint)]


# ------------------------------------------------------------------------------------------------ axes


def test_body_axes_and_joint_frames_follow_the_geometry(skeleton):
    rig = M._rig(skeleton)
    # MakeHuman: faces +Z (the nose is the front-most head vertex), its left is +X
    head = skeleton.vertices[:13380][skeleton.vertices[:13380, 1] > 0.65]
    assert head[head[:, 2].argmax(), 0] == pytest.approx(0.0, abs=1e-6) and head[:, 2].max() > 0.15
    np.testing.assert_allclose(rig.forward, [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(rig.left, [1, 0, 0], atol=1e-9)
    # elbow flexion of the T-pose arm: about d x forward = -Y (left), +Y (right); the hand swings forward
    for side, axis in (("Left", [0, -1, 0]), ("Right", [0, 1, 0])):
        fore = _index(skeleton, side + "ForeArm")
        np.testing.assert_allclose(rig.frames[fore][:, 0], axis, atol=0.02)
        rotations = np.broadcast_to(np.eye(3), (1, len(skeleton.parents), 3, 3)).copy()
        rotations[0, fore] = axis_angle_to_matrix(np.radians(90.0) * np.asarray(axis, float))
        angles = M.joint_angles(rotations, skeleton)[0, fore]
        np.testing.assert_allclose(angles, [90.0, 0.0, 0.0], atol=1e-6)
        hand = _positions(skeleton, rotations, skeleton.offsets[0][None])[0, _index(skeleton, side + "Hand")]
        elbow = skeleton.offsets[0] + sum(skeleton.offsets[_index(skeleton, n)] for n in
                                          ("Spine", "LowerBack", "Spine1", side + "Shoulder", side + "Arm",
                                           side + "ForeArm"))
        assert hand[2] - elbow[2] > 0.2  # forward
    # knee flexion about ~+X, hip flexion about ~-X (both sides), perpendicular to the spread legs' bones
    for side in ("Left", "Right"):
        for joint, sign in (("Leg", 1.0), ("UpLeg", -1.0)):
            k = _index(skeleton, side + joint)
            assert sign * rig.frames[k][0, 0] > 0.95 and abs(rig.frames[k][:, 0] @ rig.bone[k]) < 1e-9


def test_joint_angles_invert_the_chart(skeleton):
    rng = np.random.default_rng(3)
    angles = rng.uniform(-80, 80, size=(50, len(skeleton.parents), 3))
    back = M.joint_angles(M.rotations_from_angles(angles, skeleton), skeleton)
    np.testing.assert_allclose(back, angles, atol=1e-8)


# -------------------------------------------------------------------------------------------- protocol


def test_protocol_and_split_hold_every_exercise_twice():
    names = [s.name for s in M.PROTOCOL]
    assert len(names) == len(set(names)) == 2 * len(M.EXERCISES)
    assert [s.part for s in M.PROTOCOL] == sorted(s.part for s in M.PROTOCOL)
    train, test = M.SPLIT["train"], M.SPLIT["test"]
    assert not set(train) & set(test) and sorted(train + test) == sorted(names)
    by_name = {s.name: s for s in M.PROTOCOL}
    for split in (train, test):
        assert sorted(by_name[n].exercise for n in split) == sorted(M.EXERCISES)
    assert {by_name[n].load for n in test if by_name[n].part == 2} == {"heavy"}


# ------------------------------------------------------------------------------------- motion validity


@pytest.mark.parametrize("exercise", M.EXERCISES)
def test_motion_is_valid(motions, skeleton, exercise):
    for seed in SEEDS:
        m = motions[exercise, seed]
        r, t = m.local_rotations, m.root_translation
        n = int(round(DURATION_S * M.FPS))
        assert r.shape == (n, len(skeleton.parents), 3, 3) and t.shape == (n, 3) and m.n_reps >= 1
        assert r.dtype == np.float64 and np.isfinite(r).all() and np.isfinite(t).all()
        assert np.abs(r @ np.swapaxes(r, -1, -2) - np.eye(3)).max() < 1e-9
        assert np.abs(np.linalg.det(r) - 1).max() < 1e-9
        assert M.joint_limit_violations(r, skeleton, tolerance_deg=1e-6) == []
        # bounded second differences: joints <= 25 deg/frame^2 (~270 rad/s^2), root <= 25 mm/frame^2
        steps = matrix_to_axis_angle(np.swapaxes(r[:-1], -1, -2) @ r[1:])
        assert np.degrees(np.linalg.norm(np.diff(steps, axis=0), axis=-1)).max() < 25.0
        assert np.linalg.norm(np.diff(t, 2, axis=0), axis=-1).max() < 0.025
        # starts and ends at rest in the exercise's neutral pose
        for a, b in ((0, 1), (-1, -2)):
            assert np.abs(r[a] - r[b]).max() < 1e-6 and np.abs(t[a] - t[b]).max() < 1e-6
        joints = slice(1, None) if exercise == "walking" else slice(None)
        assert np.abs(r[0, joints] - r[-1, joints]).max() < 1e-6


@pytest.mark.parametrize("exercise", M.STANDING_EXERCISES)
def test_standing_feet_stay_on_the_floor(motions, skeleton, exercise):
    for seed in SEEDS:
        m = motions[exercise, seed]
        clearance = M.foot_clearance(m.local_rotations, m.root_translation, skeleton)  # (T, 4)
        per_foot = clearance.reshape(-1, 2, 2).min(axis=2)  # lower point of each foot
        lowest = per_foot.min(axis=1)
        if exercise == "walking":  # the ball joint dips as the foot rolls over its contact point
            assert lowest.min() > -0.015 and lowest.max() < 0.002
        else:
            assert np.abs(lowest).max() < 1e-6
        if exercise not in ("walking", "lunges"):  # both feet planted and still
            assert np.abs(per_foot).max() < 1e-6
            feet = _positions(skeleton, m.local_rotations, m.root_translation)[:, [
                _index(skeleton, "LeftFoot"), _index(skeleton, "RightFoot")]]
            assert np.abs(feet - feet[0]).max() < 1e-6


def test_push_ups_hold_a_plank_on_hands_and_toes(motions, skeleton):
    floor = M.floor_height(skeleton)
    for seed in SEEDS:
        m = motions["push_ups", seed]
        p = _positions(skeleton, m.local_rotations, m.root_translation)
        balls = p[:, [_index(skeleton, "LeftToeBase"), _index(skeleton, "RightToeBase")]]
        wrists = p[:, [_index(skeleton, "LeftHand"), _index(skeleton, "RightHand")]]
        np.testing.assert_allclose(balls[..., 1], floor + M.PUSH_UP_BALL_HEIGHT_M, atol=1e-6)
        np.testing.assert_allclose(wrists[..., 1], floor + M.PUSH_UP_WRIST_HEIGHT_M, atol=1e-6)
        assert np.abs(wrists - wrists[0]).max() < 1e-6 and np.abs(balls - balls[0]).max() < 1e-6
        # body prone and near horizontal: ankle -> neck line 5-30 deg above the floor, face down
        line = p[:, _index(skeleton, "Neck")] - p[:, [_index(skeleton, "LeftFoot"),
                                                       _index(skeleton, "RightFoot")]].mean(axis=1)
        inclination = np.degrees(np.arcsin(line[:, 1] / np.linalg.norm(line, axis=1)))
        assert 5.0 < inclination.min() and inclination.max() < 30.0
        elbow = _angles(m, skeleton, "LeftForeArm")[:, 0]
        assert elbow.min() < 20.0 and elbow.max() > 70.0


# ------------------------------------------------------------------------------------------ smoothness


def _max_differences(motion):
    r, t = motion.local_rotations, motion.root_translation
    steps = matrix_to_axis_angle(np.swapaxes(r[:-1], -1, -2) @ r[1:])
    return (np.linalg.norm(np.diff(steps, axis=0), axis=-1).max(),
            np.linalg.norm(np.diff(steps, 2, axis=0), axis=-1).max(),
            np.linalg.norm(np.diff(t, 2, axis=0), axis=-1).max(),
            np.linalg.norm(np.diff(t, 3, axis=0), axis=-1).max())


@pytest.mark.parametrize("exercise", M.EXERCISES)
def test_motion_is_c2(motions, skeleton, exercise):
    """Sampled 4x finer, a C2 curve's 2nd differences shrink 16x and its 3rd differences 64x; a kink in the
    velocity (C0) shrinks the 2nd only ~3x, a jump in the acceleration (C1) the 3rd only 16-22x (measured on
    |t - t0| and (t - t0)^2 steps; the motions give >= 10.6 and >= 33.8 over seeds 0-5)."""
    coarse = _max_differences(motions[exercise, 0])
    fine = _max_differences(M.make_motion(exercise, skeleton, duration_s=DURATION_S, seed=0, fps=100.0))
    assert coarse[0] / fine[0] > 8.0 and coarse[1] / fine[1] > 28.0
    if coarse[2] > 1e-9:  # the root moves
        assert coarse[2] / fine[2] > 8.0 and coarse[3] / fine[3] > 28.0


# ------------------------------------------------------------------------------------- seeds, variation


def test_same_seed_reproduces_and_seeds_differ(motions, skeleton):
    for exercise in M.EXERCISES:
        again = M.make_motion(exercise, skeleton, duration_s=DURATION_S, seed=SEEDS[0])
        first, second = motions[exercise, SEEDS[0]], motions[exercise, SEEDS[1]]
        assert np.array_equal(again.local_rotations, first.local_rotations)
        assert np.array_equal(again.root_translation, first.root_translation)
        difference = matrix_to_axis_angle(np.swapaxes(first.local_rotations, -1, -2) @ second.local_rotations)
        assert np.degrees(np.linalg.norm(difference, axis=-1)).max() > 5.0, exercise


# ------------------------------------------------------------------------------- anatomy of each motion

KEY_JOINTS = (("Hips", 0, "pelvis pitch"), ("LowerBack", 0, "lumbar flex"), ("LeftUpLeg", 0, "hip flex"),
              ("LeftLeg", 0, "knee flex"), ("LeftFoot", 0, "ankle dorsi"), ("LeftArm", 0, "shoulder up"),
              ("LeftArm", 1, "shoulder out"), ("LeftArm", 2, "humeral rot"), ("LeftForeArm", 0, "elbow flex"),
              ("LeftForeArm", 2, "supination"), ("LeftHand", 0, "wrist flex"))


def test_range_of_motion_is_anatomical(motions, skeleton):
    rows, rom = [], {}
    for exercise in M.EXERCISES:
        m = motions[exercise, 0]
        angles = M.joint_angles(m.local_rotations, skeleton)
        rom[exercise] = {}
        cells = []
        for joint, axis, label in KEY_JOINTS:
            a = angles[:, _index(skeleton, joint), axis]
            rom[exercise][label] = (a.min(), a.max())
            cells.append(f"{a.min():6.0f}..{a.max():4.0f}")
        rows.append(f"{exercise:27s} " + " ".join(cells))
    header = f"{'range of motion (deg), seed 0':27s} " + " ".join(f"{label[:12]:>12s}" for _, _, label in KEY_JOINTS)
    print("\n" + header + "\n" + "\n".join(rows))

    def span(exercise, label):
        lo, hi = rom[exercise][label]
        return hi - lo

    # squat: hips, knees and ankles flex together, trunk leans
    assert rom["squats"]["knee flex"][1] > 90 and rom["squats"]["hip flex"][1] > 80
    assert rom["squats"]["ankle dorsi"][1] > 15 and rom["squats"]["pelvis pitch"][1] > 15
    # curls: elbow 0-140 with little shoulder motion; supinated
    assert rom["bicep_curls"]["elbow flex"][0] < 15 and 120 < rom["bicep_curls"]["elbow flex"][1] <= 145
    assert span("bicep_curls", "shoulder up") < 20 and rom["bicep_curls"]["supination"][1] > 50
    # overhead triceps: arms up (flexion path, twist near its neutral 90), elbow range > 80
    assert rom["overhead_triceps_extension"]["shoulder up"][1] > 60
    assert span("overhead_triceps_extension", "elbow flex") > 80
    # press: from the rack (elbow > 100) to overhead (elbow < 20)
    assert rom["military_press"]["elbow flex"][1] > 100 and rom["military_press"]["shoulder up"][1] > 60
    # rows and deadlifts: hip hinge
    assert rom["bent_over_rows"]["pelvis pitch"][1] > 40 and rom["bent_over_rows"]["elbow flex"][1] > 80
    assert rom["deadlifts"]["pelvis pitch"][1] > 45 and rom["deadlifts"]["knee flex"][1] > 45
    # lunges and walking: legs flex
    assert rom["lunges"]["knee flex"][1] > 75 and rom["walking"]["knee flex"][1] > 40
    assert span("walking", "hip flex") > 40
    # arm circles: the arm goes round well above and below its base
    assert span("arm_rotation", "shoulder up") > 40
    # push-ups: prone (pelvis pitched 60-90 deg from upright)
    assert 60 < rom["push_ups"]["pelvis pitch"][0] and rom["push_ups"]["pelvis pitch"][1] < 90


def test_squat_lowers_the_root_and_walking_advances_with_counter_swing(motions, skeleton):
    squat = motions["squats", 0]
    assert squat.root_translation[0, 1] - squat.root_translation[:, 1].min() > 0.25
    walk = motions["walking", 0]
    path = np.linalg.norm(np.diff(walk.root_translation[:, [0, 2]], axis=0), axis=1).sum()
    assert path > 0.8 * (DURATION_S - 3.0)  # about 1 m/s once under way
    # arms swing against the legs: left hip flexion vs right arm forward swing
    hip = _angles(walk, skeleton, "LeftUpLeg")[:, 0]
    right_arm = _angles(walk, skeleton, "RightArm")[:, 0]
    left_arm = _angles(walk, skeleton, "LeftArm")[:, 0]
    assert np.corrcoef(hip, right_arm)[0, 1] > 0.5 and np.corrcoef(hip, left_arm)[0, 1] < -0.5


# ---------------------------------------------------------------------------------------- mocap error


def _error_angles(truth, corrupted):
    return np.degrees(np.linalg.norm(matrix_to_axis_angle(np.swapaxes(truth, -1, -2) @ corrupted), axis=-1))


def test_mocap_error_has_the_documented_size_and_is_smooth(motions, skeleton):
    m = motions["walking", 0]
    r, t = m.local_rotations, m.root_translation
    for noise, bias in ((2.0, 0.0), (0.0, 2.0), (1.5, 1.5)):
        r2, t2 = M.mocap_pose_error(r, t, seed=4, noise_deg=noise, bias_deg=bias, translation_noise_m=0.005)
        angle = _error_angles(r, r2)
        expected = np.hypot(noise, bias)
        assert abs(angle.mean() - expected) < 0.3 * expected
        if bias == 0.0 or noise == 0.0:
            np.testing.assert_allclose(np.sqrt(np.mean(angle ** 2, axis=0)), expected, rtol=1e-6)
        np.testing.assert_allclose(np.sqrt(np.mean(np.sum((t2 - t) ** 2, axis=1))), 0.005, rtol=1e-6)
        assert np.abs(r2 @ np.swapaxes(r2, -1, -2) - np.eye(3)).max() < 1e-9
    # noise: a few Hz, not white: consecutive frames correlated, little power above twice the band
    r2, _ = M.mocap_pose_error(r, t, seed=4, noise_deg=2.0, bias_deg=0.0, noise_band_hz=3.0)
    error = matrix_to_axis_angle(np.swapaxes(r, -1, -2) @ r2).reshape(len(r), -1)
    error = error - error.mean(axis=0)
    lag1 = np.sum(error[1:] * error[:-1], axis=0) / np.sum(error ** 2, axis=0)
    assert lag1.mean() > 0.75  # white noise: ~0
    power = np.abs(np.fft.rfft(error, axis=0)) ** 2
    frequency = np.fft.rfftfreq(len(r), d=1.0 / m.fps)
    assert power[frequency > 6.0].sum() / power.sum() < 0.05
    # bias: nearly constant over a shot shorter than its period
    r3, _ = M.mocap_pose_error(r, t, seed=4, noise_deg=0.0, bias_deg=2.0, bias_period_s=20.0)
    bias = matrix_to_axis_angle(np.swapaxes(r, -1, -2) @ r3)
    assert np.degrees(np.linalg.norm(np.diff(bias, axis=0), axis=-1)).max() < 0.05
    # same seed, same error; other seed, other error; the input is left alone
    again, _ = M.mocap_pose_error(r, t, seed=4, noise_deg=2.0, bias_deg=0.0, noise_band_hz=3.0)
    other, _ = M.mocap_pose_error(r, t, seed=5, noise_deg=2.0, bias_deg=0.0, noise_band_hz=3.0)
    assert np.array_equal(again, r2) and not np.allclose(other, r2)
    assert np.array_equal(m.local_rotations, motions["walking", 0].local_rotations)


def test_default_mocap_error_moves_joints_a_few_millimetres(motions, skeleton):
    errors = []
    for exercise in M.EXERCISES:
        m = motions[exercise, 0]
        r2, t2 = M.mocap_pose_error(m.local_rotations, m.root_translation, seed=9)
        true = _positions(skeleton, m.local_rotations, m.root_translation)
        seen = _positions(skeleton, r2, t2)
        errors.append(np.linalg.norm(true - seen, axis=-1).mean() * 1000)
    print("\nmean joint position error of the default mocap error model (mm): "
          + ", ".join(f"{e}: {v:.1f}" for e, v in zip(M.EXERCISES, errors)))
    assert 2.5 < np.mean(errors) < 8.0  # 4.1 mm measured at 0.25 + 0.25 deg


def test_min_duration_fits_every_exercise_and_seed(skeleton):
    for exercise in M.EXERCISES:
        for seed in SEEDS:
            m = M.make_motion(exercise, skeleton, duration_s=M.MIN_DURATION_S, seed=seed)
            assert m.n_reps >= 1 and M.joint_limit_violations(m.local_rotations, skeleton, 1e-6) == []


# ------------------------------------------------------------------------------------------ bad input


def test_bad_input_is_an_input_error(skeleton):
    with pytest.raises(InputError, match="unknown exercise"):
        M.make_motion("yoga", skeleton, duration_s=8, seed=0)
    with pytest.raises(InputError, match="too short"):
        M.make_motion("squats", skeleton, duration_s=3, seed=0)
    with pytest.raises(InputError, match="seed"):
        M.make_motion("squats", skeleton, duration_s=8, seed=-2)
    mirrored = SimpleNamespace(joint_names=skeleton.joint_names, parents=skeleton.parents,
                               offsets=skeleton.offsets * [-1.0, 1.0, 1.0])
    with pytest.raises(InputError, match="mirrored"):
        M.make_motion("squats", mirrored, duration_s=8, seed=0)
    short = SimpleNamespace(names=list(skeleton.joint_names)[:20], parents=skeleton.parents[:20],
                            offsets=skeleton.offsets[:20])
    with pytest.raises(InputError, match="missing"):
        M.make_motion("squats", short, duration_s=8, seed=0)
    with pytest.raises(InputError, match="noise_deg"):
        M.mocap_pose_error(np.broadcast_to(np.eye(3), (5, 2, 3, 3)), np.zeros((5, 3)), seed=0, noise_deg=-1)
