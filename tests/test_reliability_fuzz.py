"""Fuzzing of every parser soma reads user files with (hypothesis): BVH, cameras (soma JSON, calibration TOML,
OpenCV YAML), suit JSON, annotation JSON (complete and manual), skin weights JSON, manifest lines on stdin,
OBJ (with and without UVs) and PLY meshes, and the model config.

Every case starts from a valid document and is mutated (values swapped for other JSON values, NaN, huge
integers, keys dropped or added, tokens deleted, repeated or replaced, text truncated or garbled; all
inputs under a few kilobytes). Each must end either parsed, with a result that survives a check (a write
and re-read gives it back, arrays are finite and in range, a model config builds), or refused with an
InputError of one line naming the file; anything else is counted unclean (tests/reliability.py) and fails
the test. Most cases call the parsers in this process; OpenCV YAML and PLY run in a memory-capped worker
process (a crash or an allocation blow-up there is a finding, not the end of the session); a sample goes
through the CLI in-process (soma_cli.app.main: exit 2 and one stderr line) and a few through real `soma`
processes. SOMA_FUZZ_SCALE multiplies the case counts.
"""

from __future__ import annotations

import atexit
import copy
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import reliability as R
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st


AREA = "fuzzing"
CASE_DIR = Path(tempfile.mkdtemp(prefix="soma-fuzz-"))
atexit.register(shutil.rmtree, CASE_DIR, True)

# Cases per parser (SOMA_FUZZ_SCALE multiplies them): about 6,000 in all, ~40 s on a busy 2-core machine.
BVH_CASES, BVH_BYTES_CASES = 1000, 200
CAMERAS_JSON_CASES, CAMERAS_TOML_CASES, CAMERAS_YAML_CASES = 700, 300, 200
SUIT_CASES, ANNOTATION_CASES, MANUAL_CASES, SKIN_WEIGHTS_CASES = 500, 500, 300, 300
MANIFEST_CASES, OBJ_CASES, OBJ_UV_CASES, PLY_CASES_N = 400, 500, 300, 200
CONFIG_CASES, CONFIG_FILE_CASES, CLI_INPROCESS_CASES = 400, 150, 80


def fuzz_settings(examples: int):
    """Deterministic cases by default (CI reruns the same ones); SOMA_FUZZ_SCALE > 1 explores new ones."""
    return settings(max_examples=R.fuzz_examples(examples), deadline=None, database=None,
                    derandomize=R.fuzz_scale() <= 1, suppress_health_check=list(HealthCheck))


def case_file(name: str, data: bytes | str) -> Path:
    path = CASE_DIR / name
    path.write_bytes(data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data)
    return path


# --- mutation strategies --------------------------------------------------------------------------------
# Hypothesis drives the cases through a seeded random generator (st.randoms): one draw per case instead of
# hundreds keeps thousands of cases within seconds, and derandomized runs repeat the same cases.

ODD_NUMBERS = [0, -1, 1, 2, 3, 4, 5, 8, 2**31, -(2**31) - 1, 2**63, 10**30, -(10**30), 10**400, 0.5, -0.0, 1e-300,
               1e300, 1e308, float("nan"), float("inf"), float("-inf")]
ODD_TEXT = ["", " ", "x", "cam_01", "DICT_4X4_1000", "soma-cameras", "../../etc/passwd", "\x00", "é", "\u202e",
            "NaN", "1e999", "{", "null"]
JUNK = ODD_TEXT + ["\n", "\t", "-", "1e999", "nan", "99999999999", "-0", "0x10", "1_000"]

randoms = st.randoms(use_true_random=True)


def random_json(rng, depth: int = 0):
    """A random JSON value: odd numbers and strings, or (not too deep) a short list or object of them."""
    kind = rng.randrange(9 if depth < 2 else 6)
    if kind == 0:
        return None
    if kind == 1:
        return rng.random() < 0.5
    if kind == 2:
        return rng.choice(ODD_NUMBERS)
    if kind == 3:
        return rng.choice([rng.randint(-(2**70), 2**70), rng.uniform(-1e6, 1e6), rng.randint(-3, 3)])
    if kind in (4, 5):
        return rng.choice(ODD_TEXT) if kind == 4 else "".join(chr(rng.randrange(32, 0x2FF)) for _ in range(rng.randrange(6)))
    if kind in (6, 7):
        return [random_json(rng, depth + 1) for _ in range(rng.randrange(5))]
    return {rng.choice(ODD_TEXT + ["id", "name", "size", "K"]): random_json(rng, depth + 1) for _ in range(rng.randrange(4))}


def _slots(document) -> list[tuple]:
    """Every (container, key) place of a JSON document."""
    found, stack = [], [document]
    while stack:
        node = stack.pop()
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for key, value in items:
            found.append((node, key))
            if isinstance(value, (dict, list)):
                stack.append(value)
    return found


def mutate_document(rng, base, extra_keys=()):
    """A deep copy of `base` with 1-4 mutations at random places: a value replaced by a random JSON value or
    an odd number, a key or element deleted, a key added, an element repeated."""
    document = copy.deepcopy(base)
    for _ in range(rng.randint(1, 4)):
        slots = _slots(document)
        if not slots:
            break
        node, key = rng.choice(slots)
        operation = rng.choice(["replace", "replace", "number", "delete", "add", "duplicate"])
        if operation == "replace":
            node[key] = random_json(rng)
        elif operation == "number":
            node[key] = rng.choice(ODD_NUMBERS)
        elif operation == "delete":
            del node[key]
        elif operation == "add" and isinstance(node, dict):
            node[rng.choice(list(extra_keys) + ODD_TEXT)] = random_json(rng)
        elif operation == "duplicate" and isinstance(node, list):
            node.append(copy.deepcopy(node[key]))
    return document


def mutated_document(base, extra_keys=()):
    return randoms.map(lambda rng: mutate_document(rng, base, extra_keys))


def to_json(document) -> str:
    return json.dumps(document, allow_nan=True)


def garble(rng, text: str, vocabulary=()) -> str:
    """`text` with 1-4 token-level edits (delete, repeat, replace, insert junk) or a truncation; tokens are
    the space-separated words when there are spaces, else characters."""
    spaced = " " in text
    tokens = text.split(" ") if spaced else list(text)
    junk = list(vocabulary) + JUNK
    for _ in range(rng.randint(1, 4)):
        if not tokens:
            break
        index = rng.randrange(len(tokens))
        operation = rng.choice(["delete", "repeat", "replace", "insert", "truncate"])
        if operation == "delete":
            del tokens[index]
        elif operation == "repeat":
            tokens.insert(index, tokens[index])
        elif operation == "replace":
            tokens[index] = rng.choice(junk)
        elif operation == "insert":
            tokens.insert(index, rng.choice(junk))
        else:
            tokens = tokens[:index]
    return (" " if spaced else "").join(tokens)


def garbled_text(text: str, vocabulary=()):
    return randoms.map(lambda rng: garble(rng, text, vocabulary))


def text_or_json_case(base):
    """Half mutated documents, half garbled JSON text."""
    return randoms.map(lambda rng: to_json(mutate_document(rng, base)) if rng.random() < 0.5
                       else garble(rng, to_json(base), ["{", "}", "[", "]", ",", ":", '"']))


# --- BVH --------------------------------------------------------------------------------------------------

BVH_VOCABULARY = ["HIERARCHY", "ROOT", "JOINT", "End", "Site", "OFFSET", "CHANNELS", "{", "}", "MOTION", "Frames:",
                  "Frame", "Time:", "Xposition", "Yrotation", "Zrotation", "6", "3", "0", "7", "-3", "0.04"]


def make_bvh(rng) -> str:
    """A valid BVH of 1-5 joints (any channel subsets and orders, End Sites), then (9 in 10) garbled."""
    n_joints = rng.randint(1, 5)
    parents = [-1] + [rng.randrange(j) for j in range(1, n_joints)]
    channels = []
    for j in range(n_joints):
        axes = rng.sample("XYZ", 3)[: rng.randint(0 if j else 1, 3)]
        position = [f"{a}position" for a in "XYZ"] if j == 0 or rng.random() < 0.3 else []
        channels.append(position + [f"{a}rotation" for a in axes])

    def number():
        return str(round(rng.uniform(-200, 200), 3))

    children = {j: [k for k in range(n_joints) if parents[k] == j] for j in range(n_joints)}
    lines = ["HIERARCHY"]

    def emit(j, depth):
        pad = "  " * depth
        lines.extend([f"{pad}{'ROOT' if j == 0 else 'JOINT'} j{j}", pad + "{",
                      f"{pad}  OFFSET {number()} {number()} {number()}",
                      f"{pad}  CHANNELS {len(channels[j])} {' '.join(channels[j])}"])
        for child in children[j]:
            emit(child, depth + 1)
        if not children[j]:
            lines.extend([f"{pad}  End Site", pad + "  {", f"{pad}    OFFSET 0 {number()} 0", pad + "  }"])
        lines.append(pad + "}")

    emit(0, 0)
    n_frames = rng.randint(0, 4)
    n_channels = sum(len(c) for c in channels)
    lines += ["MOTION", f"Frames: {n_frames}", f"Frame Time: {rng.choice(['0.04', '0.0333333', '1'])}"]
    lines += [" ".join(number() for _ in range(n_channels)) for _ in range(n_frames)]
    text = "\n".join(lines) + "\n"
    if rng.random() < 0.1:
        return text
    return garble(rng, text.replace("\n", " \n "), BVH_VOCABULARY).replace(" \n ", "\n")


def bvh_text():
    return randoms.map(make_bvh)


def splice_bytes(rng, data: bytes) -> bytes:
    """Random bytes (NUL, invalid UTF-8 ...) put into the middle of `data`."""
    middle = rng.randrange(len(data) + 1)
    return data[:middle] + bytes(rng.randrange(256) for _ in range(rng.randint(1, 8))) + data[middle:]


def bvh_round_trip(motion) -> None:
    """A parsed motion is finite, and formatting and re-parsing it gives it back exactly."""
    from soma_cli.formats.bvh import format_bvh, parse_bvh

    assert motion.values.shape == (motion.n_frames, motion.skeleton.n_channels)
    assert np.isfinite(motion.values).all() and np.isfinite(motion.skeleton.offsets).all()
    again = parse_bvh(format_bvh(motion))
    assert again.skeleton.names == motion.skeleton.names
    assert np.array_equal(again.skeleton.parents, motion.skeleton.parents)
    assert again.skeleton.channels == motion.skeleton.channels
    assert np.array_equal(again.values, motion.values) and again.frame_time == motion.frame_time
    assert np.isfinite(motion.world_transforms()).all()


def test_fuzz_bvh_parser():
    @fuzz_settings(BVH_CASES)
    @given(bvh_text())
    def case(text):
        from soma_cli.formats.bvh import parse_bvh

        R.classify_call(AREA, "BVH text (parse_bvh)", lambda: parse_bvh(text, "case.bvh"), bvh_round_trip,
                        names="case.bvh")

    case()
    R.assert_clean(AREA, "BVH text (parse_bvh)", at_least=R.fuzz_examples(BVH_CASES))


def test_fuzz_bvh_file_bytes():
    @fuzz_settings(BVH_BYTES_CASES)
    @given(st.binary(max_size=300) | randoms.map(lambda rng: splice_bytes(rng, make_bvh(rng).encode("latin-1", "replace"))))
    def case(data):
        from soma_cli.formats.bvh import read_bvh

        path = case_file("bytes.bvh", data)
        R.classify_call(AREA, "BVH file bytes (read_bvh)", lambda: read_bvh(path), bvh_round_trip, names=str(path))

    case()
    R.assert_clean(AREA, "BVH file bytes (read_bvh)", at_least=R.fuzz_examples(BVH_BYTES_CASES))


# --- cameras ----------------------------------------------------------------------------------------------

CAMERAS = {"format": "soma-cameras", "version": 1, "world": {"up": "z", "units": "m"}, "cameras": [
    {"name": "cam_01", "size": [640, 480], "K": [[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]],
     "dist": [-0.1, 0.01, 0.0, 0.0], "R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "t": [0.0, 0.0, 3.0],
     "fps": 25.0},
    {"name": "cam_02", "size": [640, 480], "K": [[520.0, 0.0, 320.0], [0.0, 520.0, 240.0], [0.0, 0.0, 1.0]],
     "dist": [0.0, 0.0, 0.0, 0.0, 0.0], "R": [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]],
     "t": [0.1, 0.0, 2.5]}]}

TOML = """[cam_1]
name = "cam_01"
size = [ 640, 480 ]
matrix = [ [ 500.0, 0.0, 319.5 ], [ 0.0, 500.0, 239.5 ], [ 0.0, 0.0, 1.0 ] ]
distortions = [ -0.1, 0.01, 0.0, 0.0 ]
rotation = [ 0.1, -0.2, 0.05 ]
translation = [ 0.0, 0.0, 3.0 ]
fisheye = false

[cam_2]
name = "cam_02"
size = [ 640.0, 480.0 ]
matrix = [ [ 520.0, 0.0, 320.0 ], [ 0.0, 520.0, 240.0 ], [ 0.0, 0.0, 1.0 ] ]
distortions = [ 0.0, 0.0, 0.0, 0.0, 0.0 ]
rotation = [ [ 1.0, 0.0, 0.0 ], [ 0.0, 1.0, 0.0 ], [ 0.0, 0.0, 1.0 ] ]
translation = [ 0.1, 0.0, 2.5 ]

[metadata]
adjusted = false
"""

OPENCV_YAML = """%YAML:1.0
---
camera_name: cam_01
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 500., 0., 319.5, 0., 500., 239.5, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.1, 0.01, 0., 0., 0. ]
R: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ 0.1, -0.2, 0.05 ]
T: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ 0., 0., 3. ]
"""


def rig_round_trip(rig) -> None:
    """A parsed rig is usable (stacked arrays, finite) and survives soma's JSON write and re-read exactly."""
    from soma_cli.formats.cameras import cameras_from_json_dict, cameras_to_json_dict

    assert len(rig) >= 1
    for array in (rig.K, rig.dist, rig.R, rig.t):
        assert np.isfinite(array).all()
    assert (np.asarray(rig.sizes) > 0).all()
    again = cameras_from_json_dict(json.loads(json.dumps(cameras_to_json_dict(rig), allow_nan=False)), "again")
    assert again == rig


def test_fuzz_cameras_json():
    @fuzz_settings(CAMERAS_JSON_CASES)
    @given(text_or_json_case(CAMERAS))
    def case(text):
        from soma_cli.formats.cameras import load_cameras

        path = case_file("cameras.json", text)
        R.classify_call(AREA, "cameras JSON (load_cameras)", lambda: load_cameras(path), rig_round_trip, names=str(path))

    case()
    R.assert_clean(AREA, "cameras JSON (load_cameras)", at_least=R.fuzz_examples(CAMERAS_JSON_CASES))


def test_fuzz_cameras_toml():
    @fuzz_settings(CAMERAS_TOML_CASES)
    @given(garbled_text(TOML, ["[", "]", "=", ",", '"', "[cameras.0]", "ignore = true", "fisheye = true", "1e999"]))
    def case(text):
        from soma_cli.formats.cameras import load_cameras

        path = case_file("calibration.toml", text)
        R.classify_call(AREA, "calibration TOML (load_cameras)", lambda: load_cameras(path), rig_round_trip,
                        names=str(path))

    case()
    R.assert_clean(AREA, "calibration TOML (load_cameras)", at_least=R.fuzz_examples(CAMERAS_TOML_CASES))


@pytest.fixture(scope="module")
def isolated():
    worker = R.IsolatedParsers()
    yield worker
    worker.close()


def classify_isolated(worker, what: str, parser: str, data: bytes, suffix: str) -> str:
    outcome, message = worker.parse(parser, data, suffix)
    if outcome == "parsed":
        return R.record(AREA, what, "correct")
    if outcome == "input_error" and R.one_line(message) and f"case{suffix}" in message:
        return R.record(AREA, what, "clean_error")
    return R.record(AREA, what, "unclean", f"{outcome}: {message}")


def test_fuzz_cameras_opencv_yaml(isolated):
    @fuzz_settings(CAMERAS_YAML_CASES)
    @given(garbled_text(OPENCV_YAML, ["!!opencv-matrix", "rows:", "cols:", "dt:", "data:", "[", "]", "d", "f", "3u",
                                      "-1", "%YAML:1.0", "<?xml"]))
    def case(text):
        classify_isolated(isolated, "OpenCV YAML camera (load_cameras, isolated)", "cameras", text.encode(), ".yml")

    case()
    R.assert_clean(AREA, "OpenCV YAML camera (load_cameras, isolated)", at_least=R.fuzz_examples(CAMERAS_YAML_CASES))


# --- suit, annotation, skin weights ------------------------------------------------------------------------

SUIT = {"format": "soma-suit", "version": 1, "dictionary": "DICT_4X4_1000", "marker_size_m": 0.04,
        "quiet_zone_cells": 1, "atlas": {"width": 1024, "height": 1024, "image": "suit_atlas.png"},
        "mesh": "skin_bind_uv.obj",
        "markers": [{"id": 3, "instance": 0, "position": [0.1, 1.2, 0.05]},
                    {"id": 3, "instance": 1, "position": [-0.1, 1.0, 0.05]},
                    {"id": 999, "instance": 0, "position": [0.0, 0.5, 0.1]}]}


def suit_round_trip(suit) -> None:
    from soma_cli.formats.suit import load_suit, save_suit

    again = load_suit(save_suit(CASE_DIR / "again.suit.json", suit))
    assert np.array_equal(again.ids, suit.ids) and np.array_equal(again.instances, suit.instances)
    assert again.dictionary == suit.dictionary and again.marker_size_m == suit.marker_size_m
    assert again.atlas == suit.atlas and again.quiet_zone_cells == suit.quiet_zone_cells
    assert (again.positions is None) == (suit.positions is None)


def test_fuzz_suit_json():
    @fuzz_settings(SUIT_CASES)
    @given(text_or_json_case(SUIT) | st.binary(max_size=200).map(lambda b: b.decode("latin-1")))
    def case(text):
        from soma_cli.formats.suit import load_suit

        path = case_file("suit.json", text.encode("latin-1", "replace") if not text.isascii() else text)
        R.classify_call(AREA, "suit JSON (load_suit)", lambda: load_suit(path), suit_round_trip, names=str(path))

    case()
    R.assert_clean(AREA, "suit JSON (load_suit)", at_least=R.fuzz_examples(SUIT_CASES))


ANNOTATION = {"format": "soma-annotation", "version": 1, "atlas": {"path": "atlas.png", "width": 640, "height": 480},
              "dictionary": "DICT_4X4_1000",
              "markers": [{"id": 7, "instance": 0, "source": "detected",
                           "corners": [[39.5, 39.5], [123.5, 39.5], [123.5, 123.5], [39.5, 123.5]]},
                          {"id": 300, "instance": 1, "source": "manual",
                           "corners": [[277.5, 329.5], [441.5, 329.5], [441.5, 413.5], [277.5, 413.5]]}],
              "missing": [{"id": 500, "instance": 0}]}
MANUAL = {"format": "soma-annotation", "version": 1,
          "markers": [{"id": 300, "instance": 0, "corners": [[277.5, 329.5], None, None, [277.5, 413.5]]},
                      {"id": 300, "instance": 0, "corners": [None, [441.5, 329.5], [441.5, 413.5], None]}]}


def annotation_round_trip(annotation) -> None:
    from soma_cli.formats.annotation import load_annotation, save_annotation

    corners = annotation.markers.corners
    assert np.isfinite(corners).all()
    save_annotation(CASE_DIR / "again.annotation.json", annotation)
    again = load_annotation(CASE_DIR / "again.annotation.json")
    order, again_order = (np.lexsort((m.instances, m.ids)) for m in (annotation.markers, again.markers))
    assert np.array_equal(again.markers.corners[again_order], corners[order])
    assert np.array_equal(again.missing, annotation.missing)


def manual_check(annotation) -> None:
    corners = annotation.markers.corners
    given_corners = np.isfinite(corners).all(axis=2)
    assert (given_corners.any(axis=1)).all() and not np.isinf(corners).any()


def test_fuzz_annotation_json():
    @fuzz_settings(ANNOTATION_CASES)
    @given(text_or_json_case(ANNOTATION))
    def case(text):
        from soma_cli.formats.annotation import load_annotation

        path = case_file("atlas.annotation.json", text)
        R.classify_call(AREA, "annotation JSON (load_annotation)", lambda: load_annotation(path), annotation_round_trip,
                        names=str(path))

    case()
    R.assert_clean(AREA, "annotation JSON (load_annotation)", at_least=R.fuzz_examples(ANNOTATION_CASES))


def test_fuzz_manual_annotation_json():
    @fuzz_settings(MANUAL_CASES)
    @given(text_or_json_case(MANUAL))
    def case(text):
        from soma_cli.formats.annotation import load_annotation

        path = case_file("manual.json", text)
        R.classify_call(AREA, "manual corners JSON (load_annotation partial)", lambda: load_annotation(path, partial=True),
                        manual_check, names=str(path))

    case()
    R.assert_clean(AREA, "manual corners JSON (load_annotation partial)", at_least=R.fuzz_examples(MANUAL_CASES))


SKIN_WEIGHTS = {"format": "soma-skin-weights", "version": 1, "n_vertices": 4, "joints": ["Hips", "Spine"],
                "weights": {"Hips": [[0, 1.0], [1, 0.5], [2, 0.25]], "Spine": [[1, 0.5], [2, 0.75], [3, 1.0]]}}


def test_fuzz_skin_weights_json():
    @fuzz_settings(SKIN_WEIGHTS_CASES)
    @given(text_or_json_case(SKIN_WEIGHTS))
    def case(text):
        from soma_cli.formats.subject import load_skin_weights

        def check(result):
            weights, names = result
            assert weights.shape == (weights.shape[0], len(names)) and np.isfinite(weights).all()
            assert np.allclose(weights.sum(axis=1), 1.0)

        path = case_file("skin_weights.json", text)
        R.classify_call(AREA, "skin weights JSON (load_skin_weights)", lambda: load_skin_weights(path), check,
                        names=str(path))

    case()
    R.assert_clean(AREA, "skin weights JSON (load_skin_weights)", at_least=R.fuzz_examples(SKIN_WEIGHTS_CASES))


# --- manifests on stdin -----------------------------------------------------------------------------------

MANIFEST_LINE = {"kind": "tracks", "path": "shot.tracks.zarr", "frames": 60, "landmarks": 240}


def manifest_lines(rng) -> list[str]:
    """0-5 lines: valid manifest lines, mutated ones, other JSON values, text."""
    makers = [lambda: to_json(MANIFEST_LINE), lambda: to_json(mutate_document(rng, MANIFEST_LINE)),
              lambda: to_json(random_json(rng)), lambda: garble(rng, to_json(MANIFEST_LINE)), lambda: ""]
    return [rng.choice(makers)() for _ in range(rng.randrange(6))]


def test_fuzz_stdin_manifests():
    @fuzz_settings(MANIFEST_CASES)
    @given(randoms.map(manifest_lines))
    def case(lines):
        from soma_cli.formats import manifest

        text = "\n".join(lines)

        def check(records):
            assert all(isinstance(r, dict) and isinstance(r["kind"], str) and isinstance(r["path"], str) for r in records)
            assert len(records) == sum(1 for line in text.splitlines() if line.strip())

        def parse():
            try:
                return manifest.read_stdin_manifests(io.StringIO(text))
            finally:
                manifest._stdin_cache = None

        R.classify_call(AREA, "manifest lines on stdin (read_stdin_manifests)", parse, check, names="stdin")

    case()
    R.assert_clean(AREA, "manifest lines on stdin (read_stdin_manifests)", at_least=R.fuzz_examples(MANIFEST_CASES))


# --- meshes -----------------------------------------------------------------------------------------------

OBJ = """# a tetrahedron
v 0 0 0
v 1 0 0
v 0 1 0
v 0 0 1
vn 0 0 1
f 1 3 2
f 1 2 4
f 1 4 3
f 2 3 4 1
"""
OBJ_UV = """v 0 0 0
v 1 0 0
v 0 1 0
v 1 1 0
vt 0 0
vt 1 0
vt 0 1
vt 1 1
f 1/1 2/2 3/3
f 2/2/1 4/4/1 3/3/1
"""
OBJ_VOCABULARY = ["v", "vt", "vn", "f", "1", "-1", "0", "2/2", "1//1", "/", "nan", "1e999", "99999999999999", "\n"]


def mesh_check(result) -> None:
    vertices, faces = result[0], result[1]
    assert vertices.ndim == 2 and vertices.shape[1] == 3 and np.isfinite(vertices).all()
    assert faces.ndim == 2 and faces.shape[1] == 3 and len(faces) > 0
    assert faces.min() >= 0 and faces.max() < len(vertices)
    if len(result) == 4:
        uv, uv_faces = result[2], result[3]
        assert np.isfinite(uv).all() and uv_faces.shape == faces.shape
        assert uv_faces.min() >= 0 and uv_faces.max() < len(uv)


def test_fuzz_obj():
    @fuzz_settings(OBJ_CASES)
    @given(garbled_text(OBJ.replace("\n", " \n "), OBJ_VOCABULARY))
    def case(text):
        from soma_cli.formats.mesh import read_mesh

        path = case_file("mesh.obj", text.replace(" \n ", "\n"))
        R.classify_call(AREA, "OBJ mesh (read_mesh)", lambda: read_mesh(path), mesh_check, names=str(path))

    case()
    R.assert_clean(AREA, "OBJ mesh (read_mesh)", at_least=R.fuzz_examples(OBJ_CASES))


def test_fuzz_obj_with_uv():
    @fuzz_settings(OBJ_UV_CASES)
    @given(garbled_text(OBJ_UV.replace("\n", " \n "), OBJ_VOCABULARY))
    def case(text):
        from soma_cli.formats.mesh import read_obj_uv

        path = case_file("mesh_uv.obj", text.replace(" \n ", "\n"))
        R.classify_call(AREA, "OBJ mesh with UVs (read_obj_uv)", lambda: read_obj_uv(path), mesh_check, names=str(path))

    case()
    R.assert_clean(AREA, "OBJ mesh with UVs (read_obj_uv)", at_least=R.fuzz_examples(OBJ_UV_CASES))


PLY_ASCII = """ply
format ascii 1.0
comment tetrahedron
element vertex 4
property float x
property float y
property float z
element face 4
property list uchar int vertex_indices
end_header
0 0 0
1 0 0
0 1 0
0 0 1
3 0 2 1
3 0 1 3
3 0 3 2
3 1 2 3
"""


def ply_binary(n_vertices_declared: int, n_faces_declared: int) -> bytes:
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {n_vertices_declared}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {n_faces_declared}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], "<f4").tobytes()
    faces = b"".join(b"\x03" + np.array(f, "<i4").tobytes() for f in ([0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]))
    return header + vertices + faces


PLY_CASES = (garbled_text(PLY_ASCII.replace("\n", " \n "), ["element", "vertex", "face", "property", "list", "uchar",
                                                             "int", "float", "end_header", "4000000000", "-1"])
             .map(lambda t: t.replace(" \n ", "\n").encode())
             | st.tuples(st.sampled_from([0, 1, 3, 4, 5, 10**6, 2**31, 4 * 10**9, 10**15]),
                         st.sampled_from([0, 1, 4, 5, 10**6, 2**31, 10**15]), st.integers(0, 400))
             .map(lambda args: ply_binary(args[0], args[1])[: len(ply_binary(args[0], args[1])) - args[2]]))


def test_fuzz_ply(isolated):
    @fuzz_settings(PLY_CASES_N)
    @given(PLY_CASES)
    def case(data):
        classify_isolated(isolated, "PLY mesh (read_mesh, isolated)", "mesh", data, ".ply")

    case()
    R.assert_clean(AREA, "PLY mesh (read_mesh, isolated)", at_least=R.fuzz_examples(PLY_CASES_N))


# --- model config -----------------------------------------------------------------------------------------


def model_config_base() -> dict:
    from soma_cli.model.checkpoint import ModelConfig

    return ModelConfig("unet", 18, 64, ["root", "elbow", "wrist"], "ab" * 32,
                       training={"canonical": "c.zarr", "epochs": 3}).to_dict()


def config_builds(config) -> None:
    """An accepted config round-trips and builds a network (on torch's meta device: shapes, no memory)."""
    import torch

    from soma_cli.model.checkpoint import ModelConfig, build_model

    assert ModelConfig.from_dict(json.loads(json.dumps(config.to_dict())), "again") == config
    with torch.device("meta"):
        build_model(config)


def test_fuzz_model_config_dict():
    @fuzz_settings(CONFIG_CASES)
    @given(st.deferred(lambda: mutated_document(model_config_base(), ["widths", "dropout", "training", "ablation"])))
    def case(document):
        from soma_cli.model.checkpoint import ModelConfig

        R.classify_call(AREA, "model config (ModelConfig.from_dict)", lambda: ModelConfig.from_dict(document, "config.json"),
                        config_builds, names="config.json")

    case()
    R.assert_clean(AREA, "model config (ModelConfig.from_dict)", at_least=R.fuzz_examples(CONFIG_CASES))


def test_fuzz_model_config_file():
    @fuzz_settings(CONFIG_FILE_CASES)
    @given(st.deferred(lambda: text_or_json_case(model_config_base())))
    def case(text):
        from soma_cli.model.checkpoint import load_config

        folder = CASE_DIR / "model"
        folder.mkdir(exist_ok=True)
        case_file("model/config.json", text)
        R.classify_call(AREA, "model folder config.json (load_config)", lambda: load_config(folder), config_builds,
                        names=str(folder / "config.json"))

    case()
    R.assert_clean(AREA, "model folder config.json (load_config)", at_least=R.fuzz_examples(CONFIG_FILE_CASES))


# --- the same parsers through the CLI ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def cli_inputs():
    """Valid files around the one being fuzzed: a camera video stand-in, cameras, a suit, a BVH motion, a model
    folder's parent."""
    folder = CASE_DIR / "cli"
    (folder / "videos").mkdir(parents=True, exist_ok=True)
    (folder / "videos" / "cam_01.mkv").write_bytes(b"not really a video")
    (folder / "cameras.json").write_text(json.dumps(CAMERAS))
    (folder / "suit.json").write_text(json.dumps(SUIT))
    (folder / "model").mkdir(exist_ok=True)
    return folder


CLI_CASES = st.one_of(
    bvh_text().map(lambda t: ("bvh", t)),
    text_or_json_case(CAMERAS).map(lambda t: ("cameras", t)),
    text_or_json_case(SUIT).map(lambda t: ("suit", t)),
    randoms.map(lambda rng: ("stdin", "\n".join(manifest_lines(rng)))),
    garbled_text(OBJ.replace("\n", " \n "), OBJ_VOCABULARY).map(lambda t: ("obj", t.replace(" \n ", "\n"))),
    st.deferred(lambda: text_or_json_case(model_config_base())).map(lambda t: ("config", t)),
)


def cli_call(kind: str, text: str, folder: Path) -> tuple[list, str]:
    """(soma arguments, stdin) that make the CLI read `text` as its first input."""
    out = folder / "out.zarr"
    if kind == "bvh":
        return ["info", case_file("cli.bvh", text)], ""
    if kind == "cameras":
        return ["detect", folder / "videos", "--cameras", case_file("cli_cameras.json", text), "-o", out], ""
    if kind == "suit":
        return ["detect", folder / "videos", "--cameras", folder / "cameras.json", "--suit",
                case_file("cli_suit.json", text), "-o", out], ""
    if kind == "stdin":
        return ["triangulate", "-o", out], text
    if kind == "obj":
        mesh = case_file("cli_skin.obj", text)
        return ["bind", "--skin", mesh, "--muscle", mesh, "--bone", mesh, "--skin-weights", folder / "w.json",
                "--skeleton", folder / "s.bvh", "--uv-mesh", mesh, "--suit", folder / "suit.json", "-o", out], ""
    (CASE_DIR / "model").mkdir(exist_ok=True)
    case_file("model/config.json", text)
    return ["infer", CASE_DIR / "model", "--motion", case_file("cli.bvh", "HIERARCHY"), "--device", "cpu", "-o", out], ""


def test_fuzz_through_the_cli_in_process(cli_inputs):
    @fuzz_settings(CLI_INPROCESS_CASES)
    @given(CLI_CASES)
    def case(case):
        kind, text = case
        args, stdin = cli_call(kind, text, cli_inputs)
        code, out, err = R.run_cli_inprocess(args, stdin)
        # the stand-in video is not a video: detect may pass every check of the fuzzed file and then stop there
        R.classify_cli(AREA, "CLI in-process, exit 2 and one line (soma_cli.app.main)", code, out, err,
                       success_ok=kind == "bvh")

    case()
    R.assert_clean(AREA, "CLI in-process, exit 2 and one line (soma_cli.app.main)", at_least=R.fuzz_examples(CLI_INPROCESS_CASES))


def test_fuzz_through_real_soma_processes(cli_inputs):
    """Two cases of each kind through `python -m soma_cli`, all started at once: exit 2 (or, for a valid BVH,
    0) and one stderr line, no traceback, in a real process."""
    started = []
    for kind, texts in FIXED_CLI_CASES.items():
        for index, text in enumerate(texts):
            folder = cli_inputs / f"real_{kind}_{index}"
            folder.mkdir(exist_ok=True)
            for name in ("videos", "cameras.json"):
                if not (folder / name).exists():
                    (folder / name).symlink_to(cli_inputs / name)
            args, stdin = cli_call_in(kind, text, folder)
            process = subprocess.Popen([sys.executable, "-m", "soma_cli", *map(str, args)], stdin=subprocess.PIPE,
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                       env={**os.environ, "SOMA_NO_PROGRESS": "1"})
            started.append((kind, process, stdin))
    for kind, process, stdin in started:
        out, err = process.communicate(stdin, timeout=180)
        R.classify_cli(AREA, "real soma processes, exit 2 and one line", process.returncode, out, err,
                       success_ok=kind == "bvh")
    R.assert_clean(AREA, "real soma processes, exit 2 and one line", at_least=len(started))


def cli_call_in(kind: str, text: str, folder: Path) -> tuple[list, str]:
    """cli_call with the case's files in `folder` (each real process gets its own)."""
    out = folder / "out.zarr"
    path = folder / {"bvh": "case.bvh", "cameras": "cameras_case.json", "suit": "suit_case.json",
                     "config": "model/config.json"}[kind]
    path.parent.mkdir(exist_ok=True)
    path.write_text(text)
    if kind == "bvh":
        return ["info", path], ""
    if kind == "cameras":
        return ["detect", folder / "videos", "--cameras", path, "-o", out], ""
    if kind == "suit":
        return ["detect", folder / "videos", "--cameras", folder / "cameras.json", "--suit", path, "-o", out], ""
    return ["infer", path.parent, "--motion", folder / "none.bvh", "--device", "cpu", "-o", out], ""


# The real-process cases: each one a finding of the in-process fuzzing before it was fixed.
FIXED_CLI_CASES = {
    "bvh": ["HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 3 Xposition Yposition Zposition\n}\nMOTION\nFrames: 1\n"
            "Frame Time: 0.04\n1 2 3\n",
            "HIERARCHY\nROOT a\n{\nOFFSET 0 0 nan\nCHANNELS 1 Xrotation\n}\nMOTION\nFrames: 1\nFrame Time: 0.04\n0\n"],
    "cameras": [to_json({**CAMERAS, "cameras": [{**CAMERAS["cameras"][0], "size": [2**63, 480]}]}), "[" * 100000],
    "suit": [to_json({**SUIT, "markers": [{"id": 10**30, "instance": 0}]}), "\xff\xfe{"],
    "config": [to_json({**model_config_base(), "ablation": []}),
               to_json({**model_config_base(), "loss_weights": {"data": 10**400}})],
}
