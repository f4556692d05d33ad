"""Calibration accuracy and time on a synthetic calibration shot: soma calibrate beside OpenCV's own ChArUco
calibration and aniposelib's, all against the truth.

    .venv/bin/python benchmarks/calibrate_accuracy.py [SUBJECT_DIR] [--frames N] [--work DIR] [--aniposelib PATH]

SUBJECT_DIR: a subject folder from `soma synth` (default out/tiny; its subject.json and cameras.json are copied
into the work folder, where `soma synth --calibration` films the board shot with N frames, default 300).

Compared, each from the same videos and timed from the videos to the calibration:
- soma: soma_cli.pipeline.calibrate (the board found in every frame, intrinsics by OpenCV's calibrateCamera on
  views chosen for coverage, then the bundle adjustment over all cameras and board poses);
- OpenCV: its own ChArUco calibration as its samples do it in OpenCV 5 (calibrateCameraCharuco is gone since
  4.7): CharucoDetector.detectBoard on every frame, CharucoBoard.matchImagePoints, calibrateCamera on every
  view with at least 6 corners; intrinsics only (OpenCV has no multi-camera calibration);
- aniposelib, where it imports (it needs numba and pandas; pip install --no-deps --target DIR aniposelib and
  pass --aniposelib DIR, or install it): CameraGroup.calibrate_videos with its CharucoBoard (intrinsics per
  camera, then its bundle adjustment).

Against the truth: per camera the focal error (%), the principal point error (px), after the rigid motion that
best maps the estimated camera centres onto the true ones the centre error (mm) and orientation error (deg),
and the reprojection RMS against the corner noise of the videos (the detected corners against their true
projections). Then the tiny shot's truth detections triangulated with the true calibration and with soma's
(moved into the true world through the true board pose of its origin frame): median and p95 error against the
true landmarks. Printed as markdown (benchmarks/results/calibrate.md keeps the measurements).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from soma_cli.capture.camera_model import camera_centres, project  # noqa: E402
from soma_cli.formats.cameras import load_cameras, save_cameras  # noqa: E402


def rotation_error_deg(A, B):
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))))


def errors_against_truth(K, R, t, truth):
    """K (C, 3, 3), R (C, 3, 3), t (C, 3) (R, t None: intrinsics only) -> dict of per-camera error arrays."""
    out = {"focal_pct": np.array([100 * max(abs(K[c, 0, 0] / truth.K[c, 0, 0] - 1), abs(K[c, 1, 1] / truth.K[c, 1, 1] - 1))
                                  for c in range(len(truth))]),
           "pp_px": np.array([np.max(np.abs(K[c, :2, 2] - truth.K[c, :2, 2])) for c in range(len(truth))])}
    if R is not None:
        centres, centres_true = camera_centres(R, t), camera_centres(truth.R, truth.t)
        mean, mean_true = centres.mean(axis=0), centres_true.mean(axis=0)
        u, _s, vt = np.linalg.svd((centres_true - mean_true).T @ (centres - mean))
        A = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
        out["centre_mm"] = 1000 * np.linalg.norm((centres - mean) @ A.T + mean_true - centres_true, axis=1)
        out["angle_deg"] = np.array([rotation_error_deg(R[c] @ A.T, truth.R[c]) for c in range(len(truth))])
    return out


def read_frames(path):
    from soma_cli.formats.video import open_video

    return [image for _index, image in open_video(path)]


def corner_noise(folder, truth):
    from soma_cli.capture.calibration import BoardDetector
    from soma_cli.synthetic.calibration_shot import BOARD, load_truth

    board_R, board_t = load_truth(folder / "truth/calibration.json")
    detector = BoardDetector(BOARD)
    points = BOARD.object_points()
    squared = []
    for camera in truth:
        for frame, image in enumerate(read_frames(folder / "calibration/videos" / f"{camera.name}.avi")):
            found = detector.detect(image)
            seen = np.isfinite(found[:, 0])
            if seen.sum() >= 6:
                true = project(points @ board_R[frame].T + board_t[frame], camera.K[None], camera.dist[None],
                               camera.R[None], camera.t[None])[0]
                squared.append(np.sum((found[seen] - true[seen]) ** 2, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(squared))))


def run_soma(folder, truth, workers):
    from soma_cli.pipeline.calibrate import calibrate
    from soma_cli.synthetic.calibration_shot import BOARD

    out = folder / "soma.json"
    started = time.perf_counter()
    manifest = calibrate([folder / "calibration/videos"], squares=f"{BOARD.squares[0]}x{BOARD.squares[1]}",
                         square_size=BOARD.square_size, marker_size=BOARD.marker_size, dictionary=BOARD.dictionary,
                         out=out, force=True, workers=workers)
    seconds = time.perf_counter() - started
    rig = load_cameras(out)
    return rig, manifest, seconds


def run_opencv(folder, truth):
    """OpenCV's own ChArUco calibration, per camera -> (K (C, 3, 3), RMS per camera, seconds)."""
    import cv2

    from soma_cli.synthetic.calibration_shot import BOARD

    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, BOARD.dictionary))
    board = cv2.aruco.CharucoBoard(BOARD.squares, BOARD.square_size, BOARD.marker_size, dictionary)
    detector = cv2.aruco.CharucoDetector(board)
    Ks, rms = [], []
    started = time.perf_counter()
    for camera in truth:
        objects, images = [], []
        for image in read_frames(folder / "calibration/videos" / f"{camera.name}.avi"):
            grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            corners, ids, _marker_corners, _marker_ids = detector.detectBoard(grey)
            if ids is None or len(ids) < 6:
                continue
            object_points, image_points = board.matchImagePoints(corners, ids)
            spread = object_points.reshape(-1, 3)[:, :2] - object_points.reshape(-1, 3)[:, :2].mean(axis=0)
            if np.linalg.matrix_rank(spread, tol=1e-3 * BOARD.square_size) < 2:
                continue  # corners on one line: calibrateCamera's homography initialisation fails on them
            objects.append(object_points)
            images.append(image_points)
        error, K, _dist, _r, _t = cv2.calibrateCamera(objects, images, (camera.width, camera.height), None, None)
        Ks.append(K)
        rms.append(error)
    return np.stack(Ks), np.array(rms), time.perf_counter() - started


def run_aniposelib(folder, truth):
    """aniposelib's calibration of all cameras -> (K, R, t, overall error, seconds), or None where it does not import."""
    try:
        from aniposelib.boards import CharucoBoard
        from aniposelib.cameras import CameraGroup
    except Exception as error:  # noqa: BLE001 - a missing dependency of a peer is reported, not fatal
        print(f"aniposelib: not run ({type(error).__name__}: {error})", file=sys.stderr)
        return None
    from soma_cli.synthetic.calibration_shot import BOARD

    board = CharucoBoard(BOARD.squares[0], BOARD.squares[1], square_length=BOARD.square_size,
                         marker_length=BOARD.marker_size, marker_bits=4, dict_size=50)
    group = CameraGroup.from_names(truth.names, fisheye=False)
    videos = [[str(folder / "calibration/videos" / f"{name}.avi")] for name in truth.names]
    started = time.perf_counter()
    try:
        error, _rows = group.calibrate_videos(videos, board, verbose=False)
    except Exception as failure:  # noqa: BLE001 - a peer failing on this data is a result, not a crash
        print(f"aniposelib: failed ({type(failure).__name__}: {failure})", file=sys.stderr)
        return None
    seconds = time.perf_counter() - started
    K = np.stack([np.asarray(c.get_camera_matrix(), float) for c in group.cameras])
    R = np.stack([cv2_rodrigues(c.get_rotation()) for c in group.cameras])
    t = np.stack([np.asarray(c.get_translation(), float).ravel() for c in group.cameras])
    return K, R, t, float(error), seconds


def cv2_rodrigues(vector):
    import cv2

    return cv2.Rodrigues(np.asarray(vector, float).reshape(3))[0]


def tracks_errors(subject, folder, rig, manifest, work):
    """The tiny shot's truth detections triangulated with the true and the recovered calibration -> {label: (median, p95) mm}."""
    from test_calibrate_synth import in_true_world

    from soma_cli.formats.store import open_store
    from soma_cli.formats.suit import load_suit
    from soma_cli.synthetic.calibration_shot import BOARD, load_truth
    from soma_cli.synthetic.subject import write_truth_detections

    truth_rig = load_cameras(folder / "cameras.json")
    board_R, board_t = load_truth(folder / "truth/calibration.json")
    frame = manifest["origin_frame"]
    save_cameras(work / "recovered_world.json", in_true_world(rig, board_R[frame], board_t[frame],
                                                               BOARD.object_points()[0]))
    truth = open_store(subject / "truth/truth.zarr", "truth")
    start, stop = truth.read("shot_offsets")[:2]
    store = work / "shot.detections.zarr"
    write_truth_detections(store, truth["corners2d"][start:stop].astype(np.float64),
                           truth["marker_side_px"][start:stop].astype(np.float64),
                           truth["marker_angle_deg"][start:stop].astype(np.float64),
                           load_suit(subject / "suit/suit.json"), truth_rig, seed=0, inputs=[])
    landmarks = truth["landmarks"][start:stop].astype(np.float64)
    result = {}
    for label, cameras in (("true", folder / "cameras.json"), ("recovered", work / "recovered_world.json")):
        out = work / f"{label}.tracks.zarr"
        subprocess.run([sys.executable, "-m", "soma_cli", "triangulate", str(store), "--cameras", str(cameras), "-o",
                        str(out), "--force"], check=True, capture_output=True)
        points = open_store(out, "tracks").read("points").astype(np.float64)
        distance = 1000 * np.linalg.norm(points - landmarks, axis=-1)
        distance = distance[np.isfinite(distance)]
        result[label] = (float(np.median(distance)), float(np.percentile(distance, 95)))
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("subject", nargs="?", type=Path, default=REPO / "out/tiny")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--work", type=Path, default=Path("/tmp/soma-calibrate-benchmark"),
                        help="work folder; a shot of the same --frames already there is reused")
    parser.add_argument("--aniposelib", type=Path, action="append", default=[],
                        help="a folder to import aniposelib (and its dependencies) from")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    for path in args.aniposelib:
        sys.path.insert(0, str(path))
    folder = args.work / "subject"
    board_file = folder / "calibration/board.json"
    render_seconds = None
    from soma_cli.synthetic.calibration_shot import BOARD

    earlier = json.loads(board_file.read_text()) if board_file.is_file() else {}
    if not (earlier.get("frames") == args.frames and earlier.get("board", {}).get("squares") == list(BOARD.squares)
            and earlier["board"].get("square_size_m") == BOARD.square_size):
        shutil.rmtree(args.work, ignore_errors=True)
        folder.mkdir(parents=True)
        for name in ("subject.json", "cameras.json"):
            shutil.copy(args.subject / name, folder / name)
        from soma_cli.synthetic.calibration_shot import add_calibration_shot

        started = time.perf_counter()
        add_calibration_shot(folder, n_frames=args.frames, workers=args.workers)
        render_seconds = time.perf_counter() - started
    truth = load_cameras(folder / "cameras.json")
    noise = corner_noise(folder, truth)

    rig, manifest, soma_seconds = run_soma(folder, truth, args.workers)
    rows = {"soma": (errors_against_truth(rig.K, rig.R, rig.t, truth), manifest["rms_px"], soma_seconds)}
    K, rms, opencv_seconds = run_opencv(folder, truth)
    rows["OpenCV (intrinsics)"] = (errors_against_truth(K, None, None, truth),
                                   float(np.sqrt(np.mean(rms ** 2))), opencv_seconds)
    import contextlib

    with contextlib.redirect_stdout(sys.stderr):  # aniposelib prints as it works
        anipose = run_aniposelib(folder, truth)
    if anipose is not None:
        K, R, t, error, seconds = anipose
        rows["aniposelib"] = (errors_against_truth(K, R, t, truth), error, seconds)
    tracks = tracks_errors(args.subject, folder, rig, manifest, args.work)

    print(f"Calibration shot: {len(truth)} cameras {truth[0].width}x{truth[0].height}, {args.frames} frames, "
          f"rendered in {'(earlier run)' if render_seconds is None else f'{render_seconds:.0f} s'}; corner noise of the videos {noise:.3f} px RMS\n")
    print("| calibration | time s | focal max % | principal point max px | centre max mm | orientation max deg "
          "| RMS px | RMS / corner noise |")
    print("|---|---|---|---|---|---|---|---|")
    for label, (errors, rms_px, seconds) in rows.items():
        centre = f"{errors['centre_mm'].max():.2f}" if "centre_mm" in errors else "-"
        angle = f"{errors['angle_deg'].max():.3f}" if "angle_deg" in errors else "-"
        print(f"| {label} | {seconds:.1f} | {errors['focal_pct'].max():.3f} | {errors['pp_px'].max():.2f} | {centre} "
              f"| {angle} | {rms_px:.3f} | {rms_px / noise:.2f} |")
    print("\n| tracks of the tiny shot's truth detections | median mm | p95 mm |\n|---|---|---|")
    for label, (median, p95) in tracks.items():
        print(f"| {label} calibration | {median:.3f} | {p95:.3f} |")
    ratio = [tracks["recovered"][i] / tracks["true"][i] for i in (0, 1)]
    print(f"\nrecovered / true: median {ratio[0]:.3f}, p95 {ratio[1]:.3f}")
    print(json.dumps({"soma_per_camera": {k: np.round(v, 4).tolist() for k, v in rows["soma"][0].items()}}))


if __name__ == "__main__":
    main()
