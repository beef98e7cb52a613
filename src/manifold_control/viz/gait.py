"""A walker's shipped HZD gait drawn: a figure of its steps, joints and torques, and a GIF.

Generic over every walker with a shipped gait file (:func:`manifold_control.control.hzd.gait_path`):
the gait is walked from its fixed point on flat ground by the full simulator
(:func:`manifold_control.control.gait_design.walk_steps`).
"""

from __future__ import annotations

import os

import jax
import matplotlib.pyplot as plt
import numpy as np

from manifold_control import terrain as terrain_mod
from manifold_control.control import gait_design, hzd
from manifold_control.viz import animate
from manifold_control.viz.figures import save_png


def _walked(walker, steps: int):
    """The recorded rollout of ``steps`` steps of the walker's shipped gait."""
    _, policy, params, x0 = hzd.default_controller(walker)
    return gait_design.walk_steps(policy, params, x0, steps)


def gait_figure(walker, path: str | os.PathLike, steps: int = 3) -> str:
    """Write a PNG: the shipped gait as stick figures over ``steps`` steps, then its joint
    angles and its torques over the first step."""
    res = _walked(walker, steps)
    t = np.asarray(res.dense.t)
    keep = t <= float(res.time)
    picks = np.unique(np.searchsorted(t[keep], np.arange(0.0, float(res.time), 0.08)))
    pts = (np.asarray(jax.vmap(walker.link_points)(res.dense.x[picks]))
           + np.asarray(res.dense.foot[picks])[:, None, :])
    first = t < float(res.impacts.time[0])
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), gridspec_kw={"height_ratios": [1.2, 1, 1]})
    for k, frame in enumerate(pts):
        axes[0].plot(frame[:, 0], frame[:, 1], color=plt.cm.viridis(k / len(pts)), lw=1)
    axes[0].axhline(0.0, color="k", lw=0.8)
    axes[0].set(aspect="equal", title=f"HZD gait of {walker.name}, {steps} steps",
                xlabel="x (m)", ylabel="height (m)")
    for i, name in enumerate(walker.state_labels[:walker.n_q]):
        axes[1].plot(t[first], np.asarray(res.dense.x)[first, i], label=name)
    axes[1].set(ylabel="angle (rad)")
    for i, name in enumerate(walker.control_labels):
        axes[2].plot(t[first], np.asarray(res.dense.u)[first, i], label=name)
    axes[2].set(ylabel="torque (N m)", xlabel="time in the step (s)")
    for ax in axes[1:]:
        ax.legend(ncol=5, fontsize=8)
    fig.tight_layout()
    return save_png(fig, str(path))


def gait_gif(walker, path: str | os.PathLike, steps: int = 3, fps: int = 20) -> str:
    """Write a looping GIF of ``steps`` steps of the shipped gait on flat ground
    (:func:`manifold_control.viz.animate.walk_gif`)."""
    from manifold_control.experiments.walking import WalkResult

    res = _walked(walker, steps)
    reach = float(np.asarray(res.foot)[0]) + 1.0
    ground = terrain_mod.TileTerrain((terrain_mod.Tile(reach, 0.0),), runup=1.0)
    return animate.walk_gif(WalkResult(walker, ground, res, f"{int(res.n_impacts)} steps",
                                       f"HZD gait of {walker.name}"), str(path), fps=fps)
