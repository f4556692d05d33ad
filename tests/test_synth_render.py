"""The renderer, the studio and video I/O, checked against geometry whose truth is known analytically.

Scenes are built here: a textured plane carrying ArUco markers at a known pose, a UV sphere (with a UV seam)
and a checker atlas. Cameras have real lens distortion, and the tests also check that ignoring it would fail.
"""

from __future__ import annotations

import math
import multiprocessing
import time

import cv2
import numpy as np
import pytest

from soma_cli.capture.camera_model import Camera, CameraRig, undistort_points
from soma_cli.errors import InputError
from soma_cli.formats import video
from soma_cli.render import raster
from soma_cli.synthetic import studio

ARUCO = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000)


# ----------------------------------------------------------------------------------------------- scenes


def distorted_camera(**overrides) -> Camera:
    """A 1280x720 camera 3 m in front of the world origin, looking at it, with mild barrel distortion."""
    centre = np.array(overrides.pop("centre", [0.3, 1.0, 3.0]))
    values = dict(
        name="cam",
        width=1280,
        height=720,
        K=np.array([[1100.0, 0.0, 652.0], [0.0, 1102.0, 356.0], [0.0, 0.0, 1.0]]),
        dist=np.array([-0.1, 0.02, 1e-4, -1e-4, 0.0]),
        R=studio.look_at_rotation(centre, [0.0, 0.2, 0.0], [0.0, 1.0, 0.0]),
    )
    values.update(overrides)
    values.setdefault("t", -values["R"] @ centre)
    return Camera(**values)


def grid_plane(origin, edge_u, edge_v, n=8):
    """A planar quad origin + a edge_u + b edge_v, a, b in [0, 1], as an n x n grid of triangle pairs,
    counter-clockwise about edge_v x edge_u; UV (a, 1 - b): u along edge_u, v up against edge_v.
    -> vertices (N,3), faces (F,3), corner_uv (F,3,2)."""
    a, b = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1), indexing="xy")
    vertices = origin + a.reshape(-1, 1) * edge_u + b.reshape(-1, 1) * edge_v
    uv = np.stack([a.ravel(), 1.0 - b.ravel()], axis=1)
    index = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    p, q, r, s = index[:-1, :-1], index[:-1, 1:], index[1:, 1:], index[1:, :-1]
    faces = np.concatenate([np.stack([p, s, r], -1).reshape(-1, 3), np.stack([p, r, q], -1).reshape(-1, 3)])
    return vertices, faces, uv[faces]


def uv_sphere(centre, radius, n_longitude=72, n_latitude=70):
    """Latitude-longitude sphere, outward counter-clockwise faces, per-corner UVs with a seam at longitude 0.
    -> vertices (N,3), faces (F,3), corner_uv (F,3,2); 2 n_longitude n_latitude faces (10,080 by default)."""
    longitude = np.linspace(0, 2 * np.pi, n_longitude + 1)
    latitude = np.linspace(0, np.pi, n_latitude + 1)
    lon, lat = np.meshgrid(longitude, latitude)
    direction = np.stack([np.sin(lat) * np.cos(lon), np.cos(lat), -np.sin(lat) * np.sin(lon)], -1)
    vertices = (np.asarray(centre) + radius * direction).reshape(-1, 3)
    uv = np.stack([lon / (2 * np.pi), 1 - lat / np.pi], -1).reshape(-1, 2)
    index = np.arange(vertices.shape[0]).reshape(n_latitude + 1, n_longitude + 1)
    a, b, c, d = index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return vertices, faces, uv[faces]


def checker_atlas(size=1024, period=64):
    steps = np.arange(size, dtype=np.int32) // period
    grey = np.where((steps[:, None] + steps[None, :]) % 2 == 0, 220, 40).astype(np.uint8)
    return np.dstack([grey, grey // 2 + 60, 255 - grey])


def marker_plane(camera: Camera):
    """A 0.5 m x 0.25 m plane, tilted, holding markers 7 and 321 (black side 0.15 m) in its atlas,
    placed towards the image's top-left corner where the lens bends most.
    -> (vertices, faces, corner_uv, atlas (500x1000 BGR), {id: true 3D corners (4,3) in OpenCV order})."""
    atlas_width, atlas_height, margin, side_px = 1000, 500, 100, 300
    atlas = np.full((atlas_height, atlas_width), 255, np.uint8)
    origin_px = {7: (margin, margin), 321: (atlas_width - margin - side_px, margin)}
    for marker_id, (column, row) in origin_px.items():
        atlas[row : row + side_px, column : column + side_px] = cv2.aruco.generateImageMarker(ARUCO, marker_id, side_px)
    atlas = cv2.cvtColor(atlas, cv2.COLOR_GRAY2BGR)
    tilt = cv2.Rodrigues(np.array([0.25, 0.35, 0.05]))[0]
    # the plane faces the camera (+z) with u along +x and image-down along -y; it sits up-left in the view
    edge_u = tilt @ np.array([0.5, 0.0, 0.0])
    edge_v = tilt @ np.array([0.0, -0.25, 0.0])
    origin = np.array([-0.85, 0.95, 0.0])
    vertices, faces, corner_uv = grid_plane(origin, edge_u, edge_v, n=4)
    corners = {}
    for marker_id, (column, row) in origin_px.items():
        # atlas pixel edges: the marker's outer black edge starts at column - 0.5 (pixel centres are integers),
        # i.e. at the fraction column / width of the plane; OpenCV order TL, TR, BR, BL
        fa = np.array([column, column + side_px, column + side_px, column]) / atlas_width
        fb = np.array([row, row, row + side_px, row + side_px]) / atlas_height
        corners[marker_id] = origin + fa[:, None] * edge_u + fb[:, None] * edge_v
    return vertices, faces, corner_uv, atlas, corners


def detect(image):
    parameters = cv2.aruco.DetectorParameters()
    parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    corners, ids, _ = cv2.aruco.ArucoDetector(ARUCO, parameters).detectMarkers(image)
    return {} if ids is None else {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}


def pixel_rays(camera: Camera, columns, rows):
    """Unit camera-frame rays through distorted pixels: (P,), (P,) -> (P,3)."""
    pixels = np.stack([columns, rows], axis=1).astype(np.float64)[None]
    xy = undistort_points(pixels, camera.K[None], camera.dist[None])[0]
    rays = np.column_stack([xy, np.ones(len(xy))])
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


# ----------------------------------------------------------------------------------------------- conventions


def test_rasteriser_covers_exactly_the_pixel_centres_inside_the_projected_triangle():
    camera = distorted_camera(dist=np.zeros(5), K=np.array([[1000.0, 0.0, 650.3], [0.0, 1010.0, 355.7], [0.0, 0.0, 1.0]]))
    points_camera = np.array([[0.2, 0.1, 3.0], [-0.3, 0.25, 3.5], [0.1, -0.4, 2.5]])
    points_world = (points_camera - camera.t) @ camera.R
    _, depth, mask = raster.render_uv_buffer(
        points_world, np.array([[0, 1, 2]]), np.zeros((1, 3, 2)), camera, atlas_size=(16, 16)
    )
    pixels = points_camera[:, :2] / points_camera[:, 2:] * [1000.0, 1010.0] + [650.3, 355.7]
    rows, columns = np.mgrid[0:720, 0:1280]
    edges = [
        (pixels[(i + 1) % 3, 0] - pixels[i, 0]) * (rows - pixels[i, 1])
        - (pixels[(i + 1) % 3, 1] - pixels[i, 1]) * (columns - pixels[i, 0])
        for i in range(3)
    ]
    inside = np.all([e >= 0 for e in edges], axis=0) | np.all([e <= 0 for e in edges], axis=0)
    assert mask.sum() > 10_000
    assert (mask ^ inside).sum() == 0  # same pixel centres; a half-pixel shift would flip hundreds
    assert np.isinf(depth[~mask]).all()


def test_aruco_markers_are_detected_at_the_projection_of_their_true_corners():
    camera = distorted_camera()
    vertices, faces, corner_uv, atlas, true_corners = marker_plane(camera)
    image = raster.render_textured(vertices, faces, corner_uv, atlas, camera, ambient=1.0, background=(128, 128, 128))
    found = detect(image)
    assert set(found) == {7, 321}
    projected = {k: raster.project_points(v, camera)[0] for k, v in true_corners.items()}
    errors = np.concatenate([found[k] - projected[k] for k in found])
    rms = math.sqrt((errors**2).sum(axis=1).mean())
    assert rms < 0.5, rms
    # the lens matters here: the pinhole projection is several pixels away
    pinhole = distorted_camera(dist=np.zeros(5))
    pinhole_errors = np.concatenate([found[k] - raster.project_points(true_corners[k], pinhole)[0] for k in found])
    assert np.abs(pinhole_errors).max() > 3.0
    # with optical blur and sensor noise the markers still decode at the right place
    degraded = detect(raster.degrade(image, blur_sigma_px=0.8, noise_sigma=3.0, seed=4))
    assert set(degraded) == {7, 321}
    errors = np.concatenate([degraded[k] - projected[k] for k in degraded])
    assert math.sqrt((errors**2).sum(axis=1).mean()) < 0.5


@pytest.mark.parametrize("with_lens", [True, False])
def test_uv_buffer_and_depth_match_the_plane_they_see(with_lens):
    camera = distorted_camera() if with_lens else distorted_camera(dist=np.zeros(5))
    vertices, faces, corner_uv, atlas, _ = marker_plane(camera)
    atlas_height, atlas_width = atlas.shape[:2]
    uv, depth, mask = raster.render_uv_buffer(vertices, faces, corner_uv, camera, atlas_size=(atlas_width, atlas_height))
    interior = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    rows, columns = np.nonzero(interior)
    assert len(rows) > 10_000
    # analytic: intersect each pixel's ray with the plane, express the hit in the plane's (a, b)
    origin, edge_u, edge_v = vertices[0], vertices[4] - vertices[0], vertices[-1] - vertices[4]
    origin_c = camera.R @ origin + camera.t
    edge_u_c, edge_v_c = camera.R @ edge_u, camera.R @ edge_v
    normal = np.cross(edge_u_c, edge_v_c)
    rays = pixel_rays(camera, columns, rows)
    hits = rays * ((origin_c @ normal) / (rays @ normal))[:, None]
    ab = np.linalg.lstsq(np.stack([edge_u_c, edge_v_c], 1), (hits - origin_c).T, rcond=None)[0].T
    true_uv = np.column_stack([ab[:, 0] * atlas_width - 0.5, ab[:, 1] * atlas_height - 0.5])
    texels_per_pixel = atlas_width / np.linalg.norm(edge_u) * hits[:, 2].max() / camera.K[0, 0] / math.cos(0.45)
    uv_error_pixels = np.linalg.norm(uv[rows, columns] - true_uv, axis=1) / texels_per_pixel
    assert np.median(uv_error_pixels) < 0.02 and uv_error_pixels.max() < 0.05
    relative_depth_error = np.abs(depth[rows, columns] - hits[:, 2]) / hits[:, 2]
    assert relative_depth_error.max() < 1e-4


def test_rendered_edges_land_where_project_puts_them():
    """The image matches `project` (lens included): the 50% crossings of a black square's edges on a white
    plane, along image rows, sit at the projections of the square's true edge points."""
    for dist in (np.zeros(5), np.array([-0.1, 0.02, 1e-4, -1e-4, 0.0])):
        camera = distorted_camera(dist=dist, R=np.diag([1.0, -1.0, -1.0]), centre=[0.0, 0.0, 3.0])
        atlas = np.full((1000, 1000, 3), 255, np.uint8)
        atlas[350:650, 350:650] = 0
        vertices, faces, corner_uv = grid_plane(np.array([-0.9, 0.5, 0.0]), np.array([0.6, 0, 0]), np.array([0, -0.6, 0]), n=4)
        image = raster.render_textured(vertices, faces, corner_uv, atlas, camera, ambient=1.0, background=(255, 255, 255))
        grey = image[..., 0].astype(float)
        offsets = []
        for y in np.linspace(0.14, 0.26, 7):  # across the square (y from 0.11 to 0.29, x from -0.69 to -0.51)
            edge_points = np.array([[-0.9 + 0.6 * 0.35, y, 0.0], [-0.9 + 0.6 * 0.65, y, 0.0]])
            projected = raster.project_points(edge_points, camera)[0]
            for (column, row), falling in zip(projected, (True, False)):
                r, c = int(round(row)), int(column)
                segment, xs = grey[r, c - 4 : c + 5], np.arange(c - 4, c + 5)
                if falling:
                    k = np.flatnonzero((segment[:-1] >= 127.5) & (segment[1:] < 127.5))[0]
                else:
                    k = np.flatnonzero((segment[:-1] < 127.5) & (segment[1:] >= 127.5))[0]
                crossing = xs[k] + (segment[k] - 127.5) / (segment[k] - segment[k + 1])
                # the projected edge point is at row `row`; the edge is locally straight and nearly vertical
                offsets.append(crossing - column)
        assert np.abs(offsets).max() < 0.1, offsets  # measured ~0.04 px


def test_uv_buffer_across_a_seam_never_blends_charts():
    camera = distorted_camera()
    centre, radius = np.array([-0.3, 0.4, 0.0]), 0.3
    vertices, faces, corner_uv = uv_sphere(np.zeros(3), radius)
    turn = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # the seam (longitude 0, +x) to face +z
    vertices = vertices @ turn.T + centre
    uv, _, mask = raster.render_uv_buffer(vertices, faces, corner_uv, camera, atlas_size=(1024, 512))
    rows, columns = np.nonzero(cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)))
    rays = pixel_rays(camera, columns, rows)
    centre_c = camera.R @ centre + camera.t
    b = rays @ centre_c
    hit = rays * (b - np.sqrt(b * b - centre_c @ centre_c + radius**2))[:, None]
    local = (camera.R.T @ (hit - centre_c).T).T @ turn  # back into the sphere's own frame
    longitude = np.arctan2(-local[:, 2], local[:, 0]) % (2 * np.pi)
    rendered_longitude = (uv[rows, columns, 0] + 0.5) / 1024 * 2 * np.pi
    wrapped = np.abs((rendered_longitude - longitude + np.pi) % (2 * np.pi) - np.pi)
    away_from_poles = np.abs(local[:, 1]) < 0.9 * radius  # longitude is ill-defined at the poles
    near_seam = away_from_poles & (np.minimum(longitude, 2 * np.pi - longitude) < 0.05)
    assert near_seam.sum() > 200  # the seam is in view
    assert wrapped[away_from_poles].max() < 0.03  # a blend of both sides of the seam would be ~pi off


def test_sphere_silhouette_matches_its_projected_outline():
    camera = distorted_camera()
    centre, radius = np.array([-0.7, 0.8, 0.0]), 0.25  # up-left in the view, where the lens bends most
    vertices, faces, corner_uv = uv_sphere(centre, radius, 128, 96)
    _, _, mask = raster.render_uv_buffer(vertices, faces, corner_uv, camera, atlas_size=(64, 64))
    # a pixel is inside the true outline when its ray is within the tangent cone of the sphere
    centre_c = camera.R @ centre + camera.t
    axis = centre_c / np.linalg.norm(centre_c)
    half_angle = math.asin(radius / np.linalg.norm(centre_c))
    rows_with, columns_with = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    assert 20 < rows_with[0] and rows_with[-1] < 700 and 20 < columns_with[0] and columns_with[-1] < 1260
    box = np.s_[rows_with[0] - 20 : rows_with[-1] + 20, columns_with[0] - 20 : columns_with[-1] + 20]
    rows, columns = np.mgrid[0:720, 0:1280]
    rows, columns = rows[box].ravel(), columns[box].ravel()
    rays = pixel_rays(camera, columns, rows)
    angle = np.arccos(np.clip(rays @ axis, -1, 1))
    pixel_angle = np.arccos(np.clip(np.sum(rays * pixel_rays(camera, columns + 1.0, rows), axis=1), -1, 1))
    distance_px = (angle - half_angle) / pixel_angle  # > 0 outside the outline
    inside_true = np.zeros((720, 1280), bool)
    inside_true[rows, columns] = distance_px < 0
    wrong = (mask ^ inside_true)[rows, columns]
    perimeter_px = 2 * math.pi * math.sqrt(inside_true.sum() / math.pi)
    assert inside_true.sum() > 20_000
    assert np.abs(distance_px[wrong]).max() < 1.0  # no pixel misclassified farther than 1 px from the outline
    assert wrong.sum() < 0.5 * perimeter_px
    # ignoring the lens would move the outline by several pixels
    pinhole = distorted_camera(dist=np.zeros(5))
    _, _, pinhole_mask = raster.render_uv_buffer(vertices, faces, corner_uv, pinhole, atlas_size=(64, 64))
    assert (pinhole_mask ^ inside_true).sum() > 2 * perimeter_px


def test_visibility_front_back_outside_behind_and_occluded():
    camera = distorted_camera()
    centre, radius = np.array([0.0, 0.3, 0.0]), 0.3
    sphere = uv_sphere(centre, radius)
    # a small occluding card between the camera and the sphere's upper-left part
    camera_centre = -camera.R.T @ camera.t
    card_centre = centre + 0.5 * (camera_centre - centre) + np.array([-0.05, 0.05, 0.0])
    card = grid_plane(card_centre - [0.05, 0.05, 0.0], np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.1, 0.0]), n=2)
    vertices = np.concatenate([sphere[0], card[0]])
    faces = np.concatenate([sphere[1], card[1] + len(sphere[0])])
    corner_uv = np.concatenate([sphere[2], card[2]])
    _, depth, _ = raster.render_uv_buffer(vertices, faces, corner_uv, camera, atlas_size=(64, 64))
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(4000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = centre + radius * directions
    towards_camera = camera_centre - points
    facing = np.sum(directions * towards_camera / np.linalg.norm(towards_camera, axis=1, keepdims=True), axis=1)
    visible = raster.visibility(points, camera, depth, tol=0.005)
    # which points does the card hide? a ray from the camera to the point crosses the card's square
    to_point = points - camera_centre
    s = (card_centre[2] - camera_centre[2]) / to_point[:, 2]
    crossing = camera_centre + s[:, None] * to_point
    hidden = (np.abs(crossing[:, 0] - card_centre[0]) < 0.05) & (np.abs(crossing[:, 1] - card_centre[1]) < 0.05) & (s < 1)
    clear_front = (facing > 0.2) & ~hidden
    assert clear_front.sum() > 1000 and hidden.sum() > 50
    assert visible[clear_front].all()
    assert not visible[facing < -0.2].any()
    hidden_well = hidden & (np.abs(crossing[:, 0] - card_centre[0]) < 0.045) & (np.abs(crossing[:, 1] - card_centre[1]) < 0.045)
    assert not visible[hidden_well].any()
    # outside the image and behind the camera
    behind = camera_centre + 0.5 * (camera_centre - centre)
    beside = centre + camera.R[0] * 5.0
    assert not raster.visibility(np.stack([behind, beside]), camera, depth).any()


# ----------------------------------------------------------------------------------------------- shading, texture


def test_textured_and_vertex_colour_renders_agree_and_shade_by_lambert():
    camera = distorted_camera()
    vertices, faces, corner_uv = grid_plane(np.array([-0.4, -0.3, 0.0]), np.array([0.8, 0, 0]), np.array([0, 0.8, 0]), n=6)
    faces = faces[:, ::-1]  # face +z, towards the camera
    corner_uv = corner_uv[:, ::-1]
    colour = np.array([40, 160, 240], np.uint8)
    atlas = np.broadcast_to(colour, (64, 64, 3)).copy()
    light = np.array([0.0, 0.0, 1.0])
    ambient = 0.3
    lighting = dict(light_dir=light, ambient=ambient, background=(0, 0, 0))
    textured = raster.render_textured(vertices, faces, corner_uv, atlas, camera, **lighting)
    coloured = raster.render_vertex_colours(vertices, faces, np.broadcast_to(colour, (len(vertices), 3)), camera, **lighting)
    _, _, mask = raster.render_uv_buffer(vertices, faces, corner_uv, camera, atlas_size=(64, 64))
    interior = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert interior.sum() > 50_000
    assert np.abs(textured[interior].astype(int) - coloured[interior]).max() <= 1
    # a plane facing the light is lit fully; one at 60 deg gets ambient + (1 - ambient) cos 60
    assert np.abs(textured[interior].astype(int) - colour).max() <= 1
    tilted = raster.render_textured(
        vertices, faces, corner_uv, atlas, camera, light_dir=[0.0, math.sin(math.radians(60)), 0.5], ambient=ambient
    )
    expected = colour * (ambient + (1 - ambient) * 0.5)
    assert np.abs(tilted[interior].astype(float) - expected).max() <= 1.0
    # back-face culling changes nothing on a closed mesh
    sphere = uv_sphere([0.0, 0.3, 0.0], 0.3, 36, 24)
    checker = checker_atlas(256, 32)
    assert np.array_equal(
        raster.render_textured(*sphere, checker, camera), raster.render_textured(*sphere, checker, camera, cull_back_faces=True)
    )


@pytest.mark.parametrize("centre_x", [0.0, 1.75])  # in the middle of the view; cut by the image's right edge
def test_rendering_only_the_meshs_window_changes_no_pixel(centre_x):
    """Rasterising, texturing and remapping happen on the window of the canvas the mesh covers; a far small
    triangle that stretches the window over most of the canvas must leave the sphere's pixels as they were
    (up to float32 rounding inside OpenCV's rasteriser: one grey level at a few pixels)."""
    camera = distorted_camera()
    vertices, faces, corner_uv = uv_sphere([centre_x, 0.3, 0.0], 0.3)
    pyramid = raster.atlas_pyramid(checker_atlas(1024, 16))
    corner = camera.R.T @ (np.array([-0.9, -0.5, 1.0]) * 3.0 - camera.t)  # near the image's top-left corner
    far = corner + np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]])
    with_far = (np.vstack([vertices, far]), np.vstack([faces, [[len(vertices), len(vertices) + 1, len(vertices) + 2]]]),
                np.concatenate([corner_uv, np.full((1, 3, 2), 0.5)]))
    small, large = raster._view(vertices, faces, camera), raster._view(*with_far[:2], camera)
    assert small.width * small.height < 0.25 * large.width * large.height
    alone = raster.render_textured(vertices, faces, corner_uv, pyramid, camera)
    together = raster.render_textured(*with_far, pyramid, camera)
    sphere = np.zeros(alone.shape[:2], bool)
    sphere[small.box] = True
    if centre_x > 1.0:
        assert small.box[1].stop == camera.width and (alone[:, -1] != raster.DEFAULT_BACKGROUND).any()
    difference = np.abs(alone.astype(int) - together)[sphere]
    assert difference.max() <= 1 and (difference > 0).mean() < 0.005
    assert np.array_equal(alone[~sphere], np.broadcast_to(raster.DEFAULT_BACKGROUND, alone[~sphere].shape))
    uv_alone, depth_alone, mask_alone = raster.render_uv_buffer(vertices, faces, corner_uv, camera, atlas_size=(1024, 1024))
    uv_together, depth_together, mask_together = raster.render_uv_buffer(*with_far, camera, atlas_size=(1024, 1024))
    assert np.array_equal(mask_alone, mask_together & sphere)
    assert np.abs(uv_alone - uv_together)[mask_alone].max() < 0.05  # atlas pixels
    assert np.abs(depth_alone[mask_alone] - depth_together[mask_alone]).max() < 1e-4  # metres


def test_packed_trilinear_lookup_agrees_with_the_per_level_gather():
    """render_textured reads every pixel's two mip levels from one packed image; sample_atlas gathers per
    level. On ramps (value = level-0 position) both must return the position, edges included."""
    size = 512
    columns, rows = np.meshgrid(np.arange(size, dtype=np.float32), np.arange(size // 2, dtype=np.float32))
    smooth = cv2.GaussianBlur(np.random.default_rng(0).uniform(0, 255, (size // 2, size)).astype(np.float32), (0, 0), 8)
    pyramid = raster.atlas_pyramid(np.dstack([columns, rows, smooth]))
    rng = np.random.default_rng(1)
    n = 4000
    positions = np.column_stack([rng.uniform(-0.5, size - 0.5, n), rng.uniform(-0.5, size // 2 - 0.5, n)]).astype(np.float32)
    positions[:4] = [[-0.5, -0.5], [size - 0.5, size // 2 - 0.5], [-0.5, 100.0], [300.0, size // 2 - 0.5]]
    levels = rng.uniform(0.0, len(pyramid) - 1.0, n).astype(np.float32)
    levels[:8] = [0, 0, len(pyramid) - 1, len(pyramid) - 1, 0.5, 1, 2, 3]
    gathered = raster.sample_atlas(pyramid, positions, levels)
    packed = raster._sample_atlas_image(pyramid, positions[None], levels[None])[0]
    assert np.abs(packed - gathered).max() < 0.05 * 2 ** levels.max()
    interior = (levels <= 3) & (positions >= 2**levels[:, None] * 2).all(axis=1) & (positions[:, 0] < size - 2**levels * 2) \
        & (positions[:, 1] < size // 2 - 2**levels * 2)
    assert interior.sum() > 1000
    # remap quantises positions to 1/32 texel of the level; the packed offsets may move the rounding by one step
    assert np.abs(packed[interior, :2] - positions[interior]).max() < 2 * 2 ** 3 / 32 + 1e-3


def test_minified_fine_checker_averages_out_instead_of_aliasing():
    camera = distorted_camera(dist=np.zeros(5))
    vertices, faces, corner_uv = grid_plane(np.array([-0.4, -0.3, 0.0]), np.array([0.8, 0, 0]), np.array([0, 0.8, 0]), n=2)
    faces, corner_uv = faces[:, ::-1], corner_uv[:, ::-1]
    atlas = checker_atlas(2048, 1)  # 1-texel checks; the plane spans ~290 px: ~7 texels per pixel
    image = raster.render_textured(vertices, faces, corner_uv, atlas, camera, ambient=1.0)
    _, _, mask = raster.render_uv_buffer(vertices, faces, corner_uv, camera, atlas_size=(2048, 2048))
    interior = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    mean = atlas.reshape(-1, 3).mean(axis=0)
    seen = image[interior].astype(float)
    assert np.abs(seen.mean(axis=0) - mean).max() < 2.0
    assert seen.std(axis=0).max() < 3.0  # point sampling gives a std of ~90 here


def test_sample_atlas_levels_are_aligned_with_pyrdown():
    ramp = np.tile(np.arange(512, dtype=np.float32), (512, 1))
    pyramid = raster.atlas_pyramid(ramp)
    positions = np.column_stack([np.linspace(40.0, 460.0, 50), np.full(50, 256.0)])
    for level in (0.0, 1.0, 2.0, 2.5, 3.0):
        sampled = raster.sample_atlas(pyramid, positions, np.full(50, level))[:, 0]
        # remap quantises positions to 1/32 texel of the level; a half-texel misalignment would give 0.5 * 2^k
        assert np.abs(sampled - positions[:, 0]).max() < 2**level / 32 + 1e-3, level


def test_degrade_blurs_adds_seeded_noise_and_keeps_the_mean():
    image = np.full((200, 300, 3), 120, np.uint8)
    image[:, 150:] = 200
    noisy = raster.degrade(image, blur_sigma_px=0.0, noise_sigma=3.0, seed=1)
    assert abs(float((noisy.astype(float) - image).std()) - 3.0) < 0.1
    assert abs(float((noisy.astype(float) - image).mean())) < 0.05
    assert np.array_equal(noisy, raster.degrade(image, blur_sigma_px=0.0, noise_sigma=3.0, seed=1))
    blurred = raster.degrade(image, blur_sigma_px=1.0, noise_sigma=0.0)
    assert 120 < blurred[100, 149, 0] < 160 < blurred[100, 150, 0] < 200
    # consecutive seeds (consecutive frames of a video) draw unrelated noise; a Generator seeds it too
    other = raster.degrade(image, blur_sigma_px=0.0, noise_sigma=3.0, seed=2)
    assert abs(np.corrcoef(noisy.ravel().astype(float) - image.ravel(), other.ravel().astype(float) - image.ravel())[0, 1]) < 0.02
    from_generator = raster.degrade(image, blur_sigma_px=0.0, noise_sigma=3.0, seed=np.random.default_rng(5))
    assert abs(float((from_generator.astype(float) - image).std()) - 3.0) < 0.1
    # saturation: no wrap-around at 0 and 255
    extremes = raster.degrade(np.array([[0, 255]] * 500, np.uint8), blur_sigma_px=0.0, noise_sigma=5.0, seed=3)
    assert extremes[:, 0].max() > 0 and extremes[:, 0].min() == 0 and extremes[:, 1].min() < 255 and extremes[:, 1].max() == 255
    assert extremes[:, 0].mean() < 5 and extremes[:, 1].mean() > 250
    moving = raster.degrade(image, blur_sigma_px=0.0, noise_sigma=0.0, motion_blur_px=9, motion_angle_deg=0)
    assert moving[100, 146, 0] > 120 and moving[100, 153, 0] < 200  # smeared along x
    assert np.array_equal(moving[:, :140], image[:, :140])


def test_render_time_and_spawned_worker_gives_the_same_image():
    camera = distorted_camera()
    sphere = uv_sphere([0.0, 0.7, 0.0], 0.55)  # 10,080 faces filling a good part of the frame
    pyramid = raster.atlas_pyramid(checker_atlas(2048, 64))
    image = raster.render_textured(*sphere, pyramid, camera)
    seconds = []
    for _ in range(3):
        start = time.perf_counter()
        raster.render_textured(*sphere, pyramid, camera)
        seconds.append(time.perf_counter() - start)
    print(f"render_textured 1280x720, 10,080 faces: {min(seconds):.3f} s")
    assert min(seconds) < 1.0
    camera_tuple = (camera.K, camera.dist, camera.R, camera.t, camera.width, camera.height)
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        remote = pool.apply(raster.render_textured, (*sphere, pyramid, camera_tuple))
    assert np.array_equal(remote, image)


# ----------------------------------------------------------------------------------------------- studio


def _axis_points(n=18, height=1.7):
    return np.column_stack([np.zeros(n), np.linspace(0.0, height, n), np.zeros(n)])


def _cylinder(radius=0.15, height=1.7):
    heights, angles = np.meshgrid(np.linspace(0.05, height - 0.05, 17), np.linspace(0, 2 * np.pi, 24, endpoint=False))
    normals = np.stack([np.cos(angles), np.zeros_like(angles), np.sin(angles)], -1).reshape(-1, 3)
    points = normals * radius + np.column_stack([np.zeros(normals.shape[0]), heights.ravel(), np.zeros(normals.shape[0])])
    return points, normals


def _cameras_seeing(rig, points, normals, max_angle_deg=60.0):
    counts = np.zeros(len(points), int)
    for camera in rig:
        pixels, depth = raster.project_points(points, camera)
        inside = (depth > 0) & (pixels >= 0).all(axis=1) & (pixels < [camera.width, camera.height]).all(axis=1)
        towards = -camera.R.T @ camera.t - points
        cosine = np.sum(normals * towards, axis=1) / np.linalg.norm(towards, axis=1)
        counts += inside & (cosine > math.cos(math.radians(max_angle_deg)))
    return counts


def test_studio_presets_frame_the_subject_as_designed():
    tiny, demo, full = (studio.studio_preset(name, seed=3) for name in ("tiny", "demo", "studio"))
    assert (len(tiny), len(demo), len(full)) == (6, 18, 120)
    assert isinstance(full, CameraRig) and full.up == "y" and len(set(full.names)) == 120
    axis = _axis_points()
    for camera in tiny:  # the upper body in view: the axis from the hips up to the head
        pixels, _ = raster.project_points(axis, camera)
        upper = axis[:, 1] > 0.9
        assert ((pixels[upper] >= 0) & (pixels[upper] < [camera.width, camera.height])).all()
        assert not ((pixels[:, 1] >= 0) & (pixels[:, 1] < camera.height)).all()  # the feet are out of view
    for camera in full:  # zoomed: the body is taller than the image, part of it is in view
        pixels, _ = raster.project_points(axis, camera)
        assert np.ptp(pixels[:, 1]) > 1.5 * camera.height
        assert ((pixels[:, 1] >= 0) & (pixels[:, 1] < camera.height)).mean() > 0.2
    points, normals = _cylinder()
    assert _cameras_seeing(full, points, normals).min() >= 4
    seeing = _cameras_seeing(demo, points, normals)
    assert seeing.min() >= 1 and (seeing >= 2).mean() > 0.75  # 18 cameras: most of the body twice
    # lenses within the intended ranges; principal points near the centre
    dist = np.stack([c.dist for c in full])
    assert (dist[:, 0] >= -0.1).all() and (dist[:, 0] <= 0.05).all() and (np.abs(dist[:, 1]) <= 0.02).all()
    assert np.abs(dist[:, 2:4]).max() < 1e-3 and np.std(dist[:, 2:4]) > 2e-5
    principal = np.stack([c.K[:2, 2] for c in full])
    assert (np.abs(principal - [639.5, 359.5]) <= [12.8, 7.2]).all()
    # seeded
    assert all(a == b for a, b in zip(full, studio.studio_preset("studio", seed=3)))
    assert not all(a == b for a, b in zip(full, studio.studio_preset("studio", seed=4)))


def test_make_studio_scales_with_the_subject_and_keeps_the_image_upright():
    rig = studio.make_studio(8, rings=2, subject_height_m=1.9, subject_base=(1.0, 0.0, -2.0), seed=0, distortion=False)
    assert len(rig) == 8 and all(not c.dist.any() for c in rig)
    for camera in rig:
        head, feet = raster.project_points(np.array([[1.0, 1.9, -2.0], [1.0, 0.0, -2.0]]), camera)[0]
        assert head[1] < feet[1]  # up in the world is up in the image
        assert (np.array([head, feet]) >= 0).all() and (np.array([head, feet]) < [1280, 720]).all()
    with pytest.raises(ValueError):
        studio.make_studio(10, rings=[studio.Ring(4, 1.0, 3.0, 0.9, 2.0)])


def test_marker_pixel_size_helpers():
    assert studio.required_marker_side_px([0, 30, 45, 60]).tolist() == [16.0, 16.0, 20.0, 32.0]
    assert studio.required_marker_side_px(37.5) == pytest.approx(18.0)
    assert np.isinf(studio.required_marker_side_px(70.0))
    camera = distorted_camera()
    point = -camera.R.T @ camera.t + 2.5 * camera.R[2]  # 2.5 m straight ahead
    assert studio.marker_side_px(camera, 0.05, point[None])[0] == pytest.approx(math.sqrt(1100 * 1102) * 0.05 / 2.5)
    rig = studio.studio_preset("tiny", seed=0)
    sides = studio.min_marker_side_m(rig, 45.0)
    for camera, side in zip(rig, sides):
        depth = studio.subject_depth_m(camera)
        on_axis = -camera.R.T @ camera.t + depth * camera.R[2]
        assert math.hypot(on_axis[0], on_axis[2]) < 0.15  # the optical axis meets the subject's axis there (+ aim jitter)
        assert studio.marker_side_px(camera, side, on_axis[None])[0] == pytest.approx(20.0)
    assert studio.subject_marker_side_px(rig, 0.05) == pytest.approx(0.05 / sides * 20.0)
    assert 0.02 < sides.min() and sides.max() < 0.04  # the tiny rig's close-ups need 2-4 cm markers
    assert studio.min_marker_side_m(studio.studio_preset("studio", seed=0)).max() < 0.03  # zoomed: small ones do


# ----------------------------------------------------------------------------------------------- video


def _frames(n=6, size=(240, 320)):
    frames = []
    for i in range(n):
        frame = np.full(size + (3,), 30 + 15 * i, np.uint8)
        frame[20:220, 40:240] = 255  # the quiet zone a marker needs
        frame[40:200, 60:220] = cv2.cvtColor(cv2.aruco.generateImageMarker(ARUCO, 100 + i, 160), cv2.COLOR_GRAY2BGR)
        frames.append(frame)
    return frames


def test_ffv1_video_round_trip_is_lossless(tmp_path):
    frames = _frames()
    path = tmp_path / "cam000.mkv"
    assert video.write_video(path, iter(frames), fps=25) == 6
    source = video.open_video(path)
    assert (source.kind, source.frame_count, source.fps, source.width, source.height) == ("video", 6, 25.0, 320, 240)
    read = list(source)
    assert [i for i, _ in read] == list(range(6))
    assert all(np.array_equal(a, b) for (_, a), b in zip(read, frames))
    assert source.corrupt_frames == [] and source.truncated_at is None
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no partial file left


def test_mjpg_video_keeps_markers_readable(tmp_path):
    frames = _frames()
    path = tmp_path / "cam001.avi"
    video.write_video(path, frames, fps=30)
    read = list(video.iter_frames(path))
    assert len(read) == 6
    for (index, image), original in zip(read, frames):
        assert np.abs(image.astype(int) - original).mean() < 2.0
        found = detect(image)
        assert list(found) == [100 + index]


def test_truncated_video_ends_early_with_a_warning(tmp_path, capsys):
    path = tmp_path / "cam.mkv"
    video.write_video(path, _frames(10), fps=25)
    data = path.read_bytes()
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(data[: len(data) // 2])
    source = video.open_video(cut)
    indices = [i for i, _ in source]
    assert 0 < len(indices) < 10 and indices == list(range(len(indices)))
    assert source.truncated_at == len(indices)
    assert "ends after" in capsys.readouterr().err


def test_image_folder_reads_in_number_order_and_skips_corrupt_frames(tmp_path, capsys):
    frames = _frames(12)
    for i, frame in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"frame_{i}.png"), frame)
    (tmp_path / "frame_5.png").write_bytes(b"not a png")
    (tmp_path / "notes.txt").write_text("ignored")
    source = video.open_video(tmp_path, fps=50)
    assert (source.kind, source.frame_count, source.fps) == ("images", 12, 50)
    read = list(source)
    assert [i for i, _ in read] == [0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11]  # frame_10 after frame_9
    assert all(np.array_equal(image, frames[i]) for i, image in read)
    assert source.corrupt_frames == [5]
    assert "1 frame(s) could not be decoded" in capsys.readouterr().err


def test_unreadable_inputs_raise_input_errors(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        video.open_video(tmp_path / "missing.mkv")
    garbage = tmp_path / "garbage.mkv"
    garbage.write_bytes(b"\x00" * 4096)
    with pytest.raises(InputError, match="garbage.mkv"):
        video.open_video(garbage)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no images"):
        video.open_video(tmp_path / "empty")
    with pytest.raises(InputError, match="default codec"):
        video.write_video(tmp_path / "out.xyz", _frames(1), fps=25)
