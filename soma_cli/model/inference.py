"""Running a trained SomaModel on a motion (paper section 4.1; supplementary "Individual Muscle Deformation").

Symbols: T frames, P pose features, N vertices per layer, J joints, Nm individual-muscle vertices.

For each frame, from the canonical layers S_bind, M_bind, B_bind and skin weights W:
    D_musc, D_res = model(r*)                      canonical displacements
    skin   = LBS(S_bind + D_musc + D_res)          (D_skin = D_musc + D_res)
    muscle = LBS(M_bind + D_musc)
    bone   = LBS(B_bind)
and, when the template has individual muscles bound to the muscle layer (vertex u bound to the muscle-layer
triangle (k1, k2, k3) with barycentric coordinates b):
    u~ = u + sum_j b_j D_musc(v_kj)                the supplementary's transfer equation
    muscles = LBS_m(u~)
LBS_m uses, for each individual-muscle vertex, the barycentric interpolation sum_j b_j W(v_kj) of the
skin weights of its bound triangle: the layers share one rig (paper section 4), and interpolating in the
triangle that carries the displacement keeps each muscle vertex moving with the surface patch it follows.

Work is done `batch_size` frames at a time (`predict_batches`), so a command can stream a long motion
into a predictions store with bounded memory. Speed: each layer is one linear_blend_skinning call, so the
same blended transforms are computed three times per frame (the skinning costs ~2/3 of a frame at
N = 13,380, J = 31); lbs.py keeps its blend private.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np
import torch

from soma_cli.body.lbs import linear_blend_skinning
from soma_cli.model.networks import skin_displacement

PREDICTION_BATCH = 128
LAYER_KEYS = ("d_musc", "d_res", "skin", "muscle", "bone")


def has_individual_muscles(canonical: dict) -> bool:
    return all(k in canonical for k in ("muscle_vertices", "muscle_bind_face", "muscle_bind_bary")) and \
        np.asarray(canonical["muscle_vertices"]).shape[0] > 0


def muscle_binding(canonical: dict):
    """Individual-muscle binding from canonical arrays -> (rest vertices u (Nm, 3), bound triangle vertex
    indices (Nm, 3), barycentric coordinates (Nm, 3), LBS weights (Nm, J)), all numpy."""
    faces = np.asarray(canonical["faces"], dtype=np.int64)
    corners = faces[np.asarray(canonical["muscle_bind_face"], dtype=np.int64)]
    bary = np.asarray(canonical["muscle_bind_bary"], dtype=np.float64)
    skin_weights = np.asarray(canonical["skin_weights"], dtype=np.float64)
    weights = np.einsum("mk,mkj->mj", bary, skin_weights[corners])
    return np.asarray(canonical["muscle_vertices"], np.float64), corners, bary, weights


class _Template:
    """The canonical arrays as tensors on the inference device."""

    def __init__(self, canonical: dict, device, with_muscles: bool):
        def tensor(x, dtype=torch.float32):
            return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)

        self.skin = tensor(canonical["skin"])
        self.muscle = tensor(canonical["muscle"])
        self.bone = tensor(canonical["bone"])
        self.weights = tensor(canonical["skin_weights"])
        self.with_muscles = with_muscles
        if with_muscles:
            rest, corners, bary, weights = muscle_binding(canonical)
            self.muscle_rest = tensor(rest)
            self.muscle_corners = tensor(corners, torch.long)
            self.muscle_bary = tensor(bary)
            self.muscle_weights = tensor(weights)


def predict_batches(model, features, transforms, canonical: dict, *, batch_size: int = PREDICTION_BATCH,
                    device="cpu", muscles: bool | None = None) -> Iterator[tuple[slice, dict]]:
    """Yield (frame slice, outputs) per batch of frames; outputs are float32 numpy arrays d_musc, d_res,
    skin, muscle, bone (t, N, 3), and muscles (t, Nm, 3) when `muscles` (default: when the template has
    individual muscles).

    features: (T, P) pose features; transforms: (T, J, 4, 4) joint transforms relative to the bind pose
    (metres); canonical: canonical-store arrays (skin, muscle, bone, faces, skin_weights, and the
    muscle_* binding arrays for individual muscles).
    """
    features = np.asarray(features)
    transforms = np.asarray(transforms)
    if features.ndim != 2 or features.shape[1] != model.n_features:
        raise ValueError(f"features must be (T, {model.n_features}), got {features.shape}")
    n_joints = np.asarray(canonical["skin_weights"]).shape[1]
    if transforms.shape != (features.shape[0], n_joints, 4, 4):
        raise ValueError(f"transforms must be ({features.shape[0]}, {n_joints}, 4, 4), got {transforms.shape}")
    if np.asarray(canonical["skin"]).shape[0] != model.n_vertices:
        raise ValueError(f"the template has {np.asarray(canonical['skin']).shape[0]} vertices, the model "
                         f"{model.n_vertices}")
    with_muscles = has_individual_muscles(canonical) if muscles is None else bool(muscles)
    template = _Template(canonical, device, with_muscles)
    model.eval()
    with torch.inference_mode():
        for start in range(0, features.shape[0], batch_size):
            frames = slice(start, min(start + batch_size, features.shape[0]))
            r = torch.as_tensor(features[frames], dtype=torch.float32, device=device)
            pose = torch.as_tensor(transforms[frames], dtype=torch.float32, device=device)
            d_musc, d_res = model(r)
            skin = template.skin + skin_displacement(d_musc, d_res)
            out = {"d_musc": d_musc, "d_res": d_res,
                   "skin": linear_blend_skinning(skin, template.weights, pose),
                   "muscle": linear_blend_skinning(template.muscle + d_musc, template.weights, pose),
                   "bone": linear_blend_skinning(template.bone, template.weights, pose)}
            if with_muscles:
                carried = (d_musc[:, template.muscle_corners] * template.muscle_bary[None, :, :, None]).sum(2)
                out["muscles"] = linear_blend_skinning(template.muscle_rest + carried, template.muscle_weights, pose)
            yield frames, {k: np.ascontiguousarray(v.cpu().numpy()) for k, v in out.items()}


def predict(model, features, transforms, canonical: dict, *, batch_size: int = PREDICTION_BATCH, device="cpu",
            muscles: bool | None = None) -> dict[str, np.ndarray]:
    """All frames at once: the outputs of `predict_batches` concatenated over time ((T, N, 3) each)."""
    parts: dict[str, list] = {}
    for _, out in predict_batches(model, features, transforms, canonical, batch_size=batch_size, device=device,
                                  muscles=muscles):
        for k, v in out.items():
            parts.setdefault(k, []).append(v)
    if not parts:
        n = np.asarray(canonical["skin"]).shape[0]
        empty = {k: np.zeros((0, n, 3), np.float32) for k in LAYER_KEYS}
        if has_individual_muscles(canonical) if muscles is None else muscles:
            empty["muscles"] = np.zeros((0, np.asarray(canonical["muscle_vertices"]).shape[0], 3), np.float32)
        return empty
    return {k: np.concatenate(v) for k, v in parts.items()}
