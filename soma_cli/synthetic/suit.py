"""The synthetic ArUco marker suit: UV atlas, marker layout, texture drawn in 3D, true corners.

Pipeline (DESIGN.md section 7), all pure functions on arrays:

    atlas  = make_atlas(vertices, faces)                      xatlas charts, per-face-corner UVs
    raster = rasterize_atlas(atlas)                           texel -> owning face (+ gutter)
    layout = place_markers(vertices, faces, n, side_m, allowed=mask)
    image, straddles = draw_markers(vertices, faces, atlas, layout, raster)
    corner_face, corner_bary = marker_corners(vertices, faces, layout)
    suit = suit_description(layout, atlas, "suit_atlas.png")     # -> formats.suit.save_suit

Conventions
- UVs: u right, v up, normalised by the atlas width and height separately (xatlas atlases are not
  square). Atlas pixel of (u, v): x = u W - 0.5 (column), y = (1 - v) H - 0.5 (row); integer
  (x, y) are texel centres, as in OpenCV.
- A marker of side `s` is the black square the detector reports (6 x 6 cells for DICT_4X4: 4 data
  bits + a 1-cell black border); it is printed inside a white quiet zone of `QUIET_ZONE_CELLS` cells,
  so the printed square has side s * (6 + 2) / 6. The fabric around it is mid-grey or coloured.
- Marker frame: centre c on the surface, unit normal n (outward), `axis_right` (image column
  direction) and `axis_down` (image row direction) with axis_down = axis_right x n, so that seen from
  outside (looking along -n) the marker reads like the generated image, not mirrored.
- Corner order: OpenCV's, top-left, top-right, bottom-right, bottom-left of the marker image, at
  plane coordinates (a, b) = (-s/2, -s/2), (s/2, -s/2), (s/2, s/2), (-s/2, s/2) along
  (axis_right, axis_down). Landmark k = 4 * marker + corner.

Drawing is done in 3D (never by pasting squares into UV space, which seams cut and mirrored charts
flip): every texel near a marker is mapped to its face and barycentrics, then to a 3D point, which is
projected orthogonally onto the marker's plane; the plane coordinates sample the marker bitmap. The
true corners are the surface points whose orthogonal projection is the planar corner (the exact
inverse of the drawing map), kept as (face, barycentrics) so they follow any deformation of the mesh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from soma_cli.errors import ComputeError, InputError

DICTIONARY = "DICT_4X4_1000"
DICTIONARY_SIZE = 1000
MARKER_BITS = 4                      # data bits per side of a DICT_4X4 marker
MARKER_CELLS = MARKER_BITS + 2       # with the 1-cell black border: the detected square
QUIET_ZONE_CELLS = 1                 # white cells printed around the black square
PRINTED_CELLS = MARKER_CELLS + 2 * QUIET_ZONE_CELLS
CORNER_PLANE = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])  # x side, OpenCV order


# --------------------------------------------------------------------------------------------- atlas

@dataclass(frozen=True)
class Atlas:
    """A UV atlas of a triangle mesh, per face.

    width, height: atlas size in texels.
    face_uv: (F, 3, 2) float64 UV of each face corner (u right, v up, in [0, 1]).
    atlas_uv: (A, 2) float64 UV of the seam-split atlas vertices.
    atlas_faces: (F, 3) int64 faces indexing atlas_uv (same face order as the input mesh).
    atlas_to_vertex: (A,) int64 original mesh vertex of each atlas vertex.
    chart: (F,) int32 chart index of each face, 0..n_charts-1.
    chart_mirrored: (C,) bool a chart whose UV triangles have the opposite orientation to their 3D
        triangles (negative signed UV area for counter-clockwise, outward-facing faces): a picture
        drawn the right way round on the surface appears mirrored in the atlas image there.
    """

    width: int
    height: int
    face_uv: np.ndarray
    atlas_uv: np.ndarray
    atlas_faces: np.ndarray
    atlas_to_vertex: np.ndarray
    chart: np.ndarray
    chart_mirrored: np.ndarray

    @property
    def n_charts(self) -> int:
        return int(self.chart_mirrored.shape[0])

    @property
    def face_mirrored(self) -> np.ndarray:
        """(F,) bool: the face lies on a mirrored chart."""
        return self.chart_mirrored[self.chart]

    def face_pixels(self) -> np.ndarray:
        """(F, 3, 2) float64 atlas pixel coordinates (x column, y row) of each face corner."""
        return uv_to_pixels(self.face_uv, self.width, self.height)


def uv_to_pixels(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(..., 2) UV (v up) -> (..., 2) atlas pixel coordinates (x, y): x = uW - 0.5, y = (1-v)H - 0.5."""
    uv = np.asarray(uv, dtype=np.float64)
    return np.stack([uv[..., 0] * width - 0.5, (1.0 - uv[..., 1]) * height - 0.5], axis=-1)


def atlas_pixels(atlas: Atlas, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Atlas pixel coordinates of surface points given as (face, barycentrics).

    face: (...,) int, bary: (..., 3) -> (..., 2) float64 (x column, y row).
    """
    corners = atlas.face_pixels()[np.asarray(face)]          # (..., 3, 2)
    return np.einsum("...k,...kd->...d", np.asarray(bary, dtype=np.float64), corners)


def make_atlas(vertices: np.ndarray, faces: np.ndarray, resolution: int = 4096, padding: int = 8,
               chart_options: dict | None = None) -> Atlas:
    """UV-unwrap a triangle mesh with xatlas.

    vertices: (N, 3) float, faces: (F, 3) int -> Atlas.

    xatlas (Atlas.generate) cuts the surface into charts, flattens each (LSCM, or orthogonal
    projection for near-planar ones) and packs them with `padding` texels between charts.
    `resolution` bounds the longer side of the atlas: xatlas reads it as a texel-density target and
    its packed atlas can come out up to ~2x larger, in which case the same charts are repacked at the
    density that fits (its shape stays xatlas's, so width != height in general).
    `chart_options`: attributes of xatlas.ChartOptions (e.g. {"max_cost": 4.0}).
    Charts are the connected components of faces sharing atlas vertices; a chart is `mirrored` when
    the summed signed area of its UV triangles is negative.
    """
    import xatlas

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"make_atlas: need vertices (N, 3) and faces (F, 3), got {vertices.shape} and {faces.shape}")
    if resolution < 64 or padding < 0:
        raise InputError(f"make_atlas: resolution {resolution} must be >= 64 and padding {padding} >= 0")

    options = xatlas.ChartOptions()
    for name, value in (chart_options or {}).items():
        if not hasattr(options, name):
            raise InputError(f"make_atlas: xatlas.ChartOptions has no option {name!r}")
        setattr(options, name, value)
    pack = xatlas.PackOptions()
    pack.resolution = int(resolution)
    pack.padding = int(padding)
    packer = xatlas.Atlas()
    packer.add_mesh(vertices.astype(np.float32), faces.astype(np.uint32))
    packer.generate(options, pack)
    vmapping, indices, uv = packer[0]
    width, height = int(packer.width), int(packer.height)

    # 1. Repack the same charts when xatlas overshot the requested size.
    shrink = 0.98 * resolution / max(width, height)
    for _ in range(6):
        if max(width, height) <= resolution:
            break
        repacker = xatlas.Atlas()
        repacker.add_uv_mesh((uv * [width, height]).astype(np.float32), indices)
        repack = xatlas.PackOptions()
        repack.padding = int(padding)
        repack.texels_per_unit = float(shrink)
        repacker.generate(xatlas.ChartOptions(), repack)
        uv_map, new_indices, new_uv = repacker[0]
        if repacker.atlas_count != 1 or not np.array_equal(new_indices, indices) \
                or not np.array_equal(uv_map, np.arange(len(uv))):
            raise ComputeError("make_atlas: xatlas changed the chart topology while repacking")
        width, height, uv = int(repacker.width), int(repacker.height), new_uv
        shrink *= 0.95
    if max(width, height) > resolution:
        raise ComputeError(f"make_atlas: could not pack the charts into {resolution} texels")

    # 2. Per-face records, checked against the input topology (xatlas keeps the face order).
    atlas_faces = indices.astype(np.int64)
    atlas_to_vertex = vmapping.astype(np.int64)
    if atlas_faces.shape != faces.shape or not np.array_equal(atlas_to_vertex[atlas_faces], faces):
        raise ComputeError("make_atlas: xatlas returned faces that do not match the input mesh")
    atlas_uv = uv.astype(np.float64)
    face_uv = atlas_uv[atlas_faces]

    # 3. Charts (connected components through shared atlas vertices) and their orientation.
    chart = _face_components(atlas_faces, len(atlas_uv))
    e1 = face_uv[:, 1] - face_uv[:, 0]
    e2 = face_uv[:, 2] - face_uv[:, 0]
    signed_area = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) * width * height
    n_charts = int(chart.max()) + 1 if len(chart) else 0
    chart_mirrored = np.bincount(chart, weights=signed_area, minlength=n_charts) < 0
    return Atlas(width, height, face_uv, atlas_uv, atlas_faces, atlas_to_vertex, chart, chart_mirrored)


def _face_components(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(F, 3) faces -> (F,) int32 connected-component label, components linked by shared vertices."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n_faces = len(faces)
    rows = np.repeat(np.arange(n_faces), 3)
    incidence = coo_matrix((np.ones(3 * n_faces), (rows, faces.ravel())), shape=(n_faces, n_vertices)).tocsr()
    adjacency = incidence @ incidence.T
    _, labels = connected_components(adjacency, directed=False)
    return labels.astype(np.int32)


@dataclass(frozen=True)
class AtlasRaster:
    """Which face owns each texel.

    face: (H, W) int32 face index owning the texel, -1 for none. Texels in the padding within
        `gutter` texels of a chart are given to a face of that chart (its values extrapolate the face),
        so bilinear texture lookups at chart borders do not bleed the background in.
    inside: (H, W) bool the texel centre lies inside its face's UV triangle (not a gutter texel).
    """

    face: np.ndarray
    inside: np.ndarray


def rasterize_atlas(atlas: Atlas, gutter: int | None = None) -> AtlasRaster:
    """Rasterise the atlas' UV triangles: (H, W) face index per texel.

    Each triangle is filled with cv2.fillConvexPoly at 1/256-texel vertex precision (texels whose
    centre is inside, plus OpenCV's boundary texels; a texel on a shared edge goes to either face,
    which hold the same 3D point there). `gutter` (default padding-safe 3 texels) grows the charts
    into the empty padding by repeated 3x3 dilation of the face index.
    """
    import cv2

    gutter = 3 if gutter is None else int(gutter)
    face_map = np.full((atlas.height, atlas.width), -1, dtype=np.int32)
    points = np.round(atlas.face_pixels() * 256.0).astype(np.int32)
    for index in range(len(points)):
        cv2.fillConvexPoly(face_map, points[index], index, lineType=cv2.LINE_8, shift=8)
    inside = face_map >= 0
    if gutter > 0:
        # dilate works on float32, exact for face indices below 2**24
        grown = (face_map + 1).astype(np.float32)
        kernel = np.ones((3, 3), np.uint8)
        for _ in range(gutter):
            dilated = cv2.dilate(grown, kernel)
            grown = np.where(grown > 0, grown, dilated)
        face_map = grown.astype(np.int32) - 1
    return AtlasRaster(face_map, inside)


# --------------------------------------------------------------------------------------- placement

@dataclass(frozen=True)
class MarkerLayout:
    """Markers on the surface, in suit order (marker index = position).

    ids, instances: (M,) int32 dictionary id and instance (`duplicate_instances`; up to 2,000 markers
        id = k mod 1000, instance = k // 1000).
    face: (M,) int64, bary: (M, 3) float64 the marker centre on the surface.
    normal, axis_right, axis_down: (M, 3) float64 the marker's plane frame at rest
        (axis_down = axis_right x normal).
    side_m: float black-square side in metres.
    """

    ids: np.ndarray
    instances: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    normal: np.ndarray
    axis_right: np.ndarray
    axis_down: np.ndarray
    side_m: float

    @property
    def n_markers(self) -> int:
        return int(self.ids.shape[0])

    def centres(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(M, 3) marker centres on the mesh with these vertex positions."""
        return np.einsum("mk,mkd->md", self.bary, np.asarray(vertices, dtype=np.float64)[faces[self.face]])

    @property
    def printed_half_side(self) -> float:
        """Half side of the printed square (black square + quiet zone), metres."""
        return 0.5 * self.side_m * PRINTED_CELLS / MARKER_CELLS


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3), (F, 3) -> unit face normals (F, 3) (counter-clockwise = outward) and face areas (F,)."""
    tri = np.asarray(vertices, dtype=np.float64)[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    return cross / np.maximum(double_area, 1e-30)[:, None], 0.5 * double_area


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n_samples: int,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform random points on a triangle mesh: -> face (S,) int64, bary (S, 3) float64."""
    _, area = face_normals(vertices, faces)
    face = rng.choice(len(faces), size=n_samples, p=area / area.sum())
    r1, r2 = rng.random(n_samples), rng.random(n_samples)
    s1 = np.sqrt(r1)
    bary = np.stack([1.0 - s1, s1 * (1.0 - r2), s1 * r2], axis=1)
    return face.astype(np.int64), bary


BACK_OF_HEAD_COSINE = -0.2
"""A head vertex is on the back of the head (covered by the suit's hood) when its normal points backwards,
against the body's facing direction, by more than this cosine: the hood leaves the face, the ears' front
and the sides in front of them bare."""


def suit_coverage(vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray, joint_names, bare_joints,
                  *, head_joints=(), forward=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Which vertices the suit covers: (N, 3) rest vertices, (F, 3) faces, (N, J) skin weights, the J joint
    names, the joints whose skin stays bare -> (N,) bool covered (place_markers' `allowed`).

    A vertex driven mostly (weight > 0.5) by the bare joints is bare (a flat square cannot lie on hands,
    feet or a face). head_joints (a subset of bare_joints, e.g. Head and Neck1): of their skin, the back
    of the head is covered all the same, as by a hood: the vertices whose area-weighted normal turns
    away from `forward` (the way the body faces) by more than BACK_OF_HEAD_COSINE."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    names = list(joint_names)
    unknown = [j for j in (*bare_joints, *head_joints) if j not in names]
    if unknown:
        raise InputError(f"suit_coverage: the skeleton has no joint {', '.join(map(repr, unknown))}")
    weights = np.asarray(weights, dtype=np.float64)
    bare = weights[:, [names.index(j) for j in bare_joints]].sum(axis=1) > 0.5
    if not head_joints:
        return ~bare
    head = weights[:, [names.index(j) for j in head_joints]].sum(axis=1) > 0.5
    normals, area = face_normals(vertices, faces)
    vertex_normal = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(vertex_normal, faces[:, corner], normals * area[:, None])
    vertex_normal /= np.maximum(np.linalg.norm(vertex_normal, axis=1, keepdims=True), 1e-30)
    forward = np.asarray(forward, dtype=np.float64) / np.linalg.norm(forward)
    back_of_head = head & (vertex_normal @ forward < BACK_OF_HEAD_COSINE)
    return ~bare | back_of_head


def place_markers(vertices: np.ndarray, faces: np.ndarray, n_markers: int, side_m: float,
                  allowed: np.ndarray | None = None, orientation: str = "random",
                  up: tuple[float, float, float] = (0.0, 1.0, 0.0), gap_m: float | None = None,
                  max_normal_angle_deg: float = 35.0, seed: int = 0) -> MarkerLayout:
    """Spread `n_markers` square markers of black side `side_m` over the surface.

    vertices: (N, 3) metres, faces: (F, 3), allowed: (N,) bool (False = no marker may touch this
    vertex's faces, e.g. hands, face, feet), -> MarkerLayout in suit order.

    1. Surface samples, area-uniform, dense enough for ~40 inside each marker's footprint (the disk
       of radius r = the printed square's half diagonal). Faces touching a disallowed vertex or an
       open boundary are disallowed.
    2. A sample can be a marker centre when every sample in its footprint lies on an allowed face
       and has a normal within `max_normal_angle_deg` of the footprint's mean normal: a flat square
       cannot lie on high curvature, and a second sheet of skin (the torso under an arm) inside the
       footprint has a far-off normal.
    3. Farthest-point sampling over the eligible samples (Euclidean in 3D, never more than the
       distance along the surface): a Poisson-disk set whose radius is the last pick's distance.
       That radius must be at least 2r + gap (default gap: one cell; printed squares never overlap, whatever their
       orientations); otherwise InputError says how many markers fit.
    4. Ids: the first 1000 picks (already spread over the whole body) take ids 0..999 as instance 0;
       the further picks are instances 1, 2, ... of as few ids as can hold them (`duplicate_instances`),
       their ids chosen by a linear assignment that minimises the summed inverse distance to the earlier
       markers of the same id, so that duplicates lie far apart. Markers are then listed by (instance,
       id) (up to 2,000 markers: index = 1000*instance + id).
    5. Orientation in the tangent plane: "random" (uniform angle) or "aligned" (the marker image's
       up along `up` projected onto the tangent plane, +Z where the normal is near `up`).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if n_markers < 1:
        raise InputError(f"place_markers: need at least 1 marker, got {n_markers}")
    if not np.isfinite(side_m) or side_m <= 0:
        raise InputError(f"place_markers: marker side must be a positive length in metres, got {side_m}")
    if orientation not in ("random", "aligned"):
        raise InputError(f"place_markers: orientation must be 'random' or 'aligned', got {orientation!r}")
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    half = 0.5 * side_m * PRINTED_CELLS / MARKER_CELLS
    radius = half * np.sqrt(2.0)
    gap = side_m / MARKER_CELLS if gap_m is None else float(gap_m)
    spacing = 2.0 * radius + gap

    # 1. samples and allowed faces
    normals, area = face_normals(vertices, faces)
    face_allowed = np.ones(len(faces), dtype=bool)
    if allowed is not None:
        allowed = np.asarray(allowed, dtype=bool)
        if allowed.shape != (len(vertices),):
            raise InputError(f"place_markers: allowed mask must be ({len(vertices)},), got {allowed.shape}")
        face_allowed &= allowed[faces].all(axis=1)
    face_allowed &= ~_boundary_vertex_mask(faces, len(vertices))[faces].any(axis=1)
    n_samples = int(np.clip(40.0 * area.sum() / (np.pi * radius ** 2), 20_000, 600_000))
    sample_face, sample_bary = sample_surface(vertices, faces, n_samples, rng)
    sample_point = np.einsum("sk,skd->sd", sample_bary, vertices[faces[sample_face]])
    sample_normal = normals[sample_face]
    tree = cKDTree(sample_point)

    # 2. eligibility of candidate centres (a random subset of the allowed samples, ~20 per marker)
    candidates = np.flatnonzero(face_allowed[sample_face])
    if len(candidates) == 0:
        raise InputError("place_markers: the allowed mask leaves no surface for markers")
    n_candidates = min(len(candidates), max(20 * n_markers, 20_000))
    candidates = np.sort(rng.choice(candidates, size=n_candidates, replace=False))
    # up to 96 neighbours within the footprint (about 40 expected there): a fixed-width table
    _, neighbours = tree.query(sample_point[candidates], k=96, distance_upper_bound=radius)
    present = neighbours < n_samples
    neighbours = np.where(present, neighbours, 0)
    neighbour_normal = np.where(present[..., None], sample_normal[neighbours], 0.0)     # (C, 96, 3)
    mean_normal = neighbour_normal.sum(axis=1)
    mean_normal /= np.maximum(np.linalg.norm(mean_normal, axis=1), 1e-30)[:, None]
    cos_dev = np.einsum("ckd,cd->ck", neighbour_normal, mean_normal)
    flat_enough = np.where(present, cos_dev >= np.cos(np.radians(max_normal_angle_deg)), True).all(axis=1)
    on_allowed = np.where(present, face_allowed[sample_face[neighbours]], True).all(axis=1)
    ok = flat_enough & on_allowed
    eligible = candidates[ok]
    eligible_normal = mean_normal[ok]
    if len(eligible) == 0:
        raise InputError(f"place_markers: no surface is flat enough for a {side_m} m marker "
                         f"(normals within {max_normal_angle_deg} deg over {radius:.3f} m); use smaller markers")

    # 3. farthest-point sampling, stopped as soon as the next pick would be closer than `spacing`
    points = sample_point[eligible].astype(np.float32)
    order = [int(rng.integers(len(eligible)))]
    nearest = np.full(len(eligible), np.inf, dtype=np.float32)
    spacing_sq = np.float32(spacing ** 2)
    while len(order) < n_markers:
        offset = points - points[order[-1]]
        np.minimum(nearest, np.einsum("pd,pd->p", offset, offset), out=nearest)
        pick = int(np.argmax(nearest))
        if nearest[pick] < spacing_sq:
            break
        order.append(pick)
    if len(order) < n_markers:
        raise InputError(f"place_markers: {n_markers} markers of {side_m} m do not fit on the allowed surface "
                         f"(about {len(order)} fit at {spacing:.3f} m spacing); use fewer or smaller markers")
    order = np.asarray(order, dtype=np.int64)
    chosen = eligible[order]
    chosen_normal = eligible_normal[order]
    chosen_point = sample_point[chosen]

    # 4. ids and instances
    ids = np.empty(n_markers, dtype=np.int32)
    instances = duplicate_instances(n_markers)
    ids[:min(n_markers, DICTIONARY_SIZE)] = np.arange(min(n_markers, DICTIONARY_SIZE))
    ids = _assign_duplicate_ids(chosen_point, ids, instances)
    suit_order = np.lexsort((ids, instances))

    # 5. frames
    normal = chosen_normal[suit_order]
    if orientation == "aligned":
        angle = np.zeros(n_markers)
    else:
        angle = rng.uniform(0.0, 2.0 * np.pi, n_markers)[suit_order]
    axis_right, axis_down = _tangent_frames(normal, np.asarray(up, dtype=np.float64), angle)
    return MarkerLayout(ids[suit_order], instances[suit_order], sample_face[chosen][suit_order],
                        sample_bary[chosen][suit_order], normal, axis_right, axis_down, float(side_m))


def duplicate_instances(n_markers: int) -> np.ndarray:
    """(n_markers,) int32 instance of each pick of `place_markers`, in pick order: 0 for the first 1000
    (every id once), then blocks of instance 1, 2, ..., k-1 (k = ceil(n / 1000) copies at most) of the
    fewest ids that hold the rest: b = ceil((n - 1000) / (k - 1)) ids (0..b-1) printed k times, the
    other 1000 - b once. Triangulation tells the copies of an id apart through the nearby markers whose id
    is printed once (soma triangulate --canonical), so as many ids as possible stay unique: 2,310 markers
    are 345 unique ids and 655 printed three times, not 310 three times and 690 twice with none unique.
    Up to 2,000 markers this is instance = pick // 1000."""
    n = int(n_markers)
    if n <= DICTIONARY_SIZE:
        return np.zeros(n, dtype=np.int32)
    copies = -(-n // DICTIONARY_SIZE)
    block = -(-(n - DICTIONARY_SIZE) // (copies - 1))
    instances = np.zeros(n, dtype=np.int32)
    instances[DICTIONARY_SIZE:] = 1 + np.arange(n - DICTIONARY_SIZE) // block
    return instances


def _boundary_vertex_mask(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(N,) bool: vertex on an edge used by exactly one face (an open boundary of the mesh)."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    mask = np.zeros(n_vertices, dtype=bool)
    mask[unique[counts == 1].ravel()] = True
    return mask


def _assign_duplicate_ids(points: np.ndarray, ids: np.ndarray, instances: np.ndarray) -> np.ndarray:
    """Ids for instance >= 1 blocks: linear assignment minimising sum of 1/distance to same-id markers."""
    from scipy.optimize import linear_sum_assignment

    ids = ids.copy()
    for instance in range(1, int(instances.max()) + 1):
        block = np.flatnonzero(instances == instance)
        cost = np.zeros((len(block), len(block)))
        for earlier in range(instance):
            earlier_block = np.flatnonzero(instances == earlier)
            position_of_id = np.empty((DICTIONARY_SIZE, 3))
            position_of_id[ids[earlier_block]] = points[earlier_block]
            candidates = position_of_id[: len(block)]           # ids 0..len(block)-1
            distance = np.linalg.norm(points[block][:, None, :] - candidates[None, :, :], axis=2)
            cost += 1.0 / np.maximum(distance, 1e-6)
        rows, cols = linear_sum_assignment(cost)
        ids[block[rows]] = cols
    return ids


def _tangent_frames(normal: np.ndarray, up: np.ndarray, angle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) normals, up (3,), (M,) angles -> axis_right, axis_down (M, 3).

    At angle 0 the marker image's up (-axis_down) is `up` projected onto the tangent plane (+Z where
    the normal is within ~18 deg of `up`); the angle turns the image about the normal.
    """
    up = up / np.linalg.norm(up)
    reference = np.where((np.abs(normal @ up) > 0.95)[:, None], np.array([0.0, 0.0, 1.0]), up)
    image_up = reference - np.einsum("md,md->m", reference, normal)[:, None] * normal
    image_up /= np.linalg.norm(image_up, axis=1, keepdims=True)
    right0 = np.cross(image_up, normal)
    down0 = -image_up
    axis_right = np.cos(angle)[:, None] * right0 + np.sin(angle)[:, None] * down0
    axis_down = np.cross(axis_right, normal)
    return axis_right, axis_down


# ------------------------------------------------------------------------------------------ bitmaps

def marker_bitmaps(ids: np.ndarray) -> np.ndarray:
    """(M,) dictionary ids -> (M, 8, 8) uint8 printed marker cells (0 black, 255 white), rows top-down:
    the 6 x 6 DICT_4X4_1000 marker inside a 1-cell white quiet zone."""
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000)
    unique, inverse = np.unique(np.asarray(ids), return_inverse=True)
    if len(unique) and (unique.min() < 0 or unique.max() >= DICTIONARY_SIZE):
        raise InputError(f"marker ids must be in 0..{DICTIONARY_SIZE - 1}")
    cells = np.full((len(unique), PRINTED_CELLS, PRINTED_CELLS), 255, dtype=np.uint8)
    for row, marker_id in enumerate(unique):
        cells[row, QUIET_ZONE_CELLS:-QUIET_ZONE_CELLS, QUIET_ZONE_CELLS:-QUIET_ZONE_CELLS] = \
            cv2.aruco.generateImageMarker(dictionary, int(marker_id), MARKER_CELLS, borderBits=1)
    return cells[inverse.reshape(-1)]


# ------------------------------------------------------------------------------------------ drawing

def _marker_faces(vertices: np.ndarray, faces: np.ndarray, layout: MarkerLayout,
                  min_cos: float = np.cos(np.radians(80.0))) -> tuple[np.ndarray, np.ndarray]:
    """Candidate (marker, face) pairs: faces that can reach into the marker's printed square, face the
    same way, and connect to the marker's centre face through such faces (so a second sheet of skin
    near the marker, e.g. a limb in front of it, is never painted). -> marker (P,), face (P,) int64.

    Reach: the printed half diagonal r, times 1.3 for the height of a surface tilted up to the
    placement's 35 deg within the square (sqrt(1 + tan^2 35) = 1.22), plus the face's own radius.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    tri = vertices[faces]
    centroid = tri.mean(axis=1)
    face_radius = np.linalg.norm(tri - centroid[:, None, :], axis=2).max(axis=1)
    reach = 1.3 * layout.printed_half_side * np.sqrt(2.0)
    centre = layout.centres(vertices, faces)
    lists = cKDTree(centroid).query_ball_point(centre, reach + face_radius.max(), return_sorted=False)
    counts = np.fromiter((len(n) for n in lists), dtype=np.int64, count=len(lists))
    face = np.fromiter((i for n in lists for i in n), dtype=np.int64, count=int(counts.sum()))
    marker = np.repeat(np.arange(layout.n_markers), counts)
    normals, _ = face_normals(vertices, faces)
    near = np.linalg.norm(centroid[face] - centre[marker], axis=1) <= reach + face_radius[face]
    facing = np.einsum("pd,pd->p", normals[face], layout.normal[marker]) > min_cos
    keep = near & facing
    marker, face = marker[keep], face[keep]

    # connected to the centre face: components of the graph of pairs (m, f) -- (m, g), f and g adjacent
    n_faces = len(faces)
    key = marker * n_faces + face
    order = np.argsort(key)
    sorted_key = key[order]
    neighbour = _face_neighbours(faces)[face]                                           # (P, 3)
    neighbour_key = marker[:, None] * n_faces + neighbour
    position = np.clip(np.searchsorted(sorted_key, neighbour_key), 0, len(key) - 1)
    linked = (sorted_key[position] == neighbour_key) & (neighbour >= 0)
    rows = np.repeat(np.arange(len(key)), 3)[linked.ravel()]
    cols = order[position.ravel()[linked.ravel()]]
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(key), len(key)))
    _, component = connected_components(graph, directed=False)
    centre_key = np.arange(layout.n_markers) * n_faces + layout.face
    centre_position = np.clip(np.searchsorted(sorted_key, centre_key), 0, len(key) - 1)
    if not np.array_equal(sorted_key[centre_position], centre_key):
        raise ComputeError("a marker's centre face does not face the marker's normal; the layout does not "
                           "belong to this mesh")
    centre_component = component[order[centre_position]]
    same_sheet = component == centre_component[marker]
    return marker[same_sheet], face[same_sheet]


def _face_neighbours(faces: np.ndarray) -> np.ndarray:
    """(F, 3) faces -> (F, 3) int64 the face across each edge (edge k joins corners k and k+1), -1 if
    none. Where more than two faces share an edge they are paired in sorted order."""
    n_faces = len(faces)
    corner_a = faces
    corner_b = np.roll(faces, -1, axis=1)
    lo, hi = np.minimum(corner_a, corner_b).ravel(), np.maximum(corner_a, corner_b).ravel()
    edge_key = lo * (int(faces.max()) + 1) + hi
    order = np.argsort(edge_key, kind="stable")
    same = edge_key[order[1:]] == edge_key[order[:-1]]
    first, second = order[:-1][same], order[1:][same]
    neighbours = np.full(3 * n_faces, -1, dtype=np.int64)
    neighbours[first] = second // 3
    neighbours[second] = first // 3
    return neighbours.reshape(n_faces, 3)


def _plane_coordinates(vertices: np.ndarray, faces: np.ndarray, layout: MarkerLayout,
                       marker: np.ndarray, face: np.ndarray) -> np.ndarray:
    """(P,) pairs -> (P, 3, 3) plane coordinates (a along axis_right, b along axis_down, h along the
    normal) of each face corner relative to the marker centre, rows = corners."""
    centre = layout.centres(vertices, faces)[marker]
    rel = vertices[faces[face]] - centre[:, None, :]                      # (P, 3 corners, 3)
    frame = np.stack([layout.axis_right[marker], layout.axis_down[marker], layout.normal[marker]], axis=1)
    return np.einsum("pkd,pjd->pkj", rel, frame)


def draw_markers(vertices: np.ndarray, faces: np.ndarray, atlas: Atlas, layout: MarkerLayout,
                 raster: AtlasRaster | None = None, background: int | tuple[int, int, int] = 128,
                 supersample: int = 3, chunk: int = 4_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Draw the markers into the atlas texture, in 3D tangent space.

    vertices: (N, 3), faces: (F, 3) the mesh the atlas belongs to (rest shape), -> image (H, W) uint8
    (background an int) or (H, W, 3) uint8 (background an RGB triple), straddles_seam (M,) bool.

    For each candidate (marker, face) pair, the map texel (x, y) -> barycentrics -> 3D point ->
    plane coordinates (a, b, h) is affine inside the face, so it is one 3x3 matrix per pair. Every
    texel the face owns (raster, gutter included) in the pair's box is sampled at supersample^2
    sub-texel points; each sample reads the marker cell under it (nearest cell, 1-cell white quiet
    zone) or the background outside the printed square; the texel takes their mean. Texels more than
    the printed half diagonal off the plane are never painted (another sheet of skin).
    A marker straddles a seam when its quad (the black square the detector outlines) covers non-gutter
    texels of more than one chart; a seam through the white quiet zone only does not count (such
    markers are still read in the atlas, measured).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if raster is None:
        raster = rasterize_atlas(atlas)
    height, width = atlas.height, atlas.width
    colour = np.atleast_1d(np.asarray(background, dtype=np.float64))
    if colour.shape not in ((1,), (3,)) or colour.min() < 0 or colour.max() > 255:
        raise InputError(f"draw_markers: background must be a grey level or an RGB triple in 0..255, got {background}")
    bitmaps = marker_bitmaps(layout.ids).astype(np.float32) / 255.0
    half = layout.printed_half_side
    cell = layout.side_m / MARKER_CELLS

    # 1. pairs and their texel -> plane maps G (P, 3, 3): [a, b, h] = G @ [x, y, 1]
    marker, face = _marker_faces(vertices, faces, layout)
    pixels = atlas.face_pixels()[face]                                     # (P, 3, 2)
    homogeneous = np.concatenate([pixels, np.ones((len(face), 3, 1))], axis=2).transpose(0, 2, 1)
    det = np.linalg.det(homogeneous)
    usable = np.abs(det) > 1e-9
    marker, face, pixels, homogeneous = marker[usable], face[usable], pixels[usable], homogeneous[usable]
    to_bary = np.linalg.inv(homogeneous)                                   # bary = to_bary @ [x, y, 1]
    plane = _plane_coordinates(vertices, faces, layout, marker, face)     # (P, 3 corners, 3)
    G = np.einsum("pkj,pkc->pjc", plane, to_bary)

    # 2. texel box per pair: the face's box (+gutter) cut to the marker's printed square mapped into
    #    this face's pixel plane (the inverse of the 2x2 (a, b) part of G)
    margin = 4.0
    lo = pixels.min(axis=1) - margin
    hi = pixels.max(axis=1) + margin
    ab = G[:, :2, :2]
    ab_det = np.linalg.det(ab)
    invertible = np.abs(ab_det) > 1e-12
    inv_ab = np.zeros_like(ab)
    inv_ab[invertible] = np.linalg.inv(ab[invertible])
    square = CORNER_PLANE * 2.0 * half                                     # (4, 2) printed corners
    square_px = np.einsum("pij,pcj->pci", inv_ab, square[None, :, :] - G[:, None, :2, 2])
    lo = np.where(invertible[:, None], np.maximum(lo, square_px.min(axis=1) - 1.0), lo)
    hi = np.where(invertible[:, None], np.minimum(hi, square_px.max(axis=1) + 1.0), hi)
    x0 = np.clip(np.floor(lo[:, 0]), 0, width - 1).astype(np.int64)
    y0 = np.clip(np.floor(lo[:, 1]), 0, height - 1).astype(np.int64)
    x1 = np.clip(np.ceil(hi[:, 0]), 0, width - 1).astype(np.int64)
    y1 = np.clip(np.ceil(hi[:, 1]), 0, height - 1).astype(np.int64)
    nx = np.maximum(x1 - x0 + 1, 0) * (hi[:, 0] >= lo[:, 0])
    ny = np.maximum(y1 - y0 + 1, 0) * (hi[:, 1] >= lo[:, 1])
    counts = nx * ny

    # 3. sub-texel sample offsets
    steps = (np.arange(supersample) + 0.5) / supersample - 0.5
    offset_x, offset_y = [o.ravel() for o in np.meshgrid(steps, steps)]

    coverage = np.zeros((height, width), dtype=np.float32)   # fraction of samples inside a printed square
    value = np.zeros((height, width), dtype=np.float32)      # sum of marker cell values over those samples
    seam_chart = np.full(layout.n_markers, -1, dtype=np.int64)
    straddles = np.zeros(layout.n_markers, dtype=bool)
    chart = atlas.chart

    # 4. chunks of pairs, so that temporary arrays stay bounded
    bounds = np.concatenate([[0], np.cumsum(counts)])
    start = 0
    while start < len(counts):
        stop = int(np.searchsorted(bounds, bounds[start] + chunk, side="right")) - 1
        stop = max(stop, start + 1)
        pair = np.repeat(np.arange(start, stop), counts[start:stop])
        local = np.arange(len(pair)) - (bounds[pair] - bounds[start])
        tx = x0[pair] + local % nx[pair]
        ty = y0[pair] + local // np.maximum(nx[pair], 1)
        owned = raster.face[ty, tx] == face[pair]
        pair, tx, ty = pair[owned], tx[owned], ty[owned]
        g = G[pair]
        height_off = g[:, 2, 0] * tx + g[:, 2, 1] * ty + g[:, 2, 2]
        flat = np.abs(height_off) <= half * np.sqrt(2.0)
        pair, tx, ty, g = pair[flat], tx[flat], ty[flat], g[flat]
        a0 = g[:, 0, 0] * tx + g[:, 0, 1] * ty + g[:, 0, 2]
        b0 = g[:, 1, 0] * tx + g[:, 1, 1] * ty + g[:, 1, 2]
        inside_count = np.zeros(len(pair), dtype=np.float32)
        cell_sum = np.zeros(len(pair), dtype=np.float32)
        bitmap = bitmaps[marker[pair]]
        for ox, oy in zip(offset_x, offset_y):
            a = a0 + g[:, 0, 0] * ox + g[:, 0, 1] * oy
            b = b0 + g[:, 1, 0] * ox + g[:, 1, 1] * oy
            col = np.floor((a + half) / cell).astype(np.int64)
            row = np.floor((b + half) / cell).astype(np.int64)
            hit = (col >= 0) & (col < PRINTED_CELLS) & (row >= 0) & (row < PRINTED_CELLS)
            idx = np.flatnonzero(hit)
            inside_count[idx] += 1.0
            cell_sum[idx] += bitmap[idx, row[idx], col[idx]]
        painted = inside_count > 0
        in_quad = (np.abs(a0) <= 0.5 * layout.side_m) & (np.abs(b0) <= 0.5 * layout.side_m)
        pair, tx, ty, in_quad = pair[painted], tx[painted], ty[painted], in_quad[painted]
        coverage[ty, tx] = inside_count[painted] / len(offset_x)
        value[ty, tx] = cell_sum[painted] / len(offset_x)
        # seam bookkeeping on the non-gutter texels whose centre lies in the black square
        real = raster.inside[ty, tx] & in_quad
        m_real = marker[pair[real]]
        c_real = chart[face[pair[real]]]
        first = seam_chart[m_real]
        fresh = first < 0
        seam_chart[m_real[fresh]] = c_real[fresh]
        first = seam_chart[m_real]
        straddles[m_real[first != c_real]] = True
        start = stop

    # 5. compose: background outside the printed squares, marker cells inside, blended at the edge
    if colour.shape == (1,):
        image = colour[0] * (1.0 - coverage) + 255.0 * value
    else:
        image = colour[None, None, :] * (1.0 - coverage[..., None]) + 255.0 * value[..., None]
    return np.clip(np.round(image), 0, 255).astype(np.uint8), straddles


# ------------------------------------------------------------------------------------ suit record

def suit_description(layout: MarkerLayout, atlas: Atlas | None = None, image: str = "suit_atlas.png"):
    """The suit file's content (soma_cli.formats.suit.Suit) for a layout: dictionary, marker size,
    (id, instance) in suit order, and the atlas image name (relative to the suit file). The true
    corners are not part of it (they are truth)."""
    from soma_cli.formats.suit import Suit, SuitAtlas

    return Suit(DICTIONARY, float(layout.side_m), layout.ids.astype(np.int64), layout.instances.astype(np.int64),
                quiet_zone_cells=QUIET_ZONE_CELLS,
                atlas=None if atlas is None else SuitAtlas(atlas.width, atlas.height, image))


# ---------------------------------------------------------------------------------------- corners

def marker_corners(vertices: np.ndarray, faces: np.ndarray, layout: MarkerLayout) -> tuple[np.ndarray, np.ndarray]:
    """The true corners of every marker on the surface.

    vertices: (N, 3), faces: (F, 3) the rest mesh, -> face (M, 4) int64, bary (M, 4, 3) float64, in
    OpenCV corner order (landmark k = 4 * marker + corner).

    A corner is the surface point whose orthogonal projection onto the marker's plane is the planar
    corner (+-s/2, +-s/2): the point where the line through the planar corner along the marker
    normal meets the surface, which is exactly where draw_markers paints it. Among the candidate
    faces the line crosses, the one nearest the plane wins. Raises ComputeError if a corner finds no
    face (cannot happen for layouts from place_markers).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    marker, face = _marker_faces(vertices, faces, layout)
    plane = _plane_coordinates(vertices, faces, layout, marker, face)     # (P, 3, 3)
    corner_ab = CORNER_PLANE * layout.side_m                              # (4, 2)
    # 2D barycentrics of each planar corner in each projected face triangle
    p0 = plane[:, 0, :2]
    e1 = plane[:, 1, :2] - p0
    e2 = plane[:, 2, :2] - p0
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    ok_det = np.abs(det) > 1e-14
    det = np.where(ok_det, det, 1.0)
    rel = corner_ab[None, :, :] - p0[:, None, :]                          # (P, 4, 2)
    w1 = (rel[..., 0] * e2[:, None, 1] - rel[..., 1] * e2[:, None, 0]) / det[:, None]
    w2 = (e1[:, None, 0] * rel[..., 1] - e1[:, None, 1] * rel[..., 0]) / det[:, None]
    bary = np.stack([1.0 - w1 - w2, w1, w2], axis=-1)                     # (P, 4, 3)
    inside = (bary.min(axis=-1) >= -1e-9) & ok_det[:, None]
    height = np.abs(np.einsum("pck,pk->pc", bary, plane[:, :, 2]))
    score = np.where(inside, height, np.inf)                             # (P, 4)
    # best pair per (marker, corner): the lowest score among the faces the normal line crosses
    pair_index, corner_index = np.nonzero(np.isfinite(score))
    key = marker[pair_index] * 4 + corner_index
    order = np.lexsort((score[pair_index, corner_index], key))
    _, first = np.unique(key[order], return_index=True)
    best_pair, best_corner = pair_index[order[first]], corner_index[order[first]]
    corner_face = np.full((layout.n_markers, 4), -1, dtype=np.int64)
    corner_bary = np.full((layout.n_markers, 4, 3), 1.0 / 3.0)
    corner_face[marker[best_pair], best_corner] = face[best_pair]
    corner_bary[marker[best_pair], best_corner] = bary[best_pair, best_corner]
    if (corner_face < 0).any():
        missing = np.argwhere(corner_face < 0)[0]
        raise ComputeError(f"marker_corners: corner {missing[1]} of marker {missing[0]} is not over the surface")
    return corner_face, np.clip(corner_bary, 0.0, 1.0) / np.clip(corner_bary, 0.0, 1.0).sum(-1, keepdims=True)
