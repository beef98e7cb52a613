"""Speed of the meshed-chain MFPT: strides per second of the batched mesh rounds against a
serial loop (one compiled single-trajectory rollout per stride) over the same strides.

Run from the repository root (see benchmarks/README.md)::

    PYTHONPATH=src python benchmarks/bench_mfpt.py [--controller passive|FILE]
        [--std 0.01] [--bins 20] [--spacing 1.0] [--dt 0.002] [--max-cells N]
        [--serial 300] [--json out.json]

It meshes the controller's reachable post-impact set on i.i.d. slopes around its own
incline (``--mean``, default the controller's), then replays ``--serial`` of the mesh's
strides one at a time with :func:`manifold_control.simulate.rollout` (same options, same
grounds) and reports both rates, their ratio and the mesh's size and wall time. With
``--max-cells`` the mesh stops growing there (``capped``): the rates of a controller
whose whole mesh takes too long (a composite) can still be measured, and the time of its
whole mesh extrapolated.
Compilation is excluded from both rates (each program is compiled before the clock
starts).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from manifold_control import simulate
from manifold_control import stochastic_terrain as st
from manifold_control.analysis import mfpt
from manifold_control.experiments import walking


@functools.cache
def _without_prepare(policy):
    """``policy`` evaluated as it is, every parameter term redone at every call."""
    return lambda params, x: policy(params, x)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="passive")
    ap.add_argument("--mean", type=float, default=None)
    ap.add_argument("--std", type=float, default=0.01)
    ap.add_argument("--bins", type=int, default=20)
    ap.add_argument("--spacing", type=float, default=1.0)
    ap.add_argument("--dt", type=float, default=simulate.SimOptions().dt)
    ap.add_argument("--max-cells", type=int, default=20_000)
    ap.add_argument("--serial", type=int, default=300, help="strides of the serial loop")
    ap.add_argument("--chunk", type=int, default=None,
                    help="rows per compiled stride call (default: mfpt.default_chunk)")
    ap.add_argument("--dense", action="store_true",
                    help="eq. 3 by manifold.action, its parameter terms redone at every call "
                         "(default: manifold.action_prepared)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    walker, policy, params, x0 = walking.load_named_controller(args.controller)
    mean = walking.controller_incline(args.controller) if args.mean is None else args.mean
    model = st.IidSlopes(mean, args.std)
    near = walking.start_near(args.controller, mean)  # a composite: its ring for the slope
    if near is not None:
        x0 = near[0]
    if args.dense:  # without the simulator's hook (simulate.prepared_policy)
        policy = _without_prepare(policy)
    strides = mfpt.Strides(walker, policy, params, dt=args.dt, chunk=args.chunk)
    t = time.perf_counter()
    x, settled = mfpt.settled(strides, x0, mean)  # compiles the batch of one piece
    compile_s = time.perf_counter() - t
    msh = mfpt.mesh(strides, x, model, bins=args.bins, spacing=args.spacing,
                    max_cells=args.max_cells)
    batched = msh.strides / msh.sim_s

    # the serial loop: the same (mesh point, bin) strides, one rollout each
    rng = np.random.default_rng(0)
    phi, _ = model.bins(args.bins)
    cells = rng.integers(0, msh.cells, args.serial)
    bins = rng.integers(0, phi.size, args.serial)
    grounds = st.slope_ground(phi[bins])
    opts = strides.options
    seconds = strides.seconds + 2 * strides.dt

    def one(i):
        g = simulate.terrain_mod.Terrain(jnp.asarray(grounds.xs[i]), jnp.asarray(grounds.ys[i]))
        return simulate.rollout(walker, policy, params, jnp.asarray(msh.states[cells[i]]),
                                ground=g, seconds=seconds, options=opts)

    jax.block_until_ready(one(0))  # compile
    t = time.perf_counter()
    for i in range(args.serial):
        jax.block_until_ready(one(i))
    serial = args.serial / (time.perf_counter() - t)
    out = {"controller": args.controller, "mean": mean, "std": args.std, "bins": args.bins,
           "spacing": args.spacing, "dt": args.dt, "cells": msh.cells, "capped": msh.capped,
           "rounds": msh.rounds, "threads": strides.threads,
           "mesh_strides": msh.strides, "mesh_wall_s": msh.wall_s, "mesh_sim_s": msh.sim_s,
           "batched_strides_per_s": batched, "serial_strides_per_s": serial,
           "speedup": batched / serial, "batch_chunk": strides.chunk,
           "eq3": "dense" if args.dense else "prepared",
           "compile_s": compile_s, "mfpt": msh.mfpt, "mfpt_start": msh.mfpt_start,
           "settled": settled, "started_from_ring": near[1] if near is not None else None,
           "cpus": os.cpu_count(), "machine": platform.machine(),
           "load_average": os.getloadavg()[0]}
    print(f"mesh of {args.controller} (iid slopes N({mean}, {args.std}^2), {args.bins} bins, "
          f"spacing {args.spacing}, dt {args.dt}): {msh.cells} cells"
          f"{' (capped)' if msh.capped else ''}, {msh.rounds} rounds, "
          f"{msh.strides} strides in {msh.wall_s:.1f} s")
    print(f"batched mesh rounds: {batched:9.1f} strides/s ({strides.threads} threads)")
    print(f"serial loop        : {serial:9.1f} strides/s ({args.serial} strides)")
    print(f"speed-up           : {batched / serial:9.1f}x"
          f"   (load average {out['load_average']:.1f} "
          f"on {out['cpus']} CPUs)")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=2)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
