"""Terrain: constant slopes and piecewise-linear tiles, with JSON I/O and the paper's rough terrain.

Conventions (docs/cli.md):

* The incline ``phi`` is in radians, positive uphill and negative downhill, walking
  toward +x. A tile of incline ``phi`` and (horizontal) ``length`` L raises the ground by
  ``L * tan(phi)``.
* Tiles follow each other in the walking direction and the ground is continuous.
  Before the first tile there is a flat run-up of length ``runup`` (the walker starts at
  its beginning); after the last tile, the last incline continues forever.
* JSON: ``{"tiles": [{"length": 0.8, "incline": -0.02}, ...], "runup": 1.0}``
  (``runup`` optional, default :data:`DEFAULT_RUNUP`).

On the array side a terrain is a :class:`Terrain` pytree of breakpoints ``xs`` and
heights ``ys``; the ground is linear between breakpoints and continues linearly past
both ends, so any finite x has a height. Terrains of different tile counts are padded
(:func:`pad`) to be batched with ``vmap``.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array

from manifold_control.errors import InputError

DEFAULT_RUNUP = 1.0
#: tiles steeper than this are refused as non-physical for a walker (rad)
MAX_INCLINE = 0.6
#: the longest tile and run-up (m): beyond it a walk's time bound means nothing
MAX_TILE_LENGTH = 1000.0
#: the most tiles of one terrain
MAX_TILES = 100_000


class TerrainError(InputError):
    """A terrain file or specification is malformed or non-physical (one-line message)."""


class Terrain(NamedTuple):
    """Ground profile as arrays: xs (K,) increasing breakpoints, ys (K,) heights there."""

    xs: Array
    ys: Array


def _segment(terrain: Terrain, x: Array) -> tuple[Array, Array]:
    # breakpoints past the last finite one are padding (:func:`pad`): the last real
    # segment extrapolates beyond it, exactly as without the padding
    k = jnp.sum(jnp.isfinite(terrain.xs))
    i = jnp.clip(jnp.searchsorted(terrain.xs, x, side="right") - 1, 0, k - 2)
    x0, x1 = terrain.xs[i], terrain.xs[i + 1]
    y0, y1 = terrain.ys[i], terrain.ys[i + 1]
    return i, (y1 - y0) / (x1 - x0)


def height(terrain: Terrain, x: Array) -> Array:
    """Ground height at horizontal position x (linear extrapolation past both ends)."""
    i, slope_ = _segment(terrain, x)
    return terrain.ys[i] + slope_ * (x - terrain.xs[i])


def incline(terrain: Terrain, x: Array) -> Array:
    """Ground incline (rad, positive uphill) at horizontal position x."""
    return jnp.arctan(_segment(terrain, x)[1])


def slope(phi: float) -> Terrain:
    """A constant slope of incline phi through the origin (the walker starts at x = 0)."""
    return Terrain(jnp.array([0.0, 1.0]), jnp.array([0.0, math.tan(phi)]))


def pad(terrain: Terrain, k: int) -> Terrain:
    """Extend a terrain (or a stack of them) to k breakpoints without changing the ground.

    The extra breakpoints are at ``x = inf`` (heights: the last one's), which
    :func:`height` and :func:`incline` skip: every height comes from the same segment
    and formula as on the unpadded terrain, past both ends too (XLA may round the last
    bit differently for the other array size). Used to batch terrains of different
    lengths and to let terrains share compiled programs."""
    xs, ys = terrain
    extra = k - xs.shape[-1]
    if extra < 0:
        raise ValueError(f"cannot pad a terrain of {xs.shape[-1]} breakpoints down to {k}")
    if extra == 0:
        return terrain
    widths = [(0, 0)] * (xs.ndim - 1) + [(0, extra)]
    # jnp, not np: the terrain may be traced (a rollout inside a caller's jit)
    return Terrain(jnp.pad(jnp.asarray(xs), widths, constant_values=jnp.inf),
                   jnp.pad(jnp.asarray(ys), widths, mode="edge"))


def stack(terrains: list[Terrain]) -> Terrain:
    """Pad and stack terrains along a leading batch axis."""
    k = max(int(t.xs.shape[0]) for t in terrains)
    padded = [pad(t, k) for t in terrains]
    return Terrain(jnp.stack([t.xs for t in padded]), jnp.stack([t.ys for t in padded]))


@dataclass(frozen=True)
class Tile:
    """One tile: horizontal length (m, > 0) and incline (rad, positive uphill)."""

    length: float
    incline: float


@dataclass(frozen=True)
class TileTerrain:
    """A run-up followed by tiles; the host-side, JSON-facing terrain description."""

    tiles: tuple[Tile, ...]
    runup: float = DEFAULT_RUNUP
    info: dict = field(default_factory=dict, compare=False, hash=False)

    def validate(self) -> None:
        """Raise :class:`TerrainError` naming the first problem."""
        if not self.tiles:
            raise TerrainError("terrain has no tiles")
        if len(self.tiles) > MAX_TILES:
            raise TerrainError(f"terrain has {len(self.tiles)} tiles (at most {MAX_TILES})")
        if not (math.isfinite(self.runup) and 0 <= self.runup <= MAX_TILE_LENGTH):
            raise TerrainError(f"terrain runup must be a length in [0, {MAX_TILE_LENGTH}] m,"
                               f" got {self.runup}")
        for i, t in enumerate(self.tiles):
            if not (math.isfinite(t.length) and 0 < t.length <= MAX_TILE_LENGTH):
                raise TerrainError(f"tile {i}: length must be finite and > 0 (at most "
                                   f"{MAX_TILE_LENGTH} m), got {t.length}")
            if not (math.isfinite(t.incline) and abs(t.incline) <= MAX_INCLINE):
                raise TerrainError(
                    f"tile {i}: incline must be finite with |incline| <= {MAX_INCLINE} rad,"
                    f" got {t.incline}"
                )

    @property
    def start_x(self) -> float:
        """Where the walker's stance foot starts: the beginning of the run-up."""
        return -self.runup

    @property
    def end_x(self) -> float:
        """Horizontal position of the end of the last tile."""
        return float(sum(t.length for t in self.tiles))

    def breakpoints(self) -> tuple[np.ndarray, np.ndarray]:
        """Breakpoints ``(xs, ys)`` of the run-up and every tile (ground continuous,
        run-up flat), as NumPy arrays."""
        xs = [-self.runup - 1.0, 0.0]
        ys = [0.0, 0.0]
        for t in self.tiles:
            xs.append(xs[-1] + t.length)
            ys.append(ys[-1] + t.length * math.tan(t.incline))
        return np.asarray(xs), np.asarray(ys)

    def to_arrays(self) -> Terrain:
        """:meth:`breakpoints` as a :class:`Terrain` of JAX arrays."""
        return Terrain(*(jnp.asarray(a) for a in self.breakpoints()))

    def to_json(self) -> dict:
        out = {
            "tiles": [{"length": t.length, "incline": t.incline} for t in self.tiles],
            "runup": self.runup,
        }
        if self.info:
            out["info"] = self.info
        return out


def _number(value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TerrainError(f"{what} must be a number, got {str(value)[:40]!r}")
    try:
        return float(value)
    except OverflowError:
        raise TerrainError(f"{what} is out of range: {str(value)[:40]}...") from None


def from_json(data: object) -> TileTerrain:
    """Parse and validate the terrain JSON object (the format of docs/cli.md)."""
    if not isinstance(data, dict) or "tiles" not in data:
        raise TerrainError('terrain JSON must be an object with a "tiles" list')
    tiles_raw = data["tiles"]
    if not isinstance(tiles_raw, list):
        raise TerrainError('terrain "tiles" must be a list')
    tiles = []
    for i, t in enumerate(tiles_raw):
        if not isinstance(t, dict) or "length" not in t or "incline" not in t:
            raise TerrainError(f'tile {i} must be an object with "length" and "incline"')
        tiles.append(Tile(_number(t["length"], f"tile {i} length"),
                          _number(t["incline"], f"tile {i} incline")))
    runup = _number(data.get("runup", DEFAULT_RUNUP), "runup")
    info = data.get("info", {})
    terrain = TileTerrain(tuple(tiles), runup, info if isinstance(info, dict) else {})
    terrain.validate()
    return terrain


def load(path: str | os.PathLike) -> TileTerrain:
    """Read a terrain JSON file; raises :class:`TerrainError` with one line on any problem."""
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise TerrainError(f"terrain file not found: {path}") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, digit limits
        raise TerrainError(f"terrain file {path} is not valid JSON: {exc}") from None
    except RecursionError:
        raise TerrainError(f"terrain file {path}: JSON nested too deeply") from None
    except OSError as exc:
        raise TerrainError(f"terrain file {path}: cannot read it ({exc.strerror or exc})"
                           ) from None
    try:
        return from_json(data)
    except TerrainError as exc:
        raise TerrainError(f"terrain file {path}: {exc}") from None


def write_json_atomic(path: str | os.PathLike, data: object) -> None:
    """Write JSON to path atomically (temporary file in the same folder, then rename)."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".json")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save(path: str | os.PathLike, terrain: TileTerrain) -> None:
    """Validate and write a terrain as JSON, atomically."""
    terrain.validate()
    write_json_atomic(path, terrain.to_json())


def _reflected_walk(rng: np.random.Generator, k: int, n_tiles: int, top: int) -> list[int]:
    """``n_tiles`` level indices from ``k``, each one above or below the last with
    probability 1/2, reflected to stay in ``0 .. top``."""
    idx = []
    for _ in range(n_tiles):
        idx.append(k)
        move = 1 if rng.random() < 0.5 else -1
        if not 0 <= k + move <= top:
            move = -move
        k += move
    return idx


def _tiled(rng: np.random.Generator, inclines: list[float],
           length_range: tuple[float, float], runup: float, info: dict) -> TileTerrain:
    """The validated terrain of ``inclines`` (rounded to 1e-10), each tile's length drawn
    next from ``rng``, uniform in ``length_range``."""
    lengths = rng.uniform(*length_range, size=len(inclines))
    tiles = tuple(Tile(float(length), float(round(p, 10)))
                  for length, p in zip(lengths, inclines, strict=True))
    terrain = TileTerrain(tiles, runup, info)
    terrain.validate()
    return terrain


def rough(
    seed: int,
    *,
    start: float = 0.0,
    extreme: float = -0.15,
    step: float = 0.01,
    length_range: tuple[float, float] = (0.4, 1.2),
    profile: str = "sweep",
    n_tiles: int = 31,
    runup: float = DEFAULT_RUNUP,
    waypoints: Sequence[float] | None = None,
) -> TileTerrain:
    """The paper's rough terrain: tiles of random length whose inclines differ by ``step``.

    ``profile="sweep"`` (the paper's Fig. 2): the incline goes from ``start`` to
    ``extreme`` one ``step`` per tile, then back to ``start``. ``profile="walk"``: a
    random walk of ``n_tiles`` tiles, each incline ``step`` above or below the previous
    one, reflected to stay between ``start`` and ``extreme``. ``waypoints`` (sweep only)
    replaces the sweep's turn: the incline goes from ``start`` through each waypoint in
    turn, one ``step`` per tile (the default is ``(extreme, start)``; RABBIT's terrain of
    Fig. 3, from -0.05 to +0.15, is ``start=0, waypoints=(0.15, -0.05, 0)``). Tile lengths
    are uniform in ``length_range``. All randomness comes from ``numpy.random.default_rng(seed)``.
    """
    rng = np.random.default_rng(seed)
    n_levels = round(abs(extreme - start) / step)
    direction = 1.0 if extreme >= start else -1.0
    levels = [start + direction * step * k for k in range(n_levels + 1)]
    if profile == "sweep":
        inclines = [start]
        for target in (extreme, start) if waypoints is None else waypoints:
            n = round(abs(target - inclines[-1]) / step)
            sign = 1.0 if target >= inclines[-1] else -1.0
            origin = inclines[-1]
            inclines += [origin + sign * step * k for k in range(1, n + 1)]
    elif profile == "walk":
        inclines = [levels[i] for i in _reflected_walk(rng, 0, n_tiles, n_levels)]
    else:
        raise TerrainError(f"unknown rough-terrain profile {profile!r} (use 'sweep' or 'walk')")
    info = {"generator": "rough", "seed": seed, "profile": profile, "start": start,
            "extreme": extreme, "step": step, "length_range": list(length_range)}
    if waypoints is not None:
        info["waypoints"] = [float(w) for w in waypoints]
    return _tiled(rng, inclines, length_range, runup, info)


def wander(
    seed: int,
    *,
    lo: float = -0.15,
    hi: float = 0.0,
    step: float = 0.01,
    length_range: tuple[float, float] = (0.4, 1.2),
    n_tiles: int = 31,
    runup: float = DEFAULT_RUNUP,
) -> TileTerrain:
    """A piece of the stationary random walk of the incline (the MFPT's ``walk`` terrain,
    :class:`manifold_control.stochastic_terrain.InclineWalk`) reached from the flat run-up.

    The incline goes from 0, one ``step`` per tile as in :func:`rough`'s sweep, to a level
    drawn uniformly from ``lo, lo + step, ..., hi`` (the walk's stationary distribution),
    then follows ``n_tiles`` tiles of the walk: each incline ``step`` above or below the
    last, reflected at ``lo`` and ``hi``. Where the rough terrain's sweep only goes down
    and back, this piece turns at every level, as the walk does. ``lo <= 0 <= hi`` must
    be levels (multiples of ``step``). Tile lengths are uniform in ``length_range``; all
    randomness comes from ``numpy.random.default_rng(seed)``.
    """
    if not (math.isfinite(step) and step > 0):
        raise TerrainError(f"step must be finite and > 0, got {step}")
    top, zero = round((hi - lo) / step), round(-lo / step)
    if not (lo <= 0.0 <= hi and math.isclose(lo + zero * step, 0.0, abs_tol=1e-9)
            and math.isclose(lo + top * step, hi, abs_tol=1e-9)):
        raise TerrainError(f"the walk's levels from {lo} to {hi} in steps of {step} must "
                           "include 0 and both ends")
    if n_tiles < 1:
        raise TerrainError(f"n_tiles must be 1 or more, got {n_tiles}")
    rng = np.random.default_rng(seed)
    target = int(rng.integers(top + 1))
    way = 1 if target >= zero else -1
    idx = list(range(zero, target, way)) + _reflected_walk(rng, target, n_tiles, top)
    info = {"generator": "wander", "seed": seed, "lo": lo, "hi": hi, "step": step,
            "n_tiles": n_tiles, "length_range": list(length_range)}
    return _tiled(rng, [lo + i * step for i in idx], length_range, runup, info)
