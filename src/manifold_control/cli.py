"""Command-line interface: a thin layer of small functions over the library.

Every command accepts ``--json`` and then prints exactly one JSON object on stdout.
Progress bars go to stderr. Bad input gives one line on stderr and exit code 2 (every
value is checked against its domain, :mod:`manifold_control.validation`, and every output
path for writability, before any work); an unexpected error gives one line and exit code
1 (``--debug``: the traceback); Ctrl-C stops a command at once with exit code 130
(:mod:`manifold_control.interrupts`). The command names and JSON keys are a contract
(docs/cli.md); extend, don't rename.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
from collections.abc import Callable, Sequence

import numpy as np

from manifold_control import interrupts
from manifold_control import validation as v
from manifold_control.errors import InputError
from manifold_control.learning.rewards import EFFORT_FORMS


class UsageError(InputError):
    """Bad command-line input; reported as one line with exit code 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage block), exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


#: the compass gait's passive reference incline (the check values' slope)
PASSIVE_REFERENCE_INCLINE = -0.0525


#: candidates per round of the random search
MAX_SEARCH_BATCH = 4096


def _emit(args: argparse.Namespace, data: dict, text: Callable[[dict], str]) -> None:
    if args.json:
        print(json.dumps(data))
    else:
        print(text(data))


def _walker(name: str):
    from manifold_control import walkers

    try:
        return walkers.get(name)
    except KeyError as exc:
        raise UsageError(str(exc.args[0])) from None


def _passive_cycle(phi: float):
    from manifold_control import simulate
    from manifold_control.analysis import limit_cycle

    walker = _walker("compass")
    try:
        return limit_cycle.continue_to(walker, simulate.ZeroPolicy(1), None,
                                       start_incline=PASSIVE_REFERENCE_INCLINE,
                                       start_guess=walker.default_state(), incline=phi)
    except limit_cycle.NoLimitCycle as exc:
        raise UsageError(f"no passive period-one gait at incline {phi}: {exc}") from None


# --- commands -------------------------------------------------------------------------------
def cmd_passive(args: argparse.Namespace) -> None:
    if args.slope >= 0:
        raise UsageError(f"the passive compass gait needs a downhill incline (< 0), got "
                         f"{args.slope}")
    cyc = _passive_cycle(args.slope)
    data = {"incline": args.slope, **cyc.to_json()}
    _emit(args, data, lambda d: (
        f"passive gait at incline {d['incline']}: period {d['period']:.6f} s, step length "
        f"{d['step_length']:.6f} m, speed {d['speed']:.4f} m/s, |multipliers| "
        + ", ".join(f"{m:.4f}" for m in d["multipliers"])
        + (" (stable)" if d["stable"] else " (unstable)")))


def cmd_sweep_passive(args: argparse.Namespace) -> None:
    from tqdm import tqdm

    from manifold_control import simulate
    from manifold_control.analysis import limit_cycle

    if not args.lower <= PASSIVE_REFERENCE_INCLINE <= args.upper < 0:
        raise UsageError(f"the sweep starts at incline {PASSIVE_REFERENCE_INCLINE}: it needs "
                         f"--lower <= {PASSIVE_REFERENCE_INCLINE} <= --upper < 0, got "
                         f"{args.lower} and {args.upper}")
    v.check_grid(args.lower, args.upper, args.step, "sweep-passive")
    v.check_output_file(args.out, "--out")
    walker = _walker("compass")
    n = int(round((PASSIVE_REFERENCE_INCLINE - args.lower) / args.step)) + int(
        round((args.upper - PASSIVE_REFERENCE_INCLINE) / args.step))
    with tqdm(total=n, desc="sweep-passive", file=sys.stderr, disable=args.quiet) as bar:
        res = limit_cycle.sweep(walker, simulate.ZeroPolicy(1), None,
                                start_incline=PASSIVE_REFERENCE_INCLINE,
                                start_guess=walker.default_state(), step=args.step,
                                lower=args.lower, upper=args.upper, progress=bar)
    data = res.to_json()
    if args.out:
        from manifold_control.viz import figures

        figures.passive_sweep(res, args.out)
        data["figure"] = args.out

    def text(d):
        lines = [f"stable period-one passive gait for inclines {d['stable_range']}"]
        for side, end in d["ends"].items():
            lines.append(f"  {side} end {end['incline']:.5f}: {end['how']}")
        return "\n".join(lines)

    _emit(args, data, text)


def cmd_simulate(args: argparse.Namespace) -> None:
    import jax
    import jax.numpy as jnp

    from manifold_control import simulate, terrain
    from manifold_control.experiments import walking

    t_start = time.perf_counter()
    walker, policy, params, x0 = walking.load_named_controller(args.controller, args.model)
    ground = terrain.slope(args.slope)
    options = simulate.SimOptions(
        dt=args.dt, max_impacts=max(8, int(args.seconds / walker.min_stride_time) + 2))
    chunks = simulate.n_chunks_for(v.check_steps(args.seconds, args.dt), options)
    # the stacked per-chunk rows of every trajectory (2n + 6 numbers), twice for XLA's
    # intermediates
    v.check_memory(max(1, args.batch) * chunks * (2 * walker.n_state + 6) * 8 * 2,
                   f"simulate --batch {args.batch or 1}")
    if args.batch:
        rng = np.random.default_rng(args.seed)
        x0 = jnp.asarray(np.asarray(x0) + 1e-3 * rng.standard_normal((args.batch, x0.shape[0])))
        run = simulate.rollout_batch(walker, policy, params, x0, ground=ground,
                                     seconds=args.seconds, options=options, compile_only=True)
    else:
        run = simulate.compiled_rollout(walker, policy, params, x0, ground=ground,
                                        seconds=args.seconds, options=options)
    t_sim = time.perf_counter()
    res = jax.block_until_ready(run())
    sim_s = time.perf_counter() - t_sim
    first = jax.tree_util.tree_map(lambda a: a[0], res) if args.batch else res
    data = {
        "model": walker.name, "controller": args.controller, "slope": args.slope,
        "seconds": args.seconds,
        "batch": args.batch or 1, "dt": options.dt,
        "strides": int(np.sum(np.asarray(res.n_impacts))),
        "wall_s": time.perf_counter() - t_start, "sim_s": sim_s,
        "final_state": [float(v) for v in np.asarray(first.x)],
        "outcome": simulate.outcome_name(first.outcome),
    }
    _emit(args, data, lambda d: (
        f"{d['batch']} x {d['seconds']} s of {d['model']} on incline {d['slope']}: "
        f"{d['strides']} strides, sim {d['sim_s']:.3f} s, wall {d['wall_s']:.3f} s, "
        f"first trajectory: {d['outcome']}"))


def cmd_terrain_rough(args: argparse.Namespace) -> None:
    from manifold_control import terrain

    v.check_order(args.min_length, args.max_length, ("--min-length", "--max-length"))
    v.check_output_file(args.out, "--out")
    ground = terrain.rough(args.seed, start=args.start, extreme=args.extreme, step=args.step,
                           profile=args.profile, n_tiles=args.tiles,
                           length_range=(args.min_length, args.max_length))
    terrain.save(args.out, ground)
    data = {"out": args.out, "tiles": len(ground.tiles), "length": ground.end_x,
            "inclines": [min(t.incline for t in ground.tiles),
                         max(t.incline for t in ground.tiles)]}
    _emit(args, data, lambda d: f"wrote {d['tiles']} tiles ({d['length']:.2f} m) to {d['out']}")


def cmd_walk(args: argparse.Namespace) -> None:
    from manifold_control.experiments import walking

    v.check_output_file(args.gif, "--gif")
    result = walking.walk_named(args.controller, args.terrain, seconds=args.seconds,
                                model=args.model, record=bool(args.gif),
                                progress=not args.quiet)
    if args.gif:
        from manifold_control.viz import animate

        animate.walk_gif(result, args.gif)
    data = result.summary()
    _emit(args, data, lambda d: (
        f"{args.controller} on {args.terrain}: {d['outcome']} after {d['steps']} steps, "
        f"{d['distance']:.2f} m in {d['time']:.2f} s"))


def cmd_reproduce(args: argparse.Namespace) -> None:
    from manifold_control.experiments import registry

    spec = registry.experiment(args.experiment)
    if args.out is None:
        args.out = os.path.join("runs", args.experiment + ("-quick" if args.quick else ""))
    v.check_output_dir(args.out, "--out")
    config = registry.build_config(
        args.experiment, quick=args.quick, seed=args.seed,
        options={k: getattr(args, k) for k in registry.EXPERIMENT_OPTIONS})
    summary = spec.EXPERIMENT.start(args.out, config, progress=not args.quiet,
                                    workers=args.workers)
    if args.profile:
        from manifold_control import profiling
        from manifold_control.experiments import rundir

        with open(os.path.join(args.out, rundir.PROFILE), encoding="utf-8") as fh:
            prof = json.load(fh)
        print(profiling.table({**prof["phases"], "total": prof["total"]}), file=sys.stderr)
    data = {"out": args.out, **summary}
    def text(d: dict) -> str:
        line = (f"{args.experiment} experiment written to {d['out']}: rings cover inclines "
                f"{d.get('coverage')}; composite on rough terrain: "
                f"{d['rough_terrain']['outcome']}; success over random terrains "
                f"{d['rough_terrain_stats']['composite']['success_rate']:.0%}")
        if d.get("rough_terrain_descent_stats"):
            line += (f" (descents only: "
                     f"{d['rough_terrain_descent_stats']['composite']['success_rate']:.0%})")
        return line + f"; {d['wall_s']['total']:.0f} s"

    _emit(args, data, text)


def cmd_sweep(args: argparse.Namespace) -> None:
    from manifold_control.experiments import registry, sweep

    if args.out is None:
        args.out = os.path.join("runs", f"sweep-{args.experiment}"
                                + ("-quick" if args.quick else ""))
    v.check_output_dir(args.out, "--out")
    data = sweep.run(args.experiment, args.seeds, args.out, quick=args.quick,
                     options={k: getattr(args, k) for k in registry.EXPERIMENT_OPTIONS},
                     backend=args.backend, address=args.address, processes=args.processes,
                     threads=args.workers, progress=not args.quiet,
                     bootstrap_seed=args.bootstrap_seed,
                     compile_cache=not args.no_compile_cache)
    data = {"out": args.out, **data}

    def text(d: dict) -> str:
        lines = [f"sweep of {d['experiment']} over {len(d['seeds'])} seeds written to "
                 f"{d['out']}:"]
        for name, st in d["statistics"].items():
            lines.append(f"  {name:>26}: median {st['median']:.4g} (95% CI "
                         f"{st['median_ci95'][0]:.4g} .. {st['median_ci95'][1]:.4g}), "
                         f"range {st['min']:.4g} .. {st['max']:.4g}")
        return "\n".join(lines)

    _emit(args, data, text)


def cmd_baseline(args: argparse.Namespace) -> None:
    from manifold_control.experiments import baseline

    if args.out is None:
        args.out = os.path.join("runs", f"baseline-{args.algo}-{args.model}-seed{args.seed}")
    v.check_output_dir(args.out, "--out")
    config = baseline.BaselineConfig(algo=args.algo, model=args.model,
                                     budget_seconds=args.budget_seconds, seed=args.seed,
                                     n_envs=args.envs, eval_terrains=args.eval_terrains,
                                     score_at=tuple(args.score_at))
    data = {"out": args.out, **baseline.run(args.out, config, progress=not args.quiet)}

    def rates(trials: dict) -> str:
        return ", ".join(f"{k} {t['success_rate']:.0%} of {t['n']}" for k, t in trials.items())

    def text(d: dict) -> str:
        marks = "".join(f"; after {m['simulated_seconds']:.0f} s: {rates(m['trials'])}"
                        for m in d.get("milestones", []))
        return (f"{args.algo} on {args.model} written to {d['out']}: {d['simulated_seconds']:.0f} "
                f"simulated s of training; trial terrains: {rates(d['trials'])}{marks}; "
                f"{d['wall_s']['total']:.0f} s")

    _emit(args, data, text)


def cmd_margins(args: argparse.Namespace) -> None:
    from manifold_control.analysis import margins
    from manifold_control.experiments import walking

    v.check_order(args.min, args.max, ("--min", "--max"))
    v.check_grid(args.min, args.max, args.step, "margins")
    walker, policy, params, x0 = walking.load_named_controller(args.controller, args.model)
    center = args.center if args.center is not None else walking.controller_incline(
        args.controller, args.model)
    if not args.min <= center <= args.max:
        raise UsageError(f"the search starts at incline {center}, outside --min {args.min} "
                         f"and --max {args.max}")
    m = margins.margins(walker, policy, params, x0, center=center, step=args.step,
                        span=(args.min, args.max))
    data = m.to_json()
    _emit(args, data, lambda d: (
        f"{args.controller} walks {d['seconds']:.0f} s on inclines from {d['lower']} to "
        f"{d['upper']} (fails at {d['lower_fail']} and {d['upper_fail']})"))


def cmd_gait(args: argparse.Namespace) -> None:
    for option in ("design", "figure", "gif"):
        v.check_output_file(getattr(args, option), f"--{option}")
    from manifold_control import walkers
    from manifold_control.control import gait_design, hzd
    from manifold_control.experiments import registry
    from manifold_control.viz import gait as gait_viz

    spec, walker = registry.gait_spec(args.model), walkers.get(args.model)
    if args.design:
        policy = hzd.HZDPolicy(walker, torque_limit=spec.torque_limit)
        data = gait_design.design_gait(spec, policy, args.seed, args.maxiter, path=args.design)
        data = {k: data[k] for k in gait_design.REPORT_KEYS} | {"written": args.design}
    else:
        data = gait_design.gait_report(spec, walker, measure=args.measure)
    if args.figure:
        gait_viz.gait_figure(walker, args.figure)
    if args.gif:
        gait_viz.gait_gif(walker, args.gif)
    _emit(args, data, lambda d: (
        f"HZD gait of {args.model}: speed {d['speed']:.3f} m/s, step {d['step_length']:.3f} m, "
        f"period {d['period']:.3f} s, J {d['cost']:.1f}, peak torque {d['peak_torque']:.1f} "
        f"N m, |multipliers| max {d['multipliers'][0]:.3f} "
        f"({'stable' if d['stable'] else 'unstable'})"))


def cmd_gradcheck(args: argparse.Namespace) -> None:
    from manifold_control.experiments import checks
    from manifold_control.learning import gradcheck

    data = checks.gradcheck(args.model, directions=args.directions, seed=args.seed,
                              fd_scheme=args.fd_scheme, forward=not args.no_forward,
                              verbose=False)
    _emit(args, data, gradcheck.format_report)


def cmd_report(args: argparse.Namespace) -> None:
    from manifold_control.viz import report

    data = {"report": report.write_report(args.dir)}
    _emit(args, data, lambda d: f"wrote {d['report']}")


def cmd_mfpt(args: argparse.Namespace) -> None:
    from manifold_control import stochastic_terrain as st
    from manifold_control.analysis import mfpt
    from manifold_control.experiments import walking

    walker, policy, params, x0 = walking.load_named_controller(args.controller, args.model)
    if args.terrain is not None:
        model = st.load_any(args.terrain)
        if not isinstance(model, (st.IidSlopes, st.InclineWalk)):
            raise UsageError(f"{args.terrain} is a tile terrain, not a stochastic model")
    elif args.terrain_model == "iid":
        mean = args.mean if args.mean is not None else walking.controller_incline(
            args.controller, args.model)
        model = st.IidSlopes(mean, 0.01 if args.std is None else args.std, args.lo, args.hi,
                             args.seed)
    else:
        model = st.InclineWalk(-0.15 if args.lo is None else args.lo,
                               0.0 if args.hi is None else args.hi, args.delta,
                               seed=args.seed)
    model.validate()
    near = walking.start_near(args.controller, mfpt.start_incline(model))
    if near is not None:
        x0 = near[0]
    strides = mfpt.Strides(walker, policy, params, dt=args.dt)
    kwargs = (dict(bins=args.bins, spacing=args.spacing, max_cells=args.max_cells)
              if args.method == "mesh" else
              dict(walks=args.walks, step_cap=args.step_cap, time_budget=args.time_budget,
                   stride_budget=args.stride_budget))
    data = {"controller": args.controller, "model": walker.name, "terrain": model.to_json(),
            **({"started_from_ring": near[1]} if near is not None else {}),
            **mfpt.estimate(strides, x0, model, method=args.method, progress=not args.quiet,
                            **kwargs)}
    if args.convergence and args.method == "mesh":
        data["convergence"] = mfpt.convergence(
            strides, data["start_state"], model, bins=args.bins, spacing=args.spacing,
            max_cells=args.max_cells, progress=not args.quiet)

    def text(d: dict) -> str:
        line = f"{d['controller']} on {d['terrain']['kind']} terrain: MFPT {d['mfpt']} strides"
        if d["method"] == "montecarlo":
            return line + (f" [{d['ci_low']}, {d['ci_high']}] (95%; {d['falls']} failures in "
                           f"{d['steps']} strides)")
        return line + f" (mesh: lambda2 {d['lambda2']}, {d['cells']} cells, {d['bins']} bins)"

    _emit(args, data, text)


def cmd_mfpt_held_out(args: argparse.Namespace) -> None:
    from manifold_control.experiments import held_out, sweep

    data = held_out.check(args.dir, tuple(sweep.parse_seeds(args.seeds)),
                          progress=not args.quiet)

    def fmt(x: float | None) -> str:
        return "undefined" if x is None else f"{x:.3g}x"

    def text(d: dict) -> str:
        s = d["settings"]
        head = (f"composite / best single ring, MFPT on held-out draws (terrain seeds "
                f"{', '.join(map(str, s['seeds']))}, {s['stride_budget']} strides each)")
        if "statistics" not in d:
            return "\n".join([head] + [
                f"{label}: {fmt(t['ratio'])} (the phase's own draws: {fmt(t['phase_ratio'])}; "
                f"best single {t['best_single']})" for label, t in d["terrains"].items()])
        lines = [head]
        for label, st in d["statistics"].items():
            r, p = st["ratio"], st["phase_ratio"]
            per = ", ".join(f"{row['seed']}: {fmt(row[label]['ratio'])}" for row in d["seeds"])
            lines.append(f"{label}: median {fmt(r.get('median'))} over {r['n']} seeds "
                         f"(the phase's own draws: {fmt(p.get('median'))}); {per}")
        return "\n".join(lines)

    _emit(args, data, text)


# --- parser ----------------------------------------------------------------------------------
def _experiment_options(p: argparse.ArgumentParser) -> None:
    """The experiment options of ``reproduce`` (and ``sweep``, which passes them on)."""
    from manifold_control.experiments.registry import PROTOCOLS

    p.add_argument("--batch", type=v.count(1, MAX_SEARCH_BATCH, "a search batch"), default=0,
                   help="candidates per round of the random search (default 1: the paper's)")
    p.add_argument("--eta-fraction", type=v.bounded(0.0, 1.0, low_open=True,
                                                    what="a step fraction"), default=None,
                   help="RABBIT: gradient step as a fraction of |G| (default 0.001, the paper's)")
    p.add_argument("--u-max", type=v.bounded(0.0, 1e4, low_open=True, what="u_max (N m)"),
                   default=None,
                   help="RABBIT: u_max of the reward, eq. 8, in N m (default 120, the paper's)")
    p.add_argument("--effort-form", choices=EFFORT_FORMS, default=None,
                   help="RABBIT: eq. 8's effort term: 'torque' (u.u/u_max^2)^3/6, the "
                        "default, or 'printed' (u.u/u_max)^3/6 as typeset")
    p.add_argument("--validation-walks", type=v.count(0, 10_000, "a count of terrains"),
                   default=0,
                   help="beyond the paper: choose the composite also on this many pieces of "
                        "the MFPT's 'walk' terrain (the incline turning at every level), "
                        "besides the validation terrains of the trials' kind (default 0)")
    p.add_argument("--protocol", choices=PROTOCOLS, default=None,
                   help="default: this project's configuration; paper: the paper's protocol "
                        "where it states one (compass: 10 downhill iterations, one start "
                        "state per candidate; RABBIT: the composite chosen by the rings' "
                        "margins, not on validation terrains)")
    p.add_argument("--anchor", action="store_true",
                   help="RABBIT: compose an anchor ring (HZD on the terrain's lowest "
                        "incline) with the iteration that crosses the most validation "
                        "terrains, instead of up to three rings chosen greedily on them")


#: a budget of simulated seconds of training (``baseline``)
_budget = v.bounded(0.0, 1e9, low_open=True, what="a budget of simulated seconds")


def _budgets(text: str) -> list[float]:
    """``--score-at``: a comma list of budgets of simulated seconds."""
    return [_budget(part) for part in text.split(",")]


def _seeds(text: str) -> list[int]:
    from manifold_control.experiments import sweep

    try:
        seeds = sweep.parse_seeds(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if max(seeds) >= v.SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"--seeds {text}: a seed is at most "
                                         f"{v.SEED_LIMIT - 1}")
    return seeds


def build_parser() -> argparse.ArgumentParser:
    from manifold_control import walkers
    from manifold_control.experiments import checks, registry
    from manifold_control.experiments.walking import MAX_SECONDS as WALK_MAX_SECONDS

    walker_names = walkers.names()
    builtins = ", ".join(registry.builtin_names())
    parser = _Parser(
        prog="manifold-control",
        description="Manifold Control (Erez & Smart 2007) for periodic hybrid systems.")
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an unexpected error (any position)")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def add(name, fn, help_):
        p = sub.add_parser(name, help=help_, description=help_)
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
        p.set_defaults(func=fn)
        return p

    p = add("passive", cmd_passive, "find the compass gait's passive limit cycle on a slope")
    p.add_argument("--slope", type=v.incline, default=PASSIVE_REFERENCE_INCLINE,
                   help="incline in rad (negative = downhill)")

    p = add("sweep-passive", cmd_sweep_passive,
            "continue the passive gait over inclines; report the stable period-one range")
    p.add_argument("--lower", type=v.incline, default=-0.25)
    p.add_argument("--upper", type=v.incline, default=-0.0025)
    p.add_argument("--step", type=v.incline_step, default=0.0025)
    p.add_argument("--out", help="write a figure of the sweep (PNG)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = add("simulate", cmd_simulate,
            "simulate a walker on a slope, passive or under a controller (single or batched)")
    p.add_argument("--model", default=None,
                   help=f"the walker ({', '.join(walker_names)}; default: the controller's, "
                        "compass for passive)")
    p.add_argument("--controller", default="passive",
                   help=f"controller file or built-in name ({builtins}; default passive)")
    p.add_argument("--slope", type=v.incline, default=PASSIVE_REFERENCE_INCLINE)
    p.add_argument("--seconds", type=v.seconds, default=10.0)
    p.add_argument("--batch", type=v.batch, default=0)
    p.add_argument("--dt", type=v.dt, default=2e-3)
    p.add_argument("--seed", type=v.seed, default=0)

    p = add("walk", cmd_walk, f"walk a controller (file or {builtins}) over a terrain")
    p.add_argument("controller")
    p.add_argument("--terrain", required=True, type=v.input_file, help="terrain JSON file")
    p.add_argument("--seconds", type=v.bounded(0.0, WALK_MAX_SECONDS, low_open=True,
                                               what="a walk's time bound (s)"), default=None,
                   help="time bound (default: enough for the terrain at 0.15 m/s, at most "
                        f"{WALK_MAX_SECONDS:g} s)")
    p.add_argument("--model", default=None,
                   help=f"walker the controller must be for ({', '.join(walker_names)}; "
                        "refused if it is not)")
    p.add_argument("--gif", help="write an animated GIF of the walk")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = add("margins", cmd_margins,
            "the lowest and highest incline on which a controller walks for 10 s")
    p.add_argument("controller", help=f"controller file, or a built-in name ({builtins})")
    p.add_argument("--model", default=None, choices=walker_names)
    p.add_argument("--center", type=v.incline, default=None,
                   help="incline to start the search from (default: the controller's own)")
    p.add_argument("--step", type=v.incline_step, default=0.01)
    p.add_argument("--min", type=v.incline, default=-0.3)
    p.add_argument("--max", type=v.incline, default=0.3)

    p = add("mfpt", cmd_mfpt,
            "mean first passage time (strides before a fall) on stochastic terrain")
    p.add_argument("controller", help=f"controller file, or a built-in name ({builtins})")
    p.add_argument("--model", default=None, help=f"the walker ({', '.join(walker_names)})")
    p.add_argument("--terrain-model", choices=("iid", "walk"), default="iid",
                   help="iid: an incline per step from N(mean, std^2); walk: inclines "
                        "+-delta per tile, reflected in [lo, hi]")
    p.add_argument("--terrain", default=None, type=v.input_file,
                   help="a stochastic terrain JSON file instead")
    p.add_argument("--mean", type=v.incline, default=None,
                   help="iid: mean incline (default: the controller's own)")
    p.add_argument("--std", type=v.bounded(0.0, 1.0, what="an incline std (rad)"),
                   default=None, help="iid: std of the incline (0.01)")
    p.add_argument("--lo", type=v.incline, default=None,
                   help="walk: lowest incline (-0.15); iid: truncate below")
    p.add_argument("--hi", type=v.incline, default=None,
                   help="walk: highest incline (0); iid: truncate above")
    p.add_argument("--delta", type=v.incline_step, default=0.01,
                   help="walk: incline change per tile")
    p.add_argument("--method", choices=("montecarlo", "mesh"), default="montecarlo")
    p.add_argument("--seed", type=v.seed, default=0)
    p.add_argument("--walks", type=v.batch, default=4096, help="Monte Carlo walks")
    p.add_argument("--step-cap", type=v.count(1, 10_000_000, "a step cap"),
                   default=10_000,
                   help="Monte Carlo: strides after which a walk stops (not a failure)")
    p.add_argument("--time-budget", type=v.seconds, default=None,
                   help="Monte Carlo: stop after this many seconds (walks under way count)")
    p.add_argument("--stride-budget", type=v.count(1, 10**9, "a stride budget"), default=None,
                   help="Monte Carlo: stop after this many strides (walks under way count; "
                        "reproducible, unlike --time-budget)")
    p.add_argument("--bins", type=v.count(1, 1000, "a bin count"), default=20,
                   help="mesh: terrain bins")
    p.add_argument("--spacing", type=v.bounded(1e-3, 1e3, what="a mesh spacing"),
                   default=1.0,
                   help="mesh: distance (scaled state) beyond which a landing is a new cell")
    p.add_argument("--max-cells", type=v.count(1, 1_000_000, "a cell count"), default=20_000)
    p.add_argument("--convergence", action="store_true",
                   help="mesh: also mesh with spacing halved and bins doubled")
    p.add_argument("--dt", type=v.dt, default=2e-3)
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = add("mfpt-held-out", cmd_mfpt_held_out,
            "a run's (or every seed of a sweep's) MFPT ratio, composite / best single ring, "
            "on terrain draws apart from those that chose the ring")
    p.add_argument("dir", metavar="DIR", help="a finished run directory or a sweep directory")
    p.add_argument("--seeds", default="1-5",
                   help="terrain seeds of the held-out draws, pooled (A-B, S or a comma "
                        "list; the MFPT phase's is 0)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = add("reproduce", cmd_reproduce, "run one of the paper's experiments end to end")
    p.add_argument("experiment", choices=registry.experiment_names())
    p.add_argument("--out", default=None,
                   help="run directory, resumed if it exists (default: runs/EXPERIMENT)")
    p.add_argument("--quick", action="store_true", help="a small run for tests and demos")
    p.add_argument("--seed", type=v.seed, default=0)
    _experiment_options(p)
    p.add_argument("--profile", action="store_true",
                   help="print where the wall time went, per phase: XLA compilation, "
                        "tracing, programs compiled, cache hits, the rest (also in "
                        "OUT/profile.json, which every run writes)")
    p.add_argument("--workers", type=v.workers, default=None,
                   help="threads for independent walks (default: one per CPU core; the "
                        "result does not depend on it)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")

    p = add("sweep", cmd_sweep, "run an experiment over many seeds (local processes or "
            "Ray) and aggregate its headline figures with bootstrap intervals")
    p.add_argument("experiment", choices=registry.experiment_names())
    p.add_argument("--seeds", required=True, type=_seeds,
                   help="A-B (inclusive), S, or a comma list of them, e.g. 0-15")
    p.add_argument("--out", default=None,
                   help="sweep directory, resumed if it exists (default: "
                        "runs/sweep-EXPERIMENT); on shared storage for a Ray cluster")
    p.add_argument("--quick", action="store_true", help="the experiment's small run")
    _experiment_options(p)
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: spawned processes on this machine (default); ray: Ray tasks")
    p.add_argument("--address", default=None,
                   help="Ray cluster address (HOST:PORT, ray://HOST:PORT or auto); default: "
                        "start a local Ray instance")
    p.add_argument("--processes", type=v.workers, default=None,
                   help="seeds run at once (local: processes; ray: the local instance's "
                        "CPUs); default: one per CPU core")
    p.add_argument("--workers", type=v.workers, default=None,
                   help="threads of each seed's run (default: cores / processes; the "
                        "result does not depend on it)")
    p.add_argument("--bootstrap-seed", type=v.seed, default=0,
                   help="seed of the bootstrap resampling of the intervals")
    p.add_argument("--no-compile-cache", action="store_true",
                   help="do not share compiled programs between seeds (OUT/.compile_cache)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = add("baseline", cmd_baseline, "train and evaluate a reinforcement-learning baseline "
            "(Stable-Baselines3) on a walker's environment and the experiment's trial terrains")
    p.add_argument("algo", choices=("ppo", "sac"))
    p.add_argument("--model", default="compass", choices=registry.experiment_names())
    p.add_argument("--budget-seconds", type=_budget, default=3600.0,
                   help="simulated seconds of training experience")
    p.add_argument("--seed", type=v.seed, default=0)
    p.add_argument("--envs", type=v.count(1, 4096, "an episode count"), default=64,
                   help="episodes trained at once (one batched rollout per step)")
    p.add_argument("--eval-terrains", type=v.count(1, 10_000, "a terrain count"), default=None,
                   help="walk only the first N trial terrains of each kind (default: all)")
    p.add_argument("--score-at", type=_budgets, default=(), metavar="S1,S2,...",
                   help="PPO: also save and score the policy after these simulated seconds "
                        "of the training (each below --budget-seconds; a stopped training "
                        "may be rerun with budgets it has not reached added)")
    p.add_argument("--out", default=None,
                   help="run directory (default: runs/baseline-ALGO-MODEL-seedN)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")

    gait = add("gait", cmd_gait, "a walker's designed HZD walking gait (shipped with the "
               "package)")
    gait.add_argument("--model", choices=tuple(registry.GAITS), default="rabbit")
    alias = add("rabbit-gait", cmd_gait, "the designed HZD walking gait of RABBIT (gait "
                "--model rabbit)")
    alias.set_defaults(model="rabbit")
    for p in (gait, alias):
        p.add_argument("--measure", action="store_true",
                       help="re-measure with the simulator instead of reading the shipped "
                            "numbers")
        p.add_argument("--design", metavar="PATH",
                       help="rerun the gait optimization and write the gait file to PATH")
        p.add_argument("--seed", type=v.seed, default=0)
        p.add_argument("--maxiter", type=v.count(1, 100_000, "an iteration count"),
                       default=200)
        p.add_argument("--figure", help="write a figure of the gait (PNG)")
        p.add_argument("--gif", help="write an animated GIF of the gait")

    p = add("gradcheck", cmd_gradcheck,
            "compare the pathwise policy gradient with finite differences")
    p.add_argument("--model", default="compass", choices=checks.PROBLEMS)
    p.add_argument("--directions", type=v.count(1, 1000, "a direction count"), default=20)
    p.add_argument("--fd-scheme", default="richardson", choices=("richardson", "central"),
                   help="Richardson-extrapolated (default) or plain central differences")
    p.add_argument("--no-forward", action="store_true",
                   help="check reverse mode only (skip the forward-sensitivity integrator)")
    p.add_argument("--seed", type=v.seed, default=0)

    p = add("report", cmd_report,
            "write DIR/report.html: one self-contained page of a run or sweep directory")
    p.add_argument("dir", metavar="DIR", help="a run directory (summary.json) or a sweep "
                                               "directory (sweep.json)")

    p = sub.add_parser("terrain", help="terrain tools")
    tsub = p.add_subparsers(dest="terrain_command", required=True, parser_class=_Parser)
    p = tsub.add_parser("rough", help="write the paper's kind of rough terrain (JSON)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--seed", type=v.seed, required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--start", type=v.incline, default=0.0)
    p.add_argument("--extreme", type=v.incline, default=-0.15)
    p.add_argument("--step", type=v.incline_step, default=0.01)
    p.add_argument("--profile", choices=("sweep", "walk"), default="sweep")
    p.add_argument("--tiles", type=v.tiles, default=31, help="tile count (walk profile)")
    p.add_argument("--min-length", type=v.tile_length, default=0.4)
    p.add_argument("--max-length", type=v.tile_length, default=1.2)
    p.set_defaults(func=cmd_terrain_rough)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``manifold-control`` console script.

    Exit codes: 0 done, 2 bad input (one line), 1 an unexpected error (one line; the
    traceback with ``--debug``), 130 interrupted (Ctrl-C).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = ["--debug"] * debug + [a for a in argv if a != "--debug"]
    # figures are written from the command's worker thread: never a GUI backend
    os.environ.setdefault("MPLBACKEND", "Agg")
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed one usage line
        return exc.code if isinstance(exc.code, int) else 2
    try:
        interrupts.run(lambda: args.func(args), parser.prog)
    except InputError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"{parser.prog}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return interrupts.EXIT_INTERRUPTED
    except Exception as exc:  # the last guard: one line, or the traceback with --debug
        if debug:
            traceback.print_exc()
        else:
            msg = (str(exc).splitlines() or [""])[0][:300]
            print(f"{parser.prog}: internal error: {type(exc).__name__}: {msg}; rerun with "
                  "--debug for the traceback", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
