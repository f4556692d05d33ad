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
from soma_cli.model.basis import REACH_M
from soma_cli.model.schedule import DEFAULT_LR as PLATEAU_LR
from soma_cli.model.schedule import MAGNITUDE_SKIN, PAPER_LR, PAPER_SCHEDULE, PRIOR_FRAMES, Schedule
from soma_cli.runtime import log

training_defaults = Schedule()
CHECKPOINTS = "checkpoints"
SCHEDULES = ("plateau", "paper")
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
    magnitude_skin: float = typer.Option(
        MAGNITUDE_SKIN, "--magnitude-skin", metavar="W", min=0.0,
        help="Weight of E_mag, the size of D_res (not one of the paper's energies; 0 is the paper's objective): "
             "how strongly the skin rides on the muscle layer rather than moving by itself."),
    schedule_name: Optional[str] = typer.Option(
        None, "--schedule", metavar="plateau|paper", show_default=False,
        help="plateau (the default): warm-up, then the learning rate cut on each plateau of the monitored loss "
             "(validation E_total with --validation, else the training E_total) until it stops improving "
             "(converged) or --steps run out. paper: the paper's 20 epochs at its constant 1e-4."),
    steps: int = typer.Option(training_defaults.max_steps, "--steps", metavar="N", min=1,
                              help="Most optimisation steps of the plateau schedule (counted in whole epochs)."),
    epochs: Optional[int] = typer.Option(
        None, "--epochs", metavar="N", min=1, show_default=False,
        help="Train exactly N epochs at a constant --lr (default the paper's 1e-4) instead of to a plateau; "
             "the paper's 20 are about 10,000 steps on its 45-minute sessions, 60 on the demo subject's two "
             "training shots."),
    batch_size: int = typer.Option(128, "--batch-size", metavar="N", min=2, help="Frames per batch (the paper's 128)."),
    lr: Optional[float] = typer.Option(
        None, "--lr", metavar="RATE", min=0.0, show_default=False,
        help=f"Adam learning rate: the peak of the plateau schedule (default {PLATEAU_LR:g}), the constant rate of "
             f"the paper schedule (default the paper's {PAPER_LR:g})."),
    prior_frames: int = typer.Option(
        PRIOR_FRAMES, "--prior-frames", metavar="N", min=0,
        help="Evaluate the priors (every energy but E_data) on N random frames of each batch, an unbiased "
             "estimate of their batch mean at a fraction of the cost; 0: on every frame (the paper's)."),
    holdout_markers: float = typer.Option(
        0.0, "--holdout-markers", metavar="FRACTION", min=0.0, max=0.9,
        help="Keep this fraction of the bound markers (all four corners, drawn with --seed) out of training; "
             "soma eval scores them in rows of their own (interpolation between markers)."),
    linear_start: bool = typer.Option(
        True, "--linear-start/--no-linear-start",
        help="mlp and unet: add a linear map of the pose to each network's output and start it from the "
             "closed-form linear fit (--arch linear), so that the network learns what the linear pose "
             "correctives miss; --no-linear-start is the paper's network alone, from zero."),
    field_reach: float = typer.Option(
        REACH_M, "--field-reach", metavar="METRES", min=0.0,
        help="Vertices farther than this along the surface from every training landmark keep the LBS motion "
             "(the output basis's anchors)."),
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
    lambda_stretch E_stretch + lambda_tang E_tang + lambda_vol E_vol, every lambda an option with the
    supplementary's default, plus soma's lambda_mag E_mag (--magnitude-skin: the size of D_res, so that the
    skin rides on the muscle layer unless the data say otherwise). Adam, gradient clipping 1.0, batches of
    128 frames, as in the paper.

    Where soma departs from the paper, and why (the modules soma_cli.model.schedule, .basis and .linear_fit
    say more):

    Fields over the whole surface. The networks predict the displacement at the training landmarks (control points thinned to
    2 cm) and the fields over the whole surface are the smoothest ones with those values (the minimisers of
    E_smooth: soma_cli.model.basis), so the learnt deformation does not fade between markers; vertices
    farther than --field-reach along the surface from every training landmark (hands, feet and head on a
    suit that leaves them bare) keep the LBS motion.

    The start. mlp and unet add a linear map of the pose to their output, fitted in closed form before
    training (--linear-start; --arch linear is that fit alone: per-landmark ridge regression, its
    regularisation chosen on validation frames).
    the schedule. The paper's 20 epochs assume 45-minute sessions; soma trains to convergence (--schedule
    plateau): a linear warm-up over 100 steps to the peak --lr, then the rate cut by 0.3 whenever the
    monitored loss has not improved by 1% for 4 rounds of at least 25 steps, and training ends at the
    plateau after the third cut (converged) or after --steps (not converged: a warning). The monitored loss
    is E_total on the --validation shots, or else on every fifth block of 25 frames of the training shots,
    which are then kept out of training. --epochs N (or --schedule paper: the paper's 20 at 1e-4) trains a
    fixed number of epochs at a constant rate instead.

    The priors' cost. Every energy but E_data is evaluated on --prior-frames random frames of each batch.

    --holdout-markers F keeps a fraction F of the bound markers (drawn with --seed) out of training; soma
    eval scores them apart. Each residuals store must have been made with the --bind template (landmark
    count, joint names). After every round a checkpoint is written to MODEL_DIR/checkpoints (the newest is
    kept); --resume continues from it and gives the weights an uninterrupted run would have given (same
    device and --threads). The model folder holds config.json (architecture, loss weights, skeleton, the
    template's digest, the training record: steps, the loss history, whether it converged) and
    weights.safetensors (with the output basis). Prints one manifest line (kind "model") with the epochs,
    steps, whether it converged, the final loss terms and the validation marker error (mm).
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
    from soma_cli.formats.store import check_output_parent

    check_output_parent(model_dir)
    if not os.access(model_dir.parent, os.W_OK | os.X_OK):
        raise InputError(f"{model_dir.parent}: output folder is not writable; choose another -o")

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
    from soma_cli.model.checkpoint import save_model
    from soma_cli.model.losses import ablate as switch_off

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
    holdout = held_out_landmarks(bound, holdout_markers, seed)
    landmarks = np.setdiff1d(bound, holdout)
    if landmarks.size == 0:
        raise InputError(f"--holdout-markers {holdout_markers:g} leaves no bound marker of {canonical_path} to "
                         "train on; hold out fewer")

    torch.set_num_threads(threads)
    weights = LossWeights(data=lambda_data, smooth_muscle=smooth_muscle, smooth_skin=smooth_skin,
                          bi_muscle=bi_muscle, bi_skin=bi_skin, stretch_muscle=stretch_muscle,
                          stretch_skin=stretch_skin, tang_muscle=tang_muscle, tang_skin=tang_skin,
                          vol_muscle=vol_muscle, vol_skin=vol_skin, magnitude_skin=magnitude_skin)
    weights = switch_off(weights, ablation)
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
                                           prior_frames=prior_frames or None)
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
    emit("model", model_dir, epochs=record["epochs"], steps=record["steps"], converged=record["converged"],
         frames=frames, architecture=architecture, ablation=ablation, loss=terms,
         validation_marker_error_mm=_finite(validation_mm), holdout_landmarks=len(holdout))


def held_out_landmarks(bound: "np.ndarray", fraction: float, seed: int) -> "np.ndarray":
    """The landmarks of round(fraction x markers) markers drawn (with `seed`) from the markers with a bound
    corner: all their bound corners (landmark k = 4 marker + corner). Sorted landmark indices."""
    import numpy as np

    markers = np.unique(np.asarray(bound, np.int64) // 4)
    count = int(round(fraction * len(markers)))
    if count == 0:
        return np.zeros(0, np.int64)
    chosen = np.random.default_rng([int(seed), 7]).choice(markers, size=count, replace=False)
    return np.sort(np.asarray(bound)[np.isin(np.asarray(bound) // 4, chosen)])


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
