"""The walker interface: a planar legged walker as a hybrid system of pure functions.

Every walker (compass gait, RABBIT, ...) is a frozen, hashable dataclass that
subclasses :class:`Walker`. Being hashable, a walker is passed to ``jax.jit`` as a
static argument and its parameters are compiled in as constants.

Coordinates. A walker's state ``x`` (shape ``(n_state,)``) describes the body relative
to its *stance foot*, which is pinned to the ground. The stance foot's world position
``foot`` (shape ``(2,)``, ``[x, y]``, y up, walking toward +x) is a discrete state kept
by the simulator. At heel strike the swing foot becomes the new stance foot, so the
simulator sets ``foot <- foot + swing_foot(x-)`` and ``x <- reset(x-)``.

Guard (impact surface). Heel strike happens when the swing foot reaches the ground
under it, moving down, with the swing leg ahead (:meth:`Walker.armed`). The guard
function itself is generic (:func:`manifold_control.simulate.guard`): the swing foot's
height above the terrain.

Mechanics. Besides the hybrid system, a walker states its Lagrangian mechanics in
generalized coordinates ``q`` (``x = [q, qd]``): the mass matrix, the bias term and the
input matrix of ``D(q) qdd + bias(q, qd) = B u``, the bodies' masses and centres of
mass (which give the potential energy), the kinetic and potential energy and the
angular momentum. The walker contract test checks every registered walker's methods
against each other and against an autodiff Lagrangian (docs/walker-contract.md).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import ClassVar

import jax.numpy as jnp
from jax import Array

#: Outcome codes used by the fall test and the simulator.
RUNNING = 0
FALL = 1
NO_IMPACT = 2
BACKWARDS = 3
DIVERGED = 4
TOO_SLOW = 5
OUTCOME_NAMES = ("success", "fall", "no_impact", "backwards", "diverged", "too_slow")


@dataclass(frozen=True)
class Walker(abc.ABC):
    """Contract of a planar walker. Subclasses are frozen dataclasses of parameters."""

    #: short registry name (``"compass"``, ``"rabbit"``)
    name: ClassVar[str]
    #: state labels, in order; ``len(state_labels) == n_state``
    state_labels: ClassVar[tuple[str, ...]]
    #: control labels, in order
    control_labels: ClassVar[tuple[str, ...]]
    #: the shortest stride (s) a gait of this walker takes: sizes the impact logs of walks
    #: (a walk of T seconds logs ``T / min_stride_time + 2`` impacts; more are counted)
    min_stride_time: ClassVar[float] = 0.2
    #: the longest stride (s): no heel strike within it is ``no_impact``; it bounds the
    #: settling and the recording of a cycle
    max_stride_time: ClassVar[float] = 3.0
    #: the actuators' peak torque (N m): every walk saturates each torque to +-this
    #: (:meth:`saturate`); ``None``: unbounded
    torque_limit: ClassVar[float | None] = None

    @property
    def n_state(self) -> int:
        return len(self.state_labels)

    @property
    def n_control(self) -> int:
        return len(self.control_labels)

    def saturate(self, u: Array) -> Array:
        """The torques the actuators apply for the commanded ``u``: each clipped to
        ``+-torque_limit`` (``u`` itself if the walker has no limit)."""
        if self.torque_limit is None:
            return u
        return jnp.clip(u, -self.torque_limit, self.torque_limit)

    @property
    def n_q(self) -> int:
        """Number of generalized coordinates; the state is ``x = [q, qd]``."""
        return self.n_state // 2

    @property
    @abc.abstractmethod
    def gravity(self) -> float:
        """Gravitational acceleration (m/s^2), acting along -y."""

    # --- continuous phase -------------------------------------------------------
    @abc.abstractmethod
    def dynamics(self, x: Array, u: Array) -> Array:
        """Single-support vector field ``xdot = f(x, u)``; x: (n,), u: (m,) -> (n,).

        Equals ``[qd, D(q)^-1 (B u - bias(q, qd))]`` with :meth:`mass_matrix`,
        :meth:`bias` and :meth:`input_matrix` (Lagrange's equations, the stance foot
        pinned).
        """

    @abc.abstractmethod
    def mass_matrix(self, q: Array) -> Array:
        """Mass matrix D(q), symmetric positive definite; q: (n_q,) -> (n_q, n_q).

        ``T = 1/2 qd^T D(q) qd`` is :meth:`kinetic_energy`.
        """

    @abc.abstractmethod
    def bias(self, q: Array, qd: Array) -> Array:
        """Bias term ``C(q, qd) qd + G(q)`` (Coriolis, centrifugal and gravity forces);
        q, qd: (n_q,) -> (n_q,)."""

    @abc.abstractmethod
    def input_matrix(self) -> Array:
        """B (n_q, n_control): the generalized forces of the controls are ``B @ u``."""

    @abc.abstractmethod
    def body_masses(self) -> Array:
        """Masses (k,) of the walker's k bodies (point masses or links), kg."""

    @abc.abstractmethod
    def mass_points(self, q: Array) -> Array:
        """Centres of mass of the k bodies relative to the stance foot, world axes;
        q: (n_q,) -> (k, 2). The potential energy is ``gravity * sum(m_i y_i)``."""

    @abc.abstractmethod
    def kinetic_energy(self, x: Array) -> Array:
        """Kinetic energy (J), the stance foot at rest; x: (n,) -> ()."""

    @abc.abstractmethod
    def potential_energy(self, x: Array) -> Array:
        """Gravitational potential energy (J), zero at the stance foot's height; x: (n,) -> ()."""

    def energy(self, x: Array) -> Array:
        """Total mechanical energy (J): kinetic plus potential, stance foot at height 0."""
        return self.kinetic_energy(x) + self.potential_energy(x)

    @abc.abstractmethod
    def angular_momentum(self, x: Array, point: Array) -> Array:
        """Total angular momentum (z, counter-clockwise positive, kg m^2/s) about a point
        fixed in the world, given relative to the stance foot; x: (n,), point: (2,) -> ()."""

    # --- kinematics (relative to the stance foot, world axes) -------------------
    @abc.abstractmethod
    def swing_foot(self, x: Array) -> Array:
        """Swing-foot position relative to the stance foot; (2,)."""

    @abc.abstractmethod
    def hip(self, x: Array) -> tuple[Array, Array]:
        """Hip position and velocity relative to the stance foot; ((2,), (2,))."""

    @abc.abstractmethod
    def link_points(self, x: Array) -> Array:
        """Points to draw the walker as a stick figure, relative to the stance foot; (k, 2)."""

    # --- discrete phase ---------------------------------------------------------
    @abc.abstractmethod
    def armed(self, x: Array) -> Array:
        """True when a guard crossing counts as heel strike (swing leg ahead)."""

    @abc.abstractmethod
    def reset(self, x: Array) -> Array:
        """Impact map with stance/swing relabeling: pre-impact x- -> post-impact x+."""

    @abc.abstractmethod
    def fall(self, x: Array, hip_clearance: Array) -> Array:
        """Fall test; returns an outcome code (``RUNNING`` when the walker is fine).

        ``hip_clearance`` is the hip's height above the ground directly under it.
        """

    # --- helpers ----------------------------------------------------------------
    @abc.abstractmethod
    def validate(self) -> None:
        """Raise ``ValueError`` naming the first non-physical parameter."""

    def default_state(self) -> Array:
        """A post-impact state from which the walker, uncontrolled or with its default
        controller, settles on a gait on its default incline."""
        return jnp.zeros(self.n_state)
