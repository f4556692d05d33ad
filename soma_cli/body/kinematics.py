"""Skeleton forward kinematics: local joint rotations and translations -> world joint transforms.

A skeleton is given by `parents`: (J,) int, -1 for a root, and every parent listed before its children
(`parents[j] < j`; BVH's depth-first joint order satisfies this). A joint's local transform maps its own
frame into its parent's: x_parent = R_local x_joint + t_local, with t_local the joint's offset from its parent
(plus any translation channels, see formats/bvh.py). World transforms chain from the root:
G_j = G_parent(j) @ [R_local_j | t_local_j].

numpy or torch in, the same out (loops over joints only, vectorised over frames; differentiable in torch).
"""

from __future__ import annotations

import numpy as np

from soma_cli.body.rotations import array_module, as_float_array


def check_parents(parents) -> np.ndarray:
    """Validate a parent array (J,) -> int64 numpy copy. Raises ValueError unless each parent is -1 or an
    earlier joint."""
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    index = np.arange(parents.size)
    bad = np.flatnonzero((parents < -1) | (parents >= index))
    if bad.size:
        j = int(bad[0])
        raise ValueError(f"parents[{j}] = {int(parents[j])}: a parent must be -1 or an earlier joint")
    return parents


def rigid_transforms(rotations, translations):
    """(..., 3, 3) rotations and (..., 3) translations -> (..., 4, 4) homogeneous transforms [R t; 0 1]."""
    xp = array_module(rotations, translations)
    rotations = as_float_array(xp, rotations)
    translations = as_float_array(xp, translations, like=rotations if xp is not np else None)
    shape = tuple(np.broadcast_shapes(tuple(rotations.shape[:-2]), tuple(translations.shape[:-1])))
    if xp is np:
        rotations = np.broadcast_to(rotations, shape + (3, 3))
        translations = np.broadcast_to(translations, shape + (3,))
    else:
        rotations = rotations.expand(*shape, 3, 3)
        translations = translations.expand(*shape, 3)
    top = xp.concatenate([rotations, translations[..., None]], axis=-1)
    bottom = xp.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return xp.concatenate([top, bottom], axis=-2)


def forward_kinematics(parents, local_rotations, local_translations):
    """World joint transforms from local ones.

    parents: (J,) int, -1 = root, parents before children.
    local_rotations: (..., J, 3, 3); local_translations: (..., J, 3) (e.g. (J, 3) rest offsets broadcast
    over frames). Returns world transforms (..., J, 4, 4):
      1. R_w[root] = R_l[root], t_w[root] = t_l[root];
      2. for j in order: R_w[j] = R_w[p] R_l[j], t_w[j] = R_w[p] t_l[j] + t_w[p], p = parents[j].
    """
    parents = check_parents(parents)
    xp = array_module(local_rotations, local_translations)
    local_rotations = as_float_array(xp, local_rotations)
    local_translations = as_float_array(xp, local_translations, like=local_rotations if xp is not np else None)
    n_joints = parents.size
    if local_rotations.shape[-3:] != (n_joints, 3, 3) or tuple(local_translations.shape[-2:]) != (n_joints, 3):
        raise ValueError(f"expected local rotations (..., {n_joints}, 3, 3) and translations (..., {n_joints}, 3), "
                         f"got {tuple(local_rotations.shape)} and {tuple(local_translations.shape)}")
    world_rotations, world_translations = [], []
    for j, p in enumerate(parents):
        r_local, t_local = local_rotations[..., j, :, :], local_translations[..., j, :]
        if p < 0:
            r_world, t_world = r_local, t_local
        else:
            r_parent, t_parent = world_rotations[p], world_translations[p]
            r_world = r_parent @ r_local
            t_world = (r_parent @ t_local[..., None])[..., 0] + t_parent
        world_rotations.append(r_world)
        world_translations.append(t_world)
    batch = tuple(np.broadcast_shapes(tuple(local_rotations.shape[:-3]), tuple(local_translations.shape[:-2])))
    rotations = [_broadcast(xp, r, batch + (3, 3)) for r in world_rotations]
    translations = [_broadcast(xp, t, batch + (3,)) for t in world_translations]
    return rigid_transforms(xp.stack(rotations, axis=-3), xp.stack(translations, axis=-2))


def _broadcast(xp, x, shape):
    return np.broadcast_to(x, shape) if xp is np else x.expand(*shape)


def transform_points(transforms, points):
    """Apply (..., 4, 4) transforms to (..., 3) points (broadcast) -> (..., 3)."""
    xp = array_module(transforms, points)
    transforms = as_float_array(xp, transforms)
    points = as_float_array(xp, points, like=transforms if xp is not np else None)
    return (transforms[..., :3, :3] @ points[..., None])[..., 0] + transforms[..., :3, 3]


def end_site_positions(world, end_site_parents, end_site_offsets):
    """World positions of End Sites (fixed points in their parent joint's frame).

    world: (..., J, 4, 4); end_site_parents: (E,) joint indices; end_site_offsets: (E, 3).
    Returns (..., E, 3) = G_parent @ [offset, 1].
    """
    index = np.asarray(end_site_parents, dtype=np.int64).reshape(-1)
    return transform_points(world[..., index, :, :], end_site_offsets)
