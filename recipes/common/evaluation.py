"""Evaluation of a policy on a real env: task return and violations per episode."""

from __future__ import annotations

import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

__all__ = ["evaluate_policy"]


def evaluate_policy(env: EnvBase, policy, episodes: int, max_steps: int) -> dict[str, float]:
    """Runs ``episodes`` episodes deterministically (no grad); mean return and violations.

    Violations are the steps whose ``("next", "cost")`` is positive (0 in a free twin).

    Returns:
        ``{"return", "violations", "violating_episodes", "length"}``, means over episodes
        except ``violating_episodes`` (a count).
    """
    returns, violations, lengths = [], [], []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = env.rollout(max_steps, policy, break_when_any_done=True)
            returns.append(float(td["next", "reward"].sum()))
            violations.append(int((td["next", "cost"] > 0).sum()))
            lengths.append(td.numel())
    n = float(episodes)
    return {
        "return": sum(returns) / n,
        "violations": sum(violations) / n,
        "violating_episodes": sum(v > 0 for v in violations),
        "length": sum(lengths) / n,
    }
