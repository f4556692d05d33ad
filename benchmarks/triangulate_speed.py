"""Triangulation speed and accuracy: soma against aniposelib and a Pose2Sim-style per-point loop.

    .venv/bin/python benchmarks/triangulate_speed.py [--points N] [--ransac-points N] [--repeats N]

The synthetic rig of the tests: 8 cameras (1920 x 1080, f = 1400 px, OpenCV distortion k1 = -0.12) on
a 4 m circle at two heights, N points in a 1 x 1 x 1.6 m volume, 30% of the views missing, 0.3 px
Gaussian noise; "outliers" replaces 5% of the seen views by uniform random pixels (gross errors such
as misread marker ids). Every method gets the same distorted pixels and must undistort them itself,
so the times include undistortion. Methods:

- soma DLT: `camera_model.undistort_points` + `triangulation.triangulate_dlt` (batched numpy);
  "soma DLT core" is the DLT alone on already undistorted pixels (to show what undistortion costs).
- soma robust: `triangulation.triangulate_views` (undistortion, robust DLT with the 4 px gate, no
  refinement) and soma robust+LM (10 Levenberg-Marquardt iterations through the distortion model).
- aniposelib DLT: `CameraGroup.triangulate` (OpenCV undistortion, JAX-vectorised SVD DLT; timed
  warm, after a first call that compiles it); "aniposelib DLT core" without its undistortion, on
  already undistorted normalised coordinates.
- aniposelib ransac: `CameraGroup.triangulate_ransac` (tries camera subsets per point until the mean
  reprojection error is below 0.5 px; pure Python per point, so it runs on --ransac-points points and
  its rate is that subset's).
- Pose2Sim loop: a Python loop over points doing what Pose2Sim's triangulation does per point (SVD
  DLT on P = K [R|t]; with outliers, while the mean reprojection error exceeds the gate, the best
  subset with one more camera excluded, down to 2 cameras), on cv2-undistorted pixels so that its
  error is comparable. Runs on --ransac-points points.

aniposelib is not a soma dependency. Install it beside the environment, not into it (its
opencv-contrib-python requirement would clash with soma's OpenCV, and numba may want another numpy):

    .venv/bin/pip install --target /tmp/anipose_site --no-deps aniposelib==0.8.0 jax jaxlib ml_dtypes \
        opt_einsum numba llvmlite toml pandas
    PYTHONPATH=/tmp/anipose_site .venv/bin/python benchmarks/triangulate_speed.py

(measured with aniposelib 0.8.0, jax 0.10.2, numba 0.68.1, numpy 2.4.6). Without it its rows are
skipped with a message. Prints one table; ratios are soma's points/s over the peer's.
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np

from soma_cli.capture import camera_model
from soma_cli.capture.triangulation import triangulate_dlt, triangulate_views

WIDTH, HEIGHT = 1920, 1080
NOISE_PX = 0.3
MISSING = 0.3
OUTLIERS = 0.05
GATE_PX = 4.0


def look_at(centre, target):
    forward = (target - centre) / np.linalg.norm(target - centre)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ centre


def make_rig(n_cameras=8):
    Rs, ts = [], []
    for i, angle in enumerate(np.linspace(0, 2 * np.pi, n_cameras, endpoint=False)):
        R, t = look_at(np.array([4 * np.cos(angle), 4 * np.sin(angle), 1.0 if i % 2 else 2.2]), np.array([0, 0, 1.0]))
        Rs.append(R)
        ts.append(t)
    K = np.tile(np.array([[1400.0, 0, 960], [0, 1400, 540], [0, 0, 1]]), (n_cameras, 1, 1))
    K[:, 0, 2] += np.linspace(-8, 8, n_cameras)
    dist = np.tile([-0.12, 0.03, 2e-4, -1e-4, 0.0], (n_cameras, 1))
    return K, dist, np.array(Rs), np.array(ts)


def make_scene(n_points, outliers, seed):
    rng = np.random.default_rng(seed)
    K, dist, R, t = make_rig()
    truth = rng.uniform([-0.5, -0.5, 0.2], [0.5, 0.5, 1.8], size=(n_points, 3))
    pixels = camera_model.project(truth, K, dist, R, t) + rng.normal(0, NOISE_PX, (len(K), n_points, 2))
    pixels[rng.random(pixels.shape[:2]) < MISSING] = np.nan
    seen = np.all(np.isfinite(pixels), axis=2)
    gross = seen & (rng.random(seen.shape) < outliers)
    pixels[gross] = rng.uniform([0, 0], [WIDTH, HEIGHT], size=(int(gross.sum()), 2))
    return (K, dist, R, t), truth, pixels


# --- the methods: pixels (C, N, 2) distorted -> points (N, 3) -------------------------------------


def soma_dlt(rig, pixels):
    K, dist, R, t = rig
    undistorted = camera_model.undistort_points(pixels, K, dist, output="pixels")
    return triangulate_dlt(camera_model.projection_matrices(K, R, t), undistorted)


def soma_robust(rig, pixels, refine_iterations=0):
    K, dist, R, t = rig
    return triangulate_views(pixels, K, dist, R, t, gate_px=GATE_PX, refine_iterations=refine_iterations).points


def aniposelib_group(rig):
    import cv2
    from aniposelib.cameras import Camera, CameraGroup

    K, dist, R, t = rig
    cameras = [Camera(matrix=K[i], dist=dist[i], size=(WIDTH, HEIGHT), rvec=cv2.Rodrigues(R[i])[0].ravel(),
                      tvec=t[i], name=f"cam{i}") for i in range(len(K))]
    return CameraGroup(cameras)


def pose2sim_loop(rig, pixels, robust):
    """Per point, as Pose2Sim: SVD DLT on undistorted pixels; robust: exclude cameras while the mean
    reprojection error is above the gate, trying every subset with one more camera out."""
    import cv2

    K, dist, R, t = rig
    undistorted = np.stack([cv2.undistortPoints(pixels[c].reshape(-1, 1, 2), K[c], dist[c], P=K[c]).reshape(-1, 2)
                            for c in range(len(K))])
    P = camera_model.projection_matrices(K, R, t)
    out = np.full((pixels.shape[1], 3), np.nan)

    def solve(cameras, xy):
        A = np.concatenate([xy[:, 0:1] * P[cameras, 2] - P[cameras, 0], xy[:, 1:2] * P[cameras, 2] - P[cameras, 1]])
        X = np.linalg.svd(A)[2][-1]
        X = X[:3] / X[3]
        image = P[cameras] @ np.r_[X, 1.0]
        error = np.mean(np.linalg.norm(image[:, :2] / image[:, 2:3] - xy, axis=1))
        return X, error

    for n in range(pixels.shape[1]):
        cameras = np.flatnonzero(np.all(np.isfinite(undistorted[:, n]), axis=1))
        if cameras.size < 2:
            continue
        X, error = solve(cameras, undistorted[cameras, n])
        keep = cameras.size
        while robust and error > GATE_PX and keep > 2:
            keep -= 1
            X, error = min((solve(np.array(s), undistorted[list(s), n]) for s in itertools.combinations(cameras, keep)),
                           key=lambda result: result[1])
        if error <= GATE_PX or not robust:
            out[n] = X
    return out


# --- measuring ---------------------------------------------------------------------------------------


def accuracy(points, pixels, truth):
    """-> (median error mm, fraction of points > 10 mm off or lost, fraction reconstructed), over the
    points seen by >= 2 cameras."""
    n_seen = np.count_nonzero(np.all(np.isfinite(pixels), axis=2), axis=0)
    expected = n_seen >= 2
    error_mm = 1000 * np.linalg.norm(points - truth, axis=1)
    found = np.isfinite(error_mm)
    bad = np.mean(~(error_mm[expected] <= 10.0))  # lost counts as bad
    return float(np.median(error_mm[found])), float(bad), float(np.mean(found[expected]))


def time_methods(methods, pixels, repeats):
    """Best time of each method over `repeats` rounds, the methods interleaved within each round so
    that a change in the machine's load hits them alike -> {name: (seconds, points)}."""
    best = {name: np.inf for name, _function in methods}
    results = {}
    for _ in range(repeats):
        for name, function in methods:
            start = time.perf_counter()
            results[name] = function(pixels)
            best[name] = min(best[name], time.perf_counter() - start)
    return best, results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--ransac-points", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    try:
        import aniposelib.cameras  # noqa: F401 - only checking that it imports
        have_anipose = True
    except ImportError as error:
        have_anipose = False
        print(f"aniposelib not installed ({error}): its rows are skipped "
              "(see this script's docstring: pip install --target DIR --no-deps ..., then PYTHONPATH=DIR)")

    rows = []
    rates = {}
    for label, outliers, seed in (("clean", 0.0, 1), ("5% outliers", OUTLIERS, 2)):
        rig, truth, pixels = make_scene(args.points, outliers, seed)
        K, dist, R, t = rig
        undistorted = camera_model.undistort_points(pixels, K, dist, output="pixels")
        projections = camera_model.projection_matrices(K, R, t)
        fast = [("soma DLT", lambda p: soma_dlt(rig, p)),
                ("soma robust", lambda p: soma_robust(rig, p)),
                ("soma robust+LM", lambda p: soma_robust(rig, p, 10)),
                ("soma DLT core", lambda p: triangulate_dlt(projections, undistorted))]
        slow = [("Pose2Sim loop", lambda p: pose2sim_loop(rig, p, robust=outliers > 0))]
        if have_anipose:
            group = aniposelib_group(rig)
            group.triangulate(pixels)  # compile for this shape
            normalised = camera_model.undistort_points(pixels, K, dist)  # aniposelib's DLT works on these
            fast.append(("aniposelib DLT", lambda p: group.triangulate(p)))
            fast.append(("aniposelib DLT core", lambda p: group.triangulate(normalised, undistort=False)))
            slow.append(("aniposelib ransac", lambda p: group.triangulate_ransac(p)[0]))
        subset = slice(0, args.ransac_points)
        for methods, scene_pixels, scene_truth, repeats in ((fast, pixels, truth, args.repeats),
                                                            (slow, pixels[:, subset], truth[subset], 1)):
            seconds, results = time_methods(methods, scene_pixels, repeats)
            for name, _function in methods:
                rate = scene_pixels.shape[1] / seconds[name]
                rates[(label, name)] = rate
                quality = accuracy(results[name], scene_pixels, scene_truth)
                rows.append((label, name, scene_pixels.shape[1], rate) + quality)

    print(f"\n8 cameras, {MISSING:.0%} of views missing, {NOISE_PX} px noise; points/s: best of {args.repeats} "
          f"interleaved rounds (slow methods: {args.ransac_points} points, once)\n")
    header = (f"{'scene':<12} {'method':<20} {'points':>7} {'points/s':>11} {'median mm':>10} {'>10mm/lost':>11} "
              f"{'found':>7}")
    print(header)
    print("-" * len(header))
    for label, name, n, rate, median, bad, found in rows:
        print(f"{label:<12} {name:<20} {n:>7} {rate:>11,.0f} {median:>10.3f} {bad:>11.4%} {found:>7.2%}")
    print()
    comparisons = [("clean", "soma DLT", "aniposelib DLT", "plain DLT vs aniposelib (target >= 1.5x)"),
                   ("clean", "soma DLT core", "aniposelib DLT core", "DLT alone vs aniposelib's DLT alone"),
                   ("5% outliers", "soma robust", "aniposelib ransac", "robust vs aniposelib ransac (target >= 100x)"),
                   ("5% outliers", "soma robust+LM", "aniposelib ransac", "robust+LM vs aniposelib ransac"),
                   ("clean", "soma DLT", "Pose2Sim loop", "plain DLT vs Pose2Sim loop"),
                   ("5% outliers", "soma robust", "Pose2Sim loop", "robust vs Pose2Sim loop (robust)")]
    for label, ours, theirs, text in comparisons:
        if (label, theirs) in rates:
            print(f"{text:<48} {rates[(label, ours)] / rates[(label, theirs)]:>9.1f}x")


if __name__ == "__main__":
    main()
