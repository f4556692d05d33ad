"""Procedural motions of the synthetic subject: the paper's acquisition protocol (supplementary "Acquisition
Protocol", Tab. "Motion Sequences") as 25 Hz joint rotations of the 31-joint CMU skeleton, plus the error
model of a markerless motion capture that turns the true motion into the `motion.bvh` a pipeline sees.

Skeleton contract (what `make_motion` needs)
- Any object with `parents` (J,) (-1 for the root, parents first), `offsets` (J, 3) metres (the root's: its
  rest world position) and joint names as `names` (formats.bvh.Skeleton) or `joint_names` (synthetic.body.Body).
  The 31 CMU names must be there (LeftHandIndex1 or MPFB2's LeftHandFinger1 for the index finger).
- Rest pose = T-pose bind with identity local rotations, so a joint's local frame at rest is the world frame
  and every local rotation below is written about world-at-rest axes.
- Y up, metres. The body's front and left are measured from the skeleton, not assumed: forward = the
  horizontal mean ankle -> ball-of-foot direction, left = up x forward, checked against the Left* joints
  (InputError for a mirrored skeleton). For MakeHuman hm08 this gives forward = +Z and left = +X; the mesh
  agrees (base.obj: the nose tip is the front-most head vertex, z = +0.168 m; the `Left` vertex group and the
  left eye have x > 0).

Joint frames and angles (`joint_angles`, `JOINT_LIMITS_DEG`)
Each joint j gets an anatomical frame from geometry: its bone direction d (rest direction to its main child;
a leaf uses its own offset; the root uses up), and two body directions t1, t2 (forward, back, up, down,
lateral, medial; lateral = the joint's own side, left for the midline). Axes: a1 = unit(d x t1),
a2 = unit(d x t2) orthogonalised against a1, a3 = a1 x a2 (= +-d). A rotation about a1 by a positive angle
turns the bone towards t1 (d' = d + angle (a1 x d), and a1 x d = t1 for t1 perpendicular to d), so:
  - left elbow, T-pose (d = +X, t1 = forward +Z): a1 = X x Z = -Y; flexion is about -Y, the hand swings
    forward; the right elbow's a1 = (-X) x Z = +Y. Both are "+flexion" in the table.
  - knee: d = -Y, t1 = back: a1 = (-Y) x (-Z) = +X; hip: t1 = forward: a1 = -X; ankle: t1 = up (dorsiflexion).
Cross products of mirrored vectors change sign (Ma x Mb = -M(a x b) for a reflection M), so the axes of a
right joint are minus the mirror images of the left ones, and equal angles give mirror-symmetric poses.
A local rotation is written swing-twist, R = exp(s1 a1 + s2 a2) exp(tw a3) R_ref: a twist tw about the
bone, then a swing (rotation vector perpendicular to the bone, components s1 about a1, s2 about a2), after
the chart's origin R_ref (identity, but see the shoulder). The chart is singular only for a swing of 180 deg
(the bone reversed), unlike Euler angles, whose gimbal lock would sit at a common pose. `joint_angles`
inverts it exactly; the limit table is in this chart, degrees, per joint and axis:
    s1 = towards t1 (flexion, forward, dorsiflexion...), s2 = towards t2, tw = about the bone.
Shoulder (LeftArm): measured from the T-pose rest, an arm raised overhead by forward flexion (elbow crease
facing back, the overhead triceps position) sits at twist +-180 (Codman's paradox), on the chart's seam. So
its chart starts from the arm turned (shortest arc) to point forward: R_ref, bone d = forward, t1 = up,
t2 = lateral. Then s1 = -90 hangs the arm, +90 raises it overhead, s2 = +90 is the T-pose, and the seam
(arm pointing straight back) is out of reach. Twist +90 is the anatomical neutral along the sagittal
flexion path (crease forward when hanging, up when the arm points forward, back when overhead); 0 is 90 deg
internal rotation at the side, or crease forward in the T-pose. For the forearm tw > 0 is supination (palm
down -> palm forward in the T-pose).

Motion construction (numbered as in the code)
1. A timeline (`_Timeline`): hold the neutral pose 0.4 s, ease (quintic smootherstep, C2) over a set-up time
   into the exercise's start pose, repetitions, ease back, hold. Repetitions run on a phase phi(t) whose rate
   ramps up from and down to zero (so phi is C3), with the count and tempo drawn from the seed; a repetition
   is the bell b(x) = smootherstep(1 - |2x - 1|) of a warped phase (slower eccentric half), C2 with a dwell at
   both ends. Everything else is smooth functions of these, so the motion is C2 and starts and ends at rest
   (zero velocity and acceleration) in the neutral pose.
2. Designed joint angles (trunk, head, clavicles, wrists, fingers, and hips/knees/ankles for the root
   placement), per exercise, with seed-drawn depth, amplitude, tempo and left/right asymmetry (a few %).
3. Arms: aimed, not angled: the upper-arm and forearm directions in the trunk frame (and for rows, deadlifts
   and push-ups hand targets in the world) go through a two-bone solver (`_two_bone_ik`) that gives the
   shoulder rotation and a pure hinge at the elbow; forearm pronation is a designed twist.
4. Contact. Standing exercises: the root is placed so the designed ankles sit on their rest positions, then
   two-bone leg IK puts each ankle exactly there and the ankle rotation makes the foot flat (rest
   orientation): the feet stay on the floor and do not slide. Walking (on a circle of seeded radius) and
   lunges: planned foot contacts (heel and ball rockers, flat feet, lifted swings), a designed pelvis path
   lowered (soft minimum) where a leg would not reach, and leg IK onto the plan. Push-ups: the straight body
   pivots on the balls of the feet (on the floor), the hands stay planted (arm IK), palms flat.

The floor is `floor_height(skeleton)`: BALL_HEIGHT_M below the rest balls of the feet (MakeHuman: the
LeftToeBase joint is 1.8 cm above the sole, joint-ground cube y = -0.818 m vs the joint's -0.800 m).

Protocol (`PROTOCOL`, `SPLIT`)
Part I warm-up (walking, squats, lunges, push-ups; arm rotation, shown in the paper's results figure,
is put here as the mobilisation that ends the warm-up), Part II two rounds of the five weighted exercises
(round 1 light, round 2 heavy), Part III the warm-up again. Every exercise is therefore performed twice;
shot names are `<exercise>_<round>`. Split by shot: the first performance of every exercise trains, the
second tests, so the test set holds unseen repetitions of every exercise (and, as in the paper's setup,
heavier loads and post-exercise muscle states than training).

Mocap error model (`mocap_pose_error`): see its docstring.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from soma_cli.body.kinematics import forward_kinematics
from soma_cli.body.rotations import axis_angle_to_matrix, matrix_to_quaternion
from soma_cli.errors import InputError
from soma_cli.synthetic.body import mirror_joint_name

EXERCISES: tuple[str, ...] = (
    "walking", "squats", "lunges", "push_ups", "arm_rotation",
    "bicep_curls", "overhead_triceps_extension", "military_press", "bent_over_rows", "deadlifts",
)
"""Exercise names, in protocol order (warm-up first, then the weighted routine)."""

STANDING_EXERCISES: tuple[str, ...] = tuple(e for e in EXERCISES if e != "push_ups")
"""Exercises with the feet on the floor (every one but push-ups)."""

WARM_UP = ("walking", "squats", "lunges", "push_ups", "arm_rotation")
ROUTINE = ("bicep_curls", "overhead_triceps_extension", "military_press", "bent_over_rows", "deadlifts")


@dataclass(frozen=True)
class Shot:
    """One recorded shot of the protocol: name `<exercise>_<round>`, the protocol part (1-3), and the
    load ("bodyweight", "light" or "heavy")."""

    name: str
    exercise: str
    round: int
    part: int
    load: str


PROTOCOL: tuple[Shot, ...] = (
    tuple(Shot(f"{e}_1", e, 1, 1, "bodyweight") for e in WARM_UP)
    + tuple(Shot(f"{e}_1", e, 1, 2, "light") for e in ROUTINE)
    + tuple(Shot(f"{e}_2", e, 2, 2, "heavy") for e in ROUTINE)
    + tuple(Shot(f"{e}_2", e, 2, 3, "bodyweight") for e in WARM_UP)
)
"""The session in recording order (module docstring, "Protocol")."""

SPLIT: dict[str, list[str]] = {
    "train": [s.name for s in PROTOCOL if s.round == 1],
    "test": [s.name for s in PROTOCOL if s.round == 2],
}
"""Shot names per split: round 1 of every exercise trains, round 2 tests."""


def protocol_shots(spec: str) -> tuple[str, ...]:
    """Shot names of PROTOCOL chosen by `spec`: "all" (protocol order), or comma-separated shot names
    ("squats_1") and exercise names ("squats": its rounds 1 and 2), once each in the order given (a shot's
    motion is drawn from the seed and its place in that order); InputError naming what is unknown."""
    names = [s.name for s in PROTOCOL]
    wanted = [part.strip() for part in spec.split(",") if part.strip()]
    if not wanted:
        raise InputError(f"--shots {spec!r}: give all, or shot or exercise names such as squats_1,bicep_curls")
    if wanted == ["all"]:
        return tuple(names)
    chosen: list[str] = []
    for part in wanted:
        if part in names:
            expanded = [part]
        elif part in EXERCISES:
            expanded = [s.name for s in sorted(PROTOCOL, key=lambda s: s.round) if s.exercise == part]
        else:
            raise InputError(f"--shots: unknown shot or exercise {part!r}; shots are {', '.join(names)} "
                             f"(or an exercise name for both its rounds, or all)")
        chosen += [n for n in expanded if n not in chosen]
    return tuple(chosen)


BALL_HEIGHT_M = 0.018
"""Height of the ball-of-foot joint (ToeBase) above the floor when standing (MakeHuman hm08)."""

FPS = 25.0

MIN_DURATION_S = 6.5
"""Shortest shot (seconds) that holds at least one repetition of every exercise for every seed (hold,
set-up, 0.8 of the slowest repetition, and back; overhead triceps extension: 2 (0.4 + 1.5) + 0.8 x 3.2)."""

# --------------------------------------------------------------------------------------------- joint frames

# joint (left-side or midline name) -> (child giving the bone direction, or None for the own offset, or
# "@up" for the world up; t1; t2)
_AXES = {
    "Hips": ("@up", "forward", "lateral"),
    "LowerBack": ("Spine", "forward", "lateral"),
    "Spine": ("Spine1", "forward", "lateral"),
    "Spine1": ("Neck", "forward", "lateral"),
    "Neck": ("Neck1", "forward", "lateral"),
    "Neck1": ("Head", "forward", "lateral"),
    "Head": (None, "forward", "lateral"),
    "LHipJoint": ("LeftUpLeg", "forward", "up"),
    "LeftUpLeg": ("LeftLeg", "forward", "lateral"),
    "LeftLeg": ("LeftFoot", "back", "lateral"),
    "LeftFoot": ("LeftToeBase", "up", "lateral"),
    "LeftToeBase": (None, "up", "lateral"),
    "LeftShoulder": ("LeftArm", "forward", "up"),
    "LeftArm": ("LeftForeArm", "up", "lateral"),  # chart from the arm pointing forward
    "LeftForeArm": ("LeftHand", "forward", "up"),
    "LeftHand": ("LeftFingerBase", "down", "forward"),
    "LeftFingerBase": ("LeftHandIndex1", "down", "forward"),
    "LeftHandIndex1": (None, "down", "forward"),
    "LThumb": (None, "down", "lateral"),
}

JOINT_LIMITS_DEG: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    # (s1 towards t1, s2 towards t2, twist about the bone), degrees, in the swing-twist chart of the module
    # docstring. Hips (the root) is free: it carries the global orientation and heading.
    "LHipJoint": ((0.0, 0.0), (0.0, 0.0), (0.0, 0.0)),  # rigid pelvis bone
    "LowerBack": ((-20.0, 35.0), (-20.0, 20.0), (-20.0, 20.0)),  # flexion, lateral bend, axial rotation
    "Spine": ((-15.0, 25.0), (-15.0, 15.0), (-15.0, 15.0)),
    "Spine1": ((-15.0, 25.0), (-15.0, 15.0), (-15.0, 15.0)),
    "Neck": ((-35.0, 35.0), (-20.0, 20.0), (-35.0, 35.0)),
    "Neck1": ((-25.0, 25.0), (-15.0, 15.0), (-25.0, 25.0)),
    "Head": ((-25.0, 25.0), (-15.0, 15.0), (-25.0, 25.0)),
    "LeftShoulder": ((-20.0, 25.0), (-10.0, 35.0), (-10.0, 10.0)),  # protraction, elevation (clavicle)
    "LeftArm": ((-140.0, 100.0), (-55.0, 130.0), (-100.0, 170.0)),  # up, out (from pointing forward), twist
    "LeftForeArm": ((-5.0, 150.0), (-10.0, 10.0), (-90.0, 90.0)),  # flexion, carrying angle, supination
    "LeftHand": ((-85.0, 80.0), (-35.0, 25.0), (-15.0, 15.0)),  # palmar flexion, radial dev., carpal twist
    "LeftFingerBase": ((-20.0, 70.0), (-15.0, 15.0), (-10.0, 10.0)),
    "LeftHandIndex1": ((-10.0, 100.0), (-10.0, 10.0), (-10.0, 10.0)),
    "LThumb": ((-30.0, 40.0), (-30.0, 30.0), (-30.0, 30.0)),
    "LeftUpLeg": ((-30.0, 130.0), (-30.0, 45.0), (-45.0, 45.0)),  # flexion, abduction, rotation
    "LeftLeg": ((-5.0, 150.0), (-8.0, 8.0), (-20.0, 20.0)),  # knee flexion
    "LeftFoot": ((-50.0, 45.0), (-25.0, 20.0), (-20.0, 20.0)),  # dorsiflexion (weight-bearing), eversion
    "LeftToeBase": ((-40.0, 75.0), (-10.0, 10.0), (-10.0, 10.0)),  # toe extension
}
"""Joint limits (degrees). Left-side names stand for both sides (mirrored frames: same numbers)."""

_RENAMED = {"LeftHandFinger1": "LeftHandIndex1", "RightHandFinger1": "RightHandIndex1"}
"""MPFB2's names for the CMU index-finger joints (read as the CMU names)."""




def _side_of(name: str) -> float:
    """+1 for a left joint, -1 for a right one, 0 on the midline."""
    if name.startswith("Left") or (name[:1] == "L" and name[1:2].isupper()):
        return 1.0
    if name.startswith("Right") or (name[:1] == "R" and name[1:2].isupper()):
        return -1.0
    return 0.0


def _canonical(name: str) -> str:
    """The left-side name standing for `name` in `_AXES` / `JOINT_LIMITS_DEG`."""
    return name if _side_of(name) >= 0 else mirror_joint_name(name)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perp(v, d):
    """Component of v (..., 3) perpendicular to unit d (..., 3)."""
    return v - np.sum(v * d, axis=-1, keepdims=True) * d


def _rot(axis, angle):
    """Rotation about unit axis (..., 3) by angle (...) radians -> (..., 3, 3)."""
    return axis_angle_to_matrix(np.asarray(axis) * np.asarray(angle)[..., None])


_REFERENCE_FORWARD = ("LeftArm",)
"""Joints whose chart starts from the bone turned (shortest arc) to the body's front (module docstring)."""


@dataclass
class _Rig:
    """The skeleton seen by the motion code: indices, rest geometry, body axes and joint frames."""

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    rest: np.ndarray  # (J, 3) rest world positions
    left: np.ndarray
    up: np.ndarray
    forward: np.ndarray
    side: np.ndarray  # (J,) +1 left, -1 right, 0 midline
    bone: np.ndarray  # (J, 3) unit bone direction
    frames: np.ndarray  # (J, 3, 3) columns a1, a2, a3
    reference: np.ndarray  # (J, 3, 3) chart origin (identity but for the shoulders)
    index: dict

    def j(self, name: str) -> int:
        return self.index[name]

    def pair(self, left_name: str) -> tuple[int, int]:
        return self.index[left_name], self.index[mirror_joint_name(left_name)]

    def direction(self, name: str, side: float) -> np.ndarray:
        """A named body direction (3,) in world coordinates; lateral/medial for `side` (0: left)."""
        lateral = self.left * (1.0 if side == 0 else side)
        return {"forward": self.forward, "back": -self.forward, "up": self.up, "down": -self.up,
                "lateral": lateral, "medial": -lateral}[name]

    def body(self, vectors, side: float) -> np.ndarray:
        """Vectors (..., 3) given as (lateral, up, forward) for `side` -> world (..., 3)."""
        v = np.asarray(vectors, dtype=np.float64)
        lateral = self.left * (1.0 if side == 0 else side)
        return v[..., :1] * lateral + v[..., 1:2] * self.up + v[..., 2:3] * self.forward

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @property
    def floor(self) -> float:
        """Floor height: BALL_HEIGHT_M below the lower rest ball of the feet."""
        return float(self.rest[list(self.pair("LeftToeBase")), 1].min() - BALL_HEIGHT_M)


def _joint_names(skeleton) -> list[str]:
    names = getattr(skeleton, "names", None)
    if names is None:
        names = getattr(skeleton, "joint_names", None)
    if names is None:
        raise InputError("skeleton: has neither `names` nor `joint_names`; pass a formats.bvh.Skeleton or a "
                         "synthetic.body.Body")
    return [str(n) for n in names]


def _rig(skeleton) -> _Rig:
    """Validate the skeleton and derive body axes and joint frames (module docstring)."""
    from soma_cli.body.kinematics import check_parents
    from soma_cli.synthetic.body import shortest_arc

    names = [_RENAMED.get(n, n) for n in _joint_names(skeleton)]
    try:
        parents = check_parents(skeleton.parents)
    except ValueError as err:
        raise InputError(f"skeleton: {err}; list every parent before its children") from None
    offsets = np.asarray(skeleton.offsets, dtype=np.float64).reshape(-1, 3)
    if not (len(names) == parents.size == len(offsets)):
        raise InputError(f"skeleton: {len(names)} names, {parents.size} parents and {len(offsets)} offsets; "
                         "they must match")
    needed = [n for left in _AXES for n in {left, mirror_joint_name(left)}]
    missing = [n for n in needed if n not in names]
    if missing:
        raise InputError(f"skeleton: joints {', '.join(missing)} missing; the motions need the 31-joint CMU "
                         "skeleton of synthetic.body")
    index = {n: k for k, n in enumerate(names)}
    rest = np.zeros_like(offsets)
    for k, p in enumerate(parents):
        rest[k] = offsets[k] + (rest[p] if p >= 0 else 0.0)

    up = np.array([0.0, 1.0, 0.0])
    if rest[index["Head"]][1] <= rest[index["Hips"]][1]:
        raise InputError("skeleton: the Head is not above the Hips; the motions need a Y-up skeleton")
    toes = rest[[index["LeftToeBase"], index["RightToeBase"]]].mean(0)
    ankles = rest[[index["LeftFoot"], index["RightFoot"]]].mean(0)
    forward = _perp(toes - ankles, up)
    if np.linalg.norm(forward) < 1e-3:
        raise InputError("skeleton: the feet have no horizontal length; cannot tell the body's front")
    forward = _unit(forward)
    left = np.cross(up, forward)
    if np.dot(rest[index["LeftUpLeg"]] - rest[index["RightUpLeg"]], left) <= 0:
        raise InputError("skeleton: the Left* joints are on the body's right (up x forward); the skeleton is "
                         "mirrored")

    n = len(names)
    side = np.array([_side_of(nm) for nm in names])
    bone = np.zeros((n, 3))
    frames = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    reference = frames.copy()
    rig = _Rig(names, parents, offsets, rest, left, up, forward, side, bone, frames, reference, index)
    for name in names:
        k = index[name]
        child, t1, t2 = _AXES.get(_canonical(name), (None, "forward", "lateral"))
        if child == "@up":
            d = up
        elif child is None:
            d = offsets[k]
        else:
            d = offsets[index[child if side[k] >= 0 else mirror_joint_name(child)]]
        d = d / np.linalg.norm(d)
        if _canonical(name) in _REFERENCE_FORWARD:
            reference[k] = shortest_arc(d, forward)
            d = forward
        a1 = np.cross(d, rig.direction(t1, side[k]))
        a2 = np.cross(d, rig.direction(t2, side[k]))
        if np.linalg.norm(a1) < 0.3 or np.linalg.norm(_perp(a2, _unit(a1))) < 0.3:
            raise InputError(f"skeleton: joint {name}'s bone is nearly along its {t1}/{t2} axis; the motions "
                             "need the T-pose CMU skeleton")
        a1 = _unit(a1)
        a2 = _unit(_perp(a2, a1))
        bone[k] = d
        frames[k] = np.stack([a1, a2, np.cross(a1, a2)], axis=1)
    return rig


def floor_height(skeleton) -> float:
    """Height (metres, Y) of the floor the skeleton stands on at rest: BALL_HEIGHT_M below the lower ball of
    the feet (the ToeBase joints)."""
    return _rig(skeleton).floor


# ------------------------------------------------------------------------------------ angles <-> rotations


def rotations_from_angles(angles_deg, skeleton) -> np.ndarray:
    """Swing-twist angles (T, J, 3) degrees (s1, s2, twist; module docstring) -> local rotations
    (T, J, 3, 3), the inverse of `joint_angles`."""
    return _rotations_from_angles(_rig(skeleton), angles_deg)


def _rotations_from_angles(rig: _Rig, angles_deg):
    """Swing-twist angles (..., J, 3) degrees -> local rotations (..., J, 3, 3):
    R_j = exp(s1 a1 + s2 a2) exp(tw a3) R_ref with (a1, a2, a3) the joint's frame, R_ref its chart origin."""
    a = np.radians(np.asarray(angles_deg, dtype=np.float64))
    swing = a[..., 0:1] * rig.frames[:, :, 0] + a[..., 1:2] * rig.frames[:, :, 1]
    twist = a[..., 2:3] * rig.frames[:, :, 2]
    return axis_angle_to_matrix(swing) @ axis_angle_to_matrix(twist) @ rig.reference


def joint_angles(local_rotations, skeleton) -> np.ndarray:
    """Local rotations (T, J, 3, 3) -> swing-twist angles (T, J, 3) degrees (s1, s2, twist), the inverse of
    the chart in the module docstring (R <- R R_ref^T first, d the chart's bone direction):
      1. d' = R d (d the rest bone direction); swing = rotation vector of the shortest arc d -> d',
         angle atan2(|d x d'|, d.d') about unit(d x d'); s1 = swing.a1, s2 = swing.a2;
      2. twist = R_swing^T R, a rotation about d; its angle about a3 from its quaternion (w, v):
         2 atan2(v.a3, w), wrapped to (-180, 180]."""
    rig = _rig(skeleton)
    r = np.asarray(local_rotations, dtype=np.float64) @ np.swapaxes(rig.reference, -1, -2)
    d = rig.bone
    d_new = np.einsum("tjab,jb->tja", r, d)
    cross = np.cross(d, d_new)
    sin = np.linalg.norm(cross, axis=-1)
    cos = np.sum(d * d_new, axis=-1)
    angle = np.arctan2(sin, cos)
    axis = cross / np.where(sin > 1e-12, sin, 1.0)[..., None]
    swing = angle[..., None] * axis
    s1 = np.sum(swing * rig.frames[:, :, 0], axis=-1)
    s2 = np.sum(swing * rig.frames[:, :, 1], axis=-1)
    tw = _twist_angle(np.swapaxes(axis_angle_to_matrix(swing), -1, -2) @ r, rig.frames[:, :, 2])
    return np.degrees(np.stack([s1, s2, tw], axis=-1))


def _twist_angle(rotations, axis):
    """Angle (...) radians in (-pi, pi] of the part of rotations (..., 3, 3) about unit axis (..., 3) (the
    twist of a swing-twist split): 2 atan2(v.axis, w) of the quaternion (w, v)."""
    q = matrix_to_quaternion(rotations)
    angle = 2.0 * np.arctan2(np.sum(q[..., 1:] * axis, axis=-1), q[..., 0])
    return (angle + np.pi) % (2 * np.pi) - np.pi


def joint_limit_violations(local_rotations, skeleton, tolerance_deg: float = 0.0) -> list[str]:
    """Every (joint, axis) whose angle leaves `JOINT_LIMITS_DEG` by more than `tolerance_deg` in any frame,
    as lines "Joint axis: range [lo, hi] outside [lo_lim, hi_lim]" (empty when all frames are within)."""
    names = _joint_names(skeleton)
    angles = joint_angles(local_rotations, skeleton)
    problems = []
    for k, name in enumerate(names):
        limits = JOINT_LIMITS_DEG.get(_canonical(_RENAMED.get(name, name)))
        if limits is None:
            continue
        for axis, (lo, hi) in enumerate(limits):
            values = angles[:, k, axis]
            if values.min() < lo - tolerance_deg or values.max() > hi + tolerance_deg:
                problems.append(f"{name} {('s1', 's2', 'twist')[axis]}: range [{values.min():.1f}, "
                                f"{values.max():.1f}] outside [{lo:g}, {hi:g}]")
    return problems


def _world(rig: _Rig, local, root_translation):
    """FK -> (world rotations (T, J, 3, 3), world positions (T, J, 3))."""
    translations = np.broadcast_to(rig.offsets, local.shape[:-3] + rig.offsets.shape).copy()
    translations[..., 0, :] = root_translation
    world = forward_kinematics(rig.parents, local, translations)
    return world[..., :3, :3], world[..., :3, 3]


# ----------------------------------------------------------------------------------------------- timing


def _smootherstep(x):
    """Quintic 6x^5 - 15x^4 + 10x^3 on [0, 1], clamped: 0 -> 1 with zero 1st and 2nd derivative at both
    ends (C2)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def _bump(x):
    """sin^4(pi x) on [0, 1], 0 outside: a C3 bump."""
    inside = (x > 0) & (x < 1)
    return np.where(inside, np.sin(np.pi * np.clip(x, 0, 1)) ** 4, 0.0)


def _blend(a, b, w):
    """(1 - w) a + w b with w (T,) broadcast over trailing axes."""
    w = np.asarray(w)[(...,) + (None,) * (np.ndim(a) - 1)] if np.ndim(a) > 1 else w
    return (1.0 - w) * a + w * b


def _bell(x, dwell: float = 0.0):
    """smootherstep(1 - |2x - 1|) with a dwell of `dwell` at both ends and the peak; 0 outside [0, 1]: a
    C2 bump from 0 up to 1 (at x = 1/2) and back."""
    tri = np.clip(1.0 - np.abs(2.0 * np.asarray(x, dtype=np.float64) - 1.0), 0.0, 1.0)
    return _smootherstep((tri - dwell) / (1.0 - 2.0 * dwell))


@dataclass
class _Timeline:
    """Per-frame timing of a shot (module docstring, step 1).

    t: (T,) seconds; envelope: (T,) 0 -> 1 -> 0, the ease into and out of the exercise pose;
    phase: (T,) repetition phase, 0 .. n_reps, rate zero outside the repetitions; n_reps."""

    t: np.ndarray
    envelope: np.ndarray
    phase: np.ndarray
    n_reps: int

    def rep(self, eccentric: float = 0.0, dwell: float = 0.1, which=None):
        """Repetition profile (T,) in [0, 1]: 0 at the start pose, 1 at the far end of the movement.
        eccentric in (-1, 1) stretches the first half (x -> x - k sin(2 pi x) / (2 pi)); `which` = "even" /
        "odd" keeps only those repetitions (alternating sides), zero in the others."""
        phi = np.clip(self.phase, 0.0, self.n_reps)
        count = np.floor(phi)
        x = phi - count
        bell = _bell(x - eccentric * np.sin(2 * np.pi * x) / (2 * np.pi), dwell)
        if which is not None:
            keep = (count % 2 == 0) if which == "even" else (count % 2 == 1)
            bell = np.where(keep, bell, 0.0)
        return bell


def _timeline(n_frames: int, fps: float, rng, *, rep_period_s: float, setup_s: float,
              hold_s: float = 0.4, exercise: str = "") -> _Timeline:
    t = np.arange(n_frames) / fps
    end = t[-1]
    envelope = _smootherstep((t - hold_s) / setup_s) * _smootherstep((end - hold_s - t) / setup_s)
    start, stop = hold_s + setup_s, end - hold_s - setup_s
    active = stop - start
    if active < 0.8 * rep_period_s:
        need = 2 * (hold_s + setup_s) + 0.8 * rep_period_s + 1 / fps  # a shot of T frames spans (T - 1) / fps
        raise InputError(f"duration {end + 1 / fps:.2f} s is too short for {exercise}: it needs at least "
                         f"{np.ceil(need * 10) / 10:.1f} s (hold, set-up, one repetition, and back); ask for a "
                         "longer shot")
    n_reps = max(1, int(round(active / rep_period_s)))
    u = np.clip((t - start) / active, 0.0, 1.0)
    ramp = min(0.5, 0.5 * rep_period_s / active)
    jitter = 1.0 + 0.08 * np.sin(2 * np.pi * rng.uniform(0.5, 1.5) * u + rng.uniform(0, 2 * np.pi))
    rate = _smootherstep(u / ramp) * _smootherstep((1.0 - u) / ramp) * jitter
    cumulative = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]))])
    phase = n_reps * cumulative / cumulative[-1]
    return _Timeline(t, envelope, phase, n_reps)


# ------------------------------------------------------------------------------------------- two-bone IK


def _two_bone_ik(root_position, parent_rotation, upper_offset, lower_offset, hinge, target, pole):
    """Two-bone limb (hip-knee-ankle, shoulder-elbow-wrist) onto a target, bending about a fixed hinge.

    root_position (T, 3): world position of the upper joint; parent_rotation (T, 3, 3): world rotation of
    its parent; upper_offset (3,): rest offset of the middle joint (the upper bone); lower_offset (3,):
    rest offset of the end joint; hinge (3,): unit hinge axis of the middle joint (its a1), rest frame;
    target (T, 3): world position for the end joint; pole (T, 3): world direction the middle joint should
    point to (away from the root -> target line). Returns (upper local (T, 3, 3), middle local (T, 3, 3)).
      1. bend theta about h: |d1 + R(h, theta) d2| = |target - root|. With d2 = d2p + d2q (along h / across),
         d1.R d2 = c + A cos theta + B sin theta = c + rho cos(theta - theta_e), A = d1.d2q,
         B = d1.(h x d2q), c = d1.d2p: theta = theta_e + acos(x), x clipped to [-1, 1] (straight when
         out of reach).
      2. upper joint: the frame [v, k, v x k] of the local root->end direction v and the knee side k (h x v,
         signed to the side the middle joint bulges) is turned onto [D, p, D x p], D the world root->target
         direction, p the pole made perpendicular to D.
    """
    d1, d2, h = (np.asarray(x, dtype=np.float64) for x in (upper_offset, lower_offset, hinge))
    d2p = np.dot(d2, h) * h
    d2q = d2 - d2p
    a, b, c = np.dot(d1, d2q), np.dot(d1, np.cross(h, d2q)), np.dot(d1, d2p)
    rho, theta_e = np.hypot(a, b), np.arctan2(b, a)
    reach = target - root_position
    distance = np.linalg.norm(reach, axis=-1)
    x = (distance ** 2 - d1 @ d1 - d2 @ d2 - 2 * c) / (2 * rho)
    bend = theta_e + np.arccos(np.clip(x, -1.0, 1.0))
    middle = _rot(h, bend)
    v = _unit(d1 + middle @ d2)
    # the side the middle joint bulges to, at a clearly bent reference pose
    ref_lower = _rot(h, np.array(theta_e + 0.5)) @ d2
    ref_v = _unit(d1 + ref_lower)
    sign = np.sign(np.dot(_perp(d1, ref_v), np.cross(h, ref_v)))
    k = sign * _unit(_perp(np.cross(h, v), v))
    local_frame = np.stack([v, k, np.cross(v, k)], axis=-1)
    big_d = reach / distance[..., None]
    p = _unit(_perp(pole, big_d))
    world_frame = np.stack([big_d, p, np.cross(big_d, p)], axis=-1)
    upper_world = world_frame @ np.swapaxes(local_frame, -1, -2)
    return np.swapaxes(parent_rotation, -1, -2) @ upper_world, middle


def _aim_arm(rig: _Rig, local, side_name: str, upper_dir, fore_dir, elbow_hint):
    """Arm pose from the upper-arm and forearm directions (T, 3) in the trunk (Spine1) frame, as
    (lateral, up, forward) of that side; elbow_hint (T, 3) likewise, where the elbow points when the arm is
    nearly straight. Writes the shoulder joint and the elbow hinge into `local` (T, J, 3, 3)."""
    s = 1.0 if side_name == "Left" else -1.0
    arm, fore, hand = (rig.j(side_name + n) for n in ("Arm", "ForeArm", "Hand"))
    clavicle = rig.j(side_name + "Shoulder")
    l1, l2 = np.linalg.norm(rig.offsets[fore]), np.linalg.norm(rig.offsets[hand])
    u, w = _unit(rig.body(upper_dir, s)), _unit(rig.body(fore_dir, s))
    target = l1 * u + l2 * w
    elbow = l1 * u
    pole = _perp(elbow, _unit(target)) + 0.02 * _unit(rig.body(elbow_hint, s))
    n = len(u)
    upper, middle = _two_bone_ik(np.zeros((n, 3)), local[:, clavicle], rig.offsets[fore],
                                 rig.offsets[hand], rig.frames[fore][:, 0], target, pole)
    local[:, arm] = upper
    local[:, fore] = middle @ local[:, fore]  # keep the designed forearm twist (set before)


def _rotate_towards(u, towards, angle_deg):
    """Unit directions u (T, 3) turned by angle (T,) degrees towards `towards` (T, 3) (in their plane)."""
    a = np.radians(angle_deg)[..., None]
    return np.cos(a) * u + np.sin(a) * _unit(_perp(towards, u))


# ------------------------------------------------------------------------------------------ the exercises


@dataclass
class ExerciseMotion:
    """A synthetic motion. local_rotations: (T, J, 3, 3) float64 (identity = the T-pose bind);
    root_translation: (T, 3) float64 metres, the root joint's world position (offsets[0] at rest, the BVH
    root position channels); fps; exercise; seed; n_reps."""

    exercise: str
    fps: float
    seed: int
    n_reps: int
    local_rotations: np.ndarray
    root_translation: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.local_rotations.shape[0])


class _Pose:
    """Designed angles (T, J, 3) degrees starting from the neutral standing pose."""

    NEUTRAL = {  # left-side / midline joint: (s1, s2, twist)
        "LeftShoulder": (0.0, -4.0, 0.0),
        "LeftForeArm": (0.0, 0.0, 0.0),
        "LeftFingerBase": (8.0, 0.0, 0.0),
        "LeftHandIndex1": (12.0, 0.0, 0.0),
        "LThumb": (5.0, 0.0, 0.0),
        "LeftUpLeg": (2.0, 0.0, 0.0),
        "LeftLeg": (5.0, 0.0, 0.0),
        "LeftFoot": (3.0, 0.0, 0.0),
    }
    ARM_NEUTRAL = ((0.17, -1.0, 0.02), (0.12, -1.0, 0.2), (0.0, 0.0, -1.0))  # upper, fore, elbow hint

    def __init__(self, rig: _Rig, n: int, rng):
        self.rig, self.n = rig, n
        self.angles = np.zeros((n, rig.n_joints, 3))
        for name, value in self.NEUTRAL.items():
            self.set(name, *(np.full(n, v) for v in value))
        self.asym = {1.0: 1.0 + rng.uniform(-0.04, 0.04), -1.0: 1.0 + rng.uniform(-0.04, 0.04)}
        self.arms = {}
        self.set_arms(*(np.broadcast_to(np.array(v), (n, 3)) for v in self.ARM_NEUTRAL))

    def add(self, name, s1=0.0, s2=0.0, tw=0.0, both=True, scale_sides=True):
        """Add angles (T,) or scalars to a joint (and its mirror when `both`)."""
        names = [name, mirror_joint_name(name)] if both and mirror_joint_name(name) != name else [name]
        for nm in names:
            k = self.rig.j(nm)
            f = self.asym[self.rig.side[k]] if scale_sides and self.rig.side[k] != 0 else 1.0
            self.angles[:, k, 0] += f * np.asarray(s1, dtype=np.float64)
            self.angles[:, k, 1] += f * np.asarray(s2, dtype=np.float64)
            self.angles[:, k, 2] += f * np.asarray(tw, dtype=np.float64)

    def set(self, name, s1, s2, tw):
        k = self.rig.j(name)
        self.angles[:, k] = np.stack(np.broadcast_arrays(s1, s2, tw), axis=-1)
        if mirror_joint_name(name) != name:
            self.angles[:, self.rig.j(mirror_joint_name(name))] = self.angles[:, k]

    def set_arms(self, upper, fore, hint, side=None):
        for s in (("Left", "Right") if side is None else (side,)):
            self.arms[s] = (np.asarray(upper, float), np.asarray(fore, float), np.asarray(hint, float))

    def arm_blend(self, key, weight, side=None):
        """Blend the current arm directions towards key = (upper, fore, hint) (each (T, 3) or (3,)) by
        weight (T,)."""
        for s in (("Left", "Right") if side is None else (side,)):
            current = self.arms[s]
            new = [np.broadcast_to(np.asarray(k, float), (self.n, 3)) for k in key]
            self.arms[s] = tuple(_blend(c, k, weight) for c, k in zip(current, new))

    def legs(self, thigh_pitch, shank_tilt, pelvis_pitch):
        """Sagittal leg angles for a flat-footed stance (module docstring, step 2): thigh forward pitch tau
        from vertical, shank forward tilt s, pelvis (root) forward pitch p give hip flexion tau + p, knee
        flexion tau + s, ankle dorsiflexion s (exact only for parallel hinge axes; step 4 makes it exact)."""
        self.add("Hips", s1=pelvis_pitch)
        self.add("LeftUpLeg", s1=thigh_pitch + pelvis_pitch)
        self.add("LeftLeg", s1=thigh_pitch + shank_tilt)
        self.add("LeftFoot", s1=shank_tilt)

    def rotations(self):
        """Local rotations (T, J, 3, 3): the designed angles, then the aimed arms (step 3). The forearm's
        designed angles must be a pure twist (pronation/supination); it is kept after the elbow hinge."""
        local = _rotations_from_angles(self.rig, self.angles)
        self.forearm_twist = {s: local[:, self.rig.j(s + "ForeArm")].copy() for s in ("Left", "Right")}
        for side, (upper, fore, hint) in self.arms.items():
            _aim_arm(self.rig, local, side, upper, fore, hint)
        return local


def _softmin(values, tau: float, axis: int = -1):
    """Smooth minimum -tau log sum exp(-x / tau) along `axis` (<= min, within tau log n of it)."""
    low = values.min(axis=axis, keepdims=True)
    total = np.sum(np.exp(-(values - low) / tau), axis=axis, keepdims=True)
    return np.squeeze(low - tau * np.log(total), axis=axis)


def _limb_reach(rig: _Rig, middle: int, end: int, flexion_rad: float) -> float:
    """Distance from a two-bone limb's upper joint to its end joint with the middle hinge flexed by
    `flexion_rad` from straight (the limb's longest reach at 0), as in `_two_bone_ik` step 1."""
    d1, d2, h = rig.offsets[middle], rig.offsets[end], rig.frames[middle][:, 0]
    d2p = np.dot(d2, h) * h
    d2q = d2 - d2p
    rho = np.hypot(np.dot(d1, d2q), np.dot(d1, np.cross(h, d2q)))
    return float(np.sqrt(d1 @ d1 + d2 @ d2 + 2 * np.dot(d1, d2p) + 2 * rho * np.cos(flexion_rad)))


_FOOT_POINTS = ("LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase")


def foot_clearance(local_rotations, root_translation, skeleton) -> np.ndarray:
    """Height of each foot point above its standing height, (T, 4) metres, columns LeftFoot (ankle),
    LeftToeBase (ball), RightFoot, RightToeBase. 0 = where that joint is when standing on the floor; the
    lower of a foot's two points is its contact with the floor."""
    rig = _rig(skeleton)
    _, positions = _world(rig, np.asarray(local_rotations, float), np.asarray(root_translation, float))
    index = [rig.j(n) for n in _FOOT_POINTS]
    return positions[:, index, 1] - rig.rest[index, 1]


def _leg_ik(rig: _Rig, local, rotations, positions, side: str, ankle_target, pole, foot_world):
    """Leg IK onto `ankle_target` (T, 3) with the knee towards `pole` (T, 3) and the foot's world rotation
    `foot_world` (T, 3, 3); writes UpLeg, Leg and Foot into `local` (rotations/positions: current FK)."""
    hipjoint = rig.j(side[0] + "HipJoint")
    upleg, leg, foot = (rig.j(side + n) for n in ("UpLeg", "Leg", "Foot"))
    upper, middle = _two_bone_ik(positions[:, upleg], rotations[:, hipjoint], rig.offsets[leg],
                                 rig.offsets[foot], rig.frames[leg][:, 0], ankle_target, pole)
    local[:, upleg], local[:, leg] = upper, middle
    shank_world = rotations[:, hipjoint] @ upper @ middle
    local[:, foot] = np.swapaxes(shank_world, -1, -2) @ foot_world


def _arm_ik(pose: "_Pose", local, root, targets):
    """World-space arm IK: targets {side: (wrist target (T, 3), elbow pole (T, 3))}; writes the shoulder
    joint and the elbow (hinge, then the designed forearm twist) into `local`."""
    rig = pose.rig
    rotations, positions = _world(rig, local, root)
    for side, (target, pole) in targets.items():
        arm, fore, hand = (rig.j(side + n) for n in ("Arm", "ForeArm", "Hand"))
        upper, middle = _two_bone_ik(positions[:, arm], rotations[:, rig.j(side + "Shoulder")],
                                     rig.offsets[fore], rig.offsets[hand], rig.frames[fore][:, 0],
                                     target, pole)
        local[:, arm] = upper
        local[:, fore] = middle @ pose.forearm_twist[side]


def _standing_contact(pose: "_Pose", local, arm_targets=None):
    """Step 4 for a flat-footed stance: root placed so the designed ankles sit on their rest positions (mean
    of both feet), then leg IK onto the rest ankles (knees forward), feet flat and toes at rest.
    arm_targets: optional callable (world rotations, world positions) -> {side: (wrist target, elbow pole)}
    evaluated on the pose with the arms as aimed. Returns (local rotations, root translation)."""
    rig, n = pose.rig, local.shape[0]
    rest_root = np.broadcast_to(rig.offsets[0], (n, 3))
    _, positions = _world(rig, local, rest_root)
    ankles = list(rig.pair("LeftFoot"))
    root = rest_root + (rig.rest[ankles][None] - positions[:, ankles]).mean(axis=1)
    rotations, positions = _world(rig, local, root)
    flat = np.broadcast_to(np.eye(3), (n, 3, 3))
    for side in ("Left", "Right"):
        foot, toe = rig.j(side + "Foot"), rig.j(side + "ToeBase")
        _leg_ik(rig, local, rotations, positions, side, np.broadcast_to(rig.rest[foot], (n, 3)),
                np.broadcast_to(rig.forward, (n, 3)), flat)
        local[:, toe] = np.eye(3)
    if arm_targets is not None:
        _arm_ik(pose, local, root, arm_targets(*_world(rig, local, root)))
    return local, root


def _grip(pose: "_Pose", weight):
    """Fingers closed round a dumbbell or bar handle, eased in by weight (T,)."""
    pose.add("LeftFingerBase", s1=30 * weight, scale_sides=False)
    pose.add("LeftHandIndex1", s1=55 * weight, scale_sides=False)
    pose.add("LThumb", s1=15 * weight, scale_sides=False)


def _hanging_hands(rig: _Rig, rotations, positions, weight, extension: float, pull=None, pull_weight=None):
    """Wrist targets for arms hanging from the shoulders under a bar (deadlift, row), world space.

    The hands hang straight below the shoulders at `extension` x the arm's longest reach, 3 cm in front;
    `pull` = (down, anterior) metres along the trunk: the row's top position, reached at pull_weight = 1.
    Elbows point back along the trunk and out. The targets blend from the aimed neutral arms (hand and
    elbow side as they are) by `weight` (T,), so the set-up is continuous."""
    spine1 = rig.j("Spine1")
    trunk_up = rotations[:, spine1] @ rig.up
    trunk_front = rotations[:, spine1] @ rig.forward
    targets = {}
    for side, s in (("Left", 1.0), ("Right", -1.0)):
        arm, fore, hand = (rig.j(side + n) for n in ("Arm", "ForeArm", "Hand"))
        reach = extension * _limb_reach(rig, fore, hand, 0.0)
        shoulder = positions[:, arm]
        target = shoulder - reach * rig.up + 0.03 * rig.forward
        if pull is not None:
            top = shoulder - pull[0] * trunk_up + pull[1] * trunk_front - 0.03 * s * rig.left
            target = _blend(target, top, pull_weight)
        pole = 0.4 * s * rig.left - 0.9 * trunk_front
        line = _unit(positions[:, hand] - shoulder)
        neutral_pole = _perp(positions[:, fore] - shoulder, line) + 0.02 * _unit(_perp(-trunk_front, line))
        targets[side] = (_blend(positions[:, hand], target, weight),
                         _blend(_unit(neutral_pole), _unit(pole), weight))
    return targets


def _squats(rig: _Rig, n: int, fps: float, rng):
    """Bodyweight squats: hips, knees and ankles flex together, the trunk leans, the arms reach forward."""
    tl = _timeline(n, fps, rng, rep_period_s=rng.uniform(2.8, 3.6), setup_s=0.6, exercise="squats")
    r = tl.rep(eccentric=0.25, dwell=0.1)
    pose = _Pose(rig, n, rng)
    pelvis = rng.uniform(20.0, 30.0)
    pose.legs(rng.uniform(75.0, 90.0) * r, rng.uniform(22.0, 32.0) * r, pelvis * r)
    pose.add("LowerBack", s1=rng.uniform(4.0, 10.0) * r)
    pose.add("Spine", s1=3.0 * r)
    pose.add("Neck", s1=-0.45 * pelvis * r)
    pose.add("Head", s1=-0.15 * pelvis * r)
    pose.add("LeftShoulder", s1=8.0 * r)
    pose.arm_blend(((0.15, -0.05, 1.0), (0.08, 0.0, 1.0), (1.0, -0.3, 0.0)), r)
    local, root = _standing_contact(pose, pose.rotations())
    return local, root, tl.n_reps


def _deadlifts(rig: _Rig, n: int, fps: float, rng):
    """Barbell deadlifts: hip hinge with a flat back and moderate knee bend, arms straight under the
    shoulders, overhand grip."""
    tl = _timeline(n, fps, rng, rep_period_s=rng.uniform(3.0, 4.0), setup_s=1.0, exercise="deadlifts")
    r = tl.rep(eccentric=0.15, dwell=0.1)
    e = tl.envelope
    pose = _Pose(rig, n, rng)
    pelvis = rng.uniform(50.0, 62.0)
    pose.legs(rng.uniform(40.0, 55.0) * r, rng.uniform(10.0, 18.0) * r, pelvis * r)
    pose.add("LowerBack", s1=-4.0 * r)
    pose.add("Spine", s1=-2.0 * r)
    pose.add("Neck", s1=-0.45 * pelvis * r)
    pose.add("Head", s1=-0.1 * pelvis * r)
    _grip(pose, e)
    pose.add("LeftForeArm", tw=-60.0 * e)

    def arms(rotations, positions):
        return _hanging_hands(rig, rotations, positions, e, extension=0.993)

    local, root = _standing_contact(pose, pose.rotations(), arms)
    return local, root, tl.n_reps


def _bent_over_rows(rig: _Rig, n: int, fps: float, rng):
    """Barbell bent-over rows: hinge into a flat-backed forward lean (set-up), then pull the bar from
    hanging arms to the lower chest, elbows going up and back, shoulder blades retracting."""
    tl = _timeline(n, fps, rng, rep_period_s=rng.uniform(2.2, 3.0), setup_s=1.2, exercise="bent_over_rows")
    e = tl.envelope
    r = tl.rep(eccentric=-0.2, dwell=0.1)  # quick pull, slow lowering
    pose = _Pose(rig, n, rng)
    pelvis = rng.uniform(45.0, 60.0)
    pose.legs(rng.uniform(12.0, 20.0) * e, rng.uniform(8.0, 12.0) * e, pelvis * e)
    pose.add("LowerBack", s1=-5.0 * e)
    pose.add("Neck", s1=-0.5 * pelvis * e)
    pose.add("Head", s1=-0.1 * pelvis * e)
    pose.add("LeftShoulder", s1=-12.0 * r)
    _grip(pose, e)
    pose.add("LeftForeArm", tw=-60.0 * e)
    pull = (rng.uniform(0.18, 0.24), rng.uniform(0.14, 0.18))

    def arms(rotations, positions):
        return _hanging_hands(rig, rotations, positions, e, extension=0.985, pull=pull, pull_weight=r)

    local, root = _standing_contact(pose, pose.rotations(), arms)
    return local, root, tl.n_reps


def _bicep_curls(rig: _Rig, n: int, fps: float, rng):
    """Dumbbell curls, both arms together or alternating (seed): elbow flexion from ~10 to 125-140 deg with
    the elbow drifting slightly forward (shoulder flexion), supinated forearms, slight wrist curl."""
    tl = _timeline(n, fps, rng, rep_period_s=rng.uniform(2.3, 3.1), setup_s=0.8, exercise="bicep_curls")
    e = tl.envelope
    alternate = bool(rng.random() < 0.5)
    pose = _Pose(rig, n, rng)
    _grip(pose, e)
    pose.add("LeftForeArm", tw=rng.uniform(60.0, 80.0) * e)
    reps = {}
    for side, which in (("Left", "even"), ("Right", "odd")):
        r = tl.rep(eccentric=-0.2, dwell=0.08, which=which if alternate else None)
        flexion = 10.0 + (rng.uniform(125.0, 140.0) - 10.0) * r
        upper = _unit(np.stack([np.full(n, 0.12), -np.ones(n), 0.04 + 0.22 * r], axis=-1))
        fore = _rotate_towards(upper, np.broadcast_to([0.0, 0.0, 1.0], (n, 3)), flexion)
        pose.set_arms(upper, fore, np.broadcast_to([0.0, 0.0, -1.0], (n, 3)), side=side)
        pose.angles[:, rig.j(side + "Hand"), 0] += 12.0 * r
        reps[side] = r
    pose.add("LowerBack", s1=-1.5 * (reps["Left"] + reps["Right"]))
    local, root = _standing_contact(pose, pose.rotations())
    return local, root, tl.n_reps


def _overhead_triceps_extension(rig: _Rig, n: int, fps: float, rng):
    """Overhead triceps extension with one dumbbell behind the head: the arms rise forward to overhead
    (shoulder flexion, the elbow crease turning from front to back as it does along the sagittal path)
    while the elbows bend, then the elbows extend from 120-135 deg (hands behind the head, medial) to
    20-35 deg and flex again."""
    tl = _timeline(n, fps, rng, rep_period_s=rng.uniform(2.4, 3.2), setup_s=1.5,
                   exercise="overhead_triceps_extension")
    e = tl.envelope
    r = tl.rep(eccentric=0.2, dwell=0.08)
    pose = _Pose(rig, n, rng)
    _grip(pose, e)
    bottom, top = rng.uniform(120.0, 135.0), rng.uniform(20.0, 35.0)
    raised = np.radians(rng.uniform(160.0, 168.0)) * e  # flexion path: 0 hanging, 90 forward, 180 up
    upper = _unit(np.stack([0.17 + 0.01 * e, -np.cos(raised), np.sin(raised)], axis=-1))
    crease = np.stack([-0.7 * e, np.sin(raised), np.cos(raised)], axis=-1)  # ahead along the path, inwards
    flexion = _blend(np.full(n, 10.0), bottom - (bottom - top) * r, e)
    fore = _rotate_towards(upper, crease, flexion)
    pose.set_arms(upper, fore, -crease)
    pose.add("LeftShoulder", s2=15.0 * e)
    pose.add("LowerBack", s1=-4.0 * e)
    local, root = _standing_contact(pose, pose.rotations())
    return local, root, tl.n_reps


def _military_press(rig: _Rig, n: int, fps: float, rng):
    """Standing military press: the bar cleaned to the front rack (set-up: upper arms forward-down and out,
    forearms vertical), pressed overhead to near lock-out and lowered; shoulder blades elevate at the top."""
    tl = _timeline(n, fps, rng, rep_period_s=rng.uniform(2.2, 3.0), setup_s=1.5, exercise="military_press")
    e = tl.envelope
    r = tl.rep(eccentric=-0.15, dwell=0.1)
    pose = _Pose(rig, n, rng)
    _grip(pose, e)
    rack = ((0.55, -0.55, 0.62), (0.1, 1.0, 0.12), (0.2, -1.0, 0.6))
    lock = ((0.32, 1.0, 0.12), (0.22, 1.0, 0.05), (1.0, 0.0, 0.0))
    press = [_blend(np.broadcast_to(np.array(a), (n, 3)), np.broadcast_to(np.array(b), (n, 3)), r)
             for a, b in zip(rack, lock)]
    neutral = [np.broadcast_to(np.array(v), (n, 3)) for v in _Pose.ARM_NEUTRAL]
    lift = 6.0 * e * (1.0 - e)  # the forearm swings up through forward while cleaning the bar
    fore = _blend(neutral[1], press[1], e) + lift[:, None] * [0.0, 0.0, 1.0]
    pose.set_arms(_blend(neutral[0], press[0], e), fore, _blend(neutral[2], press[2], e))
    pose.add("LeftShoulder", s2=15.0 * r * e)
    pose.add("LowerBack", s1=-3.0 * r * e)
    local, root = _standing_contact(pose, pose.rotations())
    return local, root, tl.n_reps


def _arm_rotation(rig: _Rig, n: int, fps: float, rng):
    """Arm circles (shoulder circumduction) with the arms out to the side: forward circles, then backward,
    cone half-angle 20-35 deg; one repetition = one circle."""
    tl = _timeline(n, fps, rng, rep_period_s=rng.uniform(1.0, 1.5), setup_s=1.2, exercise="arm_rotation")
    e = tl.envelope
    start, stop = 0.4 + 1.2, tl.t[-1] - 0.4 - 1.2
    amplitude = np.tan(np.radians(rng.uniform(20.0, 35.0))) * _smootherstep((tl.t - start) / 0.8) \
        * _smootherstep((stop - tl.t) / 0.8)
    reverse = 1.0 - 2.0 * _smootherstep(((tl.t - start) / (stop - start) - 0.42) / 0.16)
    angle = 2 * np.pi * np.cumsum(np.gradient(tl.phase) * reverse)
    upper = np.stack([np.ones(n), 0.05 + amplitude * np.cos(angle), 0.12 + amplitude * np.sin(angle)], -1)
    upper = _unit(upper)
    fore = _rotate_towards(upper, np.broadcast_to([0.0, 0.0, 1.0], (n, 3)), np.full(n, 5.0))
    pose = _Pose(rig, n, rng)
    pose.arm_blend((upper, fore, np.broadcast_to([0.0, 0.0, -1.0], (n, 3))), e)
    pose.add("LeftShoulder", s2=6.0 * e)
    local, root = _standing_contact(pose, pose.rotations())
    return local, root, tl.n_reps


HEEL_BACK_M = 0.05
"""Heel contact point behind the ankle joint (MakeHuman hm08 foot); the ball's contact point is under the
ToeBase joint, both on the floor."""
WALK_KNEE_MIN_DEG = 5.0
"""Knee flexion kept in walking at least (the pelvis is lowered to keep both feet in reach)."""
_FOOT_FLAT, _HEEL_OFF, _TOE_OFF = 0.12, 0.3, 0.6
"""Gait-cycle phases (from heel strike) of foot-flat, heel-off and toe-off; swing is _TOE_OFF..1."""
_MID_STANCE = 0.25
"""Phase at which the pelvis passes over the plant: halfway between heel strike and toe-off once the
ball rocker's forward shift is counted, so that both ends of the stance are equally in reach."""


def _path(s, turn: float, radius: float, rig: _Rig):
    """A circle through the start, heading forward, turning left (turn = +1) or right (-1).
    s: (...) arc length -> (offset (..., 3), heading (..., 3), yaw (...) radians about up)."""
    yaw = turn * s / radius
    heading = np.cos(yaw)[..., None] * rig.forward + np.sin(yaw)[..., None] * rig.left
    offset = radius * (np.sin(s / radius)[..., None] * rig.forward
                       + turn * (1.0 - np.cos(s / radius))[..., None] * rig.left)
    return offset, heading, yaw


def _walking(rig: _Rig, n: int, fps: float, rng):
    """Walking on a circle (radius 2.5-3.5 m, either way), built from planned foot contacts like a gait
    cycle (per foot, phase psi from its heel strike): heel strike with the toes up, rolling onto the flat
    foot (psi 0-0.12), flat until heel-off (0.3), rolling onto the ball to toe-off (0.6, the toes stay on
    the floor), then the swing to the next plant (lifted). Plants are one stride apart along the path and
    land where the pelvis will be at mid-stance (psi 0.25); the pelvis follows the path at the gait's
    speed with vertical bob (high at mid-stance, 4.5-5.5 cm lower at double support, as the legs'
    geometry needs) and lateral sway, lowered further where a leg would not reach.
    The gait amplitude (pelvis and arm motion, step width, how far the plants advance) grows over 3/4
    stride from the first plant and fades over 3/4 stride before the last ones, which are the standing
    stance, so the shot starts and ends in the neutral pose; each step's lift and rocker angles scale with
    its length. Leg IK puts every foot exactly on its plan: no sliding, the stance foot on the floor."""
    tl = _timeline(n, fps, rng, rep_period_s=rng.uniform(1.0, 1.15), setup_s=0.3, exercise="walking")
    phi, n_strides = tl.phase, tl.n_reps
    stride, width = rng.uniform(1.1, 1.25), rng.uniform(0.07, 0.11)
    strike, push = np.radians(rng.uniform(10.0, 15.0)), np.radians(rng.uniform(40.0, 50.0))
    lift, bob, sway = rng.uniform(0.01, 0.03), rng.uniform(0.045, 0.055), rng.uniform(0.015, 0.025)
    turn, radius = float(rng.choice([-1.0, 1.0])), rng.uniform(2.5, 3.5)
    swing = rng.uniform(10.0, 18.0)

    def ramp(x):  # gait amplitude: plants up to x = 3/4 (each foot's first) and from x = n - 3/4 stand at
        # rest, so that at phi = 0 and phi = n both feet are flat with no step pending
        return _smootherstep((x - 0.5 - _MID_STANCE) / 0.75) * _smootherstep((n_strides - 0.75 - x) / 0.75)

    grid = np.linspace(-2.0, n_strides + 2.0, 200 * (n_strides + 4) + 1)
    distance = np.concatenate([[0.0], np.cumsum(0.5 * (ramp(grid[1:]) + ramp(grid[:-1])) * np.diff(grid))])

    def travelled(x):  # pelvis path length (metres) at stride phase x
        return stride * np.interp(x, grid, distance)

    amp = ramp(phi)
    start = _perp(rig.rest[0], rig.up)
    floor = rig.floor

    pose = _Pose(rig, n, rng)
    cycle = 2 * np.pi * phi
    for side, s, offset in (("Left", 1.0, 0.0), ("Right", -1.0, 0.5)):
        ph = phi + offset
        beta = np.radians(-swing * pose.asym[s] * amp * np.cos(2 * np.pi * ph))
        upper = np.stack([np.full(n, 0.15), -np.cos(beta), np.sin(beta)], axis=-1)
        elbow = 12.0 + amp * (8.0 - 6.0 * np.cos(2 * np.pi * ph))
        fore = _rotate_towards(_unit(upper), np.broadcast_to([0.0, 0.0, 1.0], (n, 3)), elbow)
        pose.set_arms(upper, fore, np.broadcast_to([0.0, 0.0, -1.0], (n, 3)), side=side)
    pose.add("Hips", s1=3.0 * amp, s2=-3.0 * amp * np.sin(cycle), tw=-4.0 * amp * np.cos(cycle))
    pose.add("LowerBack", s2=2.0 * amp * np.sin(cycle))
    pose.add("Spine1", tw=3.0 * amp * np.cos(cycle))
    pose.add("Neck", tw=1.0 * amp * np.cos(cycle))
    local = pose.rotations()
    offset_p, heading_p, yaw_p = _path(travelled(phi), turn, radius, rig)
    local[:, 0] = _rot(rig.up, yaw_p) @ local[:, 0]

    # feet: plants, rockers and swings
    targets, foot_world, toe_local, knee_pole = {}, {}, {}, {}
    for side, s, offset in (("Left", 1.0, 0.0), ("Right", -1.0, 0.5)):
        ankle, ball = rig.rest[rig.j(side + "Foot")], rig.rest[rig.j(side + "ToeBase")]
        rel = ankle - rig.rest[0]
        to_heel = np.array([0.0, floor - ankle[1], 0.0]) - HEEL_BACK_M * rig.forward  # ankle -> heel point
        to_ball = _perp(ball - ankle, rig.up) + (floor - ankle[1]) * rig.up  # ankle -> ball point
        c = phi - offset
        k = np.floor(c)
        psi = c - k

        def plant(kk):
            """Flat-foot ankle position (T, 3) and yaw (T,) of plant kk (T,)."""
            x = kk + offset + _MID_STANCE
            o, h, yaw = _path(travelled(x), turn, radius, rig)
            lateral = _blend(np.full(len(kk), np.dot(rel, rig.left)), np.full(len(kk), s * width), ramp(x))
            position = (start + o + np.dot(rel, rig.forward) * h + lateral[:, None] * np.cross(rig.up, h)
                        + ankle[1] * rig.up)
            return position, yaw

        def step(a, b):
            """Size of the step between two plants, 0..1 of a full stride: scales its lift and rockers."""
            return np.clip(np.linalg.norm(_perp(b - a, rig.up), axis=1) / stride, 0.0, 1.0)

        def on_floor(position, yaw, pitch):
            """Ankle of a foot rolled by `pitch` (toes up > 0) about its heel or ball point, and the foot's
            world rotation."""
            turn_r = _rot(rig.up, yaw)
            roll = _rot(rig.left, -pitch)
            lever = np.where((pitch > 0)[:, None], to_heel, to_ball)
            pivot = position + (turn_r @ lever[..., None])[..., 0]
            return pivot - (turn_r @ roll @ lever[..., None])[..., 0], turn_r @ roll

        here, yaw_here = plant(k)
        there, yaw_there = plant(k + 1)
        size_in, size_out = step(plant(k - 1)[0], here), step(here, there)

        def stance_pitch(psi_):
            """Foot pitch (T,) in stance: heel rocker to foot-flat, flat, ball rocker to toe-off."""
            return (strike * size_in * (1 - _smootherstep(psi_ / _FOOT_FLAT))
                    - push * size_out * _push_off(np.clip((psi_ - _HEEL_OFF) / (_TOE_OFF - _HEEL_OFF), 0, 1)))

        stance = psi < _TOE_OFF
        pitch_stance = stance_pitch(psi)
        stance_ankle, stance_rot = on_floor(here, yaw_here, pitch_stance)
        # swing: quintic Hermite from the toe-off state (position, velocity, acceleration of the rocker)
        # to the heel strike at the next plant (at rest), so the foot leaves the floor still rolling
        span, h = 1.0 - _TOE_OFF, 1e-3
        x = np.clip((psi - _TOE_OFF) / span, 0.0, 1.0)
        ankles = [on_floor(here, yaw_here, stance_pitch(np.full(n, _TOE_OFF - i * h)))[0] for i in range(3)]
        velocity = (3 * ankles[0] - 4 * ankles[1] + ankles[2]) / (2 * h) * span
        acceleration = (ankles[0] - 2 * ankles[1] + ankles[2]) / h ** 2 * span ** 2
        land, _ = on_floor(there, yaw_there, strike * size_out)
        swing_ankle = _hermite5(x, ankles[0], velocity, acceleration, land) \
            + (size_out * lift * _bump(x))[:, None] * rig.up
        rate = -size_out * push * _push_off(1.0, 1) / (_TOE_OFF - _HEEL_OFF) * span
        curvature = -size_out * push * _push_off(1.0, 2) / (_TOE_OFF - _HEEL_OFF) ** 2 * span ** 2
        pitch_swing = _hermite5(x, -size_out * push, rate, curvature, size_out * strike)
        toe_swing = _hermite5(x, -size_out * push, rate, curvature, np.zeros(n))
        yaw_foot = np.where(stance, yaw_here, _blend(yaw_here, yaw_there, _smootherstep(x)))
        swing_rot = _rot(rig.up, yaw_foot) @ _rot(rig.left, -pitch_swing)
        knee_pole[side] = _rot(rig.up, yaw_foot) @ rig.forward
        targets[side] = np.where(stance[:, None], stance_ankle, swing_ankle)
        foot_world[side] = np.where(stance[:, None, None], stance_rot, swing_rot)
        toe_local[side] = _rot(rig.left, np.where(stance, np.minimum(pitch_stance, 0.0), toe_swing))

    # pelvis: along the path, bobbing and swaying, lowered where a leg would not reach
    root = start + offset_p + (sway * amp * np.sin(cycle))[:, None] * np.cross(rig.up, heading_p)
    height = rig.rest[0, 1] - amp * (0.012 + bob * 0.5 * (1 - np.cos(2 * cycle - 4 * np.pi * _MID_STANCE)))
    root = root + height[:, None] * rig.up
    root[:, 1] = _pelvis_in_reach(rig, local, root, targets, WALK_KNEE_MIN_DEG, 0.01)
    rotations, positions = _world(rig, local, root)
    for side in ("Left", "Right"):
        _leg_ik(rig, local, rotations, positions, side, targets[side], knee_pole[side], foot_world[side])
        local[:, rig.j(side + "ToeBase")] = toe_local[side]
    return local, root, tl.n_reps


def _push_off(x, derivative: int = 0):
    """Ball-rocker profile on x in [0, 1]: smootherstep(0.8 x) / smootherstep(0.8), starting at rest (zero
    rate and acceleration) and ending still rolling; `derivative` 1 or 2 gives d/dx, d2/dx2."""
    x = np.asarray(x, dtype=np.float64)
    u, scale = 0.65 * x, 1.0 / _smootherstep(0.65)
    if derivative == 0:
        return scale * _smootherstep(u)
    if derivative == 1:
        return scale * 0.65 * 30.0 * u * u * (1 - u) ** 2
    return scale * 0.65 ** 2 * 60.0 * u * (1 - u) * (1 - 2 * u)


def _hermite5(x, p0, v0, a0, p1):
    """Quintic Hermite on x in [0, 1] (T,) from value p0, slope v0 and curvature a0 (per unit x) at 0 to p1
    at 1 with zero slope and curvature; values (T,) or (T, 3)."""
    x = np.asarray(x)
    h0 = 1 - 10 * x ** 3 + 15 * x ** 4 - 6 * x ** 5
    h1 = x - 6 * x ** 3 + 8 * x ** 4 - 3 * x ** 5
    h2 = 0.5 * x ** 2 - 1.5 * x ** 3 + 1.5 * x ** 4 - 0.5 * x ** 5
    h3 = 10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5
    if np.ndim(p0) > 1:
        h0, h1, h2, h3 = (b[:, None] for b in (h0, h1, h2, h3))
    return p0 * h0 + v0 * h1 + a0 * h2 + p1 * h3


def _pelvis_in_reach(rig: _Rig, local, root, targets, knee_min_deg: float, tau: float):
    """Root height (T,): the soft minimum (temperature tau metres) of the designed height root[:, 1] and,
    per leg, the highest root that keeps the ankle target within the leg's reach at knee_min_deg flexion."""
    n = local.shape[0]
    _, rel = _world(rig, local, np.zeros((n, 3)))
    heights = [root[:, 1]]
    for side, target in targets.items():
        hip = rel[:, rig.j(side + "UpLeg")]
        reach = _limb_reach(rig, rig.j(side + "Leg"), rig.j(side + "Foot"), np.radians(knee_min_deg))
        across = _perp(root + hip - target, rig.up)
        room = np.sqrt(np.maximum(reach ** 2 - np.sum(across ** 2, axis=1), 1e-6))
        heights.append(target[:, 1] - hip[:, 1] + room)
    return _softmin(np.stack(heights, axis=1), tau)


LUNGE_KNEE_MIN_DEG = 8.0
"""Knee flexion kept in the lunges' legs at least (the pelvis is lowered to keep both feet in reach)."""


def _lunges(rig: _Rig, n: int, fps: float, rng):
    """Forward lunges, alternating legs: the lead foot steps out (lifted, toes up) and lands flat, the
    pelvis moves forward and drops, the rear heel rises onto the ball of the foot (toes flat), then back.
    Pelvis height is the designed drop, lowered further (soft minimum) where a leg would not reach."""
    tl = _timeline(n, fps, rng, rep_period_s=rng.uniform(2.6, 3.4), setup_s=0.3, exercise="lunges")
    phi = np.clip(tl.phase, 0.0, tl.n_reps)
    count = np.floor(phi)
    u = phi - count
    first = rng.choice([1.0, -1.0])
    lead = np.where(count % 2 == 0, first, -first)
    step, drop = rng.uniform(0.62, 0.78), rng.uniform(0.26, 0.34)
    heel, lift_height = np.radians(rng.uniform(35.0, 50.0)), rng.uniform(0.05, 0.08)
    out = _smootherstep(u / 0.35) - _smootherstep((u - 0.65) / 0.35)
    lift = lift_height * (_bump(u / 0.35) + _bump((u - 0.65) / 0.35))
    depth = _smootherstep((u - 0.05) / 0.4) - _smootherstep((u - 0.55) / 0.4)
    forward = 0.42 * step * (_smootherstep(u / 0.45) - _smootherstep((u - 0.55) / 0.45))
    heel_rise = heel * (_smootherstep((u - 0.1) / 0.35) - _smootherstep((u - 0.55) / 0.35))

    pose = _Pose(rig, n, rng)
    pose.add("Hips", s1=6.0 * depth)
    pose.add("LowerBack", s1=-3.0 * depth)
    pose.add("Neck", s1=-3.0 * depth)
    for side, s in (("Left", 1.0), ("Right", -1.0)):
        beta = np.radians(12.0 * depth * np.where(lead == -s, 1.0, -0.5))
        upper = np.stack([np.full(n, 0.17), -np.cos(beta), np.sin(beta)], axis=-1)
        fore = _rotate_towards(_unit(upper), np.broadcast_to([0.0, 0.0, 1.0], (n, 3)), 15.0 + 10.0 * depth)
        pose.set_arms(upper, fore, np.broadcast_to([0.0, 0.0, -1.0], (n, 3)), side=side)
    local = pose.rotations()

    # feet: the lead ankle steps, the rear foot pivots about its ball
    targets, foot_world, toe_local = {}, {}, {}
    for side, s in (("Left", 1.0), ("Right", -1.0)):
        ankle, ball = rig.rest[rig.j(side + "Foot")], rig.rest[rig.j(side + "ToeBase")]
        is_lead = (lead == s)[:, None]
        lead_target = ankle + (step * out)[:, None] * rig.forward + lift[:, None] * rig.up
        rise = _rot(rig.left, heel_rise)
        rear_target = ball + rise @ (ankle - ball)
        targets[side] = np.where(is_lead, lead_target, rear_target)
        toes_up = _rot(rig.left, -np.radians(12.0) * lift / lift_height)
        foot_world[side] = np.where(is_lead[..., None], toes_up, rise)
        toe_local[side] = np.where(is_lead[..., None], np.eye(3), np.swapaxes(rise, -1, -2))

    # pelvis: designed path, lowered where a leg would not reach
    root = np.broadcast_to(rig.rest[0], (n, 3)) + forward[:, None] * rig.forward
    root[:, 1] -= drop * depth
    root[:, 1] = _pelvis_in_reach(rig, local, root, targets, LUNGE_KNEE_MIN_DEG, 0.008)

    rotations, positions = _world(rig, local, root)
    for side in ("Left", "Right"):
        _leg_ik(rig, local, rotations, positions, side, targets[side], np.broadcast_to(rig.forward, (n, 3)),
                foot_world[side])
        local[:, rig.j(side + "ToeBase")] = toe_local[side]
    return local, root, tl.n_reps


PUSH_UP_BALL_HEIGHT_M = 0.02
"""Ball-of-foot joint above the floor in the plank (on the toe pads)."""
PUSH_UP_WRIST_HEIGHT_M = 0.035
"""Wrist joint above the floor with the palm flat."""


def _push_ups(rig: _Rig, n: int, fps: float, rng):
    """Push-ups from the high plank: a straight body pivoting on the balls of the feet, hands planted under
    the shoulders (a little wider, fingers forward and 10 deg out), elbows flexing from 8-15 deg at the top
    to 85-100 deg at the bottom, pointing back and out; shoulder blades retract at the bottom."""
    tl = _timeline(n, fps, rng, rep_period_s=rng.uniform(2.0, 2.8), setup_s=0.6, exercise="push_ups")
    r = tl.rep(eccentric=0.2, dwell=0.08)
    pose = _Pose(rig, n, rng)
    pose.set("LeftUpLeg", 2.0, 0.0, 0.0)
    pose.set("LeftLeg", 3.0, 0.0, 0.0)
    pose.set("LeftFoot", rng.uniform(0.0, 8.0), 0.0, 0.0)
    pose.set("LeftToeBase", rng.uniform(50.0, 62.0), 0.0, 0.0)
    pose.set("LeftFingerBase", 0.0, 0.0, 0.0)
    pose.set("LeftHandIndex1", 0.0, 0.0, 0.0)
    pose.add("LowerBack", s1=-2.0)
    pose.add("Neck", s1=-12.0)
    pose.add("LeftShoulder", s1=8.0 - 14.0 * r)
    floor = rig.floor
    anchor_y = floor + PUSH_UP_BALL_HEIGHT_M
    balls = list(rig.pair("LeftToeBase"))
    shoulders = list(rig.pair("LeftArm"))
    hips = rig.j("Hips")

    def relative(beta_deg, frames):
        """Shoulders relative to the mean ball of the feet for body inclinations beta (m,) degrees."""
        angles = pose.angles[frames].copy()
        angles[:, hips, 0] = 90.0 - beta_deg
        local = _rotations_from_angles(rig, angles)
        _, rel = _world(rig, local, np.zeros((len(angles), 3)))
        return rel[:, shoulders] - rel[:, balls].mean(axis=1, keepdims=True), rel[:, balls].mean(axis=1)

    fore, hand = rig.pair("LeftForeArm"), rig.pair("LeftHand")
    reach_top = _limb_reach(rig, fore[0], hand[0], np.radians(rng.uniform(8.0, 15.0)))
    reach_bottom = _limb_reach(rig, fore[0], hand[0], np.radians(rng.uniform(85.0, 100.0)))
    spread = (np.array([1.0, -1.0])[:, None] * 0.07 * rig.left + 0.02 * rig.forward)
    wrist_y = floor + PUSH_UP_WRIST_HEIGHT_M - anchor_y

    def hands_under(beta):
        rel, _ = relative(np.array([beta]), [0])
        h = _perp(rel[0], rig.up) + spread
        return h + wrist_y * rig.up, rel[0]

    def solve(distance_of, target, lo, hi):
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if distance_of(mid) < target else (lo, mid)
        return 0.5 * (lo + hi)

    beta_top = solve(lambda b: np.linalg.norm(np.subtract(*hands_under(b)), axis=1).mean(), reach_top, 2.0, 45.0)
    hands, _ = hands_under(beta_top)
    deepest = [int(np.argmax(r))]  # the shoulder blades retract at the bottom: solve in that frame
    beta_bottom = solve(lambda b: np.linalg.norm(relative(np.array([b]), deepest)[0][0] - hands, axis=1).mean(),
                        reach_bottom, 0.0, beta_top)
    beta = beta_top + (beta_bottom - beta_top) * r
    pose.angles[:, hips, 0] = 90.0 - beta
    local = pose.rotations()
    _, ball_rel = relative(np.array([beta_top]), [0])
    anchor = np.array(rig.rest[0], dtype=np.float64) + _perp(ball_rel[0], rig.up)
    anchor = _perp(anchor, rig.up) + anchor_y * rig.up
    _, rel = _world(rig, local, np.zeros((n, 3)))
    root = anchor - rel[:, balls].mean(axis=1)

    targets = {}
    for k, (side, s) in enumerate((("Left", 1.0), ("Right", -1.0))):
        pole = np.broadcast_to(0.7 * s * rig.left - 0.7 * rig.forward + 0.1 * rig.up, (n, 3))
        targets[side] = (np.broadcast_to(anchor + hands[k], (n, 3)), pole)
    _arm_ik(pose, local, root, targets)
    _flat_hands(pose, local, root)
    return local, root, tl.n_reps


def _flat_hands(pose: "_Pose", local, root):
    """Palms flat on the floor, fingers forward and 10 deg out: the hand's world rotation is a turn about up;
    the part of it about the forearm's axis goes to the forearm (pronation), the rest to the wrist.
    With M = G_forearm^T G_hand_target and M^T = S T (swing-twist about the forearm axis a):
    M = T^T S^T, forearm local <- forearm local T^T, hand local = S^T."""
    rig = pose.rig
    rotations, _ = _world(rig, local, root)
    for side, s in (("Left", 1.0), ("Right", -1.0)):
        fore, hand = rig.j(side + "ForeArm"), rig.j(side + "Hand")
        target = _rot(rig.up, np.full(len(local), -s * np.radians(80.0)))
        m_t = np.swapaxes(np.swapaxes(rotations[:, fore], -1, -2) @ target, -1, -2)
        a = rig.frames[fore][:, 2]
        twist = _rot(a, _twist_angle(m_t, a))
        swing = m_t @ np.swapaxes(twist, -1, -2)
        local[:, fore] = local[:, fore] @ np.swapaxes(twist, -1, -2)
        local[:, hand] = np.swapaxes(swing, -1, -2)


_BUILDERS = {
    "walking": _walking, "squats": _squats, "lunges": _lunges, "push_ups": _push_ups,
    "arm_rotation": _arm_rotation, "bicep_curls": _bicep_curls,
    "overhead_triceps_extension": _overhead_triceps_extension, "military_press": _military_press,
    "bent_over_rows": _bent_over_rows, "deadlifts": _deadlifts,
}


def make_motion(exercise: str, skeleton, *, duration_s: float, fps: float = FPS, seed: int) -> ExerciseMotion:
    """One shot of `exercise` on `skeleton` (module docstring: skeleton contract, steps 1-4).

    duration_s: shot length (MIN_DURATION_S or more always works; shorter ones may, depending on the
    exercise and its seeded tempo, else InputError); fps: frame rate (the paper's 25 Hz); seed: >= 0,
    draws tempo, repetition count,
    depth and amplitude, and the left/right asymmetry; the same (exercise, skeleton, duration, fps, seed)
    gives the same motion bit for bit. Returns an ExerciseMotion with T = round(duration_s * fps) frames."""
    if exercise not in _BUILDERS:
        raise InputError(f"unknown exercise {exercise!r}; choose one of {', '.join(EXERCISES)}")
    if not (np.isfinite(fps) and fps > 0):
        raise InputError(f"fps={fps}: the frame rate must be a positive number (e.g. 25)")
    if int(seed) != seed or seed < 0:
        raise InputError(f"seed={seed}: the seed must be a non-negative integer")
    n = int(round(float(duration_s) * fps))
    if n < 2:
        raise InputError(f"duration {duration_s} s at {fps} fps gives no motion; ask for a longer shot")
    rig = _rig(skeleton)
    rng = np.random.default_rng([int(seed), EXERCISES.index(exercise)])
    local, root, n_reps = _BUILDERS[exercise](rig, n, float(fps), rng)
    return ExerciseMotion(exercise, float(fps), int(seed), int(n_reps), np.ascontiguousarray(local),
                          np.ascontiguousarray(root))


# -------------------------------------------------------------------------------------------- mocap error


def _band_limited(rng, n_frames: int, n_series: int, sigma_frames: float):
    """Gaussian-filtered white noise (n_frames, n_series): a stationary, smooth (C-infinity) process with
    amplitude response exp(-(2 pi f sigma_t)^2 / 2); generated with 4 sigma of margin at both ends so the
    shot's ends are not special."""
    from scipy.ndimage import gaussian_filter1d

    pad = int(np.ceil(4.0 * sigma_frames)) + 1
    white = rng.standard_normal((n_frames + 2 * pad, n_series))
    return gaussian_filter1d(white, sigma_frames, axis=0, mode="nearest")[pad:pad + n_frames]


def _scaled(vectors, rms):
    """(T, K, 3) vectors scaled so that sqrt(mean over T of |v|^2) = rms for each K."""
    current = np.sqrt(np.mean(np.sum(vectors ** 2, axis=-1), axis=0))
    return vectors * (rms / np.where(current > 0, current, 1.0))[None, :, None]


def mocap_pose_error(local_rotations, root_translation, *, seed: int, fps: float = FPS,
                     noise_deg: float = 0.25, noise_band_hz: float = 3.0, bias_deg: float = 0.25,
                     bias_period_s: float = 20.0, translation_noise_m: float = 0.0015):
    """The true motion as a markerless mocap would report it: (local rotations (T, J, 3, 3), root
    translation (T, 3) metres) -> the same, corrupted.

    1. Noise, per joint: a rotation vector n_j(t) (radians) whose three components are white Gaussian noise
       low-pass filtered by a Gaussian kernel of sigma_t = 1 / (2 pi noise_band_hz) seconds (amplitude
       response exp(-(f / noise_band_hz)^2 / 2): -4.3 dB at noise_band_hz, -17 dB at twice it), so the
       error is temporally correlated jitter of a few Hz, not frame-to-frame white noise. Scaled so that
       its RMS angle over the shot, sqrt(mean_t |n_j|^2), is noise_deg for every joint (the mean angle of
       an isotropic Gaussian rotation vector is sqrt(8 / (3 pi)) = 0.92 of its RMS).
    2. Bias, per joint: the same construction with sigma_t = bias_period_s / (2 pi), RMS angle bias_deg:
       over a shot shorter than bias_period_s it is close to a constant offset of a few degrees, over a
       long one a slow drift.
    3. R'_j = R_j exp([b_j + n_j]x): the error acts in the joint's own frame (the root's included).
    4. Root translation: t' = t + m(t), m built like the noise (same band), RMS |m| = translation_noise_m.
    Defaults (0.25 deg noise, 0.25 deg bias, 1.5 mm root): errors compound along the 31-joint chains;
    0.6 + 0.6 deg gave 8.8 mm mean skin error from the pose alone on the LBS-skinned body, which drowned the
    soft-tissue signal the model is meant to learn (the paper's LBS P90 is dominated by soft tissue), and
    a model trained on a few hundred frames memorised the pose noise of its training shots instead of the
    flesh. At 0.25 deg the residuals of the demo subject's tracked markers are ~3 mm without the soft
    tissue (the error of a good optical mocap solve) against 3-5 mm mean / 11-15 mm P90 of soft tissue.
    The same seed gives the same error."""
    rotations = np.asarray(local_rotations, dtype=np.float64)
    translation = np.asarray(root_translation, dtype=np.float64)
    n, j = rotations.shape[:2]
    if rotations.shape != (n, j, 3, 3) or translation.shape != (n, 3):
        raise ValueError(f"expected rotations (T, J, 3, 3) and root translation (T, 3), got {rotations.shape} "
                         f"and {translation.shape}")
    for name, value in (("noise_deg", noise_deg), ("bias_deg", bias_deg),
                        ("translation_noise_m", translation_noise_m)):
        if not (np.isfinite(value) and value >= 0):
            raise InputError(f"{name}={value}: must be a non-negative number")
    for name, value in (("noise_band_hz", noise_band_hz), ("bias_period_s", bias_period_s), ("fps", fps)):
        if not (np.isfinite(value) and value > 0):
            raise InputError(f"{name}={value}: must be a positive number")
    rng = np.random.default_rng([int(seed), 7919])
    noise_sigma = fps / (2 * np.pi * noise_band_hz)
    noise = _band_limited(rng, n, 3 * j, noise_sigma).reshape(n, j, 3)
    bias = _band_limited(rng, n, 3 * j, fps * bias_period_s / (2 * np.pi)).reshape(n, j, 3)
    shift = _band_limited(rng, n, 3, noise_sigma).reshape(n, 1, 3)
    error = _scaled(noise, np.radians(noise_deg)) + _scaled(bias, np.radians(bias_deg))
    corrupted = rotations @ axis_angle_to_matrix(error)
    return corrupted, translation + _scaled(shift, translation_noise_m)[:, 0]


# ----------------------------------------------------------------------------------- recording-sized shots

RECORDING_SEGMENT_S = (30.0, 60.0)
"""Length range (seconds) of one exercise segment of a recording (`recording_plan`)."""

RETURN_SPEED_M_S = 0.8
"""Mean speed of the glide back to the start mark after a segment that ends elsewhere (walking); the glide
is at least 1 s long (to turn the body back) and at most half its segment."""


@dataclass(frozen=True)
class RecordingSegment:
    """One exercise of a recording: a PROTOCOL shot performed for n_frames frames with its own seed."""

    shot: Shot
    n_frames: int
    seed: int


@dataclass(frozen=True)
class RecordingPiece:
    """A stretch of a recording's motion: an exercise segment, or the glide between two segments
    (shot None). local_rotations (n, J, 3, 3), root_translation (n, 3), the true motion; seen_rotations,
    seen_translation, the same with the mocap error; load: the shot's load name ("bodyweight" for glides)."""

    shot: Shot | None
    local_rotations: np.ndarray
    root_translation: np.ndarray
    seen_rotations: np.ndarray
    seen_translation: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.local_rotations.shape[0])

    @property
    def load(self) -> str:
        return "bodyweight" if self.shot is None else self.shot.load


def recording_plan(duration_s: float, *, seed: int, fps: float = FPS) -> list[RecordingSegment]:
    """The protocol performed over and over to fill a recording of `duration_s` seconds: segments of
    PROTOCOL's shots in recording order (wrapping around), each RECORDING_SEGMENT_S long (drawn from the
    seed) with its own motion seed, so every lap of the protocol differs in tempo, repetition count, depth and
    asymmetry. The last segment takes what is left (a remainder shorter than MIN_DURATION_S goes to the one
    before). Glides between segments (`recording_motion`) count towards the duration: the frames of the
    whole recording are round(duration_s * fps), exactly."""
    total = int(round(float(duration_s) * fps))
    shortest = int(np.ceil(MIN_DURATION_S * fps))
    if total < shortest:
        raise InputError(f"a recording of {duration_s:g} s is too short: it needs at least {MIN_DURATION_S} s "
                         f"({MIN_DURATION_S / 60:.3f} minutes), one repetition of the slowest exercise")
    rng = np.random.default_rng([int(seed), 4243])
    lo, hi = (int(round(s * fps)) for s in RECORDING_SEGMENT_S)
    lengths: list[int] = []
    left = total
    while left > 0:
        n = int(rng.integers(lo, hi + 1))
        if left - n < shortest:
            n = left
        lengths.append(n)
        left -= n
    return [RecordingSegment(PROTOCOL[k % len(PROTOCOL)], n, int(seed) * 100_003 + k) for k, n in enumerate(lengths)]


def _glide(last_rotations, last_root, next_rotations, next_root, n: int):
    """n frames from one pose to another (both excluded): slerp of every joint and a smootherstep of the root
    position, the way back to the start mark (feet slide: this is a scale fixture's join, not an exercise)."""
    from soma_cli.body.rotations import slerp

    w = _smootherstep(np.arange(1, n + 1) / (n + 1))
    rotations = slerp(np.broadcast_to(last_rotations, (n,) + last_rotations.shape),
                      np.broadcast_to(next_rotations, (n,) + next_rotations.shape), w[:, None])
    root = last_root[None] + w[:, None] * (next_root - last_root)[None]
    return rotations, root


def recording_motion(skeleton, plan: list[RecordingSegment], *, fps: float = FPS, error_seed: int = 0):
    """The motion of a recording, one piece at a time (bounded memory: two segments are held at a time):
    yields RecordingPiece per segment of `plan` and, where a segment ends away from where the next one
    starts (walking ends somewhere on its circle), a glide back of distance / RETURN_SPEED_M_S seconds (1 s
    at least, half the segment at most) taken from the segment (made that much shorter, so it still ends at
    rest), so the recording is continuous and has exactly sum(n_frames) frames. Each piece gets its own mocap error (`mocap_pose_error`, seeded
    per piece): the error restarts at piece boundaries, a step of a fraction of a degree."""

    def motion_of(segment):
        return make_motion(segment.shot.exercise, skeleton, duration_s=segment.n_frames / fps, fps=fps,
                           seed=segment.seed)

    following = motion_of(plan[0]) if plan else None
    for k, segment in enumerate(plan):
        motion, following = following, (motion_of(plan[k + 1]) if k + 1 < len(plan) else None)
        rotations, root = motion.local_rotations, motion.root_translation
        n, glide = segment.n_frames, 0
        if following is not None:
            next_rot, next_root = following.local_rotations[0], following.root_translation[0]

            def needed(rotations, root):  # glide frames from this end to the next start (0: none needed)
                distance = float(np.linalg.norm(root[-1] - next_root))
                cosine = (np.trace(np.swapaxes(rotations[-1], -1, -2) @ next_rot, axis1=-2, axis2=-1) - 1) / 2
                turn = float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))).max())
                if distance <= 0.005 and turn <= 0.5:
                    return 0
                return min(max(int(round(fps)), int(np.ceil(distance / RETURN_SPEED_M_S * fps))), n // 2)

            want = needed(rotations, root)
            for _ in range(8):  # the exercise again, shorter by the glide, so it still ends at rest before
                if want <= glide:  # gliding; a shorter walk ends elsewhere on its circle: until the glide fits
                    break
                glide = want
                shorter = make_motion(segment.shot.exercise, skeleton, duration_s=(n - glide) / fps, fps=fps,
                                      seed=segment.seed)
                rotations, root = shorter.local_rotations, shorter.root_translation
                want = needed(rotations, root)
        pieces = [(segment.shot, rotations, root)]
        if glide:
            pieces.append((None,) + _glide(rotations[-1], root[-1], next_rot, next_root, glide))
        for j, (shot, rot, translation) in enumerate(pieces):
            seen_rot, seen_root = mocap_pose_error(rot, translation, seed=int(error_seed) * 7 + 2 * segment.seed + j,
                                                   fps=fps)
            yield RecordingPiece(shot, rot, translation, seen_rot, seen_root)
