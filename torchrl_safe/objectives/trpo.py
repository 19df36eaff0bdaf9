r"""TRPO (Schulman et al., 2015): ``TRPOLoss`` (networks, keys, critic loss) and ``TRPOUpdate``.

TorchRL 0.14 has no TRPO. As for CPO here, the loss module holds the networks, the GAE and
the critic's regression loss, and the trust-region policy step is an object of its own
(:class:`TRPOUpdate`), called once per batch; the critic's optimiser lives in the recipe.
ME-TRPO (thesis Algorithm 1) runs it on imagined batches.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule

from torchrl_safe.objectives._common import _TrustRegionLossBase, critic_regression
from torchrl_safe.objectives.trpo_utils import _TrustRegionUpdateBase

__all__ = ["TRPOLoss", "TRPOUpdate"]


class TRPOLoss(_TrustRegionLossBase):
    r"""TRPO's loss module: the policy and critic, the GAE, and the critic's regression loss.

    The policy moves by :class:`TRPOUpdate`'s natural-gradient step on the surrogate

    .. math::

        L(\theta) = \mathbb{E}\Big[\frac{\pi_\theta(a|s)}{\pi_{\theta_k}(a|s)}\,\hat A\Big],
        \qquad \bar D_\text{KL}(\pi_{\theta_k} \,\|\, \pi_\theta) \le \delta,

    with :math:`\hat A` from TorchRL's :class:`~torchrl.objectives.value.GAE`. :meth:`forward`
    returns only what a gradient moves outside that step: the critic's loss ``loss_critic``
    on its GAE target.

    Rows marked invalid by a loss mask (``loss_mask_key``, as TorchRL's losses read it) are
    left out of the policy step (:meth:`valid_rows`) and of the critic's loss.

    Args:
        actor_network (ProbabilisticActor): the policy; it must provide ``get_dist``.
        critic_network (TensorDictModule): the state-value network, writing ``state_value``.

    Keyword Args:
        normalize_advantage (bool): standardise the advantages of the policy step.
            Default: ``True``.
        loss_critic_type (str): ``"l2"``, ``"l1"`` or ``"smooth_l1"``. Default ``"l2"``.

    Reference: J. Schulman, S. Levine, P. Moritz, M. Jordan, P. Abbeel, *Trust Region Policy
    Optimization*, ICML 2015, arXiv:1502.05477; thesis Algorithm 1 (ME-TRPO).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor()),
        ...                      in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=TanhNormal)
        >>> critic = ValueOperator(torch.nn.Linear(3, 1), in_keys=["observation"])
        >>> loss = TRPOLoss(actor, critic)
        >>> loss = loss.make_value_estimator(gamma=0.99, lmbda=0.95)
        >>> B, T = 4, 5
        >>> done = torch.zeros(B, T, 1, dtype=torch.bool); done[:, -1] = True
        >>> data = TensorDict({
        ...     "observation": torch.randn(B, T, 3), "action": torch.rand(B, T, 2) * 1.8 - 0.9,
        ...     "next": {"observation": torch.randn(B, T, 3), "reward": torch.randn(B, T, 1),
        ...              "done": done, "terminated": torch.zeros_like(done)}}, [B, T])
        >>> loss(data)["loss_critic"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys(_TrustRegionLossBase._AcceptedKeys):
        """The tensordict keys of :class:`TRPOLoss`, configurable with ``set_keys``: those of
        the reward, the action and the episode ends, listed in the base's docstring."""

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    # the GAE, the masks, the step's advantage and the critic's regression are the base's
    _method = "TRPO"

    def __init__(
        self,
        actor_network: TensorDictModule,
        critic_network: TensorDictModule,
        *,
        normalize_advantage: bool = True,
        loss_critic_type: str = "l2",
    ):
        super().__init__(
            {"actor_network": actor_network, "critic_network": critic_network},
            normalize_advantage=normalize_advantage,
            loss_critic_type=loss_critic_type,
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The critic's regression loss on its (detached) GAE target, over the valid rows.

        The target is computed first if the input lacks it (then it must hold whole
        trajectories, time last).
        """
        tensordict = tensordict.clone(False)
        if not self.has_targets(tensordict):
            self.compute_advantages(tensordict)
        keys = self.tensor_keys
        _, _, loss = critic_regression(
            self.critic_network,
            self.valid_rows(tensordict),
            keys.value,
            keys.value_target,
            self.loss_critic_type,
        )
        return TensorDict({"loss_critic": loss.mean()}, batch_size=[])


class TRPOUpdate(_TrustRegionUpdateBase):
    r"""TRPO's trust-region step on a :class:`TRPOLoss`'s actor.

    With :math:`g` the gradient of the surrogate of :class:`TRPOLoss` at the current policy
    and :math:`H` the Fisher matrix (the Hessian of the mean KL), conjugate gradient gives
    :math:`x = H^{-1} g` and the full step is

    .. math::

        \Delta\theta = \sqrt{\frac{2\delta}{x^\top H x}}\; x ;

    a backtracking line search keeps the largest :math:`\beta^j\Delta\theta` whose sample KL is
    at most :math:`\delta` and whose surrogate improves; if none does, the actor is unchanged.

    Args:
        loss (TRPOLoss): the loss whose ``actor_network`` moves.

    Keyword Args:
        max_kl (float): :math:`\delta`. Default 0.01.
        damping (float): added to the Fisher matrix. Default 0.1.
        cg_iters (int): conjugate-gradient iterations. Default 10.
        max_backtracks (int): line-search fractions tried. Default 10.
        backtrack_coeff (float): :math:`\beta \in (0, 1)`. Default 0.8.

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
        >>> loss = TRPOLoss(actor, critic).make_value_estimator(gamma=0.99, lmbda=0.95)
        >>> B, T = 8, 10
        >>> done = torch.zeros(B, T, 1, dtype=torch.bool); done[:, -1] = True
        >>> obs = torch.randn(B, T, 3)
        >>> data = TensorDict({
        ...     "observation": obs, "action": torch.rand(B, T, 2) * 1.8 - 0.9,
        ...     "next": {"observation": torch.randn(B, T, 3), "reward": obs[..., :1],
        ...              "done": done, "terminated": torch.zeros_like(done)}}, [B, T])
        >>> info = TRPOUpdate(loss, max_kl=0.01)(data)
        >>> bool(info["kl"] <= 0.01), bool(info["surrogate_improvement"] >= 0)
        (True, True)
    """

    _loss_class = TRPOLoss

    def __init__(
        self,
        loss: TRPOLoss,
        *,
        max_kl: float = 0.01,
        damping: float = 0.1,
        cg_iters: int = 10,
        max_backtracks: int = 10,
        backtrack_coeff: float = 0.8,
    ):
        super().__init__(
            loss,
            max_kl=max_kl,
            damping=damping,
            cg_iters=cg_iters,
            max_backtracks=max_backtracks,
            backtrack_coeff=backtrack_coeff,
        )

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        """One policy step on a batch ``[*B, T]`` of the current policy (time last).

        The advantage and value target are written into ``tensordict`` if absent, for the
        critic's regression afterwards.

        Returns:
            TensorDict: ``kl`` (of the accepted step; 0 if none), ``step_size`` (the accepted
            line-search fraction, 0 if none) and ``surrogate_improvement``.
        """
        self._write_targets(tensordict)
        problem = self._surrogates(self.loss.valid_rows(tensordict))
        (surrogate,), (g,), fvp = problem.linearize(self.damping)
        x = self._solve(fvp, g)
        shs = x.dot(fvp(x)).item()
        # x scaled to the trust region's boundary in the KL's quadratic model; without positive
        # curvature along x there is no such point, and no step
        if shs > 0:
            full_step = (x * (2 * self.max_kl / shs) ** 0.5).detach()
        else:
            full_step = torch.zeros_like(x)
        fraction, kl, (improvement,) = self._line_search(
            problem, full_step, [surrogate], lambda changes: changes[0] > 0
        )
        return self._diagnostics(
            {"kl": kl, "step_size": fraction, "surrogate_improvement": improvement},
            device=g.device,
        )

    step = __call__
