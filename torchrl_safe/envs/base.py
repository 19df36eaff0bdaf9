"""What every task provides: a constraint, costs in ``info``, and torch reward/termination."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_safe.constraints import Constraint

__all__ = ["TaskSpec", "ConstrainedTaskMixin", "check_action"]

TensorDictFn = Callable[[TensorDictBase], torch.Tensor]


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """The description of one task of the package, as :func:`~torchrl_safe.envs.make_env` uses it.

    Attributes:
        name: the short name given to ``make_env`` (``"reacher"``, ...).
        constrained_id: the gymnasium id of the constrained task.
        free_id: the gymnasium id of its constraint-free twin (same dynamics).
        context_keys: observation entries that stay constant within an episode.
        max_episode_steps: the time limit of an episode.
        reward_fn: torch task reward of a transition tensordict
            (``observation``, ``action``, ``("next", "observation")`` and context keys).
        termination_fn: torch ``terminated`` flag of a transition tensordict.
        unsafe_demo: a scripted policy ``(unwrapped_env, observation_dict) -> action`` that
            heads for the unsafe region (demonstrations and violation tests).
        safe_demo: a scripted policy of the same form that stays out of it.
    """

    name: str
    constrained_id: str
    free_id: str
    context_keys: tuple[str, ...]
    max_episode_steps: int
    reward_fn: TensorDictFn
    termination_fn: TensorDictFn
    unsafe_demo: Callable[[Any, dict], np.ndarray]
    safe_demo: Callable[[Any, dict], np.ndarray]


def check_action(action, shape: tuple[int, ...]) -> np.ndarray:
    """Returns ``action`` as a float64 array, or raises naming the expected shape."""
    action = np.asarray(action, dtype=np.float64)
    if action.shape != shape:
        raise ValueError(f"action must have shape {shape}, got {action.shape}.")
    if not np.all(np.isfinite(action)):
        raise ValueError(f"action must be finite, got {action}.")
    return action


class ConstrainedTaskMixin:
    """Adds the safety entries of ``info`` to a gymnasium env with a Dict observation.

    The distance is computed by the task's torch :class:`Constraint` on the observation
    itself, so what the env reports and what a planner computes on predicted observations
    is one function. In the constraint-free twin (``constrained=False``) nothing is unsafe:
    ``cost`` is always 0 and ``constraint_distance`` is ``+inf``; the dynamics are the same.
    """

    constraint: Constraint
    constrained: bool

    def safety_info(self, observation: dict[str, np.ndarray]) -> dict[str, np.float32]:
        if not self.constrained:
            return {"cost": np.float32(0.0), "constraint_distance": np.float32(np.inf)}
        td = TensorDict(
            {k: torch.as_tensor(v, dtype=torch.float32) for k, v in observation.items()}, []
        )
        distance = float(self.constraint.distance(td))
        return {"cost": np.float32(distance <= 0.0), "constraint_distance": np.float32(distance)}
