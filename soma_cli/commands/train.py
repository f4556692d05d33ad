"""`soma train`: residuals stores + the canonical store -> a model folder (paper section 4.2).

The stage is `soma_cli.pipeline.train`; this module declares the options.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from soma_cli.commands.options import (bind_option, device_option, force_option, out_option, resume_option,
                                       seed_option, threads_option)
from soma_cli.model.basis import REACH_M, REACH_SPACINGS
from soma_cli.model.schedule import DEFAULT_LR as PLATEAU_LR
from soma_cli.model.schedule import PAPER_LR, PRIOR_FRAMES, RECOMBINE_FRACTION
from soma_cli.model.weights import PAPER_WEIGHTS, SOMA_WEIGHTS
from soma_cli.pipeline.train import ARCHITECTURE, BATCH_SIZE, CLIP, DEFAULT_THREADS, training_defaults


def _weight(name: str, what: str, flag: str | None = None):
    """The option `flag` (default --NAME, underscores as dashes) of LossWeights field `name`, its default soma
    train's (SOMA_WEIGHTS), the paper's named where they differ."""
    default, paper = getattr(SOMA_WEIGHTS, name), getattr(PAPER_WEIGHTS, name)
    source = f"the paper's {paper:g}" if default == paper else f"{default:g}; the paper's {paper:g}"
    return typer.Option(default, flag or "--" + name.replace("_", "-"), metavar="W", min=0.0,
                        help=f"Weight of {what} ({source}).")


def train(
    residuals: Optional[List[Path]] = typer.Argument(
        None, metavar="RESIDUALS...", show_default=False,
        help="Residuals stores (soma residuals) of the subject's shots. Omitted: every residuals manifest line on "
             "stdin."),
    bind: Optional[Path] = bind_option('The canonical store the residuals were made with (soma bind). Omitted: the last canonical manifest line on stdin.'),
    out: Path = out_option('MODEL_DIR', 'The model folder to write (config.json, weights.safetensors, checkpoints/).', required=True),
    architecture: str = typer.Option(ARCHITECTURE, "--arch", metavar="linear|mlp|unet",
                                     help="Network of both displacement models: the paper's U-Net, or the "
                                          "Table 3 baselines (an MLP without skips, a linear map)."),
    lambda_data: float = _weight("data", "the marker data term E_data", "--lambda-data"),
    smooth_muscle: float = _weight("smooth_muscle", "the smoothness of D_musc"),
    smooth_skin: float = _weight("smooth_skin", "the smoothness of D_res"),
    bi_muscle: float = _weight("bi_muscle", "the biharmonic energy of D_musc"),
    bi_skin: float = _weight("bi_skin", "the biharmonic energy of D_res"),
    stretch_muscle: float = _weight("stretch_muscle", "the edge stretch of the muscle layer"),
    stretch_skin: float = _weight("stretch_skin", "the edge stretch of the skin layer"),
    tang_muscle: float = _weight("tang_muscle", "the tangential part of D_musc"),
    tang_skin: float = _weight("tang_skin", "the tangential part of D_res"),
    vol_muscle: float = _weight("vol_muscle", "the posed muscle->bone prism volumes"),
    vol_skin: float = _weight("vol_skin", "the canonical skin->muscle prism volumes"),
    ablate: Optional[List[str]] = typer.Option(
        None, "--ablate", metavar="GROUP", show_default=False,
        help="Switch off a group of energies on both layers (the paper's Table 3): physics (biharmonic, stretch, "
             "volume), vector (smoothness, tangential), bi-stretch, vol. Repeatable when the groups together "
             "are one of these (e.g. --ablate bi-stretch --ablate vol is physics)."),
    magnitude_skin: float = typer.Option(
        SOMA_WEIGHTS.magnitude_skin, "--magnitude-skin", metavar="W", min=0.0,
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
    batch_size: int = typer.Option(BATCH_SIZE, "--batch-size", metavar="N", min=2, help="Frames per batch (the paper's 128)."),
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
    recombine: float = typer.Option(
        RECOMBINE_FRACTION, "--recombine", metavar="FRACTION", min=0.0, max=1.0,
        help="mlp and unet: this share of each batch's frames is recombined with another frame of the batch on "
             "one limb (its local rotations and the residuals of the landmarks it moves taken from the other "
             "frame), so that the network learns each limb apart from the joint couplings of the training "
             "shots; 0: the paper's training."),
    field_reach: Optional[float] = typer.Option(
        None, "--field-reach", metavar="METRES", min=0.0, show_default=False,
        help="Vertices farther than this along the surface from every training landmark keep the LBS motion "
             f"(the output basis's anchors). Default: {REACH_SPACINGS:g} marker spacings (the median distance "
             f"between neighbouring bound markers), at most {REACH_M:g} m."),
    clip: float = typer.Option(CLIP, "--clip", metavar="NORM", min=0.0,
                               help="Global gradient-norm clip (the paper's 1.0; 0 = none)."),
    seed: int = seed_option(0, "Seed of the initial weights, shuffling and dropout."),
    device: str = device_option('Where to train: auto = cuda when a GPU is available, else cpu.'),
    validation: Optional[List[Path]] = typer.Option(
        None, "--validation", metavar="RESIDUALS", show_default=False,
        help="A held-out residuals store, evaluated after every epoch (repeatable)."),
    threads: int = threads_option(
        DEFAULT_THREADS, "CPU threads of torch. On a busy machine more threads are slower (OpenMP threads spin waiting for "
        "each other); raise it on an idle many-core machine."),
    force: bool = force_option('Replace an existing model folder (its model and checkpoints).'),
    resume: bool = resume_option(
        "Continue from the newest checkpoint in MODEL_DIR/checkpoints (same data and "
        "options; --epochs may be raised)."),
) -> None:
    """Train SOMA's two pose-conditioned displacement networks (muscle layer D_musc, skin residual D_res) on
    canonical marker residuals, with the paper's biomechanical priors (section 4.2).

    E_total = lambda_data E_data + sum over both layers of lambda_smooth E_smooth + lambda_bi E_bi +
    lambda_stretch E_stretch + lambda_tang E_tang + lambda_vol E_vol, every prior's lambda an option with the
    supplementary's default, plus soma's lambda_mag E_mag (--magnitude-skin: the size of D_res, so that the
    skin rides on the muscle layer unless the data say otherwise). Adam, gradient clipping 1.0, batches of
    128 frames, as in the paper.

    Where soma departs from the paper, and why (the modules soma_cli.model.schedule, .weights, .basis and
    .linear_fit say more):

    The markers' weight. --lambda-data defaults to 5000, the paper's 50 x 100: with soma's normalisation of
    the energies (each a mean over the surface, its edges or the visible markers) the paper's balance lets
    the priors outweigh the markers, and training from the closed-form start made the marker error on the
    validation frames worse; the weight was chosen on validation frames (soma_cli.model.weights).
    --lambda-data 50 is the paper's balance.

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
    from soma_cli.formats.manifest import emit, input_path, input_paths
    from soma_cli.pipeline import train as stage

    weights = dict(data=lambda_data, smooth_muscle=smooth_muscle, smooth_skin=smooth_skin, bi_muscle=bi_muscle,
                   bi_skin=bi_skin, stretch_muscle=stretch_muscle, stretch_skin=stretch_skin, tang_muscle=tang_muscle,
                   tang_skin=tang_skin, vol_muscle=vol_muscle, vol_skin=vol_skin, magnitude_skin=magnitude_skin)
    emit(**stage.train(input_paths(residuals, "residuals", "residuals stores"),
                       input_path(bind, "canonical", "canonical store"), out, architecture=architecture,
                       weights=weights, ablate=ablate, schedule_name=schedule_name, steps=steps, epochs=epochs,
                       batch_size=batch_size, lr=lr, prior_frames=prior_frames, holdout_markers=holdout_markers,
                       linear_start=linear_start, recombine=recombine, field_reach=field_reach, clip=clip,
                       seed=seed, device=device,
                       validation=validation, threads=threads, force=force, resume=resume))
