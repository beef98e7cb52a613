"""The paper's compass-gait experiment (Sec. IV-A) as a spec of the engine:
``reproduce compass``.

1. The initial ring at incline -0.05 from the zero policy (the passive gait; exact).
2. Shaping downhill 12 iterations (-0.01 each, to -0.17) and uphill 10 (+0.005 each),
   both from the initial ring: the stochastic search (eta = 0.1, unit covariance, 3
   adoptions, value = rewards summed over 20 steps), then relocation. Beyond the paper,
   a step the walker cannot settle after is halved (three times at most) instead of ending
   the branch, and where even the smallest step fails, the ring before it is drawn afresh
   (three times at most).
3. Margins (10 s test) and Floquet multipliers of every ring on its own incline.
4. The composite (Sec. III-C.2): every ring, less (beyond the paper) those whose removal
   crosses more of 30 validation round trips and descents (seeds 5000-5029), pruned one
   at a time (``--protocol paper``: every ring); where that set still misses some of
   them, its rings' shares of eq. 3 are tempered (beta 1.5, 2 or 3 tried on the same
   terrains, :mod:`~manifold_control.control.tempered`). It walks blind over the paper's rough
   terrain (0 -> -0.15 -> 0 rad in tiles 0.01 rad apart); beyond the paper, the composite, every
   ring and the passive walker walk 50 seeded random terrains of that kind, and the 50
   descents (0 -> -0.15) of the same seeds.
5. Beyond the paper: the MFPT (strides before the first fall, Monte Carlo) of the
   passive walker (the initial ring), every ring and the composite on i.i.d. slopes
   N(-0.05, 0.01^2) and on the trials' kind of terrain made stationary (``walk`` over
   [extreme, 0]), and against the slopes' std.

Every number is a :class:`CompassConfig` default; the choices the paper leaves open and
their measured effects are in the documentation (``docs/compass.md``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar

from manifold_control import simulate
from manifold_control.control import ring as ring_mod
from manifold_control.errors import InputError
from manifold_control.experiments import engine
from manifold_control.learning import random_search, rewards
from manifold_control.walkers.compass_gait import CompassGait


@dataclass(frozen=True)
class TrialConfig(engine.RoughTrials):
    """Rough-terrain trials: round trips 0 -> ``extreme`` -> 0 (the showcase and the main
    statistics) and, with ``descents``, the descents 0 -> ``extreme`` of the same seeds,
    the last incline continuing (the paper's words: "the incline was gradually changed
    from 0 to 0.15"; tile for tile the first half of the round trip)."""

    INFO = ("extreme",)

    terrains: int = 50
    first_seed: int = 1000
    extreme: float = -0.15
    descents: bool = True
    validation_first_seed: int = 5000

    def waypoints(self):
        out = {"round_trip": (self.extreme, 0.0), "descent": (self.extreme,)}
        return out if self.descents else {"round_trip": out["round_trip"]}


@dataclass(frozen=True)
class CompassConfig:
    """Every parameter of the compass experiment, with the paper's values as defaults."""

    #: settings added after runs were made with this configuration; a stored
    #: configuration without them resumes (:meth:`RunDir._check_config`)
    LATER_SETTINGS: ClassVar[tuple[str, ...]] = ("mfpt", "mfpt_std")

    seed: int = 0
    dt: float = 1e-2  #: RK4 step of every simulation (passive period error 2e-8 s)
    start_incline: float = -0.05
    down_step: float = -0.01
    #: the paper's 10 plus 2: shaped 0.02 rad past the terrain's steepest tile (docs)
    down_iterations: int = 12
    up_step: float = 0.005
    up_iterations: int = 10
    #: beyond the paper: a step the walker cannot settle after is halved up to this many
    #: times, so the branch goes on instead of stopping (docs)
    step_halvings: int = 3
    #: beyond the paper: where even the smallest step fails, the ring before it is drawn
    #: afresh (the search's next seeds) up to this many times before the branch stops (docs)
    step_redraws: int = 3
    #: ridge 1e-4 keeps neighbouring PEs' gains from cancelling in the composite (docs)
    ring: ring_mod.RingOptions = ring_mod.RingOptions(dt=1e-2, ridge=1e-4)
    #: starts=3: candidates valued from the start state and two perturbed copies (docs)
    search: random_search.RandomSearchConfig = random_search.RandomSearchConfig(starts=3)
    effort_weight: float = 0.01  #: of the reward r = v_hip_x - effort_weight u^2
    margin_span: tuple[float, float] = (-0.3, 0.1)
    margin_step: float = 0.01
    #: the margin grid is clipped to the training incline +- this (None: the whole span)
    margin_window: float | None = 0.1
    margin_refine_points: int = 3  #: inclines per bisection round (2 rounds per end)
    trials: TrialConfig = TrialConfig()
    mfpt: engine.MfptConfig = engine.MfptConfig()
    mfpt_std: float = 0.01  #: std of the MFPT table's i.i.d. slopes around start_incline
    #: the composite: ``pruned`` (beyond the paper: every ring, less those whose removal
    #: crosses more validation terrains) or ``every`` ring (the paper's, Sec. III-C.2)
    composite_choice: str = "pruned"
    #: beyond the paper: where the pruned composite does not cross every validation
    #: terrain, these ring temperatures are tried on them too (control/tempered.py; docs)
    composite_betas: tuple[float, ...] = (1.5, 2.0, 3.0)

    def __post_init__(self) -> None:
        if not all(math.isfinite(b) and b > 0 for b in self.composite_betas):
            raise InputError(f"composite_betas must be finite and > 0, got "
                             f"{self.composite_betas}")
        if self.composite_choice not in ("pruned", "every"):
            raise InputError(f"composite_choice must be 'pruned' or 'every', got "
                             f"{self.composite_choice!r}")
        for name in ("step_halvings", "step_redraws"):
            if getattr(self, name) < 0:
                raise InputError(f"{name} must be 0 or more, got {getattr(self, name)}")

    @staticmethod
    def paper() -> CompassConfig:
        """The paper's protocol where Sec. IV-A states it (``--protocol paper``): 10
        downhill iterations (to -0.15), each candidate valued from the ring's start
        state alone, no step halved, and every ring in the composite; the choices the
        paper leaves open keep their defaults (docs)."""
        base = CompassConfig()
        return dataclasses.replace(base, down_iterations=10,
                                   search=dataclasses.replace(base.search, starts=1),
                                   composite_choice="every", step_halvings=0,
                                   step_redraws=0, composite_betas=())

    @staticmethod
    def quick() -> CompassConfig:
        """A small run for tests and demos (a couple of iterations, few PEs)."""
        return CompassConfig(
            dt=5e-3, down_iterations=2, up_iterations=1,
            ring=ring_mod.RingOptions(dt=5e-3, n_pe=16, samples_per_pe=6, settle_strides=12,
                                      settle_tol=1e-5, ridge=1e-4),
            search=random_search.RandomSearchConfig(horizon_steps=4, adoptions=2,
                                                    max_draws=12),
            margin_span=(-0.12, 0.0), margin_step=0.02, margin_refine_points=7,
            trials=TrialConfig(terrains=3, extreme=-0.06),
            mfpt=engine.MfptConfig(stride_budget=96, step_cap=50, walks_at_once=16,
                                   sigmas=(0.01,), sigma_stride_budget=48),
            composite_choice="every")  # the rule of the reference summary (tests)


class CompassExperiment(engine.Experiment):
    """The compass spec of :class:`~manifold_control.experiments.engine.Experiment`."""

    walker_name, title, config_class = CompassGait.name, "compass gait", CompassConfig
    showcase_figure, showcase_every = "fig2_rough_terrain.png", 0.25
    gif_options = {"fps": 10, "speedup": 3.0}
    projections = ((0, 2, "stance leg: θ_st vs dθ_st"), (1, 3, "swing leg: θ_sw vs dθ_sw"))
    initial_meta = {"branch": "start"}
    #: candidates per search round; validation pieces of the walk terrain
    options = {"batch": "search.batch", "validation_walks": "trials.validation_walks"}

    @staticmethod
    def reward_of(config):
        return rewards.ProgressReward(config.effort_weight)

    def initial_controller(self):
        """The zero policy: the passive walker."""
        return engine.Controller("passive", simulate.ZeroPolicy(1), None,
                                 self.walker.default_state())

    def branches(self):
        cfg = self.config
        return [engine.Branch("down", 1, cfg.down_step, cfg.down_iterations, "shaping down",
                              halvings=cfg.step_halvings, redraws=cfg.step_redraws,
                              meta={"branch": "down"}),
                engine.Branch("up", 2, cfg.up_step, cfg.up_iterations, "shaping up",
                              halvings=cfg.step_halvings, redraws=cfg.step_redraws,
                              meta={"branch": "up"})]

    def learner(self, branch):
        cfg = self.config
        return random_search.make_improve(self.walker, self.reward, config=cfg.search,
                                          dt=cfg.dt, seed=(cfg.seed, branch.seed_id))

    def composite_job(self, comp, start, by_name, chosen):
        incline = self.config.start_incline
        nearest = min((by_name[n] for n in chosen), key=lambda ring: abs(ring.incline - incline))
        return engine.Job(engine.Controller("composite", comp.policy, comp.params,
                                            nearest.start_state), incline, {"iteration": 0})

    def figure_texts(self, res, walk):
        ext = self.config.trials.extreme
        passive = res.measured[0]["margins"]
        rings = [ring for _, ring in res.rings]
        return {
            "showcase": "composite manifold controller on rough terrain "
                        f"(0 to {ext} rad), blind: {walk.outcome}",
            "margins": {"passive": (passive["lower"], passive["upper"])
                        if passive["lower"] is not None else None,
                        "title": "compass gait: 10 s stability margins of every ring"},
            "projected": (rings, [f"{ring.incline:+.3f}" for ring in rings]),
            "kinds": {"round_trip": f"round trip 0 → {ext} → 0",
                      "descent": f"descent 0 → {ext}"}}

    def summary(self, res):
        coverage = engine.coverage(res.measured)
        return {
            "rings": [{**m, "file": f"rings/{m['name']}.npz"} for m in res.measured],
            "coverage": coverage,
            "paper_coverage": [-0.14, 0.0025],
            "covers_paper_range": bool(coverage and coverage[0] <= -0.14
                                       and coverage[1] >= 0.0025),
            "passive_margins": res.measured[0]["margins"],
            "composite": engine.composite_summary(res) | {"rings": len(res.chosen)} | (
                {} if res.candidates is None else {
                    "dropped": [n for n, _ in res.rings if n not in res.chosen],
                    "rule": res.composite.metadata["info"]["choice_rule"],
                    "validation": {k: c["crossed"] for k, c in res.candidates.items()},
                    "validation_terrains": res.candidates[next(iter(res.candidates))]["n"],
                    **_ring_beta(res.composite.metadata["info"])}),
            "rough_terrain_descent_stats": res.trials.get("descent_stats"),
            "branches_stopped": res.stopped}


def _ring_beta(info: dict) -> dict:
    """``summary.json``'s record of the composite's ring temperature: ``ring_beta`` (1:
    eq. 3), and the validation terrains crossed per beta where betas were tried."""
    tried = info.get("ring_beta_validation")
    return {"ring_beta": info.get("ring_beta", 1.0),
            **({} if tried is None else {"ring_beta_validation": tried})}


EXPERIMENT = CompassExperiment
run = CompassExperiment.start
