"""Figure of the mean first passage time against terrain roughness (log scale), in the
style of Byl & Tedrake, "Metastable walking machines", IJRR 2009 (MFPT against the
std of the slopes)."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from manifold_control.viz.figures import save_png


def mfpt_vs_sigma(sweep: dict, path: str, *, title: str = "",
                  labels: dict[str, str] | None = None) -> str:
    """Plot an MFPT-against-sigma table (``summary.json``'s ``mfpt.sigma``: ``mean``,
    ``sigmas``, ``method``, ``rows`` of estimates per controller): one line per
    controller, MFPT (strides, log scale) against sigma, Monte Carlo intervals as error
    bars where present, named by ``labels`` (default: the controllers' names). Unresolved
    points (infinite MFPT) are left out."""
    labels = labels or {}
    sigmas = np.asarray(sweep["sigmas"], dtype=float)
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, rows in sweep["rows"].items():
        y = np.array([np.nan if r.get("mfpt") is None else r["mfpt"] for r in rows], float)
        lo = np.array([r.get("ci_low") or np.nan for r in rows], float)
        hi = np.array([r.get("ci_high") or np.nan for r in rows], float)
        if np.isfinite(lo).any():
            ax.errorbar(sigmas, y, yerr=[y - lo, hi - y], marker="o", ms=4, capsize=3,
                        label=labels.get(name, name))
        else:
            ax.plot(sigmas, y, "o-", ms=4, label=labels.get(name, name))
    ax.set_yscale("log")
    ax.set(xlabel="σ of the incline per step (rad)", ylabel="MFPT (strides)",
           title=title or f"MFPT on i.i.d. slopes around {sweep['mean']} rad "
                          f"({sweep['method']})")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    return save_png(fig, path)
