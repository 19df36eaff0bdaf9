"""Actors: :class:`MixtureActor`, the choice module over sub-policies of Step III (eq. 4.1),
:class:`GoalDetour` (a goal-conditioned policy steered off its goal), the shields that gate
one policy's action by a safety check and another policy, and the tensor-level deployment of
a trained actor (:func:`deploy`)."""

from torchrl_safe.actors.deployed import (
    DEPLOYABLE_DISTRIBUTIONS,
    DeployedMixture,
    DeployedPolicy,
    deploy,
)
from torchrl_safe.actors.goal_detour import GoalDetour
from torchrl_safe.actors.mixture import (
    EVALUATE,
    FREE,
    MODES,
    SAFE,
    MixtureActor,
    deterministic_choice,
)
from torchrl_safe.actors.shielded import ChoiceOverride, ShieldedPolicy

__all__ = [
    "MixtureActor",
    "deterministic_choice",
    "GoalDetour",
    "FREE",
    "SAFE",
    "MODES",
    "EVALUATE",
    "ShieldedPolicy",
    "ChoiceOverride",
    "deploy",
    "DeployedPolicy",
    "DeployedMixture",
    "DEPLOYABLE_DISTRIBUTIONS",
]
