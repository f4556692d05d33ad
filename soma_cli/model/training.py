"""Training SOMA end to end (paper section 4.2; supplementary "Training Hyperparameters").

Defaults are the paper's: Adam, constant learning rate 1e-4, 20 epochs, 128 frames per batch, gradient
clipping to a global norm of 1.0, loss weights of LossWeights.

Data come as a `ResidualSource`: an ordered list of chunks of consecutive frames (a command backs it with
residual stores read one time chunk at a time; `InMemoryResiduals` holds arrays). Each chunk is a
`ResidualChunk`:
    features (T, P) float32 pose features r*;  delta (T, L, 3) canonical residuals (m), NaN = missing;
    mask (T, L) bool visibility;  transforms (T, J, 4, 4) joint transforms relative to the bind pose (m),
    needed by the posed muscle->bone volume term.

Shuffling with bounded memory: each epoch visits the chunks in a random order, gathers consecutive chunks
of that order into buffers of at most `buffer_frames` frames (a chunk larger than that is a buffer by
itself; a one-frame buffer joins its neighbour), and draws the batches from a random permutation of each
buffer's frames. At most one buffer is in memory. A final batch of a single frame is merged into the one
before it (BatchNorm cannot normalise one sample).

Reproducibility: the shuffling of epoch e uses numpy's Generator seeded with (seed, e), and torch's global
generator (dropout) is seeded from (seed, e) at the start of the epoch, so an epoch does not depend on how
the run got there: resuming from the checkpoint of epoch e gives the same final weights as a run that was
never interrupted (same device, same thread count).
"""

from __future__ import annotations

import math
import re
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Protocol, Sequence

import numpy as np
import torch

from soma_cli.errors import ComputeError, InputError
from soma_cli.model.augment import recombine as recombine_frames
from soma_cli.model.checkpoint import (ModelConfig, canonical_digest, load_training_checkpoint,
                                      read_training_state, save_training_checkpoint)
from soma_cli.model.losses import LossWeights, SomaObjective
from soma_cli.model.schedule import EPOCHS, Schedule, plateau_reached

BATCH_SIZE = 128
LEARNING_RATE = 1e-4
GRAD_CLIP = 1.0
BUFFER_FRAMES = 4096
CHECKPOINT_PATTERN = re.compile(r"^epoch-(\d{4})$")


@dataclass
class ResidualChunk:
    """Consecutive frames of residual data (see the module docstring for shapes and units)."""

    features: np.ndarray
    delta: np.ndarray
    mask: np.ndarray
    transforms: np.ndarray

    def __len__(self) -> int:
        return int(self.features.shape[0])

    def take(self, index: np.ndarray) -> "ResidualChunk":
        return ResidualChunk(self.features[index], self.delta[index], self.mask[index], self.transforms[index])

    @staticmethod
    def concatenate(chunks: Sequence["ResidualChunk"]) -> "ResidualChunk":
        if len(chunks) == 1:
            return chunks[0]
        return ResidualChunk(*(np.concatenate([getattr(c, k) for c in chunks])
                               for k in ("features", "delta", "mask", "transforms")))


class ResidualSource(Protocol):
    """What `train` reads: chunks of frames, in a fixed order, readable in any order."""

    name: str

    def chunk_lengths(self) -> Sequence[int]:
        """Frames in each chunk."""

    def read_chunk(self, index: int) -> ResidualChunk:
        """Chunk `index` (0 <= index < len(chunk_lengths()))."""


class InMemoryResiduals:
    """A ResidualSource over arrays (T, ...), cut into chunks of `chunk_frames` frames."""

    def __init__(self, features, delta, mask, transforms, chunk_frames: int = 256, name: str = "residuals"):
        self.data = ResidualChunk(np.asarray(features, np.float32), np.asarray(delta, np.float32),
                                  np.asarray(mask, bool), np.asarray(transforms, np.float32))
        n = len(self.data)
        for key in ("delta", "mask", "transforms"):
            if getattr(self.data, key).shape[0] != n:
                raise ValueError(f"{name}: {key} has {getattr(self.data, key).shape[0]} frames, features {n}")
        self.starts = list(range(0, n, max(1, int(chunk_frames))))
        self.stops = self.starts[1:] + [n]
        self.name = name

    def chunk_lengths(self) -> list[int]:
        return [b - a for a, b in zip(self.starts, self.stops)]

    def read_chunk(self, index: int) -> ResidualChunk:
        return self.data.take(slice(self.starts[index], self.stops[index]))


class ChainedResiduals:
    """Several ResidualSources (e.g. one per shot) as one: their chunks one after the other."""

    def __init__(self, sources: Sequence[ResidualSource], name: str = "residuals"):
        self.sources = list(sources)
        self.index = [(s, i) for s, source in enumerate(self.sources) for i in range(len(source.chunk_lengths()))]
        self.name = name

    def chunk_lengths(self) -> list[int]:
        return [n for source in self.sources for n in source.chunk_lengths()]

    def read_chunk(self, index: int) -> ResidualChunk:
        s, i = self.index[index]
        return self.sources[s].read_chunk(i)


CACHE_BYTES = 128 << 20
"""Training data up to this size are read once and kept in memory (`cached`); larger sources are read a
buffer at a time every epoch (bounded memory)."""


class CachedResiduals:
    """A ResidualSource whose chunks are read once and then served from memory."""

    def __init__(self, source: ResidualSource):
        self.source, self.name = source, source.name
        self.chunks: dict[int, ResidualChunk] = {}

    def chunk_lengths(self) -> Sequence[int]:
        return self.source.chunk_lengths()

    def read_chunk(self, index: int) -> "ResidualChunk":
        if index not in self.chunks:
            self.chunks[index] = self.source.read_chunk(index)
        return self.chunks[index]


def cached(source: ResidualSource | None, budget: int = CACHE_BYTES):
    """`source` behind a CachedResiduals when all its frames take at most `budget` bytes (estimated from its
    first chunk), else `source` itself; None stays None."""
    if source is None or isinstance(source, CachedResiduals):
        return source
    lengths = [int(n) for n in source.chunk_lengths()]
    first = next((i for i, n in enumerate(lengths) if n), None)
    if first is None:
        return source
    wrapped = CachedResiduals(source)
    chunk = wrapped.read_chunk(first)
    per_frame = sum(getattr(chunk, k).nbytes for k in ("features", "delta", "mask", "transforms")) / len(chunk)
    return wrapped if per_frame * sum(lengths) <= budget else source


class FrameSplit:
    """One part of a ResidualSource split in time: every fifth block of `block` consecutive frames (counted
    over the source's frames in order) is the "validation" part, the other frames the "training" part. The
    frames a model stops on, when no validation shots are given. block None: `split_block` of the source."""

    def __init__(self, source: ResidualSource, part: str, block: int | None = None, every: int = 5):
        if part not in ("training", "validation"):
            raise ValueError(f"part must be training or validation, got {part!r}")
        block = split_block(sum(source.chunk_lengths())) if block is None else int(block)
        self.source, self.name = source, f"{source.name} ({part} frames)"
        self.parts = []  # (chunk index of the source, frame indices kept in it)
        start = 0
        for index, n in enumerate(source.chunk_lengths()):
            frames = np.arange(start, start + n)
            held = (frames // block) % every == every - 1
            kept = np.flatnonzero(held if part == "validation" else ~held)
            if kept.size:
                self.parts.append((index, kept))
            start += n

    def chunk_lengths(self) -> list[int]:
        return [len(kept) for _, kept in self.parts]

    def read_chunk(self, index: int) -> "ResidualChunk":
        chunk_index, kept = self.parts[index]
        return self.source.read_chunk(chunk_index).take(kept)

    @staticmethod
    def possible(n_frames: int) -> bool:
        """Whether n_frames are enough to split (both parts non-empty, two validation blocks)."""
        return n_frames >= 20


def split_block(n_frames: int) -> int:
    """Frames per block of a FrameSplit: 25 (one second at the paper's 25 Hz), fewer for short sources so
    that every fifth block still holds a tenth of the frames in two blocks or more."""
    return int(min(25, max(1, n_frames // 10)))


@dataclass
class TrainingEvent:
    """What `progress_callback` receives: after every batch (kind "batch": this batch's energies) and every
    epoch (kind "epoch": frame-weighted epoch means, and the validation means when there is a validation
    source). `terms` are unweighted energies under their LossWeights names; `total` is E_total."""

    kind: str
    epoch: int  # 0-based
    epochs: int
    frames_done: int
    frames_total: int
    total: float
    terms: dict[str, float]
    validation: dict[str, float] | None = None
    seconds: float = 0.0
    step: int = 0  # optimisation steps so far


def epoch_batches(chunk_lengths: Sequence[int], batch_size: int, buffer_frames: int, rng: np.random.Generator):
    """The batching plan of one epoch: a list of (chunk indices of a buffer, [frame index arrays into the
    buffer's concatenated frames, one per batch]). Pure function of its arguments."""
    lengths = [int(n) for n in chunk_lengths]
    order = rng.permutation(len(lengths))
    buffers: list[list[int]] = []
    size = 0
    for index in order:
        if lengths[index] == 0:
            continue
        if buffers and size + lengths[index] <= buffer_frames:
            buffers[-1].append(int(index))
            size += lengths[index]
        else:
            buffers.append([int(index)])
            size = lengths[index]
    # a one-frame buffer would make a one-frame batch: merge it into a neighbour
    merged: list[list[int]] = []
    for chunks in buffers:
        if merged and min(sum(lengths[i] for i in chunks), sum(lengths[i] for i in merged[-1])) < 2:
            merged[-1].extend(chunks)
        else:
            merged.append(chunks)
    plan = []
    for chunks in merged:
        n = sum(lengths[i] for i in chunks)
        permutation = rng.permutation(n)
        batches = [permutation[s:s + batch_size] for s in range(0, n, batch_size)]
        if len(batches) > 1 and len(batches[-1]) == 1:
            batches[-2] = np.concatenate([batches[-2], batches.pop()])
        plan.append((chunks, batches))
    return plan


def _epoch_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(epoch)]).generate_state(1)[0])


def _check_chunk(chunk: ResidualChunk, source: str, index: int, n_features: int, n_landmarks: int, n_joints: int):
    n = len(chunk)
    want = {"features": (n, n_features), "delta": (n, n_landmarks, 3), "mask": (n, n_landmarks),
            "transforms": (n, n_joints, 4, 4)}
    for key, shape in want.items():
        got = tuple(getattr(chunk, key).shape)
        if got != shape:
            raise InputError(f"{source}: chunk {index}: {key} is {got}, the model and template need {shape}")


class _Batch:
    """Tensors of one batch on the training device."""

    def __init__(self, chunk: ResidualChunk, device):
        self.features = torch.as_tensor(chunk.features, dtype=torch.float32, device=device)
        self.delta = torch.as_tensor(chunk.delta, dtype=torch.float32, device=device)
        self.mask = torch.as_tensor(chunk.mask, dtype=torch.bool, device=device)
        self.transforms = torch.as_tensor(chunk.transforms, dtype=torch.float32, device=device)


class _Means:
    """Frame-weighted running means of named values."""

    def __init__(self):
        self.sums: dict[str, float] = {}
        self.weights: dict[str, float] = {}

    def add(self, values: dict[str, float], weight: float) -> None:
        for k, v in values.items():
            self.sums[k] = self.sums.get(k, 0.0) + float(v) * weight
            self.weights[k] = self.weights.get(k, 0.0) + weight

    def result(self) -> dict[str, float]:
        return {k: self.sums[k] / self.weights[k] for k in self.sums if self.weights[k] > 0}


def evaluate(model, objective: SomaObjective, source: ResidualSource, batch_size: int = BATCH_SIZE,
             device="cpu") -> dict[str, float]:
    """Every energy (unweighted, frame-weighted means), E_total as "total", and "marker_error_mm", the mean
    Euclidean canonical marker error over all visible observations, of `model` (eval mode) on `source`."""
    was_training = model.training
    model.eval()
    means = _Means()
    error_sum, error_count = 0.0, 0
    with torch.no_grad():
        for index in range(len(source.chunk_lengths())):
            chunk = source.read_chunk(index)
            for start in range(0, len(chunk), batch_size):
                batch = _Batch(chunk.take(slice(start, start + batch_size)), device)
                d_musc, d_res = model(batch.features)
                total, terms = objective(d_musc, d_res, batch.delta, batch.mask, batch.transforms, compute_all=True)
                n = batch.features.shape[0]
                means.add({"total": total, **terms}, n)
                errors, counted = objective.marker_errors(d_musc, d_res, batch.delta, batch.mask)
                error_sum += float(errors.sum()) * 1000.0  # metres -> mm
                error_count += int(counted.sum())
    model.train(was_training)
    result = means.result()
    result["marker_error_mm"] = error_sum / error_count if error_count else float("nan")
    return result


def latest_checkpoint(checkpoint_dir) -> Path | None:
    """The newest complete checkpoint folder (epoch-NNNN with state.json) under `checkpoint_dir`."""
    root = Path(checkpoint_dir)
    if not root.is_dir():
        return None
    found = [(int(m.group(1)), p) for p in root.iterdir()
             if (m := CHECKPOINT_PATTERN.match(p.name)) and (p / "state.json").is_file()]
    return max(found)[1] if found else None


def _save_checkpoint(root: Path, epoch: int, model, optimizer, state: dict, keep_last: int) -> None:
    final = root / f"epoch-{epoch:04d}"
    partial = root / f".epoch-{epoch:04d}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    save_training_checkpoint(partial, model, optimizer, state)
    shutil.rmtree(final, ignore_errors=True)
    partial.rename(final)
    done = sorted((int(m.group(1)), p) for p in root.iterdir() if (m := CHECKPOINT_PATTERN.match(p.name)))
    for _, path in done[:-keep_last] if keep_last > 0 else []:
        shutil.rmtree(path, ignore_errors=True)


def _model_settings(config: dict) -> dict:
    """The parts of a ModelConfig dict a resumed run must share (all but the training record)."""
    return {k: v for k, v in config.items() if k != "training"}




class TrainingError(ComputeError):
    """Training cannot go on (a non-finite loss or gradient): the message names the step and the energy
    (exit 1, one line)."""


def _learning_rate(schedule: Schedule, base: float, step: int, reductions: int) -> float:
    """The learning rate of 0-based optimisation step `step` after `reductions` plateau cuts."""
    if schedule.kind == "epochs":
        return base
    warm = min(1.0, (step + 1) / schedule.warmup_steps) if schedule.warmup_steps > 0 else 1.0
    return base * warm * schedule.factor ** reductions


def _steps_per_epoch(lengths: Sequence[int], batch_size: int, buffer_frames: int) -> int:
    plan = epoch_batches(lengths, batch_size, buffer_frames, np.random.default_rng(0))
    return sum(len(batches) for _, batches in plan)


def _non_finite(total, terms: dict, gradient_norm) -> str | None:
    """The energy (or 'gradient') that is not finite, or None. gradient_norm: the 2-norm of all the gradients,
    which is finite exactly when every gradient is (or their squares overflow): one pass over the gradients,
    shared with the clipping, where a per-tensor check costs as much as the optimiser's step."""
    if not bool(torch.isfinite(total)):
        bad = [k for k, v in terms.items() if not bool(torch.isfinite(v))]
        return f"energy {bad[0]}" if bad else "E_total"
    if not bool(torch.isfinite(gradient_norm)):
        return "gradient"
    return None


def held_out_landmarks(bound: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """The landmarks of round(fraction x markers) markers drawn (with `seed`) from the markers with a bound
    corner: all their bound corners (landmark k = 4 marker + corner). bound: (B,) landmark indices -> sorted
    landmark indices."""
    markers = np.unique(np.asarray(bound, np.int64) // 4)
    count = int(round(fraction * len(markers)))
    if count == 0:
        return np.zeros(0, np.int64)
    chosen = np.random.default_rng([int(seed), 7]).choice(markers, size=count, replace=False)
    return np.sort(np.asarray(bound)[np.isin(np.asarray(bound) // 4, chosen)])


def new_model(canonical: dict, joint_names: Sequence[str], *, architecture: str = "unet",
              weights: LossWeights | None = None, ablation: str = "none", landmarks=None, reach: float | None = None,
              seed: int = 0, linear_path: bool | None = None):
    """A fresh SomaModel with its output basis for a template, and its ModelConfig.

    canonical: canonical-store arrays; landmarks: the training landmarks (default: every bound one); reach:
    the basis's anchor distance (default basis.REACH_M); weights: LossWeights (default weights.SOMA_WEIGHTS,
    soma train's); linear_path: mlp / unet with a linear path (default: yes; see networks.py).
    Returns (model, config, anchors (A,) vertex indices of the basis)."""
    from soma_cli.model.basis import REACH_M, output_basis
    from soma_cli.model.checkpoint import build_model
    from soma_cli.model.weights import SOMA_WEIGHTS

    if weights is None:
        weights = SOMA_WEIGHTS
    if landmarks is None:
        landmarks = np.flatnonzero(np.asarray(canonical["marker_face"]) >= 0)
    basis, _, anchors = output_basis(canonical, landmarks, reach=REACH_M if reach is None else reach)
    config = ModelConfig(architecture, 9 * (len(joint_names) - 1), int(np.asarray(canonical["skin"]).shape[0]),
                         list(joint_names), canonical_digest(canonical), weights.to_dict(), ablation,
                         n_controls=int(basis.shape[1]), basis_nnz=int(basis.nnz),
                         linear_path=architecture != "linear" and linear_path is not False)
    model = build_model(config, seed=seed)
    model.set_basis(basis)
    return model, config, anchors


def fit(model, data_source: ResidualSource, canonical: dict, config: ModelConfig, *, landmarks=None,
        validation_source: ResidualSource | None = None, **options) -> tuple[list[dict], dict]:
    """What soma train does with a built model (`new_model`): the closed-form fit of a linear model, or for
    the networks: validation frames split off the training data when no validation source is given
    (`FrameSplit`), the linear path started from the closed-form fit (unless resuming), then `train`.

    options: those of `train` (schedule, lr, batch_size, seed, checkpoint_dir, resume, ...). Returns (the
    history of `train`, or [] for a linear model, and the training record's entries of the fit: the linear
    fit, the validation frames)."""
    from soma_cli.model.linear_fit import fit_linear_model

    if landmarks is None:
        landmarks = np.flatnonzero(np.asarray(canonical["marker_face"]) >= 0)
    record: dict = {}
    if model.architecture == "linear":
        record["fit"] = fit_linear_model(model, data_source, canonical, landmarks, validation_source)
        return [], record
    data_source = cached(data_source)  # read once for the split, the linear start and training
    frames = sum(data_source.chunk_lengths())
    if validation_source is None and FrameSplit.possible(frames):
        # no validation shots: stop on frames of the training shots the networks never see
        data_source, validation_source = FrameSplit(data_source, "training"), FrameSplit(data_source, "validation")
        record["validation_frames"] = f"every fifth block of {split_block(frames)} frames of the training shots"
    record["training_frames"] = int(sum(data_source.chunk_lengths()))
    if config.linear_path and not options.get("resume"):
        record["linear_start"] = fit_linear_model(model, data_source, canonical, landmarks, validation_source)
    history = train(model, data_source, canonical, config, landmarks=landmarks, validation_source=validation_source,
                    **options)
    return history, record


def train(model, data_source: ResidualSource, canonical: dict, config: ModelConfig, *, epochs: int | None = None,
          schedule: Schedule | None = None, batch_size: int = BATCH_SIZE, lr: float = LEARNING_RATE,
          clip: float = GRAD_CLIP, seed: int = 0, device="cpu", checkpoint_dir=None, resume: bool = False,
          progress_callback: Callable[[TrainingEvent], None] | None = None,
          validation_source: ResidualSource | None = None, buffer_frames: int = BUFFER_FRAMES,
          keep_last: int = 1, landmarks=None, prior_frames: int | None = None, recombine: float = 0.0) -> list[dict]:
    """Train `model` (a SomaModel, in place) on `data_source` with E_total of `config.loss_weights`.

    canonical: canonical-store arrays (see SomaObjective). schedule: a Schedule (default: the paper's
    constant-rate `epochs` when `epochs` is given, else Schedule()). landmarks: the landmark indices the data
    term sees (default: every bound landmark; held-out markers are left out). checkpoint_dir: where a
    checkpoint folder epoch-NNNN is written after every round (the newest `keep_last` kept); with resume=True
    training continues after the newest one there (or starts afresh when there is none), and its settings
    must match. prior_frames: frames of each batch the priors are evaluated on (SomaObjective; None: all).
    recombine: the share of each batch's frames recombined with another frame on one limb
    (soma_cli.model.augment; 0: none, the paper's training).
    Returns the history: one dict per completed round with "epoch" (1-based, the round's last),
    "step" (optimisation steps so far), "lr", "train" (energy means), "validation" (evaluate() on
    validation_source, or None), "monitored", "seconds"; the last dict also has "converged" (bool) and
    "stop" (why training ended). Raises TrainingError at a non-finite loss or gradient (the checkpoints
    of the rounds before are kept).
    """
    if schedule is None:
        schedule = Schedule(kind="epochs", epochs=int(epochs)) if epochs is not None else Schedule()
    elif epochs is not None:
        schedule = replace(schedule, epochs=int(epochs))
    if batch_size < 2:
        raise ValueError("batch_size must be >= 2 (BatchNorm needs two frames)")
    if (model.n_features, model.n_vertices) != (config.n_features, config.n_vertices):
        raise ValueError(f"model is ({model.n_features} features, {model.n_vertices} vertices), config "
                         f"({config.n_features}, {config.n_vertices})")
    if np.asarray(canonical["skin"]).shape[0] != config.n_vertices:
        raise ValueError(f"the template has {np.asarray(canonical['skin']).shape[0]} vertices, the config "
                         f"{config.n_vertices}")
    if canonical_digest(canonical) != config.canonical_digest:
        raise ValueError("config.canonical_digest is not canonical_digest(canonical): set it from this template")
    device = torch.device(device)
    data_source, validation_source = cached(data_source), cached(validation_source)
    weights = LossWeights.from_dict(config.loss_weights)
    objective = SomaObjective(canonical, weights, device=device, landmarks=landmarks, prior_frames=prior_frames)
    n_landmarks = int(np.asarray(canonical["marker_face"]).shape[0])
    n_joints = int(np.asarray(canonical["skin_weights"]).shape[1])
    lengths = [int(n) for n in data_source.chunk_lengths()]
    frames_total = sum(lengths)
    if frames_total < 2:
        raise InputError(f"{data_source.name}: {frames_total} frame(s); training needs at least 2")
    model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    hyper = {"batch_size": int(batch_size), "lr": float(lr), "clip": float(clip), "seed": int(seed),
             "buffer_frames": int(buffer_frames), "frames": frames_total, "chunks": lengths,
             "schedule": schedule.to_dict(), "prior_frames": prior_frames, "recombine": float(recombine)}
    recombination = _recombination(canonical, model.n_vertices) if recombine > 0 else None
    per_epoch = _steps_per_epoch(lengths, batch_size, buffer_frames)
    epochs_per_round = 1 if schedule.kind == "epochs" else max(1, math.ceil(schedule.round_steps / per_epoch))
    history: list[dict] = []
    start_epoch, step = 0, 0
    plateau = {"best": math.inf, "bad": 0, "reductions": 0}
    root = Path(checkpoint_dir) if checkpoint_dir is not None else None
    if root is not None and resume and (last := latest_checkpoint(root)) is not None:
        state = read_training_state(last)
        made = {**(state.get("hyper") or {}), **_model_settings(state.get("config") or {})}
        wanted = {**hyper, **_model_settings(config.to_dict())}
        changed = sorted(k for k in wanted if made.get(k) != wanted[k] and not
                         (k == "schedule" and _only_length_differs(made.get(k), wanted[k])))
        if changed:
            raise InputError(f"{last}: checkpoint was made with other settings ({', '.join(changed)} differ); "
                             "rerun with the same data and options, or start without --resume")
        load_training_checkpoint(last, model, optimizer)
        start_epoch, history = int(state["epoch"]), list(state["history"])
        step = int(state.get("step", start_epoch * per_epoch))
        plateau = dict(state.get("plateau") or plateau)
        if history and history[-1].get("stop") == "plateau":
            return _finished(history, schedule)
        if history:  # a run that ended by its length goes on: its last round is no longer the last
            history[-1].pop("stop", None)
            history[-1].pop("converged", None)
    if root is not None:
        root.mkdir(parents=True, exist_ok=True)
    params = [p for p in model.parameters() if p.requires_grad]
    max_epochs = schedule.epochs if schedule.kind == "epochs" else math.ceil(schedule.max_steps / per_epoch)
    epoch = start_epoch
    stop = None
    while epoch < max_epochs and stop is None:
        began = time.perf_counter()
        model.train()
        means = _Means()
        round_last = min(max_epochs, epoch + epochs_per_round)
        while epoch < round_last and stop is None:
            if schedule.kind == "plateau" and step >= schedule.max_steps:  # whole epochs: resuming stays exact
                stop = "max_steps"
                break
            rng = np.random.default_rng([int(seed), epoch])
            recombine_rng = np.random.default_rng([int(seed), epoch, 1])
            torch.manual_seed(_epoch_seed(seed, epoch))
            frames_done = 0
            for chunks, batches in epoch_batches(lengths, batch_size, buffer_frames, rng):
                parts = []
                for index in chunks:
                    chunk = data_source.read_chunk(index)
                    _check_chunk(chunk, data_source.name, index, config.n_features, n_landmarks, n_joints)
                    parts.append(chunk)
                buffer = ResidualChunk.concatenate(parts)
                for frames in batches:
                    rate = _learning_rate(schedule, lr, step, plateau["reductions"])
                    for group in optimizer.param_groups:
                        group["lr"] = rate
                    part = buffer.take(frames)
                    if recombination is not None:
                        part = ResidualChunk(*recombine_frames(part.features, part.delta, part.mask, part.transforms,
                                                               *recombination, recombine_rng, recombine))
                    batch = _Batch(part, device)
                    d_musc, d_res = model(batch.features)
                    total, terms = objective(d_musc, d_res, batch.delta, batch.mask, batch.transforms)
                    optimizer.zero_grad(set_to_none=True)
                    total.backward()
                    gradient_norm = torch.nn.utils.get_total_norm([p.grad for p in params if p.grad is not None])
                    bad = _non_finite(total, terms, gradient_norm)
                    if bad is not None:
                        raise TrainingError(f"step {step + 1} (epoch {epoch + 1}): {bad} is not finite; training "
                                            "stopped, the last round's checkpoint is kept. Check the residuals "
                                            "(soma info --verify) or lower --lr")
                    if clip > 0:
                        torch.nn.utils.clip_grads_with_norm_(params, clip, gradient_norm)
                    optimizer.step()
                    step += 1
                    values = {k: float(v.detach()) for k, v in terms.items()}
                    means.add({"total": float(total.detach()), **values}, len(frames))
                    frames_done += len(frames)
                    if progress_callback is not None:
                        progress_callback(TrainingEvent("batch", epoch, max_epochs, frames_done, frames_total,
                                                        float(total.detach()), values, step=step))
            epoch += 1
        if not means.sums:
            break
        train_means = means.result()
        validation = evaluate(model, objective, validation_source, batch_size, device) \
            if validation_source is not None else None
        monitored = (validation or train_means).get("total", math.nan)
        if not math.isfinite(monitored):
            raise TrainingError(f"step {step}: the monitored loss is not finite; the last round's checkpoint is kept")
        improved = monitored < plateau["best"] * (1.0 - schedule.tolerance)
        if improved or not math.isfinite(plateau["best"]):
            plateau["best"], plateau["bad"] = min(monitored, plateau["best"]), 0
        else:
            plateau["bad"] += 1
        if schedule.kind == "plateau" and stop is None and plateau["bad"] >= schedule.patience \
                and step >= schedule.warmup_steps:
            if plateau["reductions"] >= schedule.reductions:
                stop = "plateau"
            else:
                plateau["reductions"] += 1
                plateau["bad"] = 0
        seconds = time.perf_counter() - began
        entry = {"epoch": epoch, "step": step,
                 "lr": _learning_rate(schedule, lr, max(step - 1, 0), plateau["reductions"]),
                 "train": train_means, "validation": validation, "monitored": monitored, "seconds": seconds}
        history.append(entry)
        if schedule.kind == "epochs" and epoch >= max_epochs:
            stop = "epochs"
        if root is not None:
            state = {"epoch": epoch, "step": step, "history": history, "hyper": hyper, "config": config.to_dict(),
                     "plateau": plateau}
            if stop is not None:
                _finished(history, schedule, stop)
            _save_checkpoint(root, len(history), model, optimizer, state, keep_last)
        if progress_callback is not None:
            progress_callback(TrainingEvent("epoch", max(epoch - 1, 0), max_epochs, frames_total, frames_total,
                                            train_means.get("total", float("nan")),
                                            {k: v for k, v in train_means.items() if k != "total"},
                                            validation, seconds, step=step))
    model.eval()
    return _finished(history, schedule, stop or ("epochs" if schedule.kind == "epochs" else "max_steps"))


def _recombination(canonical: dict, n_vertices: int) -> tuple:
    """What augment.recombine needs of a template: (parents (J,), limbs, landmark membership (L, limbs))."""
    from soma_cli.model.augment import landmark_limbs, limbs
    from soma_cli.model.linear_fit import landmark_skin_weights, local_joints

    parents = np.asarray(canonical["joint_parents"], np.int64)
    limb_list = limbs(parents)
    _, weights = landmark_skin_weights(canonical, n_vertices)
    return parents, limb_list, landmark_limbs(local_joints(weights, parents), limb_list)


def _only_length_differs(made, wanted) -> bool:
    """Two schedules that differ only in how long they run (a resumed run may be given more)."""
    if not isinstance(made, dict) or not isinstance(wanted, dict):
        return False
    return {k: v for k, v in made.items() if k not in ("epochs", "max_steps")} == \
        {k: v for k, v in wanted.items() if k not in ("epochs", "max_steps")}


def _finished(history: list[dict], schedule: Schedule, stop: str | None = None) -> list[dict]:
    """Mark the last round of `history` with why training stopped and whether it converged."""
    if not history:
        return history
    last = history[-1]
    if stop is not None:
        last["stop"] = stop
    stop = last.get("stop")
    if stop == "plateau":
        last["converged"] = True
    else:
        last["converged"] = plateau_reached([h["monitored"] for h in history if "monitored" in h],
                                            schedule.patience, schedule.tolerance)
    return history
