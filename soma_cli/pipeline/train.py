"""The train stage: residuals stores + the canonical store -> a model folder (paper section 4.2).

The model, the energies and the training loop are in `soma_cli.model`; this module reads and checks the
stores (`soma_cli.formats.residual_source`), turns the options into a ModelConfig, draws the progress bar
and writes the model folder and its per-epoch checkpoints.
"""

from __future__ import annotations

import math
import os
import shutil
import sys
from dataclasses import replace
from pathlib import Path
from typing import List, Optional

from soma_cli.errors import InputError
from soma_cli.model.schedule import DEFAULT_LR as PLATEAU_LR
from soma_cli.model.schedule import PAPER_LR, PAPER_SCHEDULE, PRIOR_FRAMES, RECOMBINE_FRACTION, Schedule
from soma_cli.runtime import log
from soma_cli.runtime.devices import DEFAULT_DEVICE
from soma_cli.runtime.devices import torch_device as torch_device_of
from soma_cli.runtime.memory import keep_freed_memory

training_defaults = Schedule()
CHECKPOINTS = "checkpoints"
SCHEDULES = ("plateau", "paper")
ARCHITECTURE = "unet"
BATCH_SIZE = 128
CLIP = 1.0
DEFAULT_THREADS = 1


def train(residuals: List[Path], canonical: Path, out: Path, *, architecture: str = ARCHITECTURE,
          weights: Optional[dict] = None, ablate: Optional[List[str]] = None, schedule_name: str | None = None,
          steps: int = training_defaults.max_steps, epochs: int | None = None, batch_size: int = BATCH_SIZE,
          lr: float | None = None, prior_frames: int = PRIOR_FRAMES, holdout_markers: float = 0.0,
          linear_start: bool = True, field_reach: float | None = None, clip: float = CLIP, seed: int = 0,
          recombine: float = RECOMBINE_FRACTION,
          device: str = DEFAULT_DEVICE, validation: Optional[List[Path]] = None, threads: int = DEFAULT_THREADS,
          force: bool = False, resume: bool = False) -> dict:
    """Train a model on `residuals` (residuals stores made with the canonical store `canonical`) into the model
    folder `out` -> the manifest (kind "model"). weights: loss weights by LossWeights field name (data,
    smooth_muscle, ..., magnitude_skin), the others at soma train's defaults (weights.SOMA_WEIGHTS: the
    paper's priors, soma's lambda_data and E_mag); ablate: --ablate groups; schedule_name: plateau (default)
    or paper; recombine: soma_cli.model.augment's share of each batch; the other options as soma train's
    (`soma train --help`). InputError before anything is written when an input or option is
    wrong; an interrupted run keeps its finished rounds in out/checkpoints for `resume`."""
    import numpy as np

    from soma_cli.formats.residual_source import canonical_arrays, open_residuals
    from soma_cli.formats.store import open_store

    # 1. The output, then the inputs, then the options that need torch: all before any writing.
    if force and resume:
        raise InputError("--force and --resume contradict each other: --force starts afresh, --resume continues")
    model_dir, canonical_path, residual_paths = Path(out), Path(canonical), [Path(p) for p in residuals]
    existing = [p for p in (model_dir / "config.json", model_dir / "weights.safetensors", model_dir / CHECKPOINTS)
                if p.exists()]
    if model_dir.exists() and not model_dir.is_dir():
        raise InputError(f"{model_dir}: exists and is not a folder; choose another -o")
    if existing and not (force or resume):
        raise InputError(f"{model_dir}: holds a model or checkpoints; pass --resume to continue its training, "
                         "--force to replace it, or choose another -o")
    from soma_cli.formats.store import check_output_parent

    check_output_parent(model_dir)
    if not os.access(model_dir.parent, os.W_OK | os.X_OK):
        raise InputError(f"{model_dir.parent}: output folder is not writable; choose another -o")

    # 2. Inputs: the template, then every residuals store checked against it.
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
    from soma_cli.model.losses import ABLATIONS
    from soma_cli.model.networks import ARCHITECTURES

    if architecture not in ARCHITECTURES:
        raise InputError(f"--arch {architecture!r}: choose one of {', '.join(ARCHITECTURES)}")
    ablation = _ablation(ablate or [], ABLATIONS)
    torch_device = torch_device_of(device)
    data = training.ChainedResiduals(data_stores, name=str(residual_paths[0]) if len(data_stores) == 1 else
                                     "residuals")
    held_out = training.ChainedResiduals(held_out_stores, name="validation") if held_out_stores else None
    from soma_cli.model.checkpoint import save_model
    from soma_cli.model.losses import ablate as switch_off
    from soma_cli.model.weights import SOMA_WEIGHTS

    if not 0.0 <= recombine <= 1.0:
        raise InputError(f"--recombine {recombine:g}: give a share of the frames between 0 and 1")
    if schedule_name is not None and schedule_name not in SCHEDULES:
        raise InputError(f"--schedule {schedule_name!r}: choose one of {', '.join(SCHEDULES)}")
    if schedule_name == "plateau" and epochs is not None:
        raise InputError("--epochs trains a fixed number of epochs, --schedule plateau until a plateau: give one "
                         "(--steps bounds the plateau schedule)")
    if schedule_name == "paper" or epochs is not None:
        schedule = Schedule(kind="epochs", epochs=epochs or PAPER_SCHEDULE.epochs)
    else:
        schedule = Schedule(max_steps=steps)
    rate = lr if lr is not None else (PAPER_LR if schedule.kind == "epochs" else PLATEAU_LR)
    bound = np.flatnonzero(np.isfinite(canonical["p_bind"]).all(axis=1))
    holdout = training.held_out_landmarks(bound, holdout_markers, seed)
    landmarks = np.setdiff1d(bound, holdout)
    if landmarks.size == 0:
        raise InputError(f"--holdout-markers {holdout_markers:g} leaves no bound marker of {canonical_path} to "
                         "train on; hold out fewer")

    torch.set_num_threads(threads)
    keep_freed_memory()
    weights = switch_off(replace(SOMA_WEIGHTS, **(weights or {})), ablation)
    if field_reach is None:
        from soma_cli.model.basis import default_reach

        field_reach = default_reach(canonical, landmarks)
    model, config, anchors = training.new_model(canonical, joint_names, architecture=architecture, weights=weights,
                                                ablation=ablation, landmarks=landmarks, reach=field_reach, seed=seed,
                                                linear_path=linear_start)

    # 3. Train (checkpointing into MODEL_DIR/checkpoints), or fit the linear model in closed form.
    created = not model_dir.exists()
    if force:
        for path in existing:
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    model_dir.mkdir(exist_ok=True)
    checkpoints = model_dir / CHECKPOINTS
    frames = sum(data.chunk_lengths())
    record = {
        "canonical": str(Path(canonical_path).resolve()), "residuals": [str(Path(p).resolve()) for p in residual_paths],
        "validation": [str(Path(p).resolve()) for p in validation or []], "frames": frames,
        "seed": seed, "device": str(torch_device), "threads": threads,
        "landmarks": int(landmarks.size), "holdout_markers": float(holdout_markers),
        "holdout_landmarks": [int(k) for k in holdout],
        "basis": {"controls": int(config.n_controls), "anchors": int(anchors.size), "reach_m": float(field_reach)},
    }
    try:
        if architecture == "linear":
            log.info(f"fitting the linear model in closed form on {frames} frames of {len(residual_paths)} store(s)")
        else:
            log.info(f"training {architecture} on {frames} frames of {len(residual_paths)} store(s), device "
                     f"{torch_device}, " + (f"{schedule.epochs} epochs at lr {rate:g}" if schedule.kind == "epochs"
                                            else f"at most {schedule.max_steps} steps, peak lr {rate:g}"))
        with _TrainingProgress(schedule, frames, batch_size) as progress:
            history, fitted = training.fit(model, data, canonical, config, landmarks=landmarks,
                                           validation_source=held_out, schedule=schedule, batch_size=batch_size,
                                           lr=rate, clip=clip, seed=seed, device=torch_device,
                                           checkpoint_dir=checkpoints, resume=resume, progress_callback=progress,
                                           prior_frames=prior_frames or None, recombine=recombine)
        record.update(fitted)
        if architecture == "linear":
            record.update(converged=True, stop="closed form", steps=0, epochs=0, history=[])
            terms = {}
            validation_mm = fitted["fit"].get("validation_marker_error_mm")
        else:
            last = history[-1]
            record.update(schedule=schedule.to_dict(), epochs=int(last["epoch"]), steps=int(last["step"]),
                          batch_size=batch_size, lr=rate, clip=clip, prior_frames=prior_frames,
                          converged=bool(last["converged"]),
                          stop=last["stop"], history=history)
            if not last["converged"]:
                log.warn(f"{model_dir}: training stopped after {last['step']} steps before the loss reached a "
                         "plateau (not converged); raise --steps (or --epochs) and continue with --resume")
            terms = {k: _finite(v) for k, v in last["train"].items()}
            validation_mm = (last.get("validation") or {}).get("marker_error_mm")

        # 4. The model folder and the manifest.
        config.training = record
        save_model(model_dir, model, config)
    except BaseException:
        if created and training.latest_checkpoint(checkpoints) is None:
            shutil.rmtree(model_dir, ignore_errors=True)
        elif training.latest_checkpoint(checkpoints) is not None:
            log.info(f"{checkpoints}: the finished rounds are kept; rerun with --resume to continue")
        raise
    return dict(kind="model", path=str(model_dir), epochs=record["epochs"], steps=record["steps"],
                converged=record["converged"], frames=frames, architecture=architecture, ablation=ablation, loss=terms,
                validation_marker_error_mm=_finite(validation_mm), holdout_landmarks=len(holdout))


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


class _TrainingProgress:
    """A rich progress bar over the optimisation steps with the latest loss terms (stderr, hidden like
    log.progress: --quiet, SOMA_NO_PROGRESS, or stderr not a terminal); without a bar, one log line per round
    (not with --quiet). Called with every TrainingEvent. The plateau schedule's bar runs to --steps and
    usually ends early, at the plateau."""

    SHOWN = ("data", "stretch_skin", "vol_muscle", "vol_skin")

    def __init__(self, schedule, frames: int, batch_size: int):
        per_epoch = max(1, math.ceil(frames / batch_size))
        self.total = schedule.epochs * per_epoch if schedule.kind == "epochs" else schedule.max_steps
        self.bar = None
        self.task = None
        self.live = not (log.settings.quiet or os.environ.get("SOMA_NO_PROGRESS") or not sys.stderr.isatty())

    def __enter__(self):
        if self.live:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            self.bar = Progress(TextColumn("{task.description}"), BarColumn(bar_width=20), TimeElapsedColumn(),
                                TimeRemainingColumn(), TextColumn("{task.fields[terms]}"), console=log.console())
            self.bar.__enter__()
            self.task = self.bar.add_task("train", total=self.total, terms="")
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
            self.bar.update(self.task, completed=min(event.step, self.total), description=f"step {event.step}",
                            terms=self._terms(event.total, event.terms))
        if event.kind == "epoch" and self.bar is None:
            line = f"step {event.step} (epoch {event.epoch + 1}): {self._terms(event.total, event.terms)}"
            if event.validation is not None:
                line += f"; validation marker error {event.validation['marker_error_mm']:.3f} mm"
            log.info(f"{line} ({event.seconds:.1f} s)")
