"""Muscle and bone layers of the synthetic subject: inward offsets of the skin with the skin's topology
(paper section 3.2: M_bind and B_bind share S_bind's faces).

Every vertex moves inward along one direction field n (unit, outward): the area-weighted vertex normals
smoothed `NORMAL_SMOOTHING_STEPS` times, then turned where needed until each sees all faces around its
vertex from the front (synthetic.body.kernel_directions; needed in creases):
    muscle = skin - fat * n,    bone = skin - (fat + muscle_thickness) * n,
so the three layers of a vertex lie on one straight segment and the prisms skin->muscle and muscle->bone are
extrusions of the same triangles. How the two thickness fields (N,) are made (numbered as in the code):
1. Plausible anatomy per body region: `FAT_MM` and `MUSCLE_MM` give a (front, back) thickness in mm for
   each joint's region (the left side's entry also serves the right). A vertex blends the regions by its
   skin weights, then front and back by s = clip(0.5 + 0.75 n_z, 0, 1) (+Z is the body's front), so the
   belly carries more fat than the back and the calf more muscle than the shin. `fat_scale` and
   `muscle_scale` scale the tables (a leaner or a fatter subject).
2. Both fields are smoothed (`SMOOTHING_STEPS` steps of x <- x/2 + (mean of the neighbours)/2).
3. Thin parts and tight curves (fingers, ears, toes, wrists, the nose) cannot hold that much: fat + muscle
   is capped at the smaller of `DEPTH_CAP` x h / 2, with h the body's local thickness along -n (a ray
   cast into the closed skin), and `CURVATURE_CAP` x the radius of the tightest convex normal curvature
   (`convex_curvature`; an inward offset deeper than that radius inverts). The cap itself is smoothed
   downwards (min of itself and its smoothed copy); fat keeps its value up to half the cap and the muscle
   takes what is left.
4. Repair: prisms must have positive volume (checked on the three tetrahedra of each prism, a stronger
   condition than the prism volume) and neither inner layer may cross itself or the layer above it
   (edge-triangle crossings, `layer_crossings`). Where either fails, both thicknesses of the offending
   vertices and their neighbours are cut by `REPAIR_FACTOR` and step 4 is repeated (at most
   `REPAIR_ROUNDS` rounds); a layer still broken after that is a ComputeError.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from soma_cli.errors import ComputeError
from soma_cli.synthetic.body import mirror_joint_name

FAT_MM: dict[str, tuple[float, float]] = {
    "Hips": (16.0, 22.0), "LHipJoint": (18.0, 24.0), "LeftUpLeg": (14.0, 14.0), "LeftLeg": (4.0, 7.0),
    "LeftFoot": (3.0, 3.0), "LeftToeBase": (2.0, 2.0),
    "LowerBack": (25.0, 10.0), "Spine": (18.0, 8.0), "Spine1": (10.0, 7.0),
    "Neck": (5.0, 5.0), "Neck1": (4.0, 4.0), "Head": (3.0, 3.0),
    "LeftShoulder": (8.0, 8.0), "LeftArm": (8.0, 10.0), "LeftForeArm": (5.0, 5.0), "LeftHand": (2.0, 2.0),
    "LeftFingerBase": (2.0, 2.0), "LeftHandIndex1": (1.5, 1.5), "LThumb": (1.5, 1.5),
}
"""Subcutaneous fat (skin -> muscle) per region, (front, back) in mm: thick on belly, hips and thighs, thin on
hands, face and shins."""

MUSCLE_MM: dict[str, tuple[float, float]] = {
    "Hips": (20.0, 45.0), "LHipJoint": (35.0, 45.0), "LeftUpLeg": (45.0, 45.0), "LeftLeg": (6.0, 30.0),
    "LeftFoot": (5.0, 5.0), "LeftToeBase": (3.0, 3.0),
    "LowerBack": (12.0, 30.0), "Spine": (12.0, 25.0), "Spine1": (22.0, 25.0),
    "Neck": (15.0, 15.0), "Neck1": (12.0, 12.0), "Head": (4.0, 4.0),
    "LeftShoulder": (22.0, 25.0), "LeftArm": (25.0, 25.0), "LeftForeArm": (15.0, 15.0), "LeftHand": (4.0, 4.0),
    "LeftFingerBase": (3.0, 3.0), "LeftHandIndex1": (2.0, 2.0), "LThumb": (2.0, 2.0),
}
"""Muscle (muscle -> bone) per region, (front, back) in mm: thick on thighs, glutes, upper arms, chest and
calves, thin on shins, hands, feet and head."""

NORMAL_SMOOTHING_STEPS = 10
SMOOTHING_STEPS = 20
DEPTH_CAP = 0.7
CURVATURE_CAP = 1.0
REPAIR_FACTOR = 0.8
REPAIR_ROUNDS = 30
MIN_TET_FRACTION = 0.02
"""A prism's three tetrahedra must each keep at least this fraction of (triangle area x depth / 3)."""


@dataclass(frozen=True, eq=False)
class Layers:
    """Three layers with the skin's topology (metres): skin, muscle, bone (N, 3) float64; faces (F, 3) int32;
    normals (N, 3) the unit outward offset directions; fat, muscle_thickness (N,) float64 the offsets
    skin->muscle and muscle->bone along them."""

    skin: np.ndarray
    muscle: np.ndarray
    bone: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    fat: np.ndarray
    muscle_thickness: np.ndarray




def region_table(table: dict[str, tuple[float, float]], joint_names) -> np.ndarray:
    """(J, 2) metres: each joint's (front, back) entry of `table` (mm), right joints from their left twin."""
    out = np.zeros((len(joint_names), 2))
    for name, value in table.items():
        for side in {name, mirror_joint_name(name)}:
            if side in joint_names:
                out[list(joint_names).index(side)] = value
    return out * 1e-3


def smooth(values: np.ndarray, mean_of_neighbours, steps: int) -> np.ndarray:
    """`steps` rounds of x <- x/2 + (P x)/2 on (N,) or (N, k) values."""
    for _ in range(steps):
        values = 0.5 * values + 0.5 * (mean_of_neighbours @ values)
    return values


def smoothed_normals(vertices: np.ndarray, faces: np.ndarray, mean_of_neighbours,
                     steps: int = NORMAL_SMOOTHING_STEPS) -> np.ndarray:
    """Area-weighted vertex normals, smoothed `steps` times (renormalised each step) -> (N, 3) unit."""
    from soma_cli.geometry.mesh_ops import vertex_normals

    normals = vertex_normals(vertices, faces)
    for _ in range(steps):
        normals = smooth(normals, mean_of_neighbours, 1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return normals


def local_thickness(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Distance (N,) from each vertex along -normal to the body's other side (a ray cast into the closed
    skin; a ray that escapes, which a closed surface only allows for grazing starts, counts as 0)."""
    from soma_cli.synthetic.body import cast_rays, raycasting_scene

    start = 1e-5
    t_hit = cast_rays(raycasting_scene(vertices, faces), vertices - start * normals, -normals) + start
    return np.where(np.isfinite(t_hit), t_hit, 0.0)


def convex_curvature(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Largest convex normal curvature at each vertex (1/m, >= 0): for each edge (i, j) the circle tangent
    to the plane of normal n_i at p_i through p_j has curvature 2 n_i . (p_i - p_j) / |p_i - p_j|^2
    (positive where the surface bends away from n_i); the maximum over i's neighbours -> (N,)."""
    from soma_cli.geometry.mesh_ops import unique_edges

    edges = unique_edges(faces)
    curvature = np.zeros(len(vertices))
    for i, j in ((edges[:, 0], edges[:, 1]), (edges[:, 1], edges[:, 0])):
        chord = vertices[i] - vertices[j]
        kappa = 2.0 * np.einsum("ij,ij->i", normals[i], chord) / np.einsum("ij,ij->i", chord, chord)
        np.maximum.at(curvature, i, kappa)
    return curvature


def tetra_volumes(outer: np.ndarray, inner: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Signed volumes (F, 3) of the three tetrahedra of each prism (outer triangle a b c over inner a' b' c',
    counter-clockwise seen from outside): (a' b' c' a), (b' c' a b), (c' a b c); all positive for a prism
    that is not inverted or twisted."""
    a, b, c = (outer[faces[:, k]] for k in range(3))
    a2, b2, c2 = (inner[faces[:, k]] for k in range(3))

    def volume(p0, p1, p2, p3):
        return np.einsum("ij,ij->i", np.cross(p1 - p0, p2 - p0), p3 - p0) / 6.0

    return np.stack([volume(a2, b2, c2, a), volume(b2, c2, a, b), volume(c2, a, b, c)], axis=1)


def layer_crossings(inner: np.ndarray, faces: np.ndarray, outer: np.ndarray | None = None,
                    only_near: np.ndarray | None = None, edges: np.ndarray | None = None) -> np.ndarray:
    """Edges of the `inner` surface that cross a triangle of `inner` itself (not one of the edge's own
    triangles) or of `outer` (same faces): (N, 3), (F, 3), (N, 3) or None -> (K, 2) int64 vertex pairs.
    only_near: (N,) bool, test only the edges touching these vertices (default: all edges); edges: the
    surface's unique edges (E, 2) when the caller has them.

    Two triangle meshes in general position intersect exactly when an edge of one crosses a triangle of
    the other, so an empty result over all edges means `inner` neither intersects itself nor `outer`."""
    from soma_cli.geometry.mesh_ops import unique_edges
    from soma_cli.runtime.imports import import_open3d
    from soma_cli.synthetic.body import raycasting_scene

    o3d = import_open3d()
    faces = np.asarray(faces, dtype=np.int64)
    edges = unique_edges(faces) if edges is None else edges
    if only_near is not None:
        edges = edges[only_near[edges].any(axis=1)]
    if len(edges) == 0:
        return edges
    surfaces = [inner] if outer is None else [inner, outer]
    all_vertices = np.concatenate(surfaces)
    all_faces = np.concatenate([faces + k * len(inner) for k in range(len(surfaces))])
    origins = inner[edges[:, 0]]
    rays = np.concatenate([origins, inner[edges[:, 1]] - origins], axis=1).astype(np.float32)
    hits = raycasting_scene(all_vertices, all_faces).list_intersections(o3d.core.Tensor(rays))
    ray = hits["ray_ids"].numpy().astype(np.int64)
    t = hits["t_hit"].numpy()
    triangle = all_faces[hits["primitive_ids"].numpy().astype(np.int64)]
    own = (triangle[:, :, None] == edges[ray][:, None, :]).any(axis=(1, 2))
    crossing = (t > 1e-4) & (t < 1.0 - 1e-4) & ~own
    return edges[np.unique(ray[crossing])]


def _offset_problems(outer, normals, depth_outer, depth_inner, faces, edges, only_near=None):
    """Vertices (bool (N,)) of prisms between the layers at depths `depth_outer` and `depth_inner` (N,) along
    -normals with a thin or inverted tetrahedron (volume < MIN_TET_FRACTION x area x smallest corner
    depth / 3, the volume of a straight prism of that depth being area x depth), or of inner-layer edges
    that cross the inner or the outer layer (edges touching `only_near` vertices only, when given)."""
    top = outer - depth_outer[:, None] * normals
    bottom = outer - depth_inner[:, None] * normals
    tets = tetra_volumes(top, bottom, faces)
    edge1, edge2 = top[faces[:, 1]] - top[faces[:, 0]], top[faces[:, 2]] - top[faces[:, 0]]
    area = 0.5 * np.linalg.norm(np.cross(edge1, edge2), axis=1)
    depth = (depth_inner - depth_outer)[faces].min(axis=1)
    bad_faces = np.any(tets < MIN_TET_FRACTION * (area * depth / 3.0)[:, None], axis=1)
    bad = np.zeros(len(outer), bool)
    bad[faces[bad_faces].ravel()] = True
    bad[layer_crossings(bottom, faces, top, only_near, edges).ravel()] = True
    return bad


def make_layers(skin: np.ndarray, faces: np.ndarray, weights: np.ndarray, joint_names,
                fat_scale: float = 1.0, muscle_scale: float = 1.0) -> Layers:
    """Muscle and bone layers under `skin` (module docstring, steps 1-4).

    skin: (N, 3) bind-pose vertices (metres, +Z front); faces: (F, 3) a closed surface, counter-clockwise
    from outside; weights: (N, J) skin weights; joint_names: the J joint names (CMU). Returns `Layers`."""
    from soma_cli.synthetic.body import kernel_directions, neighbour_mean

    skin = np.asarray(skin, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    weights = np.asarray(weights, dtype=np.float64)
    mean_of_neighbours = neighbour_mean(faces, len(skin))
    normals = kernel_directions(skin, faces, smoothed_normals(skin, faces, mean_of_neighbours))[0]

    # 1-2. regional tables, blended by weights and by front/back
    front = np.clip(0.5 + 0.75 * normals[:, 2], 0.0, 1.0)

    def field(table, scale):
        per_vertex = weights @ region_table(table, joint_names)
        return smooth(scale * (front * per_vertex[:, 0] + (1.0 - front) * per_vertex[:, 1]),
                      mean_of_neighbours, SMOOTHING_STEPS)

    fat = field(FAT_MM, fat_scale)
    muscle = field(MUSCLE_MM, muscle_scale)

    # 3. cap the depth on thin parts and on tight convex curves; fat keeps up to half the cap
    cap = np.minimum(DEPTH_CAP * 0.5 * local_thickness(skin, faces, normals),
                     CURVATURE_CAP / np.maximum(convex_curvature(skin, faces, normals), 1e-9))
    cap = np.minimum(cap, smooth(cap, mean_of_neighbours, SMOOTHING_STEPS // 2))
    fat = np.minimum(fat, np.maximum(0.5 * cap, cap - muscle))
    muscle = np.minimum(muscle, cap - fat)

    # 4. repair until no prism is thin or inverted and no layer crosses; after a repair only the edges of
    # the thinned vertices are tested, until nothing fails, then everything again
    from soma_cli.geometry.mesh_ops import unique_edges

    edges = unique_edges(faces)
    zero = np.zeros(len(skin))
    changed = None
    for _ in range(REPAIR_ROUNDS):
        bad_fat = _offset_problems(skin, normals, zero, fat, faces, edges, changed)
        bad_muscle = _offset_problems(skin, normals, fat, fat + muscle, faces, edges, changed)
        bad = bad_fat | bad_muscle
        if not bad.any():
            if changed is None:
                break  # a check of every edge passed
            changed = None
            continue
        # thin both layers together around each problem, so the depth ratios within a face stay
        changed = bad | ((mean_of_neighbours @ bad.astype(np.float64)) > 0)
        fat[changed] *= REPAIR_FACTOR
        muscle[changed] *= REPAIR_FACTOR
    else:
        raise ComputeError(f"muscle/bone layers: still {int(bad_fat.sum())} fat and {int(bad_muscle.sum())} "
                           f"muscle vertices invalid (or unconfirmed) after {REPAIR_ROUNDS} repair rounds")
    muscle_layer = skin - fat[:, None] * normals
    bone_layer = muscle_layer - muscle[:, None] * normals
    return Layers(skin=skin, muscle=muscle_layer, bone=bone_layer, faces=faces.astype(np.int32), normals=normals,
                  fat=fat, muscle_thickness=muscle)
