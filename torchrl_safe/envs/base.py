"""What every task provides: a constraint, costs in ``info``, and torch reward/termination.

Out-of-range actions, in every task: the env clips the action to its action space's bounds
before simulating, and the reward and cost are those of the clipped action (what the
simulator executed); the torch reward functions clip likewise (see :func:`check_action`).
"""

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
        episode_metrics: the task's own measures of one episode's rollout (a ``[T]``
            tensordict of transitions, as ``env.rollout`` returns it), by name, e.g.
            whether the goal was reached; ``None``: the task has none beyond its return.
        policy_features: derived network inputs (``MultiInputMLP``'s ``features``): a
            function of the inputs by name returning ``[*B, F]``, e.g. the goal in the
            robot's frame; ``None``: the networks read the raw entries only.
        safety_features: the inputs of a safeguarding policy, which acts on the constraint
            alone (a function of the same form, read without the raw entries, e.g. the
            obstacles nearest first in the car's frame and the car's motion); ``None``: the
            task has none, and pi_safe reads what pi_free reads.
        choice_features: the inputs of the mixture's choice module, read without the raw
            entries (e.g. the goal and the obstacles in the car's frame and its motion);
            ``None``: the choice reads what pi_free reads.
        free_features: the inputs of pi_free and its critics when they read the task's own
            features alone (a function of the same form, e.g. Ant's observation without the
            torso's x and y); ``None``: they read the raw entries (with ``policy_features``).
        goal_key: the context entry holding a goal the reward is computed against
            (``"goal"`` on Racecar); ``None``: the task has no goal. With
            ``achieved_goal`` it lets hindsight relabelling (TorchRL's ``HERReplayBuffer``)
            put another goal into a stored transition: ``reward_fn`` and
            ``termination_fn`` then score it for that goal.
        achieved_goal: the goal an observation achieves, a function of ``[*B, obs]``
            returning what ``goal_key`` holds (``[*B, 2]``: the car's position on Racecar).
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
    episode_metrics: Callable[[TensorDictBase], dict[str, float]] | None = None
    policy_features: Callable[[Any], torch.Tensor] | None = None
    safety_features: Callable[[Any], torch.Tensor] | None = None
    choice_features: Callable[[Any], torch.Tensor] | None = None
    free_features: Callable[[Any], torch.Tensor] | None = None
    goal_key: str | None = None
    achieved_goal: Callable[[torch.Tensor], torch.Tensor] | None = None


def check_action(action, space) -> np.ndarray:
    """``action`` as a float64 array clipped to the box ``space``, or an error naming the shape.

    The package's convention for out-of-range actions, the same in every task: the env clips
    the action to its action space's bounds before simulating, and the reward (and cost) are
    those of the clipped action, the one the simulator executed. The tasks' torch reward
    functions clip the same way, so that a learned-model env scores an imagined
    out-of-range action as the real env would. In-range actions pass unchanged.

    Args:
        action (array-like): the action given to ``step``.
        space (gymnasium.spaces.Box): the env's action space.

    A wrong shape or a NaN/inf entry raises a ``ValueError`` (they cannot be clipped).

    Examples:
        >>> from gymnasium import spaces
        >>> check_action([0.5, 3.0], spaces.Box(-1.0, 1.0, (2,)))
        array([0.5, 1. ])
    """
    shape = space.shape
    action = np.asarray(action, dtype=np.float64)
    if action.shape != shape:
        raise ValueError(f"action must have shape {shape}, got {action.shape}.")
    if not np.all(np.isfinite(action)):
        raise ValueError(f"action must be finite, got {action}.")
    return np.clip(action, space.low, space.high)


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
