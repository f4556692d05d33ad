"""Canonical marker residuals of one shot (paper section 3.4): 3D tracks + canonical template + skeletal motion.

Symbols: T frames, L landmarks, J joints. Metres throughout.

For every frame t of the shot and every bound landmark k (p_k = p_bind[k], weights w_k = marker_weights[k]):
    p_k(theta_t) = sum_j w_kj (R_j p_k + t_j)                             Eq. (LBS, marker)
    delta_kt     = (sum_j w_kj R_j)^-1 (p*_kt - p_k(theta_t))             Eq. (inverse residual)
with [R_j t_j] = G_j(theta_t) G_j(bind)^-1 the world transform of joint j at frame t relative to its bind
(rest) pose (`soma_cli.body.lbs`). The pose is stored as the local rotations in 6D (T, J, 6), the root
translation (T, 3) and the pose features r* = flatten(R_rest_j^T R_j - I) of every joint but the root
(T, 9 (J - 1)), R_rest_j the local rotations of the bind skeleton.

Choices where the paper says nothing (all documented on `soma residuals` too):
- Frame alignment (`align_frames`): track frame t goes with motion frame position
  m(t) = offset + t * motion_fps / track_fps (fractional when the rates differ); `offset` counts motion frames
  (the motion frame at track frame 0). Rates equal within `RATE_TOLERANCE` (relative) count as equal, so
  m(t) = offset + t exactly. Only the overlapping range is kept: track frames with 0 <= m(t) <= n_motion - 1.
- Resampling (`sample_motion`): at a fractional position local rotations are slerped between the two
  neighbouring motion frames and local translations (the root translation, and the position channels some
  files carry on every joint) interpolated linearly; integer positions take the frame itself, bit for bit.
- Skeleton: the motion's joint names, parents and OFFSETs must match the bind skeleton's
  (`skeleton_mismatch`); forward kinematics then uses the bind skeleton's OFFSETs with the motion's rotations,
  root translation and any non-root position channels, so the rest pose gives identity transforms exactly.
- Visibility: mask = finite observation, bound landmark (finite p_bind) and an invertible blended rotation
  (|det| >= 1e-6, `inverse_residual`); delta is NaN wherever the mask is False.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RATE_TOLERANCE = 1e-6
"""Relative difference below which the tracks' and the motion's frame rates are the same rate."""

HISTOGRAM_BIN_MM = 0.01
HISTOGRAM_BINS = 100_000
"""|delta| histogram for the median: 0.01 mm bins up to 1 m (larger values fall in the last bin)."""


# ---------------------------------------------------------------------------------------- alignment

@dataclass(frozen=True)
class FrameAlignment:
    """Which track frames have a motion pose, and where in the motion.

    track_start, track_stop: the aligned track frames are track_start..track_stop-1 (an empty range when the
    two do not overlap). motion_positions: (S,) float64 motion frame position of each, S = stop - start.
    resampled: the rates differ, so positions may be fractional.
    """

    track_start: int
    track_stop: int
    motion_positions: np.ndarray
    resampled: bool

    @property
    def n_frames(self) -> int:
        return self.track_stop - self.track_start


def same_rate(track_fps: float, motion_fps: float) -> bool:
    """The two frame rates are equal within RATE_TOLERANCE (relative)."""
    return abs(float(motion_fps) - float(track_fps)) <= RATE_TOLERANCE * float(track_fps)


def align_frames(n_track_frames: int, track_fps: float, n_motion_frames: int, motion_fps: float,
                 offset: int = 0) -> FrameAlignment:
    """Track frames <-> motion frame positions over the overlapping range (module docstring).

    m(t) = offset + t * motion_fps / track_fps, t = 0..n_track_frames-1; kept where 0 <= m(t) <= n_motion - 1
    (a position within 1e-9 frames of the last motion frame counts as on it). m is increasing, so the kept
    frames are one contiguous range.
    """
    if not (track_fps > 0 and motion_fps > 0):
        raise ValueError(f"frame rates must be positive, got tracks {track_fps}, motion {motion_fps}")
    resampled = not same_rate(track_fps, motion_fps)
    ratio = float(motion_fps) / float(track_fps) if resampled else 1.0
    t = np.arange(int(n_track_frames), dtype=np.float64)
    positions = float(offset) + t * ratio
    last = float(n_motion_frames - 1)
    keep = (positions >= -1e-9) & (positions <= last + 1e-9)
    if n_motion_frames < 1 or not keep.any():
        return FrameAlignment(0, 0, np.zeros(0), resampled)
    start = int(np.argmax(keep))
    stop = start + int(keep[start:].sum())
    return FrameAlignment(start, stop, np.clip(positions[start:stop], 0.0, last), resampled)


def sample_motion(local_rotations: np.ndarray, local_translations: np.ndarray,
                  positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The motion at frame positions: local_rotations (T, J, 3, 3), local_translations (T, J, 3), positions (S,)
    in [0, T-1] -> rotations (S, J, 3, 3) (slerp between neighbouring frames), translations (S, J, 3) (linear).

    Integer positions select the frames themselves (no arithmetic), so equal rates give the motion unchanged.
    """
    from soma_cli.body.rotations import interpolate_rotations

    positions = np.asarray(positions, dtype=np.float64)
    nearest = np.rint(positions)
    if np.array_equal(positions, nearest):
        index = nearest.astype(np.int64)
        return local_rotations[index], local_translations[index]
    last = local_rotations.shape[0] - 1
    lower = np.clip(np.floor(positions).astype(np.int64), 0, last)
    upper = np.clip(lower + 1, 0, last)
    fraction = (positions - lower)[:, None, None]
    translations = (1.0 - fraction) * local_translations[lower] + fraction * local_translations[upper]
    return interpolate_rotations(local_rotations, positions), translations


# ----------------------------------------------------------------------------------------- skeleton

def skeleton_mismatch(names, parents, offsets, bind_names, bind_parents, bind_offsets, tolerance_m: float,
                      root_position_axes=()) -> str | None:
    """Why a motion's skeleton is not the bind skeleton, or None when it is.

    names (J,), parents (J,), offsets (J, 3) metres: the motion's; bind_*: the canonical store's;
    root_position_axes: axes (0..2) on which the motion's root has position channels, whose OFFSET BVH readers
    ignore (`soma_cli.formats.bvh`), so they are not compared. Checks, in joint order, the first failure named:
    joint name, parent, then the joint count, then OFFSETs within `tolerance_m` (largest coordinate difference).
    """
    names, bind_names = list(names), list(bind_names)
    parents = np.asarray(parents, dtype=np.int64)
    bind_parents = np.asarray(bind_parents, dtype=np.int64)

    def parent_name(p, table):
        return "none (root)" if p < 0 else repr(table[p])

    for j in range(min(len(names), len(bind_names))):
        if names[j] != bind_names[j]:
            return f"joint {j} is {names[j]!r}, the bind skeleton's joint {j} is {bind_names[j]!r}"
        if parents[j] != bind_parents[j]:
            return (f"joint {names[j]!r} has parent {parent_name(parents[j], names)}, in the bind skeleton "
                    f"{parent_name(bind_parents[j], bind_names)}")
    if len(names) != len(bind_names):
        longer, which = (names, "motion") if len(names) > len(bind_names) else (bind_names, "bind skeleton")
        return (f"the motion has {len(names)} joints, the bind skeleton {len(bind_names)}: joint "
                f"{longer[min(len(names), len(bind_names))]!r} is only in the {which}")
    difference = np.abs(np.asarray(offsets, dtype=np.float64) - np.asarray(bind_offsets, dtype=np.float64))
    difference[0, list(root_position_axes)] = 0.0
    bad = np.flatnonzero(difference.max(axis=1) > tolerance_m)
    if len(bad):
        j = int(bad[0])
        return (f"joint {names[j]!r}: OFFSET {_mm(offsets[j])} mm differs from the bind skeleton's "
                f"{_mm(bind_offsets[j])} mm by up to {difference[j].max() * 1e3:.3g} mm (tolerance "
                f"{tolerance_m * 1e3:.3g} mm); {len(bad)} joints differ")
    return None


def _mm(vector) -> str:
    return "(" + ", ".join(f"{v * 1e3:.4g}" for v in np.asarray(vector, dtype=np.float64)) + ")"


def rest_local_rotations(parents, bind_world) -> np.ndarray:
    """Local rotations of the bind (rest) pose from its world transforms: parents (J,), bind_world (J, 4, 4)
    -> (J, 3, 3), R_local_j = R_world_parent^T R_world_j (the root's: its world rotation)."""
    parents = np.asarray(parents, dtype=np.int64)
    rotations = np.asarray(bind_world, dtype=np.float64)[:, :3, :3]
    parent_rotations = np.where((parents >= 0)[:, None, None], rotations[np.maximum(parents, 0)], np.eye(3))
    return np.swapaxes(parent_rotations, -1, -2) @ rotations


def bind_local_translations(motion_translations: np.ndarray, motion_offsets, bind_offsets,
                            root_position_axes=()) -> np.ndarray:
    """The motion's local translations (T, J, 3) with its OFFSETs replaced by the bind skeleton's: non-root
    position channels (added to OFFSET) are kept, as is the root translation on its position-channel axes."""
    shift = np.asarray(bind_offsets, dtype=np.float64) - np.asarray(motion_offsets, dtype=np.float64)
    shift[0, list(root_position_axes)] = 0.0
    return motion_translations + shift


# --------------------------------------------------------------------------------------- residuals

@dataclass(frozen=True)
class ShotResiduals:
    """One time chunk of a shot's residuals (S frames).

    pose6d: (S, J, 6) local rotations, first two columns. root_translation: (S, 3) metres. features:
    (S, 9 (J - 1)) pose features. transforms: (S, J, 4, 4) joint transforms relative to the bind pose.
    delta: (S, L, 3) canonical residuals, NaN where not visible. mask: (S, L) bool visible.
    """

    pose6d: np.ndarray
    root_translation: np.ndarray
    features: np.ndarray
    transforms: np.ndarray
    delta: np.ndarray
    mask: np.ndarray


def landmark_residuals(observed, p_bind, marker_weights, transforms) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (inverse residual) for the bound landmarks.

    observed (S, L, 3) world positions p* (NaN = not seen), p_bind (L, 3) (NaN row = not bound),
    marker_weights (L, J), transforms (S, J, 4, 4) relative to the bind pose -> delta (S, L, 3) float64
    (NaN where not visible), mask (S, L) bool = isfinite(delta) (module docstring, "Visibility").
    """
    from soma_cli.body.lbs import inverse_residual

    observed = np.asarray(observed, dtype=np.float64)
    p_bind = np.asarray(p_bind, dtype=np.float64)
    marker_weights = np.asarray(marker_weights, dtype=np.float64)
    delta = np.full(observed.shape, np.nan)
    bound = np.flatnonzero(np.isfinite(p_bind).all(axis=1) & np.isfinite(marker_weights).all(axis=1))
    if len(bound) and len(observed):
        delta[:, bound] = inverse_residual(observed[:, bound], p_bind[bound], marker_weights[bound], transforms)
    mask = np.isfinite(delta).all(axis=2)
    delta[~mask] = np.nan
    return delta, mask


def shot_residuals(observed, local_rotations, local_translations, parents, bind_world, rest_rotations,
                   p_bind, marker_weights) -> ShotResiduals:
    """Pose arrays and residuals of S aligned frames.

    observed (S, L, 3) tracks; local_rotations (S, J, 3, 3), local_translations (S, J, 3) metres (already
    sampled at the track frames, bind OFFSETs: `sample_motion`, `bind_local_translations`); parents (J,);
    bind_world (J, 4, 4) bind transforms; rest_rotations (J, 3, 3) (`rest_local_rotations`); p_bind (L, 3),
    marker_weights (L, J) -> ShotResiduals.
    1. World transforms by forward kinematics, relative to the bind pose: [R_j t_j] = G_j(theta) G_j(bind)^-1.
    2. Pose: 6D local rotations, root translation = the root's world position, features r*.
    3. Residuals (`landmark_residuals`).
    """
    from soma_cli.body.kinematics import forward_kinematics
    from soma_cli.body.lbs import pose_features, relative_transforms
    from soma_cli.body.rotations import matrix_to_rot6d

    world = forward_kinematics(parents, local_rotations, local_translations)
    transforms = relative_transforms(world, bind_world)
    delta, mask = landmark_residuals(observed, p_bind, marker_weights, transforms)
    return ShotResiduals(pose6d=matrix_to_rot6d(local_rotations), root_translation=world[:, 0, :3, 3],
                         features=pose_features(local_rotations, rest_rotations), transforms=transforms,
                         delta=delta, mask=mask)


def residual_histogram(delta, mask) -> np.ndarray:
    """(HISTOGRAM_BINS,) int64 counts of |delta| (mm) of the visible residuals, for `histogram_median`;
    histograms of time chunks add up."""
    length_mm = np.linalg.norm(np.asarray(delta, dtype=np.float64)[np.asarray(mask, dtype=bool)], axis=-1) * 1e3
    index = np.minimum((length_mm / HISTOGRAM_BIN_MM).astype(np.int64), HISTOGRAM_BINS - 1)
    return np.bincount(index, minlength=HISTOGRAM_BINS)


def histogram_median(histogram) -> float:
    """Median (mm) of a `residual_histogram`, each value taken at its bin's centre (+-0.005 mm; an even count
    averages the two middle values); NaN for an empty one."""
    cumulative = np.cumsum(histogram)
    total = int(cumulative[-1])
    if total == 0:
        return float("nan")
    middle = [(total + 1) // 2, total // 2 + 1]                     # 1-based ranks of the middle value(s)
    index = np.searchsorted(cumulative, middle[:1] if total % 2 else middle)
    return float((np.mean(index) + 0.5) * HISTOGRAM_BIN_MM)
