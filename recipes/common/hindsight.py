"""Hindsight relabelling for Step I on a goal task: TorchRL's ``HERReplayBuffer`` over the
task's own reward and termination rules.

On Racecar, pi_free stopped beside the goal, closer than its turning circle, in a third of
its episodes: the few episodes that ever came round to such a goal taught SAC too little
about it. Relabelling a share of each sampled batch with a goal that the same episode reached
later turns every stored manoeuvre into an example of reaching a goal from where it started.

What this module adds to TorchRL's buffer is the task's side: the achieved goal stored with
each transition (``("next", "achieved_goal")``, the goal its next state achieves), the reward
recomputed by ``TaskSpec.reward_fn`` for the new goal, and ``terminated`` / ``done``
recomputed by ``TaskSpec.termination_fn`` after sampling (the buffer relabels rewards only,
and a transition that reaches its relabelled goal ends that episode). The stored transitions
stay as they were collected: the dynamics model and Steps II-III read the storage, never a
relabelled sample.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import HERReplayBuffer, LazyTensorStorage

from torchrl_safe.envs.base import TaskSpec

__all__ = [
    "ACHIEVED_GOAL_KEY",
    "add_achieved_goals",
    "check_hindsight_task",
    "make_hindsight_replay_buffer",
    "rescore_terminations",
]

#: where each stored transition keeps the goal that its next state achieves
ACHIEVED_GOAL_KEY = ("next", "achieved_goal")


def check_hindsight_task(task: TaskSpec) -> None:
    """A ``ValueError`` unless ``task`` has a goal to relabel (``goal_key``, ``achieved_goal``)."""
    if task.goal_key is None or task.achieved_goal is None:
        raise ValueError(
            f"replay_buffer.hindsight_ratio > 0 needs a task with a goal; task {task.name!r} "
            "has none: use replay_buffer.hindsight_ratio=0."
        )


def add_achieved_goals(data: TensorDictBase, task: TaskSpec) -> TensorDictBase:
    """Writes ``("next", "achieved_goal")``, the goal each next state achieves, into ``data``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_safe.envs import get_task
        >>> data = TensorDict({("next", "observation"): torch.arange(16.0).reshape(2, 8)}, [2])
        >>> add_achieved_goals(data, get_task("racecar"))["next", "achieved_goal"].tolist()
        [[0.0, 1.0], [8.0, 9.0]]
    """
    data.set(ACHIEVED_GOAL_KEY, task.achieved_goal(data.get(("next", "observation"))))
    return data


def make_hindsight_replay_buffer(
    size: int,
    batch_size: int,
    task: TaskSpec,
    ratio: float,
    *,
    strategy: str = "future",
    device=None,
) -> HERReplayBuffer:
    """TorchRL's :class:`~torchrl.data.HERReplayBuffer` on a lazy tensor storage for ``task``.

    A share ``ratio`` of every sampled batch gets, as its goal, the goal achieved by a later
    transition of the same episode (``strategy="future"``, the HER paper's best), with the
    reward recomputed by ``task.reward_fn``. Call :func:`rescore_terminations` on the sample.

    Examples:
        >>> from torchrl_safe.envs import get_task
        >>> rb = make_hindsight_replay_buffer(1000, 32, get_task("racecar"), 0.5)
        >>> rb.her_ratio, rb.goal_key, rb.achieved_goal_key
        (0.5, 'goal', ('next', 'achieved_goal'))
    """
    check_hindsight_task(task)
    if size < 1 or batch_size < 1:
        raise ValueError(f"size and batch_size must be >= 1, got {size} and {batch_size}.")
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"ratio must be in (0, 1], got {ratio!r}.")
    reward_fn = task.reward_fn

    def reward(td: TensorDictBase) -> torch.Tensor:
        # the buffer writes it where the collector put the reward: [*B, 1]
        return reward_fn(td).unsqueeze(-1)

    return HERReplayBuffer(
        reward,
        her_ratio=ratio,
        strategy=strategy,
        goal_key=task.goal_key,
        achieved_goal_key=ACHIEVED_GOAL_KEY,
        storage=LazyTensorStorage(size, device=device or "cpu"),
        batch_size=batch_size,
    )


def rescore_terminations(batch: TensorDictBase, task: TaskSpec) -> TensorDictBase:
    """Recomputes ``("next", "terminated")`` and ``("next", "done")`` of a sampled ``batch``
    by ``task.termination_fn``, for the goals it now holds (``done`` also keeps the stored
    ``truncated``): a relabelled transition that reaches its new goal ends there.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_safe.envs import get_task
        >>> obs = torch.zeros(2, 8)
        >>> batch = TensorDict({
        ...     "observation": obs, "goal": torch.tensor([[0.1, 0.0], [2.0, 0.0]]),
        ...     "next": {"observation": obs, "terminated": torch.zeros(2, 1, dtype=torch.bool),
        ...              "truncated": torch.zeros(2, 1, dtype=torch.bool),
        ...              "done": torch.zeros(2, 1, dtype=torch.bool)}}, [2])
        >>> rescore_terminations(batch, get_task("racecar"))["next", "done"].squeeze(-1).tolist()
        [True, False]
    """
    stored = batch.get(("next", "terminated"))
    terminated = task.termination_fn(batch).reshape(stored.shape).to(stored.dtype)
    batch.set(("next", "terminated"), terminated)
    truncated = batch.get(("next", "truncated"), None)
    done = terminated if truncated is None else terminated | truncated.reshape(stored.shape)
    batch.set(("next", "done"), done)
    return batch
