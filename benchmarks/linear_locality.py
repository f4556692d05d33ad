"""Global vs joint-local closed-form pose correctives on a main job's stores (benchmarks/results/learning.md).

    python benchmarks/linear_locality.py out/demo [--levels 0,1,2]

Fits the per-landmark ridge regression of soma_cli.model.linear_fit on the training shots of WORK (train.shots,
as examples/pipeline.sh writes it), once on all pose features and once per joint level of
`local_feature_columns`, alpha chosen on validation blocks as soma train does, and prints the canonical marker
error (mm: mean / median / P90 over the visible bound landmarks) on each test shot (test.shots), beside the
truth's own error when WORK/subject/truth/truth.zarr exists (the observations' noise). Landmark level, no
output basis: what the regression itself generalises.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def read(paths):
    from soma_cli.formats.store import open_store

    parts = [open_store(p, "residuals") for p in paths]
    return tuple(np.concatenate([s.read(name) for s in parts]) for name in ("features", "delta", "mask"))


def summary(error_mm: np.ndarray) -> str:
    return f"{error_mm.mean():5.2f} / {np.median(error_mm):5.2f} / {np.percentile(error_mm, 90):5.2f}"


def main():
    from soma_cli.formats.residual_source import canonical_arrays
    from soma_cli.formats.store import open_store
    from soma_cli.model import linear_fit

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("work", type=Path)
    parser.add_argument("--levels", default="0,1,2", help="joint levels to fit besides the global regression")
    args = parser.parse_args()
    work = args.work
    lines = {split: [work.parent / p if not Path(p).is_absolute() and not Path(p).exists() else Path(p)
                     for p in (work / f"{split}.shots").read_text().split()] for split in ("train", "test")}
    canonical = canonical_arrays(open_store(work / "canonical.zarr", "canonical"))
    bound = np.flatnonzero(np.asarray(canonical["marker_face"], np.int64) >= 0)
    _, weights = linear_fit.landmark_skin_weights(canonical, len(canonical["skin"]))
    train = read(lines["train"])
    tests = {p.name.split(".")[0]: read([p]) for p in lines["test"]}
    truth = None
    truth_path = work / "subject" / "truth" / "truth.zarr"
    if truth_path.exists():
        import zarr

        truth = zarr.open_group(str(truth_path), mode="r")
    print(f"{'regression':32s} " + " ".join(f"{s + ' mean / median / P90':>34s}" for s in tests))
    variants = [("global", None)] + [(f"local, {k} level(s)", int(k)) for k in args.levels.split(",") if k]
    for name, levels in variants:
        columns = linear_fit.local_feature_columns(weights, canonical["joint_parents"], levels)
        fit = linear_fit.fit_landmarks(*train, bound, columns=None if levels is None else columns)
        cells = []
        for features, delta, mask in tests.values():
            predicted = linear_fit.landmark_predictions(fit.coefficients, features)
            error = np.linalg.norm(predicted[:, bound] - delta[:, bound], axis=-1) * 1000
            cells.append(summary(error[mask[:, bound] & np.isfinite(error)]))
        joints = columns[bound].sum(1).mean() / linear_fit.FEATURES_PER_JOINT
        print(f"{name + f' ({joints:.1f} joints)':32s} " + " ".join(f"{c:>34s}" for c in cells))
    if truth is not None:
        import json

        names = [s if isinstance(s, str) else s["name"] for s in
                 json.loads((work / "subject" / "subject.json").read_text())["shots"]]
        offsets = np.asarray(truth["shot_offsets"])
        cells = []
        for shot, (_features, delta, mask) in tests.items():
            i = names.index(shot)
            true = np.asarray(truth["residuals"][offsets[i]:offsets[i + 1]])
            error = np.linalg.norm(true[:, bound] - delta[:, bound], axis=-1) * 1000
            cells.append(summary(error[mask[:, bound] & np.isfinite(error)]))
        print(f"{'the truth (observation noise)':32s} " + " ".join(f"{c:>34s}" for c in cells))


if __name__ == "__main__":
    main()
