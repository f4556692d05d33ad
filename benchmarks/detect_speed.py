"""Detection speed and accuracy: soma's marker detector against a plain OpenCV loop.

One rendered 1920x1080 frame holds 300 DICT_4X4_1000 markers of ~30 px (random rotation, up to 25%
foreshortening, white quiet zone, blur sigma 0.6 px, noise sigma 2 grey levels), whose corners are
known exactly (soma_cli.capture.detection.draw_markers). soma's detector is the whole of
MarkerDetector.detect: OpenCV's candidates (one threshold window), edge-line corner refinement and
soma's own id reading of every candidate. Each detector runs on it `--repeats` times
on one thread (as in soma's worker processes); the table gives the median milliseconds per frame,
the recall (true ids found / 300), wrong ids, the corner RMS error against the truth, and the time
relative to OpenCV's defaults. The ratio uses the thread's CPU time (time.thread_time), which a
busy machine disturbs less than the wall-clock time (also shown); on an idle machine they agree. Target: soma <= 0.6 x the default's time at >= 99% recall.

    python benchmarks/detect_speed.py [--repeats 15] [--seed 0] [--check]

--check exits with status 1 when the target is missed. Timings on shared machines are noisy:
compare the ratio, which is measured in one run with the detectors interleaved.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from soma_cli.capture.detection import DetectorSettings, MarkerDetector, draw_markers  # noqa: E402

WIDTH, HEIGHT = 1920, 1080
N_MARKERS = 300
SIDE_PX = 30.0
TARGET_RATIO = 0.6
TARGET_RECALL = 0.99


def layout(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """300 distinct ids on a 20 x 15 grid, each marker rotated, foreshortened and jittered:
    (ids (300,), corners (300, 4, 2))."""
    rng = np.random.default_rng(seed)
    cols, rows = 20, 15
    ids = rng.choice(1000, N_MARKERS, replace=False)
    square = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    corners = np.empty((N_MARKERS, 4, 2))
    for k in range(N_MARKERS):
        centre = np.array([(k % cols + 0.5) * WIDTH / cols, (k // cols + 0.5) * HEIGHT / rows]) + rng.uniform(-4, 4, 2)
        angle = rng.uniform(-math.pi, math.pi)
        rotation = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
        shape = square * SIDE_PX * rng.uniform(0.9, 1.1) * np.array([rng.uniform(0.75, 1.0), 1.0])
        corners[k] = shape @ rotation.T + centre
    return ids, corners


def opencv_detector(dictionary, subpix: bool):
    import cv2

    params = cv2.aruco.DetectorParameters()
    if subpix:
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(dictionary, params)

    def detect(gray):
        corners, ids, _ = detector.detectMarkers(gray)
        if ids is None:
            return np.zeros(0, int), np.zeros((0, 4, 2))
        return ids.ravel(), np.stack([np.asarray(c, dtype=np.float64).reshape(4, 2) for c in corners])

    return detect


def soma_detector(detector: MarkerDetector):
    def detect(gray):
        found = detector.detect(gray)
        return found.ids, found.corners.astype(np.float64)

    return detect


def score(ids, corners, truth_ids, truth_corners) -> tuple[float, int, float]:
    """(recall, wrong ids, corner RMS error in px over the correct ids)."""
    truth = {int(i): c for i, c in zip(truth_ids, truth_corners)}
    right = [j for j, i in enumerate(ids) if int(i) in truth]
    found = {int(ids[j]) for j in right}
    errors = np.concatenate([np.linalg.norm(corners[j] - truth[int(ids[j])], axis=-1) for j in right]) if right else np.array([np.nan])
    return len(found) / len(truth), len(ids) - len(right), float(np.sqrt(np.mean(errors**2)))


def main(argv=None) -> int:
    import cv2

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=15, help="timed runs per detector (default 15)")
    parser.add_argument("--seed", type=int, default=0, help="layout and noise seed (default 0)")
    parser.add_argument("--check", action="store_true", help="exit 1 when the target is missed")
    args = parser.parse_args(argv)

    cv2.setNumThreads(1)
    soma = MarkerDetector(DetectorSettings())
    ids, corners = layout(args.seed)
    image = draw_markers((WIDTH, HEIGHT), soma.dictionary, ids, corners, blur_px=0.6, noise=2.0, seed=args.seed)
    detectors = {
        "OpenCV defaults": opencv_detector(soma.dictionary, subpix=False),
        "OpenCV defaults + SUBPIX": opencv_detector(soma.dictionary, subpix=True),
        "soma (window 13, edge lines)": soma_detector(soma),
    }
    wall = {name: [] for name in detectors}
    cpu = {name: [] for name in detectors}
    results = {name: detect(image) for name, detect in detectors.items()}  # warm-up, and the scored run
    for _ in range(args.repeats):
        for name, detect in detectors.items():  # interleaved, so load changes hit every detector alike
            start, start_cpu = time.perf_counter(), time.thread_time()
            detect(image)
            wall[name].append(time.perf_counter() - start)
            cpu[name].append(time.thread_time() - start_cpu)

    baseline = statistics.median(cpu["OpenCV defaults"])
    print(f"{WIDTH}x{HEIGHT}, {N_MARKERS} DICT_4X4_1000 markers of ~{SIDE_PX:.0f} px, one thread, "
          f"median of {args.repeats} runs; ratio = CPU time / the default's CPU time")
    header = (f"{'detector':<30} {'ms/frame':>9} {'CPU ms':>7} {'ratio':>6} {'recall':>8} {'wrong':>6} "
              f"{'corner RMS':>11}")
    print(header)
    print("-" * len(header))
    summary = {}
    for name in detectors:
        ms, cpu_ms = 1000 * statistics.median(wall[name]), 1000 * statistics.median(cpu[name])
        recall, wrong, rms = score(*results[name], ids, corners)
        summary[name] = (cpu_ms / (1000 * baseline), recall)
        print(f"{name:<30} {ms:9.1f} {cpu_ms:7.1f} {cpu_ms / (1000 * baseline):6.2f} {100 * recall:7.1f}% "
              f"{wrong:6d} {rms:9.3f} px")
    ratio, recall = summary["soma (window 13, edge lines)"]
    met = ratio <= TARGET_RATIO and recall >= TARGET_RECALL
    print(f"target: <= {TARGET_RATIO:.2f} x the default's time at >= {100 * TARGET_RECALL:.0f}% recall: "
          f"{'met' if met else 'MISSED'} ({ratio:.2f} x, {100 * recall:.1f}%)")
    return 0 if met or not args.check else 1


if __name__ == "__main__":
    sys.exit(main())
