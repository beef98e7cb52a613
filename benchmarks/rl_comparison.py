"""Manifold control against the RL baseline on the same walker (docs/rl-baseline.md).

Reads finished ``reproduce`` runs (``--manifold``) and ``baseline`` runs
(``--baseline``) of one walker and prints, per run and as the median over each method's
seeds: success on each kind of trial terrain, the simulated seconds of experience used
for learning, and the wall time.

* Manifold control's experience is every trajectory its run simulated before the trials
  (``profile.json``: the phases ``initial_ring``, ``shaping``, ``measure`` and
  ``composite``: the searches or gradients, the relocations, the margins and the
  composite's validation walks), each counted once; the Jacobians and gradients the
  model also gives are not counted. The run must have been made in one part (a resumed
  run's profile holds only its last part).
* Its success is scored twice: by the experiment's own trials (``summary.json``) and,
  with ``--env-score``, by the environment's episodes that score the baseline
  (``envs.policies.evaluate``, the composite held for each 10 ms control period or
  for ``--manifold-period`` seconds, from the composite's start state): one scoring code
  for both families.
* The baseline is scored with its mean action (``summary.json``'s ``trials``) and with
  actions sampled as in training (``trials_stochastic``; for runs made before that
  figure existed, the saved ``policy.npz`` is scored again).

    python benchmarks/rl_comparison.py --manifold runs/compass-s0 runs/compass-s1 \\
        --baseline runs/ppo-compass-s0 runs/ppo-compass-s1 [--env-score] [--json FILE]

``--walk N`` adds each policy's mean first passage time (strides per failure) on ``N``
long pieces of the experiment's stationary ``walk`` terrain (the MFPT phase's kind:
the trials' range, steps and tile lengths), every policy in the environment's episodes
(``envs.policies.walk_mfpt``; the composite held for each 10 ms control period, as with
``--env-score``, or for ``--manifold-period`` seconds), on the same pieces for every
policy.

``--milestones`` adds a row for each policy a baseline run scored along the way
(``--score-at``). ``--budget RATIO`` prints instead the ``--budget-seconds`` that gives
the baseline RATIO times the largest experience of the manifold runs.
"""

from __future__ import annotations

import argparse
import json
import math
import os

import numpy as np

#: the phases of a run whose simulations are learning (the rest are trials and figures)
LEARNING_PHASES = ("initial_ring", "shaping", "measure", "composite")


def _load(path: str) -> dict:
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def manifold_experience(run: str) -> float:
    """Simulated seconds of the run's learning phases (``profile.json``)."""
    phases = _load(os.path.join(run, "profile.json"))["phases"]
    if any("simulated_s" not in phases.get(p, {}) for p in LEARNING_PHASES):
        raise SystemExit(f"{run}: its profile.json has no simulated seconds of every "
                         "learning phase (a resumed run, or one of an older version)")
    return float(sum(phases[p]["simulated_s"] for p in LEARNING_PHASES))


def env_score(run: str, model: str, period: float) -> dict[str, float]:
    """The run's composite scored by the environment's episodes on the trial terrains,
    held for ``period`` seconds."""
    from manifold_control.experiments import baseline

    act, x0 = composite_policy(run, model)
    return _rates(baseline.score_on_trials(model, act, state=x0, control_period=period))


def walk_model(model: str, seed: int):
    """The experiment's stationary ``walk`` terrain (the trials' kind), seeded."""
    from manifold_control.experiments import registry

    return registry.experiment(model).EXPERIMENT.config_class().trials.walk(seed)


def walk_score(model: str, act, state, args, period: float = 0.01) -> dict:
    """``act``'s MFPT on ``args.walk`` pieces of the experiment's ``walk`` terrain, each
    action held for ``period`` seconds."""
    from manifold_control.envs import WalkerEnv
    from manifold_control.envs.policies import walk_mfpt

    env = WalkerEnv(model, control_period=period, time_limit=args.walk_time_limit)
    return walk_mfpt(env, act, walk_model(model, args.walk_seed), terrains=args.walk,
                     tiles=args.walk_tiles, first_seed=args.walk_seed, state=state)


def composite_policy(run: str, model: str):
    """The run's composite as a policy of the environments, and its start state."""
    from manifold_control.envs.policies import FeedbackPolicy
    from manifold_control.experiments import walking

    walker, policy, params, x0 = walking.load_named_controller(
        os.path.join(run, "composite.npz"), model)
    return FeedbackPolicy(policy, params, walker.n_state), np.asarray(x0)


def _is_paper(spec, summary: dict) -> bool:
    """Whether the run is of the experiment's ``--protocol paper`` configuration (where
    the experiment has one apart from its default)."""
    from manifold_control.experiments import config as config_mod

    kind = type(spec.config_class())
    if not hasattr(kind, "paper"):
        return False
    paper, default = (config_mod.to_dict(c) for c in (kind.paper(), kind()))
    given = {**summary["config"], "seed": default["seed"]}
    return paper != default and given == paper


def manifold_row(run: str, score_in_env: bool, args) -> dict:
    from manifold_control.experiments import registry

    summary = _load(os.path.join(run, "summary.json"))
    model = summary["experiment"]
    # the first kind of trial terrain is summarized as rough_terrain_stats, the others as
    # rough_terrain_KIND_stats (compass: round_trip and descent; RABBIT: random)
    spec = registry.experiment(model).EXPERIMENT
    kinds = list(spec.config_class().trials.waypoints())
    keys = ["rough_terrain_stats", *(f"rough_terrain_{k}_stats" for k in kinds[1:])]
    success = {kind: summary[key]["composite"]["success_rate"]
               for kind, key in zip(kinds, keys, strict=True) if key in summary}
    row = {"method": "manifold control" + (", paper protocol" if _is_paper(spec, summary)
                                           else ""),
           "model": model, "seed": summary["config"]["seed"],
           "success": success, "experience_s": manifold_experience(run),
           "wall_s": summary["wall_s"]["total"], "run": run}
    if score_in_env:
        row["env_success"] = env_score(run, model, args.manifold_period)
    if args.walk:
        row["walk"] = walk_score(model, *composite_policy(run, model), args,
                                 args.manifold_period)
    return row


def baseline_rows(run: str, milestones: bool, args) -> list[dict]:
    """The run's final policy and, with ``milestones``, each policy it scored along the
    way (``--score-at``), each named by its budget so that the medians group them."""
    rows = [baseline_row(run)]
    model = rows[0]["model"]
    if args.walk:
        rows[0]["walk"] = walk_score(model, baseline_act(run, "policy.npz"), None, args)
    if milestones:
        summary = _load(os.path.join(run, "summary.json"))
        for m in summary.get("milestones", []):
            row = {**rows[-1], "method": f"{rows[-1]['method']} at "
                                         f"{m['budget_seconds']:,.0f} s",
                   "success": _rates(m["trials"]),
                   "sampled_success": _rates(m["trials_stochastic"]),
                   "experience_s": m["simulated_seconds"], "wall_s": None}
            if args.walk:
                row["walk"] = walk_score(model, baseline_act(run, m["policy"]), None, args)
            rows.insert(-1, row)
        if len(rows) > 1:
            rows[-1]["method"] += f" at {summary['config']['budget_seconds']:,.0f} s"
    return rows


def baseline_act(run: str, name: str):
    """A policy the baseline run saved (``name``, within the run), its mean action, as a
    policy of the environments."""
    from manifold_control.experiments import baseline

    meta, policy = baseline.load_policy(os.path.join(run, name))
    return lambda obs: policy.predict(np.asarray(obs, np.float32), deterministic=True)[0] \
        * meta["action_scale"]


def _rates(trials: dict) -> dict[str, float]:
    return {kind: t["success_rate"] for kind, t in trials.items()}


def baseline_row(run: str) -> dict:
    summary = _load(os.path.join(run, "summary.json"))
    cfg = summary["config"]
    sampled = summary.get("trials_stochastic")
    if sampled is None:  # a run of an earlier version: score the saved policy
        from manifold_control.experiments import baseline

        meta, policy = baseline.load_policy(os.path.join(run, "policy.npz"))
        sampled = baseline.score_policy(policy, baseline.BaselineConfig(**cfg),
                                        meta["action_scale"], deterministic=False)
    return {"method": cfg["algo"].upper(), "model": cfg["model"], "seed": cfg["seed"],
            "success": _rates(summary["trials"]), "sampled_success": _rates(sampled),
            "mean_distance": {kind: t["mean_distance"] for kind, t in summary["trials"].items()},
            "experience_s": summary["simulated_seconds"], "wall_s": summary["wall_s"]["total"],
            "run": run}


def _pct(v: float | None) -> str:
    return "—" if v is None else f"{100 * v:.0f}%"


def _mfpt(w: dict | None) -> str:
    if w is None:
        return "—"

    def num(v: float) -> str:
        return "∞" if math.isinf(v) else f"{v:,.1f}"

    return (f"{num(w['mfpt'])} [{num(w['ci_low'])}, {num(w['ci_high'])}] "
            f"({w['falls']} falls in {w['strides']:,})")


def table(rows: list[dict]) -> str:
    """A Markdown table: every run, then each method's median over its seeds."""
    kinds = sorted({k for r in rows for k in r["success"]}, key=lambda k: k != "round_trip")
    env = any("env_success" in r for r in rows)
    sampled = any("sampled_success" in r for r in rows)
    walk = any("walk" in r for r in rows)
    head = ["method", "seed", *kinds, *([f"{k} (env)" for k in kinds] if env else []),
            *([f"{k} (sampled)" for k in kinds] if sampled else []),
            *(["MFPT on walk (strides, 95% interval)"] if walk else []),
            "experience (sim s)", "wall (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def line(method, seed, r):
        cells = [method, seed, *[_pct(r["success"].get(k)) for k in kinds],
                 *([_pct(r.get("env_success", {}).get(k)) for k in kinds] if env else []),
                 *([_pct(r.get("sampled_success", {}).get(k)) for k in kinds]
                   if sampled else []),
                 *([_mfpt(r.get("walk"))] if walk else []),
                 f"{r['experience_s']:,.0f}",
                 "—" if r["wall_s"] is None else f"{r['wall_s']:,.0f}"]
        lines.append("| " + " | ".join(cells) + " |")

    def median(mine, key):
        found = [r[key] for r in mine if key in r]
        return {k: float(np.median([f[k] for f in found if k in f])) for k in kinds
                if any(k in f for f in found)}

    for r in rows:
        line(r["method"], str(r["seed"]), r)
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        line(f"**{method}, median of {len(mine)}**", "", {
            "success": median(mine, "success"), "env_success": median(mine, "env_success"),
            "sampled_success": median(mine, "sampled_success"),
            "experience_s": float(np.median([r["experience_s"] for r in mine])),
            "wall_s": (None if any(r["wall_s"] is None for r in mine)
                       else float(np.median([r["wall_s"] for r in mine])))})
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--manifold", nargs="*", default=[], help="reproduce run directories")
    ap.add_argument("--baseline", nargs="*", default=[], help="baseline run directories")
    ap.add_argument("--env-score", action="store_true",
                    help="also score each composite by the environment's episodes")
    ap.add_argument("--budget", type=float, metavar="RATIO",
                    help="print the baseline's --budget-seconds for RATIO x the experience")
    ap.add_argument("--manifold-period", type=float, default=0.01, metavar="S",
                    help="how long the environments hold the composite's action (s; "
                         "default 0.01, the baseline's; 0.002: one RK4 step)")
    ap.add_argument("--walk", type=int, default=0, metavar="N",
                    help="MFPT of each policy on N pieces of the experiment's walk terrain")
    ap.add_argument("--walk-tiles", type=int, default=300, help="tiles of each piece")
    ap.add_argument("--walk-seed", type=int, default=9000, help="seed of the first piece")
    ap.add_argument("--walk-time-limit", type=float, default=3600.0,
                    help="simulated seconds an episode may last (s)")
    ap.add_argument("--milestones", action="store_true",
                    help="also a row for each policy a baseline run scored along the way")
    ap.add_argument("--json", metavar="FILE", help="write the rows to FILE")
    args = ap.parse_args()
    if not args.manifold and not args.baseline:
        ap.error("give --manifold or --baseline run directories (or both)")
    if args.budget is not None and not args.manifold:
        ap.error("--budget needs --manifold run directories")
    if args.budget is not None:
        most = max(manifold_experience(r) for r in args.manifold)
        print(math.ceil(args.budget * most))
        return
    rows = [manifold_row(r, args.env_score, args) for r in args.manifold]
    rows += [row for r in args.baseline for row in baseline_rows(r, args.milestones, args)]
    if len({r["model"] for r in rows}) > 1:
        raise SystemExit("the runs are of different walkers")
    print(table(rows))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
