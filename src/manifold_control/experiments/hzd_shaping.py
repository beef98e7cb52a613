"""The protocol of the paper's RABBIT experiment (Sec. IV-B) for any walker with an HZD gait.

1. The initial ring: PEs fitted to the walker's HZD controller of its shipped gait (gains
   by first-order expansion, :func:`manifold_control.control.ring.taylor_gains`).
2. Shaping: one pathwise-gradient step (eqs. 6-7) per iteration of eq. 8's value over a
   horizon on the previous ring's incline, eta a fraction of |G|, checked by a
   finite-difference probe, then relocation; one uphill branch (a spec may add others).
3. Margins (Fig. 4), Floquet multipliers and J of HZD, the initial ring, every iteration.
4. The composite (Fig. 3): by default (beyond the paper) up to ``composite_rings``
   rings chosen greedily on validation terrains
   (:meth:`~manifold_control.experiments.engine.Experiment.validated_rings`); with
   ``composite_choice="cover"`` (the paper's protocol) the iterations whose margins cover
   most of the rough terrain's range
   (:func:`~manifold_control.experiments.engine.choose_composite`); with an *anchor*
   (HZD's ring on the terrain's lowest incline), the anchor plus the iteration that
   crosses the most validation terrains.
5. The composite, HZD and every ring walk seeded rough terrains of Fig. 3's kind
   (0 -> ``high`` -> ``low`` -> 0).

:class:`HzdConfig`'s defaults are the paper's RABBIT values; a walker's spec
(:mod:`~manifold_control.experiments.rabbit`,
:mod:`~manifold_control.experiments.threelink`) names its walker and sets its own.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from manifold_control.control import hzd
from manifold_control.control import ring as ring_mod
from manifold_control.errors import InputError
from manifold_control.experiments import engine
from manifold_control.learning import pathwise, rewards


@dataclass(frozen=True)
class HzdTrials(engine.RoughTrials):
    """Rough terrains of Fig. 3's kind: 0 -> high -> low -> 0 in tiles ``step`` apart."""

    INFO = ("low", "high")

    low: float = -0.05
    high: float = 0.15

    def waypoints(self):
        return {"random": (self.high, self.low, 0.0)}


@dataclass(frozen=True)
class HzdConfig:
    """Every parameter of the protocol, with the paper's RABBIT values as defaults."""

    #: settings added after runs were made with this configuration; a stored
    #: configuration without them resumes (:meth:`RunDir._check_config`)
    LATER_SETTINGS: ClassVar[tuple[str, ...]] = ("mfpt", "mfpt_std")

    seed: int = 0
    dt: float = 2e-3  #: RK4 step of every simulation (and of the gradients)
    ring: ring_mod.RingOptions = ring_mod.RingOptions(
        n_pe=400, dt=2e-3, settle_strides=8, settle_tol=1e-6, width=0.01, samples_per_pe=4,
        fit="taylor", mean_spacing=0.03)
    start_incline: float = 0.0
    incline_step: float = 0.003
    iterations: int = 20
    horizon: float = 2.0  #: T of eq. 4 for the gradient (s); ~3.4 steps
    eta_fraction: float = 1e-3  #: eta = 0.1% of |G|
    #: :data:`manifold_control.learning.pathwise.METHODS` (the same gradient to 1e-9)
    gradient_method: str = "reverse"
    #: half-width of the finite-difference probe of every step, relative to |G|
    probe_step: float = 1e-8
    velocity_weight: float = 10.0  #: eq. 8
    u_max: float = 120.0  #: eq. 8 (N m)
    #: eq. 8's effort term (:class:`~manifold_control.learning.rewards.RabbitReward`)
    effort_form: str = "torque"
    margin_span: tuple[float, float] = (-0.3, 0.3)
    margin_step: float = 0.05  #: grid of the margins (then bisection to 0.05/64)
    margin_refine_rounds: int = 2  #: bisection rounds at each end of the margins
    #: inclines per end in each bisection round (both ends walk in one batch)
    margin_refine_points: int = 7
    composite_rings: int = 3  #: the composite's rings (at most, when ``validated``)
    #: how they are chosen: ``validated`` (beyond the paper: greedy on the validation
    #: terrains) or ``cover`` (the paper's protocol: the margins covering the trials' range)
    composite_choice: str = "validated"
    #: an optional *anchor* (beyond the paper; ``None``: off): HZD's ring on this incline,
    #: composed with the iteration that crosses the most validation terrains (docs)
    anchor_incline: float | None = None
    #: PEs of the anchor; ``None``: as many as keep the initial ring's mean spacing
    anchor_pe: int | None = None
    #: the anchor's partner is sought among the last this many iterations (None: all)
    partner_candidates: int | None = 8
    trials: HzdTrials = HzdTrials()
    #: the MFPT phase (beyond the paper): HZD, the initial ring, the composite's rings
    #: and the composite (a RABBIT ring stride costs ~20x an HZD one: not every ring)
    mfpt: engine.MfptConfig = engine.MfptConfig(
        stride_budget=500, sigmas=(0.01, 0.025, 0.05), sigma_stride_budget=250,
        walks_at_once=16, rings="chosen")
    mfpt_std: float = 0.025  #: std of the MFPT table's i.i.d. slopes around start_incline


    def __post_init__(self) -> None:
        if self.composite_choice not in COMPOSITE_CHOICES:
            raise InputError(f"composite_choice must be one of {', '.join(COMPOSITE_CHOICES)}, "
                             f"got {self.composite_choice!r}")


COMPOSITE_CHOICES = ("validated", "cover")


class HzdExperiment(engine.Experiment):
    """The protocol as a spec of :class:`~manifold_control.experiments.engine.Experiment`;
    a walker's spec sets ``walker_name``, ``title``, ``config_class`` and ``projections``."""

    showcase_figure, showcase_every = "fig3_rough_terrain.png", 0.2
    gif_options = {"speedup": 2.0}
    options = {"eta_fraction": "eta_fraction", "u_max": "u_max",
               "effort_form": "effort_form", "anchor": "anchor_incline",
               "validation_walks": "trials.validation_walks"}

    @staticmethod
    def reward_of(config):
        return rewards.RabbitReward(config.velocity_weight, config.u_max, config.effort_form)

    def initial_controller(self):
        """The HZD controller of the walker's shipped gait."""
        _, policy, params, x0 = hzd.default_controller(self.walker)
        return engine.Controller("hzd", policy, params, x0)

    def branches(self):
        cfg = self.config
        return [engine.Branch("shaping", 0, cfg.incline_step, cfg.iterations,
                              "shaping (pathwise gradient)", retries=0)]

    def learner(self, branch):
        cfg = self.config
        return pathwise.make_improve(self.walker, self.reward, seconds=cfg.horizon, dt=cfg.dt,
                                     eta_fraction=cfg.eta_fraction,
                                     method=cfg.gradient_method, on_previous_incline=True,
                                     probe_step=cfg.probe_step)

    def baseline_job(self):
        """HZD, its gait's numbers from the shipped gait file."""
        gait = hzd.load_gait(self.walker)
        keys = ("multipliers", "stable", "period", "step_length", "speed", "cost")
        return engine.Job(self.initial, self.config.start_incline,
                          {"iteration": -1, "controller": "hzd"} | {k: gait[k] for k in keys},
                          floquet=False)

    def job_keys(self, role):
        return {"controller": role}

    def composite_job(self, comp, start, by_name, chosen):
        return engine.Job(comp, start.incline, {"iteration": None, "controller": "composite",
                                                "rings": chosen}, floquet=False)

    def margin_label(self, measured):
        return {"hzd": "HZD", "anchor": "anchor"}.get(measured["controller"],
                                                      str(measured["iteration"]))

    def figure_texts(self, res, walk):
        t = self.config.trials
        rings = res.rings
        picks = sorted({0, len(rings) // 3, 2 * len(rings) // 3, len(rings) - 1})
        return {
            "showcase": f"{self.title}, composite of {len(res.composite.rings)} rings on rough "
                        f"terrain ({t.low:+.2f} to {t.high:+.2f} rad), blind: {walk.outcome}",
            "margins": {"title": f"{self.title}: 10 s stability margins per iteration",
                        "xlabel": "iteration (HZD = the original controller"
                                  + ("; anchor = HZD's ring on the lowest incline)"
                                     if res.extra_rings else ")")},
            "projected": ([rings[k][1] for k in picks], [f"iteration {k}" for k in picks])}

    def summary(self, res):
        hzd_m, n = res.measured[0], len(res.rings)
        ring_m, anchor_m = res.measured[1:n + 1], (res.measured[n + 1] if res.extra_rings
                                                   else None)
        keys = ("value", "value_after_step", "fd_slope", "grad_norm", "step_norm",
                "gain_norm", "relocation_rel_rms")
        iterations = [{
            "name": name, "iteration": ring.iteration, "incline": ring.incline,
            "margins": m["margins"], **{k: m.get(k) for k in ("multipliers", "stable", "cost",
                                                               "speed")},
            **{k: ring.report.get(k) for k in keys}, "file": f"rings/{name}.npz"}
            for (name, ring), m in zip(res.rings, ring_m, strict=True)]
        uppers = [it["margins"]["upper"] for it in iterations
                  if it["margins"]["upper"] is not None]
        ring0, hzd_upper = res.rings[0][1], hzd_m["margins"]["upper"]
        rep = ring0.report
        return {
            "hzd": {k: hzd_m.get(k) for k in ("margins", "multipliers", "cost", "speed")},
            "initial_ring": {
                "n_pe": int(ring0.params.centers.shape[0]),
                "mean_spacing": rep.get("mean_spacing"),
                "action_rel_rms_on_cycle": rep.get("fit_rel_rms"),
                "action_max_abs_on_cycle": rep.get("fit_max_abs"),
                "action_rel_rms_around_cycle": rep.get("fit_rel_rms_samples"),
                "cost": ring_m[0].get("cost"),
                "cost_ratio_to_hzd": (ring_m[0]["cost"] / hzd_m["cost"]
                                      if ring_m[0].get("cost") and hzd_m.get("cost") else None),
                "margins": ring_m[0]["margins"]},
            "iterations": iterations,
            "coverage": engine.coverage(iterations),
            "highest_upper_margin": max(uppers) if uppers else None,
            "uphill_beyond_hzd": bool(uppers and hzd_upper is not None
                                      and max(uppers) > hzd_upper),
            "every_step_increased_value": all(
                it["value_after_step"] is None or it["value_after_step"] > it["value"]
                for it in iterations[1:]),
            "shaping_stopped": res.stopped.get("shaping"),
            "anchor": None if anchor_m is None else {
                k: anchor_m.get(k) for k in ("incline", "margins", "multipliers", "stable",
                                             "cost", "speed")}
            | {"file": f"rings/{engine.ANCHOR}.npz"},
            "composite": engine.composite_summary(res) | {
                "rings": res.chosen, "rule": res.composite.metadata["info"]["choice_rule"],
                "candidates": None if res.candidates is None else {
                    name: c["crossed"] for name, c in res.candidates.items()}}}
