"""The synthetic subject's body, rig, layers, individual muscles and true soft-tissue field (soma_cli.synthetic)."""

import numpy as np
import pytest

from soma_cli.synthetic.body import JOINT_NAMES, closed_surface_problem, load_body, read_base_mesh

CMU_JOINTS = [
    "Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "RHipJoint", "RightUpLeg",
    "RightLeg", "RightFoot", "RightToeBase", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandIndex1", "LThumb",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RightHandIndex1", "RThumb",
]


def prism_volume_tetra(outer, inner, faces):
    """Test-only reference: signed volumes (F,) of the prisms outer-triangle -> inner-triangle, each split into
    the tetrahedra (a' b' c' a), (b' c' a b), (c' a b c); returns (sum (F,), smallest tetrahedron (F,))."""
    a, b, c = (outer[faces[:, k]] for k in range(3))
    a2, b2, c2 = (inner[faces[:, k]] for k in range(3))

    def tet(p0, p1, p2, p3):
        return np.einsum("ij,ij->i", np.cross(p1 - p0, p2 - p0), p3 - p0) / 6.0

    tets = np.stack([tet(a2, b2, c2, a), tet(b2, c2, a, b), tet(c2, a, b, c)], axis=1)
    return tets.sum(axis=1), tets.min(axis=1)


@pytest.fixture(scope="module")
def body():
    return load_body()


@pytest.fixture(scope="module")
def tiny():
    return load_body(3000)


@pytest.fixture(scope="module")
def layers(body):
    from soma_cli.synthetic.layers import make_layers

    return make_layers(body.vertices, body.faces, body.weights, body.joint_names)


@pytest.fixture(scope="module")
def tiny_layers(tiny):
    from soma_cli.synthetic.layers import make_layers

    return make_layers(tiny.vertices, tiny.faces, tiny.weights, tiny.joint_names)


def _closed_and_clean(vertices, faces):
    import trimesh

    from soma_cli.synthetic.layers import layer_crossings

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert closed_surface_problem(len(vertices), faces) is None
    assert mesh.volume > 0  # outward orientation
    assert len(layer_crossings(vertices, faces)) == 0  # no self-intersection
    return mesh


# ------------------------------------------------------------------------------------------------- body


def test_full_body_is_a_closed_clean_surface(body):
    mesh = _closed_and_clean(body.vertices, body.faces)
    assert body.vertices.dtype == np.float64 and body.faces.dtype == np.int32
    # 13,380 body vertices less the eye-socket and mouth pockets (the caps add no vertex)
    assert 12_000 < body.n_vertices < 13_380
    height = np.ptp(body.vertices[:, 1])
    assert 1.60 < height < 1.72  # 16.66 dm -> metres
    assert 0.050 < mesh.volume < 0.060  # m^3: a ~55 kg adult


def test_pockets_are_closed_at_the_slits(body):
    """The eyes and the mouth were deep inward pockets; after closing no skin vertex is hidden from the
    outside along almost every direction (what defined a pocket)."""
    from soma_cli.synthetic.body import POCKET_VISIBILITY, ambient_visibility, triangulate_quads

    assert np.sum(ambient_visibility(body.vertices, body.faces) < POCKET_VISIBILITY) < 20
    raw_vertices, quads = read_base_mesh()
    raw = raw_vertices[:13_380]
    assert np.sum(ambient_visibility(raw, triangulate_quads(raw, quads)) < POCKET_VISIBILITY) > 600  # the source had them


def test_skeleton_names_parents_offsets(body):
    from soma_cli.body.kinematics import forward_kinematics

    assert list(body.joint_names) == CMU_JOINTS == list(JOINT_NAMES)
    assert body.n_joints == 31
    parents = body.parents
    assert parents[0] == -1 and np.all(parents[1:] >= 0) and np.all(parents[1:] < np.arange(1, 31))
    name = dict(enumerate(body.joint_names))
    assert name[parents[body.joint_index("LeftForeArm")]] == "LeftArm"
    assert name[parents[body.joint_index("LThumb")]] == "LeftHand"
    assert name[parents[body.joint_index("LeftShoulder")]] == "Spine1"
    # bind world transforms: pure translations, and identity local rotations at rest reproduce them
    assert np.allclose(body.bind_world[:, :3, :3], np.eye(3))
    assert np.allclose(body.bind_world[:, 3], [0, 0, 0, 1])
    rest = forward_kinematics(parents, np.broadcast_to(np.eye(3), (31, 3, 3)), body.offsets)
    assert np.allclose(rest, body.bind_world, atol=1e-12)
    # the pelvis cube places Hips and both hip joints: zero offsets, as in CMU files
    assert np.allclose(body.offsets[body.joint_index("LHipJoint")], 0.0)
    lengths = np.linalg.norm(body.offsets, axis=1)
    assert 0.20 < lengths[body.joint_index("LeftForeArm")] < 0.26  # upper arm, shoulder -> elbow
    assert 0.38 < lengths[body.joint_index("LeftLeg")] < 0.46  # thigh, hip -> knee
    assert np.all(np.linalg.norm(body.end_offsets, axis=1) > 0.01)


def test_weights_are_normalised(body):
    w = body.weights
    assert w.shape == (body.n_vertices, 31) and w.dtype == np.float64
    assert np.all(w >= 0) and np.allclose(w.sum(axis=1), 1.0, atol=1e-12)
    dominant = w.argmax(axis=1)
    head = body.vertices[dominant == body.joint_index("Head")]
    assert head[:, 1].min() > 0.60  # head-weighted skin is on the head
    foot = body.vertices[dominant == body.joint_index("LeftFoot")]
    assert foot[:, 1].max() < -0.6 and foot[:, 0].min() > 0  # left foot on the left (+X) side


def _mirror(name):
    for a, b in (("Left", "Right"), ("LHip", "RHip"), ("LThumb", "RThumb")):
        if name.startswith(a):
            return b + name[len(a):]
        if name.startswith(b):
            return a + name[len(b):]
    return name


def test_t_pose_arms_horizontal_and_symmetric(body):
    from scipy.spatial import cKDTree

    p = body.joint_positions
    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        for a, b in (("Arm", "ForeArm"), ("ForeArm", "Hand")):
            d = p[body.joint_index(side + b)] - p[body.joint_index(side + a)]
            angle = np.degrees(np.arccos(sign * d[0] / np.linalg.norm(d)))
            assert angle < 1.0, (side, a, angle)
        # the skin of the forearm lies around the elbow -> wrist line (the skin followed the bones)
        fore = body.vertices[body.weights[:, body.joint_index(side + "ForeArm")] > 0.9]
        elbow = p[body.joint_index(side + "ForeArm")]
        radial = np.linalg.norm((fore - elbow)[:, 1:], axis=1)
        assert len(fore) > 100 and radial.max() < 0.06
    mirror = np.array([-1.0, 1.0, 1.0])
    order = [body.joint_names.index(_mirror(n)) for n in body.joint_names]
    error = np.abs(p * mirror - p[order]).max(axis=1)
    neck1 = body.joint_index("Neck1")  # MPFB places it at the mean of two vertices 4 mm off the midline
    assert np.all(np.delete(error, neck1) < 1e-9) and error[neck1] < 5e-3
    distance, _ = cKDTree(body.vertices).query(body.vertices * mirror)
    assert np.percentile(distance, 99) < 2e-3 and distance.max() < 6e-3


def test_t_pose_moves_only_the_arms(body):
    """Skin carried only by joints whose pose did not change stays where base.obj has it."""
    from scipy.spatial import cKDTree

    raw_vertices, _ = read_base_mesh()
    arm_chain = [body.joint_index(s + n) for s in ("Left", "Right")
                 for n in ("Arm", "ForeArm", "Hand", "FingerBase", "HandIndex1")]
    arm_chain += [body.joint_index("LThumb"), body.joint_index("RThumb")]
    still = body.weights[:, arm_chain].sum(axis=1) == 0
    distance, _ = cKDTree(raw_vertices[:13_380]).query(body.vertices[still])
    assert still.sum() > 7_000
    moved = distance > 1e-9
    assert moved.mean() < 0.1
    assert body.vertices[still][moved, 1].min() > 0.62  # only the smoothed eyelid and lip margins moved


def test_decimated_body_keeps_every_property(body, tiny):
    from scipy.spatial import cKDTree

    assert tiny.n_vertices == 3000 and tiny.faces.dtype == np.int32
    mesh = _closed_and_clean(tiny.vertices, tiny.faces)
    full_volume = _closed_and_clean(body.vertices, body.faces).volume
    assert abs(mesh.volume / full_volume - 1.0) < 0.02
    assert np.allclose(tiny.weights.sum(axis=1), 1.0) and np.all(tiny.weights >= 0)
    assert np.array_equal(tiny.parents, body.parents)
    assert np.allclose(tiny.bind_world, body.bind_world)
    # weights carried over: close to the full mesh's at the nearest full vertex
    _, nearest = cKDTree(body.vertices).query(tiny.vertices)
    difference = np.abs(tiny.weights - body.weights[nearest]).sum(axis=1)
    assert np.median(difference) < 0.05 and np.percentile(difference, 95) < 0.3


def test_too_few_vertices_is_an_input_error():
    from soma_cli.errors import InputError

    with pytest.raises(InputError, match="at least"):
        load_body(100)


# ----------------------------------------------------------------------------------------------- layers


def _check_layers(lay, body):
    from soma_cli.geometry.mesh_ops import layer_prism_volumes
    from soma_cli.runtime.imports import import_open3d
    from soma_cli.synthetic.layers import layer_crossings

    assert np.array_equal(lay.faces, body.faces) and np.array_equal(lay.skin, body.vertices)
    out = {}
    for name, outer, inner in (("fat", lay.skin, lay.muscle), ("muscle", lay.muscle, lay.bone)):
        volume, smallest_tet = prism_volume_tetra(outer, inner, lay.faces)
        assert np.all(smallest_tet > 0), name
        assert np.all(layer_prism_volumes(outer, inner, lay.faces) > 0), name  # the paper's prism volume
        out[name] = (smallest_tet.min(), volume.min(), volume.sum())
    faces = lay.faces.astype(np.int64)
    assert len(layer_crossings(lay.muscle, faces, lay.skin)) == 0
    assert len(layer_crossings(lay.bone, faces, lay.muscle)) == 0
    o3d = import_open3d()
    for outer, inner in ((lay.skin, lay.muscle), (lay.muscle, lay.bone)):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(outer.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
        inside = scene.compute_occupancy(o3d.core.Tensor(inner.astype(np.float32))).numpy()
        assert inside.mean() > 0.999  # float32 rounding on sub-0.1 mm depths aside
    return out


def test_layers_full(layers, body):
    numbers = _check_layers(layers, body)
    assert numbers["fat"][2] > 0.004 and numbers["muscle"][2] > 0.006  # m^3 of fat and of muscle


def test_layers_tiny(tiny_layers, tiny):
    _check_layers(tiny_layers, tiny)


def test_layer_thickness_is_anatomically_plausible(layers, body):
    fat, muscle = layers.fat * 1e3, layers.muscle_thickness * 1e3
    assert fat.max() <= 25.0 and muscle.max() <= 45.0 and fat.min() > 0 and muscle.min() > 0
    dominant = body.weights.argmax(axis=1)
    front = layers.normals[:, 2] > 0.7
    back = layers.normals[:, 2] < -0.7

    def median(values, joint, where=True):
        return np.median(values[(dominant == body.joint_index(joint)) & where])

    assert median(fat, "LowerBack", front) > 15.0  # belly
    assert median(fat, "LowerBack", front) > 1.5 * median(fat, "LowerBack", back)
    assert median(fat, "LeftUpLeg") > 10.0 and median(fat, "LeftHand") < 3.0 and median(fat, "Head") < 4.0
    assert median(fat, "LeftLeg", front) < 6.0  # shin
    assert median(muscle, "LeftUpLeg") > 25.0 and median(muscle, "LeftArm") > 15.0
    assert median(muscle, "LeftLeg", back) > 2.5 * median(muscle, "LeftLeg", front)  # calf vs shin
    assert median(muscle, "LeftHandIndex1") < 3.0
    # the caps: nowhere deeper than 0.7 of the body's half thickness
    from soma_cli.synthetic.layers import local_thickness

    half = 0.5 * local_thickness(layers.skin, layers.faces.astype(np.int64), layers.normals)
    assert np.all(layers.fat + layers.muscle_thickness <= 0.7 * half + 1e-9)


# ---------------------------------------------------------------------------------------- muscles


@pytest.fixture(scope="module")
def muscles(body, layers):
    from soma_cli.synthetic.muscles import make_muscles

    return make_muscles(body, layers)


@pytest.fixture(scope="module")
def tiny_muscles(tiny, tiny_layers):
    from soma_cli.synthetic.muscles import make_muscles

    return make_muscles(tiny, tiny_layers)


EXPECTED_MUSCLES = {
    "deltoid": "Arm", "biceps": "ForeArm", "triceps": "ForeArm", "pectoral": "Arm", "latissimus": "Arm",
    "glutes": "UpLeg", "quadriceps": "Leg", "hamstrings": "Leg", "calves": "Foot",
}


def _signed_distance(vertices, faces, points):
    from soma_cli.runtime.imports import import_open3d

    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))
    return scene.compute_signed_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


def _check_muscles(muscles, lay, body):
    import trimesh

    from soma_cli.synthetic.layers import layer_crossings

    names = [m.name for m in muscles]
    expected = sorted([f"{b}_{s}" for b in EXPECTED_MUSCLES for s in "lr"] + ["abdominals"])
    assert sorted(names) == expected and len(muscles) >= 12
    for m in muscles:
        base, _, side = m.name.rpartition("_")
        if m.name == "abdominals":
            assert m.acts_on == "Spine"
        else:
            assert m.acts_on == ("Left" if side == "l" else "Right") + EXPECTED_MUSCLES[base]
            sign = 1.0 if side == "l" else -1.0
            assert np.all(sign * lay.muscle[m.region, 0] > 0)  # on its own side
        mesh = trimesh.Trimesh(m.vertices, m.faces, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0, m.name
        assert np.allclose(m.vertices[m.depth == 1.0], lay.muscle[m.layer_vertex[m.depth == 1.0]], atol=1e-12)
    regions = np.concatenate([m.region for m in muscles])
    assert len(np.unique(regions)) == len(regions)  # no layer vertex under two muscles
    by_name = {m.name: m for m in muscles}
    assert np.median(lay.normals[by_name["biceps_l"].region, 2]) > 0.3  # front of the upper arm
    assert np.median(lay.normals[by_name["triceps_l"].region, 2]) < -0.3
    assert np.median(lay.normals[by_name["calves_r"].region, 2]) < -0.3
    everything = np.concatenate([m.vertices for m in muscles])
    offsets = np.cumsum([0] + [len(m.vertices) for m in muscles])
    faces = np.concatenate([m.faces + o for m, o in zip(muscles, offsets)]).astype(np.int64)
    assert len(layer_crossings(everything, faces)) == 0  # no muscle crosses itself or another
    inside_skin = _signed_distance(lay.skin, lay.faces, everything)
    outside_bone = _signed_distance(lay.bone, lay.faces, everything)
    assert inside_skin.max() < 0.0 and outside_bone.min() > -2e-4  # m; float32 rounding on thin spots
    return {m.name: trimesh.Trimesh(m.vertices, m.faces, process=False).volume for m in muscles}, outside_bone


def test_muscles_full(muscles, layers, body):
    volumes, outside_bone = _check_muscles(muscles, layers, body)
    assert 50e-6 < volumes["biceps_l"] < 300e-6 and 400e-6 < volumes["quadriceps_l"] < 2000e-6  # m^3
    assert np.percentile(outside_bone, 1) > 0.0


def test_muscles_tiny(tiny_muscles, tiny_layers, tiny):
    _check_muscles(tiny_muscles, tiny_layers, tiny)


# ------------------------------------------------------------------------------------------ tissue


@pytest.fixture(scope="module")
def tissue(body, layers, muscles):
    from soma_cli.synthetic.tissue import build_tissue

    return build_tissue(body, layers, muscles)


@pytest.fixture(scope="module")
def tiny_tissue(tiny, tiny_layers, tiny_muscles):
    from soma_cli.synthetic.tissue import build_tissue

    return build_tissue(tiny, tiny_layers, tiny_muscles)


def _sweep(body, degrees, joints=None):
    """Local rotations (T, J, 3, 3): every major joint bent by a fraction of `degrees` (T,) about the axis
    that flexes it in this T-pose (elbows bring the forearm forward, knees the shin backward...)."""
    from scipy.spatial.transform import Rotation

    bends = {"LeftForeArm": ([0, -1, 0], 1.0), "RightForeArm": ([0, 1, 0], 1.0),
             "LeftLeg": ([1, 0, 0], 1.0), "RightLeg": ([1, 0, 0], 1.0),
             "LeftUpLeg": ([-1, 0, 0], 0.7), "RightUpLeg": ([-1, 0, 0], 0.7),
             "LeftArm": ([0, 0, -1], 0.6), "RightArm": ([0, 0, 1], 0.6),
             "LeftFoot": ([1, 0, 0], 0.3), "RightFoot": ([1, 0, 0], 0.3),
             "LowerBack": ([1, 0, 0], 0.15), "Spine": ([1, 0, 0], 0.15), "Spine1": ([1, 0, 0], 0.15)}
    angles = np.radians(np.asarray(degrees, dtype=np.float64))
    rotations = np.broadcast_to(np.eye(3), (len(angles), body.n_joints, 3, 3)).copy()
    for name, (axis, share) in bends.items():
        if joints is None or name in joints:
            rotations[:, body.joint_index(name)] = Rotation.from_rotvec(np.outer(share * angles, axis)).as_matrix()
    return rotations


def test_tissue_is_zero_at_the_bind_pose(tissue, body):
    from soma_cli.synthetic.tissue import true_displacements

    rest = np.broadcast_to(np.eye(3), (2, body.n_joints, 3, 3))
    truth = true_displacements(tissue, rest, load=[1.0, 2.0])
    for d in (truth.d_musc, truth.d_skin, truth.d_muscles, truth.activation):
        assert np.all(d == 0.0)
    zero_load = true_displacements(tissue, _sweep(body, [150.0]), load=0.0)
    assert np.all(zero_load.d_musc == 0.0)


def _check_sweep(tissue, lay, muscles, body, load, volume_tolerance):
    import trimesh

    from soma_cli.synthetic.tissue import true_displacements

    degrees = np.linspace(0.0, 150.0, 7)
    truth = true_displacements(tissue, _sweep(body, degrees), load=load)
    faces = lay.faces.astype(np.int64)
    for t in range(len(degrees)):
        skin, muscle = lay.skin + truth.d_skin[t], lay.muscle + truth.d_musc[t]
        assert prism_volume_tetra(skin, muscle, faces)[1].min() > 0, (load, degrees[t])
        assert prism_volume_tetra(muscle, lay.bone, faces)[1].min() > 0, (load, degrees[t])
    worst = 0.0
    for k, m in enumerate(muscles):
        rest = trimesh.Trimesh(m.vertices, m.faces, process=False).volume
        moved = m.vertices + truth.d_muscles[-1, truth.muscle_offsets[k]:truth.muscle_offsets[k + 1]]
        worst = max(worst, abs(trimesh.Trimesh(moved, m.faces, process=False).volume / rest - 1.0))
    assert worst < volume_tolerance
    return truth, worst


def test_tissue_sweep_full(tissue, layers, muscles, body):
    from soma_cli.geometry.mesh_ops import unique_edges

    truth, worst = _check_sweep(tissue, layers, muscles, body, 1.0, 0.10)
    heavy, worst_heavy = _check_sweep(tissue, layers, muscles, body, 1.5, 0.10)
    magnitude = np.linalg.norm(truth.d_skin, axis=2).max(axis=1) * 1e3  # mm per frame
    assert magnitude[0] == 0 and np.all(np.diff(magnitude) > 0)  # grows with the flexion angle
    assert 10.0 < magnitude[-1] < 25.0  # calibration: worst-affected skin at full flexion
    names = list(tissue.names)
    biceps = truth.activation[-1, names.index("biceps_l")] * 1e3
    assert 10.0 < biceps <= 15.0 and truth.activation[-1, names.index("triceps_l")] < 0
    # the load scales the bulge: pose alone cannot explain it
    ratio = np.linalg.norm(heavy.d_musc[-1], axis=1).max() / np.linalg.norm(truth.d_musc[-1], axis=1).max()
    assert 1.3 < ratio < 1.55
    # smooth: bounded slope along edges, and nothing away from the muscles and the creases
    edges = unique_edges(layers.faces)
    for d in (truth.d_musc[-1], truth.d_skin[-1]):
        slope = np.linalg.norm(d[edges[:, 0]] - d[edges[:, 1]], axis=1) / np.linalg.norm(
            layers.skin[edges[:, 0]] - layers.skin[edges[:, 1]], axis=1)
        assert slope.max() < 1.5
    covered = np.concatenate([m.region for m in muscles])
    elsewhere = np.setdiff1d(np.arange(layers.muscle.shape[0]), covered)
    assert np.all(truth.d_musc[:, elsewhere] == 0.0)
    # the skin's own motion (synthetic.sliding): inward at most its limit of the fat, tangentially at most the
    # fat's shear
    from soma_cli.synthetic import sliding

    own = truth.d_skin[-1] - truth.d_musc[-1]
    along = np.einsum("nk,nk->n", own, layers.normals)
    tangential = np.linalg.norm(own - along[:, None] * layers.normals, axis=1)
    assert np.all(-along <= sliding.INWARD_LIMIT * layers.fat + 1e-12)
    assert np.all(tangential <= sliding.SHEAR_STRAIN * layers.fat + 1e-12) and tangential.max() > 1e-3


def test_tissue_sweep_tiny(tiny_tissue, tiny_layers, tiny_muscles, tiny):
    # coarse patches (a dozen vertices across the biceps) keep the volume less well
    _check_sweep(tiny_tissue, tiny_layers, tiny_muscles, tiny, 1.0, 0.15)
    _check_sweep(tiny_tissue, tiny_layers, tiny_muscles, tiny, 2.0, 0.30)


def test_tissue_follows_its_joints(tissue, muscles, layers, body):
    from soma_cli.synthetic.tissue import true_displacements

    truth = true_displacements(tissue, _sweep(body, [0.0, 120.0], joints={"LeftForeArm"}))
    active = {name for name, a in zip(tissue.names, truth.activation[-1]) if a != 0}
    assert active == {"biceps_l", "triceps_l"}
    # an individual muscle's top bulges with the layer above it (the layer is the muscles' envelope), to
    # within the thinning that keeps its volume; its bottom, on the bone side, stays
    k = list(tissue.names).index("biceps_l")
    m = muscles[k]
    top = m.depth == 1.0
    own = truth.d_muscles[-1, truth.muscle_offsets[k]:truth.muscle_offsets[k + 1]]
    layer = truth.d_musc[-1, m.layer_vertex[top]]
    assert np.linalg.norm(own[top], axis=1).max() > 5e-3
    assert np.linalg.norm(own[top] - layer, axis=1).max() < 0.5 * np.linalg.norm(layer, axis=1).max()
    assert np.all(own[~top] == 0.0)


def test_tissue_rejects_bad_input(tissue, body):
    from soma_cli.errors import InputError
    from soma_cli.synthetic.tissue import true_displacements

    with pytest.raises(InputError, match="local rotations"):
        true_displacements(tissue, np.zeros((3, body.n_joints - 1, 3, 3)))
    with pytest.raises(InputError, match="load"):
        true_displacements(tissue, _sweep(body, [0.0, 10.0]), load=[1.0, -1.0])


def _transforms(body, rotations):
    from soma_cli.body.kinematics import forward_kinematics
    from soma_cli.body.lbs import relative_transforms

    local_t = np.broadcast_to(body.offsets, rotations.shape[:2] + (3,)).copy()
    return relative_transforms(forward_kinematics(body.parents, rotations, local_t), body.bind_world)


@pytest.mark.parametrize("size", ["tiny", "full"])
def test_flesh_correctives_keep_every_prism_and_grow_with_the_bend(size, request):
    """Step 4 (the diffused dual-quaternion flesh): nothing at the bind pose, growing with the bend,
    bounded by FLESH_LIMIT_M, and broad; no layer moves through the one beneath along its normal. (Known
    limit, soma_cli/synthetic/tissue.py: tangential shear is not bounded, so at large bends some thin prisms of
    the truth shear past flat.)"""
    from soma_cli.synthetic.tissue import CORRECTIVE_FAT_LIMIT, CORRECTIVE_INWARD_LIMIT, FLESH_LIMIT_M, true_displacements

    prefix = "tiny_" if size == "tiny" else ""
    body = request.getfixturevalue("tiny" if size == "tiny" else "body")
    tissue = request.getfixturevalue(prefix + "tissue")
    degrees = np.linspace(0.0, 150.0, 6)
    rotations = _sweep(body, degrees)
    with_flesh = true_displacements(tissue, rotations, load=1.0, transforms=_transforms(body, rotations))
    without = true_displacements(tissue, rotations, load=1.0)
    # (the sweep jumps 30 deg a frame: its jiggle part is not a body's motion and is left out here)
    flesh = with_flesh.parts["correctives"]
    np.testing.assert_allclose(with_flesh.d_skin - with_flesh.parts["jiggle"] - flesh, without.d_skin, atol=1e-12)
    size_mm = np.linalg.norm(flesh, axis=2) * 1e3
    assert size_mm[0].max() < 1e-6
    mean = size_mm.mean(axis=1)
    # grows with the bend up to 120 deg; by 150 deg (knees and elbows folded) most of it is at FLESH_LIMIT_M
    assert np.all(np.diff(mean[:-1]) > 0) and mean[-1] > 0.9 * mean.max(), mean
    # the correction is at most FLESH_LIMIT_M, with the skin's share of it at most CORRECTIVE_FAT_LIMIT of the
    # fat on top
    assert size_mm.max() <= FLESH_LIMIT_M * 1e3 + CORRECTIVE_FAT_LIMIT * tissue.fat.max() * 1e3 + 1e-6
    assert 3.0 < np.percentile(size_mm[-1], 90) < FLESH_LIMIT_M * 1e3  # a broad field, not a few vertices
    # the correctives' inward motion is saturated: on the muscle layer at CORRECTIVE_INWARD_LIMIT of the muscle
    # thickness, the skin's share at CORRECTIVE_FAT_LIMIT of the fat, at every vertex and bend
    normals = tissue.normals
    musc = with_flesh.d_musc - without.d_musc - with_flesh.parts["jiggle"]
    muscle_in = -np.einsum("tnk,nk->tn", musc, normals)
    fat_in = -np.einsum("tnk,nk->tn", flesh - musc, normals)
    assert np.all(muscle_in < CORRECTIVE_INWARD_LIMIT * tissue.muscle_thickness + 1e-12)
    assert np.all(fat_in < CORRECTIVE_FAT_LIMIT * tissue.fat + 1e-12)
    assert muscle_in.max() > 0 and fat_in.max() > 0  # the flesh does push inward somewhere
    # the muscle layer takes (nearly) the skin's correction: the fat is carried, not sheared
    assert np.percentile(np.linalg.norm(musc - flesh, axis=2) * 1e3, 99) < 0.25 * np.percentile(size_mm[-1], 90)
