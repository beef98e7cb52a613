"""The MFPT ratio on held-out terrain draws: the composite against the best single ring,
neither measured on the draws that chose the ring.

A run's MFPT phase (:meth:`~manifold_control.experiments.engine.Experiment._mfpt`) measures
every controller on one set of terrain draws (``MfptConfig.seed``) with a budget of
strides, and names the best single ring on the same draws: that ring's estimate is the
largest of some twenty noisy ones, biased high, and the composite's rests on a handful of
failures. Here the ring the phase chose and the composite walk again with the phase's
estimator (:func:`~manifold_control.experiments.engine.mfpt_estimate`: its batch, step cap,
starts and stride budget) on the draws of each of several other terrain seeds, and the
estimates are pooled (failures and strides summed): the same estimator as the phase's, on
more and independent draws. (The phase's budget per draw matters: the walks' start
transient fails more often than their steady state, so a longer budget per draw, or one
counted in failures, would measure something else; see docs/mfpt.md.)

For a sweep directory every finished seed is checked and the ratios are summarised over
seeds (median, quartiles and bootstrap intervals, :func:`sweep.statistics`). Every estimate
is cached in the run's ``measurements/mfpt_held_out/``, so a stopped check resumes; the
directories' ``report.html`` are rewritten with the new section.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
from tqdm import tqdm

from manifold_control import stochastic_terrain as st
from manifold_control import terrain as terrain_mod
from manifold_control.analysis import markov
from manifold_control.analysis import mfpt as mfpt_mod
from manifold_control.errors import InputError
from manifold_control.experiments import config as config_mod
from manifold_control.experiments import engine, rundir, sweep, walking

HELD_OUT_JSON = "mfpt_held_out.json"
SCHEMA = 1


#: the held-out terrain seeds by default (the MFPT phase draws seed 0)
SEEDS = (1, 2, 3, 4, 5)


def _summary(run: str) -> dict:
    path = os.path.join(run, "summary.json")
    if not os.path.exists(path):
        raise InputError(f"{run}: no summary.json (not a finished run)")
    summary = config_mod.load_json(path)
    tables = (summary.get("mfpt") or {}).get("terrains")
    if not isinstance(tables, dict) or not tables:
        raise InputError(f"{run}: its summary.json has no MFPT tables (a run without the MFPT "
                         "phase)")
    return summary


def _walks(run: str, summary: dict, label: str, name: str) -> Any:
    """``estimate(seed)``: controller ``name`` (a ring of ``rings/`` or ``composite``) of
    finished run ``run`` on its MFPT table ``label``'s terrain with draws from ``seed``, by
    the MFPT phase's estimator, start rule and stride budget; the controller is loaded and
    its start settled once for every seed."""
    cfg = config_mod.from_dict(engine.MfptConfig, summary["mfpt"]["config"])
    table = summary["mfpt"]["terrains"].get(label)
    if table is None:
        raise InputError(f"{run}: no MFPT table {label!r}")
    model = st.from_json(table["terrain"])
    path = os.path.join(run, "composite.npz" if name == "composite"
                        else os.path.join("rings", f"{name}.npz"))
    walker, policy, params, x0 = walking.load_named_controller(path)
    near = walking.start_near(path, mfpt_mod.start_incline(model))
    if near is not None:
        x0 = near[0]
    strides = engine.mfpt_strides(walker, engine.Controller(name, policy, params, x0),
                                  summary["config"]["dt"], cfg)
    start = mfpt_mod.settled(strides, x0, mfpt_mod.start_incline(model))

    def estimate(seed: int) -> dict:
        return engine.mfpt_estimate(strides, x0, st.from_json({**table["terrain"],
                                                                "seed": seed}), cfg,
                                    stride_budget=cfg.stride_budget, seed=seed, start=start)
    return estimate


def remeasure(run: str, label: str, name: str, *, seed: int) -> dict:
    """One estimate of :func:`_walks`; with the phase's own seed it is the phase's row."""
    return _walks(run, _summary(run), label, name)(seed)


def _ratio(comp: dict, best: dict) -> tuple[float | None, list[float | None]]:
    """composite / best ring, and the ratio of the ends of their 95% intervals (the
    composite's low end over the ring's high end, and the other way round); None where
    an end is infinite (no failure seen)."""
    def div(a: float | None, b: float | None) -> float | None:
        return None if a is None or b is None or b == 0 else a / b
    return div(comp["mfpt"], best["mfpt"]), [div(comp["ci_low"], best["ci_high"]),
                                             div(comp["ci_high"], best["ci_low"])]


def _pooled(rows: list[dict]) -> dict:
    """The estimates of several draws as one: failures and strides summed, the MFPT and
    its exact Poisson 95% interval from the sums (None where no failure was seen)."""
    falls, steps = sum(r["falls"] for r in rows), sum(r["steps"] for r in rows)
    est, lo, hi = markov.mfpt_interval(falls, steps)
    return {k: (None if math.isinf(v) else v) for k, v in
            {"mfpt": est, "ci_low": lo, "ci_high": hi}.items()} | {"falls": falls,
                                                                  "steps": steps}


def check_run(run: str, seeds: tuple[int, ...] = SEEDS, *, bar: Any = None,
              summary: dict | None = None) -> dict:
    """``run/mfpt_held_out.json``: per MFPT table, the phase's best single ring and the
    composite on the held-out draws of ``seeds`` (pooled, and per seed), their ratio,
    and the phase's own ratio beside it. ``summary``: the run's, when already read."""
    summary = _summary(run) if summary is None else summary
    phase_seed = summary["mfpt"]["config"]["seed"]
    budget = summary["mfpt"]["config"]["stride_budget"]
    if not seeds or phase_seed in seeds or len(set(seeds)) != len(seeds):
        raise InputError(f"{run}: held-out draws need distinct terrain seeds other than the "
                         f"MFPT phase's {phase_seed}, got {list(seeds)}")
    out: dict[str, Any] = {}
    for label, table in summary["mfpt"]["terrains"].items():
        best, rows = table["best_single"], {}
        for name in (best, "composite"):
            per_seed, estimate = [], None
            for seed in seeds:
                relpath = os.path.join("measurements", "mfpt_held_out",
                                       f"{label}_{name}_seed{seed}_strides{budget}.json")
                path = os.path.join(run, relpath)
                if os.path.exists(path):
                    row = rundir.load_piece(run, relpath)
                else:
                    estimate = estimate or _walks(run, summary, label, name)
                    row = estimate(seed)
                    terrain_mod.write_json_atomic(path, row)
                per_seed.append(row)
                if bar is not None:
                    bar.update(1)
            rows[name] = _pooled(per_seed) | {"per_seed": [
                {k: r[k] for k in ("mfpt", "falls", "steps")} for r in per_seed]}
        ratio, interval = _ratio(rows["composite"], rows[best])
        phase = table["rows"]
        out[label] = {"best_single": best, "chosen_on_seed": phase_seed, "rows": rows,
                      "ratio": ratio, "ratio_interval": interval,
                      "phase_ratio": _ratio(phase["composite"], phase[best])[0]}
    data = {"schema": SCHEMA, "experiment": summary["experiment"],
            "settings": {"seeds": list(seeds), "stride_budget": budget}, "terrains": out}
    terrain_mod.write_json_atomic(os.path.join(run, HELD_OUT_JSON), data)
    _update_report(run)
    return data


def _update_report(path: str) -> None:
    """Rewrite ``path/report.html`` with the new file, where the directory has a report's
    sources (a finished run or sweep)."""
    from manifold_control.viz import report

    if any(os.path.exists(os.path.join(path, f)) for f in ("summary.json", "sweep.json")):
        report.write_report(path)


def _runs(path: str) -> list[tuple[int | None, str]]:
    """``[(seed, run directory)]``: ``path`` itself when it is a run, else its finished
    seeds (a sweep directory)."""
    if not os.path.isdir(path):
        raise InputError(f"{path}: no such directory")
    if os.path.exists(os.path.join(path, "config.json")):
        return [(None, path)]
    runs = []
    for name in sorted(os.listdir(path)):
        m = sweep._SEED_DIR.match(name)
        if m and os.path.exists(os.path.join(path, name, "summary.json")):
            runs.append((int(m.group(1)), os.path.join(path, name)))
    if not runs:
        raise InputError(f"{path}: neither a run (config.json) nor a sweep with a finished "
                         "seed (seed_NNN/summary.json)")
    return runs


def check(path: str, seeds: tuple[int, ...] = SEEDS, *, progress: bool = False) -> dict:
    """Check a run directory, or every finished seed of a sweep directory; for a sweep,
    ``path/mfpt_held_out.json`` holds each seed's ratios and their statistics over
    seeds (finite ratios only; ``undefined``: seeds where a controller did not fail)."""
    runs = _runs(path)
    summaries = [_summary(run) for _, run in runs]  # every run readable before any walks
    n_tables = sum(len(s["mfpt"]["terrains"]) for s in summaries)
    with tqdm(total=2 * n_tables * len(seeds), desc="held-out MFPT", unit="estimate",
              disable=not progress) as bar:
        checked = [(seed, check_run(run, seeds, bar=bar, summary=summary))
                   for (seed, run), summary in zip(runs, summaries, strict=True)]
    if runs[0][0] is None:
        return checked[0][1]
    per_seed = [{"seed": seed, **{label: {k: t[k] for k in ("best_single", "ratio",
                                                             "phase_ratio")}
                                   for label, t in data["terrains"].items()}}
                for seed, data in checked]
    stats = {}
    for label in checked[0][1]["terrains"]:
        row = {}
        for key in ("ratio", "phase_ratio"):
            values = [s[label][key] for s in per_seed if label in s]
            finite = [v for v in values if v is not None and math.isfinite(v)]
            row[key] = {**(sweep.statistics(finite, np.random.default_rng(0))
                           if finite else {"n": 0}),
                        "undefined": len(values) - len(finite)}
        stats[label] = row
    data = {"schema": SCHEMA, "experiment": checked[0][1]["experiment"],
            "settings": checked[0][1]["settings"], "seeds": per_seed, "statistics": stats}
    terrain_mod.write_json_atomic(os.path.join(path, HELD_OUT_JSON), data)
    _update_report(path)
    return data
