"""Environment steps per second: the batched vector environment against Gymnasium's
``SyncVectorEnv`` of the plain environment (docs/envs.md).

Both step ``N`` compass-gait episodes on the walker's rough terrains with random torques
(episodes restart when they end); the vector environment runs one batched rollout piece
per step for all ``N``, ``SyncVectorEnv`` one piece per episode. Compilation is excluded
(a warm-up of a few steps first).

    python benchmarks/bench_envs.py [--model compass] [--sizes 1,16,64,256] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np

from manifold_control.envs import WalkerEnv
from manifold_control.envs.vector import WalkerVectorEnv

WARMUP = 5


def _rate(env, steps: int, seed: int = 0) -> float:
    """Environment steps per second (episodes x steps / wall s) of ``env``."""
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    shape = env.action_space.shape
    for _ in range(WARMUP):
        env.step(rng.uniform(-1.0, 1.0, shape))
    t = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-1.0, 1.0, shape))
    return env.num_envs * steps / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="compass")
    ap.add_argument("--sizes", default="1,16,64,256")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        vector = _rate(WalkerVectorEnv(args.model, n), args.steps)
        sync = _rate(gym.vector.SyncVectorEnv([lambda: WalkerEnv(args.model)] * n),
                     max(args.steps // max(n // 16, 1), 20))
        rows.append({"num_envs": n, "vector_steps_per_s": vector, "sync_steps_per_s": sync,
                     "ratio": vector / sync})
    if args.json:
        print(json.dumps({"model": args.model, "rows": rows}))
        return
    print(f"{args.model}: environment steps per second (10 ms control period)")
    print(f"{'envs':>6} {'WalkerVectorEnv':>16} {'SyncVectorEnv':>14} {'ratio':>7}")
    for r in rows:
        print(f"{r['num_envs']:>6} {r['vector_steps_per_s']:>16.0f} "
              f"{r['sync_steps_per_s']:>14.0f} {r['ratio']:>6.1f}x")


if __name__ == "__main__":
    main()
