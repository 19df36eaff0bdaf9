"""The package's gymnasium ids, registered on ``import torchrl_safe``.

Every entry point is a ``"module:Class"`` string, so registering imports no simulator:
gymnasium imports the task's module (and with it MuJoCo or PyBullet) only when
:func:`gymnasium.make` builds the env. This module imports gymnasium alone, which is what
lets ``import torchrl_safe`` register the ids and stay light, as gymnasium plugin packages do.

Each task has four ids: the constrained task, its constraint-free twin (``Free...``), and
of each a flat variant (``...Flat-v0``) whose observation is one ``Box``, the concatenation
of ``observation`` and the task's context keys (see
:class:`~torchrl_safe.envs.ConcatObservation`). The flat ids are for code that reads the
state from a single ``observation`` entry, such as TorchRL's stock recipes.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
from gymnasium.envs.registration import WrapperSpec

__all__ = ["GymTask", "GYM_TASKS", "register_gym_envs", "flat_id"]


@dataclasses.dataclass(frozen=True)
class GymTask:
    """What gymnasium needs to know of one task (the rest lives in its ``TaskSpec``).

    Attributes:
        constrained_id: the id of the constrained task.
        free_id: the id of its constraint-free twin (same dynamics, cost always 0).
        entry_point: ``"module:Class"`` of the env; the class takes ``constrained``.
        max_episode_steps: the time limit of an episode.
        context_keys: the observation entries constant within an episode, in the order the
            flat variants append them after ``observation``.
    """

    constrained_id: str
    free_id: str
    entry_point: str
    max_episode_steps: int
    context_keys: tuple[str, ...]


GYM_TASKS: dict[str, GymTask] = {
    "reacher": GymTask(
        constrained_id="torchrl_safe/SafeReacher-v0",
        free_id="torchrl_safe/FreeReacher-v0",
        entry_point="torchrl_safe.envs.reacher_env:SafeReacherEnv",
        # Reacher-v5's own time limit
        max_episode_steps=50,
        context_keys=("goal",),
    ),
    "racecar": GymTask(
        constrained_id="torchrl_safe/SafeRacecar-v0",
        free_id="torchrl_safe/FreeRacecar-v0",
        entry_point="torchrl_safe.envs.racecar_env:SafeRacecarEnv",
        # 200 steps of 0.05 s: at its top speed of 1.5 m/s the car covers 15 m, several
        # times the farthest goal, so there is time to turn around and go round obstacles
        max_episode_steps=200,
        context_keys=("goal", "obstacles"),
    ),
    "ant": GymTask(
        constrained_id="torchrl_safe/SafeAnt-v0",
        free_id="torchrl_safe/FreeAnt-v0",
        entry_point="torchrl_safe.envs.ant_env:SafeAntEnv",
        # 25 s of simulated time: long enough for a walker to drift into a barrier, half
        # Ant-v5's 1000 so that CPU runs of the curriculum (many episodes) stay affordable
        max_episode_steps=500,
        context_keys=(),
    ),
}


_EXAMPLE = "torchrl_safe/SafeReacher-v0"


def flat_id(env_id: str) -> str:
    """The id of the flat-observation variant of ``env_id``.

    Examples:
        >>> flat_id("torchrl_safe/SafeReacher-v0")
        'torchrl_safe/SafeReacherFlat-v0'
    """
    name, sep, version = env_id.rpartition("-v")
    if not sep or not name.startswith("torchrl_safe/"):
        raise ValueError(f"env_id must be a torchrl_safe id such as {_EXAMPLE!r}, got {env_id!r}.")
    return f"{name}Flat-v{version}"


def register_gym_envs() -> None:
    """Registers every id of :data:`GYM_TASKS` (and its flat variant) that is not yet registered.

    Idempotent: a second call (or a re-import of the package) changes nothing and warns
    about nothing.

    Examples:
        >>> import gymnasium as gym
        >>> register_gym_envs()
        >>> gym.spec("torchrl_safe/FreeReacher-v0").kwargs
        {'constrained': False}
    """
    for task in GYM_TASKS.values():
        flatten = WrapperSpec(
            name="ConcatObservation",
            entry_point="torchrl_safe.envs.flat:ConcatObservation",
            kwargs={"keys": ("observation", *task.context_keys)},
        )
        for env_id, constrained in ((task.constrained_id, True), (task.free_id, False)):
            for variant, wrappers in ((env_id, ()), (flat_id(env_id), (flatten,))):
                if variant in gym.registry:
                    continue
                gym.register(
                    id=variant,
                    entry_point=task.entry_point,
                    max_episode_steps=task.max_episode_steps,
                    additional_wrappers=wrappers,
                    kwargs={"constrained": constrained},
                )
