"""The eval stage: trained models + residuals stores -> the paper's evaluation (section 5, supplementary
"Metrics" and "Baselines") as a report.

The scoring is `soma_cli.evaluation` (the metrics, one chunk's sums, the rows); this module finds and checks
the inputs (models, their canonical template, residuals stores, a synthetic subject's truth), streams every
store in time chunks through the models and the LBS baseline, adds the sums up per shot and overall, and
writes the report files (JSON, CSV, PNG figures); it returns the report as the manifest.

Parallel work: the time chunks of all shots, in order, are grouped into tasks (a long shot's chunks, or the
chunks of several short shots) that run on local worker processes or Dask workers (`score_chunks`). There is
no store to write, so each task returns its chunks' sums to the parent (histograms as their non-empty bins),
and the parent adds them up chunk by chunk in the order one process would: the float sums come out the same
bit for bit, so the report does not depend on the number of workers. A worker process loads the models, the
template and the stores once and keeps them for its later tasks; in a one-process run that is this process,
which reuses what it has loaded already.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

from soma_cli.errors import InputError
from soma_cli.evaluation.scoring import (ALL_SHOTS, LBS, MUSCLE_BINS, REGION_FIELDS, Scores, Template,
                                         held_out_mask, muscle_row, pack_scores, region_row, score_chunk,
                                         shot_row, tracking_row, unpack_scores)
from soma_cli.pipeline.infer import recorded_canonical
from soma_cli.runtime import log
from soma_cli.runtime.devices import DEFAULT_DEVICE
from soma_cli.runtime.devices import torch_device as torch_device_of

DEFAULT_CHUNK_FRAMES = 64
DEFAULT_THREADS = 1
TASK_VERTEX_FRAMES = 1 << 17
"""Default work of one parallel task: vertex-frames (frames x vertices) per method scored, in whole chunks:
seconds of scoring, well above a worker's start-up per task (benchmarks/results/history-from-docstrings.md);
a default chunk of 64 frames alone is more for a template of 2,000 vertices or more."""
HISTOGRAM_PNG = "errors_histogram.png"
MUSCLES_PNG = "errors_by_muscle.png"


def evaluate(model: Path, residuals: List[Path], *, compare: Optional[List[Path]] = None, bind: Path | None = None,
             truth: Path | None = None, no_truth: bool = False, by_muscle: bool = False, csv_path: Path | None = None,
             out: Path | None = None, plots: Path | None = None, chunk_frames: int = DEFAULT_CHUNK_FRAMES,
             threads: int = DEFAULT_THREADS, device: str = DEFAULT_DEVICE, task_frames: int | None = None,
             workers: int | None = None, scheduler: str | None = None, allow_training_shots: bool = False,
             force: bool = False) -> dict:
    """Score the model folder `model` (and the `compare` models, and the LBS baseline) on `residuals` (residuals
    stores of held-out shots) -> the report as the manifest (kind "evaluation"; path `out`, or "-"): models,
    shots (with coverage and truth), rows (per shot and "all"; held-out-marker rows), truth_regions and
    by_muscle when there are any, keyed as soma-formats(5) "Evaluation report". Writes the report to `out`
    (JSON), `csv_path` and figures into `plots` when given. truth: a truth store (default: looked for beside
    the inputs, unless no_truth). The other options are soma eval's (`soma eval --help`). InputError before
    any work when an input is wrong."""
    from soma_cli.formats.evaluation_report import write_csv, write_report
    from soma_cli.formats.residual_source import StoreResiduals, canonical_arrays
    from soma_cli.formats.store import open_store
    from soma_cli.model.checkpoint import check_canonical, load_config

    # 1. Inputs and outputs: every check before any work.
    model_path, residual_paths = Path(model), [Path(p) for p in residuals]
    csv_path, out, plots = (None if p is None else Path(p) for p in (csv_path, out, plots))
    outputs = [p for p in (csv_path, out) if p is not None]
    plot_files = [plots / HISTOGRAM_PNG, plots / MUSCLES_PNG] if plots is not None else []
    for path in outputs + plot_files:
        if path.exists() and not force:
            raise InputError(f"{path}: output exists; pass --force to replace it, or choose another name")
        if not path.parent.exists() and path not in plot_files:
            raise InputError(f"{path.parent}: output folder does not exist")
    if plots is not None:
        if plots.exists() and not plots.is_dir():
            raise InputError(f"{plots}: exists and is not a folder; choose another --plots DIR")
        if not plots.parent.exists():
            raise InputError(f"{plots.parent}: output folder does not exist")
    if truth is not None and no_truth:
        raise InputError("--truth and --no-truth contradict each other; give one")

    model_paths = [model_path, *(Path(p) for p in compare or [])]
    configs = [load_config(p) for p in model_paths]
    labels = _model_labels(model_paths)
    canonical_path = bind or recorded_canonical(configs[0], model_paths[0])
    canonical_store = open_store(canonical_path, "canonical")
    canonical = canonical_arrays(canonical_store)
    joint_names = list(canonical_store.attrs.get("joint_names") or [])
    for path, config in zip(model_paths, configs):
        check_canonical(config, canonical, f"{canonical_path} (for model {path})")
        if list(config.joint_names) != joint_names:
            raise InputError(f"{path}: the model's joints {config.joint_names} are not the joints of {canonical_path}")
    sources = [StoreResiduals(p, canonical_store, chunk_frames) for p in residual_paths]
    shot_names = _shot_labels(sources)
    if not allow_training_shots:
        _refuse_training_shots(sources, model_paths, configs)
    coverage_of = {name: _coverage(source, canonical) for name, source in zip(shot_names, sources)}
    explicit_truth = open_store(truth, "truth") if truth is not None else None
    links = [None if no_truth else _truth_link(source, canonical, canonical_store, explicit_truth, truth)
             for source in sources]

    # 2. The tasks: consecutive chunks (of one shot or several) of about task_frames frames.
    from soma_cli.evaluation.metrics import ErrorStats
    from soma_cli.runtime.parallel import absolute, default_workers, run_tasks, runs_here, scheduler_address

    methods = [LBS, *labels]
    template = Template(canonical, list(canonical_store.attrs.get("muscle_names") or []), _suit_covered(links))
    want_groups = by_muscle or plots is not None
    if task_frames is None:
        task_frames = max(1, TASK_VERTEX_FRAMES // max(1, template.layers["skin"].shape[0] * len(methods)))
    chunks = [(s, index) for s, source in enumerate(sources) for index in range(len(source.chunk_lengths()))]
    groups, frames_in_group = [[]], 0
    for s, index in chunks:
        if frames_in_group >= task_frames:
            groups.append([])
            frames_in_group = 0
        groups[-1].append((s, index))
        frames_in_group += sources[s].chunk_lengths()[index]
    setup = EvalSetup(
        run=uuid.uuid4().hex, canonical=absolute(canonical_path), models=tuple(absolute(p) for p in model_paths),
        residuals=tuple(absolute(s.path) for s in sources), chunk_frames=chunk_frames, device=device,
        threads=threads, want_groups=want_groups,
        truth=tuple(None if link is None else (absolute(link.path), link.shot, link.first, link.muscle_rows)
                    for link in links))
    tasks = [EvalTask(setup, tuple(group)) for group in groups if group]
    address = scheduler_address(scheduler)

    # 3. Score every chunk (here, or in worker processes, each loading the models once).
    import torch

    torch.set_num_threads(threads)
    if address is None:
        on_gpu = torch_device_of(device).type != "cpu"
        if workers is None:
            workers = 1 if on_gpu else default_workers(len(tasks))
        if runs_here(len(tasks), workers, address):
            from soma_cli.model.checkpoint import load_model

            torch_device = torch_device_of(device)
            models = [load_model(p, device=torch_device)[0] for p in model_paths]
            _contexts[setup.key()] = _EvalContext(template, sources, links, models, torch_device,
                                                  [held_out_mask(c, template) for c in configs])
    per_shot = [{m: Scores() for m in methods} for _ in sources]
    by_group = {m: [ErrorStats(*MUSCLE_BINS) for _ in range(template.n_groups if want_groups else 0)]
                for m in methods}
    finished, next_chunk = {}, 0          # chunk results are added in chunk order (the float sums' order)
    try:
        with log.progress("evaluating", total=sum(sum(s.chunk_lengths()) for s in sources), unit="frames") as advance:
            for index, results in run_tasks(score_chunks, tasks, workers=workers, scheduler=address):
                for chunk, result in zip(tasks[index].chunks, results):
                    finished[chunk] = result
                while next_chunk < len(chunks) and chunks[next_chunk] in finished:
                    s, chunk_index = chunks[next_chunk]
                    scores, groups_of_chunk = unpack_scores(finished.pop(chunks[next_chunk]), methods)
                    for m in methods:
                        per_shot[s][m].merge(scores[m])
                        for total, part in zip(by_group[m], groups_of_chunk[m]):
                            total.merge(part)
                    advance(sources[s].chunk_lengths()[chunk_index])
                    next_chunk += 1
    finally:
        _contexts.pop(setup.key(), None)
    overall = {m: Scores() for m in methods}
    for scores in per_shot:
        for m in methods:
            overall[m].merge(scores[m])

    # 4. The report.
    info = {LBS: ("", "")}
    info.update({label: (c.architecture, c.ablation) for label, c in zip(labels, configs)})
    rows = []
    held_labels = [label for label, c in zip(labels, configs) if (c.training or {}).get("holdout_landmarks")]
    for name, scores in [*zip(shot_names, per_shot), (ALL_SHOTS, overall)]:
        for m in methods:
            rows.append(shot_row(name, m, info[m], scores[m]))
        for label in held_labels:  # the markers a model never saw, scored apart (LBS on the same ones)
            subset = f"held-out of {label}"
            rows.append(tracking_row(name, LBS, info[LBS], scores[label].frames, scores[label].held_lbs, subset))
            rows.append(tracking_row(name, label, info[label], scores[label].frames, scores[label].held, subset))
    region_rows = [region_row(m, info[m], key, region, overall[m].regions[(key, region)],
                               overall[LBS].regions[(key, region)], int(template.regions[region].sum()))
                   for key in REGION_FIELDS for region in template.regions for m in methods
                   if (key, region) in overall[m].regions]
    muscle_rows = []
    if by_muscle:
        for g, muscle in enumerate(template.group_names):
            if by_group[LBS][g].count == 0:
                continue
            for m in methods:
                muscle_rows.append(muscle_row(muscle, m, info[m], overall[m].frames, by_group[m][g]))
    report = {
        "models": [{"name": label, "path": str(p), "architecture": c.architecture, "ablation": c.ablation}
                   for label, p, c in zip(labels, model_paths, configs)],
        "canonical": str(canonical_path),
        "shots": [{"name": name, "path": str(s.path), "frames": int(sum(s.chunk_lengths())),
                   "truth": str(link.path) if link else None, "truth_shot": link.shot if link else None,
                   **coverage_of[name]}
                  for name, s, link in zip(shot_names, sources, links)],
        "rows": rows,
    }
    if region_rows:
        report["truth_regions"] = region_rows
    if by_muscle:
        report["by_muscle"] = muscle_rows
    if csv_path is not None:
        write_csv(csv_path, rows + muscle_rows)
        report["csv"] = str(csv_path)
    if plots is not None:
        report["plots"] = _write_plots(plots, methods, overall, by_group, template)
    if out is not None:
        write_report(out, {"kind": "evaluation", "path": str(out), **report})
    return dict(kind="evaluation", path=str(out) if out is not None else "-", **report)


def _model_labels(paths: list[Path]) -> list[str]:
    """Folder names, made unique by the parent folder (then the whole path) where two share one; LBS is taken."""
    def names(level):
        out = []
        for p in paths:
            parts = Path(p).resolve().parts
            out.append("/".join(parts[-level:]) if level else str(Path(p).resolve()))
        return out

    for level in (1, 2, 3, 0):
        labels = names(level)
        if len(set(labels)) == len(labels) and LBS not in labels:
            return labels
    raise InputError(f"--compare: the model {paths[-1]} is given twice")


def _shot_labels(sources) -> list[str]:
    """Each store's shot attribute; where two share one, the store's file name, then its path."""
    shots = [str(s.store.attrs.get("shot") or s.path.name.split(".")[0]) for s in sources]
    out = []
    for s, shot in zip(sources, shots):
        if shots.count(shot) == 1 and shot != ALL_SHOTS:
            out.append(shot)
        else:
            stem = s.path.name
            stem = stem[:-len(".residuals.zarr")] if stem.endswith(".residuals.zarr") else stem
            same = [t.path.name for t in sources if t.path.name == s.path.name]
            out.append(f"{shot} ({stem})" if len(same) == 1 else f"{shot} ({s.path})")
    if len(set(out)) != len(out):
        raise InputError(f"{sources[0].path}: a residuals store is given twice; give each shot once")
    return out


@dataclass
class _TruthLink:
    """Where a residuals store's frames are in a truth store: frame i of the store is truth frame first + i."""

    path: Path
    store: object
    shot: str
    first: int
    muscle_rows: object = None   # (Nm,) rows of the truth's d_muscles for the template's muscle vertices


def _resolved(path: str | Path) -> Path:
    path = Path(path)
    return (path if path.is_absolute() else Path.cwd() / path).resolve()


def _subject_of(source) -> Path | None:
    """The subject folder holding the residuals store or one of its recorded inputs (module docstring)."""
    candidates = [source.path, *[Path(p) for p in source.store.attrs.get("inputs") or [] if isinstance(p, str)]]
    for candidate in candidates:
        path = _resolved(candidate)
        for folder in (path, *path.parents):
            if (folder / "subject.json").is_file():
                return folder
    return None


def _truth_link(source, canonical, canonical_store, explicit, explicit_path) -> _TruthLink | None:
    """The truth of one residuals store: with --truth, every mismatch is an InputError; found by itself, a
    store that does not fit is skipped with a warning."""
    from soma_cli.formats.store import open_store
    from soma_cli.formats.subject import load_subject

    subject = None
    if explicit is not None:
        truth_path, truth_store = Path(explicit_path), explicit
        folder = _resolved(truth_path).parent.parent
        if (folder / "subject.json").is_file():
            subject = _load_quietly(load_subject, folder)
    else:
        folder = _subject_of(source)
        if folder is None:
            return None
        subject = _load_quietly(load_subject, folder)
        relative = (subject.meta.get("truth") if subject is not None else None) or "truth/truth.zarr"
        truth_path = folder / relative
        if not truth_path.exists():
            return None
        truth_store = _load_quietly(open_store, truth_path, "truth")
        if truth_store is None:
            return None
        log.info(f"{source.path}: scoring the geometry against the truth {truth_path}")

    def refuse(problem: str):
        message = f"{truth_path}: cannot score {source.path} against it: {problem}"
        if explicit is not None:
            raise InputError(message + "; give the truth store of this subject, or --no-truth")
        log.warn(message + "; no truth rows for it")
        return None

    attrs = source.store.attrs
    names = list(truth_store.attrs.get("shots") or [])
    motion = attrs.get("motion")
    inputs = [p for p in attrs.get("inputs") or [] if isinstance(p, str)]
    if not isinstance(motion, str) and len(inputs) >= 3:
        motion = inputs[2]
    candidates = []
    if subject is not None and isinstance(motion, str):
        target = _resolved(motion)
        candidates += [s.name for s in subject.shots if Path(s.motion).resolve() == target]
    candidates.append(attrs.get("shot"))
    if isinstance(motion, str):
        candidates.append(Path(motion).parent.name)
    shot = next((c for c in candidates if isinstance(c, str) and c in names), None)
    if shot is None:
        return refuse(f"none of its shots {names} is the store's shot ({attrs.get('shot')!r}, motion {motion})")
    s = names.index(shot)
    offsets = truth_store.read("shot_offsets").astype(int)
    track_frames = attrs.get("track_frames") or [0, int(source.store["delta"].shape[0])]
    n_frames = int(source.store["delta"].shape[0])
    first = int(offsets[s]) + int(track_frames[0])
    if int(track_frames[0]) < 0 or first + n_frames > int(offsets[s + 1]):
        return refuse(f"shot {shot!r} has {int(offsets[s + 1] - offsets[s])} frames, the store's frames are "
                      f"its frames {track_frames[0]}..{int(track_frames[0]) + n_frames - 1}")
    fps, truth_fps = attrs.get("fps"), truth_store.attrs.get("fps")
    if isinstance(fps, (int, float)) and isinstance(truth_fps, (int, float)) and \
            abs(float(fps) - float(truth_fps)) > 1e-6 * float(truth_fps):
        return refuse(f"the store is at {fps} Hz, the truth at {truth_fps} Hz")
    n_vertices = int(canonical["skin"].shape[0])
    if tuple(truth_store["d_musc"].shape[1:]) != (n_vertices, 3):
        return refuse(f"its layers have {truth_store['d_musc'].shape[1]} vertices, the template "
                      f"{canonical_store.path} {n_vertices}")
    return _TruthLink(truth_path, truth_store, shot, first, _muscle_rows(truth_store, canonical, canonical_store))


def _load_quietly(loader, *args):
    try:
        return loader(*args)
    except InputError as err:
        log.warn(f"{err}; looking no further for a truth store there")
        return None


def _suit_covered(links):
    """The skin the suit covers, (N,) bool, from the first linked truth store that records it (a synthetic
    subject's `suit_covered`; its vertex count was checked with the link), else None."""
    for link in links:
        if link is not None and "suit_covered" in link.store:
            covered = link.store.read("suit_covered")
            n_vertices = link.store["d_musc"].shape[1]
            if covered.shape != (n_vertices,):
                raise InputError(f"{link.path}: suit_covered has shape {covered.shape}, its layers {n_vertices} "
                                 "vertices: the truth store is damaged; make the subject again with soma synth")
            return covered.astype(bool)
    return None


def _muscle_rows(truth_store, canonical, canonical_store):
    """Rows of the truth's d_muscles for the template's individual-muscle vertices, matched by muscle name,
    or None (with a warning) when they cannot be matched."""
    import numpy as np

    if "d_muscles" not in truth_store or "muscle_vertices" not in canonical or \
            "muscle_vertex_offsets" not in canonical or canonical["muscle_vertices"].shape[0] == 0:
        return None
    names = list(canonical_store.attrs.get("muscle_names") or [])
    truth_names = list(truth_store.attrs.get("muscle_names") or [])
    offsets = np.asarray(canonical["muscle_vertex_offsets"], np.int64)
    truth_offsets = truth_store.attrs.get("muscle_vertex_offsets")
    if truth_offsets is None and truth_names == names:
        truth_offsets = offsets.tolist()
    if truth_offsets is None or len(truth_offsets) != len(truth_names) + 1 or len(names) != len(offsets) - 1:
        log.warn(f"{truth_store.path}: its individual muscles cannot be matched to the template's; no muscle truth")
        return None
    rows = []
    for k, name in enumerate(names):
        size = int(offsets[k + 1] - offsets[k])
        if name not in truth_names:
            log.warn(f"{truth_store.path}: has no muscle {name!r}; no muscle truth")
            return None
        t = truth_names.index(name)
        if int(truth_offsets[t + 1] - truth_offsets[t]) != size:
            log.warn(f"{truth_store.path}: muscle {name!r} has {truth_offsets[t + 1] - truth_offsets[t]} vertices, "
                     f"the template's {size}; no muscle truth")
            return None
        rows.append(np.arange(truth_offsets[t], truth_offsets[t + 1]))
    return np.concatenate(rows) if rows else None


@dataclass(frozen=True)
class EvalSetup:
    """What a worker needs to score chunks: absolute paths of the canonical store, the models (--model first,
    then --compare) and the residuals stores (in shot order); per shot its truth (truth store path, truth shot
    name, first truth frame, muscle rows or None) or None; the chunking and torch settings. run: unique to
    one soma eval run, the key of what a worker loads (a long-lived Dask worker must not score a later run
    with models of the same path loaded earlier)."""

    run: str
    canonical: str
    models: tuple
    residuals: tuple
    chunk_frames: int
    device: str
    threads: int
    want_groups: bool
    truth: tuple

    def key(self) -> str:
        return self.run


@dataclass(frozen=True)
class EvalTask:
    """Chunks (shot index, chunk index) to score, in order."""

    setup: EvalSetup
    chunks: tuple


@dataclass
class _EvalContext:
    """A process's loaded inputs for one EvalSetup: template, StoreResiduals and truth links per shot, models."""

    template: object
    sources: list
    links: list
    models: list
    device: object
    holdouts: list = field(default_factory=list)


_contexts: dict = {}


def _context(setup: EvalSetup) -> _EvalContext:
    """The inputs of `setup`, loaded on the first task of this process and kept for the next ones."""
    key = setup.key()
    if key not in _contexts:
        from soma_cli.formats.residual_source import StoreResiduals, canonical_arrays
        from soma_cli.formats.store import open_store
        from soma_cli.model.checkpoint import load_model

        canonical_store = open_store(setup.canonical, "canonical")
        sources = [StoreResiduals(p, canonical_store, setup.chunk_frames) for p in setup.residuals]
        links = [None if t is None else _TruthLink(Path(t[0]), open_store(t[0], "truth"), t[1], t[2], t[3])
                 for t in setup.truth]
        template = Template(canonical_arrays(canonical_store), list(canonical_store.attrs.get("muscle_names") or []),
                            _suit_covered(links))
        device = torch_device_of(setup.device)
        loaded = [load_model(p, device=device) for p in setup.models]
        _contexts.clear()                 # one setup at a time: a worker that moves on frees the last one
        _contexts[key] = _EvalContext(template, sources, links, [m for m, _ in loaded], device,
                                      [held_out_mask(c, template) for _, c in loaded])
    return _contexts[key]


def score_chunks(task: EvalTask) -> list:
    """Worker: score the task's chunks -> for each chunk, the packed (`pack_scores`) sums of every method and,
    with want_groups, its per-muscle tracking errors."""
    import torch

    from soma_cli.evaluation.metrics import ErrorStats

    torch.set_num_threads(task.setup.threads)
    context = _context(task.setup)
    methods = [LBS, *[f"model {k}" for k in range(len(context.models))]]
    n_groups = context.template.n_groups if task.setup.want_groups else 0
    results = []
    for s, index in task.chunks:
        scores = {m: Scores() for m in methods}
        by_group = {m: [ErrorStats(*MUSCLE_BINS) for _ in range(n_groups)] for m in methods}
        score_chunk(context.sources[s], index, context.links[s], context.template, context.models, methods,
                     scores, by_group, context.device, context.holdouts)
        results.append(pack_scores([scores[m] for m in methods], [by_group[m] for m in methods]))
    return results


def _refuse_training_shots(sources, model_paths, configs) -> None:
    """InputError when a residuals store is one a model was trained on (its resolved path, as soma train
    records it)."""
    for path, config in zip(model_paths, configs):
        trained = {str(Path(p).resolve()) for p in (config.training or {}).get("residuals") or [] if isinstance(p, str)}
        for source in sources:
            if str(source.path.resolve()) in trained:
                raise InputError(f"{source.path}: model {path} was trained on this shot; scores on it measure the "
                                 "fit, not the model. Evaluate on held-out shots, or pass --allow-training-shots")


def _coverage(source, canonical) -> dict:
    """The paper's coverage of one residuals store: observed bound landmark-frames over all of them."""
    from soma_cli.evaluation.metrics import coverage

    observed = possible = 0
    for index in range(len(source.chunk_lengths())):
        frames = slice(source.starts[index], source.stops[index])
        seen, total = coverage(source.store["mask"][frames], canonical["marker_face"])
        observed, possible = observed + seen, possible + total
    return {"observed_landmark_frames": observed, "bound_landmark_frames": possible,
            "coverage_pct": round(100.0 * observed / possible, 2) if possible else None}


def _write_plots(folder: Path, methods, overall: dict, by_group: dict, template) -> list[str]:
    import numpy as np

    from soma_cli.evaluation.metrics import DRE_THRESHOLDS_MM
    from soma_cli.evaluation.plots import error_distribution_figure, per_muscle_figure

    folder.mkdir(exist_ok=True)
    written = []
    figure = error_distribution_figure({m: overall[m].tracking for m in methods}, DRE_THRESHOLDS_MM)
    figure.savefig(folder / HISTOGRAM_PNG)
    written.append(str(folder / HISTOGRAM_PNG))
    shown = [g for g in range(template.n_groups) if by_group[LBS][g].count]
    means = {m: np.array([by_group[m][g].mean for g in shown]) for m in methods}
    figure = per_muscle_figure([template.group_names[g] for g in shown], means)
    figure.savefig(folder / MUSCLES_PNG)
    written.append(str(folder / MUSCLES_PNG))
    return written
