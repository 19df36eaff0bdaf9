"""MPC planners on learned-model envs: random shooting (Step II) and choice sequences (Step III)."""

from torchrl_safe.planners.choice import ChoicePlanner
from torchrl_safe.planners.imagination import (
    Imagined,
    imagine,
    mask_after_done,
    pointwise_model_env,
    rank_safe_first,
)
from torchrl_safe.planners.random_shooting import RandomShootingPlanner
from torchrl_safe.planners.shield import (
    FallbackPlanner,
    OpenLoopPlanner,
    PredictedSafety,
    ShieldedPolicy,
)

__all__ = [
    "RandomShootingPlanner",
    "ChoicePlanner",
    "OpenLoopPlanner",
    "FallbackPlanner",
    "PredictedSafety",
    "ShieldedPolicy",
    "rank_safe_first",
    "imagine",
    "Imagined",
    "mask_after_done",
    "pointwise_model_env",
]
