"""Cost per simulated passive compass-gait stride: our simulator vs SciPy and Drake.

Run from the repository root (see benchmarks/README.md)::

    PYTHONPATH=src python benchmarks/bench_compass_stride.py \
        --drake-python ../drake-venv/bin/python --json results.json

What is timed (``--seconds`` of passive walking on the 0.0525 rad downhill slope,
Drake's example start ``[0, 0, 0.4, -2.0]``, about 136 strides per 100 s):

* ``ours``: ``manifold_control.simulate.rollout`` (one trajectory) and ``rollout_batch``
  (B trajectories started from small perturbations of the start), after a warm-up call
  (compilation is reported separately), timed to ``jax.block_until_ready``. Per-stride
  cost = wall / (total strides over the batch), i.e. wall / (B * strides).
* ``scipy``: the same compass gait written here (Drake-form equations), integrated stride
  by stride with ``solve_ivp(method="DOP853")`` and a terminal heel-strike event.
* ``drake``: ``pydrake.examples.CompassGait`` in a Simulator, run by
  ``benchmarks/drake_compass.py`` under a separate Python that has pydrake
  (``--drake-python PATH`` or ``DRAKE_PYTHON``); skipped with a message otherwise.

Accuracy: every method's stride period is measured (the interval between successive heel
strikes) and compared with a reference (DOP853 at rtol = atol = 1e-13). A setting
*meets* the tolerance (``--tol``, 1e-6 s) when each of the last 20 stride intervals is
within it. For the ratios each peer uses its cheapest setting that meets the tolerance.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

HERE = Path(__file__).resolve().parent
DRAKE_SCRIPT = HERE / "drake_compass.py"

# --- the compass gait, Drake's parameters and equations ---------------------------------
M_LEG, M_HIP, L_LEG, B_LEG, G = 5.0, 10.0, 1.0, 0.5, 9.81
A_LEG = L_LEG - B_LEG
SLOPE = 0.0525  # Drake's slope (downhill); terrain.slope(-SLOPE) in our convention
X0_DRAKE = (0.0, 0.0, 0.4, -2.0)  # [stance, swing, stancedot, swingdot]
TAIL = 20  # stride intervals compared with the reference


def cg_rhs(t: float, x) -> list[float]:
    """M(q) qdd + bias(q, qd) = 0 with Drake's M and bias, the 2x2 inverse written out."""
    st, sw, vst, vsw = x
    s, c = math.sin(st - sw), math.cos(st - sw)
    m11 = M_HIP * L_LEG**2 + M_LEG * (L_LEG**2 + A_LEG**2)
    m12 = -M_LEG * L_LEG * B_LEG * c
    m22 = M_LEG * B_LEG**2
    b1 = -M_LEG * L_LEG * B_LEG * vsw * vsw * s - (M_HIP * L_LEG + M_LEG * (A_LEG + L_LEG)) * G \
        * math.sin(st)
    b2 = M_LEG * L_LEG * B_LEG * vst * vst * s + M_LEG * B_LEG * G * math.sin(sw)
    det = m11 * m22 - m12 * m12
    return [vst, vsw, (-m22 * b1 + m12 * b2) / det, (m12 * b1 - m11 * b2) / det]


def cg_heel_strike(t: float, x) -> float:
    """Drake's witness with the sign flipped: > 0 once st + sw >= 2 slope AND sw < st.

    (Drake: max(2 slope - st - sw, sw - st) going positive -> non-positive.) The swing
    foot is on the slope exactly when st + sw = 2 slope (the legs and the ramp form an
    isosceles triangle); requiring sw < st ignores the mid-stance scuffing crossing.
    """
    return min(x[0] + x[1] - 2.0 * SLOPE, x[0] - x[1])


cg_heel_strike.terminal = True
cg_heel_strike.direction = 1.0


def cg_impact(x) -> np.ndarray:
    """Heel strike: inelastic, angular momentum conserved, then legs relabeled.

    With e(q) = (sin q, cos q), e'(q) = (cos q, -sin q), 2-D cross u x v = u_x v_y - u_y v_x
    (so e(p) x e'(q) = -cos(p - q)), pre-impact angles s = stance, w = swing, c = cos(s - w):

    1. angular momentum of the whole walker about the new contact point P (old swing
       foot; the only impulse acts there), and
    2. angular momentum of the old stance leg (the new swing leg) about the hip (the only
       impulse on it acts at the hip; the old stance foot leaves the ground)

    are both conserved. Written with the pre-impact rates (ds, dw) and the post-impact
    rates (ds+, dw+) of the new stance leg (angle w) and new swing leg (angle s)::

        H_P-   = [m a b - (m_h l^2 + 2 m a l) c] ds + m a b dw
        H_P+   = [m b l c - m (a^2 + l^2) - m_h l^2] ds+ + [m b l c - m b^2] dw+
        H_hip- = m a b ds
        H_hip+ = m b l c ds+ - m b^2 dw+

    Q+ [ds+, dw+] = Q- [ds, dw]; the post-impact state is [w, s, ds+, dw+].
    """
    st, sw, vst, vsw = (float(v) for v in x)
    m, mh, a, b, l = M_LEG, M_HIP, A_LEG, B_LEG, L_LEG
    c = math.cos(st - sw)
    qp = np.array([[m * b * l * c - m * (a * a + l * l) - mh * l * l, m * b * l * c - m * b * b],
                   [m * b * l * c, -m * b * b]])
    qm = np.array([[m * a * b - (mh * l * l + 2 * m * a * l) * c, m * a * b],
                   [m * a * b, 0.0]])
    v = np.linalg.solve(qp, qm @ np.array([vst, vsw]))
    return np.array([sw, st, v[0], v[1]])


def scipy_walk(x0, seconds: float, rtol: float, atol: float) -> tuple[np.ndarray, np.ndarray]:
    """Stride by stride: integrate to the terminal heel-strike event, reset, restart."""
    t, x, times = 0.0, np.asarray(x0, float), []
    while t < seconds:
        sol = solve_ivp(cg_rhs, (t, seconds), x, method="DOP853", events=cg_heel_strike,
                        rtol=rtol, atol=atol)
        if sol.status != 1:  # reached the time bound (or failed) without another impact
            break
        t = float(sol.t_events[0][0])
        x = cg_impact(sol.y_events[0][0])
        times.append(t)
    return np.asarray(times), x


def reference_period() -> float:
    """Passive period from the fixed point, DOP853 at rtol = atol = 1e-13."""
    x_fixed = (-0.2187746179803, 0.3237746179803, 1.0928668105801, 0.376134593531)
    times, _ = scipy_walk(x_fixed, 6.0, 1e-13, 1e-13)
    return float(np.diff(times)[-1])


def period_stats(impact_times, p_ref: float) -> tuple[float, float]:
    """(last stride interval, max |interval - p_ref| over the last TAIL intervals)."""
    t = np.asarray(impact_times, float)
    t = t[np.isfinite(t)]
    d = np.diff(t)
    if d.size == 0:
        return float("nan"), float("inf")
    return float(d[-1]), float(np.max(np.abs(d[-TAIL:] - p_ref)))


def best_of(fn, repeats: int) -> tuple[float, list[float], object, float]:
    """(best wall time, all wall times, last result, best process CPU time) of repeats."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return min(walls), walls, out, min(cpus)


# --- ours -----------------------------------------------------------------------------
def _ours_setup():
    import jax
    import jax.numpy as jnp

    import manifold_control  # noqa: F401  (float64 on)
    from manifold_control import simulate, terrain
    from manifold_control.walkers.compass_gait import CompassGait

    return jax, jnp, simulate, CompassGait(), simulate.ZeroPolicy(1), terrain.slope(-SLOPE)


def bench_ours(dts, batches, batch_dts, seconds, repeats, batch_repeats, p_ref, tol, log,
               warm_up=True):
    jax, jnp, simulate, walker, policy, ground = _ours_setup()
    # log every stride (the default log keeps 64); the log size does not change the timing
    cap = int(math.ceil(seconds / 0.7)) + 16
    out = {"single": [], "batched": []}

    def opts(dt):
        return simulate.SimOptions(dt=dt, max_impacts=cap, early_exit=True)

    for dt in dts:
        x0 = jnp.asarray(X0_DRAKE)

        def run(dt=dt, x0=x0):
            return jax.block_until_ready(simulate.rollout(
                walker, policy, None, x0, ground=ground, seconds=seconds, options=opts(dt)))

        t0 = time.perf_counter()
        if warm_up:  # compilation + first run; later rounds reuse the compiled code
            run()
        compile_s = time.perf_counter() - t0 if warm_up else None
        wall, walls, r, cpu = best_of(run, repeats)
        strides = int(r.n_impacts)
        period, err = period_stats(np.asarray(r.impacts.time)[:strides], p_ref)
        rec = dict(method="ours", mode="single", dt=dt, batch=1, strides=strides,
                   outcome=simulate.outcome_name(r.outcome), period=period, period_err=err,
                   meets=err <= tol, wall_s=wall, wall_runs_s=walls, compile_s=compile_s,
                   us_per_stride=1e6 * wall / max(strides, 1), cpu_s=cpu,
                   cpu_us_per_stride=1e6 * cpu / max(strides, 1),
                   steps=int(math.ceil(seconds / dt - 1e-9)))
        out["single"].append(rec)
        log(f"  ours single dt={dt:g}: {rec['us_per_stride']:.1f} us/stride "
            f"({strides} strides, period err {err:.1e}"
            + (f", compile + first run {compile_s:.1f} s)" if warm_up else ")"))

    rng = np.random.default_rng(0)
    for b in batches:
        x0 = jnp.asarray(np.asarray(X0_DRAKE) + 1e-3 * rng.standard_normal((b, 4)))
        for dt in batch_dts:
            def run(dt=dt, x0=x0):
                return jax.block_until_ready(simulate.rollout_batch(
                    walker, policy, None, x0, ground=ground, seconds=seconds,
                    options=opts(dt)))

            t0 = time.perf_counter()
            if warm_up:
                run()
            compile_s = time.perf_counter() - t0 if warm_up else None
            wall, walls, r, cpu = best_of(run, batch_repeats)
            n_imp = np.asarray(r.n_impacts)
            total = int(n_imp.sum())
            times = np.asarray(r.impacts.time)
            errs = [period_stats(times[i, :n_imp[i]], p_ref)[1] for i in range(b)]
            ok = float(np.mean(np.asarray(r.outcome) == 0))
            rec = dict(method="ours", mode="batched", dt=dt, batch=b, strides=total,
                       strides_per_traj=total / b, success_fraction=ok,
                       period=period_stats(times[0, :n_imp[0]], p_ref)[0],
                       period_err=float(np.max(errs)), meets=float(np.max(errs)) <= tol,
                       wall_s=wall, wall_runs_s=walls, first_call_s=compile_s,
                       us_per_stride=1e6 * wall / max(total, 1), cpu_s=cpu,
                       cpu_us_per_stride=1e6 * cpu / max(total, 1),
                       strides_per_s=total / wall)
            out["batched"].append(rec)
            log(f"  ours batched B={b} dt={dt:g}: {rec['us_per_stride']:.2f} us/stride/traj "
                f"(wall {wall:.2f} s, {total} strides, success {ok:.0%}, "
                f"period err {rec['period_err']:.1e})")
    return out


# --- profile of ours --------------------------------------------------------------------
def profile_ours(dt: float, seconds: float, batch: int, log) -> dict:
    """Where the time goes: plain RK4 steps (public walker API) and, when the simulator's
    internals are the ones this was written against, its per-step and per-impact parts."""
    jax, jnp, simulate, walker, policy, ground = _ours_setup()
    from jax import lax

    prof: dict = {"dt": dt, "batch": batch}
    u0 = jnp.zeros(1)

    def rk4(f, x, h):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        return x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)

    def field_aos(x):
        return walker.dynamics(x, u0)

    def field_soa(x):  # (4, B): the same equations, one row per state component
        st, sw, vst, vsw = x
        s, c = jnp.sin(st - sw), jnp.cos(st - sw)
        m11 = M_HIP * L_LEG**2 + M_LEG * (L_LEG**2 + A_LEG**2)
        m12, m22 = -M_LEG * L_LEG * B_LEG * c, M_LEG * B_LEG**2
        b1 = (-M_LEG * L_LEG * B_LEG * vsw**2 * s
              - (M_HIP * L_LEG + M_LEG * (A_LEG + L_LEG)) * G * jnp.sin(st))
        b2 = M_LEG * L_LEG * B_LEG * vst**2 * s + M_LEG * B_LEG * G * jnp.sin(sw)
        det = m11 * m22 - m12 * m12
        return jnp.stack([vst, vsw, (-m22 * b1 + m12 * b2) / det, (m12 * b1 - m11 * b2) / det])

    def timed(fn, arg, n, per):
        jax.block_until_ready(fn(arg))
        wall, _, _, _ = best_of(lambda: jax.block_until_ready(fn(arg)), 5)
        return wall / n / per

    x = jnp.asarray(X0_DRAKE)
    xb = jnp.tile(x, (batch, 1))
    n1, nb = 20000, max(200, 400000 // batch)

    def scan_of(step, n):
        return jax.jit(lambda c: lax.scan(lambda c, _: (step(c), None), c, None, length=n)[0])

    prof["rk4_single_us"] = 1e6 * timed(scan_of(lambda z: rk4(field_aos, z, dt), n1), x, n1, 1)
    prof["rk4_vmap_ns_per_traj"] = 1e9 * timed(
        scan_of(jax.vmap(lambda z: rk4(field_aos, z, dt)), nb), xb, nb, batch)
    prof["rk4_soa_ns_per_traj"] = 1e9 * timed(
        scan_of(lambda z: rk4(field_soa, z, dt), nb), xb.T, nb, batch)
    big = jnp.ones(1 << 16)
    prof["sin_f64_ns_per_elem"] = 1e9 * timed(scan_of(lambda v: jnp.sin(v) + 1e-3, 100), big,
                                              100, big.size)
    log(f"  dt={dt:g}: RK4 step (plain, walker.dynamics): single {prof['rk4_single_us']:.2f} us; "
        f"vmap B={batch} {prof['rk4_vmap_ns_per_traj']:.0f} ns/traj; "
        f"(4, B) layout {prof['rk4_soa_ns_per_traj']:.0f} ns/traj; "
        f"f64 sin {prof['sin_f64_ns_per_elem']:.1f} ns/elem")

    try:  # private parts of simulate.py; skipped if they have changed
        opt = simulate.SimOptions(dt=dt)
        advance, resolve, field = simulate._make_step(walker, policy, None, ground, jnp.inf,
                                                      None, opt, 1e9)
        c0 = simulate._initial_carry(x, jnp.zeros(2))
        xs = jnp.concatenate([jnp.asarray([0.3231, -0.2181, 1.4957, 1.8081]), jnp.zeros(2)])
        cp = c0._replace(z=xs, z1=simulate.rk4(field, xs, dt), pending=jnp.ones((), bool))

        def res_keep(c):  # resolve, then restore the pending state so it can repeat
            return resolve(c)[0]._replace(z=c.z, z1=c.z1, pending=c.pending)

        def bcast(c):
            return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (batch,) + a.shape), c)

        prof["advance_single_us"] = 1e6 * timed(scan_of(advance, n1), c0, n1, 1)
        prof["resolve_single_us"] = 1e6 * timed(scan_of(res_keep, 2000), cp, 2000, 1)
        prof["advance_vmap_ns_per_traj"] = 1e9 * timed(scan_of(jax.vmap(advance), nb),
                                                       bcast(c0), nb, batch)
        nr = max(50, nb // 8)
        prof["resolve_vmap_ns_per_traj"] = 1e9 * timed(scan_of(jax.vmap(res_keep), nr),
                                                       bcast(cp), nr, batch)
        n_steps = int(math.ceil(seconds / dt - 1e-9))
        chunk = simulate._CHUNK
        n_chunks = simulate.n_chunks_for(n_steps, opt)
        prof.update(chunk=chunk, n_steps=n_steps, n_chunks=n_chunks,
                    steps_executed=n_chunks * chunk)
        strides = seconds / 0.7344606
        # single: lax.cond really branches, resolve runs once per impact; batched: the cond
        # is a select, resolve runs at the end of every chunk
        prof["model_single_us_per_stride"] = (
            n_chunks * chunk * prof["advance_single_us"] + strides * prof["resolve_single_us"]
        ) / strides
        prof["model_batched_us_per_stride"] = 1e-3 * (
            n_chunks * chunk * prof["advance_vmap_ns_per_traj"]
            + n_chunks * prof["resolve_vmap_ns_per_traj"]) / strides
        prof["idle_step_fraction"] = 1.0 - n_steps / (n_chunks * chunk)
        log(f"  dt={dt:g}: simulate internals: advance single {prof['advance_single_us']:.2f} us, "
            f"vmap {prof['advance_vmap_ns_per_traj']:.0f} ns/traj; resolve single "
            f"{prof['resolve_single_us']:.1f} us, vmap {prof['resolve_vmap_ns_per_traj']:.0f} "
            f"ns/traj")
        log(f"  dt={dt:g}: loop: {n_chunks} chunks x {chunk} = {n_chunks * chunk} steps "
            f"executed for {n_steps} steps of time "
            f"({prof['idle_step_fraction']:.0%} idle/padding); "
            f"model: single {prof['model_single_us_per_stride']:.0f} us/stride, batched "
            f"{prof['model_batched_us_per_stride']:.0f} us/stride/traj")
    except Exception as e:  # noqa: BLE001
        prof["internals_error"] = f"{type(e).__name__}: {e}"
        log(f"  simulate internals not profiled ({prof['internals_error']})")
    return prof


# --- scipy ------------------------------------------------------------------------------
def bench_scipy(rtols, seconds, repeats, p_ref, tol, log):
    out = []
    for rtol in rtols:
        atol = rtol * 1e-2

        def run(rtol=rtol, atol=atol):
            return scipy_walk(X0_DRAKE, seconds, rtol, atol)

        wall, walls, (times, _), cpu = best_of(run, repeats)
        period, err = period_stats(times, p_ref)
        rec = dict(method="scipy", setting=f"DOP853 rtol={rtol:g} atol={atol:g}", rtol=rtol,
                   atol=atol, strides=len(times), period=period, period_err=err,
                   meets=err <= tol, wall_s=wall, wall_runs_s=walls,
                   us_per_stride=1e6 * wall / max(len(times), 1), cpu_s=cpu,
                   cpu_us_per_stride=1e6 * cpu / max(len(times), 1))
        out.append(rec)
        log(f"  scipy rtol={rtol:g}: {rec['us_per_stride']:.0f} us/stride (period err {err:.1e})")
    return out


# --- drake ------------------------------------------------------------------------------
def bench_drake(python: str | None, seconds, repeats, configs, p_ref, tol, log):
    if not python:
        return None, ("Drake skipped: no Drake Python given (use --drake-python PATH or set "
                      "DRAKE_PYTHON; benchmarks/README.md shows how to make the venv)")
    cmd = [python, str(DRAKE_SCRIPT), "--seconds", str(seconds), "--repeats", str(repeats)]
    if configs:
        cmd += ["--configs", configs]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, check=False)
    except (OSError, subprocess.TimeoutExpired) as e:
        return None, f"Drake skipped: could not run {python}: {e}"
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        return None, (f"Drake skipped: {DRAKE_SCRIPT.name} failed (rc {proc.returncode}): "
                      f"{proc.stderr.strip()[-500:]}")
    data = json.loads(lines[-1])
    if "error" in data:
        return None, f"Drake skipped: {data['error']}"
    for r in data["results"]:
        r["method"] = "drake"
        r["setting"] = f"{r['integrator']} SetAccuracy({r['accuracy']:g})"
        r["period_err"] = float(np.max(np.abs(np.asarray(r["periods_tail"]) - p_ref)))
        r["meets"] = r["period_err"] <= tol
        log(f"  drake {r['setting']}: {r['us_per_stride']:.0f} us/stride "
            f"({r['strides']} strides, period err {r['period_err']:.1e})")
    return data, None


# --- report -----------------------------------------------------------------------------
def _cheapest(recs):
    ok = [r for r in recs if r["meets"]]
    return min(ok, key=lambda r: r["us_per_stride"]) if ok else None


def report(res: dict, out) -> None:
    p = lambda *a: print(*a, file=out)  # noqa: E731
    p(f"\nPassive compass gait, slope {SLOPE}, {res['seconds']:g} s from {list(X0_DRAKE)}; "
      f"reference period {res['reference_period']:.11f} s; tolerance {res['tol']:g} s on each "
      f"of the last {TAIL} stride intervals")
    p(f"machine: {res['machine']}; best of {res['rounds']} round(s)")
    p("")
    hdr = (f"{'method':<16} {'accuracy setting':<34} {'strides':>7} {'period (s)':>13} "
           f"{'|err| max':>9} {'meets':>5} {'us/stride':>10} {'cpu us/str':>10}")
    p(hdr)
    p("-" * len(hdr))
    rows = []
    for r in res["ours"]["single"]:
        rows.append(("ours single", f"RK4 dt={r['dt']:g}", r))
    for r in res["ours"]["batched"]:
        rows.append((f"ours B={r['batch']}", f"RK4 dt={r['dt']:g} (per traj)", r))
    for r in res["scipy"]:
        rows.append(("scipy", r["setting"], r))
    for r in (res["drake"] or {}).get("results", []):
        rows.append(("drake", r["setting"], r))
    for name, setting, r in rows:
        strides = r["strides"] if r.get("batch", 1) == 1 else f"{r['strides_per_traj']:.0f}"
        p(f"{name:<16} {setting:<34} {strides:>7} {r['period']:>13.9f} {r['period_err']:>9.1e} "
          f"{'yes' if r['meets'] else 'NO':>5} {r['us_per_stride']:>10.2f} "
          f"{r.get('cpu_us_per_stride', float('nan')):>10.2f}")
    if res.get("drake_skipped"):
        p(f"\n{res['drake_skipped']}")
    p("")
    s = res["summary"]
    for line in s["lines"]:
        p(line)


def summarize(res: dict) -> dict:
    lines, ratios = [], {}
    ours1 = _cheapest(res["ours"]["single"])
    ours_default = next((r for r in res["ours"]["single"] if r["dt"] == 2e-3), None)
    sc = _cheapest(res["scipy"])
    drake_all = (res["drake"] or {}).get("results", [])
    dr = _cheapest(drake_all)
    dr_rk3 = _cheapest([r for r in drake_all if r["integrator"] == "runge_kutta3"])

    def fmt(r):
        if r is None:
            return "none meets the tolerance"
        if r["method"] == "ours":
            return f"dt={r['dt']:g}: {r['us_per_stride']:.1f} us/stride"
        return f"{r['setting']}: {r['us_per_stride']:.1f} us/stride"

    lines.append("cheapest setting meeting the tolerance:")
    lines.append(f"  ours single: {fmt(ours1)}   (default dt=2e-3: "
                 f"{fmt(ours_default) if ours_default else 'not run'})")
    lines.append(f"  scipy:       {fmt(sc)}")
    lines.append("  drake:       " + (f"{fmt(dr)}   (default integrator RK3: {fmt(dr_rk3)})"
                                        if res["drake"] else "skipped"))
    if ours1 and sc:
        ratios["scipy_over_ours_single"] = sc["us_per_stride"] / ours1["us_per_stride"]
        lines.append(f"SciPy / ours single (matched accuracy): "
                     f"{ratios['scipy_over_ours_single']:.1f}x")
    if dr and ours1:
        ratios["drake_over_ours_single"] = dr["us_per_stride"] / ours1["us_per_stride"]
        ratios["drake_rk3_over_ours_single"] = (dr_rk3["us_per_stride"] / ours1["us_per_stride"]
                                                if dr_rk3 else None)
        if ours_default:
            ratios["drake_over_ours_single_default_dt"] = (dr["us_per_stride"]
                                                           / ours_default["us_per_stride"])
        met = ratios["drake_over_ours_single"] >= 10
        lines.append(f"Drake / ours single (matched accuracy): "
                     f"{ratios['drake_over_ours_single']:.2f}x  -> target >= 10x "
                     f"{'MET' if met else 'NOT MET'}"
                     + (f"; at our default dt=2e-3: "
                        f"{ratios['drake_over_ours_single_default_dt']:.2f}x"
                        if ours_default else ""))
        ratios["target_single_10x_met"] = met
        best_b = None
        for r in res["ours"]["batched"]:
            key = f"ours_B{r['batch']}_dt{r['dt']:g}_throughput_over_drake"
            ratios[key] = dr["us_per_stride"] / r["us_per_stride"]
            lines.append(f"ours batched B={r['batch']} dt={r['dt']:g} throughput / Drake "
                         f"throughput: {ratios[key]:.1f}x"
                         + ("" if r["meets"] else "  (does not meet the tolerance)"))
            if r["meets"] and (best_b is None or ratios[key] > best_b):
                best_b = ratios[key]
        cpu_b = [dr["cpu_us_per_stride"] / r["cpu_us_per_stride"]
                 for r in res["ours"]["batched"] if r["meets"]]
        ratios["drake_over_ours_single_cpu"] = (dr["cpu_us_per_stride"]
                                                / ours1["cpu_us_per_stride"])
        lines.append(f"same ratios from CPU time (less sensitive to other load): single "
                     f"{ratios['drake_over_ours_single_cpu']:.2f}x"
                     + (f", best batched {max(cpu_b):.1f}x" if cpu_b else ""))
        if cpu_b:
            ratios["best_batched_throughput_over_drake_cpu"] = max(cpu_b)
        if best_b is not None:
            ratios["best_batched_throughput_over_drake"] = best_b
            ratios["target_batched_100x_met"] = best_b >= 100
            lines.append(f"best batched throughput / Drake: {best_b:.1f}x  -> target >= 100x "
                         f"{'MET' if best_b >= 100 else 'NOT MET'}")
        lines.append("(Drake and SciPy run one trajectory on one thread; ours batched uses "
                     "whatever threads XLA:CPU uses on this machine)")
        for pr in res.get("profile", []):
            # the floor: nothing but RK4 steps of the dynamics, no guard, impact or padding
            steps = res["reference_period"] / pr["dt"]
            fl1 = pr["rk4_single_us"] * steps
            flb = 1e-3 * min(pr["rk4_vmap_ns_per_traj"], pr["rk4_soa_ns_per_traj"]) * steps
            pr["floor_single_us_per_stride"], pr["floor_batched_us_per_stride"] = fl1, flb
            dus = dr["us_per_stride"]
            lines.append(f"floor at dt={pr['dt']:g} (plain RK4 steps only, {steps:.0f} per "
                         f"stride): single {fl1:.1f} us/stride ({dus / fl1:.1f}x Drake); "
                         f"batched B={pr['batch']} {flb:.1f} us/stride/traj "
                         f"({dus / flb:.0f}x Drake)")
    return {"lines": lines, "ratios": ratios, "ours_single_matched": ours1,
            "scipy_matched": sc, "drake_matched": dr, "drake_rk3_matched": dr_rk3}


def _merge(best: list[dict], new: list[dict]) -> None:
    """Keep, per entry, the fastest wall and CPU time over rounds (all runs are listed)."""
    for b, n in zip(best, new, strict=True):
        runs = b["wall_runs_s"] + n["wall_runs_s"]
        per = b["us_per_stride"] / b["wall_s"]  # us per stride per second (same strides)
        cpu = min(b.get("cpu_s", math.inf), n.get("cpu_s", math.inf))
        if n["wall_s"] < b["wall_s"]:
            keep = {k: b[k] for k in ("compile_s", "first_call_s") if k in b}
            b.update(n, **keep)
        b["wall_runs_s"] = runs
        if math.isfinite(cpu):
            b["cpu_s"], b["cpu_us_per_stride"] = cpu, cpu * per
        b["rounds"] = b.get("rounds", 1) + 1


def _floats(s: str) -> list[float]:
    return [float(v) for v in s.split(",") if v.strip()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Cost per simulated passive compass-gait stride: "
                                 "ours vs SciPy and Drake (see benchmarks/README.md)")
    ap.add_argument("--seconds", type=float, default=100.0, help="simulated time per run")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per round")
    ap.add_argument("--rounds", type=int, default=2,
                    help="rounds over all methods; per entry the best run of all is kept")
    ap.add_argument("--batch-repeats", type=int, default=2, help="timed batched runs per round")
    ap.add_argument("--dts", default="2e-3,5e-3,1e-2,2e-2", help="our RK4 steps, single")
    ap.add_argument("--batch", default="64,1024", help="batch sizes")
    ap.add_argument("--batch-dts", default="2e-3,2e-2", help="our RK4 steps, batched")
    ap.add_argument("--rtols", default="1e-4,3e-5,1e-5,1e-6,1e-8",
                    help="SciPy DOP853 rtol values (atol = rtol / 100)")
    ap.add_argument("--drake-python", default=os.environ.get("DRAKE_PYTHON"),
                    help="Python with pydrake (default: $DRAKE_PYTHON); Drake skipped if unset")
    ap.add_argument("--drake-configs", default=None,
                    help="scheme:accuracy,... for drake_compass.py (default: its sweep)")
    ap.add_argument("--tol", type=float, default=1e-6, help="period tolerance (s)")
    ap.add_argument("--no-profile", action="store_true", help="skip the profile of ours")
    ap.add_argument("--profile-batch", type=int, default=1024)
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: 40 s, B=64, 2 repeats, fewer settings")
    ap.add_argument("--json", metavar="PATH", default=None,
                    help="write all numbers as JSON to PATH ('-' = stdout; the table then "
                         "goes to stderr)")
    args = ap.parse_args(argv)
    if args.quick:  # smaller defaults; options given explicitly are kept
        quick = dict(seconds=40.0, repeats=2, batch_repeats=2, rounds=1, batch="64",
                     dts="2e-3,2e-2", batch_dts="2e-2", rtols="1e-5,1e-6", profile_batch=64,
                     drake_configs="runge_kutta3:1e-6,runge_kutta5:1e-6")
        for k, v in quick.items():
            if getattr(args, k) == ap.get_default(k):
                setattr(args, k, v)
    text_out = sys.stderr if args.json == "-" else sys.stdout

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    sys.stdout.flush()

    res: dict = {"seconds": args.seconds, "tol": args.tol, "x0": list(X0_DRAKE),
                 "slope": SLOPE, "tail": TAIL}
    try:
        import jax
        jax_version = jax.__version__
    except ImportError:
        jax_version = "?"
    load = f", load avg {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    res["machine"] = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs"
                      f"{load}; python {platform.python_version()}, jax {jax_version}, "
                      f"numpy {np.__version__}")
    res["reference_period"] = p_ref = reference_period()
    log(f"reference period {p_ref:.12f} s (check value 0.73446062)")
    res["rounds"] = args.rounds
    for k in range(args.rounds):
        # rounds interleave the methods in time, so that each method's best run is taken
        # from the same spread of machine load; per entry the fastest round is kept
        log(f"round {k + 1}/{args.rounds}\nours:")
        ours = bench_ours(_floats(args.dts), [int(b) for b in args.batch.split(",") if b],
                          _floats(args.batch_dts), args.seconds, args.repeats,
                          args.batch_repeats, p_ref, args.tol, log, warm_up=k == 0)
        log("scipy:")
        sc = bench_scipy(_floats(args.rtols), args.seconds, args.repeats, p_ref, args.tol, log)
        log("drake:")
        dr, skipped = bench_drake(args.drake_python, args.seconds, args.repeats,
                                  args.drake_configs, p_ref, args.tol, log)
        if skipped:
            log(f"  {skipped}")
        if k == 0:
            res["ours"], res["scipy"], res["drake"], res["drake_skipped"] = ours, sc, dr, skipped
        else:
            _merge(res["ours"]["single"], ours["single"])
            _merge(res["ours"]["batched"], ours["batched"])
            _merge(res["scipy"], sc)
            if res["drake"] and dr:
                _merge(res["drake"]["results"], dr["results"])
    if not args.no_profile:
        log("profile of ours:")
        matched = _cheapest(res["ours"]["single"])
        res["profile"] = [profile_ours(dt, args.seconds, args.profile_batch, log)
                          for dt in sorted({2e-3, matched["dt"] if matched else 2e-3})]
    res["summary"] = summarize(res)
    report(res, text_out)
    if args.json:
        blob = json.dumps(res, indent=1, default=float)
        if args.json == "-":
            print(blob)
        else:
            Path(args.json).write_text(blob + "\n")
            print(f"\nJSON written to {args.json}", file=text_out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
