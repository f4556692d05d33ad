"""Retargeting a motion from another skeleton onto the subject's (bind) skeleton.

Symbols: T frames, Js source joints, Jt target (subject) joints. Metres, the target's world frame.

Joints correspond by name, or through a joint map {source name: target name}; source joints without a
target are dropped, target joints without a source stay at their rest (bind) local rotation. The target
root is driven by the source root when no other source joint is mapped onto it.

What is carried over is each mapped joint's world orientation change from its own rest pose, corrected for
the two skeletons' different rest poses (a T-pose motion onto an A-pose subject):
    Wt_j(t) = G Ws_s(t) As_s^T G^T Q_j^T At_j                      s = the source joint of target joint j
with Ws the source's world joint rotations (forward kinematics of its local rotations), As and At the
source's and the target's rest world rotations, G the rotation from the source's world axes to the
target's (`up_rotation`: Z-up to Y-up), and Q_j the rest-pose correction of joint j: the rotation that
turns the source's rest bone directions of j (to its nearest mapped descendants, carried by G) onto the
target's, in the target's world frame:
- several non-parallel bones (hips, chest): their best rotation in the least-squares sense (Kabsch, unit
  directions); exact when the two sets of rest directions differ by a rotation;
- one bone (or parallel ones): the shortest arc between the two directions (no twist about the bone);
- none (a leaf joint): the correction of the nearest mapped ancestor (a hand follows its forearm).
So each mapped bone points in the target's world where the source's bone points in the source's world
(carried by G), whatever the two rest poses; with equal rest poses and G = I the local rotations are taken
over unchanged. Unmapped target joints keep their rest local rotation, Wt_j = Wt_parent Rrest_j, and the
target's local rotations are Lt_j = Wt_parent^T Wt_j. A dropped source joint's rotation reaches the target
only through the world orientations of the mapped joints below it.

Root translation: the source root's position scaled by the leg-length ratio, G applied:
    root_t(t) = (h_target / h_source) G root_s(t),
where h is the rest-pose height of the root above the lowest mapped joint (along the target's up axis,
measured on the pair of corresponding joints, so a foot is compared with a foot). The source's floor and
origin become the subject's; units cancel in the ratio, so the source's BVH unit does not matter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

AXIS_VECTORS = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def up_rotation(source_up: str, target_up: str) -> np.ndarray:
    """G (3, 3): the rotation from a world with `source_up` as its up axis ("x", "y" or "z") to one with
    `target_up`: the identity for equal axes, else the quarter turn about the third axis that carries the
    source's up onto the target's (Z-up to Y-up: -90 degrees about X, so -Y, Blender's front, becomes +Z)."""
    source, target = AXIS_VECTORS[source_up.lower()], AXIS_VECTORS[target_up.lower()]
    return shortest_arc(np.array(source), np.array(target))


def shortest_arc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) turning direction a (3,) onto direction b (3,) (any non-zero lengths);
    for opposite directions a half turn about an axis perpendicular to a."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    axis = np.cross(a, b)
    sine, cosine = np.linalg.norm(axis), float(a @ b)
    if sine < 1e-12:
        if cosine > 0:
            return np.eye(3)
        helper = np.eye(3)[int(np.argmin(np.abs(a)))]
        axis = np.cross(a, helper)
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    k = axis / sine
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + sine * cross + (1.0 - cosine) * cross @ cross


def best_rotation(source_directions: np.ndarray, target_directions: np.ndarray) -> np.ndarray:
    """The rotation Q (3, 3) that best turns unit directions (K, 3) onto (K, 3), Q d_s ~ d_t (Kabsch): for
    K = 1 or parallel directions the shortest arc of their means (the twist is not determined); identity
    for K = 0."""
    source = _unit(np.asarray(source_directions, dtype=np.float64).reshape(-1, 3))
    target = _unit(np.asarray(target_directions, dtype=np.float64).reshape(-1, 3))
    if len(source) == 0:
        return np.eye(3)
    covariance = source.T @ target
    u, singular, vt = np.linalg.svd(covariance)
    if len(source) == 1 or singular[1] < 1e-9 * max(singular[0], 1e-300):
        return shortest_arc(source.sum(0) if np.linalg.norm(source.sum(0)) > 1e-12 else source[0],
                            target.sum(0) if np.linalg.norm(target.sum(0)) > 1e-12 else target[0])
    sign = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    return vt.T @ np.diag([1.0, 1.0, sign]) @ u.T


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)


def _world_rotations(parents: np.ndarray, local_rotations: np.ndarray) -> np.ndarray:
    """(..., J, 3, 3) local -> world rotations (parents before children)."""
    world = np.empty_like(local_rotations)
    for j, p in enumerate(parents):
        local = local_rotations[..., j, :, :]
        world[..., j, :, :] = local if p < 0 else world[..., p, :, :] @ local
    return world


def _rest_positions(parents: np.ndarray, offsets: np.ndarray, rest_world_rotations: np.ndarray) -> np.ndarray:
    """(J, 3) rest joint positions: the root at its offset, every joint at parent + R_parent offset."""
    positions = np.zeros((len(parents), 3))
    for j, p in enumerate(parents):
        positions[j] = offsets[j] if p < 0 else positions[p] + rest_world_rotations[p] @ offsets[j]
    return positions


@dataclass(frozen=True)
class RetargetPlan:
    """What `retarget_motion` needs, fixed for a pair of skeletons (`plan_retarget`).

    source_of: (Jt,) int64 source joint driving each target joint, -1 = kept at rest.
    offset_rotations: (Jt, 3, 3) M_j = As_s^T G^T Q_j^T At_j for mapped joints (so Wt_j = G Ws_s M_j), the
    rest local rotation Rrest_j for the others. target_parents, source_parents: (Jt,), (Js,).
    frame_change: G (3, 3). root_scale: h_target / h_source. dropped: source joint names with no target;
    at_rest: target joint names with no source; pairs: (source name, target name) of every mapped joint;
    notes: sentences for the user (the target root given the source root; a leg length not measurable);
    corrections: (Jt, 3, 3) the rest-pose corrections Q_j (identity for unmapped joints).
    """

    source_of: np.ndarray
    offset_rotations: np.ndarray
    target_parents: np.ndarray
    source_parents: np.ndarray
    frame_change: np.ndarray
    root_scale: float
    dropped: list
    at_rest: list
    pairs: list
    notes: list
    corrections: np.ndarray


def match_joints(source_names, target_names, joint_map: dict | None = None) -> np.ndarray:
    """(Jt,) index of the source joint of each target joint, -1 for none.

    joint_map: {source name: target name or None}; a source joint listed there goes where it says (None:
    dropped), every other source joint to the target joint of the same name. Raises ValueError for a map
    naming joints that do not exist or sending two source joints to one target joint."""
    source_names, target_names = list(source_names), list(target_names)
    joint_map = dict(joint_map or {})
    unknown_sources = [s for s in joint_map if s not in source_names]
    if unknown_sources:
        raise ValueError(f"joint map: source joint {unknown_sources[0]!r} is not in the motion "
                         f"(its joints: {', '.join(source_names)})")
    unknown_targets = [t for t in joint_map.values() if t is not None and t not in target_names]
    if unknown_targets:
        raise ValueError(f"joint map: target joint {unknown_targets[0]!r} is not in the subject's skeleton "
                         f"(its joints: {', '.join(target_names)})")
    source_of = np.full(len(target_names), -1, dtype=np.int64)
    for s, name in enumerate(source_names):
        target = joint_map[name] if name in joint_map else (name if name in target_names else None)
        if target is None:
            continue
        t = target_names.index(target)
        if source_of[t] >= 0:
            raise ValueError(f"joint map: source joints {source_names[source_of[t]]!r} and {name!r} both go to "
                             f"target joint {target!r}; map one of them elsewhere or to null")
        source_of[t] = s
    return source_of


def _nearest_mapped_descendants(parents: np.ndarray, mapped: np.ndarray) -> list[list[int]]:
    children = [[] for _ in parents]
    for j, p in enumerate(parents):
        if p >= 0:
            children[p].append(j)
    found = []
    for j in range(len(parents)):
        stack, hits = list(children[j]), []
        while stack:
            k = stack.pop()
            if mapped[k]:
                hits.append(k)
            else:
                stack.extend(children[k])
        found.append(sorted(hits))
    return found


def plan_retarget(source_names, source_parents, source_offsets, target_names, target_parents, target_offsets,
                  target_bind_world, joint_map: dict | None = None, source_up: str = "y", target_up: str = "y",
                  source_rest_rotations=None) -> RetargetPlan:
    """The retargeting of one source skeleton onto the target's (module docstring).

    source_names (Js,), source_parents (Js,), source_offsets (Js, 3) (any unit); target_names (Jt,),
    target_parents (Jt,), target_offsets (Jt, 3) metres, target_bind_world (Jt, 4, 4) the target's rest
    world transforms; source_rest_rotations (Js, 3, 3) local rest rotations of the source (default
    identity, a BVH's rest pose). Raises ValueError for a bad joint map (`match_joints`)."""
    source_parents = np.asarray(source_parents, dtype=np.int64)
    target_parents = np.asarray(target_parents, dtype=np.int64)
    source_offsets = np.asarray(source_offsets, dtype=np.float64)
    target_bind_world = np.asarray(target_bind_world, dtype=np.float64)
    source_names, target_names = list(source_names), list(target_names)
    source_of = match_joints(source_names, target_names, joint_map)
    notes = []
    if source_of[0] < 0 and 0 not in source_of:
        source_of[0] = 0
        notes.append(f"the subject's root {target_names[0]!r} has no joint of that name in the motion: "
                     f"driven by the motion's root {source_names[0]!r}")
    elif source_of[0] < 0:
        raise ValueError(f"the subject's root {target_names[0]!r} has no source joint, and the motion's root "
                         f"{source_names[0]!r} is mapped elsewhere; map a joint onto {target_names[0]!r}")
    mapped = source_of >= 0
    G = up_rotation(source_up, target_up)

    source_rest_local = (np.broadcast_to(np.eye(3), (len(source_names), 3, 3)) if source_rest_rotations is None
                         else np.asarray(source_rest_rotations, dtype=np.float64))
    source_rest_world = _world_rotations(source_parents, np.array(source_rest_local))
    source_positions = _rest_positions(source_parents, source_offsets, source_rest_world) @ G.T
    target_rest_world = target_bind_world[:, :3, :3]
    target_positions = target_bind_world[:, :3, 3]
    target_rest_local = np.empty_like(target_rest_world)
    for j, p in enumerate(target_parents):
        target_rest_local[j] = target_rest_world[j] if p < 0 else target_rest_world[p].T @ target_rest_world[j]

    descendants = _nearest_mapped_descendants(target_parents, mapped)
    corrections = np.broadcast_to(np.eye(3), (len(target_names), 3, 3)).copy()
    offset_rotations = target_rest_local.copy()
    for j in range(len(target_names)):  # parents first, so a leaf can inherit its ancestor's correction
        if not mapped[j]:
            continue
        s = source_of[j]
        below = descendants[j]
        d_target = target_positions[below] - target_positions[j]
        d_source = source_positions[source_of[below]] - source_positions[s]
        # a zero-length bone (two joints at one place, as CMU's Hips and LHipJoint) has no direction
        usable = (np.linalg.norm(d_target, axis=1) > 1e-9) & (np.linalg.norm(d_source, axis=1) > 1e-9)
        if usable.any():
            corrections[j] = best_rotation(d_source[usable], d_target[usable])
        else:
            ancestor = target_parents[j]
            while ancestor >= 0 and not mapped[ancestor]:
                ancestor = target_parents[ancestor]
            corrections[j] = corrections[ancestor] if ancestor >= 0 else np.eye(3)
        offset_rotations[j] = source_rest_world[s].T @ G.T @ corrections[j].T @ target_rest_world[j]

    up = np.array(AXIS_VECTORS[target_up.lower()])
    heights = target_positions[mapped] @ up
    lowest = np.flatnonzero(mapped)[int(np.argmin(heights))]
    target_height = float((target_positions[0] - target_positions[lowest]) @ up)
    source_height = float((source_positions[source_of[0]] - source_positions[source_of[lowest]]) @ up)
    scale = 1.0
    if target_height > 0 and source_height > 0:
        scale = target_height / source_height
    else:
        notes.append("no mapped joint lies below the root in both rest poses, so the leg length cannot be "
                     "compared: the root translation is not scaled")

    used = set(source_of[mapped].tolist())
    return RetargetPlan(
        source_of=source_of, offset_rotations=offset_rotations, target_parents=target_parents,
        source_parents=source_parents, frame_change=G, root_scale=float(scale),
        dropped=[n for s, n in enumerate(source_names) if s not in used],
        at_rest=[n for j, n in enumerate(target_names) if not mapped[j]],
        pairs=[(source_names[source_of[j]], target_names[j]) for j in np.flatnonzero(mapped)],
        notes=notes, corrections=corrections)


def retarget_motion(plan: RetargetPlan, source_local_rotations, source_root_translation):
    """The motion on the target skeleton: source_local_rotations (T, Js, 3, 3), source_root_translation
    (T, 3) (the source root's position) -> (target local rotations (T, Jt, 3, 3), target root translation
    (T, 3) metres), so that forward kinematics with the target's OFFSETs (the root's replaced by the
    translation) poses the target (module docstring)."""
    source_world = _world_rotations(plan.source_parents, np.asarray(source_local_rotations, dtype=np.float64))
    n_frames = source_world.shape[0]
    G = plan.frame_change
    target_world = np.empty((n_frames, len(plan.target_parents), 3, 3))
    local = np.empty_like(target_world)
    for j, p in enumerate(plan.target_parents):
        s = plan.source_of[j]
        if s >= 0:
            target_world[:, j] = G @ source_world[:, s] @ plan.offset_rotations[j]
        else:
            target_world[:, j] = target_world[:, p] @ plan.offset_rotations[j]
        local[:, j] = target_world[:, j] if p < 0 else np.swapaxes(target_world[:, p], -1, -2) @ target_world[:, j]
    root = plan.root_scale * np.asarray(source_root_translation, dtype=np.float64) @ G.T
    return local, root
