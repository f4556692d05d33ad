"""What every camera of a large rig sees of the landmarks, frame by frame, projecting each point once.

`synthetic.subject.pose_truth` answers the same questions (visibility, true 2D corners, marker side and view
angle) with three full projections of every landmark into every camera. For the paper's studio (120
zoomed cameras, 9,240 landmarks) that is ~2.4 s a frame, 2 hours for the protocol; here (`landmark_views`)
a camera's full lens model runs only on the points near its image (the rest fall outside its field of
view by the pinhole model with a margin the studio's mild distortion never crosses), and the corners,
sides and angles come from that one projection: ~0.2 s a frame (benchmarks/synth_paper.py).

The answers are those of pose_truth (synthetic.subject, steps 7 and the detection-model inputs): a landmark is
visible in a camera when its distorted pixel lies inside the image, it is in front of the camera, its skin
face does not turn away from the camera by more than BACK_FACING_COSINE, and the ray from the camera
centre reaches it before any other part of the posed skin (VISIBILITY_TOLERANCE_M).
"""

from __future__ import annotations

import numpy as np

FIELD_MARGIN = 0.15
"""Pinhole pre-cull: points whose undistorted pixel lies more than this fraction of the image size outside
the image are not projected through the lens model. The studio's lenses (synthetic.studio: |k1| <= 0.1,
|k2| <= 0.02, checked monotonic) move a pixel by less than 3% of the image at its corners."""


VISIBILITY_TOLERANCE_M = 0.001
"""A landmark is seen when the ray from the camera reaches the skin no nearer than this in front of it."""

BACK_FACING_COSINE = -0.3
"""A landmark whose skin face turns away from a camera by more than this (cosine of the normal with the ray
to the camera) is behind the closed skin: not ray cast (the cast would hit the skin in front of it)."""


def landmark_views(posed_skin: np.ndarray, faces: np.ndarray, landmarks: np.ndarray, point_faces: np.ndarray,
                   rig, scene=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One frame: posed skin (N, 3), faces (F, 3), landmarks (L, 3) on it in suit order (L = 4M, landmark
    k = 4 m + c), point_faces (L,) the skin face of each landmark, a CameraRig of C cameras ->
    visible (C, L) bool, corners2d (C, L, 2) float32 distorted pixels (NaN where not visible),
    side (C, M) float32 projected black side in px (mean of the four edges) and angle (C, M) float32
    degrees between the marker's normal and the ray to the camera, both NaN where the marker is not
    wholly visible. scene: an open3d RaycastingScene of this posed skin (built here when None)."""
    from soma_cli.capture.camera_model import camera_centres, distort_normalised, normalised_to_pixels

    R, t, K, dist = (np.asarray(a, dtype=np.float64) for a in (rig.R, rig.t, rig.K, rig.dist))
    sizes = np.asarray(rig.sizes, dtype=np.float64)                    # (C, 2) width, height
    C, L = len(R), len(landmarks)
    M = L // 4
    points = np.asarray(landmarks, dtype=np.float64)
    centres = camera_centres(R, t)                                     # (C, 3)
    # pinhole pre-cull in float32 on every (camera, landmark): homogeneous pixels K [R | t] [X, 1]
    projection = np.matmul(K, np.concatenate([R, t[:, :, None]], axis=2)).astype(np.float32)   # (C, 3, 4)
    homogeneous = np.concatenate([points, np.ones((L, 1))], axis=1).astype(np.float32)
    h = np.matmul(homogeneous[None], projection.transpose(0, 2, 1))   # (C, L, 3)
    depth = h[..., 2]
    low = (-FIELD_MARGIN * sizes).astype(np.float32)
    high = ((1.0 + FIELD_MARGIN) * sizes).astype(np.float32)
    near = depth > 0
    for axis in (0, 1):  # (an explicit & over the two axes: numpy's all() over a length-2 axis is slow)
        near &= (h[..., axis] >= low[:, None, axis] * depth) & (h[..., axis] <= high[:, None, axis] * depth)
    near &= np.isfinite(points).all(-1)[None, :]

    # the skin face under each landmark must not turn away from the camera
    tri = posed_skin[faces[point_faces]]                               # (L, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    camera_index, landmark_index = np.nonzero(near)
    direction = points[landmark_index] - centres[camera_index]         # (P, 3)
    distance = np.linalg.norm(direction, axis=-1)
    facing = -np.einsum("pd,pd->p", direction, normal[landmark_index]) / np.maximum(distance, 1e-12)
    keep = facing > BACK_FACING_COSINE
    camera_index, landmark_index, direction, distance = (a[keep] for a in (camera_index, landmark_index,
                                                                              direction, distance))

    # the lens model on the remaining points, camera by camera (the rig's cameras differ)
    camera_xyz = np.einsum("pij,pj->pi", R[camera_index], points[landmark_index]) + t[camera_index]
    xy = camera_xyz[:, :2] / camera_xyz[:, 2:3]
    pixels = np.full((len(camera_index), 2), np.nan)
    bounds = np.searchsorted(camera_index, np.arange(C + 1))            # nonzero() sorts by camera
    for c in range(C):
        lo, hi = bounds[c], bounds[c + 1]
        if hi > lo:
            distorted = distort_normalised(xy[lo:hi][None], dist[c:c + 1])
            pixels[lo:hi] = normalised_to_pixels(distorted, K[c:c + 1])[0]
    size = sizes[camera_index]
    inside = np.isfinite(pixels).all(-1) & (pixels >= -0.5).all(-1) & (pixels <= size - 0.5).all(-1)
    camera_index, landmark_index, direction, distance, pixels = (a[inside] for a in (
        camera_index, landmark_index, direction, distance, pixels))

    visible = np.zeros((C, L), dtype=bool)
    corners2d = np.full((C, L, 2), np.nan, dtype=np.float32)
    if len(camera_index):
        if scene is None:
            scene = raycasting_scene(posed_skin, faces)
        import open3d as o3d

        rays = np.concatenate([centres[camera_index], direction / distance[:, None]], axis=-1)
        hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        seen = hit >= distance - VISIBILITY_TOLERANCE_M
        visible[camera_index[seen], landmark_index[seen]] = True
        corners2d[camera_index[seen], landmark_index[seen]] = pixels[seen]

    # marker side and view angle where all four corners are visible
    side = np.full((C, M), np.nan, dtype=np.float32)
    angle = np.full((C, M), np.nan, dtype=np.float32)
    by_corner = visible.reshape(C, M, 4)
    whole = by_corner[..., 0] & by_corner[..., 1] & by_corner[..., 2] & by_corner[..., 3]
    cam, marker = np.nonzero(whole)
    if len(cam):
        quad = corners2d.reshape(C, M, 4, 2)[cam, marker].astype(np.float64)   # (Q, 4, 2)
        side[cam, marker] = np.linalg.norm(quad - np.roll(quad, -1, axis=1), axis=-1).mean(-1)
        corner = points.reshape(M, 4, 3)[marker]                               # (Q, 4, 3)
        marker_normal = np.cross(corner[:, 2] - corner[:, 0], corner[:, 1] - corner[:, 3])
        marker_normal /= np.maximum(np.linalg.norm(marker_normal, axis=-1, keepdims=True), 1e-12)
        to_camera = centres[cam] - corner.mean(axis=1)
        to_camera /= np.linalg.norm(to_camera, axis=-1, keepdims=True)
        cosine = np.clip(np.einsum("qd,qd->q", marker_normal, to_camera), -1.0, 1.0)
        angle[cam, marker] = np.degrees(np.arccos(cosine))
    return visible, corners2d, side, angle


def raycasting_scene(posed_skin: np.ndarray, faces: np.ndarray):
    """An open3d RaycastingScene of one posed skin (N, 3) with faces (F, 3)."""
    from soma_cli.runtime.imports import import_open3d

    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(posed_skin, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))
    return scene


def shot_views(posed: np.ndarray, faces: np.ndarray, landmarks: np.ndarray, point_faces: np.ndarray, rig):
    """`landmark_views` of T frames: posed (T, N, 3), landmarks (T, L, 3) -> visible (T, C, L), corners2d
    (T, C, L, 2), side, angle (T, C, M), stacked."""
    per_frame = [landmark_views(posed[t], faces, landmarks[t], point_faces, rig) for t in range(len(posed))]
    return tuple(np.stack([frame[i] for frame in per_frame]) for i in range(4))
