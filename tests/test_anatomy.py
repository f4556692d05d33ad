"""Canonical template core: atlas <-> surface, ArUco annotation and merging, landmark binding, the marker ->
muscle ray cast, individual-muscle binding, layer checks, and the annotation JSON format.

Synthetic truth: an ellipsoid (icosphere, 5,120 faces) with an xatlas atlas and ArUco markers drawn in 3D
tangent space by soma_cli.synthetic.suit (seams, mirrored charts and a duplicated id included); its true
corners are kept as (face, barycentrics), so a detected corner can be checked against the true 3D point.
Muscles, layers and a 47,500-face torus are built here with their answers known analytically.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from soma_cli.anatomy import atlas as A
from soma_cli.anatomy import binding as B
from soma_cli.errors import InputError
from soma_cli.formats import annotation as F

N_MARKERS = 30
SIDE_M = 0.04
RESOLUTION = 2048


# ----------------------------------------------------------------------------------------- fixtures

def _ellipsoid(subdivisions: int = 4, radii=(0.2, 0.32, 0.16)):
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(sphere.vertices) * np.asarray(radii), np.asarray(sphere.faces, dtype=np.int64)


def _sphere(radius: float, centre=(0.0, 0.0, 0.0), subdivisions: int = 3):
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(sphere.vertices) + np.asarray(centre), np.asarray(sphere.faces, dtype=np.int64)


@pytest.fixture(scope="module")
def scene():
    """The marked ellipsoid: mesh, atlas, layout (two ids printed twice), atlas image, true corners."""
    from soma_cli.synthetic import suit as S

    vertices, faces = _ellipsoid()
    atlas = S.make_atlas(vertices, faces, resolution=RESOLUTION)
    layout = S.place_markers(vertices, faces, N_MARKERS, SIDE_M, seed=1)
    _, straddles = S.draw_markers(vertices, faces, atlas, layout)
    # two markers that do not straddle a seam repeat the ids of two others (instance 1), as on a suit
    # with more markers than ids; the detector then reads each of these ids twice
    whole = np.flatnonzero(~straddles)
    duplicates = dict(zip(whole[-2:].tolist(), whole[:2].tolist()))
    ids, instances = layout.ids.copy(), layout.instances.copy()
    for marker, repeated in duplicates.items():
        ids[marker], instances[marker] = ids[repeated], 1
    layout = dataclasses.replace(layout, ids=ids, instances=instances)
    image, straddles = S.draw_markers(vertices, faces, atlas, layout)
    corner_face, corner_bary = S.marker_corners(vertices, faces, layout)
    true_3d = A.surface_points(vertices, faces, corner_face.ravel(), corner_bary.reshape(-1, 3)).reshape(-1, 4, 3)
    return dict(vertices=vertices, faces=faces, atlas=atlas, layout=layout, image=image, straddles=straddles,
                corner_face=corner_face, corner_bary=corner_bary, true_3d=true_3d,
                suit=np.stack([ids, instances], axis=1), centres=layout.centres(vertices, faces),
                duplicates=duplicates)


# ------------------------------------------------------------------------------------------ detection

def test_detected_corners_land_on_their_true_3d_points(scene):
    atlas, layout = scene["atlas"], scene["layout"]
    t0 = time.perf_counter()
    ids, corners = A.detect_atlas_markers(scene["image"])
    seconds = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    rough = scene["centres"] + rng.normal(scale=0.01, size=scene["centres"].shape)   # the suit's rough positions
    detected, report = A.detections_to_markers(ids, corners, atlas.face_uv, atlas.width, atlas.height,
                                               scene["vertices"], scene["faces"], layout.ids, layout.instances,
                                               rough, max_distance=0.1)
    row = A._key_index(detected.ids, detected.instances, scene["suit"])
    assert (row >= 0).all() and len(np.unique(row)) == len(row)
    face, bary = A.atlas_corners_to_surface(detected.corners, atlas.face_uv, atlas.width, atlas.height,
                                            scene["vertices"], scene["faces"])
    found_3d = A.surface_points(scene["vertices"], scene["faces"], face.ravel(), bary.reshape(-1, 3)).reshape(-1, 4, 3)
    error_mm = 1000.0 * np.linalg.norm(found_3d - scene["true_3d"][row], axis=2)
    mirrored = atlas.face_mirrored[scene["corner_face"][row]].all(axis=1)
    print(f"\natlas {atlas.width}x{atlas.height}: {len(ids)} reads in {seconds:.2f} s, {len(detected)} markers kept "
          f"({mirrored.sum()} on mirrored charts, {scene['straddles'][row].sum()} straddling a seam), "
          f"dropped {len(report.mirrored)} mirrored reads, {len(report.off_surface)} off the surface; "
          f"3D corner error max {error_mm.max():.3f} mm, mean {error_mm.mean():.3f} mm")
    assert error_mm.max() < 0.5
    # every marker that does not straddle a seam is found (with its instance: row indexes the suit) ...
    clean = np.flatnonzero(~scene["straddles"])
    assert set(clean) <= set(row)
    # ... markers on mirrored charts only through the mirrored pass, and the duplicated ids by position
    assert mirrored.sum() >= 2
    for marker, repeated in scene["duplicates"].items():
        assert marker in row and repeated in row and scene["suit"][marker, 1] == 1
    assert len(report.mirrored) >= 1   # false reads of mirror images happen, and are rejected


def test_mirrored_charts_need_the_mirrored_pass(scene):
    atlas = scene["atlas"]
    ids, corners = A.detect_atlas_markers(scene["image"], mirrored=False)
    detected, report = A.detections_to_markers(ids, corners, atlas.face_uv, atlas.width, atlas.height,
                                               scene["vertices"], scene["faces"], scene["layout"].ids,
                                               scene["layout"].instances, scene["centres"], max_distance=0.1)
    row = A._key_index(detected.ids, detected.instances, scene["suit"])
    on_mirrored = atlas.face_mirrored[scene["corner_face"]].all(axis=1) & ~scene["straddles"]
    assert on_mirrored.any()
    assert not (set(np.flatnonzero(on_mirrored)) & set(row))


def test_detector_refuses_bad_images():
    with pytest.raises(InputError, match="unknown ArUco dictionary"):
        A.detect_atlas_markers(np.zeros((50, 50), np.uint8), dictionary="DICT_9X9_7")
    with pytest.raises(InputError, match="8-bit"):
        A.detect_atlas_markers(np.zeros((50, 50), np.float32))
    ids, corners = A.detect_atlas_markers(np.full((64, 80, 3), 128, np.uint8))
    assert ids.shape == (0,) and corners.shape == (0, 4, 2)


# -------------------------------------------------------------------------------- atlas <-> surface

def test_atlas_points_round_trip_exactly_inside_triangles(scene):
    atlas = scene["atlas"]
    rng = np.random.default_rng(1)
    face = rng.integers(0, len(scene["faces"]), 4000)
    bary = rng.dirichlet([2.0, 2.0, 2.0], len(face))               # interior points, away from edges
    keep = bary.min(axis=1) > 1e-3
    face, bary = face[keep], bary[keep]
    uv = np.einsum("pk,pkd->pd", bary, atlas.face_uv[face])          # face/bary -> uv -> pixel
    pixels = A.uv_to_pixels(uv, atlas.width, atlas.height)
    found_face, found_bary = A.atlas_points_to_surface(pixels, atlas.face_uv, atlas.width, atlas.height)
    assert atlas.face_mirrored[face].sum() > 100                   # mirrored charts are in the sample
    np.testing.assert_array_equal(found_face, face)
    np.testing.assert_allclose(found_bary, bary, atol=1e-9, rtol=0)
    # pixel <-> uv conversions are inverse
    np.testing.assert_allclose(A.uv_to_pixels(A.pixels_to_uv(pixels, atlas.width, atlas.height),
                                              atlas.width, atlas.height), pixels, atol=1e-9)


def test_points_on_shared_uv_edges_give_the_same_surface_point(scene):
    atlas, vertices, faces = scene["atlas"], scene["vertices"], scene["faces"]
    rng = np.random.default_rng(2)
    face = rng.integers(0, len(faces), 500)
    t = rng.uniform(0.1, 0.9, len(face))
    bary = np.stack([1 - t, t, np.zeros_like(t)], axis=1)          # on the edge v0-v1 of each face
    pixels = np.einsum("pk,pkd->pd", bary, A.uv_to_pixels(atlas.face_uv[face], atlas.width, atlas.height))
    found_face, found_bary = A.atlas_points_to_surface(pixels, atlas.face_uv, atlas.width, atlas.height)
    assert (found_face >= 0).all()
    expected = A.surface_points(vertices, faces, face, bary)
    got = A.surface_points(vertices, faces, found_face, found_bary)
    np.testing.assert_allclose(got, expected, atol=1e-9)


def _brute_force_nearest(pixels, tri):
    """(P, 2), (F, 3, 2) -> distance (P,) to the nearest triangle, by testing every triangle."""
    n_p, n_f = len(pixels), len(tri)
    p = np.repeat(pixels, n_f, axis=0)
    t = np.tile(tri, (n_p, 1, 1))
    bary = A.closest_barycentrics(p, t)
    d = np.linalg.norm(np.einsum("kc,kcd->kd", bary, t) - p, axis=1).reshape(n_p, n_f)
    return d.min(axis=1)


def test_points_in_seams_and_padding_snap_within_reach_only(scene):
    atlas = scene["atlas"]
    tri = A.uv_to_pixels(atlas.face_uv, atlas.width, atlas.height)
    # chart borders: UV edges used by one face only
    edges = np.concatenate([atlas.atlas_faces[:, [0, 1]], atlas.atlas_faces[:, [1, 2]], atlas.atlas_faces[:, [2, 0]]])
    owner = np.tile(np.arange(len(atlas.atlas_faces)), 3)
    key = np.sort(edges, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    border = np.flatnonzero(counts[inverse.ravel()] == 1)
    rng = np.random.default_rng(3)
    pick = rng.choice(border, 150, replace=False)
    a, b = atlas.atlas_uv[edges[pick, 0]], atlas.atlas_uv[edges[pick, 1]]
    mid = A.uv_to_pixels((a + b) / 2, atlas.width, atlas.height)
    centroid = tri[owner[pick]].mean(axis=1)
    outward = (mid - centroid) / np.linalg.norm(mid - centroid, axis=1, keepdims=True)
    pixels = np.concatenate([mid + 1.5 * outward, mid + 12.0 * outward])
    face, bary = A.atlas_points_to_surface(pixels, atlas.face_uv, atlas.width, atlas.height, snap_px=3.0)
    nearest = _brute_force_nearest(pixels, tri)
    assert (nearest[:150] < 3.0).all() and (nearest[150:] > 3.0).sum() > 20
    np.testing.assert_array_equal(face >= 0, nearest <= 3.0)
    hit = face >= 0
    snapped = np.einsum("pk,pkd->pd", bary[hit], tri[face[hit]])
    np.testing.assert_allclose(np.linalg.norm(snapped - pixels[hit], axis=1), nearest[hit], atol=1e-9)
    assert (bary[hit] >= 0).all()
    assert np.isnan(bary[~hit]).all()
    # with extrapolate, the point's own barycentrics in the same triangle (they reproduce the pixel)
    face_x, bary_x = A.atlas_points_to_surface(pixels, atlas.face_uv, atlas.width, atlas.height, extrapolate=True)
    np.testing.assert_array_equal(face_x, face)
    np.testing.assert_allclose(np.einsum("pk,pkd->pd", bary_x[hit], tri[face[hit]]), pixels[hit], atol=1e-9)


def test_hand_made_atlas_with_a_mirrored_island_and_a_seam():
    # a square of two triangles, cut along its diagonal into two UV islands, the second one mirrored
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    corner_uv = np.array([[[0.1, 0.1], [0.4, 0.1], [0.4, 0.4]],        # same orientation as 3D
                          [[0.9, 0.1], [0.6, 0.4], [0.9, 0.4]]])       # mirrored: x flipped
    width, height = 100, 50
    tri = A.uv_to_pixels(corner_uv, width, height)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    signed_area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    assert signed_area[0] * signed_area[1] < 0
    bary = np.array([[0.2, 0.3, 0.5], [0.6, 0.3, 0.1]])
    for face_index in (0, 1):   # the same barycentrics in either island come back exactly
        pixels = np.einsum("pk,kd->pd", bary, tri[face_index])
        face, found = A.atlas_points_to_surface(pixels, corner_uv, width, height)
        np.testing.assert_array_equal(face, [face_index, face_index])
        np.testing.assert_allclose(found, bary, atol=1e-12)
    # the gap between the islands (the seam) is more than 3 px from both: no face
    gap = A.uv_to_pixels(np.array([[0.5, 0.15]]), width, height)
    assert A.atlas_points_to_surface(gap, corner_uv, width, height)[0][0] == -1
    # a point 1 px beyond the first island's diagonal (corner 0 - corner 2) snaps onto it
    middle = np.einsum("k,kd->d", [0.5, 0.0, 0.5], tri[0])
    along = tri[0, 2] - tri[0, 0]
    away = np.array([-along[1], along[0]]) / np.linalg.norm(along)
    away = -away if away @ (tri[0, 1] - tri[0, 0]) > 0 else away
    face_s, bary_s = A.atlas_points_to_surface((middle + away)[None], corner_uv, width, height)
    assert face_s[0] == 0 and bary_s[0, 1] == 0.0
    np.testing.assert_allclose(bary_s[0], [0.5, 0.0, 0.5], atol=1e-12)
    # NaN points stay unresolved
    face_n, bary_n = A.atlas_points_to_surface(np.array([[np.nan, 3.0]]), corner_uv, width, height)
    assert face_n[0] == -1 and np.isnan(bary_n).all()


def test_reads_with_a_long_extrapolation_beyond_a_chart_border_are_refused():
    """A flat 10 cm square, one UV island of 80 x 80 px (1.25 mm per px). A read whose corner lies d px
    beyond the island's right border is continued d x 1.25 mm in the plane (`corner_extrapolation`); the
    atlas search keeps it below DEFAULT_MAX_EXTRAPOLATION_M (2 mm) and refuses it above, counted in the
    report, so that the marker stays missing for a manual annotation."""
    vertices = np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    corner_uv = 0.1 + 8.0 * vertices[faces][..., :2]
    width = height = 100                       # the island spans pixels 9.5 .. 89.5 in x and y
    assert A.DEFAULT_MAX_EXTRAPOLATION_M == 2e-3

    def read(beyond_px):
        # upright on the surface (seen from +z, outside): TL, TR, BR, BL clockwise with y down in the atlas;
        # TR and BR lie beyond_px right of the border x = 89.5
        right = 89.5 + beyond_px
        return np.array([[[right - 20, 30], [right, 30], [right, 50], [right - 20, 50]]], dtype=np.float64)

    for beyond_px, kept in ((0.0, True), (0.5, True), (1.5, True), (1.7, False), (2.5, False)):
        corners = read(beyond_px)
        length = A.corner_extrapolation(corners, corner_uv, width, height, vertices, faces)
        np.testing.assert_allclose(length[0], [0.0, beyond_px * 1.25e-3, beyond_px * 1.25e-3, 0.0], atol=1e-12)
        face, bary = A.atlas_corners_to_surface(corners, corner_uv, width, height, vertices, faces)
        on_border = A.surface_points(vertices, faces, face[0], bary[0])
        np.testing.assert_allclose(on_border[1:3, 0], 0.1, atol=1e-7)   # projected back onto the border
        detected, report = A.detections_to_markers([7], corners, corner_uv, width, height, vertices, faces,
                                                   np.array([7]), np.array([0]))
        assert len(detected) == int(kept), beyond_px
        np.testing.assert_array_equal(report.extrapolated, [] if kept else [0])
        assert len(report.off_surface) == len(report.mirrored) == 0
    # farther than --snap-px (3 px) the read is off the surface, not extrapolated
    _, report = A.detections_to_markers([7], read(3.5), corner_uv, width, height, vertices, faces,
                                        np.array([7]), np.array([0]))
    np.testing.assert_array_equal(report.off_surface, [0])
    assert len(report.extrapolated) == 0
    assert np.isnan(A.corner_extrapolation(read(3.5), corner_uv, width, height, vertices, faces)[0, 1])
    # a larger limit keeps the 2.5 px read
    detected, _ = A.detections_to_markers([7], read(2.5), corner_uv, width, height, vertices, faces,
                                          np.array([7]), np.array([0]), max_extrapolation_m=0.005)
    assert len(detected) == 1


def test_closest_barycentrics_against_dense_sampling():
    rng = np.random.default_rng(4)
    tri = rng.normal(size=(300, 3, 3))
    points = rng.normal(size=(300, 3)) * 2
    bary = A.closest_barycentrics(points, tri)
    assert (bary >= -1e-12).all() and np.allclose(bary.sum(axis=1), 1.0)
    best = np.linalg.norm(np.einsum("kc,kcd->kd", bary, tri) - points, axis=1)
    u, v = np.meshgrid(np.linspace(0, 1, 81), np.linspace(0, 1, 81))
    keep = (u + v) <= 1.0
    grid = np.stack([1 - u[keep] - v[keep], u[keep], v[keep]], axis=1)
    samples = np.einsum("gc,kcd->kgd", grid, tri)
    sampled = np.linalg.norm(samples - points[:, None, :], axis=2).min(axis=1)
    assert (best <= sampled + 1e-12).all()
    # degenerate triangles: all corners equal, or collinear
    flat = np.array([[[0, 0, 0], [0, 0, 0], [0, 0, 0]], [[0, 0, 0], [1, 0, 0], [2, 0, 0]]], dtype=float)
    b = A.closest_barycentrics(np.array([[1.0, 1.0, 0.0], [1.5, 1.0, 0.0]]), flat)
    assert np.isfinite(b).all()
    np.testing.assert_allclose(np.einsum("kc,kcd->kd", b, flat)[1], [1.5, 0, 0], atol=1e-12)


def test_surface_points_and_upright_markers():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    faces = np.array([[0, 1, 2]])
    p = A.surface_points(vertices, faces, np.array([0, -1]), np.array([[0.2, 0.3, 0.5], [1, 0, 0]]))
    np.testing.assert_allclose(p[0], [0.3, 0.5, 0.0])
    assert np.isnan(p[1]).all()
    # seen from +z (outside), a marker whose image is upright: TL, TR, BR, BL clockwise on the screen
    tl, tr, br, bl = [0, 1, 0], [1, 1, 0], [1, 0, 0], [0, 0, 0]
    quad = np.array([[tl, tr, br, bl], [tr, tl, bl, br]], dtype=float)
    np.testing.assert_array_equal(A.upright_markers(quad, np.array([[0, 0, 1.0]] * 2)), [True, False])


# ------------------------------------------------------------------------------------ instances, merge

def test_assign_instances_by_position():
    suit_ids = np.array([5, 5, 7, 9])
    suit_instances = np.array([0, 1, 0, 0])
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    ids = np.array([5, 5, 7, 9, 9, 3])
    centres = np.array([[0.98, 0.02, 0], [0.01, 0, 0], [0, 0.95, 0], [0, 0, 1.02], [1, 1, 1], [0, 0, 0]])
    got = A.assign_instances(ids, centres, suit_ids, suit_instances, positions, max_distance=0.1)
    np.testing.assert_array_equal(got, [1, 0, 0, 0, -1, -1])   # 9 read twice: the far read refused; 3 not on suit
    far = A.assign_instances(np.array([7]), np.array([[5.0, 5, 5]]), suit_ids, suit_instances, positions, 0.1)
    assert far[0] == -1                                        # a wrong decode of an id printed elsewhere
    # without positions: ids printed once are taken, duplicated ids cannot be told apart
    none = A.assign_instances(ids[:4], centres[:4], suit_ids, suit_instances)
    np.testing.assert_array_equal(none, [-1, -1, 0, 0])
    with pytest.raises(InputError, match="same space"):
        A.assign_instances(ids, centres[:, :2], suit_ids, suit_instances, positions)


def _square(x, y, s=10.0):
    return np.array([[x, y], [x + s, y], [x + s, y + s], [x, y + s]], dtype=float)


def test_merge_detected_and_manual_corners():
    suit = np.array([[1, 0], [2, 0], [2, 1], [3, 0], [4, 0]])
    detected = A.AtlasMarkers.make([1, 2, 3, 8], [0, 0, 0, 0], np.stack([_square(0, 0), _square(20, 0),
                                   _square(40, 0), _square(60, 0)]))
    split = np.full((2, 4, 2), np.nan)
    split[0, :2] = _square(100, 100)[:2]          # corners 0, 1 on one UV island ...
    split[1, 2:] = _square(300, 50)[2:]           # ... corners 2, 3 on another
    replace = _square(41, 1)[None]
    manual = A.AtlasMarkers.make([2, 2, 3], [1, 1, 0], np.concatenate([split, replace]), manual=True)
    markers, missing, unused = A.merge_annotations(detected, manual, suit)
    np.testing.assert_array_equal(np.stack([markers.ids, markers.instances], 1), [[1, 0], [2, 0], [2, 1], [3, 0]])
    np.testing.assert_array_equal(markers.manual, [False, False, True, True])
    np.testing.assert_array_equal(markers.corners[2, :2], _square(100, 100)[:2])
    np.testing.assert_array_equal(markers.corners[2, 2:], _square(300, 50)[2:])
    np.testing.assert_array_equal(markers.corners[3], replace[0])     # manual wins
    np.testing.assert_array_equal(missing, [[4, 0]])
    np.testing.assert_array_equal(unused, [2, 3])                     # replaced by hand; id 8 not on the suit
    corners = A.suit_corners(markers, suit)
    assert np.isnan(corners[4]).all() and np.array_equal(corners[0], _square(0, 0))


def test_merge_reports_every_bad_manual_marker_by_id():
    suit = np.array([[1, 0], [2, 0], [12, 0]])
    three = _square(0, 0).copy()
    three[2] = np.nan
    twice = np.stack([_square(5, 5), _square(6, 6)])
    twice[1, 1:] = np.nan                         # corner 0 given in both records
    manual = A.AtlasMarkers.make([12, 2, 2, 40], [0, 0, 0, 1],
                                 np.concatenate([three[None], twice, _square(9, 9)[None]]), manual=True)
    with pytest.raises(InputError) as error:
        A.merge_annotations(A.AtlasMarkers.empty(), manual, suit)
    message = str(error.value)
    assert "3 bad markers" in message
    assert "12/0 has 3 corners and lacks corner 2" in message
    assert "2/0 has 4 corners and gives corner 0 more than once" in message
    assert "40/1 is not on the suit" in message
    # two detections of one (id, instance): neither is trusted, the marker is missing
    double = A.AtlasMarkers.make([1, 1], [0, 0], np.stack([_square(0, 0), _square(50, 50)]))
    markers, missing, unused = A.merge_annotations(double, A.AtlasMarkers.empty(), suit)
    assert len(markers) == 0 and [1, 0] in missing.tolist() and unused.tolist() == [0, 1]


# ------------------------------------------------------------------------------------ landmark binding

def test_bind_landmarks_reproduces_true_corners_and_weights(scene):
    from soma_cli.synthetic.suit import atlas_pixels

    atlas, vertices, faces = scene["atlas"], scene["vertices"], scene["faces"]
    true_px = atlas_pixels(atlas, scene["corner_face"], scene["corner_bary"])    # (M, 4, 2), exact
    corners = true_px.copy()
    corners[3] = np.nan                                                         # not annotated
    rng = np.random.default_rng(5)
    weights = rng.dirichlet(np.ones(6), len(vertices))
    binding = B.bind_landmarks(corners, atlas.face_uv, atlas.width, atlas.height, vertices, faces, weights,
                               suit_markers=scene["suit"])
    bound = np.repeat(np.arange(N_MARKERS) != 3, 4)
    np.testing.assert_allclose(binding.p_bind[bound], scene["true_3d"].reshape(-1, 3)[bound], atol=1e-9)
    assert np.isnan(binding.p_bind[~bound]).all() and (binding.face[~bound] == -1).all()
    corner_weights = weights[faces[scene["corner_face"].ravel()]]
    expected_w = np.einsum("lk,lkj->lj", scene["corner_bary"].reshape(-1, 3), corner_weights)
    np.testing.assert_allclose(binding.weights[bound], expected_w[bound], atol=1e-9)
    np.testing.assert_allclose(binding.weights[bound].sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(binding.normal[bound], axis=1), 1.0)

    mirrored = true_px.copy()
    mirrored[5] = mirrored[5][[1, 0, 3, 2]]
    with pytest.raises(InputError, match=f"markers {scene['suit'][5][0]}/0 have their corners in mirrored order"):
        B.bind_landmarks(mirrored, atlas.face_uv, atlas.width, atlas.height, vertices, faces, weights,
                         suit_markers=scene["suit"])
    partial = true_px.copy()
    partial[7, 2] = np.nan
    with pytest.raises(InputError, match="fewer than 4 corners"):
        B.bind_landmarks(partial, atlas.face_uv, atlas.width, atlas.height, vertices, faces, weights)
    off = true_px.copy()
    off[0, 1] = [-1000.0, -1000.0]
    with pytest.raises(InputError, match="corner 1 at"):
        B.bind_landmarks(off, atlas.face_uv, atlas.width, atlas.height, vertices, faces, weights,
                         suit_markers=scene["suit"])


# --------------------------------------------------------------------------------- marker -> muscle

def test_marker_muscle_map_takes_the_first_muscle_along_the_inward_normal():
    skin_v, skin_f = _sphere(1.0, subdivisions=4)
    centres = np.array([[0.6, 0.0, 0.0], [0.0, 0.5, 0.0]])
    radii = np.array([0.3, 0.25])
    muscles = [_sphere(r, c) for r, c in zip(radii, centres)]
    rng = np.random.default_rng(6)
    face = rng.integers(0, len(skin_f), 3000)
    bary = rng.dirichlet(np.ones(3), len(face))
    points = A.surface_points(skin_v, skin_f, face, bary)
    normals = A.unit_face_normals(skin_v, skin_f)[face]
    muscle_of, n_none = B.marker_muscle_map(points, normals, muscles)

    # analytic answer on the true spheres, away from grazing rays (tessellation changes those)
    direction = -normals
    rel = points[:, None, :] - centres[None]                       # (P, 2, 3)
    along = np.einsum("pkd,pd->pk", rel, direction)
    closest = np.linalg.norm(rel - along[..., None] * direction[:, None, :], axis=2)
    disc = radii[None] ** 2 - closest ** 2
    entry = np.where(disc > 0, -along - np.sqrt(np.maximum(disc, 0)), np.inf)
    entry = np.where(entry > 0, entry, np.inf)
    expected = np.where(np.isfinite(entry).any(axis=1), entry.argmin(axis=1), -1)
    clear = (np.abs(closest - radii[None]) > 0.03).all(axis=1)
    both = np.isfinite(entry).all(axis=1)
    with np.errstate(invalid="ignore"):
        clear &= ~both | (np.abs(entry[:, 0] - entry[:, 1]) > 0.03)
    assert clear.sum() > 2000 and (expected[clear] == 0).sum() > 100 and (expected[clear] == 1).sum() > 100
    np.testing.assert_array_equal(muscle_of[clear], expected[clear])
    assert n_none == int((muscle_of == -1).sum()) and n_none > 500

    # a bone barrier at the centre stops the rays that would cross the body to the far side's muscle
    from_far_side = clear & (points[:, 0] < -0.9)
    assert (muscle_of[from_far_side] == 0).all() and from_far_side.sum() > 10
    blocked, _ = B.marker_muscle_map(points, normals, muscles, barrier=_sphere(0.2))
    assert (blocked[from_far_side] == -1).all()
    near = clear & (points[:, 0] > 0.95)
    assert (blocked[near] == 0).all() and near.sum() > 10
    limited, _ = B.marker_muscle_map(points, normals, muscles, max_distance=0.5)
    assert (limited[from_far_side] == -1).all() and (limited[near] == 0).all()
    # unbound landmarks (NaN) are skipped
    nan_rows = np.full((2, 3), np.nan)
    out, none = B.marker_muscle_map(nan_rows, nan_rows, muscles)
    assert out.tolist() == [-1, -1] and none == 0


# ---------------------------------------------------------------------------------- muscle binding

def _torus(n_around: int = 190, n_tube: int = 125, big: float = 0.5, small: float = 0.2):
    """A closed torus grid: n_around * n_tube vertices, twice as many faces (190 x 125: 47,500)."""
    u = np.arange(n_around) / n_around * 2 * np.pi
    v = np.arange(n_tube) / n_tube * 2 * np.pi
    U, V = np.meshgrid(u, v, indexing="ij")
    points = np.stack([(big + small * np.cos(V)) * np.cos(U), (big + small * np.cos(V)) * np.sin(U),
                       small * np.sin(V)], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_around), np.arange(n_tube), indexing="ij")
    a, b = i * n_tube + j, ((i + 1) % n_around) * n_tube + j
    c, d = ((i + 1) % n_around) * n_tube + (j + 1) % n_tube, i * n_tube + (j + 1) % n_tube
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return points, faces


def test_bind_muscle_vertices_exact_on_the_layer_and_closest_off_it():
    layer_v, layer_f = _torus(40, 24)
    rng = np.random.default_rng(7)
    face = rng.integers(0, len(layer_f), 2000)
    bary = rng.dirichlet(np.ones(3), len(face))
    on_layer = A.surface_points(layer_v, layer_f, face, bary)
    got_face, got_bary, offset = B.bind_muscle_vertices(layer_v, layer_f, on_layer)
    assert np.abs(offset).max() < 1e-12
    np.testing.assert_allclose(A.surface_points(layer_v, layer_f, got_face, got_bary), on_layer, atol=1e-12)
    assert (got_face == face).mean() > 0.99                          # the rest lie on a shared edge
    # off the layer: the closest triangle of all (brute force), and u = u_proj + offset
    off = on_layer[:300] + rng.normal(scale=0.03, size=(300, 3))
    got_face, got_bary, offset = B.bind_muscle_vertices(layer_v, layer_f, off)
    tri = layer_v[layer_f]
    p = np.repeat(off, len(tri), axis=0)
    t = np.tile(tri, (len(off), 1, 1))
    d = np.linalg.norm(np.einsum("kc,kcd->kd", A.closest_barycentrics(p, t), t) - p, axis=1).reshape(len(off), -1)
    np.testing.assert_allclose(np.linalg.norm(offset, axis=1), d.min(axis=1), atol=1e-6)
    np.testing.assert_allclose(A.surface_points(layer_v, layer_f, got_face, got_bary) + offset, off, atol=1e-12)


def test_bind_muscle_vertices_full_size_speed():
    """The paper's sizes: 320,256 individual-muscle vertices onto a 47,500-face muscle layer."""
    layer_v, layer_f = _torus()
    assert layer_f.shape == (47_500, 3)
    rng = np.random.default_rng(8)
    face = rng.integers(0, len(layer_f), 320_256)
    bary = rng.dirichlet(np.ones(3), len(face))
    normals = A.unit_face_normals(layer_v, layer_f)[face]
    depth = rng.uniform(-0.03, 0.03, len(face))
    points = A.surface_points(layer_v, layer_f, face, bary) + depth[:, None] * normals
    from soma_cli.runtime.imports import import_open3d

    import_open3d()
    t0 = time.perf_counter()
    got_face, got_bary, offset = B.bind_muscle_vertices(layer_v, layer_f, points)
    seconds = time.perf_counter() - t0
    print(f"\nbind_muscle_vertices: {len(points):,} vertices onto {len(layer_f):,} faces in {seconds:.2f} s")
    # within a tube of radius 0.2 m, a point 3 cm off the surface along the normal projects back
    # onto its own foot point, give or take the tessellation (flat triangles of ~7 mm)
    assert np.abs(np.linalg.norm(offset, axis=1) - np.abs(depth)).max() < 2e-3
    assert seconds < 60.0


def test_transfer_muscle_displacement_reproduces_affine_fields():
    layer_v, layer_f = _torus(30, 20)
    rng = np.random.default_rng(9)
    muscle_vertices = A.surface_points(layer_v, layer_f, rng.integers(0, len(layer_f), 500),
                                       rng.dirichlet(np.ones(3), 500)) * 0.97
    face, bary, offset = B.bind_muscle_vertices(layer_v, layer_f, muscle_vertices)
    projected = muscle_vertices - offset
    T = 4
    M = rng.normal(size=(T, 3, 3)) * 0.01
    b = rng.normal(size=(T, 1, 3)) * 0.01
    d_musc = np.einsum("tij,nj->tni", M, layer_v) + b          # an affine displacement field per frame
    moved = B.transfer_muscle_displacement(face, bary, d_musc, layer_f)
    assert moved.shape == (T, 500, 3)
    np.testing.assert_allclose(moved, np.einsum("tij,nj->tni", M, projected) + b, atol=1e-12)
    single = B.transfer_muscle_displacement(face, bary, d_musc[0], layer_f)
    np.testing.assert_allclose(single, moved[0], atol=1e-15)
    torch = pytest.importorskip("torch")
    moved_t = B.transfer_muscle_displacement(face, bary, torch.as_tensor(d_musc), layer_f)
    np.testing.assert_allclose(moved_t.numpy(), moved, atol=1e-12)


# -------------------------------------------------------------------------------------- layer checks

def test_check_layers_catches_inverted_prisms_and_mismatched_counts():
    skin, faces = _sphere(1.0, subdivisions=2)
    muscle, bone = skin * 0.9, skin * 0.7
    v_sm, v_mb = B.check_layers(skin, muscle, bone, faces)
    # a sphere of radius r tessellated: the prism volumes sum to the difference of the polyhedron volumes
    import trimesh

    volume = lambda v: trimesh.Trimesh(v, faces, process=False).volume  # noqa: E731
    assert v_sm.sum() == pytest.approx(volume(skin) - volume(muscle), rel=1e-9)
    assert v_mb.sum() == pytest.approx(volume(muscle) - volume(bone), rel=1e-9)
    assert (v_sm > 0).all() and (v_mb > 0).all()

    broken = muscle.copy()
    vertex = faces[17, 0]
    broken[vertex] = skin[vertex] * 1.3                        # pushed far outside the skin
    with pytest.raises(InputError, match=r"skin -> muscle: \d+ of 320 prisms are inverted or flat") as error:
        B.check_layers(skin, broken, bone, faces)
    first = int(str(error.value).split("first at faces ")[1].split(",")[0].split(";")[0])
    assert vertex in faces[first]
    with pytest.raises(InputError, match="muscle.obj -> bone.obj"):
        B.check_layers(skin, muscle, muscle * 1.02, faces, names=("skin.obj", "muscle.obj", "bone.obj"))
    with pytest.raises(InputError, match="bone has 10 vertices"):
        B.check_layers(skin, muscle, bone[:10], faces)
    with pytest.raises(InputError, match="face indices"):
        B.check_layers(skin, muscle, bone, faces + 1)
    nan = bone.copy()
    nan[0, 0] = np.nan
    with pytest.raises(InputError, match="finite"):
        B.check_layers(skin, muscle, nan, faces)


# ---------------------------------------------------------------------------------- annotation JSON

def _annotation():
    markers = A.AtlasMarkers.make([12, 12, 513], [0, 1, 0],
                                  np.stack([_square(101.25, 50.3), _square(2301.0, 77.5), _square(0.1 / 3, 7)]),
                                  manual=[False, True, False])
    return F.Annotation.make(markers, "skin_atlas.png", 4096, 3890, missing=[[7, 0]])


def test_annotation_round_trip_is_bit_exact(tmp_path):
    path = tmp_path / "subject.annotation.json"
    original = _annotation()
    F.save_annotation(path, original)
    loaded = F.load_annotation(path)
    order = np.lexsort((original.markers.instances, original.markers.ids))
    np.testing.assert_array_equal(loaded.markers.ids, original.markers.ids[order])
    np.testing.assert_array_equal(loaded.markers.instances, original.markers.instances[order])
    assert loaded.markers.corners.tobytes() == original.markers.corners[order].tobytes()
    np.testing.assert_array_equal(loaded.markers.manual, original.markers.manual[order])
    assert (loaded.atlas_path, loaded.width, loaded.height, loaded.dictionary) == ("skin_atlas.png", 4096, 3890,
                                                                                   "DICT_4X4_1000")
    np.testing.assert_array_equal(loaded.missing, [[7, 0]])
    assert json.loads(path.read_text())["format"] == "soma-annotation"
    assert F.FORMAT_DOC[0] == "Annotation JSON" and "markers[].corners" in F.FORMAT_DOC[1]


@pytest.mark.parametrize("change, message", [
    (lambda d: d["markers"][0]["corners"].pop(), "marker 12/0: has 3 corners; each marker needs exactly 4"),
    (lambda d: d["markers"][0]["corners"].__setitem__(2, None), "marker 12/0: has 3 corners"),
    (lambda d: d["markers"].append(dict(d["markers"][0])), "marker 12/0: given twice"),
    (lambda d: d["markers"][1].__setitem__("id", 1000), r"markers\[1\]: \"id\" \(a DICT_4X4_1000 id\) must be"),
    (lambda d: d["markers"][1].__setitem__("instance", True), r"\"instance\" must be an integer"),
    (lambda d: d["markers"][0].__setitem__("source", "guess"), "\"source\" must be"),
    (lambda d: d["markers"][0]["corners"].__setitem__(1, [5000.0, 3.0]), "corner 1 at \\(5000, 3\\) lies outside"),
    (lambda d: d.__setitem__("version", 2), "version 2 is newer"),
    (lambda d: d.__setitem__("format", "soma-cameras"), "format is \"soma-cameras\""),
    (lambda d: d.pop("atlas"), "\"atlas\" is missing"),
    (lambda d: d.__setitem__("dictionary", "DICT_3X3"), "\"dictionary\" must be"),
    (lambda d: d["missing"].append({"id": 12, "instance": 0}), "listed both in markers and in missing"),
])
def test_annotation_errors_name_the_file_and_marker(tmp_path, change, message):
    document = F.annotation_to_json_dict(_annotation())
    change(document)
    path = tmp_path / "a.json"
    path.write_text(json.dumps(document))
    with pytest.raises(InputError, match=message) as error:
        F.load_annotation(path)
    assert str(error.value).startswith(f"{path}")
    assert "\n" not in str(error.value)


def test_annotation_refuses_nan_and_bad_json(tmp_path):
    path = tmp_path / "a.json"
    document = F.annotation_to_json_dict(_annotation())
    text = json.dumps(document).replace("101.25", "NaN", 1)
    path.write_text(text)
    with pytest.raises(InputError, match="finite"):
        F.load_annotation(path)
    path.write_text('{"format": "soma-annotation",\n "version": 1,,}')
    with pytest.raises(InputError, match=r"a.json:2: not valid JSON"):
        F.load_annotation(path)
    with pytest.raises(InputError, match="no such file"):
        F.load_annotation(tmp_path / "none.json")


def test_partial_manual_corners_load_and_merge(tmp_path):
    path = tmp_path / "manual.json"
    path.write_text(json.dumps({"format": "soma-annotation", "version": 1, "dictionary": "DICT_4X4_1000",
                                "atlas": {"path": "atlas.png", "width": 64, "height": 64}, "markers": [
        {"id": 4, "instance": 0, "corners": [[1, 2], [3, 2], None, None]},
        {"id": 4, "instance": 0, "corners": [None, None, [30, 40], [10, 40]]},
        {"id": 6, "instance": 1, "corners": [[1, 1], [2, 1], [2, 2], [1, 2]], "source": "manual"}]}))
    manual = F.load_annotation(path, partial=True).markers
    assert manual.manual.all() and len(manual) == 3
    markers, missing, _ = A.merge_annotations(A.AtlasMarkers.empty(), manual, [[4, 0], [6, 1], [9, 0]])
    np.testing.assert_array_equal(markers.corners[0], [[1, 2], [3, 2], [30, 40], [10, 40]])
    np.testing.assert_array_equal(missing, [[9, 0]])
    with pytest.raises(InputError, match="marker 4/0: has 2 corners"):
        F.load_annotation(path)        # the strict reader wants four corners in one record
    path.write_text(json.dumps({"format": "soma-annotation", "version": 1, "markers": [
        {"id": 4, "instance": 0, "corners": [None, None, None, None]}]}))
    with pytest.raises(InputError, match="gives no corner"):
        F.load_annotation(path, partial=True)


_json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-3, 5000), st.floats(-10, 5000),
                       st.text(max_size=5), st.sampled_from(["soma-annotation", "DICT_4X4_1000", "manual", "detected"]))
_json_value = st.recursive(_json_leaf, lambda children: st.one_of(
    st.lists(children, max_size=5), st.dictionaries(st.sampled_from(
        ["id", "instance", "corners", "source", "path", "width", "height", "x"]), children, max_size=4)),
    max_leaves=12)


def _similar(value):
    """Values of the same kind as `value`, often valid: the fuzzer then reaches the deeper checks."""
    if isinstance(value, bool) or value is None:
        return _json_leaf
    if isinstance(value, int):
        return st.integers(-2, 5000)
    if isinstance(value, float):
        return st.one_of(st.floats(-5, 5000), st.sampled_from([math.nan, math.inf, -math.inf]))
    if isinstance(value, str):
        return st.sampled_from(["detected", "manual", "DICT_4X4_50", "DICT_4X4_1000", "", "atlas.png"])
    if isinstance(value, list):
        return st.lists(st.one_of(st.none(), st.lists(st.floats(-1, 100), min_size=2, max_size=2)),
                        min_size=3, max_size=5)
    return _json_value


def _paths(value, prefix=()):
    yield prefix
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _paths(item, prefix + (key,))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from _paths(item, prefix + (index,))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data(), partial=st.booleans())
def test_annotation_fuzz_loads_or_raises_input_error(tmp_path, data, partial):
    document = F.annotation_to_json_dict(_annotation())
    for _ in range(data.draw(st.integers(0, 3))):
        paths = list(_paths(document))[::-1]         # leaves first: hypothesis favours early choices
        where = data.draw(st.sampled_from(paths))
        original = document
        for step in where:
            original = original[step]
        replacement = data.draw(_similar(original) if data.draw(st.booleans()) else _json_value)
        if not where:
            document = replacement
            break
        parent = document
        for step in where[:-1]:
            parent = parent[step]
        if data.draw(st.booleans()) and isinstance(parent, dict):
            parent.pop(where[-1])
        else:
            parent[where[-1]] = replacement
    path = tmp_path / "fuzz.json"
    path.write_text(json.dumps(document))
    try:
        loaded = F.load_annotation(path, partial=partial)
    except InputError as error:
        assert str(error).startswith(str(path)) and "\n" not in str(error)
        return
    markers = loaded.markers
    assert markers.corners.shape == (len(markers), 4, 2)
    if not partial:
        assert np.isfinite(markers.corners).all()
        F.save_annotation(tmp_path / "again.json", loaded)
