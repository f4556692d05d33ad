"""A BVH motion against the bind skeleton of a canonical store: what soma residuals, infer, export, figure and
view check before they pose the template with a motion."""

from __future__ import annotations

from pathlib import Path

from soma_cli.errors import InputError
from soma_cli.runtime import log

DEFAULT_BVH_UNITS = "auto"
"""What one unit of a motion BVH is, unless told: the unit under which its skeleton is the bind skeleton."""
DEFAULT_SKELETON_TOLERANCE_M = 0.001
"""Largest difference (metres) allowed between a joint OFFSET of a motion and the bind skeleton's."""


def check_motion_on_bind_skeleton(shot_motion, motion: Path, units_m: float, bvh_units: str, joint_names, parents,
                                  bind_offsets, tolerance: float, canonical_path: Path):
    """Check that a BVH motion (in file units; its frames may be none, as for the header of a streamed file) is
    on the bind skeleton (names, parents, count, OFFSETs within `tolerance`, the root's position-channel axes
    excepted) -> the motion in metres. InputError naming the first mismatch, with a --bvh-units hint when
    another unit would match. Shared by the stages that pose the template with a motion."""
    from soma_cli.body import residuals as core

    raw_offsets = shot_motion.skeleton.offsets
    shot_motion = shot_motion.scaled(units_m)
    skeleton = shot_motion.skeleton
    root_axes = [k for k, axis in enumerate("XYZ") if f"{axis}position" in skeleton.channels[0]]
    problem = core.skeleton_mismatch(skeleton.names, skeleton.parents, skeleton.offsets, joint_names, parents,
                                     bind_offsets, tolerance, root_axes)
    if problem is not None:
        raise InputError(f"{motion}: not the bind skeleton of {canonical_path}: {problem}"
                         + _units_hint(skeleton, raw_offsets, joint_names, parents, bind_offsets, tolerance,
                                       root_axes, bvh_units))
    return shot_motion


def metres_per_unit(shot_motion, motion: Path, bvh_units: str, joint_names, parents, bind_offsets,
                    tolerance: float) -> tuple[float, str | None]:
    """Metres per file unit of a BVH motion: the unit `bvh_units` names, or for "auto" the unit of
    formats.bvh.UNITS_IN_METRES under which the motion's OFFSETs match the bind skeleton's within `tolerance`
    (units differ by 2.5x at least, so at most one does); when none does (another skeleton, for --retarget),
    the unit that makes the skeleton's size (the sum of its OFFSET lengths) closest to the bind skeleton's.
    -> (metres, the line saying what auto chose, or None). The stage says that line when its other checks
    have passed, so that an error stays the one line on stderr."""
    import numpy as np

    from soma_cli.body.residuals import skeleton_mismatch
    from soma_cli.formats.bvh import AUTO_BVH_UNITS, UNITS_IN_METRES, bvh_units_to_metres

    if str(bvh_units).strip().lower() != AUTO_BVH_UNITS:
        return bvh_units_to_metres(bvh_units), None
    skeleton = shot_motion.skeleton
    root_axes = [k for k, axis in enumerate("XYZ") if f"{axis}position" in skeleton.channels[0]]
    for unit, metres in UNITS_IN_METRES.items():
        if skeleton_mismatch(skeleton.names, skeleton.parents, skeleton.offsets * metres, joint_names, parents,
                             bind_offsets, tolerance, root_axes) is None:
            return metres, f"{motion}: --bvh-units auto: {unit} (its skeleton is the bind skeleton in {unit})"
    size = float(np.linalg.norm(skeleton.offsets[1:], axis=1).sum())
    bind_size = float(np.linalg.norm(np.asarray(bind_offsets)[1:], axis=1).sum())
    if size <= 0 or bind_size <= 0:
        raise InputError(f"{motion}: its skeleton has no length; give --bvh-units")
    # not said here: without --retarget the skeleton check that follows fails (naming the mismatch in these
    # units), and with it the unit does not matter beyond this guess (the root is scaled by the leg lengths)
    unit = min(UNITS_IN_METRES, key=lambda u: abs(np.log(size * UNITS_IN_METRES[u] / bind_size)))
    return UNITS_IN_METRES[unit], None


def _units_hint(skeleton, raw_offsets, joint_names, parents, bind_offsets, tolerance, root_axes, given) -> str:
    """' (with --bvh-units U the OFFSETs match)' when another unit would make the skeletons agree."""
    from soma_cli.body.residuals import skeleton_mismatch
    from soma_cli.formats.bvh import UNITS_IN_METRES

    for unit, metres in UNITS_IN_METRES.items():
        if unit == given:
            continue
        if skeleton_mismatch(skeleton.names, skeleton.parents, raw_offsets * metres, joint_names, parents,
                             bind_offsets, tolerance, root_axes) is None:
            return f" (read with --bvh-units {unit} the skeletons match)"
    return ""


def read_joint_map(path: Path) -> dict:
    """A --joint-map JSON file: {motion joint: subject joint, or null to drop it}."""
    from soma_cli.formats.textfile import read_json_file

    mapping = read_json_file(path, "a joint map JSON file", "a JSON object {motion joint: subject joint}")
    if not isinstance(mapping, dict) or not all(isinstance(k, str) and (v is None or isinstance(v, str))
                                                for k, v in mapping.items()):
        raise InputError(f"{path}: a joint map is a JSON object of motion joint name -> subject joint name (or "
                         "null to drop the joint)")
    return mapping


def plan_motion_retarget(skeleton, motion: Path, joint_map: Path | None, motion_up: str, subject_up: str,
                         joint_names, parents, bind_offsets, bind_world):
    """The retarget of a motion on another skeleton (`skeleton` in metres) onto the bind skeleton
    (body.retarget.plan_retarget), logged -> (plan, the record export.json and the predictions store keep).
    InputError naming the joint map or the motion when the skeletons cannot be matched."""
    from soma_cli.body.retarget import plan_retarget

    mapping = read_joint_map(joint_map) if joint_map is not None else None
    try:
        plan = plan_retarget(skeleton.names, skeleton.parents, skeleton.offsets, joint_names, parents, bind_offsets,
                             bind_world, mapping, motion_up, subject_up)
    except ValueError as err:
        raise InputError(f"{joint_map or motion}: {err}") from None
    log.info(f"retarget: {len(plan.pairs)} of the {len(joint_names)} subject joints driven by {motion}; root "
             f"translation scaled by {plan.root_scale:.4g} (leg length, subject / motion)")
    log.info("retarget: dropped (not in the subject): " + (", ".join(plan.dropped) or "none"))
    log.info("retarget: kept at rest (not in the motion): " + (", ".join(plan.at_rest) or "none"))
    for note in plan.notes:
        log.warn(f"retarget: {note}")
    report = {"pairs": [list(p) for p in plan.pairs], "dropped": plan.dropped, "at_rest": plan.at_rest,
              "root_scale": plan.root_scale, "source_up": motion_up, "subject_up": subject_up}
    return plan, report


def retargeted_pose(plan, local_rotations, local_translations, bind_offsets):
    """A window of the motion (T, J', 3, 3) rotations and (T, J', 3) translations, metres) retargeted -> the
    subject's (T, J, 3, 3) local rotations and (T, J, 3) local translations (bind OFFSETs, the scaled root)."""
    import numpy as np

    from soma_cli.body.retarget import retarget_motion

    rotations, root = retarget_motion(plan, local_rotations, local_translations[:, 0])
    translations = np.broadcast_to(np.asarray(bind_offsets), rotations.shape[:2] + (3,)).copy()
    translations[:, 0] = root
    return rotations, translations
