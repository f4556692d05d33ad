"""`soma info` on the newer exports: capture overlay folders, USD stages (and what it says without the USD
library); the rigged GLB and UsdSkel exports are described in tests/test_export_rig.py, on its fixture.

The overlays are real: the first four frames of the tiny subject's six videos (as image folders), detected and
triangulated by the CLI, then drawn by soma export --videos; every fact `soma info` states is checked against
export.json, the manifest lines and the written images read back with OpenCV. The USD stage of known content
is written here by hand in USD's text form (not by soma), so its units, up axis and time samples are known.
"""

from __future__ import annotations

import json

import cv2
import pytest
from conftest import run_soma, run_soma_in_process
from test_train_infer_cmd import manifest, one_line_error

FRAMES = 4


@pytest.fixture(scope="module")
def overlays(tiny_subject, tmp_path_factory):
    work = tmp_path_factory.mktemp("info_overlays")
    subject = json.loads((tiny_subject / "subject.json").read_text())
    videos = tiny_subject / subject["shots"][0]["videos"]
    frames = work / "frames"
    for video in sorted(videos.glob("*.avi")):
        folder = frames / video.stem
        folder.mkdir(parents=True)
        capture = cv2.VideoCapture(str(video))
        for k in range(FRAMES):
            ok, image = capture.read()
            assert ok
            cv2.imwrite(str(folder / f"frame_{k:04d}.png"), image)
        capture.release()
    manifest(run_soma("detect", frames, "--cameras", tiny_subject / subject["cameras"], "--suit",
                      tiny_subject / subject["suit"], "-o", work / "d.zarr", "-j", "1"))
    manifest(run_soma("triangulate", work / "d.zarr", "-o", work / "t.zarr", "-j", "1"))
    records = {
        "png": manifest(run_soma("export", work / "t.zarr", "--videos", frames, "-f", "png", "--view", "cam000",
                                 "--view", "cam003", "--frames", "0:2", "--error-scale", "3", "-o", work / "png")),
        "mp4": manifest(run_soma("export", work / "d.zarr", "--videos", frames, "-f", "mp4", "--view", "cam002",
                                 "-o", work / "mp4")),
    }
    return {"work": work, "frames": frames, "records": records}


def info(*args):
    """(text, summary) of `soma info ARGS` and `soma info --json ARGS`, both required to succeed quietly."""
    text = run_soma("info", *args)
    assert text.returncode == 0 and text.stderr == "", text.stderr
    as_json = run_soma("info", "--json", *args)
    assert as_json.returncode == 0 and as_json.stderr == "", as_json.stderr
    return text.stdout, json.loads(as_json.stdout)


def test_info_on_a_tracks_overlay_folder_says_what_was_drawn_on_which_frames(overlays):
    folder = overlays["work"] / "png"
    record, made = json.loads((folder / "export.json").read_text()), overlays["records"]["png"]
    text, s = info(folder)
    assert s["kind"] == "export" and s["overlay"] == "tracks" and s["format"] == "png"
    assert s["cameras"] == made["cameras"] == ["cam000", "cam003"]
    assert s["drawn"] == record["drawn"] == {"cam000": 2, "cam003": 2}
    assert (s["frames"], s["first_frame"], s["last_frame"], s["frame_step"]) == (made["frames"], 0, 1, 1)
    assert s["files"] == made["files"] == len(list(folder.iterdir())) == 5
    assert s["error_scale_px"] == 3.0 and s["detections"] == record["detections"] and s["tracks"] == record["tracks"]
    height, width = cv2.imread(str(overlays["frames"] / "cam000" / "frame_0000.png")).shape[:2]
    assert s["image_size"] == [width, height] and "fps" not in s
    lines = text.splitlines()
    assert lines[0].startswith(f"{folder}: png overlay of a tracks store, 2 camera(s), 2 frames, 5 files")
    assert "cameras: cam000 (2 frames), cam003 (2 frames)" in lines
    assert f"images: {width}x{height} px (the cameras' own frames)" in lines
    assert any(line.startswith("drawn: the detected markers of ") and "light blue" in line for line in lines)
    # the colour stops follow --error-scale: yellow at half of it, red from it
    assert "(green 0, yellow 1.5, red 3 px and more; grey unknown)" in text and "error scale: 3 px" in text
    assert "units" not in s and "no layers" not in text  # a mesh export's fields do not apply
    _, again = info(folder / "export.json")
    assert again == s


def test_info_on_a_detections_overlay_video(overlays):
    folder = overlays["work"] / "mp4"
    text, s = info(folder)
    assert s["overlay"] == "detections" and s["format"] == "mp4" and s["cameras"] == ["cam002"]
    assert s["drawn"] == {"cam002": FRAMES} and s["frames"] == overlays["records"]["mp4"]["frames"] == FRAMES
    assert s["file_names"] == ["cam002.mp4", "export.json"] and "tracks" not in s
    video = cv2.VideoCapture(str(folder / "cam002.mp4"))
    assert s["fps"] == video.get(cv2.CAP_PROP_FPS) == 25.0
    assert s["image_size"] == [int(video.get(cv2.CAP_PROP_FRAME_WIDTH)), int(video.get(cv2.CAP_PROP_FRAME_HEIGHT))]
    video.release()
    assert text.splitlines()[0].startswith(f"{folder}: mp4 overlay of a detections store, 1 camera(s), {FRAMES} "
                                           "frames, 2 files")
    assert "videos at 25 Hz" in text and "reprojected" not in text and "error scale" not in text


def test_info_on_overlay_and_rig_records_of_odd_types_never_fails_internally(overlays, tmp_path):
    record = json.loads((overlays["work"] / "png" / "export.json").read_text())
    rigged = {"format": "glb", "layers": {"skin": {"vertices": 3}}, "frames": {"count": 1},
              "rig": {"morph_error_mm": 1.0, "skin": {"morph_targets": 2, "max_error_mm": 0.5}, "bytes": 10}}
    for k, value in enumerate([None, "text", 3, [1, "a"], {"x": 1}]):
        for name, base in (("overlay", record), ("rig", rigged)):
            folder = tmp_path / f"{name}{k}"
            folder.mkdir()
            odd = {key: value for key in base}
            odd.update({"drawn": value} if name == "overlay" else {"layers": {}, "rig": {"skin": value}})
            (folder / "export.json").write_text(json.dumps(odd))
            for args in ((folder,), ("--json", folder)):
                r = run_soma_in_process("info", *args)  # soma_cli.app.main's error handling, no process start
                assert r.returncode in (0, 2) and "internal error" not in r.stderr, (name, value, r.stderr)


USDA = """#usda 1.0
(
    defaultPrim = "world"
    metersPerUnit = 0.01
    upAxis = "Z"
    startTimeCode = 10
    endTimeCode = 12
    timeCodesPerSecond = 30
)

def Xform "world"
{
    def Mesh "tri"
    {
        int[] faceVertexCounts = [3]
        int[] faceVertexIndices = [0, 1, 2]
        point3f[] points.timeSamples = {
            10: [(0, 0, 0), (1, 0, 0), (0, 1, 0)],
            11: [(0, 0, 1), (1, 0, 1), (0, 1, 1)],
            12: [(0, 0, 2), (1, 0, 2), (0, 1, 2)],
        }
    }

    def Mesh "quads"
    {
        int[] faceVertexCounts = [4, 4]
        int[] faceVertexIndices = [0, 1, 2, 3, 1, 4, 5, 2]
        point3f[] points = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0), (2, 1, 0)]
    }
}
"""


def test_info_on_a_usd_stage_of_known_content(tmp_path):
    pytest.importorskip("pxr")
    path = tmp_path / "stage.usda"
    path.write_text(USDA)
    text, s = info(path)
    assert s["kind"] == "usd" and s["format"] == "usda" and s["units"] == "cm" and s["meters_per_unit"] == 0.01
    assert s["up"] == "z" and s["fps"] == 30.0 and s["frames"] == 3
    assert (s["start_time"], s["end_time"], s["default_prim"]) == (10.0, 12.0, "/world")
    assert s["meshes"] == [{"path": "/world/tri", "points": 3, "faces": 1, "time_samples": 3},
                           {"path": "/world/quads", "points": 6, "faces": 2, "time_samples": 0}]
    assert "skeletons" not in s
    lines = text.splitlines()
    assert lines[0].startswith(f"{path}: USD stage (usda), 2 mesh(es), 0 skeleton(s), 3 frames at 30 Hz "
                               "(time codes 10 to 12)")
    assert "units: cm (metersPerUnit 0.01)" in lines and "up: z" in lines
    assert "  /world/tri: 3 points, 1 faces, 3 time samples" in lines
    assert "  /world/quads: 6 points, 2 faces, static points" in lines


def test_info_on_a_damaged_usd_file_is_one_line(tmp_path):
    pytest.importorskip("pxr")
    path = tmp_path / "motion.usdc"
    path.write_bytes(b"PXR-USDC" + bytes(40))
    one_line_error(run_soma("info", path), str(path), "not a USD stage")


def test_info_without_the_usd_library_says_to_install_the_extra(tmp_path):
    """A Python where `import pxr` fails (a package of that name that raises ImportError, first on the path)."""
    fake = tmp_path / "no_usd"
    (fake / "pxr").mkdir(parents=True)
    (fake / "pxr" / "__init__.py").write_text("raise ImportError('usd-core is not installed')\n")
    path = tmp_path / "stage.usda"
    path.write_text(USDA)
    result = run_soma("info", path, env={"PYTHONPATH": str(fake)})
    one_line_error(result, str(path), "needs the USD library", "pip install 'soma-cli[usd]'")


def test_soma_formats_states_the_overlay_colours_and_sizes_the_renderer_draws():
    """soma-formats(5), "Export folders": the colours (RGB), the ring and dot radii and the default error scale
    it states are those render.overlay and soma export use (OpenCV's BGR reversed)."""
    from soma_cli.formats.mesh_export import FORMAT_DOC
    from soma_cli.pipeline.export_overlay import DEFAULT_ERROR_SCALE_PX
    from soma_cli.render.overlay import (CORNER_RADIUS, DETECTED, ERROR_STOPS, FILLED, MISSING_ERROR,
                                         RING_RADIUS)

    doc = " ".join(FORMAT_DOC[1].split())

    def rgb(bgr):
        return ", ".join(str(c) for c in reversed(bgr))

    assert f"light blue (RGB {rgb(DETECTED)}; magenta {rgb(FILLED)} for rows made by" in doc
    green, yellow, red = (rgb(stop) for stop in ERROR_STOPS)
    assert (f"green {green} at 0 px through yellow {yellow} at --error-scale/2 to red {red} at --error-scale and "
            f"more, default {DEFAULT_ERROR_SCALE_PX:g} px; grey {rgb(MISSING_ERROR)} when unknown") in doc
    assert f"ring of radius {RING_RADIUS:g} px" in doc and f"dot of radius {CORNER_RADIUS:g} px" in doc
