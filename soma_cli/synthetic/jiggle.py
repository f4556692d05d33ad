"""Secondary motion of the synthetic subject's soft tissue: the jiggle of soft regions after fast movements
(synthetic.tissue's part "jiggle").

Each skin vertex carries a wobbling mass of soft tissue (muscle and fat between the bone and the skin) that
follows the bone through a damped spring (the wobbling-mass models of soft-tissue compartments). With p(t) the
world position the vertex would have if it moved rigidly with its bone and x the tissue's world offset from
it:

    x'' + 2 zeta omega x' + omega^2 x = -p''(t),

so a bone that accelerates leaves the tissue behind (x ~ -p'' / omega^2 while it accelerates) and a bone that
stops sets it ringing, decaying as exp(-zeta omega t). Numbered as in `jiggle_world`:
1. Frequency and damping per vertex: the tissue's fat fraction phi = fat / (fat + muscle thickness) blends a
   muscle compartment (`MUSCLE_HZ`, `MUSCLE_DAMPING`) and an adipose one (`FAT_HZ`, `FAT_DAMPING`):
   f = MUSCLE_HZ^(1 - phi) FAT_HZ^phi, zeta = (1 - phi) MUSCLE_DAMPING + phi FAT_DAMPING.
2. How much of that offset reaches the skin: s = smoothstep((fat + muscle thickness) / `FULL_DEPTH_M`):
   tissue thinner than that over the bone (shin, skull, hands) wobbles less, none on bare bone.
3. Causal integration at the motion's frame rate (25 Hz): p'' over frame k is the backward difference
   (p_k - 2 p_(k-1) + p_(k-2)) / dt^2, held over the frame, and the state (x, x') advances by the exact
   solution of the equation for that constant input (zero-order hold: no step-size error, stable at any
   frequency). Before a shot's first frame the subject is at rest (x = x' = 0, no acceleration for the first
   two frames); `JiggleState` carries the state from one time chunk to the next, so a recording cut into
   chunks gets the same jiggle as one computed in one go.
4. p is the vertex carried rigidly by its most weighted bone (the bone's acceleration at the vertex drives
   the tissue), and the skin's world offset s x comes back into canonical space by that bone's inverse
   rotation.

Parameters from published soft-tissue vibration measurements: Wakeling & Nigg (2001, J. Appl. Physiol. 90:
412-420) measured the free vibrations of the quadriceps, triceps surae and tibialis anterior compartments
with skin-mounted accelerometers: frequencies of order 10-50 Hz and heavy damping, both rising with muscle
force and shortening velocity, higher normal to the skin than along the segment; the lower end is the
relaxed, lightly loaded muscle, which `MUSCLE_HZ` and `MUSCLE_DAMPING` take. Adipose tissue is softer than
muscle and resonates lower: `FAT_HZ` is half the muscle's frequency (no direct measurement of subcutaneous
fat's resonance is used; the choice is documented here as such). The jiggle is isotropic (the direction
dependence of the measurements is left out).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MUSCLE_HZ = 10.0
"""Resonance of a muscle compartment (Hz): the lower end of Wakeling & Nigg's (2001) range (relaxed muscle)."""
MUSCLE_DAMPING = 0.4
"""Damping ratio of a muscle compartment: heavily damped, as the measured free vibrations (module docstring)."""
FAT_HZ = 5.0
"""Resonance of adipose tissue (Hz): half the muscle's (softer tissue; module docstring)."""
FAT_DAMPING = 0.3
"""Damping ratio of adipose tissue: somewhat less damped than active muscle."""
FULL_DEPTH_M = 0.04
"""Soft tissue (fat + muscle) at least this deep over the bone wobbles fully (step 2)."""


@dataclass(frozen=True)
class JiggleParameters:
    """Per-vertex oscillators: omega (N,) rad/s, zeta (N,), reach (N,) the fraction s of step 2."""

    omega: np.ndarray
    zeta: np.ndarray
    reach: np.ndarray


@dataclass
class JiggleState:
    """The integration state after the last frame processed: x, v (N, 3) world offset and its velocity (m,
    m/s), previous (k, N, 3) the bone-following positions of the last k <= 2 frames (m)."""

    x: np.ndarray
    v: np.ndarray
    previous: np.ndarray


def jiggle_parameters(fat: np.ndarray, muscle_thickness: np.ndarray) -> JiggleParameters:
    """Steps 1-2: fat, muscle_thickness (N,) metres -> JiggleParameters."""
    fat = np.asarray(fat, dtype=np.float64)
    muscle = np.asarray(muscle_thickness, dtype=np.float64)
    depth = fat + muscle
    phi = np.divide(fat, depth, out=np.ones_like(depth), where=depth > 0)
    frequency = MUSCLE_HZ ** (1.0 - phi) * FAT_HZ ** phi
    zeta = (1.0 - phi) * MUSCLE_DAMPING + phi * FAT_DAMPING
    x = np.clip(depth / FULL_DEPTH_M, 0.0, 1.0)
    return JiggleParameters(omega=2.0 * np.pi * frequency, zeta=zeta, reach=x * x * (3.0 - 2.0 * x))


def step_matrices(omega: np.ndarray, zeta: np.ndarray, dt: float):
    """Exact one-step solution of x'' + 2 zeta omega x' + omega^2 x = u for u constant over dt (underdamped,
    zeta < 1): (x, v) -> A (x - u / omega^2, v) + (u / omega^2, 0). omega, zeta (N,) -> A (N, 2, 2)."""
    omega = np.asarray(omega, dtype=np.float64)
    zeta = np.asarray(zeta, dtype=np.float64)
    damped = omega * np.sqrt(1.0 - zeta ** 2)
    decay = np.exp(-zeta * omega * dt)
    c, s = np.cos(damped * dt), np.sin(damped * dt)
    ratio = zeta * omega / damped
    a = np.empty(omega.shape + (2, 2))
    a[..., 0, 0] = decay * (c + ratio * s)
    a[..., 0, 1] = decay * s / damped
    a[..., 1, 0] = -omega ** 2 * decay * s / damped
    a[..., 1, 1] = decay * (c - ratio * s)
    return a


def initial_state(n_vertices: int) -> JiggleState:
    """At rest: no offset, no velocity, no earlier frame."""
    return JiggleState(x=np.zeros((n_vertices, 3)), v=np.zeros((n_vertices, 3)), previous=np.zeros((0, n_vertices, 3)))


def jiggle_world(bone_positions: np.ndarray, parameters: JiggleParameters, dt: float,
                 state: JiggleState | None = None) -> tuple[np.ndarray, JiggleState]:
    """Step 3: the tissue's world offsets x (T, N, 3) (m, before the reach of step 2) for bone-following
    positions p (T, N, 3) (m) sampled every dt seconds, starting from `state` (None: at rest) -> (x, the state
    after the last frame). Causal: x at frame k depends on frames <= k only."""
    p = np.asarray(bone_positions, dtype=np.float64)
    n_frames, n = p.shape[:2]
    state = initial_state(n) if state is None else state
    a = step_matrices(parameters.omega, parameters.zeta, dt)
    inverse_square = 1.0 / parameters.omega ** 2
    history = np.concatenate([state.previous, p], axis=0)
    offset = len(state.previous)
    x, v = state.x.copy(), state.v.copy()
    out = np.empty_like(p)
    for k in range(n_frames):
        at = k + offset
        if at >= 2:
            u = -(history[at] - 2.0 * history[at - 1] + history[at - 2]) / dt ** 2  # (N, 3)
            rest = u * inverse_square[:, None]
        else:
            rest = np.zeros((n, 3))
        xr = x - rest
        x = a[:, 0, 0, None] * xr + a[:, 0, 1, None] * v + rest
        v = a[:, 1, 0, None] * xr + a[:, 1, 1, None] * v
        out[k] = x
    return out, JiggleState(x=x, v=v, previous=history[-2:].copy())


def jiggle_canonical(rest: np.ndarray, bone: np.ndarray, transforms: np.ndarray, parameters: JiggleParameters,
                     dt: float, state: JiggleState | None = None):
    """Steps 2-4: canonical jiggle (T, N, 3) (m) of the vertices rest (N, 3), each carried by the bone `bone`
    (N,) (its most weighted joint), under joint transforms (T, J, 4, 4) relative to the bind pose -> (jiggle,
    the state after the last frame). The tissue follows that bone's rigid motion of the vertex, p = R rest + t
    (the bone's acceleration at the vertex drives it), and its world offset comes back to canonical space by
    R^T."""
    transforms = np.asarray(transforms, dtype=np.float64)
    rest = np.asarray(rest, dtype=np.float64)
    groups = [(j, np.flatnonzero(bone == j)) for j in np.unique(bone)]
    positions = np.empty((len(transforms), len(rest), 3))
    for j, rows in groups:  # row vectors: p = rest R^T + t, one matrix product per bone
        positions[:, rows] = rest[rows] @ np.swapaxes(transforms[:, j, :3, :3], 1, 2) + transforms[:, None, j, :3, 3]
    world, state = jiggle_world(positions, parameters, dt, state)
    world *= parameters.reach[None, :, None]
    canonical = np.empty_like(world)
    for j, rows in groups:  # R^T x as a row vector is x R
        canonical[:, rows] = world[:, rows] @ transforms[:, j, :3, :3]
    return canonical, state
