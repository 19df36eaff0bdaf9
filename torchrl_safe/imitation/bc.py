"""Behaviour-cloning losses: actions (TorchRL's ``BCLoss``) and choices (``ChoiceImitationLoss``).

Action imitation (Step II, ``pi_safe`` learning the planner's actions) is TorchRL's
:class:`~torchrl.objectives.BCLoss`, re-exported here rather than written again: it regresses
a deterministic learner's ``action`` on the expert's by MSE and, for a learner that writes
``loc``/``scale`` (a ``ProbabilisticActor``), minimises the negative log-likelihood
:math:`-\\log \\pi_\\theta(a^* \\mid s)` (the Gaussian NLL for a ``Normal``). Choice imitation
(Step III) reads the prediction and the label at *different* keys (``choice_logits`` vs
``choice``), which ``BCLoss`` cannot do, hence :class:`ChoiceImitationLoss`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import BCLoss, LossModule

from torchrl_safe._utils import batch_entry

__all__ = ["BCLoss", "ChoiceImitationLoss", "WeightedBCLoss", "REDUCTIONS"]

#: accepted values of ``reduction``.
REDUCTIONS = ("mean", "sum", "none")


class ChoiceImitationLoss(LossModule):
    """Cross-entropy of a choice module's logits against the expert's choice labels.

    .. math::

        \\mathcal{L}(\\theta) = -\\frac{1}{|D|} \\sum_{(s, m^*) \\in D}
        w_{m^*} \\log c_\\theta(m^* \\mid s)

    with :math:`c_\\theta = \\mathrm{softmax}(\\text{choice\\_logits})` and optional class
    weights :math:`w` (default 1; useful when one choice is rare, e.g. SAFE far from the
    obstacles). This is Algorithm 3 line 26: the choice module learns, by imitation, the first
    choice :math:`m_t^*` of the ChoicePlanner's best choice sequence. With ``reduction="mean"``
    and class weights the mean is weighted, as in :func:`torch.nn.functional.cross_entropy`.

    Output entries: ``loss_choice`` and ``choice_accuracy`` (the fraction of labels that are
    the argmax of the logits, detached, for logging).

    Args:
        choice_network (TensorDictModuleBase): reads the state and writes ``choice_logits``
            ``[*B, n]``, e.g. ``MixtureActor.choice_module``. Its parameters are the loss's
            (shared, not copied), so an optimiser over ``loss.parameters()`` trains it.

    Keyword Args:
        class_weights (sequence of float, optional): :math:`w`, one non-negative weight per
            choice. Default ``None`` (all 1).
        label_smoothing (float): in ``[0, 1)``, passed to ``cross_entropy``. Default 0.
        reduction (str): ``"mean"`` (default), ``"sum"`` or ``"none"`` (``[*B]``).

    Keys (``loss.set_keys(...)``): ``choice`` (the int label, ``[*B]`` or ``[*B, 1]``) and
    ``choice_logits`` (what the network writes). Defaults ``"choice"``, ``"choice_logits"``.

    Reference: thesis section 4.4.3 and Algorithm 3, lines 15 to 26.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> net = TensorDictModule(
        ...     torch.nn.Linear(3, 2), in_keys=["observation"], out_keys=["choice_logits"]
        ... )
        >>> loss = ChoiceImitationLoss(net)
        >>> data = TensorDict(
        ...     {"observation": torch.randn(8, 3), "choice": torch.randint(2, (8,))}, [8]
        ... )
        >>> out = loss(data)
        >>> out["loss_choice"].shape, 0 <= float(out["choice_accuracy"]) <= 1
        (torch.Size([]), True)
        >>> out["loss_choice"].backward()
        >>> sorted(loss.in_keys)
        ['choice', 'observation']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            choice (NestedKey): the expert's choice label. Defaults to ``"choice"``.
            choice_logits (NestedKey): the network's logits. Defaults to ``"choice_logits"``.
        """

        choice: NestedKey = "choice"
        choice_logits: NestedKey = "choice_logits"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_choice", "choice_accuracy"]

    choice_network: TensorDictModuleBase
    choice_network_params: TensorDictParams
    target_choice_network_params: TensorDictParams

    def __init__(
        self,
        choice_network: TensorDictModuleBase,
        *,
        class_weights: Sequence[float] | None = None,
        label_smoothing: float = 0.0,
        reduction: str = "mean",
    ):
        name = type(self).__name__
        if not isinstance(choice_network, TensorDictModuleBase):
            raise TypeError(
                f"{name}: choice_network must be a TensorDictModuleBase writing choice logits, "
                f"got {type(choice_network).__name__}."
            )
        if reduction not in REDUCTIONS:
            raise ValueError(f"{name}: reduction must be one of {REDUCTIONS}, got {reduction!r}.")
        if not (isinstance(label_smoothing, (int, float)) and 0.0 <= label_smoothing < 1.0):
            raise ValueError(
                f"{name}: label_smoothing must be a number in [0, 1), got {label_smoothing!r}."
            )
        weights = None
        if class_weights is not None:
            weights = torch.as_tensor(class_weights, dtype=torch.float32)
            if weights.ndim != 1 or weights.numel() < 2 or not bool((weights >= 0).all()):
                raise ValueError(
                    f"{name}: class_weights must be a sequence of >= 2 non-negative floats, "
                    f"one per choice, got {class_weights!r}."
                )
        super().__init__()
        self._in_keys = None
        self.convert_to_functional(choice_network, "choice_network")
        # a buffer, so that it follows the loss's .to(device) and is in its state_dict
        self.register_buffer("class_weights", weights)
        self.label_smoothing = float(label_smoothing)
        self.reduction = reduction

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator

    def _set_in_keys(self):
        keys = [self.tensor_keys.choice]
        keys += [k for k in self.choice_network.in_keys if k not in keys]
        self._in_keys = keys

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None  # recomputed from the new keys on next access

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes ``loss_choice`` and ``choice_accuracy`` on a batch of labelled states."""
        label = tensordict.get(self.tensor_keys.choice)
        batch = tensordict.batch_size
        if label.shape == (*batch, 1):
            label = label.squeeze(-1)
        if label.shape != batch or label.is_floating_point():
            raise ValueError(
                f"{type(self).__name__}: the label {self.tensor_keys.choice!r} must be an "
                f"integer tensor of shape [*B] or [*B, 1] = {list(batch)}, got "
                f"{label.dtype} {list(label.shape)}."
            )
        label = label.long()
        with self.choice_network_params.to_module(self.choice_network):
            logits = self.choice_network(tensordict.copy()).get(self.tensor_keys.choice_logits)
        n = logits.shape[-1]
        if self.class_weights is not None and self.class_weights.numel() != n:
            raise ValueError(
                f"{type(self).__name__}: class_weights has {self.class_weights.numel()} entries "
                f"but the logits have {n} choices."
            )
        flat_logits = logits.reshape(-1, n)
        flat_label = label.reshape(-1)
        loss = F.cross_entropy(
            flat_logits,
            flat_label,
            weight=self.class_weights,
            label_smoothing=self.label_smoothing,
            reduction=self.reduction,
        )
        if self.reduction == "none":
            loss = loss.reshape(batch)
        accuracy = (flat_logits.detach().argmax(-1) == flat_label).float().mean()
        out = TensorDict({"loss_choice": loss, "choice_accuracy": accuracy})
        self._clear_weakrefs(tensordict, out, "choice_network_params")
        return out


class WeightedBCLoss(BCLoss):
    """TorchRL's :class:`~torchrl.objectives.BCLoss` with a weight per labelled state.

    .. math::

        \\mathcal{L}(\\theta) = \\frac{\\sum_{s \\in B} w(s)\\, \\ell_\\theta(s)}
        {\\sum_{s \\in B} w(s)}

    where :math:`\\ell_\\theta(s)` is ``BCLoss``'s per-state loss (the MSE averaged over the
    action's dimensions for a deterministic learner, the negative log-likelihood for a
    probabilistic one) and :math:`w(s) \\ge 0` is read from the batch at ``weight_key``. With
    every weight equal it is ``BCLoss`` with ``reduction="mean"``. Why: the expert's labels
    that matter most can be a small share of the data (on Racecar, the states a few steps
    from an obstacle among many far from it, where pi_safe only brakes); weights computed
    when the states are labelled move the fit towards them without dropping the rest.

    Args:
        actor_network (TensorDictModule): the learner, as for ``BCLoss``.

    Keyword Args:
        weight_key (NestedKey): the per-state weight, ``[*B]`` or ``[*B, 1]``, stored with the
            labels (e.g. in the replay buffer). Default ``"bc_weight"``.
        loss_function: as for ``BCLoss`` (default: MSE for a deterministic learner).

    Output entries: ``loss_bc`` (the weighted mean) and ``bc_weight_mean`` (the batch's mean
    weight, detached, for logging).

    Reference: the imitation of the safeguarding planner, thesis section 4.4.2 and Algorithm 3
    (unweighted there); the per-state weights are an addition of this library.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> learner = TensorDictModule(torch.nn.Linear(3, 2), ["observation"], ["action"])
        >>> loss = WeightedBCLoss(learner)
        >>> data = TensorDict(
        ...     {
        ...         "observation": torch.randn(8, 3),
        ...         "action": torch.randn(8, 2),
        ...         "bc_weight": torch.ones(8),
        ...     },
        ...     [8],
        ... )
        >>> out = loss(data)
        >>> torch.allclose(out["loss_bc"], BCLoss(learner)(data)["loss_bc"])
        True
        >>> out["loss_bc"].backward()
        >>> "bc_weight" in loss.in_keys
        True
    """

    def __init__(self, actor_network, *, weight_key: NestedKey = "bc_weight", loss_function=None):
        super().__init__(actor_network, loss_function=loss_function, reduction="none")
        self.weight_key = weight_key
        # the per-state losses are reduced here, with the weights; a mask entry of the batch
        # ("auto") would drop rows before that and misalign them with the weights
        self.loss_mask_key = None

    def _set_in_keys(self):
        super()._set_in_keys()
        if self.weight_key not in self._in_keys:
            self._in_keys.append(self.weight_key)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes the weighted ``loss_bc`` (and ``bc_weight_mean``) on a labelled batch."""
        batch = tensordict.batch_size
        weight = tensordict.get(self.weight_key, default=None)
        if weight is None:
            raise KeyError(
                f"{type(self).__name__}: the batch has no weight entry {self.weight_key!r} "
                f"(weight_key); store one with the labels."
            )
        weight = batch_entry(
            weight, batch, f"{type(self).__name__}: the weight {self.weight_key!r}"
        )
        per_state = super().forward(tensordict).get("loss_bc")
        # elementwise losses (MSE) carry the action's dimensions: one loss per state
        per_state = per_state.reshape(*batch, -1).mean(-1)
        weight = weight.to(per_state.dtype)
        loss = (weight * per_state).sum() / weight.sum().clamp_min(1e-12)
        return TensorDict({"loss_bc": loss, "bc_weight_mean": weight.mean().detach()})
