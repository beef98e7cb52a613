"""Cost of a composite controller's stride against one ring's, and the accuracy of eq. 3.

Erez & Smart (2007), Sec. III-C.2: the composite is every ring's PEs in one normalized
sum (eq. 3), so each evaluation costs in proportion to its PE count. This benchmark times
batched strides (``mfpt.Strides``: one stride from each of ``--batch`` states, on slopes
drawn from N(incline, ``--std``²), one thread) and single strides (one compiled
``simulate.rollout`` each) under one ring and under the composite, and checks the
evaluation the walks use (:func:`manifold_control.control.manifold.action_prepared`,
which every rollout of ``action`` evaluates, batched and compiled as in a walk; and
``action`` itself) against eq. 3 written out in NumPy extended precision, with the
log-weights taken relative to the largest from center differences. The states checked are
those of a recorded composite walk and random states far from every PE.

Run from the repository root, after ``manifold-control reproduce compass`` (its default
output is ``runs/compass``)::

    PYTHONPATH=src python benchmarks/bench_composite.py [--run runs/compass]
        [--ring FILE] [--composite FILE] [--batch 256] [--repeats 3] [--json]

``--json`` prints one JSON object with ``ring_us_per_stride``, ``composite_us_per_stride``
and ``ratio`` (batched, per stride), the single-stride figures, and ``max_rel_error``
(the largest of ``max_rel_error_walk`` and ``max_rel_error_far``; ``..._dense``: the
same of ``action``). Compilation is
excluded (each program runs once before the clock starts).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from manifold_control import simulate  # noqa: E402
from manifold_control import stochastic_terrain as st  # noqa: E402
from manifold_control.analysis import mfpt  # noqa: E402
from manifold_control.control import manifold  # noqa: E402
from manifold_control.experiments import walking  # noqa: E402


def reference_action(params: manifold.ManifoldParams, states: np.ndarray) -> np.ndarray:
    """Eq. 3 in ``np.longdouble``: (K, n) states -> (K, m) actions.

    The log-weights relative to the largest (PE ``j``) are ``-sigma (z_j - z_i).(d_i +
    d_j)`` (eq. 2, from center differences), accurate far from every PE too.
    """
    ld = np.longdouble
    zc = np.asarray(params.centers, dtype=ld) * np.asarray(params.scale, dtype=ld)
    gains = np.asarray(params.gains, dtype=ld)
    sigma, prior = ld(float(params.sigma)), np.asarray(params.log_prior, dtype=ld)
    out = []
    for x in np.asarray(states, dtype=ld):
        d = x * np.asarray(params.scale, dtype=ld) - zc
        j = int(np.argmax(-sigma * np.sum(d * d, axis=1) + prior))
        rel = -sigma * np.sum((zc[j] - zc) * (d + d[j]), axis=1) + (prior - prior[j])
        w = np.exp(rel)
        mu = gains[:, 0, :] + np.einsum("ik,ikj->ij", d, gains[:, 1:, :])
        out.append(w @ mu / np.sum(w))
    return np.asarray(out, dtype=np.float64)


def max_rel_error(params: manifold.ManifoldParams, states: np.ndarray,
                  dense: bool = False) -> float:
    """``max_k |u(x_k) - u_ref(x_k)|_inf / |u_ref(x_k)|_inf`` with ``u`` batched, compiled."""
    if dense:
        got = jax.jit(jax.vmap(manifold.action, (None, 0)))(params, jnp.asarray(states))
    else:
        got = jax.jit(jax.vmap(manifold.action_prepared, (None, 0)))(
            manifold.prepare(params), jnp.asarray(states))
    got = np.asarray(got)
    ref = reference_action(params, states)
    scale = np.maximum(np.max(np.abs(ref), axis=1), 1e-300)
    return float(np.max(np.max(np.abs(got - ref), axis=1) / scale))


def walk_states(walker, params, x0, incline: float, seconds: float, every: int) -> np.ndarray:
    """Every ``every``-th integration state of a recorded walk on the slope ``incline``."""
    from manifold_control import terrain

    res = simulate.rollout(walker, manifold.action, params, jnp.asarray(x0),
                           ground=terrain.slope(incline), seconds=seconds,
                           options=simulate.SimOptions(record=True))
    t = np.asarray(res.dense.t)
    return np.asarray(res.dense.x)[t <= float(res.time)][::every]


def far_states(params: manifold.ManifoldParams, k: int, distance: float,
               rng: np.random.Generator) -> np.ndarray:
    """States ``distance`` scaled units from random PEs, in random directions; (k, n)."""
    c = np.asarray(params.centers)
    v = rng.normal(size=(k, c.shape[1]))
    v *= distance / np.linalg.norm(v, axis=1, keepdims=True)
    return c[rng.integers(0, len(c), k)] + v / np.asarray(params.scale)


def time_strides(path: str, batch: int, std: float, repeats: int, single: int,
                 rng: np.random.Generator) -> dict:
    """Batched and single stride costs (µs per stride) of the controller file ``path``."""
    walker, policy, params, x0 = walking.load_named_controller(path)
    incline = walking.controller_incline(path)
    strides = mfpt.Strides(walker, policy, params, chunk=batch, threads=1)
    # one row runs unpadded, so settling also compiles the single-stride program
    x = np.repeat(mfpt.settle(strides, x0, incline)[None], batch, axis=0)
    grounds = st.slope_ground(incline + std * rng.standard_normal(batch))
    strides(x, grounds)  # compile
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        res = strides(x, grounds)
        best = min(best, time.perf_counter() - t)
    t = time.perf_counter()
    for i in range(single):
        strides(x[i:i + 1], (grounds.xs[i:i + 1], grounds.ys[i:i + 1]))
    single_s = (time.perf_counter() - t) / single
    return {"pes": int(params.centers.shape[0]), "incline": incline,
            "us_per_stride": 1e6 * best / batch, "single_us_per_stride": 1e6 * single_s,
            "ok": int(np.sum(res.ok)), "walker": walker, "params": params, "x0": x[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default="runs/compass", help="a reproduce compass run directory")
    ap.add_argument("--ring", default=None, help="default: RUN/rings/ring_start.npz")
    ap.add_argument("--composite", default=None, help="default: RUN/composite.npz")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--std", type=float, default=0.005, help="spread of the slopes (rad)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--single", type=int, default=20, help="single strides timed")
    ap.add_argument("--far", type=float, default=100.0, help="far states' distance (scaled)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    ring_path = args.ring or os.path.join(args.run, "rings", "ring_start.npz")
    comp_path = args.composite or os.path.join(args.run, "composite.npz")
    for p in (ring_path, comp_path):
        if not os.path.isfile(p):
            print(f"bench_composite.py: error: {p} not found (run `manifold-control "
                  f"reproduce compass` first, or pass --ring and --composite)", file=sys.stderr)
            sys.exit(2)
    rng = np.random.default_rng(0)
    ring = time_strides(ring_path, args.batch, args.std, args.repeats, args.single, rng)
    comp = time_strides(comp_path, args.batch, args.std, args.repeats, args.single, rng)
    params = comp.pop("params")
    walk = walk_states(comp.pop("walker"), params, comp.pop("x0"), comp["incline"], 5.0, 7)
    far = far_states(params, 200, args.far, rng)
    err_walk, err_far = max_rel_error(params, walk), max_rel_error(params, far)
    dense_walk, dense_far = (max_rel_error(params, walk, dense=True),
                             max_rel_error(params, far, dense=True))
    out = {
        "ring": ring_path, "composite": comp_path,
        "ring_pes": ring["pes"], "composite_pes": comp["pes"], "batch": args.batch,
        "ring_us_per_stride": ring["us_per_stride"],
        "composite_us_per_stride": comp["us_per_stride"],
        "ratio": comp["us_per_stride"] / ring["us_per_stride"],
        "ring_single_us_per_stride": ring["single_us_per_stride"],
        "composite_single_us_per_stride": comp["single_us_per_stride"],
        "single_ratio": comp["single_us_per_stride"] / ring["single_us_per_stride"],
        "strides_ok": {"ring": ring["ok"], "composite": comp["ok"]},
        "max_rel_error": max(err_walk, err_far),
        "max_rel_error_walk": err_walk, "walk_states": len(walk),
        "max_rel_error_far": err_far, "far_states": len(far), "far_distance": args.far,
        "max_rel_error_dense": max(dense_walk, dense_far),
        "max_rel_error_walk_dense": dense_walk, "max_rel_error_far_dense": dense_far,
        "cpus": os.cpu_count(), "machine": platform.machine(),
        "load_average": os.getloadavg()[0],
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(f"one ring ({out['ring_pes']} PEs)     : {out['ring_us_per_stride']:9.0f} µs/stride "
          f"batched ×{args.batch}, {out['ring_single_us_per_stride']:9.0f} single")
    print(f"composite ({out['composite_pes']} PEs): "
          f"{out['composite_us_per_stride']:9.0f} µs/stride batched, "
          f"{out['composite_single_us_per_stride']:9.0f} single")
    print(f"ratio                  : {out['ratio']:9.2f}× batched, "
          f"{out['single_ratio']:.2f}× single   (load average {out['load_average']:.1f} on "
          f"{out['cpus']} CPUs)")
    print(f"eq. 3 against extended precision: {err_walk:.1e} over {len(walk)} walk states, "
          f"{err_far:.1e} over {len(far)} states {args.far:g} scaled units away "
          f"(action itself: {dense_walk:.1e}, {dense_far:.1e})")


if __name__ == "__main__":
    main()
