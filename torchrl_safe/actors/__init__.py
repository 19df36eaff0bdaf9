"""Actors: :class:`MixtureActor`, the choice module over sub-policies of Step III (eq. 4.1),
and the shields that gate one policy's action by a safety check and another policy."""

from torchrl_safe.actors.mixture import EVALUATE, FREE, MODES, SAFE, MixtureActor
from torchrl_safe.actors.shielded import ChoiceOverride, ShieldedPolicy

__all__ = [
    "MixtureActor",
    "FREE",
    "SAFE",
    "MODES",
    "EVALUATE",
    "ShieldedPolicy",
    "ChoiceOverride",
]
