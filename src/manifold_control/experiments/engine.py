"""One experiment engine for every walker: the paper's protocol, run from a spec.

The protocol (Erez & Smart 2007, Sec. III-IV) is the same for every walker:

1. **Initial ring** (Sec. III-A): a manifold controller fitted along the limit cycle of an
   initial controller (the zero policy, an HZD controller, any policy).
2. **Shaping** (Sec. III-C.1): one or more branches of iterations improve -> relocate the
   manifold onto the new limit cycle (Sec. III-B.3) -> change the incline; the learner
   is the stochastic search (Sec. IV-A) or the pathwise gradient (eqs. 6-7, Sec. IV-B).
3. **Measurement**: every ring's 10 s stability margins (Fig. 4) and its Floquet
   multipliers and criterion J on its own incline.
4. **Composite** (Sec. III-C.2): chosen rings stitched into one controller by their
   normalized Gaussian weights (eq. 3).
5. **Rough terrain**: the composite walks blind over a showcase terrain (Figs. 2-3) and,
   with the initial controller and every ring, over seeded random terrains.
6. **MFPT** (beyond the paper, where a spec states stochastic terrains): the mean first
   passage time of the initial controller, every ring and the composite by Monte Carlo
   on each stated terrain, and against the std of i.i.d. slopes
   (:mod:`manifold_control.analysis.mfpt`).

A spec is a subclass of :class:`Experiment` that fills in the walker, the initial
controller, the learner, the branches, the composite rule, the terrains, the figures'
labels and the summary's keys. Every finished piece is written atomically to the run
directory (:class:`~manifold_control.experiments.rundir.RunDir`) as soon as it is done
and read back on the next run, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import itertools
import math
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from manifold_control import machine, profiling, simulate, walkers
from manifold_control import stochastic_terrain as st
from manifold_control import terrain as terrain_mod
from manifold_control.analysis import mfpt as mfpt_mod
from manifold_control.control import files, manifold
from manifold_control.control import ring as ring_mod
from manifold_control.errors import InputError
from manifold_control.experiments import config as config_mod
from manifold_control.experiments import rundir, walking
from manifold_control.learning import shaping

Named = tuple[str, ring_mod.Ring]
#: the name of the anchor ring (:meth:`Experiment.initial_rings`)
ANCHOR = "anchor"


@dataclass(frozen=True)
class Controller:
    """A named controller ``u = policy(params, x)`` and the state it starts from."""

    name: str
    policy: Any
    params: Any
    x0: Any

    @staticmethod
    def of_ring(name: str, ring: ring_mod.Ring) -> Controller:
        return Controller(name, manifold.action, ring.params, ring.start_state)


@dataclass(frozen=True)
class Branch:
    """One shaping branch: ``iterations`` steps of ``step`` rad from the initial ring (more
    iterations where a step is halved)."""

    name: str  #: names the branch's stop record (``rings/NAME_stopped.json``)
    seed_id: int  #: the learner's seeds of this branch are ``(config.seed, seed_id, k)``
    step: float
    iterations: int
    label: str  #: progress bar
    retries: int = 2  #: see :func:`manifold_control.learning.shaping.shape`
    halvings: int = 0  #: a failed step halved this many times (the same function)
    redraws: int = 0  #: fresh draws of the iteration before a dead end (the same function)
    meta: dict = field(default_factory=dict)  #: written with every ring of the branch


@dataclass(frozen=True)
class Job:
    """A measurement: margins (and Floquet multipliers) of a controller on an incline."""

    controller: Controller
    incline: float
    extra: dict  #: keys written before the measurement's own
    floquet: bool = True


@dataclass(frozen=True)
class MfptConfig:
    """The MFPT phase: Monte Carlo walks until the first failure on fresh stochastic
    terrain, ``walks_at_once`` at a time, stopped after ``stride_budget`` strides per
    controller and terrain (reproducible, unlike a time budget; walks under way count with
    the strides they took). ``stride_budget = 0`` leaves the phase out.

    Few walks at once keep each walk long against the start's transient (a walk cut off
    after a few strides from the cycle would over-weight the cycle's low failure rate).
    """

    stride_budget: int = 2000
    step_cap: int = 1000  #: strides after which a walk stops (outcome ``cap``)
    walks_at_once: int = 32
    seed: int = 0  #: of the terrain draws (the same for every controller)
    sigmas: tuple[float, ...] = (0.005, 0.01, 0.02)  #: the figure's i.i.d. stds (rad)
    sigma_stride_budget: int = 1000  #: per controller and sigma
    #: the rings measured besides the initial one: ``all``, or the composite's ``chosen``
    rings: str = "all"

    def __post_init__(self) -> None:
        if self.rings not in ("all", "chosen"):
            raise InputError(f"mfpt.rings must be 'all' or 'chosen', got {self.rings!r}")


def mfpt_strides(walker: Any, c: Controller, dt: float, cfg: MfptConfig) -> mfpt_mod.Strides:
    """The MFPT phase's stride function of controller ``c``: ``cfg.walks_at_once`` walks
    per compiled batch, one thread."""
    return mfpt_mod.Strides(walker, c.policy, c.params, dt=dt, chunk=cfg.walks_at_once,
                            threads=1)


def mfpt_estimate(strides: mfpt_mod.Strides, x0: Any, model: st.Model, cfg: MfptConfig, *,
                  stride_budget: int, seed: int, start: tuple | None = None) -> dict:
    """The MFPT phase's estimator: Monte Carlo walks of ``cfg``'s batch and step cap on
    ``model``'s draws from ``seed``, until ``stride_budget`` strides have been walked;
    ``start``: the settled start, where the caller has it
    (:func:`manifold_control.analysis.mfpt.estimate`)."""
    return mfpt_mod.estimate(strides, x0, model, method="montecarlo", walks=10**9,
                             step_cap=cfg.step_cap, stride_budget=stride_budget,
                             batch=cfg.walks_at_once, seed=seed, start=start)


@dataclass(frozen=True)
class RoughTrials:
    """The trials' terrains: the paper's rough terrain (:func:`manifold_control.terrain.rough`),
    ``terrains`` of each kind seeded from ``first_seed``, tiles ``min_length`` to
    ``max_length`` long whose inclines are ``step`` apart; a spec's trial configuration
    subclasses it and names the inclines each kind visits from 0 (:meth:`waypoints`)."""

    terrains: int = 30
    first_seed: int = 0
    showcase_seed: int = 0
    step: float = 0.01
    min_length: float = 0.4
    max_length: float = 1.2
    #: validation terrains of each kind, seeded from ``validation_first_seed`` (apart from
    #: the trials' and the showcase's seeds), on which a composite can be chosen
    validation: int = 30
    validation_first_seed: int = 1000
    #: beyond the paper: validation pieces of the MFPT's ``walk`` terrain besides (seeds
    #: from ``validation_first_seed``; :meth:`walk_piece`), ``walk_tiles`` tiles of walk each
    validation_walks: int = 0
    walk_tiles: int = 31
    #: fields that ``trials.json``'s ``terrains`` records besides ``n``, ``first_seed``, ``step``
    INFO: ClassVar[tuple[str, ...]] = ()
    #: settings added after runs were made, whose defaults do what those runs did
    ADDED_AT_DEFAULT: ClassVar[tuple[str, ...]] = ("validation_walks", "walk_tiles")

    def __post_init__(self) -> None:
        if self.validation_walks < 0 or self.walk_tiles < 1:
            raise InputError(f"validation_walks must be 0 or more and walk_tiles 1 or more, "
                             f"got {self.validation_walks} and {self.walk_tiles}")

    def waypoints(self) -> dict[str, tuple[float, ...]]:
        """``{kind: inclines visited in turn from 0}``; the first kind is the showcase's and
        ``trials.json``'s ``stats``, the others' statistics are ``KIND_stats``."""
        raise NotImplementedError

    def terrain(self, seed: int, kind: str | None = None) -> terrain_mod.TileTerrain:
        """The terrain of ``seed`` and ``kind`` (``None``: the first kind)."""
        path = self.waypoints()[kind or next(iter(self.waypoints()))]
        return terrain_mod.rough(seed, start=0.0, extreme=path[0], step=self.step,
                                 # out and back is rough's default path (no waypoints recorded)
                                 waypoints=None if path == (path[0], 0.0) else path,
                                 length_range=(self.min_length, self.max_length))

    def range(self) -> tuple[float, float]:
        """The lowest and highest incline of the terrains."""
        levels = [0.0, *itertools.chain(*self.waypoints().values())]
        return min(levels), max(levels)

    def walk(self, seed: int) -> st.InclineWalk:
        """These terrains' kind made stationary: a random walk of the incline over
        :meth:`range` in the trials' steps and tile lengths (the MFPT's ``walk``)."""
        return st.InclineWalk(*self.range(), self.step, (self.min_length, self.max_length),
                              seed=seed)

    def walk_piece(self, seed: int) -> terrain_mod.TileTerrain:
        """A validation piece of :meth:`walk`'s terrain: from the run-up's 0 to a level
        drawn from the walk's stationary distribution, then ``walk_tiles`` tiles of the
        walk (:func:`manifold_control.terrain.wander`)."""
        lo, hi = self.range()
        return terrain_mod.wander(seed, lo=lo, hi=hi, step=self.step,
                                  length_range=(self.min_length, self.max_length),
                                  n_tiles=self.walk_tiles)

    def info(self) -> dict:
        return {"n": self.terrains, "first_seed": self.first_seed, "step": self.step,
                **{k: getattr(self, k) for k in self.INFO}}


@dataclass
class Result:
    """Everything a run found; :meth:`Experiment.summary` turns it into ``summary.json``."""

    rings: list[Named]  #: the initial ring, then every branch's rings in order
    extra_rings: list[Named]
    measured: list[dict]  #: one per :meth:`Experiment.jobs` entry, in order
    stopped: dict[str, str | None]  #: why each branch stopped early (or None)
    chosen: list[str]
    candidates: dict | None
    composite: files.ControllerFile
    composite_measure: dict
    trials: dict
    mfpt: dict | None = None
    figures: list[str] = field(default_factory=list)


class Experiment(rundir.RunDir):
    """The protocol; a spec sets the class attributes and fills in the hooks."""

    walker_name: ClassVar[str]
    title: ClassVar[str]  #: the walker in the figures' titles
    config_class: ClassVar[type]  #: the spec's configuration (a frozen dataclass)
    #: Fig. 2/3: the showcase walk's figure file, its frame spacing (s), the GIF's options
    showcase_figure: ClassVar[str] = "fig2_rough_terrain.png"
    showcase_every: ClassVar[float] = 0.25
    gif_options: ClassVar[dict] = {}
    #: Fig. 5: (state index, state index, panel title) of the manifold projections
    projections: ClassVar[tuple[tuple[int, int, str], ...]] = ()
    #: written with the initial ring (``rings/NAME.json``)
    initial_meta: ClassVar[dict] = {}
    #: the command line's options of this experiment, ``{option: configuration field}``
    #: (dotted for a nested field; see :meth:`configure`)
    options: ClassVar[dict[str, str]] = {}

    def __init__(self, out: str, config: Any, progress: bool = True,
                 workers: int | None = None):
        # the reward first: a bad setting is refused before anything is written
        self.reward = self.reward_of(config)
        super().__init__(out, config, self.walker_name, progress, workers)
        self.walker = walkers.get(self.walker_name)

    # --- hooks a spec fills in --------------------------------------------------------
    def initial_controller(self) -> Controller:
        """The controller the initial ring is fitted to (the zero policy, HZD, ...)."""
        raise NotImplementedError

    @staticmethod
    def reward_of(config: Any) -> Any:
        """The reward the learner maximizes (built before the run directory is touched)."""
        return None

    @functools.cached_property
    def initial(self) -> Controller:
        return self.initial_controller()

    def fit_ring(self, incline: float, **kwargs: Any) -> ring_mod.Ring:
        """A ring fitted along the initial controller's cycle on ``incline`` (Sec. III-A);
        ``kwargs`` override :func:`~manifold_control.control.ring.build_ring`'s (the
        configuration's ``ring`` options by default)."""
        c = self.initial
        return ring_mod.build_ring(self.walker, c.policy, c.params, c.x0, incline=incline,
                                   seed=self.config.seed,
                                   **{"options": self.config.ring} | kwargs)

    def initial_rings(self) -> tuple[Named, list[Named]]:
        """The initial ring (on ``start_incline``) and the extra rings (walked and measured,
        not shaped): where the configuration sets ``anchor_incline`` (beyond the paper),
        the *anchor*, the initial controller's ring on that incline with the initial
        ring's M, sigma and PE spacing (or ``anchor_pe`` PEs)."""
        cfg = self.config
        name = self.ring_name(self.branches()[0], 0)
        start = self.cached_ring(name, lambda: self.fit_ring(cfg.start_incline),
                                 **self.initial_meta)
        if getattr(cfg, "anchor_incline", None) is None:
            return (name, start), []
        p = start.params
        anchor = self.cached_ring(ANCHOR, lambda: self.fit_ring(
            cfg.anchor_incline, scale=np.asarray(p.scale), sigma=float(p.sigma),
            spacing=ring_mod.manifold_spacing(p) if cfg.anchor_pe is None else None,
            options=(cfg.ring if cfg.anchor_pe is None
                     else dataclasses.replace(cfg.ring, n_pe=cfg.anchor_pe))), role="anchor")
        return (name, start), [(ANCHOR, anchor)]

    def branches(self) -> list[Branch]:
        raise NotImplementedError

    def ring_name(self, branch: Branch, k: int) -> str:
        """The file name of iteration ``k`` of a branch (0: the initial ring)."""
        return "ring_start" if k == 0 else f"ring_{branch.name}_{k:02d}"

    def learner(self, branch: Branch) -> shaping.Improve:
        raise NotImplementedError

    def margin_options(self, incline: float) -> dict:
        """The margin test's options, from the configuration's ``margin_span``,
        ``margin_step``, ``margin_refine_points`` and, where it has them,
        ``margin_refine_rounds`` and ``margin_window`` (the span clipped to the incline
        +- this)."""
        cfg = self.config
        span, window = cfg.margin_span, getattr(cfg, "margin_window", None)
        if window is not None:
            span = (max(span[0], incline - window), min(span[1], incline + window))
        rounds = getattr(cfg, "margin_refine_rounds", None)
        return ({"span": span, "step": cfg.margin_step, "refine_points": cfg.margin_refine_points}
                | ({} if rounds is None else {"refine_rounds": rounds}))

    def baseline_job(self) -> Job | None:
        """The initial controller's measurement, first in :attr:`Result.measured` (None:
        not measured)."""
        return None

    def job_keys(self, role: str) -> dict:
        """Keys added to the measurement of a ring (``role`` ``ring``) or an extra ring
        (``anchor``)."""
        return {}

    def jobs(self, rings: list[Named], extra: list[Named]) -> list[Job]:
        """Every measurement, in the order of :attr:`Result.measured`: the baseline's (if
        any), every ring's with its iteration, the extra rings'."""
        base = self.baseline_job()
        return ([base] if base else []) + [
            Job(Controller.of_ring(name, ring), ring.incline,
                {"iteration": ring.iteration if role == "ring" else None} | self.job_keys(role))
            for role, named in (("ring", rings), ("anchor", extra)) for name, ring in named]

    def choose(self, rings: list[Named], extra: list[Named], measured: list[dict]
               ) -> tuple[list[str], str, dict | None]:
        """(names of the composite's rings, the rule in words, candidates' tests or None).

        By default every ring, as in the paper's compass experiment; with a configuration's
        ``composite_rings``, the rings whose margins together cover most of the trials'
        incline range (:func:`choose_composite`); with an anchor, the anchor and the ring
        whose composite with it crosses the most validation terrains
        (:meth:`best_partner`; the trials' ``validation`` terrains from
        ``validation_first_seed``, among the last ``partner_candidates`` rings)."""
        cfg, t = self.config, self.config.trials
        if extra:
            n = cfg.partner_candidates
            grounds = [t.terrain(t.validation_first_seed + i) for i in range(t.validation)]
            partner, tested = self.best_partner(extra[0], rings if n is None else rings[-n:],
                                                grounds, t.validation_first_seed)
            return (sorted([ANCHOR, partner]),
                    "the anchor (HZD on the terrain's lowest incline) and the iteration whose "
                    "composite with it crosses the most validation terrains (ties: the later "
                    "iteration)", tested)
        size = getattr(cfg, "composite_rings", None)
        choice = getattr(cfg, "composite_choice", "every" if size is None else "cover")
        if choice == "every":
            return [name for name, _ in rings], "every ring (Sec. III-C.2)", None
        first = len(measured) - len(rings) - len(extra)  # the baseline's measurement, if any
        ring_measured = measured[first:first + len(rings)]
        if choice == "pruned":
            chosen, tested = self.validated_rings(rings, ring_measured, None)
            return (chosen, "pruned on the validation terrains: from every ring, the ring "
                            "whose removal crosses the most of them is dropped, while that "
                            "crosses more (ties: the wider margins together, then the later "
                            "iterations)", tested)
        if choice == "validated":
            chosen, tested = self.validated_rings(rings, ring_measured, size)
            return (chosen, "greedy on the validation terrains: the ring that crosses the "
                            f"most, then, up to {size} rings, the ring whose addition crosses "
                            "more (ties: the wider margins together, then the later "
                            "iterations)", tested)
        return (choose_composite(ring_measured, *self.trial_range(), size),
                "the rings whose 10 s margins together cover most of the rough terrain's "
                "incline range", None)

    def validated_rings(self, rings: list[Named], measured: list[dict], size: int | None
                        ) -> tuple[list[str], dict]:
        """The composite's rings chosen on the validation terrains (beyond the paper): each
        candidate set's composite walks blind over the trials' ``validation`` terrains of
        every kind (seeds from ``validation_first_seed``; none is a trial terrain), and
        the sets are searched by :func:`choose_greedy` (``size`` rings at most, from the
        rings that walk on their own incline) or, with ``size`` None, by
        :func:`choose_pruned` (from every ring). A set that would replace another is
        walked until it cannot cross more (:func:`walking.walk_until_failures`, the other's
        failures first): the choice is that of every set walked in full, at a fraction of
        the walks. Returns the chosen names and every tested set's walks, by label (``a+b``
        for a grown set, ``all-a-b`` for a pruned one; ``crossed`` None where stopped),
        each cached in ``measurements/validation/LABEL.json``."""
        t = self.config.trials
        grounds = self.validation_grounds()
        names = [name for name, _ in rings]
        by_name = dict(rings)
        margins = {m["name"]: m["margins"] for m in measured}

        def label(combo: tuple[str, ...]) -> str:
            if size is not None:
                return "+".join(combo)
            return "-".join(["all", *(n for n in names if n not in combo)])

        def walk(combo: tuple[str, ...], parent: dict | None) -> dict:
            # a set matters only if it crosses more than its parent: its walks stop once
            # it cannot, the parent's failures walked first (the likeliest to fail again)
            bound = {} if parent is None else {
                "most_failures": len(grounds) - parent["crossed"] - 1,
                "first": tuple(parent.get("failed", ()))}
            return self.walk_composite([(n, by_name[n]) for n in combo], grounds,
                                       t.validation_first_seed, **bound
                                       ) | {"rings": list(combo)}

        def score(combos: list[tuple[str, ...]], parent: tuple[str, ...] | None
                  ) -> list[tuple | None]:
            base = None if parent is None else tested[label(parent)]
            with self.bar(len(combos), f"composite: {len(combos[0])}-ring candidates") as bar:
                done = self.map(lambda c: self.cached_json(
                    os.path.join("measurements", "validation", f"{label(c)}.json"),
                    lambda: walk(c, base)), combos, bar)
            for combo, res in zip(combos, done, strict=True):
                tested[label(combo)] = res
            return [None if res["crossed"] is None else
                    (res["crossed"],
                     round(_union((margins[n]["lower"], margins[n]["upper"]) for n in combo
                                  if margins[n]["lower"] is not None), 12),
                     sum(by_name[n].iteration for n in combo))
                    for combo, res in zip(combos, done, strict=True)]

        tested: dict[str, dict] = {}
        if size is None:
            return sorted(choose_pruned(names, score, len(grounds))), tested
        usable = [n for n in names if margins[n]["lower"] is not None]
        return sorted(choose_greedy(usable, score, size, len(grounds))), tested

    def validation_grounds(self) -> list[terrain_mod.TileTerrain]:
        """The trials' ``validation`` terrains of every kind, then ``validation_walks``
        pieces of the MFPT's ``walk`` terrain (:meth:`RoughTrials.walk_piece`), seeded from
        ``validation_first_seed`` (none is a trial terrain or an MFPT draw)."""
        t = self.config.trials
        return ([t.terrain(t.validation_first_seed + i, kind)
                 for kind in t.waypoints() for i in range(t.validation)]
                + [t.walk_piece(t.validation_first_seed + i) for i in range(t.validation_walks)])

    def ring_beta(self, chosen: list[str], candidates: dict | None, by_name: dict
                  ) -> tuple[float, dict | None]:
        """The composite's ring temperature (beyond the paper;
        :mod:`~manifold_control.control.tempered`): 1, eq. 3 itself, unless the
        configuration's ``composite_betas`` lists others and the composite chosen on the
        validation terrains does not cross them all; then each listed beta walks the same
        terrains, and the one that crosses the most is taken where it crosses more than
        beta = 1 (ties: the smaller beta). Returns beta and the terrains crossed per beta
        tried (None when none was), each walk cached in
        ``measurements/validation/LABEL@beta=B.json``."""
        betas = getattr(self.config, "composite_betas", ())
        if not betas or candidates is None or len(chosen) < 2:
            return 1.0, None
        label, base = next((k, c) for k, c in candidates.items()
                           if sorted(c["rings"]) == sorted(chosen))
        if base["crossed"] >= base["n"]:
            return 1.0, None
        grounds = self.validation_grounds()
        rings = [(n, by_name[n]) for n in sorted(chosen)]
        first = self.config.trials.validation_first_seed
        with self.bar(len(betas), "composite: ring temperature") as bar:
            done = self.map(lambda b: self.cached_json(
                os.path.join("measurements", "validation", f"{label}@beta={b:g}.json"),
                lambda: self.walk_composite(rings, grounds, first, beta=b)), betas, bar)
        crossed = {1.0: base["crossed"]} | {b: r["crossed"] for b, r in zip(betas, done,
                                                                          strict=True)}
        return choose_beta(crossed), {f"{b:g}": c for b, c in crossed.items()}

    def composite_job(self, comp: Controller, start: ring_mod.Ring, by_name: dict,
                      chosen: list[str]) -> Job:
        raise NotImplementedError

    def baseline(self) -> Controller:
        """The initial controller (the passive walker, HZD) as walked in the trials."""
        return self.initial

    def baseline_alias(self, singles: list[Named]) -> str | None:
        """The initial ring when it *is* the baseline exactly, or None: the zero policy's
        ring has all gains zero, so its walks are the baseline's (and cost no second
        compilation)."""
        name, ring = singles[0]
        zero = (isinstance(self.initial.policy, simulate.ZeroPolicy)
                and not np.any(np.asarray(ring.params.gains)))
        return name if zero else None

    def showcase(self) -> terrain_mod.TileTerrain:
        """The showcase terrain (Figs. 2-3): the trials' first kind, ``showcase_seed``."""
        return self.config.trials.terrain(self.config.trials.showcase_seed)

    @classmethod
    def trial_terrains(cls, config: Any) -> dict[str, list[terrain_mod.TileTerrain]]:
        """``{kind: terrains}`` of a configuration's :class:`RoughTrials` (a class method:
        the RL baseline walks the same terrains)."""
        t = config.trials
        return {kind: [t.terrain(t.first_seed + i, kind) for i in range(t.terrains)]
                for kind in t.waypoints()}

    def terrains_info(self) -> dict:
        return self.config.trials.info()

    def trial_range(self) -> tuple[float, float]:
        """The lowest and highest incline of the trial terrains."""
        return self.config.trials.range()

    def mfpt_terrains(self) -> dict[str, st.Model]:
        """``{label: stochastic terrain}`` of the MFPT tables: ``iid`` slopes
        N(``start_incline``, ``mfpt_std``^2), and ``walk``, the trials' kind of terrain made
        stationary (a random walk of the incline over :meth:`trial_range` in the trials'
        steps and tile lengths)."""
        cfg = self.config
        return {"iid": st.IidSlopes(cfg.start_incline, cfg.mfpt_std, seed=cfg.mfpt.seed),
                "walk": cfg.trials.walk(cfg.mfpt.seed)}

    def mfpt_sigma_mean(self) -> float | None:
        """Mean incline of the MFPT-against-sigma figure's i.i.d. slopes (None: no figure)."""
        return self.config.start_incline

    def margin_label(self, measured: dict) -> str:
        """A measurement's label on the margins figure (Fig. 4)."""
        return measured["name"].replace("ring_", "")

    def figure_texts(self, res: Result, walk: walking.WalkResult) -> dict:
        """Titles and labels: ``showcase``, ``margins`` (kwargs of ``margins_plot``),
        ``projected`` (rings, labels) and, to replace the engine's, ``kinds``
        ({kind: label})."""
        raise NotImplementedError

    @classmethod
    def configure(cls, config: Any, **given: Any) -> Any:
        """Apply the command line's options of this experiment (:attr:`options`) to
        ``config``; ``anchor`` (a flag) sets ``anchor_incline`` to the trials' lowest
        incline."""
        for key, value in given.items():
            if key == "anchor":
                value = config.trials.range()[0]
            *outer, last = cls.options[key].split(".")
            config = _replace_nested(config, outer, last, value)
        return config

    @classmethod
    def start(cls, out: str, config: Any = None, *, progress: bool = True,
              workers: int | None = None) -> dict:
        """Run (or resume) the whole experiment into directory ``out`` (``config``: the
        default configuration if None); returns the summary. ``workers``: threads for
        independent pieces (shaping branches, margins, candidates, trials; ``None``: one
        per core); the result does not depend on it."""
        return cls(out, cls.config_class() if config is None else config, progress,
                   workers).run()

    def summary(self, res: Result) -> dict:
        """The spec's keys of ``summary.json`` (the engine adds the common ones)."""
        raise NotImplementedError

    # --- the protocol -----------------------------------------------------------------
    def run(self) -> dict:
        """Run (or resume) the whole experiment; returns the summary. The run directory's
        lock is released when it returns or fails."""
        with self:
            return self._run()

    def _run(self) -> dict:
        t_start = time.perf_counter()
        compiled_before = profiling.counter().snapshot()
        self.log("run started")
        with self.timed("initial_ring"):
            start, extra = self.initial_rings()
        with self.timed("shaping"):
            shaped = self.map(lambda b: self._shape(start, b), self.branches())
        rings = [start] + [nr for named, _ in shaped for nr in named]
        stopped = {b.name: why for b, (_, why) in zip(self.branches(), shaped, strict=True)}
        with self.timed("measure"):
            jobs = self.jobs(rings, extra)
            with self.bar(len(jobs), "margins, Floquet, J") as bar:
                measured = self.map(self.measure, jobs, bar)
        with self.timed("composite"):
            chosen, rule, candidates = self.choose(rings, extra, measured)
            by_name = dict(rings + extra)
            comp, comp_start = self._compose(chosen, rule, by_name,
                                             *self.ring_beta(chosen, candidates, by_name))
            comp_ctrl = Controller("composite", *files.policy_of(comp),
                                   comp_start.start_state)
            comp_measure = self.measure(self.composite_job(comp_ctrl, comp_start, by_name,
                                                              chosen))
        with self.timed("rough_terrain"):
            trials, walk = self._trials(rings + extra, comp_ctrl)
        with self.timed("mfpt"):
            mfpt_data = self._mfpt(rings + extra, comp_ctrl, chosen)
        res = Result(rings, extra, measured, stopped, chosen, candidates, comp, comp_measure,
                     trials, mfpt_data)
        with self.timed("figures"):
            res.figures = self._figures(res, comp_ctrl, walk)
        summary = {"experiment": self.walker_name, "config": config_mod.to_dict(self.config),
                   **self.summary(res),
                   "rough_terrain": trials["showcase"], "rough_terrain_stats": trials["stats"],
                   **({"mfpt": mfpt_data} if mfpt_data else {}),
                   "figures": res.figures, "platform": machine.describe(),
                   "wall_s": self.wall_s(time.perf_counter() - t_start)}
        terrain_mod.write_json_atomic(self.path("summary.json"), summary)
        self._write_profile(profiling.counter().snapshot() - compiled_before,
                            time.perf_counter() - t_start)
        from manifold_control.viz import report

        report.write_report(self.out)
        self.log("run finished")
        return summary

    def _write_profile(self, total: profiling.Profile, wall_s: float) -> None:
        """``profile.json``: this part's compilation and wall time, per phase and in all."""
        phases = {name: prof.as_dict(self.phase_s.get(name, 0.0))
                  for name, prof in self.phase_profile.items()}
        terrain_mod.write_json_atomic(self.path(rundir.PROFILE), {
            "schema": 1, "phases": phases, "total": total.as_dict(wall_s)})

    def cached_ring(self, name: str, build, **meta: Any) -> ring_mod.Ring:
        """``rings/NAME.npz`` of a previous run, or ``build()`` saved there."""
        ring = self.load_ring(name)
        if ring is None:
            ring = build()
            self.save_ring(name, ring, **meta)
        return ring

    def measure(self, job: Job) -> dict:
        """``measurements/NAME.json``: the margins (and Floquet multipliers, J) of a job."""
        c = job.controller
        return self.cached_json(os.path.join("measurements", f"{c.name}.json"), lambda: {
            "name": c.name, **job.extra,
            **rundir.measure(self.walker, c.policy, c.params, c.x0, incline=job.incline,
                             dt=self.config.dt, floquet=job.floquet,
                             **self.margin_options(job.incline))})

    def walk_composite(self, rings: list[Named], grounds: list[terrain_mod.TileTerrain],
                       first_seed: int, beta: float = 1.0, *,
                       most_failures: int | None = None, first: tuple[int, ...] = ()
                       ) -> dict:
        """The composite of ``rings`` (their files; ring temperature ``beta``) walking blind
        over ``grounds`` from the start state of its ring trained nearest incline 0:
        :func:`walking.walk_many`'s statistics, ``crossed`` (the successes) and the
        terrains' ``first_seed``. With ``most_failures``, the walks of
        :func:`walking.walk_until_failures` (``first`` walked first), stopped once more than
        that many failed: then ``crossed`` is None (it is at most ``n - most_failures - 1``)
        and ``complete`` False."""
        comp = files.compose([files.load_controller(self.path("rings", f"{n}.npz"))
                              for n, _ in rings])
        start = min((r for _, r in rings), key=lambda r: abs(r.incline)).start_state
        policy = files.policy_of(comp, beta)
        if most_failures is None:
            stats = walking.walk_many(self.walker, *policy, start, grounds, dt=self.config.dt)
        else:
            stats = walking.walk_until_failures(self.walker, *policy, start, grounds,
                                                dt=self.config.dt, most_failures=most_failures,
                                                first=first)
        crossed = stats["outcomes"].get("success", 0) if stats.get("complete", True) else None
        return {**stats, "crossed": crossed, "first_seed": first_seed}

    def best_partner(self, anchor: Named, candidates: list[Named],
                     grounds: list[terrain_mod.TileTerrain], first_seed: int
                     ) -> tuple[str, dict]:
        """The ring composed with ``anchor``, and every candidate's test.

        Each candidate composite (the anchor plus one candidate) walks blind over the
        validation terrains ``grounds`` (none is a trial terrain); the one that crosses
        the most wins, ties going to the later iteration. Each candidate's result is
        cached in ``measurements/partners/``.
        """
        with self.bar(len(candidates), "composite candidates") as bar:
            done = self.map(lambda nr: self.cached_json(
                os.path.join("measurements", "partners", f"{nr[0]}.json"),
                lambda: self.walk_composite([anchor, nr], grounds, first_seed)),
                candidates, bar)
        tested = {name: res for (name, _), res in zip(candidates, done, strict=True)}
        best = max(candidates, key=lambda nr: (tested[nr[0]]["crossed"], nr[1].iteration))
        return best[0], tested

    def _shape(self, start: Named, b: Branch) -> tuple[list[Named], str | None]:
        inclines = [start[1].incline + b.step * k for k in range(1, b.iterations + 1)]
        load_stop, save_stop = self.stop_record(b.name)
        with self.bar(b.iterations, b.label) as bar:
            result = shaping.shape(
                self.walker, start[1], inclines, self.learner(b), options=self.config.ring,
                load=lambda k: self.load_ring(self.ring_name(b, k)),
                save=lambda k, r: self.save_ring(self.ring_name(b, k), r, **b.meta),
                progress=bar, retries=b.retries, halvings=b.halvings, redraws=b.redraws,
                load_stop=load_stop, save_stop=save_stop)
        if result.stopped:
            self.log(f"branch {b.name} stopped: {result.stopped}")
        return ([(self.ring_name(b, k), r) for k, r in enumerate(result.rings) if k > 0],
                result.stopped)

    def _compose(self, chosen: list[str], rule: str, by_name: dict, beta: float = 1.0,
                 beta_crossed: dict | None = None
                 ) -> tuple[files.ControllerFile, ring_mod.Ring]:
        """``composite.npz`` (Sec. III-C.2; ring temperature ``beta``, recorded with the
        validation terrains crossed per beta tried), started from the state of the chosen
        ring trained nearest incline 0 (the flat run-up of every terrain)."""
        comp = files.compose([files.load_controller(self.path("rings", f"{n}.npz"))
                              for n in chosen])
        start = min((by_name[n] for n in chosen), key=lambda ring: abs(ring.incline))
        comp = files.save_controller(
            self.path("composite.npz"), comp.params, walker=self.walker_name,
            kind="composite", rings=comp.rings, ring_id=comp.ring_id,
            info={"start_state": [float(v) for v in start.start_state],
                  "incline": start.incline, "chosen": chosen, "choice_rule": rule,
                  "start_state_rule": "start state of the chosen ring trained nearest "
                                      "incline 0 (the flat run-up)",
                  **({} if beta == 1.0 else {"ring_beta": beta}),
                  **({} if beta_crossed is None else {"ring_beta_validation": beta_crossed})})
        return comp, start

    def _trials(self, singles: list[Named], comp: Controller
                ) -> tuple[dict, walking.WalkResult | None]:
        """The showcase walk and the statistics over the random terrains; returns
        (trials, showcase walk or None when the trials were loaded from a previous run)."""
        path = self.path("trials.json")
        if os.path.exists(path):
            return config_mod.load_json(path), None
        cfg = self.config
        showcase = self.showcase()
        terrain_mod.save(self.path("rough_terrain.json"), showcase)
        walk = walking.walk(self.walker, comp.policy, comp.params, comp.x0, showcase,
                            dt=cfg.dt, name="composite")
        grounds = self.trial_terrains(self.config)
        # every kind padded alike: one compiled program per controller shape
        width = max(int(g.to_arrays().xs.shape[-1]) for kinds in grounds.values() for g in kinds)
        base, alias = self.baseline(), self.baseline_alias(singles)
        controllers = [comp] + ([] if alias else [base]) + [
            Controller.of_ring(name, ring) for name, ring in singles]
        jobs = [(kind, c) for c in controllers for kind in grounds]
        with self.bar(len(jobs), "rough-terrain trials") as bar:
            done = self.map(lambda job: walking.walk_many(
                self.walker, job[1].policy, job[1].params, job[1].x0, grounds[job[0]],
                dt=cfg.dt, breakpoints=width), jobs, bar)
        results = {(kind, c.name): r for (kind, c), r in zip(jobs, done, strict=True)}
        data = {"showcase": {"seed": cfg.trials.showcase_seed, **walk.summary()},
                "terrains": self.terrains_info()}
        for i, kind in enumerate(grounds):
            stats = {"composite": results[kind, "composite"],
                     base.name: results[kind, alias or base.name]}
            stats |= {name: results[kind, name] for name, _ in singles}
            data["stats" if i == 0 else f"{kind}_stats"] = stats
        terrain_mod.write_json_atomic(path, data)
        return data, walk

    def _mfpt(self, singles: list[Named], comp: Controller, chosen: list[str]
              ) -> dict | None:
        """``summary.json``'s ``mfpt``: the MFPT by Monte Carlo of the initial controller,
        every ring and the composite on every terrain of :meth:`mfpt_terrains`; per
        terrain the best single ring (highest MFPT, ties to the higher lower bound) and
        where the composite ranks; and against sigma (the figure) for the initial
        controller, the initial ring, the first terrain's best single ring and the
        composite (``mfpt.rings = "chosen"``: only the initial ring and the composite's
        rings). Each walk starts from the controller's cycle on the terrain's mean
        incline, found from the start state of the ring (for the composite: of its chosen
        ring trained nearest that incline). Each estimate is cached in
        ``measurements/mfpt/``."""
        cfg = getattr(self.config, "mfpt", None)
        models = {} if cfg is None or cfg.stride_budget <= 0 else self.mfpt_terrains()
        if not models:
            return None
        base, alias = self.baseline(), self.baseline_alias(singles)
        if cfg.rings == "chosen":
            singles = [nr for k, nr in enumerate(singles) if k == 0 or nr[0] in chosen]
        everyone = {c.name: c for c in [base] + [Controller.of_ring(*nr) for nr in singles]
                    + [comp]}
        if alias:  # the baseline's walks are the alias ring's
            del everyone[base.name]

        parts = [ring for name, ring in singles if name in chosen]
        starts: dict[tuple[str, float], tuple[np.ndarray, bool]] = {}
        locks: collections.defaultdict = collections.defaultdict(threading.Lock)

        def settled(name: str, strides: mfpt_mod.Strides, x0: Any, incline: float) -> tuple:
            """The controller's start settled on ``incline``, once for all its terrains of
            that mean (the settling strides run in the walks' compiled program)."""
            with locks[name, incline]:
                if (name, incline) not in starts:
                    starts[name, incline] = mfpt_mod.settled(strides, x0, incline)
            return starts[name, incline]

        def estimate(job: tuple) -> dict:
            label, model, name, budget = job
            c = everyone[name]
            incline = mfpt_mod.start_incline(model)
            x0 = c.x0 if name != comp.name else min(
                parts, key=lambda ring: abs(ring.incline - incline)).start_state
            strides = mfpt_strides(self.walker, c, self.config.dt, cfg)
            rule = mfpt_mod.start_rule(model, "montecarlo")
            return self.cached_json(os.path.join("measurements", "mfpt", f"{label}_{name}.json"),
                                    lambda: mfpt_estimate(
                                        strides, x0, model, cfg, stride_budget=budget,
                                        seed=cfg.seed,
                                        start=settled(name, strides, x0, incline)),
                                    current=lambda d: d.get("start", "mean") == rule)

        def run(jobs: list[tuple], desc: str) -> dict:
            """Every job's estimate, less its timings (``summary.json`` holds results only:
            the same seed gives the same summary; the cached files keep them)."""
            with self.bar(len(jobs), desc) as bar:
                rows = self.map(estimate, jobs, bar)
            return {(j[0], j[2]): {k: v for k, v in r.items() if k not in ("wall_s", "total_s")}
                    for j, r in zip(jobs, rows, strict=True)}

        done = run([(label, m, name, cfg.stride_budget) for label, m in models.items()
                    for name in everyone], "MFPT")

        def rank_key(label: str, name: str) -> tuple[float, float]:
            r = done[label, name]  # no fall seen: MFPT infinite (None in JSON)
            return (math.inf if r["mfpt"] is None else r["mfpt"], r["ci_low"] or 0.0)

        tables = {}
        for label, model in models.items():
            best = max((name for name, _ in singles), key=lambda n: rank_key(label, n))
            others = [n for n in everyone if n != comp.name]
            row = done[label, comp.name]
            tables[label] = {
                "terrain": model.to_json(), "method": "montecarlo",
                "rows": {name: done[label, name] for name in everyone},
                "best_single": best,
                "composite_rank": 1 + sum(rank_key(label, n) > rank_key(label, comp.name)
                                          for n in others),
                "composite_above_every_interval": all(
                    (row["ci_low"] or 0.0) > (math.inf if done[label, n]["ci_high"] is None
                                             else done[label, n]["ci_high"]) for n in others)}
        out = {"config": config_mod.to_dict(cfg), "controllers": list(everyone),
               "aliases": {base.name: alias} if alias else {},
               "best_single_rule": "highest MFPT on the terrain, ties to the higher lower "
                                   "bound", "terrains": tables}
        mean = self.mfpt_sigma_mean()
        if mean is not None and cfg.sigmas:
            first = tables[next(iter(models))]["best_single"]
            names = list(dict.fromkeys([alias or base.name, singles[0][0], first, comp.name]))
            sig = {f"iid_sigma_{s:g}": st.IidSlopes(mean, s, seed=cfg.seed) for s in cfg.sigmas}
            done |= run([(label, m, name, cfg.sigma_stride_budget) for label, m in sig.items()
                         for name in names], "MFPT against sigma")
            out["sigma"] = {"mean": mean, "sigmas": list(cfg.sigmas), "method": "montecarlo",
                            "rows": {name: [done[label, name] for label in sig]
                                     for name in names}}
        return out

    def _figures(self, res: Result, comp: Controller, walk: walking.WalkResult | None
                 ) -> list[str]:
        from manifold_control.viz import animate, figures

        if walk is None:
            walk = walking.walk(self.walker, comp.policy, comp.params, comp.x0,
                                terrain_mod.load(self.path("rough_terrain.json")),
                                dt=self.config.dt, name="composite")
        trials = res.trials
        text = {"kinds": {kind: kind for kind in self.config.trials.waypoints()},
                "success": f"{self.title}: success over {trials['terrains']['n']} random "
                           "rough terrains"} | self.figure_texts(res, walk)
        entries = [{"label": self.margin_label(m), "incline": m["incline"],
                    "lower": m["margins"]["lower"], "upper": m["margins"]["upper"]}
                   for m in res.measured]
        rings, labels = text["projected"]
        names = list(trials["stats"])
        kinds = {label: trials["stats" if i == 0 else f"{kind}_stats"]
                 for i, (kind, label) in enumerate(text["kinds"].items())}
        out = [
            figures.walk_overlay(walk, self.path(self.showcase_figure),
                                 every=self.showcase_every, title=text["showcase"]),
            animate.walk_gif(walk, self.path("rough_terrain.gif"), **self.gif_options),
            figures.margins_plot(entries, self.path("fig4_margins.png"),
                                 **text["margins"]),
            figures.manifold_projections(rings, list(self.projections),
                                         self.path("fig5_manifolds.png"), labels),
            figures.success_rates(names, {label: [stats[n]["success_rate"] for n in names]
                                          for label, stats in kinds.items()},
                                  self.path("rough_success.png"), title=text["success"]),
        ]
        if res.mfpt and "sigma" in res.mfpt:
            from manifold_control.viz import mfpt as mfpt_fig

            labels = {ring: f"{base} (= {ring})" for base, ring in res.mfpt["aliases"].items()}
            out.append(mfpt_fig.mfpt_vs_sigma(
                res.mfpt["sigma"], self.path("mfpt_sigma.png"), labels=labels,
                title=f"{self.walker_name}: MFPT on i.i.d. slopes around "
                      f"{res.mfpt['sigma']['mean']} rad (Monte Carlo, 95% intervals)"))
        return [os.path.basename(p) for p in out]


def _replace_nested(config: Any, outer: list[str], last: str, value: Any) -> Any:
    """``config`` with the field ``outer[0]. ... .last`` replaced by ``value``."""
    if not outer:
        return dataclasses.replace(config, **{last: value})
    inner = getattr(config, outer[0])
    return dataclasses.replace(config, **{outer[0]: _replace_nested(inner, outer[1:], last,
                                                                      value)})


def composite_summary(res: Result) -> dict:
    """The composite's PE count, margins and Floquet multipliers (``summary.json``)."""
    return {"n_pe": int(res.composite.params.centers.shape[0]),
            "margins": res.composite_measure["margins"],
            "multipliers": res.composite_measure.get("multipliers")}


def _union(intervals: Any, lo: float = -np.inf, hi: float = np.inf) -> float:
    """The length of the union of ``[a, b]`` intervals inside ``[lo, hi]``."""
    total, end = 0.0, -np.inf
    for a, b in sorted((max(a, lo), min(b, hi)) for a, b in intervals):
        if b <= a:
            continue
        a = max(a, end)
        if b > a:
            total += b - a
            end = b
    return total


def _climb(start: tuple[str, ...], moves: Any, score: Any, perfect: float) -> list[str]:
    """Hill climbing over name sets: from ``start`` (its score unknown when empty), take
    the best-scoring set of ``moves(current)`` while it raises the score's first entry,
    until no move is left or a first entry of ``perfect``.

    ``score(sets, parent)`` scores the sets that would replace ``parent`` (the current set;
    None when it has no score yet). It may return None for a set whose first entry it has
    shown to be no higher than the parent's: such a set can never be taken, so the climb
    is the same as with every set scored in full."""
    chosen, best = start, (score([start], None)[0] if start else None)
    while best is None or best[0] < perfect:
        combos = moves(chosen)
        if not combos:
            break
        scored = [(s, c) for s, c in zip(score(combos, None if best is None else chosen), combos,
                                         strict=True) if s is not None]
        if not scored:
            break
        top_score, top = max(scored)
        if best is not None and top_score[0] <= best[0]:
            break
        chosen, best = top, top_score
    return list(chosen)


def choose_greedy(names: list[str], score: Any, size: int, perfect: float
                  ) -> list[str]:
    """Forward selection of at most ``size`` of ``names``.

    ``score(sets, parent)`` gives a comparable score per candidate set (a tuple whose
    first entry is what a set must raise to grow, for example the terrains it crosses; or
    None, see :func:`_climb`); the set starts as the best single name, and grows by the
    name whose addition scores highest, as long as that raises the first entry, until
    ``size`` names or a first entry of ``perfect``.
    """
    return _climb((), lambda c: [c + (n,) for n in names if n not in c]
                  if len(c) < size else [], score, perfect)


def choose_pruned(names: list[str], score: Any, perfect: float) -> list[str]:
    """Backward elimination from every one of ``names``: ``score`` as in
    :func:`choose_greedy`; the name whose removal scores highest is dropped as long as
    that raises the first entry, until one name is left or a first entry of ``perfect``.
    """
    return _climb(tuple(names), lambda c: [tuple(x for x in c if x != n) for n in c]
                  if len(c) > 1 else [], score, perfect)


def choose_beta(crossed: dict[float, int]) -> float:
    """The ring temperature that crosses the most terrains (``{beta: crossed}``, with
    beta = 1 among them); beta = 1 (eq. 3) unless another crosses more; ties between
    the others go to the smaller."""
    return max(sorted(crossed), key=lambda b: (crossed[b], b == 1.0, -b))


def choose_composite(measured: list[dict], low: float, high: float, size: int) -> list[str]:
    """The ``size`` rings whose margins together cover most of ``[low, high]``.

    Score of a set: the length of the union of its rings' ``[lower, upper]`` intervals
    inside ``[low, high]``; ties go to the longest union overall, then to the later
    iterations. Rings that fail on their own incline are never chosen.
    """
    usable = [m for m in measured if m["margins"]["lower"] is not None]
    if not usable:
        return []
    size = min(size, len(usable))

    def score(combo):
        iv = [(m["margins"]["lower"], m["margins"]["upper"]) for m in combo]
        return (round(_union(iv, low, high), 12), round(_union(iv), 12),
                sum(m["iteration"] for m in combo))

    best = max(itertools.combinations(usable, size), key=score)
    return sorted(m["name"] for m in best)


def coverage(measured: list[dict]) -> list[float] | None:
    """``[lowest lower margin, highest upper margin]`` over measurements (None if none)."""
    lowers = [m["margins"]["lower"] for m in measured if m["margins"]["lower"] is not None]
    uppers = [m["margins"]["upper"] for m in measured if m["margins"]["upper"] is not None]
    return [min(lowers), max(uppers)] if lowers else None
