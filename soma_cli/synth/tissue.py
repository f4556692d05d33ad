"""The synthetic subject's true soft tissue: a pose-driven canonical displacement field of the muscle layer,
the skin and the individual muscles (what no real capture can observe; the model is scored against it).

Everything is in canonical (bind) space, metres: the posed truth is LBS(layer + d). Symbols: T frames,
N layer vertices, J joints, Nm individual-muscle vertices (all muscles concatenated in list order).

Muscle layer (numbered as in `build_tissue` / `true_displacements`):
1. Each individual muscle m gets a unit displacement pattern P_m on the muscle-layer vertices it covers
   (`muscle_pattern`). With u in [0, 1] the distance to the patch boundary over its largest value (0 at
   the edge, 1 mid-belly), n the layers' offset normal, t the tangent of the patch's long (principal) axis
   pointing to the belly's centre and xi in [0, 1] the distance along that axis from the centre:
   P_m = f [ (s(u) - lambda_m r(u)) n + sat(TANGENTIAL_RATIO xi sin(pi u)) t ],
   s = u^2 (3 - 2 u) a bump (zero with zero slope at the edge, largest mid-belly), r = sin^2(pi u) a ring
   around it: the belly rises, the ring sinks and the muscle shortens along its axis. sat(x) = c tanh(x/c)
   with c = a quarter of the local muscle thickness per 10 mm of amplitude (thin muscles shear less);
   f = smoothstep(`prism_quality` / `QUALITY_FADE`) fades the field out where the rest prisms
   muscle -> bone are nearly flat (creases the layer repair thinned). lambda_m (<= `MAX_RING`) makes the
   first-order change of the muscle -> bone prism volume under the patch zero: the muscle keeps its volume.
2. Its amplitude in frame t: w = BULGE_MM[m] (mm -> m) x load(t) x g(theta(t) / FULL_ANGLE_DEG[joint]),
   g(x) = smoothstep(clip(x, 0, 1)), theta the rotation angle of the local rotation of the joint the
   muscle acts on (any axis: twist counts as bending; the abdominals: the sum over LowerBack, Spine,
   Spine1). At the bind pose theta = 0 and nothing moves; the load factor (light vs heavy round) scales
   every bulge and is not a function of pose. a_m = L tanh(w / L) with L the pattern's `safe_amplitude`
   (inf on a fine mesh: a_m = w), so no pose and no load inverts a prism.
   d_musc(t) = sum_m a_m(t) P_m (its inward normal part is saturated after step 4).
Skin:
3. The skin carries the fat with it, d_skin = d_musc, and the fat is squeezed in the crease of a bending
   joint: for each joint of `CREASE_JOINTS` with its child bone e (unit, bind pose) and local rotation R,
   the crease side is c = the part of R e - e across e; a skin vertex at along-bone distance x from the
   joint with offset normal n moves inward along -n by
   FAT_COMPRESSION x fat x min(1, sum over joints of g(theta / full angle) exp(-(x / width)^2) max(0, n.c)^2),
   at most FAT_COMPRESSION of the fat.
Flesh that is not LBS:
4. (with `transforms`) Real flesh neither shrinks around a bent or twisted joint as linear blend skinning
   does (the candy wrapper) nor follows a joint only where a rigger's weights say: it responds over a
   broader region. The true skin and muscle layers are posed by dual-quaternion skinning with flesh
   weights w' = the skinning weights diffused over the mesh (`flesh_diffusion_steps` steps of
   w <- (w + mean of the neighbours' w) / 2, rows renormalised); in canonical space that is the per-vertex
   correction (sum_j w_j R_j)^-1 (DQS_w'(v) - LBS_w(v)) (body.lbs.inverse_residual), its length saturated
   at `FLESH_LIMIT_M`, c_skin at the skin's vertices and c_musc at the muscle layer's. It is a function of
   pose only and spans every joint: the pose correctives that the template's LBS lacks.
Layers that never cross (`saturate_inward`):
   d_musc <- sat(d_musc + c_musc; `INWARD_LIMIT` x muscle thickness) and
   d_skin = d_musc + sat(-squeeze n + c_skin - c_musc; `FAT_INWARD_LIMIT` x fat), sat(d; c) saturating the
   inward normal part d.n < 0 smoothly at -c (c tanh): the muscle layer never reaches the bone layer along
   its normal, the skin never reaches the muscle layer, and the skin rides on the muscle layer beneath it.
   (Tangential shear is not bounded: at large bends some thin prisms of the posed truth shear past flat,
   measured on the demo's curls and squats: ~9% of the muscle -> bone prisms and 0.2% of the skin ->
   muscle prisms of a frame have a tetrahedron of their split <= 0, mostly on the hands, the head, the
   shoulders and the spine.)
Individual muscles:
5. Every muscle vertex is bound to its closest muscle-layer triangle (anatomy.binding.bind_muscle_vertices,
   as the paper's supplementary and the `bind` command do) and follows the layer's field there
   (transfer_muscle_displacement).

Calibration (defaults): at full flexion and load 1 the biceps belly rises ~15 mm, the quadriceps ~15 mm,
glutes, hamstrings and calves ~12 mm; the diffused dual-quaternion flesh adds the broad pose correctives.
On the demo subject LBS of the bind markers under the mocap BVH is then off by 10.4 mm on average and
25.2 mm at the 90th percentile (the paper's real captures: 13.1 / 26.0 mm); the mocap pose error alone
gives 3.0 / 5.6 mm, the bulges and the squeezed fat without step 4 3.1 / 5.7 mm (they move few markers,
and those only in the frames of a deep bend): the rest is step 4, soft tissue the model can learn.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from soma_cli.errors import InputError
from soma_cli.synth.body import mirror_joint_name

BULGE_MM: dict[str, float] = {
    "biceps": 15.0, "triceps": -5.0, "deltoid": 10.0, "pectoral": 8.0, "latissimus": 8.0, "abdominals": 8.0,
    "glutes": 12.0, "quadriceps": 15.0, "hamstrings": 12.0, "calves": 12.0,
}
"""Peak outward displacement of each muscle's belly at full flexion and load 1, mm (the triceps, stretched by
elbow flexion, flattens)."""

FULL_ANGLE_DEG: dict[str, float] = {
    "LeftForeArm": 140.0, "LeftLeg": 140.0, "LeftFoot": 45.0, "LeftArm": 120.0, "LeftUpLeg": 110.0,
    "Spine": 60.0,
}
"""Joint rotation (deg) at which a muscle acting on that joint is fully bulged (right side: the mirror)."""

SPINE_JOINTS = ("LowerBack", "Spine", "Spine1")
CREASE_JOINTS: dict[str, tuple[str, float]] = {
    "LeftForeArm": ("LeftHand", 0.04), "LeftLeg": ("LeftFoot", 0.06), "LeftUpLeg": ("LeftLeg", 0.07),
    "LeftArm": ("LeftForeArm", 0.06), "LeftFoot": ("LeftToeBase", 0.04),
}
"""Joints whose crease squeezes the fat: joint -> (the joint at the end of its child bone, crease width (m))."""


FLESH_LIMIT_M = 0.04
"""Step 4's correction saturates smoothly at this length (|c| -> L tanh(|c| / L)): where the diffused weights
mix distant bones (fingers, a deep squat's knee) flesh still moves at most ~4 cm off the skinned skin."""

FLESH_DIFFUSION_LENGTH_M = 0.257
"""How far the true flesh weights spread from the skinning weights (step 4): the diffusion runs
round((FLESH_DIFFUSION_LENGTH_M / mean edge length)^2) steps (`flesh_diffusion_steps`), so a random walk of
those steps covers about this distance on any mesh resolution (200 steps on the demo body's 6,000 vertices,
70 on the tiny preset's 2,500, 600 on the full body). Measured on the demo subject (its curls and squats,
LBS of the bind markers under the mocap BVH against the truth): 0 steps (plain dual quaternions)
3.2 / 6 mm mean / P90, 60 steps 6.7 / 15.8 mm, 150 steps 9.3 / 22.6 mm, 200 steps 10.4 / 25.2 mm (the
paper's real captures: 13.1 / 26.0 mm)."""

TANGENTIAL_RATIO = 0.4
FAT_COMPRESSION = 0.4
MAX_RING = 1.0
"""lambda_m is capped here: the ring never sinks deeper than ~0.5 of the peak (a patch that would need more
keeps its volume only in part)."""
LIMIT_SEARCH = 3.0
"""Amplitudes up to this many times a muscle's bulge are checked by `safe_amplitude`."""
LIMIT_BISECTIONS = 12
SAFETY = 0.8
QUALITY_FADE = 0.3
"""The field fades (smoothstep) on layer vertices whose `prism_quality` is below this."""
INWARD_LIMIT = 0.5
"""The muscle layer moves inward by at most this fraction of the local muscle thickness (a smooth tanh
saturation), so the layer never reaches the bone."""
FAT_INWARD_LIMIT = 0.6
"""The skin moves inward relative to the muscle layer by at most this fraction of the local fat (a smooth tanh
saturation, after the crease squeeze and the flesh correctives): the skin never reaches the muscle layer."""


@dataclass(frozen=True)
class TissueParameters:
    """The field's amplitudes (module docstring); the defaults are the documented calibration."""

    bulge_mm: dict[str, float] = field(default_factory=lambda: dict(BULGE_MM))
    full_angle_deg: dict[str, float] = field(default_factory=lambda: dict(FULL_ANGLE_DEG))
    tangential_ratio: float = TANGENTIAL_RATIO
    fat_compression: float = FAT_COMPRESSION


@dataclass(frozen=True, eq=False)
class Tissue:
    """What `true_displacements` needs, computed once per subject. patterns: per muscle (region (K,),
    unit pattern (K, 3)); drivers: per muscle the joint indices whose angles add up to theta and the full
    angle (rad); bulge: (n_muscles,) peak amplitude (m); limits: (n_muscles,) the `safe_amplitude` of each
    pattern (m); creases: per crease joint (joint index, bone direction e (3,), full angle (rad), vertices
    (C,), along-bone distance (C,), width (m), normals (C, 3)); fat,
    muscle_thickness, normals: (N,), (N,), (N, 3) of the layers; binding: (face (Nm,), bary (Nm, 3)) of the
    muscle vertices on the muscle layer; muscle_offsets: (n_muscles + 1,) row ranges of each muscle in the
    concatenated muscle vertices; skin_rest, muscle_rest (N, 3), weights and flesh_weights (N, J): the bind
    layers, their skinning weights and the diffused flesh weights of step 4."""

    n_vertices: int
    n_joints: int
    faces: np.ndarray
    names: tuple[str, ...]
    patterns: tuple
    drivers: tuple
    bulge: np.ndarray
    limits: np.ndarray
    creases: tuple
    fat_compression: float
    fat: np.ndarray
    muscle_thickness: np.ndarray
    normals: np.ndarray
    binding: tuple
    muscle_offsets: np.ndarray
    skin_rest: np.ndarray | None = None
    muscle_rest: np.ndarray | None = None
    weights: np.ndarray | None = None
    flesh_weights: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class TissueTruth:
    """Canonical displacements: d_musc, d_skin (T, N, 3) of the muscle layer and the skin, d_muscles
    (T, Nm, 3) of the individual muscles (concatenated; muscle k is rows muscle_offsets[k]:[k+1]),
    activation (T, n_muscles) the bulge amplitudes a_m(t) in metres."""

    d_musc: np.ndarray
    d_skin: np.ndarray
    d_muscles: np.ndarray
    activation: np.ndarray
    muscle_offsets: np.ndarray


def smoothstep(x):
    """3 x^2 - 2 x^3 on clip(x, 0, 1): 0 -> 0 and 1 -> 1 with zero slope at both ends."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def rotation_angle(rotations: np.ndarray) -> np.ndarray:
    """Angle (rad) of rotation matrices (..., 3, 3) -> (...), from the trace, clipped to [0, pi]."""
    cosine = (np.trace(rotations, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cosine, -1.0, 1.0))




def _base_name(muscle_name: str) -> str:
    return muscle_name[:-2] if muscle_name.endswith(("_l", "_r")) else muscle_name


def muscle_pattern(muscle, layers, quality: np.ndarray, tangential_ratio: float = TANGENTIAL_RATIO) -> np.ndarray:
    """Unit displacement pattern (K, 3) on `muscle.region` (module docstring, step 1); quality: (N,) the
    layers' `prism_quality`."""
    from scipy.spatial import cKDTree

    from soma_cli.geometry.mesh_ops import layer_prism_volumes
    from soma_cli.synth.muscles import boundary_edges

    faces = np.asarray(layers.faces, dtype=np.int64)
    patch_faces = faces[muscle.region_faces]
    region = muscle.region
    points = layers.muscle[region]
    normals = layers.normals[region]
    edge = np.unique(boundary_edges(patch_faces, len(layers.muscle)))
    distance = cKDTree(layers.muscle[edge]).query(points)[0]
    u = distance / distance.max()
    bump, ring = smoothstep(u), np.sin(np.pi * u) ** 2
    # the long axis of the patch, and the tangent towards the centre along it
    centre = points[np.argmax(u)]
    axis = np.linalg.svd(points - points.mean(axis=0), full_matrices=False)[2][0]
    xi = (points - centre) @ axis
    xi = xi / np.abs(xi).max()
    tangent = -np.sign(xi)[:, None] * (axis - (normals @ axis)[:, None] * normals)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    # thin muscles shear less: the shortening saturates at a quarter of the local muscle thickness per unit
    # amplitude of 10 mm
    reach = 0.25 * layers.muscle_thickness[region] / 0.01
    length = tangential_ratio * np.abs(xi) * np.sin(np.pi * u)
    shortening = (reach * np.tanh(length / np.maximum(reach, 1e-12)))[:, None] * tangent

    def volume_slope(pattern_k3):
        full = np.zeros_like(layers.muscle)
        full[region] = pattern_k3
        step = 1e-6
        plus = layer_prism_volumes(layers.muscle + step * full, layers.bone, patch_faces).sum()
        minus = layer_prism_volumes(layers.muscle - step * full, layers.bone, patch_faces).sum()
        return (plus - minus) / (2 * step)

    # where the layers' rest prisms are nearly flat (a repaired crease) the field fades out
    fade = smoothstep(quality[region] / QUALITY_FADE)
    grow = volume_slope(fade[:, None] * (bump[:, None] * normals + shortening))
    sink = volume_slope((fade * ring)[:, None] * normals)
    # a patch whose ring changes no volume (fully faded out) gets no ring
    lam = float(np.clip(grow / sink, 0.0, MAX_RING)) if sink > 0 else 0.0
    return fade[:, None] * ((bump - lam * ring)[:, None] * normals + shortening)


def prism_quality(layers) -> np.ndarray:
    """Per layer vertex (N,): the smallest, over its faces, tetrahedron of the muscle -> bone prism divided
    by (area x smallest corner depth / 3) (1 for a straight prism, 0 for a flat one)."""
    from soma_cli.synth.layers import tetra_volumes

    faces = np.asarray(layers.faces, dtype=np.int64)
    tets = tetra_volumes(layers.muscle, layers.bone, faces).min(axis=1)
    m = layers.muscle
    area = 0.5 * np.linalg.norm(np.cross(m[faces[:, 1]] - m[faces[:, 0]], m[faces[:, 2]] - m[faces[:, 0]]), axis=1)
    depth = layers.muscle_thickness[faces].min(axis=1)
    quality = tets / np.maximum(area * depth / 3.0, 1e-300)
    out = np.full(len(m), np.inf)
    np.minimum.at(out, faces.ravel(), np.repeat(quality, 3))
    return out


def saturate_inward(d: np.ndarray, normals: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """(T, N, 3) displacements with their inward normal part d.n < 0 saturated smoothly at limit (N,) metres:
    d.n -> -c tanh(-d.n / c), c = limit (module docstring, steps 2-4); the tangential and outward parts are
    kept."""
    inward = np.einsum("tnk,nk->tn", d, normals)
    limit = np.maximum(limit, 1e-12)
    saturated = np.where(inward < 0, -limit * np.tanh(-inward / limit), inward)
    return d + (saturated - inward)[..., None] * normals[None]


def safe_amplitude(pattern, layers, fat_compression: float, search: float) -> float:
    """SAFETY x the largest amplitude a (m, searched in [0, `search`] by bisection) at which a P (one muscle's
    `pattern` = (region, (K, 3))) inverts no prism around the patch, skin -> muscle (with the skin squeezed
    by `fat_compression` of the fat everywhere, the worst crease) nor muscle -> bone; inf when even
    `search` is safe. Patches of different muscles share no face, so the limits hold together."""
    from soma_cli.synth.layers import tetra_volumes

    region, unit = pattern
    faces = np.asarray(layers.faces, dtype=np.int64)
    around = faces[np.isin(faces, region).any(axis=1)]
    squeezed = layers.skin - (fat_compression * layers.fat)[:, None] * layers.normals

    def valid(amplitude):
        move = np.zeros_like(layers.muscle)
        move[region] = amplitude * unit
        move = saturate_inward(move[None], layers.normals, INWARD_LIMIT * layers.muscle_thickness)[0]
        muscle = layers.muscle + move
        return (tetra_volumes(squeezed + move, muscle, around).min() > 0
                and tetra_volumes(muscle, layers.bone, around).min() > 0)

    sign = 1.0 if search >= 0 else -1.0
    search = abs(search)
    if valid(sign * search):
        return np.inf
    low, high = 0.0, search
    for _ in range(LIMIT_BISECTIONS):
        middle = 0.5 * (low + high)
        low, high = (middle, high) if valid(sign * middle) else (low, middle)
    return SAFETY * low


def build_tissue(body, layers, muscles, parameters: TissueParameters | None = None) -> Tissue:
    """Precompute the field of `true_displacements` for one subject: body (synth.body.Body), layers
    (synth.layers.Layers), muscles (list of synth.muscles.Muscle)."""
    from soma_cli.anatomy.binding import bind_muscle_vertices

    parameters = TissueParameters() if parameters is None else parameters
    names = tuple(m.name for m in muscles)
    patterns, drivers, bulge, limits = [], [], [], []
    quality = prism_quality(layers)
    for muscle in muscles:
        base = _base_name(muscle.name)
        if base not in parameters.bulge_mm:
            raise InputError(f"tissue parameters: no bulge for muscle {base!r}; give bulge_mm[{base!r}]")
        patterns.append((muscle.region, muscle_pattern(muscle, layers, quality, parameters.tangential_ratio)))
        left = mirror_joint_name(muscle.acts_on) if muscle.acts_on.startswith("Right") else muscle.acts_on
        joints = SPINE_JOINTS if muscle.acts_on == "Spine" else (muscle.acts_on,)
        drivers.append((np.array([body.joint_index(j) for j in joints]),
                        np.radians(parameters.full_angle_deg[left])))
        bulge.append(parameters.bulge_mm[base] * 1e-3)
        limits.append(safe_amplitude(patterns[-1], layers, parameters.fat_compression,
                                     LIMIT_SEARCH * bulge[-1]))
    # a left/right pair shares the smaller limit, so a symmetric body gets a symmetric field
    limits = np.array(limits)
    bases = [_base_name(name) for name in names]
    for base in set(bases):
        pair = [k for k, b in enumerate(bases) if b == base]
        limits[pair] = limits[pair].min()
    creases = []
    positions = body.joint_positions
    for left, (child, width) in CREASE_JOINTS.items():
        for name, child_name in ((left, child), (mirror_joint_name(left), mirror_joint_name(child))):
            j = body.joint_index(name)
            e = positions[body.joint_index(child_name)] - positions[j]
            e /= np.linalg.norm(e)
            offset = layers.skin - positions[j]
            along = offset @ e
            near = np.flatnonzero((np.abs(along) < 3.0 * width) & (np.linalg.norm(offset, axis=1) < 4.0 * width))
            creases.append((j, e, np.radians(parameters.full_angle_deg[left]), near, along[near], width,
                            layers.normals[near]))
    all_vertices = np.concatenate([m.vertices for m in muscles]) if muscles else np.zeros((0, 3))
    face, bary, _ = bind_muscle_vertices(layers.muscle, layers.faces, all_vertices)
    offsets = np.concatenate([[0], np.cumsum([len(m.vertices) for m in muscles])]).astype(np.int64)
    return Tissue(n_vertices=len(layers.skin), n_joints=body.n_joints, faces=np.asarray(layers.faces),
                  names=names, patterns=tuple(patterns), drivers=tuple(drivers), bulge=np.array(bulge),
                  limits=limits,
                  creases=tuple(creases), fat_compression=parameters.fat_compression, fat=layers.fat,
                  muscle_thickness=layers.muscle_thickness, normals=layers.normals, binding=(face, bary),
                  muscle_offsets=offsets, skin_rest=np.asarray(layers.skin), muscle_rest=np.asarray(layers.muscle),
                  weights=np.asarray(body.weights),
                  flesh_weights=diffused_weights(body.weights, layers.faces,
                                                  flesh_diffusion_steps(layers.skin, layers.faces)))


def flesh_diffusion_steps(vertices, faces) -> int:
    """Diffusion steps of the flesh weights on a mesh (vertices (N, 3), faces (F, 3)):
    round((`FLESH_DIFFUSION_LENGTH_M` / mean edge length)^2)."""
    from soma_cli.geometry.mesh_ops import unique_edges

    vertices = np.asarray(vertices, dtype=np.float64)
    edges = unique_edges(np.asarray(faces, dtype=np.int64))
    mean_edge = float(np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1).mean())
    return int(round((FLESH_DIFFUSION_LENGTH_M / mean_edge) ** 2))


def diffused_weights(weights, faces, steps: int) -> np.ndarray:
    """Skinning weights (N, J) spread over the mesh (faces (F, 3)): `steps` times w <- (w + A w / deg) / 2,
    A the vertex adjacency; rows renormalised to sum 1 -> (N, J)."""
    import scipy.sparse as sparse

    weights = np.asarray(weights, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    n = weights.shape[0]
    rows = np.concatenate([faces.ravel(), np.roll(faces, 1, axis=1).ravel()])
    cols = np.concatenate([np.roll(faces, 1, axis=1).ravel(), faces.ravel()])
    adjacency = sparse.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n)).tocsr()
    adjacency.data[:] = 1.0  # an edge shared by two faces counts once
    degree = np.maximum(np.asarray(adjacency.sum(axis=1)).ravel(), 1.0)
    walk = sparse.diags(1.0 / degree) @ adjacency
    out = weights.copy()
    for _ in range(steps):
        out = 0.5 * out + 0.5 * (walk @ out)
    return out / out.sum(axis=1, keepdims=True)


def true_displacements(tissue: Tissue, local_rotations, load=1.0, transforms=None) -> TissueTruth:
    """The true canonical displacements for T frames (module docstring, steps 2-5).

    local_rotations: (T, J, 3, 3) local joint rotations relative to the bind pose (identity = bind pose,
    e.g. from forward kinematics of a BVH whose rest is the body's bind pose); load: scalar or (T,) >= 0,
    the shot's load factor (1 = the calibration); transforms: (T, J, 4, 4) joint transforms relative to the
    bind pose (the same pose), which add step 4 (none: the flesh follows LBS exactly). Returns TissueTruth. Memory is ~2 x T x N x 3 floats:
    call it on time chunks for long shots."""
    from soma_cli.anatomy.binding import transfer_muscle_displacement

    rotations = np.asarray(local_rotations, dtype=np.float64)
    if rotations.ndim != 4 or rotations.shape[1:] != (tissue.n_joints, 3, 3):
        raise InputError(f"local rotations must be (T, {tissue.n_joints}, 3, 3), got {rotations.shape}")
    n_frames = rotations.shape[0]
    load = np.broadcast_to(np.asarray(load, dtype=np.float64), (n_frames,)) if np.ndim(load) == 0 else \
        np.asarray(load, dtype=np.float64)
    if load.shape != (n_frames,) or not np.all(np.isfinite(load)) or np.any(load < 0):
        raise InputError(f"load must be a number >= 0 or {n_frames} of them, got shape {np.shape(load)}")
    angles = rotation_angle(rotations)  # (T, J)

    activation = np.zeros((n_frames, len(tissue.names)))
    d_musc = np.zeros((n_frames, tissue.n_vertices, 3))
    for k, ((region, pattern), (joints, full)) in enumerate(zip(tissue.patterns, tissue.drivers)):
        wanted = tissue.bulge[k] * load * smoothstep(angles[:, joints].sum(axis=1) / full)
        limit = tissue.limits[k]
        activation[:, k] = limit * np.tanh(wanted / limit) if np.isfinite(limit) else wanted
        d_musc[:, region] += activation[:, k, None, None] * pattern

    squeeze = np.zeros((n_frames, tissue.n_vertices))
    for j, e, full, near, along, width, normals in tissue.creases:
        bend = rotations[:, j] @ e - e  # (T, 3)
        across = bend - (bend @ e)[:, None] * e
        length = np.linalg.norm(across, axis=1, keepdims=True)
        side = np.divide(across, length, out=np.zeros_like(across), where=length > 1e-9)
        facing = np.clip(normals @ side.T, 0.0, None).T ** 2  # (T, C)
        squeeze[:, near] += np.exp(-(along / width) ** 2)[None] * facing * smoothstep(angles[:, j] / full)[:, None]
    # overlapping creases never squeeze more than FAT_COMPRESSION of the fat
    squeeze = np.minimum(squeeze, 1.0) * (tissue.fat_compression * tissue.fat)[None]
    fat_move = -squeeze[..., None] * tissue.normals[None]  # the skin's motion relative to the muscle layer
    if transforms is not None:
        from soma_cli.body.lbs import dual_quaternion_skinning, inverse_residual

        corrections = []
        for rest in (tissue.skin_rest, tissue.muscle_rest):
            flesh = dual_quaternion_skinning(rest, tissue.flesh_weights, transforms)
            correction = inverse_residual(flesh, rest, tissue.weights, transforms)
            # a blend too degenerate to invert (never on a body pose) keeps the LBS flesh
            correction = np.nan_to_num(correction)
            size = np.linalg.norm(correction, axis=-1, keepdims=True)
            corrections.append(correction * FLESH_LIMIT_M * np.tanh(size / FLESH_LIMIT_M) / np.maximum(size, 1e-12))
        d_musc = d_musc + corrections[1]
        fat_move = fat_move + (corrections[0] - corrections[1])

    d_musc = saturate_inward(d_musc, tissue.normals, INWARD_LIMIT * tissue.muscle_thickness)
    d_skin = d_musc + saturate_inward(fat_move, tissue.normals, FAT_INWARD_LIMIT * tissue.fat)

    face, bary = tissue.binding
    d_muscles = transfer_muscle_displacement(face, bary, d_musc, tissue.faces)
    return TissueTruth(d_musc=d_musc, d_skin=d_skin, d_muscles=d_muscles, activation=activation,
                       muscle_offsets=tissue.muscle_offsets)
