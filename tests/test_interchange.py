"""Interchange with other tools: markers out and in (TRC, C3D, CSV), named muscle parts in OBJ/PLY with
headers, and the completion of option values.

The TRC is Pose2Sim's demo triangulation (tests/data/pose2sim, real data); the C3D files soma writes (with
ezc3d) are read back with the other C3D library, `c3d`, and the TRC files with OpenSim's own reader; the
tracks store with gaps is the tiny synthetic subject's first shot, detected and triangulated by the real CLI.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import DATA, REPO, run_soma
from test_train_infer_cmd import manifest, one_line_error

from soma_cli.formats.store import open_store

POSE2SIM_TRC = DATA / "pose2sim" / "S00_P00_T01_BalancingTrial_0-100.trc"


def parse_trc_text(path: Path):
    """A TRC file parsed here, independently of soma's reader -> (names, rate, units, frame numbers, times,
    points (T, M, 3) as written, NaN for empty fields)."""
    lines = path.read_text().splitlines()
    keys, values = lines[1].split("\t"), lines[2].split("\t")
    header = dict(zip(keys, values))
    names = [name for name in lines[3].split("\t")[2:] if name]
    rows = [line.split("\t") for line in lines[5:] if line.strip()]
    width = 2 + 3 * len(names)
    table = np.array([[float(v) if v else np.nan for v in row[2:width]] for row in rows])
    assert all(len(row) in (width, width + 1) for row in rows)
    return (names, float(header["DataRate"]), header["Units"], [int(row[0]) for row in rows],
            np.array([float(row[1]) for row in rows]), table.reshape(len(rows), len(names), 3))


@pytest.fixture(scope="module")
def tiny_tracks(tiny_subject, pipeline_run):
    """The tiny subject's first shot as a tracks store (real detect + triangulate: examples/pipeline.sh's, which
    the session runs once, conftest.pipeline_run): 480 landmarks, most of them missing in most frames."""
    shot = sorted((tiny_subject / "shots").iterdir())[0]
    tracks = pipeline_run[0] / f"{shot.name}.tracks.zarr"
    points = open_store(tracks, "tracks").read("points")
    present = np.isfinite(points).all(axis=2)
    assert 0.02 < present.mean() < 0.98 and points.shape[1] > 255  # gaps, and more labels than one C3D parameter
    return tracks


# ---------------------------------------------------------------------------------------------------------
# TRC

@pytest.mark.parametrize("up", ["y", "z"])
def test_pose2sim_trc_goes_import_then_export_back_to_the_same_numbers(tmp_path, up):
    store_path = tmp_path / "p.tracks.zarr"
    record = manifest(run_soma("import", POSE2SIM_TRC, "-o", store_path, "--up", up))
    assert record == {"kind": "tracks", "path": str(store_path), "frames": 100, "landmarks": 21, "markers": 21,
                      "mapped": 21, "format": "trc", "up": up, "reconstructed": 2100}
    names, rate, units, numbers, times, original = parse_trc_text(POSE2SIM_TRC)
    store = open_store(store_path, "tracks")
    points = store.read("points").astype(np.float64)
    if up == "z":  # Pose2Sim's world is Z-up: TRC (X, Y, Z) = world (y, z, x)
        np.testing.assert_allclose(points, original[..., [2, 0, 1]], atol=1e-6)
    else:
        np.testing.assert_allclose(points, original, atol=1e-6)
    assert store.attrs["landmark_names"] == names and store.attrs["up_axis"] == up and store.attrs["fps"] == 60

    out = tmp_path / "back.trc"
    record = manifest(run_soma("export", store_path, "-f", "trc", "-o", out))
    assert record == {"kind": "export", "path": str(out), "format": "trc", "frames": 100, "markers": 21,
                      "units": "m", "up": up, "fps": 60.0}
    names2, rate2, units2, numbers2, times2, back = parse_trc_text(out)
    assert (names2, rate2, units2, numbers2) == (names, rate, units, numbers)
    np.testing.assert_allclose(times2, times, atol=1e-12)
    assert np.abs(back - original).max() < 1e-6
    assert np.abs(back - original).max() > 0  # the store's float32 is in between: the numbers did travel
    first = out.read_text().splitlines()[0].split("\t")
    assert first[:4] == ["PathFileType", "4", "(X/Y/Z)", "back.trc"]
    assert "units m" in first[4] and "Y up" in first[4] and "60 Hz" in first[4] and str(store_path) in first[4]


def test_trc_export_of_a_store_with_gaps_keeps_opensim_row_lengths_and_imports_back_bit_for_bit(tmp_path,
                                                                                                 tiny_tracks):
    out = tmp_path / "x.trc"
    manifest(run_soma("export", tiny_tracks, "-o", out, "--up", "z"))  # -f trc is the default for tracks
    text = out.read_text()
    assert "nan" not in text.lower()
    lines = text.splitlines()
    n_markers = int(lines[2].split("\t")[3])
    assert n_markers == 480
    # OpenSim's tokenizer: a field ends at each tab, an empty last one is dropped; every row must keep 2 + 3 M
    for line in lines[6:]:
        fields = line.split("\t")
        if fields[-1] == "":
            fields = fields[:-1]
        assert len(fields) == 2 + 3 * n_markers
    names, _, _, numbers, _, written = parse_trc_text(out)
    assert names[:3] == ["L0", "L1", "L2"] and numbers[:2] == [1, 2]
    points = open_store(tiny_tracks, "tracks").read("points")
    np.testing.assert_array_equal(np.isnan(written), np.isnan(points[..., [1, 2, 0]]))
    assert np.isnan(written[:, -1]).any()  # a row whose last marker is missing is among them

    manifest(run_soma("import", out, "-o", tmp_path / "again.tracks.zarr", "--up", "z"))
    again = open_store(tmp_path / "again.tracks.zarr", "tracks").read("points")
    np.testing.assert_array_equal(again, points)  # 9 significant digits carry a float32 exactly


def test_csv_export_states_units_axes_and_rate_and_reads_with_pandas_conventions(tmp_path, tiny_tracks):
    out = tmp_path / "x.csv"
    record = manifest(run_soma("export", tiny_tracks, "-f", "csv", "-o", out, "--units", "mm", "--frames", "10:50:4"))
    assert record["frames"] == 10 and record["fps"] == 25 / 4
    lines = out.read_text().splitlines()
    comments = [line for line in lines if line.startswith("#")]
    assert any("units: mm" in c for c in comments) and any("up y" in c for c in comments)
    assert any("6.25 Hz" in c for c in comments) and any(str(tiny_tracks) in c for c in comments)
    rows = list(csv.reader(line for line in lines if not line.startswith("#")))
    assert rows[0][:5] == ["frame", "time_s", "L0_x", "L0_y", "L0_z"]
    data = np.array([[float(v) if v else np.nan for v in row] for row in rows[1:]])
    points = open_store(tiny_tracks, "tracks").read("points")[10:50:4].astype(np.float64)
    np.testing.assert_array_equal(data[:, 0], np.arange(10, 50, 4) + 1)
    np.testing.assert_allclose(data[:, 1], np.arange(10, 50, 4) / 25, atol=1e-12)
    np.testing.assert_allclose(data[:, 2:].reshape(10, -1, 3), points * 1000, rtol=1e-7, atol=1e-6)
    np.testing.assert_array_equal(np.isnan(data[:, 2:].reshape(10, -1, 3)), np.isnan(points))


# ---------------------------------------------------------------------------------------------------------
# C3D

def read_with_c3d_library(path: Path):
    """Read a C3D file with the `c3d` package (not ezc3d, which soma writes with) -> (labels, rate, first frame,
    units, screen axes, software, points (T, M, 3), valid (T, M))."""
    import c3d

    with open(path, "rb") as stream, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no analog data": a marker file has none
        reader = c3d.Reader(stream)
        labels = [name.strip() for name in reader.point_labels]
        k = 2
        while reader.get(f"POINT:LABELS{k}") is not None:
            labels += [name.strip() for name in reader.get(f"POINT:LABELS{k}").string_array]
            k += 1
        frames = [points.copy() for _, points, _ in reader.read_frames()]
        meta = (reader.point_rate, reader.first_frame, reader.get("POINT:UNITS").string_value.strip(),
                reader.get_screen_axis(), reader.get("MANUFACTURER:SOFTWARE").string_value.strip())
    data = np.stack(frames)
    return (labels, *meta, data[..., :3], data[..., 3] >= 0)


def test_c3d_written_by_soma_reads_back_identically_with_the_other_c3d_library(tmp_path, tiny_tracks):
    out = tmp_path / "x.c3d"
    record = manifest(run_soma("export", tiny_tracks, "-f", "c3d", "-o", out))
    assert record == {"kind": "export", "path": str(out), "format": "c3d", "frames": 125, "markers": 480,
                      "units": "mm", "up": "y", "fps": 25.0}
    labels, rate, first, units, screen, software, points, valid = read_with_c3d_library(out)
    truth = open_store(tiny_tracks, "tracks").read("points")
    present = np.isfinite(truth).all(axis=2)
    assert labels == [f"L{k}" for k in range(480)]
    assert (rate, first, units, screen, software) == (25.0, 1, "mm", ("+X", "+Y"), "soma")
    np.testing.assert_array_equal(valid, present)  # a missing point: residual -1, the C3D convention
    expected = (truth.astype(np.float64) * 1000).astype(np.float32)
    np.testing.assert_array_equal(points[present], expected[present])
    assert (points[~present] == 0).all()  # the library's convention for invalid points; never NaN in the file


def test_c3d_of_a_pose2sim_import_keeps_labels_rate_and_metres_bit_for_bit(tmp_path):
    store_path = tmp_path / "p.tracks.zarr"
    manifest(run_soma("import", POSE2SIM_TRC, "-o", store_path, "--up", "z"))
    out = tmp_path / "p.c3d"
    assert manifest(run_soma("export", store_path, "--units", "m", "-o", out))["format"] == "c3d"  # -o's suffix
    labels, rate, first, units, screen, _, points, valid = read_with_c3d_library(out)
    store = open_store(store_path, "tracks")
    assert labels == store.attrs["landmark_names"] and labels[:2] == ["RHip", "RKnee"]
    assert (rate, first, units, screen) == (60.0, 1, "m", ("+Y", "+Z")) and valid.all()
    np.testing.assert_array_equal(points, store.read("points"))

    # and into soma again: the same store
    manifest(run_soma("import", out, "-o", tmp_path / "q.tracks.zarr"))
    again = open_store(tmp_path / "q.tracks.zarr", "tracks")
    np.testing.assert_array_equal(again.read("points"), store.read("points"))
    assert again.attrs["up_axis"] == "z" and again.attrs["landmark_names"] == labels and again.attrs["fps"] == 60


def test_import_of_a_c3d_written_by_the_other_library(tmp_path):
    """A C3D file from elsewhere (written by the `c3d` package: millimetres, no screen axes, a point made
    invalid by its residual -1) imports in metres with its labels, rate and gap."""
    import c3d

    rng = np.random.default_rng(3)
    truth = rng.uniform(-1500, 1500, (6, 3, 3)).astype(np.float32)
    writer = c3d.Writer(point_rate=100.0, point_units="mm  ")
    for t in range(6):
        frame = np.zeros((3, 5), np.float32)
        frame[:, :3] = truth[t]
        if t == 2:
            frame[1] = (0, 0, 0, -1, 0)
        writer.add_frames([(frame, np.zeros((0, 0)))])
    writer.set_point_labels(["LASI", "RASI", "C7"])
    with open(tmp_path / "vicon.c3d", "wb") as stream, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        writer.write(stream)
    result = run_soma("import", tmp_path / "vicon.c3d", "-o", tmp_path / "v.tracks.zarr")
    assert manifest(result)["reconstructed"] == 17 and "taken as z" in result.stderr
    store = open_store(tmp_path / "v.tracks.zarr", "tracks")
    points = store.read("points")
    assert np.isnan(points[2, 1]).all() and np.isfinite(np.delete(points.reshape(18, 3), 7, axis=0)).all()
    truth = truth.astype(np.float64) / 1000
    truth[2, 1] = np.nan
    np.testing.assert_allclose(points, truth, rtol=1e-6, atol=1e-9)
    assert store.attrs["landmark_names"] == ["LASI", "RASI", "C7"] and store.attrs["fps"] == 100
    assert store.attrs["up_axis"] == "z" and store.attrs["imported_from"]["units"] == "mm"


def test_trc_reader_takes_millimetres_nan_text_and_skipped_frames(tmp_path):
    names, rate, _, numbers, times, original = parse_trc_text(POSE2SIM_TRC)
    lines = POSE2SIM_TRC.read_text().splitlines()
    lines[2] = lines[2].replace("\tm\t", "\tmm\t")
    rows = []
    for line in lines[5:]:
        fields = line.split("\t")
        values = [f"{float(v) * 1000:.12g}" for v in fields[2:]]
        if fields[0] == "10":
            values[3:6] = ["nan", "NaN", "nan"]  # marker 2 missing, as some writers say it
        if fields[0] != "50":  # a frame that was never written
            rows.append("\t".join(fields[:2] + values))
    (tmp_path / "mm.trc").write_text("\n".join(lines[:5] + rows) + "\n")
    result = run_soma("import", tmp_path / "mm.trc", "-o", tmp_path / "mm.tracks.zarr")
    assert manifest(result)["frames"] == 100 and "holds 99" in result.stderr  # NumFrames says 100
    points = open_store(tmp_path / "mm.tracks.zarr", "tracks").read("points")
    expected = original.copy()
    expected[9, 1] = np.nan
    expected[49] = np.nan
    np.testing.assert_allclose(points, expected, atol=1e-6)


def test_import_maps_named_markers_to_landmarks(tmp_path):
    mapping = {"RHip": 8, "LHip": 9, "Neck": 0, "Nose": None, "NotThere": 5}
    (tmp_path / "map.json").write_text(json.dumps(mapping))
    result = run_soma("import", POSE2SIM_TRC, "-o", tmp_path / "m.tracks.zarr", "--map", tmp_path / "map.json",
                      "--landmarks", "12")
    record = manifest(result)
    assert record["landmarks"] == 12 and record["mapped"] == 3 and record["markers"] == 21
    assert "NotThere" in result.stderr and "RKnee" in result.stderr  # absent from the file; left out of the map
    store = open_store(tmp_path / "m.tracks.zarr", "tracks")
    names, _, _, _, _, original = parse_trc_text(POSE2SIM_TRC)
    points = store.read("points")
    for name, landmark in (("RHip", 8), ("LHip", 9), ("Neck", 0)):
        np.testing.assert_allclose(points[:, landmark], original[:, names.index(name)], atol=1e-6)
    others = [k for k in range(12) if k not in (0, 8, 9)]
    assert np.isnan(points[:, others]).all()
    assert store.attrs["landmark_names"][8] == "RHip" and store.attrs["landmark_names"][1] == ""
    assert store.attrs["n_markers"] == 3 and store.read("n_views").max() == 0


def test_marker_bad_input_is_one_line_and_exit_2(tmp_path, tiny_tracks):
    bad = tmp_path / "bad.trc"
    lines = POSE2SIM_TRC.read_text().splitlines()
    bad.write_text("\n".join(lines[:8] + [lines[8].rsplit("\t", 1)[0]] + lines[9:]) + "\n")
    one_line_error(run_soma("import", bad, "-o", tmp_path / "b.tracks.zarr"), str(bad), ":9:", "fields")
    (tmp_path / "not.trc").write_text("hello\n")
    one_line_error(run_soma("import", tmp_path / "not.trc", "-o", tmp_path / "n.tracks.zarr"), "not a TRC file")
    (tmp_path / "x.c3d").write_bytes(b"\x00" * 600)
    one_line_error(run_soma("import", tmp_path / "x.c3d", "-o", tmp_path / "c.tracks.zarr"), "x.c3d")
    one_line_error(run_soma("import", tmp_path / "x.txt", "-o", tmp_path / "t.tracks.zarr"), ".trc or .c3d")
    (tmp_path / "dup.json").write_text('{"RHip": 1, "LHip": 1}')
    one_line_error(run_soma("import", POSE2SIM_TRC, "--map", tmp_path / "dup.json", "-o", tmp_path / "d.zarr"),
                   "both map to landmark 1")
    (tmp_path / "small.json").write_text('{"RHip": 30}')
    one_line_error(run_soma("import", POSE2SIM_TRC, "--map", tmp_path / "small.json", "--landmarks", "10", "-o",
                            tmp_path / "s.zarr"), "past --landmarks 10")
    one_line_error(run_soma("export", tiny_tracks, "-f", "trc", "-o", tmp_path / "y.trc", "--layer", "skin"),
                   "--layer", "tracks store")
    one_line_error(run_soma("export", tiny_tracks, "-f", "trc", "-o", tmp_path / "y.trc", "--up", "w"), "--up")
    one_line_error(run_soma("export", tiny_tracks, "-f", "c3d", "-o", tmp_path / "y.c3d", "--units", "ft"), "--units")
    (tmp_path / "exists.trc").write_text("keep")
    one_line_error(run_soma("export", tiny_tracks, "-o", tmp_path / "exists.trc"), "--force")
    assert (tmp_path / "exists.trc").read_text() == "keep"
    assert not list(tmp_path.glob(".*"))  # no partial file or lock left behind


# ---------------------------------------------------------------------------------------------------------
# named muscle parts and headers in OBJ / PLY (test_export's limb: muscles biceps 0..10 and triceps 10..20)

from test_export import data, export, muscles_faces  # noqa: E402,F401 - the module's predictions fixture


def obj_parts(path: Path):
    """An OBJ parsed here -> (comment lines, vertices (N, 3), {object name: faces (0-based)}, group names)."""
    comments, vertices, parts, groups, current = [], [], {}, [], None
    for line in path.read_text().splitlines():
        if line.startswith("#"):
            comments.append(line[1:].strip())
        elif line.startswith("v "):
            vertices.append([float(v) for v in line.split()[1:4]])
        elif line.startswith("o "):
            current = line[2:].strip()
            parts[current] = []
        elif line.startswith("g "):
            groups.append(line[2:].strip())
        elif line.startswith("f "):
            parts.setdefault(current, []).append([int(v.split("/")[0]) - 1 for v in line.split()[1:]])
    return comments, np.array(vertices), {name: np.array(faces) for name, faces in parts.items()}, groups


def test_obj_muscles_are_named_objects_and_every_mesh_file_says_units_up_and_source(data):
    import trimesh

    out = data["folder"] / "named_obj"
    export(data["predictions"], "-o", out, "-l", "skin", "-l", "muscles", "--frames", "0:3", "--up", "z")
    faces = muscles_faces(data)
    for t in range(3):
        comments, vertices, parts, groups = obj_parts(out / f"muscles_{t:06d}.obj")
        assert list(parts) == ["biceps", "triceps"] and groups == ["biceps", "triceps"]
        np.testing.assert_array_equal(parts["biceps"], faces[:4])
        np.testing.assert_array_equal(parts["triceps"], faces[4:])
        np.testing.assert_allclose(vertices, data["muscles"][t], atol=1e-6)
        assert any("units: metres" in c and "up axis: z" in c for c in comments)
        assert any(f"frame {t}" in c and str(data["predictions"]) in c for c in comments)
        skin_comments = obj_parts(out / f"skin_{t:06d}.obj")[0]
        assert any("units: metres" in c for c in skin_comments) and any("skin" in c for c in skin_comments)
    # a reader that merges objects still gets the one mesh of all the muscles, in the store's order
    mesh = trimesh.load(out / "muscles_000001.obj", process=False, maintain_order=True, force="mesh")
    np.testing.assert_allclose(mesh.vertices, data["muscles"][1], atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, faces)
    assert json.loads((out / "export.json").read_text())["up"] == "z"


def test_ply_muscles_carry_a_part_property_and_split_writes_one_file_per_muscle(data):
    import trimesh

    out = data["folder"] / "named_ply"
    export(data["predictions"], "-o", out, "-f", "ply", "-l", "muscles", "--frames", "0:2")
    path = out / "muscles_000001.ply"
    header = path.read_bytes().split(b"end_header")[0].decode("ascii")
    assert "comment part 0 biceps" in header and "comment part 1 triceps" in header
    assert "property short part" in header and "units: metres" in header and "trimesh" not in header
    mesh = trimesh.load(path, process=False)
    np.testing.assert_allclose(mesh.vertices, data["muscles"][1], atol=1e-6)
    part = mesh.metadata["_ply_raw"]["face"]["data"]["part"].reshape(-1)
    np.testing.assert_array_equal(part, [0, 0, 0, 0, 1, 1, 1, 1])

    for fmt in ("ply", "obj"):
        split = data["folder"] / f"split_{fmt}"
        record = export(data["predictions"], "-o", split, "-f", fmt, "-l", "muscles", "--split", "--frames", "0:2")
        assert record["files"] == 2 * 2 + 1
        local = muscles_faces(data)[:4]
        for t in range(2):
            for name, first in (("biceps", 0), ("triceps", 10)):
                path = split / f"muscles_{name}_{t:06d}.{fmt}"
                if fmt == "ply":
                    mesh = trimesh.load(path, process=False)
                    vertices, faces = mesh.vertices, mesh.faces
                else:  # trimesh's OBJ reader drops a vertex no face uses: read it here
                    _, vertices, parts, _ = obj_parts(path)
                    faces = parts[None]
                np.testing.assert_allclose(vertices, data["muscles"][t][first:first + 10], atol=1e-6)
                np.testing.assert_array_equal(faces, local + (1 if name == "triceps" else 0))
        assert json.loads((split / "export.json").read_text())["layers"]["muscles"]["files"] == \
            f"muscles_NAME_FFFFFF.{fmt}"


def test_pc2_companion_obj_names_the_muscles_too(data):
    out = data["folder"] / "named_pc2"
    export(data["predictions"], "-o", out, "-f", "pc2", "-l", "muscles")
    comments, vertices, parts, _ = obj_parts(out / "muscles.obj")
    assert list(parts) == ["biceps", "triceps"] and any("units: metres" in c for c in comments)
    np.testing.assert_allclose(vertices, data["muscles"][0], atol=1e-6)


def test_split_needs_the_muscles_layer_and_a_mesh_format(data, tmp_path):
    for args in (("-l", "skin", "--split"), ("-f", "glb", "-l", "muscles", "--split")):
        one_line_error(run_soma("export", data["predictions"], "-o", tmp_path / "s", *args), "--split")
    one_line_error(run_soma("export", data["predictions"], "-o", tmp_path / "u", "--units", "mm"), "--units")
    one_line_error(run_soma("export", data["predictions"], "-o", tmp_path / "t.trc", "-f", "trc"),
                   "'predictions' store", "expected 'tracks'")


# ---------------------------------------------------------------------------------------------------------
# completion of option values

@pytest.fixture(scope="module")
def soma_on_path(tmp_path_factory):
    """A PATH whose `soma` is this checkout run by this Python (what the completion scripts call)."""
    folder = tmp_path_factory.mktemp("bin")
    (folder / "soma").write_text(f'#!/bin/sh\nexec "{sys.executable}" -m soma_cli "$@"\n')
    (folder / "soma").chmod(0o755)
    return {**os.environ, "PATH": f"{folder}{os.pathsep}{os.environ.get('PATH', '')}", "PYTHONPATH": str(REPO)}


def bash_complete(env, *words) -> list[str]:
    """Run completions/soma.bash's completion function in bash on the command line `words` (the last one the
    word being completed) -> COMPREPLY."""
    script = (f'source "{REPO / "completions" / "soma.bash"}"\n'
              'COMP_WORDS=("$@"); COMP_CWORD=$(( ${#COMP_WORDS[@]} - 1 )); COMPREPLY=()\n'
              '_soma_completion soma\nprintf "%s\\n" "${COMPREPLY[@]}"\n')
    result = subprocess.run(["bash", "-c", script, "bash", "soma", *words], env=env, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    return [line for line in result.stdout.splitlines() if line]


@pytest.mark.skipif(shutil.which("bash") is None, reason="bash is not installed")
def test_bash_completes_option_values(soma_on_path):
    env = soma_on_path
    assert bash_complete(env, "train", "--arch", "") == ["linear", "mlp", "unet"]
    assert bash_complete(env, "export", "x.zarr", "-f", "") == ["obj", "ply", "pc2", "glb", "usd", "png", "mp4", "trc",
                                                                 "c3d", "csv"]
    assert bash_complete(env, "export", "x.zarr", "--format", "c") == ["c3d", "csv"]
    assert bash_complete(env, "infer", "m", "--device", "c") == ["cpu", "cuda"]
    assert bash_complete(env, "synth", "out", "--preset", "") == ["tiny", "demo", "paper", "studio"]
    assert bash_complete(env, "export", "p.zarr", "-l", "mus") == ["muscle", "muscles"]
    assert bash_complete(env, "figure", "m", "--layer", "b") == ["bone"]
    assert bash_complete(env, "import", "x.trc", "--up", "") == ["x", "y", "z"]
    assert bash_complete(env, "exp") == ["export"]  # commands as before


def test_zsh_and_fish_get_the_same_values_through_their_scripts_protocol(soma_on_path):
    # what completions/soma.zsh and soma.fish run: soma with the words in _TYPER_COMPLETE_ARGS
    zsh = subprocess.run([sys.executable, "-m", "soma_cli"], capture_output=True, text=True, timeout=60,
                         env={**soma_on_path, "_SOMA_COMPLETE": "complete_zsh",
                              "_TYPER_COMPLETE_ARGS": "soma train --arch "})
    assert all(f'"{value}"' in zsh.stdout for value in ("linear", "mlp", "unet")), zsh.stdout + zsh.stderr
    assert "_SOMA_COMPLETE=complete_zsh" in (REPO / "completions" / "soma.zsh").read_text()
    fish = subprocess.run([sys.executable, "-m", "soma_cli"], capture_output=True, text=True, timeout=60,
                          env={**soma_on_path, "_SOMA_COMPLETE": "complete_fish",
                               "_TYPER_COMPLETE_FISH_ACTION": "get-args",
                               "_TYPER_COMPLETE_ARGS": "soma export x.zarr -f c"})
    assert fish.stdout.split() == ["c3d", "csv"], fish.stdout + fish.stderr
    assert "_SOMA_COMPLETE=complete_fish" in (REPO / "completions" / "soma.fish").read_text()


def test_completed_values_are_the_values_the_commands_accept():
    """The values written out in app.py (to keep torch and the synth out of tab completion) against the
    modules that check them; and every option named there exists."""
    import typer

    from soma_cli.app import VALUE_COMPLETIONS, app
    from soma_cli.commands import export, figure
    from soma_cli.formats import bvh
    from soma_cli.model.networks import ARCHITECTURES
    from soma_cli.render import figure as figure_render
    from soma_cli.runtime.devices import DEVICES
    from soma_cli.synthetic.subject import presets

    assert VALUE_COMPLETIONS[("train", "--arch")] == ARCHITECTURES
    assert VALUE_COMPLETIONS[("synth", "--preset")] == tuple(presets())
    assert VALUE_COMPLETIONS[("figure", "--layer")] == figure.FIGURE_LAYERS
    assert VALUE_COMPLETIONS[("figure", "--view")] == tuple(figure_render.VIEWS)
    assert VALUE_COMPLETIONS[("export", "--format")] == export.FORMATS + export.MARKER_FORMATS
    assert VALUE_COMPLETIONS[("bind", "--bvh-units")] == (bvh.AUTO_BVH_UNITS, *bvh.UNITS_IN_METRES)
    for (command, option), values in VALUE_COMPLETIONS.items():
        if option == "--device":
            assert values == DEVICES
    click_app = typer.main.get_command(app)
    for command, option in VALUE_COMPLETIONS:
        assert any(option in p.opts for p in click_app.commands[command].params), (command, option)


def test_opensim_reads_the_trc_files_soma_writes(tmp_path, tiny_tracks):
    """OpenSim's own TRC reader (TRCFileAdapter) on the files soma writes: the real data and a store whose
    markers are missing in most frames, the last one of a row included."""
    osim = pytest.importorskip("opensim")
    manifest(run_soma("import", POSE2SIM_TRC, "-o", tmp_path / "p.tracks.zarr", "--up", "z"))
    for store_path, name in ((tmp_path / "p.tracks.zarr", "p.trc"), (tiny_tracks, "x.trc")):
        manifest(run_soma("export", store_path, "-o", tmp_path / name))
        table = osim.TimeSeriesTableVec3(str(tmp_path / name))
        points = open_store(store_path, "tracks").read("points").astype(np.float64)
        read = np.array([[[table.getRowAtIndex(t)[m][k] for k in range(3)] for m in range(table.getNumColumns())]
                         for t in range(table.getNumRows())])
        if name == "p.trc":
            points = points[..., [1, 2, 0]]  # the store is Z-up; the TRC Y-up
        np.testing.assert_array_equal(np.isnan(read), np.isnan(points))
        np.testing.assert_allclose(read, points, atol=1e-6)
        assert table.getTableMetaDataAsString("Units") == "m"
    assert list(table.getColumnLabels())[:2] == ["L0", "L1"] and table.getTableMetaDataAsString("DataRate") == "25"
    np.testing.assert_allclose(np.array(table.getIndependentColumn())[:3], [0, 0.04, 0.08], atol=1e-12)
