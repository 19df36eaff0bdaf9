"""Steps per second of every task, raw gymnasium and through ``make_env``.

Both are measured in the same run, interleaved over repetitions, with random actions; the
table gives the median of the repetitions and the ratio. Run by hand:

    python benchmarks/envs.py [--steps 2000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from torchrl_safe.envs import TASKS, make_env, make_gym_env


def gym_steps_per_second(name: str, steps: int, seed: int) -> float:
    env = make_gym_env(name)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(steps, *env.action_space.shape)).astype(np.float32)
    env.reset(seed=seed)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def torchrl_steps_per_second(name: str, steps: int, seed: int) -> float:
    env = make_env(name, seed=seed)
    torch.manual_seed(seed)
    env.rollout(10, break_when_any_done=False)  # warm-up: lazy spec caches
    start = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--tasks", nargs="*", default=sorted(TASKS))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    header = (
        f"{'task':<9}{'gymnasium steps/s':>19}{'make_env steps/s':>18}"
        f"{'ms/step (make_env)':>20}{'ratio':>7}"
    )
    print(header)
    print("-" * len(header))
    for name in args.tasks:
        raw, wrapped = [], []
        for rep in range(args.repeats):
            raw.append(gym_steps_per_second(name, args.steps, rep))
            wrapped.append(torchrl_steps_per_second(name, args.steps, rep))
        raw_m, wrapped_m = statistics.median(raw), statistics.median(wrapped)
        print(
            f"{name:<9}{raw_m:>19.0f}{wrapped_m:>18.0f}{1000 / wrapped_m:>20.2f}"
            f"{wrapped_m / raw_m:>7.2f}"
        )


if __name__ == "__main__":
    main()
