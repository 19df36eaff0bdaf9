"""Unsafe-set geometry: signed distances as torch functions of a tensordict.

Nothing here knows about envs: the same constraint scores real and predicted states.
"""

from torchrl_safe.constraints.base import Constraint, UnionConstraint
from torchrl_safe.constraints.shapes import BoxObstacle, CircleObstacles, ParallelBarriers

__all__ = ["Constraint", "UnionConstraint", "ParallelBarriers", "BoxObstacle", "CircleObstacles"]
