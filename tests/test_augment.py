"""Limb recombination (soma_cli.model.augment): the limbs of a skeleton, the recombined pose checked against
forward kinematics of the recombined local rotations, and the residuals each landmark takes."""

import numpy as np

from soma_cli.body.kinematics import forward_kinematics
from soma_cli.body.lbs import pose_features, relative_transforms
from soma_cli.model.augment import landmark_limbs, limbs, recombine, subtree
from soma_cli.model.linear_fit import local_joints

# the CMU skeleton of the synthetic subject (31 joints)
CMU_NAMES = ["Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "RHipJoint", "RightUpLeg",
             "RightLeg", "RightFoot", "RightToeBase", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
             "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandIndex1", "LThumb",
             "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RightHandIndex1",
             "RThumb"]
CMU_PARENTS = np.array([-1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 9, 0, 11, 12, 13, 14, 15, 13, 17, 18, 19, 20, 21, 20, 13, 24,
                        25, 26, 27, 28, 27])


def random_rotations(rng, shape):
    q = rng.normal(size=shape + (4,))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def test_limbs_of_the_cmu_skeleton_are_the_legs_arms_and_head():
    found = [[CMU_NAMES[j] for j in limb] for limb in limbs(CMU_PARENTS)]
    roots = sorted(limb[0] for limb in found)
    assert roots == ["LHipJoint", "LeftShoulder", "Neck", "RHipJoint", "RightShoulder"]
    arm = next(limb for limb in found if limb[0] == "LeftShoulder")
    assert arm == ["LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandIndex1", "LThumb"]
    assert list(subtree(CMU_PARENTS, 0)) == list(range(31))  # the root's subtree is the skeleton
    assert list(subtree(CMU_PARENTS, 20)) == [20, 21, 22, 23]


def test_recombined_pose_is_forward_kinematics_of_the_recombined_rotations():
    rng = np.random.default_rng(3)
    n_frames, n_joints = 6, len(CMU_PARENTS)
    offsets = rng.normal(scale=0.1, size=(n_joints, 3))
    local = random_rotations(rng, (n_frames, n_joints))
    translations = np.broadcast_to(offsets, (n_frames, n_joints, 3)).copy()
    translations[:, 0] += rng.normal(size=(n_frames, 3))  # the root moves
    bind_world = forward_kinematics(CMU_PARENTS, np.broadcast_to(np.eye(3), (n_joints, 3, 3)), offsets)
    transforms = relative_transforms(forward_kinematics(CMU_PARENTS, local, translations), bind_world)
    features = pose_features(local)
    n_landmarks = 40
    weights = np.zeros((n_landmarks, n_joints))
    weights[np.arange(n_landmarks), rng.integers(0, n_joints, n_landmarks)] = 1.0
    joints = local_joints(weights, CMU_PARENTS, 1)
    limb_list = limbs(CMU_PARENTS)
    membership = landmark_limbs(joints, limb_list)
    delta = rng.normal(size=(n_frames, n_landmarks, 3))
    mask = rng.random((n_frames, n_landmarks)) < 0.9

    class Recorder:  # the generator recombine draws from, with its draws kept to check against
        def __init__(self, seed):
            self.rng = np.random.default_rng(seed)
            self.draws = []

        def random(self, n):
            out = self.rng.random(n)
            self.draws.append(out)
            return out

        def integers(self, low, high, size):
            out = self.rng.integers(low, high, size=size)
            self.draws.append(out)
            return out

    recorder = Recorder(5)
    out_features, out_delta, out_mask, out_transforms = recombine(
        features, delta, mask, transforms, CMU_PARENTS, limb_list, membership, recorder, fraction=0.7)
    chosen = np.flatnonzero(recorder.draws[0] < 0.7)
    partners = (chosen + recorder.draws[1]) % n_frames
    which = recorder.draws[2]
    assert len(chosen) > 0 and np.all(partners != chosen)
    untouched = np.setdiff1d(np.arange(n_frames), chosen)
    for name, before, after in (("features", features, out_features), ("delta", delta, out_delta),
                                ("mask", mask, out_mask), ("transforms", transforms, out_transforms)):
        assert np.array_equal(before[untouched], after[untouched]), name
    for a, b, i in zip(chosen, partners, which):
        limb = limb_list[i]
        mixed_local = local[a].copy()
        mixed_local[limb] = local[b, limb]
        mixed_translations = translations[a].copy()  # a limb has no root: its joints' offsets are the rest's
        expected = relative_transforms(forward_kinematics(CMU_PARENTS, mixed_local[None], mixed_translations[None]),
                                       bind_world)[0]
        np.testing.assert_allclose(out_transforms[a], expected, atol=1e-9)
        np.testing.assert_allclose(out_features[a], pose_features(mixed_local[None])[0], atol=1e-12)
        inside, mixed, outside = membership[:, i] == 1, membership[:, i] == -1, membership[:, i] == 0
        assert np.array_equal(out_delta[a, inside], delta[b, inside])
        assert np.array_equal(out_mask[a, inside], mask[b, inside])
        assert not out_mask[a, mixed].any()
        assert np.array_equal(out_delta[a, outside], delta[a, outside])
        assert np.array_equal(out_mask[a, outside], mask[a, outside])
    # the inputs are left as they were
    assert np.array_equal(features, pose_features(local))


def test_landmark_membership_by_the_joints_a_residual_depends_on():
    limb_list = limbs(CMU_PARENTS)
    arm = next(i for i, limb in enumerate(limb_list) if limb[0] == CMU_NAMES.index("LeftShoulder"))
    weights = np.zeros((3, len(CMU_PARENTS)))
    weights[0, CMU_NAMES.index("LeftForeArm")] = 1.0  # forearm: LeftForeArm and its parent LeftArm
    weights[1, CMU_NAMES.index("LeftShoulder")] = 1.0  # the shoulder sees Spine1 too
    weights[2, CMU_NAMES.index("RightLeg")] = 1.0
    membership = landmark_limbs(local_joints(weights, CMU_PARENTS, 1), limb_list)
    assert membership[:, arm].tolist() == [1, -1, 0]


def test_nothing_recombined_at_fraction_zero():
    rng = np.random.default_rng(0)
    features, delta = rng.normal(size=(4, 270)), rng.normal(size=(4, 5, 3))
    mask, transforms = np.ones((4, 5), bool), np.broadcast_to(np.eye(4), (4, 31, 4, 4)).copy()
    out = recombine(features, delta, mask, transforms, CMU_PARENTS, limbs(CMU_PARENTS),
                    np.zeros((5, 5), np.int8), rng, fraction=0.0)
    for before, after in zip((features, delta, mask, transforms), out):
        assert np.array_equal(before, after)
