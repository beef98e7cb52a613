"""Rings: manifold controllers laid along one limit cycle (Sec. III-A and III-B.3).

A *ring* is a manifold controller (eqs. 1-3, :mod:`manifold_control.control.manifold`)
whose processing elements sit along the limit cycle of a gait. This module builds the
first ring by approximating a known stable controller, and *relocates* a ring after its
gains changed so that its PEs lie on the new limit cycle again.

The cycle of a walker is the path from one heel strike's post-impact state to the next
heel strike's pre-impact state; the impact jumps back. PEs are placed along that open
path only (none on the jump, where the walker never is). Recording from one impact to
the next covers the same states as the paper's "from the moment one PE is most active
until it is most active again".
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from manifold_control import simulate, terrain
from manifold_control.control import manifold
from manifold_control.errors import InputError
from manifold_control.walkers import base


class RingError(RuntimeError):
    """The walker did not settle on a gait (it fell, or its strides did not converge)."""


#: gain-fitting methods of :class:`RingOptions`
FITS = ("regression", "taylor")


@dataclass(frozen=True)
class RingOptions:
    """How rings are built and relocated (every number a parameter)."""

    n_pe: int = 75  #: processing elements per ring
    settle_strides: int = 30  #: at most this many strides before a cycle is recorded
    settle_tol: float = 1e-7  #: ... or fewer, once successive post-impact states agree to this
    width: float = 0.05  #: std of the sampling perturbations, in scaled units
    samples_per_pe: int = 12  #: regression samples per PE (on and around the cycle)
    max_share: float = 0.4  #: sigma rule: no PE carries more of the action (Sec. III-A)
    ridge: float = 1e-10  #: Tikhonov weight of the gain regression
    dt: float = simulate.SimOptions().dt
    #: how the gains are fitted: ``"regression"`` (least squares on the samples) or
    #: ``"taylor"`` (each PE's linear model is the target's first-order expansion at its
    #: center, by autodiff: the narrow-width limit of the regression, see :func:`taylor_gains`)
    fit: str = "regression"
    #: rescale the default M so the PEs' mean spacing is this (scaled units); ``None``
    #: keeps the default (every state dimension spans 1 on the cycle). Only the ratio of
    #: spacing to the sampling width matters: sigma follows the 40% rule either way.
    mean_spacing: float | None = None
    #: relocation refuses (:class:`RingError`) a gait whose successive post-impact states
    #: still differ by more than this (max norm) when the cycle is recorded: a
    #: period-doubled or chaotic gait, whose one recorded stride is not its cycle;
    #: ``None``: accept any gait that keeps walking
    max_convergence: float | None = None
    #: beyond the paper: relocation refuses (:class:`RingError`) a ring that does not
    #: itself walk its own incline (``settle_strides`` strides from its start state). The
    #: fitted ring only approximates the improved controller: where that gait is not
    #: period-one, its one recorded stride is not its cycle and the ring can fall
    verify: bool = False

    def __post_init__(self) -> None:
        if self.fit not in FITS:
            raise InputError(f"ring fit must be one of {FITS}, got {self.fit!r}")


@dataclass
class Cycle:
    """One recorded stride of a settled gait."""

    states: np.ndarray  #: (K, n) from the post-impact state to the pre-impact state
    start: np.ndarray  #: (n,) post-impact state (the ring's start state)
    period: float
    step_length: float
    convergence: float  #: max |x+_k - x+_{k-1}| at the stride where settling ended


@dataclass
class Ring:
    """A manifold controller on one limit cycle, with its provenance."""

    params: manifold.ManifoldParams
    incline: float
    iteration: int
    start_state: np.ndarray
    cycle: Cycle | None = None
    report: dict = field(default_factory=dict)

    def info(self) -> dict:
        """JSON-able metadata (stored in controller files)."""
        out = {"incline": self.incline, "iteration": self.iteration,
               "start_state": [float(v) for v in self.start_state], **self.report}
        if self.cycle is not None:
            out.update(period=self.cycle.period, step_length=self.cycle.step_length)
        return out


def record_cycle(walker: base.Walker, policy: simulate.Policy, params: Any, x0: Any, *,
                 incline: float, options: RingOptions = RingOptions()) -> Cycle:
    """Run the controller until transients die out on a slope, then record one stride.

    Settling ends at the first stride whose post-impact state agrees with the previous
    one to ``settle_tol`` (max norm), or after ``settle_strides`` strides.

    Raises:
        RingError: when the walker falls or stops while settling.
    """
    ground = terrain.slope(incline)
    settle = simulate.SimOptions(dt=options.dt, stop_after=options.settle_strides,
                                 max_impacts=options.settle_strides, early_exit=True,
                                 max_step_time=walker.max_stride_time)
    res = simulate.rollout(walker, policy, params, x0, ground=ground,
                           seconds=options.settle_strides * walker.max_stride_time,
                           options=settle)
    k = int(res.n_impacts)
    if k < options.settle_strides:
        raise RingError(f"the walker did not settle on incline {incline}: "
                        f"{simulate.outcome_name(res.outcome)} after {k} strides")
    posts = np.asarray(res.impacts.x_post[:k])
    change = np.max(np.abs(np.diff(posts, axis=0)), axis=1) if k >= 2 else np.array([math.inf])
    settled = np.nonzero(change < options.settle_tol)[0]
    last = int(settled[0]) + 1 if settled.size else k - 1
    convergence = float(change[last - 1]) if k >= 2 else math.inf
    start = posts[last]
    one = simulate.SimOptions(dt=options.dt, stop_after=1, max_impacts=1, record=True,
                              max_step_time=walker.max_stride_time)
    rec = simulate.rollout(walker, policy, params, start, ground=ground,
                           seconds=walker.max_stride_time, options=one)
    if int(rec.n_impacts) < 1:
        raise RingError(f"no heel strike while recording the cycle on incline {incline}")
    t_imp = float(rec.impacts.time[0])
    t = np.asarray(rec.dense.t)
    inside = t < t_imp - 1e-12
    # rows repeat while the simulator idles before resolving an impact: keep distinct times
    _, first = np.unique(t[inside], return_index=True)
    states = np.concatenate([np.asarray(rec.dense.x)[inside][first],
                             np.asarray(rec.impacts.x_pre[:1])])
    step = float(np.linalg.norm(np.asarray(rec.impacts.foot[0]) - np.asarray(rec.foot0)))
    return Cycle(states, start, t_imp, step, convergence)


def default_scale(cycle: Cycle, n_pe: int | None = None,
                  mean_spacing: float | None = None) -> np.ndarray:
    """A diagonal M that gives every state dimension the same extent (1) on the cycle.

    With ``mean_spacing`` (and ``n_pe``), M is then multiplied by one factor so that
    ``n_pe`` PEs placed evenly along the cycle are ``mean_spacing`` apart on average.
    """
    extent = np.ptp(cycle.states, axis=0)
    scale = 1.0 / np.maximum(extent, 1e-3 * max(float(extent.max()), 1e-12))
    if mean_spacing is None:
        return scale
    if n_pe is None or n_pe < 2:
        raise ValueError("mean_spacing needs the number of PEs (>= 2)")
    return scale * (mean_spacing * (n_pe - 1) / cycle_length(cycle, scale))


def cycle_length(cycle: Cycle, scale: np.ndarray) -> float:
    """Length of the recorded stride in the scaled space (M = diag(scale))."""
    return float(np.sum(np.linalg.norm(np.diff(cycle.states * np.asarray(scale), axis=0),
                                       axis=1)))


def manifold_spacing(params: manifold.ManifoldParams) -> float:
    """Mean distance between consecutive PE centers, in the scaled space (M)."""
    z = np.asarray(params.centers) * np.asarray(params.scale)
    return float(np.mean(np.linalg.norm(np.diff(z, axis=0), axis=1)))


def sample_around(states: np.ndarray, scale: np.ndarray, width: float, n_samples: int,
                  rng: np.random.Generator) -> np.ndarray:
    """States on and around a cycle: points of the cycle plus Gaussian perturbations of
    std ``width`` in the scaled space (one third of the samples exactly on the cycle)."""
    idx = rng.integers(0, states.shape[0], size=n_samples)
    noise = rng.standard_normal((n_samples, states.shape[1])) * (width / scale)
    noise[: n_samples // 3] = 0.0
    return states[idx] + noise


def taylor_gains(policy: simulate.Policy, params: Any, centers: np.ndarray,
                 scale: np.ndarray) -> np.ndarray:
    """Gains whose PE ``i`` is the first-order expansion of ``policy`` at its center.

    ``mu_i(x) = u(c_i) + du/dx(c_i) (x - c_i)`` written in the scaled offsets of eq. 2,
    ``d = M (x - c_i)``: ``G_i = [u(c_i); M^-1 du/dx(c_i)^T]``. This is what the least-
    squares fit of :func:`manifold.fit_gains` tends to as the sampling width goes to 0;
    the mixture (eq. 1) of these models matches the target to second order in the PE
    spacing. Use it for targets that are strongly nonlinear a short way off the cycle
    (RABBIT's HZD controller, whose phase clamp bends the torques near heel strike),
    where wide-sample regression gives poorly conditioned gains.

    Returns:
        (N, n+1, m) gains.
    """
    c = manifold.pad_rows(centers)
    u0, jac = _taylor_terms(policy, params, jnp.asarray(c))  # (N, m), (N, m, n)
    n = np.asarray(centers).shape[0]
    slopes = np.swapaxes(np.asarray(jac)[:n], 1, 2) / np.asarray(scale)[None, :, None]
    return np.concatenate([np.asarray(u0)[:n, None, :], slopes], axis=1)


@functools.partial(jax.jit, static_argnums=0)
def _taylor_terms(policy: simulate.Policy, params: Any, c: jax.Array):
    return (jax.vmap(lambda x: policy(params, x))(c),
            jax.vmap(jax.jacfwd(lambda x: policy(params, x)))(c))


@functools.partial(jax.jit, static_argnums=0)
def _actions_jit(policy: simulate.Policy, params: Any, xs: jax.Array) -> jax.Array:
    return jax.vmap(lambda x: policy(params, x))(xs)


def actions(policy: simulate.Policy, params: Any, xs: Any) -> np.ndarray:
    """``policy(params, x)`` at every row of ``xs`` (K, n) -> (K, m), by one compiled
    program per policy, parameter shapes and row bucket (:func:`manifold.pad_rows`)."""
    k = np.asarray(xs).shape[0]
    return np.asarray(_actions_jit(policy, params, jnp.asarray(manifold.pad_rows(xs))))[:k]


def _sample_error(policy, params, ring_params, xs) -> float:
    u_ring = actions(manifold.action, ring_params, xs)
    u_ref = actions(policy, params, xs)
    ref = float(np.sqrt(np.mean(u_ref**2)))
    err = float(np.sqrt(np.mean((u_ring - u_ref) ** 2)))
    return err / ref if ref > 0 else err


def _fit(walker, policy, params, cycle, scale, sigma, options, rng, iteration, incline, label):
    centers = manifold.place_centers(cycle.states, options.n_pe, scale, closed=False)
    if sigma is None:
        sigma, share = manifold.choose_sigma(centers, scale, cycle.states, options.max_share)
    xs = sample_around(cycle.states, scale, options.width, options.samples_per_pe * options.n_pe,
                       rng)
    if options.fit == "taylor":
        gains = taylor_gains(policy, params, centers, scale)
        ring_params = manifold.make_params(centers, gains, scale, sigma)
        fit = {"rel_rms": _sample_error(policy, params, ring_params, xs)}
    else:
        targets = actions(policy, params, xs)
        gains, fit = manifold.fit_gains(centers, scale, sigma, xs, targets, ridge=options.ridge)
        ring_params = manifold.make_params(centers, gains, scale, sigma)
    on_cycle = cycle.states
    u_ref = actions(policy, params, on_cycle)
    err = actions(manifold.action, ring_params, on_cycle) - u_ref
    ref_rms = float(np.sqrt(np.mean(u_ref**2)))
    report = {
        f"{label}_rms": float(np.sqrt(np.mean(err**2))),
        f"{label}_max_abs": float(np.max(np.abs(err))),
        f"{label}_rel_rms": (float(np.sqrt(np.mean(err**2))) / ref_rms) if ref_rms > 0 else 0.0,
        "fit_rel_rms_samples": fit["rel_rms"],
        "max_share": manifold.max_share(ring_params, on_cycle),
        "sigma": float(sigma),
        "mean_spacing": manifold_spacing(ring_params),
        "fit_method": options.fit,
        "cycle_convergence": cycle.convergence,
    }
    return Ring(ring_params, incline, iteration, cycle.start, cycle, report)


def build_ring(walker: base.Walker, policy: simulate.Policy, params: Any, x0: Any, *,
               incline: float, scale: np.ndarray | None = None, sigma: float | None = None,
               spacing: float | None = None, options: RingOptions = RingOptions(),
               seed: int = 0, iteration: int = 0) -> Ring:
    """The first ring: approximate a stable controller along its limit cycle (Sec. III-A).

    Runs the controller until transients die out, records one stride, places
    ``options.n_pe`` PEs evenly (scaled space) along it, chooses sigma by the 40% rule
    (unless given) and fits the gains by least squares on samples from the original
    controller on and around the cycle. ``report['fit_*']`` is the action error on the
    cycle (zero, to round-off, for the compass gait's zero policy).

    ``spacing`` (with a given ``scale``) replaces ``options.n_pe`` by the number of PEs
    that puts consecutive centers this far apart on average along the recorded stride:
    a ring on another incline, composable with the first (same M and sigma) and as dense.
    """
    if spacing is not None and scale is None:
        raise InputError("build_ring: spacing needs the scale M it is measured in")
    if spacing is None and options.n_pe < 3:
        raise InputError(f"a ring needs at least 3 PEs, got {options.n_pe}")
    cycle = record_cycle(walker, policy, params, x0, incline=incline, options=options)
    if spacing is not None:
        n_pe = max(3, int(round(cycle_length(cycle, scale) / spacing)) + 1)
        options = dataclasses.replace(options, n_pe=n_pe)
    if scale is None:
        scale = default_scale(cycle, options.n_pe, options.mean_spacing)
    scale = np.asarray(scale, dtype=float)
    return _fit(walker, policy, params, cycle, scale, sigma, options,
                np.random.default_rng(seed), iteration, incline, "fit")


def relocate(walker: base.Walker, ring: Ring, gains: Any, *, incline: float,
             options: RingOptions = RingOptions(), seed: int = 0,
             iteration: int | None = None) -> Ring:
    """Move the manifold onto the limit cycle of ``u(.; C, G_new)`` (Sec. III-B.3).

    The walker runs with the ring's centers and the new gains until transients die out
    on ``incline``; one stride is recorded; C_adj is placed along it with the same number
    of PEs and G_adj fitted by regression so that u(.; C_adj, G_adj) approximates
    u(.; C, G_new). M and sigma stay fixed. ``report['relocation_*']`` is the action error
    on the new cycle. With ``options.verify`` the new ring must walk the incline itself.
    """
    new_params = ring.params._replace(gains=jnp.asarray(gains, jnp.float64))
    opts = dataclasses.replace(options, n_pe=int(ring.params.centers.shape[0]))
    cycle = record_cycle(walker, manifold.action, new_params, ring.start_state,
                         incline=incline, options=opts)
    if options.max_convergence is not None and not cycle.convergence <= options.max_convergence:
        raise RingError(f"the gait on incline {incline} is not period-one: successive "
                        f"post-impact states differ by {cycle.convergence:.2g} "
                        f"> {options.max_convergence:g}")
    done = _fit(walker, manifold.action, new_params, cycle, np.asarray(ring.params.scale),
                float(ring.params.sigma), opts, np.random.default_rng(seed),
                ring.iteration + 1 if iteration is None else iteration, incline, "relocation")
    if options.verify:
        try:
            record_cycle(walker, manifold.action, done.params, done.start_state,
                         incline=incline, options=opts)
        except RingError as exc:
            raise RingError(f"the relocated ring does not walk its own incline: {exc}") from None
    return done
