"""The three-link biped's HZD walking gait: its design spec and its loader.

The gait is designed by the generic gait designer
(:mod:`manifold_control.control.gait_design`, the optimization of Westervelt, Grizzle &
Koditschek, IEEE TAC 2003) from the spec :data:`SPEC`:

* average speed :data:`TARGET_SPEED`;
* |u_i| ≤ :data:`TORQUE_LIMIT`, the design bound and the controller's saturation:
  about M_T g l = 49 N m, the largest static torque the torso's weight exerts about the
  hip, so an actuator of this size can hold the torso in any posture;
* the designer's default stability, friction (0.6) and normal-force (50 N) bounds;
* swing-foot clearance ≥ 4 σ (1 - σ) :data:`CLEARANCE` over the second half of the step
  (from :data:`CLEARANCE_FROM`): the straight swing leg touches the ground where it
  passes the stance foot, and must be clear of it once it is ahead;
* the torso's lean |q_torso| ≤ :data:`MAX_TORSO_LEAN`;

started from a hand-made posture sequence (:func:`hand_made_free`). The result is
shipped as ``manifold_control/data/threelink_gait.json``
(:func:`manifold_control.control.hzd.default_controller` loads it); ``manifold-control
gait --model threelink --design PATH`` reruns the design.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from manifold_control.control import gait_design, hzd
from manifold_control.walkers.threelink import ThreeLink

#: the design's walking speed (m/s): of the designs at 0.8 and 1.0 m/s, the one that walks
#: the wider range of slopes (docs/threelink.md)
TARGET_SPEED = 1.0
#: bound on every torque (N m): the design bound and the controller's saturation
TORQUE_LIMIT = ThreeLink.torque_limit
#: swing-foot clearance (m) over the second half of the step ...
CLEARANCE = 0.04
#: ... from this phase on
CLEARANCE_FROM = 0.5
#: largest torso lean |q_torso| (rad)
MAX_TORSO_LEAN = 0.5


def hand_made_free(
    walker: ThreeLink = ThreeLink(), half_angle: float = 0.25, lean: float = 0.2,
    reach: float = 0.15,
) -> np.ndarray:
    """A hand-made walking posture sequence as free coefficients α_2..α_6 (2, 5).

    Coefficient k is the posture at s = k/6: the stance leg's absolute angle turns from
    ``π + half_angle`` (foot ahead of the hip) to ``π - half_angle``; the swing leg's
    the other way, ahead of that mirror image by ``reach`` sin(πs) so that its foot is
    off the ground once ahead; the torso leans forward by ``lean``.
    """
    rows = []
    for k in range(2, hzd.DEGREE + 1):
        s = k / hzd.DEGREE
        stance = math.pi + half_angle * (1 - 2 * s)
        swing = math.pi - half_angle * (1 - 2 * s) + reach * math.sin(math.pi * s)
        rows.append([stance + lean, swing + lean])
    return np.array(rows).T


def _posture(q: jax.Array) -> jax.Array:
    """The torso's lean bound (≥ 0 where met) at configurations q (K, 3)."""
    return MAX_TORSO_LEAN - jnp.abs(q[:, 2])


#: the three-link biped's gait design (:class:`gait_design.GaitSpec`)
SPEC = gait_design.GaitSpec(
    model="threelink (FCDBRL parameters)",
    start=hand_made_free,
    target_speed=TARGET_SPEED,
    torque_limit=TORQUE_LIMIT,
    force_scale=ThreeLink().weight,
    clearance=CLEARANCE,
    clearance_from=CLEARANCE_FROM,
    posture=_posture,
)
