"""The canonical template: landmarks bound to the skin, landmarks -> individual muscles, muscles -> muscle layer.

Paper sections 3.2-3.3 and the supplementary's "Individual Muscle Deformation":
- p_bind: each marker corner of the annotation is placed on the bind skin S_bind by the triangle that holds
  it in the texture atlas and its barycentrics, p_k = l1 v_a + l2 v_b + l3 v_c (`bind_landmarks`); its
  skinning weights are the same barycentric blend of the skin weights.
- phi(p_k) = m: a ray from p_k along the negative normal of its skin triangle; the first individual muscle
  it hits is the landmark's muscle (`marker_muscle_map`).
- Every vertex u of the individual muscles is bound to its closest triangle on the muscle layer M_bind,
  u_proj = sum_j b_j v_kj (`bind_muscle_vertices`), and follows the layer's canonical displacement:
  u~ = u + sum_j b_j D_musc(v_kj) (`transfer_muscle_displacement`).
- The three layers share one topology and nest without inverted prisms (`check_layers`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from soma_cli.anatomy.atlas import (DEFAULT_SNAP_PX, atlas_corners_to_surface, closest_points_on_mesh, listed,
                                    marker_label, surface_points, unit_face_normals, upright_markers)
from soma_cli.errors import InputError


@dataclass(frozen=True)
class LandmarkBinding:
    """Landmarks (L = 4 M, k = 4 m + c) bound to the bind skin; rows of markers not annotated are unbound.

    face: (L,) int64 skin face, -1 = not bound. bary: (L, 3) float64 barycentrics in it (NaN).
    p_bind: (L, 3) float64 positions on the skin (metres; NaN). weights: (L, J) float64 LBS weights (NaN).
    normal: (L, 3) float64 unit outward normal of the skin face (NaN): the ray direction of
    `marker_muscle_map` is its negative.
    """

    face: np.ndarray
    bary: np.ndarray
    p_bind: np.ndarray
    weights: np.ndarray
    normal: np.ndarray


def _labels(suit_markers, n_markers: int):
    if suit_markers is None:
        return [f"#{m}" for m in range(n_markers)]
    suit_markers = np.asarray(suit_markers).reshape(-1, 2)
    return [marker_label(i, j) for i, j in suit_markers]


def bind_landmarks(corners_px, corner_uv, width: int, height: int, skin_vertices, faces, skin_weights,
                   suit_markers=None, snap_px: float = DEFAULT_SNAP_PX, source: str = "annotation") -> LandmarkBinding:
    """Marker corners in the atlas -> landmarks on the bind skin with their skinning weights.

    corners_px (M, 4, 2) atlas pixels in suit order, a NaN row for a marker not annotated
    (`soma_cli.anatomy.atlas.suit_corners`); corner_uv (F, 3, 2), width, height the atlas;
    skin_vertices (N, 3) metres, faces (F, 3), skin_weights (N, J); suit_markers (M, 2) (id, instance)
    names the markers in messages -> LandmarkBinding with L = 4 M rows.

    1. Corners -> (face, bary) (`atlas_corners_to_surface`: exact inside a UV triangle; just beyond a
       chart border, the border triangle's plane continued and projected back onto the mesh).
    2. p_bind = sum_i bary_i v_i; weights = sum_i bary_i W(v_i) (rows sum to 1 when the skin weights'
       rows do; they are not renormalised, so bad weights stay visible).
    3. Checks, each an InputError listing the markers: a marker with some corners but not four; a
       corner farther than `snap_px` from every UV triangle; a marker whose corners turn the wrong way
       on the surface (`upright_markers`: mirrored corner order).
    """
    corners_px = np.asarray(corners_px, dtype=np.float64)
    if corners_px.ndim != 3 or corners_px.shape[1:] != (4, 2):
        raise InputError(f"{source}: marker corners must be (M, 4, 2), got {corners_px.shape}")
    skin_vertices = np.asarray(skin_vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    skin_weights = np.asarray(skin_weights, dtype=np.float64)
    if skin_weights.ndim != 2 or len(skin_weights) != len(skin_vertices):
        raise InputError(f"{source}: skin weights must be (N, J) with N = {len(skin_vertices)} skin vertices, "
                         f"got {skin_weights.shape}")
    n_markers = len(corners_px)
    labels = _labels(suit_markers, n_markers)

    given = np.isfinite(corners_px).all(axis=2)                                   # (M, 4)
    partial = given.any(axis=1) & ~given.all(axis=1)
    if partial.any():
        raise InputError(f"{source}: markers {listed(labels[m] for m in np.flatnonzero(partial))} have "
                         "fewer than 4 corners; each marker needs exactly 4")
    annotated = given.all(axis=1)

    # 1. corners -> surface
    face, bary = atlas_corners_to_surface(corners_px, corner_uv, width, height, skin_vertices, faces, snap_px)
    off = annotated[:, None] & (face < 0)
    if off.any():
        rows, corner = np.nonzero(off)
        what = [f"{labels[m]} corner {c} at ({corners_px[m, c, 0]:.1f}, {corners_px[m, c, 1]:.1f})"
                for m, c in zip(rows, corner)]
        raise InputError(f"{source}: {len(what)} corners lie more than {snap_px:g} px from every UV triangle "
                         f"of the skin mesh: {listed(what)}; move them onto the texture")

    # 2. positions, normals, weights
    face_flat = np.where(np.repeat(annotated, 4), face.reshape(-1), -1)
    bary_flat = np.where(face_flat[:, None] >= 0, bary.reshape(-1, 3), np.nan)
    p_bind = surface_points(skin_vertices, faces, face_flat, bary_flat)
    normal = np.full((len(face_flat), 3), np.nan)
    bound = face_flat >= 0
    normal[bound] = unit_face_normals(skin_vertices, faces)[face_flat[bound]]
    weights = np.full((len(face_flat), skin_weights.shape[1]), np.nan)
    weights[bound] = np.einsum("lk,lkj->lj", bary_flat[bound], skin_weights[faces[face_flat[bound]]])

    # 3. orientation on the surface
    rows = np.flatnonzero(annotated)
    upright = upright_markers(p_bind.reshape(n_markers, 4, 3)[rows], normal.reshape(n_markers, 4, 3)[rows].sum(axis=1))
    if not upright.all():
        raise InputError(f"{source}: markers {listed(labels[m] for m in rows[~upright])} have their corners in "
                         "mirrored order on the surface; give them as top-left, top-right, bottom-right, "
                         "bottom-left of the marker image")
    return LandmarkBinding(face_flat, bary_flat, p_bind, weights, normal)


def marker_muscle_map(p_bind, normals, muscles, barrier=None, max_distance: float = np.inf) -> tuple[np.ndarray, int]:
    """phi(p_k): the individual muscle under each landmark (paper 3.3).

    p_bind (L, 3), normals (L, 3) outward normals of the landmarks' skin triangles, muscles: a list of
    (vertices (Nk, 3), faces (Fk, 3)), barrier: optional (vertices, faces) -> muscle_of (L,) int64
    (index into `muscles`, -1 = none), n_none: how many bound landmarks (finite p_bind and normal) have
    no muscle.

    One ray per landmark from p_k along -n_k, all muscles in one open3d RaycastingScene (geometry ids
    -> muscle index); the first surface hit at alpha > 0 names the muscle. The paper bounds nothing;
    `max_distance` (metres) and `barrier` (e.g. the bone layer: a ray reaching it before any muscle
    has none, instead of crossing the body to a muscle on the far side) are optional limits.
    """
    from soma_cli.runtime.imports import import_open3d

    p_bind = np.asarray(p_bind, dtype=np.float64).reshape(-1, 3)
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    if normals.shape != p_bind.shape:
        raise InputError(f"marker_muscle_map: p_bind {p_bind.shape} and normals {normals.shape} differ")
    muscle_of = np.full(len(p_bind), -1, dtype=np.int64)
    length = np.linalg.norm(normals, axis=1)
    valid = np.flatnonzero(np.isfinite(p_bind).all(axis=1) & np.isfinite(length) & (length > 0))
    if len(valid) == 0 or len(muscles) == 0:
        return muscle_of, int(len(valid))
    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    meshes = list(muscles) + ([barrier] if barrier is not None else [])
    geometry = []
    for vertices, faces in meshes:
        geometry.append(scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32))))
    index_of = np.full(max(geometry) + 1, -1, dtype=np.int64)
    index_of[np.asarray(geometry[:len(muscles)], dtype=np.int64)] = np.arange(len(muscles))
    direction = -normals[valid] / length[valid, None]
    rays = np.concatenate([p_bind[valid], direction], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    t_hit = hit["t_hit"].numpy().astype(np.float64)
    found = (gid != int(scene.INVALID_ID)) & (gid < len(index_of)) & (t_hit <= max_distance)
    muscle_of[valid[found]] = index_of[gid[found]]
    return muscle_of, int((muscle_of[valid] < 0).sum())


def bind_muscle_vertices(muscle_layer_vertices, faces, muscle_vertices) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Anchor every individual-muscle vertex to its closest triangle of the muscle layer (supplementary).

    muscle_layer_vertices (N, 3), faces (F, 3), muscle_vertices (Nm, 3) -> face (Nm,) int64,
    bary (Nm, 3) float64 (>= 0, sum 1), offset (Nm, 3) float64 = u - u_proj, u_proj = sum_j b_j v_kj.
    Closest points by `closest_points_on_mesh` (open3d picks the triangle, float64 barycentrics), so a
    vertex lying on the layer gets offset 0 up to rounding. ~2 s for 320,000 vertices on 47,500 faces.
    """
    muscle_vertices = np.asarray(muscle_vertices, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(muscle_vertices).all():
        raise InputError("individual muscles: vertices must be finite numbers")
    face, bary = closest_points_on_mesh(muscle_layer_vertices, faces, muscle_vertices)
    projected = surface_points(muscle_layer_vertices, faces, face, bary)
    return face, bary, muscle_vertices - projected


def transfer_muscle_displacement(face, bary, d_musc, faces):
    """The individual muscles' displacement from the muscle layer's: sum_j b_j D_musc(v_kj).

    face (Nm,), bary (Nm, 3) from `bind_muscle_vertices`, d_musc (..., N, 3) canonical muscle-layer
    displacements (e.g. (T, N, 3)), faces (F, 3) -> (..., Nm, 3); the posed canonical muscle vertices
    are u + this (supplementary, "Individual Muscle Deformation"). *numpy or torch* (d_musc decides;
    the result has its dtype).
    """
    corners = np.asarray(faces, dtype=np.int64)[np.asarray(face, dtype=np.int64)]          # (Nm, 3)
    bary = np.asarray(bary, dtype=np.float64)
    if type(d_musc).__module__.startswith("torch"):
        import torch

        index = torch.as_tensor(corners, device=d_musc.device)
        weights = torch.as_tensor(bary, dtype=d_musc.dtype, device=d_musc.device)
        out = d_musc[..., index[:, 0], :] * weights[:, 0:1]
        for j in (1, 2):
            out = out + d_musc[..., index[:, j], :] * weights[:, j:j + 1]
        return out
    d_musc = np.asarray(d_musc)
    weights = bary.astype(d_musc.dtype if np.issubdtype(d_musc.dtype, np.floating) else np.float64)
    # one corner at a time: never a (..., Nm, 3, 3) temporary
    out = d_musc[..., corners[:, 0], :] * weights[:, 0:1]
    for j in (1, 2):
        out += d_musc[..., corners[:, j], :] * weights[:, j:j + 1]
    return out


def check_layers(skin, muscle, bone, faces, names: tuple[str, str, str] = ("skin", "muscle", "bone")):
    """The three layers share one topology and nest: skin over muscle over bone (paper 3.3).

    skin, muscle, bone (N, 3) metres, faces (F, 3) -> rest prism volumes (skin->muscle (F,),
    muscle->bone (F,)) in m^3, float64, all > 0.
    InputError (naming the layers by `names`, e.g. their file names) when a layer is not (N, 3) of
    finite numbers, the vertex counts differ, a face index is out of range, or a prism between two
    layers is inverted or flat (`soma_cli.geometry.mesh_ops.layer_prism_volumes` <= 0: the inner
    triangle does not lie beneath the outer one), with the count and the first faces.
    """
    from soma_cli.geometry.mesh_ops import layer_prism_volumes

    layers = []
    for name, layer in zip(names, (skin, muscle, bone)):
        layer = np.asarray(layer, dtype=np.float64)
        if layer.ndim != 2 or layer.shape[1] != 3:
            raise InputError(f"{name}: vertices must be (N, 3), got {layer.shape}")
        if not np.isfinite(layer).all():
            raise InputError(f"{name}: vertices must be finite numbers")
        layers.append(layer)
    counts = [len(layer) for layer in layers]
    if len(set(counts)) > 1:
        raise InputError("layers must share one topology: "
                         + ", ".join(f"{n} has {c} vertices" for n, c in zip(names, counts)))
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise InputError(f"{names[0]}: faces must be (F, 3) integers, got {faces.shape} {faces.dtype}")
    if len(faces) and (faces.min() < 0 or faces.max() >= counts[0]):
        raise InputError(f"{names[0]}: face indices must lie in 0..{counts[0] - 1}, found {faces.min()}..{faces.max()}")
    faces = faces.astype(np.int64)
    volumes = []
    for outer, inner in ((0, 1), (1, 2)):
        volume = layer_prism_volumes(layers[outer], layers[inner], faces)
        bad = np.flatnonzero(~(volume > 0))
        if len(bad):
            raise InputError(f"{names[outer]} -> {names[inner]}: {len(bad)} of {len(faces)} prisms are inverted or "
                             f"flat (volume <= 0), first at faces {', '.join(map(str, bad[:5]))}; the {names[inner]} "
                             f"layer must lie beneath the {names[outer]} everywhere")
        volumes.append(volume)
    return volumes[0], volumes[1]
