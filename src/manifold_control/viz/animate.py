"""Animated GIFs of walks (matplotlib + Pillow)."""

from __future__ import annotations

import os

import jax
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.animation import FuncAnimation, PillowWriter

from manifold_control import terrain as terrain_mod


def walk_gif(result, path: str, *, fps: int = 20, speedup: float = 1.0,
             window: float = 2.5, max_frames: int = 400) -> str:
    """A GIF of a walk: the walker follows the camera over the terrain."""
    walker, res = result.walker, result.rollout
    t = np.asarray(res.dense.t)
    keep = np.concatenate([[True], np.diff(t) > 0]) & (t <= float(res.time))
    xs, feet, t = np.asarray(res.dense.x)[keep], np.asarray(res.dense.foot)[keep], t[keep]
    pts = np.asarray(jax.vmap(walker.link_points)(xs)) + feet[:, None, :]
    frames = np.unique(np.searchsorted(t, np.arange(0, t[-1], speedup / fps)))[:max_frames]
    ground = result.ground.to_arrays()
    # the ground once on a fine grid (one JAX call), then NumPy per frame
    grid_x = np.linspace(pts[..., 0].min() - 2 * window, pts[..., 0].max() + 2 * window,
                         4000)
    grid_y = np.asarray(terrain_mod.height(ground, grid_x))
    fig, ax = plt.subplots(figsize=(6, 3.2))
    line, = ax.plot([], [], "o-", color="tab:blue", lw=2.5, ms=4)
    gline, = ax.plot([], [], "k", lw=1)
    label = ax.text(0.02, 0.9, "", transform=ax.transAxes)
    ax.set_aspect("equal")

    def draw(k):
        cx = pts[k, :, 0].mean()
        gx = np.linspace(cx - window, cx + window, 200)
        gy = np.interp(gx, grid_x, grid_y)
        gline.set_data(gx, gy)
        line.set_data(pts[k, :, 0], pts[k, :, 1])
        ax.set_xlim(cx - window, cx + window)
        ax.set_ylim(gy.min() - 0.2, gy.min() + 2 * window * 0.55)
        label.set_text(f"t = {t[k]:.2f} s")
        return line, gline, label

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".tmp-{os.path.basename(path)}")
    anim.save(tmp, writer=PillowWriter(fps=fps))
    plt.close(fig)
    os.replace(tmp, path)
    return path
