"""Figures of an evaluation (soma eval --plots): the distribution of the posed marker errors per method and
the tracking error per muscle. Each function builds a matplotlib Figure (the Agg canvas, no pyplot state)
from summaries the evaluation already holds, so plotting needs no second pass over the data."""

from __future__ import annotations

import numpy as np

PLOT_BIN_MM = 0.5
"""Bin width of the error-distribution figure (the summaries' finer bins are added up into these)."""


def _figure(width: float, height: float):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=100, layout="constrained")


def error_distribution_figure(stats: dict, thresholds_mm=(), title: str = "Posed marker errors"):
    """Step histograms of the marker errors of each method: stats {method label: ErrorStats (mm)}, in legend
    order; thresholds_mm drawn as dashed vertical lines (the DRE thresholds). The x range ends at the
    largest 99th percentile of the methods. y: fraction of the method's observations per mm."""
    fig = _figure(8, 4.5)
    ax = fig.subplots()
    upper = max([s.quantile(0.99) for s in stats.values() if s.count] or [1.0])
    upper = float(np.ceil(max(upper, max(thresholds_mm, default=0.0)) / 5.0) * 5.0 + 5.0)
    for label, s in stats.items():
        if not s.count:
            continue
        group = max(1, int(round(PLOT_BIN_MM / s.bin_mm)))
        n = int(np.ceil(upper / (group * s.bin_mm)))
        counts = np.add.reduceat(s.histogram, np.arange(0, len(s.histogram), group))[:n].astype(np.float64)
        width = group * s.bin_mm
        edges = np.arange(len(counts) + 1) * width
        ax.stairs(counts / (s.count * width), edges, label=f"{label} (MPME {s.mean:.2f} mm, P90 {s.p90:.2f} mm)",
                  linewidth=1.6)
    for tau in thresholds_mm:
        ax.axvline(tau, color="0.5", linestyle="--", linewidth=0.8)
    ax.set_xlim(0, upper)
    ax.set_xlabel("posed marker error (mm)")
    ax.set_ylabel("fraction of observations per mm")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    return fig


def per_muscle_figure(muscles: list[str], means: dict, title: str = "Marker error by muscle (MPME)"):
    """Grouped bars: one group per muscle (x, in `muscles` order), one bar per method, height the method's
    mean posed marker error (mm) on that muscle's landmarks. means {method label: (len(muscles),) mm, NaN
    where the muscle has no observation}."""
    fig = _figure(max(6.0, 0.55 * len(muscles) * max(1, len(means)) + 2.0), 4.5)
    ax = fig.subplots()
    x = np.arange(len(muscles), dtype=np.float64)
    width = 0.8 / max(1, len(means))
    for m, (label, values) in enumerate(means.items()):
        values = np.asarray(values, dtype=np.float64)
        ax.bar(x + (m - (len(means) - 1) / 2) * width, np.nan_to_num(values), width, label=label)
    ax.set_xticks(x, muscles, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("MPME (mm)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return fig
