"""soma calibrate: intrinsics on real photos (Pose2Sim's checkerboard, OpenCV's ChArUco tutorial), intrinsics and
bundle adjustment on synthetic views of a board through known cameras, the calibration writers, and caliscope's
cam_N videos matched to [cameras.N] by soma detect."""

from __future__ import annotations

import json
import re
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest

from soma_cli.body.rotations import axis_angle_to_matrix
from soma_cli.capture import calibration as core
from soma_cli.capture.camera_model import Camera, CameraRig, camera_centres, project
from soma_cli.errors import InputError
from soma_cli.formats.cameras import WRITE_FORMATS, load_cameras, save_cameras_as

from conftest import run_soma

DATA = Path(__file__).resolve().parent / "data"
PHOTOS = DATA / "calibration-photos"
POSE2SIM_INTRINSICS = PHOTOS / "pose2sim-intrinsics-cam01"
CHARUCO_TUTORIAL = PHOTOS / "opencv-charuco-tutorial"
QUALISYS = DATA / "calibration" / "Calib_qualisys.toml"
TUTORIAL_CHARUCO_YML = DATA / "calibration" / "tutorial_camera_charuco.yml"
POSE2SIM_BOARD = ("--board", "checkerboard", "--squares", "5x8", "--square-size", "0.06")
TUTORIAL_BOARD = ("--squares", "5x7", "--square-size", "0.04", "--marker-size", "0.02", "--dictionary", "DICT_6X6_250")


def one_error_line(result) -> str:
    assert result.returncode == 2, (result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("soma: error: "), result.stderr
    assert result.stdout == ""
    return lines[0]


# --- real photos ---------------------------------------------------------------------------------------


def test_pose2sim_checkerboard_photos_give_qualisys_focal_length(tmp_path):
    """Pose2Sim's 7 photos of a 4x7-corner, 60 mm checkerboard by camera cam_01: the focal length is within
    2% of the Qualisys calibration of the same camera (measured: fx 1671.5, fy 1671.4 against 1681.2, 1681.1:
    -0.6%). The principal point differs by ~32 px in x and ~15 px in y: six photos of one board near the
    image centre pin it down poorly (the Qualisys one comes from a wand calibration of the whole volume)."""
    out = tmp_path / "cam01.json"
    result = run_soma("calibrate", POSE2SIM_INTRINSICS, *POSE2SIM_BOARD, "--distortion", "4", "-o", out)
    assert result.returncode == 0, result.stderr
    manifest = json.loads(result.stdout)
    assert manifest["kind"] == "cameras" and manifest["cameras"] == 1 and manifest["extrinsics"] is False
    assert manifest["per_camera"][0]["views"] == 6  # cam01_02_int.jpg: the board is not found
    assert manifest["rms_px"] < 0.3
    rig = load_cameras(out)
    qualisys = load_cameras(QUALISYS)[0]
    assert (rig[0].width, rig[0].height) == (qualisys.width, qualisys.height) == (1088, 1920)
    for axis in (0, 1):
        assert abs(rig[0].K[axis, axis] / qualisys.K[axis, axis] - 1) < 0.02
    assert np.all(np.abs(rig[0].K[:2, 2] - qualisys.K[:2, 2]) < 40)
    assert re.search(r"^pose2sim-intrinsics-cam01 +1088x1920 +6 +0\.21\d +1671\.\d\d", result.stderr, re.M)  # the table


def test_opencv_tutorial_charuco_photos_are_refused_as_degenerate():
    """OpenCV's four ChArUco calibration photos show the board tilted the same way (~23 deg) in all four: the
    focal length is then undetermined (OpenCV's own calibration of them, tutorial_camera_charuco.yml, has
    fx 452.5 where the tutorials' camera parameters have 628.2). soma refuses them in one line."""
    line = one_error_line(run_soma("calibrate", CHARUCO_TUTORIAL, *TUTORIAL_BOARD, "-o", "unused.json"))
    assert "degenerate poses" in line and "camera opencv-charuco-tutorial" in line
    peer = load_cameras(TUTORIAL_CHARUCO_YML)[0].K[0, 0]
    reference = 628.158  # tutorial_camera_params.yml, the same camera
    assert abs(peer / reference - 1) > 0.2


def test_charuco_corners_found_on_the_tutorial_photos():
    board = core.Board("charuco", (5, 7), 0.04, 0.02, "DICT_6X6_250")
    import cv2

    detector = core.BoardDetector(board)
    pixels = np.stack([detector.detect(cv2.imread(str(path))) for path in sorted(CHARUCO_TUTORIAL.glob("*.jpg"))])
    assert pixels.shape == (4, 24, 2)
    assert np.isfinite(pixels).all()  # every inner corner of every photo
    assert core.usable_views(board, pixels).all()
    # the same intrinsics as OpenCV's calibration of these photos, within the degenerate data's spread
    core_result = _calibrate_unchecked(board, pixels, (640, 480))
    peer = load_cameras(TUTORIAL_CHARUCO_YML)[0]
    assert abs(core_result.K[0, 0] / peer.K[0, 0] - 1) < 0.03
    assert core_result.rms < 0.25  # OpenCV's: 0.182 px


def _calibrate_unchecked(board, pixels, size):
    original = core._check_tilts
    core._check_tilts = lambda rvecs, camera: None
    try:
        return core.calibrate_intrinsics(board, pixels, size)
    finally:
        core._check_tilts = original


def test_board_never_found_is_one_line(tmp_path):
    line = one_error_line(run_soma("calibrate", POSE2SIM_INTRINSICS, "--board", "checkerboard", "--squares", "6x8",
                                   "--square-size", "0.06", "-o", tmp_path / "x.json"))
    assert "camera pose2sim-intrinsics-cam01: the board was not found in any of its 7 frames" in line
    assert "--inverted" in line
    assert not (tmp_path / "x.json").exists()


@pytest.mark.parametrize("options, message", [
    (("--squares", "5by7", "--square-size", "0.04", "--marker-size", "0.02"), "--squares must be WxH"),
    (("--squares", "5x7", "--square-size", "0.04"), "needs its marker size"),
    (("--squares", "5x7", "--square-size", "0.04", "--marker-size", "0.05"), "smaller than the square"),
    (("--squares", "5x7", "--square-size", "0.04", "--marker-size", "0.02", "--dictionary", "DICT_9X9"),
     "not an OpenCV dictionary"),
    (("--squares", "30x30", "--square-size", "0.04", "--marker-size", "0.02", "--dictionary", "DICT_4X4_50"),
     "has 50 markers"),
    (("--squares", "5x7", "--square-size", "0.04", "--marker-size", "0.02", "--format", "json"), "--format must be"),
    (("--squares", "5x7", "--square-size", "0.04", "--marker-size", "0.02", "--fix-intrinsics"), "needs --intrinsics"),
])
def test_bad_options_are_one_line(tmp_path, options, message):
    assert message in one_error_line(run_soma("calibrate", CHARUCO_TUTORIAL, *options, "-o", tmp_path / "x.json"))


def test_extrinsics_with_a_checkerboard_are_refused(tmp_path):
    for name in ("cam_a", "cam_b"):
        shutil.copytree(POSE2SIM_INTRINSICS, tmp_path / name)
    line = one_error_line(run_soma("calibrate", tmp_path / "cam_a", tmp_path / "cam_b", *POSE2SIM_BOARD,
                                   "-o", tmp_path / "x.json"))
    assert "extrinsics need a ChArUco board" in line


def test_existing_output_needs_force(tmp_path):
    out = tmp_path / "cameras.json"
    out.write_text("{}")
    assert "--force" in one_error_line(run_soma("calibrate", POSE2SIM_INTRINSICS, *POSE2SIM_BOARD, "-o", out))
    assert out.read_text() == "{}"


# --- synthetic views through known cameras -------------------------------------------------------------


def look_at(centre, target, up=(0.0, 0.0, 1.0)):
    """World -> camera (R, t) of a camera at `centre` looking at `target` (x right, y down)."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ centre


def synthetic_views(n_cameras=6, n_frames=200, noise_px=0.3, seed=0, board=None, size=(1280, 720)):
    """A ring of cameras around a board waved through the volume; its corners projected through the true
    cameras with Gaussian pixel noise. A camera sees a view when the board faces it (its printed side
    towards the camera, at least ~12 deg off edge-on) and at least 6 corners fall inside the image.
    -> (board, size, truth CameraRig, observations (C, F, N, 2) NaN = not seen, board R (F, 3, 3), t (F, 3))."""
    rng = np.random.default_rng(seed)
    board = board or core.Board("charuco", (9, 6), 0.1, 0.075, "DICT_4X4_50")
    cameras = []
    for c in range(n_cameras):
        angle = 2 * np.pi * c / n_cameras
        centre = np.array([3.0 * np.cos(angle), 3.0 * np.sin(angle), 1.5 + 0.3 * (c % 2)])
        R, t = look_at(centre, (0.0, 0.0, 1.0))
        f = 900.0 + 40 * c
        K = np.array([[f, 0, size[0] / 2 + 5 * c], [0, f * 1.001, size[1] / 2 - 4 * c], [0, 0, 1]])
        cameras.append(Camera(name=f"cam_{c}", width=size[0], height=size[1], K=K,
                              dist=np.array([-0.12 + 0.01 * c, 0.05, 0.0005, -0.0003, 0.0]), R=R, t=t))
    rig = CameraRig(tuple(cameras))
    points = board.object_points()
    observations = np.full((n_cameras, n_frames, board.n_corners, 2), np.nan)
    frame_R, frame_t = np.empty((n_frames, 3, 3)), np.empty((n_frames, 3))
    for f in range(n_frames):
        position = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(0.7, 1.6)])
        R_board = (axis_angle_to_matrix(np.array([0.0, 0.0, rng.uniform(0, 2 * np.pi)]))
                   @ axis_angle_to_matrix(np.array([np.pi / 2 + rng.normal(0, 0.4), 0.0, 0.0]))
                   @ axis_angle_to_matrix(np.array([0.0, 0.0, rng.normal(0, 0.5)])))
        t_board = position - R_board @ points.mean(axis=0)
        world = points @ R_board.T + t_board
        pixels = project(world, rig.K, rig.dist, rig.R, rig.t)
        depth = (np.einsum("cij,nj->cni", rig.R, world) + rig.t[:, None])[..., 2]
        for c, centre in enumerate(camera_centres(rig.R, rig.t)):
            towards = world.mean(axis=0) - centre
            facing = R_board[:, 2] @ towards > 0.2 * np.linalg.norm(towards)
            inside = ((pixels[c] > 0) & (pixels[c] < np.array(size))).all(axis=1) & (depth[c] > 0)
            if facing and inside.sum() >= core.MIN_VIEW_CORNERS:
                seen = pixels[c] + rng.normal(0, noise_px, pixels[c].shape)
                seen[~inside] = np.nan
                observations[c, f] = seen
        frame_R[f], frame_t[f] = R_board, t_board
    return board, size, rig, observations, frame_R, frame_t


def rotation_error_deg(A, B):
    return np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1)))


def calibrate_synthetic(board, size, rig, observations, fixed=None):
    names = rig.names
    if fixed is None:
        intrinsics = [core.calibrate_intrinsics(board, observations[c], size, camera=names[c]) for c in range(len(rig))]
        K, dist = np.stack([i.K for i in intrinsics]), np.stack([i.dist for i in intrinsics])
    else:
        K, dist = fixed.K.copy(), fixed.dist[:, :5].copy()
    board_R, board_t, _ = core.board_poses(board, observations, K, dist)
    R, t, frame_R, frame_t = core.initial_rig(board_R, board_t, names)
    return core.bundle_adjust(board, observations, K, dist, R, t, frame_R, frame_t, fix_intrinsics=fixed is not None)


def test_bundle_adjustment_recovers_known_cameras():
    """Six cameras, 200 frames, 0.3 px noise: focal lengths within 0.5%, principal points within 2 px,
    camera centres within 5 mm and orientations within 0.1 deg (the rig aligned rigidly to the truth),
    reprojection RMS within 20% of the noise's (0.3 sqrt 2 px); in the world of the board at the frame most
    cameras see, which adds the error of that one board pose, within 10 mm and 0.2 deg."""
    board, size, truth, observations, frame_R, frame_t = synthetic_views()
    seen = np.isfinite(observations[..., 0]).any(axis=-1)
    assert seen.sum(axis=1).min() >= 30  # every camera sees the board in >= 30 frames
    result = calibrate_synthetic(board, size, truth, observations)
    assert result.iterations < 50
    expected_rms = 0.3 * np.sqrt(2)
    assert abs(result.rms / expected_rms - 1) < 0.2
    assert np.all(np.abs(result.camera_rms / expected_rms - 1) < 0.2)
    assert np.array_equal(result.camera_views, seen.sum(axis=1))
    # the rig against the truth: the estimate (in camera 0's frame) moved onto the truth by the rigid motion
    # that best maps its camera centres onto the true ones (Kabsch)
    centres, centres_true = camera_centres(result.R, result.t), camera_centres(truth.R, truth.t)
    mean, mean_true = centres.mean(axis=0), centres_true.mean(axis=0)
    u, _s, vt = np.linalg.svd((centres_true - mean_true).T @ (centres - mean))
    align = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt  # estimate -> truth
    for c in range(len(truth)):
        assert abs(result.K[c, 0, 0] / truth.K[c, 0, 0] - 1) < 0.005
        assert abs(result.K[c, 1, 1] / truth.K[c, 1, 1] - 1) < 0.005
        assert np.all(np.abs(result.K[c, :2, 2] - truth.K[c, :2, 2]) < 2.0)
        assert np.linalg.norm(align @ (centres[c] - mean) + mean_true - centres_true[c]) < 0.005
        assert rotation_error_deg(result.R[c] @ align.T, truth.R[c]) < 0.1
    # the world of the board at the frame most cameras see: its error is that of one board pose
    frame = int(np.argmax(seen.sum(axis=0)))
    origin = board.object_points()[0]
    R, t = core.board_world(result.R, result.t, result.frame_R, result.frame_t, frame, origin)
    R_true, t_true = core.board_world(truth.R, truth.t, frame_R, frame_t, frame, origin)
    for c in range(len(truth)):
        assert np.linalg.norm(camera_centres(R, t)[c] - camera_centres(R_true, t_true)[c]) < 0.01
        assert rotation_error_deg(R[c], R_true[c]) < 0.2


def test_bundle_adjustment_with_fixed_true_intrinsics_keeps_them():
    board, size, truth, observations, _frame_R, _frame_t = synthetic_views(n_cameras=4, n_frames=80, seed=3)
    result = calibrate_synthetic(board, size, truth, observations, fixed=truth)
    assert np.array_equal(result.K, truth.K) and np.array_equal(result.dist, truth.dist[:, :5])
    # relative poses against camera 0 (the gauge), so no world alignment is involved
    for c in range(1, len(truth)):
        relative = result.R[c] @ result.R[0].T
        relative_true = truth.R[c] @ truth.R[0].T
        assert rotation_error_deg(relative, relative_true) < 0.1
        baseline = camera_centres(result.R, result.t)[c] - camera_centres(result.R, result.t)[0]
        baseline_true = camera_centres(truth.R, truth.t)[c] - camera_centres(truth.R, truth.t)[0]
        assert np.linalg.norm(result.R[0] @ baseline - truth.R[0] @ baseline_true) < 0.005


def test_world_frame_is_the_board_at_the_origin_frame():
    """board_world: the board's first inner corner at the origin, its rows along x, z out of its face."""
    board, _size, truth, _obs, frame_R, frame_t = synthetic_views(n_cameras=2, n_frames=3, seed=1)
    origin = board.object_points()[0]
    R, t = core.board_world(truth.R, truth.t, frame_R, frame_t, 1, origin)
    corners_world = board.object_points() @ frame_R[1].T + frame_t[1]
    in_camera = np.einsum("ij,nj->ni", truth.R[0], corners_world) + truth.t[0]
    # the same camera points from the new world's coordinates of the corners
    columns, _rows = board.corner_grid
    new_world = in_camera @ R[0] - R[0].T @ t[0]  # x = R^T (x_cam - t)
    assert np.allclose(new_world[0], 0, atol=1e-12)
    assert np.allclose(new_world[:, 2], 0, atol=1e-12)
    step = new_world[1] - new_world[0]
    assert np.allclose(step, [board.square_size, 0, 0], atol=1e-12)
    assert np.allclose(new_world[columns] - new_world[0], [0, -board.square_size, 0], atol=1e-12)
    face = -frame_R[1][:, 2]  # out of the printed face, in the old world
    assert np.allclose(R[0] @ [0, 0, 1], truth.R[0] @ face, atol=1e-12)


def test_a_camera_sharing_too_few_frames_is_one_line():
    board, size, truth, observations, _fr, _ft = synthetic_views(n_cameras=3, n_frames=80, seed=2)
    seen = np.isfinite(observations[..., 0]).any(axis=-1)
    lonely = observations.copy()
    lonely[2, seen[0] | seen[1]] = np.nan  # camera 2 keeps only frames the others do not see
    assert np.isfinite(lonely[2]).any()
    board_R, board_t, _ = core.board_poses(board, lonely, truth.K, truth.dist[:, :5])
    with pytest.raises(core.CalibrationError, match="camera cam_2: too few shared views"):
        core.initial_rig(board_R, board_t, truth.names)
    never = observations.copy()
    never[1] = np.nan
    board_R, board_t, _ = core.board_poses(board, never, truth.K, truth.dist[:, :5])
    with pytest.raises(core.CalibrationError, match="camera cam_1: the board was never found"):
        core.initial_rig(board_R, board_t, truth.names)


def test_views_of_one_angle_are_degenerate():
    board, size, truth, observations, _fr, _ft = synthetic_views(n_cameras=1, n_frames=40, seed=4)
    # the same board pose, shifted in the image: no change of angle
    one = observations[0][np.isfinite(observations[0, :, :, 0]).any(axis=1)][:1]
    shifted = np.concatenate([one + [dx, dy] for dx in (-60, 0, 60) for dy in (-40, 40)])
    with pytest.raises(core.CalibrationError, match="degenerate poses"):
        core.calibrate_intrinsics(board, shifted, size, camera="cam_0")
    with pytest.raises(core.CalibrationError, match="found in 1 frame"):
        core.calibrate_intrinsics(board, one, size, camera="cam_0")


def test_view_selection_covers_the_image():
    size = (1000, 1000)
    corners = np.stack(np.meshgrid(np.arange(4) * 20.0, np.arange(4) * 20.0), axis=-1).reshape(-1, 2)
    centre = np.repeat((corners + 470)[None], 20, axis=0)  # 20 views in the middle
    edges = np.stack([corners + [x, y] for x in (20, 900) for y in (20, 900)])  # 4 views in the corners
    pixels = np.concatenate([centre, edges])
    chosen = core.select_views(pixels, size, 5)
    assert set(chosen) >= {20, 21, 22, 23} and len(chosen) == 5
    assert np.array_equal(core.select_views(pixels[:3], size, 5), [0, 1, 2])


# --- the writers ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("output_format", WRITE_FORMATS)
def test_writers_read_back_identically(tmp_path, output_format):
    rig = load_cameras(QUALISYS)
    rig = CameraRig(tuple(Camera(name=c.name, width=c.width, height=c.height, K=c.K,
                                 dist=np.append(c.dist, 0.01 * i) if i % 2 else c.dist, R=c.R, t=c.t,
                                 fps=60.0) for i, c in enumerate(rig)), up=None)
    path = tmp_path / "calibration.out"
    save_cameras_as(path, rig, output_format, errors=[0.1, 0.2, 0.3, 0.4])
    back = load_cameras(path)
    if output_format == "caliscope":
        assert back.names == ["1", "2", "3", "4"]  # caliscope's cameras are numbered ports
        table = tomllib.loads(path.read_text())["cameras"]
        assert [table[k]["port"] for k in ("1", "2", "3", "4")] == [1, 2, 3, 4]
        assert table["3"]["error"] == 0.3 and table["1"]["ignore"] is False
    else:
        assert back.names == rig.names
    for written, read in zip(rig, back):
        assert (read.width, read.height, read.fps) == (written.width, written.height, written.fps)
        for field in ("K", "dist", "t"):
            assert np.array_equal(getattr(read, field), getattr(written, field))
        if output_format in ("soma", "caliscope"):
            assert np.array_equal(read.R, written.R)
        else:  # a Rodrigues vector
            assert np.max(np.abs(read.R - written.R)) < 1e-14
    if output_format == "aniposelib":
        document = tomllib.loads(path.read_text())
        assert list(document) == ["cam_0", "cam_1", "cam_2", "cam_3", "metadata"]
    if output_format == "pose2sim":
        document = tomllib.loads(path.read_text())
        assert document["cam_01"]["fisheye"] is False and len(document["cam_01"]["rotation"]) == 3


# --- recording layouts: caliscope ----------------------------------------------------------------------


def caliscope_rig(names, size=(640, 480)):
    return CameraRig(tuple(Camera(name=n, width=size[0], height=size[1], K=[[500, 0, 320], [0, 500, 240], [0, 0, 1]],
                                  dist=np.zeros(5), R=np.eye(3), t=[0.1 * i, 0, 0]) for i, n in enumerate(names)))


def test_caliscope_video_names_match_numbered_cameras():
    from soma_cli.formats.recording import match_cameras

    rig = caliscope_rig(["0", "1", "2", "3"])
    assert match_cameras(["cam_2", "cam_0", "cam_3", "cam_1"], rig, "camera_array.toml") == [2, 0, 3, 1]
    assert match_cameras(["port_1", "CAM-03"], rig, "camera_array.toml") == [1, 3]
    with pytest.raises(InputError, match="has no camera 'cam_4' \\(its cameras: 0, 1, 2, 3\\)"):
        match_cameras(["cam_4"], rig, "camera_array.toml")
    with pytest.raises(InputError, match="has no camera 'cam_0_1'"):
        match_cameras(["cam_0_1"], rig, "camera_array.toml")
    # names that are not bare numbers are not matched by number alone
    with pytest.raises(InputError, match="has no camera 'cam_1'"):
        match_cameras(["cam_1"], caliscope_rig(["left1", "right2"]), "calibration.toml")


def test_detect_on_a_caliscope_layout_without_renaming(tmp_path):
    """caliscope's recording: videos (here image folders) cam_0, cam_1 and camera_array.toml with
    [cameras.0], [cameras.1]: soma detect matches them as they are; a camera the file lacks is one line."""
    tutorial = load_cameras(TUTORIAL_CHARUCO_YML)[0]
    rig = CameraRig(tuple(Camera(name=f"cam_{i}", width=640, height=480, K=tutorial.K, dist=tutorial.dist,
                                 R=np.eye(3), t=[0.2 * i, 0, 0]) for i in range(2)))
    save_cameras_as(tmp_path / "camera_array.toml", rig, "caliscope")
    assert load_cameras(tmp_path / "camera_array.toml").names == ["0", "1"]
    recording = tmp_path / "recording"
    for i in range(2):
        (recording / f"cam_{i}").mkdir(parents=True)
        shutil.copy(CHARUCO_TUTORIAL / f"img_0{i}.jpg", recording / f"cam_{i}" / "frame_0000.jpg")
    out = tmp_path / "board.detections.zarr"
    result = run_soma("detect", recording, "--cameras", tmp_path / "camera_array.toml",
                      "--dictionary", "DICT_6X6_250", "--fps", "30", "-o", out)
    assert result.returncode == 0, result.stderr
    manifest = json.loads(result.stdout)
    assert manifest["cameras"] == 2 and manifest["detections"] >= 30  # 17 markers per photo
    (recording / "cam_5").mkdir()
    shutil.copy(CHARUCO_TUTORIAL / "img_02.jpg", recording / "cam_5" / "frame_0000.jpg")
    line = one_error_line(run_soma("detect", recording, "--cameras", tmp_path / "camera_array.toml", "--fps", "30",
                                   "-o", tmp_path / "other.detections.zarr"))
    assert "has no camera 'cam_5' (its cameras: 0, 1)" in line


# --- the command on rendered images of a board through known cameras -----------------------------------


def render_board_recording(folder, n_cameras=4, n_frames=60, size=(640, 480), seed=0):
    """Image folders cam_0 .. of a ChArUco board (7 x 5 squares of 10 cm, 8 cm markers, DICT_4X4_50) waved in
    front of an arc of cameras with distortion, rendered exactly through the camera model: every pixel's
    ray (the inverse distortion of camera_model) meets the board's plane, which is sampled from OpenCV's board
    image (blurred by 1 texel against aliasing); grey background, Gaussian noise of 2 grey levels.
    -> (board, truth CameraRig, board R (F, 3, 3), t (F, 3) board -> world)."""
    import cv2

    from soma_cli.capture.camera_model import undistort_points

    rng = np.random.default_rng(seed)
    board = core.Board("charuco", (7, 5), 0.1, 0.08, "DICT_4X4_50")
    cv_board = cv2.aruco.CharucoBoard(board.squares, board.square_size, board.marker_size,
                                      cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    texels_per_m = 1000.0
    texture = cv2.GaussianBlur(cv_board.generateImage((700, 500), marginSize=0), (0, 0), 1.0)
    cameras = []
    for c in range(n_cameras):
        angle = np.radians(-60 + 120 * c / max(n_cameras - 1, 1))
        R, t = look_at(np.array([2.2 * np.cos(angle), 2.2 * np.sin(angle), 1.4 + 0.2 * c]), (0.0, 0.0, 1.0))
        f = 560.0 + 30 * c
        cameras.append(Camera(name=f"cam_{c}", width=size[0], height=size[1],
                              K=[[f, 0, 320 + 4 * c], [0, f, 240 - 3 * c], [0, 0, 1]],
                              dist=[-0.1 + 0.02 * c, 0.03, 0.0, 0.0, 0.0], R=R, t=t, fps=30.0))
    rig = CameraRig(tuple(cameras))
    u, v = np.meshgrid(np.arange(size[0], dtype=float), np.arange(size[1], dtype=float))
    pixels = np.stack([u, v], axis=-1).reshape(1, -1, 2)
    rays = [np.concatenate([undistort_points(pixels, cam.K[None], cam.dist[None])[0], np.ones((pixels.shape[1], 1))],
                           axis=1) for cam in rig]
    points = board.object_points()
    frame_R, frame_t = np.empty((n_frames, 3, 3)), np.empty((n_frames, 3))
    for c in range(n_cameras):
        (folder / f"cam_{c}").mkdir(parents=True)
    for f in range(n_frames):
        position = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(0.8, 1.3)])
        R_board = (axis_angle_to_matrix(np.array([0.0, 0.0, -np.pi / 2 + rng.uniform(-1.0, 1.0)]))
                   @ axis_angle_to_matrix(np.array([np.pi / 2 + rng.normal(0, 0.35), 0.0, 0.0]))
                   @ axis_angle_to_matrix(np.array([0.0, 0.0, rng.normal(0, 0.4)])))
        t_board = position - R_board @ points.mean(axis=0)
        frame_R[f], frame_t[f] = R_board, t_board
        for c, cam in enumerate(rig):
            image = np.full((size[1], size[0]), 110.0)
            to_camera = cam.R @ R_board
            if to_camera[2, 2] > 0.15:  # the printed face turned towards the camera
                H = np.column_stack([to_camera[:, 0], to_camera[:, 1], cam.R @ t_board + cam.t])
                on_board = rays[c] @ np.linalg.inv(H).T
                with np.errstate(all="ignore"):
                    texel = on_board[:, :2] / on_board[:, 2:3] * texels_per_m - 0.5
                texel[on_board[:, 2] * np.linalg.det(H) <= 0] = -1e4  # the plane behind the camera
                maps = texel.reshape(size[1], size[0], 2).astype(np.float32)
                image = cv2.remap(texture, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=110).astype(float)
            image = np.clip(image + rng.normal(0, 2.0, image.shape), 0, 255).astype(np.uint8)
            cv2.imwrite(str(folder / f"cam_{c}" / f"frame_{f:04d}.png"), image)
    return board, rig, frame_R, frame_t


@pytest.fixture(scope="module")
def board_recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("board") / "videos"
    return folder, *render_board_recording(folder)


RENDERED_BOARD = ("--squares", "7x5", "--square-size", "0.1", "--marker-size", "0.08", "--dictionary", "DICT_4X4_50")


def aligned_errors(rig, truth):
    """Per camera: (centre error m, orientation error deg) after the rigid motion that best maps the
    estimated camera centres onto the true ones."""
    centres, centres_true = camera_centres(rig.R, rig.t), camera_centres(truth.R, truth.t)
    mean, mean_true = centres.mean(axis=0), centres_true.mean(axis=0)
    u, _s, vt = np.linalg.svd((centres_true - mean_true).T @ (centres - mean))
    align = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    return [(float(np.linalg.norm(align @ (centres[c] - mean) + mean_true - centres_true[c])),
             rotation_error_deg(rig.R[c] @ align.T, truth.R[c])) for c in range(len(truth))]


def test_calibrate_rendered_board_recovers_the_cameras(board_recording, tmp_path):
    """4 cameras, 60 rendered 640x480 frames: measured focal lengths within 0.15%, principal points within
    2.2 px, centres within 1.1 mm, orientations within 0.22 deg (the rig aligned to the truth), RMS 0.26 px
    (at 40 frames one principal point is 6.6 px off: the camera sees the board in 21 frames). The
    world is the board at the frame most cameras see: its first inner corner projects where the true
    corner does, z out of the board's face."""
    folder, board, truth, frame_R, frame_t = board_recording
    out = tmp_path / "cameras.json"
    result = run_soma("calibrate", folder, *RENDERED_BOARD, "--fps", "30", "-o", out)
    assert result.returncode == 0, result.stderr
    manifest = json.loads(result.stdout)
    assert manifest["extrinsics"] is True and manifest["cameras"] == 4 and manifest["rms_px"] < 0.4
    assert [row["name"] for row in manifest["per_camera"]] == truth.names
    assert min(row["views"] for row in manifest["per_camera"]) >= 15
    for name in truth.names:
        assert re.search(rf"^{name} +640x480 +\d+ +0\.\d\d\d ", result.stderr, re.M)
    rig = load_cameras(out)
    assert rig.up == "z" and [c.fps for c in rig] == [30.0] * 4
    for estimate, true in zip(rig, truth):
        assert abs(estimate.K[0, 0] / true.K[0, 0] - 1) < 0.005 and abs(estimate.K[1, 1] / true.K[1, 1] - 1) < 0.005
        assert np.all(np.abs(estimate.K[:2, 2] - true.K[:2, 2]) < 3.0)
    for centre_error, angle_error in aligned_errors(rig, truth):
        assert centre_error < 0.005 and angle_error < 0.3
    frame = manifest["origin_frame"]
    corner = board.object_points()[0] @ frame_R[frame].T + frame_t[frame]
    assert np.all(np.abs(project(np.zeros((1, 3)), rig.K, rig.dist, rig.R, rig.t)
                         - project(corner[None], truth.K, truth.dist, truth.R, truth.t)) < 1.0)
    # z of the world: out of the board's printed face at that frame, seen from every camera
    face = -frame_R[frame][:, 2]
    for c in range(len(rig)):
        assert np.degrees(np.arccos(np.clip((rig.R[c] @ [0, 0, 1]) @ (truth.R[c] @ face), -1, 1))) < 0.5


def test_calibrate_with_fixed_intrinsics_and_other_formats(board_recording, tmp_path):
    """--intrinsics truth --fix-intrinsics: the intrinsics are written unchanged and the poses are better than
    with free intrinsics (measured: orientations within 0.02 deg, centres within 0.5 mm); --format caliscope
    writes camera_array.toml that soma reads (cameras named by their numbers)."""
    folder, _board, truth, _frame_R, _frame_t = board_recording
    given = tmp_path / "truth.json"
    from soma_cli.formats.cameras import save_cameras

    save_cameras(given, truth)
    out = tmp_path / "camera_array.toml"
    result = run_soma("calibrate", folder, *RENDERED_BOARD, "--intrinsics", given, "--fix-intrinsics",
                      "--format", "caliscope", "-j", "1", "-o", out)  # -j 1: in this process
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["format"] == "caliscope"
    rig = load_cameras(out)
    assert rig.names == ["0", "1", "2", "3"]
    for estimate, true in zip(rig, truth):
        assert np.array_equal(estimate.K, true.K) and np.array_equal(estimate.dist, true.dist)
    for centre_error, angle_error in aligned_errors(rig, truth):
        assert centre_error < 0.002 and angle_error < 0.1
    assert all(camera.fps is None for camera in rig)  # image folders have no frame rate
    # --origin-frame of a frame without the board is one line
    line = one_error_line(run_soma("calibrate", folder, *RENDERED_BOARD, "--intrinsics", given, "--origin-frame", "999",
                                   "-o", tmp_path / "x.json"))
    assert "--origin-frame 999" in line and not (tmp_path / "x.json").exists()


def test_a_camera_one_frame_late_is_warned_about(board_recording, tmp_path):
    """cam_3's images shifted by one frame (its frame t is the others' t + 1): the calibration still ends, and
    a warning names cam_3 as fitting far worse than the others, likely out of sync."""
    folder, _board, _truth, _frame_R, _frame_t = board_recording
    shifted = tmp_path / "videos"
    shutil.copytree(folder, shifted)
    frames = sorted((shifted / "cam_3").iterdir())
    for index, path in enumerate(frames):
        if index == 0:
            path.unlink()
        else:
            path.rename(path.with_name(f"frame_{index - 1:04d}.png"))
    result = run_soma("calibrate", shifted, *RENDERED_BOARD, "-o", tmp_path / "cameras.json")
    assert result.returncode == 0, result.stderr
    warnings = [line for line in result.stderr.splitlines() if line.startswith("soma: warning:")]
    assert any("camera cam_3: reprojection RMS" in line and "out of sync" in line for line in warnings), result.stderr
    assert not any("camera cam_0" in line or "camera cam_1" in line for line in warnings)
    assert any("different frame counts" in line for line in warnings)


def test_intrinsics_option_needs_several_cameras(tmp_path):
    given = tmp_path / "given.json"
    from soma_cli.formats.cameras import save_cameras

    save_cameras(given, load_cameras(TUTORIAL_CHARUCO_YML))
    line = one_error_line(run_soma("calibrate", CHARUCO_TUTORIAL, *TUTORIAL_BOARD, "--intrinsics", given,
                                   "-o", tmp_path / "x.json"))
    assert "--intrinsics" in line and "several cameras" in line


def test_inverted_board_needs_inverted():
    """A white-on-black print of the tutorial board (the photo inverted): found only with inverted = True,
    at the same corners."""
    import cv2

    image = cv2.imread(str(CHARUCO_TUTORIAL / "img_00.jpg"))
    normal = core.BoardDetector(core.Board("charuco", (5, 7), 0.04, 0.02, "DICT_6X6_250")).detect(image)
    inverted_board = core.Board("charuco", (5, 7), 0.04, 0.02, "DICT_6X6_250", inverted=True)
    assert np.isfinite(normal).all()
    assert not np.isfinite(core.BoardDetector(core.Board("charuco", (5, 7), 0.04, 0.02, "DICT_6X6_250"))
                           .detect(255 - image)).any()
    found = core.BoardDetector(inverted_board).detect(255 - image)
    assert np.isfinite(found).all() and np.max(np.abs(found - normal)) < 0.1


def test_calibrate_videos(board_recording, tmp_path):
    """The same recording as MJPG videos cam_0.avi ...: read through soma's video reader, the frame rate comes
    from the files, and the calibration is the image folders' within MJPG's loss; with the board found in
    tasks of 20 frames on a Dask cluster, the same calibration file."""
    import cv2

    from soma_cli.formats.video import write_video

    folder, _board, truth, _frame_R, _frame_t = board_recording
    videos = tmp_path / "videos"
    videos.mkdir()
    for name in truth.names:
        frames = [cv2.imread(str(path)) for path in sorted((folder / name).iterdir())]
        write_video(videos / f"{name}.avi", frames, fps=25.0)
    out = tmp_path / "calibration.toml"
    result = run_soma("calibrate", videos, *RENDERED_BOARD, "--format", "aniposelib", "-o", out)
    assert result.returncode == 0, result.stderr
    rig = load_cameras(out)
    assert rig.names == truth.names and all(camera.fps == 25.0 for camera in rig)
    for centre_error, angle_error in aligned_errors(rig, truth):
        assert centre_error < 0.005 and angle_error < 0.3
    # tasks of 20 frames (two of each camera's start with a seek) on a Dask cluster: the same file
    from dask.distributed import LocalCluster

    shared = tmp_path / "shared.toml"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        result = run_soma("calibrate", videos, *RENDERED_BOARD, "--format", "aniposelib", "--task-frames", "20",
                          "--scheduler", cluster.scheduler_address, "-o", shared)
    assert result.returncode == 0, result.stderr
    assert shared.read_text() == out.read_text()


# --- recording layouts: anipose and Pose2Sim, and caliscope's found without --cameras --------------------


def tutorial_rig(names):
    tutorial = load_cameras(TUTORIAL_CHARUCO_YML)[0]
    return CameraRig(tuple(Camera(name=n, width=640, height=480, K=tutorial.K, dist=tutorial.dist, R=np.eye(3),
                                  t=[0.2 * i, 0, 0]) for i, n in enumerate(names)))


def photo_folders(folder, names):
    for i, name in enumerate(names):
        (folder / name).mkdir(parents=True)
        shutil.copy(CHARUCO_TUTORIAL / f"img_0{i}.jpg", folder / name / "frame_0000.jpg")


def detect(recording, out, *options):
    return run_soma("detect", recording, "--dictionary", "DICT_6X6_250", "--fps", "30", "-o", out, *options)


def test_detect_on_an_anipose_layout_without_renaming(tmp_path):
    """anipose: experiment/config.toml ([triangulation] cam_regex = '-cam([A-Z])$'), session/videos-raw/
    vid-camA, vid-camB and session/calibration/calibration.toml (aniposelib's, cameras named A and B): soma
    detect finds the calibration and matches the cameras by the regex; a camera it lacks is one line naming
    the regex."""
    experiment = tmp_path / "experiment"
    session = experiment / "session1"
    (session / "calibration").mkdir(parents=True)
    (experiment / "config.toml").write_text("[triangulation]\ncam_regex = '-cam([A-Z])$'\n")
    save_cameras_as(session / "calibration" / "calibration.toml", tutorial_rig(["A", "B"]), "aniposelib")
    photo_folders(session / "videos-raw", ["vid-camB", "vid-camA"])
    result = detect(session / "videos-raw", tmp_path / "a.detections.zarr")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["cameras"] == 2
    from soma_cli.formats.store import open_store

    store = open_store(tmp_path / "a.detections.zarr", "detections")
    assert store.attrs["cameras"] == ["A", "B"]  # the calibration's names, vid-camA's and vid-camB's
    photo_folders(session / "videos-raw", ["vid-camC"])
    line = one_error_line(detect(session / "videos-raw", tmp_path / "b.detections.zarr"))
    assert "has no camera 'vid-camC'" in line and "cam_regex '-cam([A-Z])$'" in line
    # a cam_regex without a group is one line naming config.toml
    (experiment / "config.toml").write_text("[triangulation]\ncam_regex = '-cam[A-Z]$'\n")
    line = one_error_line(detect(session / "videos-raw", tmp_path / "c.detections.zarr"))
    assert "config.toml: [triangulation] cam_regex" in line and "no group" in line


def test_detect_on_a_pose2sim_layout_without_renaming(tmp_path):
    """Pose2Sim: session/calibration/Calib_board.toml (cameras [cam_01], [cam_02]) and
    session/participant/trial/videos/cam01, cam02: found three folders up and matched by name; a second
    Calib*.toml there is one line asking for --cameras."""
    session = tmp_path / "S00_Session"
    (session / "calibration").mkdir(parents=True)
    save_cameras_as(session / "calibration" / "Calib_board.toml", tutorial_rig(["cam_01", "cam_02"]), "pose2sim")
    videos = session / "P00" / "T01" / "videos"
    photo_folders(videos, ["cam01", "cam02"])
    result = detect(videos, tmp_path / "p.detections.zarr")
    assert result.returncode == 0, result.stderr
    manifest = json.loads(result.stdout)
    assert manifest["cameras"] == 2 and manifest["detections"] >= 30
    shutil.copy(session / "calibration" / "Calib_board.toml", session / "calibration" / "Calib_qualisys.toml")
    line = one_error_line(detect(videos, tmp_path / "q.detections.zarr"))
    assert "holds several calibrations (Calib_board.toml, Calib_qualisys.toml)" in line and "--cameras" in line


def test_detect_finds_caliscope_camera_array_beside_the_recording(tmp_path):
    save_cameras_as(tmp_path / "camera_array.toml", tutorial_rig(["cam_0", "cam_1"]), "caliscope")
    photo_folders(tmp_path / "recording", ["cam_0", "cam_1"])
    result = detect(tmp_path / "recording", tmp_path / "c.detections.zarr")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["cameras"] == 2
