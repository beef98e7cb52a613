"""The switching controller of a finished compass run's rings on its ``walk`` terrain.

One mesh for the chosen rings (``analysis.switching.grow``), the switching policy of
largest MFPT on it (``best_switching``), then the switched controller's MFPT by the
run's MFPT-phase estimator (Monte Carlo, 32 walks at a time, 2,000 strides, walks
started on their first tile's steady state), blind or sighted. Prints one JSON line for
the mesh and one per terrain seed. See ``docs/mfpt.md`` ("Switching among the rings").

    python benchmarks/switching_probe.py RUN --bins 5 --spacing 2 --max-cells 20000 \
        --rings ring_down_12,ring_down_08,ring_down_04,ring_start,ring_up_04,ring_up_07,ring_up_10
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import time

import numpy as np

from manifold_control import stochastic_terrain as st
from manifold_control.analysis import mfpt, switching
from manifold_control.experiments import walking


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--bins", type=int, default=5)
    ap.add_argument("--spacing", type=float, default=2.0)
    ap.add_argument("--max-cells", type=int, default=20_000)
    ap.add_argument("--rings", default="", help="comma-separated ring names (default: all)")
    ap.add_argument("--starts", choices=("one", "rings"), default="one",
                    help="mesh from the composite's start (one) or every ring's own")
    ap.add_argument("--sighted", action="store_true", help="look up the level too")
    ap.add_argument("--with-composite", action="store_true",
                    help="the composite is controller 0: the mesh is its own, the policy "
                         "starts from it everywhere")
    ap.add_argument("--iterations", type=int, default=100,
                    help="policy iterations (1: one improvement of the start policy)")
    ap.add_argument("--seeds", default="0", help="terrain seeds of the Monte Carlo")
    a = ap.parse_args()

    summary = json.load(open(os.path.join(a.run, "summary.json")))
    table = summary["mfpt"]["terrains"]["walk"]["terrain"]
    model = st.from_json(table)
    dt = summary["config"]["dt"]
    paths = ([os.path.join(a.run, "rings", f"{r}.npz") for r in a.rings.split(",")]
             if a.rings else sorted(glob.glob(os.path.join(a.run, "rings", "*.npz"))))
    if a.with_composite:
        paths = [os.path.join(a.run, "composite.npz")] + paths
    names = [os.path.basename(p)[:-4] for p in paths]
    mesh_s, mc_s, x0s = [], [], []
    for p in paths:
        walker, policy, params, x0 = walking.load_named_controller(p)
        mesh_s.append(mfpt.Strides(walker, policy, params, dt=dt))
        mc_s.append(mfpt.Strides(walker, policy, params, dt=dt, chunk=32, threads=1))
        x0s.append(np.asarray(x0, float))
    near, _ = walking.start_near(os.path.join(a.run, "composite.npz"),
                                 mfpt.start_incline(model))
    starts = near[None] if a.starts == "one" else np.array(x0s)
    t0 = time.perf_counter()
    msh = switching.grow([mfpt.mesh_step(s) for s in mesh_s], starts,
                         mfpt.terrain_bins(model, a.bins), spacing=a.spacing,
                         max_cells=a.max_cells, progress=True,
                         grow_with=[0] if a.with_composite else None)
    t_mesh = time.perf_counter() - t0
    initial = np.zeros(msh.states.shape[0], int) if a.with_composite else None
    best = switching.best_switching(msh.qs, initial=initial, max_iterations=a.iterations)
    n_lv = model.levels.size
    print(json.dumps({
        "rings": len(names), "cells": int(msh.states.shape[0]), "strides": msh.strides,
        "capped": msh.capped, "mesh_s": round(t_mesh, 1), "iterations": best.iterations,
        "chain_mfpt_from_starts": [None if np.isinf(v) else round(float(v), 1)
                                   for v in best.cell_mfpt[:n_lv]],
        "own_mfpt_from_starts": [None if np.isinf(v) else round(float(v), 1)
                                 for v in best.own_mfpt[:, :n_lv].max(axis=0)],
        "choice_counts": {n: int(c) for n, c in
                          zip(names, np.bincount(best.choice, minlength=len(names)),
                              strict=True) if c}}), flush=True)
    switched = switching.Switched(tuple(mc_s), msh.states, best.choice, msh.scale,
                                  model.levels if a.sighted else None,
                                  msh.level if a.sighted else None)
    for seed in (int(s) for s in a.seeds.split(",")):
        t1 = time.perf_counter()
        est = mfpt.estimate(switched, near, st.from_json({**table, "seed": seed}),
                            method="montecarlo", walks=10**9, step_cap=1000,
                            stride_budget=2000, batch=32, seed=seed)
        print(json.dumps({"seed": seed, "sighted": a.sighted, "mfpt": est["mfpt"],
                          "ci": [est["ci_low"], est["ci_high"]], "falls": est["falls"],
                          "levels_settled": est.get("levels_settled"),
                          "outcomes": est["outcomes"],
                          "s": round(time.perf_counter() - t1, 1)}), flush=True)


if __name__ == "__main__":
    main()
