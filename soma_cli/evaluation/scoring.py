"""The scoring of soma eval (paper section 5, supplementary "Metrics" and "Baselines") on the arrays of one
time chunk: the canonical template prepared once (`Template`), the sums of each method over some frames
(`Scores`, `Tracking`: they merge, so chunks scored anywhere add up to one run's numbers), one chunk scored
(`score_chunk`), the sums packed small for the trip back from a worker (`pack_scores`, `unpack_scores`), and
the report rows (`shot_row`, `tracking_row`, `muscle_row`, `region_row`), keyed as the report's columns
(formats.evaluation_report). The metrics themselves are `evaluation.metrics`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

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


class Template:
    """The canonical arrays in the forms the metrics need, prepared once."""

    def __init__(self, canonical: dict, muscle_names: list[str], suit_covered=None):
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
        self.regions = region_masks(self.distance, suit_covered)


    def posed_bind_layers(self, transforms) -> dict:
        """LBS of the bind layers (the baseline): transforms (T, J, 4, 4) -> {layer: (T, N, 3) float64}.
        Through torch in float64: the same numbers as numpy's path, faster on the CPU."""
        import numpy as np
        import torch

        from soma_cli.body.lbs import linear_blend_skinning

        if self.torch_layers is None:
            self.torch_layers = {k: torch.from_numpy(v) for k, v in self.layers.items()}
            self.torch_weights = torch.from_numpy(self.weights)
        pose = torch.from_numpy(np.ascontiguousarray(transforms, dtype=np.float64))
        return {k: linear_blend_skinning(v, self.torch_weights, pose).numpy() for k, v in self.torch_layers.items()}


def region_masks(distance, suit_covered=None) -> dict:
    """Vertex regions by distance (m) to the nearest bound landmark: (N,) -> {name: (N,) bool}, in report
    order: the suit region, the unmarked rest, then, where the truth says which skin the suit covers
    (suit_covered (N,) bool, a synthetic subject's truth store), the suit's own skin in that rest (the gaps
    between the markers of a sparse suit) and the bare skin (hands, feet, face: no marker can lie there,
    and soma's fields leave it at the LBS motion), then the DISTANCE_BINS_M bins."""
    import numpy as np

    far = distance > SUIT_REACH_M
    regions = {f"suit (<= {SUIT_REACH_M * 100:g} cm)": ~far, f"unmarked (> {SUIT_REACH_M * 100:g} cm)": far}
    if suit_covered is not None:
        covered = np.asarray(suit_covered, bool)
        regions[f"suit gaps (covered, > {SUIT_REACH_M * 100:g} cm)"] = covered & far
        regions["bare skin (not covered)"] = ~covered
    for low, high in zip(DISTANCE_BINS_M[:-1], DISTANCE_BINS_M[1:]):
        name = f"{low * 100:g}-{high * 100:g} cm" if np.isfinite(high) else f"> {low * 100:g} cm"
        regions[name] = (distance > low) & (distance <= high) if low > 0 else distance <= high
    return regions


@dataclass
class Scores:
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
        self.held = Tracking()
        self.held_lbs = Tracking()

    def merge(self, other: "Scores") -> None:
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
class Tracking:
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

    def merge(self, other: "Tracking") -> None:
        self.stats.merge(other.stats)
        self.dre_sum += other.dre_sum
        self.dre_count += other.dre_count


def pack_stats(stats) -> tuple:
    """ErrorStats -> a tuple with its histogram as (non-empty bins, counts): a fraction of its 800 kB."""
    import numpy as np

    bins = None if stats.histogram is None else np.flatnonzero(stats.histogram)
    return (stats.bin_mm, stats.n_bins, stats.total, stats.count, bins,
            None if bins is None else stats.histogram[bins])


def unpack_stats(packed):
    import numpy as np

    from soma_cli.evaluation.metrics import ErrorStats

    bin_mm, n_bins, total, count, bins, counts = packed
    stats = ErrorStats(bin_mm, n_bins, total, count)
    if bins is not None:
        stats.histogram = np.zeros(n_bins, dtype=np.int64)
        stats.histogram[bins] = counts
    return stats


def pack_scores(scores: list, groups: list) -> tuple:
    """One chunk's per-method Scores and per-muscle ErrorStats lists (method order) -> picklable and small."""
    out = []
    for s in scores:
        fields = {name: getattr(s, name) for name in ("frames", "dre_sum", "dre_count", "outside", "vertex_frames",
                                                      "volume_sum")}
        held = [(pack_stats(t.stats), t.dre_sum, t.dre_count) for t in (s.held, s.held_lbs)]
        out.append((fields, pack_stats(s.tracking), {k: pack_stats(v) for k, v in s.truth.items()},
                    {k: pack_stats(v) for k, v in s.regions.items()}, held))
    return out, [[pack_stats(g) for g in group] for group in groups]


def unpack_scores(packed, methods) -> tuple[dict, dict]:
    """`pack_scores` -> ({method: Scores}, {method: [ErrorStats]}) keyed by this run's method names (LBS first,
    then the models in order, as the worker scored them)."""
    scores_part, groups_part = packed
    scores, groups = {}, {}
    for m, (fields, tracking, truth, regions, held) in zip(methods, scores_part):
        s = Scores()
        for name, value in fields.items():
            setattr(s, name, value)
        s.tracking = unpack_stats(tracking)
        s.truth = {k: unpack_stats(v) for k, v in truth.items()}
        s.regions = {k: unpack_stats(v) for k, v in regions.items()}
        s.held, s.held_lbs = (Tracking(unpack_stats(stats), dre_sum, dre_count) for stats, dre_sum, dre_count in held)
        scores[m] = s
    for m, group in zip(methods, groups_part):
        groups[m] = [unpack_stats(g) for g in group]
    return scores, groups


def score_chunk(source, index, link, template, models, methods, scores, by_group, device, holdouts=None) -> None:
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


def tracking_row(shot: str, method: str, info, frames: int, tracking: "Tracking", landmarks: str) -> dict:
    """A row of the tracking columns alone, for a subset of the landmarks."""
    from soma_cli.formats.evaluation_report import COLUMNS, DRE_COLUMN_THRESHOLDS

    stats = tracking.stats
    row = dict.fromkeys(COLUMNS)
    row.update(shot=shot, muscle=ALL_MUSCLES, landmarks=landmarks, method=method, architecture=info[0],
               ablation=info[1], frames=int(frames), observations=int(stats.count), mpme_mm=rounded(stats.mean),
               medpme_mm=rounded(stats.median), p90_mm=rounded(stats.p90))
    for k, tau in enumerate(DRE_COLUMN_THRESHOLDS):
        count = int(tracking.dre_count[k])
        row[f"dre{tau}_mm"] = rounded(tracking.dre_sum[k] / count) if count else None
        row[f"dre{tau}_observations"] = count
    return row


def region_row(method: str, info, field_name: str, region: str, stats, lbs, vertices: int) -> dict:
    """Truth errors of one field over one vertex region, all shots pooled, beside LBS's (predicting none)."""
    mean, none = rounded(stats.mean), rounded(lbs.mean)
    return {"shot": ALL_SHOTS, "method": method, "architecture": info[0], "ablation": info[1], "field": field_name,
            "region": region, "vertices": vertices, "mean_mm": mean, "p90_mm": rounded(stats.p90),
            "none_mean_mm": none, "ratio_to_none": rounded(mean / none) if mean is not None and none else None}


def rounded(value):
    if value is None:
        return None
    value = float(value)
    return None if not math.isfinite(value) else round(value, DIGITS)


def shot_row(shot: str, method: str, info, s: Scores) -> dict:
    from soma_cli.formats.evaluation_report import COLUMNS, DRE_COLUMN_THRESHOLDS

    row = dict.fromkeys(COLUMNS)
    row.update(shot=shot, muscle=ALL_MUSCLES, landmarks=ALL_LANDMARKS, method=method, architecture=info[0],
               ablation=info[1], frames=int(s.frames), observations=int(s.tracking.count),
               mpme_mm=rounded(s.tracking.mean),
               medpme_mm=rounded(s.tracking.median), p90_mm=rounded(s.tracking.p90))
    for k, tau in enumerate(DRE_COLUMN_THRESHOLDS):
        count = int(s.dre_count[k])
        row[f"dre{tau}_mm"] = rounded(s.dre_sum[k] / count) if count else None
        row[f"dre{tau}_observations"] = count
    for k, pair in enumerate(PAIRS):
        row[f"intersection_{pair}_pct"] = rounded(100.0 * s.outside[k] / s.vertex_frames) if s.vertex_frames else None
        row[f"volume_change_{pair}_pct"] = rounded(s.volume_sum[k] / s.frames) if s.frames else None
    for key in TRUTH_FIELDS:
        stats = s.truth[key]
        if stats.count:
            row[f"truth_{key}_mean_mm"] = rounded(stats.mean)
            row[f"truth_{key}_p90_mm"] = rounded(stats.p90)
    return row


def muscle_row(muscle: str, method: str, info, frames: int, stats) -> dict:
    from soma_cli.formats.evaluation_report import COLUMNS

    row = dict.fromkeys(COLUMNS)
    row.update(shot=ALL_SHOTS, muscle=muscle, landmarks=ALL_LANDMARKS, method=method, architecture=info[0],
               ablation=info[1], frames=int(frames), observations=int(stats.count), mpme_mm=rounded(stats.mean),
               medpme_mm=rounded(stats.median), p90_mm=rounded(stats.p90))
    return row
