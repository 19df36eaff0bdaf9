r"""``DynamicsLoss``: the regression objective of a :class:`DynamicsModel`, as a TorchRL loss."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives import LossModule

from torchrl_safe.models.dynamics import DynamicsModel

__all__ = ["DynamicsLoss"]


def _next(key: NestedKey) -> NestedKey:
    return unravel_key(("next", key))


class DynamicsLoss(LossModule):
    r"""Per-member regression loss of a :class:`DynamicsModel` on transitions.

    Each transition :math:`(s, a, s')` is brought to the model's normalised units,
    :math:`x = ([s, a] - \mu_{in}) / \sigma_{in}` and
    :math:`y = (s' - s - \mu_\Delta) / \sigma_\Delta`, and member :math:`e` is scored on its
    rows by the mean squared error of its predicted delta (thesis chapter 3 and Algorithm 3,
    line 3),

    .. math::

        \mathcal L_e = \frac{1}{u\,d} \sum_{i, j} \big(f_{\theta_e}(x_i)_j - y_{ij}\big)^2,

    or, for a probabilistic model with mean :math:`\mu` and bounded log-variance :math:`l`,
    by the Gaussian negative log-likelihood without its constant,
    :math:`\mathcal L_e = \frac{1}{2ud}\sum_{i,j}\big[(\mu_{ij} - y_{ij})^2 e^{-l_{ij}}
    + l_{ij}\big]`. The optimised total sums the members (so each member's gradient is that of
    its own loss) and, for a probabilistic model, adds the PETS penalty that keeps the
    learnable log-variance bounds tight:

    .. math::

        \texttt{loss\_dynamics} = \sum_e \mathcal L_e
        + w \Big(\sum l_{max} - \sum l_{min}\Big).

    The input tensordict holds raw transitions (``observation``, ``action`` and
    ``("next", "observation")``, or the keys set with ``set_keys``) with batch size ``[N]``,
    which every member sees, or ``[E, N]`` with ``E`` the ensemble size, member :math:`e`
    seeing row :math:`e` (differently shuffled minibatches, as
    :class:`~torchrl_safe.models.DynamicsTrainer` feeds them). Other layouts are refused:
    flatten a collector's ``[n_envs, T]`` batch with ``reshape(-1)`` first.

    Output entries: ``loss_dynamics`` (the scalar above) and ``member_loss`` (``[E]``, the
    :math:`\mathcal L_e` without the penalty, detached, for logging and validation).

    Args:
        model (DynamicsModel): the model to fit, a submodule of the loss (shared, not
            copied): an optimiser over ``model.parameters()`` or ``loss.parameters()`` trains
            it, and a refitted normaliser is used at once.

    Keyword Args:
        log_var_bound_weight (float): :math:`w`, >= 0; used by probabilistic models only.
            Default 0.01.

    Keys (``loss.set_keys(...)``): ``observation``, ``action`` (defaults: the model's
    ``in_keys``) and ``next_observation`` (default ``("next", <observation key>)``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> model = DynamicsModel(3, 1, hidden_sizes=(8,), ensemble_size=2)
        >>> loss = DynamicsLoss(model)
        >>> s, a = torch.randn(16, 3), torch.randn(16, 1)
        >>> data = TensorDict(
        ...     {"observation": s, "action": a, "next": {"observation": s + a}}, [16]
        ... )
        >>> out = loss(data)
        >>> out["loss_dynamics"].shape, out["member_loss"].shape
        (torch.Size([]), torch.Size([2]))
        >>> out["loss_dynamics"].backward()
        >>> per_member = data[torch.randint(16, (2, 8))]  # member e gets its own 8 rows
        >>> loss(per_member)["member_loss"].shape
        torch.Size([2])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            observation (NestedKey): the state. Defaults to ``"observation"``.
            action (NestedKey): the action. Defaults to ``"action"``.
            next_observation (NestedKey): the transition's own next state. Defaults to
                ``("next", "observation")``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        next_observation: NestedKey = ("next", "observation")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_dynamics", "member_loss"]

    model: DynamicsModel

    def __init__(self, model: DynamicsModel, *, log_var_bound_weight: float = 0.01):
        name = type(self).__name__
        if not isinstance(model, DynamicsModel):
            raise TypeError(f"{name}: model must be a DynamicsModel, got {type(model).__name__}.")
        if (
            isinstance(log_var_bound_weight, bool)
            or not isinstance(log_var_bound_weight, (int, float))
            or not log_var_bound_weight >= 0
        ):
            raise ValueError(
                f"{name}: log_var_bound_weight must be a float >= 0, got {log_var_bound_weight!r}."
            )
        super().__init__()
        # A plain submodule, not convert_to_functional: swapping the parameters in with
        # to_module at every call doubled the trainer's step time on small models, and the
        # fit needs no functional (vmapped or target) copy of them.
        self.model = model
        self.log_var_bound_weight = float(log_var_bound_weight)
        self.set_keys(
            observation=model.observation_key,
            action=model.action_key,
            next_observation=_next(model.observation_key),
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator

    @property
    def in_keys(self):
        keys = self.tensor_keys
        return [keys.observation, keys.action, keys.next_observation]

    def _member_rows(self, tensordict: TensorDictBase) -> None:
        batch, members = tensordict.batch_size, self.model.ensemble_size
        if len(batch) == 1 or (len(batch) == 2 and batch[0] == members):
            return
        raise ValueError(
            f"{type(self).__name__}: the transitions must have batch size [N] (shared by all "
            f"members) or [E, N] with E = ensemble_size = {members}, got {list(batch)}; "
            "flatten other layouts with reshape(-1)."
        )

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes ``loss_dynamics`` and ``member_loss`` on a batch of raw transitions."""
        self._member_rows(tensordict)
        keys = self.tensor_keys
        obs = tensordict.get(keys.observation)
        model = self.model
        x = model.normalize_inputs(obs, tensordict.get(keys.action))
        target = model.normalize_target(obs, tensordict.get(keys.next_observation))
        mean, log_var = model.ensemble_forward(x)
        sq = (mean - target).pow(2)
        if log_var is None:
            per_member = sq.mean(dim=(-2, -1))
        else:
            per_member = 0.5 * (sq * torch.exp(-log_var) + log_var).mean(dim=(-2, -1))
        # summing keeps each member's gradient that of its own loss
        loss = per_member.sum()
        if self.log_var_bound_weight and model.probabilistic:
            penalty = model.max_log_var.sum() - model.min_log_var.sum()
            loss = loss + self.log_var_bound_weight * penalty
        return TensorDict({"loss_dynamics": loss, "member_loss": per_member.detach()})
