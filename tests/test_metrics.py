"""The evaluation metrics (soma_cli.evaluation.metrics) on hand-made cases whose answers are known: a shifted
marker set, an inflated layer, a layer pushed through another, and the streaming summaries against numpy."""

from __future__ import annotations

import numpy as np
import pytest

from soma_cli.body.lbs import linear_blend_skinning
from soma_cli.body.rotations import axis_rotation
from soma_cli.evaluation import metrics


def sphere(subdivisions=2, radius=1.0):
    """An icosphere (faces counter-clockwise from outside) -> vertices (N, 3), faces (F, 3)."""
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def random_pose(n_frames, n_joints, seed):
    """(T, J, 4, 4) rigid transforms with random rotations (up to ~70 deg) and translations (10 cm)."""
    rng = np.random.default_rng(seed)
    transforms = np.tile(np.eye(4), (n_frames, n_joints, 1, 1))
    for j in range(n_joints):
        axis = "XYZ"[j % 3]
        transforms[:, j, :3, :3] = axis_rotation(axis, rng.uniform(-1.2, 1.2, n_frames)) @ \
            axis_rotation("XYZ"[(j + 1) % 3], rng.uniform(-0.5, 0.5, n_frames))
        transforms[:, j, :3, 3] = rng.normal(0, 0.1, (n_frames, 3))
    return transforms


# ---------------------------------------------------------------------------------------------------------
# marker tracking


def test_a_shifted_marker_set_has_the_shift_as_error_everywhere():
    rng = np.random.default_rng(0)
    n_frames, n_landmarks, n_joints = 7, 30, 3
    p_bind = rng.normal(0, 0.2, (n_landmarks, 3))
    weights = rng.dirichlet([1, 1, 1], n_landmarks)
    transforms = random_pose(n_frames, n_joints, 1)
    delta = rng.normal(0, 0.01, (n_frames, n_landmarks, 3))
    mask = rng.random((n_frames, n_landmarks)) > 0.25
    blended = metrics.marker_blended_rotations(weights, transforms)
    observed = linear_blend_skinning(p_bind[None] + delta, weights, transforms)
    shift = np.array([0.006, -0.008, 0.0])                                   # 10 mm
    # the prediction that lands every marker 10 mm from its observation: delta^ = delta + B^-1 shift
    delta_hat = delta + np.linalg.solve(blended, np.broadcast_to(shift, delta.shape)[..., None])[..., 0]
    errors = metrics.posed_marker_errors(delta, mask, blended, delta_hat)
    np.testing.assert_allclose(errors[mask], 0.010, rtol=1e-10)
    assert np.isnan(errors[~mask]).all()
    # the same numbers from world positions, posing the predicted landmarks by LBS
    predicted = linear_blend_skinning(p_bind[None] + delta_hat, weights, transforms)
    np.testing.assert_allclose(metrics.marker_errors(observed, predicted)[mask], 0.010, rtol=1e-9)
    # LBS: |p* - p(theta)|, the baseline's error, from the residuals alone
    lbs_world = np.linalg.norm(observed - linear_blend_skinning(p_bind, weights, transforms), axis=-1)
    np.testing.assert_allclose(metrics.posed_marker_errors(delta, mask, blended)[mask], lbs_world[mask], rtol=1e-10)
    stats = metrics.ErrorStats().add(errors * 1e3)
    assert stats.count == mask.sum() and stats.mean == pytest.approx(10.0, abs=1e-9)
    assert abs(stats.median - 10.0) <= 0.005 + 1e-9 and abs(stats.p90 - 10.0) <= 0.005 + 1e-9


def test_blended_rotations_and_landmark_fields_of_unbound_landmarks_are_nan():
    transforms = random_pose(4, 2, 3)
    weights = np.array([[0.25, 0.75], [np.nan, np.nan], [1.0, 0.0]])
    blended = metrics.marker_blended_rotations(weights, transforms)
    np.testing.assert_allclose(blended[:, 0], 0.25 * transforms[:, 0, :3, :3] + 0.75 * transforms[:, 1, :3, :3])
    np.testing.assert_allclose(blended[:, 2], transforms[:, 0, :3, :3])
    assert np.isnan(blended[:, 1]).all()
    # a linear field A v + c interpolates exactly at the barycentric points
    vertices, faces = sphere(1)
    a, c = np.array([[1.0, 2, 0], [0, 1, 0], [3, 0, 1]]), np.array([0.1, 0.2, 0.3])
    field = np.stack([vertices @ a.T + c, 2 * (vertices @ a.T + c)])
    marker_face, bary = np.array([3, -1, 10]), np.array([[0.2, 0.3, 0.5], [np.nan] * 3, [1, 0, 0]])
    points = np.einsum("lk,lkc->lc", np.nan_to_num(bary), vertices[faces[np.maximum(marker_face, 0)]])
    at = metrics.landmark_field(field, faces, marker_face, bary)
    np.testing.assert_allclose(at[0, [0, 2]], points[[0, 2]] @ a.T + c)
    np.testing.assert_allclose(at[1, [0, 2]], 2 * (points[[0, 2]] @ a.T + c))
    assert np.isnan(at[:, 1]).all()


def test_dynamic_region_error_averages_the_observations_over_the_threshold():
    baseline = np.array([[10.0, 16.0, 21.0], [30.0, 20.0, np.nan]])
    model = np.array([[5.0, 8.0, 10.0], [12.0, 100.0, 1.0]])
    sums, counts = metrics.dynamic_region_sums(model, baseline, (15.0, 20.0, 25.0))
    # > 15: 16, 21, 30, 20 (8, 10, 12, 100); > 20 (strict): 21, 30; > 25: 30; the NaN baseline is not visible
    np.testing.assert_array_equal(counts, [4, 2, 1])
    np.testing.assert_allclose(sums / counts, [130 / 4, 11.0, 12.0])
    sums, counts = metrics.dynamic_region_sums(baseline, baseline, (15.0, 20.0, 25.0))
    np.testing.assert_allclose(sums / counts, [87 / 4, 25.5, 30.0])
    _, counts = metrics.dynamic_region_sums(model, baseline, (100.0,))
    assert counts[0] == 0


def test_streaming_summaries_match_numpy_and_add_up():
    rng = np.random.default_rng(5)
    values = rng.gamma(2.0, 6.0, 20001)                                       # mm
    stats = metrics.ErrorStats().add(values[:7000]).merge(metrics.ErrorStats().add(values[7000:]))
    assert stats.count == values.size and stats.mean == pytest.approx(values.mean(), rel=1e-12)
    for q in (0.0, 0.1, 0.5, 0.9, 0.99, 1.0):
        assert abs(stats.quantile(q) - np.quantile(values, q)) <= 0.005 + 1e-9, q
    even = metrics.ErrorStats().add([1.0, 2.0, 3.0, 10.0, np.nan])
    assert even.count == 4 and even.median == pytest.approx(2.505, abs=1e-9)   # (2.005 + 3.005) / 2, bin centres
    assert np.isnan(metrics.ErrorStats().median) and np.isnan(metrics.ErrorStats().mean)
    coarse = metrics.ErrorStats(0.1, 10_000).add(values)
    assert abs(coarse.p90 - np.quantile(values, 0.9)) <= 0.05 + 1e-9
    with pytest.raises(ValueError):
        stats.merge(coarse)


# ---------------------------------------------------------------------------------------------------------
# volume change


def test_an_inflated_layer_changes_every_prism_by_the_known_ratio():
    """Between concentric spheres of radii r < R (one triangulation, origin inside) each prism is a scaled
    pyramid difference, volume (R^3 - r^3) det / 6, which the 2-point rule integrates exactly: inflating the
    outer layer from R = 1 to a changes every prism by (a^3 - r^3) / (1 - r^3) - 1."""
    unit, faces = sphere(2)
    outer, inner = unit, 0.5 * unit
    kept, rest = metrics.valid_rest_prisms(outer, inner, faces)
    assert len(kept) == len(faces) and (rest > 0).all()
    frames = np.stack([outer, 1.1 * outer, 0.9 * outer])
    change = metrics.volume_change_percent(frames, np.broadcast_to(inner, frames.shape), kept, rest)
    expected = [0.0, 100 * ((1.1 ** 3 - 0.125) / 0.875 - 1), 100 * (1 - (0.9 ** 3 - 0.125) / 0.875)]
    np.testing.assert_allclose(change, expected, rtol=1e-12, atol=1e-12)
    # a rigid motion of both layers keeps every volume
    rotation = axis_rotation("Y", np.array([0.7]))[0]
    moved = metrics.volume_change_percent((outer @ rotation.T + 0.3)[None], (inner @ rotation.T + 0.3)[None], kept,
                                          rest)
    np.testing.assert_allclose(moved, [0.0], atol=1e-10)
    # the outer layer pushed through the inner one (radius 0.25 < 0.5): inverted prisms, more than 100%
    inverted = metrics.volume_change_percent((0.25 * outer)[None], inner[None], kept, rest)
    np.testing.assert_allclose(inverted, [100 * (1 + (0.125 - 0.25 ** 3) / 0.875)], rtol=1e-12)


def test_volume_change_is_computed_in_blocks(monkeypatch):
    unit, faces = sphere(1)
    kept, rest = metrics.valid_rest_prisms(unit, 0.5 * unit, faces)
    frames = np.stack([unit * s for s in np.linspace(0.8, 1.2, 9)])
    inner = np.broadcast_to(0.5 * unit, frames.shape)
    whole = metrics.volume_change_percent(frames, inner, kept, rest)
    monkeypatch.setattr(metrics, "VOLUME_BLOCK_ELEMENTS", len(kept) * 2)      # two frames at a time
    np.testing.assert_array_equal(metrics.volume_change_percent(frames, inner, kept, rest), whole)


def test_valid_prisms_are_those_of_training():
    import torch  # noqa: F401  (the losses module needs it)

    from soma_cli.model.losses import rest_prisms

    unit, faces = sphere(2)
    inner = 0.6 * unit
    touching = unit[:, 2] > 0.8                                              # a cap where the layers touch
    inner[touching] = unit[touching]
    kept, rest = metrics.valid_rest_prisms(unit, inner, faces)
    train_faces, train_rest, _ = rest_prisms(unit, inner, faces)
    assert 0 < len(kept) < len(faces)
    np.testing.assert_array_equal(kept, train_faces)
    np.testing.assert_allclose(rest, train_rest)


# ---------------------------------------------------------------------------------------------------------
# intersection


def test_a_layer_pushed_through_another_counts_the_pushed_vertices():
    unit, faces = sphere(2)
    outer, inner = unit, 0.9 * unit
    assert metrics.outside_counts(outer[None], inner[None], faces)[0] == 0
    pushed = np.flatnonzero(unit[:, 0] > 0.5)                                # a cap of the inner layer
    through, short = inner.copy(), inner.copy()
    through[pushed] = 1.05 * unit[pushed]
    short[pushed] = 0.99 * unit[pushed]
    counts = metrics.outside_counts(np.stack([outer, outer, outer]), np.stack([inner, through, short]), faces)
    np.testing.assert_array_equal(counts, [0, len(pushed), 0])
    percent = metrics.intersection_percent(outer[None], through[None], faces)
    np.testing.assert_allclose(percent, [100.0 * len(pushed) / len(unit)])
    # posed rigidly, both layers together: the same count; the outer layer shrunk inside the inner one: all
    rotation = axis_rotation("Z", np.array([1.1]))[0]
    assert metrics.outside_counts((outer @ rotation.T)[None], (through @ rotation.T)[None], faces)[0] == len(pushed)
    assert metrics.outside_counts((0.8 * outer)[None], inner[None], faces)[0] == len(unit)
    # coinciding layers are not intersecting
    assert metrics.outside_counts(outer[None], outer[None], faces)[0] == 0


def test_layer_normals_equal_the_per_frame_normals():
    from soma_cli.geometry.mesh_ops import vertex_normals

    unit, faces = sphere(1)
    rng = np.random.default_rng(2)
    frames = unit[None] * rng.uniform(0.8, 1.2, (3, len(unit), 1))
    normals = metrics.layer_normals(frames, faces)
    for t in range(3):
        np.testing.assert_allclose(normals[t], vertex_normals(frames[t], faces), atol=1e-12)
    np.testing.assert_allclose(metrics.layer_normals(frames[0], faces), normals[0])


# ---------------------------------------------------------------------------------------------------------
# geometry against the truth, grouping


def test_transfer_to_muscles_and_displacement_errors():
    unit, faces = sphere(1)
    a, c = np.array([[0.0, 0.01, 0], [0, 0, 0.02], [0.01, 0, 0]]), np.array([0.001, 0.0, -0.002])
    d_musc = np.stack([unit @ a.T + c, -(unit @ a.T + c)])
    rng = np.random.default_rng(1)
    bound_faces = rng.integers(0, len(faces), 12)
    bary = rng.dirichlet([1, 1, 1], 12)
    points = np.einsum("mk,mkc->mc", bary, unit[faces[bound_faces]])
    carried = metrics.transfer_to_muscles(d_musc, faces[bound_faces], bary)
    np.testing.assert_allclose(carried[0], points @ a.T + c, atol=1e-15)
    np.testing.assert_allclose(carried[1], -(points @ a.T + c), atol=1e-15)
    true = np.zeros((2, 12, 3))
    true[..., 2] = 0.003
    np.testing.assert_allclose(metrics.displacement_errors(true), 0.003)
    guess = true.copy()
    guess[..., 0] = 0.004
    np.testing.assert_allclose(metrics.displacement_errors(true, guess), 0.004)


def test_muscle_groups():
    groups = metrics.muscle_groups(np.array([1, -1, 0, 1, 5, 0]), 2)
    assert [g.tolist() for g in groups] == [[2, 5], [0, 3], [1, 4]]
