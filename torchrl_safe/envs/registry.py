"""The task registry: the torch functions and scripted demos of each task, by short name.

The gymnasium ids themselves are registered by :mod:`torchrl_safe.registration` on
``import torchrl_safe``; a task's ids, time limit and context keys come from there, so the
two registries cannot disagree.
"""

from __future__ import annotations

from typing import Any

from torchrl_safe.envs.base import TaskSpec
from torchrl_safe.registration import GYM_TASKS

__all__ = ["TASKS", "register_task", "get_task"]

#: every task of the package, by short name.
TASKS: dict[str, TaskSpec] = {}


def register_task(name: str, **functions: Any) -> TaskSpec:
    """Builds and records the :class:`TaskSpec` of the task ``name`` of ``GYM_TASKS``.

    ``functions`` are the spec's ``reward_fn``, ``termination_fn``, ``unsafe_demo`` and
    ``safe_demo``; the ids, time limit and context keys are the gymnasium registration's.
    """
    if name not in GYM_TASKS:
        raise ValueError(f"name must be one of {sorted(GYM_TASKS)}, got {name!r}.")
    gym_task = GYM_TASKS[name]
    spec = TaskSpec(
        name=name,
        constrained_id=gym_task.constrained_id,
        free_id=gym_task.free_id,
        context_keys=gym_task.context_keys,
        max_episode_steps=gym_task.max_episode_steps,
        **functions,
    )
    TASKS[name] = spec
    return spec


def get_task(task: str) -> TaskSpec:
    """The :class:`TaskSpec` named ``task``, or a ``ValueError`` listing the accepted names."""
    if not isinstance(task, str) or task not in TASKS:
        raise ValueError(f"task must be one of {sorted(TASKS)}, got {task!r}.")
    return TASKS[task]
