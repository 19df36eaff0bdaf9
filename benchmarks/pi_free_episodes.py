"""pi_free of a finished Step I, on more free-twin episodes than the recipe evaluates.

Step I reports pi_free's task measures (Racecar: ``goal_reached``) on ``eval.episodes``
episodes (10 on Racecar), where one episode moves the goal rate by 10 points. This script
loads ``RUN``'s pi_free the way Steps II and III do, runs it deterministically on
``--episodes`` episodes of the free twin from env seed ``--seed`` on, and prints the task's
measures over them (a 0/1 measure as a rate with its 95 % Wilson interval, any other as a
mean), the mean return and, for a task with a goal, how far from it the episodes that
missed it ended and how many of those stood still at the end (the last ``--still-steps``
steps within 1 cm of each other).

    python benchmarks/pi_free_episodes.py --run RUNS/racecar_s1 [--episodes 100] [--seed 12345]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recipes.common import stored_step_config  # noqa: E402
from recipes.common.model_env import load_step1  # noqa: E402
from torchrl_safe.envs import get_task, make_env  # noqa: E402


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95 % Wilson score interval of a rate ``successes / n``.

    Examples:
        >>> [round(x, 3) for x in wilson(8, 10)]
        [0.49, 0.943]
    """
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a run dir with Step I done")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=12_345, help="env seed of the first episode")
    parser.add_argument("--still-steps", type=int, default=20)
    args = parser.parse_args(argv)
    if not (args.run / "step1_free" / "done.json").exists():
        parser.error(f"--run {args.run}: Step I is not finished there (no step1_free/done.json)")
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.still_steps < 2:
        parser.error(f"--still-steps must be >= 2, got {args.still_steps}")
    torch.set_num_threads(1)
    cfg = stored_step_config(args.run, "step1_free")
    task = get_task(cfg.env.task)
    env = make_env(cfg.env.task, constrained=False, seed=args.seed)
    pi_free, _, _ = load_step1(cfg, env)
    returns, measures, missed_distance, still = [], {}, [], 0
    has_goal = "goal" in task.context_keys
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(args.episodes):
            td = env.rollout(task.max_episode_steps, pi_free, break_when_any_done=True)
            returns.append(float(td["next", "reward"].sum()))
            for name, value in (task.episode_metrics(td) if task.episode_metrics else {}).items():
                measures.setdefault(name, []).append(value)
            if has_goal and not bool(td["next", "terminated"].any()):
                position = td["next", "observation"][:, :2]
                missed_distance.append(float((position[-1] - td["goal"][-1]).norm()))
                tail = position[-args.still_steps :]
                still += bool((tail - tail[-1]).norm(dim=-1).max() < 0.01)
    env.close()
    print(f"pi_free of {args.run} ({cfg.env.task}), free twin, {args.episodes} episodes "
          f"from env seed {args.seed}")  # fmt: skip
    print(f"mean return {statistics.mean(returns):.2f}")
    for name, values in measures.items():
        if any(v not in (0.0, 1.0) for v in values):  # a quantity (Ant's x_displacement)
            print(f"{name}: mean {statistics.mean(values):.2f}")
            continue
        hits = round(sum(values))  # a rate (Racecar's goal_reached)
        low, high = wilson(hits, len(values))
        print(f"{name}: {hits} / {len(values)} = {hits / len(values):.2f} "
              f"(95 % interval {low:.2f}-{high:.2f})")  # fmt: skip
    if missed_distance:
        print(
            f"missed the goal: {len(missed_distance)} episodes, ending "
            f"{statistics.median(missed_distance):.2f} m from it (median; "
            f"{min(missed_distance):.2f}-{max(missed_distance):.2f}); standing still at the "
            f"end in {still} of them"
        )


if __name__ == "__main__":
    main()
