"""`soma train`: residuals stores + the canonical store -> a model folder (paper section 4.2).

The model, the energies and the training loop are in `soma_cli.model`; this module reads and checks the
stores (`soma_cli.formats.residual_source`), turns the options into a ModelConfig, draws the progress bar
and writes the model folder and its per-epoch checkpoints.
"""

from __future__ import annotations

import math
import os
import shutil
import sys
from pathlib import Path
from typing import List, Optional

import typer

from soma_cli.errors import InputError
from soma_cli.runtime import log

CHECKPOINTS = "checkpoints"
DEFAULT_THREADS = 1
DEVICES = ("auto", "cpu", "cuda")


def _weight(default: float, flag: str, what: str):
    return typer.Option(default, flag, metavar="W", min=0.0, help=f"Weight of {what} (the paper's {default:g}).")


def train(
    residuals: Optional[List[Path]] = typer.Argument(
        None, metavar="RESIDUALS...", show_default=False,
        help="Residuals stores (soma residuals) of the subject's shots. Omitted: every residuals manifest line on "
             "stdin."),
    bind: Optional[Path] = typer.Option(
        None, "--bind", metavar="CANONICAL.zarr", show_default=False,
        help="The canonical store the residuals were made with (soma bind). Omitted: the last canonical manifest "
             "line on stdin."),
    out: Path = typer.Option(..., "--out", "-o", metavar="MODEL_DIR", show_default=False,
                             help="The model folder to write (config.json, weights.safetensors, checkpoints/)."),
    architecture: str = typer.Option("unet", "--arch", metavar="linear|mlp|unet",
                                     help="Network of both displacement models: the paper's U-Net, or the "
                                          "Table 3 baselines (an MLP without skips, a linear map)."),
    lambda_data: float = _weight(50.0, "--lambda-data", "the marker data term E_data"),
    smooth_muscle: float = _weight(100.0, "--smooth-muscle", "the smoothness of D_musc"),
    smooth_skin: float = _weight(200.0, "--smooth-skin", "the smoothness of D_res"),
    bi_muscle: float = _weight(100.0, "--bi-muscle", "the biharmonic energy of D_musc"),
    bi_skin: float = _weight(200.0, "--bi-skin", "the biharmonic energy of D_res"),
    stretch_muscle: float = _weight(1000.0, "--stretch-muscle", "the edge stretch of the muscle layer"),
    stretch_skin: float = _weight(1000.0, "--stretch-skin", "the edge stretch of the skin layer"),
    tang_muscle: float = _weight(1.0, "--tang-muscle", "the tangential part of D_musc"),
    tang_skin: float = _weight(0.1, "--tang-skin", "the tangential part of D_res"),
    vol_muscle: float = _weight(1000.0, "--vol-muscle", "the posed muscle->bone prism volumes"),
    vol_skin: float = _weight(1000.0, "--vol-skin", "the canonical skin->muscle prism volumes"),
    ablate: Optional[List[str]] = typer.Option(
        None, "--ablate", metavar="GROUP", show_default=False,
        help="Switch off a group of energies on both layers (the paper's Table 3): physics (biharmonic, stretch, "
             "volume), vector (smoothness, tangential), bi-stretch, vol. Repeatable when the groups together "
             "are one of these (e.g. --ablate bi-stretch --ablate vol is physics)."),
    epochs: int = typer.Option(20, "--epochs", metavar="N", min=1, help="Epochs (the paper's 20)."),
    batch_size: int = typer.Option(128, "--batch-size", metavar="N", min=2, help="Frames per batch (the paper's 128)."),
    lr: float = typer.Option(1e-4, "--lr", metavar="RATE", min=0.0, help="Adam learning rate, constant (the paper's)."),
    clip: float = typer.Option(1.0, "--clip", metavar="NORM", min=0.0,
                               help="Global gradient-norm clip (the paper's 1.0; 0 = none)."),
    seed: int = typer.Option(0, "--seed", metavar="N", help="Seed of the initial weights, shuffling and dropout."),
    device: str = typer.Option("auto", "--device", metavar="auto|cpu|cuda",
                               help="Where to train: auto = cuda when a GPU is available, else cpu."),
    validation: Optional[List[Path]] = typer.Option(
        None, "--validation", metavar="RESIDUALS", show_default=False,
        help="A held-out residuals store, evaluated after every epoch (repeatable)."),
    threads: int = typer.Option(
        DEFAULT_THREADS, "--threads", metavar="N", min=1,
        help="CPU threads of torch. The default 1 was measured faster than 2 on a busy 2-core machine (OpenMP "
             "threads spin waiting for each other); raise it on an idle many-core machine."),
    force: bool = typer.Option(False, "--force", help="Replace an existing model folder (its model and checkpoints)."),
    resume: bool = typer.Option(False, "--resume",
                                help="Continue from the newest checkpoint in MODEL_DIR/checkpoints (same data and "
                                     "options; --epochs may be raised)."),
) -> None:
    """Train SOMA's two pose-conditioned displacement networks (muscle layer D_musc, skin residual D_res) on
    canonical marker residuals, with the paper's biomechanical priors (section 4.2).

    E_total = lambda_data E_data + sum over both layers of lambda_smooth E_smooth + lambda_bi E_bi +
    lambda_stretch E_stretch + lambda_tang E_tang + lambda_vol E_vol; every lambda is an option with the
    supplementary's default. Adam at a constant learning rate, gradient clipping, 20 epochs of 128-frame
    batches, as in the paper. Each residuals store must have been made with the --bind template (landmark
    count, joint names). After every epoch a checkpoint is written to MODEL_DIR/checkpoints (the newest is
    kept); --resume continues from it and gives the weights an uninterrupted run would have given (same
    device and --threads). The model folder holds config.json (architecture, loss weights, skeleton, the
    template's digest, the training record) and weights.safetensors. Prints one manifest line (kind
    "model") with the epochs, the final loss terms and, with --validation, the held-out marker error (mm).
    """
    import numpy as np

    from soma_cli.formats.manifest import emit, input_path, input_paths
    from soma_cli.formats.residual_source import canonical_arrays, open_residuals
    from soma_cli.formats.store import open_store

    # 1. The output, then the inputs, then the options that need torch: all before any writing.
    if force and resume:
        raise InputError("--force and --resume contradict each other: --force starts afresh, --resume continues")
    model_dir = Path(out)
    existing = [p for p in (model_dir / "config.json", model_dir / "weights.safetensors", model_dir / CHECKPOINTS)
                if p.exists()]
    if model_dir.exists() and not model_dir.is_dir():
        raise InputError(f"{model_dir}: exists and is not a folder; choose another -o")
    if existing and not (force or resume):
        raise InputError(f"{model_dir}: holds a model or checkpoints; pass --resume to continue its training, "
                         "--force to replace it, or choose another -o")
    if not model_dir.parent.exists():
        raise InputError(f"{model_dir.parent}: output folder does not exist")

    # 2. Inputs: the template, then every residuals store checked against it.
    canonical_path = input_path(bind, "canonical", "canonical store")
    residual_paths = input_paths(residuals, "residuals", "residuals stores")
    canonical_store = open_store(canonical_path, "canonical")
    joint_names = list(canonical_store.attrs["joint_names"])
    if len(joint_names) != canonical_store["joint_parents"].shape[0]:
        raise InputError(f"{canonical_path}: {len(joint_names)} joint names for "
                         f"{canonical_store['joint_parents'].shape[0]} joints; rerun soma bind")
    canonical = canonical_arrays(canonical_store)
    data_stores = open_residuals(residual_paths, canonical_store)
    held_out_stores = open_residuals(validation or [], canonical_store)
    if not np.isfinite(canonical["p_bind"]).all(axis=1).any():
        raise InputError(f"{canonical_path}: no landmark is bound; nothing to train on (rerun soma bind)")

    import torch

    from soma_cli.model import training
    from soma_cli.model.losses import ABLATIONS, LossWeights
    from soma_cli.model.networks import ARCHITECTURES

    if architecture not in ARCHITECTURES:
        raise InputError(f"--arch {architecture!r}: choose one of {', '.join(ARCHITECTURES)}")
    ablation = _ablation(ablate or [], ABLATIONS)
    torch_device = _device(device)
    data = training.ChainedResiduals(data_stores, name=str(residual_paths[0]) if len(data_stores) == 1 else
                                     "residuals")
    held_out = training.ChainedResiduals(held_out_stores, name="validation") if held_out_stores else None
    from soma_cli.model.checkpoint import ModelConfig, build_model, canonical_digest, save_model
    from soma_cli.model.losses import ablate as switch_off

    torch.set_num_threads(threads)
    weights = LossWeights(data=lambda_data, smooth_muscle=smooth_muscle, smooth_skin=smooth_skin,
                          bi_muscle=bi_muscle, bi_skin=bi_skin, stretch_muscle=stretch_muscle,
                          stretch_skin=stretch_skin, tang_muscle=tang_muscle, tang_skin=tang_skin,
                          vol_muscle=vol_muscle, vol_skin=vol_skin)
    weights = switch_off(weights, ablation)
    config = ModelConfig(architecture, 9 * (len(joint_names) - 1), int(canonical["skin"].shape[0]), joint_names,
                         canonical_digest(canonical), weights.to_dict(), ablation)
    model = build_model(config, seed=seed)

    # 3. Train, checkpointing into MODEL_DIR/checkpoints.
    created = not model_dir.exists()
    if force:
        for path in existing:
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    model_dir.mkdir(exist_ok=True)
    checkpoints = model_dir / CHECKPOINTS
    frames = sum(data.chunk_lengths())
    log.info(f"training {architecture} on {frames} frames of {len(residual_paths)} store(s), device "
             f"{torch_device}, {epochs} epochs")
    try:
        with _TrainingProgress(epochs, frames) as progress:
            history = training.train(model, data, canonical, config, epochs=epochs, batch_size=batch_size, lr=lr,
                                     clip=clip, seed=seed, device=torch_device, checkpoint_dir=checkpoints,
                                     resume=resume, progress_callback=progress, validation_source=held_out)
    except BaseException:
        if created and training.latest_checkpoint(checkpoints) is None:
            shutil.rmtree(model_dir, ignore_errors=True)
        elif training.latest_checkpoint(checkpoints) is not None:
            log.info(f"{checkpoints}: the finished epochs are kept; rerun with --resume to continue")
        raise

    # 4. The model folder and the manifest.
    last = history[-1]
    validation_mm = (last.get("validation") or {}).get("marker_error_mm") if held_out is not None else None
    config.training = {
        "canonical": str(Path(canonical_path).resolve()), "residuals": [str(p) for p in residual_paths],
        "validation": [str(p) for p in validation or []], "epochs": len(history), "batch_size": batch_size,
        "lr": lr, "clip": clip, "seed": seed, "device": str(torch_device), "threads": threads, "frames": frames,
        "history": history,
    }
    save_model(model_dir, model, config)
    terms = {k: _finite(v) for k, v in last["train"].items()}
    emit("model", model_dir, epochs=len(history), frames=frames, architecture=architecture, ablation=ablation,
         loss=terms, validation_marker_error_mm=_finite(validation_mm))


def _finite(value):
    return None if value is None or not math.isfinite(float(value)) else float(f"{float(value):.6g}")


def _ablation(groups: list[str], table: dict) -> str:
    """--ablate values -> the one ABLATIONS name whose energies they switch off together."""
    for group in groups:
        if group not in table or group == "none":
            raise InputError(f"--ablate {group!r}: choose one of {', '.join(g for g in table if g != 'none')}")
    if not groups:
        return "none"
    off = set().union(*(table[g] for g in groups))
    for name, energies in table.items():
        if set(energies) == off:
            return name
    raise InputError(f"--ablate {' --ablate '.join(groups)} switches off {', '.join(sorted(off))}, which is not "
                     f"one of the paper's ablations ({', '.join(g for g in table if g != 'none')}); "
                     "set the loss weights to 0 instead")


def _device(name: str):
    import torch

    if name not in DEVICES:
        raise InputError(f"--device {name!r}: choose one of {', '.join(DEVICES)}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: torch sees no CUDA GPU here; use --device cpu or auto")
    return torch.device(name)


class _TrainingProgress:
    """A rich progress bar over all epochs' frames with the latest loss terms (stderr, hidden like
    log.progress: --quiet, SOMA_NO_PROGRESS, or stderr not a terminal); without a bar, one log line per epoch
    (not with --quiet). Called with every TrainingEvent."""

    SHOWN = ("data", "stretch_skin", "vol_muscle", "vol_skin")

    def __init__(self, epochs: int, frames: int):
        self.epochs, self.frames = epochs, frames
        self.bar = None
        self.task = None
        self.live = not (log.settings.quiet or os.environ.get("SOMA_NO_PROGRESS") or not sys.stderr.isatty())

    def __enter__(self):
        if self.live:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            self.bar = Progress(TextColumn("{task.description}"), BarColumn(bar_width=20), TimeElapsedColumn(),
                                TimeRemainingColumn(), TextColumn("{task.fields[terms]}"), console=log.console())
            self.bar.__enter__()
            self.task = self.bar.add_task("train", total=self.epochs * self.frames, terms="")
        return self

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.__exit__(*exc)
        return False

    def _terms(self, total: float, terms: dict) -> str:
        shown = [f"E {total:.3g}"] + [f"{k} {terms[k]:.2g}" for k in self.SHOWN if k in terms]
        return " ".join(shown)

    def __call__(self, event) -> None:
        if self.bar is not None:
            done = event.epoch * self.frames + event.frames_done
            self.bar.update(self.task, completed=done, description=f"epoch {event.epoch + 1}/{event.epochs}",
                            terms=self._terms(event.total, event.terms))
        if event.kind == "epoch" and self.bar is None:
            line = f"epoch {event.epoch + 1}/{event.epochs}: {self._terms(event.total, event.terms)}"
            if event.validation is not None:
                line += f"; validation marker error {event.validation['marker_error_mm']:.3f} mm"
            log.info(f"{line} ({event.seconds:.1f} s)")
