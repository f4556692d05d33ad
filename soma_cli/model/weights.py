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
