"""The figure of a sweep: per-seed values, their median and its bootstrap 95% interval."""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import numpy as np

from manifold_control.viz.figures import save_png


def plot_sweep(sweep: dict, path: str) -> str:
    """One panel per figure of merit of ``sweep`` (the data of ``sweep.json``): every
    seed's value (a point, labelled by seed where few), the median (line) and the
    bootstrap 95% interval of the median (band); returns ``path``."""
    stats = sweep["statistics"]
    names = list(stats) or ["(no figures)"]
    cols = min(4, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False)
    for ax in axes.flat[len(names):]:
        ax.set_visible(False)
    for ax, name in zip(axes.flat, names, strict=False):
        if name not in stats:
            ax.text(0.5, 0.5, "no finished seed", ha="center", va="center")
            continue
        s = stats[name]
        rows_with = [r for r in sweep["per_seed"] if name in r]
        y = np.array([r[name] for r in rows_with])
        x = np.linspace(-0.25, 0.25, len(y)) if len(y) > 1 else np.zeros(1)
        ax.axhspan(*s["median_ci95"], color="tab:blue", alpha=0.2, label="median 95% CI")
        ax.axhline(s["median"], color="tab:blue", lw=2, label="median")
        ax.plot(x, y, "o", color="black", ms=4, label="seeds")
        if len(y) <= 16:
            for xi, yi, r in zip(x, y, rows_with, strict=True):
                ax.annotate(str(r["seed"]), (xi, yi), fontsize=6, xytext=(3, 2),
                            textcoords="offset points")
        if name.endswith("success"):
            ax.set_ylim(-0.05, 1.05)
        elif s["max"] - s["min"] <= 1e-12 * max(1.0, abs(s["max"])):
            pad = 0.05 * max(1.0, abs(s["median"]))
            ax.set_ylim(s["median"] - pad, s["median"] + pad)
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.set_xlim(-0.5, 0.5)
        ax.set_xticks([])
        ax.set_title(name.replace("_", " "), fontsize=9)
        ax.tick_params(labelsize=7)
    axes.flat[0].legend(fontsize=6, loc="best")
    quick = " (quick)" if sweep.get("quick") else ""
    fig.suptitle(f"{sweep['experiment']}{quick}: {len(sweep['seeds'])} seeds; median and "
                 f"its bootstrap 95% interval", fontsize=10)
    fig.tight_layout()
    return save_png(fig, path)
