"""zarr stores: schemas, validation, atomic writes, locks, resume, `soma info`, the pipe protocol."""

import json
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from conftest import run_soma

from soma_cli.errors import InputError
from soma_cli.formats.manifest import default_output, read_stdin_manifests
from soma_cli.formats.store import SCHEMAS, create_store, open_store, partial_path


def make_tracks(path, T=10, L=8, force=False, **kw):
    with create_store(path, "tracks", force=force, attrs={"fps": 25.0, "n_markers": L // 4, "landmarks": L},
                      **kw) as w:
        pts = np.arange(T * L * 3, dtype=np.float32).reshape(T, L, 3)
        pts[0, 0] = np.nan
        w.write("points", pts, chunks=(4, L, 3))
        w.write("reproj_error", np.full((T, L), 0.5))
        w.write("n_views", np.full((T, L), 3))
    return pts


def test_roundtrip_and_nan_fill(tmp_path):
    pts = make_tracks(tmp_path / "a.tracks.zarr")
    store = open_store(tmp_path / "a.tracks.zarr", "tracks")
    got = store.read("points")
    assert np.isnan(got[0, 0]).all()
    np.testing.assert_array_equal(got[1:], pts[1:])
    assert store.attrs["soma_kind"] == "tracks" and store.attrs["soma_complete"] is True
    assert not partial_path(tmp_path / "a.tracks.zarr").exists()


def test_created_array_default_fill_is_nan(tmp_path):
    with create_store(tmp_path / "b.tracks.zarr", "tracks", attrs={"fps": 25.0, "n_markers": 1, "landmarks": 4}) as w:
        w.create_array("points", (3, 4, 3))
        w.write("reproj_error", np.zeros((3, 4)))
        w.write("n_views", np.zeros((3, 4)))
    assert np.isnan(open_store(tmp_path / "b.tracks.zarr").read("points")).all()


def test_wrong_kind_message(tmp_path):
    make_tracks(tmp_path / "a.tracks.zarr")
    with pytest.raises(InputError, match=r"a.tracks.zarr is a 'tracks' store, expected 'detections'"):
        open_store(tmp_path / "a.tracks.zarr", "detections")


def test_shape_mismatch_rejected_at_commit(tmp_path):
    out = tmp_path / "bad.tracks.zarr"
    with pytest.raises(InputError, match=r"array reproj_error has shape \(10, 7\), expected \(T, L\)"):
        with create_store(out, "tracks", attrs={"fps": 25.0, "n_markers": 2, "landmarks": 8}) as w:
            w.write("points", np.zeros((10, 8, 3)))
            w.write("reproj_error", np.zeros((10, 7)))
            w.write("n_views", np.zeros((10, 8)))
    assert not out.exists() and not partial_path(out).exists()


def test_missing_array_and_attr(tmp_path):
    out = tmp_path / "c.tracks.zarr"
    with pytest.raises(InputError, match="lacks array 'n_views'"):
        with create_store(out, "tracks", attrs={"fps": 25.0, "n_markers": 2, "landmarks": 8}) as w:
            w.write("points", np.zeros((10, 8, 3)))
            w.write("reproj_error", np.zeros((10, 8)))
    with pytest.raises(InputError, match="lacks attribute 'fps'"):
        with create_store(out, "tracks", attrs={"n_markers": 2, "landmarks": 8}) as w:
            w.write("points", np.zeros((10, 8, 3)))
            w.write("reproj_error", np.zeros((10, 8)))
            w.write("n_views", np.zeros((10, 8)))
    assert not out.exists()


def test_no_overwrite_without_force(tmp_path):
    out = tmp_path / "a.tracks.zarr"
    make_tracks(out)
    with pytest.raises(InputError, match="--force"):
        make_tracks(out)
    make_tracks(out, T=12, force=True)
    assert open_store(out).read("points").shape == (12, 8, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.tracks.zarr"]


def test_not_a_store(tmp_path):
    (tmp_path / "plain").mkdir()
    with pytest.raises(InputError, match="not a zarr v3 store"):
        open_store(tmp_path / "plain")


def test_exception_inside_writer_leaves_nothing(tmp_path):
    out = tmp_path / "x.tracks.zarr"
    with pytest.raises(RuntimeError):
        with create_store(out, "tracks", attrs={"fps": 25.0, "n_markers": 2, "landmarks": 8}) as w:
            w.write("points", np.zeros((10, 8, 3)))
            raise RuntimeError("stop")
    assert not out.exists() and not partial_path(out).exists()


WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from soma_cli.formats.store import create_store
    out, resume, sleep = sys.argv[1], sys.argv[2] == "1", float(sys.argv[3])
    with create_store(out, "tracks", resume=resume, fingerprint="fp1",
                      attrs={"fps": 25.0, "n_markers": 2, "landmarks": 8}) as w:
        pts = w.create_array("points", (40, 8, 3), chunks=(4, 8, 3))
        done = w.create_array("chunk_done", (10,), dtype="bool", fill_value=False)
        flags = done[...]
        for c in range(10):
            if flags[c]:
                continue
            pts[4 * c: 4 * c + 4] = np.full((4, 8, 3), c, dtype=np.float32)
            done[c] = True
            print("chunk", c, flush=True)
            time.sleep(sleep)
        w.write("reproj_error", np.zeros((40, 8)))
        w.write("n_views", np.zeros((40, 8)))
""")


def test_sigkill_leaves_no_complete_store_and_resume_finishes(tmp_path):
    out = tmp_path / "k.tracks.zarr"
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    proc = subprocess.Popen([sys.executable, str(script), str(out), "1", "0.3"], stdout=subprocess.PIPE, text=True)
    seen = [proc.stdout.readline() for _ in range(3)]
    assert all(s.startswith("chunk") for s in seen)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not out.exists()
    with pytest.raises(InputError, match="unfinished write"):
        open_store(out)
    # resume: the finished chunks are skipped, the result equals an uninterrupted run
    r = subprocess.run([sys.executable, str(script), str(out), "1", "0"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    redone = [int(line.split()[1]) for line in r.stdout.split("\n") if line]
    assert redone[0] >= 3 and len(redone) <= 7
    full = tmp_path / "full.tracks.zarr"
    subprocess.run([sys.executable, str(script), str(full), "0", "0"], check=True, capture_output=True)
    np.testing.assert_array_equal(open_store(out).read("points"), open_store(full).read("points"))


def test_second_writer_fails_clearly_while_first_runs(tmp_path):
    out = tmp_path / "l.tracks.zarr"
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    proc = subprocess.Popen([sys.executable, str(script), str(out), "0", "0.5"], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().startswith("chunk")
    with pytest.raises(InputError, match="another soma process is writing"):
        make_tracks(out)
    proc.kill()
    proc.wait()


def test_info_text_and_json(tmp_path):
    make_tracks(tmp_path / "a.tracks.zarr")
    r = run_soma("info", "a.tracks.zarr", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "tracks store" in r.stdout and "points" in r.stdout and "10x8x3" in r.stdout
    r = run_soma("info", "--json", "a.tracks.zarr", cwd=tmp_path)
    info = json.loads(r.stdout)
    assert info["kind"] == "tracks"
    assert info["arrays"]["points"]["shape"] == [10, 8, 3]
    assert info["arrays"]["points"]["chunks"] == [4, 8, 3]
    assert info["arrays"]["points"]["bytes_on_disk"] > 0
    assert info["attrs"]["fps"] == 25.0


def test_info_reads_manifest_from_stdin_pipe(tmp_path):
    make_tracks(tmp_path / "a.tracks.zarr")
    manifest = json.dumps({"kind": "tracks", "path": str(tmp_path / "a.tracks.zarr")})
    # a real OS pipe between two processes
    producer = subprocess.Popen([sys.executable, "-c", f"print({manifest!r})"], stdout=subprocess.PIPE)
    consumer = subprocess.run([sys.executable, "-m", "soma_cli", "info", "--json"], stdin=producer.stdout,
                              capture_output=True, text=True)
    producer.wait()
    assert consumer.returncode == 0, consumer.stderr
    assert json.loads(consumer.stdout)["kind"] == "tracks"


def test_info_bad_stdin(tmp_path):
    r = run_soma("info", input="this is not json\n")
    assert r.returncode == 2 and "stdin line 1" in r.stderr
    r = run_soma("info", input="")
    assert r.returncode == 2 and "no store given" in r.stderr
    r = run_soma("info", input='{"kind": "tracks"}\n')
    assert r.returncode == 2 and "'kind' and 'path'" in r.stderr


def test_stdin_terminal_is_usage_error():
    class Tty:
        def isatty(self):
            return True

    with pytest.raises(InputError, match="no input given"):
        read_stdin_manifests(Tty())


def test_default_output_names(tmp_path):
    (tmp_path / "videos").mkdir()
    assert default_output(tmp_path / "videos/", "detections").name == "videos.detections.zarr"
    assert default_output("shot_001.detections.zarr", "tracks").name == "shot_001.tracks.zarr"
    assert default_output("shot.bvh", "predictions").name == "shot.predictions.zarr"


def test_every_schema_is_documented():
    for kind, schema in SCHEMAS.items():
        assert schema.doc
        for name, spec in schema.arrays.items():
            assert spec.doc, (kind, name)
