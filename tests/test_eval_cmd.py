"""`soma eval` through the real CLI on a synthetic limb whose truth is known.

The template: test_model's 'arm' tube (10 x 12 vertices, muscle and bone layers as inward offsets), 40
landmarks, two individual muscles bound to the muscle layer; landmarks over the upper arm (x < 0.25) belong to
the biceps, over the forearm (x > 0.35) to the triceps, the rest to none. Each shot: random elbow flexion and
wrist roll; the true canonical skin and muscle-layer displacement is a planted radial bulge growing with
sin^2(elbow), observed landmarks are LBS(p_bind + bulge) + 0.3 mm noise with 20% missing, and the residuals
store is made as soma residuals makes it. A subject folder holds the truth store (each shot 2 frames longer
on both sides than its residuals, which are its frames 2..49); the residuals stores lie outside it and lead
to it only through their recorded motion. The model is trained in-process on shots r1 and r2 (seconds).
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from conftest import run_soma
from test_model import at_markers, limb, limb_config, planted_bulge
from test_train_infer_cmd import bind_world, limb_rotations, manifest, one_line_error

from soma_cli.formats.store import create_store, open_store

JOINTS = ["root", "elbow", "wrist"]
MUSCLES = ["biceps", "triceps"]
FRAMES = 48
PAD = 2                      # truth frames before and after each shot's residual frames
AMPLITUDE, SIGMA = 0.04, 0.06


def write_canonical(path, canonical):
    faces = canonical["faces"]
    corners = faces[canonical["marker_face"]]
    bary = canonical["marker_bary"]
    p_bind = np.einsum("lk,lkc->lc", bary, canonical["skin"][corners])
    marker_weights = np.einsum("lk,lkj->lj", bary, canonical["skin_weights"][corners])
    muscle_of = np.where(p_bind[:, 0] < 0.25, 0, np.where(p_bind[:, 0] > 0.35, 1, -1))
    rng = np.random.default_rng(4)
    bind_face = rng.integers(0, len(faces), 20)
    bind_bary = rng.dirichlet([1, 1, 1], 20)
    muscle_vertices = np.einsum("mk,mkc->mc", bind_bary, canonical["muscle"][faces[bind_face]]) * [1, 0.9, 0.9]
    local_faces = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 7, 8]])
    with create_store(path, "canonical", attrs={"joint_names": JOINTS, "muscle_names": MUSCLES}) as w:
        for name in ("skin", "muscle", "bone", "faces", "skin_weights", "joint_parents", "joint_offsets",
                     "marker_face", "marker_bary"):
            w.write(name, canonical[name])
        w.write("bind_transforms", bind_world(canonical))
        w.write("p_bind", p_bind)
        w.write("marker_weights", marker_weights)
        w.write("muscle_of", muscle_of)
        w.write("muscle_vertices", muscle_vertices)
        w.write("muscle_faces", np.concatenate([local_faces, local_faces + 1]))
        w.write("muscle_vertex_offsets", np.array([0, 10, 20]))
        w.write("muscle_face_offsets", np.array([0, 4, 8]))
        w.write("muscle_bind_face", bind_face)
        w.write("muscle_bind_bary", bind_bary)
        w.write("muscle_bind_offset", np.zeros((20, 3)))
    return {"p_bind": p_bind, "marker_weights": marker_weights, "muscle_of": muscle_of,
            "muscle_corners": faces[bind_face], "muscle_bary": bind_bary}


def write_shot(path, canonical, bound, seed, *, shot, motion, n_landmarks=None):
    """A residuals store of the planted bulge -> its true (T, N, 3) displacement."""
    from soma_cli.body.kinematics import forward_kinematics
    from soma_cli.body.lbs import linear_blend_skinning, relative_transforms
    from soma_cli.body.residuals import rest_local_rotations, shot_residuals

    theta, local = limb_rotations(FRAMES, seed)
    translations = np.broadcast_to(canonical["joint_offsets"], (FRAMES, 3, 3)).astype(float)
    world = bind_world(canonical)
    bulge = planted_bulge(canonical, theta, AMPLITUDE, SIGMA)
    rng = np.random.default_rng(seed + 100)
    transforms = relative_transforms(forward_kinematics(canonical["joint_parents"], local, translations), world)
    observed = linear_blend_skinning(bound["p_bind"] + at_markers(canonical, bulge), bound["marker_weights"],
                                     transforms)
    observed += rng.normal(0, 0.0003, observed.shape)
    observed[rng.random(observed.shape[:2]) < 0.2] = np.nan
    chunk = shot_residuals(observed, local, translations, canonical["joint_parents"], world,
                           rest_local_rotations(canonical["joint_parents"], world), bound["p_bind"],
                           bound["marker_weights"])
    keep = slice(None) if n_landmarks is None else slice(0, n_landmarks)
    attrs = {"fps": 30.0, "shot": shot, "joint_names": JOINTS, "motion": str(motion),
             "track_frames": [PAD, PAD + FRAMES]}
    with create_store(path, "residuals", attrs=attrs, inputs=[path.with_name("tracks.zarr"), "c.zarr", motion]) as w:
        for name in ("pose6d", "root_translation", "features", "transforms"):
            w.write(name, getattr(chunk, name), chunks=(16,) + getattr(chunk, name).shape[1:])
        w.write("delta", chunk.delta[:, keep], chunks=(16,) + chunk.delta[:, keep].shape[1:])
        w.write("mask", chunk.mask[:, keep], chunks=(16,) + chunk.mask[:, keep].shape[1:])
    return bulge


def write_subject(folder, bulges: dict, bound, n_landmarks):
    """subject.json and truth/truth.zarr: each shot's truth padded by PAD frames of nonsense on both sides."""
    from soma_cli.evaluation.metrics import transfer_to_muscles

    (folder / "truth").mkdir(parents=True)
    names = list(bulges)
    meta = {"format": "soma-subject", "version": 1, "name": "limb", "fps": 30.0, "truth": "truth/truth.zarr",
            "shots": [{"name": n, "motion": f"shots/{n}/motion.bvh", "frames": FRAMES + 2 * PAD} for n in names]}
    (folder / "subject.json").write_text(json.dumps(meta))
    padded = []
    for bulge in bulges.values():
        nonsense = np.full((PAD,) + bulge.shape[1:], 0.5)
        padded.append(np.concatenate([nonsense, bulge, nonsense]))
    d = np.concatenate(padded)
    n_frames = len(d)
    with create_store(folder / "truth/truth.zarr", "truth",
                      attrs={"shots": names, "fps": 30.0, "cameras": ["cam"], "muscle_names": MUSCLES,
                             "joint_names": JOINTS, "muscle_vertex_offsets": [0, 10, 20]}) as w:
        w.write("shot_offsets", np.arange(len(names) + 1) * (FRAMES + 2 * PAD))
        w.write("landmarks", np.zeros((n_frames, n_landmarks, 3)))
        w.write("residuals", np.zeros((n_frames, n_landmarks, 3)))
        w.write("visible", np.ones((n_frames, 1, n_landmarks), bool))
        w.write("pose6d", np.zeros((n_frames, 3, 6)))
        w.write("root_translation", np.zeros((n_frames, 3)))
        w.write("d_musc", d)
        w.write("d_skin", d)
        w.write("d_muscles", transfer_to_muscles(d, bound["muscle_corners"], bound["muscle_bary"]))
        w.write("corner_face", np.zeros(n_landmarks, int))
        w.write("corner_bary", np.full((n_landmarks, 3), 1 / 3))
        w.write("straddles_seam", np.zeros(n_landmarks // 4, bool))
        w.write("marker_muscle", np.zeros(n_landmarks // 4, int))
        w.write("load", np.ones(len(names)))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    import torch

    from soma_cli.formats.residual_source import StoreResiduals, canonical_arrays
    from soma_cli.model import checkpoint, training

    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("eval")
    canonical = limb(10, 12, 40)
    bound = write_canonical(folder / "c.zarr", canonical)
    subject = folder / "subject"
    bulges, stores = {}, {}
    for name, seed, shot in (("r1", 1, "r1"), ("r2", 2, "r2"), ("held", 3, "videos")):
        stores[name] = folder / f"{name}.residuals.zarr"
        bulges[name] = write_shot(stores[name], canonical, bound, seed, shot=shot,
                                  motion=subject / "shots" / name / "motion.bvh")
    write_subject(subject, bulges, bound, len(bound["p_bind"]))
    other = folder / "other.residuals.zarr"
    write_shot(other, canonical, bound, 4, shot="other", motion=folder / "x.bvh", n_landmarks=20)
    lonely = folder / "lonely.residuals.zarr"                   # a shot the subject does not have
    write_shot(lonely, canonical, bound, 5, shot="lonely", motion=folder / "x.bvh")

    canonical_store = open_store(folder / "c.zarr", "canonical")
    template = canonical_arrays(canonical_store)                # what the digest is of
    config = limb_config(template, widths=(32, 64, 64))
    model = checkpoint.build_model(config, seed=0)
    source = training.ChainedResiduals([StoreResiduals(stores[n], canonical_store) for n in ("r1", "r2")])
    training.train(model, source, template, config, epochs=15, batch_size=32, lr=5e-3, seed=0)
    config.training = {"canonical": str((folder / "c.zarr").resolve())}
    checkpoint.save_model(folder / "soma", model, config)
    zero = checkpoint.build_model(config, seed=1)               # untrained: D = 0, the LBS baseline again
    checkpoint.save_model(folder / "zero", zero, config)
    other_template = dict(template, marker_face=template["marker_face"][::-1].copy())
    other_config = limb_config(other_template, widths=(32, 64, 64))
    checkpoint.save_model(folder / "elsewhere", checkpoint.build_model(other_config, seed=0), other_config)
    return {"folder": folder, "canonical": canonical, "bound": bound, "stores": stores, "bulges": bulges,
            "other": other, "lonely": lonely, "subject": subject, "model": model.eval()}


@pytest.fixture(scope="module")
def report(data):
    """One full run through the real CLI: stdin inputs, --compare, --by-muscle, --csv, --plots, -o."""
    f, stores = data["folder"], data["stores"]
    stdin = f"{stores['held']}\n" + json.dumps({"kind": "residuals", "path": str(stores["r1"])}) + "\n"
    result = run_soma("eval", "--model", f / "soma", "--compare", f / "zero", "--by-muscle", "--chunk-frames", "20",
                      "--csv", f / "eval.csv", "--plots", f / "plots", "-o", f / "report.json", input=stdin)
    assert "MPME" in result.stderr and "Against the truth" in result.stderr and "By muscle" in result.stderr
    return manifest(result)


def rows_of(record, shot):
    return {r["method"]: r for r in record["rows"] if r["shot"] == shot}


def posed_errors(data, name, delta_hat=None):
    """The shot's visible marker errors (mm), posing everything by LBS: (T, L) with NaN where not visible."""
    from soma_cli.body.lbs import linear_blend_skinning

    store = open_store(data["stores"][name], "residuals")
    delta, mask, transforms = store.read("delta"), store.read("mask"), store.read("transforms")
    p_bind, weights = data["bound"]["p_bind"], data["bound"]["marker_weights"]
    observed = linear_blend_skinning(p_bind[None] + np.nan_to_num(delta.astype(np.float64)), weights, transforms)
    predicted = linear_blend_skinning(p_bind if delta_hat is None else p_bind[None] + delta_hat, weights, transforms)
    errors = np.linalg.norm(observed - predicted, axis=-1) * 1e3
    return np.where(mask, errors, np.nan)


def model_displacement(data, name):
    from soma_cli.model.inference import predict

    store = open_store(data["stores"][name], "residuals")
    out = predict(data["model"], store.read("features"), store.read("transforms"), data["canonical"], muscles=False)
    return out["d_musc"].astype(np.float64), out["d_musc"].astype(np.float64) + out["d_res"]


def check_tracking(row, errors, half_bin=0.005):
    """Mean exact (to the report's 4 decimals), median and P90 within half a histogram bin."""
    values = errors[np.isfinite(errors)]
    assert row["observations"] == values.size
    assert row["mpme_mm"] == pytest.approx(values.mean(), abs=2e-4)
    assert abs(row["medpme_mm"] - np.median(values)) <= half_bin + 2e-4
    assert abs(row["p90_mm"] - np.quantile(values, 0.9)) <= half_bin + 2e-4


def test_lbs_and_model_rows_equal_errors_computed_independently(data, report):
    assert [m["name"] for m in report["models"]] == ["soma", "zero"]
    assert [s["name"] for s in report["shots"]] == ["videos", "r1"]           # stdin order
    lbs_errors, model_errors = {}, {}
    for name, shot in (("held", "videos"), ("r1", "r1")):
        rows = rows_of(report, shot)
        assert list(rows) == ["LBS", "soma", "zero"] and rows["LBS"]["frames"] == FRAMES
        lbs_errors[name] = posed_errors(data, name)
        check_tracking(rows["LBS"], lbs_errors[name])
        _, d_skin = model_displacement(data, name)
        model_errors[name] = posed_errors(data, name, at_markers(data["canonical"], d_skin))
        check_tracking(rows["soma"], model_errors[name])
        for k, tau in enumerate((15, 20, 25)):
            dynamic = lbs_errors[name] > tau
            assert rows["LBS"][f"dre{tau}_observations"] == rows["soma"][f"dre{tau}_observations"] == dynamic.sum() > 0
            assert rows["LBS"][f"dre{tau}_mm"] == pytest.approx(lbs_errors[name][dynamic].mean(), abs=2e-4)
            assert rows["soma"][f"dre{tau}_mm"] == pytest.approx(model_errors[name][dynamic].mean(), abs=2e-4)
    # all shots pooled: every observation once
    pooled = rows_of(report, "all")
    check_tracking(pooled["LBS"], np.concatenate([e.ravel() for e in lbs_errors.values()]))
    check_tracking(pooled["soma"], np.concatenate([e.ravel() for e in model_errors.values()]))
    assert pooled["soma"]["frames"] == 2 * FRAMES


def test_the_trained_model_beats_lbs_and_the_untrained_one_is_lbs(report):
    for shot in ("videos", "r1", "all"):
        rows = rows_of(report, shot)
        lbs, soma, zero = rows["LBS"], rows["soma"], rows["zero"]
        assert soma["mpme_mm"] < 0.8 * lbs["mpme_mm"] and soma["p90_mm"] < lbs["p90_mm"], (shot, lbs, soma)
        assert soma["dre15_mm"] < lbs["dre15_mm"] and soma["dre25_mm"] < lbs["dre25_mm"]
        assert soma["architecture"] == "unet" and soma["ablation"] == "none" and lbs["architecture"] == ""
        for column in ("observations", "mpme_mm", "medpme_mm", "p90_mm", "dre15_mm", "dre25_mm",
                       "intersection_skin_muscle_pct", "intersection_muscle_bone_pct",
                       "volume_change_skin_muscle_pct", "volume_change_muscle_bone_pct",
                       "truth_skin_mean_mm", "truth_muscles_p90_mm"):
            assert zero[column] == pytest.approx(lbs[column], abs=2e-4), (shot, column)


def test_volume_change_and_intersection_of_lbs(data, report):
    from soma_cli.body.lbs import linear_blend_skinning
    from soma_cli.geometry.mesh_ops import layer_prism_volumes

    canonical = data["canonical"]
    transforms = open_store(data["stores"]["held"], "residuals").read("transforms")
    posed = {k: linear_blend_skinning(canonical[k], canonical["skin_weights"], transforms) for k in ("muscle", "bone")}
    rest = layer_prism_volumes(canonical["muscle"], canonical["bone"], canonical["faces"])
    volumes = layer_prism_volumes(posed["muscle"], posed["bone"], canonical["faces"])
    collapse = 100 * np.mean(np.abs(volumes - rest) / np.abs(rest))              # every prism of the tube is valid
    rows = rows_of(report, "videos")
    assert rows["LBS"]["volume_change_muscle_bone_pct"] == pytest.approx(collapse, abs=2e-4) and collapse > 0.1
    assert rows["LBS"]["volume_change_skin_muscle_pct"] == 0.0                     # canonical space: no change
    assert rows["soma"]["volume_change_skin_muscle_pct"] > 0.0
    for method in ("LBS", "soma"):
        for pair in ("skin_muscle", "muscle_bone"):
            assert 0.0 <= rows[method][f"intersection_{pair}_pct"] < 5.0


def test_truth_found_through_the_recorded_motion(data, report):
    truth_path = str(data["subject"] / "truth/truth.zarr")
    assert [(s["truth"], s["truth_shot"]) for s in report["shots"]] == [(truth_path, "held"), (truth_path, "r1")]
    d_musc, d_skin = model_displacement(data, "held")
    true = data["bulges"]["held"]
    rows = rows_of(report, "videos")
    size = np.linalg.norm(true, axis=-1)
    assert rows["LBS"]["truth_skin_mean_mm"] == pytest.approx(size.mean() * 1e3, abs=2e-4)
    assert rows["LBS"]["truth_muscle_layer_mean_mm"] == pytest.approx(size.mean() * 1e3, abs=2e-4)
    assert abs(rows["LBS"]["truth_skin_p90_mm"] - np.quantile(size * 1e3, 0.9)) <= 0.0051 + 2e-4
    error = np.linalg.norm(d_skin - true, axis=-1) * 1e3
    assert rows["soma"]["truth_skin_mean_mm"] == pytest.approx(error.mean(), abs=2e-4)
    assert rows["soma"]["truth_skin_mean_mm"] < rows["LBS"]["truth_skin_mean_mm"]
    from soma_cli.evaluation.metrics import transfer_to_muscles

    bound = data["bound"]
    carried = transfer_to_muscles(d_musc, bound["muscle_corners"], bound["muscle_bary"])
    true_muscles = transfer_to_muscles(true, bound["muscle_corners"], bound["muscle_bary"])
    assert rows["soma"]["truth_muscles_mean_mm"] == pytest.approx(
        np.linalg.norm(carried - true_muscles, axis=-1).mean() * 1e3, abs=2e-4)


def test_by_muscle_csv_report_file_and_plots(data, report):
    muscle_of = data["bound"]["muscle_of"]
    lbs = np.concatenate([posed_errors(data, n) for n in ("held", "r1")])
    by = {(r["muscle"], r["method"]): r for r in report["by_muscle"]}
    assert sorted({m for m, _ in by}) == ["(none)", "biceps", "triceps"]
    for k, muscle in enumerate(["biceps", "triceps", "(none)"]):
        chosen = lbs[:, muscle_of == k] if k < 2 else lbs[:, muscle_of < 0]
        check_tracking(by[(muscle, "LBS")], chosen, half_bin=0.05)          # 0.1 mm bins per muscle
        assert by[(muscle, "zero")]["mpme_mm"] == pytest.approx(by[(muscle, "LBS")]["mpme_mm"], abs=2e-4)
    assert by[("biceps", "soma")]["mpme_mm"] < by[("biceps", "LBS")]["mpme_mm"]     # the bulge is there

    f = data["folder"]
    with open(f / "eval.csv", newline="") as stream:
        table = list(csv.DictReader(stream))
    expected = report["rows"] + report["by_muscle"]
    assert len(table) == len(expected)
    for line, row in zip(table, expected):
        for key, value in row.items():
            if value is None:
                assert line[key] == "", key
            elif isinstance(value, (int, float)):
                assert float(line[key]) == value, key
            else:
                assert line[key] == value, key
    saved = json.loads((f / "report.json").read_text())
    assert saved["rows"] == report["rows"] and report["path"] == str(f / "report.json")

    import matplotlib.image

    assert sorted(report["plots"]) == sorted(str(f / "plots" / n) for n in ("errors_by_muscle.png",
                                                                              "errors_histogram.png"))
    for path in report["plots"]:
        image = matplotlib.image.imread(path)
        assert image.shape[0] > 200 and image.shape[1] > 300 and image[..., :3].std() > 0.05


def test_two_workers_give_the_same_report(data, report):
    """One chunk of 20 frames per task (6 tasks over the two shots) on two local processes: every number of
    the one-process report (its chunk sums are added in the same order)."""
    f, stores = data["folder"], data["stores"]
    parallel = manifest(run_soma("eval", "--model", f / "soma", "--compare", f / "zero", "--by-muscle",
                                 "--chunk-frames", "20", "--task-frames", "20", "--workers", "2", stores["held"],
                                 stores["r1"]))
    assert parallel["rows"] == report["rows"] and parallel["by_muscle"] == report["by_muscle"]
    assert parallel["shots"] == report["shots"]


def test_plot_figures_show_the_numbers(report):
    from soma_cli.evaluation.metrics import ErrorStats
    from soma_cli.evaluation.plots import error_distribution_figure, per_muscle_figure

    figure = per_muscle_figure(["biceps", "triceps"], {"LBS": np.array([3.0, 1.5]), "soma": np.array([2.0, np.nan])})
    bars = figure.axes[0].patches
    assert [round(b.get_height(), 6) for b in bars] == [3.0, 1.5, 2.0, 0.0]
    stats = {"LBS": ErrorStats().add(np.full(100, 12.3)), "soma": ErrorStats().add(np.full(50, 4.1))}
    figure = error_distribution_figure(stats, (15.0,))
    lines = figure.axes[0].patches                                                 # the two step histograms
    assert len(lines) == 2
    for patch, value in zip(lines, (12.3, 4.1)):
        vertices = patch.get_path().vertices
        peak = vertices[np.argmax(vertices[:, 1])]
        assert peak[0] <= value <= peak[0] + 0.5 and peak[1] == pytest.approx(2.0)   # all of it in one 0.5 mm bin


@pytest.fixture
def soma_here(capsys, monkeypatch):
    """Run a soma command line in this process (the CLI's main: its error handling and exit codes) ->
    CompletedProcess; saves the seconds of a new process importing torch for each refused input."""
    import io
    import subprocess

    from soma_cli.app import main

    def run(*args, stdin=None):
        monkeypatch.setattr("sys.stdin", io.StringIO(stdin) if stdin is not None else io.StringIO(""))
        if stdin is None:
            monkeypatch.setattr("sys.stdin.isatty", lambda: True)
        capsys.readouterr()
        with pytest.raises(SystemExit) as exit_info:
            main([str(a) for a in args])
        out, err = capsys.readouterr()
        return subprocess.CompletedProcess(args, exit_info.value.code, out, err)

    return run


def test_bad_inputs_exit_2_with_one_line(data, report, soma_here):
    f, stores = data["folder"], data["stores"]
    base = ["--quiet", "eval", "--model", f / "soma"]
    one_line_error(soma_here(*base, stores["held"], data["other"]), "other.residuals.zarr", "20 landmarks")
    one_line_error(soma_here("eval", "--model", f / "nothing", stores["held"]), "nothing", "no such model folder")
    one_line_error(soma_here(*base, stores["r1"], "--truth", f / "c.zarr"), "c.zarr",
                   "'canonical' store, expected 'truth'")
    one_line_error(soma_here(*base, stores["held"], "--csv", f / "eval.csv"), "eval.csv", "--force")
    one_line_error(soma_here(*base, stores["held"], "--compare", f / "elsewhere"), "elsewhere",
                   "not the one the model was trained on")
    one_line_error(soma_here("eval", "--model", f / "soma", stdin="\n"), "no residuals stores given")
    one_line_error(soma_here("eval", stores["held"]), "--model")
    one_line_error(soma_here(*base, data["lonely"], "--truth", data["subject"] / "truth/truth.zarr"),
                   "truth.zarr", "lonely.residuals.zarr", "'lonely'", "--no-truth")


def test_explicit_truth_and_no_truth(data, report, soma_here):
    f, truth = data["folder"], data["subject"] / "truth/truth.zarr"
    record = manifest(soma_here("--quiet", "eval", "--model", f / "soma", data["stores"]["r1"], "--truth", truth,
                                "--bind", f / "c.zarr"))
    assert record["shots"][0]["truth_shot"] == "r1"
    found = rows_of(report, "r1")            # the truth found by itself, in another process: the same numbers
    assert {m: r for m, r in rows_of(record, "r1").items()} == {m: found[m] for m in ("LBS", "soma")}
    record = manifest(soma_here("--quiet", "eval", "--model", f / "soma", data["stores"]["r1"], "--no-truth"))
    assert record["shots"][0]["truth"] is None and rows_of(record, "r1")["LBS"]["truth_skin_mean_mm"] is None
    assert rows_of(record, "r1")["soma"]["mpme_mm"] == rows_of(report, "r1")["soma"]["mpme_mm"]
