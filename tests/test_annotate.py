"""`soma annotate`: detection in a synthetic atlas whose truth is known, manual merge, validation by id, and
the web server's API (payload checks, body cap, static paths, bind address).

The synthetic subject (`make_subject`): a flat 480 x 480 mm skin of two UV islands that share the 3D seam
X = 320. Island A maps atlas columns 0..319 onto X 0..320, island B maps columns 400..559 onto X 320..480
(columns 320..399 and 560..639 are padding). Markers 7, 42 and 99 are drawn whole; marker 300 straddles
the seam, so it appears as two half-markers 80 px apart (left half at the right border of A, right half
at the left border of B), which the detector cannot find and manual corners can; marker 12 is printed
twice on the suit but drawn once, so its read cannot be told apart (left to assign by hand); 500 is not
drawn; marker 600 (not on the suit) lies in the padding, off every UV triangle. Atlas pixel (x, y) =
texel centre, so a marker covering columns a..b-1 has its corners at a - 0.5 and b - 0.5.
"""

from __future__ import annotations

import http.client
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, default_sigint, run_soma

WIDTH, HEIGHT = 640, 480
SIDE = 84                       # marker side in texels: 6 cells of 14
B_SHIFT = 80                    # island B's atlas x = its 3D X - 0.5 + B_SHIFT
WHOLE = {7: (40, 40), 42: (160, 200), 99: (440, 60), 12: (450, 190)}   # id -> (column, row) of the top-left texel
SPLIT_ID, SPLIT_X, SPLIT_ROW = 300, 278, 330                         # 3D X 278..362 across the seam X = 320
SUIT = [(7, 0), (42, 0), (99, 0), (SPLIT_ID, 0), (500, 0), (12, 0), (12, 1)]
PADDING_ID, PADDING_AT, PADDING_SIDE = 600, (572, 400), 56   # drawn in the padding right of island B


def whole_corners(column: int, row: int) -> np.ndarray:
    x0, y0, x1, y1 = column - 0.5, row - 0.5, column + SIDE - 0.5, row + SIDE - 0.5
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


# the split marker's true corners: TL and BL on island A, TR and BR on island B
SPLIT_CORNERS = np.array([[SPLIT_X - 0.5, SPLIT_ROW - 0.5],
                          [SPLIT_X + SIDE + B_SHIFT - 0.5, SPLIT_ROW - 0.5],
                          [SPLIT_X + SIDE + B_SHIFT - 0.5, SPLIT_ROW + SIDE - 0.5],
                          [SPLIT_X - 0.5, SPLIT_ROW + SIDE - 0.5]])


def make_subject(folder: Path) -> dict:
    """Write atlas.png, skin_bind.obj and suit.json into `folder`; returns their paths."""
    import cv2

    from soma_cli.formats.mesh import write_obj
    from soma_cli.formats.suit import Suit, save_suit

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000)
    image = np.full((HEIGHT, WIDTH, 3), 255, np.uint8)
    for marker_id, (column, row) in WHOLE.items():
        image[row:row + SIDE, column:column + SIDE] = cv2.aruco.generateImageMarker(dictionary, marker_id, SIDE)[..., None]
    column, row = PADDING_AT
    image[row:row + PADDING_SIDE, column:column + PADDING_SIDE] = \
        cv2.aruco.generateImageMarker(dictionary, PADDING_ID, PADDING_SIDE)[..., None]
    split = cv2.aruco.generateImageMarker(dictionary, SPLIT_ID, SIDE)[..., None]
    half = SIDE // 2                                  # 3D X 278..319 -> A columns 278..319
    assert SPLIT_X + half == 320
    image[SPLIT_ROW:SPLIT_ROW + SIDE, SPLIT_X:SPLIT_X + half] = split[:, :half]
    image[SPLIT_ROW:SPLIT_ROW + SIDE, 400:400 + half] = split[:, half:]   # 3D X 320..361 -> B columns 400..441
    cv2.imwrite(str(folder / "atlas.png"), image)

    # 3D (metres): X = 3D column / 1000, Y = -row / 1000; faces counter-clockwise seen from +Z (outside)
    grid = np.array([[0, 0], [320, 0], [480, 0], [0, -480], [320, -480], [480, -480]], dtype=float)
    vertices = np.column_stack([grid / 1000.0, np.zeros(6)])
    faces = np.array([[3, 4, 1], [3, 1, 0], [4, 5, 2], [4, 2, 1]])
    # UVs of the island corners: u = (x + 0.5) / W, v = 1 - (y + 0.5) / H
    xs = np.array([0, 320, 0, 320, 400, 560, 400, 560], dtype=float)
    ys = np.array([0, 0, 480, 480, 0, 0, 480, 480], dtype=float)
    uv = np.column_stack([xs / WIDTH, 1.0 - ys / HEIGHT])   # A: TL TR BL BR (0-3), B: TL TR BL BR (4-7)
    uv_faces = np.array([[2, 3, 1], [2, 1, 0], [6, 7, 5], [6, 5, 4]])
    write_obj(folder / "skin_bind.obj", vertices, faces, uv=uv, uv_faces=uv_faces)
    ids, instances = np.array(SUIT).T
    save_suit(folder / "suit.json", Suit("DICT_4X4_1000", 0.05, ids, instances))
    return {"atlas": folder / "atlas.png", "mesh": folder / "skin_bind.obj", "suit": folder / "suit.json"}


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    return make_subject(tmp_path_factory.mktemp("annotate"))


def write_manual(path: Path, records: list[dict]) -> Path:
    path.write_text(json.dumps({"format": "soma-annotation", "version": 1, "markers": records}))
    return path


def split_records() -> list[dict]:
    """The split marker given as two records, one per UV island (as the paper's tool allows)."""
    c = SPLIT_CORNERS.tolist()
    return [{"id": SPLIT_ID, "instance": 0, "corners": [c[0], None, None, c[3]]},
            {"id": SPLIT_ID, "instance": 0, "corners": [None, c[1], c[2], None]}]


def run_inprocess(capsys, *args) -> tuple[int, str, str]:
    from soma_cli.app import main

    with pytest.raises(SystemExit) as exit_info:
        main(["annotate", *map(str, args)])
    captured = capsys.readouterr()
    return exit_info.value.code, captured.out, captured.err


def base_args(subject) -> list:
    return [subject["atlas"], "--mesh", subject["mesh"], "--suit", subject["suit"]]


# ------------------------------------------------------------------------------------------ CLI

def test_detects_whole_markers_and_lists_the_split_one_missing(subject, tmp_path):
    from soma_cli.formats.annotation import load_annotation

    out = tmp_path / "a.json"
    r = run_soma("annotate", *base_args(subject), "-o", out)
    assert r.returncode == 0, r.stderr
    manifest = json.loads(r.stdout)
    assert manifest["kind"] == "annotation" and manifest["path"] == str(out)
    assert (manifest["detected"], manifest["manual"], manifest["missing"]) == (3, 0, 4)
    assert manifest["unassigned_reads"] == 1              # marker 12: printed twice, drawn once
    assert manifest["off_surface_reads"] == 1             # marker 600: in the padding, on no UV triangle
    assert "1 detected markers have a corner in the atlas padding" in r.stderr
    annotation = load_annotation(out)
    found = {(int(i), int(j)): c for i, j, c in zip(annotation.markers.ids, annotation.markers.instances,
                                                    annotation.markers.corners)}
    assert set(found) == {(7, 0), (42, 0), (99, 0)}
    for marker_id in (7, 42, 99):
        error = np.abs(found[(marker_id, 0)] - whole_corners(*WHOLE[marker_id])).max()
        assert error < 0.3, (marker_id, error)            # sub-pixel refined
    assert {tuple(m) for m in annotation.missing.tolist()} == {(300, 0), (500, 0), (12, 0), (12, 1)}
    assert not annotation.markers.manual.any()
    # the atlas is referenced relative to the output's folder
    assert (out.parent / annotation.atlas_path).resolve() == subject["atlas"].resolve()


def test_manual_records_on_two_islands_merge(subject, tmp_path, capsys):
    from soma_cli.formats.annotation import load_annotation

    manual = write_manual(tmp_path / "manual.json", split_records())
    out = tmp_path / "merged.json"
    code, stdout, stderr = run_inprocess(capsys, *base_args(subject), "--manual", manual, "-o", out)
    assert code == 0, stderr
    manifest = json.loads(stdout.strip().splitlines()[-1])
    assert (manifest["detected"], manifest["manual"], manifest["missing"]) == (3, 1, 3)
    annotation = load_annotation(out)
    row = np.flatnonzero(annotation.markers.ids == SPLIT_ID)[0]
    assert annotation.markers.manual[row]
    np.testing.assert_array_equal(annotation.markers.corners[row], SPLIT_CORNERS)

    # the output can be given back as --manual: its manual records are kept, detected ones redetected
    again = tmp_path / "again.json"
    code, stdout, stderr = run_inprocess(capsys, *base_args(subject), "--manual", out, "-o", again)
    assert code == 0, stderr
    assert json.loads(stdout)["manual"] == 1 and json.loads(stdout)["detected"] == 3


def test_reads_reaching_far_beyond_a_chart_border_go_to_the_missing_list(tmp_path):
    """One UV island (columns 0..319, 1.25 mm per texel), padding to its right. Marker 7 is drawn 2 texels
    into the padding, marker 42 one: their right corners are continued 2.5 and 1.25 mm beyond the border.
    Above 2 mm (soma_cli.anatomy.atlas.DEFAULT_MAX_EXTRAPOLATION_M) the read is refused with a warning and
    its marker is listed missing, for manual corners; below, it is kept."""
    import cv2

    from soma_cli.formats.annotation import load_annotation
    from soma_cli.formats.mesh import write_obj
    from soma_cli.formats.suit import Suit, save_suit

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000)
    image = np.full((HEIGHT, WIDTH), 255, np.uint8)
    beyond = {7: (2, 40), 42: (1, 200)}                 # id -> (texels beyond the border, row)
    for marker_id, (texels, row) in beyond.items():
        column = 320 + texels - SIDE
        image[row:row + SIDE, column:column + SIDE] = cv2.aruco.generateImageMarker(dictionary, marker_id, SIDE)
    cv2.imwrite(str(tmp_path / "atlas.png"), image)
    # 3D: X = 1.25 mm x column, Y = -1.25 mm x row; counter-clockwise seen from +Z (outside)
    vertices = np.array([[0, 0, 0], [0.4, 0, 0], [0, -0.6, 0], [0.4, -0.6, 0]], dtype=float)
    faces = np.array([[2, 3, 1], [2, 1, 0]])
    uv = np.array([[0, 1], [320 / WIDTH, 1], [0, 0], [320 / WIDTH, 0]], dtype=float)
    write_obj(tmp_path / "skin.obj", vertices, faces, uv=uv, uv_faces=faces)
    save_suit(tmp_path / "suit.json", Suit("DICT_4X4_1000", 0.105, np.array([7, 42]), np.array([0, 0])))

    out = tmp_path / "a.json"
    r = run_soma("annotate", tmp_path / "atlas.png", "--mesh", tmp_path / "skin.obj", "--suit", tmp_path / "suit.json",
                 "-o", out)
    assert r.returncode == 0, r.stderr
    manifest = json.loads(r.stdout)
    assert (manifest["detected"], manifest["missing"], manifest["extrapolated_reads"]) == (1, 1, 1)
    assert "1 detected markers have a corner beyond a chart border by more than 2 mm" in r.stderr
    annotation = load_annotation(out)
    assert annotation.missing.tolist() == [[7, 0]]
    assert annotation.markers.ids.tolist() == [42]
    # the kept read's right corners lie 1 texel beyond the border, where the detector saw them
    np.testing.assert_allclose(annotation.markers.corners[0, 1:3, 0], 320.5, atol=0.3)


@pytest.mark.parametrize("records, expected", [
    # 3 corners
    (lambda c: [{"id": 300, "instance": 0, "corners": [c[0], c[1], c[2], None]}],
     ["300/0 has 3 corners", "lacks corner 3"]),
    # an id the suit does not have
    (lambda c: [{"id": 301, "instance": 0, "corners": c}], ["301/0 is not on the suit"]),
    # the same corner given twice (two records of one marker)
    (lambda c: [{"id": 300, "instance": 0, "corners": c}, {"id": 300, "instance": 0, "corners": [c[0], None, None, None]}],
     ["300/0", "gives corner 0 more than once"]),
    # several problems: every marker is named
    (lambda c: [{"id": 300, "instance": 0, "corners": [c[0], None, None, None]},
                {"id": 501, "instance": 2, "corners": c}], ["300/0 has 1 corners", "501/2 is not on the suit"]),
    # a corner in the padding between the islands
    (lambda c: [{"id": 300, "instance": 0, "corners": [c[0], [360.0, 100.0], c[2], c[3]]}],
     ["300/0 has corner 1 at (360, 100) in the atlas padding"]),
    # corners clicked counter-clockwise
    (lambda c: [{"id": 300, "instance": 0, "corners": [c[0], c[3], c[2], c[1]]}], ["300/0 has its corners in mirrored order"]),
    # outside the atlas
    (lambda c: [{"id": 300, "instance": 0, "corners": [c[0], c[1], c[2], [-3.0, 10.0]]}], ["outside the 640x480 atlas"]),
])
def test_manual_violations_are_reported_by_id(subject, tmp_path, capsys, records, expected):
    manual = write_manual(tmp_path / "manual.json", records(SPLIT_CORNERS.tolist()))
    out = tmp_path / "out.json"
    code, stdout, stderr = run_inprocess(capsys, *base_args(subject), "--manual", manual, "-o", out)
    assert code == 2
    assert stdout == ""
    assert not out.exists()
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("soma: error: "), stderr
    for phrase in expected:
        assert phrase in lines[0], lines[0]


def test_bad_inputs_are_one_line_exit_2_no_output(subject, tmp_path, capsys):
    out = tmp_path / "x.json"
    no_uv = tmp_path / "no_uv.obj"
    no_uv.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    not_image = tmp_path / "atlas.txt"
    not_image.write_text("hello")
    cases = [
        ([tmp_path / "none.png", "--mesh", subject["mesh"], "--suit", subject["suit"]],
         "no such file (expected an atlas image)"),
        ([not_image, "--mesh", subject["mesh"], "--suit", subject["suit"]], "not an image"),
        ([subject["atlas"], "--mesh", no_uv, "--suit", subject["suit"]], "face without texture coordinates"),
        ([subject["atlas"], "--mesh", subject["mesh"], "--suit", subject["mesh"]], "not valid JSON"),
        ([*base_args(subject), "--port", "8000"], "--port applies with --serve only"),
    ]
    for args, phrase in cases:
        code, stdout, stderr = run_inprocess(capsys, *args, "-o", out)
        assert code == 2, (args, stderr)
        assert stdout == "" and not out.exists()
        assert len(stderr.strip().splitlines()) == 1 and phrase in stderr, stderr
    from soma_cli.formats.suit import Suit, SuitAtlas, save_suit

    ids, instances = np.array(SUIT).T
    other_suit = save_suit(tmp_path / "other_suit.json", Suit("DICT_4X4_1000", 0.05, ids, instances,
                                                              atlas=SuitAtlas(100, 100, "atlas.png")))
    code, stdout, stderr = run_inprocess(capsys, subject["atlas"], "--mesh", subject["mesh"], "--suit", other_suit,
                                         "-o", out)
    assert code == 2 and stdout == "" and "the atlas is 640x480 pixels but" in stderr, stderr
    out.write_text("{}")
    code, _, stderr = run_inprocess(capsys, *base_args(subject), "-o", out)
    assert code == 2 and "exists; pass --force" in stderr
    code, stdout, stderr = run_inprocess(capsys, *base_args(subject), "-o", out, "--force")
    assert code == 0, stderr


def test_serve_refuses_a_busy_port_and_warns_for_other_addresses(subject, tmp_path, capsys):
    import socket

    out = tmp_path / "never.json"
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    try:
        code, stdout, stderr = run_inprocess(capsys, *base_args(subject), "-o", out, "--serve",
                                             "--port", busy.getsockname()[1])
    finally:
        busy.close()
    assert code == 2 and stdout == "" and "already in use" in stderr, stderr
    # an address other than loopback is used only when asked for, with a warning (192.0.2.1: TEST-NET, not ours)
    code, stdout, stderr = run_inprocess(capsys, *base_args(subject), "-o", out, "--serve", "--host", "192.0.2.1")
    assert code == 2 and "warning: serving on 192.0.2.1" in stderr and "cannot listen on 192.0.2.1" in stderr, stderr
    assert not out.exists()


# --------------------------------------------------------------------------------------- server

@pytest.fixture()
def server(subject, tmp_path):
    """An annotate server on 127.0.0.1, serving in a thread; yields (server, output path)."""
    from soma_cli.pipeline.annotate import AnnotateSession, load_inputs
    from soma_cli.web.annotate_server import AnnotatorBackend, make_server

    inputs = load_inputs(subject["atlas"], subject["mesh"], subject["suit"], inverted=False, snap_px=3.0)
    out = tmp_path / "served.json"
    session = AnnotateSession(inputs, out)
    session.annotation = session.merge(None, "manual annotation")
    backend = AnnotatorBackend(session.state, session.save_request, inputs.image_bytes, inputs.image_type)
    srv = make_server(backend)
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    yield srv, out
    srv.shutdown()
    srv.server_close()


def request(srv, method, path, body=None, headers=None, raw=None):
    """(status, parsed JSON or bytes) of one request."""
    connection = http.client.HTTPConnection(*srv.server_address[:2], timeout=10)
    data = raw if raw is not None else (json.dumps(body).encode() if body is not None else None)
    all_headers = {"Content-Type": "application/json"} if data is not None else {}
    all_headers.update(headers or {})
    connection.request(method, path, body=data, headers=all_headers)
    response = connection.getresponse()
    payload = response.read()
    connection.close()
    if response.getheader("Content-Type", "").startswith("application/json"):
        return response.status, json.loads(payload)
    return response.status, payload


def test_server_binds_loopback_and_serves_state(server):
    from soma_cli.web.annotate_server import is_loopback

    srv, _ = server
    assert srv.server_address[0] == "127.0.0.1"
    assert srv.url.startswith("http://127.0.0.1:")
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4") and not is_loopback("example.org")
    status, state = request(srv, "GET", "/api/state")
    assert status == 200
    assert {(m["id"], m["instance"]) for m in state["detected"]} == {(7, 0), (42, 0), (99, 0)}
    assert {(m["id"], m["instance"]) for m in state["missing"]} == {(300, 0), (500, 0), (12, 0), (12, 1)}
    assert [r["id"] for r in state["unassigned"]] == [12]
    assert np.abs(np.array(state["unassigned"][0]["corners"]) - whole_corners(*WHOLE[12])).max() < 0.3
    assert state["atlas"] == {"url": "/atlas", "width": WIDTH, "height": HEIGHT, "path": state["atlas"]["path"]}
    status, page = request(srv, "GET", "/")
    assert status == 200 and b"annotate.js" in page
    status, image = request(srv, "GET", "/atlas")
    assert status == 200 and image[:8] == b"\x89PNG\r\n\x1a\n"


def test_server_saves_valid_and_refuses_invalid_payloads(server):
    from soma_cli.formats.annotation import load_annotation

    srv, out = server
    c = SPLIT_CORNERS.tolist()
    read_12 = whole_corners(*WHOLE[12]).tolist()
    status, answer = request(srv, "POST", "/api/save", {"manual": [
        {"id": 300, "instance": 0, "corners": c}, {"id": 12, "instance": 1, "corners": read_12}]})
    assert status == 200 and answer["ok"], answer
    assert {(m["id"], m["instance"]) for m in answer["state"]["missing"]} == {(500, 0), (12, 0)}
    saved = load_annotation(out)
    row = np.flatnonzero(saved.markers.ids == 300)[0]
    np.testing.assert_array_equal(saved.markers.corners[row], SPLIT_CORNERS)
    assert saved.markers.manual.sum() == 2
    before = out.read_bytes()

    bad_bodies = {
        "3 corners": ({"manual": [{"id": 300, "instance": 0, "corners": [c[0], c[1], c[2], None]}]}, "300/0 has 3 corners"),
        "unknown id": ({"manual": [{"id": 301, "instance": 0, "corners": c}]}, "301/0 is not on the suit"),
        "duplicate": ({"manual": [{"id": 300, "instance": 0, "corners": c}] * 2}, "300/0 are annotated more than once"),
        "id as text": ({"manual": [{"id": "300", "instance": 0, "corners": c}]}, "\"id\""),
        "id as bool": ({"manual": [{"id": True, "instance": 0, "corners": c}]}, "\"id\""),
        "id too large": ({"manual": [{"id": 1000, "instance": 0, "corners": c}]}, "0..999"),
        "negative instance": ({"manual": [{"id": 300, "instance": -1, "corners": c}]}, "\"instance\""),
        "corners not a list": ({"manual": [{"id": 300, "instance": 0, "corners": "abcd"}]}, "corners"),
        "5 corners": ({"manual": [{"id": 300, "instance": 0, "corners": c + [c[0]]}]}, "4 entries"),
        "corner text": ({"manual": [{"id": 300, "instance": 0, "corners": [c[0], c[1], c[2], [1, "a"]]}]}, "corner 3"),
        "outside atlas": ({"manual": [{"id": 300, "instance": 0, "corners": [c[0], c[1], c[2], [700.0, 1.0]]}]},
                          "outside the 640x480 atlas"),
        "padding": ({"manual": [{"id": 300, "instance": 0, "corners": [c[0], [600.0, 100.0], c[2], c[3]]}]},
                    "in the atlas padding"),
        "extra field": ({"manual": [{"id": 300, "instance": 0, "corners": c, "note": 1}]}, "unknown fields note"),
        "detected source": ({"manual": [{"id": 300, "instance": 0, "corners": c, "source": "detected"}]}, "\"source\""),
        "no manual key": ({"markers": []}, "{\"manual\": [...]}"),
        "list body": ([1, 2], "{\"manual\": [...]}"),
        "manual not a list": ({"manual": {"id": 1}}, "must be an array"),
        "entry not an object": ({"manual": [5]}, "must be an object"),
    }
    for name, (body, phrase) in bad_bodies.items():
        status, answer = request(srv, "POST", "/api/save", body)
        assert status == 422, (name, status, answer)
        assert answer["ok"] is False and phrase in answer["errors"][0], (name, answer)
    for name, raw, expected in [("NaN", b'{"manual": [{"id": 300, "instance": 0, "corners": [[NaN, 1], null, null, null]}]}', 400),
                                ("not JSON", b"{manual", 400), ("not UTF-8", b"\xff\xfe", 400)]:
        status, answer = request(srv, "POST", "/api/save", raw=raw)
        assert status == expected and answer["ok"] is False, (name, status)
    status, _ = request(srv, "POST", "/api/save", raw=b"manual=1", headers={"Content-Type": "application/x-www-form-urlencoded"})
    assert status == 415
    assert out.read_bytes() == before                     # nothing refused was written


def test_server_caps_body_size_and_needs_a_length(server):
    srv, out = server
    connection = http.client.HTTPConnection(*srv.server_address[:2], timeout=10)
    connection.putrequest("POST", "/api/save")
    connection.putheader("Content-Type", "application/json")
    connection.putheader("Content-Length", str(2 * 1024 * 1024))
    connection.endheaders()
    response = connection.getresponse()
    assert response.status == 413
    assert b"at most 1048576" in response.read()
    connection.close()
    # a body one byte over the cap, sent whole, is refused too
    status, _ = request(srv, "POST", "/api/save", raw=b" " * (1024 * 1024 + 1))
    assert status == 413
    connection = http.client.HTTPConnection(*srv.server_address[:2], timeout=10)
    connection.putrequest("POST", "/api/save")
    connection.putheader("Content-Type", "application/json")
    connection.putheader("Transfer-Encoding", "chunked")
    connection.endheaders()
    assert connection.getresponse().status == 411
    connection.close()
    assert not out.exists()


def test_server_refuses_path_traversal_and_foreign_hosts(server):
    srv, _ = server
    assert request(srv, "GET", "/static/annotate.js")[0] == 200
    assert request(srv, "GET", "/static/annotate.css")[0] == 200
    for path in ["/static/../annotate_server.py", "/static/..%2fannotate_server.py", "/static/%2e%2e/%2e%2e/errors.py",
                 "/static/..%2F..%2F..%2Fetc%2Fpasswd", "/../../etc/passwd", "/static/", "/static/.",
                 "/static//etc/passwd", "/annotate_server.py", "/static/annotate.js/..", "/static/%00annotate.js"]:
        status, _ = request(srv, "GET", path)
        assert status in (403, 404), (path, status)
    port = srv.server_address[1]
    # DNS rebinding: a page of another name that resolves to 127.0.0.1
    assert request(srv, "GET", "/api/state", headers={"Host": f"evil.example:{port}"})[0] == 403
    status, answer = request(srv, "POST", "/api/save", {"manual": []},
                             headers={"Origin": "http://evil.example"})
    assert status == 403 and answer["ok"] is False
    assert request(srv, "GET", "/api/state", headers={"Host": f"localhost:{port}"})[0] == 200


# ------------------------------------------------------------------------------------ --serve CLI

def start_serving(subject, out: Path, *extra) -> tuple[subprocess.Popen, str]:
    """`soma annotate --serve` in a subprocess; returns it and the URL it printed on stderr."""
    process = subprocess.Popen([sys.executable, "-m", "soma_cli", "annotate", *map(str, base_args(subject)),
                                "-o", str(out), "--serve", *extra], cwd=REPO, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env={**os.environ, "SOMA_NO_PROGRESS": "1"},
                               preexec_fn=default_sigint)
    deadline = time.monotonic() + 60
    seen = []
    while time.monotonic() < deadline:
        ready, _, _ = select.select([process.stderr], [], [], 1.0)
        if ready:
            line = process.stderr.readline()
            seen.append(line)
            if "serving http://" in line:
                return process, line.split("serving ", 1)[1].split()[0]
            if not line and process.poll() is not None:
                break
    process.kill()
    raise AssertionError(f"no address printed: {''.join(seen)}")


def post(url: str, path: str, body: dict) -> tuple[int, dict]:
    host_port = url.split("//", 1)[1].rstrip("/")
    connection = http.client.HTTPConnection(host_port, timeout=10)
    connection.request("POST", path, body=json.dumps(body), headers={"Content-Type": "application/json"})
    response = connection.getresponse()
    return response.status, json.loads(response.read())


def test_serve_once_saves_and_exits_with_a_manifest(subject, tmp_path):
    out = tmp_path / "once.json"
    process, url = start_serving(subject, out, "--once")
    try:
        assert url.startswith("http://127.0.0.1:")
        status, answer = post(url, "/api/save", {"manual": [{"id": 300, "instance": 0, "corners": SPLIT_CORNERS.tolist()}]})
        assert status == 200 and answer["stopping"] is True
        stdout, stderr = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 0, stderr
    manifest = json.loads(stdout)
    assert (manifest["kind"], manifest["detected"], manifest["manual"], manifest["missing"]) == ("annotation", 3, 1, 3)
    assert out.exists()


def test_serve_stops_on_ctrl_c_with_exit_130(subject, tmp_path):
    out = tmp_path / "interrupted.json"
    process, url = start_serving(subject, out)
    try:
        c = SPLIT_CORNERS.tolist()
        status, answer = post(url, "/api/save", {"manual": [{"id": 300, "instance": 0, "corners": [c[0], c[1], None, None]}]})
        assert status == 422 and "300/0 has 2 corners" in answer["errors"][0]
        process.send_signal(signal.SIGINT)
        stdout, stderr = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 130, stderr
    assert stdout == "" and not out.exists()
    assert "Traceback" not in stderr
