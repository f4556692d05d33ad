"""`soma export DETECTIONS|TRACKS --videos DIR -f png|mp4`: the detections and the reprojected tracks drawn on
the capture's own frames.

The capture is the tiny synthetic subject's first shot (6 rendered MJPG videos), detected and triangulated by
the real CLI (examples/pipeline.sh's stores, which the session makes once: conftest.pipeline_run). Every check reads pixels of the written images at positions computed here, independently of
soma: the detected corners straight from the detections store, the reprojected tracks by OpenCV's
projectPoints with the calibration's numbers. Real data: OpenCV's ChArUco tutorial photo as a one-frame
capture, its drawn corners checked against OpenCV's own test corners (tests/data holds no real multi-camera
video: the Pose2Sim sample is a TRC and OpenPose keypoints only, so no real tracks are reprojected).
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from conftest import run_soma
from test_train_infer_cmd import manifest, one_line_error

from soma_cli.formats.store import open_store
from soma_cli.render.overlay import DETECTED, FILLED, RING_RADIUS, error_colours

FRAMES = (0, 3)


@pytest.fixture(scope="module")
def capture(tiny_subject, pipeline_run, tmp_path_factory):
    work = tmp_path_factory.mktemp("overlay")
    subject = json.loads((tiny_subject / "subject.json").read_text())
    shot = subject["shots"][0]
    videos = tiny_subject / shot["videos"]
    stores = {kind: pipeline_run[0] / f"{shot['name']}.{kind}.zarr" for kind in ("detections", "tracks")}
    record = manifest(run_soma("export", stores["tracks"], "--videos", videos, "-f", "png", "--frames",
                               f"{FRAMES[0]}:{FRAMES[1]}", "-o", work / "png"))
    cameras = json.loads((tiny_subject / subject["cameras"]).read_text())["cameras"]
    return {"work": work, "videos": videos, "record": record, "cameras": cameras, "stores": stores,
            "detections": open_store(stores["detections"], "detections"),
            "tracks": open_store(stores["tracks"], "tracks")}


def _rows(detections, camera: int, frame: int):
    offsets = detections.read("offsets")
    rows = slice(int(offsets[camera, frame]), int(offsets[camera, frame + 1]))
    return (detections.read("corners")[rows].astype(np.float64), detections.read("marker")[rows],
            detections.read("filled")[rows])


def _original(videos, camera: str, frame: int) -> np.ndarray:
    capture = cv2.VideoCapture(str(videos / f"{camera}.avi"))
    for _ in range(frame + 1):
        ok, image = capture.read()
        assert ok
    return image


def _opencv_projection(points, camera) -> np.ndarray:
    K, dist = np.array(camera["K"], float), np.array(camera["dist"], float)
    rvec, _ = cv2.Rodrigues(np.array(camera["R"], float))
    finite = np.isfinite(points).all(axis=1)
    out = np.full((len(points), 2), np.nan)
    if finite.any():
        projected, _ = cv2.projectPoints(points[finite], rvec, np.array(camera["t"], float), K, dist)
        out[finite] = projected[:, 0]
    return out


def test_error_colours_blend_green_yellow_red_and_grey_for_unknown():
    colours = error_colours([0.0, 0.5, 1.0, 2.0, 3.0, 8.0, np.nan], 2.0)
    np.testing.assert_array_equal(colours[0], [0, 200, 0])
    np.testing.assert_array_equal(colours[1], [0, 210, 110])  # a quarter: halfway from green to yellow
    np.testing.assert_array_equal(colours[2], [0, 220, 220])
    np.testing.assert_array_equal(colours[3], [0, 0, 230])
    np.testing.assert_array_equal(colours[4], [0, 0, 230])
    np.testing.assert_array_equal(colours[6], [160, 160, 160])


def test_detected_corners_are_drawn_where_the_detections_store_says(capture):
    detections, names = capture["detections"], capture["detections"].attrs["cameras"]
    hits = total = changed = 0
    for c, name in enumerate(names):
        for frame in range(*FRAMES):
            image = cv2.imread(str(capture["work"] / "png" / f"{name}_{frame:06d}.png"))
            original = _original(capture["videos"], name, frame)
            assert image.shape == original.shape
            corners, _, filled = _rows(detections, c, frame)
            for quad, gap in zip(corners, filled):
                for x, y in quad:
                    pixel = image[int(round(y)), int(round(x))]
                    hits += np.array_equal(pixel, FILLED if gap else DETECTED)
                    changed += not np.array_equal(original[int(round(y)), int(round(x))], pixel)
                    total += 1
    assert total > 200 and hits >= 0.99 * total and changed >= 0.99 * total, (hits, changed, total)


def test_reprojected_tracks_are_rings_coloured_by_their_error(capture):
    detections, tracks = capture["detections"], capture["tracks"]
    names = detections.attrs["cameras"]
    cameras = {camera["name"]: camera for camera in capture["cameras"]}
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    on_ring, off_ring, rings = [], [], 0
    for c, name in enumerate(names):
        for frame in range(*FRAMES):
            image = cv2.imread(str(capture["work"] / "png" / f"{name}_{frame:06d}.png")).astype(int)
            points = tracks.read("points")[frame].astype(np.float64)
            projected = _opencv_projection(points, cameras[name])
            errors = tracks.read("reproj_error")[frame].astype(np.float64)
            corners, markers, _ = _rows(detections, c, frame)
            for quad, marker in zip(corners, markers):  # seen here: the distance to this camera's corner
                for k, corner in enumerate(quad):
                    if marker >= 0 and np.isfinite(projected[4 * marker + k]).all():
                        errors[4 * marker + k] = np.linalg.norm(projected[4 * marker + k] - corner)
            colours = error_colours(errors, 2.0).astype(int)
            height, width = image.shape[:2]
            for landmark in np.flatnonzero(np.isfinite(projected).all(axis=1)):
                centre = projected[landmark]
                if not (10 < centre[0] < width - 10 and 10 < centre[1] < height - 10):
                    continue
                rings += 1
                for shift, sink in ((0.0, on_ring), (3 * RING_RADIUS, off_ring)):
                    xs = np.rint(centre[0] + shift + RING_RADIUS * np.cos(angles)).astype(int)
                    ys = np.rint(centre[1] + RING_RADIUS * np.sin(angles)).astype(int)
                    close = np.abs(image[ys.clip(0, height - 1), xs.clip(0, width - 1)] - colours[landmark]).max(axis=1)
                    sink.append(np.mean(close <= 3))
    print(f"{rings} rings: {np.median(on_ring):.2f} of the ring pixels in the error colour, "
          f"{np.median(off_ring):.2f} beside them")
    assert rings > 100
    assert np.median(on_ring) >= 0.5 and np.median(off_ring) <= 0.1, (np.median(on_ring), np.median(off_ring))


def test_a_detections_store_draws_its_corners_alone_and_mp4_keeps_the_video_size(capture, tmp_path):
    record = manifest(run_soma("export", capture["stores"]["detections"], "--videos", capture["videos"], "--camera",
                               "cam002", "--frames", "0:8", "-o", tmp_path / "mp4"))
    assert record["format"] == "mp4" and record["cameras"] == ["cam002"] and record["frames"] == 8
    video = cv2.VideoCapture(str(tmp_path / "mp4" / "cam002.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 8 and video.get(cv2.CAP_PROP_FPS) == 25
    for _ in range(4):
        ok, image = video.read()
    original = _original(capture["videos"], "cam002", 3)
    assert ok and image.shape == original.shape
    corners, _, _ = _rows(capture["detections"], capture["detections"].attrs["cameras"].index("cam002"), 3)
    # lossy MPEG-4: the drawn corners are near the overlay colour, far more than the original there
    at = np.rint(corners.reshape(-1, 2)).astype(int)
    drawn = np.abs(image[at[:, 1], at[:, 0]].astype(int) - DETECTED).sum(axis=1)
    before = np.abs(original[at[:, 1], at[:, 0]].astype(int) - DETECTED).sum(axis=1)
    assert len(at) > 20 and np.median(drawn) < 0.4 * np.median(before)
    info = json.loads((tmp_path / "mp4" / "export.json").read_text())
    assert info["kind"] == "detections" and info["tracks"] is None and info["drawn"] == {"cam002": 8}


def test_overlay_bad_input_is_one_line(capture, tmp_path):
    t, videos = capture["stores"]["tracks"], capture["videos"]
    one_line_error(run_soma("export", t, "--videos", videos, "-f", "glb", "-o", tmp_path / "a"), "-f png or mp4")
    one_line_error(run_soma("export", t, "--videos", videos, "--camera", "cam9", "-o", tmp_path / "b"), "cam9")
    one_line_error(run_soma("export", t, "--videos", videos, "--layer", "skin", "-o", tmp_path / "c"), "--layer")
    one_line_error(run_soma("export", t, "--error-scale", "3", "-f", "trc", "-o", tmp_path / "d.trc"),
                   "--error-scale")
    one_line_error(run_soma("export", t, "--videos", tmp_path, "-o", tmp_path / "e"), "no video")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_real_photo_gets_its_markers_drawn_where_opencvs_test_data_puts_them(tmp_path):
    """Real data: OpenCV's ChArUco tutorial photo (tests/data/aruco, with OpenCV's own test corners) as a
    one-camera, one-frame capture, detected by soma detect and drawn from its detections store; the camera is
    the calibration the store embeds."""
    import shutil

    from conftest import DATA

    gold_markers = json.loads((DATA / "aruco" / "ground_truth_from_opencv_tests.json").read_text())
    gold = {m["id"]: np.array(m["corners_xy"], float) for m in gold_markers["can_find_choriginal"]["markers"]}
    camera = tmp_path / "tutorial_camera_charuco"
    camera.mkdir()
    shutil.copy(DATA / "aruco" / "choriginal.jpg", camera / "frame_0000.jpg")
    manifest(run_soma("detect", camera, "--cameras", DATA / "calibration" / "tutorial_camera_charuco.yml",
                      "--dictionary", "DICT_6X6_250", "--fps", "1", "-o", tmp_path / "d.zarr"))
    record = manifest(run_soma("export", tmp_path / "d.zarr", "--videos", camera, "-f", "png", "-o", tmp_path / "ov"))
    assert record["cameras"] == ["tutorial_camera_charuco"] and record["files"] == 2
    image = cv2.imread(str(tmp_path / "ov" / "tutorial_camera_charuco_000000.png"))
    original = cv2.imread(str(camera / "frame_0000.jpg"))
    assert image.shape == original.shape
    store = open_store(tmp_path / "d.zarr", "detections")
    ids, corners = store.read("marker_id"), store.read("corners").astype(np.float64)
    assert sorted(ids.tolist()) == sorted(gold)
    for marker_id, quad in zip(ids, corners):
        assert np.abs(quad - gold[int(marker_id)]).max() <= 1.5  # the store agrees with OpenCV's test data
        for x, y in quad:  # and the drawing with the store
            assert np.array_equal(image[int(round(y)), int(round(x))], DETECTED)
    # the overlay changes little else: the photo shows through away from the markers
    far = np.ones(image.shape[:2], bool)
    for quad in corners:
        x0, y0 = np.floor(quad.min(axis=0)).astype(int) - 20
        x1, y1 = np.ceil(quad.max(axis=0)).astype(int) + 20
        far[max(y0, 0):y1, max(x0, 0):x1] = False
    assert (image[far] == original[far]).all()
