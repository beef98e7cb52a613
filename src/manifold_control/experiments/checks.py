"""Per-walker gradient-check problems and the ``gradcheck`` command.

Each problem (:class:`~manifold_control.learning.gradcheck.Problem`) is a walker's
manifold controller on a terrain, checked by
:func:`~manifold_control.learning.gradcheck.check_problem`.
"""

from __future__ import annotations

import time
from typing import Any

import jax.numpy as jnp
import numpy as np

from manifold_control import simulate
from manifold_control import terrain as terrain_mod
from manifold_control.learning.gradcheck import Problem, check_problem, format_report
from manifold_control.learning.pathwise import DEFAULT_DT


def compass_problem(*, n_pe: int = 30, gain_std: float = 0.05, seed: int = 0,
                    incline: float = -0.05, seconds: float = 3.0,
                    dt: float = DEFAULT_DT) -> Problem:
    """A compass-gait ring fitted to the passive gait on ``incline``, plus random gains.

    The zero policy's ring has zero gains (its gradient is still non-trivial, but the
    update of :func:`~manifold_control.learning.pathwise.gradient_step` would be zero),
    so N(0, gain_std^2) gains are added.
    Over the default 3 s the walker takes 4 steps.
    """
    from manifold_control.control import ring as ring_mod
    from manifold_control.learning.rewards import ProgressReward
    from manifold_control.walkers.compass_gait import CompassGait

    walker = CompassGait()
    ring = ring_mod.build_ring(walker, simulate.ZeroPolicy(1), None, walker.default_state(),
                               incline=incline, options=ring_mod.RingOptions(n_pe=n_pe, dt=dt))
    rng = np.random.default_rng(seed)
    gains = np.asarray(ring.params.gains) + gain_std * rng.standard_normal(ring.params.gains.shape)
    params = ring.params._replace(gains=jnp.asarray(gains))
    return Problem(walker, ProgressReward(), params, np.asarray(ring.start_state),
                   terrain_mod.slope(incline), seconds, dt,
                   f"compass ring of {n_pe} PEs on incline {incline}, gains + N(0, {gain_std}^2)")


def rabbit_gait() -> tuple[Any, Any, Any, np.ndarray, str]:
    """(walker, policy, params, x0, name) of RABBIT's shipped HZD gait on flat ground
    (:func:`manifold_control.control.hzd.default_controller`)."""
    from manifold_control.control import hzd
    from manifold_control.walkers.rabbit import Rabbit

    walker, policy, params, x0 = hzd.default_controller(Rabbit())
    return walker, policy, params, np.asarray(x0), "the shipped HZD gait"


#: ring options for RABBIT (beyond n_pe and dt): twice the default regression samples,
#: narrower sampling and a stronger ridge than the defaults, whose 400-PE ring of the
#: hand-made HZD gait falls after two steps; this one walks


RABBIT_RING = {"settle_strides": 5, "samples_per_pe": 24, "width": 0.02, "ridge": 1e-4}


def rabbit_problem(*, n_pe: int = 400, gain_std: float = 0.0, seed: int = 0,
                   seconds: float = 2.0, dt: float = DEFAULT_DT,
                   ring_options: dict | None = None) -> Problem:
    """A RABBIT manifold controller: a ring fitted to an HZD gait (:func:`rabbit_gait`) on
    flat ground, with eq. 8's reward as printed (``RabbitReward(form="printed")``).

    ``ring_options`` overrides :data:`RABBIT_RING` (fields of
    :class:`~manifold_control.control.ring.RingOptions`); ``gain_std`` > 0 adds
    N(0, gain_std^2) to the fitted gains.
    """
    from manifold_control.control import ring as ring_mod
    from manifold_control.learning.rewards import RabbitReward

    walker, policy, hzd_params, x0, gait = rabbit_gait()
    options = ring_mod.RingOptions(n_pe=n_pe, dt=dt, **{**RABBIT_RING, **(ring_options or {})})
    ring = ring_mod.build_ring(walker, policy, hzd_params, x0, incline=0.0, options=options,
                               seed=seed)
    gains = np.asarray(ring.params.gains)
    if gain_std > 0.0:
        rng = np.random.default_rng(seed)
        gains = gains + gain_std * rng.standard_normal(gains.shape)
    params = ring.params._replace(gains=jnp.asarray(gains))
    # eq. 8 as printed: its effort term is ~20x the velocity term, so the check exercises
    # the torque part of the gradient as much as the motion part (the README's numbers)
    return Problem(walker, RabbitReward(form="printed"), params, np.asarray(ring.start_state),
                   terrain_mod.slope(0.0), seconds, dt,
                   f"RABBIT ring of {n_pe} PEs fitted to {gait}, flat ground "
                   f"(fit rel. rms {ring.report['fit_rel_rms']:.2g})",
                   # V is sharply nonlinear in G (narrow PEs, sigma ~ 1e3): plain central
                   # differences leave 3e-2 truncation at 3e-7 |G| and 2e-5 round-off noise
                   # at 1e-8 |G|; Richardson's extrapolation at 3e-7 |G| resolves 2e-6
                   # (measured over 20 directions: 1e-7 -> 3.5e-6, 1e-6 -> 3e-4)
                   fd_step=3e-7, fd_tolerance=1e-5)


PROBLEMS = {"compass": compass_problem, "rabbit": rabbit_problem}


def gradcheck(walker_name: str, *, directions: int = 20, seed: int = 0,
              fd_step: float | None = None, fd_scheme: str = "richardson",
              forward: bool = True, n_pe: int | None = None,
              seconds: float | None = None, dt: float = DEFAULT_DT,
              verbose: bool = True) -> dict:
    """Check the pathwise gradients of a registered walker's manifold controller.

    ``"compass"``: :func:`compass_problem` (30 PEs, random gains, 3 s, 4 impacts);
    ``"rabbit"``: :func:`rabbit_problem` (400 PEs on the HZD gait, 2 s). See
    :func:`check_problem` for what is compared and returned. The gradients pass when
    the rollout crosses at least 3 impacts, the reverse gradient is within the problem's
    ``fd_tolerance`` (1e-5) of the finite differences in every
    direction, and forward and reverse agree to 1e-8 (``result["passed"]``).

    Args:
        walker_name: ``"compass"`` or ``"rabbit"``.
        directions: random gain directions for the finite differences.
        seed: seeds the directions (and the compass ring's random gains).
        fd_step: finite-difference step relative to ``max(|G|, 1)`` (default: the
            problem's, 1e-5 for the compass gait, 3e-7 for RABBIT).
        fd_scheme: ``"richardson"`` (default) or ``"central"`` (:func:`finite_differences`).
        forward: also run the forward-sensitivity integrator.
        n_pe, seconds, dt: override the problem's defaults.
        verbose: print a summary.

    Returns:
        The dict of :func:`check_problem`, plus ``model``, ``passed`` and ``setup_s``.
    """
    if walker_name not in PROBLEMS:
        raise KeyError(f"unknown model {walker_name!r} (choose from {', '.join(PROBLEMS)})")
    kw: dict[str, Any] = {"seed": seed, "dt": dt}
    if n_pe is not None:
        kw["n_pe"] = n_pe
    if seconds is not None:
        kw["seconds"] = seconds
    t0 = time.perf_counter()
    problem = PROBLEMS[walker_name](**kw)
    setup_s = time.perf_counter() - t0
    out = {"model": walker_name, **check_problem(problem, directions=directions, seed=seed,
                                                 fd_step=fd_step, fd_scheme=fd_scheme,
                                                 forward=forward)}
    out["setup_s"] = setup_s
    out["fd_tolerance"] = problem.fd_tolerance
    out["passed"] = bool(out["n_impacts"] >= 3 and out["fd_impacts_consistent"]
                         and out["rev_vs_fd_max"] < problem.fd_tolerance
                         and (not forward or out["fwd_vs_rev"] < 1e-8))
    if verbose:
        print(format_report(out))
    return out
