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

import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol, Sequence

import numpy as np
import torch

from soma_cli.errors import InputError
from soma_cli.model.checkpoint import (ModelConfig, canonical_digest, load_training_checkpoint,
                                      read_training_state, save_training_checkpoint)
from soma_cli.model.losses import LossWeights, SomaObjective

EPOCHS = 20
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


def train(model, data_source: ResidualSource, canonical: dict, config: ModelConfig, *, epochs: int = EPOCHS,
          batch_size: int = BATCH_SIZE, lr: float = LEARNING_RATE, clip: float = GRAD_CLIP, seed: int = 0,
          device="cpu", checkpoint_dir=None, resume: bool = False,
          progress_callback: Callable[[TrainingEvent], None] | None = None,
          validation_source: ResidualSource | None = None, buffer_frames: int = BUFFER_FRAMES,
          keep_last: int = 1) -> list[dict]:
    """Train `model` (a SomaModel, in place) on `data_source` with E_total of `config.loss_weights`.

    canonical: canonical-store arrays (see SomaObjective). checkpoint_dir: where a checkpoint folder
    epoch-NNNN is written after every epoch (the newest `keep_last` kept); with resume=True training
    continues after the newest one there (or starts afresh when there is none), and its hyper-parameters
    must match. Returns the history: one dict per completed epoch with "epoch" (1-based), "train" (energy
    means), "validation" (evaluate() on validation_source, or None), "seconds".
    """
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
    weights = LossWeights.from_dict(config.loss_weights)
    objective = SomaObjective(canonical, weights, device=device)
    n_landmarks = int(np.asarray(canonical["marker_face"]).shape[0])
    n_joints = int(np.asarray(canonical["skin_weights"]).shape[1])
    lengths = [int(n) for n in data_source.chunk_lengths()]
    frames_total = sum(lengths)
    if frames_total < 2:
        raise InputError(f"{data_source.name}: {frames_total} frame(s); training needs at least 2")
    model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    hyper = {"batch_size": int(batch_size), "lr": float(lr), "clip": float(clip), "seed": int(seed),
             "buffer_frames": int(buffer_frames), "frames": frames_total, "chunks": lengths}
    history: list[dict] = []
    start_epoch = 0
    root = Path(checkpoint_dir) if checkpoint_dir is not None else None
    if root is not None and resume and (last := latest_checkpoint(root)) is not None:
        state = read_training_state(last)
        made = {**(state.get("hyper") or {}), **_model_settings(state.get("config") or {})}
        wanted = {**hyper, **_model_settings(config.to_dict())}
        changed = sorted(k for k in wanted if made.get(k) != wanted[k])
        if changed:
            raise InputError(f"{last}: checkpoint was made with other settings ({', '.join(changed)} differ); "
                             "rerun with the same data and options, or start without --resume")
        load_training_checkpoint(last, model, optimizer)
        start_epoch, history = int(state["epoch"]), list(state["history"])
    if root is not None:
        root.mkdir(parents=True, exist_ok=True)
    params = [p for p in model.parameters() if p.requires_grad]
    for epoch in range(start_epoch, epochs):
        began = time.perf_counter()
        model.train()
        rng = np.random.default_rng([int(seed), epoch])
        torch.manual_seed(_epoch_seed(seed, epoch))
        means = _Means()
        frames_done = 0
        for chunks, batches in epoch_batches(lengths, batch_size, buffer_frames, rng):
            parts = []
            for index in chunks:
                chunk = data_source.read_chunk(index)
                _check_chunk(chunk, data_source.name, index, config.n_features, n_landmarks, n_joints)
                parts.append(chunk)
            buffer = ResidualChunk.concatenate(parts)
            for frames in batches:
                batch = _Batch(buffer.take(frames), device)
                d_musc, d_res = model(batch.features)
                total, terms = objective(d_musc, d_res, batch.delta, batch.mask, batch.transforms)
                optimizer.zero_grad(set_to_none=True)
                total.backward()
                if clip > 0:
                    torch.nn.utils.clip_grad_norm_(params, clip)
                optimizer.step()
                values = {k: float(v.detach()) for k, v in terms.items()}
                means.add({"total": float(total.detach()), **values}, len(frames))
                frames_done += len(frames)
                if progress_callback is not None:
                    progress_callback(TrainingEvent("batch", epoch, epochs, frames_done, frames_total,
                                                    float(total.detach()), values))
        train_means = means.result()
        validation = evaluate(model, objective, validation_source, batch_size, device) \
            if validation_source is not None else None
        seconds = time.perf_counter() - began
        history.append({"epoch": epoch + 1, "train": train_means, "validation": validation, "seconds": seconds})
        if root is not None:
            state = {"epoch": epoch + 1, "history": history, "hyper": hyper, "config": config.to_dict()}
            _save_checkpoint(root, epoch + 1, model, optimizer, state, keep_last)
        if progress_callback is not None:
            progress_callback(TrainingEvent("epoch", epoch, epochs, frames_done, frames_total,
                                            train_means.get("total", float("nan")),
                                            {k: v for k, v in train_means.items() if k != "total"},
                                            validation, seconds))
    model.eval()
    return history
