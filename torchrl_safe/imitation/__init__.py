"""Imitation for Steps II and III: DAgger as a collector's policy, and behaviour cloning.

:class:`DAggerPolicy` acts in the real env (the expert labels every state; the learner acts
with probability ``1 - beta`` where its shield allows it); :func:`aggregate_and_fit` adds a
round's labelled states to the replay buffer and refits the learner on all of them. Step II
fits ``pi_safe`` to the planner's actions with TorchRL's :class:`BCLoss`; Step III fits the
mixture's choice module to the ChoicePlanner's choices with :class:`ChoiceImitationLoss`.
"""

from torchrl_safe.imitation.bc import REDUCTIONS, BCLoss, ChoiceImitationLoss, WeightedBCLoss
from torchrl_safe.imitation.dagger import (
    EXPERT_ACTED,
    LEARNER_TRIED,
    DAggerPolicy,
    aggregate_and_fit,
)

__all__ = [
    "DAggerPolicy",
    "aggregate_and_fit",
    "LEARNER_TRIED",
    "EXPERT_ACTED",
    "BCLoss",
    "ChoiceImitationLoss",
    "WeightedBCLoss",
    "REDUCTIONS",
]
