"""The loss weights of SOMA's objective (the lambdas of E_total), with the paper's defaults.

Apart from the energies (model.losses, which need torch) so that `soma train`'s options take their defaults
from this one definition without importing torch for `--help`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields


@dataclass(frozen=True)
class LossWeights:
    """The lambdas of E_total, defaults from the supplementary "Loss Formulation and Regularization Weights".
    `vol_skin` is the skin->muscle (subcutaneous) prisms, canonical space; `vol_muscle` the muscle->bone
    prisms, posed space. `magnitude_skin` weighs E_mag of D_res (`magnitude_energy`), not one of the
    paper's energies: 0 here (the paper's objective); `soma train` sets its own default (the layer split)."""

    data: float = 50.0
    smooth_muscle: float = 100.0
    smooth_skin: float = 200.0
    bi_muscle: float = 100.0
    bi_skin: float = 200.0
    stretch_muscle: float = 1000.0
    stretch_skin: float = 1000.0
    tang_muscle: float = 1.0
    tang_skin: float = 0.1
    vol_muscle: float = 1000.0
    vol_skin: float = 1000.0
    magnitude_skin: float = 0.0

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "LossWeights":
        """Raises ValueError on unknown names or non-numeric / negative values."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"unknown loss weight(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
        clean = {}
        for name, value in values.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"loss weight {name} must be a finite number >= 0, got {value!r}")
            clean[name] = float(value)
        return cls(**clean)


PAPER_WEIGHTS = LossWeights()
"""The supplementary's weights (E_mag off)."""

DATA_WEIGHT = 5000.0
"""soma train's lambda_data, 100 x the paper's 50: the priors at a hundredth of their weight against the
markers. Why: with this repository's normalisation of the energies (each a mean over the surface, its edges
or the visible markers: soma_cli.model.losses) the paper's 50 lets the priors outweigh the markers, and
training from the closed-form start made the marker error on the validation frames worse while E_total
fell. Chosen on validation frames (every fifth block of 25 frames of the demo subject's round-1 shots; the
held-out round was not consulted) from 50, 500 and 5000, the largest tried
(benchmarks/results/learning.md has the measurements). `soma train --lambda-data 50` is the paper's balance."""

MAGNITUDE_SKIN = 100.0
"""soma train's weight of E_mag (soma_cli.model.losses.magnitude_energy), the layer split."""

SOMA_WEIGHTS = LossWeights(data=DATA_WEIGHT, magnitude_skin=MAGNITUDE_SKIN)
"""soma train's default weights: the paper's priors, soma's lambda_data and E_mag."""
