"""Limit-cycle analysis for any walker and controller: stride map, fixed points, Floquet.

The Poincaré section is the post-impact surface: the stride map ``P`` takes a state just
after a heel strike to the state just after the next one (:func:`stride_map`). A
period-one gait is a fixed point ``x* = P(x*)``, found by Newton's method with the
Jacobian of ``P`` from forward-mode automatic differentiation through the simulator
(which includes the event-time sensitivity, so it is the exact derivative of the
discretized map). The eigenvalues of ``DP(x*)`` are the Floquet multipliers; the
section's own direction (the flow) gives one trivial zero multiplier. The gait is
orbitally stable when every multiplier has modulus < 1.

:func:`sweep` continues the fixed point over inclines and names how stability ends:
``period_doubling`` (a real multiplier through -1), ``fold`` (through +1),
``neimark_sacker`` (a complex pair through the unit circle) or ``fall`` (no period-one
gait found any more: Newton fails or the walker falls).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from manifold_control import profiling, simulate, terrain
from manifold_control.walkers import base


@dataclass(frozen=True)
class LimitCycle:
    """A period-one gait: post-impact fixed point and its properties."""

    fixed_point: np.ndarray  #: (n,) post-impact state
    period: float  #: stride time (s)
    step_length: float  #: distance between successive stance feet (m)
    speed: float  #: step_length / period (m/s), along the ground
    multipliers: np.ndarray  #: complex Floquet multipliers, largest modulus first
    jacobian: np.ndarray  #: (n, n) DP at the fixed point
    residual: float  #: max |P(x*) - x*|
    iterations: int
    effort: float = math.nan  #: int u.u dt over the stride from the fixed point

    @property
    def max_multiplier(self) -> float:
        return float(np.abs(self.multipliers[0]))

    @property
    def stable(self) -> bool:
        return self.max_multiplier < 1.0

    def to_json(self) -> dict:
        return {
            "fixed_point": [float(v) for v in self.fixed_point],
            "period": self.period,
            "step_length": self.step_length,
            "speed": self.speed,
            "multipliers": [float(abs(m)) for m in self.multipliers],
            "multipliers_complex": [[float(m.real), float(m.imag)] for m in self.multipliers],
            "stable": self.stable,
            "residual": self.residual,
        }


class NoLimitCycle(RuntimeError):
    """Newton's method did not find a period-one gait (or the walker fell on the way)."""


def _stride(walker, policy, params, x, ground, options):
    opts = dataclasses.replace(options, stop_after=1, record=False, max_impacts=1,
                               early_exit=True)
    n_steps = int(math.ceil(options.max_step_time / options.dt)) + 1
    res = simulate._rollout(params, x, ground, jnp.zeros(2), jnp.inf, walker=walker,
                            policy=policy, n_steps=n_steps, options=opts, reward=None)
    ok = (res.n_impacts >= 1) & (res.outcome == base.RUNNING)
    return (jnp.where(ok, res.impacts.x_post[0], jnp.nan),
            jnp.where(ok, res.impacts.time[0], jnp.nan),
            jnp.where(ok, res.impacts.foot[0] - res.foot0, jnp.nan),
            jnp.where(ok, res.impacts.effort[0], jnp.nan))


_STATIC = ("walker", "policy", "options")
_stride_jit = jax.jit(_stride, static_argnames=_STATIC)


def _stride_and_jacobian(walker, policy, params, x, ground, options):
    """The stride (:func:`_stride`) and the forward-mode Jacobian of its post-impact state,
    from one program: Newton's method needs both at every iterate."""
    def post(y):
        out = _stride(walker, policy, params, y, ground, options)
        return out[0], out
    jac, stride = jax.jacfwd(post, has_aux=True)(x)
    return stride, jac


_stride_and_jacobian_jit = jax.jit(_stride_and_jacobian, static_argnames=_STATIC)


def stride_map(walker: base.Walker, policy: simulate.Policy, params: Any, x: jax.Array, *,
               ground: terrain.Terrain, options: simulate.SimOptions = simulate.SimOptions(),
               ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One stride from post-impact state x (within ``options.max_step_time``).

    Returns:
        (x_post (n,) after the next impact, its time, the stance foot's displacement (2,));
        NaN when no heel strike happened or the walker fell.
    """
    stride = _stride_jit(walker, policy, params, jnp.asarray(x, jnp.float64), ground, options)
    profiling.record_simulated(jnp.nan_to_num(stride[1]))
    return stride[:3]


def stride_and_jacobian(walker: base.Walker, policy: simulate.Policy, params: Any,
                        x: jax.Array, *, ground: terrain.Terrain,
                        options: simulate.SimOptions = simulate.SimOptions(),
                        ) -> tuple[tuple[jax.Array, ...], jax.Array]:
    """:func:`stride_map`'s three arrays and the stride's effort ``int u.u dt``, and DP
    (n, n), the forward-mode derivative of its post-impact state, from one compiled
    program."""
    stride, jac = _stride_and_jacobian_jit(walker, policy, params,
                                           jnp.asarray(x, jnp.float64), ground, options)
    profiling.record_simulated(jnp.nan_to_num(stride[1]))
    return stride, jac


def stride_jacobian(walker: base.Walker, policy: simulate.Policy, params: Any, x: jax.Array, *,
                    ground: terrain.Terrain,
                    options: simulate.SimOptions = simulate.SimOptions()) -> jax.Array:
    """DP (n, n): forward-mode derivative of the stride map's post-impact state."""
    return stride_and_jacobian(walker, policy, params, x, ground=ground, options=options)[1]


def fixed_point(walker: base.Walker, policy: simulate.Policy, params: Any, guess: Any, *,
                ground: terrain.Terrain, options: simulate.SimOptions = simulate.SimOptions(),
                tol: float = 1e-11, max_iter: int = 30) -> LimitCycle:
    """Newton's method on ``P(x) - x = 0`` with the autodiff Jacobian of the stride map.

    Each iterate's stride and Jacobian come from one program
    (:func:`stride_and_jacobian`); the converged iterate's are the cycle's.

    Raises:
        NoLimitCycle: when an iterate falls or Newton does not converge.
    """
    x = jnp.asarray(guess, dtype=jnp.float64)
    residual = math.inf
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 (reported)
        (x_next, period, disp, effort), jac = stride_and_jacobian(
            walker, policy, params, x, ground=ground, options=options)
        r = x_next - x
        if not bool(jnp.all(jnp.isfinite(r))):
            raise NoLimitCycle("the walker fell or took no step during Newton's method")
        residual = float(jnp.max(jnp.abs(r)))
        if residual < tol:
            break
        dx = jnp.linalg.solve(jac - jnp.eye(x.shape[0]), -r)
        # damped step: a full Newton step can jump off the basin of the stride map
        scale = min(1.0, 0.2 / float(jnp.max(jnp.abs(dx))))
        x = x + scale * dx
    else:
        raise NoLimitCycle(f"Newton's method did not converge (residual {residual:.2e})")
    jac = np.asarray(jac)
    mult = np.linalg.eigvals(jac)
    mult = mult[np.argsort(-np.abs(mult), kind="stable")]
    step = float(jnp.linalg.norm(disp))
    return LimitCycle(np.asarray(x), float(period), step, step / float(period), mult, jac,
                      residual, it, float(effort))


def classify_loss(before: LimitCycle, after: LimitCycle | None) -> str:
    """Name how stability is lost between two continuation points."""
    if after is None:
        return "fall"
    lam = after.multipliers[0]
    if abs(lam.imag) > 1e-8 * max(1.0, abs(lam)):
        return "neimark_sacker"
    return "period_doubling" if lam.real < 0 else "fold"


@dataclass
class SweepPoint:
    incline: float
    cycle: LimitCycle | None
    note: str = ""

    def to_json(self) -> dict:
        out = {"incline": self.incline, "found": self.cycle is not None, "note": self.note}
        if self.cycle is not None:
            out.update({"stable": self.cycle.stable, "max_multiplier": self.cycle.max_multiplier,
                        "period": self.cycle.period, "step_length": self.cycle.step_length,
                        "speed": self.cycle.speed,
                        "multipliers": [float(abs(m)) for m in self.cycle.multipliers]})
        return out


@dataclass
class Sweep:
    """Result of a continuation over inclines."""

    points: list[SweepPoint]
    stable_range: tuple[float, float] | None
    ends: dict = field(default_factory=dict)  #: {"lower": {...}, "upper": {...}}

    def to_json(self) -> dict:
        return {"stable_range": list(self.stable_range) if self.stable_range else None,
                "ends": self.ends, "sweep": [p.to_json() for p in self.points]}


def _continue(walker, policy, params, start_phi, start_x, phis, options, progress):
    points, last = [], None
    guess = start_x
    for phi in phis:
        try:
            cyc = fixed_point(walker, policy, params, guess, ground=terrain.slope(phi),
                              options=options)
            points.append(SweepPoint(phi, cyc))
            guess = cyc.fixed_point
        except NoLimitCycle as exc:
            points.append(SweepPoint(phi, None, str(exc)))
            last = phi
        if progress is not None:
            progress.update(1)
        if last is not None:
            break
    return points


def _boundary(walker, policy, params, lo_pt, hi_pt, options, iters=12):
    """Bisect between a stable and an unstable/failed continuation point."""
    a, b = lo_pt, hi_pt
    for _ in range(iters):
        mid = 0.5 * (a.incline + b.incline)
        try:
            cyc = fixed_point(walker, policy, params, a.cycle.fixed_point,
                              ground=terrain.slope(mid), options=options)
        except NoLimitCycle:
            cyc = None
        pt = SweepPoint(mid, cyc)
        if cyc is not None and cyc.stable:
            a = pt
        else:
            b = pt
    return a, b


def sweep(walker: base.Walker, policy: simulate.Policy, params: Any, *, start_incline: float,
          start_guess: Any, step: float = 0.0025, lower: float = -0.25, upper: float = -0.0025,
          options: simulate.SimOptions = simulate.SimOptions(), progress=None) -> Sweep:
    """Continue the period-one gait from ``start_incline`` down to ``lower`` and up to
    ``upper`` in steps of ``step``, then bisect each end of the stable range.

    Returns a :class:`Sweep` whose ``stable_range`` holds the inclines where the
    period-one gait exists and is stable (``None`` if it is not stable at the start).
    """
    start = fixed_point(walker, policy, params, start_guess, ground=terrain.slope(start_incline),
                        options=options)
    down = np.arange(start_incline - step, lower - 1e-12, -step)
    up = np.arange(start_incline + step, upper + 1e-12, step)
    pts_down = _continue(walker, policy, params, start_incline, start.fixed_point, down, options,
                         progress)
    pts_up = _continue(walker, policy, params, start_incline, start.fixed_point, up, options,
                       progress)
    points = sorted([SweepPoint(start_incline, start)] + pts_down + pts_up,
                    key=lambda p: p.incline)
    if not start.stable:
        return Sweep(points, None)
    ends = {}
    bounds = []
    for side, seq in (("lower", [SweepPoint(start_incline, start)] + pts_down),
                      ("upper", [SweepPoint(start_incline, start)] + pts_up)):
        k = next((i for i, p in enumerate(seq) if p.cycle is None or not p.cycle.stable), None)
        if k is None:
            bounds.append(seq[-1].incline)
            ends[side] = {"incline": seq[-1].incline, "how": "end_of_sweep"}
            continue
        a, b = _boundary(walker, policy, params, seq[k - 1], seq[k], options)
        how = classify_loss(a.cycle, b.cycle) if b.cycle is not None else classify_loss(
            a.cycle, seq[k].cycle)
        bounds.append(a.incline)
        ends[side] = {"incline": a.incline, "how": how,
                      "max_multiplier_inside": a.cycle.max_multiplier,
                      "max_multiplier_outside": (b.cycle.max_multiplier if b.cycle else None)}
    lo, hi = min(bounds), max(bounds)
    return Sweep(points, (lo, hi), ends)


def continue_to(walker: base.Walker, policy: simulate.Policy, params: Any, *, start_incline: float,
                start_guess: Any, incline: float, max_step: float = 0.005,
                options: simulate.SimOptions = simulate.SimOptions()) -> LimitCycle:
    """Fixed point at ``incline`` by continuation from a guess valid at ``start_incline``."""
    n = max(1, int(math.ceil(abs(incline - start_incline) / max_step - 1e-9)))
    guess = start_guess
    cyc = None
    for phi in np.linspace(start_incline, incline, n + 1)[1:]:
        cyc = fixed_point(walker, policy, params, guess, ground=terrain.slope(float(phi)),
                          options=options)
        guess = cyc.fixed_point
    return cyc
