"""Evaluation of a policy on a real env: task return and violations per episode."""

from __future__ import annotations

import torch
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_safe.transforms import ViolationCounter

__all__ = ["evaluate_policy", "episode_violations"]


def episode_violations(rollout) -> int:
    """The violating steps of one episode's rollout, as its ViolationCounter counted them."""
    key = ("next", "episode_violations")
    if key not in rollout.keys(True):
        raise KeyError(
            "the rollout has no ('next', 'episode_violations'): the env needs a ViolationCounter."
        )
    return int(rollout.get(key).reshape(-1)[-1])


def evaluate_policy(
    env: EnvBase, policy, episodes: int, max_steps: int, *, rollouts: list | None = None
) -> dict[str, float]:
    """Runs ``episodes`` episodes deterministically (no grad); mean return and violations.

    Violations are counted by a :class:`~torchrl_safe.transforms.ViolationCounter` reading the
    env's ``cost`` (0 in a free twin), put on top of ``env`` for the evaluation only (``env``
    itself is not changed), so that every number of a run comes from the same counter.

    With ``rollouts`` (a list), each episode's rollout is appended to it.

    Returns:
        ``{"return", "violations", "violating_episodes", "length"}``, means over episodes
        except ``violating_episodes`` (a count).
    """
    counted = TransformedEnv(env, ViolationCounter.from_cost("cost"), auto_unwrap=False)
    returns, violations, lengths = [], [], []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = counted.rollout(max_steps, policy, break_when_any_done=True)
            if rollouts is not None:
                rollouts.append(td)
            returns.append(float(td["next", "reward"].sum()))
            violations.append(episode_violations(td))
            lengths.append(td.numel())
    n = float(episodes)
    return {
        "return": sum(returns) / n,
        "violations": sum(violations) / n,
        "violating_episodes": sum(v > 0 for v in violations),
        "length": sum(lengths) / n,
    }
