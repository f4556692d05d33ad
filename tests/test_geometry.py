"""Mesh operators against closed forms and libigl."""

import math

import numpy as np
import pytest

from soma_cli.geometry.mesh_ops import (face_areas, layer_prism_volumes, prism_volume, uniform_laplacian,
                                        unique_edges, vertex_normals, voronoi_areas)


def icosphere(subdiv=2):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdiv)
    return np.asarray(m.vertices), np.asarray(m.faces)


def random_mesh(seed=0):
    v, f = icosphere(2)
    rng = np.random.default_rng(seed)
    return v * (1 + 0.2 * rng.standard_normal((len(v), 1))), f


def test_uniform_laplacian_rows_and_degree():
    v, f = icosphere(1)
    L = uniform_laplacian(f, len(v))
    assert np.allclose(L @ np.ones(len(v)), 0)
    deg = np.bincount(unique_edges(f).ravel(), minlength=len(v))
    assert np.allclose(L.diagonal(), deg)
    x = np.random.default_rng(1).standard_normal(len(v))
    e = unique_edges(f)
    assert np.isclose(x @ (L @ x), np.sum((x[e[:, 0]] - x[e[:, 1]]) ** 2))  # Dirichlet energy identity


def test_voronoi_areas_match_libigl_and_sum_to_area():
    igl = pytest.importorskip("igl")
    v, f = random_mesh(3)
    ours = voronoi_areas(v, f)
    ref = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI).diagonal()
    np.testing.assert_allclose(ours, ref, rtol=1e-10, atol=1e-14)
    assert np.isclose(ours.sum(), face_areas(v, f).sum())


def test_voronoi_obtuse_triangle():
    v = np.array([[0, 0, 0], [4, 0, 0], [2, 0.5, 0]], float)  # obtuse at vertex 2
    a = voronoi_areas(v, np.array([[0, 1, 2]]))
    area = 0.5 * 4 * 0.5
    np.testing.assert_allclose(a, [area / 4, area / 4, area / 2])


def test_vertex_normals_sphere_point_outward():
    v, f = icosphere(2)
    n = vertex_normals(v, f)
    assert np.all(np.einsum("ij,ij->i", n, v / np.linalg.norm(v, axis=1, keepdims=True)) > 0.99)


def test_prism_volume_straight_prism_and_inversion():
    outer = np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1]], float)  # CCW seen from +z (outside)
    inner = outer - [0, 0, 0.3]
    assert np.isclose(prism_volume(outer, inner), 0.5 * 0.3)
    assert np.isclose(prism_volume(outer, outer + [0, 0, 0.3]), -0.5 * 0.3)  # inverted


def test_prism_volume_frustum_exact():
    # similar parallel triangles -> planar side faces: the prism is a frustum (an exact polyhedron)
    outer = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0]], float)
    inner = outer * 0.5 + [0.2, 0.1, -1.5]
    a1, a2, h = 2.0, 0.5, 1.5
    assert np.isclose(prism_volume(outer, inner), h / 3 * (a1 + a2 + math.sqrt(a1 * a2)))


def test_prism_volume_matches_dense_quadrature_on_warped_prisms():
    rng = np.random.default_rng(0)
    outer = rng.standard_normal((50, 3, 3))
    inner = outer + rng.standard_normal((50, 3, 3)) * 0.3 - [0, 0, 1]
    ours = prism_volume(outer, inner)
    # brute force: integrate det J over the reference prism with a fine midpoint rule (vectorised)
    n = 80
    s = (np.arange(n) + 0.5) / n
    u, w = np.meshgrid(s, s, indexing="ij")
    a, b = u.ravel(), ((1 - u) * w).ravel()                    # Duffy map of the unit square onto the triangle
    jac = (1 - u).ravel()                                      # its Jacobian
    x1, x2, x3 = outer[:, None, 0], outer[:, None, 1], outer[:, None, 2]
    x4, x5, x6 = inner[:, None, 0], inner[:, None, 1], inner[:, None, 2]
    dxi = a[:, None] * (x1 - x4) + b[:, None] * (x2 - x5) + (1 - a - b)[:, None] * (x3 - x6)  # (P,Q,3)
    total = np.zeros(50)
    for xi in s:
        da = xi * (x1 - x3) + (1 - xi) * (x4 - x6)
        db = xi * (x2 - x3) + (1 - xi) * (x5 - x6)
        total += ((np.cross(da, db) * dxi).sum(-1) * jac).sum(-1) / n ** 3
    np.testing.assert_allclose(ours, total, rtol=1e-3, atol=1e-5)


def test_prism_volumes_of_offset_sphere_sum_to_shell_volume():
    v, f = icosphere(4)
    vols = layer_prism_volumes(v, 0.9 * v, f)
    assert (vols > 0).all()
    shell = 4 / 3 * math.pi * (1 - 0.9 ** 3)
    assert abs(vols.sum() - shell) / shell < 0.01  # polyhedral approximation of the sphere


def test_layer_prism_volumes_arrays_match_the_corner_rule_and_torch():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(5)
    faces = rng.integers(0, 40, (70, 3))
    outer = rng.standard_normal((4, 40, 3))            # a batch of frames: (T, N, 3)
    inner = outer + 0.2 * rng.standard_normal((4, 40, 3)) - [0, 0, 0.5]
    expected = prism_volume(outer[:, faces], inner[:, faces])
    np.testing.assert_allclose(layer_prism_volumes(outer, inner, faces), expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(layer_prism_volumes(outer[0], inner[0], faces), expected[0], rtol=1e-12, atol=1e-15)
    on_torch = layer_prism_volumes(torch.from_numpy(outer), torch.from_numpy(inner), torch.from_numpy(faces))
    np.testing.assert_allclose(on_torch.numpy(), expected, rtol=1e-12, atol=1e-15)


def test_prism_volume_torch_matches_numpy_and_has_gradient():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(2)
    outer = rng.standard_normal((5, 3, 3))
    inner = outer - [0, 0, 0.5]
    t_out = torch.tensor(outer, requires_grad=True)
    t_in = torch.tensor(inner, requires_grad=True)
    np.testing.assert_allclose(prism_volume(t_out, t_in).detach().numpy(), prism_volume(outer, inner), rtol=1e-12)
    assert torch.autograd.gradcheck(lambda a, b: prism_volume(a, b), (t_out, t_in))
    np.testing.assert_allclose(face_areas(torch.tensor(outer.reshape(15, 3)), np.arange(15).reshape(5, 3)).numpy(),
                               face_areas(outer.reshape(15, 3), np.arange(15).reshape(5, 3)))
