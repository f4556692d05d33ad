"""`soma bind` on a synthetic subject built here, whose true marker corners and muscle regions are known.

The subject (`synthetic_subject`, built once per test session and shared with tests/test_residuals_cmd.py):
the bundled MakeHuman body decimated to 2,500 vertices, its muscle and bone layers and individual muscles
(soma_cli.synthetic.layers / muscles), an xatlas atlas with 60 ArUco markers of 4 cm drawn in 3D
(soma_cli.synthetic.suit), the true corners as (face, barycentrics). Files are written in the subject folder
layout (soma_cli.formats.subject), plus `true.annotation.json`: the atlas pixels of the true corners of
every marker but three (declared missing), i.e. a perfect manual annotation.

`tiny_synth_subject` (shared with tests/test_bind_manual.py) is the folder `soma synth --preset tiny` writes
(the session's tiny subject, conftest.tiny_subject_folder), for the end-to-end test against its truth store.
"""

from __future__ import annotations

import atexit
import dataclasses
import json
import shutil
import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
from conftest import run_soma

from soma_cli.formats.store import open_store

N_VERTICES = 2500
N_MARKERS = 60
SIDE_M = 0.04
ATLAS_RESOLUTION = 1024
ATLAS_SCALE = 2        # the atlas's charts drawn at twice xatlas's texel density: xatlas's packing time grows
                       # with the resolution, the charts (normalised UVs) do not change
MISSING = (5, 17, 42)  # markers left out of the true annotation
FPS = 25.0
EXCLUDED_JOINTS = ("Head", "Neck1", "LeftHand", "LeftFingerBase", "LeftHandIndex1", "LThumb", "RightHand",
                   "RightFingerBase", "RightHandIndex1", "RThumb", "LeftFoot", "LeftToeBase", "RightFoot",
                   "RightToeBase")


@lru_cache(maxsize=1)
def synthetic_subject() -> dict:
    """Build the subject folder (once per process) -> paths and truth (see the module docstring)."""
    import cv2

    from soma_cli.anatomy.atlas import AtlasMarkers, uv_to_pixels
    from soma_cli.formats import bvh
    from soma_cli.formats.annotation import Annotation, save_annotation
    from soma_cli.formats.mesh import read_obj_uv, write_obj
    from soma_cli.formats.subject import load_skin_weights, save_skin_weights, write_subject_json
    from soma_cli.formats.suit import save_suit
    from soma_cli.synthetic import suit as S
    from soma_cli.synthetic.body import load_body
    from soma_cli.synthetic.layers import make_layers
    from soma_cli.synthetic.muscles import make_muscles

    root = Path(tempfile.mkdtemp(prefix="soma-bind-test-")) / "subject"
    atexit.register(shutil.rmtree, root.parent, True)
    for sub in ("layers/individual_muscles", "suit", "shots"):
        (root / sub).mkdir(parents=True)

    body = load_body(N_VERTICES)
    faces = body.faces.astype(np.int64)
    layers = make_layers(body.vertices, faces, body.weights, body.joint_names)
    muscles = make_muscles(body, layers)
    packed = S.make_atlas(body.vertices, faces, resolution=ATLAS_RESOLUTION)
    atlas = dataclasses.replace(packed, width=ATLAS_SCALE * packed.width, height=ATLAS_SCALE * packed.height)
    excluded = [body.joint_names.index(j) for j in EXCLUDED_JOINTS]
    allowed = body.weights[:, excluded].sum(axis=1) <= 0.5
    layout = S.place_markers(body.vertices, faces, N_MARKERS, SIDE_M, allowed=allowed, seed=3)
    image, straddles = S.draw_markers(body.vertices, faces, atlas, layout)
    corner_face, corner_bary = S.marker_corners(body.vertices, faces, layout)

    write_obj(root / "layers/skin_bind.obj", body.vertices, faces)
    write_obj(root / "layers/muscle_bind.obj", layers.muscle, faces)
    write_obj(root / "layers/bone_bind.obj", layers.bone, faces)
    for m in muscles:
        write_obj(root / f"layers/individual_muscles/{m.name}.obj", m.vertices, m.faces)
    save_skin_weights(root / "layers/skin_weights.json", body.weights, body.joint_names)
    skeleton = bvh.make_skeleton(list(body.joint_names), body.parents, body.offsets, rotation_order="ZYX")
    n_joints = len(body.joint_names)
    rest = bvh.motion_from_rotations(skeleton, np.broadcast_to(np.eye(3), (1, n_joints, 3, 3)), body.offsets[None, 0],
                                     1.0 / FPS)
    bvh.write_bvh(root / "layers/skeleton.bvh", rest)
    write_obj(root / "suit/skin_bind_uv.obj", body.vertices, faces, uv=atlas.atlas_uv, uv_faces=atlas.atlas_faces)
    cv2.imwrite(str(root / "suit/suit_atlas.png"), image)
    suit = dataclasses.replace(S.suit_description(layout, atlas, "suit_atlas.png"), mesh="skin_bind_uv.obj",
                               positions=layout.centres(body.vertices, faces))
    save_suit(root / "suit/suit.json", suit)
    write_subject_json(root, {
        "name": "subject", "preset": "test", "seed": 3, "fps": FPS,
        "layers": {"skin": "layers/skin_bind.obj", "muscle": "layers/muscle_bind.obj", "bone": "layers/bone_bind.obj",
                   "skin_weights": "layers/skin_weights.json", "skeleton": "layers/skeleton.bvh",
                   "individual_muscles": "layers/individual_muscles"},
        "muscles": [m.name for m in muscles], "suit": "suit/suit.json", "atlas": "suit/suit_atlas.png",
        "uv_mesh": "suit/skin_bind_uv.obj", "shots": []})

    # the true corners' atlas pixels through the UVs as the OBJ holds them (7 decimals), which bind reads
    _, _, uv, uv_faces = read_obj_uv(root / "suit/skin_bind_uv.obj")
    corner_px = uv_to_pixels(uv[uv_faces], atlas.width, atlas.height)[corner_face]          # (M, 4, 3, 2)
    true_px = np.einsum("mck,mckd->mcd", corner_bary, corner_px)                             # (M, 4, 2)
    keep = np.setdiff1d(np.arange(layout.n_markers), MISSING)
    markers = AtlasMarkers.make(layout.ids[keep], layout.instances[keep], true_px[keep], manual=True)
    missing = np.stack([layout.ids[list(MISSING)], layout.instances[list(MISSING)]], axis=1)
    save_annotation(root.parent / "true.annotation.json",
                    Annotation.make(markers, "subject/suit/suit_atlas.png", atlas.width, atlas.height, missing=missing))

    true_corners = np.einsum("mck,mckd->mcd", corner_bary, body.vertices[faces[corner_face]]).reshape(-1, 3)
    # the weights as the file holds them (entries <= 1e-6 dropped, rows renormalised)
    weights, _ = load_skin_weights(root / "layers/skin_weights.json", body.joint_names)
    true_weights = np.einsum("mck,mckj->mcj", corner_bary, weights[faces[corner_face]]).reshape(-1, n_joints)
    return {"root": root, "annotation": root.parent / "true.annotation.json", "body": body, "layers": layers,
            "muscles": muscles, "faces": faces, "atlas": atlas, "layout": layout, "straddles": straddles,
            "corner_face": corner_face.reshape(-1), "corner_bary": corner_bary.reshape(-1, 3),
            "true_corners": true_corners, "true_weights": true_weights, "weights": weights,
            "skeleton": skeleton}


def tiny_synth_subject() -> tuple[Path, str]:
    """The session's tiny subject, `soma synth DIR --preset tiny` (conftest.tiny_subject_folder: built once,
    shared with the tiny_subject fixture and tests/test_bind_manual.py; bind reads none of its videos) -> the
    subject folder and the manifest line soma synth printed."""
    from conftest import tiny_subject_folder

    return tiny_subject_folder()


def bound_canonical(subject: dict) -> Path:
    """The canonical store of the subject bound with the true annotation (made once per process)."""
    return _bound(str(subject["root"]), str(subject["annotation"]))


@lru_cache(maxsize=4)
def _bound(root: str, annotation: str) -> Path:
    out = Path(root).parent / "true.canonical.zarr"
    record = manifest(run_soma("bind", root, "--annotation", annotation, "-o", out))
    assert record["path"] == str(out)
    return out


def manifest(result) -> dict:
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1, result.stdout
    return json.loads(lines[0])


def one_line_error(result, *fragments) -> str:
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    assert result.stdout == ""
    lines = [line for line in result.stderr.strip().splitlines() if line]
    assert len(lines) == 1 and lines[0].startswith("soma: error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def subject():
    return synthetic_subject()


@pytest.fixture(scope="module")
def canonical(subject):
    path = bound_canonical(subject)
    return path, open_store(path, "canonical")


def test_bind_with_the_true_annotation_reproduces_the_true_landmarks(subject, canonical):
    path, store = canonical
    body, layout = subject["body"], subject["layout"]
    n_landmarks = 4 * layout.n_markers
    attrs = store.attrs
    assert attrs["joint_names"] == list(body.joint_names)
    assert attrs["muscle_names"] == [m.name for m in subject["muscles"]]
    assert attrs["n_markers"] == layout.n_markers and attrs["n_landmarks"] == n_landmarks
    assert attrs["n_bound_markers"] == layout.n_markers - len(MISSING)
    assert sorted(map(tuple, attrs["missing_markers"])) == sorted(
        (int(layout.ids[m]), int(layout.instances[m])) for m in MISSING)
    assert attrs["annotation"] == str(subject["annotation"])

    # layers, weights and skeleton as written (float32)
    np.testing.assert_allclose(store.read("skin"), body.vertices, atol=1e-6)
    np.testing.assert_allclose(store.read("bone"), subject["layers"].bone, atol=1e-6)
    np.testing.assert_array_equal(store.read("faces"), subject["faces"])
    np.testing.assert_allclose(store.read("skin_weights"), subject["weights"], atol=1e-7)
    np.testing.assert_array_equal(store.read("joint_parents"), body.parents)
    np.testing.assert_allclose(store.read("joint_offsets"), body.offsets, atol=1e-7)
    np.testing.assert_allclose(store.read("bind_transforms"), body.bind_world, atol=1e-6)

    # every annotated landmark lands on its true corner with the true weights; missing markers stay unbound
    missing = np.zeros(n_landmarks, dtype=bool)
    for m in MISSING:
        missing[4 * m:4 * m + 4] = True
    p_bind = store.read("p_bind").astype(np.float64)
    assert np.isnan(p_bind[missing]).all() and (store.read("marker_face")[missing] == -1).all()
    assert np.isnan(store.read("marker_weights")[missing]).all()
    error = np.linalg.norm(p_bind[~missing] - subject["true_corners"][~missing], axis=1)
    assert error.max() < 1e-6, error.max()
    np.testing.assert_allclose(store.read("marker_weights")[~missing], subject["true_weights"][~missing], atol=1e-6)
    np.testing.assert_array_equal(store.read("marker_source"), np.where(np.isin(np.arange(layout.n_markers), MISSING),
                                                                        0, 2))

    # individual muscles: bound point + offset gives the muscle vertex back; top vertices lie on the layer
    from soma_cli.anatomy.atlas import surface_points

    vertices = store.read("muscle_vertices").astype(np.float64)
    offsets = store.read("muscle_vertex_offsets")
    assert offsets[-1] == len(vertices) == sum(len(m.vertices) for m in subject["muscles"])
    rebuilt = surface_points(store.read("muscle").astype(np.float64), subject["faces"], store.read("muscle_bind_face"),
                             store.read("muscle_bind_bary")) + store.read("muscle_bind_offset")
    np.testing.assert_allclose(rebuilt, vertices, atol=2e-6)
    on_layer = np.concatenate([m.depth == 1.0 for m in subject["muscles"]])
    assert np.linalg.norm(store.read("muscle_bind_offset")[on_layer], axis=1).max() < 1e-5


def test_marker_muscle_map_agrees_with_the_muscles_under_the_true_corners(subject, canonical):
    """A landmark whose skin face is in a muscle's top patch (its muscle-layer faces, the layers sharing
    one topology) lies over that muscle; the others over none (their rays meet the bone layer first)."""
    _, store = canonical
    muscle_of = store.read("muscle_of")
    face_muscle = np.full(len(subject["faces"]), -1, dtype=np.int64)
    for k, m in enumerate(subject["muscles"]):
        face_muscle[m.region_faces] = k
    truth = face_muscle[subject["corner_face"]]
    bound = store.read("marker_face") >= 0
    over, none = bound & (truth >= 0), bound & (truth < 0)
    assert over.sum() >= 40 and none.sum() >= 40, (over.sum(), none.sum())
    agree_over = np.mean(muscle_of[over] == truth[over])
    agree_none = np.mean(muscle_of[none] == -1)
    assert agree_over >= 0.95, agree_over
    assert agree_none >= 0.9, agree_none
    assert store.attrs["n_landmarks_without_muscle"] == int((bound & (muscle_of < 0)).sum())


def test_bind_without_annotation_searches_the_atlas_and_warns(subject, tmp_path):
    """Explicit files, no annotation: the atlas is searched; the markers no seam cuts are found, the bound
    corners match the true ones (median <= 0.5 mm), and the markers not found are counted in a warning that
    points to soma annotate."""
    root = subject["root"]
    out = tmp_path / "detected.canonical.zarr"
    result = run_soma("bind", "--skin", root / "layers/skin_bind.obj", "--muscle", root / "layers/muscle_bind.obj",
                      "--bone", root / "layers/bone_bind.obj", "--skin-weights", root / "layers/skin_weights.json",
                      "--skeleton", root / "layers/skeleton.bvh",
                      "--individual-muscles", root / "layers/individual_muscles", "--uv-mesh", root / "suit/skin_bind_uv.obj",
                      "--suit", root / "suit/suit.json", "-o", out)
    record = manifest(result)
    store = open_store(out, "canonical")
    n_markers = subject["layout"].n_markers
    found = store.read("marker_source") == 1
    assert record["bound_markers"] == int(found.sum()) == store.attrs["n_bound_markers"]
    assert record["missing_markers"] == n_markers - int(found.sum()) >= 1
    # nearly every marker no seam cuts is found (measured: all but one 32-px marker on a mirrored chart, which
    # the tuned detector of soma_cli.anatomy.atlas decodes as another id in its mirrored pass)
    assert found[~subject["straddles"]].mean() >= 0.9, found[~subject["straddles"]].mean()
    assert "warning" in result.stderr and "missing" in result.stderr and "soma annotate" in result.stderr
    assert store.attrs["annotation"] == "detected"
    # --bvh-units auto: the metres of soma synth's skeleton found (its joints lie within the skin), and said
    assert "skeleton.bvh: --bvh-units auto: m" in result.stderr
    # explicit --individual-muscles: every OBJ of the folder, sorted by name
    assert store.attrs["muscle_names"] == sorted(m.name for m in subject["muscles"])

    landmarks = np.repeat(found, 4)
    p_bind = store.read("p_bind").astype(np.float64)
    assert np.isnan(p_bind[~landmarks]).all()
    error_mm = np.linalg.norm(p_bind[landmarks] - subject["true_corners"][landmarks], axis=1) * 1e3
    assert np.median(error_mm) <= 0.5, np.median(error_mm)
    # every bound corner, those of markers a seam cuts included: a read with a corner continued beyond its
    # chart's border by more than 2 mm is refused (its marker stays missing), and the rest stay within 2 mm
    # (1.97 mm measured, a corner of a small marker that no seam cuts)
    assert error_mm.max() <= 2.0, error_mm.max()
    assert found[subject["straddles"]].any()  # some seam-cut markers are still read, their corners continued


def _bind_fails(subject, tmp_path, *args):
    out = tmp_path / "bad.canonical.zarr"
    result = run_soma("bind", subject["root"], "--annotation", subject["annotation"], "-o", out, *args)
    assert not out.exists() and not list(tmp_path.glob(".bad.canonical.zarr*"))
    return result


def test_inverted_prism_in_a_layer_is_refused(subject, tmp_path):
    from soma_cli.formats.mesh import write_obj

    muscle = subject["layers"].muscle.copy()
    vertex = 1234
    muscle[vertex] += 0.05 * subject["layers"].normals[vertex]  # 5 cm outwards: above the skin
    bad = tmp_path / "muscle_inverted.obj"
    write_obj(bad, muscle, subject["faces"])
    result = _bind_fails(subject, tmp_path, "--muscle", bad)
    one_line_error(result, "skin_bind.obj -> ", "muscle_inverted.obj", "inverted")


def test_bad_inputs_are_one_line_errors(subject, tmp_path):
    root = subject["root"]
    one_line_error(run_soma("bind", "--skin", root / "layers/skin_bind.obj"), "missing inputs", "--muscle", "--suit")
    # a skeleton read in the wrong units does not fit the skin
    one_line_error(_bind_fails(subject, tmp_path, "--skeleton", root / "layers/skeleton.bvh", "--bvh-units", "cm"),
                   "skeleton.bvh", "--bvh-units m")
    # skin weights of another mesh
    weights = json.loads((root / "layers/skin_weights.json").read_text())
    weights["n_vertices"] += 1
    other = tmp_path / "weights.json"
    other.write_text(json.dumps(weights))
    one_line_error(_bind_fails(subject, tmp_path, "--skin-weights", other), "weights.json", "vertices")
    # an annotation naming a marker the suit does not have
    annotation = json.loads(subject["annotation"].read_text())
    annotation["markers"][0]["instance"] = 7
    stray = tmp_path / "stray.annotation.json"
    stray.write_text(json.dumps(annotation))
    one_line_error(run_soma("bind", root, "--annotation", stray, "-o", tmp_path / "x.zarr"), "stray.annotation.json",
                   "not on the suit")


@pytest.mark.slow
def test_bind_a_synth_subject(tmp_path):
    """`soma synth --preset tiny | soma bind`: the subject folder soma synth writes binds (its
    manifest line on stdin names it), the landmarks found by searching the atlas match the truth's corners
    (median <= 0.5 mm, max <= 2 mm: corners that would need a long extrapolation beyond a chart border are
    refused, soma_cli.anatomy.atlas.DEFAULT_MAX_EXTRAPOLATION_M), and the per-landmark marker -> muscle map
    agrees with the truth's corner_muscle (the muscle whose top patch holds the corner's face): >= 95% of
    the bound landmarks over a muscle, >= 90% of those over none are -1."""
    folder, synth_manifest = tiny_synth_subject()
    result = run_soma("bind", "-o", tmp_path / "tiny.canonical.zarr", input=synth_manifest + "\n")
    record = manifest(result)
    store = open_store(record["path"], "canonical")
    truth = open_store(folder / "truth/truth.zarr", "truth")
    from soma_cli.anatomy.atlas import surface_points

    true_corners = surface_points(store.read("skin").astype(np.float64), store.read("faces"),
                                  truth.read("corner_face"), truth.read("corner_bary"))
    bound = np.isfinite(store.read("p_bind")).all(axis=1)
    assert bound.mean() >= 0.6
    error_mm = np.linalg.norm(store.read("p_bind")[bound] - true_corners[bound], axis=1) * 1e3
    print(f"\ndetected landmarks {bound.sum()} of {len(bound)}: p_bind error median {np.median(error_mm):.3f} mm, "
          f"max {error_mm.max():.3f} mm")
    assert np.median(error_mm) <= 0.5, np.median(error_mm)
    assert error_mm.max() <= 2.0, error_mm.max()

    assert store.attrs["muscle_names"] == truth.attrs["muscle_names"]
    truth_muscle = truth.read("corner_muscle")
    muscle_of = store.read("muscle_of")
    over = bound & (truth_muscle >= 0)
    none = bound & (truth_muscle < 0)
    agree, agree_none = np.mean(muscle_of[over] == truth_muscle[over]), np.mean(muscle_of[none] == -1)
    print(f"muscle agreement {agree:.1%} of {over.sum()} landmarks over a muscle, {agree_none:.1%} of "
          f"{none.sum()} over none")
    assert over.sum() >= 40 and none.sum() >= 40, (over.sum(), none.sum())
    assert agree >= 0.95, agree
    assert agree_none >= 0.9, agree_none
    # the truth's marker_muscle is the muscle under at least 3 of the marker's 4 corners
    per_marker = truth_muscle.reshape(-1, 4)
    for marker_muscle, row in zip(truth.read("marker_muscle"), per_marker):
        values, counts = np.unique(row[row >= 0], return_counts=True)
        assert marker_muscle == (values[counts.argmax()] if len(values) and counts.max() >= 3 else -1)
