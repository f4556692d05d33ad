"""`soma annotate` + manual corners + `soma bind` on a tiny synthetic subject, against its truth.

The subject: `soma synth DIR --preset tiny`, the session's tiny subject (tests/test_bind_cmd.py `tiny_synth_subject`, built
once per process; 120 markers of 3 cm on a 2,500-vertex body, a 2048 x 2048 atlas). The atlas search of
`soma annotate` lists the markers it could not place (markers cut by a texture seam, and reads refused
because a corner would need a long extrapolation beyond a chart border); this test then plays the user:
it clicks the four corners of every listed marker where the truth says they are (the true corners'
(face, barycentrics) through the UV mesh into atlas pixels, so the corners of a seam-cut marker fall on
their different UV islands) with Gaussian click noise of CLICK_SIGMA_PX per axis, one record per UV
island, and gives them back with --manual. A click that lands in the atlas padding, farther than the
snap distance from every UV triangle, would be refused by soma annotate: like a user, the test clicks
again. Then `soma bind` with the merged annotation:
- >= 99% of the suit's (id, instance) markers are bound;
- each manual corner's p_bind error is what its click noise makes of it: at most |noise| times the
  largest stretch (mm per atlas pixel) of the UV map of the triangles around the true corner, plus a
  small allowance, and the median and max over the manual corners are bounded by CLICK_SIGMA_PX times
  the atlas's px/mm (numbers below);
- the detected corners keep the automatic accuracy (median <= 0.5 mm, max <= 2 mm);
- benchmarks/bind_accuracy.py prints the same numbers.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, run_soma
from test_bind_cmd import manifest, tiny_synth_subject

from soma_cli.formats.store import open_store

CLICK_SIGMA_PX = 1.5      # Gaussian click noise per axis (atlas pixels)
SNAP_PX = 3.0             # soma annotate's --snap-px default: farther from every UV triangle is refused
STRETCH_SLACK = 1.25      # a noisy click may cross into a neighbouring triangle of another stretch
ERROR_ALLOWANCE_MM = 0.1  # float32 storage, the OBJ's 7-decimal UVs


@pytest.fixture(scope="module")
def tiny():
    """The subject folder with what the test needs from it (paths, truth, UV mesh)."""
    from soma_cli.formats.mesh import read_obj_uv
    from soma_cli.formats.subject import load_subject
    from soma_cli.formats.suit import load_suit

    folder, _ = tiny_synth_subject()
    record = load_subject(folder)
    suit = load_suit(record.path("suit"))
    truth = open_store(record.path("truth"), "truth")
    vertices, faces, uv, uv_faces = read_obj_uv(record.path("uv_mesh"))
    return {"folder": folder, "atlas": record.path("atlas"), "uv_mesh": record.path("uv_mesh"),
            "suit_path": record.path("suit"), "suit": suit, "vertices": vertices, "faces": faces.astype(np.int64),
            "uv": uv, "uv_faces": uv_faces.astype(np.int64), "width": suit.atlas.width, "height": suit.atlas.height,
            "corner_face": truth.read("corner_face").astype(np.int64),
            "corner_bary": truth.read("corner_bary").astype(np.float64),
            "straddles": truth.read("straddles_seam")}


def uv_islands(uv_faces: np.ndarray, n_uv: int) -> np.ndarray:
    """(F,) label of the UV island (charts joined by shared texture vertices) of each face."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    f = len(uv_faces)
    graph = sp.csr_matrix((np.ones(3 * f), (np.repeat(np.arange(f), 3), uv_faces.reshape(-1))), shape=(f, n_uv))
    _, labels = connected_components(sp.bmat([[None, graph], [graph.T, None]]), directed=False)
    return labels[:f]


def uv_stretch_mm_per_px(vertices, faces, corner_px) -> np.ndarray:
    """(F,) the largest stretch of each face's affine map atlas pixels -> surface (mm per pixel)."""
    e_px = np.stack([corner_px[:, 1] - corner_px[:, 0], corner_px[:, 2] - corner_px[:, 0]], axis=2)    # (F, 2, 2)
    tri = vertices[faces]
    e_3d = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]], axis=2)                          # (F, 3, 2)
    # a face with no area in the atlas (the demo's atlas has a few) cannot be clicked: infinite stretch
    flat = np.abs(np.linalg.det(e_px)) < 1e-9
    stretch = np.full(len(faces), np.inf)
    jacobian = e_3d[~flat] @ np.linalg.inv(e_px[~flat])                                             # (F, 3, 2)
    stretch[~flat] = np.linalg.svd(jacobian, compute_uv=False)[:, 0] * 1e3
    return stretch


@pytest.fixture(scope="module")
def bound(tiny, tmp_path_factory):
    """soma annotate (search), the clicks for its missing markers, soma annotate --manual, soma bind."""
    from soma_cli.anatomy.atlas import atlas_points_to_surface, uv_to_pixels

    work = tmp_path_factory.mktemp("manual")
    searched = manifest(run_soma("annotate", tiny["atlas"], "--mesh", tiny["uv_mesh"], "--suit", tiny["suit_path"],
                                 "-o", work / "searched.json"))
    missing = json.loads((work / "searched.json").read_text())["missing"]
    assert searched["missing"] == len(missing) >= 1

    suit = tiny["suit"]
    row_of = {(int(i), int(j)): m for m, (i, j) in enumerate(zip(suit.ids, suit.instances))}
    corner_uv = tiny["uv"][tiny["uv_faces"]]
    corner_px = uv_to_pixels(corner_uv, tiny["width"], tiny["height"])                       # (F, 3, 2)
    island = uv_islands(tiny["uv_faces"], len(tiny["uv"]))
    rng = np.random.default_rng(5)
    records, clicked = [], {}
    for entry in missing:
        m = row_of[(entry["id"], entry["instance"])]
        k = 4 * m + np.arange(4)
        face = tiny["corner_face"][k]
        true_px = np.einsum("ck,ckd->cd", tiny["corner_bary"][k], corner_px[face])
        clicks = true_px + rng.normal(scale=CLICK_SIGMA_PX, size=(4, 2))
        for _ in range(20):  # a click in the padding is refused by soma annotate: click that corner again
            on, _ = atlas_points_to_surface(clicks, corner_uv, tiny["width"], tiny["height"], snap_px=SNAP_PX)
            if (on >= 0).all():
                break
            again = on < 0
            clicks[again] = true_px[again] + rng.normal(scale=CLICK_SIGMA_PX, size=(int(again.sum()), 2))
        clicked[m] = clicks - true_px
        for label in np.unique(island[face]):  # one record per UV island, the other corners null
            records.append({"id": entry["id"], "instance": entry["instance"],
                            "corners": [clicks[c].tolist() if island[face[c]] == label else None for c in range(4)]})
    manual = work / "manual.json"
    manual.write_text(json.dumps({"format": "soma-annotation", "version": 1, "dictionary": suit.dictionary,
                                  "markers": records}))
    merged = manifest(run_soma("annotate", tiny["atlas"], "--mesh", tiny["uv_mesh"], "--suit", tiny["suit_path"],
                               "--manual", manual, "-o", work / "merged.json"))
    canonical = work / "canonical.zarr"
    manifest(run_soma("bind", tiny["folder"], "--annotation", work / "merged.json", "-o", canonical))
    split = sum(len({int(island[f]) for f in tiny["corner_face"][4 * m:4 * m + 4]}) > 1 for m in clicked)
    return {"searched": searched, "merged": merged, "missing": missing, "clicked": clicked, "records": len(records),
            "split_markers": split, "canonical": canonical, "corner_px": corner_px}


@pytest.mark.slow
def test_manual_annotations_bind_nearly_every_marker(tiny, bound):
    store = open_store(bound["canonical"], "canonical")
    n_markers = len(tiny["suit"].ids)
    p_bind = store.read("p_bind").astype(np.float64)
    markers_bound = np.isfinite(p_bind).all(axis=1).reshape(n_markers, 4).all(axis=1)
    print(f"\nsearch: {bound['searched']['detected']} detected, {len(bound['missing'])} missing "
          f"({bound['split_markers']} clicked on two or more UV islands, {bound['records']} records); "
          f"after --manual: {bound['merged']['missing']} missing, {markers_bound.sum()} of {n_markers} bound")
    assert bound["merged"]["missing"] == 0
    assert bound["split_markers"] >= 1                       # seam-cut markers were clicked across islands
    assert markers_bound.mean() >= 0.99, markers_bound.mean()
    source = store.read("marker_source")
    assert (source[list(bound["clicked"])] == 2).all()

    # each manual corner's error follows from its click noise and the local UV stretch
    from soma_cli.anatomy.atlas import surface_points

    skin, faces = store.read("skin").astype(np.float64), store.read("faces").astype(np.int64)
    true_corners = surface_points(skin, faces, tiny["corner_face"], tiny["corner_bary"])
    stretch = uv_stretch_mm_per_px(tiny["vertices"], tiny["faces"], bound["corner_px"])
    # the faces sharing a vertex with the true corner's face: where a noisy click may land
    rows = sorted(bound["clicked"])
    k = (4 * np.asarray(rows)[:, None] + np.arange(4)).reshape(-1)
    noise_px = np.linalg.norm(np.concatenate([bound["clicked"][m] for m in rows]), axis=1)
    face = tiny["corner_face"][k]
    near_stretch = np.array([stretch[np.isin(faces, faces[f]).any(axis=1)].max() for f in face])
    error_mm = np.linalg.norm(p_bind[k] - true_corners[k], axis=1) * 1e3
    allowed_mm = STRETCH_SLACK * noise_px * near_stretch + ERROR_ALLOWANCE_MM
    worst = int(np.argmax(error_mm / allowed_mm))
    assert (error_mm <= allowed_mm).all(), (error_mm[worst], allowed_mm[worst], noise_px[worst])
    # summary bounds from the noise model: |noise| of a 2D Gaussian has median 1.18 sigma and (for a
    # few hundred clicks) stays below 4 sigma; the atlas's stretch at the clicked corners bounds the rest
    mm_per_px = stretch[face]
    print(f"manual corners: {len(k)}, stretch {np.median(mm_per_px):.2f} mm/px median "
          f"({1 / np.median(mm_per_px):.2f} px/mm), {near_stretch.max():.2f} max nearby; p_bind error median "
          f"{np.median(error_mm):.3f} mm, max {error_mm.max():.3f} mm")
    assert np.median(error_mm) <= 1.5 * 1.18 * CLICK_SIGMA_PX * np.median(mm_per_px) + ERROR_ALLOWANCE_MM
    assert error_mm.max() <= STRETCH_SLACK * 4.0 * CLICK_SIGMA_PX * near_stretch.max() + ERROR_ALLOWANCE_MM

    # the detected corners keep the accuracy of the automatic path
    detected = np.repeat(source == 1, 4)
    detected_mm = np.linalg.norm(p_bind[detected] - true_corners[detected], axis=1) * 1e3
    print(f"detected corners: {detected.sum()}, p_bind error median {np.median(detected_mm):.3f} mm, "
          f"max {detected_mm.max():.3f} mm")
    assert np.median(detected_mm) <= 0.5 and detected_mm.max() <= 2.0


@pytest.mark.slow
def test_bind_accuracy_benchmark_reports_the_same_numbers(tiny, bound):
    result = subprocess.run([sys.executable, str(REPO / "benchmarks/bind_accuracy.py"), str(tiny["folder"]),
                             str(bound["canonical"]), "--json"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    store = open_store(bound["canonical"], "canonical")
    truth = open_store(Path(tiny["folder"]) / "truth/truth.zarr", "truth")
    assert report["markers"] == len(tiny["suit"].ids)
    assert report["markers_bound"] == store.attrs["n_bound_markers"]
    muscle_of, truth_muscle = store.read("muscle_of"), truth.read("corner_muscle")
    bound_landmarks = np.isfinite(store.read("p_bind")).all(axis=1)
    over = bound_landmarks & (truth_muscle >= 0)
    assert report["landmarks_over_a_muscle"] == int(over.sum())
    assert report["muscle_agreement"] == pytest.approx(np.mean(muscle_of[over] == truth_muscle[over]))
    assert report["muscle_agreement"] >= 0.95
    assert report["p_bind"]["manual"]["landmarks"] == 4 * len(bound["clicked"])
    assert report["p_bind"]["detected"]["max_mm"] <= 2.0
    text = subprocess.run([sys.executable, str(REPO / "benchmarks/bind_accuracy.py"), str(tiny["folder"]),
                           str(bound["canonical"])], capture_output=True, text=True, timeout=300)
    assert text.returncode == 0 and "markers bound" in text.stdout and "marker -> muscle" in text.stdout
