"""Texture atlas <-> skin mesh: ArUco markers found in the atlas, placed on the surface, merged with manual ones.

Paper section 3.2 and the supplementary's "ArUco Annotation": the suit's markers are detected on the
unwrapped texture atlas T of the bind scan S_bind, each corner is mapped to the triangle of S_bind that
holds it in UV space and to its barycentrics there, and markers the detector misses (UV distortion, seams)
are annotated by hand, corner by corner, possibly on different UV islands; manual annotations are merged
with the detections and every marker must end with exactly four corners.

Conventions (shared with soma_cli.synthetic.suit)
- Atlas of W x H texels; per-face-corner UVs `corner_uv` (F, 3, 2), u right and v up, normalised by W and
  H separately. Atlas pixel (x column, y row) of (u, v): x = u W - 0.5, y = (1 - v) H - 0.5, so integer
  pixels are texel centres, as in OpenCV.
- Charts are seam-split (faces sharing a 3D edge may have different UVs) and some are mirrored (UV
  triangles oriented against their 3D triangles): a marker printed on the suit reads mirrored there.
- A marker is (id, instance): duplicated dictionary ids are told apart by the instance. Its corners are
  in OpenCV order (0 top-left, 1 top-right, 2 bottom-right, 3 bottom-left of the marker image);
  landmark k = 4 m + c in suit order.
- Seen from outside the surface a correctly read marker's corners turn clockwise:
  (c2 - c0) x (c3 - c1) points into the body (see `upright_markers`).

The annotate flow, all pure functions (the command reads and writes the files):

    ids, corners = detect_atlas_markers(image)                        both reading directions
    detected, report = detections_to_markers(ids, corners, corner_uv, W, H, skin, faces, suit...)
    markers, missing, unused = merge_annotations(detected, manual, suit_markers)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from soma_cli.capture.dictionaries import DEFAULT_DICTIONARY, DICTIONARY_SIZES
from soma_cli.errors import InputError
DEFAULT_SNAP_PX = 3.0
# Detected corners beyond a chart border by more than this on the surface are refused (detections_to_markers):
# a corner continued beyond a border loses accuracy with the distance (measured on the synthetic tiny subject:
# benchmarks/results/history-from-docstrings.md); 2 mm is 1.4 px there, well inside the 3 texels of gutter the
# synthetic atlas paints beyond each chart.
DEFAULT_MAX_EXTRAPOLATION_M = 0.002
MAX_LISTED = 10  # problems named one by one in an error message before "and N more"


# ------------------------------------------------------------------------------------------ markers

@dataclass(frozen=True)
class AtlasMarkers:
    """Markers located in the atlas, one row per record.

    ids: (M,) int64 dictionary ids. instances: (M,) int64 instance of the id on the suit (-1 = not known
    yet). corners: (M, 4, 2) float64 atlas pixels (x, y) in OpenCV corner order, NaN = corner not given
    (only in manual, partial records). manual: (M,) bool True for hand-made records.
    Final annotations hold each (id, instance) once with four corners; manual input may hold one
    (id, instance) in several records, each giving some corners (for example one record per UV island).
    """

    ids: np.ndarray
    instances: np.ndarray
    corners: np.ndarray
    manual: np.ndarray

    def __post_init__(self):
        n = len(self.ids)
        if self.instances.shape != (n,) or self.corners.shape != (n, 4, 2) or self.manual.shape != (n,):
            raise ValueError(f"AtlasMarkers: inconsistent shapes ids {self.ids.shape}, instances "
                             f"{self.instances.shape}, corners {self.corners.shape}, manual {self.manual.shape}")

    @classmethod
    def make(cls, ids, instances, corners, manual=False) -> "AtlasMarkers":
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        corners = np.asarray(corners, dtype=np.float64).reshape(len(ids), 4, 2)
        return cls(ids, np.asarray(instances, dtype=np.int64).reshape(-1), corners,
                   np.broadcast_to(np.asarray(manual, dtype=bool), ids.shape).copy())

    @classmethod
    def empty(cls) -> "AtlasMarkers":
        return cls.make(np.zeros(0), np.zeros(0), np.zeros((0, 4, 2)))

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def take(self, rows) -> "AtlasMarkers":
        rows = np.asarray(rows)
        return AtlasMarkers(self.ids[rows], self.instances[rows], self.corners[rows], self.manual[rows])


def marker_label(marker_id, instance) -> str:
    """How a marker is named in messages: 'ID/INSTANCE'."""
    return f"{int(marker_id)}/{int(instance)}"


def listed(labels, limit: int = MAX_LISTED) -> str:
    """'a, b, c and 4 more' for an error message."""
    labels = list(labels)
    head = ", ".join(labels[:limit])
    return head if len(labels) <= limit else f"{head} and {len(labels) - limit} more"


# ---------------------------------------------------------------------------------------- detection

def detector_parameters(inverted: bool = False, atlas_size: tuple[int, int] | None = None,
                        min_side_px: float = 10.0):
    """cv2.aruco.DetectorParameters tuned for markers printed in a texture atlas.

    An atlas is a clean, evenly lit image in which markers are 15-150 texels wide, slightly curved
    (each triangle's UV map is affine, so marker edges are polylines) and stretched by the unwrap.
    OpenCV's defaults are kept (they read every whole marker of the synthetic atlas) except:
    - minMarkerPerimeterRate = 4 min_side_px / max(W, H): OpenCV's default (3% of the larger image
      side) would miss every marker below ~120 texels in a 4096 atlas;
    - perspectiveRemovePixelPerCell 8 (default 4) samples the bits of sheared markers at more points
      before the majority vote (on the synthetic atlas it reads all markers of 3-px cells, against
      10 of 13 with the default);
    - CORNER_REFINE_SUBPIX (cornerSubPix on the grey image) in a window of half-size 0.7 marker cells
      (relativeCornerRefinmentWinSize; OpenCV's 0.3 leaves 1-2 px windows on small markers), at most
      5 px (cornerRefinementWinSize: a larger window reaches the data bits of large markers).
      Measured on the synthetic atlas of tests/test_anatomy.py (markers drawn in 3D, true corners
      known) resampled to 0.2-1x: corner RMS error 0.20-0.24 px for cells of 4.5-15 px, 0.47 px for 3-px cells, against
      0.72 px unrefined and 0.44 px with OpenCV's refinement defaults on 4.5-7-px cells;
    - detectInvertedMarker = `inverted` (white markers on black fabric).
    DICT_4X4_1000 corrects no bit errors (minimum Hamming distance 2): a decoded id is exact or wrong,
    so ids are checked afterwards against the suit (orientation on the surface, expected position).
    """
    import cv2

    params = cv2.aruco.DetectorParameters()
    params.perspectiveRemovePixelPerCell = 8
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.relativeCornerRefinmentWinSize = 0.7
    params.cornerRefinementWinSize = 5
    params.detectInvertedMarker = bool(inverted)
    if atlas_size is not None:
        params.minMarkerPerimeterRate = float(min(4.0 * min_side_px / max(atlas_size), 0.03))
    return params


def detect_atlas_markers(atlas_image: np.ndarray, dictionary: str = DEFAULT_DICTIONARY, inverted: bool = False,
                         mirrored: bool = True, min_side_px: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """ArUco markers in a texture atlas: image (H, W) or (H, W, 3|4) uint8 -> ids (D,) int64,
    corners (D, 4, 2) float64 atlas pixels (x, y), OpenCV corner order of the marker as printed.

    Parameters: `detector_parameters`. With `mirrored` (default) the horizontally flipped atlas is
    searched too, and its corners mapped back (x = W - 1 - x'): markers on mirrored charts read
    correctly only there. Both passes can also produce false reads: a marker seen in the wrong
    direction may decode as another id (about 9% of DICT_4X4_1000 ids have a mirror image that is a
    valid marker, itself or another) with its corners in mirrored order. Such reads are rejected
    where the surface is known (`detections_to_markers`: a true read turns clockwise seen from
    outside, a mirrored one counter-clockwise), so this function returns every read of both passes.
    """
    import cv2

    if dictionary not in DICTIONARY_SIZES:
        raise InputError(f"unknown ArUco dictionary {dictionary!r}; one of {', '.join(sorted(DICTIONARY_SIZES))}")
    image = np.asarray(atlas_image)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if image.ndim != 2 or image.size == 0:
        raise InputError(f"atlas image must be a grey or colour image, got an array of shape {image.shape}")
    if image.dtype != np.uint8:
        raise InputError(f"atlas image must be 8-bit, got {image.dtype}")
    height, width = image.shape
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)),
                                       detector_parameters(inverted, (width, height), min_side_px))
    all_ids, all_corners = [], []
    for flip in (False, True) if mirrored else (False,):
        view = np.ascontiguousarray(image[:, ::-1]) if flip else image
        corners, ids, _ = detector.detectMarkers(view)
        if ids is None or len(ids) == 0:
            continue
        quads = np.stack([np.asarray(c, dtype=np.float64).reshape(4, 2) for c in corners])
        if flip:
            quads[..., 0] = (width - 1) - quads[..., 0]
        all_ids.append(np.asarray(ids, dtype=np.int64).reshape(-1))
        all_corners.append(quads)
    if not all_ids:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 4, 2))
    return np.concatenate(all_ids), np.concatenate(all_corners)


# ------------------------------------------------------------------------------ atlas <-> surface

def uv_to_pixels(uv, width: int, height: int) -> np.ndarray:
    """(..., 2) UV (v up) -> (..., 2) atlas pixels (x, y): x = u W - 0.5, y = (1 - v) H - 0.5."""
    uv = np.asarray(uv, dtype=np.float64)
    return np.stack([uv[..., 0] * width - 0.5, (1.0 - uv[..., 1]) * height - 0.5], axis=-1)


def pixels_to_uv(pixels, width: int, height: int) -> np.ndarray:
    """(..., 2) atlas pixels (x, y) -> (..., 2) UV: the inverse of `uv_to_pixels`."""
    pixels = np.asarray(pixels, dtype=np.float64)
    return np.stack([(pixels[..., 0] + 0.5) / width, 1.0 - (pixels[..., 1] + 0.5) / height], axis=-1)


def barycentrics(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Barycentrics of 2D points in 2D triangles, unclamped (negative outside): (K, 2), (K, 3, 2) -> (K, 3).

    Orientation does not matter (mirrored UV triangles give the same coordinates). Degenerate
    triangles give NaN.
    """
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e1, e2, r = b - a, c - a, points - a
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        w1 = (r[:, 0] * e2[:, 1] - r[:, 1] * e2[:, 0]) / det
        w2 = (e1[:, 0] * r[:, 1] - e1[:, 1] * r[:, 0]) / det
    return np.stack([1.0 - w1 - w2, w1, w2], axis=1)


def closest_barycentrics(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Barycentrics of the point of each triangle closest to each point, in any dimension d.

    points (K, d), triangles (K, 3, d) -> (K, 3) float64, >= 0, summing to 1.
    The Voronoi-region walk of Ericson (Real-Time Collision Detection, 5.1.5): vertex regions, then
    edge regions, then the interior, each test a sign of dot products, so degenerate triangles fall
    into a vertex or edge region instead of dividing by zero.
    """
    p = np.asarray(points, dtype=np.float64)
    a, b, c = (np.asarray(triangles[:, k], dtype=np.float64) for k in range(3))
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    dot = lambda x, y: np.einsum("kd,kd->k", x, y)  # noqa: E731
    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        denom = va + vb + vc
        v_in, w_in = vb / denom, vc / denom
    zero, one = np.zeros_like(d1), np.ones_like(d1)
    conditions = [
        (d1 <= 0) & (d2 <= 0),                           # vertex a
        (d3 >= 0) & (d4 <= d3),                          # vertex b
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),               # edge ab
        (d6 >= 0) & (d5 <= d6),                          # vertex c
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),               # edge ac
        (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0),  # edge bc
    ]
    # each region sets all three coordinates, so a coordinate that is 0 there is exactly 0
    u = np.select(conditions, [one, zero, 1.0 - t_ab, zero, 1.0 - t_ac, zero], default=1.0 - v_in - w_in)
    v = np.select(conditions, [zero, one, t_ab, zero, zero, 1.0 - t_bc], default=v_in)
    w = np.select(conditions, [zero, zero, zero, one, t_ac, t_bc], default=w_in)
    bary = np.stack([u, v, w], axis=1)
    bad = ~np.isfinite(bary).all(axis=1)
    if bad.any():  # a triangle with coincident corners everywhere: its first corner
        bary[bad] = [1.0, 0.0, 0.0]
    return bary


def _face_grid(pixel_tri: np.ndarray, reach: float):
    """Bucket the triangles by the grid cells their boxes (grown by `reach`) touch.

    pixel_tri (F, 3, 2) -> (cell size, grid origin, columns, cell_start (n_cells+1,), faces by cell).
    The cell is about a triangle's size, so a triangle touches a few cells and a cell holds a few
    triangles; every triangle within `reach` of a point is listed in the point's cell.
    """
    valid = np.isfinite(pixel_tri).all(axis=(1, 2))
    faces = np.flatnonzero(valid)
    lo = pixel_tri[faces].min(axis=1) - reach
    hi = pixel_tri[faces].max(axis=1) + reach
    size = float(np.median((hi - lo).max(axis=1))) if len(faces) else 1.0
    cell = max(size, 1.0)
    origin = lo.min(axis=0) if len(faces) else np.zeros(2)
    c0 = np.floor((lo - origin) / cell).astype(np.int64)
    c1 = np.floor((hi - origin) / cell).astype(np.int64)
    columns = int(c1[:, 0].max()) + 1 if len(faces) else 1
    rows = int(c1[:, 1].max()) + 1 if len(faces) else 1
    nx, ny = c1[:, 0] - c0[:, 0] + 1, c1[:, 1] - c0[:, 1] + 1
    counts = nx * ny
    owner = np.repeat(np.arange(len(faces)), counts)
    local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    cx = c0[owner, 0] + local % nx[owner]
    cy = c0[owner, 1] + local // nx[owner]
    cell_id = cy * columns + cx
    order = np.argsort(cell_id, kind="stable")
    cell_start = np.searchsorted(cell_id[order], np.arange(rows * columns + 1))
    return cell, origin, columns, rows, cell_start, faces[owner[order]]


def atlas_points_to_surface(pixels, corner_uv, width: int, height: int, snap_px: float = DEFAULT_SNAP_PX,
                            extrapolate: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The UV triangle holding each atlas point, and the point's barycentrics in it.

    pixels (P, 2) atlas pixels (x, y), NaN allowed; corner_uv (F, 3, 2) -> face (P,) int64 (-1 = none),
    bary (P, 3) float64 (NaN where face is -1).

    1. The triangles, in pixels, are bucketed by the grid cells their boxes grown by `snap_px` touch
       (cells about one triangle wide): an exact stand-in for a face-id raster that never loses a
       triangle smaller than a texel and holds no W x H image.
    2. Each point is tested against the triangles of its cell: a triangle containing it gives its exact
       barycentrics (orientation plays no part, so mirrored charts work as any other). On a shared UV
       edge both triangles contain the point and hold the same surface point; the one the point is
       deepest inside wins (then the lower face index).
    3. A point in no triangle (on a seam, in the padding, a corner cut off by a chart border) snaps to
       the nearest triangle within `snap_px` pixels: the nearest point of that triangle
       (barycentrics >= 0), or with `extrapolate` the point's own barycentrics in it (some negative;
       they continue that triangle's plane beyond its border, see `atlas_corners_to_surface`).
       Farther than `snap_px` from every triangle: face -1.
    """
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    corner_uv = np.asarray(corner_uv, dtype=np.float64)
    if corner_uv.ndim != 3 or corner_uv.shape[1:] != (3, 2):
        raise InputError(f"corner_uv must be (F, 3, 2), got {corner_uv.shape}")
    n_points = len(pixels)
    face_out = np.full(n_points, -1, dtype=np.int64)
    bary_out = np.full((n_points, 3), np.nan)
    tri = uv_to_pixels(corner_uv, width, height)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    area2 = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    tri = np.where((area2 > 1e-12)[:, None, None], tri, np.nan)  # degenerate UV triangles hold nothing
    usable = np.flatnonzero(np.isfinite(pixels).all(axis=1))
    if n_points == 0 or len(usable) == 0 or not np.isfinite(tri).any():
        return face_out, bary_out

    # 1. the grid
    reach = max(float(snap_px), 0.0)
    cell, origin, columns, rows, cell_start, cell_faces = _face_grid(tri, reach)

    # 2. (point, candidate) pairs from each point's cell
    q = pixels[usable]
    cxy = np.floor((q - origin) / cell).astype(np.int64)
    in_grid = (cxy[:, 0] >= 0) & (cxy[:, 0] < columns) & (cxy[:, 1] >= 0) & (cxy[:, 1] < rows)
    cell_id = np.where(in_grid, cxy[:, 1] * columns + cxy[:, 0], 0)
    start = np.where(in_grid, cell_start[cell_id], 0)
    counts = np.where(in_grid, cell_start[cell_id + 1] - start, 0)
    point = np.repeat(np.arange(len(q)), counts)
    candidate = cell_faces[np.repeat(start, counts) + np.arange(int(counts.sum()))
                           - np.repeat(np.cumsum(counts) - counts, counts)]
    # a cell lists every triangle whose grown box touches it: keep those whose box holds the point
    lo, hi = tri.min(axis=1) - reach, tri.max(axis=1) + reach        # NaN rows (degenerate) never match
    near = ((q[point] >= lo[candidate]) & (q[point] <= hi[candidate])).all(axis=1)
    point, candidate = point[near], candidate[near]
    if len(point) == 0:
        return face_out, bary_out
    q_pair, tri_pair = q[point], tri[candidate]
    exact = barycentrics(q_pair, tri_pair)
    depth = exact.min(axis=1)                                     # >= 0 inside
    inside = depth >= 0.0
    nearest = exact.copy()
    outside = np.flatnonzero(~inside)
    nearest[outside] = closest_barycentrics(q_pair[outside], tri_pair[outside])
    distance = np.zeros(len(point))
    distance[outside] = np.linalg.norm(np.einsum("kc,kcd->kd", nearest[outside], tri_pair[outside])
                                       - q_pair[outside], axis=1)

    # 3. best candidate per point: inside first (deepest), else nearest; ties to the lower face index
    order = np.lexsort((candidate, -depth, distance, point))
    first = order[np.r_[True, point[order][1:] != point[order][:-1]]]
    keep = first[distance[first] <= reach]
    rows_out = usable[point[keep]]
    face_out[rows_out] = candidate[keep]
    bary_out[rows_out] = exact[keep] if extrapolate else nearest[keep]
    return face_out, bary_out


def surface_points(vertices, faces, face, bary) -> np.ndarray:
    """Points given as (face, barycentrics) on a mesh: vertices (..., N, 3), faces (F, 3), face (P,),
    bary (P, 3) -> (..., P, 3); NaN where face is -1."""
    vertices = np.asarray(vertices, dtype=np.float64)
    face = np.asarray(face, dtype=np.int64)
    bary = np.asarray(bary, dtype=np.float64)
    tri = np.asarray(faces, dtype=np.int64)[np.maximum(face, 0)]             # (P, 3)
    corners = vertices[..., tri, :]                                          # (..., P, 3, 3)
    out = np.einsum("pk,...pkd->...pd", np.where(face[:, None] >= 0, bary, 0.0), corners)
    out[..., face < 0, :] = np.nan
    return out


def unit_face_normals(vertices, faces) -> np.ndarray:
    """(N, 3), (F, 3) -> (F, 3) unit normals, counter-clockwise corners = outward; zero for degenerate faces."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(cross, axis=1, keepdims=True)
    return np.divide(cross, length, out=np.zeros_like(cross), where=length > 0)


def closest_points_on_mesh(vertices, faces, points) -> tuple[np.ndarray, np.ndarray]:
    """Closest surface point of a triangle mesh to each query point.

    vertices (N, 3), faces (F, 3), points (P, 3) -> face (P,) int64, bary (P, 3) float64 (>= 0, sum 1);
    rows of NaN points get face -1 and NaN barycentrics.
    open3d's RaycastingScene (a BVH, multithreaded, float32) picks the triangle; the barycentrics are
    then recomputed in float64 on that triangle (`closest_barycentrics`), so a point lying on the
    surface comes back exactly, not to float32 precision.
    """
    from soma_cli.runtime.imports import import_open3d

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    face = np.full(len(points), -1, dtype=np.int64)
    bary = np.full((len(points), 3), np.nan)
    valid = np.flatnonzero(np.isfinite(points).all(axis=1))
    if len(valid) == 0 or len(faces) == 0:
        return face, bary
    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)))
    answer = scene.compute_closest_points(o3d.core.Tensor(np.ascontiguousarray(points[valid], dtype=np.float32)))
    face[valid] = answer["primitive_ids"].numpy().astype(np.int64)
    bary[valid] = closest_barycentrics(points[valid], vertices[faces[face[valid]]])
    return face, bary


def atlas_corners_to_surface(corners_px, corner_uv, width: int, height: int, vertices, faces,
                             snap_px: float = DEFAULT_SNAP_PX) -> tuple[np.ndarray, np.ndarray]:
    """Marker corners in the atlas -> their points on the skin mesh, seams included.

    corners_px (M, 4, 2) atlas pixels (NaN = not given), corner_uv (F, 3, 2), vertices (N, 3),
    faces (F, 3) -> face (M, 4) int64 (-1 = off every UV triangle by more than `snap_px`),
    bary (M, 4, 3) float64.

    A corner inside a UV triangle: that triangle and its exact barycentrics (paper 3.2). A corner in
    no triangle but within `snap_px` of one (a marker the detector read on one side of a seam, whose
    corner lies just beyond the chart border, in the padding): the corner continues the nearest
    triangle's affine map beyond its border (its barycentrics there, some negative), which gives a 3D
    point in that triangle's plane near the true corner; the corner is that point's closest point on
    the mesh, which may lie on the other side of the seam. How far that continuation reaches is
    `corner_extrapolation` (the atlas search refuses long ones).
    """
    face, bary, _ = _corners_on_surface(corners_px, corner_uv, width, height, vertices, faces, snap_px)
    return face, bary


def corner_extrapolation(corners_px, corner_uv, width: int, height: int, vertices, faces,
                         snap_px: float = DEFAULT_SNAP_PX) -> np.ndarray:
    """How far each corner lies beyond the border of its UV triangle, on the surface: (M, 4) metres.

    corners_px (M, 4, 2) etc. as `atlas_corners_to_surface` -> the 3D distance, in the plane of the
    nearest UV triangle continued, from the corner's continued point to that triangle: 0 for a corner
    inside a UV triangle, NaN for a corner not given or off every triangle by more than `snap_px`.
    The error of an extrapolated corner grows with this length: beyond a chart border the atlas holds
    only the few texels of gutter the texture was grown by, then padding, so a corner the detector
    finds there is the meeting point of marker edges seen over a short stretch, and the continued
    plane leaves the curved surface.
    """
    return _corners_on_surface(corners_px, corner_uv, width, height, vertices, faces, snap_px)[2]


def _corners_on_surface(corners_px, corner_uv, width, height, vertices, faces, snap_px):
    """`atlas_corners_to_surface` and `corner_extrapolation` in one pass -> face, bary, extrapolation (metres)."""
    corners_px = np.asarray(corners_px, dtype=np.float64)
    if len(np.asarray(corner_uv)) != len(faces):
        raise InputError(f"the atlas UVs cover {len(np.asarray(corner_uv))} faces but the skin mesh has {len(faces)}: "
                         "give the UVs of this mesh")
    shape = corners_px.shape[:-1]
    face, bary = atlas_points_to_surface(corners_px.reshape(-1, 2), corner_uv, width, height, snap_px,
                                         extrapolate=True)
    extrapolation = np.where(face >= 0, 0.0, np.nan)
    outside = np.flatnonzero((face >= 0) & (np.where(face[:, None] >= 0, bary, 0.0).min(axis=1) < 0.0))
    if len(outside):
        beyond = surface_points(vertices, faces, face[outside], bary[outside])
        triangles = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)[face[outside]]]
        border = np.einsum("pk,pkd->pd", closest_barycentrics(beyond, triangles), triangles)
        extrapolation[outside] = np.linalg.norm(beyond - border, axis=1)
        face[outside], bary[outside] = closest_points_on_mesh(vertices, faces, beyond)
    return face.reshape(shape), bary.reshape(*shape, 3), extrapolation.reshape(shape)


def upright_markers(corners_3d, normals) -> np.ndarray:
    """Which markers read the right way round on the surface.

    corners_3d (M, 4, 3) in OpenCV order, normals (M, 3) outward surface normals -> (M,) bool.
    A marker printed on the suit and read in its true corner order turns clockwise seen from outside:
    its diagonal normal (c2 - c0) x (c3 - c1) points into the body. A read of a mirrored image
    (a false read of a marker seen in the wrong direction, or corners clicked in mirrored order)
    turns the other way. NaN corners give False.
    """
    c = np.asarray(corners_3d, dtype=np.float64)
    diagonal_normal = np.cross(c[:, 2] - c[:, 0], c[:, 3] - c[:, 1])
    return np.einsum("md,md->m", diagonal_normal, np.asarray(normals, dtype=np.float64)) < 0.0


# ----------------------------------------------------------------------------------- instances

def assign_instances(ids, centres, suit_ids, suit_instances, suit_positions=None,
                     max_distance: float = np.inf) -> np.ndarray:
    """Which suit marker (instance) each read of an id is.

    ids (D,) read ids, centres (D, k) where the reads are (3D bind-mesh centres in metres, or atlas
    pixels: any space, the same as suit_positions), suit_ids (M,), suit_instances (M,) the suit's
    markers, suit_positions (M, k) their approximate positions (NaN rows allowed) -> instances (D,)
    int64, -1 for a read no suit marker takes.

    For each id, reads and suit markers with that id are matched one to one minimising the summed
    distance (Hungarian assignment); a match farther than `max_distance` is refused, which also drops
    a wrong decode of an id printed elsewhere. An id printed once is matched without positions when
    its position is NaN or none is given. An id printed several times, or read more often than it is
    printed, needs positions (only the nearest reads are kept); without them its reads stay -1 and
    the markers are left for manual annotation.
    """
    from scipy.optimize import linear_sum_assignment

    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    suit_ids = np.asarray(suit_ids, dtype=np.int64).reshape(-1)
    suit_instances = np.asarray(suit_instances, dtype=np.int64).reshape(-1)
    if len(ids) == 0:  # (0, k) centres cannot be reshaped to (0, -1)
        return np.full(0, -1, dtype=np.int64)
    centres = np.asarray(centres, dtype=np.float64).reshape(len(ids), -1)
    if suit_positions is None:
        suit_positions = np.full((len(suit_ids), centres.shape[1]), np.nan)
    suit_positions = np.asarray(suit_positions, dtype=np.float64).reshape(len(suit_ids), -1)
    if suit_positions.shape[1] != centres.shape[1]:
        raise InputError(f"suit positions are {suit_positions.shape[1]}D but the reads' centres are "
                         f"{centres.shape[1]}D: give both in the same space")
    instances = np.full(len(ids), -1, dtype=np.int64)
    if len(ids) == 0 or len(suit_ids) == 0:
        return instances
    order = np.argsort(suit_ids, kind="stable")
    sorted_ids = suit_ids[order]
    lo = np.searchsorted(sorted_ids, ids, side="left")
    hi = np.searchsorted(sorted_ids, ids, side="right")
    printed = hi - lo
    _, read_of, reads_per_id = np.unique(ids, return_inverse=True, return_counts=True)
    read_count = reads_per_id[read_of]

    # 1. the common case without a choice: printed once, read once
    single = np.flatnonzero((printed == 1) & (read_count == 1))
    target = order[lo[single]]
    distance = np.linalg.norm(centres[single] - suit_positions[target], axis=1)
    ok = ~(distance > max_distance)  # NaN distance (no position) accepts
    instances[single[ok]] = suit_instances[target[ok]]

    # 2. every other id: a small assignment problem each
    for marker_id in np.unique(ids[(printed >= 1) & ~((printed == 1) & (read_count == 1))]):
        reads = np.flatnonzero(ids == marker_id)
        targets = order[np.searchsorted(sorted_ids, marker_id, "left"):np.searchsorted(sorted_ids, marker_id, "right")]
        cost = np.linalg.norm(centres[reads][:, None, :] - suit_positions[targets][None, :, :], axis=2)
        if not np.isfinite(suit_positions[targets]).all():
            continue  # several printed, or one read twice, and no position to tell them apart
        cost = np.where(np.isfinite(cost), cost, 0.0)
        r, t = linear_sum_assignment(cost)
        accepted = cost[r, t] <= max_distance
        instances[reads[r[accepted]]] = suit_instances[targets[t[accepted]]]
    return instances


@dataclass(frozen=True)
class DetectionReport:
    """What `detections_to_markers` did with the reads (indices into the detector's output).

    off_surface: reads with a corner farther than snap_px from every UV triangle.
    extrapolated: reads of suit ids, the right way round, with a corner beyond its UV triangle's border
        by more than max_extrapolation_m on the surface (`corner_extrapolation`): seam-cut markers read
        partly in the padding.
    mirrored: reads whose corners turn the wrong way on the surface (false reads of mirrored images).
    unassigned: reads of ids the suit does not have, or that no suit marker of that id took.
    """

    off_surface: np.ndarray
    mirrored: np.ndarray
    unassigned: np.ndarray
    extrapolated: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


def detections_to_markers(ids, corners_px, corner_uv, width: int, height: int, vertices, faces,
                          suit_ids, suit_instances, suit_positions=None, max_distance: float = np.inf,
                          snap_px: float = DEFAULT_SNAP_PX,
                          max_extrapolation_m: float = DEFAULT_MAX_EXTRAPOLATION_M
                          ) -> tuple[AtlasMarkers, DetectionReport]:
    """Detector reads -> detected AtlasMarkers with their instances, false reads removed.

    ids (D,), corners_px (D, 4, 2) from `detect_atlas_markers`; corner_uv (F, 3, 2), width, height the
    atlas; vertices (N, 3), faces (F, 3) the bind skin mesh (metres); suit_ids, suit_instances (M,)
    and suit_positions (M, 3) approximate 3D marker centres on the bind mesh (metres; NaN rows allowed,
    see `assign_instances`).
    1. corners -> surface (`atlas_corners_to_surface`); a read with a corner off every triangle is
       dropped, and so is a read with a corner that lies beyond its UV triangle's border by more than
       `max_extrapolation_m` on the surface (`corner_extrapolation`): such corners come from markers a
       seam cuts, read partly in the atlas padding, whose error grows with the distance continued
       beyond the border (see DEFAULT_MAX_EXTRAPOLATION_M); the marker is then missing, for a
       manual annotation;
    2. reads that turn the wrong way on the surface are dropped (`upright_markers`): this is how the
       mirrored and the direct pass of the detector are reconciled;
    3. instances by position (`assign_instances` on the 3D centres); reads no suit marker takes are
       dropped; two reads left for one (id, instance) cannot happen (the assignment is one to one).
    """
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    corners_px = np.asarray(corners_px, dtype=np.float64).reshape(len(ids), 4, 2)
    face, bary, extrapolation = _corners_on_surface(corners_px, corner_uv, width, height, vertices, faces, snap_px)
    on_surface = (face >= 0).all(axis=1)
    short = on_surface & ~(extrapolation > max_extrapolation_m).any(axis=1)
    points = surface_points(vertices, faces, face.reshape(-1), bary.reshape(-1, 3)).reshape(len(ids), 4, 3)
    normals = unit_face_normals(vertices, faces)[np.maximum(face, 0)].sum(axis=1)
    upright = upright_markers(points, normals)
    good = short & upright
    instances = np.full(len(ids), -1, dtype=np.int64)
    rows = np.flatnonzero(good)
    instances[rows] = assign_instances(ids[rows], points[rows].mean(axis=1), suit_ids, suit_instances,
                                       suit_positions, max_distance)
    kept = np.flatnonzero(instances >= 0)
    # counted as extrapolated: reads that would otherwise be kept (the right way round, an id of the suit)
    extrapolated = on_surface & ~short & upright & np.isin(ids, np.asarray(suit_ids, dtype=np.int64))
    report = DetectionReport(np.flatnonzero(~on_surface), np.flatnonzero(on_surface & ~upright),
                             np.flatnonzero(good & (instances < 0)), np.flatnonzero(extrapolated))
    return AtlasMarkers.make(ids[kept], instances[kept], corners_px[kept], manual=False), report


# -------------------------------------------------------------------------------------- merging

def _key_index(ids, instances, suit_markers) -> np.ndarray:
    """(id, instance) pairs -> row in suit_markers (M, 2), -1 when the suit has no such marker."""
    suit_markers = np.asarray(suit_markers, dtype=np.int64).reshape(-1, 2)
    if len(suit_markers) == 0:
        return np.full(np.shape(ids), -1, dtype=np.int64)
    base = int(max(suit_markers[:, 1].max(initial=0), np.max(instances, initial=0))) + 2
    suit_key = suit_markers[:, 0] * base + suit_markers[:, 1]
    key = np.asarray(ids, dtype=np.int64) * base + np.asarray(instances, dtype=np.int64)
    order = np.argsort(suit_key, kind="stable")
    at = np.clip(np.searchsorted(suit_key[order], key), 0, len(order) - 1)
    found = (suit_key[order][at] == key) & (np.asarray(instances) >= 0)
    return np.where(found, order[at], -1)


def merge_annotations(detected: AtlasMarkers, manual: AtlasMarkers, suit_markers,
                      source: str = "manual annotation") -> tuple[AtlasMarkers, np.ndarray, np.ndarray]:
    """Detections plus manual annotations -> the final markers, in suit order.

    detected: reads with their instances (`detections_to_markers`), four corners each.
    manual: hand-made records; one (id, instance) may span several records, each giving some of the
        corners (NaN for the others), e.g. two corners on one UV island and two on another.
    suit_markers: (M, 2) int (id, instance) of every marker of the suit, in suit order.
    -> markers (AtlasMarkers, suit order, one row per found marker, `manual` set where the manual
       annotation gave it), missing (K, 2) the suit's (id, instance) found neither way, unused (R,)
       rows of `detected` not used (not on the suit, given twice, or replaced by a manual annotation).

    Manual wins: a marker annotated by hand replaces its detection. Every manual (id, instance) must be
    on the suit and end with exactly four corners, each corner given once; otherwise InputError
    listing every offending marker by id/instance (the supplementary's validation).
    Two detections of one (id, instance) are both left unused (the marker is then missing, for the
    user to annotate) rather than one chosen at random.
    """
    suit_markers = np.asarray(suit_markers, dtype=np.int64).reshape(-1, 2)
    n_suit = len(suit_markers)
    if n_suit == 0:
        raise InputError(f"{source}: the suit lists no markers")

    # 1. manual records grouped per suit marker
    problems: list[str] = []
    manual_row = _key_index(manual.ids, manual.instances, suit_markers)
    for r in np.flatnonzero(manual_row < 0):
        label = marker_label(manual.ids[r], manual.instances[r])
        problems.append(f"{label} is not on the suit")
    given = np.isfinite(manual.corners).all(axis=2) & (manual_row >= 0)[:, None]      # (Q, 4)
    half = np.isfinite(manual.corners).any(axis=2) & ~np.isfinite(manual.corners).all(axis=2)
    for r in np.flatnonzero(half.any(axis=1)):
        problems.append(f"{marker_label(manual.ids[r], manual.instances[r])} has a corner with one coordinate")
    count = np.zeros((n_suit, 4), dtype=np.int64)
    rr, cc = np.nonzero(given)
    np.add.at(count, (manual_row[rr], cc), 1)
    manual_corners = np.full((n_suit, 4, 2), np.nan)
    manual_corners[manual_row[rr], cc] = manual.corners[rr, cc]
    annotated = np.zeros(n_suit, dtype=bool)
    annotated[manual_row[manual_row >= 0]] = True
    for m in np.flatnonzero(annotated & (count != 1).any(axis=1)):
        label = marker_label(*suit_markers[m])
        missing_c = np.flatnonzero(count[m] == 0)
        twice = np.flatnonzero(count[m] > 1)
        parts = [f"has {int((count[m] > 0).sum())} corners"]
        if len(missing_c):
            parts.append("lacks corner " + ", ".join(map(str, missing_c)))
        if len(twice):
            parts.append("gives corner " + ", ".join(map(str, twice)) + " more than once")
        problems.append(f"{label} " + " and ".join(parts))
    if problems:
        raise InputError(f"{source}: {len(problems)} bad markers: {listed(problems)}; each marker needs "
                         "exactly 4 corners (0 top-left, 1 top-right, 2 bottom-right, 3 bottom-left), "
                         "each given once, and an (id, instance) of the suit")

    # 2. detections: on the suit, once, not replaced by hand
    detected_row = _key_index(detected.ids, detected.instances, suit_markers)
    complete = np.isfinite(detected.corners).all(axis=(1, 2))
    on_suit = (detected_row >= 0) & complete
    times = np.bincount(detected_row[on_suit], minlength=n_suit)
    use = on_suit & (times[np.maximum(detected_row, 0)] == 1) & ~annotated[np.maximum(detected_row, 0)]
    corners = np.full((n_suit, 4, 2), np.nan)
    corners[detected_row[use]] = detected.corners[use]
    corners[annotated] = manual_corners[annotated]
    found = annotated.copy()
    found[detected_row[use]] = True
    rows = np.flatnonzero(found)
    markers = AtlasMarkers.make(suit_markers[rows, 0], suit_markers[rows, 1], corners[rows], annotated[rows])
    return markers, suit_markers[~found], np.flatnonzero(~use)


def suit_corners(markers: AtlasMarkers, suit_markers) -> np.ndarray:
    """Final markers -> (M, 4, 2) corners in suit order (NaN rows for markers not found).

    InputError when a marker is not on the suit or appears twice."""
    suit_markers = np.asarray(suit_markers, dtype=np.int64).reshape(-1, 2)
    row = _key_index(markers.ids, markers.instances, suit_markers)
    if (row < 0).any():
        bad = [marker_label(markers.ids[r], markers.instances[r]) for r in np.flatnonzero(row < 0)]
        raise InputError(f"annotation: markers {listed(bad)} are not on the suit")
    repeated = np.flatnonzero(np.bincount(row, minlength=len(suit_markers)) > 1)
    if len(repeated):
        raise InputError(f"annotation: markers {listed(marker_label(*suit_markers[m]) for m in repeated)} "
                         "appear more than once")
    out = np.full((len(suit_markers), 4, 2), np.nan)
    out[row] = markers.corners
    return out
