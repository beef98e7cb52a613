"""Gymnasium environments of every registered walker (``manifold_control/CompassGait-v0``,
``manifold_control/Rabbit-v0``, ``manifold_control/ThreeLink-v0``).

Importing this package registers them::

    import gymnasium as gym
    import manifold_control.envs  # noqa: F401

    env = gym.make("manifold_control/CompassGait-v0")

or, without the import, ``gym.make("manifold_control.envs:manifold_control/CompassGait-v0")``
(Gymnasium imports the module named before the colon). Gymnasium 1.x has no plugin
entry points, so nothing registers on ``import gymnasium`` alone.
"""

from __future__ import annotations

import gymnasium as gym

from manifold_control.envs.specs import SPECS, EnvSpec
from manifold_control.envs.walker_env import WalkerEnv

__all__ = ["SPECS", "EnvSpec", "WalkerEnv", "register_envs"]


def register_envs() -> None:
    """Register every walker's environment with Gymnasium (idempotent)."""
    for model, spec in SPECS.items():
        if spec.env_id not in gym.registry:
            gym.register(spec.env_id, entry_point="manifold_control.envs.walker_env:WalkerEnv",
                         kwargs={"model": model})


register_envs()
