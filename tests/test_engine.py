"""The engine's generic hooks, on the specs' configurations (no run, no compilation)."""

import dataclasses
import types

import numpy as np
import pytest

from manifold_control import profiling, simulate
from manifold_control import terrain as terrain_mod
from manifold_control.errors import InputError
from manifold_control.experiments import compass, engine, rabbit, registry, threelink, walking


def _tiles(terrain: terrain_mod.TileTerrain) -> list[tuple[float, float]]:
    return [(t.length, t.incline) for t in terrain.tiles]


def test_round_trips_and_descents_are_the_rough_terrains_of_their_seeds():
    t = compass.TrialConfig()
    grounds = compass.CompassExperiment.trial_terrains(compass.CompassConfig())
    assert list(grounds) == ["round_trip", "descent"] and len(grounds["descent"]) == 50
    trip = terrain_mod.rough(1003, extreme=-0.15, step=0.01)
    assert _tiles(grounds["round_trip"][3]) == _tiles(trip)
    assert grounds["round_trip"][3].info == trip.info  # rough's default path: no waypoints
    descent = grounds["descent"][3]
    assert descent.info["waypoints"] == [-0.15]
    assert min(p for _, p in _tiles(descent)) == pytest.approx(-0.15)
    assert t.range() == (-0.15, 0.0)
    assert t.info() == {"n": 50, "first_seed": 1000, "step": 0.01, "extreme": -0.15}
    no_descents = dataclasses.replace(t, descents=False)
    assert list(no_descents.waypoints()) == ["round_trip"]


def test_rabbit_terrains_visit_high_then_low():
    t = rabbit.RabbitTrialConfig()
    ground = t.terrain(2000)
    inclines = [p for _, p in _tiles(ground)]
    assert max(inclines) == pytest.approx(0.15) and min(inclines) == pytest.approx(-0.05)
    assert inclines.index(max(inclines)) < inclines.index(min(inclines))
    assert inclines[-1] == pytest.approx(0.0)
    assert t.range() == (-0.05, 0.15)
    assert threelink.ThreeLinkTrialConfig().range() == (-0.06, 0.06)
    assert t.info() == {"n": 30, "first_seed": 2000, "step": 0.025, "low": -0.05, "high": 0.15}


def test_options_reach_nested_fields_and_others_are_refused():
    cfg = registry.build_config("compass", options={"batch": 8})
    default = compass.CompassConfig().search
    assert cfg.search.batch == 8 and cfg.search.horizon_steps == default.horizon_steps
    cfg = registry.build_config("rabbit", options={"anchor": True, "u_max": 100.0})
    assert cfg.anchor_incline == -0.05 and cfg.u_max == 100.0
    assert registry.build_config("threelink", options={"anchor": True}).anchor_incline == -0.06
    with pytest.raises(InputError, match="--anchor does not apply"):
        registry.build_config("compass", options={"anchor": True})
    with pytest.raises(InputError, match="--batch does not apply"):
        registry.build_config("rabbit", options={"batch": 2})


def test_validation_walks_add_pieces_of_the_walk_terrain_to_the_validation_set():
    """--validation-walks N: the composite's validation set is the trials' kinds, then N
    wander pieces over the trials' range, seeded apart from the trials; refused with the
    paper's protocol; a negative count is refused by the configuration."""
    from types import SimpleNamespace

    plain = registry.build_config("compass")
    cfg = registry.build_config("compass", options={"validation_walks": 4})
    assert cfg == dataclasses.replace(plain, trials=dataclasses.replace(plain.trials,
                                                                        validation_walks=4))
    base = engine.Experiment.validation_grounds(SimpleNamespace(config=plain))
    grounds = engine.Experiment.validation_grounds(SimpleNamespace(config=cfg))
    assert len(base) == 60 and grounds[:60] == base and len(grounds) == 64
    first = cfg.trials.validation_first_seed
    for i, g in enumerate(grounds[60:]):
        assert g.info["generator"] == "wander" and g.info["seed"] == first + i
        assert (g.info["lo"], g.info["hi"], g.info["step"]) == (-0.15, 0.0, 0.01)
        assert len(g.tiles) >= cfg.trials.walk_tiles
    trial_seeds = range(cfg.trials.first_seed, cfg.trials.first_seed + cfg.trials.terrains)
    assert not set(trial_seeds) & {g.info["seed"] for g in grounds}
    rabbit = registry.build_config("rabbit", options={"validation_walks": 2})
    pieces = engine.Experiment.validation_grounds(SimpleNamespace(config=rabbit))[-2:]
    assert all((p.info["lo"], p.info["hi"]) == (-0.05, 0.15) for p in pieces)
    with pytest.raises(InputError, match="does not combine with --validation-walks"):
        registry.build_config("compass", options={"protocol": "paper", "validation_walks": 3})
    with pytest.raises(InputError, match="validation_walks must be 0 or more"):
        dataclasses.replace(plain.trials, validation_walks=-1)


def test_the_paper_protocol_is_the_papers_stated_settings():
    """``--protocol paper``: the compass run with the paper's 10 downhill iterations, one
    start state per candidate, no step halved and every ring in the composite (eq. 3,
    untempered), everything else as the default; RABBIT's defaults but
    for the composite, chosen by the margins as in the paper; the three-link experiment
    has none; it takes no other option."""
    paper = registry.build_config("compass", seed=4, options={"protocol": "paper"})
    ours = registry.build_config("compass", seed=4, options={"protocol": "default"})
    assert (paper.down_iterations, paper.search.starts) == (10, 1)
    assert (ours.down_iterations, ours.search.starts) == (12, 3)
    assert paper == dataclasses.replace(ours, down_iterations=10,
                                        search=dataclasses.replace(ours.search, starts=1),
                                        composite_choice="every", step_halvings=0,
                                        step_redraws=0, composite_betas=())
    assert registry.build_config("rabbit", seed=2, options={"protocol": "paper"}) == \
        dataclasses.replace(registry.build_config("rabbit", seed=2), composite_choice="cover")
    with pytest.raises(InputError, match="no paper protocol"):
        registry.build_config("threelink", options={"protocol": "paper"})
    with pytest.raises(InputError, match="does not combine with --quick"):
        registry.build_config("compass", quick=True, options={"protocol": "paper"})
    with pytest.raises(InputError, match="does not combine with --anchor"):
        registry.build_config("rabbit", options={"protocol": "paper", "anchor": True})


def _spec(policy) -> engine.Experiment:
    """An experiment object with only what baseline_alias reads (no run directory)."""
    exp = object.__new__(compass.CompassExperiment)
    exp.__dict__["initial"] = engine.Controller("x", policy, None, np.zeros(4))
    return exp


def test_the_zero_policy_ring_is_the_passive_walker_and_no_other_is():
    zero = types.SimpleNamespace(params=types.SimpleNamespace(gains=np.zeros((3, 5, 1))))
    some = types.SimpleNamespace(params=types.SimpleNamespace(gains=np.full((3, 5, 1), 1e-9)))
    assert _spec(simulate.ZeroPolicy(1)).baseline_alias([("ring_start", zero)]) == "ring_start"
    assert _spec(simulate.ZeroPolicy(1)).baseline_alias([("ring_start", some)]) is None
    assert _spec(lambda p, x: x[:1]).baseline_alias([("ring_start", zero)]) is None


def test_greedy_choice_grows_while_the_validation_count_rises():
    crossed = {("a",): 3, ("b",): 5, ("c",): 5, ("b", "a"): 7, ("b", "c"): 6,
               ("b", "a", "c"): 7}
    widths = {("b",): 0.1, ("c",): 0.2}  # b and c tie on count: c's wider margins win

    def score(combos, parent):
        return [(crossed.get(c, 0), widths.get(c, 0.0)) for c in combos]

    assert engine.choose_greedy(["a", "b", "c"], score, 1, 10) == ["c"]
    crossed[("c", "a")] = 9
    assert engine.choose_greedy(["a", "b", "c"], score, 3, 10) == ["c", "a"]
    # no addition crosses more: the set stays at one ring
    crossed[("c", "a")], crossed[("c", "b")] = 5, 4
    assert engine.choose_greedy(["a", "b", "c"], score, 3, 10) == ["c"]
    # a perfect count stops the search, whatever the size allows
    assert engine.choose_greedy(["a", "b", "c"], score, 3, 5) == ["c"]
    assert engine.choose_greedy([], score, 3, 5) == []


def test_the_composite_choice_is_validated_by_default_and_the_papers_covers():
    assert rabbit.RabbitConfig().composite_choice == "validated"
    assert rabbit.RabbitConfig().trials.validation == 30
    assert rabbit.RabbitConfig.paper().composite_choice == "cover"
    assert threelink.ThreeLinkConfig().composite_choice == "validated"
    with pytest.raises(InputError, match="composite_choice"):
        rabbit.RabbitConfig(composite_choice="best")


def test_pruning_drops_rings_while_the_validation_count_rises():
    crossed = {("a", "b", "c", "d"): 6, ("b", "c", "d"): 4, ("a", "c", "d"): 9,
               ("a", "b", "d"): 8, ("a", "b", "c"): 9, ("c", "d"): 10, ("a", "d"): 7,
               ("a", "c"): 10}

    def score(combos, parent):
        # ties on the count: the set holding "d" wins (a stand-in for the wider margins)
        return [(crossed.get(c, 0), "d" in c) for c in combos]

    # dropping b crosses 9 (with d kept over dropping d), then dropping a crosses 10
    assert engine.choose_pruned(["a", "b", "c", "d"], score, 20) == ["c", "d"]
    # a perfect count stops it after the first removal
    assert engine.choose_pruned(["a", "b", "c", "d"], score, 9) == ["a", "c", "d"]
    # no removal crosses more than every ring: all stay
    crossed[("a", "b", "c", "d")] = 12
    assert engine.choose_pruned(["a", "b", "c", "d"], score, 20) == ["a", "b", "c", "d"]
    assert engine.choose_pruned([], score, 5) == []


def test_a_bounded_score_makes_the_same_choices_as_the_full_one():
    # a score may leave out (None) the sets it shows cross no more than their parent
    rng = np.random.default_rng(3)
    names = list("abcdef")
    for _ in range(40):
        crossed = {}

        def full(combos, parent, crossed=crossed):
            for c in combos:
                crossed.setdefault(frozenset(c), int(rng.integers(0, 12)))
            return [(crossed[frozenset(c)], len(c), "".join(c)) for c in combos]

        def bounded(combos, parent, crossed=crossed):
            floor = -1 if parent is None else crossed[frozenset(parent)]
            return [None if s[0] <= floor else s for s in full(combos, parent)]

        assert engine.choose_pruned(names, bounded, 11) == engine.choose_pruned(
            names, full, 11)
        assert engine.choose_greedy(names, bounded, 4, 11) == engine.choose_greedy(
            names, full, 4, 11)


def test_the_compass_composite_is_pruned_by_default_and_every_ring_in_the_papers():
    cfg = compass.CompassConfig()
    assert cfg.composite_choice == "pruned"
    assert (cfg.trials.validation, cfg.trials.validation_first_seed) == (30, 5000)
    # the validation seeds are none of the trials' (1000-1049) nor the showcase's
    trial_seeds = set(range(cfg.trials.first_seed, cfg.trials.first_seed + cfg.trials.terrains))
    validation = set(range(5000, 5030))
    assert not validation & (trial_seeds | {cfg.trials.showcase_seed})
    assert compass.CompassConfig.paper().composite_choice == "every"
    assert compass.CompassConfig.quick().composite_choice == "every"
    with pytest.raises(InputError, match="composite_choice"):
        compass.CompassConfig(composite_choice="validated")


def test_compass_shaping_halves_and_redraws_except_in_the_papers_protocol():
    experiment = compass.CompassExperiment.__new__(compass.CompassExperiment)
    for cfg, n in ((compass.CompassConfig(), 3), (compass.CompassConfig.paper(), 0)):
        experiment.config = cfg
        assert [(b.halvings, b.redraws) for b in experiment.branches()] == [(n, n)] * 2
        assert not cfg.ring.verify  # measured, not the default (docs)
    for name in ("step_halvings", "step_redraws"):
        with pytest.raises(InputError, match=name):
            compass.CompassConfig(**{name: -1})


def test_walks_stop_once_more_terrains_failed_than_allowed(compass):
    # the passive gait crosses its own slope (-0.0525) and fails uphill
    fixed_point = np.array([-0.21877, 0.32377, 1.09287, 0.37613])
    slopes = [-0.0525, 0.05, -0.0525, 0.08, -0.0525, -0.0525, 0.05]
    grounds = [terrain_mod.TileTerrain(tuple(terrain_mod.Tile(1.0, s) for _ in range(3)),
                                       runup=0.0) for s in slopes]
    args = (compass, simulate.ZeroPolicy(1), None, fixed_point, grounds)
    at_once = walking.walk_outcomes(*args)
    assert [o == "success" for o in at_once] == [s < 0 for s in slopes]
    counter = profiling.counter()
    before = counter.snapshot().simulated_s
    walking.walk_outcomes(*args)
    between = counter.snapshot().simulated_s
    full = walking.walk_until_failures(*args, chunk=3)  # 3 chunks, the last padded with 2
    assert full["complete"] and full["walked"] == 7 and full["failed"] == [1, 3, 6]
    # the experience counted is the 7 walks', not the padding's copies
    assert counter.snapshot().simulated_s - between == pytest.approx(between - before,
                                                                      rel=1e-9)
    assert full["outcomes"] == walking.outcome_counts(at_once)
    assert full["success_rate"] == walking.walk_many(*args)["success_rate"] == 4 / 7
    # terrain 3 walked first: with terrain 1 that is two failures in the first chunk
    cut = walking.walk_until_failures(*args, chunk=3, most_failures=1, first=(3,))
    assert not cut["complete"] and cut["walked"] == 3 and cut["failed"] == [1, 3]
    assert "success_rate" not in cut
    # a bound never reached walks every terrain
    assert walking.walk_until_failures(*args, chunk=3, most_failures=3)["walked"] == 7
