"""TorchRL transforms for safety: constraint distances, potential-field rewards, violations.

They read only tensordict entries and :mod:`torchrl_safe.constraints`, so the same instances
serve a real env, a batched env and a learned model's imagined states.
"""

from torchrl_safe.transforms.constraint_distance import ConstraintDistance
from torchrl_safe.transforms.potential_field_reward import PotentialFieldReward
from torchrl_safe.transforms.violation_counter import ViolationCounter

__all__ = ["ConstraintDistance", "PotentialFieldReward", "ViolationCounter"]
