"""The synthetic subject's truth part by part (soma_cli/synthetic/tissue.py, sliding.py, jiggle.py, muscles.py):
each named part stored, summing to the skin's truth, of its documented size on the tiny preset, volume-keeping
where it must be; the skin slides over the muscle layer; the heavier round bulges more; the jiggle is causal
and dies out after the motion stops. The parameters are pinned here: a change to them is its own commit, with
its own measurement, and changes this file."""

import json

import numpy as np
import pytest

from soma_cli.formats.store import open_store

PARTS = ("bellies", "sliding", "correctives", "jiggle")

DOCUMENTED_MM = {
    # part: ((RMS at the markers' true corners), (RMS over the body's vertices)), tiny preset, seed 0, both shots
    # (benchmarks/results/synth_truth.md); each within TOLERANCE of the value
    "bellies": (0.52, 0.52),
    "sliding": (0.32, 0.30),
    "correctives": (13.3, 14.6),
    "jiggle": (0.03, 0.04),
}
TOLERANCE = 0.35
"""Relative tolerance of DOCUMENTED_MM: the parts are pinned to +-35 % (another seed's motions differ by less)."""


@pytest.fixture(scope="module")
def truth(tiny_subject):
    store = open_store(tiny_subject / "truth/truth.zarr", "truth")
    return {"store": store, **{name: store.read(f"part_{name}").astype(np.float64) for name in PARTS},
            "d_skin": store.read("d_skin").astype(np.float64), "d_musc": store.read("d_musc").astype(np.float64)}


def _rms_mm(d):
    return float(np.sqrt(np.mean(np.sum(d ** 2, axis=-1))) * 1e3)


def test_parameters_are_the_documented_ones():
    """The truth's parameters, as documented in the modules' docstrings with their references."""
    from soma_cli.synthetic import jiggle, sliding, tissue

    assert tissue.BULGE_MM == {"biceps": 15.0, "triceps": -5.0, "deltoid": 10.0, "pectoral": 8.0,
                               "latissimus": 8.0, "abdominals": 8.0, "glutes": 12.0, "quadriceps": 15.0,
                               "hamstrings": 12.0, "calves": 12.0}
    assert tissue.FLESH_DIFFUSION_LENGTH_M == 0.257 and tissue.FLESH_LIMIT_M == 0.04
    assert (sliding.FAT_COMPRESSION, sliding.STRETCH_THINNING, sliding.SHEAR_STRAIN) == (0.4, 0.26, 0.25)
    assert (jiggle.MUSCLE_HZ, jiggle.MUSCLE_DAMPING, jiggle.FAT_HZ, jiggle.FAT_DAMPING) == (10.0, 0.4, 5.0, 0.3)
    assert tissue.PARTS == PARTS


def test_parts_are_stored_and_sum_to_the_skin(truth):
    total = sum(truth[name] for name in PARTS)
    np.testing.assert_allclose(total, truth["d_skin"], atol=2e-6)  # float32 storage
    recorded = truth["store"].attrs["parts"]
    assert list(recorded) == list(PARTS)
    assert _rms_mm(truth["d_skin"]) > 0
    for name in PARTS:
        np.testing.assert_allclose(recorded[name]["body_mm"], _rms_mm(truth[name]), rtol=1e-3)


def test_parts_have_their_documented_size(truth, tiny_subject):
    from soma_cli.formats.mesh import read_mesh

    faces = read_mesh(tiny_subject / "layers/skin_bind.obj")[1]
    face = truth["store"].read("corner_face")
    bary = truth["store"].read("corner_bary").astype(np.float64)
    sizes = {}
    for name in PARTS:
        at_markers = np.einsum("tlkd,lk->tld", truth[name][:, faces[face]], bary)
        sizes[name] = (_rms_mm(at_markers), _rms_mm(truth[name]))
    print({k: tuple(round(x, 2) for x in v) for k, v in sizes.items()})
    for name, documented in DOCUMENTED_MM.items():
        for measured, expected in zip(sizes[name], documented):
            assert abs(measured / expected - 1.0) <= TOLERANCE, (name, measured, expected)
    assert sizes["correctives"][0] > sizes["bellies"][0]  # measured; see benchmarks/results/synth_truth.md


def test_the_heavier_round_bulges_more(truth, tiny_subject):
    """bicep_curls_1 (light, load 0.8) against bicep_curls_2 (heavy, 1.2): the same exercise, the bellies
    larger by about the load ratio 1.5 (the motions differ by their seeds)."""
    meta = json.loads((tiny_subject / "subject.json").read_text())
    offsets = truth["store"].read("shot_offsets")
    rms = {s["load"]: _rms_mm(truth["bellies"][offsets[k]:offsets[k + 1]]) for k, s in enumerate(meta["shots"])}
    print(rms)
    assert 1.2 < rms["heavy"] / rms["light"] < 1.9


def test_each_muscle_keeps_its_volume(truth, tiny_subject):
    """Every individual muscle of the truth is incompressible: its closed mesh keeps its rest volume in every
    frame (to 0.1 %), while bulging by centimetres."""
    from soma_cli.formats.mesh import read_mesh
    from soma_cli.synthetic.muscles import closed_volume

    store = truth["store"]
    offsets, names = store.attrs["muscle_vertex_offsets"], store.attrs["muscle_names"]
    d_muscles = store.read("d_muscles").astype(np.float64)
    worst, moved = 0.0, 0.0
    for k, name in enumerate(names):
        vertices, faces = read_mesh(tiny_subject / f"layers/individual_muscles/{name}.obj")
        d = d_muscles[:, offsets[k]:offsets[k + 1]]
        change = closed_volume(vertices[None] + d, faces) / closed_volume(vertices, faces) - 1.0
        worst = max(worst, float(np.abs(change).max()))
        moved = max(moved, float(np.linalg.norm(d, axis=-1).max()))
    print(f"worst muscle volume change {worst:.2e}, largest muscle displacement {moved * 1e3:.1f} mm")
    assert worst < 1e-3 and moved > 0.01


def test_individual_muscles_are_their_own_shape_change(truth, tiny_subject):
    """The individual-muscle truth is not the barycentric transfer of the muscle layer's field (what
    `soma infer --muscles` does with a model's): the bulging biceps' bottom stays on the bone side and its
    volume is kept, so the transfer misses it by millimetres."""
    from soma_cli.anatomy.binding import bind_muscle_vertices, transfer_muscle_displacement
    from soma_cli.formats.mesh import read_mesh

    store = truth["store"]
    offsets, names = store.attrs["muscle_vertex_offsets"], store.attrs["muscle_names"]
    muscle_layer, faces = read_mesh(tiny_subject / "layers/muscle_bind.obj")
    k = names.index("biceps_l")
    vertices, _ = read_mesh(tiny_subject / "layers/individual_muscles/biceps_l.obj")
    face, bary, _ = bind_muscle_vertices(muscle_layer, faces, vertices)
    carried = transfer_muscle_displacement(face, bary, truth["d_musc"], faces)
    own = store.read("d_muscles")[:, offsets[k]:offsets[k + 1]].astype(np.float64)
    gap = np.linalg.norm(own - carried, axis=-1) * 1e3
    print(f"biceps_l: truth vs the layer's transfer, P99 {np.percentile(gap, 99):.1f} mm, max {gap.max():.1f} mm")
    assert gap.max() > 3.0


def test_the_skin_slides_over_the_muscle_layer(truth):
    """|d_skin - d_musc|: millimetres where the fat is squeezed, thinned or slides (the elbows of the curls),
    tangential as well as along the normal."""
    from soma_cli.synthetic.body import load_body
    from soma_cli.synthetic.layers import make_layers

    own = truth["d_skin"] - truth["d_musc"]
    size = np.linalg.norm(own, axis=-1) * 1e3
    body = load_body(2500, seed=0)
    normals = make_layers(body.vertices, body.faces, body.weights, body.joint_names).normals
    tangential = own - np.einsum("tnk,nk->tn", own, normals)[..., None] * normals[None]
    tangential_mm = np.linalg.norm(tangential, axis=-1) * 1e3
    print(f"|d_skin - d_musc| mean {size.mean():.2f} mm, P99 {np.percentile(size, 99):.1f} mm, max "
          f"{size.max():.1f} mm; tangential P99 {np.percentile(tangential_mm, 99):.1f} mm")
    assert size.mean() > 0.3 and np.percentile(size, 99) > 2.5 and np.percentile(tangential_mm, 99) > 1.0


def test_info_lists_each_part_with_its_size(truth, tiny_subject):
    """`soma info TRUTH` (and `soma info SUBJECT`) name every part with its RMS size at the markers and over
    the body."""
    from conftest import run_soma

    for target in (tiny_subject / "truth/truth.zarr", tiny_subject):
        r = run_soma("info", target)
        assert r.returncode == 0, r.stderr
        assert "truth parts (RMS, mm: at the markers / over the body" in r.stdout
        recorded = truth["store"].attrs["parts"]
        for name in PARTS:
            line = next(x for x in r.stdout.splitlines() if x.strip().startswith(name + " "))
            assert f"{recorded[name]['markers_mm']:.2f} / {recorded[name]['body_mm']:.2f}" in line, line
    r = run_soma("info", "--json", tiny_subject / "truth/truth.zarr")
    parts = json.loads(r.stdout)["parts"]
    assert [p["name"] for p in parts] == list(PARTS)
    assert all(p["markers_mm"] > 0 and p["body_mm"] > 0 for p in parts)
    assert json.loads(r.stdout)["arrays"]["part_bellies"]["unit"] == "m"


# ---------------------------------------------------------------------------------- pure functions


@pytest.fixture(scope="module")
def tiny_tissue():
    from soma_cli.synthetic.body import load_body
    from soma_cli.synthetic.layers import make_layers
    from soma_cli.synthetic.muscles import make_muscles
    from soma_cli.synthetic.tissue import build_tissue

    body = load_body(2500, seed=0)
    layers = make_layers(body.vertices, body.faces, body.weights, body.joint_names)
    muscles = make_muscles(body, layers)
    return body, layers, muscles, build_tissue(body, layers, muscles)


def _elbow_motion(body, degrees):
    """Local rotations (T, J, 3, 3) with both elbows flexed by `degrees` (T,) and joint transforms."""
    from scipy.spatial.transform import Rotation

    from soma_cli.body.kinematics import forward_kinematics
    from soma_cli.body.lbs import relative_transforms

    angles = np.radians(np.asarray(degrees, dtype=np.float64))
    rotations = np.broadcast_to(np.eye(3), (len(angles), body.n_joints, 3, 3)).copy()
    for name, axis in (("LeftForeArm", [0, -1, 0]), ("RightForeArm", [0, 1, 0])):
        rotations[:, body.joint_index(name)] = Rotation.from_rotvec(np.outer(angles, axis)).as_matrix()
    local_t = np.broadcast_to(body.offsets, rotations.shape[:2] + (3,)).copy()
    return rotations, relative_transforms(forward_kinematics(body.parents, rotations, local_t), body.bind_world)


def test_bellies_depend_on_angle_and_load_and_keep_volume(tiny_tissue):
    from soma_cli.synthetic.muscles import closed_volume
    from soma_cli.synthetic.tissue import true_displacements

    body, layers, muscles, tissue = tiny_tissue
    rotations, _ = _elbow_motion(body, np.linspace(0.0, 140.0, 8))
    light = true_displacements(tissue, rotations, load=0.8)
    heavy = true_displacements(tissue, rotations, load=1.2)
    size = np.linalg.norm(light.parts["bellies"], axis=-1).max(axis=1)
    assert size[0] == 0.0 and np.all(np.diff(size) > 0)  # grows with the elbow angle
    ratio = np.linalg.norm(heavy.parts["bellies"][-1]) / np.linalg.norm(light.parts["bellies"][-1])
    assert 1.4 < ratio < 1.55  # the load ratio, less the safety saturation
    biceps = list(tissue.names).index("biceps_l")
    assert 9.0 < heavy.activation[-1, biceps] * 1e3 <= 18.0
    # every muscle keeps its closed volume exactly, however coarse its patch
    for k, m in enumerate(muscles):
        d = heavy.d_muscles[:, tissue.muscle_offsets[k]:tissue.muscle_offsets[k + 1]]
        change = closed_volume(m.vertices[None] + d, m.faces) / closed_volume(m.vertices, m.faces) - 1
        assert np.abs(change).max() < 1e-6, m.name
    # nothing but the bellies and the sliding without transforms; no sliding of the muscle layer
    assert np.all(light.parts["correctives"] == 0) and np.all(light.parts["jiggle"] == 0)
    np.testing.assert_allclose(light.d_musc, light.parts["bellies"], atol=1e-15)


def test_jiggle_is_a_damped_response_that_dies_out():
    """One vertex whose bone moves 10 cm in 0.4 s and stops: the tissue lags while the bone accelerates,
    then rings at its frequency, decaying as exp(-zeta omega t) (the documented damping), and is causal: the
    same cut into chunks."""
    from soma_cli.synthetic.jiggle import JiggleParameters, jiggle_world

    fps, f, zeta = 200.0, 6.0, 0.2
    t = np.arange(0, 3.0, 1 / fps)
    ramp = np.clip(t / 0.4, 0, 1)
    path = 0.1 * ramp * ramp * (3 - 2 * ramp)  # rest, a smooth 10 cm move, rest
    bone = np.zeros((len(t), 1, 3))
    bone[:, 0, 0] = path
    parameters = JiggleParameters(omega=np.array([2 * np.pi * f]), zeta=np.array([zeta]), reach=np.ones(1))
    x, _ = jiggle_world(bone, parameters, 1 / fps)
    x = x[:, 0, 0]
    moving, after = t <= 0.45, t > 0.45
    assert np.abs(x[moving]).max() > 1e-3  # millimetres of lag
    peaks = [i for i in range(1, len(t) - 1) if after[i] and abs(x[i]) >= abs(x[i - 1]) and abs(x[i]) >= abs(x[i + 1])
             and abs(x[i]) > 1e-9]
    decay = np.log(abs(x[peaks[0]]) / abs(x[peaks[2]])) / (t[peaks[2]] - t[peaks[0]])
    assert abs(decay / (zeta * 2 * np.pi * f) - 1) < 0.05, decay
    assert np.abs(x[t > 2.5]).max() < 1e-3 * np.abs(x).max()  # it dies out
    first, state = jiggle_world(bone[:123], parameters, 1 / fps)
    rest, _ = jiggle_world(bone[123:], parameters, 1 / fps, state)
    np.testing.assert_allclose(np.concatenate([first, rest])[:, 0, 0], x, atol=1e-15)


def test_jiggle_of_a_fast_elbow_decays_after_it_stops(tiny_tissue):
    """Both elbows snapped from 0 to 90 deg in 0.2 s, then held for 1.8 s (25 Hz): the jiggle part moves
    the upper arms' soft tissue by a millimetre or more, and after the stop it decays to under 5 % in 1 s."""
    from soma_cli.synthetic.tissue import true_displacements

    body, _, _, tissue = tiny_tissue
    t = np.arange(50) / 25.0
    ramp = np.clip(t / 0.2, 0, 1)
    rotations, transforms = _elbow_motion(body, 90.0 * ramp * ramp * (3 - 2 * ramp))
    truth = true_displacements(tissue, rotations, load=1.0, transforms=transforms)
    wobble = np.linalg.norm(truth.parts["jiggle"], axis=-1).max(axis=1) * 1e3  # mm per frame
    print("jiggle mm per frame", np.round(wobble[:20], 2))
    assert wobble[0] == 0.0 and wobble[:10].max() > 1.0
    assert wobble[t >= 1.2].max() < 0.05 * wobble.max()
    # chunks given the previous chunk's state make the same truth
    head = true_displacements(tissue, rotations[:7], 1.0, transforms[:7])
    tail = true_displacements(tissue, rotations[7:], 1.0, transforms[7:], jiggle_state=head.jiggle_state)
    np.testing.assert_allclose(np.concatenate([head.parts["jiggle"], tail.parts["jiggle"]]),
                               truth.parts["jiggle"], atol=1e-12)
