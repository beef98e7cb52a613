"""Static figures: the paper's Figs. 2, 4 and 5, the passive sweep, terrain statistics."""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence

import jax
import matplotlib.pyplot as plt
import numpy as np

from manifold_control import terrain as terrain_mod


def save_png(fig, path: str) -> str:
    """Write ``fig`` to ``path`` (PNG) atomically and close it; returns ``path``."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".tmp-{os.path.basename(path)}")
    fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    os.replace(tmp, path)
    return path


def _numbered(path: str, title: str) -> str:
    """``title`` with the paper's figure number, read from a file name ``figN_*``
    (``fig4_margins.png`` -> ``"Fig. 4: ..."``); other names leave it as it is."""
    match = re.match(r"fig(\d+)_", os.path.basename(path))
    if match is None or title.startswith("Fig."):
        return title
    return f"Fig. {match.group(1)}: {title}"


def _legend_outside(ax, **kw) -> None:
    """The legend to the right of the axes, off the data."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kw)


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
    return save_png(fig, path)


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
    norm = plt.Normalize(0.0, float(t[-1]))
    for k in picks:
        ax.plot(pts[k, :, 0], pts[k, :, 1], "-", color=plt.cm.viridis(norm(t[k])), lw=1.2,
                alpha=0.8)
    feet_imp = np.asarray(res.impacts.foot)[: int(res.n_impacts)]
    ax.plot(feet_imp[:, 0], feet_imp[:, 1], "v", color="tab:red", ms=4, label="heel strikes")
    ax.set_aspect("equal")
    ax.set(xlabel="x (m)", ylabel="height (m)",
           title=_numbered(path, title or f"{result.name}: {result.outcome}, "
                                          f"{int(res.n_impacts)} steps"))
    # an inset colour bar keeps the height of the (equal-aspect) axes
    bar = fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap="viridis"),
                       cax=ax.inset_axes([1.01, 0.0, 0.012, 1.0]))
    bar.set_label("time (s)")
    ax.legend(loc="upper right", bbox_to_anchor=(1.0, -0.12), borderaxespad=0.0, fontsize=8,
              frameon=False)
    ax.grid(alpha=0.25)
    return save_png(fig, path)


def margins_plot(entries: Sequence[dict], path: str, *, passive: tuple | None = None,
                 title: str = "stability margins", xlabel: str = "ring") -> str:
    """Fig. 4: each ring's lowest and highest walkable incline against its training incline.

    ``entries``: dicts with ``label``, ``incline`` (training), ``lower``, ``upper`` (None
    where the ring failed on its own incline).
    """
    fig, ax = plt.subplots(figsize=(max(8.0, 2.5 + 0.3 * len(entries)), 4.5))
    order = sorted(range(len(entries)), key=lambda i: entries[i]["incline"])
    labelled = set()
    for j, i in enumerate(order):
        e = entries[i]
        if e["lower"] is None:
            ax.plot(j, e["incline"], "x", color="tab:red", ms=8,
                    label=None if "x" in labelled else "fails on its own incline")
            labelled.add("x")
            continue
        ax.plot([j, j], [e["lower"], e["upper"]], "-", color="tab:blue", lw=4, alpha=0.7,
                label=None if "bar" in labelled else "10 s margins")
        labelled.add("bar")
    ax.plot(range(len(order)), [entries[i]["incline"] for i in order], "k.--", lw=0.8,
            label="training incline")
    if passive is not None:
        ax.axhspan(*passive, color="tab:orange", alpha=0.2, label="passive walker's margins")
    ax.set_xticks(range(len(order)), [entries[i]["label"] for i in order], rotation=90,
                  fontsize=8)
    ax.set(ylabel="incline φ (rad)", xlabel=xlabel, title=_numbered(path, title))
    ax.grid(alpha=0.3)
    _legend_outside(ax, fontsize=8)
    return save_png(fig, path)


def manifold_projections(rings: Sequence, pairs: Sequence[tuple[int, int, str]], path: str,
                         labels: Sequence[str]) -> str:
    """Fig. 5: the rings' PE centers projected on pairs of state coordinates.

    ``pairs``: ``(i, j, name)`` with ``name`` as ``"what: a vs b"``; the state is
    ``x = (q, dq)`` (angles in rad, then their rates in rad/s), which gives the axes' units.
    The rings are coloured by their training incline, and the legend sits beside the axes.
    """
    fig, axes = plt.subplots(1, len(pairs), figsize=(5 * len(pairs) + 1.5, 4.4))
    axes = np.atleast_1d(axes)
    inclines = [float(getattr(r, "incline", k)) for k, r in enumerate(rings)]
    rank = np.argsort(np.argsort(inclines))
    colors = plt.cm.coolwarm(rank / max(len(rings) - 1, 1))
    for ax, (i, j, name) in zip(axes, pairs, strict=True):
        n = np.asarray(rings[0].params.centers).shape[1]
        for r, lab, col in zip(rings, labels, colors, strict=False):
            c = np.asarray(r.params.centers)
            ax.plot(c[:, i], c[:, j], ".-", ms=2, lw=0.8, color=col, label=lab)
        what, _, coords = name.partition(": ")
        a, _, b = coords.partition(" vs ")
        unit = {True: "rad", False: "rad/s"}
        ax.set(title=what if b else name,
               xlabel=f"{a if b else f'x[{i}]'} ({unit[i < n // 2]})",
               ylabel=f"{b if b else f'x[{j}]'} ({unit[j < n // 2]})")
        ax.grid(alpha=0.3)
    fig.suptitle(_numbered(path, "PE centers of the rings (the manifolds)"))
    _legend_outside(axes[-1], fontsize=7, ncol=1 if len(rings) <= 16 else 2,
                    title="ring", title_fontsize=8)
    return save_png(fig, path)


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
    ax.set_xticks(range(len(names)), names, rotation=90, fontsize=8)
    ax.set(ylabel="success (% of terrains)", xlabel="controller", ylim=(0, 105), title=title)
    ax.grid(alpha=0.3, axis="y")
    if len(rates) > 1:
        _legend_outside(ax, fontsize=8, title="terrains", title_fontsize=8)
    return save_png(fig, path)
