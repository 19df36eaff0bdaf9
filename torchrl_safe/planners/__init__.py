"""MPC planners on learned-model envs: random shooting (Step II) and choice sequences (Step III).

Planners write their plan to the tensordict under ``("plan", ...)``; open-loop execution
(:class:`OpenLoopPlanner`) and the safety gate :class:`FallbackPlanner` read it there. The
shields that gate a policy's action (``ShieldedPolicy``) and the mixture's choice labels are
in :mod:`torchrl_safe.actors`.
"""

from torchrl_safe.planners.choice import ChoicePlanner
from torchrl_safe.planners.imagination import (
    Imagined,
    NonFinitePlanError,
    best_candidate,
    imagine,
    imagine_transitions,
    mask_after_done,
    pointwise_model_env,
    rank_safe_first,
)
from torchrl_safe.planners.random_shooting import (
    PLAN_ENTRIES,
    SAMPLING_DISTRIBUTIONS,
    RandomShootingPlanner,
    colored_noise,
    colored_noise_map,
)
from torchrl_safe.planners.shield import FallbackPlanner, OpenLoopPlanner, PredictedSafety

__all__ = [
    "RandomShootingPlanner",
    "ChoicePlanner",
    "OpenLoopPlanner",
    "FallbackPlanner",
    "PredictedSafety",
    "PLAN_ENTRIES",
    "SAMPLING_DISTRIBUTIONS",
    "colored_noise",
    "colored_noise_map",
    "rank_safe_first",
    "best_candidate",
    "NonFinitePlanError",
    "imagine",
    "imagine_transitions",
    "Imagined",
    "mask_after_done",
    "pointwise_model_env",
]
