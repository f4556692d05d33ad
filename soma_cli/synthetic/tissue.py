"""The synthetic subject's true soft tissue: canonical displacements of the skin, the muscle layer and the
individual muscles (what no real capture can observe; the model is scored against it), made of four named,
independent parts, each computed on its own and stored on its own in the truth store.

Everything is in canonical (bind) space, metres: the posed truth is LBS(layer + d). Symbols: T frames,
N layer vertices, J joints, Nm individual-muscle vertices (all muscles concatenated in list order), n the
layers' offset normals, g(x) = smoothstep(clip(x, 0, 1)).

The parts (`PARTS`; truth store arrays part_NAME, (T, N, 3), the skin's share of each; they sum to d_skin):
  bellies      the muscle bellies, load- and angle-dependent, each muscle keeping its volume (steps 1-2);
  sliding      the skin and its fat moving over the muscle layer (step 3, synthetic.sliding);
  correctives  the flesh's pose correctives, what the template's LBS lacks at the joints (step 4);
  jiggle       velocity-dependent secondary motion of the soft regions (step 5, synthetic.jiggle).
  d_skin  = bellies + sliding + correctives + jiggle,
  d_musc  = bellies + correctives_musc + jiggle  (the muscle layer: no sliding; its own correctives),
  so d_skin - d_musc = sliding + (correctives - correctives_musc), and correctives_musc = d_musc - bellies -
  jiggle.

1. Bellies, shape. Each individual muscle m (a closed slab: its top is a patch of the muscle layer, its bottom
   sits on the bone side, synthetic.muscles) deforms by its own belly model. On its top, with u in [0, 1] the
   distance to the patch boundary over its largest value (0 at the edge, 1 mid-belly), t the tangent of the
   patch's long (principal) axis pointing to the belly's centre and xi in [0, 1] the distance along that
   axis from the centre: grow G = f [s(u) n + sat(TANGENTIAL_RATIO xi sin(pi u)) t], ring R = f r(u) n,
   s = u^2 (3 - 2 u) a bump (zero with zero slope at the edge), r = sin^2(pi u) a ring around it; the muscle
   thickens mid-belly, sinks around it and shortens along its axis. sat(x) = c tanh(x/c), c = a quarter of
   the local muscle thickness per 10 mm of amplitude (thin muscles shear less); f = smoothstep(
   `prism_quality` / `QUALITY_FADE`) fades the field where the rest prisms muscle -> bone are nearly flat.
   The bottom (on the bone) does not move. In frame t the muscle moves by a_m(t) (G - mu_m R), mu_m making
   the first-order change of the closed muscle mesh's volume zero (capped at `MAX_RING`: a patch that would
   need more, or one too coarse to carry a ring, a few vertices across, keeps its volume in part on the
   layer); the muscle itself is then made exactly incompressible (step 4's last sentence).
   The muscle layer's bellies part is the muscles' tops (the layer is their envelope) and the skin rides on
   it: part_bellies is the same at the skin. The individual-muscle truth d_muscles is each muscle's own
   belly deformation (its bottom stays on the bone side: not the barycentric transfer of the layer's field
   that `soma infer --muscles` uses) plus the flesh's motion of steps 4-5.
2. Bellies, amplitude: w = BULGE_MM[m] (mm -> m) x load(t) x g(theta(t) / FULL_ANGLE_DEG[joint]), theta the
   rotation angle of the local rotation of the joint the muscle acts on (the abdominals: the sum over
   LowerBack, Spine, Spine1), load the shot's load factor (light vs heavy round: the heavier round bulges
   more; not a function of pose); a_m = L tanh(w / L) with L the pattern's `safe_amplitude` (no pose and no
   load inverts a prism). At the bind pose theta = 0 and nothing moves.
3. Sliding (synthetic.sliding): near each bending joint the fat is squeezed on the flexion side, thinned by the
   stretched skin on the convex side, and the skin slides there over the muscle towards the joint by the
   fat's shear; its inward part saturates (c tanh) at synthetic.sliding.INWARD_LIMIT of the fat.
4. Correctives. Real flesh neither shrinks around a bent or twisted joint as LBS does (the candy wrapper)
   nor follows a joint only where a rigger's weights say. The flesh is posed by dual-quaternion skinning
   with flesh weights w' = the skinning weights diffused over the mesh (`flesh_diffusion_steps` steps of
   w <- (w + mean of the neighbours' w) / 2, rows renormalised); in canonical space that is the per-vertex
   correction c(v) = (sum_j w_j R_j)^-1 (DQS_w'(v) - LBS_w(v)) (body.lbs.inverse_residual), its length
   saturated at `FLESH_LIMIT_M`, evaluated at each layer's own rest vertices. The muscle layer's correctives_musc = sat(c_musc; `CORRECTIVE_INWARD_LIMIT`
   x muscle thickness), the skin's correctives = correctives_musc + sat(c_skin - c_musc;
   `CORRECTIVE_FAT_LIMIT` x fat), sat(d; c) saturating the inward normal part d.n < 0 smoothly at -c.
   A function of pose only. An individual muscle moves with the flesh as a whole: each of its vertices, top
   and bottom, takes correctives_musc of its layer vertex (and the jiggle of step 5); where that stretches
   or squeezes the muscle it is incompressible: its top moves along the segment from the bottom vertex
   under it by the one factor per frame that restores its volume (synthetic.muscles.keep_volume), so a stretched
   muscle thins. Its top then parts from the muscle layer by that much: the individual muscles are not the
   layer's field carried down.
5. Jiggle (synthetic.jiggle): each vertex's soft tissue follows its bones through a damped spring driven by the
   bones' acceleration, integrated causally over the shot's frames at 25 Hz (the state carried across time
   chunks), then canonical; the same at the skin and the muscle layer (the compartment wobbles as a whole),
   and at each vertex of a muscle that of its layer vertex; its inward part saturates at `JIGGLE_INWARD_LIMIT` x muscle thickness.
Layers never cross: the inward budgets add up to less than each layer's thickness (bellies within
`safe_amplitude`, correctives and jiggle below their limits on the muscle layer; sliding and the correctives'
skin share below their limits of the fat). (Tangential shear is not bounded: at large bends some thin prisms
of the posed truth shear past flat, mostly on the hands, the head, the shoulders and the spine.)

References and calibration. Bellies: the anthropometric arm girth flexed-and-tensed exceeds the relaxed girth
by 2-4 cm in adults (ISAK protocol, Marfell-Jones et al. 2006, International Standards for Anthropometric
Assessment), i.e. a mean radius gain of 3-6 mm, carried by the flexors on one side of the arm as a bump whose
peak is ~3x its mean: BULGE_MM 15 for the biceps at load 1 (12 mm light, 18 mm heavy); the thigh, glutes and
calf likewise. Sliding: synthetic.sliding (skin strain over the knee, Wessendorf & Newman 2012; skin-marker motion
relative to the bone, the soft-tissue-artefact literature). Jiggle: synthetic.jiggle (soft-tissue vibration
frequencies and damping, Wakeling & Nigg 2001). Correctives: `FLESH_DIFFUSION_LENGTH_M` is the one parameter
set from the paper's LBS-vs-observed error at the markers (13.1 mm mean, 26.0 mm P90 on its real captures):
it is fixed so that LBS of the bind markers under the mocap BVH misses the truth by about that much
(benchmarks/results/synth_truth.md has the measurements), never against a model's score. The parameters are
pinned by tests/test_synth_truth.py; a change to them is its own commit with its own measurement.

Sizes (RMS over all frames, mm, at the markers / over the body; tiny preset, its light and heavy curls):
bellies 0.52 / 0.52 (0.41 light, 0.61 heavy), sliding 0.32 / 0.30, correctives 13.3 / 14.6, jiggle 0.03 / 0.04
(slow curls; a 0.2 s elbow snap moves the upper arm's tissue by ~4 mm). The correctives dominate: in the muscles'
regions the bellies are ~0.1 of the non-LBS displacement, as the soft-tissue-artefact literature finds the
skin over the thigh moving 10-30 mm relative to the femur in flexion, mostly not by bulging. A shorter spread
of the flesh weights would raise that share (0.38 with none) and lower LBS's error at the markers far below the
paper's (4 mm mean with none): benchmarks/results/synth_truth.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from soma_cli.errors import InputError
from soma_cli.synthetic.body import mirror_joint_name

PARTS = ("bellies", "sliding", "correctives", "jiggle")
"""The truth's named parts (module docstring), in the order they are stored (truth arrays part_NAME)."""

PART_DESCRIPTIONS = {
    "bellies": "muscle bellies (load- and angle-dependent, each muscle's volume kept)",
    "sliding": "fat and skin sliding over the muscle layer (squeeze, thinning, tangential slide)",
    "correctives": "pose correctives of the flesh (diffused dual-quaternion flesh)",
    "jiggle": "secondary motion (damped soft-tissue response to the bones' acceleration)",
}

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

FLESH_LIMIT_M = 0.04
"""Step 4's correction saturates smoothly at this length (|c| -> L tanh(|c| / L)): where the diffused weights
mix distant bones (fingers, a deep squat's knee) flesh still moves at most ~4 cm off the skinned skin."""

FLESH_DIFFUSION_LENGTH_M = 0.257
"""How far the true flesh weights spread from the skinning weights (step 4): the diffusion runs
round((FLESH_DIFFUSION_LENGTH_M / mean edge length)^2) steps (`flesh_diffusion_steps`), so a random walk of
those steps covers about this distance on any mesh resolution. Set from the paper's LBS-vs-observed error at
the markers (module docstring, "References and calibration")."""

TANGENTIAL_RATIO = 0.4
MAX_RING = 1.5
"""mu_m is capped here: the ring never sinks deeper than ~0.75 of the peak (a patch that would need more
keeps its volume on the layer only in part)."""
LIMIT_SEARCH = 3.0
"""Amplitudes up to this many times a muscle's bulge are checked by `safe_amplitude`."""
LIMIT_BISECTIONS = 12
SAFETY = 0.8
QUALITY_FADE = 0.3
"""The field fades (smoothstep) on layer vertices whose `prism_quality` is below this."""
CORRECTIVE_INWARD_LIMIT = 0.35
"""The muscle layer's correctives move it inward by at most this fraction of the local muscle thickness."""
CORRECTIVE_FAT_LIMIT = 0.15
"""The skin's correctives move it inward relative to the muscle layer by at most this fraction of the fat."""
JIGGLE_INWARD_LIMIT = 0.1
"""The jiggle moves the layers inward by at most this fraction of the local muscle thickness."""


@dataclass(frozen=True)
class TissueParameters:
    """The bellies' amplitudes (module docstring); the defaults are the documented calibration."""

    bulge_mm: dict[str, float] = field(default_factory=lambda: dict(BULGE_MM))
    full_angle_deg: dict[str, float] = field(default_factory=lambda: dict(FULL_ANGLE_DEG))
    tangential_ratio: float = TANGENTIAL_RATIO


@dataclass(frozen=True, eq=False)
class Tissue:
    """What `true_displacements` needs, computed once per subject. bellies: per muscle (region (K,), grow
    (K, 3), ring (K, 3) on the muscle layer; grow (M, 3), ring (M, 3) on its own vertices; the first-order
    ring depth mu0); muscle_meshes: per muscle (rest vertices (M, 3), faces (G, 3)); drivers: per muscle the
    joint indices whose angles add up to theta and the full angle (rad); bulge: (n_muscles,) peak amplitude
    (m); limits: (n_muscles,) the `safe_amplitude` of each (m); creases: synthetic.sliding.crease_geometry;
    fat, muscle_thickness, normals: (N,), (N,), (N, 3) of the layers; muscle_offsets: (n_muscles + 1,) row
    ranges of each muscle in the concatenated muscle vertices; muscle_layer_vertex, muscle_depth (Nm,): the
    layer vertex above each muscle vertex and its depth (1 = muscle layer); thickness_pairs: per muscle
    synthetic.muscles.thickness_pairs; skin_rest, muscle_rest (N, 3),
    muscles_rest (Nm, 3), weights and flesh_weights (N, J): the bind geometry, its skinning weights and the
    diffused flesh weights of step 4; jiggle: synthetic.jiggle.JiggleParameters of the skin's vertices."""

    n_vertices: int
    n_joints: int
    faces: np.ndarray
    names: tuple[str, ...]
    bellies: tuple
    muscle_meshes: tuple
    drivers: tuple
    bulge: np.ndarray
    limits: np.ndarray
    creases: tuple
    fat: np.ndarray
    muscle_thickness: np.ndarray
    normals: np.ndarray
    muscle_offsets: np.ndarray
    muscle_layer_vertex: np.ndarray
    muscle_depth: np.ndarray
    thickness_pairs: tuple
    skin_rest: np.ndarray
    muscle_rest: np.ndarray
    muscles_rest: np.ndarray
    weights: np.ndarray
    flesh_weights: np.ndarray
    jiggle: object


@dataclass(frozen=True, eq=False)
class TissueTruth:
    """Canonical displacements: d_musc, d_skin (T, N, 3) of the muscle layer and the skin, d_muscles
    (T, Nm, 3) of the individual muscles (concatenated; muscle k is rows muscle_offsets[k]:[k+1]),
    parts: name -> (T, N, 3) the skin's share of each part of `PARTS` (they sum to d_skin), activation
    (T, n_muscles) the belly amplitudes a_m(t) in metres, jiggle_state: the synthetic.jiggle.JiggleState after the last frame (None without the jiggle)."""

    d_musc: np.ndarray
    d_skin: np.ndarray
    d_muscles: np.ndarray
    activation: np.ndarray
    muscle_offsets: np.ndarray
    parts: dict = field(default_factory=dict)
    jiggle_state: object = None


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




def belly_fields(muscle, layers, quality: np.ndarray, tangential_ratio: float = TANGENTIAL_RATIO):
    """Step 1's grow and ring fields of one muscle: (grow (K, 3), ring (K, 3)) on `muscle.region` of the
    muscle layer, (grow (M, 3), ring (M, 3)) on the muscle's own vertices, and the first-order ring depth
    mu0 that keeps the closed muscle's volume; quality: (N,) the layers' `prism_quality`."""
    from scipy.spatial import cKDTree

    from soma_cli.synthetic.muscles import belly_on_muscle, boundary_edges, closed_volume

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
    # where the layers' rest prisms are nearly flat (a repaired crease) the field fades out
    fade = smoothstep(quality[region] / QUALITY_FADE)
    grow = fade[:, None] * (bump[:, None] * normals + shortening)
    sink = (fade * ring)[:, None] * normals
    grow_m, sink_m = belly_on_muscle(muscle, grow), belly_on_muscle(muscle, sink)
    step = 1e-6

    def slope(field_m3):
        return (closed_volume(muscle.vertices + step * field_m3, muscle.faces)
                - closed_volume(muscle.vertices - step * field_m3, muscle.faces)) / (2 * step)

    grows, sinks = slope(grow_m), slope(sink_m)
    # a patch whose ring changes no volume (fully faded out) gets no ring
    mu0 = float(np.clip(grows / sinks, 0.0, MAX_RING)) if sinks > 0 else 0.0
    return grow, sink, grow_m, sink_m, mu0


def prism_quality(layers) -> np.ndarray:
    """Per layer vertex (N,): the smallest, over its faces, tetrahedron of the muscle -> bone prism divided
    by (area x smallest corner depth / 3) (1 for a straight prism, 0 for a flat one)."""
    from soma_cli.synthetic.layers import tetra_volumes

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


def safe_amplitude(pattern, layers, search: float) -> float:
    """SAFETY x the largest amplitude a (m, searched in [0, `search`] by bisection) at which a P (one muscle's
    belly pattern = (region, (K, 3))) inverts no prism around the patch, skin -> muscle (with the skin
    squeezed by synthetic.sliding's inward limit of the fat everywhere, the worst crease) nor muscle -> bone; inf
    when even `search` is safe. Patches of different muscles share no face, so the limits hold together."""
    from soma_cli.synthetic import sliding
    from soma_cli.synthetic.layers import tetra_volumes

    region, unit = pattern
    faces = np.asarray(layers.faces, dtype=np.int64)
    around = faces[np.isin(faces, region).any(axis=1)]
    squeezed = layers.skin - (sliding.INWARD_LIMIT * layers.fat)[:, None] * layers.normals

    def valid(amplitude):
        move = np.zeros_like(layers.muscle)
        move[region] = amplitude * unit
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
    """Precompute the fields of `true_displacements` for one subject: body (synthetic.body.Body), layers
    (synthetic.layers.Layers), muscles (list of synthetic.muscles.Muscle)."""
    from soma_cli.synthetic import jiggle, sliding
    from soma_cli.synthetic.muscles import thickness_pairs

    parameters = TissueParameters() if parameters is None else parameters
    names = tuple(m.name for m in muscles)
    bellies, drivers, bulge, limits = [], [], [], []
    quality = prism_quality(layers)
    for muscle in muscles:
        base = _base_name(muscle.name)
        if base not in parameters.bulge_mm:
            raise InputError(f"tissue parameters: no bulge for muscle {base!r}; give bulge_mm[{base!r}]")
        grow, sink, grow_m, sink_m, mu0 = belly_fields(muscle, layers, quality, parameters.tangential_ratio)
        bellies.append((muscle.region, grow, sink, grow_m, sink_m, mu0))
        left = mirror_joint_name(muscle.acts_on) if muscle.acts_on.startswith("Right") else muscle.acts_on
        joints = SPINE_JOINTS if muscle.acts_on == "Spine" else (muscle.acts_on,)
        drivers.append((np.array([body.joint_index(j) for j in joints]),
                        np.radians(parameters.full_angle_deg[left])))
        bulge.append(parameters.bulge_mm[base] * 1e-3)
        limits.append(safe_amplitude((muscle.region, grow - mu0 * sink), layers, LIMIT_SEARCH * bulge[-1]))
    # a left/right pair shares the smaller limit, so a symmetric body gets a symmetric field
    limits = np.array(limits)
    bases = [_base_name(name) for name in names]
    for base in set(bases):
        pair = [k for k, b in enumerate(bases) if b == base]
        limits[pair] = limits[pair].min()
    full = {name: np.radians(parameters.full_angle_deg[name]) for name in sliding.CREASE_JOINTS}
    creases = sliding.crease_geometry(body, layers.skin, layers.normals, full)
    offsets = np.concatenate([[0], np.cumsum([len(m.vertices) for m in muscles])]).astype(np.int64)
    empty = np.zeros(0, dtype=np.int64)
    layer_vertex = np.concatenate([m.layer_vertex for m in muscles]) if muscles else empty
    depth = np.concatenate([m.depth for m in muscles]) if muscles else np.zeros(0)
    muscles_rest = np.concatenate([m.vertices for m in muscles]) if muscles else np.zeros((0, 3))
    return Tissue(n_vertices=len(layers.skin), n_joints=body.n_joints, faces=np.asarray(layers.faces),
                  names=names, bellies=tuple(bellies),
                  muscle_meshes=tuple((m.vertices, np.asarray(m.faces, dtype=np.int64)) for m in muscles),
                  drivers=tuple(drivers), bulge=np.array(bulge), limits=limits, creases=creases,
                  fat=layers.fat, muscle_thickness=layers.muscle_thickness, normals=layers.normals,
                  muscle_offsets=offsets, muscle_layer_vertex=layer_vertex, muscle_depth=depth,
                  thickness_pairs=tuple(thickness_pairs(m) for m in muscles),
                  skin_rest=np.asarray(layers.skin), muscle_rest=np.asarray(layers.muscle),
                  muscles_rest=muscles_rest, weights=np.asarray(body.weights),
                  flesh_weights=diffused_weights(body.weights, layers.faces,
                                                 flesh_diffusion_steps(layers.skin, layers.faces)),
                  jiggle=jiggle.jiggle_parameters(layers.fat, layers.muscle_thickness))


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


def _flesh_correction(rest, weights, flesh_weights, transforms) -> np.ndarray:
    """Step 4's c (T, P, 3) at rest points (P, 3) with skinning and flesh weights (P, J)."""
    from soma_cli.body.lbs import dual_quaternion_skinning, inverse_residual

    flesh = dual_quaternion_skinning(rest, flesh_weights, transforms)
    correction = inverse_residual(flesh, rest, weights, transforms)
    # a blend too degenerate to invert (never on a body pose) keeps the LBS flesh
    correction = np.nan_to_num(correction)
    size = np.linalg.norm(correction, axis=-1, keepdims=True)
    return correction * FLESH_LIMIT_M * np.tanh(size / FLESH_LIMIT_M) / np.maximum(size, 1e-12)


def true_displacements(tissue: Tissue, local_rotations, load=1.0, transforms=None, *, correctives: bool = True,
                       jiggle_state=None, fps: float = 25.0) -> TissueTruth:
    """The true canonical displacements for T consecutive frames (module docstring, steps 1-5).

    local_rotations: (T, J, 3, 3) local joint rotations relative to the bind pose (identity = bind pose,
    e.g. from forward kinematics of a BVH whose rest is the body's bind pose); load: scalar or (T,) >= 0,
    the shot's load factor (1 = the calibration); transforms: (T, J, 4, 4) joint transforms relative to the
    bind pose (the same pose), which add the jiggle (step 5) and, with `correctives`, step 4 (none: bellies
    and sliding only, a function of the rotations). jiggle_state: the state after the frame before these
    (TissueTruth.jiggle_state of the previous time chunk; None: the subject at rest before the first frame);
    fps: the frame rate. Memory is ~8 x T x N x 3 floats: call it on time chunks for long shots."""
    from soma_cli.synthetic import sliding

    rotations = np.asarray(local_rotations, dtype=np.float64)
    if rotations.ndim != 4 or rotations.shape[1:] != (tissue.n_joints, 3, 3):
        raise InputError(f"local rotations must be (T, {tissue.n_joints}, 3, 3), got {rotations.shape}")
    n_frames, n = rotations.shape[0], tissue.n_vertices
    load = np.broadcast_to(np.asarray(load, dtype=np.float64), (n_frames,)) if np.ndim(load) == 0 else \
        np.asarray(load, dtype=np.float64)
    if load.shape != (n_frames,) or not np.all(np.isfinite(load)) or np.any(load < 0):
        raise InputError(f"load must be a number >= 0 or {n_frames} of them, got shape {np.shape(load)}")
    angles = rotation_angle(rotations)  # (T, J)
    n_muscle_vertices = len(tissue.muscles_rest)

    # 1-2. bellies, on the muscles and on the layer (their tops)
    activation = np.zeros((n_frames, len(tissue.names)))
    bellies = np.zeros((n_frames, n, 3))
    d_muscles = np.zeros((n_frames, n_muscle_vertices, 3))
    for k, ((region, grow, sink, grow_m, sink_m, mu0), (joints, full)) in enumerate(
            zip(tissue.bellies, tissue.drivers)):
        wanted = tissue.bulge[k] * load * smoothstep(angles[:, joints].sum(axis=1) / full)
        limit = tissue.limits[k]
        a = limit * np.tanh(wanted / limit) if np.isfinite(limit) else wanted
        activation[:, k] = a
        bellies[:, region] += a[:, None, None] * (grow - mu0 * sink)[None]
        rows = slice(tissue.muscle_offsets[k], tissue.muscle_offsets[k + 1])
        d_muscles[:, rows] += a[:, None, None] * (grow_m - mu0 * sink_m)[None]

    # 3. sliding
    slide = sliding.sliding_displacement(tissue.creases, tissue.fat, tissue.normals, rotations, angles)
    slide = saturate_inward(slide, tissue.normals, sliding.INWARD_LIMIT * tissue.fat)

    # 4. correctives
    corr_skin = np.zeros((n_frames, n, 3))
    corr_musc = np.zeros((n_frames, n, 3))
    if transforms is not None and correctives:
        c_skin = _flesh_correction(tissue.skin_rest, tissue.weights, tissue.flesh_weights, transforms)
        c_musc = _flesh_correction(tissue.muscle_rest, tissue.weights, tissue.flesh_weights, transforms)
        corr_musc = saturate_inward(c_musc, tissue.normals, CORRECTIVE_INWARD_LIMIT * tissue.muscle_thickness)
        corr_skin = corr_musc + saturate_inward(c_skin - c_musc, tissue.normals, CORRECTIVE_FAT_LIMIT * tissue.fat)
        d_muscles += corr_musc[:, tissue.muscle_layer_vertex]

    # 5. jiggle
    wobble = np.zeros((n_frames, n, 3))
    state = None
    if transforms is not None:
        from soma_cli.synthetic.jiggle import jiggle_canonical

        wobble, state = jiggle_canonical(tissue.skin_rest, np.argmax(tissue.weights, axis=1), transforms,
                                         tissue.jiggle, 1.0 / fps, jiggle_state)
        wobble = saturate_inward(wobble, tissue.normals, JIGGLE_INWARD_LIMIT * tissue.muscle_thickness)
        d_muscles += wobble[:, tissue.muscle_layer_vertex]

    # each muscle is incompressible: where the flesh's motion stretches or squeezes it, or its patch is too
    # coarse for the ring to take back the belly's volume, it thins or thickens
    from soma_cli.synthetic.muscles import keep_volume

    for k, (vertices, faces) in enumerate(tissue.muscle_meshes):
        rows = slice(tissue.muscle_offsets[k], tissue.muscle_offsets[k + 1])
        top, bottom = tissue.thickness_pairs[k]
        d_muscles[:, rows] = keep_volume(vertices, faces, vertices[None] + d_muscles[:, rows], top,
                                         bottom) - vertices[None]

    parts = {"bellies": bellies, "sliding": slide, "correctives": corr_skin, "jiggle": wobble}
    d_musc = bellies + corr_musc + wobble
    d_skin = bellies + slide + corr_skin + wobble
    return TissueTruth(d_musc=d_musc, d_skin=d_skin, d_muscles=d_muscles, activation=activation,
                       muscle_offsets=tissue.muscle_offsets, parts=parts, jiggle_state=state)


def part_sizes(parts: dict, corner_face: np.ndarray, corner_bary: np.ndarray, faces: np.ndarray) -> dict:
    """RMS size (mm) of each part at the markers' true corners and over the body's vertices: parts name ->
    (T, N, 3) m; corner_face (L,), corner_bary (L, 3), faces (F, 3) -> {name: {"markers_mm", "body_mm"}}.
    Sums of squares too ("sum_sq_markers", "sum_sq_body", "count_markers", "count_body") so that time chunks
    can be combined (`combine_part_sizes`)."""
    face = np.asarray(corner_face).reshape(-1)
    bary = np.asarray(corner_bary, dtype=np.float64).reshape(-1, 3)
    corners = np.asarray(faces, dtype=np.int64)[face]
    out = {}
    for name, d in parts.items():
        d = np.asarray(d, dtype=np.float64)
        at = np.einsum("tlkd,lk->tld", d[:, corners], bary)
        out[name] = {"sum_sq_markers": float(np.sum(at ** 2)), "count_markers": int(at.shape[0] * at.shape[1]),
                     "sum_sq_body": float(np.sum(d ** 2)), "count_body": int(d.shape[0] * d.shape[1])}
    return combine_part_sizes([out])


def combine_part_sizes(pieces: list[dict]) -> dict:
    """`part_sizes` of several time chunks -> the sizes over all of them (same layout)."""
    out = {}
    for piece in pieces:
        for name, s in piece.items():
            acc = out.setdefault(name, {"sum_sq_markers": 0.0, "count_markers": 0, "sum_sq_body": 0.0,
                                        "count_body": 0})
            for key in acc:
                acc[key] += s[key]
    for name, acc in out.items():
        acc["markers_mm"] = float(np.sqrt(acc["sum_sq_markers"] / max(acc["count_markers"], 1)) * 1e3)
        acc["body_mm"] = float(np.sqrt(acc["sum_sq_body"] / max(acc["count_body"], 1)) * 1e3)
        acc["what"] = PART_DESCRIPTIONS.get(name, name)
    return out
