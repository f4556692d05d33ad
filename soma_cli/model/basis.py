"""The smooth output basis of the displacement networks: fields over the whole surface from the landmarks.

Symbols: N template vertices, K control vertices, L landmarks.

Why a basis. The networks predict canonical displacement fields D (N, 3), but the data term sees D only at
the bound landmarks. With one output per vertex, a vertex far from every landmark learns only through the
smoothness energies, which move a value by about one ring of the mesh per optimisation step: the learnt
field fades with the distance to the markers (measured on the demo subject before this basis: 5.5 mm
predicted against 12.0 mm true within 1 cm of a landmark, 1.0 against 15.4 mm beyond 10 cm). Here the
networks predict values c (K, 3) at control vertices placed at the landmarks, and the field is

    D = B c,      B (N, K) fixed per template and training set,

where column k of B is the field that minimises the paper's smoothness energy E_smooth = ||sqrt(M^-1) L u||^2
(the uniform Laplacian L and Voronoi masses M of the energies) subject to u = 1 at control k, u = 0 at the
other controls and u = 0 at the anchors: the biharmonic interpolant. So for any control values the field
between the landmarks is the smoothest one E_smooth knows, it does not fade between markers, and the priors
still act on D = B c as the paper writes them.

Choices, each a parameter of `output_basis`:
- Controls: the training landmarks themselves (the constraint is the field's barycentric value at the
  landmark, so the networks' outputs are the landmarks' displacements), thinned greedily (in landmark
  order) so that no two are closer than `spacing` (2 cm): a suit denser than that adds data, not unknowns.
- Regions without markers (hands, feet, head on the demo suit): vertices farther than `reach` (along mesh
  edges) from every control are anchors held at 0, so those regions keep the LBS motion, and the field
  decays smoothly from the last markers to them instead of being extrapolated. Its default
  (`default_reach`) is REACH_SPACINGS marker spacings (the median distance from a bound marker to the
  nearest other one), at most REACH_M: a gap of four of the suit's pitches is not suit. The demo suit's
  pitch is 8.4 cm (so 0.25 m, chosen on it: benchmarks/results/learning.md); the paper preset's 2.0 cm
  gives 8 cm, where 0.25 m anchored nothing and the closed-form field on the bare hands, feet and face was
  5.3 times predicting none (1.00 at 8 cm; benchmarks/results/synth_paper.md).
- Sparsity: entries below `tolerance` (1e-4 of a control's value) are dropped, which keeps B local and its
  product cheap (B is applied as a sparse matrix).
"""

from __future__ import annotations

import numpy as np

SPACING_M = 0.02
REACH_M = 0.25
REACH_SPACINGS = 4.0
CORNERS_PER_MARKER = 4  # landmarks of a suit marker (its corners), consecutive in landmark order
TOLERANCE = 1e-4


def landmark_positions(vertices: np.ndarray, faces: np.ndarray, marker_face: np.ndarray,
                       marker_bary: np.ndarray) -> np.ndarray:
    """Landmarks on a layer: (N, 3), (F, 3), (L,) face or -1, (L, 3) -> (L, 3), NaN where not bound."""
    marker_face = np.asarray(marker_face, np.int64)
    bound = marker_face >= 0
    corners = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)[np.maximum(marker_face, 0)]]
    points = np.einsum("lk,lkd->ld", np.nan_to_num(np.asarray(marker_bary, np.float64)), corners)
    points[~bound] = np.nan
    return points


def edge_graph(vertices: np.ndarray, faces: np.ndarray):
    """The mesh's edge graph with Euclidean edge lengths: scipy CSR (N, N), symmetric."""
    import scipy.sparse as sp

    from soma_cli.geometry.mesh_ops import unique_edges

    vertices = np.asarray(vertices, np.float64)
    edges = unique_edges(faces)
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    n = len(vertices)
    graph = sp.coo_matrix((np.concatenate([lengths, lengths]), (np.concatenate([edges[:, 0], edges[:, 1]]),
                                                                np.concatenate([edges[:, 1], edges[:, 0]]))),
                          shape=(n, n))
    return graph.tocsr()


def distance_to_points(vertices: np.ndarray, faces: np.ndarray, face_of: np.ndarray,
                       points: np.ndarray) -> np.ndarray:
    """Distance along the mesh from every vertex to the nearest of some points on the surface.

    vertices (N, 3), faces (F, 3), face_of (S,) the face each point lies on, points (S, 3) -> (N,) metres:
    Dijkstra over the edge graph from a virtual source joined to the three corners of each point's face by
    the straight distance from the point. inf where no point is reachable (another connected component);
    all inf when S = 0.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    vertices = np.asarray(vertices, np.float64)
    n = len(vertices)
    face_of = np.asarray(face_of, np.int64)
    if face_of.size == 0:
        return np.full(n, np.inf)
    corners = np.asarray(faces, np.int64)[face_of]  # (S, 3)
    reach = np.linalg.norm(vertices[corners] - np.asarray(points, np.float64)[:, None], axis=-1)
    nearest = np.full(n, np.inf)  # the virtual source's edge to each vertex: its nearest point
    np.minimum.at(nearest, corners.reshape(-1), reach.reshape(-1))
    joined_to = np.flatnonzero(np.isfinite(nearest))
    graph = edge_graph(vertices, faces).tocoo()
    rows = np.concatenate([graph.row, np.full(joined_to.size, n)])
    cols = np.concatenate([graph.col, joined_to])
    # a point on a vertex is at distance 0, which a sparse graph cannot hold as an edge: a tiny floor instead
    data = np.concatenate([graph.data, np.maximum(nearest[joined_to], 1e-12)])
    joined = sp.csr_matrix((data, (rows, cols)), shape=(n + 1, n + 1))
    return dijkstra(joined, directed=True, indices=n)[:n]


def control_landmarks(points: np.ndarray, landmarks: np.ndarray, spacing: float = SPACING_M) -> np.ndarray:
    """The training landmarks that carry the basis: points (L, 3) on the skin, landmarks (S,) -> (K,) landmark
    indices, in landmark order, no two closer than `spacing` (Euclidean, metres)."""
    landmarks = np.asarray(landmarks, np.int64)
    chosen: list[int] = []
    taken = np.empty((0, 3))
    for k in landmarks:
        point = np.asarray(points[k], np.float64)
        if len(taken) and np.min(np.sum((taken - point) ** 2, axis=1)) < spacing * spacing:
            continue
        chosen.append(int(k))
        taken = np.vstack([taken, point])
    return np.asarray(chosen, np.int64)


def smooth_basis(vertices: np.ndarray, faces: np.ndarray, constraints, anchors: np.ndarray):
    """The biharmonic interpolation basis: (N, 3), (F, 3), constraints scipy (K, N) (row k: the barycentric
    weights of control k on the surface), anchors (A,) vertex indices -> dense (N, K).

    Column k minimises u^T Q u, Q = L^T M^-1 L (L the energies' umbrella Laplacian, M the Voronoi masses
    normalised to mean 1: E_smooth's quadratic form), subject to (constraints u) = e_k (value 1 at control k,
    0 at the others) and u = 0 on the anchors: with the anchors removed, the KKT system
    [[Q_ff, A_f^T], [A_f, 0]] [u_f; mu] = [0; e_k] for all K columns at once (one sparse LU). A connected
    component of the mesh that no control or anchor touches would be undetermined: it is anchored too.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    from scipy.sparse.linalg import splu

    from soma_cli.geometry.mesh_ops import voronoi_areas
    from soma_cli.model.losses import umbrella_laplacian

    vertices = np.asarray(vertices, np.float64)
    n = len(vertices)
    constraints = sp.csr_matrix(constraints)
    k = constraints.shape[0]
    fixed = np.zeros(n, bool)
    fixed[np.asarray(anchors, np.int64)] = True
    touched = fixed.copy()
    touched[np.unique(constraints.indices)] = True
    _, component = connected_components(edge_graph(vertices, faces), directed=False)
    pinned = np.bincount(component, weights=touched.astype(float), minlength=component.max() + 1) > 0
    fixed |= ~pinned[component]
    laplacian = umbrella_laplacian(faces, n)
    mass = voronoi_areas(vertices, faces)
    mass = mass / mass.mean()
    inverse = np.divide(1.0, mass, out=np.zeros_like(mass), where=mass > 0)
    quadratic = (laplacian.T @ sp.diags(inverse) @ laplacian).tocsr()
    free = np.flatnonzero(~fixed)
    q_ff = quadratic[free][:, free]
    # a free vertex with no second-order neighbourhood (Q row 0) would make the system singular: held at 0
    lonely = np.asarray(abs(q_ff).sum(axis=1)).ravel() == 0
    q_ff = q_ff + sp.diags(lonely.astype(float))
    a_f = constraints[:, free]
    system = sp.bmat([[q_ff, a_f.T], [a_f, None]], format="csc")
    rhs = np.zeros((len(free) + k, k))
    rhs[len(free) + np.arange(k), np.arange(k)] = 1.0
    solution = splu(system).solve(rhs)
    basis = np.zeros((n, k))
    basis[free] = solution[:len(free)]
    return basis


def default_reach(canonical: dict, landmarks: np.ndarray) -> float:
    """REACH_SPACINGS times the median distance (m) from each marker of `landmarks` (its corners' mean on the
    bind skin) to the nearest other one, at most REACH_M; REACH_M with fewer than two markers. canonical:
    skin, faces, marker_face, marker_bary (and suit_markers: landmarks come CORNERS_PER_MARKER to a marker
    when it holds L / 4 markers; otherwise each landmark is its own marker)."""
    from scipy.spatial import cKDTree

    points = landmark_positions(canonical["skin"], canonical["faces"], canonical["marker_face"],
                                canonical["marker_bary"])
    n_landmarks = len(points)
    per_marker = CORNERS_PER_MARKER if ("suit_markers" in canonical
                                        and len(canonical["suit_markers"]) * CORNERS_PER_MARKER == n_landmarks) else 1
    landmarks = np.asarray(landmarks, np.int64)
    markers = np.unique(landmarks // per_marker)
    centres = np.array([np.nanmean(points[m * per_marker:(m + 1) * per_marker], axis=0) for m in markers])
    centres = centres[np.isfinite(centres).all(axis=1)] if len(centres) else centres
    if len(centres) < 2:
        return REACH_M
    distance, _ = cKDTree(centres).query(centres, k=2)
    return float(min(REACH_M, REACH_SPACINGS * np.median(distance[:, 1])))


def output_basis(canonical: dict, landmarks: np.ndarray, spacing: float = SPACING_M, reach: float = REACH_M,
                 tolerance: float = TOLERANCE):
    """The output basis of a template for a set of training landmarks.

    canonical: arrays of a canonical store (skin (N, 3), faces, marker_face, marker_bary); landmarks: (S,)
    bound landmark indices the networks are trained on. Returns (basis, controls, anchors): basis a scipy
    CSR (N, K) float64 with entries |B_ik| >= tolerance, whose column k is 1 at control landmark k (at its
    barycentric point) and 0 at the others; controls (K,) landmark indices; anchors (A,) vertex indices.
    Raises ValueError when no landmark is given.
    """
    import scipy.sparse as sp

    skin = np.asarray(canonical["skin"], np.float64)
    faces = np.asarray(canonical["faces"], np.int64)
    marker_face = np.asarray(canonical["marker_face"], np.int64)
    landmarks = np.asarray(landmarks, np.int64)
    if landmarks.size == 0:
        raise ValueError("no training landmark: the output basis needs at least one")
    points = landmark_positions(skin, faces, marker_face, canonical["marker_bary"])
    controls = control_landmarks(points, landmarks, spacing)
    bary = np.nan_to_num(np.asarray(canonical["marker_bary"], np.float64))[controls]
    corners = faces[marker_face[controls]]
    constraints = sp.csr_matrix((bary.ravel(), (np.repeat(np.arange(len(controls)), 3), corners.ravel())),
                                shape=(len(controls), len(skin)))
    distance = distance_to_points(skin, faces, marker_face[landmarks], points[landmarks])
    anchors = np.flatnonzero(distance > reach)
    dense = smooth_basis(skin, faces, constraints, anchors)
    dense[np.abs(dense) < tolerance] = 0.0
    return sp.csr_matrix(dense), controls, anchors
