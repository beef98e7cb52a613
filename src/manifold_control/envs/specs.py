"""What each walker's environment is made of: torque bound, reward, start state, terrain.

One :class:`EnvSpec` per registered walker. The terrains are the experiments' kinds of
rough terrain (``tests/test_envs.py`` checks that these numbers are the experiments'
trial terrains), the rewards the experiments' (:mod:`manifold_control.learning.rewards`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from manifold_control import simulate, walkers
from manifold_control.learning import rewards


@dataclass(frozen=True)
class EnvSpec:
    """One walker's environment.

    Attributes:
        env_id: the Gymnasium id.
        model: the walker's registry name.
        torque_limit: every action component lies in ``[-torque_limit, torque_limit]`` (N m).
        reward: ``r(walker, x, u)``, integrated over each control period.
        start: ``"default"`` (the walker's ``default_state()``) or ``"hzd"`` (the fixed
            point of its shipped HZD gait).
        terrain: keyword arguments of :func:`manifold_control.terrain.rough`.
    """

    env_id: str
    model: str
    torque_limit: float
    reward: simulate.Reward
    start: str
    terrain: dict = field(hash=False)

    def start_state(self) -> np.ndarray:
        walker = walkers.get(self.model)
        if self.start == "hzd":
            from manifold_control.control import hzd

            return np.asarray(hzd.default_controller(walker)[3], dtype=np.float64)
        return np.asarray(walker.default_state(), dtype=np.float64)


SPECS: dict[str, EnvSpec] = {
    # the compass experiment's round trips 0 -> -0.15 -> 0 (Fig. 2), reward "forward
    # progress minus effort" with its effort weight; hip torque bounded at 20 N m, several
    # times what the shaped rings use
    "compass": EnvSpec("manifold_control/CompassGait-v0", "compass", 20.0,
                       rewards.ProgressReward(0.01), "default",
                       {"start": 0.0, "extreme": -0.15, "step": 0.01,
                        "length_range": (0.4, 1.2)}),
    # RABBIT's Fig. 3 terrains 0 -> +0.15 -> -0.05 -> 0; eq. 8; the motors' 150 N m
    "rabbit": EnvSpec("manifold_control/Rabbit-v0", "rabbit", 150.0, rewards.RabbitReward(),
                      "hzd", {"start": 0.0, "extreme": 0.15, "step": 0.025,
                              "waypoints": (0.15, -0.05, 0.0), "length_range": (0.4, 1.2)}),
    # the three-link experiment's terrains 0 -> +0.06 -> -0.06 -> 0; eq. 8 with u_max 50
    "threelink": EnvSpec("manifold_control/ThreeLink-v0", "threelink", 50.0,
                         rewards.RabbitReward(u_max=50.0), "hzd",
                         {"start": 0.0, "extreme": 0.06, "step": 0.02,
                          "waypoints": (0.06, -0.06, 0.0), "length_range": (0.4, 1.2)}),
}


def get(model: str) -> EnvSpec:
    if model not in SPECS:
        raise KeyError(f"no environment for model {model!r} (choose from {', '.join(SPECS)})")
    return SPECS[model]
