"""Compile time against run time of the simulator's programs (docs/speed.md).

For the passive compass gait and RABBIT under its HZD controller, a 5 s early-exit
rollout is compiled ahead of time (single, and a batch of 64), then run: the seconds XLA
needs to compile each program against the milliseconds it needs to run.

    python benchmarks/bench_compile.py [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp

import manifold_control  # noqa: F401  (float64)
from manifold_control import simulate, terrain
from manifold_control.control import hzd
from manifold_control.walkers.compass_gait import CompassGait
from manifold_control.walkers.rabbit import Rabbit

BATCH = 64
SECONDS = 5.0


def _case(name: str):
    if name == "rabbit_hzd":
        walker, policy, params, x0 = hzd.default_controller(Rabbit())
        return walker, policy, params, jnp.asarray(x0), terrain.slope(0.0), 2e-3
    walker = CompassGait()
    return (walker, simulate.ZeroPolicy(1), None, walker.default_state(),
            terrain.slope(-0.05), 5e-3)


def _timed_runs(run, repeats: int) -> float:
    jax.block_until_ready(run())
    t = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(run())
    return (time.perf_counter() - t) / repeats


def measure(name: str) -> dict:
    walker, policy, params, x0, ground, dt = _case(name)
    opts = simulate.SimOptions(dt=dt, early_exit=True)
    t = time.perf_counter()
    single = simulate.compiled_rollout(walker, policy, params, x0, ground=ground,
                                       seconds=SECONDS, options=opts)
    compile_single = time.perf_counter() - t
    t = time.perf_counter()
    batch = simulate.rollout_batch(walker, policy, params,
                                   jnp.broadcast_to(x0, (BATCH, x0.shape[0])), ground=ground,
                                   seconds=SECONDS, options=opts, compile_only=True)
    compile_batch = time.perf_counter() - t
    return {"compile_single_s": compile_single, "compile_batch_s": compile_batch,
            "run_single_ms": 1e3 * _timed_runs(single, 5),
            "run_batch_ms": 1e3 * _timed_runs(batch, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    results = {name: measure(name) for name in ("compass_passive", "rabbit_hzd")}
    if args.json:
        print(json.dumps(results))
        return
    for name, r in results.items():
        print(f"{name}: compile {r['compile_single_s']:.1f} s single, "
              f"{r['compile_batch_s']:.1f} s batch {BATCH}; run {r['run_single_ms']:.1f} ms "
              f"single, {r['run_batch_ms']:.0f} ms batch {BATCH} ({SECONDS:g} s simulated)")


if __name__ == "__main__":
    main()
