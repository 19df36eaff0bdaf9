"""``GoalDetour``: a goal-conditioned policy steered off its goal by a fixed angle."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = ["GoalDetour"]


class GoalDetour(TensorDictModuleBase):
    """Runs a goal-conditioned policy on its goal turned by ``angle`` about the agent.

    .. math::

        g' = p + R(\\theta)\\,(g - p), \\qquad a = \\pi(s, g')

    with :math:`p` the agent's planar position (``position_fn`` of the observation),
    :math:`g` the 2-D goal and :math:`R(\\theta)` the rotation by ``angle`` degrees
    (counter-clockwise). The turned goal is as far away as the real one, in a direction
    ``angle`` off it, so the policy heads that way: pi_free, trained to drive straight for
    its goal and blind to obstacles, becomes a detour to the left or right of its own path.
    Given to a :class:`~torchrl_safe.actors.MixtureActor` and a
    :class:`~torchrl_safe.planners.ChoicePlanner` as further sub-policies, the detours let
    the choice pass an obstacle that stands on pi_free's straight line, where the thesis'
    two choices (that line, or pi_safe's retreat) can only stop in front of it.

    The input tensordict is not modified except for the wrapped policy's out-keys: the
    policy reads a shallow copy holding the turned goal, and its outputs are copied back.
    The goal the reward is computed against (the tensordict's own ``goal_key``) is unchanged.

    Args:
        policy (TensorDictModuleBase): reads ``goal_key`` among its in-keys.
        angle (float): degrees, counter-clockwise; finite.

    Keyword Args:
        position_fn (callable): ``[*B, obs] -> [*B, 2]``, the agent's position (the task's
            ``achieved_goal``, e.g. :func:`~torchrl_safe.envs.racecar.racecar_position`).
        goal_key (NestedKey): the goal entry, ``[*B, 2]``. Default ``"goal"``.
        observation_key (NestedKey): what ``position_fn`` reads. Default ``"observation"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> head = TensorDictModule(lambda g: g, in_keys=["goal"], out_keys=["action"])
        >>> left = GoalDetour(head, 90.0, position_fn=lambda obs: obs[..., :2])
        >>> goal = torch.tensor([[2.0, 0.0]])
        >>> td = TensorDict({"observation": torch.zeros(1, 2), "goal": goal}, [1])
        >>> [round(v, 3) for v in left(td)["action"][0].tolist()]  # the goal 2 m ahead turned left
        [0.0, 2.0]
        >>> td["goal"].tolist()  # the real goal stays
        [[2.0, 0.0]]
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        angle: float,
        *,
        position_fn: Callable[[torch.Tensor], torch.Tensor],
        goal_key: NestedKey = "goal",
        observation_key: NestedKey = "observation",
    ):
        super().__init__()
        angle = float(angle)
        if not math.isfinite(angle):
            raise ValueError(f"angle must be a finite number of degrees, got {angle}.")
        if not callable(position_fn):
            raise TypeError(f"position_fn must be callable, got {type(position_fn).__name__}.")
        if goal_key not in policy.in_keys:
            raise ValueError(
                f"the policy does not read goal_key {goal_key!r}: its in_keys are {policy.in_keys}."
            )
        self.policy = policy
        self.angle = angle
        self.position_fn = position_fn
        self.goal_key = goal_key
        self.observation_key = observation_key
        self.in_keys = list(dict.fromkeys([*policy.in_keys, observation_key]))
        self.out_keys = list(policy.out_keys)
        radians = math.radians(angle)
        self.register_buffer(
            "rotation",
            torch.tensor(
                [[math.cos(radians), -math.sin(radians)], [math.sin(radians), math.cos(radians)]]
            ),
        )

    def turned_goal(self, tensordict: TensorDictBase) -> torch.Tensor:
        """:math:`g'` for the states of ``tensordict``, ``[*B, 2]``."""
        goal = tensordict.get(self.goal_key)
        position = self.position_fn(tensordict.get(self.observation_key))
        offset = goal - position
        rotation = self.rotation.to(offset.dtype)
        return position + offset @ rotation.T

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        view = tensordict.select(*self.policy.in_keys, strict=False).copy()
        view.set(self.goal_key, self.turned_goal(tensordict))
        out = self.policy(view)
        for key in self.out_keys:
            tensordict.set(key, out.get(key))
        return tensordict

    def extra_repr(self) -> str:
        return f"angle={self.angle}, goal_key={self.goal_key!r}"
