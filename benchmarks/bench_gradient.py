"""Cost of the pathwise policy gradient (learning/pathwise.py) against one rollout.

For a RABBIT manifold controller of 400 PEs (10-D state, 4 controls: 400 x 11 x 4 =
17,600 gains) over a 2 s rollout, and for a compass-gait ring of 75 PEs (75 x 5 x 1 =
375 gains), it times

* ``rollout``: one :func:`manifold_control.simulate.rollout` with the reward (eq. 4);
* ``reverse``: one :func:`pathwise.value_and_grad_reverse` (reverse mode through the
  simulator; the default method);
* ``forward``: one :func:`pathwise.forward_sensitivities` (the paper's forward
  sensitivities, eqs. 6-7, integrated with the rollout);
* ``fd``: a central finite-difference gradient, extrapolated: ``--fd-directions``
  directions are timed (2 rollouts each) and the cost scaled to all the gains.

and prints each against one rollout (the target for the default method: <= 10x).
Every timing is the best of ``--repeats`` runs after a first (compiling) call; the
compile times are reported too. The repeats are interleaved (rollout, reverse, forward,
rollout, ...), so a change of load on a shared machine affects every method alike and the
ratios stay meaningful; the best run is the least disturbed one.

Controllers. RABBIT: a ring of 400 PEs fitted (:func:`manifold_control.control.ring.
build_ring`) to an HZD gait on flat ground, the shipped gait
(:func:`manifold_control.control.hzd.default_controller`, :func:`checks.rabbit_gait`).
The PEs lie on that gait's recorded stride; whether the fitted ring keeps walking for the
whole 2 s does not change the cost (the simulator runs its fixed number of steps either
way), and the outcome is printed. Compass gait: the 75-PE ring of the passive gait on a -0.05 slope
with N(0, 0.05^2) added to the gains (:func:`checks.compass_problem`).

Run ``python benchmarks/bench_gradient.py [--models rabbit,compass] [--json PATH]``.
Building the RABBIT ring and compiling its reverse pass take minutes on a laptop CPU.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from manifold_control import simulate  # noqa: E402
from manifold_control.experiments import checks  # noqa: E402
from manifold_control.learning import gradcheck, pathwise  # noqa: E402


def bench(problem: gradcheck.Problem, *, repeats: int, fd_directions: int,
          forward: bool) -> dict:
    p = problem
    x0 = jnp.asarray(p.x0)
    kw = dict(ground=p.ground, seconds=p.seconds, dt=p.dt)
    gains = np.asarray(p.params.gains)

    methods = {
        "rollout": lambda: gradcheck.problem_rollout(p, gains),
        "reverse": lambda: pathwise.value_and_grad_reverse(p.walker, p.reward, p.params, x0,
                                                           **kw),
    }
    if forward:
        methods["forward"] = lambda: pathwise.forward_sensitivities(
            p.walker, p.reward, p.params, x0, **kw)
    results, first, best = gradcheck.timed(methods, repeats)
    res, (_, g_rev) = results["rollout"], results["reverse"]
    roll_s, rev_s = best["rollout"], best["reverse"]
    out = {
        "description": p.description, "n_gains": int(gains.size), "seconds": p.seconds,
        "dt": p.dt, "n_impacts": int(res.n_impacts),
        "outcome": simulate.outcome_name(res.outcome), "value": float(res.value),
        "rollout_s": roll_s, "rollout_compile_s": first["rollout"] - roll_s,
        "reverse_s": rev_s, "reverse_compile_s": first["reverse"] - rev_s,
    }
    if forward:
        fwd_s = best["forward"]
        g_fwd = np.asarray(results["forward"].grad)
        out.update(forward_s=fwd_s, forward_compile_s=first["forward"] - fwd_s,
                   fwd_vs_rev=gradcheck.relative_difference(g_fwd, np.asarray(g_rev)))
    dirs = gradcheck.random_directions(gains.shape, fd_directions)
    h = 1e-5 * max(float(np.linalg.norm(gains)), 1.0)
    t0 = time.perf_counter()
    gradcheck.finite_differences(p, dirs, h, "central")
    per_direction = (time.perf_counter() - t0) / max(fd_directions, 1)
    out.update(fd_per_direction_s=per_direction, fd_estimate_s=per_direction * gains.size,
               fd_model_s=2.0 * gains.size * roll_s)
    out["ratios"] = {
        "reverse/rollout": rev_s / roll_s,
        **({"forward/rollout": out["forward_s"] / roll_s} if forward else {}),
        "fd/rollout": out["fd_estimate_s"] / roll_s,
    }
    return out


def print_result(name: str, r: dict) -> None:
    print(f"\n{name}: {r['description']}")
    print(f"  {r['n_gains']} gains, {r['seconds']} s at dt {r['dt']}: {r['n_impacts']} impacts, "
          f"outcome {r['outcome']}")
    print(f"  {'':24s}{'seconds':>12s}{'x rollout':>12s}{'compile s':>12s}")
    rows = [("rollout", r["rollout_s"], r["rollout_compile_s"]),
            ("reverse gradient", r["reverse_s"], r["reverse_compile_s"])]
    if "forward_s" in r:
        rows.append(("forward sensitivities", r["forward_s"], r["forward_compile_s"]))
    for label, s, c in rows:
        print(f"  {label:24s}{s:12.4g}{s / r['rollout_s']:12.3g}{c:12.3g}")
    print(f"  {'finite differences':24s}{r['fd_estimate_s']:12.4g}"
          f"{r['fd_estimate_s'] / r['rollout_s']:12.4g}{'':>12s}  (extrapolated from "
          f"{r['fd_per_direction_s']:.3g} s per direction)")
    if "fwd_vs_rev" in r:
        print(f"  forward vs reverse gradient: {r['fwd_vs_rev']:.3g} relative")
    best = min(r["reverse_s"], r.get("forward_s", math.inf))
    print(f"  default (faster) method: {best / r['rollout_s']:.3g}x rollout (target <= 10x)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", default="rabbit,compass", help="comma list: rabbit, compass")
    ap.add_argument("--seconds", type=float, default=2.0, help="rollout length (s)")
    ap.add_argument("--rabbit-pe", type=int, default=400)
    ap.add_argument("--compass-pe", type=int, default=75)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fd-directions", type=int, default=3)
    ap.add_argument("--no-forward", action="store_true", help="skip the forward sensitivities")
    ap.add_argument("--json", default=None, help="write every number here ('-' for stdout)")
    args = ap.parse_args(argv)
    results = {}
    for name in [m.strip() for m in args.models.split(",") if m.strip()]:
        t0 = time.perf_counter()
        if name == "rabbit":
            problem = checks.rabbit_problem(n_pe=args.rabbit_pe, seconds=args.seconds)
        elif name == "compass":
            problem = checks.compass_problem(n_pe=args.compass_pe, seconds=args.seconds)
        else:
            ap.error(f"unknown model {name!r}")
        setup = time.perf_counter() - t0
        r = bench(problem, repeats=args.repeats, fd_directions=args.fd_directions,
                  forward=not args.no_forward)
        r["setup_s"] = setup
        results[name] = r
        print_result(name, r)
    results["max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    results["jax"] = {"version": jax.__version__, "backend": jax.default_backend(),
                      "devices": [str(d) for d in jax.devices()]}
    print(f"\npeak RSS {results['max_rss_mb']:.0f} MB; JAX {jax.__version__} on "
          f"{jax.default_backend()}")
    if args.json == "-":
        json.dump(results, sys.stdout, indent=1)
    elif args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
