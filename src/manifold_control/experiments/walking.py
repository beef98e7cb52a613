"""Walking a controller over a terrain: the ``walk`` command and the rough-terrain trials."""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from manifold_control import simulate
from manifold_control import terrain as terrain_mod
from manifold_control.errors import InputError
from manifold_control.walkers import base

#: the slowest average speed (m/s) the default time bound of a walk allows for
SLOWEST_SPEED = 0.15
#: the cap of every walk's time bound (s): a terrain longer than ~89 m is walked for this
#: long (and ends ``too_slow`` unless its end was reached)
MAX_SECONDS = 600.0
#: a walk longer than this (s) is cut into pieces of at most this length, each one
#: compiled program, with a progress bar between them (:func:`walk`, ``progress``)
PIECE_SECONDS = 30.0


@dataclass
class WalkResult:
    """A finished walk over a tile terrain, with its dense trajectory for drawing."""

    walker: base.Walker
    ground: terrain_mod.TileTerrain
    rollout: simulate.Rollout
    outcome: str
    name: str = ""

    @property
    def success(self) -> bool:
        return self.outcome == "success"

    @property
    def distance(self) -> float:
        """Forward distance covered by the hip (m)."""
        start = simulate.hip_world(self.walker, self.rollout.x0, self.rollout.foot0)[0][0]
        end = simulate.hip_world(self.walker, self.rollout.x, self.rollout.foot)[0][0]
        return float(end - start)

    def summary(self) -> dict:
        return {"controller": self.name, "outcome": self.outcome, "success": self.success,
                "steps": int(self.rollout.n_impacts), "distance": self.distance,
                "time": float(self.rollout.time), "terrain_length": self.ground.end_x}


def default_seconds(ground: terrain_mod.TileTerrain) -> float:
    """Time bound of a walk: the whole course at :data:`SLOWEST_SPEED`, plus 5 s, at most
    :data:`MAX_SECONDS`."""
    return min((ground.end_x - ground.start_x) / SLOWEST_SPEED + 5.0, MAX_SECONDS)


def walk_outcome(res: simulate.Rollout, goal_x: float) -> str:
    """Outcome name of a walk: ``success`` only if the stance foot reached the goal."""
    name = simulate.outcome_name(res.outcome)
    if name == "success" and float(res.foot[0]) < goal_x:
        return "too_slow"
    return name


def walk(walker: base.Walker, policy: simulate.Policy, params: Any, x0: Any,
         ground: terrain_mod.TileTerrain, *, seconds: float | None = None, record: bool = True,
         dt: float = simulate.SimOptions().dt, name: str = "",
         progress: bool = False) -> WalkResult:
    """Walk blind (the controller sees only the state) from the start of the run-up to the
    end of the last tile.

    With ``progress`` a walk longer than :data:`PIECE_SECONDS` runs as equal pieces of a
    whole number of RK4 steps, each continuing from the state and stance foot where the
    last stopped (the trajectory is the same: the dynamics are autonomous and every piece
    ends on the step grid), with a progress bar on stderr; a piece's ``no_impact`` clock
    starts at its beginning.
    """
    seconds = default_seconds(ground) if seconds is None else seconds
    n_steps = int(math.ceil(seconds / dt - 1e-9))
    n_pieces = int(math.ceil(seconds / PIECE_SECONDS)) if progress else 1
    piece_steps = -(-n_steps // n_pieces)
    piece_s = piece_steps * dt
    log = int(math.ceil(min(seconds, piece_s) / walker.min_stride_time)) + 2
    options = simulate.SimOptions(dt=dt, record=record, max_impacts=log)
    ground_arrays = ground.to_arrays()
    x, foot, pieces = jnp.asarray(x0), jnp.array([ground.start_x, 0.0]), []
    with tqdm(total=n_pieces, desc=f"walk {name}".strip(), unit="piece", file=sys.stderr,
              disable=n_pieces == 1, leave=False) as bar:
        for _ in range(n_pieces):
            res = simulate.rollout(walker, policy, params, x, ground=ground_arrays,
                                   seconds=min(seconds, piece_s), foot0=foot,
                                   goal_x=ground.end_x, options=options)
            pieces.append(res)
            bar.update(1)
            if simulate.outcome_name(res.outcome) != "success" or float(res.foot[0]) >= \
                    ground.end_x:
                break
            x, foot = res.x, res.foot
    res = pieces[0] if len(pieces) == 1 else _join(pieces)
    return WalkResult(walker, ground, res, walk_outcome(res, ground.end_x), name)


def _join(pieces: list[simulate.Rollout]) -> simulate.Rollout:
    """One rollout of consecutive pieces (times, counts and integrals added up; the
    impact logs and dense trajectories concatenated, each piece's clock shifted)."""
    offsets = np.cumsum([0.0] + [float(p.time) for p in pieces[:-1]])
    impacts = simulate.ImpactLog(*(
        jnp.concatenate([getattr(p.impacts, f)[:int(p.n_impacts)] for p in pieces])
        for f in simulate.ImpactLog._fields))
    impacts = impacts._replace(time=jnp.concatenate(
        [p.impacts.time[:int(p.n_impacts)] + off for p, off in zip(pieces, offsets, strict=True)]))
    dense = None
    if pieces[0].dense is not None:
        # each piece's first row repeats the previous piece's last state; rows past the
        # end of a piece repeat its end
        rows = [(p.dense, off, np.asarray(p.dense.t) <= float(p.time))
                for p, off in zip(pieces, offsets, strict=True)]
        dense = simulate.Dense(
            t=jnp.concatenate([d.t[k] + off for d, off, k in rows]),
            x=jnp.concatenate([d.x[k] for d, _, k in rows]),
            foot=jnp.concatenate([d.foot[k] for d, _, k in rows]),
            u=jnp.concatenate([d.u[k] for d, _, k in rows]))
    last = pieces[-1]
    return last._replace(
        n_impacts=sum(int(p.n_impacts) for p in pieces),
        time=float(offsets[-1]) + float(last.time),
        value=sum(float(p.value) for p in pieces), effort=sum(float(p.effort) for p in pieces),
        x0=pieces[0].x0, foot0=pieces[0].foot0, impacts=impacts, dense=dense)


def load_named_controller(name: str, model: str | None = None):
    """(walker, policy, params, start state) of a built-in controller
    (:mod:`~manifold_control.experiments.registry`) or a controller file.

    ``model`` (when given) must be the controller's walker: a built-in must exist for it,
    a file's walker is in its metadata; a mismatch is an :class:`InputError` naming both.
    """
    from manifold_control import walkers
    from manifold_control.experiments import registry

    if model is not None and model not in walkers.names():
        raise InputError(f"unknown model {model!r} (choose from {', '.join(walkers.names())})")
    if name in registry.BUILTINS:
        return registry.load_builtin(name, model)
    found = _controller_file(name)
    if model is not None and found[0].name != model:
        raise InputError(f"{name} is a {found[0].name} controller, not {model}")
    return found


def _controller_file(path: str):
    from manifold_control import walkers
    from manifold_control.control import files

    stored = files.load_controller(path)
    try:
        walker = walkers.get(stored.walker)
    except KeyError as exc:
        raise InputError(f"controller file {path}: {exc.args[0]}") from None
    start = stored.metadata["info"].get("start_state")
    if not (isinstance(start, list) and len(start) == walker.n_state
            and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                    and math.isfinite(v) for v in start)):
        raise InputError(f"controller file {path}: metadata info.start_state is not a list of "
                         f"{walker.n_state} finite numbers")
    return (walker, *files.policy_of(stored), np.asarray(start, dtype=float))


def controller_incline(name: str, model: str | None = None) -> float:
    """The incline a controller was made for: its file's (first ring's) training incline,
    or the built-in controller's (the passive compass gait's -0.05, the HZD gait's 0)."""
    from manifold_control.control import files
    from manifold_control.experiments import registry

    if name in registry.BUILTINS:
        return registry.builtin_incline(name, model)
    stored = files.load_controller(name)
    value = stored.metadata["info"].get("incline", stored.rings[0]["incline"])
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
            value):
        raise InputError(f"controller file {name}: its training incline {value!r} is not a "
                         "finite number")
    return float(value)


def start_near(name: str, incline: float) -> tuple[np.ndarray, str] | None:
    """For a composite file: the start state of its ring trained nearest ``incline``, and
    that ring's name (the rule of the experiments' MFPT phase: a composite's walk on a
    slope starts from the cycle of its ring made for that slope, not from the flat run-up
    its file starts on); ``None`` for other controllers and for composites whose rings
    carry no start state (files written before they did)."""
    from manifold_control.control import files
    from manifold_control.experiments import registry

    if name in registry.BUILTINS:
        return None
    stored = files.load_controller(name)
    rings = [r for r in stored.rings if isinstance(r.get("start_state"), list)]
    if stored.kind != "composite" or len(rings) != len(stored.rings):
        return None
    ring = min(rings, key=lambda r: abs(float(r["incline"]) - incline))
    return np.asarray(ring["start_state"], dtype=float), str(ring.get("name", ring["ring_id"]))


def walk_named(name: str, terrain_path: str, *, seconds: float | None = None,
               model: str | None = None, record: bool = True,
               progress: bool = False) -> WalkResult:
    """Walk a built-in controller (``passive``, ``hzd``) or a controller file over a
    terrain file (``record``: keep the dense trajectory, for drawing)."""
    ground = terrain_mod.load(terrain_path)
    walker, policy, params, x0 = load_named_controller(name, model)
    return walk(walker, policy, params, x0, ground, seconds=seconds, name=name, record=record,
                progress=progress)


def walk_outcomes(walker: base.Walker, policy: simulate.Policy, params: Any, x0: Any,
                  grounds: list[terrain_mod.TileTerrain], *,
                  dt: float = simulate.SimOptions().dt, breakpoints: int = 0,
                  seconds: float | None = None, at_least: int = 0) -> list[str]:
    """The outcome of a blind walk from ``x0`` over each of ``grounds``, walked at once
    (``vmap`` over terrains); a walk succeeds when its stance foot reaches the end of its
    terrain within ``seconds`` (default: the longest :func:`default_seconds` of
    ``grounds``). ``breakpoints``: pad the terrains to at least this many
    (:func:`terrain.pad`), so that sets of terrains of different lengths share one
    compiled program. The batch is padded with copies of the last terrain to at least
    ``at_least`` walks and :data:`simulate.MIN_LANES` (so that the few walks of a small
    run share one compiled program); the copies are not counted as simulated time
    (:func:`simulate.rollout_batch`) and their outcomes are not returned."""
    count = len(grounds)
    grounds = list(grounds) + [grounds[-1]] * (max(at_least, simulate.MIN_LANES) - count)
    stacked = terrain_mod.stack([g.to_arrays() for g in grounds])
    stacked = terrain_mod.pad(stacked, max(breakpoints, int(stacked.xs.shape[-1])))
    if seconds is None:
        seconds = max(default_seconds(g) for g in grounds)
    opts = simulate.SimOptions(dt=dt, max_impacts=2, early_exit=True)
    x0s = jnp.broadcast_to(jnp.asarray(x0, jnp.float64), (len(grounds), walker.n_state))
    res = simulate.rollout_batch(
        walker, policy, params, x0s, ground=stacked, seconds=seconds,
        foot0=jnp.array([[g.start_x, 0.0] for g in grounds]),
        goal_x=jnp.array([g.end_x for g in grounds]), options=opts, batch_ground=True,
        lanes=count)
    return [walk_outcome(jax.tree_util.tree_map(lambda a, i=i: a[i], res), g.end_x)
            for i, g in enumerate(grounds[:count])]


def outcome_counts(outcomes: list[str]) -> dict[str, int]:
    """``{outcome name: count}``, names sorted."""
    return {name: outcomes.count(name) for name in sorted(set(outcomes))}


def walk_many(walker: base.Walker, policy: simulate.Policy, params: Any, x0: Any,
              grounds: list[terrain_mod.TileTerrain], *,
              dt: float = simulate.SimOptions().dt, breakpoints: int = 0) -> dict:
    """Blind walks from ``x0`` over many tile terrains at once (:func:`walk_outcomes`).

    Returns ``{"success_rate", "outcomes": {name: count}, "n"}``.
    """
    outcomes = walk_outcomes(walker, policy, params, x0, grounds, dt=dt,
                             breakpoints=breakpoints)
    return {"success_rate": outcomes.count("success") / len(outcomes),
            "outcomes": outcome_counts(outcomes), "n": len(outcomes)}


def walk_until_failures(walker: base.Walker, policy: simulate.Policy, params: Any, x0: Any,
                        grounds: list[terrain_mod.TileTerrain], *,
                        dt: float = simulate.SimOptions().dt, most_failures: int | None = None,
                        first: tuple[int, ...] = (), chunk: int = 12) -> dict:
    """Blind walks over ``grounds`` in chunks of ``chunk`` terrains, stopped as soon as
    more than ``most_failures`` of them have failed (None: never): a bounded count for a
    search that only needs to know whether a controller crosses more than some number.

    The terrains listed in ``first`` (indices) are walked first, then the others in order.
    Every walk has the time bound :func:`walk_many` would give it over all of ``grounds``
    and one compiled program serves every chunk (the last one is padded with copies of a
    terrain whose walks are discarded), so a walk's outcome does not depend on its chunk.

    Returns ``{"n", "walked", "complete", "outcomes": {name: count over the walked},
    "failed": [indices of the walked terrains not crossed]}``, plus ``success_rate`` when
    every terrain was walked.
    """
    if chunk < 1:
        raise ValueError(f"chunk must be at least 1, got {chunk}")
    n = len(grounds)
    order = list(dict.fromkeys([i for i in first if 0 <= i < n] + list(range(n))))
    seconds = max(default_seconds(g) for g in grounds)
    breakpoints = max(int(g.to_arrays().xs.shape[-1]) for g in grounds)
    outcomes: dict[int, str] = {}
    for at in range(0, n, chunk):
        part = order[at:at + chunk]
        walked = walk_outcomes(walker, policy, params, x0, [grounds[i] for i in part],
                               dt=dt, breakpoints=breakpoints, seconds=seconds,
                               at_least=min(chunk, n))
        outcomes.update(zip(part, walked, strict=True))
        failed = sum(o != "success" for o in outcomes.values())
        if most_failures is not None and failed > most_failures and len(outcomes) < n:
            break
    names = list(outcomes.values())
    out = {"n": n, "walked": len(outcomes), "complete": len(outcomes) == n,
           "outcomes": outcome_counts(names),
           "failed": sorted(i for i, o in outcomes.items() if o != "success")}
    if out["complete"]:
        out["success_rate"] = names.count("success") / n
    return out
