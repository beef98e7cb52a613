"""Animated GIFs of walks (matplotlib draws each frame once, Pillow writes the GIF)."""

from __future__ import annotations

import os

import jax
import matplotlib.pyplot as plt
import numpy as np
from PIL import Image

from manifold_control import terrain as terrain_mod

#: where the walker sits in the frame (fraction of the width from the left): most of the
#: picture shows the terrain ahead
LEAD = 0.3


def walk_gif(result, path: str, *, fps: int = 20, speedup: float = 1.0,
             window: float = 2.5, max_frames: int = 400) -> str:
    """A GIF of a walk that loops forever: the camera follows the walker, who stays at
    :data:`LEAD` of the width, so the terrain ahead is in view (``2 * window`` m wide);
    the label gives the time and the incline under the walker."""
    walker, res = result.walker, result.rollout
    t = np.asarray(res.dense.t)
    keep = np.concatenate([[True], np.diff(t) > 0]) & (t <= float(res.time))
    xs, feet, t = np.asarray(res.dense.x)[keep], np.asarray(res.dense.foot)[keep], t[keep]
    pts = np.asarray(jax.vmap(walker.link_points)(xs)) + feet[:, None, :]
    frames = np.unique(np.searchsorted(t, np.arange(0, t[-1], speedup / fps)))[:max_frames]
    if frames.size == 0:  # a walk that ends at once: its first state
        frames = np.zeros(1, dtype=int)
    ground = result.ground.to_arrays()
    # the ground once on a fine grid (one JAX call), then NumPy per frame
    grid_x = np.linspace(pts[..., 0].min() - 2 * window, pts[..., 0].max() + 2 * window,
                         4000)
    grid_y = np.asarray(terrain_mod.height(ground, grid_x))
    grid_phi = np.arctan(np.gradient(grid_y, grid_x))
    fig, ax = plt.subplots(figsize=(6.4, 3.4))
    fill = [None]
    line, = ax.plot([], [], "o-", color="tab:blue", lw=2.5, ms=4)
    gline, = ax.plot([], [], "k", lw=1.2)
    label = ax.text(0.02, 0.92, "", transform=ax.transAxes, fontsize=9, va="top")
    ax.set(xlabel="x (m)", ylabel="height (m)",
           title=f"{result.name or walker.name}: {result.outcome}")
    fig.tight_layout()
    # equal scales on both axes: the height shown follows the axes' shape
    box = ax.get_position()
    span_y = 2 * window * (box.height * fig.get_figheight()) / (box.width * fig.get_figwidth())

    def draw(k):
        cx = pts[k, :, 0].mean()
        lo, hi = cx - 2 * window * LEAD, cx + 2 * window * (1 - LEAD)
        gx = np.linspace(lo, hi, 240)
        gy = np.interp(gx, grid_x, grid_y)
        gline.set_data(gx, gy)
        if fill[0] is not None:
            fill[0].remove()
        fill[0] = ax.fill_between(gx, gy, gy.min() - 5.0, color="0.85", lw=0)
        line.set_data(pts[k, :, 0], pts[k, :, 1])
        ax.set_xlim(lo, hi)
        here = np.interp(cx, grid_x, grid_y)
        ax.set_ylim(here - 0.3 * span_y, here + 0.7 * span_y)
        phi = np.interp(cx, grid_x, grid_phi)
        label.set_text(f"t = {t[k]:.2f} s   incline {phi:+.3f} rad")

    # each frame drawn once, straight from the canvas (matplotlib's animation writer drew
    # every frame three times: its tick labels' layout was most of a GIF's cost)
    images = []
    for k in frames:
        draw(k)
        fig.canvas.draw()
        images.append(Image.fromarray(np.array(fig.canvas.buffer_rgba())))
    plt.close(fig)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".tmp-{os.path.basename(path)}")
    # loop=0: the GIF loops forever
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                   duration=int(1000 / fps), loop=0)
    os.replace(tmp, path)
    return path
