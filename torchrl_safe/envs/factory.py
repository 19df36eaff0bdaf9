"""``make_env``: a task of the package as a TorchRL env."""

from __future__ import annotations

import gymnasium as gym
from torchrl.data import Unbounded
from torchrl.envs import GymEnv, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader

from torchrl_safe.constraints import Constraint
from torchrl_safe.envs.registry import get_task

__all__ = ["make_env", "make_gym_env", "make_constraint", "SAFETY_INFO_KEYS"]

#: the ``info`` entries every task reports, copied into the tensordicts by ``make_env``.
SAFETY_INFO_KEYS = ("cost", "constraint_distance")


def make_gym_env(task: str, constrained: bool = True, **task_kwargs) -> gym.Env:
    """The raw gymnasium env of ``task`` (with its time limit)."""
    spec = get_task(task)
    env_id = spec.constrained_id if constrained else spec.free_id
    return gym.make(env_id, **task_kwargs)


def make_constraint(task: str, **task_kwargs) -> Constraint:
    """The :class:`Constraint` the constrained ``task`` uses, for the same keyword arguments.

    It is taken from an env built with ``task_kwargs``, so the geometry always matches.
    """
    env = make_gym_env(task, True, **task_kwargs)
    try:
        return env.unwrapped.constraint
    finally:
        env.close()


def make_env(
    task: str,
    constrained: bool = True,
    *,
    device=None,
    seed: int | None = None,
    **task_kwargs,
) -> TransformedEnv:
    """A task of the package as a TorchRL env.

    The env is a :class:`~torchrl.envs.GymEnv` whose tensordicts carry, next to
    ``observation`` and the task's context keys, the step's ``cost`` (0/1) and
    ``constraint_distance`` (signed, > 0 safe), with a :class:`~torchrl.envs.StepCounter`
    and a :class:`~torchrl.envs.RewardSum` (``episode_reward``) on top.

    Args:
        task (str): ``"reacher"``, ``"racecar"`` or ``"ant"``.
        constrained (bool): the constrained task (``True``) or its constraint-free twin,
            whose dynamics are the same and whose cost is always 0.

    Keyword Args:
        device: the device of the env's tensordicts. Default: CPU.
        seed (int): seeds the env if given.
        **task_kwargs: passed to the gymnasium env (e.g. ``render_mode``).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = make_env("reacher", seed=0)
        >>> check_env_specs(env)
        >>> td = env.rollout(3)
        >>> td["next", "cost"].shape, td["next", "constraint_distance"].shape
        (torch.Size([3]), torch.Size([3]))
        >>> env.close()
    """
    if not isinstance(constrained, bool):
        raise TypeError(f"constrained must be a bool, got {constrained!r}.")
    spec = get_task(task)
    env_id = spec.constrained_id if constrained else spec.free_id
    kwargs = {} if device is None else {"device": device}
    base = GymEnv(env_id, **kwargs, **task_kwargs)
    # shape [] per env, as TorchRL's SafetyGymnasiumWrapper writes its ``cost``
    info_spec = {key: Unbounded((), device=base.device) for key in SAFETY_INFO_KEYS}
    base.set_info_dict_reader(default_info_dict_reader(list(SAFETY_INFO_KEYS), spec=info_spec))
    env = TransformedEnv(base, StepCounter())
    env.append_transform(RewardSum())
    if seed is not None:
        env.set_seed(seed)
    return env
