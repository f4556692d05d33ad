"""SOMA's training energies (paper sections 4.2-4.3, supplementary "Loss Formulation" and "Prism Volume").

    E_total = lambda_data E_data + sum over layers l in {M, S} of
              lambda_smooth^l E_smooth^l + lambda_bi^l E_bi^l + lambda_stretch^l E_stretch^l
              + lambda_tang^l E_tang^l + lambda_vol^l E_vol^l
              [+ lambda_mag E_mag^S: soma's addition, the layer split; see `magnitude_energy`]

Symbols: B frames, N vertices per layer, L landmarks, E edges, F faces, J joints. D_M = D_musc and
D_S = D_res (the paper's shorthand) are the canonical displacement fields, D_skin = D_musc + D_res.

Each energy below is one function, evaluated per frame: it returns (B,), and the objective averages over
the batch. The functions are pure torch and differentiable; they take tensors of one dtype and device.

Layout: fields are vertex-major, (N, 3, B) = (vertex, coordinate, frame) (`vertex_major` makes that view of
a (B, N, 3) tensor; the networks' training output is stored that way, so the view is free). Every linear
map of a field over the mesh (the Laplacian, edge vectors, marker interpolation, prism corner differences)
is a sparse matrix built once per template (`SparseOperator`), applied to the (N, 3B) matrix: no gathers,
and the per-frame arithmetic runs over contiguous frames. On this CPU that is 3-5x faster than gathering
(B, F, 3, 3) corner arrays, whose backward passes dominate a training step at 13k vertices. The edge
vectors and the prism pieces come out coordinate-major, (3, E, B) and (3, F, B) (`coordinate_major`), so
their per-element products run over contiguous blocks; the two costliest energies, E_vol and E_stretch,
have their gradients written by hand (`_PrismVolumes`, `_Stretch`; tested by gradcheck) instead of
autograd's many elementwise passes through them.

Where the paper is not exact, these choices (each documented at its function):
- Units. Energies are evaluated in the stores' unit, metres (squared lengths in m^2, E_vol in m^3). The
  paper does not say. E_vol is the only term whose balance against E_data depends on the unit (a volume
  against squared lengths). Measured on the bundled 12k-vertex body and its synthetic layers (prisms of
  ~3.5e-8 m^3): an 8 mm biceps-like bulge carried by the muscle layer costs E_vol (both pairs, weighted)
  about 13% of the marker error it removes when in metres, but ~100x that error in millimetres, where
  no bulge could ever be learnt, against the paper's visible bulges and its 10% remaining deep-muscle
  volume change. In metres the gradient norms stay far below the clipping norm 1.0 (~5e-6 at the start),
  so clipping acts only on spikes, as the paper's "to prevent gradient explosion" suggests.
- Normalisation. Every energy but E_vol is a mean over its elements in squared length units, like
  E_data: the Voronoi mass enters as m = M / mean(M) (dimensionless, mean 1) and the smoothness sums are
  divided by N, which is the paper's ||sqrt(M^-1) L D||^2 times mean(M)/N (and ||L M^-1 L D||^2_{M^-1}
  times mean(M)^3/N): constant factors per mesh, the relative weighting of the vertices is the paper's.
  The stretch weights sum to one (the paper's normalisation) and the tangential vertex areas are
  normalised the same way (sum A_v = 1). So lambda_smooth = 100 against the paper's lambda_data = 50
  says: a millimetre of Laplacian at an average vertex costs twice a millimetre of marker error. Under
  this normalisation the paper's balance lets the priors outweigh the markers; soma train weighs the
  markers 100x more (soma_cli.model.weights.DATA_WEIGHT).
- The uniform Laplacian is the valence-normalised umbrella operator (`umbrella_laplacian`).
- E_data averages over all frames of the batch, frames without a visible marker counting 0.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from soma_cli.geometry.mesh_ops import (face_areas, layer_prism_volumes, uniform_laplacian, unique_edges,
                                        vertex_normals, voronoi_areas)
from soma_cli.model.weights import LossWeights  # noqa: F401 - also the energies' public name

MIN_REST_VOLUME = 1e-3  # P*: prisms with |Vol(p0)| > MIN_REST_VOLUME * median |Vol(p0)|
VOLUME_EPS = 1e-2  # epsilon of E_vol = VOLUME_EPS * median |Vol(p0)| of the layer pair


# ---------------------------------------------------------------------------------------------------------
# sparse operators and layout


class _SparseMatmul(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, operator):
        ctx.operator = operator
        return operator.matmul(x)

    @staticmethod
    def backward(ctx, grad):
        return _SparseMatmul.apply(grad, ctx.operator.transposed()), None


class SparseOperator:
    """A sparse (M, N) matrix A applied along the first axis of a field, differentiable:
    (N, ...) -> (M, ...), y = A x, dL/dx = A^T dL/dy.

    On the CPU the product runs in scipy's CSR kernel (about 5x faster here than torch's CPU sparse CSR
    matmul, whose backward also transposes the matrix on every call); on other devices in torch's sparse
    CSR matmul. A^T is built once, on first use.
    """

    def __init__(self, matrix, _transpose: "SparseOperator | None" = None):
        import scipy.sparse as sp

        csr = sp.csr_matrix(matrix, dtype=np.float64)
        csr.sort_indices()
        self.csr = csr
        self.shape = csr.shape
        self._transpose = _transpose
        self._by_kind: dict = {}

    def transposed(self) -> "SparseOperator":
        if self._transpose is None:
            self._transpose = SparseOperator(self.csr.T.tocsr(), _transpose=self)
        return self._transpose

    def _operator(self, x: torch.Tensor):
        key = (x.device, x.dtype)
        if key not in self._by_kind:
            if x.device.type == "cpu":
                self._by_kind[key] = self.csr.astype(torch.empty(0, dtype=x.dtype).numpy().dtype)
            else:
                self._by_kind[key] = torch.sparse_csr_tensor(
                    torch.from_numpy(self.csr.indptr.astype(np.int64)),
                    torch.from_numpy(self.csr.indices.astype(np.int64)),
                    torch.from_numpy(self.csr.data), size=self.shape, dtype=x.dtype, device=x.device)
        return self._by_kind[key]

    def matmul(self, x: torch.Tensor) -> torch.Tensor:
        """A x without autograd: (N, ...) -> (M, ...)."""
        if x.shape[0] != self.shape[1]:
            raise ValueError(f"operator is {self.shape}, field has {x.shape[0]} rows")
        trailing = tuple(x.shape[1:])
        flat = x.reshape(x.shape[0], -1)
        operator = self._operator(x)
        if x.device.type == "cpu":
            out = torch.from_numpy(np.ascontiguousarray(operator @ flat.detach().numpy()))
        else:
            out = operator @ flat
        return out.view(self.shape[0], *trailing)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return _SparseMatmul.apply(x, self)


def vertex_major(field: torch.Tensor) -> torch.Tensor:
    """(B, N, 3) -> (N, 3, B) view (vertex, coordinate, frame); contiguous when `field` is a view of
    (N, 3, B) storage, as the networks' training output is (see networks.DisplacementHead)."""
    return field.permute(1, 2, 0)


def umbrella_laplacian(faces: np.ndarray, n_vertices: int):
    """The uniform Laplacian of the energies, the umbrella operator (L D)_v = D_v - mean_(u ~ v) D_u:
    mesh_ops.uniform_laplacian (Deg - A) divided row-wise by the valence, scipy CSR (N, N). Rows of
    isolated vertices are 0. L 1 = 0; L is not symmetric on irregular meshes.

    Why normalised: it is what "uniform Laplacian" means in geometry processing (Desbrun's umbrella
    operator; pytorch3d's "uniform" method), and it keeps the priors at the paper's weights commensurate
    with E_data: with Deg - A (valence ~6) E_smooth grows ~36x and E_bi ~1300x, and a 1 cm bulge spread
    over a few edges would cost E_bi many times the marker error it explains.
    """
    import scipy.sparse as sp

    graph = uniform_laplacian(faces, n_vertices)
    valence = graph.diagonal()
    inverse = np.divide(1.0, valence, out=np.zeros_like(valence), where=valence > 0)
    return (sp.diags(inverse) @ graph).tocsr()


def _selection(rows: int, n_vertices: int, columns: list[np.ndarray], values: list[float]):
    """Sparse (rows, N) matrix with values[k] at (r, columns[k][r]) for every row r (duplicates add)."""
    import scipy.sparse as sp

    r = np.arange(rows)
    data = np.concatenate([np.full(rows, v, dtype=np.float64) for v in values])
    return sp.csr_matrix((data, (np.tile(r, len(columns)), np.concatenate(columns))), shape=(rows, n_vertices))


def marker_interpolation(marker_faces: np.ndarray, marker_bary: np.ndarray, n_vertices: int) -> SparseOperator:
    """Landmark interpolation as an (L, N) operator: row k holds b_k at the vertices of the landmark's
    triangle, so (A D)_k = sum_j b_kj D(v_fkj). marker_faces (L, 3) vertex indices, marker_bary (L, 3)."""
    import scipy.sparse as sp

    marker_faces = np.asarray(marker_faces, np.int64)
    n = len(marker_faces)
    matrix = sp.csr_matrix((np.asarray(marker_bary, np.float64).ravel(), (np.repeat(np.arange(n), 3),
                                                                          marker_faces.ravel())), shape=(n, n_vertices))
    return SparseOperator(matrix)


def edge_difference(edges: np.ndarray, n_vertices: int) -> SparseOperator:
    """(3E, 3N) operator of edge vectors, vertex-major rows in (3 v + c), coordinate-major rows out
    (E c + e): (A x)_e = x_u - x_v for edge e = (u, v), each coordinate a contiguous block
    (`coordinate_major`)."""
    return SparseOperator(coordinate_major(_selection(len(edges), n_vertices, [edges[:, 0], edges[:, 1]],
                                                      [1.0, -1.0])))


def coordinate_major(matrix):
    """A scipy (M, N) matrix acting on points -> the (3M, 3N) CSR matrix acting on a vertex-major (N, 3, B)
    layer viewed as (3N, B) rows (3 v + c) that returns coordinate-major rows (M c + m): (3, M, B). Each
    coordinate of the result is one contiguous (M, B) block, so the per-element arithmetic after it runs
    over contiguous memory, and nothing is transposed."""
    import scipy.sparse as sp

    coo = sp.coo_matrix(matrix)
    m, n = coo.shape
    rows = np.concatenate([c * m + coo.row for c in range(3)])
    columns = np.concatenate([3 * coo.col + c for c in range(3)])
    return sp.csr_matrix((np.tile(coo.data, 3), (rows, columns)), shape=(3 * m, 3 * n))


@dataclass
class PrismOperators:
    """The linear pieces of the prism volumes over faces (F, 3) = (x1, x2, x3) corners: a = x1 - x3,
    b = x2 - x3 and the centroid (x1 + x2 + x3) / 3, as one (9F, 3N) operator `pieces` from a layer's
    vertex-major rows to coordinate-major rows (`coordinate_major`; row 3F c + k: coordinate c, piece k of
    [a; b; centroid]). So `split` yields each coordinate of each piece as a contiguous (F, B) block."""

    pieces: SparseOperator
    n_prisms: int

    @classmethod
    def of(cls, faces: np.ndarray, n_vertices: int) -> "PrismOperators":
        import scipy.sparse as sp

        f = np.asarray(faces, np.int64)
        n = len(f)
        pieces = sp.vstack([_selection(n, n_vertices, [f[:, 0], f[:, 2]], [1.0, -1.0]),
                            _selection(n, n_vertices, [f[:, 1], f[:, 2]], [1.0, -1.0]),
                            _selection(n, n_vertices, [f[:, 0], f[:, 1], f[:, 2]], [1 / 3, 1 / 3, 1 / 3])])
        return cls(SparseOperator(coordinate_major(pieces)), n)

    def split(self, layer: torch.Tensor):
        """(N, 3, B) layer -> its pieces (a, b, centroid), each (3, F, B) coordinate-major."""
        f = self.n_prisms
        pieces = self.pieces.matmul(layer.reshape(-1, layer.shape[-1])).view(3, 3 * f, layer.shape[-1])
        return pieces[:, :f], pieces[:, f:2 * f], pieces[:, 2 * f:]

    def empty_pieces(self, like: torch.Tensor):
        """An uninitialised (3, 3F, B) block of pieces and its (a, b, centroid) views, for `adjoint`."""
        f = self.n_prisms
        pieces = like.new_empty((3, 3 * f, like.shape[-1]))
        return pieces, (pieces[:, :f], pieces[:, f:2 * f], pieces[:, 2 * f:])

    def adjoint(self, pieces: torch.Tensor) -> torch.Tensor:
        """The adjoint of `split`: a (3, 3F, B) block of pieces -> (N, 3, B)."""
        frames = pieces.shape[-1]
        return self.pieces.transposed().matmul(pieces.view(-1, frames)).view(-1, 3, frames)


def _cross_into(out, a, b, add: bool = False):
    """out = a x b (add=False) or out += a x b, for (3, F, B) coordinate-major fields: per coordinate one
    product and one fused multiply-add over contiguous (F, B) blocks, no temporaries."""
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        if add:
            out[i].addcmul_(a[j], b[k])
        else:
            torch.mul(a[j], b[k], out=out[i])
        out[i].addcmul_(a[k], b[j], value=-1.0)
    return out


class _PrismVolumes(torch.autograd.Function):
    """prism_volumes with its gradient by hand: V = (1/12) n . h (see prism_volumes) is linear in h and in
    each of a_o, b_o, a_i, b_i, so with w = dE/dV / 12 and s_a = a_o + a_i, s_b = b_o + b_i:
        dE/dh = w n,  dE/da_o = (b_o + s_b) x (w h),  dE/da_i = (b_i + s_b) x (w h),
        dE/db_o = (w h) x (a_o + s_a),  dE/db_i = (w h) x (a_i + s_a),
    and dE/d(centroid_o) = dE/dh = -dE/d(centroid_i). Four cross products written in place, where autograd
    through the forward's three runs some forty elementwise products, their stacks and copies (E_vol was the
    costliest energy of a training step)."""

    @staticmethod
    def forward(ctx, outer, inner, prisms: PrismOperators):
        a_o, b_o, c_o = prisms.split(outer)
        a_i, b_i, c_i = prisms.split(inner)
        s_a, s_b = a_o + a_i, b_o + b_i
        normal = _cross_into(torch.empty_like(s_a), a_o, b_o)
        _cross_into(normal, a_i, b_i, add=True)
        _cross_into(normal, s_a, s_b, add=True)
        height = c_o.sub_(c_i)  # c_o is a view of this call's own pieces: no one else sees it
        ctx.prisms = prisms
        ctx.save_for_backward(a_o, b_o, a_i, b_i, s_a, s_b, normal, height)
        return (normal[0] * height[0]).addcmul_(normal[1], height[1]).addcmul_(normal[2], height[2]).div_(12.0)

    @staticmethod
    def backward(ctx, grad):
        a_o, b_o, a_i, b_i, s_a, s_b, normal, height = ctx.saved_tensors
        w = grad / 12.0
        height_w = height * w
        grads = [None, None, None]
        for index, (a, b, sign) in enumerate(((a_o, b_o, 1.0), (a_i, b_i, -1.0))):
            if ctx.needs_input_grad[index]:
                pieces, (grad_a, grad_b, grad_centroid) = ctx.prisms.empty_pieces(height)
                _cross_into(grad_a, b + s_b, height_w)
                _cross_into(grad_b, height_w, a + s_a)
                torch.mul(normal, w if sign > 0 else -w, out=grad_centroid)
                grads[index] = ctx.prisms.adjoint(pieces)
        return tuple(grads)


def prism_volumes(outer, inner, prisms: PrismOperators):
    """Signed prism volumes of vertex-major layers: outer, inner (N, 3, B) -> (F, B).

    The supplementary's 2-point Gauss-Legendre rule exactly as mesh_ops.prism_volume evaluates it,
    V = (1/4) sum_xi (d_alpha(xi) x d_beta(xi)) . d_xi, with the two nodes summed in closed form: with
    a = x1 - x3, b = x2 - x3 on each layer (o outer, i inner) and h = centroid_o - centroid_i = d_xi,
    d_alpha = xi a_o + (1 - xi) a_i (d_beta alike), and the nodes satisfy sum xi^2 = sum (1 - xi)^2 = 2/3,
    sum xi (1 - xi) = 1/3, so
        V = (1/12) n . h,   n = a_o x b_o + a_i x b_i + (a_o + a_i) x (b_o + b_i).
    Positive when the inner triangle lies beneath the outer one (counter-clockwise outer corners seen from
    outside), negative for an inverted prism; tested equal to mesh_ops.prism_volume. Differentiable in both
    layers (`_PrismVolumes`, its gradient by hand).
    """
    return _PrismVolumes.apply(outer, inner, prisms)


def _per_frame(squares: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """sum_v w_v |x_v|^2 per frame from x (M, 3, B) and w (M,) -> (B,)."""
    return weights @ (squares * squares).sum(1)


def _inverse_mass(mass: torch.Tensor) -> torch.Tensor:
    """1 / m, and 0 where m = 0 (an isolated vertex: it has no edges, so its Laplacian row is 0 too)."""
    return torch.where(mass > 0, 1.0 / torch.where(mass > 0, mass, torch.ones_like(mass)), torch.zeros_like(mass))


# ---------------------------------------------------------------------------------------------------------
# the energies


def data_energy(d_skin, delta, mask, interpolation: SparseOperator):
    """E_data, the masked marker MSE (paper section 4.2), per frame.

    d_skin: (N, 3, B) vertex-major canonical skin displacement D_skin; delta: (B, L, 3) canonical
    residuals (NaN where missing); mask: (B, L) bool visibility m_kt; interpolation: (L, N)
    `marker_interpolation`. Returns (B,):

        delta_hat_k = sum_j b_kj D_skin(v_fkj)
        E_data(t) = (1 / N_t) sum_k m_kt || delta_hat_k - delta_kt ||^2,   N_t = sum_k m_kt

    Edge cases: a landmark counts only where mask is True and delta is finite (NaN never reaches the sum);
    a frame with N_t = 0 gives 0. The objective averages over all B frames, those included.
    """
    visible = (mask & torch.isfinite(delta).all(-1)).T  # (L, B)
    predicted = interpolation(d_skin)  # (L, 3, B)
    target = torch.nan_to_num(delta).permute(1, 2, 0)
    residual = torch.where(visible[:, None, :], predicted - target, torch.zeros_like(predicted))
    count = visible.sum(0)
    total = (residual * residual).sum((0, 1))
    return torch.where(count > 0, total / count.clamp(min=1), torch.zeros_like(total))


def smoothness_energy(displacement, laplacian: SparseOperator, mass):
    """E_smooth for one layer (paper: ||sqrt(M^-1) L D||^2), per frame.

    displacement: (N, 3, B) vertex-major D_l; laplacian: the uniform Laplacian L (N, N)
    (`umbrella_laplacian`); mass: (N,) m = Voronoi areas / their mean. Returns (B,):

        E_smooth = (1 / N) sum_v |(L D)_v|^2 / m_v

    Edge cases: a vertex with m_v = 0 (isolated, L row 0) contributes 0; a constant D (rigid translation)
    gives 0 because L 1 = 0.
    """
    return _per_frame(laplacian(displacement), _inverse_mass(mass)) / displacement.shape[0]


def biharmonic_energy(displacement, laplacian: SparseOperator, mass):
    """E_bi for one layer (paper: ||L M^-1 (L D)||^2_{M^-1}), per frame.

    displacement: (N, 3, B) vertex-major D_l; laplacian: uniform L (N, N); mass: (N,) normalised Voronoi
    masses m. Returns (B,):

        E_bi = (1 / N) sum_v |(L M^-1 L D)_v|^2 / m_v

    Edge cases as smoothness_energy: zero for any D with L D = 0 (a rigid translation); m_v = 0 -> 0.
    """
    inverse_mass = _inverse_mass(mass)
    bilaplacian = laplacian(inverse_mass[:, None, None] * laplacian(displacement))
    return _per_frame(bilaplacian, inverse_mass) / displacement.shape[0]


def edge_weights(vertices: np.ndarray, faces: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """The stretch weights w_uv = (area(f_i) + area(f_j)) / 3 of the triangles incident to each edge,
    normalised to sum 1: vertices (N, 3), faces (F, 3), edges (E, 2) from unique_edges -> (E,) float64.
    A boundary edge has one incident triangle and gets area / 3."""
    n_vertices = len(vertices)
    faces = np.asarray(faces, np.int64)
    areas = face_areas(np.asarray(vertices, np.float64), faces)
    face_edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    key = edges[:, 0].astype(np.int64) * n_vertices + edges[:, 1]
    index = np.searchsorted(key, face_edges[:, 0] * n_vertices + face_edges[:, 1])
    weights = np.bincount(index, weights=np.tile(areas, 3) / 3.0, minlength=len(edges))
    total = weights.sum()
    if not total > 0:
        raise ValueError("the mesh has zero area: stretch weights are undefined")
    return weights / total


class _Stretch(torch.autograd.Function):
    """stretch_energy with its gradient by hand: with l_e = ||x_e|| the edge lengths and r_e = l_e - L_e,0,
    dE/dx_e = 2 w_e r_e x_e / l_e. One pass over the edges each way, where autograd's runs nine."""

    @staticmethod
    def forward(ctx, vertices, edges: SparseOperator, rest_lengths, weights):
        frames = vertices.shape[-1]
        vectors = edges.matmul(vertices.reshape(-1, frames)).view(3, -1, frames)  # (3, E, B)
        # an edge of zero length gets the floor: its gradient below is 0 (x_e = 0), not NaN
        lengths = (vectors[0] * vectors[0]).addcmul_(vectors[1], vectors[1]).addcmul_(vectors[2], vectors[2]) \
            .clamp_min_(torch.finfo(vectors.dtype).tiny).sqrt_()
        strain = lengths - rest_lengths[:, None]
        ctx.edges = edges
        ctx.save_for_backward(vectors, lengths, strain, weights)
        return weights @ (strain * strain)

    @staticmethod
    def backward(ctx, grad):
        vectors, lengths, strain, weights = ctx.saved_tensors
        scale = (strain / lengths).mul_(2.0 * weights[:, None] * grad[None, :])  # (E, B)
        frames = vectors.shape[-1]
        return ctx.edges.transposed().matmul((vectors * scale).view(-1, frames)).view(-1, 3, frames), None, None, None


def stretch_energy(vertices, edges: SparseOperator, rest_lengths, weights):
    """E_stretch for one layer (paper section 4.3), per frame.

    vertices: (N, 3, B) vertex-major deformed canonical layer (bind + D); edges: (3E, 3N) `edge_difference`;
    rest_lengths: (E,) L_uv,0 in the bind layer; weights: (E,) w_uv summing to 1 (`edge_weights`).
    Returns (B,):

        E_stretch = sum_(u,v) w_uv (||v_u - v_v|| - L_uv,0)^2

    Edge cases: zero for any rigid motion of the layer; an edge of zero current length has gradient 0
    (the norm's subgradient) instead of NaN. Differentiable in the vertices (`_Stretch`, by hand).
    """
    return _Stretch.apply(vertices, edges, rest_lengths, weights)


def tangential_energy(displacement, normals, areas):
    """E_tang for one layer (paper section 4.3), per frame.

    displacement: (N, 3, B) vertex-major D_l; normals: (N, 3) unit canonical vertex normals n_v of the
    layer; areas: (N,) vertex areas A_v (Voronoi), normalised to sum 1. Returns (B,):

        E_tang = sum_v A_v || D_v - (D_v . n_v) n_v ||^2

    Edge cases: zero for displacements along the normals; a vertex with a zero normal (isolated) counts
    its whole displacement as tangential, and its area is 0 anyway.
    """
    n = normals[:, :, None]
    tangential = displacement - (displacement * n).sum(1, keepdim=True) * n
    return _per_frame(tangential, areas)


def magnitude_energy(displacement, areas):
    """E_mag for the skin residual: how far the skin moves apart from the muscle layer beneath it, per frame.

    displacement: (N, 3, B) vertex-major D_res; areas: (N,) vertex areas A_v (Voronoi), normalised to sum 1.
    Returns (B,):

        E_mag = sum_v A_v || D_res,v ||^2

    Not one of the paper's energies. The markers see only D_skin = D_musc + D_res, so how the motion is split
    between the layers is decided by the priors alone; at the paper's weights the split is arbitrary (measured
    on the demo subject: 1.27 mm in D_musc, 1.08 mm in D_res, where the synthetic truth's muscle layer carries
    nearly all of it). E_mag makes the skin ride on the muscle layer unless the other energies (the skin's
    cheaper tangential term: sliding) say otherwise. Zero for D_res = 0.
    """
    return _per_frame(displacement, areas)


def rest_prisms(outer_bind: np.ndarray, inner_bind: np.ndarray, faces: np.ndarray):
    """The valid prisms P* of a layer pair and their rest volumes: (N, 3), (N, 3), (F, 3) ->
    (faces* (F*, 3), rest_volumes* (F*,), eps).

    Rest volumes Vol(p0) are the signed Gauss-Legendre prism volumes of the bind layers
    (mesh_ops.layer_prism_volumes). P* keeps the prisms with |Vol(p0)| > MIN_REST_VOLUME x the median
    |Vol(p0)|: prisms whose layers touch in the template (zero thickness) carry no volume to preserve and
    would make (Vol - Vol0)^2 / |Vol0| blow up. eps = VOLUME_EPS x the median |Vol(p0)|, so no prism of P*
    weighs more than 1 / VOLUME_EPS times a typical one. All in the units of the inputs.
    """
    faces = np.asarray(faces, np.int64)
    rest = layer_prism_volumes(np.asarray(outer_bind, np.float64), np.asarray(inner_bind, np.float64), faces)
    magnitude = np.abs(rest)
    median = float(np.median(magnitude)) if magnitude.size else 0.0
    keep = magnitude > MIN_REST_VOLUME * median
    return faces[keep], rest[keep], VOLUME_EPS * median


def volume_energy(outer, inner, prisms: PrismOperators, rest_volumes, eps: float):
    """E_vol for one layer pair (paper section 4.3, supplementary "Prism Volume"), per frame.

    outer, inner: (N, 3, B) vertex-major deformed layers (outer above inner); prisms: PrismOperators of
    the valid prisms P* (`rest_prisms`); rest_volumes: (F*,) their signed rest volumes Vol(p0); eps > 0.
    Returns (B,):

        E_vol = (1 / |P*|) sum_(p in P*) (Vol(p) - Vol(p0))^2 / (|Vol(p0)| + eps)

    Vol is the signed volume (`prism_volumes`): an inverted prism (the layers crossed) has the opposite
    sign and a large penalty. Edge cases: zero for any deformation that keeps every prism's volume (e.g. a
    rigid motion of both layers); |P*| = 0 gives 0.
    """
    if rest_volumes.shape[0] == 0:
        return outer.new_zeros(outer.shape[-1])
    change = prism_volumes(outer, inner, prisms) - rest_volumes[:, None]  # (F*, B)
    return (1.0 / (rest_volumes.abs() + eps)) @ (change * change) / rest_volumes.shape[0]


# ---------------------------------------------------------------------------------------------------------
# weights, ablations and the full objective


# The paper's Table 3 ablations -> the energies each one switches off (both layers). The paper's
# categories: "vector regularization (on displacement fields)" = E_smooth, E_tan; "physical energies
# (on surface geometry)" = E_bi, E_stretch, E_vol, and "w/o Physics" removes all of those.
ABLATIONS: dict[str, tuple[str, ...]] = {
    "none": (),
    "physics": ("bi", "stretch", "vol"),
    "vector": ("smooth", "tang"),
    "bi-stretch": ("bi", "stretch"),
    "vol": ("vol",),
}


def ablate(weights: LossWeights, group: str) -> LossWeights:
    """`weights` with the energies of ablation `group` (a key of ABLATIONS) set to 0 on both layers."""
    if group not in ABLATIONS:
        raise ValueError(f"unknown ablation {group!r}; choose one of {', '.join(ABLATIONS)}")
    off = {f"{energy}_{layer}": 0.0 for energy in ABLATIONS[group] for layer in ("muscle", "skin")}
    return replace(weights, **off)


class SomaObjective:
    """E_total on a batch, from the canonical template; operators are built once per template.

    canonical: arrays of a canonical store (metres): skin, muscle, bone (N, 3), faces (F, 3), skin_weights
    (N, J), marker_face (L,) (-1 = not bound), marker_bary (L, 3).

    __call__(d_musc, d_res, delta, mask, transforms, compute_all=False) -> (total (), terms dict):
    d_musc, d_res (B, N, 3) metres from the model; delta (B, L, 3) metres (NaN = missing); mask (B, L);
    transforms (B, J, 4, 4) joint transforms relative to the bind pose (metres), for the posed muscle->bone
    prisms. terms holds each unweighted energy (batch mean) under its LossWeights name; energies whose
    weight is 0 are skipped unless compute_all.

    prior_frames: when set and a batch has more frames (and not compute_all), every energy but E_data is
    evaluated on that many of its frames, drawn at random with torch's generator: an unbiased estimate of
    the batch mean at a fraction of the cost (soma train's choice; the priors cost 3x the networks at the
    demo's size when evaluated on all 128 frames).

    Which field each energy sees (the paper's): E_smooth, E_bi, E_tang on D_M = D_musc (muscle-layer
    mass/normals) and D_S = D_res (skin-layer mass/normals); E_stretch on the deformed canonical layers
    M_bind + D_musc and S_bind + D_skin against their bind edge lengths; E_vol on the skin->muscle prisms
    (S_bind + D_skin over M_bind + D_musc) in canonical space and the muscle->bone prisms
    (LBS(M_bind + D_musc) over LBS(B_bind)) in posed space, both against the bind-pose prism volumes.
    """

    def __init__(self, canonical: dict, weights: LossWeights, *, device="cpu", dtype=torch.float32, landmarks=None,
                 prior_frames: int | None = None):
        faces = np.asarray(canonical["faces"], dtype=np.int64)
        layers = {name: np.asarray(canonical[name], np.float64) for name in ("skin", "muscle", "bone")}
        n_vertices = layers["skin"].shape[0]
        self.weights = weights
        self.prior_frames = int(prior_frames) if prior_frames else None
        self.device = torch.device(device)
        self.dtype = dtype

        def tensor(x, kind=None):
            return torch.as_tensor(np.asarray(x), dtype=kind or dtype, device=self.device)

        self.laplacian = SparseOperator(umbrella_laplacian(faces, n_vertices))
        edges = unique_edges(faces)
        self.edges = edge_difference(edges, n_vertices)
        self.bind = {name: tensor(v)[:, :, None] for name, v in layers.items()}  # (N, 3, 1)
        self.mass, self.areas, self.normals, self.rest_lengths, self.edge_weights = {}, {}, {}, {}, {}
        for name in ("muscle", "skin"):
            voronoi = voronoi_areas(layers[name], faces)
            self.mass[name] = tensor(voronoi / voronoi.mean())
            self.areas[name] = tensor(voronoi / voronoi.sum())
            self.normals[name] = tensor(vertex_normals(layers[name], faces))
            edge_vectors = layers[name][edges[:, 0]] - layers[name][edges[:, 1]]
            self.rest_lengths[name] = tensor(np.linalg.norm(edge_vectors, axis=1))
            self.edge_weights[name] = tensor(edge_weights(layers[name], faces, edges))
        self.prisms = {}
        for pair, (outer, inner) in {"skin": ("skin", "muscle"), "muscle": ("muscle", "bone")}.items():
            kept, rest, eps = rest_prisms(layers[outer], layers[inner], faces)
            self.prisms[pair] = (PrismOperators.of(kept, n_vertices), tensor(rest), float(eps))
        self.skin_weights = tensor(canonical["skin_weights"])
        # ~2.4 joints per vertex on the bundled body: blending through the sparse weights is ~10x cheaper
        self.blend_weights = SparseOperator(np.asarray(canonical["skin_weights"], np.float64))
        marker_face = np.asarray(canonical["marker_face"], dtype=np.int64)
        bound = marker_face >= 0
        if landmarks is not None:  # the data term sees only these (held-out markers are left out)
            chosen = np.zeros_like(bound)
            chosen[np.asarray(landmarks, np.int64)] = True
            bound = bound & chosen
        self.marker_bound = tensor(bound, torch.bool)
        bary = np.where(bound[:, None], np.nan_to_num(np.asarray(canonical["marker_bary"], np.float64)), 0.0)
        self.interpolation = marker_interpolation(faces[np.maximum(marker_face, 0)], bary, n_vertices)

    def marker_errors(self, d_musc, d_res, delta, mask):
        """Euclidean canonical marker errors ||delta_hat_k - delta_kt|| (metres) and where they count:
        (B, N, 3) x2, (B, L, 3), (B, L) -> errors (B, L) (0 where not counted), counted (B, L) bool."""
        predicted = self.interpolation(vertex_major(d_musc) + vertex_major(d_res)).permute(2, 0, 1)  # (B, L, 3)
        counted = mask.to(torch.bool) & self.marker_bound & torch.isfinite(delta).all(-1)
        errors = torch.linalg.vector_norm(predicted - torch.nan_to_num(delta.to(predicted.dtype)), dim=-1)
        return torch.where(counted, errors, torch.zeros_like(errors)), counted

    def _blended(self, transforms):
        """The blended transforms sum_j w_vj [R_j t_j] of every vertex: (B, J, 4, 4) -> (N, 3, 4, B), no grad
        (they do not depend on the model)."""
        with torch.no_grad():
            top = transforms[:, :, :3, :].permute(1, 2, 3, 0).reshape(transforms.shape[1], -1)  # (J, 12 B)
            return self.blend_weights.matmul(top.contiguous()).view(-1, 3, 4, transforms.shape[0])

    @staticmethod
    def _posed(blended, points):
        """LBS of vertex-major canonical points (N, 3, B) or (N, 3, 1) with blended (N, 3, 4, B) -> (N, 3, B):
        sum_k A[:, :, k] p_k + A[:, :, 3], differentiable in the points."""
        return (blended[:, :, 0] * points[:, None, 0] + blended[:, :, 1] * points[:, None, 1]
                + blended[:, :, 2] * points[:, None, 2] + blended[:, :, 3])

    def __call__(self, d_musc, d_res, delta, mask, transforms, compute_all: bool = False):
        w = self.weights
        fields_of = {"muscle": vertex_major(d_musc), "skin": vertex_major(d_res)}
        d_skin = fields_of["muscle"] + fields_of["skin"]
        wanted = {name: compute_all or getattr(w, name) != 0 for name in LossWeights.__dataclass_fields__}
        terms: dict[str, torch.Tensor] = {}
        if wanted["data"]:
            visible = mask.to(torch.bool) & self.marker_bound
            terms["data"] = data_energy(d_skin, delta.to(self.dtype), visible, self.interpolation).mean()
        n_frames = d_musc.shape[0]
        if self.prior_frames and n_frames > self.prior_frames and not compute_all:
            # the priors' batch mean estimated on a random subset of the frames (torch's generator: seeded)
            chosen = torch.randperm(n_frames, device=d_musc.device)[:self.prior_frames].sort().values
            fields_of = {k: v[..., chosen] for k, v in fields_of.items()}
            d_skin = fields_of["muscle"] + fields_of["skin"]
            transforms = transforms[chosen]
        for layer, field in fields_of.items():
            if wanted[f"smooth_{layer}"]:
                terms[f"smooth_{layer}"] = smoothness_energy(field, self.laplacian, self.mass[layer]).mean()
            if wanted[f"bi_{layer}"]:
                terms[f"bi_{layer}"] = biharmonic_energy(field, self.laplacian, self.mass[layer]).mean()
            if wanted[f"tang_{layer}"]:
                terms[f"tang_{layer}"] = tangential_energy(field, self.normals[layer], self.areas[layer]).mean()
        if wanted["magnitude_skin"]:
            terms["magnitude_skin"] = magnitude_energy(fields_of["skin"], self.areas["skin"]).mean()
        deformed = {"muscle": self.bind["muscle"] + fields_of["muscle"], "skin": self.bind["skin"] + d_skin}
        for layer in ("muscle", "skin"):
            if wanted[f"stretch_{layer}"]:
                terms[f"stretch_{layer}"] = stretch_energy(deformed[layer], self.edges, self.rest_lengths[layer],
                                                           self.edge_weights[layer]).mean()
        if wanted["vol_skin"]:
            prisms, rest, eps = self.prisms["skin"]
            terms["vol_skin"] = volume_energy(deformed["skin"], deformed["muscle"], prisms, rest, eps).mean()
        if wanted["vol_muscle"]:
            prisms, rest, eps = self.prisms["muscle"]
            blended = self._blended(transforms.to(self.dtype))
            with torch.no_grad():
                bone = self._posed(blended, self.bind["bone"])
            muscle = self._posed(blended, deformed["muscle"])
            terms["vol_muscle"] = volume_energy(muscle, bone, prisms, rest, eps).mean()
        total = sum(getattr(w, name) * value for name, value in terms.items())
        if not isinstance(total, torch.Tensor):
            total = d_musc.new_zeros(())
        return total, terms
