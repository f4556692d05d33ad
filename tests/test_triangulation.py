"""Triangulation on a synthetic rig whose truth is known (soma_cli.capture.triangulation).

Rig: 8 cameras on a 4 m circle at two heights, looking at a 1 x 1 x 1.6 m volume, 1920 x 1080,
f = 1400 px, OpenCV lens distortion (k1 = -0.12, k2 = 0.03, p1, p2 ~ 1e-4); 20,000 points, 30% of
the views missing, 0.3 px Gaussian pixel noise.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from soma_cli.capture import camera_model
from soma_cli.capture.triangulation import (
    _solve_dlt,
    assign_instances,
    observed_views,
    refine_reprojection,
    reprojection_errors,
    triangulate_dlt,
    triangulate_robust,
    triangulate_views,
)

N_POINTS = 20_000
NOISE_PX = 0.3
MISSING = 0.3
WIDTH, HEIGHT = 1920, 1080


def look_at(centre: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV extrinsics (x right, y down, z forward) of a camera at `centre` looking at `target`, z up."""
    forward = (target - centre) / np.linalg.norm(target - centre)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ centre


def make_rig(n_cameras: int = 8, distorted: bool = True):
    angles = np.linspace(0, 2 * np.pi, n_cameras, endpoint=False)
    Rs, ts = [], []
    for i, angle in enumerate(angles):
        centre = np.array([4 * np.cos(angle), 4 * np.sin(angle), 1.0 if i % 2 else 2.2])
        R, t = look_at(centre, np.array([0.0, 0.0, 1.0]))
        Rs.append(R)
        ts.append(t)
    K = np.tile(np.array([[1400.0, 0, 960], [0, 1400, 540], [0, 0, 1]]), (n_cameras, 1, 1))
    K[:, 0, 2] += np.linspace(-8, 8, n_cameras)  # cameras differ slightly, as real ones do
    dist = np.zeros((n_cameras, 5))
    if distorted:
        dist[:] = [-0.12, 0.03, 2e-4, -1e-4, 0.0]
    return K, dist, np.array(Rs), np.array(ts)


def make_scene(seed: int = 1, n_points: int = N_POINTS, distorted: bool = True, outliers: float = 0.0):
    rng = np.random.default_rng(seed)
    K, dist, R, t = make_rig(distorted=distorted)
    truth = rng.uniform([-0.5, -0.5, 0.2], [0.5, 0.5, 1.8], size=(n_points, 3))
    pixels = camera_model.project(truth, K, dist, R, t)
    pixels = pixels + rng.normal(0, NOISE_PX, pixels.shape)
    pixels[rng.random(pixels.shape[:2]) < MISSING] = np.nan
    seen = observed_views(pixels)
    gross = seen & (rng.random(seen.shape) < outliers)
    pixels[gross] = rng.uniform([0, 0], [WIDTH, HEIGHT], size=(int(gross.sum()), 2))
    return K, dist, R, t, truth, pixels, gross


@pytest.fixture(scope="module")
def scene():
    return make_scene()


@pytest.fixture(scope="module")
def scene_with_outliers():
    return make_scene(seed=2, outliers=0.05)


def rms_over(errors, used):
    """(C, N) errors, (C, N) used -> (N,) RMS over the used views, NaN where none."""
    n = used.sum(axis=0)
    total = np.where(used, errors, 0.0) ** 2
    return np.where(n > 0, np.sqrt(total.sum(axis=0) / np.maximum(n, 1)), np.nan)


def undistorted_inputs(K, dist, R, t, pixels):
    return camera_model.projection_matrices(K, R, t), camera_model.undistort_points(pixels, K, dist, output="pixels")


def test_dlt_is_sub_millimetre_and_fast(scene):
    K, dist, R, t, truth, pixels, _ = scene
    P, undistorted = undistorted_inputs(K, dist, R, t, pixels)
    start = time.perf_counter()
    points = triangulate_dlt(P, undistorted)
    elapsed = time.perf_counter() - start
    print(f"\nDLT: {N_POINTS / elapsed:,.0f} points/s (8 cameras, 30% views missing)")
    n_seen = observed_views(pixels).sum(axis=0)
    assert np.array_equal(np.isfinite(points).all(axis=1), n_seen >= 2)
    error_mm = 1000 * np.linalg.norm(points - truth, axis=1)[n_seen >= 2]
    print(f"DLT error: median {np.median(error_mm):.3f} mm, p99 {np.percentile(error_mm, 99):.3f} mm")
    assert np.median(error_mm) < 1.0  # 0.3 px is ~0.9 mm across the line of sight at 4 m
    assert np.percentile(error_mm, 99) < 3.0


def eigh_dlt(P, points2d):
    """The textbook DLT, one LAPACK eigen-decomposition of A^T A per point (the reference)."""
    seen = observed_views(points2d)
    x = np.where(seen[..., None], points2d, 0.0)
    w = seen[..., None].astype(float)
    rows = np.concatenate([(x[..., 0:1] * P[:, None, 2] - P[:, None, 0]) * w,
                           (x[..., 1:2] * P[:, None, 2] - P[:, None, 1]) * w], axis=0).transpose(1, 0, 2)
    vectors = np.linalg.eigh(rows.transpose(0, 2, 1) @ rows)[1][:, :, 0]
    points = vectors[:, :3] / vectors[:, 3:]
    points[seen.sum(axis=0) < 2] = np.nan
    return points


@pytest.mark.parametrize("outliers", [0.0, 0.05])
def test_dlt_solver_is_the_smallest_eigenvector(outliers):
    # the batched inverse iteration (and its eigh fall-back for the points whose two smallest eigenvalues
    # are close, e.g. with a gross outlier among the views) gives the textbook DLT solution, on both the
    # shared-cameras path and the per-point-cameras path
    K, dist, R, t, truth, pixels, _ = make_scene(seed=5, n_points=3000, outliers=outliers)
    P, undistorted = undistorted_inputs(K, dist, R, t, pixels)
    expected = eigh_dlt(P, undistorted)
    shared = triangulate_dlt(P, undistorted)
    assert np.array_equal(np.isnan(shared), np.isnan(expected))
    scale = np.maximum(1.0, np.linalg.norm(expected, axis=1))  # gross outliers put some points far away
    assert np.nanmax(np.linalg.norm(shared - expected, axis=1) / scale) < 1e-9
    enough = observed_views(undistorted).sum(axis=0) >= 2
    seen = observed_views(undistorted)[:, enough]
    per_point = _solve_dlt(np.broadcast_to(P[:, None], (len(P), int(enough.sum()), 3, 4)), undistorted[:, enough],
                           seen.astype(float))
    assert np.max(np.linalg.norm(per_point - expected[enough], axis=1) / scale[enough]) < 1e-9


def test_noise_free_views_are_exact():
    K, dist, R, t = make_rig(distorted=False)
    truth = np.random.default_rng(0).uniform(-0.5, 0.5, (50, 3)) + [0, 0, 1]
    P = camera_model.projection_matrices(K, R, t)
    pixels = camera_model.project(truth, K, dist, R, t)
    np.testing.assert_allclose(triangulate_dlt(P, pixels), truth, atol=1e-9)
    np.testing.assert_allclose(triangulate_dlt(P[:2], pixels[:2]), truth, atol=1e-9)
    assert np.max(reprojection_errors(P, truth, pixels)) < 1e-8


def test_min_views_and_missing_views():
    K, dist, R, t = make_rig(distorted=False)
    P = camera_model.projection_matrices(K, R, t)
    truth = np.array([[0.1, 0.2, 1.0], [0.0, 0.0, 1.5], [-0.3, 0.1, 0.5]])
    pixels = camera_model.project(truth, K, dist, R, t)
    pixels[1:, 0] = np.nan  # point 0: one view
    pixels[3:, 1] = np.nan  # point 1: three views
    points = triangulate_dlt(P, pixels, min_views=3)
    assert np.isnan(points[0]).all()
    np.testing.assert_allclose(points[1:], truth[1:], atol=1e-9)
    assert np.isnan(triangulate_dlt(P, pixels, min_views=4)[1]).all()
    with pytest.raises(ValueError):
        triangulate_dlt(P, pixels, min_views=1)
    with pytest.raises(ValueError):
        triangulate_dlt(P, pixels[:, :, :1])


def test_weights(scene):
    K, dist, R, t, truth, pixels, _ = scene
    P, undistorted = undistorted_inputs(K, dist, R, t, pixels[:, :2000])
    unweighted = triangulate_dlt(P, undistorted)
    np.testing.assert_allclose(triangulate_dlt(P, undistorted, np.full(undistorted.shape[:2], 0.37)), unweighted,
                               rtol=0, atol=1e-10)
    # a zero weight is the same as a missing view
    weights = np.ones(undistorted.shape[:2])
    weights[0] = 0.0
    without_camera_0 = undistorted.copy()
    without_camera_0[0] = np.nan
    np.testing.assert_allclose(triangulate_dlt(P, undistorted, weights), triangulate_dlt(P, without_camera_0),
                               rtol=0, atol=1e-10, equal_nan=True)
    # down-weighting a badly wrong view pulls the point back towards the truth
    corrupted = undistorted.copy()
    seen = observed_views(corrupted)
    first_camera = np.argmax(seen, axis=0)
    columns = np.arange(corrupted.shape[1])
    corrupted[first_camera, columns] += 15.0
    weights = np.ones(seen.shape)
    weights[first_camera, columns] = 0.05
    valid = seen.sum(axis=0) >= 3
    plain_error = np.linalg.norm(triangulate_dlt(P, corrupted) - truth[:2000], axis=1)[valid]
    weighted_error = np.linalg.norm(triangulate_dlt(P, corrupted, weights) - truth[:2000], axis=1)[valid]
    assert np.median(weighted_error) < 0.2 * np.median(plain_error)


def test_robust_rejects_gross_outliers(scene_with_outliers):
    K, dist, R, t, truth, pixels, gross = scene_with_outliers
    P, undistorted = undistorted_inputs(K, dist, R, t, pixels)
    plain = triangulate_dlt(P, undistorted)
    start = time.perf_counter()
    result = triangulate_robust(P, undistorted, gate_px=4.0)
    elapsed = time.perf_counter() - start
    print(f"\nrobust DLT: {N_POINTS / elapsed:,.0f} points/s (5% gross outliers)")
    plain_error = np.linalg.norm(plain - truth, axis=1)
    robust_error = np.linalg.norm(result.points - truth, axis=1)
    triangulated = np.isfinite(robust_error)
    plain_bad = np.mean(plain_error[np.isfinite(plain_error)] > 0.010)
    robust_bad = np.mean(robust_error[triangulated] > 0.010)
    print(f"> 10 mm off: plain DLT {100 * plain_bad:.2f}%, robust {100 * robust_bad:.3f}% "
          f"({triangulated.sum()} of {N_POINTS} triangulated)")
    assert plain_bad > 0.10
    assert robust_bad <= 0.002
    # points with at least 3 good views must come back
    good_views = (observed_views(pixels) & ~gross).sum(axis=0)
    assert np.mean(triangulated[good_views >= 3]) > 0.99
    # the used views are mostly the good ones, and the bookkeeping is consistent
    assert np.mean(gross[result.used]) < 0.002
    assert np.mean(result.used[gross]) < 0.01
    assert np.array_equal(result.n_views, result.used.sum(axis=0))
    assert np.all(result.n_views[triangulated] >= 2) and np.all(result.n_views[~triangulated] == 0)
    errors = reprojection_errors(P, result.points, undistorted)
    assert np.all(errors[result.used] <= 4.0)
    np.testing.assert_allclose(result.rms_error[triangulated], rms_over(errors, result.used)[triangulated],
                               rtol=1e-9)


def test_refinement_lowers_reprojection_error(scene):
    K, dist, R, t, truth, pixels, _ = scene
    P, undistorted = undistorted_inputs(K, dist, R, t, pixels)
    robust = triangulate_robust(P, undistorted)
    start = time.perf_counter()
    refined, rms = refine_reprojection(robust.points, pixels, robust.used, K, dist, R, t)
    elapsed = time.perf_counter() - start
    # RMS of the DLT start measured the same way: distorted pixels through the full model
    projected = camera_model.project(robust.points, K, dist, R, t)
    start_errors = np.linalg.norm(projected - pixels, axis=-1)
    start_rms = rms_over(start_errors, robust.used)
    ok = np.isfinite(start_rms)
    print(f"\nrefinement: {N_POINTS / elapsed:,.0f} points/s; RMS reprojection {np.mean(start_rms[ok]):.4f} px "
          f"(DLT) -> {np.mean(rms[ok]):.4f} px (refined)")
    # never worse; better for almost every point (by little here: the DLT of undistorted pixels from
    # cameras at similar depths is already close to the minimum of Eq. 1)
    assert np.all(rms[ok] <= start_rms[ok] + 1e-9)
    assert np.mean(rms[ok] < start_rms[ok] - 1e-6) > 0.9
    assert np.mean(rms[ok]) < 0.999 * np.mean(start_rms[ok])
    projected = camera_model.project(refined, K, dist, R, t)
    recomputed = rms_over(np.linalg.norm(projected - pixels, axis=-1), robust.used)
    np.testing.assert_allclose(rms[ok], recomputed[ok], rtol=1e-9)
    # closer to the truth too (the minimiser of Eq. 1 is the maximum-likelihood point under pixel noise)
    start_mm = 1000 * np.linalg.norm(robust.points - truth, axis=1)[ok]
    refined_mm = 1000 * np.linalg.norm(refined - truth, axis=1)[ok]
    assert np.mean(refined_mm) <= np.mean(start_mm)


def test_refinement_recovers_from_a_poor_start():
    """A point 2 cm off converges to the exact solution of noise-free distorted views."""
    K, dist, R, t = make_rig()
    rng = np.random.default_rng(3)
    truth = rng.uniform([-0.5, -0.5, 0.2], [0.5, 0.5, 1.8], size=(200, 3))
    pixels = camera_model.project(truth, K, dist, R, t)
    used = np.ones(pixels.shape[:2], dtype=bool)
    start = truth + rng.normal(0, 0.02, truth.shape)
    refined, rms = refine_reprojection(start, pixels, used, K, dist, R, t)
    assert np.max(np.linalg.norm(refined - truth, axis=1)) < 1e-7
    assert np.max(rms) < 1e-4


def test_triangulate_views_pipeline(scene_with_outliers):
    K, dist, R, t, truth, pixels, gross = scene_with_outliers
    result = triangulate_views(pixels[:, :4000], K, dist, R, t)
    error_mm = 1000 * np.linalg.norm(result.points - truth[:4000], axis=1)
    ok = np.isfinite(error_mm)
    assert np.mean(ok) > 0.9
    assert np.median(error_mm[ok]) < 1.0
    assert np.mean(error_mm[ok] > 10) <= 0.002
    assert np.median(result.rms_error[ok]) < 0.5


def test_misread_ids_are_rejected_by_multiview_consistency():
    """A detection of marker X read in one camera at another marker's place never makes X move."""
    K, dist, R, t = make_rig(distorted=False)
    P = camera_model.projection_matrices(K, R, t)
    rng = np.random.default_rng(4)
    truth = rng.uniform([-0.5, -0.5, 0.2], [0.5, 0.5, 1.8], size=(2000, 3))
    pixels = camera_model.project(truth, K, dist, R, t) + rng.normal(0, NOISE_PX, (8, 2000, 2))
    # camera c reports point n at the place of another point (a misread id), for 2% of the views
    misread = rng.random(pixels.shape[:2]) < 0.02
    other = rng.permutation(2000)
    pixels[misread] = pixels[:, other][misread]
    result = triangulate_robust(P, pixels)
    error_mm = 1000 * np.linalg.norm(result.points - truth, axis=1)
    assert np.all(np.isfinite(error_mm))
    assert np.max(error_mm) < 10
    # a misread view is used only where the other marker happens to project next to this one
    clean = camera_model.project(truth, K, dist, R, t)
    accepted = result.used & misread
    assert np.all(np.linalg.norm(pixels[accepted] - clean[accepted], axis=-1) < 2 * 4.0)
    assert np.count_nonzero(accepted) <= 0.01 * np.count_nonzero(misread)


# --- duplicate ids -------------------------------------------------------------------------------


def make_duplicates(n_groups: int, seed: int = 5):
    """Groups of one id printed twice 0.6 m apart; each instance seen by a random 3-8 of 8 cameras.

    Returns projections, detections (points2d, camera, group, true instance), the true positions
    (G, 2, 3). One detection in four groups out of five is a misread of an unrelated marker.
    """
    K, dist, R, t = make_rig(distorted=False)
    P = camera_model.projection_matrices(K, R, t)
    rng = np.random.default_rng(seed)
    first = rng.uniform([-0.5, -0.5, 0.2], [0.5, 0.5, 1.8], size=(n_groups, 3))
    direction = rng.normal(size=(n_groups, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    positions = np.stack([first, first + 0.6 * direction], axis=1)  # (G, 2, 3)
    image = camera_model.project(positions.reshape(-1, 3), K, dist, R, t).reshape(8, n_groups, 2, 2)
    points, cameras, groups, instances = [], [], [], []
    for g in range(n_groups):
        for instance in range(2):
            seen = rng.permutation(8)[: rng.integers(3, 9)]
            points.append(image[seen, g, instance] + rng.normal(0, NOISE_PX, (seen.size, 2)))
            cameras.append(seen)
            groups.append(np.full(seen.size, g))
            instances.append(np.full(seen.size, instance))
        if rng.random() < 0.8:
            points.append(rng.uniform([0, 0], [WIDTH, HEIGHT], (1, 2)))
            cameras.append(rng.integers(0, 8, 1))
            groups.append([g])
            instances.append([-1])
    order = rng.permutation(sum(len(c) for c in cameras))  # detections arrive in any order
    points2d = np.concatenate(points)[order]
    return (P, points2d, np.concatenate(cameras)[order], np.concatenate(groups)[order],
            np.concatenate(instances)[order], positions)


def test_assign_instances_with_priors():
    n_groups = 500
    P, points2d, camera, group, true_instance, positions = make_duplicates(n_groups)
    rng = np.random.default_rng(6)
    priors = positions + rng.normal(0, 0.03, positions.shape)  # e.g. last frame's positions
    start = time.perf_counter()
    result = assign_instances(P, points2d, camera, group, priors)
    elapsed = time.perf_counter() - start
    print(f"\nassign_instances: {n_groups} duplicated ids, {len(camera)} detections in {1000 * elapsed:.0f} ms")
    real = true_instance >= 0
    assert np.mean(result.instance[real] == true_instance[real]) > 0.999
    assert np.all(result.instance[~real] == -1)
    assert np.max(np.linalg.norm(result.positions - positions, axis=2)) < 0.005


def test_assign_instances_without_priors_only_clusters():
    P, points2d, camera, group, true_instance, positions = make_duplicates(200, seed=7)
    n_groups = positions.shape[0]
    unknown = np.full((n_groups, 2, 3), np.nan)
    result = assign_instances(P, points2d, camera, group, unknown)
    assert np.all(result.instance == -1)  # two copies of an id cannot be told apart without a prior
    # but the clusters are the physical markers: each cluster holds one true instance
    real = true_instance >= 0
    assert np.all(result.cluster[~real] == -1)
    assert np.all(result.cluster[real] >= 0)
    for g in range(0, n_groups, 17):
        in_group = (group == g) & real
        labels = {(c, i) for c, i in zip(result.cluster[in_group], true_instance[in_group])}
        assert len(labels) == 2 and len({c for c, _ in labels}) == 2

    # one known prior identifies both instances: the nearest cluster, and the other by elimination
    priors = unknown.copy()
    priors[:, 1] = positions[:, 1]
    result = assign_instances(P, points2d, camera, group, priors)
    assert np.all(result.instance[real] == true_instance[real])

    # a prior far from every cluster identifies nothing when max_prior_distance says so
    priors = positions + np.array([0.0, 0.0, 0.2])
    result = assign_instances(P, points2d, camera, group, priors, max_prior_distance=0.1)
    assert np.all(result.instance == -1)
    result = assign_instances(P, points2d, camera, group, priors, max_prior_distance=0.3)
    assert np.all(result.instance[real] == true_instance[real])


def test_assign_instances_one_instance_visible():
    """Only instance 1 is seen (instance 0 occluded): its views go to 1, nothing to 0."""
    P, points2d, camera, group, true_instance, positions = make_duplicates(100, seed=8)
    keep = true_instance != 0
    result = assign_instances(P, points2d[keep], camera[keep], group[keep], positions)
    assert np.all(result.instance[true_instance[keep] == 1] == 1)
    assert np.all(result.instance[true_instance[keep] == -1] == -1)
    assert np.all(np.isnan(result.positions[:, 0]))


def test_assign_instances_at_capture_scale():
    """One frame of a full suit: 1,000 ids printed 2 or 3 times (2,310 markers), 120 cameras, each
    marker seen by 15 of them, 1% misreads of other markers."""
    K, dist, R, t = make_rig(n_cameras=120, distorted=False)
    P = camera_model.projection_matrices(K, R, t)
    rng = np.random.default_rng(9)
    n_ids = 1000
    count = np.where(np.arange(n_ids) < 310, 3, 2)
    # instances of one id 0.6 m from the first along orthogonal directions (>= 0.6 m apart)
    basis = np.linalg.qr(rng.normal(size=(n_ids, 3, 3)))[0]
    first = rng.uniform([-0.4, -0.4, 0.4], [0.4, 0.4, 1.6], size=(n_ids, 3))
    positions = np.concatenate([first[:, None], first[:, None] + 0.6 * basis.transpose(0, 2, 1)[:, :2]], axis=1)
    marker_id, marker_instance = np.nonzero(np.arange(3)[None, :] < count[:, None])  # (2310,) each
    image = camera_model.project(positions[marker_id, marker_instance], K, dist, R, t)  # (120, M, 2)
    views = np.argsort(rng.random((marker_id.size, 120)), axis=1)[:, :15]  # (M, 15) cameras
    marker = np.repeat(np.arange(marker_id.size), 15)
    camera = views.ravel()
    points2d = image[camera, marker] + rng.normal(0, NOISE_PX, (camera.size, 2))
    true_instance = marker_instance[marker]
    misread = rng.random(camera.size) < 0.01  # this detection's pixels belong to a random other marker
    points2d[misread] = image[camera[misread], rng.integers(0, marker_id.size, misread.sum())]
    true_instance = np.where(misread, -1, true_instance)
    priors = positions + rng.normal(0, 0.02, positions.shape)
    start = time.perf_counter()
    result = assign_instances(P, points2d, camera, marker_id[marker], priors, instance_count=count)
    elapsed = time.perf_counter() - start
    print(f"\nassign_instances: {marker_id.size} markers x 120 cameras ({camera.size} detections) in "
          f"{1000 * elapsed:.0f} ms")
    real = true_instance >= 0
    assert np.mean(result.instance[real] == true_instance[real]) > 0.999
    assert np.mean(result.instance[~real] == -1) > 0.99
    assert np.all(np.isnan(result.positions[count == 2, 2]))
    found = np.isfinite(result.positions[..., 0])
    assert np.max(np.linalg.norm(result.positions - positions, axis=2)[found]) < 0.005


# --- lists of views (a capture's points are each seen by a few of many cameras) -------------------


def dense_robust_reference(P, points2d, gate_px=4.0, min_views=2, passes=3, hypothesis_views=8):
    """The robust triangulation's four steps on (C, N) arrays, as soma ran them before it took lists of
    views, with the textbook DLT (one LAPACK eigh per point): the reference for the list bookkeeping."""
    from soma_cli.capture.triangulation import _best_pair_candidate, _slot_errors

    n_cameras, n_points = points2d.shape[:2]
    seen = observed_views(points2d)
    used = seen.copy()
    points = np.full((n_points, 3), np.nan)
    errors = np.full((n_cameras, n_points), np.nan)

    def solve(index):
        x = np.where(used[:, index, None], points2d[:, index], 0.0)
        w = used[:, index, None].astype(float)
        rows = np.concatenate([(x[..., 0:1] * P[:, None, 2] - P[:, None, 0]) * w,
                               (x[..., 1:2] * P[:, None, 2] - P[:, None, 1]) * w], axis=0).transpose(1, 0, 2)
        vectors = np.linalg.eigh(rows.transpose(0, 2, 1) @ rows)[1][:, :, 0]
        points[index] = vectors[:, :3] / vectors[:, 3:]
        errors[:, index] = reprojection_errors(P, points[index], points2d[:, index])

    def beyond_gate(index):
        return np.any(used[:, index] & ~(errors[:, index] <= gate_px), axis=0)

    active = np.flatnonzero(used.sum(axis=0) >= min_views)
    solve(active)
    suspects = active[beyond_gate(active)]
    remaining = suspects
    for _ in range(passes):
        sub = np.where(used[:, remaining], np.nan_to_num(errors[:, remaining], nan=np.inf), -np.inf)
        worst = np.argmax(sub, axis=0)
        bad = (sub[worst, np.arange(remaining.size)] > gate_px) & (used[:, remaining].sum(axis=0) > min_views)
        if not bad.any():
            break
        used[worst[bad], remaining[bad]] = False
        solve(remaining[bad])
        remaining = remaining[beyond_gate(remaining)]
    if suspects.size:
        order = np.argsort(~seen[:, suspects].T, axis=1, kind="stable")  # each point's seen cameras first
        slot_camera = order[:, :max(int(seen[:, suspects].sum(axis=0).max()), 1)]
        slot_valid = np.take_along_axis(seen[:, suspects].T, slot_camera, axis=1)
        slot_points = points2d[slot_camera, suspects[:, None]]
        candidate, _ = _best_pair_candidate(P, slot_camera, slot_points, slot_valid, gate_px, hypothesis_views,
                                            np.random.default_rng(0), extra_candidates=points[suspects])
        for _ in range(2):
            slot_errors = _slot_errors(P, slot_camera, slot_points, candidate[:, None, :], slot_valid)[:, 0, :]
            inliers = slot_valid & (slot_errors <= gate_px)
            found = inliers.sum(axis=1) >= min_views
            index = suspects[found]
            used[:, index] = False
            g, s = np.nonzero(inliers[found])
            used[slot_camera[found][g, s], index[g]] = True
            solve(index)
            candidate = points[suspects]
    beyond = used & ~(errors <= gate_px)
    lost = np.flatnonzero(beyond.any(axis=0))
    used[beyond] = False
    solve(lost[used[:, lost].sum(axis=0) >= min_views])
    failed = (used.sum(axis=0) < min_views) | np.any(used & ~(errors <= gate_px), axis=0)
    failed |= ~np.all(np.isfinite(points), axis=1)
    used[:, failed] = False
    points[failed] = np.nan
    return points, used


def sparse_scene(n_cameras, n_points, views_per_point, seed, outliers=0.0, distorted=False):
    """Points in the 1 x 1 x 1.6 m volume, each seen by `views_per_point` (an int, or a (low, high) range)
    random cameras of a ring of `n_cameras`: the views as lists (point, camera, pixels), shuffled."""
    K, dist, R, t = make_rig(n_cameras=n_cameras, distorted=distorted)
    rng = np.random.default_rng(seed)
    truth = rng.uniform([-0.5, -0.5, 0.2], [0.5, 0.5, 1.8], size=(n_points, 3))
    low, high = (views_per_point, views_per_point) if np.isscalar(views_per_point) else views_per_point
    count = rng.integers(low, high + 1, n_points)
    point = np.repeat(np.arange(n_points), count)
    rank = np.arange(point.size) - np.repeat(np.cumsum(count) - count, count)
    if n_cameras <= 100:
        camera = np.argsort(rng.random((n_points, n_cameras)), axis=1)[point, rank]  # distinct cameras per point
    else:  # increasing offsets from a random first camera, < n_cameras in all: distinct, without (N, C) arrays
        offsets = np.cumsum(rng.integers(1, n_cameras // high, (n_points, high)), axis=1) - 1
        camera = (rng.integers(0, n_cameras, n_points)[point] + offsets[point, rank]) % n_cameras
    pixels = camera_model.project(truth[point][:, None, :], K[camera], dist[camera], R[camera], t[camera])[:, 0]
    pixels += rng.normal(0, NOISE_PX, pixels.shape)
    gross = rng.random(point.size) < outliers
    pixels[gross] = rng.uniform([0, 0], [WIDTH, HEIGHT], size=(int(gross.sum()), 2))
    order = rng.permutation(point.size)
    return K, dist, R, t, truth, point[order], camera[order], pixels[order], gross[order]


def test_view_lists_match_the_dense_reference():
    """triangulate_robust_views on shuffled lists of views picks exactly the views of the (C, N) formulation
    (2 to 14 views of 24 cameras per point, so the hypothesis step also draws random subsets of 8), and its
    points are the textbook DLT's of those views."""
    from soma_cli.capture.triangulation import triangulate_robust_views

    K, dist, R, t, truth, point, camera, pixels, gross = sparse_scene(24, 3000, (2, 14), seed=11, outliers=0.05)
    P = camera_model.projection_matrices(K, R, t)
    dense = np.full((24, 3000, 2), np.nan)
    dense[camera, point] = pixels
    expected_points, expected_used = dense_robust_reference(P, dense)
    result = triangulate_robust_views(P, point, camera, pixels, 3000)
    used = np.zeros((24, 3000), dtype=bool)
    used[camera, point] = result.used
    assert np.array_equal(used, expected_used)
    assert np.array_equal(result.n_views, expected_used.sum(axis=0))
    found = np.isfinite(expected_points[:, 0])
    assert np.array_equal(np.isfinite(result.points[:, 0]), found) and found.mean() > 0.9
    assert np.max(np.abs(result.points[found] - expected_points[found])) < 1e-9
    assert np.median(np.linalg.norm(result.points[found] - truth[found], axis=1)) < 1e-3
    assert np.mean(gross[result.used]) < 0.002
    # the (C, N) entry point is the same computation
    dense_result = triangulate_robust(P, dense)
    assert np.array_equal(dense_result.used, used)
    np.testing.assert_array_equal(dense_result.points, result.points)
    # and the views of a point may come in any order
    again = triangulate_robust_views(P, point[::-1], camera[::-1], pixels[::-1], 3000)
    assert np.array_equal(again.used[::-1], result.used)
    np.testing.assert_array_equal(again.points, result.points)


def test_view_lists_memory_goes_with_the_views():
    """20,000 points seen by 6 of 2,000 cameras each: (C, N, 2) arrays of them would take 640 MB; the lists
    of the 120,000 views are triangulated (undistortion, robust DLT, refinement) in a small fraction of it,
    as exactly as with few cameras."""
    import tracemalloc

    from soma_cli.capture.triangulation import triangulate_view_lists

    n_cameras, n_points = 2000, 20_000
    K, dist, R, t, truth, point, camera, pixels, _ = sparse_scene(n_cameras, n_points, 6, seed=12, distorted=True)
    tracemalloc.start()
    try:
        result = triangulate_view_lists(pixels, point, camera, n_points, K, dist, R, t)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    dense_bytes = n_cameras * n_points * 2 * 8
    print(f"\nlists of {point.size} views of {n_cameras} cameras: peak {peak / 1e6:.0f} MB "
          f"(one (C, N, 2) array: {dense_bytes / 1e6:.0f} MB)")
    assert peak < dense_bytes / 5  # (measured: 62 MB)
    error_mm = 1000 * np.linalg.norm(result.points - truth, axis=1)
    assert np.all(np.isfinite(error_mm)) and np.all(result.n_views == 6)
    assert np.median(error_mm) < 1.0 and np.percentile(error_mm, 99) < 5.0  # 0.3 px noise, as the 8-camera rig
    assert np.median(result.rms_error) < 0.5


def test_view_lists_reject_two_views_of_one_point_by_one_camera():
    from soma_cli.capture.triangulation import triangulate_robust_views

    K, dist, R, t = make_rig(distorted=False)
    P = camera_model.projection_matrices(K, R, t)
    with pytest.raises(ValueError, match="two views of one point"):
        triangulate_robust_views(P, np.array([0, 0, 0]), np.array([1, 2, 1]), np.zeros((3, 2)), 1)
    with pytest.raises(ValueError, match="point indices"):
        triangulate_robust_views(P, np.array([0, 5]), np.array([1, 2]), np.zeros((2, 2)), 3)


def test_instance_priors_follow_a_rigid_motion_once_per_frame_and_copy(monkeypatch):
    """The reference shape moved rigidly in every frame: each copy's predicted centroid is the moved
    reference centroid, whichever rows ask for it and however the fits are split into blocks."""
    from soma_cli.capture import tracks

    rng = np.random.default_rng(13)
    n_markers, n_frames = 120, 4
    ids = np.r_[np.arange(80), np.arange(20), np.arange(20)]  # ids 0-19 printed three times
    instances = np.r_[np.zeros(80, int), np.ones(20, int), np.full(20, 2)]
    suit = tracks.SuitMarkers(ids, instances)
    centres = rng.uniform(-0.4, 0.4, (n_markers, 3))
    corners = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]) * 0.005
    reference = (centres[:, None] + corners).reshape(-1, 3)
    rotations = np.linalg.qr(rng.normal(size=(n_frames, 3, 3)))[0]
    rotations *= np.sign(np.linalg.det(rotations))[:, None, None]
    shifts = rng.normal(0, 0.3, (n_frames, 3))
    current = np.einsum("fij,lj->fli", rotations, reference) + shifts[:, None]
    current[:, 4 * 80:] = np.nan  # the repeated ids' markers are not reconstructed yet
    # 10 rows per (frame, repeated id), as a paper-size frame has
    frame = np.repeat(np.arange(n_frames), 20 * 10)
    marker_id = np.tile(np.repeat(np.arange(20), 10), n_frames)
    candidates = suit.by_id[marker_id]
    monkeypatch.setattr(tracks, "_PRIOR_FITS_PER_BLOCK", 7)
    priors = tracks.instance_priors(reference, current, frame, candidates, suit)
    expected = np.einsum("rij,rkj->rki", rotations[frame], tracks.marker_centroids(reference)[candidates]) \
        + shifts[frame][:, None]
    assert np.max(np.abs(priors - expected)) < 1e-9


def test_worker_count_fits_the_memory(monkeypatch):
    """runtime.memory's rule: as many workers as asked where they fit in 3/4 of the available memory at their
    estimated peak each, fewer where not, never none; the triangulate stage sizes a worker by its largest
    chunk of detections (capture.tracks.chunk_memory_bytes)."""
    from soma_cli.capture.tracks import chunk_memory_bytes
    from soma_cli.pipeline import triangulate as stage
    from soma_cli.runtime import memory, parallel

    assert memory.workers_within_memory(16, 1.4e9, available=24e9) == 12
    assert memory.workers_within_memory(2, 1.4e9, available=24e9) == 2
    assert memory.workers_within_memory(2, 7.3e9, available=12e9) == 1
    assert memory.workers_within_memory(4, 50e9, available=8e9) == 1
    assert memory.workers_within_memory(3, 1e9, available=None) in (1, 2, 3)
    available = memory.available_memory_bytes()
    assert available is None or available > 0
    # a paper-size chunk of 64 frames (~1.38 M detections) is estimated at 1.4 GB, measured 1.2-1.3 GB
    assert 1.3e9 < chunk_memory_bytes(1_378_407) < 1.5e9
    # offsets of 3 cameras x 10 frames: 100 rows a frame and camera, but 2,000 in frame 7 of camera 1
    rows = np.full((3, 10), 100)
    rows[1, 7] = 2000
    offsets = np.concatenate([np.zeros((3, 1), int), np.cumsum(rows, axis=1)], axis=1)
    monkeypatch.setattr(parallel, "default_workers", lambda n_tasks=None: 8)
    largest = chunk_memory_bytes(100 * 3 * 4 + 1900)  # the chunk of frames 4-7
    monkeypatch.setattr(memory, "available_memory_bytes", lambda: int(3 * largest / 0.75) + 1)
    assert stage._workers_for_memory(offsets, 10, 4, n_tasks=3) == 3
    monkeypatch.setattr(memory, "available_memory_bytes", lambda: int(100 * largest))
    assert stage._workers_for_memory(offsets, 10, 4, n_tasks=3) is None  # the default: all fit
