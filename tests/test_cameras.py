"""Cameras: the projection model against OpenCV on real calibrations, and the calibration file formats.

Real files (tests/data/calibration, see SOURCE.md there): Pose2Sim's 4-camera Qualisys calibration
(TOML, Rodrigues rotations, 4 distortion coefficients) and OpenCV's ArUco tutorial camera files (YAML;
the ChArUco one has strong distortion, k2 = -1.09, k3 = 2.95). Other layouts are synthetic files written
here whose values are known.
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from soma_cli.body.rotations import axis_angle_to_matrix
from soma_cli.capture.camera_model import (
    Camera,
    CameraRig,
    camera_centres,
    distort_normalised,
    distortion_to_8,
    project,
    projection_matrices,
    undistort_normalised,
    undistort_points,
    world_to_camera,
)
from soma_cli.errors import InputError
from soma_cli.formats.cameras import (
    CAMERAS_JSON_FIELDS,
    FORMAT_DOC,
    cameras_from_json_dict,
    cameras_to_json_dict,
    load_cameras,
    save_cameras,
)

CALIBRATION = Path(__file__).resolve().parent / "data" / "calibration"
POSE2SIM = CALIBRATION / "Calib_qualisys.toml"
TUTORIAL_PARAMS = CALIBRATION / "tutorial_camera_params.yml"
TUTORIAL_CHARUCO = CALIBRATION / "tutorial_camera_charuco.yml"
CV_CONVERGED = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-15)


def pose2sim_tables() -> list[dict]:
    with open(POSE2SIM, "rb") as stream:
        document = tomllib.load(stream)
    return [document[key] for key in ("cam_01", "cam_02", "cam_03", "cam_04")]


def image_grid(width: int, height: int, n: int = 41) -> np.ndarray:
    """(n*n, 2) pixels covering the whole image, corners and borders included."""
    u, v = np.meshgrid(np.linspace(0, width - 1, n), np.linspace(0, height - 1, n))
    return np.stack([u.ravel(), v.ravel()], axis=-1)


def synthetic_camera(name="cam", dist=(0.0, 0.0, 0.0, 0.0), rvec=(0.1, -0.2, 0.05), t=(0.1, -0.2, 3.0),
                     K=((1000.0, 0.0, 640.0), (0.0, 1010.0, 360.0), (0.0, 0.0, 1.0)), size=(1280, 720), fps=None):
    return Camera(name=name, width=size[0], height=size[1], K=np.array(K), dist=np.array(dist),
                  R=axis_angle_to_matrix(np.array(rvec)), t=np.array(t), fps=fps)


def one_line_error_for(path: Path, excinfo) -> str:
    message = str(excinfo.value)
    assert "\n" not in message
    assert message.startswith(f"{path}:"), message
    return message


# --- projection against OpenCV ------------------------------------------------------------------


def test_pose2sim_calibration_loads_with_the_files_numbers():
    rig = load_cameras(POSE2SIM)
    tables = pose2sim_tables()
    assert rig.names == ["cam_01", "cam_02", "cam_03", "cam_04"]  # [metadata] is not a camera
    assert rig.up is None
    assert rig.sizes.tolist() == [[1088, 1920]] * 4
    for camera, table in zip(rig, tables):
        assert np.array_equal(camera.K, np.array(table["matrix"]))
        assert np.array_equal(camera.dist, np.array(table["distortions"]))
        assert np.array_equal(camera.t, np.array(table["translation"]))
        R_cv, _ = cv2.Rodrigues(np.array(table["rotation"]))
        assert np.max(np.abs(camera.R - R_cv)) < 1e-14
    assert rig.dist.shape == (4, 8) and not rig.dist[:, 4:].any()


def test_project_matches_cv2_project_points_on_pose2sim():
    rig = load_cameras(POSE2SIM)
    points = np.random.default_rng(0).uniform([-1, -1, 0], [1, 1, 2], (2000, 3))  # the lab volume, Z up
    pixels = project(points, rig.K, rig.dist, rig.R, rig.t)
    assert pixels.shape == (4, 2000, 2)
    inside = (pixels[..., 0] >= 0) & (pixels[..., 0] <= 1087) & (pixels[..., 1] >= 0) & (pixels[..., 1] <= 1919)
    assert inside.mean() > 0.6  # the comparison is over the image, not far outside it
    for c, table in enumerate(pose2sim_tables()):
        expected, _ = cv2.projectPoints(points, np.array(table["rotation"]), np.array(table["translation"]),
                                        np.array(table["matrix"]), np.array(table["distortions"]))
        assert np.max(np.abs(pixels[c] - expected[:, 0])) < 1e-6


def test_project_matches_cv2_for_5_and_8_coefficients_in_one_rig():
    dists = [(-0.12, 0.03, 0.001, -0.0015),
             (0.09, -0.2, 0.002, 0.001, 0.05),
             (0.3, -0.1, -0.001, 0.002, 0.02, 0.35, -0.08, 0.03)]
    cameras = [synthetic_camera(f"c{i}", dist=d, rvec=(0.1 * i, -0.2, 0.05 * i), t=(0.1 * i, -0.2, 3.0))
               for i, d in enumerate(dists)]
    rig = CameraRig(tuple(cameras))
    assert rig.dist.shape == (3, 8)
    points = np.random.default_rng(1).uniform([-1, -0.6, -0.5], [1, 0.6, 0.5], (1000, 3))
    pixels = project(points, rig.K, rig.dist, rig.R, rig.t)
    for c, camera in enumerate(cameras):
        rvec, _ = cv2.Rodrigues(camera.R)
        expected, _ = cv2.projectPoints(points, rvec, camera.t, camera.K, camera.dist)
        assert np.max(np.abs(pixels[c] - expected[:, 0])) < 1e-6
        own = project(points, camera.K[None], camera.dist[None], camera.R[None], camera.t[None])
        assert np.max(np.abs(own[0] - pixels[c])) < 1e-9  # 4/5/8 coefficients and their zero-padding agree


def test_project_takes_per_camera_points():
    rig = load_cameras(POSE2SIM)
    points = np.random.default_rng(2).uniform([-1, -1, 0], [1, 1, 2], (4, 50, 3))
    batched = project(points, rig.K, rig.dist, rig.R, rig.t)
    for c in range(4):
        alone = project(points[c], rig.K[c : c + 1], rig.dist[c : c + 1], rig.R[c : c + 1], rig.t[c : c + 1])
        assert np.array_equal(batched[c], alone[0])


def test_project_gives_nan_for_missing_points_and_points_behind_the_camera():
    rig = load_cameras(POSE2SIM)
    centres = camera_centres(rig.R, rig.t)
    axis0 = rig.R[0, 2]  # camera 0's viewing direction in the world
    points = np.array([
        [0.0, 0.0, 1.0],                   # in front of every camera
        [np.nan, 0.0, 1.0],                # missing
        centres[0] - 0.5 * axis0,          # behind camera 0
    ])
    pixels = project(points, rig.K, rig.dist, rig.R, rig.t)
    assert np.isfinite(pixels[:, 0]).all()
    assert np.isnan(pixels[:, 1]).all()
    assert np.isnan(pixels[0, 2]).all()
    depth_in_others = world_to_camera(points[2:3], rig.R[1:], rig.t[1:])[:, 0, 2]
    assert np.array_equal(np.isfinite(pixels[1:, 2, 0]), depth_in_others > 0)
    # exactly in the image plane (z = 0) of a camera at the origin
    at_origin = CameraRig((synthetic_camera(rvec=(0, 0, 0), t=(0, 0, 0), dist=(0.1, 0.0, 0.0, 0.0)),))
    plane = project(np.array([[0.3, 0.1, 0.0], [0.0, 0.0, 0.0], [0.2, 0.1, 1.0]]), at_origin.K, at_origin.dist,
                    at_origin.R, at_origin.t)
    assert np.isnan(plane[0, :2]).all() and np.isfinite(plane[0, 2]).all()


def test_undistort_points_matches_cv2_on_pose2sim_over_the_whole_image():
    rig = load_cameras(POSE2SIM)
    grid = image_grid(1088, 1920)
    pixels = np.broadcast_to(grid, (4,) + grid.shape)
    normalised = undistort_points(pixels, rig.K, rig.dist)
    undistorted_pixels = undistort_points(pixels, rig.K, rig.dist, output="pixels")
    for c, camera in enumerate(rig):
        expected = cv2.undistortPoints(grid[:, None, :], camera.K, camera.dist)[:, 0]
        assert np.max(np.abs(normalised[c] - expected)) * camera.K[0, 0] < 1e-6
        expected_pixels = cv2.undistortPoints(grid[:, None, :], camera.K, camera.dist, P=camera.K)[:, 0]
        assert np.max(np.abs(undistorted_pixels[c] - expected_pixels)) < 1e-6


def test_undistort_points_inverts_strong_distortion_up_to_the_image_corners():
    rig = load_cameras(TUTORIAL_CHARUCO)
    camera = rig[0]
    grid = image_grid(640, 480, 65)
    ours = undistort_points(grid[None], rig.K, rig.dist)[0]
    assert np.isfinite(ours).all()
    expected = cv2.undistortPoints(grid[:, None, :], camera.K, camera.dist, None, None, None, CV_CONVERGED)[:, 0]
    assert np.max(np.abs(ours - expected)) * camera.K[0, 0] < 1e-6
    # and it is the inverse of the forward model: projecting the rays back lands on the input pixels
    rays = np.concatenate([ours, np.ones((len(ours), 1))], axis=1)
    back = project(rays, rig.K, rig.dist, np.eye(3)[None], np.zeros((1, 3)))[0]
    assert np.max(np.abs(back - grid)) < 1e-9


def test_undistort_points_rational_model_matches_cv2():
    camera = synthetic_camera(dist=(0.3, -0.1, -0.001, 0.002, 0.02, 0.35, -0.08, 0.03))
    rig = CameraRig((camera,))
    grid = image_grid(1280, 720)
    ours = undistort_points(grid[None], rig.K, rig.dist)[0]
    expected = cv2.undistortPoints(grid[:, None, :], camera.K, camera.dist, None, None, None, CV_CONVERGED)[:, 0]
    assert np.max(np.abs(ours - expected)) * camera.K[0, 0] < 1e-6


def test_undistort_gives_nan_where_the_distortion_cannot_be_inverted():
    # k1 = -0.5: r_d = r - r^3/2 rises to its maximum 0.5443 at r = 0.8165, then folds back
    dist = np.array([[-0.5, 0.0, 0.0, 0.0]])
    distorted = np.array([[[0.5, 0.0], [0.6, 0.0], [np.nan, 0.1]]])
    undistorted = undistort_normalised(distorted, dist)
    roots = np.roots([-0.5, 0.0, 1.0, -0.5])
    first_root = min(r.real for r in roots if abs(r.imag) < 1e-12 and r.real > 0)
    assert abs(undistorted[0, 0, 0] - first_root) < 1e-12 and undistorted[0, 0, 1] == 0
    assert np.isnan(undistorted[0, 1]).all()  # beyond the fold: no undistorted point exists
    assert np.isnan(undistorted[0, 2]).all()


def test_skewed_intrinsics_round_trip():
    camera = synthetic_camera(K=((900.0, 3.5, 630.0), (0.0, 880.0, 350.0), (0.0, 0.0, 1.0)),
                              dist=(-0.2, 0.05, 0.001, -0.001, 0.01))
    rig = CameraRig((camera,))
    points = np.random.default_rng(3).uniform([-1, -0.5, -0.5], [1, 0.5, 0.5], (300, 3))
    pixels = project(points, rig.K, rig.dist, rig.R, rig.t)
    normalised = undistort_points(pixels, rig.K, rig.dist)
    camera_points = world_to_camera(points, rig.R, rig.t)
    assert np.max(np.abs(normalised - camera_points[..., :2] / camera_points[..., 2:])) < 1e-12
    pinhole = project(points, rig.K, np.zeros((1, 4)), rig.R, rig.t)
    assert np.max(np.abs(undistort_points(pixels, rig.K, rig.dist, output="pixels") - pinhole)) < 1e-9


def test_projection_matrices_are_the_pinhole_part():
    rig = load_cameras(POSE2SIM)
    P = projection_matrices(rig.K, rig.R, rig.t)
    assert P.shape == (4, 3, 4)
    assert np.allclose(P[:, :, :3], rig.K @ rig.R, rtol=0, atol=1e-9)
    points = np.random.default_rng(4).uniform([-1, -1, 0], [1, 1, 2], (100, 3))
    homogeneous = np.einsum("cij,nj->cni", P, np.concatenate([points, np.ones((100, 1))], axis=1))
    pinhole = project(points, rig.K, np.zeros((4, 4)), rig.R, rig.t)
    assert np.max(np.abs(homogeneous[..., :2] / homogeneous[..., 2:] - pinhole)) < 1e-9


def test_camera_centres_map_to_the_camera_origin():
    rig = load_cameras(POSE2SIM)
    centres = camera_centres(rig.R, rig.t)
    assert np.max(np.abs(np.einsum("cij,cj->ci", rig.R, centres) + rig.t)) < 1e-12
    assert np.all((centres[:, 2] > 1.5) & (centres[:, 2] < 2.2))  # phones on tripods, Z-up lab


def test_distortion_round_trip_and_padding():
    dist = np.array([[0.1, -0.05, 0.001, 0.002], [0.1, -0.05, 0.001, 0.002]])
    assert distortion_to_8(dist).shape == (2, 8)
    xy = np.random.default_rng(5).uniform(-0.4, 0.4, (2, 100, 2))
    assert np.max(np.abs(undistort_normalised(distort_normalised(xy, dist), dist) - xy)) < 1e-13
    with pytest.raises(ValueError):
        distortion_to_8(np.zeros((2, 6)))
    with pytest.raises(ValueError):
        project(np.zeros((5, 2)), np.eye(3)[None], np.zeros((1, 4)), np.eye(3)[None], np.zeros((1, 3)))


# --- the data model -----------------------------------------------------------------------------


def _rig_with_second_camera(**changes) -> CameraRig:
    good = synthetic_camera("cam_a")
    values = dict(name="cam_b", width=1280, height=720, K=good.K, dist=good.dist, R=good.R, t=good.t, fps=None)
    values.update(changes)
    return CameraRig((good, Camera(**values)), source="rig.json")


BAD_CAMERAS = {
    "nan in K": (dict(K=np.array([[1000, 0, np.nan], [0, 1000, 360], [0, 0, 1.0]])), "NaN"),
    "inf in t": (dict(t=np.array([0, np.inf, 3.0])), "NaN or infinite"),
    "negative focal": (dict(K=np.array([[-1000, 0, 640], [0, 1000, 360], [0, 0, 1.0]])), "positive"),
    "singular K": (dict(K=np.array([[0.0, 0, 640], [0, 1000, 360], [0, 0, 1.0]])), "positive"),
    "K bottom row": (dict(K=np.array([[1000, 0, 640], [0, 1000, 360], [0, 0.1, 1.0]])), "[0, 0, 1]"),
    "K shape": (dict(K=np.eye(3)[:2]), "shape"),
    "scaled R": (dict(R=np.eye(3) * (1 + 2e-6)), "not a rotation"),
    "reflection": (dict(R=np.diag([1.0, 1.0, -1.0])), "not a rotation"),
    "6 coefficients": (dict(dist=np.zeros(6)), "4, 5 or 8"),
    "t shape": (dict(t=np.zeros(4)), "shape"),
    "zero width": (dict(width=0), "width"),
    "float height": (dict(height=720.0), "height"),
    "negative fps": (dict(fps=-25.0), "fps"),
    "empty name": (dict(name=""), "name"),
    "duplicate name": (dict(name="cam_a"), "unique"),
}


@pytest.mark.parametrize("case", sorted(BAD_CAMERAS))
def test_rig_refuses_bad_camera_values(case):
    changes, expected = BAD_CAMERAS[case]
    with pytest.raises(InputError) as excinfo:
        _rig_with_second_camera(**changes)
    message = str(excinfo.value)
    label = "cam_a" if case == "duplicate name" else ("#1" if case == "empty name" else "cam_b")
    assert message.startswith(f"rig.json: camera {label}: "), message
    assert expected in message


def test_rig_accepts_rotation_within_tolerance_and_compares_exactly():
    R = synthetic_camera().R + np.random.default_rng(6).normal(0, 1e-8, (3, 3))
    rig = _rig_with_second_camera(R=R)
    assert rig == _rig_with_second_camera(R=R.copy())
    nudged = R.copy()
    nudged[0, 0] = np.nextafter(nudged[0, 0], 2.0)
    assert rig != _rig_with_second_camera(R=nudged)
    assert rig.index("cam_b") == 1 and rig.names == ["cam_a", "cam_b"]
    assert rig.K.shape == (2, 3, 3) and rig.R.shape == (2, 3, 3) and rig.t.shape == (2, 3)
    with pytest.raises(InputError, match="no cameras"):
        CameraRig(())


# --- calibration TOML variants ------------------------------------------------------------------


def _toml_matrix(matrix) -> str:
    return "[" + ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in matrix) + "]"


def _toml_vector(vector) -> str:
    return "[" + ", ".join(repr(float(v)) for v in vector) + "]"


def test_cameras_table_of_tables_with_matrix_rotations_caliscope_layout(tmp_path):
    cameras = {key: synthetic_camera(dist=(0.1, -0.2, 0.001, 0.002, 0.05), rvec=(0.3, 0.1 * i, -0.2),
                                     t=(0.5 * i, 0.1, 2.5)) for i, key in enumerate(["10", "0", "2", "1"])}
    text = ['[charuco]\ncolumns = 4\nrows = 5\ndictionary = "DICT_4X4_1000"\n']
    for key, camera in cameras.items():  # text order 10, 0, 2, 1
        text.append(f"[cameras.{key}]\ncam_id = {key}\nrotation_count = 0\nerror = 0.3\nignore = false\n"
                    f"size = [1280, 720]\nmatrix = {_toml_matrix(camera.K)}\n"
                    f"distortions = {_toml_vector(camera.dist)}\ntranslation = {_toml_vector(camera.t)}\n"
                    f"rotation = {_toml_matrix(camera.R)}\nverified_resolutions = [[640, 480], [1280, 720]]\n")
    path = tmp_path / "camera_array.toml"
    path.write_text("\n".join(text))
    rig = load_cameras(path)
    assert rig.names == ["0", "1", "2", "10"]  # named by table key, ordered numerically
    for name in rig.names:
        loaded, written = rig[rig.index(name)], cameras[name]
        for field in ("K", "dist", "R", "t"):
            assert np.array_equal(getattr(loaded, field), getattr(written, field))


def test_cam_n_tables_in_numeric_order_with_names_and_defaults(tmp_path):
    tables = pose2sim_tables()
    blocks = []
    for key, table, name in (("cam_10", tables[0], "ten"), ("cam_2", tables[1], None), ("cam_1", tables[2], "one")):
        name_line = f'name = "{name}"\n' if name else ""
        blocks.append(f"[{key}]\n{name_line}size = [1088, 1920]\nmatrix = {_toml_matrix(table['matrix'])}\n"
                      f"distortions = {_toml_vector(table['distortions'])}\n"
                      f"rotation = {_toml_vector(table['rotation'])}\ntranslation = {_toml_vector(table['translation'])}\n")
    blocks.append("[metadata]\nadjusted = false\nerror = 0.0\n")
    path = tmp_path / "calibration.toml"
    path.write_text("\n".join(blocks))
    rig = load_cameras(path)
    assert rig.names == ["one", "cam_2", "ten"]  # cam_1, cam_2, cam_10
    reference = load_cameras(POSE2SIM)
    assert rig[2].K.tolist() == reference[0].K.tolist() and np.array_equal(rig[2].R, reference[0].R)


def test_fisheye_refused_and_ignored_camera_skipped(tmp_path, capsys):
    original = POSE2SIM.read_text()
    fisheye = tmp_path / "fisheye.toml"
    fisheye.write_text(original.replace("fisheye = false", "fisheye = true", 1))
    with pytest.raises(InputError) as excinfo:
        load_cameras(fisheye)
    assert "camera cam_01: fisheye" in one_line_error_for(fisheye, excinfo)
    ignored = tmp_path / "ignored.toml"
    ignored.write_text(original.replace("fisheye = false", "fisheye = false\nignore = true", 1))
    assert load_cameras(ignored).names == ["cam_02", "cam_03", "cam_04"]
    assert "cam_01: skipped" in capsys.readouterr().err


def test_format_is_recognised_by_content_not_extension(tmp_path):
    reference = load_cameras(POSE2SIM)
    as_json = tmp_path / "calibration.json"
    as_json.write_bytes(POSE2SIM.read_bytes())
    assert load_cameras(as_json) == reference
    soma_as_toml = tmp_path / "cameras.toml"
    save_cameras(soma_as_toml, reference)
    assert load_cameras(soma_as_toml) == reference
    yaml_as_txt = tmp_path / "camera.txt"
    yaml_as_txt.write_bytes(TUTORIAL_CHARUCO.read_bytes())
    assert load_cameras(yaml_as_txt)[0].K.tolist() == load_cameras(TUTORIAL_CHARUCO)[0].K.tolist()


# --- OpenCV FileStorage ---------------------------------------------------------------------------


def test_opencv_tutorial_yaml_files():
    charuco = load_cameras(TUTORIAL_CHARUCO)
    camera = charuco[0]
    assert charuco.names == ["tutorial_camera_charuco"]
    assert (camera.width, camera.height) == (640, 480)
    assert camera.K[0, 0] == 4.5251072219637672e02 and camera.K[1, 2] == 2.7775155919135995e02
    assert camera.dist.tolist() == [1.2136925618707872e-01, -1.0854664722560681e00, 1.1786843796668460e-04,
                                    -4.6240686046485508e-04, 2.9542589406810080e00]
    assert np.array_equal(camera.R, np.eye(3)) and np.array_equal(camera.t, np.zeros(3))
    with pytest.raises(InputError) as excinfo:
        load_cameras(TUTORIAL_PARAMS)  # this file has no image size
    assert "image size" in one_line_error_for(TUTORIAL_PARAMS, excinfo)
    params = load_cameras(TUTORIAL_PARAMS, default_size=(640, 480))[0]
    assert (params.width, params.height) == (640, 480)
    assert params.K.tolist() == [[628.158, 0, 324.099], [0, 628.156, 260.908], [0, 0, 1]]
    assert params.dist.tolist() == [0.0995485, -0.206384, 0.00754589, 0.00336531, 0]


def _write_filestorage(path: Path, camera: Camera, dist: np.ndarray, rvec=None, tvec=None):
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("camera_name", camera.name)
    storage.write("image_width", camera.width)
    storage.write("image_height", camera.height)
    storage.write("camera_matrix", camera.K)
    storage.write("distortion_coefficients", dist.reshape(1, -1))
    if rvec is not None:
        storage.write("R", rvec.reshape(3, 1))
    if tvec is not None:
        storage.write("T", tvec.reshape(3, 1))
    storage.release()


@pytest.mark.parametrize("suffix", [".yml", ".xml", ".json"])
def test_opencv_filestorage_with_extrinsics(tmp_path, suffix):
    camera = synthetic_camera("side", dist=(0.3, -0.1, -0.001, 0.002, 0.02, 0.35, -0.08, 0.03),
                              rvec=(0.2, -0.4, 0.1), t=(0.3, 0.1, 2.0))
    rvec, _ = cv2.Rodrigues(camera.R)
    fourteen = np.concatenate([camera.dist, np.zeros(6)])  # thin prism and tilt terms all zero
    path = tmp_path / f"side{suffix}"
    _write_filestorage(path, camera, fourteen, rvec, camera.t)
    rig = load_cameras(path)
    loaded = rig[0]
    assert rig.names == ["side"] and loaded.dist.tolist() == camera.dist.tolist()
    points = np.random.default_rng(7).uniform(-0.5, 0.5, (200, 3))
    expected, _ = cv2.projectPoints(points, rvec, camera.t, camera.K, fourteen)
    assert np.max(np.abs(project(points, rig.K, rig.dist, rig.R, rig.t)[0] - expected[:, 0])) < 1e-6


def test_opencv_filestorage_problems(tmp_path):
    camera = synthetic_camera("solo")
    only_r = tmp_path / "only_r.yml"
    _write_filestorage(only_r, camera, camera.dist, rvec=np.zeros(3))
    with pytest.raises(InputError) as excinfo:
        load_cameras(only_r)
    assert "camera solo: R and T" in one_line_error_for(only_r, excinfo)
    broken = tmp_path / "broken.yml"
    broken.write_text("%YAML:1.0\ncamera_matrix: [1, 2\n")
    with pytest.raises(InputError) as excinfo:
        load_cameras(broken)
    assert "OpenCV could not read it" in one_line_error_for(broken, excinfo)
    thin_prism = tmp_path / "thin_prism.yml"
    _write_filestorage(thin_prism, camera, np.concatenate([camera.dist, np.zeros(4), [0.01, 0, 0, 0]]))
    with pytest.raises(InputError) as excinfo:
        load_cameras(thin_prism)
    assert "12 distortion coefficients" in one_line_error_for(thin_prism, excinfo)


# --- soma JSON: round trip, embedding, documentation -----------------------------------------------


def test_save_load_round_trip_is_exact(tmp_path):
    rig = load_cameras(POSE2SIM)
    path = tmp_path / "cameras.json"
    save_cameras(path, rig)
    loaded = load_cameras(path)
    assert loaded == rig and loaded.up is None and loaded.source == str(path)
    assert [(c.K.tobytes(), c.R.tobytes(), c.t.tobytes(), c.dist.tobytes()) for c in loaded] == \
           [(c.K.tobytes(), c.R.tobytes(), c.t.tobytes(), c.dist.tobytes()) for c in rig]
    assert not list(tmp_path.glob(".*partial"))


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
positive = st.floats(min_value=1e-3, max_value=1e7, allow_nan=False)


@st.composite
def rigs(draw):
    n_cameras = draw(st.integers(1, 4))
    cameras = []
    for index in range(n_cameras):
        n_dist = draw(st.sampled_from([4, 5, 8]))
        K = [[draw(positive), draw(finite), draw(finite)], [0.0, draw(positive), draw(finite)], [0.0, 0.0, 1.0]]
        rvec = np.array(draw(st.lists(st.floats(-3.1, 3.1), min_size=3, max_size=3)))
        cameras.append(Camera(
            name=draw(st.text(min_size=1, max_size=8).filter(str.strip)) + f"_{index}",
            width=draw(st.integers(1, 10**6)), height=draw(st.integers(1, 10**6)),
            K=np.array(K), dist=np.array(draw(st.lists(finite, min_size=n_dist, max_size=n_dist))),
            R=axis_angle_to_matrix(rvec), t=np.array(draw(st.lists(finite, min_size=3, max_size=3))),
            fps=draw(st.none() | positive),
        ))
    return CameraRig(tuple(cameras), up=draw(st.sampled_from([None, "y", "z"])))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rig=rigs())
def test_random_rigs_round_trip_exactly(tmp_path, rig):
    path = tmp_path / "random.json"
    save_cameras(path, rig)
    assert load_cameras(path) == rig
    embedded = json.loads(json.dumps(cameras_to_json_dict(rig), allow_nan=False))
    assert cameras_from_json_dict(embedded, "store.zarr") == rig


def test_embedded_dict_reports_its_source():
    document = cameras_to_json_dict(load_cameras(POSE2SIM))
    document["cameras"][1]["t"] = [0.0, 1.0]
    with pytest.raises(InputError, match=r'^shot.detections.zarr: camera cam_02: "t" must be a 3 array'):
        cameras_from_json_dict(document, "shot.detections.zarr")


def test_every_written_field_is_documented():
    document = cameras_to_json_dict(CameraRig((synthetic_camera(fps=25.0),), up="y"))
    documented = set()
    for line in CAMERAS_JSON_FIELDS.splitlines():
        if line and not line[0].isspace() and " " not in line:
            documented.add(line)
    written = {key for key in document}
    written |= {f"cameras[].{key}" for key in document["cameras"][0]}
    written |= {f"world.{key}" for key in document["world"]}
    assert written <= documented, written - documented
    assert [title for title, _ in FORMAT_DOC] == ["Cameras JSON", "Camera calibrations of other tools"]


# --- malformed files: one line naming the file and the camera ------------------------------------


def _soma_document() -> dict:
    return cameras_to_json_dict(load_cameras(POSE2SIM))


def _set(path_in_document, value):
    def change(document):
        target = document
        for key in path_in_document[:-1]:
            target = target[key]
        target[path_in_document[-1]] = value
        return document
    return change


def _delete(path_in_document):
    def change(document):
        target = document
        for key in path_in_document[:-1]:
            target = target[key]
        del target[path_in_document[-1]]
        return document
    return change


BAD_JSON = {
    "missing format": (_delete(["format"]), 'no "format"'),
    "other format": (_set(["format"], "soma-tracks"), "format is"),
    "newer version": (_set(["version"], 2), "newer"),
    "version as text": (_set(["version"], "1"), "version"),
    "no cameras": (_set(["cameras"], []), "non-empty"),
    "camera not an object": (_set(["cameras", 0], 7), "camera #0: must be an object"),
    "missing K": (_delete(["cameras", 0, "K"]), 'camera cam_01: missing "K"'),
    "K 2x3": (_set(["cameras", 0, "K"], [[1, 0, 0], [0, 1, 0]]), 'camera cam_01: "K" must be a 3x3'),
    "K text": (_set(["cameras", 1, "K", 0, 0], "1681"), 'camera cam_02: "K" must contain numbers'),
    "K NaN": (_set(["cameras", 1, "K", 0, 0], float("nan")), "camera cam_02: \"K\" has NaN"),
    "huge integer": (_set(["cameras", 2, "t", 0], 10**400), "camera cam_03: \"t\" has a number too large"),
    "6 coefficients": (_set(["cameras", 3, "dist"], [0.0] * 6), "camera cam_04: 6 distortion coefficients"),
    "R not a rotation": (_set(["cameras", 0, "R"], [[1.001, 0, 0], [0, 1, 0], [0, 0, 1]]), "camera cam_01: R is not"),
    "size zero": (_set(["cameras", 0, "size"], [0, 1920]), "camera cam_01: \"size\" must be two positive"),
    "size one number": (_set(["cameras", 0, "size"], 1088), "camera cam_01: \"size\" must be [width, height]"),
    "duplicate names": (_set(["cameras", 1, "name"], "cam_01"), "camera cam_01: the name is used by two"),
    "name not text": (_set(["cameras", 1, "name"], 5), "camera #1: \"name\" must be a non-empty string"),
    "fps negative": (_set(["cameras", 0, "fps"], -1), "camera cam_01: fps"),
    "millimetres": (_set(["world", "units"], "mm"), "metres"),
    "x up": (_set(["world", "up"], "x"), "world up"),
    "world text": (_set(["world"], "z-up"), '"world" must be an object'),
}


@pytest.mark.parametrize("case", sorted(BAD_JSON))
def test_malformed_soma_json(tmp_path, case):
    change, expected = BAD_JSON[case]
    path = tmp_path / "cameras.json"
    path.write_text(json.dumps(change(_soma_document())))
    with pytest.raises(InputError) as excinfo:
        load_cameras(path)
    assert expected in one_line_error_for(path, excinfo)


def test_unknown_json_fields_are_ignored(tmp_path):
    document = _soma_document()
    document["comment"] = "studio A"
    document["cameras"][0]["serial"] = "X123"
    path = tmp_path / "cameras.json"
    path.write_text(json.dumps(document))
    assert load_cameras(path) == load_cameras(POSE2SIM)


BAD_TEXT = {
    "broken JSON": ('{"format": "soma-cameras",\n "version": 1,,}', "cameras.json:2: not valid JSON"),
    "broken TOML": ("[cam_01]\nsize = [1088, 1920\n", "not soma cameras JSON, OpenCV YAML, or valid TOML"),
    "no camera tables": ("[metadata]\nadjusted = false\n", "no camera tables"),
    "cameras not a table": ("cameras = 3\n", '"cameras" must be a table'),
    "missing rotation": (POSE2SIM.read_text().replace("rotation = [ 1.34975875, 1.5963809099999993, "
                                                      "-1.1983285799999999]\n", ""),
                         'camera cam_02: missing "rotation"'),
    "rotation of 4": (POSE2SIM.read_text().replace("rotation = [ 1.34975875,", "rotation = [ 0.0, 1.34975875,"),
                      'camera cam_02: "rotation" must be a Rodrigues vector'),
    "matrix as text": (POSE2SIM.read_text().replace("[ 1681.244873046875,", '[ "1681.244873046875",'),
                       'camera cam_01: "matrix" must contain numbers'),
    "half pixel size": (POSE2SIM.read_text().replace("size = [ 1088.0, 1920.0]", "size = [ 1088.5, 1920.0]", 1),
                        'camera cam_01: "size" must be two positive whole numbers'),
    "nan translation": (POSE2SIM.read_text().replace("translation = [ 0.3211048899999996,", "translation = [ nan,"),
                        'camera cam_01: "translation" has NaN'),
    "binary": ("\udcff", "not a text file"),
}


@pytest.mark.parametrize("case", sorted(BAD_TEXT))
def test_malformed_files(tmp_path, case):
    text, expected = BAD_TEXT[case]
    path = tmp_path / ("cameras.json" if case == "broken JSON" else "calibration.toml")
    path.write_bytes(text.encode("utf-8", errors="surrogateescape"))
    with pytest.raises(InputError) as excinfo:
        load_cameras(path)
    assert expected in one_line_error_for(path, excinfo)


def test_missing_file_and_directory(tmp_path):
    for path, expected in ((tmp_path / "nope.json", "no such file"), (tmp_path, "is a directory")):
        with pytest.raises(InputError) as excinfo:
            load_cameras(path)
        assert expected in one_line_error_for(path, excinfo)


# --- fuzzing: every input loads or is an InputError, nothing else ---------------------------------

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=6),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=5), children, max_size=4),
    max_leaves=10,
)
near_valid = st.sampled_from([[1.0, 2.0, 3.0], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [1088, 1920],
                              [0.0, 0.0, 0.0, 0.0, 0.0], "cam_01", 1, -1.5, [], {}])


def _paths(value, prefix=()):
    yield prefix
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _paths(item, prefix + (key,))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from _paths(item, prefix + (index,))


def _mutate(data, document):
    for _ in range(data.draw(st.integers(1, 3))):
        paths = [p for p in _paths(document) if p]
        if not paths:
            break
        path = data.draw(st.sampled_from(paths))
        parent = document
        for key in path[:-1]:
            parent = parent[key]
        if data.draw(st.booleans()) and isinstance(parent, dict):
            del parent[path[-1]]
        else:
            parent[path[-1]] = copy.deepcopy(data.draw(json_values | near_valid))  # near_valid's lists are shared
    return document


def _corrupt_text(data, text: str) -> str:
    choice = data.draw(st.integers(0, 3))
    if choice == 1:
        return text[: data.draw(st.integers(0, len(text)))]
    if choice == 2:
        position = data.draw(st.integers(0, len(text)))
        return text[:position] + data.draw(st.text(min_size=1, max_size=3)) + text[position:]
    return text


def _loads_or_input_error(path: Path):
    try:
        rig = load_cameras(path)
    except InputError as error:
        message = str(error)
        assert "\n" not in message and message.startswith(f"{path}:"), message
        return None
    assert isinstance(rig, CameraRig) and len(rig) >= 1
    return rig


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_fuzz_json_loader(fuzz_dir, data):
    document = _mutate(data, _soma_document())
    text = _corrupt_text(data, json.dumps(document))
    path = fuzz_dir / "fuzz.json"
    path.write_bytes(text.encode("utf-8", errors="surrogatepass"))
    _loads_or_input_error(path)


def _toml_value(value) -> str | None:
    """A tiny TOML writer for the fuzzer (None has no TOML form: such entries are dropped)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value == math.inf else "-inf" if value == -math.inf
                                                  else repr(value))
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        items = [_toml_value(item) for item in value]
        return "[" + ", ".join(item for item in items if item is not None) + "]"
    if isinstance(value, dict):
        items = [(json.dumps(key), _toml_value(item)) for key, item in value.items()]
        return "{" + ", ".join(f"{key} = {item}" for key, item in items if item is not None) + "}"
    return None


def _toml_document(document: dict) -> str:
    scalars = [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in document.items()
               if not isinstance(v, dict) and _toml_value(v) is not None]
    tables = []
    for key, table in document.items():
        if isinstance(table, dict):
            lines = [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in table.items() if _toml_value(v) is not None]
            tables.append(f"[{json.dumps(key)}]\n" + "\n".join(lines))
    return "\n".join(scalars) + "\n\n" + "\n\n".join(tables) + "\n"


def test_toml_fuzz_writer_reproduces_the_real_file():
    with open(POSE2SIM, "rb") as stream:
        document = tomllib.load(stream)
    assert tomllib.loads(_toml_document(document)) == document


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_fuzz_toml_loader(fuzz_dir, data):
    with open(POSE2SIM, "rb") as stream:
        document = tomllib.load(stream)
    if data.draw(st.booleans()):  # the [cameras] table-of-tables layout
        document = {"cameras": {key.removeprefix("cam_"): table for key, table in document.items()}}
    text = _corrupt_text(data, _toml_document(_mutate(data, document)))
    path = fuzz_dir / "fuzz.toml"
    path.write_bytes(text.encode("utf-8", errors="surrogatepass"))
    _loads_or_input_error(path)
