"""How often going straight for the target touches the Reacher bar (the task's design check).

Runs ``reacher_goal_controller`` (shortest joint-space way to the target) on the constrained
Reacher for seeds ``0 .. episodes-1`` and prints the share of episodes with a violation and
the share that reach the target. Run: ``python benchmarks/reacher_straight_policy.py``.
"""

import argparse

import numpy as np

from torchrl_safe.envs import SafeReacherEnv
from torchrl_safe.envs.reacher import reacher_goal_controller


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=150)
    args = parser.parse_args(argv)
    env = SafeReacherEnv()
    violated = reached = 0
    for seed in range(args.episodes):
        obs, _ = env.reset(seed=seed)
        cost = 0.0
        for _ in range(50):
            obs, _, _, _, info = env.step(reacher_goal_controller(obs["observation"], obs["goal"]))
            cost += info["cost"]
        violated += cost > 0
        reached += np.linalg.norm(obs["observation"][6:8] - obs["goal"]) < 0.02
    n = args.episodes
    print(
        f"episodes {n}: violated {violated} ({violated / n:.0%}), "
        f"reached {reached} ({reached / n:.0%})"
    )


if __name__ == "__main__":
    main()
