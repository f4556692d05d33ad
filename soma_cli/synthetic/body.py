"""The synthetic subject's body: a closed skin mesh in a T-pose bind shape, a 31-joint CMU-named skeleton and
normalised skin weights, built from the bundled CC0 MakeHuman hm08 base mesh and MPFB2's `cmu_mb` rig
(soma_cli/data/makehuman/SOURCE.md says which file came from where).

Conventions: metres, Y up, +Z the body's front, +X the body's left; faces counter-clockwise seen from outside.

How `load_body` builds it (numbered as in the code):
1. Read base.obj: all 19,158 vertices (the joint cubes that place the rig's joints are helper geometry
   outside the body group) and the `body` group's 13,378 quads (vertices 0..13,379); decimetres -> metres.
   Each quad is split along its shorter diagonal.
2. Joints: MPFB2's rig.cmu_mb.json places each bone's head and tail by strategy CUBE (the mean of the named
   joint cube, a vertex group of basemesh_vertex_groups.json given as inclusive index ranges) or MEAN (the
   mean of the listed vertices). A joint sits at its bone's head. The rig's `default_position` entries are
   positions on MPFB's *default-shaped* human, a few cm off the raw base mesh, and are not used.
3. Weights: MPFB2's weights.cmu_mb.json, restricted to the body vertices, renormalised per vertex (the
   file's sums are 1 +- 1e-4).
4. Closing the pockets: the body group is already a closed surface, but its eyes and mouth are deep
   inward pockets (the eye sockets and the mouth cavity, reached through the eyelid and lip slits). An
   inward offset of a pocket grows instead of shrinking, so the muscle and bone layers would cross there.
   A pocket is a connected set of at least `POCKET_MIN_VERTICES` vertices that see the outside along fewer
   than `POCKET_VISIBILITY` of the unoccluded directions of their hemisphere (`ambient_visibility`, ray
   casting; only vertices within 3 rings of one whose normal ray hits the body are tested), grown through
   neighbours seeing less than `POCKET_RIM_VISIBILITY` (the slit walls). Each pocket is cut out; its rim
   loop is closed without new vertices by ear-clipping its projection on a plane (`_cap_loop`), and the
   folds around the rim (eyelid margins, lip corners) are smoothed (`RIM_SMOOTHING_STEPS` Laplacian steps
   on `RIM_SMOOTHING_RINGS` rings). The result is checked to be a closed, oriented genus-0 surface. The
   bundled mesh has three pockets (two eyes, the mouth): 13,380 -> 12,262 vertices.
5. T-pose bind shape: the mesh rests in an A-pose (arms ~50 deg down, elbows bent forward, wrists bent).
   Per side, analytic shortest-arc rotations straighten the arm chain along +-X: the upper arm
   (shoulder -> elbow) first, then the forearm (elbow -> wrist), then the hand (wrist -> middle-finger
   knuckle, the mean of joint cube `joint-?-finger-3-1`). These are local rotations of LeftArm,
   LeftForeArm, LeftHand (and the Right ones); forward kinematics of the A-pose skeleton with them and
   linear blend skinning (soma_cli.body) give the bind vertices and joints. The MPFB T-pose file is not
   used (its angles are in Blender bone-roll frames of MPFB's default-shaped human). The legs keep their
   ~6 deg A-pose spread. Spots where no inward direction sees every face around a vertex (a folded
   star: none on the bundled mesh, a few on decimated ones) are smoothed away (`relax_folds`).
6. Skeleton: bind world transforms are pure translations to the bind joint positions, so the rest
   (bind) pose of a BVH written with `offsets` has identity local rotations. Joint order is the CMU
   (cgspeed) BVH order, root Hips = 0, parents before children; MPFB's LeftHandFinger1/RightHandFinger1
   take the CMU names LeftHandIndex1/RightHandIndex1.
7. Optional decimation (`n_vertices`): open3d quadric decimation, checked to stay a closed genus-0
   surface, then `relax_folds`; weights at each new vertex are interpolated (barycentric) at its closest
   point on the full surface. Below ~3,000 vertices the relaxation blunts finger and toe tips (up to
   ~7 mm at 3,000 vertices, ~20 mm at 2,000).
"""

from __future__ import annotations

import gzip
import json
from dataclasses import dataclass
from importlib import resources

import numpy as np

from soma_cli.errors import ComputeError, InputError

JOINT_NAMES: tuple[str, ...] = (
    "Hips",
    "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RHipJoint", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
    "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandIndex1", "LThumb",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RightHandIndex1", "RThumb",
)
"""The CMU (cgspeed) BVH joints in their file order."""

def mirror_joint_name(name: str) -> str:
    """The other side's joint name (LeftArm <-> RightArm, LHipJoint <-> RHipJoint, LThumb <-> RThumb); midline
    names unchanged."""
    for a, b in (("Left", "Right"), ("Right", "Left")):
        if name.startswith(a):
            return b + name[len(a):]
    if name[:1] in "LR" and name[1:2].isupper():
        return {"L": "R", "R": "L"}[name[0]] + name[1:]
    return name


RIG_BONE_NAME = {"LeftHandIndex1": "LeftHandFinger1", "RightHandIndex1": "RightHandFinger1"}
"""Joints whose bone is named differently in MPFB2's rig.cmu_mb.json (all others: the same name)."""

BODY_VERTEX_COUNT = 13_380
"""Vertices 0..13,379 of base.obj are the `body` group."""

DECIMETRE = 0.1

POCKET_VISIBILITY = 0.05
POCKET_MIN_VERTICES = 50
POCKET_RIM_VISIBILITY = 0.3
RIM_SMOOTHING_RINGS = 4
RIM_SMOOTHING_STEPS = 10
POCKET_DIRECTIONS = 96
FOLD_MARGIN = 0.05
FOLD_RELAX_ROUNDS = 50
MIN_DECIMATED_VERTICES = 500

_DATA = ("data", "makehuman")


@dataclass(frozen=True, eq=False)
class Body:
    """The bind-pose body (T-pose), metres, Y up.

    vertices: (N, 3) float64 skin; faces: (F, 3) int32, counter-clockwise from outside, a closed genus-0
    surface; weights: (N, J) float64, rows sum to 1; joint_names: J names, CMU BVH order; parents: (J,)
    int32, -1 for the root Hips (index 0), parents before children; offsets: (J, 3) float64 rest offset of
    each joint from its parent (the root's: its bind position), identity local rotations at rest;
    bind_world: (J, 4, 4) float64 bind world transforms, pure translations; end_offsets: (J, 3) float64,
    each bone's tail relative to its head in the bind pose (the End Site offset of a leaf joint).
    """

    vertices: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    joint_names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    bind_world: np.ndarray
    end_offsets: np.ndarray

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def joint_positions(self) -> np.ndarray:
        """(J, 3) bind world joint positions."""
        return self.bind_world[:, :3, 3]

    def joint_index(self, name: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise InputError(f"no joint named {name!r}; joints are {', '.join(self.joint_names)}") from None


# ------------------------------------------------------------------------------------------- reading


def _data_file(*parts: str):
    return resources.files("soma_cli").joinpath(*_DATA, *parts)


def _read_json(*parts: str):
    path = _data_file(*parts)
    raw = path.read_bytes()
    if str(path).endswith(".gz"):
        raw = gzip.decompress(raw)
    return json.loads(raw)


def read_base_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The bundled hm08 base.obj -> (all vertices (19158, 3) float64 metres, body quads (13378, 4) int64).

    Only `v` lines and the `f` lines of group `body` are read (OBJ indices are 1-based; texture indices are
    dropped)."""
    text = gzip.decompress(_data_file("base.obj.gz").read_bytes()).decode("ascii")
    vertex_lines, quad_lines, group = [], [], None
    for line in text.splitlines():
        if line.startswith("v "):
            vertex_lines.append(line[2:])
        elif line.startswith("g "):
            group = line[2:].strip()
        elif line.startswith("f ") and group == "body":
            quad_lines.append(line[2:])
    vertices = np.array(" ".join(vertex_lines).split(), dtype=np.float64).reshape(-1, 3) * DECIMETRE
    corners = " ".join(quad_lines).split()
    quads = np.array([c.split("/", 1)[0] for c in corners], dtype=np.int64).reshape(-1, 4) - 1
    if quads.size == 0 or quads.max() >= BODY_VERTEX_COUNT or quads.min() < 0:
        raise ComputeError("bundled base.obj: the body group does not index vertices 1..13380; reinstall soma")
    return vertices, quads


def triangulate_quads(vertices: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Quads (Q, 4) -> triangles (2Q, 3), each quad split along its shorter diagonal (keeps the order)."""
    a, b, c, d = (quads[:, k] for k in range(4))
    ac = np.linalg.norm(vertices[a] - vertices[c], axis=1)
    bd = np.linalg.norm(vertices[b] - vertices[d], axis=1)
    use_ac = (ac <= bd)[:, None]
    first = np.where(use_ac, np.stack([a, b, c], 1), np.stack([a, b, d], 1))
    second = np.where(use_ac, np.stack([a, c, d], 1), np.stack([b, c, d], 1))
    return np.stack([first, second], 1).reshape(-1, 3)


def _group_indices(groups: dict, name: str) -> np.ndarray:
    return np.concatenate([np.arange(lo, hi + 1) for lo, hi in groups[name]])


def _place(spec: dict, all_vertices: np.ndarray, groups: dict) -> np.ndarray:
    if spec["strategy"] == "CUBE":
        return all_vertices[_group_indices(groups, spec["cube_name"])].mean(axis=0)
    if spec["strategy"] == "MEAN":
        return all_vertices[np.asarray(spec["vertex_indices"], dtype=np.int64)].mean(axis=0)
    raise ComputeError(f"bundled rig.cmu_mb.json: unknown joint strategy {spec['strategy']!r}")


def read_rig(all_vertices: np.ndarray):
    """Joints of rig.cmu_mb.json on the raw base mesh -> (parents (J,), heads (J, 3), tails (J, 3),
    hand_axis_points (2, 3) = middle-finger knuckles (left, right)), joints in `JOINT_NAMES` order."""
    rig = _read_json("mpfb2", "rig.cmu_mb.json")
    groups = _read_json("mpfb2", "basemesh_vertex_groups.json")
    bone_of = [RIG_BONE_NAME.get(n, n) for n in JOINT_NAMES]
    joint_of_bone = {b: j for j, b in enumerate(bone_of)}
    if set(rig) != set(bone_of):
        raise ComputeError("bundled rig.cmu_mb.json does not have the 31 CMU bones; reinstall soma")
    parents = np.array([joint_of_bone[rig[b]["parent"]] if rig[b]["parent"] else -1 for b in bone_of], np.int32)
    heads = np.stack([_place(rig[b]["head"], all_vertices, groups) for b in bone_of])
    tails = np.stack([_place(rig[b]["tail"], all_vertices, groups) for b in bone_of])
    knuckles = np.stack([all_vertices[_group_indices(groups, f"joint-{s}-finger-3-1")].mean(0) for s in "lr"])
    return parents, heads, tails, knuckles


def read_weights(n_vertices: int) -> np.ndarray:
    """weights.cmu_mb.json for vertices 0..n_vertices-1 -> (n_vertices, J) float64, rows renormalised."""
    table = _read_json("mpfb2", "weights.cmu_mb.json.gz")["weights"]
    weights = np.zeros((n_vertices, len(JOINT_NAMES)))
    for j, name in enumerate(JOINT_NAMES):
        pairs = np.asarray(table.get(RIG_BONE_NAME.get(name, name), []), dtype=np.float64).reshape(-1, 2)
        index = pairs[:, 0].astype(np.int64)
        keep = index < n_vertices
        weights[index[keep], j] = pairs[keep, 1]
    total = weights.sum(axis=1, keepdims=True)
    if np.any(total <= 0.5):
        raise ComputeError("bundled weights.cmu_mb.json leaves body vertices unweighted; reinstall soma")
    return weights / total


# ----------------------------------------------------------------------------------- surface checks


def closed_surface_problem(n_vertices: int, faces: np.ndarray) -> str | None:
    """Why `faces` is not a closed, consistently oriented, connected genus-0 2-manifold over all
    `n_vertices` vertices, or None when it is.

    Every directed edge must occur once and its reverse once (closed, edge-manifold, oriented); the faces
    must be connected and use every vertex; then the Euler characteristic V - E + F is 2 exactly when the
    surface has no handle and no pinched (non-manifold) vertex, each of which lowers it."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    faces = np.asarray(faces, dtype=np.int64)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = directed[:, 0] * n_vertices + directed[:, 1]
    unique_key, counts = np.unique(key, return_counts=True)
    if np.any(counts > 1):
        return f"{int(np.sum(counts > 1))} directed edges are used twice (non-manifold or flipped faces)"
    reverse = directed[:, 1] * n_vertices + directed[:, 0]
    if not np.all(np.isin(reverse, unique_key)):
        return f"{int(np.sum(~np.isin(reverse, unique_key)))} edges lie on a boundary (the surface has holes)"
    used = np.zeros(n_vertices, bool)
    used[faces.ravel()] = True
    if not used.all():
        return f"{int(np.sum(~used))} vertices are not used by any face"
    graph = sp.csr_matrix((np.ones(len(directed)), (directed[:, 0], directed[:, 1])), shape=(n_vertices,) * 2)
    n_parts = connected_components(graph, directed=False)[0]
    if n_parts != 1:
        return f"the surface has {n_parts} separate parts"
    euler = n_vertices - len(directed) // 2 + len(faces)
    if euler != 2:
        return f"Euler characteristic {euler} != 2 (handles or pinched vertices)"
    return None


def vertex_adjacency(faces: np.ndarray, n_vertices: int):
    """The 0/1 vertex adjacency (N, N) CSR of a triangle mesh (no self loops), straight from the faces'
    directed edges (no edge sort)."""
    import scipy.sparse as sp

    faces = np.asarray(faces, dtype=np.int64)
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2], faces[:, 1], faces[:, 2], faces[:, 0]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0], faces[:, 0], faces[:, 1], faces[:, 2]])
    adjacency = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
    adjacency.data[:] = 1.0  # an edge shared by two faces was summed twice
    return adjacency


def neighbour_mean(faces: np.ndarray, n_vertices: int):
    """The row-normalised vertex adjacency (N, N) CSR: (P x)_i = mean of x over the neighbours of i."""
    import scipy.sparse as sp

    adjacency = vertex_adjacency(faces, n_vertices)
    return (sp.diags(1.0 / np.asarray(adjacency.sum(axis=1)).ravel()) @ adjacency).tocsr()


def _fibonacci_directions(n: int, seed: int) -> np.ndarray:
    """n quasi-uniform unit directions (n, 3), turned by a random rotation drawn from `seed`."""
    from scipy.spatial.transform import Rotation

    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (1.0 + 5.0**0.5) * k
    r = np.sqrt(1.0 - z * z)
    directions = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    return directions @ Rotation.random(random_state=seed).as_matrix().T


def raycasting_scene(vertices: np.ndarray, faces: np.ndarray):
    """An open3d ray-casting scene of one triangle mesh."""
    from soma_cli.runtime.imports import import_open3d

    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene


def cast_rays(scene, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Ray hit distances (R,) (inf where a ray escapes) for origins and unit directions (R, 3)."""
    from soma_cli.runtime.imports import import_open3d

    rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
    return scene.cast_rays(import_open3d().core.Tensor(rays))["t_hit"].numpy().astype(np.float64)


def ambient_visibility(vertices: np.ndarray, faces: np.ndarray, which: np.ndarray | None = None,
                       n_directions: int = POCKET_DIRECTIONS, seed: int = 0) -> np.ndarray:
    """Fraction of the directions of each vertex's outer hemisphere along which it sees the outside:
    vertices (N, 3), faces (F, 3), which: (N,) bool, the vertices to test (default all) -> (N,) in [0, 1]
    (1 for untested vertices). Directions within ~6 deg of the tangent plane are skipped (grazing rays hit
    the vertex's own neighbours)."""
    from soma_cli.geometry.mesh_ops import vertex_normals

    normals = vertex_normals(vertices, faces)
    tested = np.flatnonzero(np.ones(len(vertices), bool) if which is None else which)
    directions = _fibonacci_directions(n_directions, seed)
    cosine = normals[tested] @ directions.T  # (n, D)
    row, direction = np.nonzero(cosine > 0.1)
    vertex = tested[row]
    origins = vertices[vertex] + 1e-5 * normals[vertex]
    t_hit = cast_rays(raycasting_scene(vertices, faces), origins, directions[direction])
    seen = np.bincount(vertex, weights=np.isinf(t_hit), minlength=len(vertices))
    tried = np.bincount(vertex, minlength=len(vertices))
    return np.where(tried > 0, seen / np.maximum(tried, 1), 1.0)


def _boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Boundary loops of an oriented surface with holes, each as the vertex sequence along the faces'
    boundary edges (a -> b as in a face). Raises ComputeError unless every boundary vertex has one
    outgoing and one incoming boundary edge (simple loops)."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    n = int(faces.max()) + 1
    key = directed[:, 0] * n + directed[:, 1]
    reverse = directed[:, 1] * n + directed[:, 0]
    boundary = directed[~np.isin(reverse, key)]
    if len(np.unique(boundary[:, 0])) != len(boundary) or len(np.unique(boundary[:, 1])) != len(boundary):
        raise ComputeError("closing the body's pockets: a rim is not a simple loop")
    following = dict(zip(boundary[:, 0].tolist(), boundary[:, 1].tolist()))
    loops = []
    while following:
        start = next(iter(following))
        loop = [start]
        nxt = following.pop(start)
        while nxt != start:
            loop.append(nxt)
            nxt = following.pop(nxt)
        loops.append(np.array(loop, dtype=np.int64))
    return loops


def _ear_clip(points: np.ndarray, labels: np.ndarray, forbidden: set) -> np.ndarray:
    """Triangulate a simple polygon (M, 2) given in counter-clockwise order -> (M - 2, 3) corner indices,
    each triangle counter-clockwise: cut off a convex corner whose triangle holds no other polygon vertex
    and whose new chord (between the corners' `labels`) is not in `forbidden` (edges the surface already
    has), repeat."""
    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    remaining = list(range(len(points)))
    triangles = []
    while len(remaining) > 3:
        m = len(remaining)
        for k in range(m):
            i, j, l = remaining[k - 1], remaining[k], remaining[(k + 1) % m]
            a, b, c = points[i], points[j], points[l]
            if cross(a, b, c) <= 0 or (min(labels[i], labels[l]), max(labels[i], labels[l])) in forbidden:
                continue
            others = points[[v for v in remaining if v not in (i, j, l)]]
            inside = ((cross(a, b, others.T) >= 0) & (cross(b, c, others.T) >= 0) & (cross(c, a, others.T) >= 0))
            if not inside.any():
                triangles.append((i, j, l))
                del remaining[k]
                break
        else:
            raise ComputeError("closing the body's pockets: a rim loop does not project to a simple polygon")
    triangles.append(tuple(remaining))
    return np.array(triangles, dtype=np.int64)


def _project_and_clip(reverse: np.ndarray, vertices: np.ndarray, normal: np.ndarray, forbidden: set) -> np.ndarray:
    normal = normal / np.linalg.norm(normal)
    u = np.cross(normal, np.eye(3)[np.argmin(np.abs(normal))])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    centred = vertices[reverse] - vertices[reverse].mean(axis=0)
    flat = np.stack([centred @ u, centred @ v], axis=1)
    x, y = flat[:, 0], flat[:, 1]
    if np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) < 0:
        flat[:, 0] = -x
    return reverse[_ear_clip(flat, reverse, forbidden)]


def _cap_loop(loop: np.ndarray, vertices: np.ndarray, outward: np.ndarray, forbidden: set) -> np.ndarray:
    """Faces (len(loop) - 2, 3) closing one boundary loop (a -> b along the surface's faces) without new
    vertices. The loop, reversed so the cap continues the surface's orientation, is projected onto a plane
    and ear-clipped; the cap is then a graph over that plane and cannot cross itself. Planes tried, first
    that gives a simple polygon wins: the one facing `outward` (3,) (away from the pocket), then the loop's
    least-squares plane, then the plane across its middle principal axis (a slit that curves around the
    face projects simply onto the frontal plane). Chords in `forbidden` ((a, b) with a < b: edges the
    surface has already) are never drawn, so the cap adds no second copy of an edge."""
    reverse = loop[::-1]
    axes = np.linalg.svd(vertices[loop] - vertices[loop].mean(axis=0), full_matrices=False)[2]
    for normal in (outward, axes[2], axes[1]):
        try:
            return _project_and_clip(reverse, vertices, normal, forbidden)
        except ComputeError:
            continue
    raise ComputeError("closing the body's pockets: a rim loop does not project to a simple polygon")


def close_pockets(vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray, seed: int = 0):
    """Cut out the skin's inward pockets (eye sockets, mouth cavity) and cap their rims (module docstring,
    step 4): (N, 3), (F, 3), (N, J) -> (vertices, faces, weights, n_pockets) with the pockets' vertices
    dropped (the caps add none); `seed` turns the visibility test's ray directions."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    from soma_cli.geometry.mesh_ops import vertex_normals

    n = len(vertices)
    # only vertices near one whose normal ray hits the body can lie in a pocket: test those (3 rings)
    normals = vertex_normals(vertices, faces)
    candidate = np.isfinite(cast_rays(raycasting_scene(vertices, faces), vertices + 1e-5 * normals, normals))
    adjacency = vertex_adjacency(faces, n)
    for _ in range(3):
        candidate |= (adjacency @ candidate.astype(np.float64)) > 0
    visibility = ambient_visibility(vertices, faces, which=candidate, seed=seed)
    deep = visibility < POCKET_VISIBILITY
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    inner = edges[deep[edges[:, 0]] & deep[edges[:, 1]]]
    graph = sp.csr_matrix((np.ones(len(inner)), (inner[:, 0], inner[:, 1])), shape=(n, n))
    labels = connected_components(graph, directed=False)[1]
    sizes = np.bincount(labels[deep], minlength=labels.max() + 1)
    pocket = deep & (sizes[labels] >= POCKET_MIN_VERTICES)
    if not pocket.any():
        return vertices, faces, weights, 0
    # the slit walls (eyelid and lip margins facing each other) go with the pocket: grow it through
    # neighbours that see little of the outside
    shallow = visibility < POCKET_RIM_VISIBILITY
    while True:
        grown = pocket | (((adjacency @ pocket.astype(np.float64)) > 0) & shallow)
        if grown.sum() == pocket.sum():
            break
        pocket = grown
    # keep the largest face-connected remainder: islands left inside a pocket go with it
    kept = faces[~pocket[faces].any(axis=1)]
    face_graph_edges = np.concatenate([kept[:, [0, 1]], kept[:, [1, 2]]])
    graph = sp.csr_matrix((np.ones(len(face_graph_edges)), (face_graph_edges[:, 0], face_graph_edges[:, 1])),
                          shape=(n, n))
    labels = connected_components(graph, directed=False)[1]
    main = np.bincount(labels[kept[:, 0]]).argmax()
    kept = kept[labels[kept[:, 0]] == main]
    loops = _boundary_loops(kept)
    # a rim faces away from its pocket: from the centroid of the removed vertices nearest to it
    removed = np.flatnonzero(~np.isin(np.arange(n), kept))
    kept_edges = np.sort(np.concatenate([kept[:, [0, 1]], kept[:, [1, 2]], kept[:, [2, 0]]]), axis=1)
    edge_key = np.unique(kept_edges[:, 0] * n + kept_edges[:, 1])
    forbidden = set(zip((edge_key // n).tolist(), (edge_key % n).tolist()))
    caps = []
    for loop in loops:
        rim = vertices[loop].mean(axis=0)
        near = removed[np.linalg.norm(vertices[removed] - rim, axis=1) < 2.0 * np.ptp(vertices[loop], axis=0).max()]
        caps.append(_cap_loop(loop, vertices, rim - vertices[near].mean(axis=0), forbidden))
    faces = np.concatenate([kept] + caps)
    used = np.zeros(len(vertices), bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    vertices, faces, weights = vertices[used], remap[faces], weights[used]
    # the slit margins (eyelid folds, lip corners) are mm-sized folds around a now recessed cap: smooth
    # them out so the skin can be offset inward
    near_rim = np.zeros(len(vertices), bool)
    near_rim[remap[np.concatenate(loops)]] = True
    smoothing = neighbour_mean(faces, len(vertices))
    for _ in range(RIM_SMOOTHING_RINGS):
        near_rim |= (smoothing @ near_rim.astype(np.float64)) > 0
    for _ in range(RIM_SMOOTHING_STEPS):
        vertices[near_rim] = 0.5 * vertices[near_rim] + 0.5 * (smoothing @ vertices)[near_rim]
    return vertices, faces, weights, len(loops)


# ------------------------------------------------------------------------------------- offset directions


def incident_face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normals of the faces around each vertex: (N, 3), (F, 3) -> (N, K, 3), K the largest valence;
    vertices with fewer faces repeat one of theirs (which leaves a minimum over the K unchanged)."""
    faces = np.asarray(faces, dtype=np.int64)
    normal = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    corner_vertex = faces.ravel()
    order = np.argsort(corner_vertex, kind="stable")
    corner_vertex, corner_face = corner_vertex[order], np.repeat(np.arange(len(faces)), 3)[order]
    counts = np.bincount(corner_vertex, minlength=len(vertices))
    start = np.cumsum(counts) - counts
    table = np.repeat(corner_face[start][:, None], counts.max(), axis=1)
    table[corner_vertex, np.arange(len(corner_vertex)) - start[corner_vertex]] = corner_face
    return normal[table]


def kernel_directions(vertices: np.ndarray, faces: np.ndarray, initial: np.ndarray, target: float = 0.3,
                      steps: int = 300) -> tuple[np.ndarray, np.ndarray]:
    """Offset directions that see every face around their vertex from the front.

    A vertex can move inward along -d without flipping its faces (to first order) when d . N_f > 0 for
    each incident face normal N_f; the margin is min_f d . N_f. Starting from `initial` (N, 3) unit, each
    vertex whose margin is below `target` climbs the soft-min of its d . N_f (steps of 0.1 along the
    softmax(-d . N_f / 0.02)-weighted face normals, the best direction kept) until it reaches `target`.
    Returns (directions (N, 3) unit, margins (N,)); a margin <= 0 means the vertex's star is folded (no
    direction sees all its faces)."""
    normals = incident_face_normals(vertices, faces)
    directions = np.array(initial, dtype=np.float64)
    best = directions.copy()
    margin = np.einsum("nkj,nj->nk", normals, directions).min(axis=1)
    active = np.flatnonzero(margin < target)
    for _ in range(steps):
        if active.size == 0:
            break
        around, d = normals[active], directions[active]
        cosine = np.einsum("nkj,nj->nk", around, d)
        soft = np.exp(-(cosine - cosine.min(axis=1, keepdims=True)) / 0.02)
        d = d + 0.1 * np.einsum("nk,nkj->nj", soft / soft.sum(axis=1, keepdims=True), around)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        directions[active] = d
        new_margin = np.einsum("nkj,nj->nk", around, d).min(axis=1)
        better = new_margin > margin[active]
        best[active[better]], margin[active[better]] = d[better], new_margin[better]
        active = active[margin[active] < target]
    return best, margin


def relax_folds(vertices: np.ndarray, faces: np.ndarray, min_margin: float = FOLD_MARGIN,
                rounds: int = FOLD_RELAX_ROUNDS) -> np.ndarray:
    """Smooth the few folded spots of a surface (mouth corners, toe webs of a decimated mesh) until every
    vertex has an offset direction with `kernel_directions` margin >= `min_margin`: each round moves the
    failing vertices and their neighbours halfway to their neighbours' mean. (N, 3), (F, 3) -> (N, 3)."""
    from soma_cli.geometry.mesh_ops import vertex_normals

    mean_of_neighbours = neighbour_mean(faces, len(vertices))
    vertices = np.array(vertices, dtype=np.float64)
    for _ in range(rounds):
        margin = kernel_directions(vertices, faces, vertex_normals(vertices, faces), target=min_margin)[1]
        folded = margin < min_margin
        if not folded.any():
            return vertices
        move = folded | ((mean_of_neighbours @ folded.astype(np.float64)) > 0)
        vertices[move] = 0.5 * vertices[move] + 0.5 * (mean_of_neighbours @ vertices)[move]
    raise ComputeError(f"the body surface keeps {int(folded.sum())} folded vertices after {rounds} smoothing "
                       "rounds")


# ---------------------------------------------------------------------------------------------- pose


def shortest_arc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) that turns direction a (3,) onto direction b (3,) (not antiparallel)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        return np.eye(3)
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def t_pose_local_rotations(parents: np.ndarray, heads: np.ndarray, knuckles: np.ndarray) -> np.ndarray:
    """Local rotations (J, 3, 3) that bring the A-pose skeleton (joint positions `heads` (J, 3), identity
    rest rotations) into the T-pose: per side, world shortest arcs R_arm (shoulder->elbow onto +-X), then
    R_fore (the turned elbow->wrist onto +-X), then R_hand (the turned wrist->knuckle onto +-X), as local
    rotations R_arm, R_arm^T R_fore, R_fore^T R_hand (the shoulder chain above stays at identity)."""
    local = np.broadcast_to(np.eye(3), (len(parents), 3, 3)).copy()
    for side, sign, knuckle in (("Left", 1.0, knuckles[0]), ("Right", -1.0, knuckles[1])):
        arm, fore, hand = (JOINT_NAMES.index(side + n) for n in ("Arm", "ForeArm", "Hand"))
        target = np.array([sign, 0.0, 0.0])
        shoulder, elbow, wrist = heads[arm], heads[fore], heads[hand]
        r_arm = shortest_arc(elbow - shoulder, target)
        r_fore = shortest_arc(r_arm @ (wrist - elbow), target) @ r_arm
        r_hand = shortest_arc(r_fore @ (knuckle - wrist), target) @ r_fore
        local[arm], local[fore], local[hand] = r_arm, r_arm.T @ r_fore, r_fore.T @ r_hand
    return local


def _pose_to_bind(parents, heads, tails, vertices, weights, local_rotations):
    """Skin the A-pose mesh into the pose `local_rotations` -> (bind vertices (N, 3), bind joint positions
    (J, 3), bind bone tails (J, 3))."""
    from soma_cli.body.kinematics import forward_kinematics, transform_points
    from soma_cli.body.lbs import linear_blend_skinning, relative_transforms

    offsets = heads - np.where(parents[:, None] >= 0, heads[np.maximum(parents, 0)], 0.0)
    identity = np.broadcast_to(np.eye(3), local_rotations.shape)
    rest_world = forward_kinematics(parents, identity, offsets)
    posed_world = forward_kinematics(parents, local_rotations, offsets)
    transforms = relative_transforms(posed_world[None], rest_world)
    bind_vertices = linear_blend_skinning(vertices, weights, transforms)[0]
    bind_tails = transform_points(transforms[0], tails)
    return bind_vertices, posed_world[:, :3, 3], bind_tails


# ----------------------------------------------------------------------------------------- decimation


def transfer_weights(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray):
    """Per-vertex attributes at arbitrary points: barycentric interpolation of `weights` (N, K) at each
    point's closest point on the surface (vertices (N, 3), faces (F, 3)) -> (P, K), rows renormalised."""
    from soma_cli.runtime.imports import import_open3d

    closest = raycasting_scene(vertices, faces).compute_closest_points(
        import_open3d().core.Tensor(points.astype(np.float32)))
    triangle = faces[closest["primitive_ids"].numpy().astype(np.int64)]
    uv = closest["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1).clip(0.0, 1.0)
    out = np.einsum("pk,pkj->pj", bary, weights[triangle])
    return out / out.sum(axis=1, keepdims=True)


def decimate(vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray, n_vertices: int):
    """Quadric decimation to about `n_vertices` (a closed genus-0 mesh has F = 2 V - 4 faces) ->
    (vertices, faces int32, weights); ComputeError when the result is not a closed genus-0 surface."""
    from soma_cli.runtime.imports import import_open3d

    o3d = import_open3d()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
    coarse = mesh.simplify_quadric_decimation(target_number_of_triangles=2 * n_vertices - 4)
    coarse.remove_unreferenced_vertices()
    new_vertices = np.asarray(coarse.vertices, dtype=np.float64).copy()
    new_faces = np.asarray(coarse.triangles, dtype=np.int64).copy()
    problem = closed_surface_problem(len(new_vertices), new_faces)
    if problem is not None:
        raise ComputeError(f"decimating the body to {n_vertices} vertices broke the surface: {problem}; "
                           "ask for more vertices")
    return new_vertices, new_faces.astype(np.int32), transfer_weights(new_vertices, vertices, faces, weights)


# --------------------------------------------------------------------------------------------- public


def load_body(n_vertices: int | None = None, seed: int = 0) -> Body:
    """The bundled body in its T-pose bind shape (module docstring, steps 1-7).

    n_vertices: None for the full mesh (13,380 body vertices less the pockets plus their caps), else the
    vertex count to decimate to (>= 500; a count at or above the full one gives the full mesh).
    seed: turns the ray directions of the pocket visibility test (step 4); the default gives the
    documented mesh."""
    if n_vertices is not None and int(n_vertices) < MIN_DECIMATED_VERTICES:
        raise InputError(f"n_vertices={n_vertices}: the body needs at least {MIN_DECIMATED_VERTICES} vertices "
                         "to stay a closed surface; ask for more")
    all_vertices, quads = read_base_mesh()
    vertices = all_vertices[:BODY_VERTEX_COUNT]
    faces = triangulate_quads(vertices, quads)
    parents, heads, tails, knuckles = read_rig(all_vertices)
    weights = read_weights(BODY_VERTEX_COUNT)

    vertices, faces, weights, _ = close_pockets(vertices, faces, weights, seed=seed)
    problem = closed_surface_problem(len(vertices), faces)
    if problem is not None:
        raise ComputeError(f"closing the body's pockets left a broken surface: {problem}")

    local = t_pose_local_rotations(parents, heads, knuckles)
    vertices, joints, bind_tails = _pose_to_bind(parents, heads, tails, vertices, weights, local)
    vertices = relax_folds(vertices, faces)

    if n_vertices is not None and int(n_vertices) < len(vertices):
        vertices, faces, weights = decimate(vertices, faces, weights, int(n_vertices))
        vertices = relax_folds(vertices, faces)

    offsets = joints - np.where(parents[:, None] >= 0, joints[np.maximum(parents, 0)], 0.0)
    bind_world = np.broadcast_to(np.eye(4), (len(parents), 4, 4)).copy()
    bind_world[:, :3, 3] = joints
    return Body(vertices=np.ascontiguousarray(vertices, dtype=np.float64),
                faces=np.ascontiguousarray(faces, dtype=np.int32),
                weights=np.ascontiguousarray(weights, dtype=np.float64),
                joint_names=JOINT_NAMES, parents=parents.astype(np.int32), offsets=offsets,
                bind_world=bind_world, end_offsets=bind_tails - joints)
