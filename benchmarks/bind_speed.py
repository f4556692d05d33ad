"""Speed of binding the individual muscles to the muscle layer (`soma bind`, step 4) against two baselines.

    .venv/bin/python benchmarks/bind_speed.py [--points N] [--layer MESH] [--trimesh-points N] [--repeats N]

The paper's sizes: 320,000 individual-muscle vertices bound to their closest triangles of a 47,500-face
muscle layer. The layer is a closed torus grid of 190 x 125 vertices (47,500 faces, tube radius 0.2 m,
triangles of ~7 mm like a scanned body's), or any mesh given with --layer (for example a subject's
layers/muscle_bind.obj). The muscle vertices are points of the layer (random faces and barycentrics)
moved 0-3 cm inwards along the face normal, as individual muscles lie between the bone and the muscle
layer. Methods, each giving (face, barycentrics) per point:

- soma: `soma_cli.anatomy.binding.bind_muscle_vertices` (open3d RaycastingScene closest points, float64
  barycentrics on the chosen triangle, offsets).
- KD-tree: scipy's cKDTree of the face centroids, the K = 16 faces with the nearest centroids as
  candidates, the exact closest point on each (the same Voronoi-region projection), the nearest kept;
  in chunks of 20,000 points. Approximate: the true closest face need not be among the candidates.
- trimesh: `trimesh.proximity.closest_point` (rtree of the triangles, exact), on --trimesh-points points
  only (it is one to two orders of magnitude slower); its full-size time is that subset's time scaled
  linearly, marked "(scaled)".

Each method's time is the best of --repeats runs (trimesh: one run; open3d imported before timing).
Printed: the table of times and points/s, the ratio (baseline time / soma time), and how often each
baseline's closest distance exceeds soma's by more than 1 micrometre (it found a farther point) or falls
below it (soma did). Measured on the 2-core machine of PLATFORM.md (320,000 points, torus): soma 3.8 s,
KD-tree 13.0 s (3.5x), trimesh 114 s scaled (30x); trimesh's point was 1.5-15 um farther than soma's for
0.25% of its points, soma's matching a brute-force search over every triangle.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from soma_cli.anatomy.atlas import closest_barycentrics, surface_points, unit_face_normals
from soma_cli.anatomy.binding import bind_muscle_vertices

KD_CANDIDATES = 16
KD_CHUNK = 20_000
AGREE_M = 1e-6


def torus(n_around: int = 190, n_tube: int = 125, big: float = 0.5, small: float = 0.2):
    """A closed torus grid: (n_around n_tube, 3) vertices, (2 n_around n_tube, 3) faces (190 x 125: 47,500)."""
    u = np.arange(n_around) / n_around * 2 * np.pi
    v = np.arange(n_tube) / n_tube * 2 * np.pi
    U, V = np.meshgrid(u, v, indexing="ij")
    points = np.stack([(big + small * np.cos(V)) * np.cos(U), (big + small * np.cos(V)) * np.sin(U),
                       small * np.sin(V)], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_around), np.arange(n_tube), indexing="ij")
    a, b = i * n_tube + j, ((i + 1) % n_around) * n_tube + j
    c, d = ((i + 1) % n_around) * n_tube + (j + 1) % n_tube, i * n_tube + (j + 1) % n_tube
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return points, faces


def muscle_points(vertices, faces, n_points: int, seed: int = 0) -> np.ndarray:
    """(n_points, 3) points 0-3 cm beneath random points of the layer (along the outward face normal)."""
    rng = np.random.default_rng(seed)
    face = rng.integers(0, len(faces), n_points)
    bary = rng.dirichlet(np.ones(3), n_points)
    depth = rng.uniform(0.0, 0.03, n_points)
    return surface_points(vertices, faces, face, bary) - depth[:, None] * unit_face_normals(vertices, faces)[face]


def kdtree_binding(vertices, faces, points, k: int = KD_CANDIDATES) -> tuple[np.ndarray, np.ndarray]:
    """Baseline: candidates by a KD-tree of face centroids, exact projection on each -> face (P,), bary (P, 3)."""
    from scipy.spatial import cKDTree

    tri = vertices[faces]
    tree = cKDTree(tri.mean(axis=1))
    face = np.empty(len(points), dtype=np.int64)
    bary = np.empty((len(points), 3))
    for start in range(0, len(points), KD_CHUNK):
        chunk = points[start:start + KD_CHUNK]
        _, candidates = tree.query(chunk, k=k, workers=-1)                     # (P, k)
        flat = candidates.reshape(-1)
        repeated = np.repeat(chunk, k, axis=0)
        b = closest_barycentrics(repeated, tri[flat])
        distance = np.linalg.norm(np.einsum("pc,pcd->pd", b, tri[flat]) - repeated, axis=1).reshape(-1, k)
        best = distance.argmin(axis=1)
        rows = np.arange(len(chunk))
        face[start:start + len(chunk)] = candidates[rows, best]
        bary[start:start + len(chunk)] = b.reshape(-1, k, 3)[rows, best]
    return face, bary


def trimesh_binding(vertices, faces, points) -> tuple[np.ndarray, np.ndarray]:
    """Baseline: trimesh.proximity.closest_point (exact, rtree) -> face (P,), bary (P, 3)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    _, _, face = trimesh.proximity.closest_point(mesh, points)
    face = np.asarray(face, dtype=np.int64)
    return face, closest_barycentrics(points, vertices[faces[face]])


def best_time(function, repeats: int):
    seconds, result = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = function()
        seconds = min(seconds, time.perf_counter() - t0)
    return seconds, result


def distances(vertices, faces, points, face, bary) -> np.ndarray:
    return np.linalg.norm(surface_points(vertices, faces, face, bary) - points, axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=320_000, help="individual-muscle vertices (default 320,000)")
    parser.add_argument("--layer", default=None, help="muscle layer mesh (OBJ/PLY); default the 47,500-face torus")
    parser.add_argument("--trimesh-points", type=int, default=10_000,
                        help="points given to trimesh (its time is scaled to --points; 0 skips it)")
    parser.add_argument("--repeats", type=int, default=2, help="runs per method; the best time counts")
    args = parser.parse_args()

    if args.layer is None:
        vertices, faces = torus()
        what = "torus grid 190 x 125"
    else:
        from soma_cli.formats.mesh import read_mesh

        vertices, faces = read_mesh(args.layer)
        vertices, faces = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
        what = args.layer
    points = muscle_points(vertices, faces, args.points)
    print(f"muscle layer: {what}, {len(vertices):,} vertices, {len(faces):,} faces; {len(points):,} muscle vertices")

    from soma_cli.runtime.imports import import_open3d

    import_open3d()  # its import (~1 s) is not binding time
    ours_s, (face, bary, _) = best_time(lambda: bind_muscle_vertices(vertices, faces, points), args.repeats)
    ours_d = distances(vertices, faces, points, face, bary)
    rows = [("soma bind_muscle_vertices", len(points), ours_s, "", None)]

    kd_s, (kd_face, kd_bary) = best_time(lambda: kdtree_binding(vertices, faces, points), args.repeats)
    rows.append((f"KD-tree of centroids, k={KD_CANDIDATES}", len(points), kd_s, "",
                 distances(vertices, faces, points, kd_face, kd_bary)))

    if args.trimesh_points > 0:
        try:
            import trimesh  # noqa: F401
        except ImportError:
            print("trimesh is not installed: its row is skipped")
        else:
            subset = points[:args.trimesh_points]
            tm_s, (tm_face, tm_bary) = best_time(lambda: trimesh_binding(vertices, faces, subset), 1)
            rows.append(("trimesh.proximity.closest_point", len(subset), tm_s * len(points) / len(subset),
                         " (scaled)", distances(vertices, faces, subset, tm_face, tm_bary)))

    print(f"\n{'method':36s} {'points':>9s} {'time for all (s)':>18s} {'points/s':>11s} {'ratio':>7s} "
          f"{'farther':>8s} {'nearer':>8s}")
    for name, n, seconds, note, their_d in rows:
        if their_d is None:
            farther = nearer = "-"
        else:
            ours = ours_d[:len(their_d)]
            farther = f"{np.mean(their_d > ours + AGREE_M):.2%}"
            nearer = f"{np.mean(their_d < ours - AGREE_M):.2%}"
        print(f"{name:36s} {n:>9,d} {seconds:>12.2f}{note:>6s} {len(points) / seconds:>11,.0f} "
              f"{seconds / ours_s:>6.1f}x {farther:>8s} {nearer:>8s}")
    print("\nratio: the method's time over soma's; farther / nearer: points where the method's closest point is "
          f"farther / nearer than soma's by more than {AGREE_M * 1e6:g} um")


if __name__ == "__main__":
    main()
