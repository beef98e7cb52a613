"""Stochastic terrain models: a distribution over grounds, seeded and saved as JSON.

Two models (see ``docs/mfpt.md``):

* :class:`IidSlopes` (``kind = "iid"``): the ground under every footstep is a straight
  segment whose incline is drawn fresh, i.i.d. from N(mean, std^2), optionally truncated
  to ``[lo, hi]`` (Byl & Tedrake, "Metastable walking machines", IJRR 28(8), 2009; the
  per-step slopes of Saglam & Byl's five-link walker). The segment starts at the stance
  foot, so the ground is continuous and each stride lands on the incline drawn for it.
* :class:`InclineWalk` (``kind = "walk"``): Erez & Smart's rough terrain made stationary
  and endless: tiles of length uniform in ``length_range`` whose inclines follow a random
  walk of +-``step`` per tile on the levels ``lo, lo + step, ..., hi``, reflected at both
  ends (the rule of :func:`manifold_control.terrain.rough`'s ``walk`` profile), started
  from the walk's stationary distribution.

A stride is simulated with the stance foot at the origin on a :func:`stride_ground`:
up to three inclines separated by two breaks ahead of the foot (the current tile and the
next two; one incline for an i.i.d. footstep), the shape both the Monte Carlo walks and
the meshed chain of :mod:`manifold_control.analysis.mfpt` use. The ground behind the stance foot
continues the first incline; only the fall test's hip clearance at the start of a
stride can see it.

JSON: ``{"schema": 1, "kind": "iid", "mean": -0.05, "std": 0.01, "lo": null,
"hi": null, "seed": 0}`` or ``{"schema": 1, "kind": "walk", "lo": -0.15, "hi": 0.0,
"step": 0.01, "length_range": [0.4, 1.2], "seed": 0}``. :func:`load_any` also reads the
tile terrain files of :mod:`manifold_control.terrain` (no ``kind``, or ``kind =
"tiles"``), which stay valid unchanged.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass
from typing import ClassVar

import numpy as np
from scipy import stats

from manifold_control import terrain as terrain_mod
from manifold_control.terrain import MAX_INCLINE, TerrainError

SCHEMA = 1
#: the normal's tails beyond this many standard deviations go into the end bins
BIN_SPAN_SIGMAS = 4.0
#: breakpoints of a stride ground (fixed, so every stride batch shares a compiled program)
STRIDE_BREAKPOINTS = 5


def stride_ground(before: np.ndarray, mid: np.ndarray, after: np.ndarray, b1: np.ndarray,
                  b2: np.ndarray) -> terrain_mod.Terrain:
    """Grounds (batched along the leading axis) with the stance foot at the origin.

    The incline (rad) is ``before`` for ``x < b1``, ``mid`` on ``[b1, b2]`` and ``after``
    beyond (``0 < b1 < b2``, m); the ground is continuous. Returns a
    :class:`~manifold_control.terrain.Terrain` of :data:`STRIDE_BREAKPOINTS` breakpoints
    ``(-1, 0, b1, b2, b2 + 1)`` per ground, so every stride batch shares one compiled
    program.
    """
    before, mid, after, b1, b2 = np.broadcast_arrays(
        *(np.asarray(v, dtype=float) for v in (before, mid, after, b1, b2)))
    xs = np.stack([np.full(b1.shape, -1.0), np.zeros(b1.shape), b1, b2, b2 + 1.0], axis=-1)
    y1 = b1 * np.tan(before)
    y2 = y1 + (b2 - b1) * np.tan(mid)
    ys = np.stack([-np.tan(before), np.zeros(b1.shape), y1, y2, y2 + np.tan(after)], axis=-1)
    return terrain_mod.Terrain(xs, ys)


def slope_ground(phi: np.ndarray) -> terrain_mod.Terrain:
    """:func:`stride_ground` of one incline ``phi`` (batched) through the stance foot."""
    phi = np.asarray(phi, dtype=float)
    return stride_ground(phi, phi, phi, np.ones_like(phi), np.full_like(phi, 2.0))


def _check_incline(value: float, what: str) -> float:
    if not (math.isfinite(value) and abs(value) <= MAX_INCLINE):
        raise TerrainError(f"{what} must be finite with |{what}| <= {MAX_INCLINE} rad, "
                           f"got {value}")
    return float(value)


@dataclass(frozen=True)
class IidSlopes:
    """Inclines drawn i.i.d. per footstep from N(mean, std^2), truncated to [lo, hi]."""

    kind: ClassVar[str] = "iid"

    mean: float = -0.05
    std: float = 0.01
    lo: float | None = None
    hi: float | None = None
    seed: int = 0

    def validate(self) -> None:
        """Raise :class:`TerrainError` naming the first problem."""
        _check_incline(self.mean, "mean")
        if not (math.isfinite(self.std) and self.std >= 0):
            raise TerrainError(f"std must be finite and >= 0, got {self.std}")
        for name in ("lo", "hi"):
            if getattr(self, name) is not None:
                _check_incline(getattr(self, name), name)
        if (self.lo is not None and self.hi is not None and self.lo >= self.hi):
            raise TerrainError(f"lo ({self.lo}) must be below hi ({self.hi})")
        a, b = self._bounds()
        if not a <= self.mean <= b and self.std == 0:
            raise TerrainError("with std = 0 the mean must lie inside [lo, hi]")

    def _bounds(self) -> tuple[float, float]:
        return (-MAX_INCLINE if self.lo is None else self.lo,
                MAX_INCLINE if self.hi is None else self.hi)

    def _dist(self):
        a, b = self._bounds()
        return stats.truncnorm((a - self.mean) / self.std, (b - self.mean) / self.std,
                               loc=self.mean, scale=self.std)

    def sample(self, rng: np.random.Generator, size: int | tuple[int, ...]) -> np.ndarray:
        """Inclines (rad) of ``size`` footsteps."""
        if self.std == 0:
            return np.full(size, float(self.mean))
        return self._dist().rvs(size=size, random_state=rng)

    def bins(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``n`` terrain bins: (inclines (n,), probabilities (n,) summing to 1).

        Equal-width bins over mean +- :data:`BIN_SPAN_SIGMAS` std (cut to [lo, hi]); each
        bin's probability is the distribution's mass in it, the tails beyond going to the
        end bins. The inclines are the bins' midpoints moved affinely about their mean so
        that the bins have the distribution's mean and variance exactly: plain midpoints
        have a larger variance (by about a bin width squared over 12, Sheppard's
        correction: 2.6% more std with 10 bins over +-4 std), which acts as extra terrain
        noise and biases a chain's MFPT low.
        """
        if self.std == 0 or n == 1:
            return np.array([float(self.mean)]), np.ones(1)
        a, b = self._bounds()
        lo = max(a, self.mean - BIN_SPAN_SIGMAS * self.std)
        hi = min(b, self.mean + BIN_SPAN_SIGMAS * self.std)
        edges = np.linspace(lo, hi, n + 1)
        dist = self._dist()
        cdf = dist.cdf(edges)
        cdf[0], cdf[-1] = 0.0, 1.0
        p = np.diff(cdf)
        mid = 0.5 * (edges[1:] + edges[:-1])
        mid_mean = float(p @ mid)
        mid_std = math.sqrt(float(p @ (mid - mid_mean) ** 2))
        shrink = float(dist.std()) / mid_std if mid_std > 0 else 1.0
        return np.clip(float(dist.mean()) + shrink * (mid - mid_mean), a, b), p

    def to_json(self) -> dict:
        return {"schema": SCHEMA, "kind": self.kind, **asdict(self)}


@dataclass(frozen=True)
class InclineWalk:
    """Tiles whose inclines walk +-step per tile between lo and hi (stationary, endless)."""

    kind: ClassVar[str] = "walk"

    lo: float = -0.15
    hi: float = 0.0
    step: float = 0.01
    length_range: tuple[float, float] = (0.4, 1.2)
    seed: int = 0

    def validate(self) -> None:
        """Raise :class:`TerrainError` naming the first problem."""
        _check_incline(self.lo, "lo")
        _check_incline(self.hi, "hi")
        if not (math.isfinite(self.step) and self.step > 0):
            raise TerrainError(f"step must be finite and > 0, got {self.step}")
        if self.hi <= self.lo:
            raise TerrainError(f"lo ({self.lo}) must be below hi ({self.hi})")
        n = (self.hi - self.lo) / self.step
        if abs(n - round(n)) > 1e-6:
            raise TerrainError("hi - lo must be a whole number of steps")
        a, b = self.length_range
        if not (math.isfinite(a) and math.isfinite(b) and 0 < a <= b):
            raise TerrainError(f"length_range must be 0 < min <= max, got {self.length_range}")

    @property
    def levels(self) -> np.ndarray:
        """The inclines the walk visits (rad), lowest first."""
        n = round((self.hi - self.lo) / self.step)
        return np.round(self.lo + self.step * np.arange(n + 1), 12)

    def stationary(self) -> np.ndarray:
        """Stationary distribution over :attr:`levels`: weights 1/2 at the two reflecting
        ends and 1 inside (detailed balance of the reflected +-1 walk), normalized."""
        w = np.ones(self.levels.size)
        w[0] = w[-1] = 0.5
        return w / w.sum()

    def move_probabilities(self, k: int) -> list[tuple[int, float]]:
        """(next level, probability) of one tile change from level ``k`` (reflected)."""
        top = self.levels.size - 1
        if top == 0:
            return [(0, 1.0)]
        if k == 0:
            return [(1, 1.0)]
        if k == top:
            return [(top - 1, 1.0)]
        return [(k - 1, 0.5), (k + 1, 0.5)]

    def residual_bins(self, n: int, reach: float) -> tuple[np.ndarray, np.ndarray]:
        """Where the next tile break lies ahead of a footstep, in ``n`` bins up to ``reach``.

        Under the stationary renewal process of tile lengths L ~ U(a, b) the distance from
        a random point to the next break has density P(L > d) / E[L]. Returns
        (break positions (n + 1,), probabilities (n + 1,)): bin midpoints over
        ``[0, reach]`` and, last, ``inf`` with the mass of ``d > reach`` (no break within
        a stride).
        """
        a, b = self.length_range
        mean = 0.5 * (a + b)

        def cdf(d):  # int_0^d P(L > s) ds / E[L]
            d = np.minimum(np.asarray(d, float), b)
            if b == a:
                return d / mean
            over = np.maximum(d - a, 0.0)
            return (np.minimum(d, a) + over - over**2 / (2 * (b - a))) / mean

        edges = np.linspace(0.0, reach, n + 1)
        c = cdf(edges)
        return (np.concatenate([0.5 * (edges[1:] + edges[:-1]), [np.inf]]),
                np.concatenate([np.diff(c), [1.0 - c[-1]]]))

    def realize(self, rng: np.random.Generator, n_tiles: int,
                start_level: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """A piece of ``n_tiles`` tiles: (lengths (n,), level indices (n,)).

        The first level is drawn from :meth:`stationary` unless given."""
        top = self.levels.size - 1
        k = int(rng.choice(top + 1, p=self.stationary())) if start_level is None else start_level
        idx = np.empty(n_tiles, dtype=int)
        moves = rng.random(n_tiles)
        for i in range(n_tiles):
            idx[i] = k
            if top > 0:
                move = 1 if moves[i] < 0.5 else -1
                if not 0 <= k + move <= top:
                    move = -move
                k += move
        return rng.uniform(*self.length_range, size=n_tiles), idx

    def tiles(self, n_tiles: int, *, runup: float = terrain_mod.DEFAULT_RUNUP,
              seed: int | None = None, start_level: int | None = None
              ) -> terrain_mod.TileTerrain:
        """A realized piece as an ordinary tile terrain (for ``walk`` and the figures);
        its first level drawn from :meth:`stationary` unless ``start_level`` is given."""
        seed = self.seed if seed is None else seed
        lengths, idx = self.realize(np.random.default_rng(seed), n_tiles, start_level)
        t = tuple(terrain_mod.Tile(float(length), float(self.levels[k]))
                  for length, k in zip(lengths, idx, strict=True))
        out = terrain_mod.TileTerrain(t, runup, {"generator": "stochastic", **self.to_json(),
                                                 "seed": seed})
        out.validate()
        return out

    def to_json(self) -> dict:
        d = asdict(self)
        d["length_range"] = list(self.length_range)
        return {"schema": SCHEMA, "kind": self.kind, **d}


Model = IidSlopes | InclineWalk
_KINDS = {"iid": IidSlopes, "walk": InclineWalk}


def from_json(data: object) -> Model:
    """Parse and validate a stochastic terrain model's JSON object."""
    if not isinstance(data, dict) or data.get("kind") not in _KINDS:
        raise TerrainError(f'stochastic terrain JSON needs "kind" in {sorted(_KINDS)}')
    if data.get("schema") != SCHEMA:
        raise TerrainError(f"unsupported stochastic terrain schema {data.get('schema')!r}")
    cls = _KINDS[data["kind"]]
    fields = {k: v for k, v in data.items() if k not in ("schema", "kind")}
    try:
        if "length_range" in fields:
            fields["length_range"] = tuple(float(v) for v in fields["length_range"])
        for k, v in fields.items():
            if k == "seed":
                if isinstance(v, bool) or not isinstance(v, int):
                    raise TypeError(f"seed must be an integer, got {v!r}")
            elif k != "length_range" and v is not None:
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise TypeError(f"{k} must be a number, got {v!r}")
                fields[k] = float(v)
        model = cls(**fields)
    except TypeError as exc:
        raise TerrainError(f"{data['kind']} terrain: {exc}") from None
    model.validate()
    return model


def save(path: str | os.PathLike, model: Model) -> None:
    """Validate and write a model as JSON, atomically."""
    model.validate()
    terrain_mod.write_json_atomic(path, model.to_json())


def load_any(path: str | os.PathLike) -> Model | terrain_mod.TileTerrain:
    """Read a stochastic model file, or an ordinary tile terrain file (no ``kind``)."""
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise TerrainError(f"terrain file not found: {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise TerrainError(f"terrain file {path} is not valid JSON: {exc}") from None
    try:
        if isinstance(data, dict) and data.get("kind", "tiles") == "tiles":
            return terrain_mod.from_json(data)
        return from_json(data)
    except TerrainError as exc:
        raise TerrainError(f"terrain file {path}: {exc}") from None
