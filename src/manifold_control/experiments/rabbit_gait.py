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
as ``manifold_control/data/rabbit_gait.json``; ``manifold-control gait --model rabbit
--design PATH`` reruns the design (about 4 minutes on two CPU cores, mostly compiling and
verifying; the optimization itself, about 10 s).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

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


#: RABBIT's gait design (:class:`gait_design.GaitSpec`)
SPEC = gait_design.GaitSpec(
    model="rabbit (TAC parameters, Set A)",
    start=hand_made_free,
    target_speed=TARGET_SPEED,
    torque_limit=TORQUE_LIMIT,
    force_scale=Rabbit().weight,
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
