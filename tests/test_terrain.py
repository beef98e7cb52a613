"""Terrain: heights, inclines, JSON round trip and validation, the rough generator."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from manifold_control import terrain


def test_slope_height_and_incline():
    g = terrain.slope(-0.05)
    for x in (-3.0, 0.0, 0.7, 12.0):
        assert float(terrain.height(g, jnp.asarray(x))) == pytest.approx(x * math.tan(-0.05))
        assert float(terrain.incline(g, jnp.asarray(x))) == pytest.approx(-0.05)


def test_tiles_are_continuous_with_flat_runup():
    t = terrain.TileTerrain((terrain.Tile(0.8, -0.02), terrain.Tile(0.5, 0.03)), runup=1.0)
    g = t.to_arrays()
    assert float(terrain.height(g, jnp.asarray(-1.0))) == 0.0
    assert float(terrain.incline(g, jnp.asarray(-0.5))) == 0.0
    assert float(terrain.incline(g, jnp.asarray(0.4))) == pytest.approx(-0.02)
    assert float(terrain.incline(g, jnp.asarray(1.0))) == pytest.approx(0.03)
    # after the last tile the last incline continues
    assert float(terrain.incline(g, jnp.asarray(5.0))) == pytest.approx(0.03)
    eps = 1e-9
    for x in (0.0, 0.8, 1.3):
        lo = float(terrain.height(g, jnp.asarray(x - eps)))
        hi = float(terrain.height(g, jnp.asarray(x + eps)))
        assert abs(hi - lo) < 1e-8
    assert t.end_x == pytest.approx(1.3)


def test_padding_and_stacking_keep_the_ground():
    a = terrain.rough(1).to_arrays()
    b = terrain.slope(-0.1)
    st = terrain.stack([a, b])
    xs = jnp.linspace(-2, 40, 50)
    for i, g in enumerate((a, b)):
        gi = terrain.Terrain(st.xs[i], st.ys[i])
        np.testing.assert_allclose(terrain.height(gi, xs), terrain.height(g, xs), atol=1e-12)


def test_padding_changes_no_number_even_past_the_ends_and_under_jit():
    g = terrain.rough(2).to_arrays()
    xs = jnp.linspace(float(g.xs[0]) - 3.0, float(g.xs[-1]) + 5.0, 400)
    k = int(g.xs.shape[0])
    padded = terrain.pad(g, 2 * k)
    assert padded.xs.shape == (2 * k,) and bool(jnp.all(jnp.isinf(padded.xs[k:])))
    # the same segment and formula inside, before and after the terrain (XLA may round
    # the last bit differently for the two array sizes: one ulp has been seen)
    same = dict(rtol=1e-15, atol=1e-16)
    np.testing.assert_allclose(terrain.height(padded, xs), terrain.height(g, xs), **same)
    np.testing.assert_allclose(terrain.incline(padded, xs), terrain.incline(g, xs), **same)
    traced = jax.jit(lambda t, x: terrain.height(terrain.pad(t, 64), x))(g, xs)
    np.testing.assert_allclose(traced, terrain.height(g, xs), **same)
    with pytest.raises(ValueError, match="down to"):
        terrain.pad(g, k - 1)


def test_json_round_trip(tmp_path):
    t = terrain.rough(3)
    path = tmp_path / "t.json"
    terrain.save(path, t)
    back = terrain.load(path)
    assert back.tiles == t.tiles and back.runup == t.runup
    assert not list(tmp_path.glob(".tmp-*"))


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not valid JSON"),
        ('{"tiles": 3}', "must be a list"),
        ('{"tiles": []}', "no tiles"),
        ('{"tiles": [{"length": -1, "incline": 0}]}', "length must be finite and > 0"),
        ('{"tiles": [{"length": 1, "incline": "steep"}]}', "must be a number"),
        ('{"tiles": [{"length": 1, "incline": 2.0}]}', "incline must be finite"),
        ('{"tiles": [{"length": 1}]}', '"length" and "incline"'),
        ("[1, 2]", "must be an object"),
    ],
)
def test_malformed_terrain_is_refused(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(terrain.TerrainError, match=message) as info:
        terrain.load(path)
    assert "\n" not in str(info.value)


def test_nan_in_terrain_is_refused(tmp_path):
    path = tmp_path / "nan.json"
    path.write_text(json.dumps({"tiles": [{"length": 1.0, "incline": float("nan")}]}))
    with pytest.raises(terrain.TerrainError, match="incline must be finite"):
        terrain.load(path)


def test_rough_terrain_is_the_papers_kind():
    t = terrain.rough(7)
    inc = np.array([tile.incline for tile in t.tiles])
    assert inc[0] == 0.0 and inc.min() == pytest.approx(-0.15) and inc[-1] == pytest.approx(0.0)
    np.testing.assert_allclose(np.abs(np.diff(inc)), 0.01, atol=1e-12)
    lengths = np.array([tile.length for tile in t.tiles])
    assert lengths.min() >= 0.4 and lengths.max() <= 1.2 and lengths.std() > 0
    assert terrain.rough(7).tiles == t.tiles  # seeded
    assert terrain.rough(8).tiles != t.tiles
    walk = terrain.rough(7, profile="walk", n_tiles=40)
    winc = np.array([tile.incline for tile in walk.tiles])
    np.testing.assert_allclose(np.abs(np.diff(winc)), 0.01, atol=1e-12)
    assert winc.max() <= 1e-12 and winc.min() >= -0.15 - 1e-12


def test_a_wander_piece_reaches_a_stationary_level_then_turns_at_every_tile():
    """terrain.wander: from the run-up's 0 one step per tile to a level drawn uniformly,
    then n_tiles of the reflected walk; seeded; its levels lie in [lo, hi]."""
    firsts = []
    for seed in range(200):
        t = terrain.wander(seed, lo=-0.15, hi=0.0, n_tiles=31)
        inc = np.array([tile.incline for tile in t.tiles])
        assert inc[0] == 0.0  # continuous with the flat run-up
        assert np.allclose(np.abs(np.diff(inc)), 0.01, atol=1e-12)
        assert inc.max() <= 1e-12 and inc.min() >= -0.15 - 1e-12
        sweep = len(inc) - 31  # tiles before the walk: 0 down to the drawn level
        assert np.all(np.diff(inc[:sweep + 1]) < 0)
        firsts.append(round(inc[sweep] / 0.01))
        lengths = np.array([tile.length for tile in t.tiles])
        assert lengths.min() >= 0.4 and lengths.max() <= 1.2
    # the drawn levels: every one of the 16, none far from 200 / 16 = 12.5 times
    counts = np.bincount(-np.array(firsts), minlength=16)
    assert counts.size == 16 and counts.min() >= 3 and counts.max() <= 30
    assert terrain.wander(3).tiles == terrain.wander(3).tiles
    assert terrain.wander(3).tiles != terrain.wander(4).tiles
    # both sides of 0 (RABBIT's range): the way from 0 goes up or down to the level
    ups = [terrain.wander(s, lo=-0.05, hi=0.15, step=0.025, n_tiles=5) for s in range(40)]
    assert all(-0.05 - 1e-12 <= tile.incline <= 0.15 + 1e-12 for t in ups for tile in t.tiles)
    assert any(t.tiles[1].incline < 0 for t in ups if len(t.tiles) > 5)
    assert any(t.tiles[1].incline > 0 for t in ups if len(t.tiles) > 5)
    for bad, match in (({"lo": -0.155}, "must include 0"), ({"hi": -0.01}, "must include 0"),
                       ({"n_tiles": 0}, "n_tiles"), ({"step": 0.0}, "step")):
        with pytest.raises(terrain.TerrainError, match=match):
            terrain.wander(0, **bad)


def test_a_descent_is_the_first_half_of_its_round_trip():
    trip = terrain.rough(7)
    descent = terrain.rough(7, waypoints=(-0.15,))
    inc = [tile.incline for tile in descent.tiles]
    assert inc[0] == 0.0 and inc[-1] == pytest.approx(-0.15) and len(inc) == 16
    # same seed: tile for tile the round trip's way down
    assert descent.tiles == trip.tiles[:len(descent.tiles)]
