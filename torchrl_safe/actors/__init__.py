"""Actors of Step III: :class:`MixtureActor`, the choice module over sub-policies (eq. 4.1)."""

from torchrl_safe.actors.mixture import EVALUATE, FREE, MODES, SAFE, MixtureActor

__all__ = ["MixtureActor", "FREE", "SAFE", "MODES", "EVALUATE"]
