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
into a predictions store with bounded memory. Speed (`posed_layers`; benchmarks/infer_speed.py): the three
layers share one rig, so the blended transforms sum_j w_j [R_j t_j] are computed once per frame for all of
them, one (12, J) @ (J, N) matrix product per frame, and applied coordinate-major ((frames, 3, N)
buffers: every elementwise step runs over N contiguous floats; on (frames, N, 3) memory the same steps run
~7x slower), LBS_CHUNK frames at a time so that the chunk's blended transforms stay in cache. The two output
layers of the networks dominate what is left.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np
import torch

from soma_cli.model.networks import skin_displacement

PREDICTION_BATCH = 128
LBS_CHUNK = 16  # frames per blended-transform chunk on a CPU: (16, 12, N) floats, ~9 MB at N = 12,262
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


def posed_layers(transforms, weights, layers, chunk: int | None = None) -> list:
    """Eq. (LBS) of several point sets on one rig, the blended transforms computed once for all of them.

    transforms: (T, J, 4, 4) relative to the bind pose; weights: (N, J); layers: a sequence of
    (rest (N, 3), displacement (T, N, 3) or None) -> a list of (T, N, 3) float32 tensors, one per layer,
    sum_j w_j (R_j (rest + displacement) + t_j). Tensors (float32, on the transforms' device) or arrays.
    chunk: frames blended at a time (default LBS_CHUNK on a CPU, all frames elsewhere).

    Per frame, A[k, i, n] = sum_j T[j, i, k] w[n, j] (k = 0..2 the rotation columns, 3 the translation) is
    one (12, J) @ (J, N) product (on a CPU: the same product whatever the chunk or batch, so a frame's
    result does not depend on the frames it came with), and posed[i, n] = A[3, i, n] + sum_k A[k, i, n] p[k, n]
    three fused multiply-adds over coordinate-major buffers, a chunk of frames at a time.
    """
    transforms = torch.as_tensor(transforms, dtype=torch.float32)
    device = transforms.device
    weights = torch.as_tensor(weights, dtype=torch.float32, device=device)
    if transforms.ndim != 4 or weights.ndim != 2 or tuple(transforms.shape[1:]) != (weights.shape[1], 4, 4):
        raise ValueError(f"transforms (T, J, 4, 4) and weights (N, J) do not agree: {tuple(transforms.shape)}, "
                         f"{tuple(weights.shape)}")
    n_frames, n_joints, n_points = int(transforms.shape[0]), int(transforms.shape[1]), int(weights.shape[0])
    on_cpu = device.type == "cpu"
    if chunk is None:
        chunk = LBS_CHUNK if on_cpu else max(1, n_frames)
    weights_t = weights.T.contiguous()  # (J, N)
    # (T, 12, J): [f, 3 k + i, j] = T[f, j, i, k]
    columns = transforms[:, :, :3, :].permute(0, 3, 2, 1).reshape(n_frames, 12, n_joints)
    rests, displacements, outputs = [], [], []
    for rest, displacement in layers:
        rest = torch.as_tensor(rest, dtype=torch.float32, device=device)
        if rest.shape != (n_points, 3):
            raise ValueError(f"rest points must be ({n_points}, 3), got {tuple(rest.shape)}")
        if displacement is not None:
            displacement = torch.as_tensor(displacement, dtype=torch.float32, device=device)
            if displacement.shape != (n_frames, n_points, 3):
                raise ValueError(f"displacements must be ({n_frames}, {n_points}, 3), got {tuple(displacement.shape)}")
        rests.append(rest.T.contiguous())  # (3, N)
        displacements.append(displacement)
        outputs.append(torch.empty((n_frames, n_points, 3), dtype=torch.float32, device=device))
    points = torch.empty((min(chunk, n_frames), 3, n_points), dtype=torch.float32, device=device)
    posed = torch.empty_like(points)
    blended = torch.empty((min(chunk, n_frames), 12, n_points), dtype=torch.float32, device=device)
    for start in range(0, n_frames, chunk):
        stop = min(start + chunk, n_frames)
        count = stop - start
        if on_cpu:  # a frame at a time: faster than one (12 count, J) product here, and batch-independent
            for f in range(count):
                torch.mm(columns[start + f], weights_t, out=blended[f])
        else:
            torch.matmul(columns[start:stop], weights_t, out=blended[:count])
        a = blended[:count].view(count, 4, 3, n_points)
        for rest, displacement, output in zip(rests, displacements, outputs):
            if displacement is None:
                p = rest[None]  # (1, 3, N), the same for every frame
            else:
                p = torch.add(rest, displacement[start:stop].transpose(1, 2), out=points[:count])
            result = torch.addcmul(a[:, 3], a[:, 0], p[:, 0:1], out=posed[:count])
            result.addcmul_(a[:, 1], p[:, 1:2]).addcmul_(a[:, 2], p[:, 2:3])
            output[start:stop].copy_(result.transpose(1, 2))
    return outputs


class _Template:
    """The canonical arrays as float32 tensors on the inference device."""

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
    """Yield (frame slice, outputs) per batch of frames; outputs are float32 C-contiguous numpy arrays d_musc,
    d_res, skin, muscle, bone (t, N, 3), and muscles (t, Nm, 3) when `muscles` (default: when the template has
    individual muscles). Every batch has arrays of its own (a consumer may keep them).

    features: (T, P) pose features; transforms: (T, J, 4, 4) joint transforms relative to the bind pose
    (metres); canonical: canonical-store arrays (skin, muscle, bone, faces, skin_weights, and the
    muscle_* binding arrays for individual muscles). Runs under torch.inference_mode with the caller's
    torch thread count.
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
            skin, muscle, bone = posed_layers(pose, template.weights, [
                (template.skin, skin_displacement(d_musc, d_res)), (template.muscle, d_musc), (template.bone, None)])
            out = {"d_musc": d_musc, "d_res": d_res, "skin": skin, "muscle": muscle, "bone": bone}
            if with_muscles:
                carried = (d_musc[:, template.muscle_corners] * template.muscle_bary[None, :, :, None]).sum(2)
                out["muscles"], = posed_layers(pose, template.muscle_weights, [(template.muscle_rest, carried)])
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
