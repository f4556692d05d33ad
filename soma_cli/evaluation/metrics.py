"""The evaluation metrics of paper section 5 and the supplementary "Metrics", as pure numpy functions.

Symbols: T frames, L landmarks, N vertices per layer (skin, muscle and bone share one topology), F faces,
J joints, Nm individual-muscle vertices, K thresholds. Inputs in metres; errors are returned in metres by
the per-element functions and reported in millimetres by the summaries (`ErrorStats`). NaN means missing.

Marker tracking. For a bound landmark k with canonical position p_k, LBS weights w_k and the blended rotation
B_kt = sum_j w_kj R_j(theta_t), the residuals store holds delta_kt = B_kt^-1 (p*_kt - p_k(theta_t)) (Eq.
inverse residual). LBS is linear in the point, so for any canonical displacement d of the landmark
LBS(p_k + d) = p_k(theta_t) + B_kt d, and
    observed   p*_kt          = p_k(theta_t) + B_kt delta_kt
    predicted  p^pred_kt      = p_k(theta_t) + B_kt delta^_kt,   delta^_kt = sum_i b_ki D_skin(v_fki, theta_t)
    error      e_kt           = |p^pred_kt - p*_kt| = |B_kt (delta^_kt - delta_kt)|      (`posed_marker_errors`)
exactly, without re-posing anything; the LBS baseline is delta^ = 0, e_kt = |B_kt delta_kt|. The predicted
marker is the landmark skinned with its own weights (the barycentric blend of its triangle's skin weights,
as in the data term of training), not the barycentric point of the posed predicted mesh; the two differ
only where the skin weights vary inside one triangle.

Summaries over many (landmark, frame) observations stream: `ErrorStats` keeps an exact sum and count (the
mean) and a histogram of 0.01 mm bins up to 1 m (the median and percentiles, to half a bin).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from soma_cli.body.residuals import HISTOGRAM_BIN_MM, HISTOGRAM_BINS

DRE_THRESHOLDS_MM = (15.0, 20.0, 25.0)
"""The paper's dynamic-region thresholds tau (mm) on the LBS baseline's error."""

MIN_REST_VOLUME = 1e-3
"""Valid prisms: |Vol(p0)| > MIN_REST_VOLUME x the median |Vol(p0)| of the layer pair, the rule of the
training's P* (soma_cli.model.losses.rest_prisms; a test checks that both keep the same prisms)."""

VOLUME_BLOCK_ELEMENTS = 500_000
"""Frames x prisms evaluated at once by `volume_change_percent` (bounds its temporaries to ~100 MB)."""


# ---------------------------------------------------------------------------------------------------------
# marker tracking


def landmark_field(field, faces, marker_face, marker_bary) -> np.ndarray:
    """A per-vertex field at the landmarks by their barycentric coordinates: field (T, N, 3), faces (F, 3),
    marker_face (L,) (-1 = not bound), marker_bary (L, 3) -> (T, L, 3), sum_i b_ki field(v_fki);
    NaN rows for landmarks that are not bound."""
    field = np.asarray(field, dtype=np.float64)
    marker_face = np.asarray(marker_face, dtype=np.int64)
    bound = marker_face >= 0
    corners = np.asarray(faces, dtype=np.int64)[np.maximum(marker_face, 0)]              # (L, 3)
    bary = np.where(bound[:, None], np.nan_to_num(np.asarray(marker_bary, np.float64)), 0.0)
    out = np.einsum("lk,tlkc->tlc", bary, field[:, corners])
    out[:, ~bound] = np.nan
    return out


def marker_blended_rotations(marker_weights, transforms) -> np.ndarray:
    """B_kt = sum_j w_kj R_j(theta_t): marker_weights (L, J) (NaN rows = not bound), transforms (T, J, 4, 4)
    relative to the bind pose -> (T, L, 3, 3) float64, NaN for landmarks that are not bound."""
    from soma_cli.body.lbs import blended_rotation

    weights = np.asarray(marker_weights, dtype=np.float64)
    bound = np.isfinite(weights).all(axis=1)
    rotations = np.asarray(transforms, dtype=np.float64)[..., :3, :3]
    blended = blended_rotation(np.where(bound[:, None], weights, 0.0), rotations)
    blended[:, ~bound] = np.nan
    return blended


def posed_marker_errors(delta, mask, blended, delta_hat=None) -> np.ndarray:
    """Posed world-space marker errors |B_kt (delta^_kt - delta_kt)| (module docstring).

    delta: (T, L, 3) canonical residuals of the observations (NaN where missing); mask: (T, L) visible;
    blended: (T, L, 3, 3) `marker_blended_rotations`; delta_hat: (T, L, 3) predicted canonical landmark
    displacements, or None for the LBS baseline (delta^ = 0, the error |B delta| = |p* - p(theta)|).
    Returns (T, L) metres, NaN where the landmark is not visible (mask False or any input not finite).
    """
    delta = np.asarray(delta, dtype=np.float64)
    difference = -delta if delta_hat is None else np.asarray(delta_hat, dtype=np.float64) - delta
    world = np.einsum("tlij,tlj->tli", np.asarray(blended, dtype=np.float64), difference)
    errors = np.linalg.norm(world, axis=-1)
    visible = np.asarray(mask, dtype=bool) & np.isfinite(errors)
    return np.where(visible, errors, np.nan)


def marker_errors(observed, predicted) -> np.ndarray:
    """World-space errors |predicted - observed|: (T, L, 3) each -> (T, L) metres, NaN where either is
    missing. The definition `posed_marker_errors` computes from residuals without posing."""
    return np.linalg.norm(np.asarray(predicted, np.float64) - np.asarray(observed, np.float64), axis=-1)


def dynamic_region_sums(errors, baseline_errors, thresholds) -> tuple[np.ndarray, np.ndarray]:
    """The dynamic region error's pieces: errors, baseline_errors (...) the same observations' errors of a
    method and of the LBS baseline (any unit, NaN = not visible), thresholds (K,) in that unit ->
    (sums (K,) of `errors` over the observations whose baseline error exceeds each threshold, counts (K,)).

    DRE_tau = sums / counts is the mean error over the (landmark, frame) observations with baseline error
    > tau (strictly); each observation is selected on its own frame's baseline error, not by a per-marker
    average. For the baseline itself (errors = baseline_errors) it is the baseline's mean over that set.
    """
    errors = np.asarray(errors, dtype=np.float64).ravel()
    baseline = np.asarray(baseline_errors, dtype=np.float64).ravel()
    valid = np.isfinite(errors) & np.isfinite(baseline)
    errors, baseline = errors[valid], baseline[valid]
    thresholds = np.asarray(thresholds, dtype=np.float64)
    selected = baseline[None, :] > thresholds[:, None]                                   # (K, n)
    return (selected * errors[None, :]).sum(axis=1), selected.sum(axis=1).astype(np.int64)


# ---------------------------------------------------------------------------------------------------------
# streaming error summaries


def error_histogram(errors_mm, bin_mm: float = HISTOGRAM_BIN_MM, n_bins: int = HISTOGRAM_BINS) -> np.ndarray:
    """(n_bins,) int64 counts of the finite values of `errors_mm` (any shape) in bins [i bin, (i + 1) bin);
    values beyond the last bin count in it. Histograms of parts add up to the histogram of the whole."""
    values = np.asarray(errors_mm, dtype=np.float64).ravel()
    values = values[np.isfinite(values)]
    index = np.minimum((np.maximum(values, 0.0) / bin_mm).astype(np.int64), n_bins - 1)
    return np.bincount(index, minlength=n_bins)


def histogram_quantile(histogram, q: float, bin_mm: float = HISTOGRAM_BIN_MM) -> float:
    """The q-quantile (0 <= q <= 1) of the values counted in `histogram`, each value taken at its bin's centre,
    with numpy's default (linear) rule: the value at 0-based rank h = q (n - 1), interpolated between the
    values at floor(h) and ceil(h). Within half a bin of np.quantile of the values; NaN when empty."""
    histogram = np.asarray(histogram)
    cumulative = np.cumsum(histogram)
    n = int(cumulative[-1]) if len(cumulative) else 0
    if n == 0:
        return float("nan")
    rank = float(q) * (n - 1)
    low, high = int(np.floor(rank)), int(np.ceil(rank))
    bins = np.searchsorted(cumulative, [low + 1, high + 1])            # the bin of the value at each rank
    values = (bins + 0.5) * bin_mm
    return float(values[0] + (rank - low) * (values[1] - values[0]))


@dataclass
class ErrorStats:
    """A streaming summary of errors in millimetres: exact mean (sum / count) and histogram quantiles
    (bins of bin_mm up to n_bins x bin_mm, larger values counted in the last bin). The histogram is
    allocated on the first value, so an empty summary costs nothing."""

    bin_mm: float = HISTOGRAM_BIN_MM
    n_bins: int = HISTOGRAM_BINS
    total: float = 0.0
    count: int = 0
    histogram: np.ndarray | None = field(default=None, repr=False)

    def add(self, errors_mm) -> "ErrorStats":
        """Count the finite values of `errors_mm` (any shape)."""
        values = np.asarray(errors_mm, dtype=np.float64).ravel()
        values = values[np.isfinite(values)]
        if values.size == 0:
            return self
        self.total += float(values.sum())
        self.count += int(values.size)
        counts = error_histogram(values, self.bin_mm, self.n_bins)
        if self.histogram is None:
            self.histogram = counts
        else:
            self.histogram += counts
        return self

    def merge(self, other: "ErrorStats") -> "ErrorStats":
        if (other.bin_mm, other.n_bins) != (self.bin_mm, self.n_bins):
            raise ValueError("cannot merge ErrorStats of different bins")
        self.total += other.total
        self.count += other.count
        if other.histogram is not None:
            if self.histogram is None:
                self.histogram = other.histogram.copy()
            else:
                self.histogram += other.histogram
        return self

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else float("nan")

    def quantile(self, q: float) -> float:
        return float("nan") if self.histogram is None else histogram_quantile(self.histogram, q, self.bin_mm)

    @property
    def median(self) -> float:
        return self.quantile(0.5)

    @property
    def p90(self) -> float:
        return self.quantile(0.9)


# ---------------------------------------------------------------------------------------------------------
# layer intersection


def layer_normals(vertices, faces) -> np.ndarray:
    """Area-weighted unit vertex normals of a layer in many frames: vertices (T, N, 3) or (N, 3), faces (F, 3)
    counter-clockwise from outside -> the same shape; (0, 0, 0) at a vertex of no face or of zero area. Per
    frame equal to soma_cli.geometry.mesh_ops.vertex_normals (one sparse product for all frames here)."""
    import scipy.sparse as sp

    vertices = np.asarray(vertices, dtype=np.float64)
    single = vertices.ndim == 2
    v = vertices[None] if single else vertices
    faces = np.asarray(faces, dtype=np.int64)
    n_frames, n_vertices = v.shape[0], v.shape[1]
    a = v[:, faces[:, 1]] - v[:, faces[:, 0]]
    b = v[:, faces[:, 2]] - v[:, faces[:, 0]]
    face_normals = np.empty_like(a)                  # a x b by components: np.cross is several times slower
    face_normals[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    face_normals[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    face_normals[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    incidence = sp.csr_matrix((np.ones(faces.size), (faces.ravel(), np.repeat(np.arange(len(faces)), 3))),
                              shape=(n_vertices, len(faces)))
    summed = incidence @ face_normals.transpose(1, 0, 2).reshape(len(faces), n_frames * 3)
    summed = summed.reshape(n_vertices, n_frames, 3).transpose(1, 0, 2)
    length = np.linalg.norm(summed, axis=-1, keepdims=True)
    normals = np.divide(summed, length, out=np.zeros_like(summed), where=length > 0)
    return normals[0] if single else normals


def outside_counts(outer, inner, faces, tolerance_m: float = 0.0) -> np.ndarray:
    """Inner-layer vertices outside the outer layer, per frame: outer, inner (T, N, 3) two layers of one
    topology (inner beneath outer at rest), faces (F, 3) -> (T,) int64.

    Vertex v of the inner layer is outside when it lies beyond the outer layer's tangent plane at its
    counterpart, (inner_v - outer_v) . n_outer(v) > tolerance_m, with n_outer the outer layer's
    area-weighted vertex normal (`layer_normals`). This is the first-order test of a shared topology: exact
    for a locally flat outer layer and for offsets along the normal; a vertex whose layers coincide
    (zero thickness) is not outside.
    """
    outer = np.asarray(outer, dtype=np.float64)
    inner = np.asarray(inner, dtype=np.float64)
    height = np.einsum("tnc,tnc->tn", inner - outer, layer_normals(outer, faces))
    return (height > tolerance_m).sum(axis=1).astype(np.int64)


def intersection_percent(outer, inner, faces, tolerance_m: float = 0.0) -> np.ndarray:
    """The intersection ratio per frame: 100 x `outside_counts` / N, (T, N, 3) x2 -> (T,) percent."""
    outer = np.asarray(outer)
    return 100.0 * outside_counts(outer, inner, faces, tolerance_m) / outer.shape[-2]


# ---------------------------------------------------------------------------------------------------------
# volume change


def valid_rest_prisms(outer_bind, inner_bind, faces) -> tuple[np.ndarray, np.ndarray]:
    """The prisms a volume change is measured on and their rest volumes: outer_bind, inner_bind (N, 3) the
    rest layers, faces (F, 3) -> (faces* (F*, 3), rest volumes* (F*,) signed, m^3).

    Rest volumes are the supplementary's signed Gauss-Legendre prism volumes
    (soma_cli.geometry.mesh_ops.layer_prism_volumes); prisms with |Vol(p0)| <= MIN_REST_VOLUME x the median
    |Vol(p0)| (layers touching in the template) are left out: they have no volume to change by a percentage.
    """
    from soma_cli.geometry.mesh_ops import layer_prism_volumes

    faces = np.asarray(faces, dtype=np.int64)
    rest = layer_prism_volumes(np.asarray(outer_bind, np.float64), np.asarray(inner_bind, np.float64), faces)
    magnitude = np.abs(rest)
    median = float(np.median(magnitude)) if magnitude.size else 0.0
    keep = magnitude > MIN_REST_VOLUME * median
    return faces[keep], rest[keep]


def volume_change_percent(outer, inner, faces, rest_volumes) -> np.ndarray:
    """Mean absolute volume change from rest per frame: outer, inner (T, N, 3) deformed layers, faces (F*, 3)
    and rest_volumes (F*,) of `valid_rest_prisms` -> (T,) percent,

        (100 / F*) sum_p |Vol_t(p) - Vol(p0)| / |Vol(p0)|

    with Vol the signed prism volume, so an inverted prism counts its full crossing (more than 100%).
    NaN when F* = 0. Frames are processed in blocks (VOLUME_BLOCK_ELEMENTS) to bound memory.
    """
    from soma_cli.geometry.mesh_ops import layer_prism_volumes

    outer = np.asarray(outer, dtype=np.float64)
    inner = np.asarray(inner, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    rest = np.asarray(rest_volumes, dtype=np.float64)
    if len(faces) == 0:
        return np.full(outer.shape[0], np.nan)
    step = max(1, VOLUME_BLOCK_ELEMENTS // len(faces))
    out = []
    for start in range(0, outer.shape[0], step):
        volumes = layer_prism_volumes(outer[start:start + step], inner[start:start + step], faces)
        out.append(100.0 * (np.abs(volumes - rest) / np.abs(rest)).mean(axis=1))
    return np.concatenate(out) if out else np.zeros(0)


# ---------------------------------------------------------------------------------------------------------
# geometry against a known truth (synthetic subjects)


def transfer_to_muscles(d_musc, corners, bary) -> np.ndarray:
    """The individual muscles' canonical displacement carried from the muscle layer (supplementary transfer
    equation): d_musc (T, N, 3), corners (Nm, 3) vertex indices of each muscle vertex's bound muscle-layer
    triangle, bary (Nm, 3) -> (T, Nm, 3) = sum_j b_j D_musc(v_kj)."""
    d_musc = np.asarray(d_musc, dtype=np.float64)
    return np.einsum("mk,tmkc->tmc", np.asarray(bary, np.float64), d_musc[:, np.asarray(corners, np.int64)])


def displacement_errors(true, predicted=None) -> np.ndarray:
    """Per-vertex errors |predicted - true| of a displacement field: (T, X, 3) each -> (T, X) metres;
    predicted None is the LBS baseline (no displacement), |true|."""
    true = np.asarray(true, dtype=np.float64)
    if predicted is None:
        return np.linalg.norm(true, axis=-1)
    return np.linalg.norm(np.asarray(predicted, np.float64) - true, axis=-1)


# ---------------------------------------------------------------------------------------------------------
# grouping by muscle


def muscle_groups(muscle_of, n_muscles: int) -> list[np.ndarray]:
    """Landmark indices of each muscle: muscle_of (L,) (-1 = none, as soma bind writes it) -> n_muscles + 1
    index arrays, muscle k's landmarks at position k and those under no muscle last."""
    muscle_of = np.asarray(muscle_of, dtype=np.int64)
    groups = [np.flatnonzero(muscle_of == k) for k in range(n_muscles)]
    groups.append(np.flatnonzero((muscle_of < 0) | (muscle_of >= n_muscles)))
    return groups


# ---------------------------------------------------------------------------------------------------------
# where the markers are


def distance_to_bound_landmarks(canonical: dict) -> np.ndarray:
    """Distance (m, along the skin's edges) from every vertex to the nearest bound landmark of a canonical
    template (skin (N, 3), faces, marker_face (L,), marker_bary (L, 3)) -> (N,); inf when none is bound."""
    from soma_cli.model.basis import distance_to_points, landmark_positions

    marker_face = np.asarray(canonical["marker_face"], np.int64)
    bound = np.flatnonzero(marker_face >= 0)
    points = landmark_positions(canonical["skin"], canonical["faces"], marker_face, canonical["marker_bary"])
    return distance_to_points(canonical["skin"], canonical["faces"], marker_face[bound], points[bound])


def coverage(mask, marker_face) -> tuple[int, int]:
    """The paper's coverage of a shot: (observed bound landmark-frames, bound landmarks x frames) from its
    visibility mask (T, L) and the template's marker_face (L,) (-1 = not bound)."""
    bound = np.asarray(marker_face) >= 0
    mask = np.asarray(mask, bool)
    return int(mask[:, bound].sum()), int(bound.sum()) * int(mask.shape[0])
