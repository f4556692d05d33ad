"""How well `soma bind` placed the markers and found their muscles, against a synthetic subject's truth.

    .venv/bin/python benchmarks/bind_accuracy.py SUBJECT_DIR CANONICAL_STORE [--json]

SUBJECT_DIR is a subject folder made by `soma synth` (it holds truth/truth.zarr), CANONICAL_STORE the
store `soma bind` wrote for it (the main job, examples/pipeline.sh, writes out/demo/subject and
out/demo/canonical.zarr). Printed:

- p_bind error: the distance (mm) from each bound landmark to its true corner, the truth's
  (corner_face, corner_bary) on the canonical store's skin: median, 95th percentile and max, over all
  bound landmarks and split by how the marker was located (detected in the atlas, given by hand);
- markers bound: bound (id, instance) markers over the suit's, in %;
- marker -> muscle agreement, per landmark (tests/test_bind_cmd.py): of the bound landmarks whose true
  corner lies over a muscle (truth corner_muscle >= 0), the share whose muscle_of is that muscle; of those
  over none, the share whose muscle_of is -1. Muscles are matched by name (the store's muscle_names and
  the truth's). A truth without corner_muscle (made before it existed) uses its marker_muscle for all
  four corners, and says so.

With --json one JSON object with the same numbers is printed instead.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def measure(subject_dir, canonical_path) -> dict:
    """The numbers of the module docstring -> dict (mm, fractions in 0..1, counts)."""
    from soma_cli.anatomy.atlas import surface_points
    from soma_cli.formats.store import open_store
    from soma_cli.formats.subject import load_subject

    record = load_subject(Path(subject_dir))
    truth = open_store(record.path("truth"), "truth")
    store = open_store(canonical_path, "canonical")
    skin = store.read("skin").astype(np.float64)
    faces = store.read("faces").astype(np.int64)
    corner_face = truth.read("corner_face").astype(np.int64)
    if len(corner_face) != store.attrs["n_landmarks"]:
        raise SystemExit(f"{canonical_path}: {store.attrs['n_landmarks']} landmarks, the truth of {subject_dir} "
                         f"{len(corner_face)}: not the store of this subject")
    true_corners = surface_points(skin, faces, corner_face, truth.read("corner_bary").astype(np.float64))
    p_bind = store.read("p_bind").astype(np.float64)
    bound = np.isfinite(p_bind).all(axis=1)
    error_mm = np.linalg.norm(p_bind - true_corners, axis=1) * 1e3
    source = np.repeat(store.read("marker_source"), 4)

    def summary(rows) -> dict:
        e = error_mm[rows & bound]
        if len(e) == 0:
            return {"landmarks": 0, "median_mm": None, "p95_mm": None, "max_mm": None}
        return {"landmarks": int(len(e)), "median_mm": float(np.median(e)), "p95_mm": float(np.percentile(e, 95)),
                "max_mm": float(e.max())}

    n_markers = int(store.attrs["n_markers"])
    markers_bound = bound.reshape(n_markers, 4).all(axis=1)

    # muscles by name: the truth's index -> the store's index (-1 when the store lacks the muscle)
    store_names = list(store.attrs.get("muscle_names", []))
    truth_names = list(truth.attrs["muscle_names"])
    to_store = np.array([store_names.index(n) if n in store_names else -1 for n in truth_names] + [-1],
                        dtype=np.int64)
    if "corner_muscle" in truth:
        truth_muscle = truth.read("corner_muscle").astype(np.int64)
        muscle_truth = "corner_muscle"
    else:
        truth_muscle = np.repeat(truth.read("marker_muscle").astype(np.int64), 4)
        muscle_truth = "marker_muscle (the truth has no corner_muscle)"
    expected = to_store[np.where(truth_muscle >= 0, truth_muscle, -1)]
    muscle_of = store.read("muscle_of").astype(np.int64)
    over = bound & (truth_muscle >= 0)
    over_none = bound & (truth_muscle < 0)
    return {
        "subject": str(subject_dir), "canonical": str(canonical_path),
        "p_bind": {"all": summary(np.ones(len(bound), bool)), "detected": summary(source == 1),
                   "manual": summary(source == 2)},
        "markers": n_markers, "markers_bound": int(markers_bound.sum()),
        "markers_bound_fraction": float(markers_bound.mean()),
        "muscle_truth": muscle_truth,
        "landmarks_over_a_muscle": int(over.sum()),
        "muscle_agreement": float(np.mean(muscle_of[over] == expected[over])) if over.any() else None,
        "landmarks_over_none": int(over_none.sum()),
        "none_agreement": float(np.mean(muscle_of[over_none] == -1)) if over_none.any() else None,
    }


def _mm(value) -> str:
    return "-" if value is None else f"{value:.3f}"


def _pct(value) -> str:
    return "-" if value is None else f"{100 * value:.1f}%"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("subject", help="subject folder of soma synth (with truth/truth.zarr)")
    parser.add_argument("canonical", help="the canonical store soma bind wrote for it")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    from soma_cli.errors import InputError

    try:
        result = measure(args.subject, args.canonical)
    except InputError as error:
        raise SystemExit(f"bind_accuracy: {error}") from None
    if args.json:
        print(json.dumps(result))
        return
    print(f"subject {result['subject']}, canonical store {result['canonical']}")
    print(f"{'p_bind error vs the true corners':34s} {'landmarks':>9s} {'median mm':>10s} {'p95 mm':>8s} {'max mm':>8s}")
    for key in ("all", "detected", "manual"):
        row = result["p_bind"][key]
        print(f"  {key:32s} {row['landmarks']:>9d} {_mm(row['median_mm']):>10s} {_mm(row['p95_mm']):>8s} "
              f"{_mm(row['max_mm']):>8s}")
    print(f"markers bound: {result['markers_bound']} of {result['markers']} "
          f"({_pct(result['markers_bound_fraction'])})")
    print(f"marker -> muscle (truth: {result['muscle_truth']}): {_pct(result['muscle_agreement'])} of "
          f"{result['landmarks_over_a_muscle']} bound landmarks over a muscle agree; "
          f"{_pct(result['none_agreement'])} of {result['landmarks_over_none']} over none have -1")


if __name__ == "__main__":
    sys.exit(main())
