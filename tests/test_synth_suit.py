"""The synthetic marker suit: atlas, placement, drawing in 3D, true corners, and the suit JSON format.

The suit is built once per module on a ~3,000-vertex human body (the bundled MakeHuman body via
soma_cli.synthetic.body when present, else a decimated copy of ../shared/data/makehuman-hm08), a 2048
atlas and 150 markers. Readability is proven with OpenCV's own ArUco detector, twice:
- on the atlas image itself (what the paper's annotation step does): markers that do not straddle a
  seam and do not lie on a mirrored chart must be found with their id, their corners within ~1 px of
  the true corners mapped through the face UVs;
- on orthographic views of each marker seen from outside the body (rays along -normal, texture
  looked up through the UVs): every marker must read correctly on the surface, mirrored charts and
  seams included, because it was drawn in 3D.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pytest

from soma_cli.errors import InputError
from soma_cli.formats.suit import FORMAT_DOC, load_suit, marker_index, markers_by_id, save_suit
from soma_cli.synthetic import suit as S

SHARED_OBJ = Path(__file__).resolve().parents[2] / "shared/data/makehuman-hm08/makehuman/base.obj"
N_MARKERS = 150
SIDE_M = 0.03
RESOLUTION = 2048


def _body(n_vertices: int):
    """(vertices (N, 3) metres Y-up, faces (F, 3)) of a decimated human body."""
    try:
        from soma_cli.synthetic.body import load_body
    except ImportError:
        load_body = None
    if load_body is not None:
        body = load_body(n_vertices)
        vertices, faces = (body[0], body[1]) if isinstance(body, tuple) else (body.vertices, body.faces)
        return np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    if not SHARED_OBJ.exists():
        pytest.skip("no body mesh: soma_cli.synthetic.body is missing and ../shared/data is not here")
    vertices, faces, group = [], [], None
    for line in SHARED_OBJ.read_text().splitlines():
        if line.startswith("v "):
            vertices.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("g "):
            group = line.split()[1]
        elif line.startswith("f ") and group == "body":
            corners = [int(token.split("/")[0]) - 1 for token in line.split()[1:]]
            faces += [[corners[0], corners[i], corners[i + 1]] for i in range(1, len(corners) - 1)]
    vertices = np.asarray(vertices[:13380]) * 0.1          # the `body` group, decimetres -> metres
    from soma_cli.runtime.imports import import_open3d

    o3d = import_open3d()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(np.asarray(faces)))
    mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=2 * n_vertices - 4)
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles).astype(np.int64)


def _allowed(vertices: np.ndarray) -> np.ndarray:
    """No markers on the head and neck (top 0.25 m), feet (bottom 0.08 m) or hands (the outermost
    15% of the arm span, in A- or T-pose)."""
    y, x = vertices[:, 1], vertices[:, 0] - np.median(vertices[:, 0])
    return (y < y.max() - 0.25) & (y > y.min() + 0.08) & (np.abs(x) < 0.85 * np.abs(x).max())


def _detector():
    import cv2

    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    # the default (3% of the image's larger side) drops ~20 px markers turned 45 deg in a 2k atlas
    params.minMarkerPerimeterRate = 0.01
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000), params)


def _detect(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    corners, ids, _ = _detector().detectMarkers(image)
    if ids is None:
        return np.zeros((0, 4, 2)), np.zeros(0, dtype=np.int64)
    return np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2), ids.ravel().astype(np.int64)


def _match(true_px: np.ndarray, true_ids: np.ndarray, corners: np.ndarray, ids: np.ndarray, tol: float = 3.0):
    """Detections -> markers: a detection belongs to marker m when it has m's id and all 4 corners, in
    order, lie within `tol` px of m's true corners. -> found (M,) bool, error (M, 4) px (NaN if not found)."""
    found = np.zeros(len(true_ids), dtype=bool)
    error = np.full((len(true_ids), 4), np.nan)
    for quad, marker_id in zip(corners, ids):
        for m in np.flatnonzero(true_ids == marker_id):
            distance = np.linalg.norm(true_px[m] - quad, axis=1)
            if distance.max() <= tol:
                found[m] = True
                error[m] = distance
    return found, error


@pytest.fixture(scope="module")
def suit():
    timings = {}
    start = time.perf_counter()
    vertices, faces = _body(3000)
    timings["body"] = time.perf_counter() - start
    start = time.perf_counter()
    atlas = S.make_atlas(vertices, faces, resolution=RESOLUTION, padding=8)
    timings["atlas"] = time.perf_counter() - start
    start = time.perf_counter()
    raster = S.rasterize_atlas(atlas)
    timings["raster"] = time.perf_counter() - start
    allowed = _allowed(vertices)
    start = time.perf_counter()
    layout = S.place_markers(vertices, faces, N_MARKERS, SIDE_M, allowed=allowed, seed=1)
    timings["place"] = time.perf_counter() - start
    start = time.perf_counter()
    image, straddles = S.draw_markers(vertices, faces, atlas, layout, raster, background=128)
    timings["draw"] = time.perf_counter() - start
    corner_face, corner_bary = S.marker_corners(vertices, faces, layout)
    print(f"\nsuit: {len(vertices)} vertices, atlas {atlas.width}x{atlas.height}, {atlas.n_charts} charts "
          f"({int(atlas.chart_mirrored.sum())} mirrored), timings " +
          ", ".join(f"{k} {v:.2f} s" for k, v in timings.items()))
    return dict(vertices=vertices, faces=faces, atlas=atlas, raster=raster, allowed=allowed, layout=layout,
                image=image, straddles=straddles, corner_face=corner_face, corner_bary=corner_bary)


# ------------------------------------------------------------------------------------------- atlas

def test_atlas_records_per_face(suit):
    atlas, faces = suit["atlas"], suit["faces"]
    assert max(atlas.width, atlas.height) <= RESOLUTION
    assert atlas.face_uv.shape == (len(faces), 3, 2)
    assert np.all((atlas.face_uv >= 0) & (atlas.face_uv <= 1))
    # seams split vertices; the map back to the mesh reproduces the input faces
    assert len(atlas.atlas_uv) > len(suit["vertices"])
    assert np.array_equal(atlas.atlas_to_vertex[atlas.atlas_faces], faces)
    np.testing.assert_array_equal(atlas.atlas_uv[atlas.atlas_faces], atlas.face_uv)
    # every face of a chart has its chart's orientation (a flipped face inside a chart would be a fold)
    uv = atlas.face_uv
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    signed = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    nondegenerate = np.abs(signed) * atlas.width * atlas.height > 1e-3
    assert np.array_equal((signed < 0)[nondegenerate], atlas.face_mirrored[nondegenerate])
    # charts do not share atlas vertices
    chart_of_vertex = np.full(len(atlas.atlas_uv), -1)
    chart_of_vertex[atlas.atlas_faces.ravel()] = np.repeat(atlas.chart, 3)
    assert np.array_equal(chart_of_vertex[atlas.atlas_faces], np.repeat(atlas.chart[:, None], 3, axis=1))
    print(f"charts {atlas.n_charts}, mirrored {int(atlas.chart_mirrored.sum())}, "
          f"mirrored area {_area_fraction(suit, atlas.face_mirrored):.1%}")


def _area_fraction(suit, face_mask):
    _, area = S.face_normals(suit["vertices"], suit["faces"])
    return area[face_mask].sum() / area.sum()


def _cross2(u, v):
    return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]


def test_raster_owns_texels_by_their_face(suit):
    atlas, raster = suit["atlas"], suit["raster"]
    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(raster.face >= 0)
    pick = rng.choice(len(rows), 20000, replace=False)
    rows, cols = rows[pick], cols[pick]
    face = raster.face[rows, cols]
    tri = atlas.face_pixels()[face]
    # distance (texels) of the texel centre from its owner's pixel triangle: 0 inside, else to the nearest edge
    centre = np.stack([cols, rows], axis=1).astype(np.float64)
    edge_distance = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        start, edge = tri[:, i], tri[:, j] - tri[:, i]
        t = np.clip(np.einsum("pd,pd->p", centre - start, edge) / np.einsum("pd,pd->p", edge, edge), 0, 1)
        edge_distance.append(np.linalg.norm(centre - start - t[:, None] * edge, axis=1))
    crosses = [_cross2(tri[:, j] - tri[:, i], centre - tri[:, i]) for i, j in ((0, 1), (1, 2), (2, 0))]
    within = (np.stack(crosses) >= 0).all(0) | (np.stack(crosses) <= 0).all(0)
    outside_by = np.where(within, 0.0, np.min(edge_distance, axis=0))
    inside = raster.inside[rows, cols]
    assert np.percentile(outside_by[inside], 99) < 1.0 and outside_by[inside].max() < 1.5
    assert outside_by[~inside].max() < 3 * np.sqrt(2) + 1.5   # gutter: 3 dilation steps of up to sqrt(2)
    print(f"raster: texel centres outside their face by 99% {np.percentile(outside_by[inside], 99):.2f}, "
          f"max {outside_by[inside].max():.2f} texels; gutter max {outside_by[~inside].max():.2f}")


# --------------------------------------------------------------------------------------- placement

def test_layout_spacing_ids_and_frames(suit):
    layout, vertices, faces = suit["layout"], suit["vertices"], suit["faces"]
    assert layout.n_markers == N_MARKERS
    np.testing.assert_array_equal(layout.ids, np.arange(N_MARKERS))
    np.testing.assert_array_equal(layout.instances, 0)
    centres = layout.centres(vertices, faces)
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=2) + np.eye(N_MARKERS)
    printed_diagonal = 2 * layout.printed_half_side * np.sqrt(2)
    assert gaps.min() >= printed_diagonal                  # printed squares cannot overlap
    assert suit["allowed"][faces[layout.face]].all()
    # right-handed orthonormal frames whose normal faces the surface's outside
    R, D, N = layout.axis_right, layout.axis_down, layout.normal
    for u, v in ((R, D), (R, N), (D, N)):
        np.testing.assert_allclose(np.einsum("md,md->m", u, v), 0, atol=1e-12)
    np.testing.assert_allclose(np.cross(R, D), -N, atol=1e-12)
    normals, _ = S.face_normals(vertices, faces)
    assert (np.einsum("md,md->m", normals[layout.face], N) > np.cos(np.radians(35))).all()
    print(f"min centre distance {gaps.min() * 1000:.1f} mm (printed diagonal {printed_diagonal * 1000:.1f} mm)")


def test_more_markers_than_ids_repeat_ids_far_apart(suit):
    vertices, faces = suit["vertices"], suit["faces"]
    layout = S.place_markers(vertices, faces, 1200, 0.01, allowed=suit["allowed"], seed=3, orientation="aligned")
    k = np.arange(1200)
    np.testing.assert_array_equal(layout.ids, k % 1000)
    np.testing.assert_array_equal(layout.instances, k // 1000)
    centres = layout.centres(vertices, faces)
    duplicate_distance = np.linalg.norm(centres[1000:] - centres[:200], axis=1)
    # a random choice of which 200 ids repeat would put some duplicates close; the assignment does not
    rng = np.random.default_rng(0)
    random_distance = np.linalg.norm(centres[1000:] - centres[rng.permutation(1000)[:200]], axis=1)
    print(f"duplicate distance min {duplicate_distance.min():.2f} m median {np.median(duplicate_distance):.2f} m; "
          f"random pairing min {random_distance.min():.2f} m")
    assert duplicate_distance.min() > 0.5
    assert duplicate_distance.min() > 2 * random_distance.min()
    # aligned: the marker image's up is the body's up wherever the surface is not horizontal
    image_up = -layout.axis_down
    steep = np.abs(layout.normal[:, 1]) < 0.9
    assert (image_up[steep, 1] > 0).all()


def test_bad_placement_requests_are_input_errors(suit):
    vertices, faces = suit["vertices"], suit["faces"]
    with pytest.raises(InputError, match="do not fit"):
        S.place_markers(vertices, faces, 400, 0.05, allowed=suit["allowed"])
    with pytest.raises(InputError, match="orientation"):
        S.place_markers(vertices, faces, 10, 0.03, orientation="diagonal")
    with pytest.raises(InputError, match="allowed mask"):
        S.place_markers(vertices, faces, 10, 0.03, allowed=np.ones(5, bool))


# ---------------------------------------------------------------------------------------- corners

def test_true_corners_are_the_planar_corners_seen_along_the_normal(suit):
    layout, vertices, faces = suit["layout"], suit["vertices"], suit["faces"]
    face, bary = suit["corner_face"], suit["corner_bary"]
    assert face.shape == (N_MARKERS, 4) and bary.shape == (N_MARKERS, 4, 3)
    np.testing.assert_allclose(bary.sum(-1), 1.0)
    assert (bary >= 0).all()
    points = np.einsum("mck,mckd->mcd", bary, vertices[faces[face]])
    rel = points - layout.centres(vertices, faces)[:, None]
    a = np.einsum("mcd,md->mc", rel, layout.axis_right)
    b = np.einsum("mcd,md->mc", rel, layout.axis_down)
    expected = S.CORNER_PLANE * layout.side_m
    np.testing.assert_allclose(a, np.broadcast_to(expected[:, 0], a.shape), atol=1e-9)
    np.testing.assert_allclose(b, np.broadcast_to(expected[:, 1], b.shape), atol=1e-9)
    # the corners lie on the marker's own sheet of skin: normals within 35 deg of the plane's over the
    # footprint keep them within tan(35 deg) x (half diagonal) of the plane
    h = np.einsum("mcd,md->mc", rel, layout.normal)
    assert np.abs(h).max() < np.tan(np.radians(35)) * layout.side_m / np.sqrt(2)
    print(f"corner height off the marker plane: median {np.median(np.abs(h)) * 1000:.2f} mm, "
          f"max {np.abs(h).max() * 1000:.2f} mm")


# ------------------------------------------------------------------------------ reading the atlas

def test_markers_read_on_the_atlas_image(suit):
    atlas, layout, image, straddles = suit["atlas"], suit["layout"], suit["image"], suit["straddles"]
    assert image.shape == (atlas.height, atlas.width) and image.dtype == np.uint8
    # fabric is mid-grey where no marker is
    assert np.median(image[suit["raster"].face < 0]) == 128
    true_px = S.atlas_pixels(atlas, suit["corner_face"], suit["corner_bary"])
    start = time.perf_counter()
    corners, ids = _detect(image)
    detect_s = time.perf_counter() - start
    found, error = _match(true_px, layout.ids, corners, ids)
    mirrored = atlas.chart_mirrored[atlas.chart[layout.face]]
    plain = ~straddles & ~mirrored
    err = error[found & plain].ravel()
    print(f"atlas detection ({detect_s:.2f} s): {len(ids)} quads; straddling {straddles.mean():.0%} "
          f"({straddles.sum()}/{N_MARKERS}); on mirrored charts {mirrored.sum()} "
          f"({(mirrored & ~straddles).sum()} not straddling, of which read in the atlas: "
          f"{(found & mirrored & ~straddles).sum()}); plain markers read {found[plain].sum()}/{plain.sum()}; "
          f"straddling markers read with all 4 corners {found[straddles].sum()}; corner error "
          f"median {np.median(err):.2f} px, 95% {np.percentile(err, 95):.2f} px, max {err.max():.2f} px")
    assert plain.sum() >= N_MARKERS // 3
    assert found[plain].mean() >= 0.98
    # OpenCV's subpixel corners sit ~0.27 px inside a perfectly drawn square's corner at this size, and UV
    # distortion bends marker edges at face boundaries
    assert np.median(err) < 0.6 and np.percentile(err, 95) < 1.25 and err.max() < 2.0
    # a marker drawn the right way round on a mirrored chart reads mirrored in the atlas: never as itself
    assert not found[mirrored].any()


def _mirror_atlas(atlas: S.Atlas) -> S.Atlas:
    """The same atlas flipped left-right: every chart becomes mirrored."""
    flip = np.array([-1.0, 1.0])
    return dataclasses.replace(atlas, face_uv=atlas.face_uv * flip + [1.0, 0.0],
                               atlas_uv=atlas.atlas_uv * flip + [1.0, 0.0], chart_mirrored=~atlas.chart_mirrored)


def test_mirrored_charts_get_markers_that_read_on_the_surface(suit):
    """Draw the suit into the left-right flipped atlas: the charts that were mirrored no longer are,
    all others now are, so most markers now lie on mirrored charts. In the atlas image those read
    mirrored (never as themselves); flipping the image back they read with their ids and corners;
    and seen on the surface every marker reads correctly."""
    vertices, faces, layout = suit["vertices"], suit["faces"], suit["layout"]
    mirrored_atlas = _mirror_atlas(suit["atlas"])
    image, straddles = S.draw_markers(vertices, faces, mirrored_atlas, layout)
    # the same markers straddle seams (up to texels on chart borders that the raster breaks the other way)
    assert (straddles == suit["straddles"]).mean() >= 0.95
    mirrored = mirrored_atlas.chart_mirrored[mirrored_atlas.chart[layout.face]]
    true_px = S.atlas_pixels(mirrored_atlas, suit["corner_face"], suit["corner_bary"])
    corners, ids = _detect(image)
    found, _ = _match(true_px, layout.ids, corners, ids)
    assert not found[mirrored].any()
    assert found[~mirrored & ~straddles].mean() >= 0.98
    flipped_px = true_px.copy()
    flipped_px[..., 0] = mirrored_atlas.width - 1 - flipped_px[..., 0]
    # flipped back, a marker looks as it does on the surface: the detector names the same physical corners
    corners, ids = _detect(np.ascontiguousarray(image[:, ::-1]))
    found_flipped, error = _match(flipped_px, layout.ids, corners, ids)
    target = mirrored & ~straddles
    views_read = _read_on_surface(vertices, faces, mirrored_atlas, image, layout)
    print(f"flipped atlas: {mirrored.sum()} markers on mirrored charts ({target.sum()} not straddling): read as "
          f"drawn {found[mirrored].sum()}, read after flipping the image {found_flipped[target].sum()}/{target.sum()} "
          f"(max corner error {np.nanmax(error[target]):.2f} px); read on the surface {views_read.sum()}/{N_MARKERS}")
    assert target.sum() >= N_MARKERS // 3
    assert found_flipped[target].mean() >= 0.98
    assert views_read.mean() >= 0.98


# ---------------------------------------------------------------------------- reading the surface

VIEW_PX = 64
DEBUG_VIEWS = None  # a path: write the view mosaic there and list the markers not read


def _read_on_surface(vertices, faces, atlas, image, layout) -> np.ndarray:
    """Orthographic VIEW_PX^2 views of every marker from outside (rays along -normal through the
    marker's plane, texture fetched bilinearly through the UVs), tiled into one mosaic and detected.
    -> (M,) bool: read with its id and corners within 2.5 view px (~1.5 atlas texels) of the planar corners."""
    import cv2

    from soma_cli.runtime.imports import import_open3d

    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(vertices.astype(np.float32), faces.astype(np.uint32))
    extent = 0.9 * layout.side_m                                        # view half-width, metres
    step = 2 * extent / VIEW_PX
    grid = -extent + (np.arange(VIEW_PX) + 0.5) * step
    a, b = np.meshgrid(grid, grid)                                       # rows follow b (image down)
    centre = layout.centres(vertices, faces)
    lift = layout.printed_half_side * np.sqrt(2)
    origin = (centre[:, None, None] + a[None, ..., None] * layout.axis_right[:, None, None]
              + b[None, ..., None] * layout.axis_down[:, None, None] + lift * layout.normal[:, None, None])
    direction = np.broadcast_to(-layout.normal[:, None, None], origin.shape)
    rays = np.concatenate([origin, direction], axis=-1).reshape(-1, 6).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    face = hit["primitive_ids"].numpy().astype(np.int64)
    uv = hit["primitive_uvs"].numpy().astype(np.float64)
    missed = face >= len(faces)
    face[missed] = 0
    bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    px = S.atlas_pixels(atlas, face, bary).astype(np.float32)
    shape = (layout.n_markers * VIEW_PX, VIEW_PX)                        # remap maps stay < 32k wide
    views = cv2.remap(image, px[:, 0].reshape(shape), px[:, 1].reshape(shape), cv2.INTER_LINEAR)
    views = np.where(missed.reshape(shape), 128, views).reshape(layout.n_markers, VIEW_PX, VIEW_PX)
    # mosaic with grey gaps
    columns = 16
    rows = -(-layout.n_markers // columns)
    cell = VIEW_PX + 16
    mosaic = np.full((rows * cell, columns * cell), 128, dtype=np.uint8)
    offset = np.stack([np.arange(layout.n_markers) % columns, np.arange(layout.n_markers) // columns], 1) * cell + 8
    for m in range(layout.n_markers):
        mosaic[offset[m, 1]:offset[m, 1] + VIEW_PX, offset[m, 0]:offset[m, 0] + VIEW_PX] = views[m]
    expected = (S.CORNER_PLANE * layout.side_m + extent) / step - 0.5     # (4, 2) view pixels
    true_px = offset[:, None, :] + expected[None]
    corners, ids = _detect(mosaic)
    found, error = _match(true_px, layout.ids, corners, ids, tol=2.5)
    if DEBUG_VIEWS:
        import cv2
        cv2.imwrite(DEBUG_VIEWS, mosaic)
        print("not read on the surface:", np.flatnonzero(~found), "ids detected:", np.isin(layout.ids[~found], ids))
    return found


def test_markers_read_on_the_surface_across_seams(suit):
    read = _read_on_surface(suit["vertices"], suit["faces"], suit["atlas"], suit["image"], suit["layout"])
    straddles = suit["straddles"]
    print(f"read on the surface: {read.sum()}/{N_MARKERS} (straddling a seam: {read[straddles].sum()}/{straddles.sum()})")
    assert read.mean() >= 0.98
    assert read[straddles].mean() >= 0.95


def test_rgb_fabric_and_texel_values(suit):
    atlas, layout = suit["atlas"], suit["layout"]
    image, _ = S.draw_markers(suit["vertices"], suit["faces"], atlas, layout, suit["raster"], background=(40, 90, 160))
    assert image.shape == (atlas.height, atlas.width, 3)
    assert tuple(np.median(image[suit["raster"].face < 0], axis=0)) == (40, 90, 160)
    # texels fully inside a printed square (pure black or white on the grey suit) are the same
    marker = (suit["image"] == 0) | (suit["image"] == 255)
    assert marker.sum() > 100 * N_MARKERS
    assert (image[marker] == suit["image"][marker][:, None]).all()


# ------------------------------------------------------------------------------------ suit format

def test_suit_json_round_trip(tmp_path, suit):
    layout = suit["layout"]
    ids = np.concatenate([layout.ids, [0, 1]])
    instances = np.concatenate([layout.instances, [1, 1]])
    described = S.suit_description(layout, suit["atlas"])
    assert described.dictionary == "DICT_4X4_1000" and described.atlas.image == "suit_atlas.png"
    written = dataclasses.replace(described, ids=ids, instances=instances)
    path = save_suit(tmp_path / "suit.json", written)
    record = json.loads(path.read_text())
    assert record["format"] == "soma-suit" and record["version"] == 1 and len(record["markers"]) == N_MARKERS + 2
    read = load_suit(path)
    np.testing.assert_array_equal(read.ids, ids)
    np.testing.assert_array_equal(read.instances, instances)
    assert read.marker_size_m == layout.side_m and read.atlas == written.atlas
    assert read.resolve(read.atlas.image) == tmp_path / "suit_atlas.png"
    index = marker_index(read)
    assert index[(0, 1)] == N_MARKERS and index[(5, 0)] == 5 and len(index) == N_MARKERS + 2
    by_id = markers_by_id(read)
    assert by_id[0] == [0, N_MARKERS] and by_id[1] == [1, N_MARKERS + 1] and by_id[7] == [7]
    assert FORMAT_DOC[0] == "suit JSON" and "marker_size_m" in FORMAT_DOC[1]


@pytest.mark.parametrize("change, message", [
    (lambda r: r["markers"][12].pop("instance"), "marker 12: missing field 'instance'"),
    (lambda r: r["markers"][3].update(id="7"), "marker 3: 'id' must be an integer"),
    (lambda r: r["markers"][3].update(instance=1.5), "marker 3: 'instance' must be an integer"),
    (lambda r: r["markers"][4].update(id=True), "marker 4: 'id' must be an integer"),
    (lambda r: r["markers"][12].update(id=2), r"marker 12: \(id 2, instance 0\) repeats marker 2"),
    (lambda r: r["markers"][9].update(id=1000), "marker 9: id 1000 is outside DICT_4X4_1000"),
    (lambda r: r["markers"][9].update(id=-1), "marker 9: id -1 is outside"),
    (lambda r: r.update(marker_size_m="3cm"), "'marker_size_m' must be a positive number"),
    (lambda r: r.update(marker_size_m=0), "'marker_size_m' must be a positive number"),
    (lambda r: r.update(dictionary="DICT_9X9"), "unknown 'dictionary'"),
    (lambda r: r.update(format="other"), 'format is "other"; expected "soma-suit" \\(a suit file\\)'),
    (lambda r: r.update(version=2), "newer than this soma reads"),
    (lambda r: r.update(markers=[]), "'markers' must be a non-empty list"),
    (lambda r: r.update(atlas={"width": 0, "height": 5, "image": "a.png"}), "atlas: 'width' must be a positive"),
])
def test_suit_json_errors_name_the_file_and_marker(tmp_path, change, message):
    record = {"format": "soma-suit", "version": 1, "dictionary": "DICT_4X4_1000", "marker_size_m": 0.03,
              "markers": [{"id": i, "instance": 0} for i in range(20)],
              "atlas": {"width": 64, "height": 32, "image": "suit_atlas.png"}}
    change(record)
    path = tmp_path / "suit.json"
    path.write_text(json.dumps(record))
    with pytest.raises(InputError, match=message) as caught:
        load_suit(path)
    assert str(caught.value).startswith(f"{path}:") and "\n" not in str(caught.value)


def test_suit_json_unreadable(tmp_path):
    with pytest.raises(InputError, match=r"no such file \(expected a suit file\)"):
        load_suit(tmp_path / "missing.json")
    path = tmp_path / "broken.json"
    path.write_text('{"format": "soma-suit",\n "version": 1,,}')
    with pytest.raises(InputError, match=r"broken.json:2: not valid JSON"):
        load_suit(path)
