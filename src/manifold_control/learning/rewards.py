"""Rewards r(x, u) for the value V = int r dt (eq. 4 of Erez & Smart 2007).

A reward is a frozen (hashable) dataclass called as ``reward(walker, x, u)``, so that it
can be a static argument of the compiled simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
from jax import Array

from manifold_control.walkers import base


@dataclass(frozen=True)
class ProgressReward:
    """Compass-gait reward: forward hip velocity minus a quadratic effort penalty.

    ``r = v_hip_x - effort_weight * u.u`` (m/s and (N m)^2). Its integral over a walk is
    the distance the hip covers minus the weighted effort. The paper does not give the
    compass gait's reward; this is the plain choice "forward progress minus effort"
    (falls are scored by the search, see :mod:`manifold_control.learning.random_search`).
    """

    effort_weight: float = 0.01

    def __call__(self, walker: base.Walker, x: Array, u: Array) -> Array:
        return walker.hip(x)[1][0] - self.effort_weight * jnp.dot(u, u)


#: the readings of eq. 8's effort term, see :class:`RabbitReward`
EFFORT_FORMS = ("torque", "printed")


@dataclass(frozen=True)
class RabbitReward:
    """Eq. 8, ``r = 10 v_hip_x - (1/6) (u.u / u_max^2)^3`` with u_max = 120 N m.

    The paper prints the effort term as ``(u.u / u_max)^3 / 6`` and calls u_max (= 120) a
    scalar that "tunes the nonlinear action penalty". Its name and size are a torque's
    (RABBIT's motors saturate at 150 N m), and ``u.u`` is a squared torque, so the default
    reading (``form="torque"``) divides by ``u_max^2``: the penalty ``(|u|/u_max)^6 / 6``
    is small below 120 N m and steep above. ``form="printed"`` divides by u_max itself, as
    typeset; with 120 its effort term is ~20x the velocity term on the HZD gait (|u| ~ 44
    N m rms), and the gradient then slows the walker until it stalls (README).
    """

    velocity_weight: float = 10.0
    u_max: float = 120.0
    form: str = "torque"

    def __post_init__(self) -> None:
        if self.form not in EFFORT_FORMS:
            raise ValueError(f"unknown eq. 8 form {self.form!r} (use one of {EFFORT_FORMS})")

    def __call__(self, walker: base.Walker, x: Array, u: Array) -> Array:
        scale = self.u_max ** 2 if self.form == "torque" else self.u_max
        return (self.velocity_weight * walker.hip(x)[1][0]
                - (jnp.dot(u, u) / scale) ** 3 / 6.0)
