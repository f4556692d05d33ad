"""One way of reading soma's files (formats.textfile over errors.read_error; issue 20): every JSON reader gives
the same one-line message for the same trouble (missing, a folder, binary, broken JSON, another format, a newer
version), the atlas image has one reader (bind and annotate), and the detections-store rows one writer whose
block-by-block and all-at-once paths write the same store."""

from __future__ import annotations

import json

import numpy as np
import pytest

from soma_cli.errors import InputError


def _suit(path):
    from soma_cli.formats.suit import load_suit

    return load_suit(path)


def _cameras(path):
    from soma_cli.formats.cameras import load_cameras

    return load_cameras(path)


def _annotation(path):
    from soma_cli.formats.annotation import load_annotation

    return load_annotation(path)


def _skin_weights(path):
    from soma_cli.formats.subject import load_skin_weights

    return load_skin_weights(path)


def _subject(path):
    from soma_cli.formats.subject import load_subject

    return load_subject(path.parent)


def _joint_map(path):
    from soma_cli.pipeline.motion import read_joint_map

    return read_joint_map(path)


def _openpose(path):
    from soma_cli.formats.openpose import read_openpose_folder

    return read_openpose_folder(path.parent)


# reader, file name, format name (None: not one of soma's headed formats), the file it should be
READERS = {
    "suit": (_suit, "suit.json", "soma-suit", "a suit file"),
    "cameras": (_cameras, "cameras.json", "soma-cameras", "a soma cameras file"),
    "annotation": (_annotation, "atlas.annotation.json", "soma-annotation", "an annotation file"),
    "skin weights": (_skin_weights, "weights.json", "soma-skin-weights", "a skin weights file"),
    "subject": (_subject, "subject.json", "soma-subject", "a soma subject index"),
    "joint map": (_joint_map, "map.json", None, "a joint map JSON file"),
    "openpose": (_openpose, "cam01.0000.json", None, "an OpenPose JSON file"),
}


def _message(reader, path) -> str:
    with pytest.raises(InputError) as caught:
        reader(path)
    text = str(caught.value)
    assert "\n" not in text and "Traceback" not in text
    return text


@pytest.mark.parametrize("name", sorted(READERS))
def test_every_json_reader_words_read_errors_alike(tmp_path, name):
    reader, file_name, _format, _what = READERS[name]
    path = tmp_path / "in" / file_name
    path.parent.mkdir()
    if name not in ("subject", "openpose"):  # folders of files: their own messages name what is missing
        assert _message(reader, path).startswith(f"{path}: no such file (expected ")
        path.mkdir()
        assert _message(reader, path).startswith(f"{path}: is a directory, not ")
        path.rmdir()
    path.write_bytes(b'{"format": "x", "name": "\xff\xfe"}')
    assert _message(reader, path).startswith(f"{path}: not a text file (expected ")
    path.write_text('{"format": "x",\n "version": 1,,}')
    assert _message(reader, path).startswith(f"{path}:2: not valid JSON: Expecting property name")
    path.write_text('{"format": ' + '[' * 100000 + ']' * 100000 + '}')
    assert _message(reader, path).startswith(f"{path}: JSON nested too deeply; expected ")
    path.write_text('{"format": "x", "version": ' + "9" * 5000 + "}")
    assert _message(reader, path).startswith(f"{path}: not valid JSON: ")


@pytest.mark.parametrize("name", sorted(name for name, reader in READERS.items() if reader[2]))
def test_every_soma_json_format_checks_its_header_alike(tmp_path, name):
    reader, file_name, format_name, what = READERS[name]
    path = tmp_path / file_name
    cases = [
        ({"version": 1}, f'{path}: not {what} (no "format": "{format_name}" field)'),
        ({"format": "soma-other", "version": 1}, f'{path}: format is "soma-other"; expected "{format_name}" ({what})'),
        ({"format": format_name, "version": "1"}, f'{path}: "version" must be the integer 1, got "1"'),
        ({"format": format_name, "version": True}, f'{path}: "version" must be the integer 1, got true'),
        ({"format": format_name, "version": 2}, f"{path}: version 2 is newer than this soma reads (1); upgrade soma"),
        ({"format": format_name, "version": 0}, f"{path}: version 0 is not a valid version (expected 1)"),
    ]
    if name != "cameras":  # a calibration file not starting with "{" is read as TOML
        cases.append(([1, 2], f'{path}: expected a JSON object with "format": "{format_name}" ({what}), got [1, 2]'))
    for document, expected in cases:
        path.write_text(json.dumps(document))
        assert _message(reader, path) == expected


def test_a_non_finite_number_is_refused_where_the_format_says_so(tmp_path):
    path = tmp_path / "a.json"
    path.write_text('{"format": "soma-annotation", "version": 1, "x": NaN}')
    assert _message(_annotation, path) == f"{path}: NaN is not a number soma accepts (all numbers must be finite)"


def test_a_refused_write_is_worded_alike_for_text_files_and_the_model(tmp_path):
    """errors.write_error: formats.textfile's atomic writes and the model's files say what to do alike."""
    import errno

    from soma_cli.errors import write_error
    from soma_cli.formats.textfile import write_text_atomic
    from soma_cli.model.checkpoint import _write_atomic

    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    path = blocker / "out.json"  # its folder is a file: ENOTDIR, whoever the user is
    expected = f"{path}: cannot write: Not a directory; choose an output where this user may write"
    assert _message(lambda p: write_text_atomic(p, "{}"), path) == expected
    assert _message(lambda p: _write_atomic(p, b"{}"), path) == expected
    assert list(tmp_path.iterdir()) == [blocker] and blocker.read_text() == "x"
    full = str(write_error("m/config.json", OSError(errno.ENOSPC, "No space left on device")))
    assert full == "m/config.json: cannot write: No space left on device; free space or choose another output"


def test_the_atlas_image_has_one_reader_for_bind_and_annotate(tmp_path):
    """One reader (formats.suit.read_atlas_image): bind's search of the atlas and annotate's page get the same
    image and the same messages."""
    import cv2

    from soma_cli.formats.suit import read_atlas_image
    from soma_cli.pipeline.annotate import read_atlas_image as annotate_image

    grey = (np.arange(12 * 20, dtype=np.uint8).reshape(12, 20) * 3) % 251
    path = tmp_path / "atlas.png"
    cv2.imwrite(str(path), grey)
    image, data = read_atlas_image(path)
    assert np.array_equal(image, grey) and data == path.read_bytes()
    shown, shown_bytes, mime = annotate_image(path)
    assert np.array_equal(shown, grey) and shown_bytes == data and mime == "image/png"
    deep = tmp_path / "deep.png"
    cv2.imwrite(str(deep), grey.astype(np.uint16) * 200)
    text = tmp_path / "atlas.txt"
    text.write_text("hello")
    cases = [(tmp_path / "none.png", "no such file (expected an atlas image)"),
             (tmp_path, "is a directory, not an atlas image"),
             (text, "not an image OpenCV can read; give the atlas as PNG or JPEG"),
             (deep, "a uint16 image; the atlas must be 8-bit per channel")]
    for bad, expected in cases:
        assert _message(read_atlas_image, bad) == f"{bad}: {expected}"
        assert _message(annotate_image, bad) == f"{bad}: {expected}"


def _rows(seed: int, n_cameras: int, n_frames: int, n: int) -> dict:
    rng = np.random.default_rng(seed)
    corners = rng.uniform(0, 100, (n, 4, 2)).astype(np.float32)
    corners[: n // 10, 0, 0] = 5.0  # ties on the first corner's x: the order is still total
    return {"camera": rng.integers(0, n_cameras, n), "frame": rng.integers(0, n_frames, n),
            "marker": rng.integers(-2, 30, n), "marker_id": rng.integers(0, 40, n), "corners": corners,
            "quality": rng.uniform(0, 1, (n, 4)), "filled": rng.uniform(size=n) < 0.2}


def test_detections_rows_in_blocks_write_the_store_written_at_once(tmp_path):
    """formats.detections: rows appended one (camera, frame range) block at a time (soma detect's videos) give
    the arrays of all rows written at once (the OpenPose import, the synthetic subject): sorted by camera,
    frame, detected before filled, id; the offsets index them."""
    from soma_cli.capture.detection import row_order
    from soma_cli.formats.detections import DetectionRows, write_detections
    from soma_cli.formats.store import create_store, open_store

    C, T = 3, 40
    rows = _rows(0, C, T, 2000)
    attrs = {"cameras": ["a", "b", "c"], "image_sizes": [[100, 100]] * C, "fps": 25.0, "n_frames": T,
             "dictionary": "DICT_4X4_50", "calibration": {}, "n_markers": 30, "n_landmarks": 120}
    decoded = np.ones((C, T), dtype=bool)
    decoded[1, 7] = False
    with create_store(tmp_path / "once.zarr", "detections", attrs=attrs) as writer:
        assert write_detections(writer, C, T, **rows, decoded=decoded) == 2000
    with create_store(tmp_path / "blocks.zarr", "detections", attrs=attrs) as writer:
        blocks = DetectionRows(writer, C, T, chunk_rows=256)
        for camera in range(C):
            for first in range(0, T, 16):
                mine = (rows["camera"] == camera) & (rows["frame"] >= first) & (rows["frame"] < first + 16)
                blocks.append(**{name: value[mine] for name, value in rows.items()})
        assert blocks.finish(decoded) == 2000
    order = row_order(rows["camera"], rows["frame"], rows["filled"], rows["marker_id"], rows["corners"])
    with create_store(tmp_path / "spilled.zarr", "detections", attrs=attrs) as writer:
        # rows in row order already (a sorted spill read back): blocks of any size, ending inside a frame
        spilled = DetectionRows(writer, C, T)
        for first in range(0, 2000, 333):
            part = order[first:first + 333]
            spilled.append(**{name: value[part] for name, value in rows.items()}, ordered=True)
        assert spilled.finish(decoded) == 2000
    once, in_blocks = open_store(tmp_path / "once.zarr", "detections"), open_store(tmp_path / "blocks.zarr", "detections")
    for other in (in_blocks, open_store(tmp_path / "spilled.zarr", "detections")):
        for name in ("camera", "frame", "marker", "marker_id", "corners", "quality", "filled", "offsets", "decoded"):
            assert np.array_equal(once.read(name), other.read(name)), name
    assert once["camera"].dtype == np.int16 and once["corners"].dtype == np.float32
    assert in_blocks["frame"].chunks == (256,) and once["frame"].chunks == (2000,)
    assert np.array_equal(once.read("frame"), rows["frame"][order])
    assert np.array_equal(once.read("quality"), rows["quality"][order].astype(np.float32))
    offsets, camera, frame = once.read("offsets"), once.read("camera"), once.read("frame")
    assert offsets.shape == (C, T + 1) and offsets[0, 0] == 0 and offsets[-1, -1] == 2000
    for c, t in [(0, 0), (1, 7), (2, 39), (1, 20)]:
        picked = slice(offsets[c, t], offsets[c, t + 1])
        assert (camera[picked] == c).all() and (frame[picked] == t).all()
        assert offsets[c, t + 1] - offsets[c, t] == np.count_nonzero((rows["camera"] == c) & (rows["frame"] == t))
    assert np.array_equal(offsets[:-1, -1], offsets[1:, 0])  # a camera's rows end where the next one's begin


def test_an_empty_detections_store(tmp_path):
    from soma_cli.formats.detections import write_detections
    from soma_cli.formats.store import create_store, open_store

    attrs = {"cameras": ["a", "b"], "image_sizes": [[10, 10]] * 2, "fps": 25.0, "n_frames": 5,
             "dictionary": "DICT_4X4_50", "calibration": {}, "n_markers": 1, "n_landmarks": 4}
    none = np.zeros(0, np.int64)
    with create_store(tmp_path / "empty.zarr", "detections", attrs=attrs) as writer:
        assert write_detections(writer, 2, 5, camera=none, frame=none, marker=none, marker_id=none,
                                corners=np.zeros((0, 4, 2)), quality=np.zeros((0, 4))) == 0
    store = open_store(tmp_path / "empty.zarr", "detections")
    assert store["corners"].shape == (0, 4, 2) and (store.read("offsets") == 0).all()
    assert store.read("offsets").shape == (2, 6)
