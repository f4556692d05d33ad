"""The closed-form linear baseline: SMPL-style linear pose blend shapes fitted by regularised least squares.

Symbols: T frames, P pose features, L landmarks, K control vertices, N vertices.

The paper's "Linear Blendshapes" row reads as SMPL's pose correctives: a displacement linear in the pose
features, D(r) = C [r; 1]. It is fitted here in closed form, not by an optimiser, in two solves:

1. Per landmark k, ridge regression of its canonical residuals on the pose features over the frames where
   it is visible: W_k = argmin sum_t m_kt ||W_k^T [r_t; 1] - delta_kt||^2 + alpha ||W_k without bias||^2,
   solved on centred data (the bias is not penalised) through the eigen-decomposition of the centred Gram
   matrix, so every alpha of the grid costs one product. Landmarks with the same visibility in every frame
   share one decomposition (a marker's four corners usually do).
2. The landmark coefficients are carried to the surface through the model's output basis B (N, K)
   (soma_cli.model.basis): C = argmin ||G C - W||^2 with G = A B the landmarks' interpolation of the basis
   (A the barycentric interpolation (L, N)), so the vertex field B C [r; 1] reproduces the landmark fits
   wherever the basis can.

Locality (soma's choice, after STAR's sparse pose correctives): a landmark's regression sees only the pose
features of the joints that move it, the joints with a skin weight on its triangle and their parents up to
JOINT_LEVELS levels (`local_feature_columns`); its other coefficients are zero. Why: the protocol's shots
couple joints (a curl bends the lower back with the elbows; round 1 curls alternate the arms, round 2 moves
them together), and a global regression attributes an arm's bulge partly to the back's features, then
predicts it wherever the back bends in a new shot. Measured on the demo subject's main job (trained on round
1, canonical marker error on round 2, benchmarks/results/learning.md): the curls' mean 6.17 mm globally, 2.67
mm local; the squats' 3.61 vs 3.22.

alpha is chosen from ALPHAS by the mean Euclidean canonical marker error on validation data: the given
validation frames, or else every fifth block of BLOCK_FRAMES consecutive training frames (then refitted on
all training frames). The fitted field is the skin displacement; the model puts it on the muscle layer and
leaves D_res at zero (the skin riding on the muscle layer, the split soma's E_mag favours): a linear model
with no priors has no other way to split it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ALPHAS = tuple(float(a) for a in 10.0 ** np.arange(-3, 4.5, 0.5))
BLOCK_FRAMES = 25
JOINT_LEVELS = 1  # the parents of a landmark's skinning joints that it also sees (None: every joint)
FEATURES_PER_JOINT = 9  # body.lbs.pose_features: R_rest^T R - I flattened, joints 1..J-1


@dataclass
class LinearFit:
    """Landmark coefficients W (L, P + 1, 3) (rows P: the bias; NaN rows for landmarks never fitted), the
    chosen alpha, and the validation error (mm) of every alpha tried."""

    coefficients: np.ndarray
    alpha: float
    validation_mm: dict


def local_joints(marker_weights: np.ndarray, joint_parents: np.ndarray, levels: int | None = JOINT_LEVELS) -> np.ndarray:
    """The joints each landmark's residual depends on: marker_weights (L, J) the landmarks' skin weights
    (interpolated on their triangles), joint_parents (J,) (-1 for the root) -> (L, J) bool: every joint with
    a weight > 0 on it and those joints' ancestors up to `levels` generations (None: every joint)."""
    weights = np.nan_to_num(np.asarray(marker_weights, np.float64))
    parents = np.asarray(joint_parents, np.int64)
    if levels is None:
        return np.ones((len(weights), len(parents)), bool)
    reached = weights > 0  # (L, J)
    for _ in range(int(levels)):
        step = np.zeros_like(reached)
        for j in np.flatnonzero(parents >= 0):
            step[:, parents[j]] |= reached[:, j]
        reached |= step
    return reached


def local_feature_columns(marker_weights: np.ndarray, joint_parents: np.ndarray,
                          levels: int | None = JOINT_LEVELS) -> np.ndarray:
    """Which pose features each landmark's regression sees: marker_weights (L, J) the landmarks' skin weights
    (interpolated on their triangles), joint_parents (J,) (-1 for the root) -> (L, 9 (J - 1)) bool.

    A landmark sees the features of its `local_joints`; None: every feature (the global SMPL regression).
    The root has no features."""
    return np.repeat(local_joints(marker_weights, joint_parents, levels)[:, 1:], FEATURES_PER_JOINT, axis=1)


def landmark_skin_weights(canonical: dict, n_vertices: int):
    """The landmarks' barycentric interpolation (scipy CSR (L, N); unbound landmarks' rows zero) and their
    interpolated skin weights (L, J) of a canonical store's arrays."""
    from soma_cli.model.losses import marker_interpolation

    faces = np.asarray(canonical["faces"], np.int64)
    marker_face = np.asarray(canonical["marker_face"], np.int64)
    bound = marker_face >= 0
    bary = np.where(bound[:, None], np.nan_to_num(np.asarray(canonical["marker_bary"], np.float64)), 0.0)
    interpolation = marker_interpolation(faces[np.maximum(marker_face, 0)], bary, n_vertices).csr
    return interpolation, interpolation @ np.asarray(canonical["skin_weights"], np.float64)


def _groups(mask: np.ndarray, landmarks: np.ndarray, columns: np.ndarray | None = None) -> list[np.ndarray]:
    """Landmarks with identical visibility columns (T, L) and, given `columns` (L, P), identical feature sets
    -> a list of index arrays."""
    keys = mask[:, landmarks].T
    if columns is not None:
        keys = np.concatenate([keys, columns[landmarks]], axis=1)
    keys = np.ascontiguousarray(keys)
    _, inverse = np.unique(keys.view(np.dtype((np.void, keys.shape[1]))).ravel(), return_inverse=True)
    return [landmarks[inverse == g] for g in range(inverse.max() + 1)] if len(landmarks) else []


def ridge_coefficients(features: np.ndarray, delta: np.ndarray, mask: np.ndarray, landmarks: np.ndarray,
                       alphas=ALPHAS, columns: np.ndarray | None = None) -> dict[float, np.ndarray]:
    """Step 1 for every alpha: features (T, P), delta (T, L, 3) m (NaN = missing), mask (T, L), landmarks (S,),
    columns (L, P) bool the features each landmark sees (None: all) -> {alpha: W (L, P + 1, 3)}: zero for
    the features a landmark does not see, NaN rows for landmarks not in `landmarks` or seen in fewer than 2
    frames."""
    features = np.asarray(features, np.float64)
    delta = np.asarray(delta, np.float64)
    visible = np.asarray(mask, bool) & np.isfinite(delta).all(-1)
    n_frames, n_features = features.shape
    columns = None if columns is None else np.asarray(columns, bool)
    out = {a: np.full((delta.shape[1], n_features + 1, 3), np.nan) for a in alphas}
    for group in _groups(visible, np.asarray(landmarks, np.int64), columns):
        frames = np.flatnonzero(visible[:, group[0]])
        if len(frames) < 2:
            continue
        seen = np.arange(n_features) if columns is None else np.flatnonzero(columns[group[0]])
        x = features[frames][:, seen]
        y = delta[frames][:, group].reshape(len(frames), -1)  # (T_g, 3 |group|)
        x_mean, y_mean = x.mean(0), y.mean(0)
        xc, yc = x - x_mean, y - y_mean
        values, vectors = np.linalg.eigh(xc.T @ xc)
        projected = vectors.T @ (xc.T @ yc)
        for a in alphas:
            w = vectors @ (projected / (np.maximum(values, 0.0) + a)[:, None])  # (|seen|, 3 |group|)
            full = np.zeros((n_features + 1, 3 * len(group)))
            full[seen] = w
            full[n_features] = y_mean - x_mean @ w
            out[a][group] = full.reshape(n_features + 1, len(group), 3).transpose(1, 0, 2)
    return out


def landmark_predictions(coefficients: np.ndarray, features: np.ndarray) -> np.ndarray:
    """W (L, P + 1, 3), features (T, P) -> predicted canonical residuals (T, L, 3)."""
    x = np.concatenate([np.asarray(features, np.float64), np.ones((len(features), 1))], axis=1)
    return np.einsum("tp,lpd->tld", x, coefficients)


def mean_marker_error_mm(predicted: np.ndarray, delta: np.ndarray, mask: np.ndarray, landmarks) -> float:
    """Mean Euclidean error (mm) over the visible observations of `landmarks` with a prediction."""
    landmarks = np.asarray(landmarks, np.int64)
    error = np.linalg.norm(predicted[:, landmarks] - delta[:, landmarks], axis=-1)
    counted = np.asarray(mask, bool)[:, landmarks] & np.isfinite(error)
    return float(error[counted].mean() * 1000.0) if counted.any() else float("nan")


def validation_blocks(n_frames: int, block: int = BLOCK_FRAMES) -> np.ndarray:
    """(T,) bool: every fifth block of `block` consecutive frames, the frames that choose alpha when no
    validation data are given."""
    return (np.arange(n_frames) // block) % 5 == 4


def fit_landmarks(features, delta, mask, landmarks, validation=None, alphas=ALPHAS, columns=None) -> LinearFit:
    """Step 1 with alpha chosen on `validation` = (features, delta, mask) or on `validation_blocks`; columns
    (L, P) bool as in ridge_coefficients."""
    features = np.asarray(features, np.float64)
    delta = np.asarray(delta, np.float64)
    mask = np.asarray(mask, bool)
    if validation is None:
        held = validation_blocks(len(features))
        if held.all() or not held.any():
            held = np.zeros(len(features), bool)
            held[len(features) // 2:] = True  # too short for blocks: the second half chooses
        fits = ridge_coefficients(features[~held], delta[~held], mask[~held], landmarks, alphas, columns)
        check = (features[held], delta[held], mask[held])
    else:
        fits = ridge_coefficients(features, delta, mask, landmarks, alphas, columns)
        check = tuple(np.asarray(v, np.float64 if k < 2 else bool) for k, v in enumerate(validation))
    errors = {a: mean_marker_error_mm(landmark_predictions(w, check[0]), check[1], check[2], landmarks)
              for a, w in fits.items()}
    finite = {a: e for a, e in errors.items() if np.isfinite(e)}
    alpha = min(finite, key=finite.get) if finite else float(alphas[len(alphas) // 2])
    if validation is None:
        fits = ridge_coefficients(features, delta, mask, landmarks, (alpha,), columns)
    return LinearFit(fits[alpha], alpha, errors)


def control_coefficients(fit: LinearFit, interpolation, basis, landmarks) -> np.ndarray:
    """Step 2: landmark coefficients -> control coefficients C (K, P + 1, 3).

    interpolation: scipy (L, N) barycentric interpolation of the landmarks; basis: scipy (N, K); landmarks:
    the fitted landmarks. C = argmin ||G C - W||^2 + 1e-9 tr(G^T G)/K ||C||^2 over the landmarks with a fit,
    G = (A B)[landmarks] (the small ridge only steadies controls that no landmark sees)."""
    landmarks = np.asarray(landmarks, np.int64)
    fitted = landmarks[np.isfinite(fit.coefficients[landmarks]).all(axis=(1, 2))]
    g = np.asarray((interpolation @ basis)[fitted].todense())  # (S, K)
    w = fit.coefficients[fitted].reshape(len(fitted), -1)
    normal = g.T @ g
    normal[np.diag_indices_from(normal)] += 1e-9 * np.trace(normal) / max(1, normal.shape[0])
    solution = np.linalg.solve(normal, g.T @ w)
    return solution.reshape(g.shape[1], *fit.coefficients.shape[1:])


def read_source(source):
    """A ResidualSource -> (features (T, P), delta (T, L, 3), mask (T, L)), its chunks in order."""
    chunks = [source.read_chunk(i) for i in range(len(source.chunk_lengths()))]
    return (np.concatenate([c.features for c in chunks]), np.concatenate([c.delta for c in chunks]),
            np.concatenate([c.mask for c in chunks]))


def fit_linear_model(model, data_source, canonical: dict, landmarks, validation_source=None,
                     joint_levels: int | None = JOINT_LEVELS) -> dict:
    """Fit the linear pose correctives of `model` (a SomaModel with an output basis) in closed form, in place.

    Architecture "linear": the muscle network's map itself; mlp / unet with a linear path: that path (the
    network's start, see networks.py). The muscle network gets B's control coefficients C (in the heads'
    centimetres), the skin residual's linear part stays zero. joint_levels: `local_feature_columns`' levels
    (None: the global regression). Returns the record for the model folder: the
    chosen alpha, the validation error (mm) of every alpha tried, what chose it."""
    import torch

    from soma_cli.model.networks import OUTPUT_UNIT_M

    if not model.n_controls:
        raise ValueError("fit_linear_model needs a SomaModel with an output basis")
    targets = [(network.head if network.architecture == "linear" else network.linear)
               for network in (model.muscle, model.skin_residual)]
    if targets[0] is None:
        raise ValueError("fit_linear_model needs a linear model or a network with a linear path")
    features, delta, mask = read_source(data_source)
    validation = read_source(validation_source) if validation_source is not None else None
    interpolation, landmark_weights = landmark_skin_weights(canonical, model.n_vertices)
    columns = local_feature_columns(landmark_weights, canonical["joint_parents"], joint_levels)
    fit = fit_landmarks(features, delta, mask, landmarks, validation, columns=columns)
    coefficients = control_coefficients(fit, interpolation, model.basis_matrix(), landmarks)  # (K, P + 1, 3)
    k, n_features = coefficients.shape[0], coefficients.shape[1] - 1
    weight = coefficients[:, :n_features].transpose(0, 2, 1).reshape(3 * k, n_features) / OUTPUT_UNIT_M
    bias = coefficients[:, n_features].reshape(3 * k) / OUTPUT_UNIT_M
    muscle, skin = targets
    with torch.no_grad():
        muscle.weight.copy_(torch.as_tensor(weight, dtype=muscle.weight.dtype))
        muscle.bias.copy_(torch.as_tensor(bias, dtype=muscle.bias.dtype))
        skin.weight.zero_()
        skin.bias.zero_()
    return {"method": "closed-form ridge (soma_cli.model.linear_fit)", "alpha": fit.alpha,
            "joint_levels": joint_levels,
            "chosen_on": "validation" if validation is not None else f"every fifth block of {BLOCK_FRAMES} frames",
            "validation_mm_by_alpha": {f"{a:g}": (None if not np.isfinite(e) else round(float(e), 4))
                                       for a, e in fit.validation_mm.items()},
            "validation_marker_error_mm": float(fit.validation_mm[fit.alpha])
            if np.isfinite(fit.validation_mm[fit.alpha]) else None}
