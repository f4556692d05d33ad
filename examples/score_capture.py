"""Score a pipeline run on a synthetic subject against its ground truth (the table that ends pipeline.sh).

    python examples/score_capture.py SUBJECT WORK

For every shot: the filtered 3D tracks (WORK/SHOT.filtered.zarr) against the true landmarks (median, p95,
share farther than 20 mm, and the share of the landmark-frames whose correct id was detected in >= 2 cameras
(WORK/SHOT.detections.zarr, a detection within 5 px of the true corner) that were reconstructed: a rate
conditional on detection), the coverage of the bound landmarks as the paper counts it (observed
landmark-frames in WORK/SHOT.residuals.zarr over bound landmarks x frames, unconditional) beside the share of
bound landmark-frames the truth has visible in >= 2 cameras and the share detected in >= 2, the bound markers
(WORK/canonical.zarr) against the true corners, and the LBS baseline (the bind markers driven by the shot's
motion.bvh) against the true landmarks (mean, median, P90, the paper's LBS row).
"""

import json
import sys
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from soma_cli.formats.store import open_store


def correctly_detected_views(detections, corners2d: np.ndarray) -> np.ndarray:
    """(T, L) number of cameras that detected each landmark's marker with its right id, the corner within
    5 px of the truth (corners2d: (T, C, L, 2), NaN where not visible)."""
    T, C, L = corners2d.shape[:3]
    camera, frame, marker = detections.read("camera"), detections.read("frame"), detections.read("marker")
    corners = detections.read("corners").astype(np.float64)
    keep = (marker >= 0) & (frame < T) & ~detections.read("filled")
    camera, frame, marker, corners = camera[keep], frame[keep], marker[keep], corners[keep]
    landmark = 4 * marker[:, None] + np.arange(4)                       # (D, 4)
    true = corners2d[frame[:, None], camera[:, None], landmark]          # (D, 4, 2)
    right = np.linalg.norm(corners - true, axis=-1) < 5.0                 # NaN truth -> False
    counts = np.zeros((T, L), dtype=np.int64)
    np.add.at(counts, (np.repeat(frame, 4), landmark.ravel()), right.ravel())
    return counts


def main(subject: Path, work: Path) -> None:
    meta = json.loads((subject / "subject.json").read_text())
    truth = open_store(subject / "truth/truth.zarr", "truth")
    canonical = open_store(work / "canonical.zarr", "canonical")
    offsets = truth.read("shot_offsets")
    landmarks = truth.read("landmarks")
    table = Table(title=f"soma on the synthetic {meta['preset']} subject: tracks and LBS against the truth (mm)")
    for column in ("shot", "split", "frames", "track median", "track p95", "> 20 mm", "reconstructed | id in 2 cams",
                   "coverage", "visible in 2 cams", "id in 2 cams", "LBS mean", "LBS median", "LBS P90"):
        table.add_column(column, justify="right")
    from soma_cli.body.lbs import linear_blend_skinning, relative_transforms
    from soma_cli.formats.bvh import read_bvh

    p_bind = canonical.read("p_bind").astype(np.float64)
    weights = canonical.read("marker_weights").astype(np.float64)
    bind = canonical.read("bind_transforms").astype(np.float64)
    all_err, all_lbs = [], []
    for s, shot in enumerate(meta["shots"]):
        true = landmarks[offsets[s]:offsets[s + 1]].astype(np.float64)
        tracks = open_store(work / f"{shot['name']}.filtered.zarr", "tracks").read("points").astype(np.float64)
        n = min(len(true), len(tracks))
        err = np.linalg.norm(tracks[:n] - true[:n], axis=-1) * 1000
        corners2d = truth.read("corners2d")[offsets[s]:offsets[s + 1]]
        seen2 = correctly_detected_views(open_store(work / f"{shot['name']}.detections.zarr", "detections"),
                                         corners2d)[:n] >= 2
        visible2 = (np.isfinite(corners2d[:n]).all(-1).sum(1) >= 2)  # (T, L): in two cameras' images
        mask = open_store(work / f"{shot['name']}.residuals.zarr", "residuals").read("mask")[:n]
        e = err[np.isfinite(err)]
        motion = read_bvh(subject / shot["motion"])
        bound = np.isfinite(p_bind).all(axis=1)
        pred = linear_blend_skinning(p_bind[bound], weights[bound], relative_transforms(motion.world_transforms(), bind))
        lbs = np.linalg.norm(pred[:n] - true[:n][:, bound], axis=-1).ravel() * 1000
        all_err.append(e)
        all_lbs.append(lbs)
        table.add_row(shot["name"], shot["split"], str(n), f"{np.median(e):.2f}", f"{np.percentile(e, 95):.2f}",
                      f"{(e > 20).mean():.2%}", f"{np.isfinite(err[seen2]).mean():.1%}",
                      f"{mask[:, bound].mean():.1%}", f"{visible2[:, bound].mean():.1%}",
                      f"{seen2[:, bound].mean():.1%}",
                      f"{lbs.mean():.1f}", f"{np.median(lbs):.1f}", f"{np.percentile(lbs, 90):.1f}")
    e, lbs = np.concatenate(all_err), np.concatenate(all_lbs)
    table.add_row("all", "", "", f"{np.median(e):.2f}", f"{np.percentile(e, 95):.2f}", f"{(e > 20).mean():.2%}", "",
                  "", "", "", f"{lbs.mean():.1f}", f"{np.median(lbs):.1f}", f"{np.percentile(lbs, 90):.1f}")
    Console(width=190).print(table)
    bound = np.isfinite(p_bind).all(axis=1)
    face, bary = truth.read("corner_face"), truth.read("corner_bary")
    from soma_cli.formats.mesh import read_mesh

    skin, faces = read_mesh(subject / "layers/skin_bind.obj")
    true_bind = np.einsum("lkd,lk->ld", skin[faces[face]], bary)
    bind_err = np.linalg.norm(p_bind[bound] - true_bind[bound], axis=1) * 1000
    print(f"bound markers: {bound.sum() // 4 if bound.any() else 0} of {len(bound) // 4}; p_bind against the true "
          f"corners: median {np.median(bind_err):.3f} mm, max {bind_err.max():.3f} mm")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
