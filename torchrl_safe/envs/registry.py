"""The task registry: gymnasium ids and the torch functions of each task."""

from __future__ import annotations

import gymnasium as gym

from torchrl_safe.envs.base import TaskSpec

__all__ = ["TASKS", "register_task", "get_task"]

#: every task of the package, by short name.
TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec, entry_point: str) -> TaskSpec:
    """Registers ``spec`` and its two gymnasium ids (constrained and free twin).

    ``entry_point`` is the ``"module:Class"`` of the env; the free twin gets
    ``constrained=False``.
    """
    TASKS[spec.name] = spec
    for env_id, constrained in ((spec.constrained_id, True), (spec.free_id, False)):
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point=entry_point,
                max_episode_steps=spec.max_episode_steps,
                kwargs={"constrained": constrained},
            )
    return spec


def get_task(task: str) -> TaskSpec:
    """The :class:`TaskSpec` named ``task``, or a ``ValueError`` listing the accepted names."""
    if not isinstance(task, str) or task not in TASKS:
        raise ValueError(f"task must be one of {sorted(TASKS)}, got {task!r}.")
    return TASKS[task]
