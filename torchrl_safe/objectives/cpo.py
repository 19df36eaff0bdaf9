r"""``CPOLoss``: the networks, keys and critic losses of Constrained Policy Optimization.

The policy step itself is :class:`~torchrl_safe.objectives.CPOUpdate` (Achiam et al., 2017),
in :mod:`torchrl_safe.objectives.cpo_update`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives.utils import ValueEstimators

from torchrl_safe.objectives._common import (
    CostCriticMixin,
    CostKeys,
    _TrustRegionLossBase,
    check_cost_limit,
    critic_regression,
    pop_cost_hyperparams,
    set_gae_keys,
)

__all__ = ["CPOLoss"]


class CPOLoss(CostCriticMixin, _TrustRegionLossBase):
    r"""Constrained Policy Optimization's loss: the reward and cost critics' regression.

    CPO (Achiam et al., 2017) moves the policy by a constrained natural-gradient step, not by
    the gradient of a loss: that step is :class:`~torchrl_safe.objectives.CPOUpdate`, built on
    this loss. The loss holds the three networks, the cost limit :math:`d`, the GAEs and the
    keys, and its :meth:`forward` gives what a gradient does move, the critics' losses

    .. math::

        L_V = \mathbb{E}\big[\ell(V(s), \hat V^\text{targ})\big], \qquad
        L_{V_C} = \mathbb{E}\big[\ell(V_C(s), \hat V_C^\text{targ})\big],

    with :math:`\ell` the ``loss_critic_type`` distance and the targets TorchRL's GAE value
    targets of the reward and of the cost. A recipe regresses the critics on them with its
    own optimiser, as TorchRL keeps optimisers out of its losses.

    **The cost limit** :math:`d` bounds the expected *undiscounted* episode cost, the number
    of violating steps per episode with 0/1 costs (the Safety-Gym convention, e.g.
    :math:`d = 25`). The cost advantage :math:`\hat A_C` is TorchRL's GAE on the cost with
    ``cost_gamma`` (default: the reward's gamma); :math:`\hat T \hat A_C` approximates the
    change of the undiscounted episode cost, with the bias of a discounted advantage when
    ``cost_gamma < 1``. For the policy step (:meth:`surrogate_advantages`), :math:`\hat A_C` is
    centred but never rescaled (its scale is that of the constraint) and :math:`\hat A_R` is
    standardised when ``normalize_advantage``.

    Args:
        actor_network (ProbabilisticTensorDictSequential): the policy, e.g. a TorchRL
            ``ProbabilisticActor``; it must provide ``get_dist``.
        critic_network (TensorDictModule): the reward critic, writing ``value`` (default
            ``"state_value"``).
        cost_critic_network (TensorDictModule): the cost critic, writing ``cost_value``
            (default ``"cost_value"``). The three networks must not share parameters: the
            policy step moves the actor alone and the regression the critics alone.

    Keyword Args:
        cost_limit (float): :math:`d \ge 0`, the limit on the expected episode cost.
        normalize_advantage (bool): standardise the reward advantage. Default: ``True``.
        center_cost_advantage (bool): subtract the mean of the cost advantage (lowers the
            variance of the constraint gradient without biasing it). Default: ``True``.
        loss_critic_type (str): ``"l2"``, ``"l1"`` or ``"smooth_l1"``. Default: ``"l2"``.
        log_explained_variance (bool): also return the critics' explained variance
            (detached), as TorchRL's ``ClipPPOLoss`` does. Default: ``True``.
        cost_key (NestedKey, optional): the per-step cost under ``"next"``; the same as
            ``set_keys(cost=...)``. Default: ``"cost"``.

    The reward and cost GAEs are built by :meth:`make_value_estimator` (default
    ``gamma=0.99, lmbda=0.95``; ``cost_gamma`` / ``cost_lmbda`` default to those).

    A recipe's update, per collected batch ``data`` of shape ``[envs, T]`` (whole
    trajectories: GAE runs along the time dimension)::

        update = CPOUpdate(loss, max_kl=0.01)
        optimizer = torch.optim.Adam([*critic.parameters(), *cost_critic.parameters()])
        info = update(data)        # the policy step; writes the advantages and targets
        for minibatch in ...:      # then the critics, on the targets of the old critics
            out = loss(minibatch)
            (out["loss_critic"] + out["loss_cost_critic"]).backward()
            optimizer.step(); optimizer.zero_grad()

    Reference: J. Achiam, D. Held, A. Tamar, P. Abbeel, *Constrained Policy Optimization*,
    ICML 2017, arXiv:1705.10528.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
        >>> _ = torch.manual_seed(0)
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor()),
        ...                      in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=TanhNormal)
        >>> critic = ValueOperator(torch.nn.Linear(3, 1), in_keys=["observation"])
        >>> cost_critic = ValueOperator(torch.nn.Linear(3, 1), in_keys=["observation"],
        ...                             out_keys=["cost_value"])
        >>> loss = CPOLoss(actor, critic, cost_critic, cost_limit=1.0)
        >>> loss.make_value_estimator(gamma=0.99, lmbda=0.95)  # doctest: +ELLIPSIS
        CPOLoss(...)
        >>> B, T = 4, 5
        >>> done = torch.zeros(B, T, 1, dtype=torch.bool); done[:, -1] = True  # time limit
        >>> data = TensorDict({
        ...     "observation": torch.randn(B, T, 3),
        ...     "next": {"observation": torch.randn(B, T, 3), "reward": torch.randn(B, T, 1),
        ...              "cost": (torch.rand(B, T) < 0.3).float(), "done": done,
        ...              "terminated": torch.zeros_like(done)}}, [B, T])
        >>> out = loss(data)
        >>> sorted(out.keys())
        ['cost_explained_variance', 'explained_variance', 'loss_cost_critic', 'loss_critic']
        >>> (out["loss_critic"] + out["loss_cost_critic"]).backward()
        >>> critic.module.weight.grad is not None
        True
    """

    @dataclass
    class _AcceptedKeys(CostKeys, _TrustRegionLossBase._AcceptedKeys):
        """The tensordict keys of :class:`CPOLoss`: the reward's, as :class:`TRPOLoss` has
        them, and the cost's (:class:`~torchrl_safe.objectives._common.CostKeys`)."""

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    # the reward's keys, GAE, masks and advantage are _TrustRegionLossBase's; the mixin and
    # this class add the cost's
    _method = "CPO"
    _next_keys = (*_TrustRegionLossBase._next_keys, "cost")

    cost_critic_network: TensorDictModule

    def __init__(
        self,
        actor_network: TensorDictModule,
        critic_network: TensorDictModule,
        cost_critic_network: TensorDictModule,
        *,
        cost_limit: float,
        normalize_advantage: bool = True,
        center_cost_advantage: bool = True,
        loss_critic_type: str = "l2",
        log_explained_variance: bool = True,
        cost_key: NestedKey | None = None,
    ):
        self._cost_value_estimator = None
        super().__init__(
            {
                "actor_network": actor_network,
                "critic_network": critic_network,
                "cost_critic_network": cost_critic_network,
            },
            normalize_advantage=normalize_advantage,
            loss_critic_type=loss_critic_type,
        )
        self.cost_limit = check_cost_limit(cost_limit)
        self.center_cost_advantage = bool(center_cost_advantage)
        self.log_explained_variance = bool(log_explained_variance)
        if cost_key is not None:
            self.set_keys(cost=cost_key)

    def _fixed_out_keys(self) -> list[str]:
        keys = ["loss_critic", "loss_cost_critic"]
        if self.log_explained_variance:
            keys += ["explained_variance", "cost_explained_variance"]
        return keys

    # -- value estimation -------------------------------------------------------------------

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        super()._forward_value_estimator_keys(**kwargs)
        set_gae_keys(getattr(self, "_cost_value_estimator", None), self.tensor_keys, cost=True)

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """Builds TorchRL's GAE for the reward and for the cost.

        Args:
            value_type: only ``ValueEstimators.GAE`` (the default) is supported.
            **hyperparams: ``gamma`` and ``lmbda`` (default 0.99 and 0.95), ``cost_gamma``
                and ``cost_lmbda`` (default: ``gamma`` and ``lmbda``), ``device``, and any
                other keyword argument of :class:`~torchrl.objectives.value.GAE` (for both).
        """
        hp = dict(hyperparams)
        cost_gamma, cost_lmbda = pop_cost_hyperparams(hp)
        super().make_value_estimator(value_type, **hp)
        # the cost GAE takes every other GAE argument of the reward's
        shared = {k: v for k, v in hp.items() if k not in ("gamma", "lmbda")}
        self._make_cost_value_estimator(cost_gamma, cost_lmbda, **shared)
        return self

    def compute_advantages(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the reward and cost advantages and value targets into ``tensordict``.

        Args:
            tensordict (TensorDictBase): on-policy transitions, batch ``[*B, T]`` (time last).

        Returns:
            the same tensordict.
        """
        cost = self._read_cost(tensordict)
        super().compute_advantages(tensordict)
        self._compute_cost_advantage(tensordict, cost)
        return tensordict

    # -- what the policy step reads ---------------------------------------------------------

    def surrogate_advantages(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        r"""The reward and cost advantages of the policy step's surrogates, flat and detached.

        :math:`\hat A_R` standardised (``normalize_advantage``, std floored) and
        :math:`\hat A_C` centred (``center_cost_advantage``).
        """
        (advantage,) = super().surrogate_advantages(tensordict)
        cost_advantage = tensordict.get(self.tensor_keys.cost_advantage).reshape(-1).detach()
        if self.center_cost_advantage:
            cost_advantage = cost_advantage - cost_advantage.mean()
        return advantage, cost_advantage

    # -- critic losses ----------------------------------------------------------------------

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The critics' regression losses on their GAE targets.

        The targets are computed first if the input lacks them (then it must hold whole
        trajectories). The targets are detached: only the critics get gradients.

        Returns:
            TensorDict: ``loss_critic`` and ``loss_cost_critic`` (scalars) and, with
            ``log_explained_variance``, ``explained_variance`` and
            ``cost_explained_variance`` (detached).
        """
        tensordict = tensordict.clone(False)
        if not self._has_targets(tensordict, advantages=False):
            self.compute_advantages(tensordict)
        keys = self.tensor_keys
        out = {}
        for name, net, value_key, target_key in (
            ("critic", self.critic_network, keys.value, keys.value_target),
            ("cost_critic", self.cost_critic_network, keys.cost_value, keys.cost_value_target),
        ):
            target, prediction, loss = critic_regression(
                net, tensordict, value_key, target_key, self.loss_critic_type
            )
            out[f"loss_{name}"] = self._reduce_loss(loss, tensordict, reduction="mean")
            if self.log_explained_variance:
                prefix = "" if name == "critic" else "cost_"
                out[f"{prefix}explained_variance"] = _explained_variance(target, prediction)
        return TensorDict(out, batch_size=[])


def _explained_variance(target: torch.Tensor, prediction: torch.Tensor) -> torch.Tensor:
    """``1 - Var[target - prediction] / Var[target]``, as TorchRL's ClipPPOLoss logs it."""
    with torch.no_grad():
        target, prediction = target.reshape(-1), prediction.detach().reshape(-1)
        eps = torch.finfo(target.dtype).eps
        residual = torch.var(target - prediction, correction=0)
        return 1.0 - residual / (torch.var(target, correction=0) + eps)
