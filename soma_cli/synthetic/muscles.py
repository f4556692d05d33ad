"""Individual muscles of the synthetic subject: closed meshes between the bone and the skin (paper section
3.2, the set {M^m_bind}), each recording the joint it acts on and the muscle-layer vertices it covers.

A muscle is a slab under a patch of the muscle layer (numbered as in `make_muscles`):
1. Region: the muscle-layer vertices that meet the muscle's rule in `MUSCLE_RULES` (the dominant skin
   weight among given joints, the position along a bone or in the torso, the side the offset normal faces:
   +Z front, -Z back, +Y up), minus vertices an earlier muscle took and their neighbours (muscles never
   touch). The faces inside are cleaned into a disc: the largest connected piece, its holes filled, spikes
   and pinched boundary vertices removed until the boundary is one simple loop.
2. Mesh: the patch of the muscle layer (top), the same patch at `BOTTOM_DEPTH` of the way from the bone
   layer up to the muscle layer (bottom, faces reversed) and a wall of quads along the boundary loop: a
   closed, outward oriented surface that lies inside the skin (the muscle layer lies under the fat) and
   outside the bone layer (the bottom is above it by `BOTTOM_DEPTH` of the local muscle thickness).
   Every muscle vertex sits on the straight segment from a bone-layer vertex to its muscle-layer vertex:
   `layer_vertex` says which, `depth` where (1 = muscle layer, 0 = bone layer).

The rules are written for the bundled body in its T-pose (soma_cli.synthetic.body, metres, +Y up, +Z front,
+X left); the right side mirrors the left.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from soma_cli.errors import ComputeError
from soma_cli.synthetic.body import mirror_joint_name

BOTTOM_DEPTH = 0.15
"""How far the bottom of a muscle sits above the bone layer, as a fraction of the local muscle thickness."""

MIN_REGION_VERTICES = 6


@dataclass(frozen=True)
class MuscleRule:
    """How to find a muscle's patch. joints: the muscle-layer vertices whose dominant skin weight is one of
    these joints (left-side names); bone: (head joint, tail joint) along which `along` (fraction of the
    bone, 0 at head) is measured, or None for the torso boxes; along: (lo, hi) or None; box: ((x_lo, x_hi),
    (y_lo, y_hi)) in metres with x measured outward from the midline (|x| for the single abdominals), or
    None; facing: ("+z", 0.35) means the offset normal's z component must exceed 0.35, ("-z", 0.35) that
    it must be below -0.35 (the body's back; the right side's normals are mirrored first); acts_on: the
    joint whose local rotation drives the muscle (left side); action: in words; paired: left and right
    muscles (else one, across the midline)."""

    joints: tuple[str, ...]
    bone: tuple[str, str] | None
    along: tuple[float, float] | None
    box: tuple[tuple[float, float], tuple[float, float]] | None
    facing: tuple[str, float]
    acts_on: str
    action: str
    paired: bool = True


MUSCLE_RULES: dict[str, MuscleRule] = {
    "deltoid": MuscleRule(("LeftArm", "LeftShoulder"), ("LeftArm", "LeftForeArm"), (-0.25, 0.3), None,
                          ("+y", 0.05), "LeftArm", "shoulder abduction / flexion"),
    "biceps": MuscleRule(("LeftArm",), ("LeftArm", "LeftForeArm"), (0.3, 0.9), None, ("+z", 0.2),
                         "LeftForeArm", "elbow flexion"),
    "triceps": MuscleRule(("LeftArm",), ("LeftArm", "LeftForeArm"), (0.3, 0.9), None, ("-z", 0.2),
                          "LeftForeArm", "elbow extension"),
    "pectoral": MuscleRule(("Spine", "Spine1", "LeftShoulder"), None, None, ((0.02, 0.17), (0.38, 0.51)),
                           ("+z", 0.35),
                           "LeftArm", "shoulder adduction / flexion"),
    "latissimus": MuscleRule(("LowerBack", "Spine", "Spine1", "LeftShoulder"), None, None,
                             ((0.05, 0.17), (0.26, 0.44)),
                             ("-z", 0.3), "LeftArm", "shoulder extension / adduction"),
    "abdominals": MuscleRule(("LowerBack", "Spine", "Hips"), None, None, ((0.0, 0.07), (0.12, 0.36)),
                             ("+z", 0.5), "Spine", "spine flexion", paired=False),
    "glutes": MuscleRule(("Hips", "LHipJoint", "LeftUpLeg"), None, None, ((0.02, 0.17), (-0.07, 0.11)),
                         ("-z", 0.35), "LeftUpLeg", "hip extension"),
    "quadriceps": MuscleRule(("LeftUpLeg",), ("LeftUpLeg", "LeftLeg"), (0.15, 0.85), None, ("+z", 0.1),
                             "LeftLeg", "knee extension (loaded in knee flexion)"),
    "hamstrings": MuscleRule(("LeftUpLeg",), ("LeftUpLeg", "LeftLeg"), (0.25, 0.85), None, ("-z", 0.3),
                             "LeftLeg", "knee flexion"),
    "calves": MuscleRule(("LeftLeg",), ("LeftLeg", "LeftFoot"), (0.05, 0.55), None, ("-z", 0.2),
                         "LeftFoot", "ankle plantar flexion"),
}


@dataclass(frozen=True, eq=False)
class Muscle:
    """One closed individual muscle (metres, bind pose). name: e.g. "biceps_l"; acts_on: the joint whose
    rotation drives it (e.g. "LeftForeArm" for the elbow); action: in words; region: (K,) int64 the
    muscle-layer vertices it covers; region_faces: (Kf,) int64 the layer faces of its patch; vertices:
    (M, 3) float64; faces: (G, 3) int32, closed, outward; layer_vertex: (M,) int64 the muscle-layer vertex
    above each muscle vertex; depth: (M,) float64, the vertex is bone + depth (muscle - bone) of that layer
    vertex."""

    name: str
    acts_on: str
    action: str
    region: np.ndarray
    region_faces: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    layer_vertex: np.ndarray
    depth: np.ndarray




def _facing(normals: np.ndarray, facing: tuple[str, float]) -> np.ndarray:
    axis, threshold = facing
    sign = -1.0 if axis[0] == "-" else 1.0
    return sign * normals[:, "xyz".index(axis[-1])] > threshold


def _select(rule: MuscleRule, side: float, layers, body) -> np.ndarray:
    """Muscle-layer vertices (N,) bool meeting `rule` on the side `side` (+1 left, -1 right)."""
    name = (lambda n: n) if side > 0 else mirror_joint_name
    dominant = body.weights.argmax(axis=1)
    chosen = np.isin(dominant, [body.joint_index(name(j)) for j in rule.joints])
    points = layers.muscle
    normals = layers.normals * np.array([side, 1.0, 1.0])  # mirror the right side onto the left
    chosen &= _facing(normals, rule.facing)
    if rule.bone is not None:
        head = body.joint_positions[body.joint_index(name(rule.bone[0]))]
        tail = body.joint_positions[body.joint_index(name(rule.bone[1]))]
        axis = tail - head
        along = (points - head) @ axis / (axis @ axis)
        chosen &= (along >= rule.along[0]) & (along <= rule.along[1])
    if rule.box is not None:
        outward = np.abs(points[:, 0]) if not rule.paired else side * points[:, 0]
        (x_lo, x_hi), (y_lo, y_hi) = rule.box
        chosen &= (outward >= x_lo) & (outward <= x_hi) & (points[:, 1] >= y_lo) & (points[:, 1] <= y_hi)
    return chosen


def _face_components(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Connected components of faces sharing an edge -> (F,) labels."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges.sort(axis=1)
    key = edges[:, 0] * n_vertices + edges[:, 1]
    face = np.tile(np.arange(len(faces)), 3)
    order = np.argsort(key, kind="stable")
    key, face = key[order], face[order]
    same = key[1:] == key[:-1]
    a, b = face[:-1][same], face[1:][same]
    graph = sp.csr_matrix((np.ones(len(a)), (a, b)), shape=(len(faces),) * 2)
    return connected_components(graph, directed=False)[1]


def boundary_edges(region_faces: np.ndarray, n_vertices: int) -> np.ndarray:
    directed = np.concatenate([region_faces[:, [0, 1]], region_faces[:, [1, 2]], region_faces[:, [2, 0]]])
    key = directed[:, 0] * n_vertices + directed[:, 1]
    reverse = directed[:, 1] * n_vertices + directed[:, 0]
    return directed[~np.isin(reverse, key)]


def disc_region(faces: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """The faces (indices into `faces`) of a disc-shaped patch made from the faces whose three vertices are
    `chosen` (N,) bool (module docstring, step 1); empty when nothing usable is left."""
    n = len(chosen)
    inside = np.flatnonzero(chosen[faces].all(axis=1))
    if len(inside) == 0:
        return inside
    labels = _face_components(faces[inside], n)
    inside = inside[labels == np.bincount(labels).argmax()]
    # holes: pieces of the rest of the surface other than its largest
    outside = np.setdiff1d(np.arange(len(faces)), inside)
    labels = _face_components(faces[outside], n)
    inside = np.union1d(inside, outside[labels != np.bincount(labels).argmax()])
    for _ in range(100):
        region = faces[inside]
        boundary = boundary_edges(region, n)
        on_boundary = np.zeros((len(region), 3), bool)
        key = set((boundary[:, 0] * n + boundary[:, 1]).tolist())
        for k, (a, b) in enumerate(((0, 1), (1, 2), (2, 0))):
            on_boundary[:, k] = np.isin(region[:, a] * n + region[:, b], list(key))
        spike = on_boundary.sum(axis=1) >= 2
        starts = np.bincount(boundary[:, 0], minlength=n)
        pinched = np.flatnonzero(starts > 1)
        touches_pinch = np.isin(region, pinched).any(axis=1)
        drop = spike | touches_pinch
        if not drop.any():
            break
        inside = inside[~drop]
        if len(inside) == 0:
            return inside
        labels = _face_components(faces[inside], n)
        inside = inside[labels == np.bincount(labels).argmax()]
    return inside


def _ordered_loop(boundary: np.ndarray) -> np.ndarray:
    following = dict(zip(boundary[:, 0].tolist(), boundary[:, 1].tolist()))
    start = int(boundary[0, 0])
    loop = [start]
    nxt = following[start]
    while nxt != start:
        loop.append(nxt)
        nxt = following[nxt]
    if len(loop) != len(boundary):
        raise ComputeError("individual muscle: its patch has more than one boundary loop")
    return np.array(loop, dtype=np.int64)


def muscle_mesh(region_faces: np.ndarray, muscle_layer: np.ndarray, bone_layer: np.ndarray,
                bottom_depth: float = BOTTOM_DEPTH):
    """Closed slab under a disc patch (module docstring, step 2): region_faces (K, 3) faces of the layers
    (counter-clockwise from outside) -> (vertices (M, 3), faces (G, 3) int32, layer_vertex (M,), depth (M,))."""
    n = len(muscle_layer)
    patch = np.unique(region_faces)
    local = np.full(n, -1, dtype=np.int64)
    local[patch] = np.arange(len(patch))
    k = len(patch)
    top = local[region_faces]
    bottom = top[:, ::-1] + k
    loop = local[_ordered_loop(boundary_edges(region_faces, n))]
    a, b = loop, np.roll(loop, -1)
    wall = np.concatenate([np.stack([b, a, a + k], 1), np.stack([b, a + k, b + k], 1)])
    layer_vertex = np.concatenate([patch, patch])
    depth = np.concatenate([np.ones(k), np.full(k, bottom_depth)])
    vertices = bone_layer[layer_vertex] + depth[:, None] * (muscle_layer[layer_vertex] - bone_layer[layer_vertex])
    faces = np.concatenate([top, bottom, wall]).astype(np.int32)
    return vertices, faces, layer_vertex, depth


def make_muscles(body, layers) -> list[Muscle]:
    """The individual muscles of `MUSCLE_RULES` (left and right where paired) under the layers of `body`
    (a synthetic.body.Body and the synthetic.layers.Layers made from it), in rule order, left before right."""
    from soma_cli.synthetic.body import neighbour_mean

    faces = np.asarray(layers.faces, dtype=np.int64)
    n = len(layers.muscle)
    neighbours = neighbour_mean(faces, n)
    taken = np.zeros(n, bool)
    muscles = []
    for base, rule in MUSCLE_RULES.items():
        for side, suffix in (((1.0, "_l"), (-1.0, "_r")) if rule.paired else ((1.0, ""),)):
            chosen = _select(rule, side, layers, body) & ~taken
            region = disc_region(faces, chosen)
            if len(np.unique(faces[region])) < MIN_REGION_VERTICES:
                raise ComputeError(f"individual muscle {base}{suffix}: its rule selects almost nothing on this body")
            vertices, mesh_faces, layer_vertex, depth = muscle_mesh(faces[region], layers.muscle, layers.bone)
            covered = np.unique(faces[region])
            claim = np.zeros(n, bool)
            claim[covered] = True
            taken |= claim | ((neighbours @ claim.astype(np.float64)) > 0)  # a free ring between muscles
            acts_on = rule.acts_on if side > 0 else mirror_joint_name(rule.acts_on)
            muscles.append(Muscle(name=base + suffix, acts_on=acts_on, action=rule.action, region=covered,
                                  region_faces=region.astype(np.int64), vertices=vertices, faces=mesh_faces,
                                  layer_vertex=layer_vertex, depth=depth))
    return muscles


def closed_volume(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Enclosed volume of closed, outward oriented meshes: vertices (..., M, 3), faces (G, 3) -> (...) m^3."""
    v = np.asarray(vertices, dtype=np.float64)
    a, b, c = (v[..., np.asarray(faces)[:, k], :] for k in range(3))
    return np.einsum("...gk,...gk->...", a, np.cross(b, c)) / 6.0


def top_rows(muscle: Muscle) -> tuple[np.ndarray, np.ndarray]:
    """The muscle's top vertices (those on the muscle layer, depth 1) -> (rows into muscle.vertices, the
    position of each one's layer vertex in muscle.region)."""
    rows = np.flatnonzero(muscle.depth == 1.0)
    return rows, np.searchsorted(muscle.region, muscle.layer_vertex[rows])


def belly_on_muscle(muscle: Muscle, region_field: np.ndarray) -> np.ndarray:
    """A field on the muscle's patch of the muscle layer (K, 3), in muscle.region order, as a field on the
    muscle's own vertices (M, 3): the top carries it, the bottom (on the bone side) stays."""
    out = np.zeros_like(muscle.vertices)
    rows, at = top_rows(muscle)
    out[rows] = region_field[at]
    return out


_NODES = np.array([-1.0, 0.0, 1.0, 2.0])
_CUBIC = np.linalg.inv(np.vander(_NODES, 4, increasing=True))


def _cubic_root(volume_at, target, start: np.ndarray, iterations: int = 8) -> np.ndarray:
    """The root near `start` (T,) of V(x) = target, V a cubic in x known by volume_at(x) -> (T,) (a closed
    mesh's volume is a cubic in any one linear parameter of its vertices): its coefficients from four values,
    then Newton on the polynomial."""
    values = np.stack([volume_at(np.full(len(start), node)) for node in _NODES], axis=1) - np.asarray(target)[..., None]
    c = values @ _CUBIC.T                                     # (T, 4): c0 + c1 x + c2 x^2 + c3 x^3
    x = np.array(start, dtype=np.float64)
    for _ in range(iterations):
        f = c[:, 0] + x * (c[:, 1] + x * (c[:, 2] + x * c[:, 3]))
        slope = c[:, 1] + x * (2 * c[:, 2] + 3 * x * c[:, 3])
        x = x - np.divide(f, slope, out=np.zeros_like(f), where=np.abs(slope) > 1e-300)
    return x


def thickness_pairs(muscle: Muscle) -> tuple[np.ndarray, np.ndarray]:
    """(top rows (K,), bottom rows (K,)): each top vertex of the muscle and the bottom vertex under it (the
    same layer vertex)."""
    top, bottom = np.flatnonzero(muscle.depth == 1.0), np.flatnonzero(muscle.depth < 1.0)
    order = np.argsort(muscle.layer_vertex[bottom])
    at = np.searchsorted(muscle.layer_vertex[bottom][order], muscle.layer_vertex[top])
    return top, bottom[order][at]


def keep_volume(rest: np.ndarray, faces: np.ndarray, moved: np.ndarray, top: np.ndarray,
                bottom: np.ndarray) -> np.ndarray:
    """An incompressible muscle: moved (T, M, 3) vertices of a closed muscle whose rest vertices are rest
    (M, 3) -> the same with each top vertex moved along its segment from the bottom vertex under it (rows
    `top`, `bottom` from `thickness_pairs`) by the factor kappa (T,) that restores the rest volume (a
    stretched muscle thins, a compressed one thickens; `_cubic_root` from kappa = 1)."""
    target = closed_volume(rest, faces)
    moved = np.array(moved, dtype=np.float64)
    # frames that keep the volume already (the bind pose) stay exactly as they are
    off = np.abs(closed_volume(moved, faces) - target) > 1e-12 * abs(target)
    if not off.any():
        return moved
    whole, moved = moved, moved[off]
    base, span = moved[:, bottom], moved[:, top] - moved[:, bottom]

    def volume_at(kappa):
        x = moved.copy()
        x[:, top] = base + kappa[:, None, None] * span
        return closed_volume(x, faces)

    kappa = np.clip(_cubic_root(volume_at, target, np.ones(len(moved))), 0.2, 5.0)
    moved[:, top] = base + kappa[:, None, None] * span
    whole[off] = moved
    return whole
