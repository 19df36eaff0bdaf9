"""Imagined rollouts on a model env without the per-step machinery of ``EnvBase.rollout``.

``EnvBase.step`` re-checks specs, completes done flags and copies the step into a ``"next"``
sub-tensordict; ``rollout`` then stacks a whole tensordict per step. A planner needs none of
that: it needs the summed reward, the done flags and (for safety) the constraint distance of
``N x k`` imagined steps. :func:`imagine` calls the env's own ``_step`` (for a
:class:`~torchrl.envs.TransformedEnv`, the base env's step followed by every transform's
``_step``, exactly as ``env.step`` does) and keeps only those tensors, so the same model, the
same reward functions and the same transforms run, minus the bookkeeping.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase

__all__ = ["imagine", "Imagined", "mask_after_done"]

ActionFn = Callable[[int, TensorDictBase], torch.Tensor]


class Imagined:
    """Per-step tensors of an imagined rollout, each of shape ``[*batch, horizon, ...]``."""

    def __init__(self, actions, rewards, dones, distances, extras):
        self.actions = actions
        self.rewards = rewards
        self.dones = dones
        self.distances = distances
        self.extras = extras

    def returns(self) -> torch.Tensor:
        """Summed reward per trajectory, ignoring rewards after the first ``done``."""
        return mask_after_done(self.rewards, self.dones).sum(-1)

    def min_distance(self) -> torch.Tensor | None:
        """Smallest predicted constraint distance per trajectory (up to its first ``done``)."""
        if self.distances is None:
            return None
        alive = mask_after_done(torch.ones_like(self.distances), self.dones).bool()
        return torch.where(alive, self.distances, torch.full_like(self.distances, torch.inf)).amin(
            -1
        )


def mask_after_done(values: torch.Tensor, dones: torch.Tensor) -> torch.Tensor:
    """Zeroes the entries that follow the first ``done`` along the last dim (the step at which
    ``done`` is first set is kept), as TorchRL's planners do."""
    done = dones.to(torch.int64)
    already_done = done.cumsum(-1) > done
    return torch.where(already_done, torch.zeros_like(values), values)


def _scalar_per_step(value: torch.Tensor, batch_dims: int) -> torch.Tensor:
    # rewards and done flags are [*B, 1]; distances [*B]: bring all to [*B]
    return value.reshape(*value.shape[:batch_dims], -1)[..., 0]


def imagine(
    env: EnvBase,
    start: TensorDictBase,
    horizon: int,
    action_fn: ActionFn,
    *,
    action_key: NestedKey = "action",
    reward_key: NestedKey = "reward",
    done_key: NestedKey = "done",
    distance_key: NestedKey | None = "constraint_distance",
    extra_fn: Callable[[int, TensorDictBase], torch.Tensor] | None = None,
) -> Imagined:
    """Rolls ``start`` (a batch of states) ``horizon`` steps through ``env``.

    ``action_fn(t, td)`` gives the action of step ``t`` from the current state tensordict
    (precomputed sequences index their own tensor; a policy reads ``td``). All trajectories run
    the full horizon; :meth:`Imagined.returns` masks what follows a predicted ``done``.

    Args:
        env (EnvBase): a batch-unlocked env, usually a (transformed)
            :class:`~torchrl_safe.envs.LearnedModelEnv`.
        start (TensorDictBase): the states to start from, batch ``[*B]``.
        horizon (int): number of imagined steps ``k``.
        action_fn (callable): ``(t, td) -> action`` of shape ``[*B, *action_shape]``.

    Keyword Args:
        action_key, reward_key, done_key: the env's keys.
        distance_key (NestedKey): the constraint distance written by the env or a transform;
            ``None`` (or absent from the env's output) to skip it.
        extra_fn (callable): ``(t, td) -> tensor`` recorded per step (e.g. a choice).
    """
    batch_dims = start.batch_dims
    td = start
    actions, rewards, dones, distances, extras = [], [], [], [], []
    for t in range(horizon):
        action = action_fn(t, td)
        td = td.set(action_key, action)
        if extra_fn is not None:
            extras.append(extra_fn(t, td))
        actions.append(action)
        next_td = env._step(td)
        rewards.append(_scalar_per_step(next_td.get(reward_key), batch_dims))
        dones.append(_scalar_per_step(next_td.get(done_key), batch_dims))
        if distance_key is not None:
            distance = next_td.get(distance_key, None)
            if distance is not None:
                distances.append(_scalar_per_step(distance, batch_dims))
        td = next_td
    stack = lambda xs: torch.stack(xs, dim=batch_dims) if xs else None  # noqa: E731
    return Imagined(
        actions=stack(actions),
        rewards=stack(rewards),
        dones=stack(dones),
        distances=stack(distances) if len(distances) == horizon else None,
        extras=stack(extras),
    )
