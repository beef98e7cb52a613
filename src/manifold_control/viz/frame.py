"""One picture of a walker on its terrain, as an RGB array (Gymnasium's ``rgb_array``)."""

from __future__ import annotations

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from manifold_control import terrain as terrain_mod
from manifold_control.viz.animate import LEAD


def render_rgb(walker, x, foot, ground: terrain_mod.TileTerrain, *, window: float = 2.5,
               size: tuple[int, int] = (480, 256), label: str = "") -> np.ndarray:
    """The walker in state ``x`` with its stance foot at ``foot`` on ``ground``: an
    ``(height, width, 3)`` ``uint8`` image, the camera at the walker as in the GIFs
    (:data:`~manifold_control.viz.animate.LEAD` of the ``2 * window`` m wide view)."""
    pts = np.asarray(walker.link_points(np.asarray(x))) + np.asarray(foot)[None, :]
    cx = float(pts[:, 0].mean())
    lo, hi = cx - 2 * window * LEAD, cx + 2 * window * (1 - LEAD)
    gx = np.linspace(lo, hi, 240)
    gy = np.asarray(terrain_mod.height(ground.to_arrays(), gx))
    dpi = 80
    fig = Figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.fill_between(gx, gy, gy.min() - 5.0, color="0.85", lw=0)
    ax.plot(gx, gy, "k", lw=1.2)
    ax.plot(pts[:, 0], pts[:, 1], "o-", color="tab:blue", lw=2.5, ms=4)
    here = float(np.interp(cx, gx, gy))
    span_y = 2 * window * size[1] / size[0]  # equal scales on both axes
    ax.set_xlim(lo, hi)
    ax.set_ylim(here - 0.3 * span_y, here + 0.7 * span_y)
    ax.set_axis_off()
    if label:
        ax.text(0.02, 0.95, label, transform=ax.transAxes, fontsize=8, va="top")
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
