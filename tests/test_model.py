"""SOMA model core: networks, energies (closed forms, zeros, gradients), checkpoints (no unpickling),
training (reproducible, resumable), inference (LBS of the displaced layers, individual muscles), and an
end-to-end fit of a planted pose-dependent bulge on a synthetic limb."""

import json
import math
import pickle

import numpy as np
import pytest
import torch

from soma_cli.body.kinematics import forward_kinematics, rigid_transforms
from soma_cli.body.lbs import pose_features, relative_transforms
from soma_cli.body.rotations import axis_rotation
from soma_cli.errors import InputError
from soma_cli.geometry.mesh_ops import prism_volume, unique_edges
from soma_cli.model import checkpoint, inference, losses, networks, training
from soma_cli.model.losses import LossWeights, SomaObjective

@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny tensors: with 2 threads on a shared 2-core machine, OpenMP's spinning threads make each op ~10x
    slower than with one."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ---------------------------------------------------------------------------------------------------------
# fixtures: a unit square (2 triangles), an icosahedron, and a 3-joint limb


SQUARE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
SQUARE_F = np.array([[0, 1, 2], [0, 2, 3]])  # counter-clockwise seen from +z (the outside)


def vm(x):
    """(B, N, 3) array -> (N, 3, B) float64 tensor (the energies' layout)."""
    return torch.as_tensor(np.ascontiguousarray(np.transpose(np.asarray(x, float), (1, 2, 0))))


def icosahedron():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=0)
    return np.asarray(m.vertices), np.asarray(m.faces)


def tube(n_around, n_along, length, radius):
    phi = 2 * np.pi * np.arange(n_around) / n_around
    x, p = np.meshgrid(np.linspace(0, length, n_along), phi, indexing="ij")
    vertices = np.stack([x.ravel(), radius * np.cos(p).ravel(), radius * np.sin(p).ravel()], 1)
    ring = np.arange(n_along - 1)[:, None] * n_around
    j = np.arange(n_around)[None, :]
    a, b = ring + j, ring + (j + 1) % n_around
    c, d = a + n_around, b + n_around
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return vertices, faces


def limb(n_around=16, n_along=30, n_markers=150, seed=0):
    """A 0.6 m 'arm' along x (radius 5 cm; muscle at 4 cm, bone at 2 cm), joints root / elbow (x = 0.3) /
    wrist (x = 0.55), smooth skin weights, markers at random points of random faces."""
    skin, faces = tube(n_around, n_along, 0.6, 0.05)
    radial = skin[:, 1:] / 0.05
    x = skin[:, 0]
    s1, s2 = 1 / (1 + np.exp(-(x - 0.3) / 0.02)), 1 / (1 + np.exp(-(x - 0.55) / 0.02))
    rng = np.random.default_rng(seed)
    return dict(skin=skin, muscle=np.c_[x, radial * 0.04], bone=np.c_[x, radial * 0.02], faces=faces,
                skin_weights=np.stack([1 - s1, s1 * (1 - s2), s1 * s2], 1),
                marker_face=rng.integers(0, len(faces), n_markers), marker_bary=rng.dirichlet([2, 2, 2], n_markers),
                joint_parents=np.array([-1, 0, 1]), joint_offsets=np.array([[0, 0, 0], [0.3, 0, 0], [0.25, 0, 0]]))


def limb_motion(canonical, n_frames, seed):
    """Random elbow flexion (0-90 deg about z) and wrist roll -> theta, features (T, 18), transforms."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, np.pi / 2, n_frames)
    local = np.tile(np.eye(3), (n_frames, 3, 1, 1))
    local[:, 1] = axis_rotation("Z", theta)
    local[:, 2] = axis_rotation("X", rng.uniform(-0.5, 0.5, n_frames))
    parents, offsets = canonical["joint_parents"], canonical["joint_offsets"]
    world = forward_kinematics(parents, local, offsets)
    bind = forward_kinematics(parents, np.tile(np.eye(3), (3, 1, 1)), offsets)
    return theta, pose_features(local), relative_transforms(world, bind)


def planted_bulge(canonical, theta, amplitude=0.01, sigma=0.04):
    """The truth: radial muscle shortening/thickening on the upper arm growing with sin^2(elbow angle),
    a Ricker profile along the bone (zero integral: volume kept to first order). (T, N, 3) metres."""
    skin = canonical["skin"]
    normal = np.c_[np.zeros(len(skin)), skin[:, 1:] / np.linalg.norm(skin[:, 1:], axis=1, keepdims=True)]
    u = (skin[:, 0] - 0.15) / sigma
    profile = (1 - u ** 2) * np.exp(-u ** 2 / 2)
    return amplitude * np.sin(theta)[:, None, None] ** 2 * (profile[:, None] * normal)[None]


def at_markers(canonical, field):
    corners = canonical["faces"][canonical["marker_face"]]
    return np.einsum("lk,tlkc->tlc", canonical["marker_bary"], field[:, corners])


def limb_residuals(canonical, n_frames, seed, noise=0.0005, missing=0.2):
    theta, features, transforms = limb_motion(canonical, n_frames, seed)
    truth = at_markers(canonical, planted_bulge(canonical, theta))
    rng = np.random.default_rng(seed + 1000)
    mask = rng.random(truth.shape[:2]) > missing
    delta = truth + rng.normal(0, noise, truth.shape)
    delta[~mask] = np.nan
    return features, delta, mask, transforms, truth


def limb_config(canonical, architecture="unet", widths=(32, 64, 64), weights=None, ablation="none"):
    return checkpoint.ModelConfig(architecture, 18, len(canonical["skin"]), ["root", "elbow", "wrist"],
                                  checkpoint.canonical_digest(canonical),
                                  (weights or LossWeights()).to_dict(), ablation, list(widths))


# ---------------------------------------------------------------------------------------------------------
# networks


def test_unet_blocks_skips_and_zero_start():
    net = networks.DisplacementNetwork(207, 50, "unet")
    first = net.encoder1
    assert [type(m) for m in first] == [torch.nn.Linear, torch.nn.BatchNorm1d, torch.nn.GELU, torch.nn.Dropout]
    assert first[3].p == 0.1
    widths = [(b[0].in_features, b[0].out_features) for b in (net.encoder1, net.encoder2, net.bottleneck,
                                                                net.decoder2, net.decoder1)]
    assert widths == [(207, 512), (512, 1024), (1024, 1024), (2048, 1024), (1536, 512)]  # skips concatenated
    assert net.head.weight.shape == (150, 512)
    mlp = networks.DisplacementNetwork(207, 50, "mlp")
    assert [(b[0].in_features) for b in (mlp.decoder2, mlp.decoder1)] == [1024, 1024]
    lin = networks.DisplacementNetwork(207, 50, "linear")
    assert sum(p.numel() for p in lin.parameters()) == 150 * 207 + 150
    model = networks.SomaModel(207, 50)
    d_musc, d_res = model(torch.randn(4, 207))
    assert d_musc.shape == d_res.shape == (4, 50, 3)
    assert torch.count_nonzero(d_musc) == 0 and torch.count_nonzero(d_res) == 0  # starts at LBS
    with pytest.raises(ValueError):
        model(torch.randn(4, 206))


def test_output_layer_layouts_agree_and_training_layout_is_vertex_major():
    head = networks.DisplacementHead(8, 5)
    torch.nn.init.normal_(head.weight)
    torch.nn.init.normal_(head.bias)
    h = torch.randn(3, 8)
    train_out = head.train()(h)
    eval_out = head.eval()(h)
    expected = (h @ head.weight.T + head.bias).view(3, 5, 3)
    torch.testing.assert_close(train_out, expected)
    torch.testing.assert_close(eval_out, expected)
    assert losses.vertex_major(train_out).is_contiguous()
    assert eval_out.is_contiguous()


# ---------------------------------------------------------------------------------------------------------
# energies: closed forms on the unit square


def square_operators():
    laplacian = losses.SparseOperator(losses.umbrella_laplacian(SQUARE_F, 4))
    return laplacian, torch.ones(4, dtype=torch.float64)  # Voronoi masses of the square are all 1/4


def test_square_voronoi_and_edge_weights_by_hand():
    from soma_cli.geometry.mesh_ops import voronoi_areas

    np.testing.assert_allclose(voronoi_areas(SQUARE_V, SQUARE_F), [0.25] * 4)
    edges = unique_edges(SQUARE_F)  # (0,1) (0,2) (0,3) (1,2) (2,3)
    np.testing.assert_allclose(losses.edge_weights(SQUARE_V, SQUARE_F, edges), [1 / 6, 1 / 3, 1 / 6, 1 / 6, 1 / 6])


def test_smoothness_and_biharmonic_by_hand():
    laplacian, mass = square_operators()
    d = np.zeros((1, 4, 3))
    d[0, 1, 2] = 1.0  # lift vertex 1
    # umbrella L D (z): v0 0 - 1/3, v1 1 - 0, v2 0 - 1/3, v3 0 -> E = (1/9 + 1 + 1/9) / 4
    assert math.isclose(float(losses.smoothness_energy(vm(d), laplacian, mass)), 11 / 36, rel_tol=1e-12)
    # L (L D) = (-5/9, 4/3, -5/9, 1/3) -> E = (25/81 + 16/9 + 25/81 + 1/9) / 4
    assert math.isclose(float(losses.biharmonic_energy(vm(d), laplacian, mass)), 203 / 324, rel_tol=1e-12)
    # a mass of 1/2 at vertex 1 doubles its term
    mass2 = torch.tensor([1.0, 0.5, 1.0, 1.0], dtype=torch.float64)
    assert math.isclose(float(losses.smoothness_energy(vm(d), laplacian, mass2)), (2 / 9 + 2) / 4, rel_tol=1e-12)


def test_smoothness_matches_dense_formula_on_irregular_mesh():
    v, f = icosahedron()
    v = v * (1 + 0.3 * np.random.default_rng(0).random((len(v), 1)))
    f = f[:-3]  # open it: irregular valences and boundary vertices
    n = len(v)
    adjacency = np.zeros((n, n))
    for a, b in unique_edges(f):
        adjacency[a, b] = adjacency[b, a] = 1
    valence = adjacency.sum(1)
    dense = np.eye(n) - adjacency / valence[:, None]
    mass = np.random.default_rng(1).uniform(0.5, 2, n)
    d = np.random.default_rng(2).standard_normal((2, n, 3))
    laplacian = losses.SparseOperator(losses.umbrella_laplacian(f, n))
    ld = np.einsum("uv,tvc->tuc", dense, d)
    expected = (np.sum(ld ** 2, axis=2) / mass).sum(1) / n
    got = losses.smoothness_energy(vm(d), laplacian, torch.tensor(mass)).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    lld = np.einsum("uv,tvc->tuc", dense, ld / mass[None, :, None])
    expected_bi = (np.sum(lld ** 2, axis=2) / mass).sum(1) / n
    np.testing.assert_allclose(losses.biharmonic_energy(vm(d), laplacian, torch.tensor(mass)).numpy(), expected_bi,
                               rtol=1e-12)


def test_stretch_by_hand_and_zero_for_rigid_motion():
    edges = unique_edges(SQUARE_F)
    operator = losses.edge_difference(edges, 4)
    rest = torch.tensor(np.linalg.norm(SQUARE_V[edges[:, 0]] - SQUARE_V[edges[:, 1]], axis=1))
    weights = torch.tensor(losses.edge_weights(SQUARE_V, SQUARE_F, edges))
    stretched = SQUARE_V * [2, 1, 1]  # x doubled: edges (0,1), (2,3) 1 -> 2; diagonal sqrt2 -> sqrt5
    expected = 1 / 6 + 1 / 6 + (math.sqrt(5) - math.sqrt(2)) ** 2 / 3
    got = float(losses.stretch_energy(vm(stretched[None]), operator, rest, weights))
    assert math.isclose(got, expected, rel_tol=1e-12)
    rotation = axis_rotation("Y", 0.7) @ axis_rotation("Z", 1.1)
    moved = SQUARE_V @ rotation.T + [3, -2, 1]
    assert float(losses.stretch_energy(vm(moved[None]), operator, rest, weights)) < 1e-28


def test_tangential_by_hand_and_zero_for_normal_motion():
    normals = torch.tensor([[0, 0, 1.0]] * 4, dtype=torch.float64)
    areas = torch.full((4,), 0.25, dtype=torch.float64)
    d = np.zeros((2, 4, 3))
    d[0, 0] = [1, 2, 3]  # tangential part (1, 2, 0): 0.25 * 5
    d[1, :, 2] = [1, -2, 3, 4]  # purely normal
    got = losses.tangential_energy(vm(d), normals, areas).numpy()
    np.testing.assert_allclose(got, [1.25, 0.0], atol=1e-15)


def test_data_energy_by_hand_with_missing_markers():
    interpolation = losses.marker_interpolation(SQUARE_F[[0, 1]], np.array([[0.2, 0.3, 0.5], [1, 0, 0]]), 4)
    rng = np.random.default_rng(3)
    d = rng.standard_normal((3, 4, 3))
    delta = rng.standard_normal((3, 2, 3))
    mask = np.array([[True, True], [False, True], [False, False]])
    delta[1, 0] = np.nan  # missing and masked
    delta[0, 1] = np.nan  # visible by the mask but NaN: not counted
    predicted = np.stack([0.2 * d[:, 0] + 0.3 * d[:, 1] + 0.5 * d[:, 2], d[:, 0]], 1)
    expected = [np.sum((predicted[0, 0] - delta[0, 0]) ** 2), np.sum((predicted[1, 1] - delta[1, 1]) ** 2), 0.0]
    got = losses.data_energy(vm(d), torch.tensor(delta), torch.tensor(mask), interpolation)
    assert torch.isfinite(got).all()
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12)
    # averaging: N_t = 2 in a frame with two visible markers
    full = losses.data_energy(vm(d[:1]), torch.tensor(np.nan_to_num(delta[:1])), torch.ones(1, 2, dtype=torch.bool),
                              interpolation)
    np.testing.assert_allclose(full.numpy(), np.sum((predicted[0] - np.nan_to_num(delta[0])) ** 2) / 2, rtol=1e-12)


def test_prism_volumes_equal_mesh_ops_gauss_legendre():
    rng = np.random.default_rng(4)
    outer = rng.standard_normal((30, 3))
    inner = outer + rng.standard_normal((30, 3)) * 0.3 - [0, 0, 1]
    faces = rng.integers(0, 30, (40, 3))
    outer2 = outer + rng.standard_normal((30, 3)) * 0.1  # a second frame
    got = losses.prism_volumes(vm(np.stack([outer, outer2])), vm(np.stack([inner, inner])),
                               losses.PrismOperators.of(faces, 30)).numpy()  # (F, B)
    np.testing.assert_allclose(got[:, 0], prism_volume(outer[faces], inner[faces]), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(got[:, 1], prism_volume(outer2[faces], inner[faces]), rtol=1e-12, atol=1e-14)


def test_volume_energy_by_hand_zero_cases_and_degenerate_prisms():
    # two prisms under the unit square (thickness 0.5) plus a degenerate one (inner == outer)
    extra = np.array([[5, 5, 0], [6, 5, 0], [5, 6, 0]], float)
    outer = np.r_[SQUARE_V + [0, 0, 0.5], extra]
    inner = np.r_[SQUARE_V, extra]
    faces = np.r_[SQUARE_F, [[4, 5, 6]]]
    kept, rest, eps = losses.rest_prisms(outer, inner, faces)
    assert kept.tolist() == SQUARE_F.tolist()  # the zero-volume prism is not in P*
    np.testing.assert_allclose(rest, [0.25, 0.25])
    assert math.isclose(eps, losses.VOLUME_EPS * 0.25)  # median |Vol0| over all three prisms is 0.25
    prisms, rest_t = losses.PrismOperators.of(kept, 7), torch.tensor(rest)

    def energy(o, i):
        return float(losses.volume_energy(vm(o[None]), vm(i[None]), prisms, rest_t, eps))

    lifted = outer + [0, 0, 0.1]  # each prism 0.25 -> 0.3
    assert math.isclose(energy(lifted, inner), 0.05 ** 2 / (0.25 + eps), rel_tol=1e-12)
    inverted = inner - [0, 0, 0.5]  # outer below inner: -0.25
    assert math.isclose(energy(inverted, inner), 0.5 ** 2 / (0.25 + eps), rel_tol=1e-12)
    rotation = axis_rotation("X", 0.4) @ axis_rotation("Z", -0.3)
    assert energy(outer @ rotation.T + 1, inner @ rotation.T + 1) < 1e-28  # rigid motion of both layers
    assert energy(outer + [0.2, -0.1, 0], inner) < 1e-28  # sheared prisms keep their volume
    empty = losses.PrismOperators.of(np.zeros((0, 3), int), 7)
    assert float(losses.volume_energy(vm(outer[None]), vm(inner[None]), empty, torch.zeros(0), eps)) == 0.0


def test_energies_pass_gradcheck():
    v, f = icosahedron()
    n = len(v)
    rng = np.random.default_rng(5)
    laplacian = losses.SparseOperator(losses.umbrella_laplacian(f, n))
    mass = torch.tensor(rng.uniform(0.5, 1.5, n))
    edges = unique_edges(f)
    edge_op = losses.edge_difference(edges, n)
    rest = torch.tensor(np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1))
    weights = torch.tensor(losses.edge_weights(v, f, edges))
    normals = torch.tensor(v / np.linalg.norm(v, axis=1, keepdims=True))
    areas = torch.tensor(rng.dirichlet(np.ones(n)))
    interpolation = losses.marker_interpolation(f[:5], rng.dirichlet([1, 1, 1], 5), n)
    delta = torch.tensor(rng.standard_normal((2, 5, 3)))
    mask = torch.tensor(rng.random((2, 5)) > 0.3)
    prisms = losses.PrismOperators.of(f, n)
    rest_v = torch.tensor(rng.uniform(0.1, 0.2, len(f)))

    def field():
        return torch.tensor(rng.standard_normal((n, 3, 2)) * 0.1, requires_grad=True)

    bind = torch.tensor(v)[:, :, None]
    checks = {
        "data": lambda d: losses.data_energy(d, delta, mask, interpolation),
        "smooth": lambda d: losses.smoothness_energy(d, laplacian, mass),
        "bi": lambda d: losses.biharmonic_energy(d, laplacian, mass),
        "stretch": lambda d: losses.stretch_energy(bind + d, edge_op, rest, weights),
        "tang": lambda d: losses.tangential_energy(d, normals, areas),
        "vol": lambda d: losses.volume_energy(bind + d, 0.8 * bind, prisms, rest_v, 0.01),
    }
    for name, energy in checks.items():
        assert torch.autograd.gradcheck(energy, (field(),)), name
    # the prism volumes' hand-written gradient, in both layers at once
    assert torch.autograd.gradcheck(lambda o, i: losses.prism_volumes(bind + o, 0.8 * bind + i, prisms),
                                    (field(), field()))


def test_sparse_operator_gradient_of_a_non_symmetric_matrix():
    import scipy.sparse as sp

    matrix = sp.random(6, 5, density=0.5, random_state=0, format="csr")
    operator = losses.SparseOperator(matrix)
    x = torch.randn(5, 3, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(operator, (x,))
    dense = np.einsum("ij,jkl->ikl", matrix.toarray(), x.detach().numpy())
    np.testing.assert_allclose(operator(x).detach().numpy(), dense)


def test_ablation_groups_follow_the_paper():
    w = LossWeights()
    assert losses.ablate(w, "none") == w
    physics = losses.ablate(w, "physics")
    assert physics.bi_muscle == physics.stretch_skin == physics.vol_muscle == physics.vol_skin == 0
    assert physics.smooth_skin == 200 and physics.tang_muscle == 1 and physics.data == 50
    vector = losses.ablate(w, "vector")
    assert vector.smooth_muscle == vector.smooth_skin == vector.tang_muscle == vector.tang_skin == 0
    assert vector.bi_skin == 200 and vector.vol_skin == 1000
    both = losses.ablate(w, "bi-stretch")
    assert (both.bi_muscle, both.bi_skin, both.stretch_muscle, both.stretch_skin, both.vol_skin) == (0, 0, 0, 0, 1000)
    assert losses.ablate(w, "vol").vol_muscle == 0 and losses.ablate(w, "vol").stretch_skin == 1000
    with pytest.raises(ValueError):
        losses.ablate(w, "everything")
    with pytest.raises(ValueError):
        LossWeights.from_dict({"data": -1})
    with pytest.raises(ValueError):
        LossWeights.from_dict({"dat": 1})


def test_objective_zero_where_it_must_be_and_lbs_compression():
    canonical = limb(12, 12, 30)
    objective = SomaObjective(canonical, LossWeights(), dtype=torch.float64)
    n = len(canonical["skin"])
    zero = torch.zeros(2, n, 3, dtype=torch.float64)
    delta = torch.zeros(2, 30, 3, dtype=torch.float64)
    mask = torch.ones(2, 30, dtype=torch.bool)
    identity = torch.eye(4, dtype=torch.float64).expand(2, 3, 4, 4)
    total, terms = objective(zero, zero, delta, mask, identity, compute_all=True)
    assert len(terms) == 12 and all(abs(float(v)) < 1e-20 for v in terms.values()) and float(total) < 1e-20
    # a rigid motion of the whole body keeps every posed prism
    rigid = torch.as_tensor(rigid_transforms(axis_rotation("Y", 0.8), np.array([1.0, 2, 3]))).expand(2, 3, 4, 4)
    _, terms = objective(zero, zero, delta, mask, rigid, compute_all=True)
    assert float(terms["vol_muscle"]) < 1e-20
    # a constant canonical translation of both layers: no Laplacian, no stretch, no canonical volume change
    shift = torch.tensor([0.01, 0.02, -0.01], dtype=torch.float64).expand(2, n, 3)
    _, terms = objective(shift, zero, delta, mask, identity, compute_all=True)
    for name in ("smooth_muscle", "bi_muscle", "stretch_muscle", "stretch_skin", "vol_skin"):
        assert float(terms[name]) < 1e-20, name
    assert float(terms["tang_muscle"]) > 0 and math.isclose(float(terms["data"]), 0.01 ** 2 + 0.02 ** 2 + 0.01 ** 2)
    # elbow flexion: LBS loses posed muscle->bone volume, which E_vol sees
    _, _, transforms = limb_motion(canonical, 2, 0)
    _, terms = objective(zero, zero, delta, mask, torch.as_tensor(transforms), compute_all=True)
    assert float(terms["vol_muscle"]) > 1e-12
    # an unbound landmark (face -1, NaN barycentrics) never counts, whatever its residual
    unbound = dict(canonical, marker_face=np.r_[-1, canonical["marker_face"][1:]],
                   marker_bary=np.r_[[[np.nan] * 3], canonical["marker_bary"][1:]])
    without = dict(canonical, marker_face=canonical["marker_face"][1:], marker_bary=canonical["marker_bary"][1:])
    d = torch.as_tensor(np.random.default_rng(9).normal(0, 0.01, (2, n, 3)))
    target = torch.as_tensor(np.random.default_rng(10).normal(0, 0.01, (2, 30, 3)))
    _, with_unbound = SomaObjective(unbound, LossWeights(), dtype=torch.float64)(d, zero, target, mask, identity)
    _, reference = SomaObjective(without, LossWeights(), dtype=torch.float64)(d, zero, target[:, 1:], mask[:, 1:],
                                                                              identity)
    assert math.isclose(float(with_unbound["data"]), float(reference["data"]), rel_tol=1e-12)
    # skipped energies: only those with weight > 0 unless compute_all
    _, terms = SomaObjective(canonical, losses.ablate(LossWeights(), "physics"))(zero.float(), zero.float(),
                                                                               delta.float(), mask, identity.float())
    assert set(terms) == {"data", "smooth_muscle", "smooth_skin", "tang_muscle", "tang_skin"}


# ---------------------------------------------------------------------------------------------------------
# checkpoints


def small_model_and_config(tmp_path=None):
    canonical = limb(8, 6, 20)
    config = limb_config(canonical, widths=(8, 16, 16))
    model = checkpoint.build_model(config, seed=3)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return canonical, config, model


def test_model_folder_round_trip(tmp_path):
    canonical, config, model = small_model_and_config()
    checkpoint.save_model(tmp_path / "m", model, config)
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["config.json", "weights.safetensors"]
    loaded, config2 = checkpoint.load_model(tmp_path / "m")
    assert config2 == config and not loaded.training
    features = torch.randn(5, 18)
    model.eval()
    for a, b in zip(model(features), loaded(features)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    checkpoint.check_canonical(config2, {k: np.asarray(v, np.float64) for k, v in canonical.items()})
    changed = dict(canonical, skin=canonical["skin"] + [0, 0, 1e-4])
    with pytest.raises(InputError, match="not the one the model was trained on"):
        checkpoint.check_canonical(config2, changed)


class _Exploit:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))  # unpickling would create this file


def test_pickles_and_wrong_shapes_are_refused(tmp_path):
    canonical, config, model = small_model_and_config()
    folder = tmp_path / "m"
    checkpoint.save_model(folder, model, config)
    planted = tmp_path / "pwned"
    (folder / "weights.safetensors").unlink()
    with open(folder / "weights.pt", "wb") as f:
        pickle.dump({"payload": _Exploit(str(planted))}, f)
    with pytest.raises(InputError, match="weights.pt, a pickle-based format"):
        checkpoint.load_model(folder)
    (folder / "weights.pt").rename(folder / "weights.safetensors")
    with pytest.raises(InputError, match="not a readable safetensors file"):
        checkpoint.load_model(folder)
    assert not planted.exists()
    # a valid safetensors file of another model size
    other = limb_config(limb(8, 7, 20), widths=(8, 16, 16))
    checkpoint.save_model(tmp_path / "other", checkpoint.build_model(other), other)
    (tmp_path / "other" / "weights.safetensors").replace(folder / "weights.safetensors")
    with pytest.raises(InputError, match=r"head.weight is \(168, 8\) torch.float32, the config needs \(144, 8\)"):
        checkpoint.load_model(folder)


def test_bad_configs_are_refused(tmp_path):
    canonical, config, model = small_model_and_config()
    folder = tmp_path / "m"
    checkpoint.save_model(folder, model, config)
    data = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text('{"format": "soma-model",\n "n_features": }')
    with pytest.raises(InputError, match=r"config.json:2: not valid JSON"):
        checkpoint.load_model(folder)
    (folder / "config.json").write_text(json.dumps(dict(data, n_features=27)))
    with pytest.raises(InputError, match=r"n_features 27 != 9 x \(3 joints - 1\)"):
        checkpoint.load_model(folder)
    (folder / "config.json").write_text(json.dumps(dict(data, architecture="transformer")))
    with pytest.raises(InputError, match="architecture"):
        checkpoint.load_model(folder)
    with pytest.raises(InputError, match="no such model folder"):
        checkpoint.load_model(tmp_path / "nothing")


def test_canonical_digest_is_dtype_stable_and_content_sensitive():
    canonical = limb(8, 6, 20)
    a = checkpoint.canonical_digest(canonical)
    assert a == checkpoint.canonical_digest({k: np.asarray(v, np.float32) if np.asarray(v).dtype.kind == "f" else v
                                             for k, v in canonical.items()})
    assert a != checkpoint.canonical_digest(dict(canonical, marker_face=canonical["marker_face"][::-1]))
    assert len(a) == 64


# ---------------------------------------------------------------------------------------------------------
# training


def test_epoch_batches_cover_every_frame_once_in_bounded_buffers():
    lengths = [50, 7, 64, 1, 30, 64]
    plan = training.epoch_batches(lengths, 16, 100, np.random.default_rng([0, 2]))
    again = training.epoch_batches(lengths, 16, 100, np.random.default_rng([0, 2]))
    assert all(c1 == c2 and all((x == y).all() for x, y in zip(b1, b2)) for (c1, b1), (c2, b2) in zip(plan, again))
    assert sorted(i for chunks, _ in plan for i in chunks) == list(range(len(lengths)))
    for chunks, batches in plan:
        size = sum(lengths[i] for i in chunks)
        assert size <= 100 or len(chunks) == 1 or size - min(lengths[i] for i in chunks) < 2
        frames = np.concatenate(batches)
        assert sorted(frames) == list(range(size))  # each frame of the buffer exactly once
        assert all(2 <= len(b) <= 17 for b in batches)
    for seed in range(6):  # a one-frame chunk that fits no buffer is merged, never a one-frame batch
        plan = training.epoch_batches([64, 1, 64], 16, 64, np.random.default_rng(seed))
        assert sum(len(b) for _, batches in plan for b in batches) == 129
        assert min(len(b) for _, batches in plan for b in batches) >= 2


def test_evaluate_an_untrained_model_reports_the_lbs_error():
    canonical = limb(8, 8, 24)
    features, delta, mask, transforms, _ = limb_residuals(canonical, 30, 4)
    first = training.InMemoryResiduals(features[:12], delta[:12], mask[:12], transforms[:12], chunk_frames=5)
    second = training.InMemoryResiduals(features[12:], delta[12:], mask[12:], transforms[12:], chunk_frames=7)
    source = training.ChainedResiduals([first, second])
    assert source.chunk_lengths() == [5, 5, 2, 7, 7, 4]
    np.testing.assert_array_equal(source.read_chunk(3).features, features[12:19].astype(np.float32))
    config = limb_config(canonical, widths=(8, 16, 16))
    model = checkpoint.build_model(config)
    result = training.evaluate(model, SomaObjective(canonical, LossWeights()), source, batch_size=8)
    norms = np.linalg.norm(delta, axis=-1)
    assert math.isclose(result["marker_error_mm"], 1000 * norms[mask].mean(), rel_tol=1e-5)
    per_frame = np.nansum(np.where(mask, norms, 0) ** 2, axis=1) / mask.sum(1)
    assert math.isclose(result["data"], per_frame.mean(), rel_tol=1e-4)
    assert math.isclose(result["total"], 50 * result["data"] + 1000 * result["vol_muscle"], rel_tol=1e-4)


def train_limb(tmp_path, epochs, callback=None, resume=False, batch_size=16, weights=None):
    canonical = limb(8, 8, 24)
    features, delta, mask, transforms, _ = limb_residuals(canonical, 70, 7)
    config = limb_config(canonical, widths=(8, 16, 16), weights=weights)
    model = checkpoint.build_model(config, seed=0)
    history = training.train(model, training.InMemoryResiduals(features, delta, mask, transforms, chunk_frames=20),
                             canonical, config, epochs=epochs, batch_size=batch_size, lr=1e-3, seed=5,
                             checkpoint_dir=tmp_path, resume=resume, progress_callback=callback, buffer_frames=40)
    return model, history


def test_resume_gives_the_weights_of_an_uninterrupted_run(tmp_path):
    straight, history = train_limb(tmp_path / "a", 3)
    assert [h["epoch"] for h in history] == [1, 2, 3]
    assert [p.name for p in (tmp_path / "a").iterdir()] == ["epoch-0003"]  # keep_last=1
    assert sorted(p.name for p in (tmp_path / "a" / "epoch-0003").iterdir()) == [
        "optimizer.json", "optimizer.safetensors", "state.json", "weights.safetensors"]

    class Stop(Exception):
        pass

    def interrupt(event):
        if event.kind == "batch" and event.epoch == 2 and event.frames_done > 30:
            raise Stop

    with pytest.raises(Stop):
        train_limb(tmp_path / "b", 3, callback=interrupt)
    assert training.latest_checkpoint(tmp_path / "b").name == "epoch-0002"
    events = []
    resumed, history_b = train_limb(tmp_path / "b", 3, callback=events.append, resume=True)
    assert {e.epoch for e in events} == {2}  # only the missing epoch ran
    assert [h["train"] for h in history_b] == [h["train"] for h in history]
    for (name, a), b in zip(straight.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), name
    epoch_event = events[-1]
    assert epoch_event.kind == "epoch" and epoch_event.frames_done == epoch_event.frames_total == 70
    assert set(epoch_event.terms) == {k for k, v in LossWeights().to_dict().items() if v}  # weight 0: not computed
    with pytest.raises(InputError, match="batch_size differ"):
        train_limb(tmp_path / "b", 4, resume=True, batch_size=8)
    with pytest.raises(InputError, match="loss_weights differ"):
        train_limb(tmp_path / "b", 4, resume=True, weights=losses.ablate(LossWeights(), "vol"))


# ---------------------------------------------------------------------------------------------------------
# inference


def random_model(canonical):
    config = limb_config(canonical, widths=(8, 16, 16))
    model = checkpoint.build_model(config, seed=1)
    with torch.no_grad():
        for net in (model.muscle, model.skin_residual):
            net.head.weight.normal_(0, 1.0)  # millimetres
    return model.eval()


def with_muscles(canonical, n=40, seed=0):
    rng = np.random.default_rng(seed)
    bind_face = rng.integers(0, len(canonical["faces"]), n)
    bary = rng.dirichlet([1, 1, 1], n)
    corners = canonical["muscle"][canonical["faces"][bind_face]]
    u = np.einsum("mk,mkc->mc", bary, corners) * [1, 0.9, 0.9]  # a little beneath the muscle layer
    return dict(canonical, muscle_vertices=u, muscle_bind_face=bind_face, muscle_bind_bary=bary)


def test_predict_is_lbs_of_the_displaced_layers():
    canonical = with_muscles(limb(8, 8, 24))
    model = random_model(canonical)
    _, features, transforms = limb_motion(canonical, 9, 3)
    out = inference.predict(model, features, transforms, canonical, batch_size=4)
    assert set(out) == {"d_musc", "d_res", "skin", "muscle", "bone", "muscles"}
    assert all(v.dtype == np.float32 for v in out.values()) and out["skin"].shape == (9, len(canonical["skin"]), 3)
    with torch.no_grad():
        d_musc, d_res = (x.numpy() for x in model(torch.tensor(features, dtype=torch.float32)))
    assert np.abs(d_musc).max() > 1e-4  # the checks below are not about zeros
    np.testing.assert_allclose(out["d_musc"], d_musc, atol=1e-7)
    from soma_cli.body.lbs import linear_blend_skinning as lbs

    w = canonical["skin_weights"]
    np.testing.assert_allclose(out["skin"], lbs(canonical["skin"] + d_musc + d_res, w, transforms), atol=2e-6)
    np.testing.assert_allclose(out["muscle"], lbs(canonical["muscle"] + d_musc, w, transforms), atol=2e-6)
    np.testing.assert_allclose(out["bone"], lbs(canonical["bone"], w, transforms), atol=2e-6)
    # individual muscles: u~ = u + sum_j b_j D_musc(v_kj), skinned with the bound triangle's weights
    corners = canonical["faces"][canonical["muscle_bind_face"]]
    b = canonical["muscle_bind_bary"]
    carried = canonical["muscle_vertices"] + np.einsum("mk,tmkc->tmc", b, d_musc[:, corners])
    muscle_weights = np.einsum("mk,mkj->mj", b, w[corners])
    np.testing.assert_allclose(out["muscles"], lbs(carried, muscle_weights, transforms), atol=2e-6)
    # identity pose: canonical results, and batching does not matter
    identity = np.tile(np.eye(4), (9, 3, 1, 1))
    still = inference.predict(model, features, identity, canonical, batch_size=9)
    np.testing.assert_allclose(still["skin"], canonical["skin"] + out["d_musc"] + out["d_res"], atol=1e-6)
    np.testing.assert_allclose(still["muscles"], carried, atol=1e-6)
    one_by_one = inference.predict(model, features, transforms, canonical, batch_size=1)
    for k in out:
        np.testing.assert_allclose(one_by_one[k], out[k], atol=1e-6)
    assert inference.predict(model, features[:0], transforms[:0], canonical)["muscles"].shape == (0, 40, 3)


# ---------------------------------------------------------------------------------------------------------
# end to end


def test_training_recovers_a_planted_bulge(capsys):
    """A 480-vertex limb, 150 markers (20% missing, 0.5 mm noise), truth: a pose-driven radial bulge of up to
    1 cm. The paper's loss weights; learning rate 1e-3 (not 1e-4) so a few epochs on 384 frames converge."""
    canonical = limb()
    torch.manual_seed(0)
    train_set = limb_residuals(canonical, 384, 1)
    held_out = limb_residuals(canonical, 128, 2)
    config = limb_config(canonical)
    model = checkpoint.build_model(config, seed=0)
    history = training.train(model, training.InMemoryResiduals(*train_set[:4], chunk_frames=128), canonical, config,
                             epochs=6, batch_size=32, lr=1e-3, seed=0,
                             validation_source=training.InMemoryResiduals(*held_out[:4], chunk_frames=128))
    data = [h["train"]["data"] for h in history]
    validation = [h["validation"]["marker_error_mm"] for h in history]
    out = inference.predict(model, held_out[0], held_out[3], canonical)
    truth = held_out[4]
    predicted = at_markers(canonical, out["d_musc"] + out["d_res"])
    error = np.linalg.norm(predicted - truth, axis=-1)
    size = np.linalg.norm(truth, axis=-1)
    relative = np.linalg.norm(predicted - truth) / np.linalg.norm(truth)
    dynamic = size > 0.003
    with capsys.disabled():
        print(f"\n  E_data per epoch (m^2): {', '.join(f'{d:.3g}' for d in data)}")
        print(f"  held-out marker error vs noisy residuals (mm): {', '.join(f'{v:.3f}' for v in validation)}")
        print(f"  held-out vs truth: mean {error.mean() * 1e3:.3f} mm (LBS {size.mean() * 1e3:.3f} mm), "
              f"relative {relative:.3f}; markers with |truth| > 3 mm: {error[dynamic].mean() * 1e3:.2f} mm "
              f"(LBS {size[dynamic].mean() * 1e3:.2f} mm)")
    assert data[-1] < 0.7 * data[0]
    assert validation[-1] < validation[0]
    assert relative < 0.75  # LBS (zero displacement) is 1.0
    assert error[dynamic].mean() < 0.7 * size[dynamic].mean()
