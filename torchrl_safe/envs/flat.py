"""A gymnasium wrapper that puts the whole state of a task in one ``Box`` observation."""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = ["ConcatObservation"]


class ConcatObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Replaces a ``Dict`` observation by the concatenation of some of its entries.

    .. math::

        o_\\text{flat} = \\left[\\,o_{k_1}, o_{k_2}, \\dots\\,\\right]

    each entry flattened, in the order of ``keys``. The tasks' flat ids
    (``torchrl_safe/SafeReacherFlat-v0``, ...) apply it with ``keys`` = ``observation``
    followed by the context keys, so the robot state keeps its indices (a constraint's
    ``position_indices`` still apply to the flat vector) and the goal and obstacles come
    after it. Code that reads the state from one ``observation`` entry, as TorchRL's stock
    recipes do, then sees the context too. ``info`` (with ``cost`` and
    ``constraint_distance``) is passed on unchanged.

    Args:
        env (gym.Env): an env whose observation space is a ``Dict`` of ``Box`` entries.

    Keyword Args:
        keys (sequence of str): the entries to concatenate, at least one.

    Examples:
        >>> import gymnasium as gym
        >>> import torchrl_safe  # registers the ids
        >>> env = gym.make("torchrl_safe/SafeReacherFlat-v0")
        >>> env.observation_space.shape  # 8 of the arm, 2 of the goal
        (10,)
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, sorted(k for k in info if k in ("cost", "constraint_distance"))
        ((10,), ['constraint_distance', 'cost'])
        >>> env.close()
    """

    def __init__(self, env: gym.Env, *, keys: Sequence[str]):
        space = env.observation_space
        if not isinstance(space, spaces.Dict):
            raise TypeError(f"env must have a Dict observation space, got {space!r}.")
        if isinstance(keys, str) or len(keys) == 0:
            raise ValueError(f"keys must be a non-empty sequence of str, got {keys!r}.")
        missing = [k for k in keys if k not in space.spaces]
        if missing:
            raise ValueError(f"keys must be among {sorted(space.spaces)}, got {list(keys)!r}.")
        not_box = [k for k in keys if not isinstance(space[k], spaces.Box)]
        if not_box:
            raise TypeError(f"the entries to concatenate must be Box spaces, {not_box} are not.")
        gym.utils.RecordConstructorArgs.__init__(self, keys=tuple(keys))
        gym.ObservationWrapper.__init__(self, env)
        self.keys = tuple(keys)
        boxes = [space[k] for k in self.keys]
        self.observation_space = spaces.Box(
            low=np.concatenate([b.low.reshape(-1) for b in boxes]).astype(np.float32),
            high=np.concatenate([b.high.reshape(-1) for b in boxes]).astype(np.float32),
            dtype=np.float32,
        )

    def observation(self, observation: dict) -> np.ndarray:
        return np.concatenate(
            [np.asarray(observation[k], dtype=np.float32).reshape(-1) for k in self.keys]
        )
