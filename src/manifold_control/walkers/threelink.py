"""The planar three-link biped with a torso: two straight legs, a torso, point feet.

Model of Grizzle, Abba & Plestan, "Asymptotically stable walking for biped robots:
analysis via systems with impulse effects", IEEE TAC 46(1), 2001, and of Westervelt,
Grizzle, Chevallereau, Choi & Morris, "Feedback Control of Dynamic Bipedal Robot
Locomotion", CRC 2007 (FCDBRL), whose three-link example it is. Two legs of length r,
each a point mass m at its middle (r/2 from the hip); a point mass M_H at the hip; the
torso a point mass M_T at distance l from the hip; no link inertias. Two actuators, each
between the torso and one leg; none at the stance foot (one degree of underactuation).
In single support the stance foot is a frictional pin; heel strike is an instantaneous,
inelastic impact (no slip, no rebound, the old stance foot lifts off).

State (all angles counter-clockwise, rad; walking toward +x):

====== ========= ===== =============================================================
index  name      unit  meaning and sign
====== ========= ===== =============================================================
0      q_st      rad   stance hip: stance leg relative to the torso
1      q_sw      rad   swing hip: swing leg relative to the torso
2      q_torso   rad   torso absolute angle from the upward vertical
3-5    dq..      rad/s the rates of the above, in the same order
====== ========= ===== =============================================================

Absolute leg angles are ``q_st + q_torso`` and ``q_sw + q_torso``, measured so that a
link's unit vector from its proximal to its distal end is ``(-sin a, cos a)`` (as for
RABBIT, :mod:`manifold_control.walkers.rabbit`): the torso points up at q_torso = 0, a
hanging leg has absolute angle π, q_torso < 0 leans the torso forward.

Control ``u`` (N m): ``(stance hip, swing hip)``, the torques between the torso and the
stance and swing legs, acting on q_st and q_sw (B = [I₂; 0]).

Parameters (:class:`ThreeLinkParams`): r = 1 m, m = 5 kg, M_H = 15 kg, M_T = 10 kg,
l = 0.5 m, g = 9.8 m/s², as in the MATLAB files that accompany FCDBRL
(``model_params_three_link.m``; the mass placement, torque coordinates and impact
model of ``gen_model_three_link.m``; the files are redistributed in public
repositories, where we read them). The TAC 2001 paper's own table was not available to
us to check; the values match those recalled for it.

Guard and reset: heel strike when the swing foot reaches the ground moving down, at
least ``armed_margin`` ahead of the stance foot (:meth:`ThreeLink.armed`). With straight
legs of equal length the swing foot touches the ground wherever it passes the stance
foot; it may pass through the ground there, as in every compass-like model. The reset
solves the impact of the extended 5-DOF model (the stance-foot position added) and
relabels the legs, q_st ↔ q_sw (FCDBRL Sec. 3.4).

HZD declarations (:mod:`manifold_control.control.hzd`): the hip angles are actuated,
the torso angle is not; the phase θ = -q_st - q_torso is minus the stance leg's
absolute angle, which decreases as the hip passes over the stance foot.

Limitations: point masses and point feet; the stance foot never slips and never lifts
during single support (check :meth:`ThreeLink.ground_reaction` and
:meth:`ThreeLink.impact_report` against the friction cone yourself); no joint limits
or actuator saturation in the model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import ClassVar

import jax
import jax.numpy as jnp
from jax import Array

from manifold_control.walkers import base
from manifold_control.walkers.lagrangian import ChainWalker, PlanarChain

#: pre-impact step length (m), forward torso lean (rad) and hip speed (m/s) of
#: :meth:`ThreeLink.default_state`
_DEFAULT_STEP = 0.5
_DEFAULT_LEAN = 0.2
_DEFAULT_SPEED = 0.8


def _unit(angle: Array) -> Array:
    """Unit vector(s) (..., 2) of a link at absolute angle(s) ``angle``: (-sin a, cos a)."""
    return jnp.stack([-jnp.sin(angle), jnp.cos(angle)], axis=-1)


@dataclass(frozen=True)
class ThreeLinkParams:
    """Physical parameters of the three-link biped (FCDBRL's values by default).

    Attributes:
        r: leg length, hip to foot (m), > 0.
        m: mass of each leg, a point at r/2 from the hip (kg), > 0.
        m_hip: hip mass (kg), ≥ 0.
        m_torso: torso mass, a point at ``l`` from the hip (kg), ≥ 0.
        l: distance from the hip to the torso's mass (m), > 0.
        g: gravitational acceleration (m/s²), > 0.
    """

    r: float = 1.0
    m: float = 5.0
    m_hip: float = 15.0
    m_torso: float = 10.0
    l: float = 0.5
    g: float = 9.8

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first non-physical parameter."""
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise ValueError(f"{f.name} must be a finite number, got {value!r}")
        for name in ("r", "m", "l", "g"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("m_hip", "m_torso"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must be >= 0 kg, got {getattr(self, name)}")


@dataclass(frozen=True)
class ThreeLink(ChainWalker):
    """The three-link biped as a :class:`~manifold_control.walkers.base.Walker` (see the
    module docstring).

    Attributes:
        params: physical parameters.
        armed_margin: the swing foot must be at least this far ahead of the stance foot
            (m) for a ground contact to count as heel strike, so that the straight swing
            leg passing the stance foot does not.
        min_hip_height: fall when the hip is lower than this above the ground (m).
        max_torso_lean: fall when |q_torso| exceeds this (rad).
    """

    name: ClassVar[str] = "threelink"
    state_labels: ClassVar[tuple[str, ...]] = (
        "q_st", "q_sw", "q_torso", "dq_st", "dq_sw", "dq_torso",
    )  # fmt: skip
    control_labels: ClassVar[tuple[str, ...]] = ("stance_hip", "swing_hip")
    hzd_actuated: ClassVar[tuple[int, ...]] = (0, 1)
    hzd_phase: ClassVar[tuple[float, ...]] = (-1.0, 0.0, -1.0)
    #: the actuators' bound: about M_T g l = 49 N m, the torso's largest static torque
    #: about the hip (no published figure; ``docs/threelink.md``)
    torque_limit: ClassVar[float | None] = 50.0

    params: ThreeLinkParams = field(default_factory=ThreeLinkParams)
    armed_margin: float = 0.1
    min_hip_height: float = 0.6
    max_torso_lean: float = 1.0

    # --- kinematics -------------------------------------------------------------
    def _points(self, q: Array) -> Array:
        """Hip, torso mass and swing foot relative to the stance foot; q (3,) -> (3, 2)."""
        p = self.params
        hip = -p.r * _unit(q[0] + q[2])
        return jnp.stack([hip, hip + p.l * _unit(q[2]), hip + p.r * _unit(q[1] + q[2])])

    def _bodies(self, q: Array) -> tuple[Array, Array]:
        """The point masses (4, 2) (stance leg, hip, torso, swing leg) and their links'
        absolute angles (4,) (no inertia: the angles carry no energy)."""
        hip, torso, foot = self._points(q)
        com = jnp.stack([0.5 * hip, hip, torso, 0.5 * (hip + foot)])
        return com, jnp.stack([q[0] + q[2], q[2], q[2], q[1] + q[2]])

    @property
    def chain(self) -> PlanarChain:
        """The four point masses as a :class:`PlanarChain` pinned at the stance foot."""
        p = self.params
        return PlanarChain(self._bodies, (p.m, p.m_hip, p.m_torso, p.m), (0.0,) * 4, p.g)

    def contact(self, q: Array) -> Array:
        """Swing-foot position relative to the stance foot; q: (3,) -> (2,)."""
        return self._points(q)[2]

    def hip(self, x: Array) -> tuple[Array, Array]:
        """Hip position and velocity relative to the stance foot; x: (6,) -> ((2,), (2,))."""
        return jax.jvp(lambda q: self._points(q)[0], (x[:3],), (x[3:],))

    def link_points(self, x: Array) -> Array:
        """Stick-figure polyline relative to the stance foot; x: (6,) -> (5, 2).

        Rows: stance foot, hip, torso mass, hip, swing foot.
        """
        hip, torso, foot = self._points(x[:3])
        return jnp.stack([jnp.zeros(2), hip, torso, hip, foot])

    # --- continuous phase (the rest of the mechanics: lagrangian.ChainWalker) ----
    def input_matrix(self) -> Array:
        """B (3, 2): the hip torques act on q_st and q_sw; none on q_torso."""
        return jnp.eye(3, 2)

    # --- discrete phase ---------------------------------------------------------
    @staticmethod
    def relabel(x: Array) -> Array:
        """Swap stance and swing legs, q_st ↔ q_sw (rates too); (6,) -> (6,)."""
        return x[jnp.array([1, 0, 2, 4, 3, 5])]

    def fall(self, x: Array, hip_clearance: Array) -> Array:
        """Fall test; returns an outcome code of :mod:`~manifold_control.walkers.base`.

        ``FALL`` when the hip clearance is below ``min_hip_height`` or |q_torso| exceeds
        ``max_torso_lean``; else ``BACKWARDS`` when the hip is behind the stance foot and
        moving backward; else ``RUNNING``.
        """
        hip, hip_velocity = self.hip(x)
        fallen = (hip_clearance < self.min_hip_height) | (jnp.abs(x[2]) > self.max_torso_lean)
        backwards = (hip[0] < 0.0) & (hip_velocity[0] < 0.0)
        return jnp.where(fallen, base.FALL, jnp.where(backwards, base.BACKWARDS, base.RUNNING))

    # --- helpers ----------------------------------------------------------------
    def validate(self) -> None:
        """Raise ``ValueError`` naming the first non-physical parameter."""
        self.params.validate()
        for name in ("armed_margin", "min_hip_height", "max_torso_lean"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")

    def default_state(self) -> Array:
        """A plausible post-impact state (the designed gait's fixed point is better).

        Heel strike of a symmetric stance, the feet ``_DEFAULT_STEP`` apart, the torso
        leaning forward by ``_DEFAULT_LEAN``, the stance leg turning rigidly about its
        foot with the hip at ``_DEFAULT_SPEED``.
        """
        half = math.asin(0.5 * _DEFAULT_STEP / self.params.r)
        q_torso = -_DEFAULT_LEAN
        q = [math.pi - half - q_torso, math.pi + half - q_torso, q_torso]
        qd = [-_DEFAULT_SPEED / self.params.r, 0.0, 0.0]
        return self.reset(jnp.array(q + qd))
