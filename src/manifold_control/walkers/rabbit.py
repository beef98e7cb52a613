"""RABBIT: the planar five-link biped with a torso, knees and point feet.

Model of Westervelt, Grizzle & Koditschek, "Hybrid zero dynamics of planar biped
walkers", IEEE TAC 2003 (TAC), and of the robot of Chevallereau et al., IEEE Control
Systems Magazine 2003 (CSM). Five rigid links (torso, two femurs, two tibias); four
actuators, at the hips (femur against torso) and the knees (tibia against femur); no
ankles. In single support the stance foot is a frictional pin; heel strike is an
instantaneous, inelastic impact (no slip, no rebound, the old stance foot lifts off).

State (Grizzle's coordinates; all angles counter-clockwise, rad):

====== ======= ===== ===============================================================
index  name    unit  meaning and sign
====== ======= ===== ===============================================================
0      q31     rad   stance hip: stance femur relative to the torso
1      q32     rad   swing hip: swing femur relative to the torso
2      q41     rad   stance knee: stance tibia relative to the stance femur
3      q42     rad   swing knee: swing tibia relative to the swing femur
4      q1      rad   torso absolute angle from the upward vertical
5-9    dq..    rad/s the rates of the above, in the same order
====== ======= ===== ===============================================================

Absolute link angles: femur_i = q3i + q1, tibia_i = q3i + q4i + q1, measured so that a
link's unit vector from its proximal to its distal end is ``(-sin a, cos a)``: the
torso points up at q1 = 0, a hanging leg has absolute angle π. Walking is toward +x,
so q1 < 0 leans the torso forward, and a knee flexes the human way (foot behind the
knee) when q4i < 0; q4i > 0 is hyperextension.

Control ``u`` (N m), each torque acting on its joint angle's coordinate (B = [I₄; 0]):
``(stance hip, swing hip, stance knee, swing knee)``, i.e. generalized forces on
(q31, q32, q41, q42).

Parameters (:class:`RabbitParams`): Set A, the TAC model (Table I), is the default
(:meth:`RabbitParams.tac`); Set B, identified on the robot (CSM), is
:meth:`RabbitParams.robot`. Centre-of-mass offsets are measured from the link's
proximal joint: from the hip for the torso (upward) and the femurs, from the knee for
the tibias. Set A is read as Grizzle's model files read it: its inertias are about the
proximal joint (hip for torso and femur, knee for tibia) and include the legs' 0.83
kg m² of reflected rotor inertia lumped into the link; Set B's inertias are about the
centre of mass and carry no rotor inertia.

Guard and reset: heel strike when the swing foot reaches the ground moving down, at
least ``armed_margin`` ahead of the stance foot (:meth:`Rabbit.armed`). The reset
solves the impact of the extended 7-DOF model (the stance-foot position added) and
relabels the legs, q31 ↔ q32 and q41 ↔ q42 (TAC Sec. II-B).

Limitations: point feet; the stance foot never slips and never lifts during single
support (check :meth:`Rabbit.ground_reaction` and :meth:`Rabbit.impact_report`
against the friction cone yourself); no joint limits or actuator saturation in the
model; the swing leg may pass through the ground before heel strike.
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

#: values of :attr:`RabbitParams.inertia_about`
INERTIA_READINGS = ("joint", "com")

#: pre-impact step length (m), knee angle (rad), forward torso lean (rad) and hip speed
#: (m/s) of :meth:`Rabbit.default_state`
_DEFAULT_STEP = 0.39
_DEFAULT_KNEE = -0.2
_DEFAULT_LEAN = 0.1
_DEFAULT_SPEED = 0.75

#: the link kinds, in the order of :attr:`RabbitParams.masses`
_LINKS = ("torso", "femur", "tibia")


def _unit(angle: Array) -> Array:
    """Unit vector(s) (..., 2) of a link at absolute angle(s) ``angle``: (-sin a, cos a)."""
    return jnp.stack([-jnp.sin(angle), jnp.cos(angle)], axis=-1)


@dataclass(frozen=True)
class RabbitParams:
    """Physical parameters of RABBIT (primary quantities only). Defaults: Set A (TAC).

    Attributes:
        torso_mass, femur_mass, tibia_mass: link masses (kg), > 0.
        torso_length, femur_length, tibia_length: link lengths (m), > 0.
        torso_com, femur_com, tibia_com: centre-of-mass distance from the link's
            proximal joint (m), in [0, length]: from the hip for the torso (upward)
            and the femur, from the knee for the tibia.
        torso_inertia, femur_inertia, tibia_inertia: moments of inertia (kg m²) about
            the point named by ``inertia_about``.
        inertia_about: ``"joint"`` (about the proximal joint, Set A as Grizzle reads it)
            or ``"com"`` (about the centre of mass, Set B); the inertia about the centre
            of mass, ``I - m c²`` for ``"joint"``, must be > 0.
        gravity: gravitational acceleration (m/s²), > 0.
    """

    torso_mass: float = 20.0
    femur_mass: float = 6.8
    tibia_mass: float = 3.2
    torso_length: float = 0.625
    femur_length: float = 0.4
    tibia_length: float = 0.4
    torso_com: float = 0.2
    femur_com: float = 0.163
    tibia_com: float = 0.128
    torso_inertia: float = 2.22
    femur_inertia: float = 1.08
    tibia_inertia: float = 0.93
    inertia_about: str = "joint"
    gravity: float = 9.81

    @classmethod
    def tac(cls) -> RabbitParams:
        """Set A: the model of the TAC paper (Table I), inertias about the proximal joint."""
        return cls()

    @classmethod
    def robot(cls) -> RabbitParams:
        """Set B: identified on the robot (CSM 2003), inertias about the centre of mass."""
        return cls(
            torso_mass=12.0,
            torso_com=0.24,
            femur_com=0.11,
            tibia_com=0.24,
            torso_inertia=1.33,
            femur_inertia=0.47,
            tibia_inertia=0.20,
            inertia_about="com",
        )

    @property
    def masses(self) -> tuple[float, float, float]:
        """(torso, femur, tibia) masses (kg)."""
        return (self.torso_mass, self.femur_mass, self.tibia_mass)

    @property
    def com_inertias(self) -> tuple[float, float, float]:
        """(torso, femur, tibia) moments of inertia about the centre of mass (kg m²)."""
        given = (self.torso_inertia, self.femur_inertia, self.tibia_inertia)
        if self.inertia_about == "com":
            return given
        offsets = (self.torso_com, self.femur_com, self.tibia_com)
        return tuple(i - m * c * c for i, m, c in zip(given, self.masses, offsets, strict=True))

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first non-physical parameter."""
        if self.inertia_about not in INERTIA_READINGS:
            raise ValueError(
                f"inertia_about must be one of {INERTIA_READINGS}, got {self.inertia_about!r}"
            )
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name != "inertia_about" and not (
                isinstance(value, int | float) and math.isfinite(value)
            ):
                raise ValueError(f"{f.name} must be a finite number, got {value!r}")
        if self.gravity <= 0.0:
            raise ValueError(f"gravity must be > 0 m/s², got {self.gravity}")
        for link, inertia_com in zip(_LINKS, self.com_inertias, strict=True):
            mass, length, com = (getattr(self, f"{link}_{k}") for k in ("mass", "length", "com"))
            if mass <= 0.0:
                raise ValueError(f"{link}_mass must be > 0 kg, got {mass}")
            if length <= 0.0:
                raise ValueError(f"{link}_length must be > 0 m, got {length}")
            if not 0.0 <= com <= length:
                raise ValueError(
                    f"{link}_com must lie in [0, {link}_length = {length}] m, got {com}"
                )
            if inertia_com <= 0.0:
                raise ValueError(
                    f"{link}_inertia must give a positive inertia about the centre of mass "
                    f"(inertia_about={self.inertia_about!r}: got {inertia_com:.4g} kg m²)"
                )


def _femur_angle(direction: float, knee: float, femur: float, tibia: float) -> float:
    """Absolute femur angle of a leg whose hip-to-foot line has absolute angle ``direction``.

    For a knee angle ``knee`` ≤ 0 (bent the human way) the femur is turned from the
    hip-to-foot line by the hip-knee-foot triangle's angle at the hip, knee in front.
    """
    return direction + math.atan2(-tibia * math.sin(knee), femur + tibia * math.cos(knee))


@dataclass(frozen=True)
class Rabbit(ChainWalker):
    """RABBIT as a :class:`~manifold_control.walkers.base.Walker` (see the module docstring).

    Attributes:
        params: physical parameters (Set A by default).
        armed_margin: the swing foot must be at least this far ahead of the stance foot
            (m) for a ground contact to count as heel strike, so that scuffing near the
            stance foot at mid-stance does not.
        min_hip_height: fall when the hip is lower than this above the ground (m).
        max_torso_lean: fall when |q1| exceeds this (rad).
        max_knee_hyperextension: fall when a knee angle q4i exceeds this (rad), i.e. the
            knee folds the wrong way.
    """

    name: ClassVar[str] = "rabbit"
    state_labels: ClassVar[tuple[str, ...]] = (
        "q31", "q32", "q41", "q42", "q1", "dq31", "dq32", "dq41", "dq42", "dq1",
    )  # fmt: skip
    control_labels: ClassVar[tuple[str, ...]] = (
        "stance_hip", "swing_hip", "stance_knee", "swing_knee",
    )  # fmt: skip
    #: HZD declarations (:mod:`manifold_control.control.hzd`): the joints are actuated,
    #: the torso angle q1 is not; phase θ = -q31 - q41/2 - q1 (TAC's choice, increasing)
    hzd_actuated: ClassVar[tuple[int, ...]] = (0, 1, 2, 3)
    hzd_phase: ClassVar[tuple[float, ...]] = (-1.0, 0.0, -0.5, 0.0, -1.0)
    #: RABBIT's peak actuator torque (Chevallereau et al., IEEE CSM 2003)
    torque_limit: ClassVar[float | None] = 150.0

    params: RabbitParams = field(default_factory=RabbitParams.tac)
    armed_margin: float = 0.05
    min_hip_height: float = 0.4
    max_torso_lean: float = 1.0
    max_knee_hyperextension: float = 0.3

    # --- kinematics -------------------------------------------------------------
    def _joints(self, q: Array) -> Array:
        """Joint positions relative to the stance foot; q: (5,) -> (5, 2).

        Rows: stance knee, hip, torso top, swing knee, swing foot.
        """
        p = self.params
        q31, q32, q41, q42, q1 = q
        stance_knee = -p.tibia_length * _unit(q31 + q41 + q1)
        hip = stance_knee - p.femur_length * _unit(q31 + q1)
        swing_knee = hip + p.femur_length * _unit(q32 + q1)
        return jnp.stack(
            [
                stance_knee,
                hip,
                hip + p.torso_length * _unit(q1),
                swing_knee,
                swing_knee + p.tibia_length * _unit(q32 + q42 + q1),
            ]
        )

    def _bodies(self, q: Array) -> tuple[Array, Array]:
        """COM positions (5, 2) and absolute angles (5,) of the links.

        Order: stance tibia, stance femur, torso, swing femur, swing tibia.
        """
        p = self.params
        q31, q32, q41, q42, q1 = q
        stance_knee, hip, _, swing_knee, _ = self._joints(q)
        angles = jnp.stack([q31 + q41 + q1, q31 + q1, q1, q32 + q1, q32 + q42 + q1])
        com = jnp.stack(
            [
                stance_knee + p.tibia_com * _unit(angles[0]),
                hip + p.femur_com * _unit(angles[1]),
                hip + p.torso_com * _unit(angles[2]),
                hip + p.femur_com * _unit(angles[3]),
                swing_knee + p.tibia_com * _unit(angles[4]),
            ]
        )
        return com, angles

    @property
    def chain(self) -> PlanarChain:
        """The five links as a :class:`PlanarChain` pinned at the stance foot."""
        m_torso, m_femur, m_tibia = self.params.masses
        i_torso, i_femur, i_tibia = self.params.com_inertias
        return PlanarChain(
            self._bodies,
            (m_tibia, m_femur, m_torso, m_femur, m_tibia),
            (i_tibia, i_femur, i_torso, i_femur, i_tibia),
            self.params.gravity,
        )

    def contact(self, q: Array) -> Array:
        """Swing-foot position relative to the stance foot; q: (5,) -> (2,)."""
        return self._joints(q)[4]

    def hip(self, x: Array) -> tuple[Array, Array]:
        """Hip (where the femurs meet the torso) position and velocity; x: (10,) -> ((2,), (2,))."""
        return jax.jvp(lambda q: self._joints(q)[1], (x[:5],), (x[5:],))

    def link_points(self, x: Array) -> Array:
        """Stick-figure polyline relative to the stance foot; x: (10,) -> (7, 2).

        Rows: stance foot, stance knee, hip, torso top, hip, swing knee, swing foot.
        """
        knee1, hip, top, knee2, foot2 = self._joints(x[:5])
        return jnp.stack([jnp.zeros(2), knee1, hip, top, hip, knee2, foot2])

    # --- continuous phase (the rest of the mechanics: lagrangian.ChainWalker) ----
    def input_matrix(self) -> Array:
        """B (5, 4): the hip and knee torques act on q31, q32, q41, q42; none on q1."""
        return jnp.eye(5, 4)

    # --- discrete phase ---------------------------------------------------------
    @staticmethod
    def relabel(x: Array) -> Array:
        """Swap stance and swing legs, q31 ↔ q32 and q41 ↔ q42 (rates too); (10,) -> (10,)."""
        return x[jnp.array([1, 0, 3, 2, 4, 6, 5, 8, 7, 9])]

    def fall(self, x: Array, hip_clearance: Array) -> Array:
        """Fall test; returns an outcome code of :mod:`~manifold_control.walkers.base`.

        ``FALL`` when the hip clearance is below ``min_hip_height``, |q1| exceeds
        ``max_torso_lean`` or a knee angle exceeds ``max_knee_hyperextension``; else
        ``BACKWARDS`` when the hip is behind the stance foot and moving backward (just
        after heel strike it is behind but moving forward); else ``RUNNING``.

        Args:
            x: (10,) state.
            hip_clearance: () the hip's height above the ground directly under it (m).
        """
        q = x[:5]
        hip, hip_velocity = self.hip(x)
        fallen = (
            (hip_clearance < self.min_hip_height)
            | (jnp.abs(q[4]) > self.max_torso_lean)
            | (jnp.max(q[2:4]) > self.max_knee_hyperextension)
        )
        backwards = (hip[0] < 0.0) & (hip_velocity[0] < 0.0)
        return jnp.where(fallen, base.FALL, jnp.where(backwards, base.BACKWARDS, base.RUNNING))

    # --- helpers ----------------------------------------------------------------
    def validate(self) -> None:
        """Raise ``ValueError`` naming the first non-physical parameter."""
        self.params.validate()
        for name in ("armed_margin", "min_hip_height", "max_torso_lean"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.max_knee_hyperextension < math.pi:
            raise ValueError(
                "max_knee_hyperextension must lie in [0, pi) rad, "
                f"got {self.max_knee_hyperextension}"
            )

    def default_state(self) -> Array:
        """A plausible post-impact state, until a designed gait replaces it.

        Heel strike of a symmetric stance: both feet on the ground a step of
        ``_DEFAULT_STEP`` apart, knees bent by ``_DEFAULT_KNEE``, torso leaning forward by
        ``_DEFAULT_LEAN``, the hip moving forward at ``_DEFAULT_SPEED`` while the swing
        leg is still in the world.
        """
        femur, tibia, knee = self.params.femur_length, self.params.tibia_length, _DEFAULT_KNEE
        leg = math.sqrt(femur**2 + tibia**2 + 2.0 * femur * tibia * math.cos(knee))
        half = math.asin(0.5 * _DEFAULT_STEP / leg)
        q1 = -_DEFAULT_LEAN
        q = [
            _femur_angle(math.pi - half, knee, femur, tibia) - q1,
            _femur_angle(math.pi + half, knee, femur, tibia) - q1,
            knee,
            knee,
            q1,
        ]
        # the stance leg turns rigidly about the foot; torso and swing leg keep still
        qd = [-_DEFAULT_SPEED / leg, 0.0, 0.0, 0.0, 0.0]
        return self.reset(jnp.array(q + qd))
