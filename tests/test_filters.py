"""Gap filling, temporal median and motion consensus (soma_cli.capture.gaps, soma_cli.capture.filters)."""

from __future__ import annotations

import numpy as np
import pytest

from soma_cli.capture.filters import (
    MOTION_CONSENSUS_HALO,
    apply_chunked,
    motion_consensus_filter,
    nanmedian_last_axis,
    temporal_median,
    temporal_median_halo,
)
from soma_cli.capture.gaps import fill_gaps_halo, fill_gaps_linear


def random_tracks(seed: int, n_frames: int = 40, n_landmarks: int = 12, dims: int = 3, missing: float = 0.3):
    """Random walks with random NaN (whole samples, some single coordinates) -> (T, L, D)."""
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.normal(0, 0.01, (n_frames, n_landmarks, dims)), axis=0)
    x[rng.random((n_frames, n_landmarks)) < missing] = np.nan
    one_coordinate = rng.random((n_frames, n_landmarks)) < 0.03
    x[one_coordinate, 0] = np.nan
    return x


def chunked(fn, x, chunk, halo):
    pieces = list(apply_chunked(fn, lambda start, stop: x[start:stop], x.shape[0], chunk, halo))
    assert [p[0] for p in pieces] == list(range(0, x.shape[0], chunk))
    if isinstance(pieces[0][2], tuple):
        return tuple(np.concatenate([p[2][i] for p in pieces]) for i in range(len(pieces[0][2])))
    return np.concatenate([p[2] for p in pieces])


# --- gap filling ---------------------------------------------------------------------------------


def reference_fill(x, max_gap):
    """One landmark at a time, one gap at a time: the paper's formula written out."""
    x = np.where(np.all(np.isfinite(x), axis=-1, keepdims=True), x, np.nan)
    out = x.copy()
    mask = np.zeros(x.shape[:-1], dtype=bool)
    for landmark in np.ndindex(x.shape[1:-1]):
        series = x[(slice(None),) + landmark]
        valid = np.flatnonzero(np.isfinite(series[:, 0]))
        for t1, t2 in zip(valid[:-1], valid[1:]):
            if 1 <= t2 - t1 - 1 <= max_gap:
                for t in range(t1 + 1, t2):
                    out[(t,) + landmark] = (t2 - t) / (t2 - t1) * series[t1] + (t - t1) / (t2 - t1) * series[t2]
                    mask[(t,) + landmark] = True
    return out, mask


def test_planted_linear_gap_is_filled_exactly():
    t = np.arange(20, dtype=np.float64)
    x = np.stack([0.1 + 0.02 * t, -0.3 + 0.005 * t, 1.2 - 0.01 * t], axis=-1)[:, None, :]  # (T, 1, 3)
    truth = x.copy()
    x[[5, 6]] = np.nan  # a 2-frame gap: filled
    x[[10, 11, 12]] = np.nan  # 3 frames: too long
    x[[0, 1]] = np.nan  # at the start: nothing to interpolate from
    x[19] = np.nan  # at the end
    x[15, 0, 2] = np.nan  # one NaN coordinate makes the sample missing
    filled, mask = fill_gaps_linear(x, max_gap=2)
    np.testing.assert_allclose(filled[[5, 6, 15]], truth[[5, 6, 15]], rtol=0, atol=1e-14)
    assert np.flatnonzero(mask[:, 0]).tolist() == [5, 6, 15]
    assert np.all(np.isnan(filled[[0, 1, 10, 11, 12, 19]]))
    valid = ~np.isnan(x).any(axis=-1)
    np.testing.assert_array_equal(filled[valid], x[valid])
    # with max_gap 3 the 3-frame gap is filled too; with 0 nothing is
    filled3, mask3 = fill_gaps_linear(x, max_gap=3)
    np.testing.assert_allclose(filled3[[10, 11, 12]], truth[[10, 11, 12]], rtol=0, atol=1e-14)
    _, mask0 = fill_gaps_linear(x, max_gap=0)
    assert not mask0.any()


def test_gap_filling_weights_the_nearer_frame():
    x = np.full((5, 1, 2), np.nan)
    x[0, 0] = [0.0, 10.0]
    x[3, 0] = [3.0, 40.0]
    filled, _ = fill_gaps_linear(x, max_gap=2)
    np.testing.assert_allclose(filled[1:3, 0], [[1.0, 20.0], [2.0, 30.0]])


@pytest.mark.parametrize("dims,shape", [(2, (60, 9)), (3, (60, 9)), (2, (60, 3, 5))])
def test_gap_filling_matches_reference(dims, shape):
    rng = np.random.default_rng(dims)
    x = rng.normal(size=shape + (dims,))
    x[rng.random(shape) < 0.35] = np.nan
    for max_gap in (1, 2, 4):
        filled, mask = fill_gaps_linear(x, max_gap)
        expected, expected_mask = reference_fill(x, max_gap)
        np.testing.assert_allclose(filled, expected, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(mask, expected_mask)


def test_gap_filling_bad_arguments():
    with pytest.raises(ValueError):
        fill_gaps_linear(np.zeros((5, 2, 3)), max_gap=-1)
    with pytest.raises(ValueError):
        fill_gaps_linear(np.zeros((5, 2, 3)), max_gap=1.5)
    with pytest.raises(ValueError):
        fill_gaps_linear(np.zeros(5), max_gap=2)


# --- temporal median -----------------------------------------------------------------------------


def reference_median(x, window):
    x = np.where(np.all(np.isfinite(x), axis=-1, keepdims=True), x, np.nan)
    half = (window - 1) // 2
    out = np.full_like(x, np.nan)
    n = x.shape[0]
    for t in range(n):
        for landmark in range(x.shape[1]):
            if np.isnan(x[t, landmark, 0]):
                continue
            radius = 0
            while (radius < half and t - radius - 1 >= 0 and t + radius + 1 < n
                   and not np.isnan(x[t - radius - 1, landmark, 0]) and not np.isnan(x[t + radius + 1, landmark, 0])):
                radius += 1
            out[t, landmark] = np.median(x[t - radius : t + radius + 1, landmark], axis=0)
    return out


def test_median_removes_a_planted_spike():
    t = np.arange(50, dtype=np.float64)
    smooth = np.stack([0.1 * np.sin(t / 8), 0.05 * np.cos(t / 5), 1 + 0.002 * t], axis=-1)[:, None, :]
    x = smooth.copy()
    x[20, 0] += [0.10, -0.08, 0.05]  # a 10 cm flicker in one frame
    filtered = temporal_median(x, 5)
    assert np.linalg.norm(x[20, 0] - smooth[20, 0]) > 0.1
    # back within the range of the true trajectory over the window (a median picks one of the samples)
    assert np.all(filtered[20, 0] >= smooth[18:23, 0].min(axis=0))
    assert np.all(filtered[20, 0] <= smooth[18:23, 0].max(axis=0))
    assert np.linalg.norm(filtered[20, 0] - smooth[20, 0]) < 0.02
    # far from the spike a monotone stretch is kept exactly (its median is the centre sample)
    constant = np.tile([[[0.3, 0.2, 0.1]]], (9, 1, 1))
    constant[4] += 0.05
    np.testing.assert_array_equal(temporal_median(constant, 3), np.tile([[[0.3, 0.2, 0.1]]], (9, 1, 1)))


def test_median_matches_reference_with_missing_samples():
    x = random_tracks(1, n_frames=30, n_landmarks=7)
    for window in (1, 3, 5, 7):
        np.testing.assert_allclose(temporal_median(x, window), reference_median(x, window), rtol=0, atol=0,
                                   equal_nan=True)


def test_median_edges_shrink_and_missing_stays_missing():
    x = np.arange(6, dtype=np.float64)[:, None, None] * np.ones((1, 1, 3))
    x[0] = 10.0  # the first frame is its own window (radius 0 at the edge)
    x[3] = np.nan
    out = temporal_median(x, 5)
    np.testing.assert_array_equal(out[0, 0], [10.0] * 3)
    assert np.isnan(out[3]).all()
    np.testing.assert_array_equal(out[1, 0], [2.0] * 3)  # frames 0..2 -> {10, 1, 2}
    np.testing.assert_array_equal(out[2, 0], [2.0] * 3)  # frame 3 missing: radius 0, the sample itself
    np.testing.assert_array_equal(out[4, 0], [4.0] * 3)  # frame 3 missing: radius 0


def test_median_does_not_lag_a_moving_marker_next_to_a_gap():
    """A lopsided window (valid samples only before t) would return a past position: 2 cm of lag here."""
    t = np.arange(20, dtype=np.float64)
    x = np.stack([0.02 * t, np.zeros_like(t), np.ones_like(t)], axis=-1)[:, None, :]  # 2 cm per frame
    x[11:13] = np.nan
    out = temporal_median(x, 5)
    finite = np.isfinite(out[:, 0, 0])
    np.testing.assert_allclose(out[finite, 0], x[finite, 0], atol=1e-12)


def test_median_rejects_even_windows():
    for window in (0, 2, 4, -1, 2.0):
        with pytest.raises(ValueError):
            temporal_median(np.zeros((5, 2, 3)), window)


def test_nanmedian_last_axis_matches_numpy():
    rng = np.random.default_rng(3)
    values = rng.normal(size=(200, 7))
    values[rng.random(values.shape) < 0.3] = np.nan
    values[0] = np.nan
    with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):
        expected = np.nanmedian(values, axis=-1)
    np.testing.assert_allclose(nanmedian_last_axis(values), expected, equal_nan=True)


# --- motion consensus ----------------------------------------------------------------------------


def marker_grid(n_frames: int, rng: np.random.Generator, step=(0.001, 0.0, 0.0), noise=1e-4):
    """A 10 x 10 grid of 3 cm markers 6 cm apart on a plane, moving by `step` per frame. -> (T, 400, 3)"""
    gx, gy = np.meshgrid(np.arange(10) * 0.06, np.arange(10) * 0.06, indexing="ij")
    centres = np.stack([gx.ravel(), gy.ravel(), np.full(100, 1.0)], axis=-1)
    corners = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]) * 0.015
    rest = (centres[:, None, :] + corners[None]).reshape(400, 3)
    motion = np.arange(n_frames)[:, None, None] * np.asarray(step)
    return rest[None] + motion + rng.normal(0, noise, (n_frames, 400, 3))


def test_consensus_removes_a_planted_jump():
    rng = np.random.default_rng(4)
    points = marker_grid(10, rng)
    points[5:, 37 * 4 : 38 * 4] += [0.0, 0.05, 0.0]  # marker 37 jumps 5 cm at frame 5 and stays there
    filtered, outlier = motion_consensus_filter(points, threshold_m=0.02)
    assert np.argwhere(outlier).tolist() == [[5, 37]]
    assert np.isnan(filtered[5, 148:152]).all()
    keep = np.ones(points.shape[:2], dtype=bool)
    keep[5, 148:152] = False
    np.testing.assert_array_equal(filtered[keep], points[keep])
    # a one-frame spike: the jump and the return both disagree with the neighbours (documented)
    points = marker_grid(10, rng)
    points[5, 37 * 4 : 38 * 4] += [0.0, 0.05, 0.0]
    assert np.argwhere(motion_consensus_filter(points, threshold_m=0.02)[1]).tolist() == [[5, 37], [6, 37]]


def test_consensus_keeps_coherent_fast_motion():
    rng = np.random.default_rng(5)
    points = marker_grid(10, rng)
    points[5:] += [0.1, 0.0, -0.03]  # everything moves 10 cm in one frame
    filtered, outlier = motion_consensus_filter(points, threshold_m=0.02)
    assert not outlier.any()
    np.testing.assert_array_equal(filtered, points)
    # a rigid rotation of the patch about its centre, 0.05 rad/frame (1.25 rad/s at 25 Hz), is coherent
    # locally: neighbours on one side only (the patch border) bias v_med by ~0.05 x 9 cm
    angle = 0.05 * np.arange(10)[:, None]
    x, y = points[..., 0] - 0.27, points[..., 1] - 0.27
    rotated = points.copy()
    rotated[..., 0] = np.cos(angle) * x - np.sin(angle) * y
    rotated[..., 1] = np.sin(angle) * x + np.cos(angle) * y
    assert not motion_consensus_filter(rotated, threshold_m=0.02)[1].any()
    # while one marker rotating with the patch but 3 cm off its path is caught
    rotated[6, 55 * 4 : 56 * 4, 2] += 0.03
    assert np.argwhere(motion_consensus_filter(rotated, threshold_m=0.02)[1]).tolist() == [[6, 55], [7, 55]]


def test_consensus_with_missing_corners():
    rng = np.random.default_rng(6)
    points = marker_grid(8, rng)
    points[3, 10 * 4 + 1] = np.nan  # marker 10 loses a corner for a frame: its centroid must not jump
    points[2:5, 20 * 4 : 21 * 4] = np.nan  # marker 20 is occluded for three frames
    points[6:, 30 * 4 : 31 * 4] += [0.0, 0.0, 0.04]  # marker 30 jumps 4 cm at frame 6 with 3 corners seen
    points[6, 30 * 4 + 3] = np.nan
    filtered, outlier = motion_consensus_filter(points, threshold_m=0.02)
    assert np.argwhere(outlier).tolist() == [[6, 30]]
    # the custom landmark -> marker map gives the same answer when the landmarks are shuffled
    order = rng.permutation(400)
    shuffled, shuffled_outlier = motion_consensus_filter(points[:, order], 0.02, marker_of_landmark=order // 4)
    np.testing.assert_array_equal(shuffled_outlier, outlier)
    np.testing.assert_array_equal(shuffled, filtered[:, order])


def test_consensus_bad_arguments():
    with pytest.raises(ValueError):
        motion_consensus_filter(np.zeros((3, 6, 3)), 0.02)  # 6 landmarks are not 4 corners per marker
    with pytest.raises(ValueError):
        motion_consensus_filter(np.zeros((3, 8, 3)), 0.0)
    with pytest.raises(ValueError):
        motion_consensus_filter(np.zeros((3, 8, 2)), 0.02)


# --- chunked == whole ----------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_chunked_filters_equal_whole_array(seed):
    x = random_tracks(seed, n_frames=37, n_landmarks=16)
    rng = np.random.default_rng(seed)
    for chunk in (1, 2, 5, 11, 37, 50):
        for max_gap in (1, 2, 3):
            whole = fill_gaps_linear(x, max_gap)
            parts = chunked(lambda block: fill_gaps_linear(block, max_gap), x, chunk, fill_gaps_halo(max_gap))
            np.testing.assert_array_equal(parts[0], whole[0])
            np.testing.assert_array_equal(parts[1], whole[1])
        for window in (3, 5, 7):
            whole = temporal_median(x, window)
            parts = chunked(lambda block: temporal_median(block, window), x, chunk, temporal_median_halo(window))
            np.testing.assert_array_equal(parts, whole)
        threshold = float(rng.uniform(0.005, 0.02))
        whole = motion_consensus_filter(x, threshold, neighbours=3)
        assert whole[1].any()  # random walks: some markers disagree, so the test compares something
        parts = chunked(lambda block: motion_consensus_filter(block, threshold, neighbours=3), x, chunk,
                        MOTION_CONSENSUS_HALO)
        np.testing.assert_array_equal(parts[0], whole[0])
        np.testing.assert_array_equal(parts[1], whole[1])


def test_gap_halo_is_tight():
    """One frame less of halo than fill_gaps_halo gives a different answer for some chunking."""
    x = np.full((12, 1, 3), np.nan)
    x[[3, 6]] = 1.0  # a 2-frame gap, frames 4 and 5
    exact = chunked(lambda block: fill_gaps_linear(block, 2), x, 5, fill_gaps_halo(2))[1]
    short = chunked(lambda block: fill_gaps_linear(block, 2), x, 5, fill_gaps_halo(2) - 1)[1]
    np.testing.assert_array_equal(exact, fill_gaps_linear(x, 2)[1])
    assert not np.array_equal(short, exact)
