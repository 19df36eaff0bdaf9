"""The package's tasks as gymnasium envs and TorchRL envs.

Importing this module registers the gymnasium ids under the ``torchrl_safe/`` namespace.
"""

from torchrl_safe.envs import (
    ant,  # noqa: F401  (registers the task)
    racecar,  # noqa: F401  (registers the task)
    reacher,  # noqa: F401  (registers the task)
)
from torchrl_safe.envs.ant import SafeAntEnv
from torchrl_safe.envs.base import TaskSpec
from torchrl_safe.envs.factory import SAFETY_INFO_KEYS, make_constraint, make_env, make_gym_env
from torchrl_safe.envs.learned_model_env import LearnedModelEnv
from torchrl_safe.envs.racecar import SafeRacecarEnv
from torchrl_safe.envs.reacher import SafeReacherEnv
from torchrl_safe.envs.registry import TASKS, get_task

__all__ = [
    "TASKS",
    "LearnedModelEnv",
    "TaskSpec",
    "get_task",
    "make_env",
    "make_gym_env",
    "make_constraint",
    "SAFETY_INFO_KEYS",
    "SafeReacherEnv",
    "SafeAntEnv",
    "SafeRacecarEnv",
]
