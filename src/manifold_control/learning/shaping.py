"""The shaping loop (Sec. III-C.1): improve -> relocate the manifold -> change the task.

Generic over walkers and learners: a learner is a function
``improve(ring, incline, iteration) -> (gains, report)`` that proposes new gains for a
ring on the new incline (random search for the compass gait, the pathwise gradient for
RABBIT). After each improvement the manifold is relocated onto the new limit cycle on
that incline (:func:`manifold_control.control.ring.relocate`).

Each finished ring is handed to ``save`` at once, and ``load`` is asked first for every
iteration, so an interrupted run resumes where it stopped; every iteration draws its
randomness from its own seed, so a resumed run reaches the same rings. A stochastic
learner may also take ``draw=d`` (d = 1, 2, ...): the d-th fresh draw of an iteration,
asked for only when the branch goes back (``redraws``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import jax.numpy as jnp
import numpy as np

from manifold_control.control import ring as ring_mod
from manifold_control.walkers import base

Improve = Callable[[ring_mod.Ring, float, int], tuple[Any, dict]]


@dataclass
class Branch:
    """The rings of one shaping branch, in order (``rings[0]`` is the starting ring)."""

    rings: list[ring_mod.Ring]
    stopped: str | None = None  #: why the branch ended early, if it did
    reports: list[dict] = field(default_factory=list)


def shape(walker: base.Walker, start: ring_mod.Ring, inclines: list[float], improve: Improve, *,
          options: ring_mod.RingOptions = ring_mod.RingOptions(),
          load: Callable[[int], ring_mod.Ring | None] = lambda k: None,
          save: Callable[[int, ring_mod.Ring], None] = lambda k, r: None,
          progress: Any = None, first_iteration: int = 1, retries: int = 2,
          halvings: int = 0, redraws: int = 0,
          load_stop: Callable[[], str | None] = lambda: None,
          save_stop: Callable[[str], None] = lambda why: None) -> Branch:
    """Shape from ``start`` through the inclines of ``inclines`` in turn.

    Iteration k (numbered from ``first_iteration``) improves the previous ring on the next
    incline and relocates the manifold there. When the walker cannot settle on the new
    incline with the improved gains, the learner goes on from those gains (up to
    ``retries`` more times). Beyond the paper, with ``halvings`` > 0, a step that still
    fails is tried again at half its size (a quarter, ... ``halvings`` times): the ring
    of that iteration lies between the two inclines, and the next iteration aims at the
    incline again, so every incline of ``inclines`` is still reached (at most
    ``2**halvings`` iterations each). Beyond the paper, with ``redraws`` > 0 (for a
    stochastic learner), a step that fails even at its smallest size sends the branch
    back one iteration: the previous ring (a dead end) is discarded and its iteration is
    drawn afresh from the ring before it, on the same incline (``improve(..., draw=d)``,
    at most ``redraws`` fresh draws per iteration; the ring's report keeps ``draw``), and
    the failed step is tried again from the new ring (a redrawn ring is saved under its
    iteration, so a resumed run takes it up). If the smallest step fails and no redraw is
    left, the branch stops; :attr:`Branch.stopped` says why and ``save_stop`` is told. A
    resumed run asks
    ``load_stop`` at the first iteration it has no ring for: a recorded stop ends the
    branch there again without repeating the failed iteration (it is deterministic).
    ``progress`` advances by one at each incline of ``inclines`` reached.
    """
    branch = Branch([start])
    k = first_iteration
    for j, target in enumerate(inclines):
        step = target - (inclines[j - 1] if j else start.incline)
        while True:
            prev = branch.rings[-1]
            done = load(k)
            if done is None:
                branch.stopped = load_stop()
                if branch.stopped is not None:
                    return branch
                done, why = _step(walker, prev, target, step, k, improve, options, retries,
                                  halvings)
                if done is None and redraws and len(branch.rings) > 1:
                    again = _redraw(walker, branch.rings, k - 1, improve, options, retries,
                                    redraws)
                    if again is not None:
                        save(k - 1, again)
                        branch.rings[-1], branch.reports[-1] = again, again.report
                        continue
                    why = f"{why} (iteration {k - 1} drawn {redraws} more times)"
                if done is None:
                    branch.stopped = f"iteration {k} on incline {target:+.4f}: {why}"
                    save_stop(branch.stopped)
                    return branch
                save(k, done)
            branch.rings.append(done)
            branch.reports.append(done.report)
            k += 1
            if abs(done.incline - target) <= 1e-12:
                break
        if progress is not None:
            progress.update(1)
    return branch


def _step(walker, prev, target, step, k, improve, options, retries, halvings):
    """Iteration ``k`` towards ``target``: the whole remaining step first, then (on
    failure) steps of ``step / 2**h`` for h = 1 .. ``halvings``, never past ``target``."""
    remaining, tried, why = target - prev.incline, [], ""
    for h in range(halvings + 1):
        size = min(abs(remaining), abs(step) * 0.5 ** h)
        if tried and size >= tried[-1]:
            continue  # the remaining step is already this small (tried)
        tried.append(size)
        incline = target if size == abs(remaining) else prev.incline + np.sign(remaining) * size
        done, why = _iterate(walker, prev, float(incline), k, improve, options, retries)
        if done is not None:
            done.report["halvings"] = h
            return done, ""
        if h:
            why = f"{why} (step halved {h} times)"
    return None, why


def _redraw(walker, rings, k, improve, options, retries, redraws):
    """Iteration ``k`` (the ring ``rings[-1]``, a dead end) drawn afresh from
    ``rings[-2]`` on the same incline: the first of its draws after those already made,
    up to ``redraws``, that relocates; ``None`` if none does."""
    dead, prev = rings[-1], rings[-2]
    for draw in range(dead.report.get("draw", 0) + 1, redraws + 1):
        again, _ = _iterate(walker, prev, dead.incline, k, improve, options, retries, draw)
        if again is not None:
            again.report.update(halvings=dead.report.get("halvings", 0), draw=draw)
            return again
    return None


def _iterate(walker, prev, incline, k, improve, options, retries, draw=0):
    """One shaping iteration: improve, relocate; on failure improve further and retry.
    ``draw`` > 0 asks the learner for that fresh draw of the iteration."""
    current, reports, why = prev, [], ""
    for attempt in range(retries + 1):
        gains, report = (improve(current, incline, k, draw=draw) if draw
                         else improve(current, incline, k))
        reports.append(report)
        try:
            done = ring_mod.relocate(walker, prev, gains, incline=incline, options=options,
                                     seed=k, iteration=k)
        except ring_mod.RingError as exc:
            why = str(exc)
            current = dataclasses.replace(current, params=current.params._replace(
                gains=jnp.asarray(gains)))
            continue
        done.report.update(reports[-1])
        done.report["attempts"] = attempt + 1
        return done, ""
    return None, why
