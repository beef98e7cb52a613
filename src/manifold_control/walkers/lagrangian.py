"""Planar rigid-body mechanics by automatic differentiation of the kinematics.

A model is a :class:`PlanarChain`: a pure function ``bodies(q) -> (com, angle)`` giving
each rigid body's centre-of-mass position ``com`` (B, 2) and absolute angle ``angle``
(B,) from the generalized coordinates ``q`` (n,), plus constant masses (B,) and
moments of inertia about each centre of mass (B,). Any planar tree or chain fits,
whatever its coordinates (relative or absolute angles, base positions).

From the kinematics alone it gives the Euler-Lagrange equations in the form

    D(q) q̈ + C(q, q̇) q̇ + G(q) = τ

(Spong & Vidyasagar 1989, eq. 6.3.12). With ``J_b = ∂com_b/∂q`` and
``a_b = ∂angle_b/∂q``,

* ``D = Σ_b m_b J_bᵀ J_b + I_b a_bᵀ a_b``;
* ``C q̇ = Σ_b m_b J_bᵀ (J̇_b q̇) + I_b a_bᵀ (ȧ_b q̇)``, where ``J̇_b q̇`` is the second
  derivative of ``com_b(q + t q̇)`` at ``t = 0``. This equals the Christoffel-symbol
  form built from ∂D/∂q, because the terms of ``d/dt(∂T/∂q̇)`` and ``∂T/∂q`` that
  carry the second derivatives of the kinematics cancel; it costs one nested
  forward-mode pass instead of a derivative of D;
* ``G = ∂V/∂q = g Σ_b m_b ∂com_b,y/∂q``, with y up.

The impact of a point of the chain with the ground (:meth:`PlanarChain.impact`) uses
the *extended* model: the same bodies with the base (the point the ``bodies`` frame is
pinned at, e.g. a stance foot) added as two more generalized coordinates (Westervelt,
Grizzle & Koditschek, IEEE TAC 2003, Sec. II-B, which extends by the hip instead; the
two are equivalent).

Everything is built from ``jax.jvp`` and ``jax.jacfwd``, so every method works under
``jit``, ``vmap`` and ``grad``. A chain is a frozen dataclass; it is hashable when its
``bodies`` function is (a module-level function or a bound method of a hashable
object), so it can be a static argument of ``jit``.

A walker made of such a chain subclasses :class:`ChainWalker`: it states its kinematics
(the chain, the swing foot's position, the legs' relabeling, the input matrix) and
inherits the mechanics of the walker contract from them.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from manifold_control.walkers import base

#: ``bodies(q) -> (com (B, 2), angle (B,))``
BodiesFn = Callable[[Array], tuple[Array, Array]]


class ImpactReport(NamedTuple):
    """What heel strike does at a pre-impact state (ground axes, see :func:`ground_axes`).

    Attributes:
        impulse: (2,) impulse on the striking foot, [tangential, normal] (N s);
            tangential is positive in the walking direction.
        friction_ratio: |tangential / normal|, to compare with the friction coefficient.
        lift_velocity: the old stance foot's post-impact velocity along the ground
            normal (m/s); it lifts off cleanly when ≥ 0.
    """

    impulse: Array
    friction_ratio: Array
    lift_velocity: Array


def ground_axes(incline: float) -> Array:
    """Rows: ground tangent (walking direction) and outward normal for an incline (rad)."""
    c, s = jnp.cos(incline), jnp.sin(incline)
    return jnp.array([[c, s], [-s, c]])


def spd_solve(a: Array, b: Array) -> Array:
    """Solve ``a x = b`` for a small symmetric positive definite ``a`` (n, n).

    An unrolled Cholesky factorization ``a = L Lᵀ`` and two substitutions, written out
    element by element (n is a compile-time constant, at most ~10 here): XLA fuses it
    into a few kernels, several times cheaper on CPU than the LU custom calls of
    ``jnp.linalg.solve`` for n = 5, and differentiable in every mode. Only the lower
    triangle of ``a`` is read.

    Args:
        a: (n, n) symmetric positive definite.
        b: (n,) or (n, k) right-hand side(s).

    Returns:
        x, shaped like b.
    """
    n = a.shape[0]
    low = [[None] * n for _ in range(n)]
    inv_diag = [None] * n
    for j in range(n):
        diag = jnp.sqrt(a[j, j] - sum(low[j][k] ** 2 for k in range(j)))
        low[j][j], inv_diag[j] = diag, 1.0 / diag
        for i in range(j + 1, n):
            low[i][j] = (a[i, j] - sum(low[i][k] * low[j][k] for k in range(j))) * inv_diag[j]
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum(low[i][k] * y[k] for k in range(i))) * inv_diag[i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, n))) * inv_diag[i]
    return jnp.stack(x)


def _cross(r: Array, v: Array) -> Array:
    """z-component of the planar cross product; r, v: (..., 2) -> (...)."""
    return r[..., 0] * v[..., 1] - r[..., 1] * v[..., 0]


@dataclass(frozen=True)
class PlanarChain:
    """Planar rigid bodies moved by generalized coordinates q (n,).

    Attributes:
        bodies: ``bodies(q) -> (com (B, 2), angle (B,))``; centre-of-mass positions
            (m, y up) and absolute angles (rad, counter-clockwise) of the B bodies.
        masses: (B,) body masses (kg).
        inertias: (B,) moments of inertia about each body's centre of mass (kg m²).
        gravity: gravitational acceleration (m/s²), acting along -y.
    """

    bodies: BodiesFn
    masses: tuple[float, ...]
    inertias: tuple[float, ...]
    gravity: float = 9.81

    # --- kinematics -------------------------------------------------------------
    def _velocities(self, q: Array, qd: Array) -> tuple[Array, Array]:
        """COM velocities (B, 2) and angular velocities (B,) at (q, qd)."""
        return jax.jvp(self.bodies, (q,), (qd,))[1]

    def _jacobians(self, q: Array) -> tuple[Array, Array]:
        """COM Jacobians J (B, 2, n) and angle Jacobians a (B, n) at q."""
        return jax.jacfwd(self.bodies)(q)

    def _velocity_products(self, q: Array, qd: Array) -> tuple[Array, Array]:
        """The velocity-product accelerations J̇ q̇ (B, 2) and ȧ q̇ (B,) at (q, qd)."""
        return jax.jvp(lambda p: self._velocities(p, qd), (q,), (qd,))[1]

    # --- energies and momenta ---------------------------------------------------
    def kinetic_energy(self, q: Array, qd: Array) -> Array:
        """Kinetic energy ½ Σ m |v|² + ½ Σ I ω²; q, qd: (n,) -> ()."""
        v, w = self._velocities(q, qd)
        m, inertia = jnp.asarray(self.masses), jnp.asarray(self.inertias)
        return 0.5 * (jnp.sum(m * jnp.sum(v * v, axis=-1)) + jnp.sum(inertia * w * w))

    def potential_energy(self, q: Array) -> Array:
        """Gravitational potential energy g Σ m y (zero at y = 0); q: (n,) -> ()."""
        com, _ = self.bodies(q)
        return self.gravity * jnp.sum(jnp.asarray(self.masses) * com[:, 1])

    def energy(self, q: Array, qd: Array) -> Array:
        """Total mechanical energy, kinetic plus potential; q, qd: (n,) -> ()."""
        return self.kinetic_energy(q, qd) + self.potential_energy(q)

    def angular_momentum(self, q: Array, qd: Array, point: Array) -> Array:
        """Angular momentum about a fixed world point; q, qd: (n,), point: (2,) -> ().

        Σ m (com - point) × v + I ω, counter-clockwise positive.
        """
        com, _ = self.bodies(q)
        v, w = self._velocities(q, qd)
        m, inertia = jnp.asarray(self.masses), jnp.asarray(self.inertias)
        return jnp.sum(m * _cross(com - point, v)) + jnp.sum(inertia * w)

    # --- equations of motion ----------------------------------------------------
    def mass_matrix(self, q: Array) -> Array:
        """Mass matrix D(q) = Σ m Jᵀ J + I aᵀ a; q: (n,) -> (n, n), symmetric."""
        jac, ang = self._jacobians(q)
        m, inertia = jnp.asarray(self.masses), jnp.asarray(self.inertias)
        return jnp.einsum("b,bki,bkj->ij", m, jac, jac) + jnp.einsum(
            "b,bi,bj->ij", inertia, ang, ang
        )

    def gravity_vector(self, q: Array) -> Array:
        """Gravity term G(q) = ∂V/∂q; q: (n,) -> (n,)."""
        jac, _ = self._jacobians(q)
        return self.gravity * jnp.einsum("b,bi->i", jnp.asarray(self.masses), jac[:, 1, :])

    def coriolis(self, q: Array, qd: Array) -> Array:
        """Coriolis and centrifugal term C(q, q̇) q̇; q, qd: (n,) -> (n,)."""
        jac, ang = self._jacobians(q)
        acc, alpha = self._velocity_products(q, qd)
        m, inertia = jnp.asarray(self.masses), jnp.asarray(self.inertias)
        return jnp.einsum("b,bki,bk->i", m, jac, acc) + jnp.einsum("b,bi,b->i", inertia, ang, alpha)

    def bias(self, q: Array, qd: Array) -> Array:
        """Bias term h(q, q̇) = C(q, q̇) q̇ + G(q), so that D q̈ + h = τ; (n,), (n,) -> (n,)."""
        return self.coriolis(q, qd) + self.gravity_vector(q)

    def dynamics_terms(self, q: Array, qd: Array) -> tuple[Array, Array]:
        """Mass matrix D (n, n) and bias h = C q̇ + G (n,) together, from one Jacobian.

        The same numbers as :meth:`mass_matrix` and :meth:`bias`, with the kinematic
        Jacobians computed once for both.
        """
        jac, ang = self._jacobians(q)
        acc, alpha = self._velocity_products(q, qd)
        m, inertia = jnp.asarray(self.masses), jnp.asarray(self.inertias)
        d = jnp.einsum("b,bki,bkj->ij", m, jac, jac) + jnp.einsum(
            "b,bi,bj->ij", inertia, ang, ang
        )
        coriolis = jnp.einsum("b,bki,bk->i", m, jac, acc) + jnp.einsum(
            "b,bi,b->i", inertia, ang, alpha
        )
        gravity = self.gravity * jnp.einsum("b,bi->i", m, jac[:, 1, :])
        return d, coriolis + gravity

    def accelerations(self, q: Array, qd: Array, tau: Array) -> Array:
        """Generalized accelerations q̈ = D⁻¹ (τ - h); q, qd, tau: (n,) -> (n,).

        D is factored by :func:`spd_solve` (Cholesky).
        """
        d, h = self.dynamics_terms(q, qd)
        return spd_solve(d, tau - h)

    def base_force(self, q: Array, qd: Array, qdd: Array) -> Array:
        """Force (2,) the support exerts on the chain at its pinned base (the origin).

        These are the two base rows of the extended model's equations of motion with the
        base held still; they reduce to Newton's law for the whole chain,
        ``F = Σ m (J q̈ + J̇ q̇) + (Σ m) g ŷ``.

        Args:
            q, qd, qdd: (n,) coordinates, rates and accelerations.

        Returns:
            (2,) force [x, y] in world axes (N).
        """
        jac, _ = self._jacobians(q)
        acc, _ = self._velocity_products(q, qd)
        m = jnp.asarray(self.masses)
        com_acc = jnp.einsum("bki,i->bk", jac, qdd) + acc
        weight = jnp.array([0.0, self.gravity]) * jnp.sum(m)
        return jnp.einsum("b,bk->k", m, com_acc) + weight

    # --- impact -----------------------------------------------------------------
    def extended(self) -> PlanarChain:
        """The same bodies with the base position appended as 2 coordinates.

        Returns:
            A chain in q_e = (q, base_x, base_y), shape (n + 2,).
        """

        def bodies(q_e: Array) -> tuple[Array, Array]:
            com, angle = self.bodies(q_e[:-2])
            return com + q_e[-2:], angle

        return PlanarChain(bodies, self.masses, self.inertias, self.gravity)

    def impact(self, q: Array, qd: Array, contact: Callable[[Array], Array]) -> tuple[Array, Array]:
        """Inelastic, frictional (no slip, no rebound) impact of a point with the ground.

        Just before impact the base is pinned at the origin; the point ``contact(q)``
        hits the ground and sticks; the base is released. Solves

            [[D_e, -Eᵀ], [E, 0]] [q̇_e⁺; F] = [D_e q̇_e⁻; 0],

        with ``D_e`` the extended mass matrix and ``E = ∂(base + contact)/∂q_e`` (2, n+2)
        (TAC 2003, Sec. II-B). Joint actuators give no impulse.

        Args:
            q: (n,) coordinates at impact (base at the origin).
            qd: (n,) pre-impact rates.
            contact: ``contact(q) -> (2,)``, the striking point relative to the base.

        Returns:
            ``(qd_e_plus, impulse)``: post-impact extended rates (n + 2,) (the last two
            are the base's velocity) and the impulse (2,) [x, y] on the contact point
            (N s).
        """
        ext = self.extended()
        q_e = jnp.concatenate([q, jnp.zeros(2)])
        qd_e = jnp.concatenate([qd, jnp.zeros(2)])
        d_e = ext.mass_matrix(q_e)
        e = jax.jacfwd(lambda p: p[-2:] + contact(p[:-2]))(q_e)
        n_e = q_e.shape[0]
        lhs = jnp.block([[d_e, -e.T], [e, jnp.zeros((2, 2))]])
        rhs = jnp.concatenate([d_e @ qd_e, jnp.zeros(2)])
        sol = jnp.linalg.solve(lhs, rhs)
        return sol[:n_e], sol[n_e:]

    def impact_report(
        self, q: Array, qd: Array, contact: Callable[[Array], Array], incline: float = 0.0
    ) -> ImpactReport:
        """Impulse and lift-off of :meth:`impact` in the axes of a ground of ``incline`` (rad).

        Args:
            q, qd: (n,) coordinates and pre-impact rates.
            contact: ``contact(q) -> (2,)``, the striking point relative to the base.
            incline: the ground's incline, positive uphill.
        """
        qd_e, impulse = self.impact(q, qd, contact)
        axes = ground_axes(incline)
        tn = axes @ impulse
        return ImpactReport(
            impulse=tn,
            friction_ratio=jnp.abs(tn[0] / tn[1]),
            lift_velocity=axes[1] @ qd_e[q.shape[0]:],
        )


@dataclass(frozen=True)
class ChainWalker(base.Walker):
    """A walker whose bodies are a :class:`PlanarChain` pinned at the stance foot, in
    coordinates ``x = [q, qd]``.

    A subclass gives :attr:`chain`, :meth:`contact` (the swing foot from ``q``),
    :meth:`relabel`, :meth:`~manifold_control.walkers.base.Walker.input_matrix`, an
    ``armed_margin`` attribute (m) and the walker's own kinematics and fall test; this
    class derives the rest of the contract from them: Lagrange's equations
    ``D(q) q̈ + C(q, q̇) q̇ + G(q) = B u``, the energies and angular momentum, the ground
    reaction, and heel strike as the extended model's impact followed by the relabeling
    (Westervelt, Grizzle & Koditschek, IEEE TAC 2003, Sec. II-B).
    """

    @property
    @abc.abstractmethod
    def chain(self) -> PlanarChain:
        """The walker's bodies as a chain pinned at the stance foot."""

    @abc.abstractmethod
    def contact(self, q: Array) -> Array:
        """Swing-foot position relative to the stance foot; q: (n_q,) -> (2,)."""

    @staticmethod
    @abc.abstractmethod
    def relabel(x: Array) -> Array:
        """Swap the stance and swing legs' coordinates (rates too); (n,) -> (n,)."""

    @property
    def gravity(self) -> float:
        """Gravitational acceleration (m/s²), the chain's."""
        return self.chain.gravity

    @property
    def weight(self) -> float:
        """The walker's weight (N): its bodies' total mass times gravity."""
        return sum(self.chain.masses) * self.gravity

    # --- continuous phase -------------------------------------------------------
    def mass_matrix(self, q: Array) -> Array:
        """Mass matrix D(q); q: (n_q,) -> (n_q, n_q)."""
        return self.chain.mass_matrix(q)

    def bias(self, q: Array, qd: Array) -> Array:
        """C(q, q̇) q̇ + G(q); q, qd: (n_q,) -> (n_q,)."""
        return self.chain.bias(q, qd)

    def dynamics_terms(self, q: Array, qd: Array) -> tuple[Array, Array]:
        """D(q) and C(q, q̇) q̇ + G(q) together (one Jacobian for both)."""
        return self.chain.dynamics_terms(q, qd)

    def dynamics(self, x: Array, u: Array) -> Array:
        """Single support, D q̈ + C q̇ + G = B u; x: (n,), u: (m,) -> (n,)."""
        q, qd = x[:self.n_q], x[self.n_q:]
        qdd = self.chain.accelerations(q, qd, self.input_matrix() @ u)
        return jnp.concatenate([qd, qdd])

    def body_masses(self) -> Array:
        """Masses of the chain's bodies (kg), in the order of :meth:`mass_points`."""
        return jnp.asarray(self.chain.masses)

    def mass_points(self, q: Array) -> Array:
        """The bodies' centres of mass relative to the stance foot; q: (n_q,) -> (B, 2)."""
        return self.chain.bodies(q)[0]

    def kinetic_energy(self, x: Array) -> Array:
        """Kinetic energy (J) of the bodies, translation and rotation; x: (n,) -> ()."""
        return self.chain.kinetic_energy(x[:self.n_q], x[self.n_q:])

    def potential_energy(self, x: Array) -> Array:
        """Potential energy (J), the stance foot at height 0; x: (n,) -> ()."""
        return self.chain.potential_energy(x[:self.n_q])

    def angular_momentum(self, x: Array, point: Array) -> Array:
        """Angular momentum (z, kg m²/s) about ``point`` (2,), relative to the stance foot."""
        return self.chain.angular_momentum(x[:self.n_q], x[self.n_q:], point)

    def ground_reaction(self, x: Array, u: Array, incline: float = 0.0) -> Array:
        """Force of the ground on the stance foot in single support, from the stance-foot
        rows of the extended model (:meth:`PlanarChain.base_force`).

        Args:
            x: (n,) state; u: (m,) torques.
            incline: ground incline (rad), positive uphill, giving the axes.

        Returns:
            (2,) [tangential, normal] (N); the foot stays put while normal > 0 and
            |tangential / normal| is below the friction coefficient.
        """
        q, qd = x[:self.n_q], x[self.n_q:]
        qdd = self.dynamics(x, u)[self.n_q:]
        return ground_axes(incline) @ self.chain.base_force(q, qd, qdd)

    # --- kinematics and discrete phase ------------------------------------------
    def swing_foot(self, x: Array) -> Array:
        """Swing-foot position relative to the stance foot; x: (n,) -> (2,)."""
        return self.contact(x[:self.n_q])

    def armed(self, x: Array) -> Array:
        """True when the swing foot is more than ``armed_margin`` ahead of the stance foot."""
        return self.swing_foot(x)[0] > self.armed_margin

    def reset(self, x: Array) -> Array:
        """Heel strike: impact of the extended model, then :meth:`relabel`."""
        q = x[:self.n_q]
        qd_e, _ = self.chain.impact(q, x[self.n_q:], self.contact)
        return self.relabel(jnp.concatenate([q, qd_e[:self.n_q]]))

    def impact_report(self, x: Array, incline: float = 0.0) -> ImpactReport:
        """Impulse and lift-off of heel strike at the pre-impact state x: (n,)."""
        return self.chain.impact_report(x[:self.n_q], x[self.n_q:], self.contact, incline)
