"""`soma eval`: a trained model + residuals stores -> the paper's evaluation (section 5, supplementary
"Metrics" and "Baselines") as a report.

The stage is `soma_cli.pipeline.evaluate` (the scoring: `soma_cli.evaluation`); this module declares the
options, reads the inputs from stdin when they are not given, prints the tables on stderr and the manifest.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer

from soma_cli.commands.options import (bind_option, chunk_frames_option, device_option, force_option, model_option,
                                       out_option, scheduler_option, task_frames_option, threads_option,
                                       workers_option)
from soma_cli.errors import InputError
from soma_cli.pipeline.evaluate import (DEFAULT_CHUNK_FRAMES, DEFAULT_THREADS, HISTOGRAM_PNG, MUSCLES_PNG,
                                        TASK_VERTEX_FRAMES)


def evaluate(
    residuals: Optional[List[Path]] = typer.Argument(
        None, metavar="RESIDUALS...", show_default=False,
        help="Residuals stores (soma residuals) of the shots to evaluate on. Omitted: read from stdin, one per "
             "line: residuals manifest lines (other kinds are skipped) or plain paths."),
    model: Optional[Path] = model_option(
        "The model folder to evaluate (soma train). Omitted: the last model manifest line on stdin."),
    compare: Optional[List[Path]] = typer.Option(
        None, "--compare", metavar="OTHER_MODEL", show_default=False,
        help="Another model folder of the same template (an ablation, another architecture), evaluated in the "
             "same run as extra rows named by its folder name (repeatable)."),
    bind: Optional[Path] = bind_option('The canonical store the models were trained on. Default: the one soma train recorded in --model.'),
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
    out: Optional[Path] = out_option('REPORT.json', 'Also write the report (the manifest line\'s content, indented) to this file; the manifest\'s path is then this file, else "-".'),
    plots: Optional[Path] = typer.Option(
        None, "--plots", metavar="DIR", show_default=False,
        help=f"Write figures into DIR (created if needed): {HISTOGRAM_PNG} (distribution of the posed marker "
             f"errors, LBS against each model) and {MUSCLES_PNG} (MPME per muscle)."),
    chunk_frames: int = chunk_frames_option(
        DEFAULT_CHUNK_FRAMES, "Frames per time chunk (memory: about 30 x N x vertices x 8 bytes)."),
    threads: int = threads_option(
        DEFAULT_THREADS, "CPU threads of torch in each worker process (more pay off only on an idle "
        "many-core machine)."),
    device: str = device_option('Where to run the models: auto = cuda when a GPU is available (on a Dask cluster: on each worker).'),
    task_frames: Optional[int] = task_frames_option(
        "Frames per parallel task: consecutive chunks, of one shot or of several short ones, until the task "
        f"has N frames. Default: about {TASK_VERTEX_FRAMES:,} vertex-frames (frames x vertices) per method."),
    workers: Optional[int] = workers_option(
        "tasks", "on the CPU, the number of CPUs this process may use, at most the number of tasks; on a GPU, 1"),
    scheduler: Optional[str] = scheduler_option("tasks", "the models, the canonical, residuals and truth stores"),
    allow_training_shots: bool = typer.Option(
        False, "--allow-training-shots",
        help="Score a model on residuals stores it was trained on (refused by default: such scores measure the "
             "fit, not the model)."),
    force: bool = force_option('Replace existing --csv, --out and --plots files.'),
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
    within 10 cm along the skin of a bound landmark), on the unmarked rest; where the truth store records
    the suit's coverage (soma synth's suit_covered), on the suit's own skin in that rest (its gaps) and on
    the bare skin (hands, feet, face); and binned by the distance (0-1, 1-2.5, 2.5-5, 5-10, 10-20, > 20 cm),
    each beside predicting none (LBS): report field truth_regions, and a table.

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
    from soma_cli.evaluation.tables import print_report
    from soma_cli.formats.manifest import emit
    from soma_cli.pipeline import evaluate as stage
    from soma_cli.runtime import log

    model_path, residual_paths = _inputs_from_stdin(model, residuals)
    report = stage.evaluate(model_path, residual_paths, compare=compare, bind=bind, truth=truth, no_truth=no_truth,
                            by_muscle=by_muscle, csv_path=csv_path, out=out, plots=plots, chunk_frames=chunk_frames,
                            threads=threads, device=device, task_frames=task_frames, workers=workers,
                            scheduler=scheduler, allow_training_shots=allow_training_shots, force=force)
    if not log.settings.quiet:
        print_report(report)
    emit(**report)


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
