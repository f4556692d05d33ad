"""The synthetic capture studio: rings of calibrated cameras around a standing subject.

The paper records in a 120-camera studio at 25 Hz (Sec. 3.3, supp. "SKIM"); it gives no layout, so this
module makes one concrete. Cameras stand on horizontal rings around the subject's vertical axis, each ring
at one height with evenly spaced azimuths (neighbouring rings staggered), every camera looking at a point
on the subject's axis (its aim height). The zoom is set by `view_height_m`: the vertical extent, at the aim
point's distance, that the image height spans (the subject's 1.7 m plus margin for a whole-body view,
less for cameras that each see a part of the body). Positions, aims, roll and intrinsics carry seeded
jitter, so no two cameras are alike, as in a real calibration.

World frame: metres, the up axis "y" (the body's, DESIGN.md section 7) or "z"; the subject stands on the
floor at `subject_base` (the floor point under the body's vertical axis). Cameras are OpenCV
(`soma_cli.capture.camera_model`): x_cam = R x_world + t, x right, y down, z forward.

Lenses: small principal-point offsets (up to 1% of the image size), square pixels to 0.1%, mild
distortion k1 in [-0.1, 0.05], |k2| <= 0.02, p1, p2 ~ 1e-4, k3 = 0, with the radial map checked to be
monotonic over the image so that it stays invertible.

Detectability is physics (DESIGN.md section 7): a DICT_4X4_1000 marker is decoded when its black side
spans >= 16 px at view angles <= 30 deg, >= 20 px at 45 deg, >= 32 px at 60 deg (below ~12 px nothing
decodes). `required_marker_side_px`, `marker_side_px`, `subject_marker_side_px` and `min_marker_side_m`
size a suit for a rig.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from soma_cli.capture.camera_model import Camera, CameraRig

REFERENCE_HEIGHT_M = 1.7
"""Preset ring heights, radii and view heights are given for a subject this tall and scale with the subject."""

DEFAULT_FPS = 25.0  # the paper's studio

MARKER_ANGLE_DEG = (30.0, 45.0, 60.0)
MARKER_MIN_SIDE_PX = (16.0, 20.0, 32.0)
"""Smallest black side (pixels, measured facing the camera) at which DICT_4X4_1000 decodes, per view angle."""


@dataclass(frozen=True)
class Ring:
    """One ring of cameras (lengths in metres, for a `REFERENCE_HEIGHT_M` subject; they scale with it).

    n_cameras: cameras on the ring, evenly spaced in azimuth; height_m: camera centres above the floor;
    radius_m: horizontal distance of the centres from the subject's axis; aim_height_m: the point on the
    subject's axis the cameras look at; view_height_m: the vertical extent at the aim point that the image
    height spans (sets the focal length); azimuth_offset_deg: azimuth of the ring's first camera.
    """

    n_cameras: int
    height_m: float
    radius_m: float
    aim_height_m: float
    view_height_m: float
    azimuth_offset_deg: float = 0.0


PRESETS: dict[str, tuple[Ring, ...]] = {
    # 6 cameras on the upper body (the tiny preset's shots are arm exercises): 1.0 m of view height
    # around the chest, ~7 px per cm at 1280x720, so 3 cm markers read.
    "tiny": (
        Ring(3, 1.1, 2.4, 1.3, 1.0, 0.0),
        Ring(3, 2.0, 2.4, 1.35, 1.0, 60.0),
    ),
    # 18 cameras (rendering time bounds the demo; 6 per ring is the fewest that sees every side of a
    # limb twice) on three rings, each camera seeing 1.0 m of the body at its aim point: legs, hips and
    # trunk, trunk, arms and head, overlapping; ~7 px per cm, so that the demo suit's 3.5 cm markers span
    # ~24 px facing a camera. Two rings of 1.35 m views (~5 px per cm, 17 px markers: the size ArUco needs
    # at 30 degrees) gave 33% of the marker-frames two decodable views, these 66%
    # (benchmarks/results/synth_paper.md).
    "demo": (
        Ring(6, 0.5, 2.8, 0.35, 1.0, 0.0),
        Ring(6, 1.3, 2.8, 0.85, 1.0, 20.0),
        Ring(6, 2.1, 2.8, 1.3, 1.0, 40.0),
    ),
    # the paper preset's studio: 120 cameras (the paper's count) of 2448x2048 (5 MP) on 5 rings of 24, each
    # camera seeing 0.7 m of the body at its aim point (~29 px per cm there), so that the paper suit's 8.5 mm
    # markers span ~25 px facing a camera: ankles and feet (aim 0.2 m), shins and knees, thighs and hips,
    # trunk and arms, shoulders and head. The rings' heights, aims and zoom were chosen by the share of
    # marker-frames of the ten exercises that two cameras can decode (benchmarks/results/synth_paper.md).
    "paper": (
        Ring(24, 0.25, 2.6, 0.2, 0.7, 0.0),
        Ring(24, 0.8, 2.6, 0.55, 0.7, 3.0),
        Ring(24, 1.3, 2.6, 0.9, 0.7, 6.0),
        Ring(24, 1.8, 2.6, 1.25, 0.7, 9.0),
        Ring(24, 2.4, 2.6, 1.5, 0.7, 12.0),
    ),
    # the former paper-scale rig, kept as a zoomed 120-camera studio (at 1280x720 an 8.5 mm marker spans ~7 px
    # there, below what ArUco decodes): 4 rings of 30, each camera seeing ~0.8 m of the body:
    # feet and shins, knees and thighs, hips and trunk, shoulders and head; ~8 px per cm.
    "studio": (
        Ring(30, 0.3, 2.6, 0.35, 0.8, 0.0),
        Ring(30, 0.9, 2.6, 0.75, 0.8, 3.0),
        Ring(30, 1.5, 2.6, 1.15, 0.8, 6.0),
        Ring(30, 2.2, 2.6, 1.5, 0.8, 9.0),
    ),
}


def studio_preset(
    name: str,
    *,
    width: int = 1280,
    height: int = 720,
    subject_height_m: float = REFERENCE_HEIGHT_M,
    subject_base=(0.0, 0.0, 0.0),
    up: str = "y",
    fps: float = DEFAULT_FPS,
    seed: int = 0,
) -> CameraRig:
    """The rig of a named preset ("tiny" 6 cameras, "demo" 18, "paper" and "studio" 120); see `PRESETS` and
    `make_studio`."""
    if name not in PRESETS:
        raise ValueError(f"unknown studio preset {name!r}; choose one of {', '.join(PRESETS)}")
    rings = PRESETS[name]
    return make_studio(
        sum(ring.n_cameras for ring in rings),
        rings=rings,
        width=width,
        height=height,
        subject_height_m=subject_height_m,
        subject_base=subject_base,
        up=up,
        fps=fps,
        seed=seed,
    )


def whole_body_rings(n_cameras: int, n_rings: int) -> tuple[Ring, ...]:
    """`n_cameras` split over `n_rings` rings (the first rings get the remainder) at heights from 0.6 m to
    2.2 m, 3 m out, all viewing the whole body (2.1 m view height), staggered in azimuth."""
    if n_rings < 1 or n_cameras < n_rings:
        raise ValueError(f"cannot put {n_cameras} cameras on {n_rings} rings")
    heights = np.linspace(0.6, 2.2, n_rings) if n_rings > 1 else np.array([1.3])
    counts = [n_cameras // n_rings + (1 if r < n_cameras % n_rings else 0) for r in range(n_rings)]
    return tuple(
        Ring(count, float(h), 3.0, 0.85, 2.1, 360.0 / count * r / n_rings) for r, (count, h) in enumerate(zip(counts, heights))
    )


def make_studio(
    n_cameras: int,
    *,
    rings: int | tuple[Ring, ...] | list[Ring] = 2,
    width: int = 1280,
    height: int = 720,
    subject_height_m: float = REFERENCE_HEIGHT_M,
    subject_base=(0.0, 0.0, 0.0),
    up: str = "y",
    fps: float = DEFAULT_FPS,
    seed: int = 0,
    position_jitter_m: float = 0.03,
    distortion: bool = True,
) -> CameraRig:
    """A calibrated rig of `n_cameras` cameras on rings around the subject.

    rings: a number of whole-body rings (`whole_body_rings`) or explicit `Ring`s whose counts sum to
    n_cameras. Ring lengths are for a 1.7 m subject and scale by subject_height_m / 1.7. Each camera:
    1. centre on its ring at azimuth offset + 360 k / n (+ N(0, 1 deg)), position jitter N(0, position_jitter_m);
    2. looks at its ring's aim point on the subject axis (+ N(0, position_jitter_m)), image y down the world's
       up axis, roll N(0, 0.5 deg);
    3. fy = (height / 2) * distance to the aim point / (view_height / 2), fx = fy (1 + N(0, 1e-3)),
       principal point within 1% of the image centre, no skew;
    4. distortion (k1, k2, p1, p2, 0) as in the module docstring (zeros with distortion=False).
    -> CameraRig named cam000, cam001, ... in ring order, `up` recorded.
    """
    if isinstance(rings, int):
        rings = whole_body_rings(n_cameras, rings)
    rings = tuple(rings)
    if sum(ring.n_cameras for ring in rings) != n_cameras:
        raise ValueError(f"the rings hold {sum(r.n_cameras for r in rings)} cameras, not {n_cameras}")
    up_vector, forward, sideways = _world_axes(up)
    base = np.asarray(subject_base, dtype=np.float64).reshape(3)
    scale = subject_height_m / REFERENCE_HEIGHT_M
    rng = np.random.default_rng(seed)
    cameras = []
    for ring in rings:
        for k in range(ring.n_cameras):
            azimuth = math.radians(ring.azimuth_offset_deg + 360.0 * k / ring.n_cameras + rng.normal(0.0, 1.0))
            horizontal = math.cos(azimuth) * forward + math.sin(azimuth) * sideways
            centre = base + scale * (ring.radius_m * horizontal + ring.height_m * up_vector)
            centre = centre + rng.normal(0.0, position_jitter_m, 3)
            aim = base + scale * ring.aim_height_m * up_vector + rng.normal(0.0, position_jitter_m, 3)
            R = look_at_rotation(centre, aim, up_vector, roll_deg=rng.normal(0.0, 0.5))
            distance = float(np.linalg.norm(aim - centre))
            fy = (height / 2.0) * distance / (scale * ring.view_height_m / 2.0)
            fx = fy * (1.0 + rng.normal(0.0, 1e-3))
            cx = (width - 1) / 2.0 + rng.uniform(-0.01, 0.01) * width
            cy = (height - 1) / 2.0 + rng.uniform(-0.01, 0.01) * height
            K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
            dist = _lens_distortion(rng, K, width, height) if distortion else np.zeros(5)
            cameras.append(
                Camera(name=f"cam{len(cameras):03d}", width=width, height=height, K=K, dist=dist, R=R, t=-R @ centre, fps=fps)
            )
    return CameraRig(tuple(cameras), up=up, source="synthetic studio")


def _world_axes(up: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(up, forward, sideways) unit vectors of the world: the last two span the floor, right-handed."""
    if up == "y":
        return np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    if up == "z":
        return np.array([0.0, 0.0, 1.0]), np.array([0.0, -1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    raise ValueError(f"up must be 'y' or 'z', got {up!r}")


def look_at_rotation(centre, target, up, roll_deg: float = 0.0) -> np.ndarray:
    """World -> camera rotation (3,3) of a camera at `centre` looking at `target`, image y pointing along -up
    (the image is upright), then rolled by roll_deg about the viewing axis. Rows are the camera's x, y, z axes."""
    z = np.asarray(target, dtype=np.float64) - np.asarray(centre, dtype=np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, dtype=np.float64), z)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("a camera looking straight along the up axis has no upright orientation")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    roll = math.radians(roll_deg)
    x, y = math.cos(roll) * x + math.sin(roll) * y, -math.sin(roll) * x + math.cos(roll) * y
    return np.stack([x, y, z])


def _lens_distortion(rng: np.random.Generator, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(k1, k2, p1, p2, 0) drawn until the radial map r -> r (1 + k1 r^2 + k2 r^4) is monotonic (slope > 0.5)
    out to 1.2 x the image corner's normalised radius, so it is invertible over the image."""
    corner = math.hypot(max(K[0, 2], width - 1 - K[0, 2]) / K[0, 0], max(K[1, 2], height - 1 - K[1, 2]) / K[1, 1])
    r2 = np.linspace(0.0, (1.2 * corner) ** 2, 64)
    while True:
        k1 = rng.uniform(-0.1, 0.05)
        k2 = rng.uniform(-0.02, 0.02)
        if np.all(1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2**2 > 0.5):
            return np.array([k1, k2, rng.normal(0.0, 1e-4), rng.normal(0.0, 1e-4), 0.0])


# --------------------------------------------------------------------------------------------- markers


def required_marker_side_px(view_angle_deg) -> np.ndarray:
    """Smallest decodable black side in pixels (as it would span facing the camera) at a view angle (the
    angle between the marker's normal and the ray to the camera): 16 px up to 30 deg, linear to 20 px at
    45 deg and 32 px at 60 deg, +inf beyond 60 deg (treated as undetectable). (...) degrees -> (...) pixels."""
    angle = np.asarray(view_angle_deg, dtype=np.float64)
    required = np.interp(angle, (0.0,) + MARKER_ANGLE_DEG, (MARKER_MIN_SIDE_PX[0],) + MARKER_MIN_SIDE_PX)
    return np.where(angle <= MARKER_ANGLE_DEG[-1], required, np.inf)


def marker_side_px(camera: Camera, marker_side_m: float, points) -> np.ndarray:
    """Pixel length of a marker's black side at world points, facing the camera: sqrt(fx fy) side / z.

    points (P,3) -> (P,); NaN for points on or behind the camera plane. Foreshortening by the view angle is
    what `required_marker_side_px` accounts for."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    depth = points @ camera.R[2] + camera.t[2]
    focal = math.sqrt(camera.K[0, 0] * camera.K[1, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(depth > 0, focal * marker_side_m / depth, np.nan)


def subject_depth_m(camera: Camera, subject_base=(0.0, 0.0, 0.0), up: str = "y") -> float:
    """Depth (camera z, metres) where the camera's optical axis passes closest to the subject's vertical axis:
    the distance at which the camera sees the body."""
    up_vector = _world_axes(up)[0]
    centre = -camera.R.T @ camera.t
    axis_direction = camera.R[2]
    base = np.asarray(subject_base, dtype=np.float64)
    # closest points of the lines centre + s d and base + h up
    w = centre - base
    b = float(axis_direction @ up_vector)
    denominator = 1.0 - b * b
    if denominator < 1e-12:
        return float(np.linalg.norm(w - (w @ up_vector) * up_vector))
    return float((b * (w @ up_vector) - axis_direction @ w) / denominator)


def subject_marker_side_px(rig: CameraRig, marker_side_m: float, subject_base=(0.0, 0.0, 0.0), up: str = "y") -> np.ndarray:
    """Per camera, the pixel length of a marker's black side at the subject's distance (`subject_depth_m`),
    facing the camera: sqrt(fx fy) side / depth. -> (C,). Compare with `required_marker_side_px`."""
    return np.array(
        [math.sqrt(c.K[0, 0] * c.K[1, 1]) * marker_side_m / subject_depth_m(c, subject_base, up) for c in rig.cameras]
    )


def min_marker_side_m(rig: CameraRig, view_angle_deg: float = 45.0, subject_base=(0.0, 0.0, 0.0), up: str = "y") -> np.ndarray:
    """Per camera, the smallest marker side (metres) it can decode at the subject's distance when the marker
    is seen at `view_angle_deg`: required_marker_side_px(angle) z / sqrt(fx fy). -> (C,)."""
    required = float(required_marker_side_px(view_angle_deg))
    return np.array(
        [required * subject_depth_m(c, subject_base, up) / math.sqrt(c.K[0, 0] * c.K[1, 1]) for c in rig.cameras]
    )
