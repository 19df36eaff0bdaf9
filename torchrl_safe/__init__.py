"""TorchRL components for model-based safe reinforcement learning.

Importing the package registers its gymnasium ids (``torchrl_safe/SafeReacher-v0``, ...)
with string entry points, so no simulator is imported until a task is made; both
``gym.make("torchrl_safe:torchrl_safe/SafeReacher-v0")`` and ``import torchrl_safe`` followed
by ``gym.make("torchrl_safe/SafeReacher-v0")`` work. The components live in the subpackages
(``torchrl_safe.constraints``, ``torchrl_safe.transforms``, ...), imported on demand.
"""

from torchrl_safe.registration import register_gym_envs

__version__ = "0.1.0"

register_gym_envs()
