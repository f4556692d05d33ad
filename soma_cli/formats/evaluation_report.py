"""The evaluation report of `soma eval`: its rows (one per shot and method), their CSV file and JSON file.

The metrics are defined in soma-eval(1) (`soma_cli.commands.eval`, `soma_cli.evaluation.metrics`); this
module fixes the names and units of the columns and writes the files atomically.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from soma_cli.formats.textfile import write_text_atomic

DRE_COLUMN_THRESHOLDS = (15, 20, 25)
"""The DRE thresholds (mm) the column names carry: dre15_mm, dre20_mm, dre25_mm."""

COLUMNS = ["shot", "muscle", "landmarks", "method", "architecture", "ablation", "frames", "observations", "mpme_mm", "medpme_mm",
           "p90_mm", *[f"dre{t}_mm" for t in DRE_COLUMN_THRESHOLDS],
           *[f"dre{t}_observations" for t in DRE_COLUMN_THRESHOLDS], "intersection_skin_muscle_pct",
           "intersection_muscle_bone_pct", "volume_change_skin_muscle_pct", "volume_change_muscle_bone_pct",
           "truth_muscle_layer_mean_mm", "truth_muscle_layer_p90_mm", "truth_skin_mean_mm", "truth_skin_p90_mm",
           "truth_muscles_mean_mm", "truth_muscles_p90_mm"]

FORMAT_DOC = ("Evaluation report (soma eval)", """
    `soma eval` prints its report as one JSON manifest line (kind "evaluation"; path: the --out file, or
    "-"), writes the same object indented with --out, and the rows as CSV with --csv. The definitions of
    the metrics are in soma-eval(1). Fields of the object:

    models
        list of objects name (the row label: the model folder's name, made unique by its parents), path,
        architecture, ablation.
    canonical
        the canonical store the models were trained on.
    shots
        list of objects name (the row label: the residuals store's shot attribute, made unique), path,
        frames, truth (the truth store used, or null), truth_shot (its shot, or null), and the paper's
        coverage: observed_landmark_frames (visible bound landmark-frames), bound_landmark_frames (bound
        landmarks x frames) and coverage_pct (their ratio, %).
    rows
        list of row objects, for each shot and then "all" (every shot pooled), one per method: "LBS" first,
        then the models in order.
    truth_regions
        with a truth store: the canonical displacement errors over vertex regions, all shots pooled: objects
        shot ("all"), method, architecture, ablation, field (muscle_layer, skin), region ("suit (<= 10 cm)":
        vertices within 10 cm along the skin of a bound landmark, "unmarked (> 10 cm)" the rest; where the
        truth store records the suit's coverage (suit_covered), "suit gaps (covered, > 10 cm)", the suit's
        own skin in that rest, and "bare skin (not covered)", the hands, feet and face; then bins of the
        distance), vertices, mean_mm, p90_mm, none_mean_mm (the error of predicting no displacement,
        LBS's) and ratio_to_none (mean_mm / none_mean_mm).
    by_muscle
        with --by-muscle: rows per muscle of the canonical store ("(none)": landmarks under no muscle), all
        shots pooled; only the tracking columns are filled.
    csv, plots
        the files written by --csv and --plots, when given.

    Row objects and CSV rows have the same columns, in this order (CSV: a header line, then the rows, then
    the by_muscle rows; an empty cell where JSON has null: no observation, or no truth). Numbers are
    rounded to 4 decimals.

    shot, muscle, landmarks, method
        the shot ("all" for pooled rows), the muscle ("all" outside by_muscle), the landmarks scored ("all",
        or "held-out of NAME": the markers model NAME was trained without, soma train --holdout-markers; such
        rows fill the tracking columns only, for LBS and that model), the method ("LBS" or a model's name).
    architecture, ablation
        the model's (empty for LBS).
    frames, observations
        frames evaluated; visible (landmark, frame) observations counted.
    mpme_mm, medpme_mm, p90_mm
        mean, median and 90th percentile of the posed marker errors (mm).
    dre15_mm, dre20_mm, dre25_mm, dre15_observations, dre20_observations, dre25_observations
        dynamic region errors (mm) and the number of observations whose LBS error exceeds 15, 20, 25 mm.
    intersection_skin_muscle_pct, intersection_muscle_bone_pct
        intersection ratios (%): muscle-layer vertices outside the skin, bone-layer vertices outside the
        muscle layer.
    volume_change_skin_muscle_pct, volume_change_muscle_bone_pct
        mean absolute prism volume change from rest (%), skin->muscle (canonical space) and muscle->bone
        (posed space).
    truth_muscle_layer_mean_mm, truth_muscle_layer_p90_mm
        with a truth store: mean and P90 of the canonical displacement error (mm) of the muscle layer
        (D_musc) against the truth.
    truth_skin_mean_mm, truth_skin_p90_mm
        the same for the skin (D_skin = D_musc + D_res).
    truth_muscles_mean_mm, truth_muscles_p90_mm
        the same for the individual muscles (D_musc carried by the muscle binding).
    """)


def csv_text(rows: list[dict]) -> str:
    """Rows (dicts keyed by COLUMNS, None = empty) -> CSV text with a header line."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if row.get(k) is None else row[k] for k in COLUMNS})
    return buffer.getvalue()


def write_csv(path: str | Path, rows: list[dict]) -> None:
    write_text_atomic(path, csv_text(rows))


def write_report(path: str | Path, record: dict) -> None:
    """The report object (the manifest line's content) as indented JSON."""
    write_text_atomic(path, json.dumps(record, indent=2, default=_json_default) + "\n")


def _json_default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
