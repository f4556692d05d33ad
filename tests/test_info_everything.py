"""`soma info` on every kind of file and folder a pipeline run writes (issue 21, item 4).

One real run of the pipeline on the tiny synthetic subject: annotate, detect, triangulate, filter, bind and
residuals are examples/pipeline.sh's, which the session runs once (conftest.pipeline_run), on its training shot;
made here once for the module: a closed-form linear model and a one-epoch MLP with held-out markers, infer, an
OBJ export, eval with --csv and -o, the tracks exported as TRC, C3D and CSV, a USD stage and a capture overlay,
the manifest lines saved as files. Each test then runs `soma info` and `soma info --json` on the outputs and
checks the facts against what the commands themselves wrote (manifest lines, config.json, export.json, the
report). `soma info` runs in-process here (conftest.run_soma_in_process: the same exit codes, stdout and stderr
without a process start per call); real `soma info` processes are tested in test_info_exports and test_pipeline.
"""

from __future__ import annotations

import csv
import json
import os
import sys
from pathlib import Path

import pytest

from conftest import run_soma, run_soma_in_process


@pytest.fixture(scope="module")
def run(tiny_subject, pipeline_run, tmp_path_factory):
    """The outputs of one pipeline run: {name: path}, and the manifest line of each command."""
    work = tmp_path_factory.mktemp("info_everything")
    env = {**os.environ, "SOMA_SUBJECT": str(tiny_subject), "SOMA_NO_PROGRESS": "1",
           "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    subject = json.loads((tiny_subject / "subject.json").read_text())
    shot = next(s for s in subject["shots"] if s["split"] == "train")
    motion = tiny_subject / shot["motion"]
    manifests = {}

    def soma(name, *args):
        r = run_soma(*args, cwd=work, env=env, timeout=900)
        assert r.returncode == 0, f"soma {args[0]}: {r.stderr[-2000:]}"
        manifests[name] = json.loads(r.stdout.strip().splitlines()[-1])
        (work / f"{name}.manifest.json").write_text(r.stdout.strip().splitlines()[-1] + "\n")

    # the capture half: pipeline.sh's annotate and bind (their manifest lines it saved), and its training shot
    pipeline = pipeline_run[0]
    for name in ("annotate", "bind"):
        manifests[name] = json.loads((pipeline / f"{name}.json").read_text().strip().splitlines()[-1])
    annotation, canonical = pipeline / "annotation.json", pipeline / "canonical.zarr"
    detections, tracks, filtered, residuals = (pipeline / f"{shot['name']}.{kind}.zarr"
                                               for kind in ("detections", "tracks", "filtered", "residuals"))
    suit = tiny_subject / subject["suit"]
    soma("train_linear", "train", residuals, "--bind", canonical, "--arch", "linear", "-o", "linear")
    soma("train_mlp", "train", residuals, "--bind", canonical, "--arch", "mlp", "--epochs", "1",
         "--holdout-markers", "0.2", "-o", "mlp")
    soma("infer", "infer", "linear", "--bind", canonical, "--motion", motion, "--bvh-units", "m", "-o", "p.zarr")
    soma("export", "export", "p.zarr", "-f", "obj", "--frames", "0:3", "-o", "export")
    for fmt in ("ply", "pc2", "glb", "png"):
        soma(f"export_{fmt}", "export", "p.zarr", "-f", fmt, "--frames", "0:1" if fmt == "png" else "0:3",
             "--layer", "skin", "--layer", "muscle", "-o", f"export_{fmt}")
    soma("eval", "eval", "--model", "linear", "--compare", "mlp", residuals, "--bind", canonical,
         "--allow-training-shots", "--by-muscle", "--csv", "eval.csv", "-o", "eval.json")
    for fmt in ("trc", "c3d", "csv"):
        soma(f"export_{fmt}", "export", filtered, "-f", fmt, "-o", f"markers.{fmt}")
    soma("export_usd", "export", "p.zarr", "-f", "usd", "--frames", "0:3", "-o", "export_usd")
    soma("export_overlay", "export", tracks, "--videos", tiny_subject / shot["videos"], "-f", "png", "--view",
         "cam000", "--frames", "0:1", "-o", "export_overlay")
    paths = {"annotation": annotation, "detections": detections, "tracks": tracks,
             "filtered": filtered, "canonical": canonical, "residuals": residuals,
             "linear": work / "linear", "mlp": work / "mlp",
             "checkpoint": next((work / "mlp" / "checkpoints").iterdir()), "predictions": work / "p.zarr",
             "export": work / "export", "eval_json": work / "eval.json", "eval_csv": work / "eval.csv",
             "trc": work / "markers.trc", "c3d": work / "markers.c3d", "csv": work / "markers.csv",
             "manifest": work / "train_linear.manifest.json", "suit": suit, "subject": tiny_subject,
             "cameras": tiny_subject / subject["cameras"], "truth": tiny_subject / subject["truth"],
             "skin_weights": tiny_subject / subject["layers"]["skin_weights"], "bvh": motion,
             "obj": work / "export" / "skin_000001.obj", "ply": work / "export_ply" / "muscle_000001.ply",
             "pc2": work / "export_pc2" / "skin.pc2", "glb": work / "export_glb" / "motion.glb",
             "png": next((work / "export_png").glob("*.png")), "layer": tiny_subject / subject["layers"]["skin"],
             "usd": work / "export_usd" / "motion.usdc", "overlay": work / "export_overlay",
             "video": sorted((tiny_subject / shot["videos"]).iterdir())[0]}
    return {"work": work, "env": env, "paths": paths, "manifests": manifests, "shot": shot}


def info(run, *args):
    """(text, summary): `soma info PATH` and `soma info --json PATH`, both required to succeed."""
    text = run_soma_in_process("info", *args, cwd=run["work"], env=run["env"])
    assert text.returncode == 0 and text.stderr == "", text.stderr
    as_json = run_soma_in_process("info", "--json", *args, cwd=run["work"], env=run["env"])
    assert as_json.returncode == 0 and as_json.stderr == "", as_json.stderr
    lines = as_json.stdout.strip().splitlines()
    assert len(lines) == 1
    return text.stdout, json.loads(lines[0])


EXPECTED_KIND = {"annotation": "annotation", "detections": "detections", "tracks": "tracks", "filtered": "tracks",
                 "canonical": "canonical", "residuals": "residuals", "linear": "model", "mlp": "model",
                 "checkpoint": "checkpoint", "predictions": "predictions", "export": "export",
                 "eval_json": "evaluation", "eval_csv": "evaluation", "trc": "trc", "c3d": "c3d", "csv": "csv",
                 "manifest": "manifest", "suit": "suit", "subject": "subject", "cameras": "cameras",
                 "truth": "truth", "skin_weights": "skin-weights", "obj": "obj", "ply": "ply", "pc2": "pc2",
                 "glb": "glb", "png": "image", "layer": "obj", "video": "video", "usd": "usd", "overlay": "export"}


def test_info_succeeds_on_every_output_of_the_run(run):
    """Every file and folder kind: exit 0, no stderr, one JSON object naming its kind and path, and a text
    summary whose first line names the path."""
    for name, kind in EXPECTED_KIND.items():
        path = run["paths"][name]
        text, summary = info(run, path)
        assert summary["kind"] == kind, (name, summary["kind"])
        assert Path(summary["path"]) == path, name
        assert text.splitlines()[0].startswith(f"{path}: "), (name, text.splitlines()[0])
    text, summary = info(run, run["paths"]["bvh"])
    assert summary["n_joints"] == 31 and "BVH" in text


def test_info_model_folders_report_architecture_template_and_training(run):
    config = json.loads((run["paths"]["linear"] / "config.json").read_text())
    canonical = json.loads((run["paths"]["canonical"] / "zarr.json").read_text())["attributes"]
    residuals = json.loads((run["paths"]["residuals"] / "zarr.json").read_text())["attributes"]
    text, s = info(run, run["paths"]["linear"])
    manifest = run["manifests"]["train_linear"]
    assert s["architecture"] == "linear" and s["ablation"] == "none"
    assert s["canonical_digest"] == residuals["canonical_digest"] == config["canonical_digest"]
    assert s["vertices"] == run["manifests"]["bind"]["vertices"] == config["n_vertices"]
    assert s["controls"] == config["n_controls"] > 0
    assert s["joints"] == len(canonical["joint_names"]) == 31
    assert s["loss_weights"] == config["loss_weights"]
    assert s["weights"]["sha256"] == config["weights_sha256"]
    assert s["weights"]["bytes"] == (run["paths"]["linear"] / "weights.safetensors").stat().st_size
    t = s["training"]
    assert t["steps"] == manifest["steps"] == 0 and t["epochs"] == 0 and t["converged"] is True
    assert t["stop"] == "closed form" and t["frames"] == manifest["frames"] == run["shot"]["frames"]
    assert abs(t["validation_marker_error_mm"] - manifest["validation_marker_error_mm"]) < 1e-3
    assert t["holdout_landmarks"] == manifest["holdout_landmarks"] == 0
    assert "linear model" in text.splitlines()[0] and "converged" in text.splitlines()[0]
    assert f"canonical digest: {config['canonical_digest']}" in text
    assert "stop: closed form" in text and f"{config['n_controls']} controls" in text

    text, s = info(run, run["paths"]["mlp"])
    manifest = run["manifests"]["train_mlp"]
    t = s["training"]
    assert s["architecture"] == "mlp" and s["linear_path"] is True
    assert t["steps"] == manifest["steps"] and t["epochs"] == manifest["epochs"] == 1
    assert t["converged"] is False and t["stop"] == "epochs" and "not converged" in text.splitlines()[0]
    assert t["holdout_landmarks"] == manifest["holdout_landmarks"] > 0 and t["holdout_markers"] == 0.2
    assert abs(t["validation_marker_error_mm"] - manifest["validation_marker_error_mm"]) < 1e-3
    assert set(t["loss"]) == set(manifest["loss"]) and abs(t["loss"]["total"] - manifest["loss"]["total"]) < 1e-6
    assert s["checkpoints"] == {"count": 1, "latest": run["paths"]["checkpoint"].name}
    assert "held-out markers: 20 % of the markers" in text and "last loss terms: " in text

    # --verify checks the weights against the recorded sha256; the checkpoint names its epoch and step
    r = run_soma_in_process("info", "--verify", "--json", run["paths"]["mlp"], env=run["env"])
    assert r.returncode == 0 and json.loads(r.stdout)["weights"]["verified"] is True, r.stderr
    _, c = info(run, run["paths"]["checkpoint"])
    assert c["epoch"] == 1 and c["step"] == manifest["steps"] and c["architecture"] == "mlp"
    assert "weights.safetensors" in c["files"] and "state.json" in c["files"]


def test_info_model_folder_of_an_older_soma_is_described_from_what_it_has(run, tmp_path):
    """A config without a training record, the basis fields or the weights digest still gives a summary."""
    old = tmp_path / "old"
    old.mkdir()
    config = json.loads((run["paths"]["linear"] / "config.json").read_text())
    for key in ("training", "n_controls", "basis_nnz", "linear_path", "weights_sha256"):
        config.pop(key)
    (old / "config.json").write_text(json.dumps(config))
    (old / "weights.safetensors").write_bytes((run["paths"]["linear"] / "weights.safetensors").read_bytes())
    text, s = info(run, old)
    assert s["architecture"] == "linear" and s["training"] == {} and "controls" not in s
    assert s["weights"]["sha256"] is None and "not recorded" in text and "(no training record)" in text
    r = run_soma_in_process("info", "--verify", old, env=run["env"])
    assert r.returncode == 2 and "records no sha256" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_info_reads_records_with_fields_of_the_wrong_type_without_failing(run, tmp_path):
    """Fields of an unexpected type (a hand-edited or foreign file) are left out or shown as they are: the
    summary never ends in an internal error (exit 1)."""
    odd = [None, "text", 3, [1, "a"], {"x": 1}]
    config = json.loads((run["paths"]["mlp"] / "config.json").read_text())
    record = json.loads((run["paths"]["export"] / "export.json").read_text())
    report = json.loads(run["paths"]["eval_json"].read_text())
    for k, value in enumerate(odd):
        model = tmp_path / f"model{k}"
        model.mkdir()
        (model / "weights.safetensors").write_bytes(b"weights")
        training = {key: value for key in config["training"]}
        (model / "config.json").write_text(json.dumps({**{key: value for key in config}, "format": "soma-model",
                                                       "training": training}))
        export = tmp_path / f"export{k}"
        export.mkdir()
        (export / "export.json").write_text(json.dumps({key: value for key in record}))
        (tmp_path / f"eval{k}.json").write_text(json.dumps(
            {**{key: value for key in report}, "rows": [{key: value for key in report["rows"][0]}]}))
        for path in (model, export, tmp_path / f"eval{k}.json"):
            for args in ((path,), ("--json", path)):
                r = run_soma_in_process("info", *args, env=run["env"])
                assert r.returncode in (0, 2) and "internal error" not in r.stderr, (path, value, r.stderr)


def test_info_export_folder(run):
    folder = run["paths"]["export"]
    record = json.loads((folder / "export.json").read_text())
    manifest = run["manifests"]["export"]
    text, s = info(run, folder)
    assert s["format"] == "obj" == manifest["format"] and list(s["layers"]) == manifest["layers"] == ["skin"]
    assert s["frames"] == manifest["frames"] == 3 and s["first_frame"] == 0 and s["last_frame"] == 2
    assert s["files"] == manifest["files"] == len(list(folder.iterdir()))
    assert s["layers"]["skin"]["vertices"] == manifest["vertices"]["skin"]
    assert s["units"] == "m" and s["up"] == record["up"] == "y" and s["fps"] == record["fps"]
    assert text.splitlines()[0].startswith(f"{folder}: obj export, skin, 3 frames, {s['files']} files")
    assert "units: m" in text and "up: y" in text
    # export.json itself describes its folder
    _, again = info(run, folder / "export.json")
    assert again["frames"] == 3 and Path(again["path"]) == folder


def test_info_exported_files_meshes_images_and_videos(run):
    vertices = run["manifests"]["export"]["vertices"]["skin"]
    faces = json.loads((run["paths"]["export"] / "export.json").read_text())["layers"]["skin"]["faces"]
    text, obj = info(run, run["paths"]["obj"])
    assert obj["vertices"] == obj["normals"] == vertices and obj["faces"] == faces
    assert obj["units"] == "m" and obj["up"] == "y" and "frame 1" in obj["header"][0]
    _, ply = info(run, run["paths"]["ply"])
    assert ply["vertices"] == vertices and ply["faces"] == faces and ply["units"] == "m"
    assert ply["properties"][:3] == ["x", "y", "z"] and "muscle, frame 1" in ply["header"][0]
    text, pc2 = info(run, run["paths"]["pc2"])
    assert pc2["points"] == vertices and pc2["samples"] == 3 and pc2["start_frame"] == 0
    _, glb = info(run, run["paths"]["glb"])
    assert glb["meshes"] >= 2 and glb["animations"] == 1
    _, png = info(run, run["paths"]["png"])
    assert png["width"] > 0 and png["height"] > 0 and png["channels"] == 3
    _, layer = info(run, run["paths"]["layer"])
    assert layer["vertices"] == run["manifests"]["bind"]["vertices"] and layer["faces"] == \
        run["manifests"]["bind"]["faces"]
    _, video = info(run, run["paths"]["video"])
    assert video["frames"] == run["shot"]["frames"] and video["fps"] == 25.0 and video["width"] > 0


def test_info_evaluation_reports_json_and_csv(run):
    report = json.loads(run["paths"]["eval_json"].read_text())
    text, s = info(run, run["paths"]["eval_json"])
    assert [m["name"] for m in s["models"]] == [m["name"] for m in report["models"]] == ["linear", "mlp"]
    assert [m["architecture"] for m in s["models"]] == ["linear", "mlp"]
    assert [(x["name"], x["frames"], x["coverage_pct"]) for x in s["shots"]] == \
        [(x["name"], x["frames"], x["coverage_pct"]) for x in report["shots"]]
    expected = [r for r in report["rows"] if r["shot"] == "all" and r["muscle"] == "all"]
    assert len(s["all"]) == len(expected) and any(r["landmarks"].startswith("held-out of") for r in expected)
    for got, want in zip(s["all"], expected):
        assert (got["method"], got["landmarks"]) == (want["method"], want["landmarks"])
        for column in ("mpme_mm", "medpme_mm", "p90_mm", "dre25_mm", "observations"):
            assert got[column] == want[column], column
    lbs = expected[0]
    assert lbs["method"] == "LBS" and f"{lbs['mpme_mm']:.4g}" in text
    assert "MPME" in text and "DRE>25" in text and f"coverage {report['shots'][0]['coverage_pct']:.2f} %" in text

    text_csv, c = info(run, run["paths"]["eval_csv"])
    with open(run["paths"]["eval_csv"], newline="") as stream:
        rows = list(csv.DictReader(stream))
    assert c["format"] == "csv" and c["rows"] == len(report["rows"]) and s["rows"] == len(report["rows"])
    assert c["by_muscle"] == s["by_muscle"] == len(report["by_muscle"]) > 0
    assert len(rows) == len(report["rows"]) + len(report["by_muscle"])
    assert [m["name"] for m in c["models"]] == ["linear", "mlp"]
    assert [x["name"] for x in c["shots"]] == [x["name"] for x in report["shots"]]
    assert [(r["method"], r["landmarks"], r["mpme_mm"], r["p90_mm"]) for r in c["all"]] == \
        [(r["method"], r["landmarks"], r["mpme_mm"], r["p90_mm"]) for r in s["all"]]
    assert _table(text_csv) == _table(text) and len(_table(text)) == 1 + len(expected)


def _table(text: str) -> list[str]:
    """The lines of the "all shots" table of an evaluation summary."""
    lines = text.splitlines()
    start = lines.index("all shots (mm):") + 1
    end = next((k for k in range(start, len(lines)) if not lines[k].startswith("  ")), len(lines))
    return lines[start:end]


def test_info_annotation_suit_subject_and_cameras(run):
    manifest = run["manifests"]["annotate"]
    text, a = info(run, run["paths"]["annotation"])
    assert a["markers"] == manifest["markers"] and a["detected"] == manifest["detected"]
    assert a["manual"] == manifest["manual"] == 0 and a["missing"] == manifest["missing"]
    assert a["dictionary"] == "DICT_4X4_1000" and a["landmarks"] == 4 * a["markers"]
    assert f"{a['markers']} markers ({a['detected']} detected, 0 by hand), {a['missing']} missing" in text

    suit = json.loads(run["paths"]["suit"].read_text())
    text, s = info(run, run["paths"]["suit"])
    assert s["markers"] == len(suit["markers"]) == manifest["suit_markers"]
    assert s["marker_size_m"] == suit["marker_size_m"] and s["dictionary"] == suit["dictionary"]
    assert s["atlas_size"] == [suit["atlas"]["width"], suit["atlas"]["height"]]
    assert f"{s['marker_size_m'] * 1000:.4g} mm" in text

    subject = json.loads((run["paths"]["subject"] / "subject.json").read_text())
    _, sub = info(run, run["paths"]["subject"])
    assert [x["name"] for x in sub["shots"]] == [x["name"] for x in subject["shots"]]
    assert sub["muscles"] == len(subject["muscles"]) and sub["units"] == "m"
    _, cams = info(run, run["paths"]["cameras"])
    assert cams["count"] == subject["counts"]["cameras"] == len(cams["cameras"])
    _, weights = info(run, run["paths"]["skin_weights"])
    assert weights["vertices"] == subject["counts"]["vertices"] and weights["joints"] == 31


def test_info_marker_files_and_manifest_lines(run):
    for fmt, units in (("trc", "m"), ("c3d", "mm"), ("csv", "m")):
        manifest = run["manifests"][f"export_{fmt}"]
        text, s = info(run, run["paths"][fmt])
        assert s["frames"] == manifest["frames"] and s["markers"] == manifest["markers"], fmt
        assert s["units"] == manifest["units"] == units and abs(s["fps"] - manifest["fps"]) < 1e-9, fmt
        assert 0 < s["present_pct"] < 100, fmt
        assert f"{s['markers']} markers, {s['frames']} frames" in text
    text, m = info(run, run["paths"]["manifest"])
    assert m["of"] == "model" and m["result"] == "linear" and m["fields"]["architecture"] == "linear"
    # the manifest line on stdin: the result it names
    for name, kind in (("train_linear", "model"), ("export", "export"), ("annotate", "annotation"),
                       ("eval", "evaluation")):
        line = json.dumps(run["manifests"][name]) + "\n"
        r = run_soma_in_process("info", "--json", input=line, cwd=run["work"], env=run["env"])
        assert r.returncode == 0 and json.loads(r.stdout)["kind"] == kind, (name, r.stderr)


def test_info_store_arrays_carry_their_units(run):
    _, tracks = info(run, run["paths"]["tracks"])
    assert tracks["arrays"]["points"]["unit"] == "m" and tracks["arrays"]["reproj_error"]["unit"] == "px"
    assert tracks["arrays"]["n_views"]["unit"] is None
    text, canonical = info(run, run["paths"]["canonical"])
    units = {name: a["unit"] for name, a in canonical["arrays"].items()}
    assert units["skin"] == units["muscle"] == units["bone"] == units["p_bind"] == "m"
    assert units["faces"] is None and units["skin_weights"] is None and units["atlas_corners"] == "px"
    line = next(line for line in text.splitlines() if line.strip().startswith("p_bind "))
    assert " m " in line
    _, detections = info(run, run["paths"]["detections"])
    assert detections["arrays"]["corners"]["unit"] == "px" and detections["arrays"]["quality"]["unit"] is None
    _, predictions = info(run, run["paths"]["predictions"])
    assert all(predictions["arrays"][n]["unit"] == "m" for n in ("skin", "muscle", "bone", "d_musc", "d_res"))


def test_info_refuses_what_soma_does_not_write_in_one_line(run, tmp_path):
    (tmp_path / "notes.txt").write_text("hello\n")
    (tmp_path / "other.json").write_text('{"name": "x"}\n')
    (tmp_path / "broken.json").write_text('{"format": \n')
    (tmp_path / "table.csv").write_text("a,b\n1,2\n")
    (tmp_path / "empty").mkdir()
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "config.json").write_text('{"format": "something-else"}\n')
    (tmp_path / "model" / "weights.safetensors").write_bytes(b"x")
    (tmp_path / "empty.obj").write_text("# no vertices\n")
    (tmp_path / "fake.glb").write_bytes(b"not a glb")
    for name in ("notes.txt", "other.json", "broken.json", "table.csv", "empty", "model", "missing", "empty.obj",
                 "fake.glb"):
        path = tmp_path / name
        for args in ((path,), ("--json", path)):
            r = run_soma_in_process("info", *args, env=run["env"])
            lines = r.stderr.strip().splitlines()
            assert r.returncode == 2 and r.stdout == "", (name, r.stderr)
            assert len(lines) == 1 and str(path) in lines[0] and "Traceback" not in r.stderr, (name, r.stderr)
    r = run_soma_in_process("info", tmp_path / "notes.txt", env=run["env"])
    assert "not a file or folder soma writes" in r.stderr
    checkpoints = run["paths"]["mlp"] / "checkpoints"
    r = run_soma_in_process("info", checkpoints, env=run["env"])
    assert r.returncode == 2 and f"soma info {run['paths']['mlp']} describes it" in r.stderr, r.stderr
    r = run_soma_in_process("info", "--verify", run["paths"]["export"], env=run["env"])
    assert r.returncode == 2 and "--verify applies to stores and model folders" in r.stderr
