"""The main job from Python: examples/pipeline.sh with soma's Python API (soma-api(3)), step by step.

    python examples/api_pipeline.py [PRESET [WORK_DIR]]      (default: demo out/demo-api)

Each `# %%` step of `main` runs in a notebook cell as it is (Jupyter, VS Code). In a script the calls run
under `if __name__ == "__main__":`, because the stages that work in parallel start worker processes, which
import the script again (Python's multiprocessing "spawn"). SOMA_SUBJECT=DIR uses an existing subject folder
instead of making one; SOMA_MODELS=linear trains only the closed-form baseline (the tests use it). The stores
are the ones `bash examples/pipeline.sh` writes, array for array (tests/test_api.py checks it).
"""
import json
import os
import sys
from pathlib import Path

import soma_cli as soma
from soma_cli.evaluation.tables import print_report


def main(preset: str, work: Path) -> None:
    # %% The subject: a synthetic one with known truth (or your own subject folder)
    work.mkdir(parents=True, exist_ok=True)
    subject = Path(os.environ.get("SOMA_SUBJECT") or work / "subject")
    if "SOMA_SUBJECT" not in os.environ:
        shots = "bicep_curls_1,squats_1,bicep_curls_2,squats_2" if preset == "demo" else None
        soma.synth(subject, preset=preset, shots=shots, preview=True, force=True)
    meta = json.loads((subject / "subject.json").read_text())

    # %% The template: the suit's markers found on its texture atlas, bound to the skin
    suit = subject / "suit/suit.json"
    soma.annotate(subject / "suit/suit_atlas.png", mesh=subject / "suit/skin_bind_uv.obj", suit=suit,
                  out=work / "annotation.json", force=True)
    canonical = soma.bind(subject, annotation=work / "annotation.json", out=work / "canonical.zarr", force=True)["path"]

    # %% Each shot: videos -> detections -> tracks -> filtered tracks -> canonical residuals
    residuals = {}
    for shot in meta["shots"]:
        name, folder = shot["name"], subject / "shots" / shot["name"]
        detections = soma.detect([folder / "videos"], suit=suit, threshold_windows="3,13,23",
                                 out=work / f"{name}.detections.zarr", force=True)
        tracks = soma.triangulate(detections["path"], out=work / f"{name}.tracks.zarr", force=True)
        filtered = soma.filter_tracks(tracks["path"], out=work / f"{name}.filtered.zarr", force=True)
        residuals[name] = soma.residuals(filtered["path"], canonical, folder / "motion.bvh",
                                         work / f"{name}.residuals.zarr", force=True)["path"]
        print(f"{name}: {tracks['reconstructed_fraction']:.1%} of the point-frames reconstructed")

    # %% Train on round 1 (without 10% of the markers, scored apart), evaluate on round 2 against the truth
    train_shots = [residuals[s["name"]] for s in meta["shots"] if s["split"] == "train"]
    test_shots = [residuals[s["name"]] for s in meta["shots"] if s["split"] == "test"]
    architectures = os.environ.get("SOMA_MODELS", "unet,linear").split(",")
    models = {arch: soma.train(train_shots, canonical, work / ("soma" if arch == "unet" else arch), architecture=arch,
                               holdout_markers=0.1, seed=0, force=True)["path"]
              for arch in architectures}
    first, *others = models.values()
    report = soma.evaluate(first, test_shots, compare=others, truth=subject / "truth/truth.zarr",
                           out=work / "eval.json", force=True)
    print_report(report)  # the tables soma eval prints


if __name__ == "__main__":
    chosen = sys.argv[1] if len(sys.argv) > 1 else "demo"
    main(chosen, Path(sys.argv[2] if len(sys.argv) > 2 else f"out/{chosen}-api"))
