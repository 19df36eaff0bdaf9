"""Imitation for Steps II and III: the :class:`DAgger` loop and behaviour-cloning losses.

Step II fits ``pi_safe`` to the planner's actions with TorchRL's :class:`BCLoss`; Step III fits
the mixture's choice module to the ChoicePlanner's choices with :class:`ChoiceImitationLoss`.
"""

from torchrl_safe.imitation.bc import REDUCTIONS, BCLoss, ChoiceImitationLoss
from torchrl_safe.imitation.dagger import BetaSchedule, DAgger

__all__ = ["DAgger", "BetaSchedule", "BCLoss", "ChoiceImitationLoss", "REDUCTIONS"]
