"""The skin and its fat sliding over the muscle layer (synthetic.tissue's part "sliding"): the skin's own motion
relative to the muscle layer beneath it, canonical space, metres.

Around a bending joint the skin does what the muscle layer does not: on the flexion side the fat is squeezed
in the crease, on the opposite (convex) side the skin must cover a longer arc, so it stretches, which thins
the fat under it, and it slides over the muscle towards the joint. For each joint of `CREASE_JOINTS` (and its
mirror) with child bone direction e (unit, bind pose), local rotation R, bend g = smoothstep(theta /
full angle), a skin vertex at along-bone distance x from the joint with offset normal n, and the crease side
c = the part of R e - e across e (unit), facing f = n.c:
1. Squeeze (flexion side): inward by FAT_COMPRESSION fat min(1, sum over joints of g exp(-(x/w)^2) max(0, f)^2).
2. Thinning (convex side): inward by STRETCH_THINNING fat g exp(-(x/w)^2) max(0, -f)^2: fat is nearly
   incompressible, so a skin stretched by eps thins it by 1 - 1/(1 + eps).
3. Sliding (convex side): along the tangent of e towards the joint, by SHEAR_STRAIN fat g
   exp(-(x/(2w))^2) max(0, -f): the fat under the skin shears, the skin moving by its shear strain times its
   thickness (so a thick fat layer lets the skin slide further), over twice the crease's width.
Overlapping creases add up, the squeeze to at most FAT_COMPRESSION of the fat and the slide to at most
SHEAR_STRAIN of it; the three add up; their inward part is saturated at `INWARD_LIMIT` of the fat by the caller (synthetic.tissue),
so the skin never reaches the muscle layer.

References. Skin strain over the knee during flexion reaches 30-40 % (Wessendorf & Newman 2012, IEEE Trans.
Biomed. Eng. 59: 3432-3438, skin strain fields of the moving knee): STRETCH_THINNING = 1 - 1/1.35 = 0.26.
Skin markers move relative to the bone by up to 18.5 mm on the thigh and 8 mm on the shank in quasi-static
knee flexion, most of it along the segment (Lahkar et al. 2021, medRxiv 10.1101/2021.02.15.21251415, biplanar
X-ray; the soft-tissue-artefact literature: Cappozzo et al. 1996, Clin. Biomech. 11: 90-100; Akbarshahi et al.
2010, J. Biomech. 43: 1292-1301, up to 29 mm RMS near the knee): the muscle bellies and flesh correctives of
synthetic.tissue carry most of that, and the skin's own sliding over the muscle is sized by the fat's shear,
SHEAR_STRAIN = 0.25 (a shear angle of 14 degrees at full flexion): 3.5 mm where the thigh's fat is 14 mm, 6 mm
over the hips' 24 mm, 1.2 mm over the forearm's 5 mm. It is the largest shear the template's discrete fat prisms
take (each split into three tetrahedra, as the model's volume prior splits them) with every joint bent 150
degrees: measured on the tiny (2,500 vertices) and full bodies, 0.3 inverts some of them, 0.25 none.
"""

from __future__ import annotations

import numpy as np

FAT_COMPRESSION = 0.4
"""Squeeze at full flexion, fraction of the fat (step 1)."""
STRETCH_THINNING = 0.26
"""Thinning of the fat on the convex side at full flexion, fraction of the fat (step 2; 35 % skin strain)."""
SHEAR_STRAIN = 0.25
"""Tangential skin motion at full flexion per unit fat thickness (step 3)."""
INWARD_LIMIT = 0.45
"""The sliding part's inward normal part saturates (tanh) at this fraction of the fat (synthetic.tissue)."""

CREASE_JOINTS: dict[str, tuple[str, float]] = {
    "LeftForeArm": ("LeftHand", 0.04), "LeftLeg": ("LeftFoot", 0.06), "LeftUpLeg": ("LeftLeg", 0.07),
    "LeftArm": ("LeftForeArm", 0.06), "LeftFoot": ("LeftToeBase", 0.04),
}
"""Joints whose skin slides and whose fat is squeezed: joint -> (the joint at the end of its child bone,
crease width w (m))."""


def smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def crease_geometry(body, skin: np.ndarray, normals: np.ndarray, full_angle_rad: dict[str, float]) -> tuple:
    """Per crease joint (left and right): (joint index, bone direction e (3,), full angle (rad), vertices (C,),
    along-bone distance (C,), width (m), normals (C, 3), slide tangents (C, 3)) for the skin vertices near it.
    full_angle_rad: left joint name -> full angle."""
    from soma_cli.synthetic.body import mirror_joint_name

    out = []
    positions = body.joint_positions
    for left, (child, width) in CREASE_JOINTS.items():
        for name, child_name in ((left, child), (mirror_joint_name(left), mirror_joint_name(child))):
            j = body.joint_index(name)
            e = positions[body.joint_index(child_name)] - positions[j]
            e /= np.linalg.norm(e)
            offset = skin - positions[j]
            along = offset @ e
            near = np.flatnonzero((np.abs(along) < 4.0 * width) & (np.linalg.norm(offset, axis=1) < 5.0 * width))
            n = normals[near]
            towards = -np.sign(along[near])[:, None] * e[None]
            tangent = towards - np.sum(towards * n, axis=1, keepdims=True) * n
            tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
            out.append((j, e, full_angle_rad[left], near, along[near], width, n, tangent))
    return tuple(out)


def sliding_displacement(creases: tuple, fat: np.ndarray, normals: np.ndarray, rotations: np.ndarray,
                         angles: np.ndarray) -> np.ndarray:
    """Steps 1-3 (before the inward saturation): creases from `crease_geometry`, fat (N,) m, normals (N, 3)
    the layers' offset normals, rotations (T, J, 3, 3) local, angles (T, J) rad -> the skin's displacement
    relative to the muscle layer (T, N, 3)."""
    n_frames, n_vertices = rotations.shape[0], len(fat)
    squeeze = np.zeros((n_frames, n_vertices))
    thinning = np.zeros((n_frames, n_vertices))
    glide = np.zeros((n_frames, n_vertices, 3))
    for j, e, full, near, along, width, near_normals, tangent in creases:
        g = smoothstep(angles[:, j] / full)
        bent = np.flatnonzero(g > 0)  # a straight joint moves nothing
        if not len(bent):
            continue
        bend = rotations[bent, j] @ e - e  # (t, 3)
        across = bend - (bend @ e)[:, None] * e
        length = np.linalg.norm(across, axis=1, keepdims=True)
        side = np.divide(across, length, out=np.zeros_like(across), where=length > 1e-9)
        facing = (near_normals @ side.T).T  # (t, C)
        g = g[bent, None]
        crease = np.exp(-(along / width) ** 2)[None]
        convex = np.clip(-facing, 0.0, None)
        rows = np.ix_(bent, near)
        squeeze[rows] += crease * np.clip(facing, 0.0, None) ** 2 * g
        thinning[rows] += STRETCH_THINNING * fat[near][None] * crease * convex ** 2 * g
        slide = SHEAR_STRAIN * fat[near][None] * np.exp(-(along / (2.0 * width)) ** 2)[None] * convex * g
        glide[rows] += slide[..., None] * tangent[None]
    # overlapping creases never squeeze more than FAT_COMPRESSION of the fat, nor shear it further than
    # SHEAR_STRAIN
    squeeze = np.minimum(squeeze, 1.0) * (FAT_COMPRESSION * fat)[None] + thinning
    length = np.linalg.norm(glide, axis=-1)
    limit = SHEAR_STRAIN * fat[None]
    glide *= np.minimum(1.0, limit / np.maximum(length, 1e-300))[..., None]
    return glide - squeeze[..., None] * normals[None]
