"""Static figures: the paper's Figs. 2, 4 and 5, the passive sweep, terrain statistics."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import jax
import matplotlib.pyplot as plt
import numpy as np

from manifold_control import terrain as terrain_mod


def _save(fig, path: str) -> str:
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".tmp-{os.path.basename(path)}")
    fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    os.replace(tmp, path)
    return path


def passive_sweep(sweep, path: str) -> str:
    """Largest |Floquet multiplier| and step length of the passive gait over inclines."""
    pts = [p for p in sweep.points if p.cycle is not None]
    phi = np.array([p.incline for p in pts])
    lam = np.array([p.cycle.max_multiplier for p in pts])
    step = np.array([p.cycle.step_length for p in pts])
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].plot(phi, lam, "o-", ms=3)
    ax[0].axhline(1.0, color="k", lw=0.8, ls="--")
    if sweep.stable_range:
        ax[0].axvspan(*sweep.stable_range, color="tab:green", alpha=0.15, label="stable")
        ax[0].legend()
    ax[0].set(xlabel="incline φ (rad)", ylabel="max |multiplier|",
              title="passive compass gait: period-one stability")
    ax[1].plot(phi, step, "o-", ms=3)
    ax[1].set(xlabel="incline φ (rad)", ylabel="step length (m)", title="step length")
    for a in ax:
        a.grid(alpha=0.3)
    return _save(fig, path)


def walk_overlay(result, path: str, *, every: float = 0.12, title: str = "") -> str:
    """Fig. 2 / Fig. 3 of the paper: poses overlaid along the path over the terrain."""
    walker, res = result.walker, result.rollout
    t = np.asarray(res.dense.t)
    keep = np.concatenate([[True], np.diff(t) > 0]) & (t <= float(res.time))
    xs, feet, t = np.asarray(res.dense.x)[keep], np.asarray(res.dense.foot)[keep], t[keep]
    pts = np.asarray(jax.vmap(walker.link_points)(xs)) + feet[:, None, :]
    ground = result.ground.to_arrays()
    x_lo = min(result.ground.start_x, float(pts[..., 0].min())) - 0.3
    x_hi = max(float(pts[..., 0].max()), result.ground.end_x) + 0.3
    gx = np.linspace(x_lo, x_hi, 800)
    gy = np.asarray(terrain_mod.height(ground, gx))
    fig, ax = plt.subplots(figsize=(min(18, 2 + 0.9 * (x_hi - x_lo)), 4))
    ax.fill_between(gx, gy, gy.min() - 0.3, color="0.85")
    ax.plot(gx, gy, "k", lw=1)
    picks = np.unique(np.searchsorted(t, np.arange(0, t[-1], every)))
    for k in picks:
        ax.plot(pts[k, :, 0], pts[k, :, 1], "-", color=plt.cm.viridis(k / len(t)), lw=1.2,
                alpha=0.8)
    feet_imp = np.asarray(res.impacts.foot)[: int(res.n_impacts)]
    ax.plot(feet_imp[:, 0], feet_imp[:, 1], "v", color="tab:red", ms=4, label="heel strikes")
    ax.set_aspect("equal")
    ax.set(xlabel="x (m)", ylabel="y (m)",
           title=title or f"{result.name}: {result.outcome}, {int(res.n_impacts)} steps")
    ax.legend(loc="upper right")
    return _save(fig, path)


def margins_plot(entries: Sequence[dict], path: str, *, passive: tuple | None = None,
                 title: str = "stability margins", xlabel: str = "ring") -> str:
    """Fig. 4: each ring's lowest and highest walkable incline against its training incline.

    ``entries``: dicts with ``label``, ``incline`` (training), ``lower``, ``upper`` (None
    where the ring failed on its own incline).
    """
    fig, ax = plt.subplots(figsize=(8, 4.5))
    order = sorted(range(len(entries)), key=lambda i: entries[i]["incline"])
    for j, i in enumerate(order):
        e = entries[i]
        if e["lower"] is None:
            ax.plot(j, e["incline"], "x", color="tab:red")
            continue
        ax.plot([j, j], [e["lower"], e["upper"]], "-", color="tab:blue", lw=4, alpha=0.7)
    ax.plot(range(len(order)), [entries[i]["incline"] for i in order], "k.--", lw=0.8,
            label="training incline")
    if passive is not None:
        ax.axhspan(*passive, color="tab:orange", alpha=0.2, label="passive walker")
    ax.set_xticks(range(len(order)), [entries[i]["label"] for i in order], rotation=90,
                  fontsize=7)
    ax.set(ylabel="incline φ (rad)", xlabel=xlabel, title=title)
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def manifold_projections(rings: Sequence, pairs: Sequence[tuple[int, int, str]], path: str,
                         labels: Sequence[str]) -> str:
    """Fig. 5: the rings' PE centers projected on pairs of state coordinates."""
    fig, axes = plt.subplots(1, len(pairs), figsize=(5 * len(pairs), 4.2))
    axes = np.atleast_1d(axes)
    colors = plt.cm.coolwarm(np.linspace(0, 1, max(len(rings), 2)))
    for ax, (i, j, name) in zip(axes, pairs, strict=True):
        for r, lab, col in zip(rings, labels, colors, strict=False):
            c = np.asarray(r.params.centers)
            ax.plot(c[:, i], c[:, j], ".-", ms=2, lw=0.7, color=col, label=lab)
        ax.set(title=name)
        ax.grid(alpha=0.3)
    axes[-1].legend(fontsize=6, ncol=2)
    return _save(fig, path)


def success_rates(names: Sequence[str], rates: Mapping[str, Sequence[float]], path: str, *,
                  title: str) -> str:
    """Bar chart of success rates over random terrains.

    ``rates`` maps a label (a kind of terrain) to one rate per name in ``names``; several
    labels give grouped bars with a legend.
    """
    fig, ax = plt.subplots(figsize=(max(6, 0.35 * len(names) * max(1, len(rates))), 4))
    width = 0.8 / len(rates)
    for k, (label, values) in enumerate(rates.items()):
        ax.bar(np.arange(len(names)) + (k - (len(rates) - 1) / 2) * width,
               100 * np.asarray(values), width, label=label)
    ax.set_xticks(range(len(names)), names, rotation=90, fontsize=7)
    ax.set(ylabel="success (%)", ylim=(0, 105), title=title)
    ax.grid(alpha=0.3, axis="y")
    if len(rates) > 1:
        ax.legend(fontsize=8, loc="upper right")
    return _save(fig, path)
