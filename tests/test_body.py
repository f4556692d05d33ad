"""Rotations, forward kinematics and LBS: against scipy and pybvh's golden values, against hand-built
truths, and numpy against torch."""

import numpy as np
import pytest
import torch
from conftest import DATA
from scipy.spatial.transform import Rotation

from soma_cli.body import kinematics, lbs, rotations
from soma_cli.formats import bvh

ORDERS = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]
RNG = np.random.default_rng(11)


def random_rotations(n, seed=0):
    return Rotation.random(n, random_state=seed).as_matrix()


def random_transforms(shape, seed=0):
    rng = np.random.default_rng(seed)
    n = int(np.prod(shape))
    return kinematics.rigid_transforms(random_rotations(n, seed).reshape(*shape, 3, 3),
                                       rng.normal(size=(*shape, 3)))


def assert_torch_matches(function, *args, atol=1e-12):
    """function(numpy args) == function(torch args) in float64, and the torch result is a tensor."""
    expected = function(*args)
    got = function(*[torch.from_numpy(np.ascontiguousarray(a)) if isinstance(a, np.ndarray) else a for a in args])
    assert isinstance(got, torch.Tensor)
    np.testing.assert_allclose(got.numpy(), expected, atol=atol, rtol=0)


# ---------------------------------------------------------------------------------------------------------
# rotations


def test_euler_zyx_matches_pybvh_golden_values():
    golden = np.load(DATA / "bvh" / "euler-reference-pybvh" / "euler_zyx_to_rotmat.npz")
    matrices = rotations.euler_to_matrix(golden["euler"], "ZYX")
    assert matrices.shape == (97, 3, 3)
    np.testing.assert_allclose(matrices, golden["rotmat"], atol=1e-12, rtol=0)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_all_orders_against_scipy_and_back(order):
    angles = RNG.uniform(-np.pi, np.pi, size=(500, 3))
    angles[:, 1] /= 2
    matrices = rotations.euler_to_matrix(angles, order)
    np.testing.assert_allclose(matrices, Rotation.from_euler(order, angles).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(rotations.matrix_to_euler(matrices, order), angles, atol=1e-10)
    degrees = np.degrees(angles)
    np.testing.assert_allclose(rotations.euler_to_matrix(degrees, order, degrees=True), matrices, atol=1e-12)
    np.testing.assert_allclose(rotations.matrix_to_euler(matrices, order, degrees=True), degrees, atol=1e-8)
    # gimbal lock: the middle angle at +-90 degrees still reproduces the matrix
    locked = angles.copy()
    locked[:, 1] = np.where(np.arange(500) % 2, np.pi / 2, -np.pi / 2)
    locked_matrices = rotations.euler_to_matrix(locked, order)
    back = rotations.euler_to_matrix(rotations.matrix_to_euler(locked_matrices, order), order)
    np.testing.assert_allclose(back, locked_matrices, atol=1e-12)
    near = angles.copy()
    near[:, 1] = np.pi / 2 - 10.0 ** -RNG.uniform(8, 16, size=500)
    near_matrices = rotations.euler_to_matrix(near, order)
    back = rotations.euler_to_matrix(rotations.matrix_to_euler(near_matrices, order), order)
    np.testing.assert_allclose(back, near_matrices, atol=1e-13)
    # an exact quarter turn about the middle axis (exact zeros in the matrix)
    quarter = np.rint(rotations.axis_rotation(order[1], np.pi / 2))
    np.testing.assert_allclose(rotations.euler_to_matrix(rotations.matrix_to_euler(quarter, order), order), quarter,
                               atol=1e-15)
    assert_torch_matches(lambda a: rotations.euler_to_matrix(a, order), angles)
    assert_torch_matches(lambda m: rotations.matrix_to_euler(m, order), matrices)


def test_euler_bad_order():
    with pytest.raises(ValueError):
        rotations.matrix_to_euler(np.eye(3), "XXY")
    with pytest.raises(ValueError):
        rotations.euler_to_matrix(np.zeros(2), "XYZ")


def test_axis_angle_and_quaternion_against_scipy():
    matrices = random_rotations(1000, seed=1)
    reference = Rotation.from_matrix(matrices)
    rotvec = rotations.matrix_to_axis_angle(matrices)
    np.testing.assert_allclose(rotvec, reference.as_rotvec(), atol=1e-12)
    np.testing.assert_allclose(rotations.axis_angle_to_matrix(rotvec), matrices, atol=1e-12)
    quaternion = reference.as_quat(scalar_first=True)
    quaternion *= np.sign(quaternion[:, :1])
    np.testing.assert_allclose(rotations.matrix_to_quaternion(matrices), quaternion, atol=1e-12)
    np.testing.assert_allclose(rotations.quaternion_to_matrix(quaternion), matrices, atol=1e-12)
    # tiny angles (Taylor branches) and exactly 180 degrees
    small = RNG.normal(size=(50, 3)) * 1e-7
    np.testing.assert_allclose(rotations.axis_angle_to_matrix(small), Rotation.from_rotvec(small).as_matrix(),
                               atol=1e-15)
    np.testing.assert_allclose(rotations.matrix_to_axis_angle(Rotation.from_rotvec(small).as_matrix()), small,
                               atol=1e-15)
    half_turns = np.pi * np.array([[1.0, 0, 0], [0, 0.6, 0.8], [0, 0, -1]])
    back = rotations.matrix_to_axis_angle(rotations.axis_angle_to_matrix(half_turns))
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), np.pi, atol=1e-12)
    np.testing.assert_allclose(np.abs(back), np.abs(half_turns), atol=1e-12)  # the axis up to sign
    for function, arg in [(rotations.matrix_to_axis_angle, matrices), (rotations.axis_angle_to_matrix, rotvec),
                          (rotations.matrix_to_quaternion, matrices), (rotations.quaternion_to_matrix, quaternion)]:
        assert_torch_matches(function, arg)


def test_rot6d_is_the_first_two_columns_and_gram_schmidt_back():
    matrices = random_rotations(200, seed=2)
    six = rotations.matrix_to_rot6d(matrices)
    np.testing.assert_array_equal(six[:, :3], matrices[:, :, 0])
    np.testing.assert_array_equal(six[:, 3:], matrices[:, :, 1])
    np.testing.assert_allclose(rotations.rot6d_to_matrix(six), matrices, atol=1e-12)
    # any non-degenerate 6D vector maps to a proper rotation whose first column is along a1
    raw = RNG.normal(size=(200, 6))
    out = rotations.rot6d_to_matrix(raw)
    np.testing.assert_allclose(np.swapaxes(out, 1, 2) @ out, np.broadcast_to(np.eye(3), out.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(out), 1.0, atol=1e-12)
    np.testing.assert_allclose(out[:, :, 0], raw[:, :3] / np.linalg.norm(raw[:, :3], axis=1, keepdims=True),
                               atol=1e-12)
    assert_torch_matches(rotations.rot6d_to_matrix, raw)
    assert_torch_matches(rotations.matrix_to_rot6d, matrices)


def test_rot6d_to_matrix_gradcheck():
    x = torch.tensor(RNG.normal(size=(4, 6)), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rotations.rot6d_to_matrix, (x,), eps=1e-6, atol=1e-7)


def test_slerp_and_resampling():
    r0, r1 = random_rotations(2, seed=5)
    rotvec = Rotation.from_matrix(r0.T @ r1).as_rotvec()
    for t in (0.0, 0.25, 0.5, 1.0):
        expected = r0 @ Rotation.from_rotvec(t * rotvec).as_matrix()
        np.testing.assert_allclose(rotations.slerp(r0, r1, t), expected, atol=1e-12)
    # constant angular speed: the angle from r0 grows linearly with t
    ts = np.linspace(0, 1, 11)
    path = rotations.slerp(np.broadcast_to(r0, (11, 3, 3)), np.broadcast_to(r1, (11, 3, 3)), ts)
    angles = np.linalg.norm(Rotation.from_matrix(np.swapaxes(path, 1, 2) @ r0).as_rotvec(), axis=1)
    np.testing.assert_allclose(angles, ts * np.linalg.norm(rotvec), atol=1e-12)
    # resampling (T, J, 3, 3): integer positions return the samples, half positions the midpoints
    sequence = random_rotations(5 * 2, seed=6).reshape(5, 2, 3, 3)
    np.testing.assert_allclose(rotations.interpolate_rotations(sequence, np.arange(5.0)), sequence, atol=1e-12)
    middle = rotations.interpolate_rotations(sequence, np.array([1.5, 9.0]))
    np.testing.assert_allclose(middle[0], rotations.slerp(sequence[1], sequence[2], 0.5), atol=1e-12)
    np.testing.assert_allclose(middle[1], sequence[4], atol=1e-12)  # clamped at the last frame
    assert_torch_matches(rotations.interpolate_rotations, sequence, np.array([0.3, 2.5, 3.9]))
    assert_torch_matches(lambda a, b: rotations.slerp(a, b, np.full(11, 0.3)),
                         np.broadcast_to(r0, (11, 3, 3)).copy(), path)


# ---------------------------------------------------------------------------------------------------------
# forward kinematics


def test_forward_kinematics_chain_by_hand_and_torch():
    parents = np.array([-1, 0, 1, 0])
    local_r = random_rotations(3 * 4, seed=7).reshape(3, 4, 3, 3)
    local_t = RNG.normal(size=(3, 4, 3))
    world = kinematics.forward_kinematics(parents, local_r, local_t)
    assert world.shape == (3, 4, 4, 4)
    local = kinematics.rigid_transforms(local_r, local_t)
    for t in range(3):
        expected = [local[t, 0], local[t, 0] @ local[t, 1], local[t, 0] @ local[t, 1] @ local[t, 2],
                    local[t, 0] @ local[t, 3]]
        np.testing.assert_allclose(world[t], expected, atol=1e-12)
    np.testing.assert_array_equal(world[..., 3, :], np.broadcast_to([0, 0, 0, 1.0], (3, 4, 4)))
    # rest offsets (J, 3) broadcast over frames
    offsets = RNG.normal(size=(4, 3))
    np.testing.assert_allclose(kinematics.forward_kinematics(parents, local_r, offsets),
                               kinematics.forward_kinematics(parents, local_r, np.broadcast_to(offsets, (3, 4, 3))),
                               atol=0)
    assert_torch_matches(lambda r, t: kinematics.forward_kinematics(parents, r, t), local_r, local_t)
    ends = kinematics.end_site_positions(world, [2, 3], [[1.0, 0, 0], [0, 0, 0]])
    np.testing.assert_allclose(ends[:, 0], world[:, 2, :3, 0] + world[:, 2, :3, 3], atol=1e-12)
    np.testing.assert_allclose(ends[:, 1], world[:, 3, :3, 3], atol=1e-12)
    with pytest.raises(ValueError, match="earlier joint"):
        kinematics.forward_kinematics([-1, 2, 0], local_r[:, :3], local_t[:, :3])


def test_forward_kinematics_is_differentiable():
    parents = [-1, 0, 1]
    six = torch.tensor(RNG.normal(size=(2, 3, 6)), requires_grad=True)
    offsets = torch.tensor(RNG.normal(size=(3, 3)))

    def tip(x):
        return kinematics.forward_kinematics(parents, rotations.rot6d_to_matrix(x), offsets)[..., 2, :3, 3]

    assert torch.autograd.gradcheck(tip, (six,), eps=1e-6, atol=1e-7)


# ---------------------------------------------------------------------------------------------------------
# LBS


def skinning_setup(n_frames=4, n_points=50, n_joints=6, seed=0):
    """A random skeleton pose: bind and posed world transforms, canonical points and normalised weights
    with 1-3 influences per point."""
    rng = np.random.default_rng(seed)
    parents = np.array([-1] + [int(rng.integers(0, j)) for j in range(1, n_joints)])
    offsets = rng.normal(size=(n_joints, 3))
    bind = kinematics.forward_kinematics(parents, random_rotations(n_joints, seed + 1), offsets)
    posed = kinematics.forward_kinematics(
        parents, random_rotations(n_frames * n_joints, seed + 2).reshape(n_frames, n_joints, 3, 3),
        offsets + rng.normal(size=(n_frames, n_joints, 3)) * 0.1)
    weights = np.zeros((n_points, n_joints))
    for k in range(n_points):
        joints = rng.choice(n_joints, size=int(rng.integers(1, 4)), replace=False)
        weights[k, joints] = rng.uniform(0.2, 1.0, size=joints.size)
    weights /= weights.sum(1, keepdims=True)
    points = rng.normal(size=(n_points, 3))
    return bind, posed, points, weights


def test_lbs_is_the_identity_at_the_bind_pose():
    bind, _, points, weights = skinning_setup()
    relative = lbs.relative_transforms(np.broadcast_to(bind, (3, *bind.shape)), bind)
    np.testing.assert_allclose(relative, np.broadcast_to(np.eye(4), relative.shape), atol=1e-12)
    np.testing.assert_allclose(lbs.linear_blend_skinning(points, weights, relative),
                               np.broadcast_to(points, (3, *points.shape)), atol=1e-12)


def test_one_hot_weights_move_points_rigidly_with_their_joint():
    bind, posed, points, _ = skinning_setup(n_joints=5)
    relative = lbs.relative_transforms(posed, bind)
    joint_of = np.arange(points.shape[0]) % 5
    weights = np.eye(5)[joint_of]
    skinned = lbs.linear_blend_skinning(points, weights, relative)
    expected = kinematics.transform_points(relative[:, joint_of], points)
    np.testing.assert_allclose(skinned, expected, atol=1e-12)
    # same as carrying the point into the joint's bind frame and out of its posed frame
    local = kinematics.transform_points(np.linalg.inv(bind[joint_of]), points)
    np.testing.assert_allclose(skinned, kinematics.transform_points(posed[:, joint_of], local), atol=1e-10)


def test_inverse_residual_recovers_a_planted_canonical_displacement():
    bind, posed, points, weights = skinning_setup(n_frames=5, n_points=80)
    relative = lbs.relative_transforms(posed, bind)
    planted = RNG.normal(size=(5, 80, 3)) * 0.05
    observed = lbs.linear_blend_skinning(points[None] + planted, weights, relative)
    delta = lbs.inverse_residual(observed, points, weights, relative)
    np.testing.assert_allclose(delta, planted, atol=1e-10)
    # LBS is linear in the point: the world residual is the blended rotation times delta
    blended = lbs.blended_rotation(weights, relative[..., :3, :3])
    world_residual = observed - lbs.linear_blend_skinning(points, weights, relative)
    np.testing.assert_allclose((blended @ planted[..., None])[..., 0], world_residual, atol=1e-12)
    # missing observations give NaN, the others are untouched
    observed[1, 3, 0] = np.nan
    observed[4, :10] = np.nan
    delta = lbs.inverse_residual(observed, points, weights, relative)
    assert np.isnan(delta[1, 3]).all() and np.isnan(delta[4, :10]).all()
    assert np.isnan(delta).any(-1).sum() == 11
    finite = ~np.isnan(delta).any(-1)
    np.testing.assert_allclose(delta[finite], planted[finite], atol=1e-10)


def test_inverse_residual_singular_blend_is_nan():
    """Half-half weights on +90 and -90 degrees about x blend to diag(1, 0, 0): no inverse exists."""
    rx = Rotation.from_euler("X", [[90], [-90]], degrees=True).as_matrix()
    transforms = kinematics.rigid_transforms(rx, np.zeros((2, 3)))[None]
    delta = lbs.inverse_residual(np.zeros((1, 2, 3)), np.ones((2, 3)), np.array([[0.5, 0.5], [1.0, 0.0]]),
                                 transforms)
    assert np.isnan(delta[0, 0]).all() and np.isfinite(delta[0, 1]).all()


def test_lbs_time_chunks_and_per_frame_points(monkeypatch):
    bind, posed, points, weights = skinning_setup(n_frames=7, n_points=30)
    relative = lbs.relative_transforms(posed, bind)
    whole = lbs.linear_blend_skinning(points, weights, relative)
    monkeypatch.setattr(lbs, "CHUNK_ELEMENTS", 12 * 30 * 2)  # 2 frames per chunk
    np.testing.assert_array_equal(lbs.linear_blend_skinning(points, weights, relative), whole)
    moving = points[None] + RNG.normal(size=(7, 30, 3))
    chunked = lbs.linear_blend_skinning(moving, weights, relative)
    for t in range(7):
        np.testing.assert_allclose(chunked[t], lbs.linear_blend_skinning(moving[t], weights, relative[t:t + 1])[0],
                                   atol=1e-12)
    observed = chunked + 0.01
    np.testing.assert_allclose(lbs.inverse_residual(observed, moving, weights, relative),
                               np.linalg.solve(lbs.blended_rotation(weights, relative[..., :3, :3]),
                                               np.full((7, 30, 3, 1), 0.01))[..., 0], atol=1e-10)


def test_lbs_numpy_equals_torch():
    bind, posed, points, weights = skinning_setup()
    relative = lbs.relative_transforms(posed, bind)
    observed = lbs.linear_blend_skinning(points, weights, relative) + RNG.normal(size=(4, 50, 3)) * 0.01
    observed[0, 0] = np.nan
    assert_torch_matches(lbs.relative_transforms, posed, bind)
    assert_torch_matches(lbs.linear_blend_skinning, points, weights, relative)
    assert_torch_matches(lbs.blended_rotation, weights, relative[..., :3, :3])
    assert_torch_matches(lbs.inverse_residual, observed, points, weights, relative)
    local = random_rotations(4 * 6, seed=9).reshape(4, 6, 3, 3)
    assert_torch_matches(lbs.pose_features, local, random_rotations(6, seed=10))
    # numpy weights with torch transforms (a canonical store's weights meet a network's poses)
    mixed = lbs.linear_blend_skinning(torch.from_numpy(points), weights, torch.from_numpy(relative))
    np.testing.assert_allclose(mixed.numpy(), lbs.linear_blend_skinning(points, weights, relative), atol=1e-12)


def test_pose_features():
    local = random_rotations(3 * 24, seed=12).reshape(3, 24, 3, 3)
    features = lbs.pose_features(local)
    assert features.shape == (3, 207)
    np.testing.assert_allclose(features[:, :9], (local[:, 1] - np.eye(3)).reshape(3, 9), atol=0)
    np.testing.assert_allclose(features[:, -9:], (local[:, 23] - np.eye(3)).reshape(3, 9), atol=0)
    rest = random_rotations(24, seed=13)
    relative = lbs.pose_features(local, rest)
    np.testing.assert_allclose(relative[:, 9:18], (rest[2].T @ local[:, 2] - np.eye(3)).reshape(3, 9), atol=1e-12)
    np.testing.assert_allclose(lbs.pose_features(np.broadcast_to(rest, (2, 24, 3, 3)), rest), 0.0, atol=1e-12)


def test_walk01_pose_features_and_skinning_follow_the_skeleton():
    """End to end on real motion: markers rigidly attached to walk01's joints (one-hot weights) follow the
    FK of the file, and the residual of exact observations is zero."""
    motion = bvh.read_bvh(DATA / "bvh" / "bvh-toolbox-walk01" / "walk01.bvh")
    world = motion.world_transforms()
    rest = bvh.Motion(motion.skeleton, motion.frame_time, np.zeros((1, motion.skeleton.n_channels)))
    bind = rest.world_transforms()[0]
    relative = lbs.relative_transforms(world, bind)
    joint_of = np.arange(19)
    points = bind[:, :3, 3] + np.array([0.0, 0.0, 5.0])  # 5 cm in front of each joint at rest
    skinned = lbs.linear_blend_skinning(points, np.eye(19), relative)
    np.testing.assert_allclose(skinned, kinematics.transform_points(world, np.array([0.0, 0.0, 5.0])), atol=1e-9)
    residual = lbs.inverse_residual(skinned, points, np.eye(19)[joint_of], relative)
    np.testing.assert_allclose(residual, 0.0, atol=1e-9)
    assert lbs.pose_features(motion.local_rotations()).shape == (101, 18 * 9)


def test_dual_quaternion_skinning_is_rigid_for_one_joint_and_keeps_a_twisted_radius():
    from soma_cli.body.lbs import dual_quaternion_skinning, linear_blend_skinning
    from soma_cli.body.rotations import axis_angle_to_matrix

    rng = np.random.default_rng(3)
    points = rng.normal(size=(50, 3))
    transforms = np.tile(np.eye(4), (4, 2, 1, 1))
    transforms[:, :, :3, :3] = axis_angle_to_matrix(rng.normal(size=(4, 2, 3)))
    transforms[:, :, :3, 3] = rng.normal(size=(4, 2, 3))
    one_hot = np.zeros((50, 2))
    one_hot[np.arange(50), rng.integers(0, 2, 50)] = 1.0
    np.testing.assert_allclose(dual_quaternion_skinning(points, one_hot, transforms),
                               linear_blend_skinning(points, one_hot, transforms), atol=1e-12)
    # a half-half blend of identity and a 170-degree twist about y: LBS pulls points towards the axis
    # (the candy wrapper), DQS turns them by 85 degrees at their radius
    ring = np.stack([np.cos(np.linspace(0, 2 * np.pi, 12)), np.zeros(12), np.sin(np.linspace(0, 2 * np.pi, 12))], 1)
    twist = np.tile(np.eye(4), (1, 2, 1, 1))
    twist[0, 1, :3, :3] = axis_angle_to_matrix(np.array([0.0, np.radians(170.0), 0.0]))
    half = np.full((12, 2), 0.5)
    dqs = dual_quaternion_skinning(ring, half, twist)[0]
    lbs = linear_blend_skinning(ring, half, twist)[0]
    np.testing.assert_allclose(np.linalg.norm(dqs[:, [0, 2]], axis=1), 1.0, atol=1e-12)
    assert np.linalg.norm(lbs[:, [0, 2]], axis=1).max() < 0.1
    expected = ring @ axis_angle_to_matrix(np.array([0.0, np.radians(85.0), 0.0])).T
    np.testing.assert_allclose(dqs, expected, atol=1e-12)
