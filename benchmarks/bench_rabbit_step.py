"""Cost of one closed-loop RABBIT step (heel strike to heel strike), single and batched.

Run: ``PYTHONPATH=src python benchmarks/bench_rabbit_step.py [--seconds 10] [--batch 64]
[--ring-pe 400] [--ring-seconds 2]``.

Controllers:

* **HZD**: the shipped gait (:func:`manifold_control.control.hzd.default_controller`),
  ``--seconds`` on flat ground from its fixed point;
* **manifold ring**: ``--ring-pe`` PEs fitted to that gait
  (:func:`manifold_control.learning.checks.rabbit_problem`, the controller whose
  gradients the RABBIT experiment takes), ``--ring-seconds`` from its start state, with
  the dense eq. 3 (:func:`manifold.action`, what the gradients differentiate) and the
  pruned one (:func:`manifold.action_fast`). Building the ring takes minutes
  (``--ring-pe 0`` skips it).

For each it prints milliseconds per simulated step (wall time over heel strikes taken)
for one trajectory and per trajectory in a vmapped batch (start states perturbed by
1e-4), after compilation, best of ``--repeats``; and the microseconds per RK4 step
(dt = 2 ms; a step of the shipped gait is ~295 RK4 steps). Early-exit rollouts
(``SimOptions(early_exit=True)``), as the margins and search use. The CPU time of the
single runs is printed too: on a shared machine it is the steadier number.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from manifold_control import simulate, terrain  # noqa: E402
from manifold_control.control import hzd, manifold  # noqa: E402
from manifold_control.walkers.rabbit import Rabbit  # noqa: E402


def best_of(fn, repeats: int) -> tuple[object, float, float]:
    """(result, best wall time, best CPU time) of ``repeats`` runs after a first one."""
    jax.block_until_ready(fn())
    wall = cpu = float("inf")
    out = None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn())
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return out, wall, cpu


def measure(walker, policy, params, x0, *, seconds: float, batch: int, repeats: int,
            opts: simulate.SimOptions) -> dict:
    ground = terrain.slope(0.0)
    one, t_one, c_one = best_of(
        simulate.compiled_rollout(walker, policy, params, x0, ground=ground, seconds=seconds,
                                  options=opts), repeats)
    rng = np.random.default_rng(0)
    xs = jnp.asarray(np.asarray(x0) + 1e-4 * rng.standard_normal((batch, len(x0))))
    many, t_many, _ = best_of(
        simulate.rollout_batch(walker, policy, params, xs, ground=ground, seconds=seconds,
                               options=opts, compile_only=True), repeats)
    steps_one = max(int(one.n_impacts), 1)
    steps_many = max(int(np.sum(np.asarray(many.n_impacts))), 1)
    rk4_one = float(one.time) / opts.dt
    rk4_many = float(np.sum(np.asarray(many.time))) / opts.dt
    return {
        "outcome": simulate.outcome_name(one.outcome),
        "single_steps": steps_one, "single_ms": 1e3 * t_one / steps_one,
        "single_cpu_ms": 1e3 * c_one / steps_one, "single_rk4_us": 1e6 * t_one / rk4_one,
        "batch_steps": steps_many, "batch_ms": 1e3 * t_many / steps_many,
        "batch_rk4_us": 1e6 * t_many / rk4_many,
    }


def report(label: str, r: dict, batch: int) -> None:
    print(f"{label}  (single run: {r['outcome']})")
    print(f"  single:   {r['single_steps']} steps, {r['single_ms']:.2f} ms per step "
          f"(CPU {r['single_cpu_ms']:.2f} ms; {r['single_rk4_us']:.1f} us per RK4 step)")
    print(f"  batch {batch}: {r['batch_steps']} steps, {r['batch_ms']:.2f} ms per step per "
          f"trajectory ({r['batch_rk4_us']:.1f} us per RK4 step)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="HZD rollout length (s)")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--ring-pe", type=int, default=400, help="PEs of the ring (0: skip)")
    ap.add_argument("--ring-seconds", type=float, default=2.0, help="ring rollout length (s)")
    args = ap.parse_args()
    opts = simulate.SimOptions(early_exit=True, max_impacts=4)
    walker, policy, params, x0 = hzd.default_controller(Rabbit())
    r = measure(walker, policy, params, x0, seconds=args.seconds, batch=args.batch,
                repeats=args.repeats, opts=opts)
    report(f"RABBIT + HZD, {args.seconds:g} s on flat ground, dt {opts.dt:g} s", r, args.batch)
    if args.ring_pe <= 0:
        return
    from manifold_control.experiments import checks

    t0 = time.perf_counter()
    problem = checks.rabbit_problem(n_pe=args.ring_pe, seconds=args.ring_seconds)
    print(f"\n{problem.description} (built in {time.perf_counter() - t0:.0f} s)")
    ring, x_ring = problem.params, problem.x0
    r = measure(walker, manifold.action, ring, x_ring, seconds=args.ring_seconds,
                batch=args.batch, repeats=args.repeats, opts=opts)
    report(f"RABBIT + {args.ring_pe}-PE ring, dense eq. 3, {args.ring_seconds:g} s", r, args.batch)
    index = manifold.build_fast_index(ring)
    r = measure(walker, manifold.action_fast, index, x_ring, seconds=args.ring_seconds,
                batch=args.batch, repeats=args.repeats, opts=opts)
    report(f"RABBIT + {args.ring_pe}-PE ring, action_fast, {args.ring_seconds:g} s", r,
           args.batch)


if __name__ == "__main__":
    main()
