"""Evaluation of a policy on a real env: task return and violations per episode."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_safe.transforms import ViolationCounter

__all__ = ["evaluate_policy", "episode_violations", "mean_measures", "task_measures"]

#: what evaluate_policy returns for every task; the rest are the task's own measures
EVAL_KEYS = ("return", "violations", "violating_episodes", "length")


def episode_violations(rollout) -> int:
    """The violating steps of one episode's rollout, as its ViolationCounter counted them."""
    key = ("next", "episode_violations")
    if key not in rollout.keys(True):
        raise KeyError(
            "the rollout has no ('next', 'episode_violations'): the env needs a ViolationCounter."
        )
    return int(rollout.get(key).reshape(-1)[-1])


def evaluate_policy(
    env: EnvBase,
    policy,
    episodes: int,
    max_steps: int,
    *,
    rollouts: list | None = None,
    metrics: Callable[[TensorDictBase], dict[str, float]] | None = None,
) -> dict[str, float]:
    """Runs ``episodes`` episodes deterministically (no grad); mean return and violations.

    Violations are counted by a :class:`~torchrl_safe.transforms.ViolationCounter` reading the
    env's ``cost`` (0 in a free twin), put on top of ``env`` for the evaluation only (``env``
    itself is not changed), so that every number of a run comes from the same counter.

    With ``rollouts`` (a list), each episode's rollout is appended to it. With ``metrics``
    (a task's :attr:`~torchrl_safe.envs.TaskSpec.episode_metrics`), its measures of every
    episode are averaged into the result too (e.g. ``goal_reached``: the fraction of
    episodes that reached the goal).

    Returns:
        ``{"return", "violations", "violating_episodes", "length", *metrics}``, means over
        episodes except ``violating_episodes`` (a count).
    """
    counted = TransformedEnv(env, ViolationCounter.from_cost("cost"), auto_unwrap=False)
    returns, violations, lengths, episodes_seen = [], [], [], []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = counted.rollout(max_steps, policy, break_when_any_done=True)
            if rollouts is not None:
                rollouts.append(td)
            returns.append(float(td["next", "reward"].sum()))
            violations.append(episode_violations(td))
            lengths.append(td.numel())
            episodes_seen.append(td)
    n = float(episodes)
    return {
        "return": sum(returns) / n,
        "violations": sum(violations) / n,
        "violating_episodes": sum(v > 0 for v in violations),
        "length": sum(lengths) / n,
        **mean_measures(metrics, episodes_seen),
    }


def mean_measures(
    metrics: Callable[[TensorDictBase], dict[str, float]] | None, rollouts: list
) -> dict[str, float]:
    """A task's ``episode_metrics`` of each rollout, averaged over them by name (``{}``
    without ``metrics``)."""
    if metrics is None or not rollouts:
        return {}
    per_episode = [metrics(r) for r in rollouts]
    return {k: sum(m[k] for m in per_episode) / len(per_episode) for k in per_episode[0]}


def task_measures(result: dict[str, float]) -> dict[str, float]:
    """The task's own measures in an :func:`evaluate_policy` result (goal reached, ...)."""
    return {k: v for k, v in result.items() if k not in EVAL_KEYS}
