"""Mesh operators on arrays: edges, areas, normals, the uniform Laplacian, Voronoi masses, prism volumes.

Functions marked *numpy or torch* accept either and return the same type (the loss functions of the model
call them on tensors; evaluation calls them on arrays).
"""

from __future__ import annotations

import math

import numpy as np


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


def _cross(a, b):
    if _is_torch(a):
        import torch

        return torch.linalg.cross(a, b, dim=-1)
    return np.cross(a, b)


def _norm(a):
    if _is_torch(a):
        import torch

        return torch.linalg.vector_norm(a, dim=-1)
    return np.linalg.norm(a, axis=-1)


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """Undirected edges of a triangle mesh: faces (F,3) -> (E,2) int64, each edge once, (min, max) sorted."""
    faces = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    return np.unique(e, axis=0)


def face_areas(vertices, faces):
    """Triangle areas: vertices (..., N, 3), faces (F,3) -> (..., F). *numpy or torch*."""
    v0, v1, v2 = vertices[..., faces[:, 0], :], vertices[..., faces[:, 1], :], vertices[..., faces[:, 2], :]
    return 0.5 * _norm(_cross(v1 - v0, v2 - v0))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals: (N,3), (F,3) -> (N,3). Isolated vertices get (0, 0, 0)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    v0, v1, v2 = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    fn = np.cross(v1 - v0, v2 - v0)  # length = 2 * area: the weighting comes for free
    # each face's normal added to its three corners (bincount: ~3x faster than np.add.at)
    corners = np.asarray(faces).T.reshape(-1)
    n = np.stack([np.bincount(corners, weights=np.tile(fn[:, d], 3), minlength=len(vertices)) for d in range(3)], axis=1)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def uniform_laplacian(faces: np.ndarray, n_vertices: int):
    """The uniform (graph) Laplacian L = D - A as a scipy CSR matrix (N, N), float64.

    (L x)_i = deg(i) x_i - sum_{j ~ i} x_j: positive semi-definite, L 1 = 0. The paper's E_smooth and E_bi
    use "the uniform discrete Laplacian"; its sign does not matter there (the energies are quadratic).
    """
    import scipy.sparse as sp

    e = unique_edges(faces)
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    adjacency = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
    degree = sp.diags(np.asarray(adjacency.sum(axis=1)).ravel())
    return (degree - adjacency).tocsr()


def voronoi_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Mixed Voronoi vertex areas (Meyer et al. 2003), the diagonal of the Voronoi mass matrix M: (N,).

    For a non-obtuse triangle each corner gets its Voronoi region (|e|^2 cot terms / 8); in an obtuse
    triangle the obtuse corner gets half the area and the other two a quarter each. Sums to the surface area.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    p = [V[F[:, k]] for k in range(3)]
    # edge opposite corner k: from corner k+1 to corner k+2
    e = [p[(k + 2) % 3] - p[(k + 1) % 3] for k in range(3)]
    sq = [np.einsum("ij,ij->i", ek, ek) for ek in e]
    double_area = np.linalg.norm(np.cross(p[1] - p[0], p[2] - p[0]), axis=1)
    area = 0.5 * double_area
    # cot of the angle at corner k = (a . b) / |a x b| with a, b the edges leaving corner k
    cot = []
    for k in range(3):
        a = p[(k + 1) % 3] - p[k]
        b = p[(k + 2) % 3] - p[k]
        cot.append(np.einsum("ij,ij->i", a, b) / np.maximum(double_area, 1e-300))
    # Voronoi part of corner k: (|edge k+1|^2 cot(angle k+1) + |edge k+2|^2 cot(angle k+2)) / 8,
    # where edge j is opposite corner j (both edges adjacent to corner k)
    voronoi = [(sq[(k + 1) % 3] * cot[(k + 1) % 3] + sq[(k + 2) % 3] * cot[(k + 2) % 3]) / 8.0 for k in range(3)]
    obtuse_at = [cot[k] < 0 for k in range(3)]
    any_obtuse = obtuse_at[0] | obtuse_at[1] | obtuse_at[2]
    out = np.zeros(len(V))
    for k in range(3):
        share = np.where(any_obtuse, np.where(obtuse_at[k], area / 2.0, area / 4.0), voronoi[k])
        np.add.at(out, F[:, k], share)
    return out


_GL_XI = ((1.0 - math.sqrt(1.0 / 3.0)) / 2.0, (1.0 + math.sqrt(1.0 / 3.0)) / 2.0)


def prism_volume(outer, inner):
    """Signed volume of the prisms between two layers of the same topology. *numpy or torch*.

    outer, inner: (..., F, 3, 3) triangle corners (x1, x2, x3) and (x4, x5, x6) of each prism.
    The supplementary's shape function x = xi (a x1 + b x2 + g x3) + (1 - xi)(a x4 + b x5 + g x6) has a
    Jacobian determinant that is linear in (a, b) and quadratic in xi, so one triangle node (1/3, 1/3) and
    two Gauss-Legendre nodes in xi integrate it exactly: V = (det J(w1) + det J(w2)) / 4.
    The volume is positive when the inner triangle lies beneath the outer one, against the outer
    triangle's normal (counter-clockwise corners seen from outside): an inverted (crossed) prism is negative.
    """
    return _gauss_legendre_volume([[layer[..., k, c] for c in range(3)] for layer in (outer, inner) for k in range(3)])


def layer_prism_volumes(outer_vertices, inner_vertices, faces):
    """Prism volumes between two layers sharing `faces`: (..., N, 3), (..., N, 3), (F, 3) -> (..., F).
    *numpy or torch*; `prism_volume`'s rule. On arrays it is evaluated on per-coordinate (..., F) gathers
    rather than (..., F, 3, 3) corner blocks: the same arithmetic, ~4x faster (soma eval runs it on every
    frame of two layer pairs)."""
    if _is_torch(outer_vertices):
        return prism_volume(outer_vertices[..., faces, :], inner_vertices[..., faces, :])
    faces = np.asarray(faces, dtype=np.int64)
    return _gauss_legendre_volume([[np.take(layer[..., c], faces[:, k], axis=-1) for c in range(3)]
                                   for layer in (np.asarray(outer_vertices), np.asarray(inner_vertices))
                                   for k in range(3)])


def _gauss_legendre_volume(x):
    """`prism_volume`'s rule on x[k][c], coordinate c of prism corner k (0-2 outer, 3-5 inner), each (..., F)."""
    x1, x2, x3, x4, x5, x6 = x
    d_xi = [(x1[c] + x2[c] + x3[c] - x4[c] - x5[c] - x6[c]) / 3.0 for c in range(3)]  # dx/dxi at a = b = 1/3
    total = 0.0
    for xi in _GL_XI:
        a = [xi * (x1[c] - x3[c]) + (1.0 - xi) * (x4[c] - x6[c]) for c in range(3)]
        b = [xi * (x2[c] - x3[c]) + (1.0 - xi) * (x5[c] - x6[c]) for c in range(3)]
        total = total + (d_xi[0] * (a[1] * b[2] - a[2] * b[1]) + d_xi[1] * (a[2] * b[0] - a[0] * b[2])
                         + d_xi[2] * (a[0] * b[1] - a[1] * b[0]))
    return total / 4.0
