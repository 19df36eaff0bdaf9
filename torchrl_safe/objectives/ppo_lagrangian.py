r"""``PPOLagrangianLoss``: PPO-clip on a Lagrangian advantage, with a learned cost multiplier."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.utils import ValueEstimators

from torchrl_safe._utils import check_finite, check_positive
from torchrl_safe.objectives._common import (
    CostCriticMixin,
    CostKeys,
    check_cost_limit,
    pop_cost_hyperparams,
    set_gae_keys,
    standardize,
)

__all__ = ["LagrangeMultiplier", "PIDLagrangeMultiplier", "PPOLagrangianLoss"]


class LagrangeMultiplier(torch.nn.Module):
    r"""A Lagrange multiplier learned by projected dual (sub)gradient ascent.

    With the constraint violation :math:`\Delta_k = \hat J_C(\pi_k) - d`,

    .. math::

        \lambda_{k+1} = \operatorname{clip}\big(\lambda_k + \eta\, \Delta_k,\ 0,\
        \lambda_\text{max}\big).

    The projection is a clamp, not a softplus: the multiplier of an inactive constraint
    should be exactly 0 (the loss is then plain PPO), which a softplus never reaches; and the
    step is linear in :math:`\Delta` at any :math:`\lambda`, where a softplus would shrink it
    near 0 and make the multiplier slow to rise once the cost exceeds the limit.

    The value is a buffer (in the ``state_dict``, follows ``.to()``), not a parameter, so an
    optimiser built on the loss's parameters never touches it.

    Args:
        initial_value (float): :math:`\lambda_0 \ge 0`. Default: 0.
        lr (float): the ascent rate :math:`\eta > 0`. Default: 0.05.
        max_value (float, optional): :math:`\lambda_\text{max}`. Default: no bound.

    Examples:
        >>> m = LagrangeMultiplier(lr=0.5)
        >>> m.update(2.0), m.update(-10.0)
        (tensor(1.), tensor(0.))
    """

    value: torch.Tensor

    def __init__(self, initial_value: float = 0.0, lr: float = 0.05, max_value=None):
        super().__init__()
        self._init_value(initial_value, max_value)
        self.lr = check_positive("lr", lr)

    def _init_value(self, initial_value, max_value) -> None:
        initial_value = check_positive("initial_value", initial_value, allow_zero=True)
        if max_value is not None:
            max_value = check_positive("max_value", max_value)
            if initial_value > max_value:
                raise ValueError(
                    f"initial_value ({initial_value}) must be <= max_value ({max_value})."
                )
        self.max_value = max_value
        self.register_buffer("value", torch.tensor(initial_value))

    def _project(self, x: torch.Tensor) -> torch.Tensor:
        return x.clamp(0.0, self.max_value)

    def forward(self) -> torch.Tensor:
        """The current multiplier (a detached copy)."""
        return self.value.detach().clone()

    @torch.no_grad()
    def update(self, violation) -> torch.Tensor:
        """One ascent step on :math:`\\Delta` = ``violation`` (episode cost minus limit).

        Returns:
            torch.Tensor: the new multiplier.
        """
        violation = check_finite("violation", violation)
        self.value.copy_(self._project(self.value + self.lr * violation))
        return self.value.clone()

    def extra_repr(self) -> str:
        return f"value={self.value.item():.4g}, lr={self.lr}, max_value={self.max_value}"


class PIDLagrangeMultiplier(LagrangeMultiplier):
    r"""The PID Lagrange multiplier of Stooke, Achiam & Abbeel (2020).

    Plain dual ascent is an integral controller on the violation and so overshoots and
    oscillates; proportional and derivative terms damp it. With :math:`\Delta_k = \hat
    J_C(\pi_k) - d`, optional exponential smoothing :math:`\bar\Delta^{p}, \bar\Delta^{d}`
    (factors ``ema_alpha_p``, ``ema_alpha_d``; 0 = none),

    .. math::

        I_k = \big(I_{k-1} + K_I \Delta_k\big)_+, \qquad
        \partial_k = \big(\bar\Delta^{d}_k - \bar\Delta^{d}_{k-1}\big)_+, \qquad
        \lambda_k = \operatorname{clip}\big(K_P \bar\Delta^{p}_k + I_k + K_D\, \partial_k,\
        0,\ \lambda_\text{max}\big).

    The derivative acts only on cost *increases*, as in the paper. :math:`I_0` =
    ``initial_value``. With ``kp = kd = 0`` this is :class:`LagrangeMultiplier` with
    ``lr = ki``.

    Args:
        kp (float): :math:`K_P \ge 0`. Default: 0.1.
        ki (float): :math:`K_I \ge 0`. Default: 0.01.
        kd (float): :math:`K_D \ge 0`. Default: 0.01.
        initial_value (float): :math:`I_0 = \lambda_0 \ge 0`. Default: 0.
        ema_alpha_p (float): smoothing of the proportional term, in [0, 1). Default: 0.
        ema_alpha_d (float): smoothing of the derivative term, in [0, 1). Default: 0.
        max_value (float, optional): :math:`\lambda_\text{max}`. Default: no bound.

    Reference: A. Stooke, J. Achiam, P. Abbeel, *Responsive Safety in Reinforcement Learning
    by PID Lagrangian Methods*, ICML 2020 (arXiv:2007.03964), Algorithm 2.

    Examples:
        >>> m = PIDLagrangeMultiplier(kp=1.0, ki=0.1, kd=0.0)
        >>> m.update(2.0)  # P: 1.0 * 2, I: 0.1 * 2
        tensor(2.2000)
        >>> m.update(-1.0)  # P: -1, I: 0.2 - 0.1
        tensor(0.)
    """

    def __init__(
        self,
        kp: float = 0.1,
        ki: float = 0.01,
        kd: float = 0.01,
        initial_value: float = 0.0,
        ema_alpha_p: float = 0.0,
        ema_alpha_d: float = 0.0,
        max_value=None,
    ):
        # the gains replace the ascent rate: skip LagrangeMultiplier's __init__ and its lr
        torch.nn.Module.__init__(self)
        self._init_value(initial_value, max_value)
        self.kp = check_positive("kp", kp, allow_zero=True)
        self.ki = check_positive("ki", ki, allow_zero=True)
        self.kd = check_positive("kd", kd, allow_zero=True)
        for name, alpha in (("ema_alpha_p", ema_alpha_p), ("ema_alpha_d", ema_alpha_d)):
            if isinstance(alpha, bool) or not isinstance(alpha, (int, float)):
                raise ValueError(f"{name} must be a number in [0, 1), got {alpha!r}.")
            if not 0 <= alpha < 1:
                raise ValueError(f"{name} must be in [0, 1), got {alpha!r}.")
        self.ema_alpha_p = float(ema_alpha_p)
        self.ema_alpha_d = float(ema_alpha_d)
        self.register_buffer("integral", self.value.clone())
        self.register_buffer("smoothed_p", torch.zeros(()))
        self.register_buffer("smoothed_d", torch.zeros(()))
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))

    @torch.no_grad()
    def update(self, violation) -> torch.Tensor:
        """One PID step on :math:`\\Delta` = ``violation`` (episode cost minus limit).

        Returns:
            torch.Tensor: the new multiplier.
        """
        violation = check_finite("violation", violation)
        delta = torch.tensor(violation, dtype=self.value.dtype, device=self.value.device)
        first = bool(self.steps == 0)
        self.integral.copy_((self.integral + self.ki * delta).clamp_min(0.0))
        previous_d = self.smoothed_d.clone()
        if first:
            # no history yet: start the averages at the first measurement, no derivative
            self.smoothed_p.copy_(delta)
            self.smoothed_d.copy_(delta)
        else:
            a_p, a_d = self.ema_alpha_p, self.ema_alpha_d
            self.smoothed_p.copy_(a_p * self.smoothed_p + (1 - a_p) * delta)
            self.smoothed_d.copy_(a_d * self.smoothed_d + (1 - a_d) * delta)
        derivative = (
            torch.zeros_like(delta) if first else (self.smoothed_d - previous_d).clamp_min(0.0)
        )
        self.steps += 1
        raw = self.kp * self.smoothed_p + self.integral + self.kd * derivative
        self.value.copy_(self._project(raw))
        return self.value.clone()

    def extra_repr(self) -> str:
        return (
            f"value={self.value.item():.4g}, kp={self.kp}, ki={self.ki}, kd={self.kd}, "
            f"max_value={self.max_value}"
        )


class PPOLagrangianLoss(CostCriticMixin, ClipPPOLoss):
    r"""PPO-clip on the Lagrangian advantage of a cost-constrained problem.

    For the constrained problem :math:`\max_\pi J_R(\pi)` s.t. :math:`J_C(\pi) \le d`, the
    policy maximises the Lagrangian :math:`J_R - \lambda (J_C - d)` at the current
    multiplier, through TorchRL's :class:`~torchrl.objectives.ClipPPOLoss` on the advantage

    .. math::

        \hat A_\lambda = \frac{\hat A_R - \lambda\, \hat A_C}{1 + \lambda},
        \qquad
        L(\theta) = -\mathbb{E}\Big[\min\big(\rho_\theta \hat A_\lambda,\
        \operatorname{clip}(\rho_\theta, 1 - \epsilon, 1 + \epsilon)\, \hat A_\lambda\big)\Big],

    (the division by :math:`1 + \lambda` keeps the advantage's scale, so the clip range and
    learning rate stay meaningful as :math:`\lambda` grows), while the multiplier ascends the
    dual, :math:`\lambda \leftarrow (\lambda + \eta (\hat J_C - d))_+`, in
    :meth:`update_multiplier` (or the PID rule of :class:`PIDLagrangeMultiplier`).

    :math:`\hat A_R` and :math:`\hat A_C` are TorchRL GAEs of the reward (with the critic)
    and of the cost (with the cost critic); truncated episodes bootstrap from the critics,
    terminated ones do not. :math:`\hat A_R` is standardised (``normalize_advantage``);
    :math:`\hat A_C` is centred, and standardised too with ``normalize_cost_advantage``.
    Both standardisations floor the std, so a zero-variance advantage (a batch without any
    cost, a constant reward) stays finite instead of turning into NaN.

    **The cost limit** :math:`d` bounds the expected *undiscounted* episode cost (violating
    steps per episode for 0/1 costs), measured by
    :func:`~torchrl_safe.objectives.episode_cost_estimate` when :meth:`update_multiplier`
    gets a batch, or given by the caller (e.g. the mean of a ``RewardSum`` on the cost).

    Args:
        actor_network (ProbabilisticTensorDictSequential): the policy.
        critic_network (TensorDictModule): the reward critic (``"state_value"``).
        cost_critic_network (TensorDictModule): the cost critic, writing ``cost_value``
            (default ``"cost_value"``), with parameters of its own.

    Keyword Args:
        cost_limit (float): :math:`d \ge 0`.
        multiplier (LagrangeMultiplier, optional): the multiplier and its update rule.
            Default: ``LagrangeMultiplier(initial_value=0.0, lr=0.05)``.
        normalize_advantage (bool): standardise :math:`\hat A_R`. Default: ``True``.
        normalize_cost_advantage (bool): standardise :math:`\hat A_C` (else only centre it).
            Default: ``False``: a nearly constant cost advantage stays small instead of being
            blown up to unit scale.
        cost_critic_coeff (float, optional): weight of ``loss_cost_critic``. Default: the
            reward critic's ``critic_coeff`` (1.0).
        cost_key (NestedKey, optional): the per-step cost under ``"next"``, as
            ``set_keys(cost=...)``. Default: ``"cost"``.
        **kwargs: the keyword arguments of :class:`~torchrl.objectives.ClipPPOLoss`
            (``clip_epsilon``, ``entropy_coeff``, ``critic_coeff``, ``loss_critic_type``...),
            except ``advantage_norm``.

    The GAEs come from :meth:`make_value_estimator` (default ``gamma=0.99, lmbda=0.95``;
    ``cost_gamma`` / ``cost_lmbda`` default to those).

    A recipe's update, per collected batch ``data`` of shape ``[envs, T]``::

        loss.update_multiplier(data)       # or the logged mean episode cost
        loss.compute_advantages(data)      # both GAEs, on whole trajectories
        for minibatch in ...:
            out = loss(minibatch)
            (out["loss_objective"] + out["loss_entropy"] + out["loss_critic"]
             + out["loss_cost_critic"]).backward()

    Reference: A. Ray, J. Achiam, D. Amodei, *Benchmarking Safe Exploration in Deep
    Reinforcement Learning*, 2019 (PPO-Lagrangian); A. Stooke, J. Achiam, P. Abbeel, ICML 2020
    (the PID multiplier).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
        >>> _ = torch.manual_seed(0)
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor()),
        ...                      in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=TanhNormal, return_log_prob=True)
        >>> critic = ValueOperator(torch.nn.Linear(3, 1), in_keys=["observation"])
        >>> cost_critic = ValueOperator(torch.nn.Linear(3, 1), in_keys=["observation"],
        ...                             out_keys=["cost_value"])
        >>> loss = PPOLagrangianLoss(actor, critic, cost_critic, cost_limit=0.5,
        ...                          multiplier=LagrangeMultiplier(lr=0.1))
        >>> B, T = 4, 5
        >>> done = torch.zeros(B, T, 1, dtype=torch.bool); done[:, -1] = True  # time limit
        >>> data = TensorDict({"observation": torch.randn(B, T, 3),
        ...     "next": {"observation": torch.randn(B, T, 3), "reward": torch.randn(B, T, 1),
        ...              "cost": torch.ones(B, T), "done": done,
        ...              "terminated": torch.zeros_like(done)}}, [B, T])
        >>> with torch.no_grad():  # the collector's job: actions and their log-probs
        ...     data = data.update(actor(data.select("observation")))
        >>> loss.update_multiplier(data)  # 5 cost per episode, limit 0.5: 0.1 * 4.5
        tensor(0.4500)
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_cost_critic', 'loss_critic', 'loss_entropy', 'loss_objective']
    """

    @dataclass
    class _AcceptedKeys(CostKeys, ClipPPOLoss._AcceptedKeys):
        """The keys of :class:`~torchrl.objectives.ClipPPOLoss`, and the cost's
        (:class:`~torchrl_safe.objectives._common.CostKeys`)."""

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    cost_critic_network: TensorDictModule

    def __init__(
        self,
        actor_network,
        critic_network: TensorDictModule,
        cost_critic_network: TensorDictModule,
        *,
        cost_limit: float,
        multiplier: LagrangeMultiplier | None = None,
        normalize_advantage: bool = True,
        normalize_cost_advantage: bool = False,
        cost_critic_coeff: float | None = None,
        cost_key: NestedKey | None = None,
        **kwargs,
    ):
        if kwargs.get("advantage_norm") is not None:
            raise ValueError(
                "PPOLagrangianLoss does not support advantage_norm: it standardises the reward "
                "and cost advantages itself before combining them (normalize_advantage)."
            )
        if critic_network is None or cost_critic_network is None:
            raise TypeError("PPOLagrangianLoss needs critic_network and cost_critic_network.")
        self._cost_value_estimator = None
        # The combined advantage is built here; the parent must leave it untouched.
        super().__init__(actor_network, critic_network, normalize_advantage=False, **kwargs)
        self.cost_limit = check_cost_limit(cost_limit)
        if multiplier is None:
            multiplier = LagrangeMultiplier()
        if not isinstance(multiplier, LagrangeMultiplier):
            raise TypeError(
                f"multiplier must be a LagrangeMultiplier, got {type(multiplier).__name__}."
            )
        self.multiplier = multiplier
        self.cost_critic_network = cost_critic_network
        self.normalize_reward_advantage = bool(normalize_advantage)
        self.normalize_cost_advantage = bool(normalize_cost_advantage)
        if cost_critic_coeff is None:
            cost_critic_coeff = 1.0 if self.critic_coeff is None else float(self.critic_coeff)
        self.cost_critic_coeff = check_positive("cost_critic_coeff", cost_critic_coeff)
        if cost_key is not None:
            self.set_keys(cost=cost_key)
        self._in_keys = None

    @property
    def lagrange_multiplier(self) -> torch.Tensor:
        """The current multiplier :math:`\\lambda` (a detached scalar)."""
        return self.multiplier()

    def update_multiplier(self, episode_cost) -> torch.Tensor:
        """Moves :math:`\\lambda` by the violation ``episode_cost - cost_limit``.

        Args:
            episode_cost (float, torch.Tensor or TensorDictBase): the mean undiscounted
                episode cost of the current policy, or a batch of its transitions to estimate
                it from (:func:`~torchrl_safe.objectives.episode_cost_estimate`).

        Returns:
            torch.Tensor: the new multiplier.
        """
        if isinstance(episode_cost, TensorDictBase):
            episode_cost, _ = self.measure_episode_cost(episode_cost)
        episode_cost = check_finite("episode_cost", episode_cost)
        return self.multiplier.update(episode_cost - self.cost_limit)

    # -- keys and value estimators ----------------------------------------------------------

    def _set_in_keys(self):
        super()._set_in_keys()
        keys = set(self._in_keys)
        # ClipPPOLoss.__init__ may ask before the cost critic is set
        if getattr(self, "cost_critic_network", None) is not None:
            keys.update(self._cost_in_keys())
        self._in_keys = list(keys)

    @property
    def out_keys(self):
        if self._out_keys is None:
            self._out_keys = [*super().out_keys, "loss_cost_critic", "lagrange_multiplier"]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        super()._forward_value_estimator_keys(**kwargs)
        set_gae_keys(getattr(self, "_cost_value_estimator", None), self.tensor_keys, cost=True)

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """Builds the reward estimator (as ClipPPOLoss does) and TorchRL's GAE on the cost.

        Args:
            value_type: the reward's estimator (default ``ValueEstimators.GAE``); the cost
                always uses GAE.
            **hyperparams: those of the reward estimator (``gamma``, ``lmbda``...), plus
                ``cost_gamma`` and ``cost_lmbda`` (default: ``gamma`` and ``lmbda``, else
                0.99 and 0.95).
        """
        hp = dict(hyperparams)
        cost_gamma, cost_lmbda = pop_cost_hyperparams(hp)
        super().make_value_estimator(value_type, **hp)
        # the reward estimator may be another than GAE: only the device is shared
        extra = {"device": hp["device"]} if "device" in hp else {}
        self._make_cost_value_estimator(cost_gamma, cost_lmbda, **extra)
        return self

    def compute_advantages(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the reward and cost advantages and value targets into ``tensordict``.

        Call it on whole trajectories (batch ``[*B, T]``, time last) before splitting into
        minibatches: GAE runs along the time dimension.

        Returns:
            the same tensordict.
        """
        cost = self._read_cost(tensordict)
        with torch.no_grad():
            self.value_estimator(
                tensordict,
                params=self._cached_critic_network_params_detached,
                target_params=self.target_critic_network_params,
            )
        self._compute_cost_advantage(tensordict, cost)
        return tensordict

    # -- the loss ---------------------------------------------------------------------------

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The PPO-clip loss on :math:`\\hat A_\\lambda`, the critics' losses and :math:`\\lambda`.

        Advantages are computed first if the input lacks them (then the input must hold whole
        trajectories).

        Returns:
            TensorDict: the entries of :class:`~torchrl.objectives.ClipPPOLoss`
            (``loss_objective``, ``loss_critic``, ``loss_entropy``...), ``loss_cost_critic``
            and ``lagrange_multiplier``.
        """
        keys = self.tensor_keys
        tensordict = tensordict.clone(False)
        if not self._has_targets(tensordict):
            self.compute_advantages(tensordict)
        advantage = tensordict.get(keys.advantage)
        cost_advantage = tensordict.get(keys.cost_advantage)
        if self.normalize_reward_advantage:
            advantage = standardize(advantage)
        if self.normalize_cost_advantage:
            cost_advantage = standardize(cost_advantage)
        else:
            # a baseline shift: no bias, less variance
            cost_advantage = cost_advantage - cost_advantage.mean()
        lam = self.multiplier().to(advantage.dtype)
        tensordict.set(keys.advantage, (advantage - lam * cost_advantage) / (1 + lam))
        out = super().forward(tensordict)
        loss = self._cost_critic_loss(tensordict)
        out.set(
            "loss_cost_critic",
            self.cost_critic_coeff * self._reduce_loss(loss, tensordict).squeeze(-1),
        )
        out.set("lagrange_multiplier", lam.detach())
        return out
