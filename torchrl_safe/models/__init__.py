"""Learned dynamics of Step I: :class:`DynamicsModel`, its :class:`DynamicsLoss` and trainer.

The model predicts the next observation from (observation, action) through a normalised state
delta, optionally as an ensemble or a Gaussian; :class:`DynamicsLoss` is its regression
objective as a TorchRL ``LossModule``; :class:`DynamicsTrainer` fits it on real transitions
with a held-out split and early stopping (thesis chapter 3, Algorithm 3 line 3).
"""

from torchrl_safe.models.dynamics import MEMBER_MODES, DynamicsModel, EnsembleLinear
from torchrl_safe.models.loss import DynamicsLoss
from torchrl_safe.models.mlp import ConcatInputs, MultiInputMLP
from torchrl_safe.models.trainer import DynamicsTrainer, train_val_gap, transitions_from

__all__ = [
    "ConcatInputs",
    "MultiInputMLP",
    "DynamicsLoss",
    "DynamicsModel",
    "DynamicsTrainer",
    "EnsembleLinear",
    "MEMBER_MODES",
    "train_val_gap",
    "transitions_from",
]
