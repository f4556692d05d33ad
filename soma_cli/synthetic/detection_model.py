"""2D detections made from the truth instead of from rendered videos (`soma synth --no-render`).

For scale work (a recording-sized detections store without rendering 8 million images) and for tests of the
stages after detection. The model, per frame, camera and suit marker:

1. Candidate: all four corners visible in the camera (the truth's per-camera visibility: in the image, in
   front, not occluded).
2. Detectable: the projected black side s (px, mean of the four edges) is at least the size ArUco needs at the
   marker's view angle a (synthetic.studio.required_marker_side_px: 16 px up to 30 deg, 20 px at 45 deg, 32 px at
   60 deg, none beyond 60 deg), measured on the rendered videos (DESIGN.md, "Detectability is physics").
3. Missed at random with probability `miss_rate` (default 3%: blur, lighting, partial shadows).
4. Corners: the true distorted pixel positions plus Gaussian noise of `corner_noise_px` per coordinate
   (default 0.15 px, what soma detect's edge-line refinement achieves on rendered markers).
5. Wrong ids: with probability `wrong_id_rate` (default 1.5%, DICT_4X4_1000 corrects no bit error) a
   detection reports a uniformly drawn other id of the dictionary at the same corners.
Quality is 1 / (1 + (e / 0.25 px)^2) for the corner's noise magnitude e, as soma detect defines it.
"""

from __future__ import annotations

import numpy as np

MISS_RATE = 0.03
CORNER_NOISE_PX = 0.15
WRONG_ID_RATE = 0.015
QUALITY_SCALE_PX = 0.25


def detections_from_truth(corners2d: np.ndarray, side_px: np.ndarray, angle_deg: np.ndarray, marker_ids: np.ndarray,
                          *, n_ids: int = 1000, seed: int = 0, miss_rate: float = MISS_RATE,
                          corner_noise_px: float = CORNER_NOISE_PX, wrong_id_rate: float = WRONG_ID_RATE):
    """corners2d (T, C, 4M, 2) true pixels, NaN where not visible; side_px, angle_deg (T, C, M);
    marker_ids (M,) dictionary id of each suit marker -> columns (camera (D,), frame (D,), marker_id (D,),
    corners (D, 4, 2) float32, quality (D, 4) float32) of the detections (module docstring)."""
    from soma_cli.synthetic.studio import required_marker_side_px

    T, C, L, _ = corners2d.shape
    M = L // 4
    rng = np.random.default_rng(seed)
    corners = corners2d.reshape(T, C, M, 4, 2)
    candidate = np.isfinite(corners).all(axis=(-1, -2))
    with np.errstate(invalid="ignore"):
        needed = required_marker_side_px(np.nan_to_num(angle_deg, nan=90.0))
        detectable = candidate & (side_px >= needed)
    detectable &= rng.random(detectable.shape) >= miss_rate
    frame, camera, marker = np.nonzero(detectable)
    noise = rng.normal(0.0, corner_noise_px, size=(len(frame), 4, 2))
    found = corners[frame, camera, marker] + noise
    ids = np.asarray(marker_ids, dtype=np.int64)[marker]
    wrong = rng.random(len(ids)) < wrong_id_rate
    other = rng.integers(0, n_ids - 1, size=int(wrong.sum()))
    ids[wrong] = other + (other >= ids[wrong])                      # uniform over the other ids
    error = np.linalg.norm(noise, axis=-1)
    quality = 1.0 / (1.0 + (error / QUALITY_SCALE_PX) ** 2)
    return (camera.astype(np.int64), frame.astype(np.int64), ids, found.astype(np.float32),
            quality.astype(np.float32))
