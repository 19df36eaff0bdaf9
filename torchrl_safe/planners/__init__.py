"""MPC planners on learned-model envs: random shooting (Step II) and choice sequences (Step III)."""

from torchrl_safe.planners.choice import ChoicePlanner
from torchrl_safe.planners.imagination import Imagined, imagine, mask_after_done
from torchrl_safe.planners.random_shooting import RandomShootingPlanner

__all__ = ["RandomShootingPlanner", "ChoicePlanner", "imagine", "Imagined", "mask_after_done"]
