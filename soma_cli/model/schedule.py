"""The training schedule and soma's training defaults (no torch here: the command reads them at start-up).

Where soma departs from the paper's training (section 4.2, supplementary "Training Hyperparameters": Adam at a
constant 1e-4 for 20 epochs of 128 frames), and why:
- The paper's 20 epochs assume 45-minute sessions (about 10,000 steps); on the demo subject's two training
  shots they are 60 steps, far from converged. soma trains until the monitored loss stops improving
  (`Schedule`, kind "plateau"), with a linear warm-up and learning-rate cuts on each plateau.
- DEFAULT_LR, the plateau schedule's peak: 1e-3. The output basis (soma_cli.model.basis) makes the
  problem small and well-conditioned, and the cuts bring the rate down to 2.7e-5 before training ends.
- The loss weights' departures (lambda_data, E_mag): soma_cli.model.weights.SOMA_WEIGHTS.
- PRIOR_FRAMES: the priors are evaluated on 32 random frames of each batch (SomaObjective).
- RECOMBINE_FRACTION: half of each batch's frames are recombined on one limb (soma_cli.model.augment).
The paper's schedule stays available (`PAPER_SCHEDULE`, soma train --schedule paper).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

EPOCHS = 20
DEFAULT_LR = 1e-3
PAPER_LR = 1e-4
PRIOR_FRAMES = 32
RECOMBINE_FRACTION = 0.5
"""soma train's share of each batch's frames recombined on one limb (soma_cli.model.augment, --recombine)."""


@dataclass(frozen=True)
class Schedule:
    """How long and how fast `train` optimises.

    kind "plateau" (soma's default): a linear warm-up of the learning rate over `warmup_steps`, then
    reduce-on-plateau: after every round (whole epochs of at least `round_steps` steps) the monitored loss
    (E_total on the validation source when there is one, else the round's mean training E_total) is
    compared with its best; `patience` rounds without a relative improvement of `tolerance` multiply the
    learning rate by `factor`, and a plateau after `reductions` such cuts ends training: converged. Reaching
    `max_steps` first ends it unconverged.
    kind "epochs" (the paper's): `epochs` epochs at the constant learning rate, one round per epoch; converged
    when the last `patience` rounds improved the monitored loss by less than `tolerance` (relative) in all.
    """

    kind: str = "plateau"
    max_steps: int = 4000
    epochs: int = EPOCHS
    warmup_steps: int = 100
    round_steps: int = 25
    patience: int = 4
    tolerance: float = 0.01
    factor: float = 0.3
    reductions: int = 3

    def to_dict(self) -> dict:
        return asdict(self)


def plateau_reached(values: Sequence[float], patience: int, tolerance: float) -> bool:
    """True when each of the last `patience` values improved on the best before it by less than
    `tolerance` (relative): the curve has flattened."""
    values = [float(v) for v in values]
    if len(values) <= patience:
        return False
    for k in range(len(values) - patience, len(values)):
        best = min(values[:k])
        if values[k] < best * (1.0 - tolerance):
            return False
    return True


PAPER_SCHEDULE = Schedule(kind="epochs", epochs=EPOCHS)
