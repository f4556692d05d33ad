"""examples/pipeline.sh end to end on the tiny synthetic subject, scored against its truth."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from conftest import REPO

from soma_cli.formats.store import open_store


def test_pipeline_on_tiny_subject(tiny_subject, pipeline_run):
    work, r = pipeline_run
    print(r.stdout)
    assert "track median" in r.stdout and "LBS P90" in r.stdout

    sys.path.insert(0, str(REPO / "examples"))
    from score_capture import correctly_detected_views

    meta = json.loads((tiny_subject / "subject.json").read_text())
    truth = open_store(tiny_subject / "truth/truth.zarr", "truth")
    offsets = truth.read("shot_offsets")
    errors, reconstructed = [], []
    for s, shot in enumerate(meta["shots"]):
        true = truth.read("landmarks")[offsets[s]:offsets[s + 1]]
        points = open_store(work / f"{shot['name']}.filtered.zarr", "tracks").read("points")
        err = np.linalg.norm(points - true, axis=-1)
        seen2 = correctly_detected_views(open_store(work / f"{shot['name']}.detections.zarr"),
                                         truth.read("corners2d")[offsets[s]:offsets[s + 1]]) >= 2
        errors.append(err[np.isfinite(err)])
        reconstructed.append(np.isfinite(err[seen2]))
        residuals = open_store(work / f"{shot['name']}.residuals.zarr", "residuals")
        assert residuals.read("delta").shape == true.shape
    e = np.concatenate(errors) * 1000
    rec = np.concatenate(reconstructed).mean()
    # the capture issue's targets (there on the demo subject; the tiny subject must meet them too)
    assert np.median(e) <= 2.0 and np.percentile(e, 95) <= 6.0
    assert (e > 20).mean() < 0.001
    assert rec >= 0.95
    # the template issue's target for automatic detection: p_bind against the true corners
    canonical = open_store(work / "canonical.zarr", "canonical")
    p_bind = canonical.read("p_bind")
    bound = np.isfinite(p_bind).all(axis=1)
    from soma_cli.formats.mesh import read_mesh

    skin, faces = read_mesh(tiny_subject / "layers/skin_bind.obj")
    face, bary = truth.read("corner_face"), truth.read("corner_bary")
    true_bind = np.einsum("lkd,lk->ld", skin[faces[face]], bary)
    bind_err = np.linalg.norm(p_bind[bound] - true_bind[bound], axis=1) * 1000
    print(f"capture: median {np.median(e):.2f} mm, p95 {np.percentile(e, 95):.2f} mm, reconstructed {rec:.1%}; "
          f"p_bind median {np.median(bind_err):.3f} mm, max {bind_err.max():.3f} mm, {bound.mean():.0%} bound")
    assert np.median(bind_err) <= 0.5 and bind_err.max() <= 2.0
    assert bound.mean() > 0.5

    # the learning half of the main job: train on the training shot, eval on the test shot, OBJ export
    report = json.loads((work / "eval.json").read_text())
    rows = {(row["shot"], row["method"], row["landmarks"]): row for row in report["rows"]}
    assert ("all", "LBS", "all") in rows and ("all", "soma", "all") in rows and ("all", "linear", "all") in rows
    lbs, model, linear = rows[("all", "LBS", "all")], rows[("all", "soma", "all")], rows[("all", "linear", "all")]
    assert lbs["observations"] == model["observations"] > 1000
    # the LBS row is the residuals' own size: |B delta| over the visible landmarks
    assert 1.0 < lbs["mpme_mm"] < 30.0 and model["mpme_mm"] > 0
    assert model["truth_skin_mean_mm"] is not None and lbs["truth_skin_mean_mm"] is not None
    # the learning issue's tests on the held-out shot, soma train's defaults: the model learns, converged
    config = json.loads((work / "soma" / "config.json").read_text())
    print(f"soma: {config['training']['steps']} steps, converged {config['training']['converged']}; held-out "
          f"shot P90 {model['p90_mm']} (LBS {lbs['p90_mm']}, linear {linear['p90_mm']}), DRE>25 {model['dre25_mm']} "
          f"({lbs['dre25_mm']}, {linear['dre25_mm']}), true muscle layer {model['truth_muscle_layer_mean_mm']} "
          f"({lbs['truth_muscle_layer_mean_mm']}, {linear['truth_muscle_layer_mean_mm']}) mm")
    assert config["training"]["converged"] is True and config["training"]["stop"] == "plateau"
    # the learning issue's targets: held-out shot P90 at least 25% and DRE>25 at least 40% below LBS, the
    # true muscle layer at least 10% below predicting none
    assert model["p90_mm"] <= 0.75 * lbs["p90_mm"] and model["dre25_mm"] <= 0.60 * lbs["dre25_mm"]
    assert model["truth_muscle_layer_mean_mm"] <= 0.90 * lbs["truth_muscle_layer_mean_mm"]
    held = rows[("all", "soma", "held-out of soma")], rows[("all", "LBS", "held-out of soma")]
    assert held[0]["observations"] == held[1]["observations"] > 0 and held[0]["p90_mm"] < held[1]["p90_mm"]
    regions = {(r["method"], r["field"], r["region"]): r for r in report["truth_regions"]}
    assert regions[("soma", "muscle_layer", "suit (<= 10 cm)")]["ratio_to_none"] < 1.0
    # the truth says which skin the suit covers: its gaps and the bare skin are scored apart; the bare skin,
    # where no marker can be, stays near the LBS motion (not extrapolated)
    n_vertices = len(skin)
    for method in ("soma", "linear"):
        near, far = (regions[(method, "skin", r)]["vertices"] for r in ("suit (<= 10 cm)", "unmarked (> 10 cm)"))
        gaps, bare = (regions[(method, "skin", r)] for r in ("suit gaps (covered, > 10 cm)", "bare skin (not covered)"))
        assert near + far == n_vertices and 0 < gaps["vertices"] <= far and 0 < bare["vertices"] < n_vertices
        assert 0.8 <= bare["ratio_to_none"] <= 1.2, (method, bare)
    assert all(0 < shot["coverage_pct"] <= 100 for shot in report["shots"])
    assert "MPME" in r.stderr and "LBS" in r.stderr  # the table, last thing on stderr
    import trimesh

    objs = sorted((work / "export").glob("*/skin_*.obj"))
    assert len(objs) == len(open_store(work / "bicep_curls_2.residuals.zarr", "residuals").read("features"))
    mesh = trimesh.load(objs[0], process=False)
    assert len(mesh.vertices) == len(skin)


def test_info_on_every_store_kind_the_pipeline_writes(tiny_subject, pipeline_run):
    """`soma info` (real processes) on a store of every kind the pipeline writes (detections, tracks, canonical,
    residuals) and on the subject's truth."""
    from conftest import run_soma

    env = {**os.environ, "SOMA_SUBJECT": str(tiny_subject), "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    work = pipeline_run[0]
    shot = json.loads((tiny_subject / "subject.json").read_text())["shots"][0]["name"]
    run = lambda *a: run_soma(*a, cwd=work, env=env)  # noqa: E731
    stores = {"detections": work / f"{shot}.detections.zarr", "tracks": work / f"{shot}.tracks.zarr",
              "canonical": work / "canonical.zarr", "residuals": work / f"{shot}.residuals.zarr",
              "truth": tiny_subject / "truth/truth.zarr"}
    for kind, path in stores.items():
        r = run("info", "--json", path)
        assert r.returncode == 0, r.stderr
        info = json.loads(r.stdout)
        assert info["kind"] == kind and info["arrays"] and info["bytes_on_disk"] > 0
        text = run("info", path)
        assert f"{kind} store" in text.stdout


def test_batch_eval_and_ablations_examples(tiny_subject, pipeline_run, tmp_path):
    """examples/batch_eval.sh and ablations.sh on the pipeline's work folder (tiny subject, 3 epochs)."""
    env = {**os.environ, "SOMA_SUBJECT": str(tiny_subject), "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    work = pipeline_run[0]
    r = subprocess.run(["bash", str(REPO / "examples/ablations.sh"), str(work), "3"], env=env,
                       capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads((work / "ablations.json").read_text())
    methods = {row["method"] for row in report["rows"] if row["shot"] == "all"}
    assert methods == {"LBS", "unet", "linear", "mlp", "unet-from-zero", "no-physics", "no-vector", "no-bi-stretch",
                       "no-vol"}
    ablations = {row["method"]: row["ablation"] for row in report["rows"] if row["shot"] == "all"}
    assert ablations["no-physics"] == "physics" and ablations["no-vol"] == "vol"

    models = tmp_path / "models"
    models.mkdir()
    for name in ("linear", "mlp"):
        (models / name).symlink_to(work / "ablations" / name)
    out = tmp_path / "batch.csv"
    r = subprocess.run(["bash", str(REPO / "examples/batch_eval.sh"), str(models), str(work / "test.shots"), str(out)],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    import csv

    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    by_method = {(row["shot"], row["method"]): row for row in rows}
    assert {m for _, m in by_method} == {"LBS", "linear", "mlp"}
    # the same model scored by ablations.sh and by batch_eval.sh: the same numbers
    ablation_rows = {(row["shot"], row["method"]): row for row in report["rows"]}
    assert abs(float(by_method[("all", "mlp")]["mpme_mm"]) - ablation_rows[("all", "mlp")]["mpme_mm"]) < 1e-3
    assert sum(1 for row in rows if row["method"] == "LBS") == len({row["shot"] for row in rows})
