"""The walk GIF: one frame per `speedup / fps` seconds of the walk, each drawn from the
walker's state, looping forever, written atomically."""

import os

import numpy as np
from PIL import Image, ImageSequence

from manifold_control import simulate
from manifold_control import terrain as terrain_mod
from manifold_control.experiments import walking
from manifold_control.viz import animate

#: the passive gait's post-impact state on -0.0525 rad (tests/test_compass_gait.py)
FIXED_POINT = np.array([-0.21877, 0.32377, 1.09287, 0.37613])


def test_a_passive_walk_becomes_a_looping_gif(compass, tmp_path):
    ground = terrain_mod.TileTerrain(tuple(terrain_mod.Tile(1.0, -0.0525) for _ in range(3)),
                                     runup=0.0)
    walk = walking.walk(compass, simulate.ZeroPolicy(1), None, FIXED_POINT, ground,
                        seconds=3.0, name="passive")
    path = tmp_path / "walk.gif"
    assert animate.walk_gif(walk, str(path), fps=10, speedup=2.0) == str(path)
    assert os.listdir(tmp_path) == ["walk.gif"]  # no temporary file left
    with Image.open(path) as gif:
        frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(gif)]
        assert gif.info["loop"] == 0 and gif.info["duration"] == 100
        assert gif.size == (640, 340)  # the figure's 6.4 x 3.4 inches at 100 dpi
    t_end = float(walk.rollout.time)
    assert len(frames) == len(np.arange(0.0, t_end, 0.2))
    # the walker moves: consecutive frames differ
    assert all(np.any(a != b) for a, b in zip(frames, frames[1:], strict=False))
