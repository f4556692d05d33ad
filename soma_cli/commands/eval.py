"""`soma eval`: a trained model + residuals stores -> the paper's evaluation (section 5, supplementary
"Metrics" and "Baselines") as a report.

The metrics are pure functions in `soma_cli.evaluation.metrics`; this module finds and checks the inputs
(models, their canonical template, residuals stores, a synthetic subject's truth), streams every store in
time chunks through the models and the LBS baseline, adds the metrics up per shot and overall, and writes
the report (one JSON manifest line, a table on stderr, optionally CSV, JSON and PNG figures).

Parallel work: the time chunks of all shots, in order, are grouped into tasks (a long shot's chunks, or the
chunks of several short shots) that run on local worker processes or Dask workers (`score_chunks`). There is
no store to write, so each task returns its chunks' sums to the parent (histograms as their non-empty bins),
and the parent adds them up chunk by chunk in the order one process would: the float sums come out the same
bit for bit, so the report does not depend on the number of workers. A worker process loads the models, the
template and the stores once and keeps them for its later tasks; in a one-process run that is this process,
which reuses what it has loaded already.
"""

from __future__ import annotations

import math
import sys
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

import typer

from soma_cli.commands.options import scheduler_option, workers_option
from soma_cli.errors import InputError
from soma_cli.runtime import log

DEFAULT_CHUNK_FRAMES = 64
TASK_VERTEX_FRAMES = 1 << 17
"""Default work of one parallel task: vertex-frames (frames x vertices) per method scored, in whole chunks.
Scoring runs 50,000-80,000 vertex-frames per method per second on one CPU thread (the tiny template, LBS and
one model, measured on a busy 2-core machine), so this is 1.5-2.5 s, well above a worker's start-up per task;
a default chunk of 64 frames alone is more for a template of 2,000 vertices or more."""
LBS = "LBS"
ALL_SHOTS = "all"
ALL_MUSCLES = "all"
ALL_LANDMARKS = "all"
NO_MUSCLE = "(none)"
MUSCLE_BINS = (0.1, 10_000)
"""Per-muscle summaries: 0.1 mm bins up to 1 m (quantiles to 0.05 mm); tracking has 0.01 mm bins up to 1 m."""
TRUTH_BINS = (0.01, 10_000)
"""Truth summaries: 0.01 mm bins up to 100 mm (displacements of tissue are far smaller)."""
DIGITS = 4
PAIRS = ("skin_muscle", "muscle_bone")
TRUTH_FIELDS = ("muscle_layer", "skin", "muscles")
REGION_FIELDS = ("muscle_layer", "skin")
SUIT_REACH_M = 0.10
"""The suit region: vertices within 10 cm (along the surface) of a bound landmark; beyond it, unmarked."""
DISTANCE_BINS_M = (0.0, 0.01, 0.025, 0.05, 0.10, 0.20, float("inf"))
HISTOGRAM_PNG = "errors_histogram.png"
MUSCLES_PNG = "errors_by_muscle.png"


def evaluate(
    residuals: Optional[List[Path]] = typer.Argument(
        None, metavar="RESIDUALS...", show_default=False,
        help="Residuals stores (soma residuals) of the shots to evaluate on. Omitted: read from stdin, one per "
             "line: residuals manifest lines (other kinds are skipped) or plain paths."),
    model: Optional[Path] = typer.Option(
        None, "--model", "-m", metavar="MODEL", show_default=False,
        help="The model folder to evaluate (soma train). Omitted: the last model manifest line on stdin."),
    compare: Optional[List[Path]] = typer.Option(
        None, "--compare", metavar="OTHER_MODEL", show_default=False,
        help="Another model folder of the same template (an ablation, another architecture), evaluated in the "
             "same run as extra rows named by its folder name (repeatable)."),
    bind: Optional[Path] = typer.Option(
        None, "--bind", metavar="CANONICAL.zarr", show_default=False,
        help="The canonical store the models were trained on. Default: the one soma train recorded in --model."),
    truth: Optional[Path] = typer.Option(
        None, "--truth", metavar="TRUTH.zarr", show_default=False,
        help="A synthetic subject's truth store (soma synth) for the geometry errors. Default: found from each "
             "residuals store (see TRUTH in the description)."),
    no_truth: bool = typer.Option(False, "--no-truth", help="Do not look for a truth store."),
    by_muscle: bool = typer.Option(False, "--by-muscle",
                                   help="Also break the tracking errors down by the landmarks' muscles."),
    csv_path: Optional[Path] = typer.Option(
        None, "--csv", metavar="FILE.csv", show_default=False,
        help="Also write the rows (and the --by-muscle rows) as CSV, the numbers of the JSON report."),
    out: Optional[Path] = typer.Option(
        None, "--out", "-o", metavar="REPORT.json", show_default=False,
        help="Also write the report (the manifest line's content, indented) to this file; the manifest's path "
             "is then this file, else \"-\"."),
    plots: Optional[Path] = typer.Option(
        None, "--plots", metavar="DIR", show_default=False,
        help=f"Write figures into DIR (created if needed): {HISTOGRAM_PNG} (distribution of the posed marker "
             f"errors, LBS against each model) and {MUSCLES_PNG} (MPME per muscle)."),
    chunk_frames: int = typer.Option(DEFAULT_CHUNK_FRAMES, "--chunk-frames", metavar="N", min=1,
                                     help="Frames per time chunk (memory: about 30 x N x vertices x 8 bytes)."),
    threads: int = typer.Option(1, "--threads", metavar="N", min=1,
                                help="CPU threads of torch in each worker process (1: fastest measured on a busy "
                                     "2-core machine)."),
    device: str = typer.Option("auto", "--device", metavar="auto|cpu|cuda",
                               help="Where to run the models: auto = cuda when a GPU is available (on a Dask "
                                    "cluster: on each worker)."),
    task_frames: Optional[int] = typer.Option(
        None, "--task-frames", metavar="N", min=1, show_default=False,
        help="Frames per parallel task: consecutive chunks, of one shot or of several short ones, until the task "
             f"has N frames. Default: about {TASK_VERTEX_FRAMES:,} vertex-frames (frames x vertices) per method."),
    workers: Optional[int] = typer.Option(
        None, "--workers", "-j", metavar="N", min=1, show_default=False,
        help="Local worker processes, each scoring one of the tasks at a time. Default: on the CPU, the number "
             "of CPUs this process may use, at most the number of tasks; on a GPU, 1. 1 runs in this process. "
             "Ignored with --scheduler."),
    scheduler: Optional[str] = scheduler_option("tasks", "the models, the canonical, residuals and truth stores"),
    allow_training_shots: bool = typer.Option(
        False, "--allow-training-shots",
        help="Score a model on residuals stores it was trained on (refused by default: such scores measure the "
             "fit, not the model)."),
    force: bool = typer.Option(False, "--force", help="Replace existing --csv, --out and --plots files."),
) -> None:
    """Evaluate a model against the LBS baseline on residuals stores (paper section 5, supplementary
    "Metrics"), per shot and over all shots.

    Every residuals store is read in time chunks; for each chunk the model predicts D_musc and D_res from
    the stored pose features, and the LBS baseline is the template skinned without displacement (paper
    "Baselines": LBS of S_bind and M_bind). Rows: for each shot, then for all shots pooled ("all"), one row
    for LBS and one per model (--model, then each --compare). Pooling adds up observations, so "all" weighs
    each shot by its visible landmarks and frames. Definitions (T frames, L landmarks, N vertices):

    MPME, MedPME, P90 (mm): Mean, median and 90th percentile of the posed marker errors e_kt over every visible
    (landmark k, frame t) observation (mask of the residuals store). Observed marker p*_kt = p_k(theta_t) + B_kt
    delta_kt, predicted p^_kt = p_k(theta_t) + B_kt delta^_kt, with B_kt = sum_j w_kj R_j(theta_t) the
    landmark's blended rotation (its LBS weights w_k), delta_kt the stored canonical residual and delta^_kt =
    sum_i b_ki D_skin(v_i) the predicted skin displacement D_skin = D_musc + D_res at the landmark's barycentric
    coordinates. So e_kt = |B_kt (delta^_kt - delta_kt)| in posed world space, exactly what the residuals
    encode, without re-posing; for LBS (delta^ = 0) e_kt = |p*_kt - p_k(theta_t)|. Choice: the predicted marker
    is the landmark skinned with its own weights (as in training's data term), not the barycentric point of the
    posed predicted mesh. The mean is exact; the median and P90 come from a histogram of 0.01 mm bins (numpy's
    linear quantile rule on bin centres, within 0.005 mm).

    DRE >15, >20, >25 (mm): Dynamic region error: the mean of a method's e_kt over the observations whose LBS
    error in that same frame exceeds tau (strictly), tau = 15, 20, 25 mm. Each (landmark, frame) observation is
    selected on its own; a landmark is not classified once by its average. The selection is the same for every
    method, so the LBS row is LBS's mean over that set; the number of observations selected is reported
    (dreTAU_observations) and DRE is empty when it is 0.

    Int. S->M, Int. M->B (%): Intersection ratio: the percentage of inner-layer vertices outside the outer layer
    (the muscle layer's vertices outside the skin; the bone layer's outside the muscle layer), over all N
    vertices and T frames, in posed space (the layers as rendered). Choice: with one topology for the layers,
    inner vertex v is outside when (inner_v - outer_v) . n_outer(v) > 0, n_outer the outer layer's area-weighted
    vertex normal at the counterpart vertex: the first-order signed distance to the outer layer, exact for
    offsets along the normal; a vertex where the two layers coincide is not outside.

    dVol S->M, dVol M->B (%): Volume change: the mean over frames and over the valid prisms p between two layers
    of 100 |Vol_t(p) - Vol(p0)| / |Vol(p0)|, Vol the supplementary's signed prism volume (2-point
    Gauss-Legendre) and Vol(p0) its rest (bind) value. Choices: per prism, not the total volume of the layer
    (local collapse and bulging do not cancel); valid prisms are those with |Vol(p0)| > 1e-3 x the median, the
    rule of training's E_vol; as in E_vol the skin->muscle prisms (S_bind + D_skin over M_bind + D_musc) are
    measured in canonical space, the muscle->bone prisms (LBS(M_bind + D_musc) over LBS(B_bind)) in posed space.
    So LBS's S->M change is 0 (the paper prints N/A) and its M->B change is the skinning collapse at the joints.
    An inverted prism counts more than 100%.

    Truth (synthetic subjects): With a truth store, also per row: mean and P90 over all vertices and frames of
    the error (mm) of the predicted canonical displacement against the true one, for the muscle layer (D_musc),
    the skin (D_skin) and the individual muscles (D_musc carried by the template's muscle binding, the
    supplementary's transfer equation). The LBS row predicts zero displacement, so its error is the size of the
    true displacement. Canonical space: the truth store's true pose differs from the stored (mocap) pose, and
    comparing canonical fields keeps that pose error out of the geometry error. Individual muscles are matched
    to the truth's by name (the same vertex counts).

    Held-out markers: a model trained with --holdout-markers gets rows of its own (landmarks "held-out of
    NAME"), LBS and that model scored on those markers alone, tracking columns only: how well the model
    interpolates between the markers it saw.

    Coverage: per shot, the paper's coverage, observed bound landmark-frames over bound landmarks x frames.

    By region (truth): the muscle-layer and skin errors, all shots pooled, on the suit region (vertices
    within 10 cm along the skin of a bound landmark), on the unmarked rest, and binned by that distance
    (0-1, 1-2.5, 2.5-5, 5-10, 10-20, > 20 cm), each beside predicting none (LBS): report field
    truth_regions, and a table.

    Training shots: a residuals store a model was trained on (its recorded path) is refused: scores on it
    measure the fit, not the model (--allow-training-shots scores it anyway).

    TRUTH: --truth gives the store for every residuals store. Otherwise a subject folder (subject.json)
    is looked for in the folders holding the residuals store and its recorded inputs (its tracks store,
    canonical store and motion BVH), and its truth store used. A shot of the residuals store is the
    truth's shot whose motion file (subject.json) is the residuals store's motion, else the one named by
    its shot attribute, else by its motion's folder name; residual frame i is truth frame
    shot_offsets[s] + track_frames[0] + i. --by-muscle adds rows per muscle of the canonical store
    (muscle_of; "(none)": landmarks whose ray met no muscle), all shots pooled, tracking columns only.

    Output: one manifest line (kind "evaluation") holding models, shots, the rows (and by_muscle rows),
    keyed as the CSV columns (soma-formats(5), "Evaluation report"); the table on stderr follows the
    paper's Table 1 layout. Everything is deterministic (fixed chunk order, eval-mode networks).

    Parallel work. The chunks of all shots are grouped into tasks (`--task-frames`: a long shot's chunks,
    or several short shots) that run on local processes (`--workers`) or on a Dask cluster
    (`--scheduler`; each worker loads the models once, on `--device` there). Their sums are added up in
    chunk order, so the report is the same whatever the number of workers.
    """
    from soma_cli.formats.evaluation_report import write_csv, write_report
    from soma_cli.formats.manifest import emit
    from soma_cli.formats.residual_source import StoreResiduals, canonical_arrays
    from soma_cli.formats.store import open_store
    from soma_cli.model.checkpoint import check_canonical, load_config

    # 1. Inputs and outputs: every check before any work.
    model_path, residual_paths = _inputs_from_stdin(model, residuals)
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

    model_paths = [model_path, *(compare or [])]
    configs = [load_config(p) for p in model_paths]
    labels = _model_labels(model_paths)
    from soma_cli.commands.infer import _recorded_canonical

    canonical_path = bind or _recorded_canonical(configs[0], model_paths[0])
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
    template = _Template(canonical, list(canonical_store.attrs.get("muscle_names") or []))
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

    from soma_cli.commands.train import _device

    torch.set_num_threads(threads)
    if address is None:
        on_gpu = _device(device).type != "cpu"
        if workers is None:
            workers = 1 if on_gpu else default_workers(len(tasks))
        if runs_here(len(tasks), workers, address):
            from soma_cli.model.checkpoint import load_model

            torch_device = _device(device)
            models = [load_model(p, device=torch_device)[0] for p in model_paths]
            _contexts[setup.key()] = _EvalContext(template, sources, links, models, torch_device,
                                                  [held_out_mask(c, template) for c in configs])
    per_shot = [{m: _Scores() for m in methods} for _ in sources]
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
                    scores, groups_of_chunk = _unpacked(finished.pop(chunks[next_chunk]), methods)
                    for m in methods:
                        per_shot[s][m].merge(scores[m])
                        for total, part in zip(by_group[m], groups_of_chunk[m]):
                            total.merge(part)
                    advance(sources[s].chunk_lengths()[chunk_index])
                    next_chunk += 1
    finally:
        _contexts.pop(setup.key(), None)
    overall = {m: _Scores() for m in methods}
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
            rows.append(_row(name, m, info[m], scores[m]))
        for label in held_labels:  # the markers a model never saw, scored apart (LBS on the same ones)
            subset = f"held-out of {label}"
            rows.append(_tracking_row(name, LBS, info[LBS], scores[label].frames, scores[label].held_lbs, subset))
            rows.append(_tracking_row(name, label, info[label], scores[label].frames, scores[label].held, subset))
    region_rows = [_region_row(m, info[m], key, region, overall[m].regions[(key, region)],
                               overall[LBS].regions[(key, region)], int(template.regions[region].sum()))
                   for key in REGION_FIELDS for region in template.regions for m in methods
                   if (key, region) in overall[m].regions]
    muscle_rows = []
    if by_muscle:
        for g, muscle in enumerate(template.group_names):
            if by_group[LBS][g].count == 0:
                continue
            for m in methods:
                muscle_rows.append(_muscle_row(muscle, m, info[m], overall[m].frames, by_group[m][g]))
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
    if not log.settings.quiet:
        _print_tables(rows, muscle_rows, methods, any(links), region_rows, report["shots"])
    emit("evaluation", str(out) if out is not None else "-", **report)


# ---------------------------------------------------------------------------------------------------------
# inputs


def _inputs_from_stdin(model: Path | None, residuals: list | None) -> tuple[Path, list[Path]]:
    """--model and RESIDUALS, each taken from stdin when omitted: lines that are manifest lines (JSON, kind
    "model" for the model, "residuals" for the stores) or plain paths (residuals stores)."""
    if model is not None and residuals:
        return Path(model), [Path(p) for p in residuals]
    import json

    from soma_cli.formats.manifest import MAX_MANIFEST_BYTES

    if sys.stdin is None or sys.stdin.isatty():
        what = "--model MODEL" if model is None else "RESIDUALS..."
        raise InputError(f"no {what} given: pass it as an argument, or pipe manifest lines (or residuals store "
                         "paths, one per line) into soma eval")
    text = sys.stdin.read(MAX_MANIFEST_BYTES + 1)
    if len(text) > MAX_MANIFEST_BYTES:
        raise InputError("stdin: more than 16 MiB; pass the inputs as arguments instead")
    models, stores = [], []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        if line.startswith("{"):
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                raise InputError(f"stdin line {number}: not a JSON manifest line ({line[:60]!r})") from None
            if not isinstance(record, dict) or not isinstance(record.get("path"), str):
                raise InputError(f"stdin line {number}: a manifest line needs string fields 'kind' and 'path'")
            if record.get("kind") == "model":
                models.append(Path(record["path"]))
            elif record.get("kind") == "residuals":
                stores.append(Path(record["path"]))
        else:
            stores.append(Path(line))
    if model is None and not models:
        raise InputError("no --model given: stdin has no manifest line of kind 'model'; pass --model MODEL")
    if not residuals and not stores:
        raise InputError("no residuals stores given: stdin has no residuals manifest line or path; pass "
                         "RESIDUALS... as arguments")
    return (Path(model) if model is not None else models[-1],
            [Path(p) for p in residuals] if residuals else stores)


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


# ---------------------------------------------------------------------------------------------------------
# scoring


def held_out_mask(config, template) -> "object | None":
    """(L,) bool of the bound landmarks a model was trained without (soma train --holdout-markers), or None."""
    import numpy as np

    held = (config.training or {}).get("holdout_landmarks") or []
    if not held:
        return None
    mask = np.zeros(len(template.marker_face), bool)
    indices = np.asarray([k for k in held if isinstance(k, int) and 0 <= k < len(mask)], np.int64)
    mask[indices] = True
    return mask & template.bound


class _Template:
    """The canonical arrays in the forms the metrics need, prepared once."""

    def __init__(self, canonical: dict, muscle_names: list[str]):
        import numpy as np

        from soma_cli.evaluation import metrics
        from soma_cli.model.inference import has_individual_muscles, muscle_binding

        self.arrays = canonical
        self.layers = {k: np.asarray(canonical[k], np.float64) for k in ("skin", "muscle", "bone")}
        self.faces = np.asarray(canonical["faces"], np.int64)
        self.weights = np.asarray(canonical["skin_weights"], np.float64)
        self.marker_face = np.asarray(canonical["marker_face"], np.int64)
        self.marker_bary = np.asarray(canonical["marker_bary"], np.float64)
        self.marker_weights = np.asarray(canonical["marker_weights"], np.float64)
        self.bound = self.marker_face >= 0
        self.prisms = {"skin_muscle": metrics.valid_rest_prisms(self.layers["skin"], self.layers["muscle"], self.faces),
                       "muscle_bone": metrics.valid_rest_prisms(self.layers["muscle"], self.layers["bone"], self.faces)}
        self.muscle_binding = muscle_binding(canonical)[1:3] if has_individual_muscles(canonical) else None
        muscle_of = np.asarray(canonical["muscle_of"], np.int64)
        n_muscles = max(len(muscle_names), int(muscle_of.max(initial=-1)) + 1)
        self.groups = metrics.muscle_groups(muscle_of, n_muscles)
        self.group_names = [muscle_names[k] if k < len(muscle_names) else f"muscle {k}" for k in range(n_muscles)]
        self.group_names.append(NO_MUSCLE)
        self.n_groups = len(self.groups)
        self.torch_layers = None
        rest_skin_muscle = metrics.volume_change_percent(self.layers["skin"][None], self.layers["muscle"][None],
                                                         *self.prisms["skin_muscle"])
        self.lbs_canonical_volume_change = float(rest_skin_muscle[0])
        self.distance = metrics.distance_to_bound_landmarks(canonical)
        self.regions = region_masks(self.distance)


    def posed_bind_layers(self, transforms) -> dict:
        """LBS of the bind layers (the baseline): transforms (T, J, 4, 4) -> {layer: (T, N, 3) float64}.
        Through torch in float64: the same numbers as numpy's path, ~15x faster on the CPU here."""
        import numpy as np
        import torch

        from soma_cli.body.lbs import linear_blend_skinning

        if self.torch_layers is None:
            self.torch_layers = {k: torch.from_numpy(v) for k, v in self.layers.items()}
            self.torch_weights = torch.from_numpy(self.weights)
        pose = torch.from_numpy(np.ascontiguousarray(transforms, dtype=np.float64))
        return {k: linear_blend_skinning(v, self.torch_weights, pose).numpy() for k, v in self.torch_layers.items()}


def region_masks(distance) -> dict:
    """Vertex regions by distance (m) to the nearest bound landmark: (N,) -> {name: (N,) bool}, in report
    order: the suit region, the unmarked rest, then the DISTANCE_BINS_M bins."""
    import numpy as np

    regions = {f"suit (<= {SUIT_REACH_M * 100:g} cm)": distance <= SUIT_REACH_M,
               f"unmarked (> {SUIT_REACH_M * 100:g} cm)": distance > SUIT_REACH_M}
    for low, high in zip(DISTANCE_BINS_M[:-1], DISTANCE_BINS_M[1:]):
        name = f"{low * 100:g}-{high * 100:g} cm" if np.isfinite(high) else f"> {low * 100:g} cm"
        regions[name] = (distance > low) & (distance <= high) if low > 0 else distance <= high
    return regions


@dataclass
class _Scores:
    """The sums of one method over some frames (of one shot, or pooled). held / held_lbs: the tracking and
    DRE sums of a model and of LBS on that model's held-out landmarks (soma train --holdout-markers);
    regions: truth ErrorStats per (field, region)."""

    frames: int = 0
    tracking: object = None
    dre_sum: object = None
    dre_count: object = None
    outside: object = None
    vertex_frames: int = 0
    volume_sum: object = None
    truth: dict = field(default_factory=dict)
    regions: dict = field(default_factory=dict)
    held: object = None
    held_lbs: object = None

    def __post_init__(self):
        import numpy as np

        from soma_cli.evaluation.metrics import DRE_THRESHOLDS_MM, ErrorStats

        self.tracking = ErrorStats()
        self.dre_sum = np.zeros(len(DRE_THRESHOLDS_MM))
        self.dre_count = np.zeros(len(DRE_THRESHOLDS_MM), np.int64)
        self.outside = np.zeros(len(PAIRS), np.int64)
        self.volume_sum = np.zeros(len(PAIRS))
        self.truth = {k: ErrorStats(*TRUTH_BINS) for k in TRUTH_FIELDS}
        self.regions = {}
        self.held = _Tracking()
        self.held_lbs = _Tracking()

    def merge(self, other: "_Scores") -> None:
        from soma_cli.evaluation.metrics import ErrorStats

        self.frames += other.frames
        self.tracking.merge(other.tracking)
        self.dre_sum += other.dre_sum
        self.dre_count += other.dre_count
        self.outside += other.outside
        self.vertex_frames += other.vertex_frames
        self.volume_sum += other.volume_sum
        for key in TRUTH_FIELDS:
            self.truth[key].merge(other.truth[key])
        for key, stats in other.regions.items():
            self.regions.setdefault(key, ErrorStats(*TRUTH_BINS)).merge(stats)
        self.held.merge(other.held)
        self.held_lbs.merge(other.held_lbs)


@dataclass
class _Tracking:
    """Posed marker errors of some landmarks: their ErrorStats and DRE sums."""

    stats: object = None
    dre_sum: object = None
    dre_count: object = None

    def __post_init__(self):
        import numpy as np

        from soma_cli.evaluation.metrics import DRE_THRESHOLDS_MM, ErrorStats

        self.stats = self.stats if self.stats is not None else ErrorStats()
        self.dre_sum = np.zeros(len(DRE_THRESHOLDS_MM)) if self.dre_sum is None else self.dre_sum
        self.dre_count = np.zeros(len(DRE_THRESHOLDS_MM), np.int64) if self.dre_count is None else self.dre_count

    def add(self, errors, lbs_errors) -> None:
        from soma_cli.evaluation import metrics

        self.stats.add(errors)
        sums, counts = metrics.dynamic_region_sums(errors, lbs_errors, metrics.DRE_THRESHOLDS_MM)
        self.dre_sum += sums
        self.dre_count += counts

    def merge(self, other: "_Tracking") -> None:
        self.stats.merge(other.stats)
        self.dre_sum += other.dre_sum
        self.dre_count += other.dre_count


# ---------------------------------------------------------------------------------------------------------
# one task: some chunks of the shots (runs in a worker process, or here)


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
        from soma_cli.commands.train import _device
        from soma_cli.formats.residual_source import StoreResiduals, canonical_arrays
        from soma_cli.formats.store import open_store
        from soma_cli.model.checkpoint import load_model

        canonical_store = open_store(setup.canonical, "canonical")
        template = _Template(canonical_arrays(canonical_store), list(canonical_store.attrs.get("muscle_names") or []))
        sources = [StoreResiduals(p, canonical_store, setup.chunk_frames) for p in setup.residuals]
        links = [None if t is None else _TruthLink(Path(t[0]), open_store(t[0], "truth"), t[1], t[2], t[3])
                 for t in setup.truth]
        device = _device(setup.device)
        loaded = [load_model(p, device=device) for p in setup.models]
        _contexts.clear()                 # one setup at a time: a worker that moves on frees the last one
        _contexts[key] = _EvalContext(template, sources, links, [m for m, _ in loaded], device,
                                      [held_out_mask(c, template) for _, c in loaded])
    return _contexts[key]


def score_chunks(task: EvalTask) -> list:
    """Worker: score the task's chunks -> for each chunk, the packed (`_packed`) sums of every method and,
    with want_groups, its per-muscle tracking errors."""
    import torch

    from soma_cli.evaluation.metrics import ErrorStats

    torch.set_num_threads(task.setup.threads)
    context = _context(task.setup)
    methods = [LBS, *[f"model {k}" for k in range(len(context.models))]]
    n_groups = context.template.n_groups if task.setup.want_groups else 0
    results = []
    for s, index in task.chunks:
        scores = {m: _Scores() for m in methods}
        by_group = {m: [ErrorStats(*MUSCLE_BINS) for _ in range(n_groups)] for m in methods}
        _score_chunk(context.sources[s], index, context.links[s], context.template, context.models, methods,
                     scores, by_group, context.device, context.holdouts)
        results.append(_packed([scores[m] for m in methods], [by_group[m] for m in methods]))
    return results


def _pack_stats(stats) -> tuple:
    """ErrorStats -> a tuple with its histogram as (non-empty bins, counts): a fraction of its 800 kB."""
    import numpy as np

    bins = None if stats.histogram is None else np.flatnonzero(stats.histogram)
    return (stats.bin_mm, stats.n_bins, stats.total, stats.count, bins,
            None if bins is None else stats.histogram[bins])


def _unpack_stats(packed):
    import numpy as np

    from soma_cli.evaluation.metrics import ErrorStats

    bin_mm, n_bins, total, count, bins, counts = packed
    stats = ErrorStats(bin_mm, n_bins, total, count)
    if bins is not None:
        stats.histogram = np.zeros(n_bins, dtype=np.int64)
        stats.histogram[bins] = counts
    return stats


def _packed(scores: list, groups: list) -> tuple:
    """One chunk's per-method _Scores and per-muscle ErrorStats lists (method order) -> picklable and small."""
    out = []
    for s in scores:
        fields = {name: getattr(s, name) for name in ("frames", "dre_sum", "dre_count", "outside", "vertex_frames",
                                                      "volume_sum")}
        held = [(_pack_stats(t.stats), t.dre_sum, t.dre_count) for t in (s.held, s.held_lbs)]
        out.append((fields, _pack_stats(s.tracking), {k: _pack_stats(v) for k, v in s.truth.items()},
                    {k: _pack_stats(v) for k, v in s.regions.items()}, held))
    return out, [[_pack_stats(g) for g in group] for group in groups]


def _unpacked(packed, methods) -> tuple[dict, dict]:
    """`_packed` -> ({method: _Scores}, {method: [ErrorStats]}) keyed by this run's method names (LBS first,
    then the models in order, as the worker scored them)."""
    scores_part, groups_part = packed
    scores, groups = {}, {}
    for m, (fields, tracking, truth, regions, held) in zip(methods, scores_part):
        s = _Scores()
        for name, value in fields.items():
            setattr(s, name, value)
        s.tracking = _unpack_stats(tracking)
        s.truth = {k: _unpack_stats(v) for k, v in truth.items()}
        s.regions = {k: _unpack_stats(v) for k, v in regions.items()}
        s.held, s.held_lbs = (_Tracking(_unpack_stats(stats), dre_sum, dre_count) for stats, dre_sum, dre_count in held)
        scores[m] = s
    for m, group in zip(methods, groups_part):
        groups[m] = [_unpack_stats(g) for g in group]
    return scores, groups


def _score_chunk(source, index, link, template, models, methods, scores, by_group, device, holdouts=None) -> None:
    """Add one time chunk of one residuals store to every method's scores (and, when by_group holds a list
    of per-muscle ErrorStats for each method, to those)."""
    import numpy as np

    from soma_cli.evaluation import metrics
    from soma_cli.model.inference import predict_batches

    chunk = source.read_chunk(index)
    n_frames = len(chunk)
    transforms = np.asarray(chunk.transforms, np.float64)
    delta = np.asarray(chunk.delta, np.float64)
    mask = np.asarray(chunk.mask, bool) & template.bound[None]
    blended = metrics.marker_blended_rotations(template.marker_weights, transforms)
    posed = template.posed_bind_layers(transforms)
    truth = None
    if link is not None:
        first = link.first + source.starts[index]
        frames = slice(first, first + n_frames)
        truth = {"muscle_layer": link.store["d_musc"][frames], "skin": link.store["d_skin"][frames]}
        if link.muscle_rows is not None and template.muscle_binding is not None:
            truth["muscles"] = np.asarray(link.store["d_muscles"][frames])[:, link.muscle_rows]

    lbs_errors = metrics.posed_marker_errors(delta, mask, blended) * 1e3
    for m, method in enumerate(methods):
        if method == LBS:
            errors = lbs_errors
            layers = posed
            volume_skin = np.full(n_frames, template.lbs_canonical_volume_change)
            fields = {"muscle_layer": None, "skin": None, "muscles": None}
        else:
            outputs = {}
            for _, out in predict_batches(models[m - 1], chunk.features, chunk.transforms, template.arrays,
                                          batch_size=max(1, n_frames), device=device, muscles=False):
                outputs = out
            d_musc = outputs["d_musc"].astype(np.float64)
            d_skin = d_musc + outputs["d_res"].astype(np.float64)
            at_landmarks = metrics.landmark_field(d_skin, template.faces, template.marker_face, template.marker_bary)
            errors = metrics.posed_marker_errors(delta, mask, blended, at_landmarks) * 1e3
            held = holdouts[m - 1] if holdouts else None
            if held is not None:
                scores[method].held.add(np.where(held[None], errors, np.nan), np.where(held[None], lbs_errors, np.nan))
                scores[method].held_lbs.add(np.where(held[None], lbs_errors, np.nan),
                                            np.where(held[None], lbs_errors, np.nan))
            layers = {"skin": outputs["skin"], "muscle": outputs["muscle"], "bone": posed["bone"]}
            volume_skin = metrics.volume_change_percent(template.layers["skin"] + d_skin,
                                                        template.layers["muscle"] + d_musc,
                                                        *template.prisms["skin_muscle"])
            fields = {"muscle_layer": d_musc, "skin": d_skin,
                      "muscles": metrics.transfer_to_muscles(d_musc, *template.muscle_binding)
                      if template.muscle_binding is not None else None}
        s = scores[method]
        s.frames += n_frames
        s.tracking.add(errors)
        sums, counts = metrics.dynamic_region_sums(errors, lbs_errors, metrics.DRE_THRESHOLDS_MM)
        s.dre_sum += sums
        s.dre_count += counts
        for stats, landmarks in zip(by_group[method], template.groups):
            stats.add(errors[:, landmarks])
        s.outside += [metrics.outside_counts(layers["skin"], layers["muscle"], template.faces).sum(),
                      metrics.outside_counts(layers["muscle"], layers["bone"], template.faces).sum()]
        s.vertex_frames += n_frames * template.layers["skin"].shape[0]
        volume_bone = metrics.volume_change_percent(layers["muscle"], layers["bone"], *template.prisms["muscle_bone"])
        s.volume_sum += [float(np.sum(volume_skin)), float(np.sum(volume_bone))]
        if truth is not None:
            for key, true in truth.items():
                errors_mm = metrics.displacement_errors(true, fields[key]) * 1e3
                s.truth[key].add(errors_mm)
                if key in REGION_FIELDS:
                    for region, vertices in template.regions.items():
                        s.regions.setdefault((key, region), metrics.ErrorStats(*TRUTH_BINS)).add(errors_mm[:, vertices])


# ---------------------------------------------------------------------------------------------------------
# rows, tables, files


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


def _tracking_row(shot: str, method: str, info, frames: int, tracking: "_Tracking", landmarks: str) -> dict:
    """A row of the tracking columns alone, for a subset of the landmarks."""
    from soma_cli.formats.evaluation_report import COLUMNS, DRE_COLUMN_THRESHOLDS

    stats = tracking.stats
    row = dict.fromkeys(COLUMNS)
    row.update(shot=shot, muscle=ALL_MUSCLES, landmarks=landmarks, method=method, architecture=info[0],
               ablation=info[1], frames=int(frames), observations=int(stats.count), mpme_mm=_number(stats.mean),
               medpme_mm=_number(stats.median), p90_mm=_number(stats.p90))
    for k, tau in enumerate(DRE_COLUMN_THRESHOLDS):
        count = int(tracking.dre_count[k])
        row[f"dre{tau}_mm"] = _number(tracking.dre_sum[k] / count) if count else None
        row[f"dre{tau}_observations"] = count
    return row


def _region_row(method: str, info, field_name: str, region: str, stats, lbs, vertices: int) -> dict:
    """Truth errors of one field over one vertex region, all shots pooled, beside LBS's (predicting none)."""
    mean, none = _number(stats.mean), _number(lbs.mean)
    return {"shot": ALL_SHOTS, "method": method, "architecture": info[0], "ablation": info[1], "field": field_name,
            "region": region, "vertices": vertices, "mean_mm": mean, "p90_mm": _number(stats.p90),
            "none_mean_mm": none, "ratio_to_none": _number(mean / none) if mean is not None and none else None}


def _number(value):
    if value is None:
        return None
    value = float(value)
    return None if not math.isfinite(value) else round(value, DIGITS)


def _row(shot: str, method: str, info, s: _Scores) -> dict:
    from soma_cli.formats.evaluation_report import COLUMNS, DRE_COLUMN_THRESHOLDS

    row = dict.fromkeys(COLUMNS)
    row.update(shot=shot, muscle=ALL_MUSCLES, landmarks=ALL_LANDMARKS, method=method, architecture=info[0],
               ablation=info[1], frames=int(s.frames), observations=int(s.tracking.count),
               mpme_mm=_number(s.tracking.mean),
               medpme_mm=_number(s.tracking.median), p90_mm=_number(s.tracking.p90))
    for k, tau in enumerate(DRE_COLUMN_THRESHOLDS):
        count = int(s.dre_count[k])
        row[f"dre{tau}_mm"] = _number(s.dre_sum[k] / count) if count else None
        row[f"dre{tau}_observations"] = count
    for k, pair in enumerate(PAIRS):
        row[f"intersection_{pair}_pct"] = _number(100.0 * s.outside[k] / s.vertex_frames) if s.vertex_frames else None
        row[f"volume_change_{pair}_pct"] = _number(s.volume_sum[k] / s.frames) if s.frames else None
    for key in TRUTH_FIELDS:
        stats = s.truth[key]
        if stats.count:
            row[f"truth_{key}_mean_mm"] = _number(stats.mean)
            row[f"truth_{key}_p90_mm"] = _number(stats.p90)
    return row


def _muscle_row(muscle: str, method: str, info, frames: int, stats) -> dict:
    from soma_cli.formats.evaluation_report import COLUMNS

    row = dict.fromkeys(COLUMNS)
    row.update(shot=ALL_SHOTS, muscle=muscle, landmarks=ALL_LANDMARKS, method=method, architecture=info[0],
               ablation=info[1], frames=int(frames), observations=int(stats.count), mpme_mm=_number(stats.mean),
               medpme_mm=_number(stats.median), p90_mm=_number(stats.p90))
    return row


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


def _cell(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _print_tables(rows, muscle_rows, methods, with_truth: bool, region_rows=(), shots=()) -> None:
    from rich.console import Console
    from rich.table import Table

    console = log.console()
    if not console.is_terminal:  # a pipe or a file gets rich's 80 columns, too few for the table
        console = Console(file=sys.stderr, width=160, highlight=False, soft_wrap=False)
    table = Table(title="Evaluation (mm; Int. and dVol in %)", title_justify="left")
    for header in ("Shot", "Method", "MPME", "MedPME", "P90", "DRE >15", ">20", ">25", "Int. S->M", "Int. M->B",
                   "dVol S->M", "dVol M->B"):
        table.add_column(header, justify="left" if header in ("Shot", "Method") else "right", no_wrap=True)
    main = [row for row in rows if row["landmarks"] == ALL_LANDMARKS]
    for k, row in enumerate(main):
        last = k + 1 == len(main) or main[k + 1]["shot"] != row["shot"]
        table.add_row(row["shot"] if row["method"] == LBS else "", row["method"],
                      *[_cell(row[c]) for c in ("mpme_mm", "medpme_mm", "p90_mm", "dre15_mm", "dre20_mm", "dre25_mm",
                                                "intersection_skin_muscle_pct", "intersection_muscle_bone_pct",
                                                "volume_change_skin_muscle_pct", "volume_change_muscle_bone_pct")],
                      end_section=last)
    console.print(table)
    held = [row for row in rows if row["landmarks"] != ALL_LANDMARKS]
    if held:
        table = Table(title="Markers held out of training (mm)", title_justify="left")
        for header in ("Shot", "Markers", "Method", "MPME", "MedPME", "P90", "DRE >15", ">20", ">25"):
            table.add_column(header, justify="left" if header in ("Shot", "Markers", "Method") else "right",
                             no_wrap=True)
        for k, row in enumerate(held):
            last = k + 1 == len(held) or held[k + 1]["shot"] != row["shot"]
            table.add_row(row["shot"], row["landmarks"], row["method"],
                          *[_cell(row[c]) for c in ("mpme_mm", "medpme_mm", "p90_mm", "dre15_mm", "dre20_mm",
                                                    "dre25_mm")], end_section=last)
        console.print(table)
    if shots:
        console.print("Coverage (observed bound landmark-frames / bound landmarks x frames): " + ", ".join(
            f"{s['name']} {_cell(s.get('coverage_pct'), 1)}%" for s in shots), highlight=False)
    if with_truth:
        table = Table(title="Against the truth: canonical displacement error, mean / P90 (mm)", title_justify="left")
        for header in ("Shot", "Method", "Muscle layer", "Skin", "Individual muscles"):
            table.add_column(header, justify="left" if header in ("Shot", "Method") else "right", no_wrap=True)
        for k, row in enumerate(rows):
            if row["truth_skin_mean_mm"] is None:
                continue
            last = k + 1 == len(rows) or rows[k + 1]["shot"] != row["shot"]
            table.add_row(row["shot"] if row["method"] == LBS else "", row["method"],
                          *[f"{_cell(row[f'truth_{key}_mean_mm'])} / {_cell(row[f'truth_{key}_p90_mm'])}"
                            for key in TRUTH_FIELDS], end_section=last)
        console.print(table)
    if muscle_rows:
        table = Table(title="By muscle, all shots: MPME / P90 (mm)", title_justify="left")
        table.add_column("Muscle", no_wrap=True)
        table.add_column("Observations", justify="right")
        for m in methods:
            table.add_column(m, justify="right", no_wrap=True)
        for muscle in dict.fromkeys(r["muscle"] for r in muscle_rows):
            mine = {r["method"]: r for r in muscle_rows if r["muscle"] == muscle}
            table.add_row(muscle, str(mine[LBS]["observations"]),
                          *[f"{_cell(mine[m]['mpme_mm'])} / {_cell(mine[m]['p90_mm'])}" for m in methods])
        console.print(table)
    if region_rows:
        table = Table(title="Against the truth by region, all shots: mean error mm (fraction of predicting none)",
                      title_justify="left")
        table.add_column("Field", no_wrap=True)
        table.add_column("Region", no_wrap=True)
        table.add_column("Vertices", justify="right")
        for m in methods:
            table.add_column(m, justify="right", no_wrap=True)
        keys = list(dict.fromkeys((r["field"], r["region"]) for r in region_rows))
        for k, (field_name, region) in enumerate(keys):
            mine = {r["method"]: r for r in region_rows if (r["field"], r["region"]) == (field_name, region)}
            last = k + 1 == len(keys) or keys[k + 1][0] != field_name
            table.add_row(field_name, region, str(mine[LBS]["vertices"]),
                          *[f"{_cell(mine[m]['mean_mm'])} ({_cell(mine[m]['ratio_to_none'])})" if m in mine else "-"
                            for m in methods], end_section=last)
        console.print(table)
