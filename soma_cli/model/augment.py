"""Limb recombination: training frames whose limbs move independently of the rest of the body.

Symbols: B frames, J joints, P = 9 (J - 1) pose features (body.lbs.pose_features: joint j's features in
columns 9 (j - 1) ... 9 j - 1), L landmarks.

Why (soma's addition, not the paper's): a capture protocol couples joints. On the demo subject round 1's
bicep curls alternate the arms and round 2's move them together; a network that sees every joint learns
the training round's couplings (the left arm's bulge as a function of the right arm too) and misses when
they change, where the joint-local closed-form fit does not (benchmarks/results/learning.md). Recombined
frames show the network limbs posed apart from the rest of the body, with the residuals that locality
implies, so that it cannot lean on a coupling the training shots happen to have.

Recombination of frame a with a partner frame b on a limb (a chain of joints C: the subtree of one joint):
1. Features: a's, with C's columns taken from b (the limb's local rotations are b's).
2. Transforms (the skinning matrices A_j = G_j B_j^-1, bind-relative): a's outside C; on C,
   A_j = A_a(p) A_b(p)^-1 A_b(j), p the parent of C's root: b's limb attached to a's body. This is forward
   kinematics of the recombined local rotations, so the posed priors see a consistent pose.
3. Residuals and visibility, per landmark by the joints its residual depends on (`linear_fit.local_joints`:
   the joints with a skin weight on it and their parents): all in C -> b's; none in C -> a's; some -> not
   visible (unknown in the recombined frame).

Limbs (`limbs`): the subtrees rooted at the children of a joint with two or more children, of at least
`MIN_LIMB_JOINTS` joints and at most a third of the skeleton (CMU's 31 joints: the two legs from the hip
joints, the two arms from the shoulders, the neck and head).
"""

from __future__ import annotations

import numpy as np

MIN_LIMB_JOINTS = 3


def subtree(parents: np.ndarray, root: int) -> np.ndarray:
    """parents (J,) (-1 for the root), root -> the indices of `root` and its descendants, sorted."""
    parents = np.asarray(parents, np.int64)
    inside = np.zeros(len(parents), bool)
    inside[root] = True
    for j in range(len(parents)):  # parents come before their children in a BVH's order, but do not rely on it
        k = j
        while k >= 0 and not inside[k]:
            k = parents[k]
        if k >= 0:
            inside[j] = True
    return np.flatnonzero(inside)


def limbs(parents: np.ndarray) -> list[np.ndarray]:
    """The limbs of a skeleton (module docstring): parents (J,) -> a list of joint-index arrays."""
    parents = np.asarray(parents, np.int64)
    n = len(parents)
    children = [np.flatnonzero(parents == j) for j in range(n)]
    found = []
    for j in range(n):
        if len(children[j]) < 2:
            continue
        for c in children[j]:
            joints = subtree(parents, int(c))
            if MIN_LIMB_JOINTS <= len(joints) <= n / 3:
                found.append(joints)
    return found


def landmark_limbs(landmark_joints: np.ndarray, limb_list: list[np.ndarray]) -> np.ndarray:
    """landmark_joints (L, J) bool, the joints a landmark's residual depends on -> (L, n_limbs) int8:
    1 all of them in the limb, 0 none, -1 some."""
    landmark_joints = np.asarray(landmark_joints, bool)
    out = np.zeros((len(landmark_joints), len(limb_list)), np.int8)
    counts = landmark_joints.sum(1)
    for i, joints in enumerate(limb_list):
        inside = landmark_joints[:, joints].sum(1)
        out[:, i] = np.where(inside == 0, 0, np.where(inside == counts, 1, -1))
    return out


def recombine(features, delta, mask, transforms, parents, limb_list, membership, rng: np.random.Generator,
              fraction: float):
    """Recombine a random `fraction` of a batch's frames (module docstring), each with a random other frame
    of the batch on a random limb.

    features (B, P), delta (B, L, 3), mask (B, L) bool, transforms (B, J, 4, 4); parents (J,); limb_list
    from `limbs`; membership (L, n_limbs) from `landmark_limbs`. Returns new arrays of the same shapes (the
    inputs are not modified); with fewer than 2 frames, no limbs or fraction 0 the inputs' copies."""
    features_in, delta_in = np.asarray(features), np.asarray(delta)
    mask_in, transforms_in = np.asarray(mask, bool), np.asarray(transforms)
    features, delta, mask, transforms = (features_in.copy(), delta_in.copy(), mask_in.copy(),
                                         transforms_in.copy())
    n = len(features)
    if n < 2 or not limb_list or fraction <= 0:
        return features, delta, mask, transforms
    chosen = np.flatnonzero(rng.random(n) < fraction)
    partners = (chosen + rng.integers(1, n, size=len(chosen))) % n  # never the frame itself
    which = rng.integers(0, len(limb_list), size=len(chosen))
    parents = np.asarray(parents, np.int64)
    for i, joints in enumerate(limb_list):  # each recombined frame is written once, from the inputs
        a, b = chosen[which == i], partners[which == i]
        if not len(a):
            continue
        columns = (9 * (joints[joints > 0] - 1)[:, None] + np.arange(9)).ravel()
        features[np.ix_(a, columns)] = features_in[np.ix_(b, columns)]
        attach = parents[joints[~np.isin(parents[joints], joints)][0]]  # the parent of the limb's root
        carry = transforms_in[a, attach] @ np.linalg.inv(transforms_in[b, attach])  # (n_a, 4, 4)
        transforms[np.ix_(a, joints)] = carry[:, None] @ transforms_in[np.ix_(b, joints)]
        inside, mixed = np.flatnonzero(membership[:, i] == 1), np.flatnonzero(membership[:, i] == -1)
        delta[np.ix_(a, inside)] = delta_in[np.ix_(b, inside)]
        mask[np.ix_(a, inside)] = mask_in[np.ix_(b, inside)]
        mask[np.ix_(a, mixed)] = False
    return features, delta, mask, transforms
