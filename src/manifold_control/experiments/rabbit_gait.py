"""RABBIT's HZD walking gait: its design spec, its report, a figure and an animation.

No Bézier coefficients for RABBIT are published in the sources we found, so the gait
the HZD controller (:mod:`manifold_control.control.hzd`) realizes is designed by the
generic gait designer (:mod:`manifold_control.control.gait_design`, the optimization of
Westervelt, Grizzle & Koditschek, IEEE TAC 2003) from RABBIT's spec (:data:`SPEC`):

* average speed :data:`TARGET_SPEED` (the robot's 0.75 m/s);
* |u_i| ≤ :data:`TORQUE_LIMIT`, the robot's peak actuator torque;
* zero-dynamics multiplier ``δ² ≤`` :data:`MAX_MULTIPLIER`, θ̇ ≥ :data:`MIN_THETA_DOT`;
* stance-foot normal force ≥ :data:`MIN_NORMAL_FORCE` and friction ratio ≤
  :data:`DESIGN_FRICTION` (inside the required 0.7), in single support and at impact;
* swing-foot clearance ≥ ``4 s (1 - s)`` :data:`CLEARANCE`, arriving downward at least
  at :data:`MIN_STRIKE_SPEED`;
* RABBIT's posture: knees never hyperextended (q41, q42 ≤ 0) and |q1| ≤
  :data:`MAX_TORSO_LEAN`;

started from a hand-made walking posture sequence (:func:`hand_made_free`).

Criterion. Erez & Smart (2007, Sec. IV-B) measure their RABBIT controllers by the
performance criterion "C3" of Chevallereau & Aoustin (2001); its definition is not
published in a form we found, so the torque-squared-per-step-length cost J of the HZD
papers is used, and reported, as the criterion.

Seeds 0-3 of the start's perturbation all reach the same optimum. The result is shipped
as ``manifold_control/data/rabbit_gait.json``. :func:`design_gait` takes about 4 minutes
on two CPU cores, mostly compiling and verifying; the optimization itself, about 10 s.
"""

from __future__ import annotations

import math
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from manifold_control import simulate
from manifold_control.control import gait_design, hzd
from manifold_control.walkers.rabbit import Rabbit

#: the robot's walking speed (m/s), the design target
TARGET_SPEED = 0.75
#: RABBIT's peak actuator torque (N m): the design bound and the controller's saturation
TORQUE_LIMIT = Rabbit.torque_limit
#: bound on the zero dynamics' multiplier δ²
MAX_MULTIPLIER = 0.8
#: lowest phase rate along the step (rad/s)
MIN_THETA_DOT = 0.3
#: friction ratio the design allows (the requirement is 0.7)
DESIGN_FRICTION = 0.6
#: lowest stance-foot normal force (N)
MIN_NORMAL_FORCE = 50.0
#: swing-foot clearance at mid-step (m); the bound is 4 s (1 - s) times this
CLEARANCE = 0.04
#: lowest downward speed of the swing foot at heel strike (m/s)
MIN_STRIKE_SPEED = 0.05
#: largest torso lean |q1| (rad)
MAX_TORSO_LEAN = 0.5
#: Simpson double intervals of the phase grid used by the design
DESIGN_NODES = 40
#: scale of the seeded perturbation of the hand-made start (rad)
START_NOISE = 0.02

#: the keys of :func:`gait_report` (the command-line contract)
REPORT_KEYS = gait_design.REPORT_KEYS


# --- the design spec --------------------------------------------------------------------
def _femur_angle(direction: float, knee: float, femur: float, tibia: float) -> float:
    """Absolute femur angle of a leg whose hip-to-foot line has absolute angle
    ``direction``, for a knee angle ``knee`` ≤ 0 (knee in front of that line)."""
    return direction + math.atan2(-tibia * math.sin(knee), femur + tibia * math.cos(knee))


def hand_made_free(
    walker: Rabbit = Rabbit(), half_angle: float = 0.25, lean: float = 0.1
) -> np.ndarray:
    """A hand-made walking posture sequence as free coefficients α_2..α_6 (4, 5).

    Coefficient k is the posture at s = k/6: the stance leg's hip-to-foot line turns
    from ``π + half_angle`` (foot ahead) to ``π - half_angle``, the swing leg's the other
    way; the stance knee bends by 0.2 - 0.1 sin(πs) rad, the swing knee by
    0.2 + 0.7 sin(πs) rad; the torso leans forward by ``lean``.
    """
    femur, tibia = walker.params.femur_length, walker.params.tibia_length
    rows = []
    for k in range(2, hzd.DEGREE + 1):
        s = k / hzd.DEGREE
        bump = math.sin(math.pi * s)
        stance_knee, swing_knee = -0.2 + 0.1 * bump, -0.2 - 0.7 * bump
        stance = _femur_angle(math.pi + half_angle * (1 - 2 * s), stance_knee, femur, tibia)
        swing = _femur_angle(math.pi - half_angle * (1 - 2 * s), swing_knee, femur, tibia)
        rows.append([stance + lean, swing + lean, stance_knee, swing_knee])
    return np.array(rows).T


def _posture(q: jax.Array) -> jax.Array:
    """RABBIT's posture rows (≥ 0 where met) of configurations q (K, 5): knees not
    hyperextended, |q1| ≤ :data:`MAX_TORSO_LEAN`."""
    return jnp.concatenate([-q[:, 2], -q[:, 3], MAX_TORSO_LEAN - jnp.abs(q[:, 4])])


def _weight(walker: Rabbit) -> float:
    """RABBIT's weight (N)."""
    return sum(walker.chain.masses) * walker.params.gravity


#: RABBIT's gait design (:class:`gait_design.GaitSpec`)
SPEC = gait_design.GaitSpec(
    model="rabbit (TAC parameters, Set A)",
    start=hand_made_free,
    target_speed=TARGET_SPEED,
    torque_limit=TORQUE_LIMIT,
    force_scale=_weight(Rabbit()),
    max_multiplier=MAX_MULTIPLIER,
    min_theta_dot=MIN_THETA_DOT,
    design_friction=DESIGN_FRICTION,
    min_normal_force=MIN_NORMAL_FORCE,
    clearance=CLEARANCE,
    min_strike_speed=MIN_STRIKE_SPEED,
    posture=_posture,
    nodes=DESIGN_NODES,
    start_noise=START_NOISE,
)


def make_policy(walker: Rabbit | None = None, **options: Any) -> hzd.HZDPolicy:
    """RABBIT's HZD controller (default options: PD, saturation at :data:`TORQUE_LIMIT`)."""
    return hzd.HZDPolicy(Rabbit() if walker is None else walker,
                         **{"torque_limit": TORQUE_LIMIT, **options})  # fmt: skip


def default_controller(
    path: Any = None,
) -> tuple[Rabbit, hzd.HZDPolicy, hzd.HZDParams, np.ndarray]:
    """(walker, policy, params, x0) of RABBIT's shipped gait (:func:`hzd.default_controller`)."""
    return hzd.default_controller(Rabbit(), path)


# --- the shipped gait ---------------------------------------------------------------------
def gait_report(path: Any = None, *, measure: bool = False) -> dict:
    """The HZD gait's numbers: ``speed`` (m/s), ``step_length`` (m), ``period`` (s), ``cost``
    (J, N² m s), ``multipliers`` (|Floquet multipliers|, largest first), ``peak_torque``
    (N m), ``stable``, then the extras of :func:`gait_design.measure_gait`.

    Args:
        path: a gait file (default: the shipped one).
        measure: re-measure with the full simulator (tens of seconds) instead of reading
            the numbers stored in the file.
    """
    return gait_design.gait_report(SPEC, Rabbit(), path, measure=measure)


def design_gait(
    seed: int = 0,
    maxiter: int = 200,
    *,
    path: str | os.PathLike | None = None,
    policy: hzd.HZDPolicy | None = None,
) -> dict:
    """Rerun RABBIT's gait design (:func:`gait_design.design_gait` with :data:`SPEC`).

    Args:
        seed: seeds the perturbation (scale :data:`START_NOISE`) of the hand-made start.
        maxiter: SLSQP iterations.
        path: where to write the gait file (``None``: do not write).
        policy: the controller whose options are stored (default :func:`make_policy`).
    """
    chosen = make_policy() if policy is None else policy
    return gait_design.design_gait(SPEC, chosen, seed, maxiter, path=path)


# --- figure and animation -----------------------------------------------------------------
def walk_gait(
    steps: int = 3,
    x0: Any = None,
    path: Any = None,
) -> tuple[Rabbit, hzd.HZDPolicy, hzd.HZDParams, simulate.Rollout]:
    """(walker, policy, params, recorded rollout) of ``steps`` steps of a gait file's gait
    (default: the shipped one) on flat ground, from ``x0`` (default: its fixed point)."""
    walker, policy, params, start = default_controller(path)
    res = gait_design.walk_steps(policy, params, start if x0 is None else x0, steps)
    return walker, policy, params, res


def _frames(walker: Rabbit, res: simulate.Rollout, every: float) -> np.ndarray:
    """World stick-figure points (F, 7, 2) every ``every`` seconds of a recorded walk."""
    t = np.asarray(res.dense.t)
    end = float(res.time)
    idx = [int(np.argmin(np.abs(t - tt))) for tt in np.arange(0.0, end, every)]
    pts = jax.vmap(walker.link_points)(res.dense.x[np.array(idx)])
    return np.asarray(pts) + np.asarray(res.dense.foot[np.array(idx)])[:, None, :]


def gait_figure(path: str | os.PathLike, steps: int = 3) -> None:
    """Write a PNG: the shipped gait as stick figures over ``steps`` steps, its joint
    angles and its torques over one step (from the fixed point, full simulator)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    walker, _, _, res = walk_gait(steps)
    frames = _frames(walker, res, 0.08)
    t_step = float(res.impacts.time[0])
    t = np.asarray(res.dense.t)
    first = t < t_step
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), gridspec_kw={"height_ratios": [1.2, 1, 1]})
    for k, pts in enumerate(frames):
        axes[0].plot(pts[:, 0], pts[:, 1], color=plt.cm.viridis(k / len(frames)), lw=1)
    axes[0].axhline(0.0, color="k", lw=0.8)
    axes[0].set_aspect("equal")
    axes[0].set_title(f"HZD gait of RABBIT, {steps} steps")
    axes[0].set_xlabel("x (m)")
    for i, name in enumerate(walker.state_labels[:5]):
        axes[1].plot(t[first], np.asarray(res.dense.x)[first, i], label=name)
    axes[1].set_ylabel("angle (rad)")
    axes[1].legend(ncol=5, fontsize=8)
    for i, name in enumerate(walker.control_labels):
        axes[2].plot(t[first], np.asarray(res.dense.u)[first, i], label=name)
    axes[2].set_ylabel("torque (N m)")
    axes[2].set_xlabel("time in the step (s)")
    axes[2].legend(ncol=4, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def gait_gif(path: str | os.PathLike, steps: int = 3, fps: int = 20) -> None:
    """Write an animated GIF of the shipped gait over ``steps`` steps (Pillow writer)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    walker, _, _, res = walk_gait(steps)
    frames = _frames(walker, res, 1.0 / fps)
    fig, ax = plt.subplots(figsize=(5, 2.6))
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlim(frames[:, :, 0].min() - 0.2, frames[:, :, 0].max() + 0.2)
    ax.set_ylim(-0.05, 1.5)
    ax.set_aspect("equal")
    ax.set_axis_off()
    (line,) = ax.plot([], [], "o-", lw=2, ms=3)

    def draw(k):
        line.set_data(frames[k, :, 0], frames[k, :, 1])
        return (line,)

    anim = FuncAnimation(fig, draw, frames=len(frames), blit=True)
    anim.save(path, writer=PillowWriter(fps=fps), dpi=60)
    plt.close(fig)
