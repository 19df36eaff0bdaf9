r"""``CPOLoss``: Constrained Policy Optimization (Achiam et al., 2017) for one cost constraint."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, distance_loss
from torchrl.objectives.value import GAE

from torchrl_safe.objectives._common import (
    check_cost_limit,
    check_int,
    check_positive,
    episode_cost_estimate,
    finite_scalar,
    make_cost_gae,
    read_next_cost,
    run_cost_gae,
    set_cost_gae_keys,
    standardize,
)
from torchrl_safe.objectives.trpo_utils import (
    backtracking_line_search,
    conjugate_gradient,
    flat_grad,
    make_fisher_vector_product,
    policy_kl,
)

__all__ = ["CPOLoss", "CPODualSolution", "cpo_dual_solve", "cpo_step_direction", "CPO_CASES"]

#: the three kinds of CPO step, in the order of their ``case_id``.
CPO_CASES = ("infeasible", "feasible", "inactive")

# guards divisions by the dual variables and by s = b^T H^-1 b
_EPS = 1e-8


class CPODualSolution(NamedTuple):
    """The solution of the CPO dual: multipliers and which kind of step they give.

    ``lam`` multiplies the trust region, ``nu`` the linearised cost constraint. ``case`` is
    ``"infeasible"`` (no point of the trust region satisfies the constraint: pure cost
    decrease), ``"feasible"`` (the constraint is active, ``nu > 0``) or ``"inactive"``
    (``nu = 0``: the plain TRPO step).

    Examples:
        >>> CPODualSolution(lam=1.0, nu=0.0, case="inactive").case
        'inactive'
    """

    lam: float
    nu: float
    case: str


def cpo_dual_solve(q: float, r: float, s: float, c: float, max_kl: float) -> CPODualSolution:
    r"""Solves the dual of the CPO step problem in closed form (one constraint).

    With :math:`g` the gradient of the reward surrogate, :math:`b` that of the linearised
    episode cost, :math:`H` the Fisher matrix, :math:`c = \hat J_C(\pi_k) - d` and
    :math:`\delta` = ``max_kl``, the step problem is

    .. math::

        \max_x\; g^\top x \quad \text{s.t.} \quad c + b^\top x \le 0, \quad
        \tfrac12 x^\top H x \le \delta .

    With :math:`q = g^\top H^{-1} g`, :math:`r = g^\top H^{-1} b`, :math:`s = b^\top H^{-1} b`,
    its dual is

    .. math::

        \max_{\lambda \ge 0,\, \nu \ge 0}\;
        -\frac{q - 2 r \nu + s \nu^2}{2 \lambda} + \nu c - \lambda \delta,
        \qquad x^* = \frac{1}{\lambda^*} H^{-1} (g - \nu^* b).

    Setting the :math:`\nu`-derivative to zero gives :math:`\nu^*(\lambda) = (\lambda c +
    r)_+ / s`. With :math:`A = q - r^2/s` and :math:`B = 2\delta - c^2/s`, the dual in
    :math:`\lambda` is the concave function

    .. math::

        f_a(\lambda) = -\tfrac12 \Big( \frac{A}{\lambda} + B \lambda \Big) + \frac{r c}{s}
        \ \text{where } \lambda c + r > 0, \qquad
        f_b(\lambda) = -\tfrac12 \Big( \frac{q}{\lambda} + 2 \delta \lambda \Big)
        \ \text{elsewhere},

    maximised by projecting :math:`\sqrt{A/B}` and :math:`\sqrt{q / 2\delta}` onto their
    pieces and keeping the better. The sign of :math:`r` here is that of the reward gradient
    (the paper's appendix writes :math:`\nu^* = (\lambda^* c - r)_+/s` with the opposite
    convention for :math:`r`; the steps are the same). Special cases:

    * :math:`c > 0` and :math:`B < 0`: no point of the trust region satisfies the linearised
      constraint; the recovery step :math:`x = -\sqrt{2\delta/s}\, H^{-1} b` only decreases
      the cost (returned as ``lam = 0``, ``nu = sqrt(2 delta / s)``, ``"infeasible"``);
    * :math:`c \le 0` and :math:`B < 0`, or :math:`s \approx 0` (the cost does not depend
      on the policy to first order): the constraint is inactive over the whole trust
      region, :math:`x = \sqrt{2\delta / q}\, H^{-1} g` (``"inactive"``).

    Args:
        q (float): :math:`g^\top H^{-1} g` (>= 0).
        r (float): :math:`g^\top H^{-1} b`.
        s (float): :math:`b^\top H^{-1} b` (>= 0).
        c (float): the current constraint value :math:`\hat J_C - d` (> 0: violated).
        max_kl (float): the trust-region size :math:`\delta` (> 0).

    Returns:
        CPODualSolution: ``(lam, nu, case)``.

    Reference: J. Achiam, D. Held, A. Tamar, P. Abbeel, *Constrained Policy Optimization*,
    ICML 2017 (arXiv:1705.10528), section 6.1 and appendix 10.2.

    Examples:
        >>> sol = cpo_dual_solve(q=1.0, r=0.0, s=1.0, c=-2.0, max_kl=0.5)  # far from the limit
        >>> sol.case, round(sol.lam, 6), sol.nu
        ('inactive', 1.0, 0.0)
        >>> cpo_dual_solve(q=1.0, r=1.0, s=2.0, c=2.0, max_kl=0.5).case
        'infeasible'
    """
    q, r, s, c, delta = float(q), float(r), float(s), float(c), float(max_kl)
    if not all(math.isfinite(v) for v in (q, r, s, c)):
        raise ValueError(
            f"cpo_dual_solve got non-finite inputs q={q}, r={r}, s={s}, c={c}; "
            "check the advantages and the episode cost for NaN/inf."
        )
    if not delta > 0:
        raise ValueError(f"max_kl must be > 0, got {max_kl!r}.")
    q = max(q, 0.0)
    lam_trpo = math.sqrt(q / (2 * delta))
    if s <= _EPS:
        # The linearised cost is flat: the constraint cannot be influenced by the step.
        return CPODualSolution(lam_trpo, 0.0, "inactive")
    A = max(q - r * r / s, 0.0)  # >= 0 by Cauchy-Schwarz in the H^-1 inner product
    B = 2 * delta - c * c / s
    if B < 0:
        if c > 0:
            return CPODualSolution(0.0, math.sqrt(2 * delta / s), "infeasible")
        return CPODualSolution(lam_trpo, 0.0, "inactive")

    def f_a(lam: float) -> float:
        return -0.5 * (A / max(lam, _EPS) + B * lam) + r * c / s

    def f_b(lam: float) -> float:
        return -0.5 * (q / max(lam, _EPS) + 2 * delta * lam)

    def clip(x: float, lo: float, hi: float) -> float:
        return min(max(x, lo), hi)

    lam_a_free = math.sqrt(A / max(B, _EPS))
    # Pieces of lambda >= 0 where nu > 0 ("a") and nu = 0 ("b"): the boundary is -r/c.
    inf = math.inf
    if c > 0:
        mid = -r / c
        piece_a = (max(mid, 0.0), inf)
        piece_b = (0.0, mid) if mid > 0 else None
    elif c < 0:
        mid = -r / c
        piece_a = (0.0, mid) if mid > 0 else None
        piece_b = (max(mid, 0.0), inf)
    else:
        piece_a = (0.0, inf) if r > 0 else None
        piece_b = None if r > 0 else (0.0, inf)
    candidates = []
    if piece_a is not None:
        lam = clip(lam_a_free, *piece_a)
        candidates.append((f_a(lam), lam))
    if piece_b is not None:
        lam = clip(lam_trpo, *piece_b)
        candidates.append((f_b(lam), lam))
    _, lam = max(candidates)
    nu = max(lam * c + r, 0.0) / s
    return CPODualSolution(lam, nu, "feasible" if nu > 0 else "inactive")


def cpo_step_direction(v: torch.Tensor, w: torch.Tensor, solution: CPODualSolution) -> torch.Tensor:
    r"""The CPO step from :math:`v = H^{-1} g`, :math:`w = H^{-1} b` and the dual solution.

    .. math::

        x^* = \frac{v - \nu^* w}{\lambda^*} \ \text{(feasible, inactive)}, \qquad
        x^* = -\nu^* w \ \text{(infeasible: } \nu^* = \sqrt{2\delta / s}\text{)}.

    Args:
        v (torch.Tensor): :math:`H^{-1} g`, e.g. from
            :func:`~torchrl_safe.objectives.trpo_utils.conjugate_gradient`.
        w (torch.Tensor): :math:`H^{-1} b`.
        solution (CPODualSolution): from :func:`cpo_dual_solve`.

    Examples:
        >>> g, b = torch.tensor([1.0, 0.0]), torch.tensor([1.0, 1.0])  # H = I
        >>> sol = cpo_dual_solve(g @ g, g @ b, b @ b, c=2.0, max_kl=0.5)
        >>> cpo_step_direction(g, b, sol)  # straight down the cost gradient
        tensor([-0.7071, -0.7071])
    """
    if solution.case == "infeasible":
        return -solution.nu * w
    return (v - solution.nu * w) / max(solution.lam, _EPS)


class CPOLoss(LossModule):
    r"""Constrained Policy Optimization: a trust-region step that keeps the episode cost limited.

    Each :meth:`step` solves, on a batch collected by :math:`\pi_k`,

    .. math::

        \pi_{k+1} = \arg\max_\pi\; \mathbb{E}\Big[\frac{\pi(a|s)}{\pi_k(a|s)}\, \hat A_R\Big]
        \ \text{s.t.}\ \hat J_C(\pi_k) + \hat T\, \mathbb{E}\Big[\frac{\pi(a|s)}{\pi_k(a|s)}\,
        \hat A_C\Big] \le d, \quad \bar D_\text{KL}(\pi_k \,\|\, \pi) \le \delta,

    linearising the objective and the constraint and taking the quadratic model of the KL
    (see :func:`cpo_dual_solve` for the dual and its cases). Then a backtracking line search
    keeps the largest step :math:`\beta^j x^*` whose sample KL is at most :math:`\delta`, whose
    cost change :math:`\hat T\, \Delta \mathbb{E}[\rho \hat A_C]` is at most
    :math:`\max(-c, 0)` (or negative in the infeasible case), and, when :math:`\pi_k` is
    feasible, whose reward surrogate does not decrease. Finally both critics are regressed on
    their GAE targets.

    **The cost limit** :math:`d` bounds the expected *undiscounted* episode cost, the number
    of violating steps per episode with 0/1 costs (the Safety-Gym convention, e.g.
    :math:`d = 25`). :math:`\hat J_C(\pi_k)` and the mean episode length :math:`\hat T` come
    from :func:`~torchrl_safe.objectives.episode_cost_estimate` on the batch unless given to
    :meth:`step`. The cost advantage :math:`\hat A_C` is TorchRL's GAE on the cost with
    ``cost_gamma`` (default: the reward's gamma); :math:`\hat T \hat A_C` approximates the
    change of the undiscounted episode cost, with the bias of a discounted advantage when
    ``cost_gamma < 1``. :math:`\hat A_C` is centred but never rescaled (its scale is that of
    the constraint); :math:`\hat A_R` is standardised when ``normalize_advantage``.

    Args:
        actor_network (ProbabilisticTensorDictSequential): the policy, e.g. a TorchRL
            ``ProbabilisticActor``; it must provide ``get_dist``.
        critic_network (TensorDictModule): the reward critic, writing ``value`` (default
            ``"state_value"``).
        cost_critic_network (TensorDictModule): the cost critic, writing ``cost_value``
            (default ``"cost_value"``). The three networks must not share parameters.

    Keyword Args:
        cost_limit (float): :math:`d \ge 0`, the limit on the expected episode cost.
        max_kl (float): :math:`\delta`, the trust-region size. Default: 0.01.
        damping (float): added to the Fisher matrix in conjugate gradient. Default: 0.1.
        cg_iters (int): conjugate-gradient iterations. Default: 10.
        cg_residual_tol (float): conjugate-gradient tolerance. Default: 1e-10.
        max_backtracks (int): line-search fractions tried. Default: 15.
        backtrack_coeff (float): line-search shrink factor. Default: 0.8.
        normalize_advantage (bool): standardise the reward advantage. Default: ``True``.
        center_cost_advantage (bool): subtract the mean of the cost advantage (lowers the
            variance of the constraint gradient without biasing it). Default: ``True``.
        loss_critic_type (str): ``"l2"``, ``"l1"`` or ``"smooth_l1"``. Default: ``"l2"``.
        critic_lr (float): learning rate of the default Adam critic optimiser. Default: 1e-3.
        critic_epochs (int): passes over the batch per :meth:`step`. Default: 10.
        critic_minibatch_size (int, optional): default: the whole batch.
        critic_optimizer (torch.optim.Optimizer, optional): replaces the default optimiser;
            it must hold the parameters of both critics.
        cost_key (NestedKey, optional): the per-step cost under ``"next"``; the same as
            ``set_keys(cost=...)``. Default: ``"cost"``.

    The reward and cost GAEs are built by :meth:`make_value_estimator` (default
    ``gamma=0.99, lmbda=0.95``; ``cost_gamma`` / ``cost_lmbda`` default to those).

    A recipe's update, per collected batch ``data`` of shape ``[envs, T]`` (whole
    trajectories: GAE runs along the time dimension)::

        info = loss.step(data)   # or loss.step(data, episode_cost=logged_mean_episode_cost)
        logger.log_scalar("cpo/kl", info["kl"].item()); ...   # info["case"] is a str

    :meth:`forward` gives the critic losses alone, for a recipe that regresses the critics
    with its own optimiser (then pass ``critic_epochs=0``).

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
        >>> loss = CPOLoss(actor, critic, cost_critic, cost_limit=1.0, critic_epochs=1)
        >>> loss.make_value_estimator(gamma=0.99, lmbda=0.95)  # doctest: +ELLIPSIS
        CPOLoss(...)
        >>> B, T = 4, 5
        >>> done = torch.zeros(B, T, 1, dtype=torch.bool); done[:, -1] = True  # time limit
        >>> data = TensorDict({
        ...     "observation": torch.randn(B, T, 3),
        ...     "action": torch.rand(B, T, 2) * 1.8 - 0.9,
        ...     "next": {"observation": torch.randn(B, T, 3), "reward": torch.randn(B, T, 1),
        ...              "cost": (torch.rand(B, T) < 0.3).float(), "done": done,
        ...              "terminated": torch.zeros_like(done)}}, [B, T])
        >>> info = loss.step(data)
        >>> info["case"] in ("feasible", "infeasible", "inactive")
        True
        >>> sorted(loss(data).keys())
        ['loss_cost_critic', 'loss_critic']
    """

    @dataclass
    class _AcceptedKeys:
        """The tensordict keys of :class:`CPOLoss`, configurable with ``set_keys``.

        Attributes:
            advantage (NestedKey): the reward advantage. Default: ``"advantage"``.
            value_target (NestedKey): the reward critic's target. Default: ``"value_target"``.
            value (NestedKey): the reward critic's output. Default: ``"state_value"``.
            cost_advantage (NestedKey): the cost advantage. Default: ``"cost_advantage"``.
            cost_value_target (NestedKey): the cost critic's target.
                Default: ``"cost_value_target"``.
            cost_value (NestedKey): the cost critic's output. Default: ``"cost_value"``.
            action (NestedKey): the action taken. Default: ``"action"``.
            reward (NestedKey): the reward, under ``"next"``. Default: ``"reward"``.
            cost (NestedKey): the per-step cost, under ``"next"``. Default: ``"cost"``.
            done (NestedKey): the episode end, under ``"next"``. Default: ``"done"``.
            terminated (NestedKey): the termination (no bootstrap), under ``"next"``.
                Default: ``"terminated"``.
        """

        advantage: NestedKey = "advantage"
        value_target: NestedKey = "value_target"
        value: NestedKey = "state_value"
        cost_advantage: NestedKey = "cost_advantage"
        cost_value_target: NestedKey = "cost_value_target"
        cost_value: NestedKey = "cost_value"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        cost: NestedKey = "cost"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.GAE

    actor_network: TensorDictModule
    critic_network: TensorDictModule
    cost_critic_network: TensorDictModule

    def __init__(
        self,
        actor_network: TensorDictModule,
        critic_network: TensorDictModule,
        cost_critic_network: TensorDictModule,
        *,
        cost_limit: float,
        max_kl: float = 0.01,
        damping: float = 0.1,
        cg_iters: int = 10,
        cg_residual_tol: float = 1e-10,
        max_backtracks: int = 15,
        backtrack_coeff: float = 0.8,
        normalize_advantage: bool = True,
        center_cost_advantage: bool = True,
        loss_critic_type: str = "l2",
        critic_lr: float = 1e-3,
        critic_epochs: int = 10,
        critic_minibatch_size: int | None = None,
        critic_optimizer: torch.optim.Optimizer | None = None,
        cost_key: NestedKey | None = None,
    ):
        self._in_keys = None
        super().__init__()
        for name, net in (
            ("actor_network", actor_network),
            ("critic_network", critic_network),
            ("cost_critic_network", cost_critic_network),
        ):
            if not isinstance(net, torch.nn.Module):
                raise TypeError(f"{name} must be a TensorDictModule, got {type(net).__name__}.")
        if not hasattr(actor_network, "get_dist"):
            raise TypeError(
                "actor_network must provide get_dist (e.g. a torchrl ProbabilisticActor), "
                f"got {type(actor_network).__name__}."
            )
        self.actor_network = actor_network
        self.critic_network = critic_network
        self.cost_critic_network = cost_critic_network
        self.cost_limit = check_cost_limit(cost_limit)
        self.max_kl = check_positive(max_kl, "max_kl")
        self.damping = check_positive(damping, "damping", allow_zero=True)
        self.cg_iters = check_int(cg_iters, "cg_iters")
        self.cg_residual_tol = check_positive(cg_residual_tol, "cg_residual_tol", allow_zero=True)
        self.max_backtracks = check_int(max_backtracks, "max_backtracks")
        if not 0 < backtrack_coeff < 1:
            raise ValueError(f"backtrack_coeff must be in (0, 1), got {backtrack_coeff!r}.")
        self.backtrack_coeff = float(backtrack_coeff)
        self.normalize_advantage = bool(normalize_advantage)
        self.center_cost_advantage = bool(center_cost_advantage)
        if loss_critic_type not in ("l2", "l1", "smooth_l1"):
            raise ValueError(
                f"loss_critic_type must be 'l2', 'l1' or 'smooth_l1', got {loss_critic_type!r}."
            )
        self.loss_critic_type = loss_critic_type
        self.critic_epochs = check_int(critic_epochs, "critic_epochs", minimum=0)
        if critic_minibatch_size is not None:
            critic_minibatch_size = check_int(critic_minibatch_size, "critic_minibatch_size")
        self.critic_minibatch_size = critic_minibatch_size
        # The policy step moves the actor alone and the regression the critics alone: a shared
        # trunk would be dragged along by the other update.
        for (name_a, net_a), (name_b, net_b) in (
            (("actor_network", actor_network), ("critic_network", critic_network)),
            (("actor_network", actor_network), ("cost_critic_network", cost_critic_network)),
            (("critic_network", critic_network), ("cost_critic_network", cost_critic_network)),
        ):
            ids = {id(p) for p in net_a.parameters()}
            if any(id(p) in ids for p in net_b.parameters()):
                raise ValueError(
                    f"{name_a} and {name_b} share parameters; CPOLoss updates them separately "
                    "and needs separate networks."
                )
        if critic_optimizer is None:
            critic_optimizer = torch.optim.Adam(
                [*critic_network.parameters(), *cost_critic_network.parameters()],
                lr=check_positive(critic_lr, "critic_lr"),
            )
        self.critic_optimizer = critic_optimizer
        self._cost_value_estimator = None
        if cost_key is not None:
            self.set_keys(cost=cost_key)

    @property
    def functional(self) -> bool:
        # the networks run with their own parameters: the step writes into them in place
        return False

    @property
    def in_keys(self):
        if self._in_keys is None:
            keys = set()
            for net in (self.actor_network, self.critic_network, self.cost_critic_network):
                for key in net.in_keys:
                    keys.add(key)
                    keys.add(("next", *((key,) if isinstance(key, str) else key)))
            keys.add(self.tensor_keys.action)
            for key in (
                self.tensor_keys.reward,
                self.tensor_keys.cost,
                self.tensor_keys.done,
                self.tensor_keys.terminated,
            ):
                keys.add(("next", *((key,) if isinstance(key, str) else key)))
            self._in_keys = sorted(keys, key=str)
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    @property
    def out_keys(self):
        return ["loss_critic", "loss_cost_critic"]

    @out_keys.setter
    def out_keys(self, values):
        raise AttributeError("CPOLoss.out_keys are fixed.")

    # -- value estimation -------------------------------------------------------------------

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        keys = self.tensor_keys
        if self._value_estimator is not None:
            self._value_estimator.set_keys(
                advantage=keys.advantage,
                value_target=keys.value_target,
                value=keys.value,
                reward=keys.reward,
                done=keys.done,
                terminated=keys.terminated,
            )
        set_cost_gae_keys(getattr(self, "_cost_value_estimator", None), keys)
        self._in_keys = None

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """Builds TorchRL's GAE for the reward and for the cost.

        Args:
            value_type: only ``ValueEstimators.GAE`` (the default) is supported.
            **hyperparams: ``gamma`` and ``lmbda`` (default 0.99 and 0.95), ``cost_gamma``
                and ``cost_lmbda`` (default: ``gamma`` and ``lmbda``), ``device``, and any
                other keyword argument of :class:`~torchrl.objectives.value.GAE`.
        """
        if value_type is None:
            value_type = self.default_value_estimator
        if value_type != ValueEstimators.GAE:
            raise NotImplementedError(
                f"CPOLoss supports only ValueEstimators.GAE, got {value_type!r}."
            )
        self._value_estimator, self._cost_value_estimator = _build_gaes(
            self.critic_network, self.cost_critic_network, self.tensor_keys, hyperparams
        )
        self.value_type = value_type
        return self

    @property
    def cost_value_estimator(self) -> GAE:
        """TorchRL's GAE run on the cost with the cost critic."""
        if self._cost_value_estimator is None:
            self.make_value_estimator()
        return self._cost_value_estimator

    def compute_advantages(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the reward and cost advantages and value targets into ``tensordict``.

        Args:
            tensordict (TensorDictBase): on-policy transitions, batch ``[*B, T]`` (time last).

        Returns:
            the same tensordict.
        """
        keys = self.tensor_keys
        cost = read_next_cost(tensordict, keys.cost, keys.reward, type(self).__name__)
        reward_path = ("next", *((keys.reward,) if isinstance(keys.reward, str) else keys.reward))
        if reward_path not in tensordict.keys(True):
            raise KeyError(
                f"CPOLoss needs the reward at {reward_path!r} in its input tensordict; it is "
                "missing."
            )
        with torch.no_grad():
            self.value_estimator(tensordict)
        run_cost_gae(self.cost_value_estimator, tensordict, cost, keys.cost)
        return tensordict

    def _ensure_advantages(self, tensordict: TensorDictBase) -> None:
        keys = self.tensor_keys
        present = tensordict.keys(True)
        needed = (keys.advantage, keys.value_target, keys.cost_advantage, keys.cost_value_target)
        if not all(k in present for k in needed):
            self.compute_advantages(tensordict)

    # -- critic losses ----------------------------------------------------------------------

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The critic regression losses (the policy moves by :meth:`step`, not by a loss).

        Advantages and targets are computed first if the input lacks them.

        Returns:
            TensorDict: ``loss_critic`` and ``loss_cost_critic`` (scalars).
        """
        tensordict = tensordict.clone(False)
        self._ensure_advantages(tensordict)
        return self._critic_losses(tensordict)

    def _critic_losses(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        out = {}
        for name, net, value_key, target_key in (
            ("loss_critic", self.critic_network, keys.value, keys.value_target),
            ("loss_cost_critic", self.cost_critic_network, keys.cost_value, keys.cost_value_target),
        ):
            target = tensordict.get(target_key).detach()
            prediction = net(tensordict.select(*net.in_keys, strict=False)).get(value_key)
            loss = distance_loss(target, prediction, loss_function=self.loss_critic_type)
            out[name] = self._reduce_loss(loss, tensordict, reduction="mean")
        return TensorDict(out, batch_size=[])

    # -- the CPO step -----------------------------------------------------------------------

    def step(
        self,
        tensordict: TensorDictBase,
        *,
        episode_cost: float | torch.Tensor | None = None,
        episode_length: float | torch.Tensor | None = None,
    ) -> TensorDictBase:
        """One CPO update: the constrained policy step, then the critic regression.

        Args:
            tensordict (TensorDictBase): on-policy transitions of the current policy, batch
                ``[*B, T]`` with the time last (as a collector or ``env.rollout`` gives them).
                Advantages and targets are written into it if absent.

        Keyword Args:
            episode_cost (float, optional): :math:`\\hat J_C(\\pi_k)`, the mean undiscounted
                episode cost of the current policy (e.g. from a ``RewardSum`` on the cost).
                Default: estimated from the batch.
            episode_length (float, optional): :math:`\\hat T`. Default: estimated from
                the batch.

        Returns:
            TensorDict: diagnostics: ``kl``, ``step_size`` (accepted line-search fraction,
            0 if none), ``lambda`` and ``nu`` (the dual multipliers of the trust region and
            of the cost), ``case`` (``"feasible"``, ``"infeasible"`` or ``"inactive"``) and
            ``case_id`` (its index in :data:`CPO_CASES`), ``constraint`` (:math:`c = \\hat
            J_C - d`), ``episode_cost``, ``episode_length``, ``cost_surrogate`` (the accepted
            step's sample estimate of the change of the episode cost, :math:`\\hat T\\,
            \\Delta \\mathbb{E}[\\rho \\hat A_C]`), ``surrogate_episode_cost`` (``episode_cost``
            plus that change: what the constraint compares with the limit),
            ``reward_surrogate`` (the change of the reward surrogate),
            ``predicted_cost_change`` (:math:`b^\\top x` of the full step), ``loss_critic``
            and ``loss_cost_critic`` (the last critic epoch's means).
        """
        self._ensure_advantages(tensordict)
        keys = self.tensor_keys
        est_cost, est_length = None, None
        if episode_cost is None or episode_length is None:
            read_next_cost(tensordict, keys.cost, keys.reward, type(self).__name__)  # names it
            est_cost, est_length = episode_cost_estimate(tensordict, keys.cost, keys.done)
        episode_cost = finite_scalar(
            est_cost if episode_cost is None else episode_cost, "episode_cost"
        )
        episode_length = finite_scalar(
            est_length if episode_length is None else episode_length, "episode_length"
        )
        if episode_length <= 0:
            raise ValueError(f"episode_length must be > 0, got {episode_length}.")
        data = self._valid_rows(tensordict)
        info = self._policy_step(data, episode_cost, episode_length)
        info.update(self._regress_critics(data))
        return info

    def _valid_rows(self, tensordict: TensorDictBase) -> TensorDictBase:
        data = tensordict.reshape(-1)
        for mask_key in self._loss_mask_keys():
            mask = data.get(mask_key, None)
            if mask is not None:
                data = data[mask.reshape(data.shape[0], -1).all(-1)]
        return data

    def _policy_step(self, data: TensorDictBase, episode_cost: float, horizon: float):
        keys = self.tensor_keys
        actor = self.actor_network
        params = [p for p in actor.parameters() if p.requires_grad]
        if not params:
            raise RuntimeError("CPOLoss: the actor has no parameter that requires grad.")
        action = data.get(keys.action)
        if action.requires_grad:
            raise RuntimeError(f"the stored {keys.action!r} requires grad; detach it.")
        advantage = data.get(keys.advantage).reshape(-1).detach()
        cost_advantage = data.get(keys.cost_advantage).reshape(-1).detach()
        if self.normalize_advantage:
            advantage = standardize(advantage)
        if self.center_cost_advantage:
            cost_advantage = cost_advantage - cost_advantage.mean()
        obs = data.select(*actor.in_keys, strict=False)
        with torch.no_grad():
            old_dist = actor.get_dist(obs)
            old_log_prob = old_dist.log_prob(action).reshape(-1)

        def surrogates():
            dist = actor.get_dist(obs)
            ratio = (dist.log_prob(action).reshape(-1) - old_log_prob).exp()
            return dist, (ratio * advantage).mean(), (ratio * cost_advantage).mean()

        dist, reward_surr, cost_surr = surrogates()
        g = flat_grad(reward_surr, params, retain_graph=True)
        # b is the gradient of the linearised *episode* cost: per-step surrogate times T
        b = flat_grad(cost_surr, params, retain_graph=True) * horizon
        kl = policy_kl(old_dist, dist, action).mean()
        fvp = make_fisher_vector_product(kl, params, self.damping)
        v = conjugate_gradient(fvp, g, self.cg_iters, self.cg_residual_tol)
        w = conjugate_gradient(fvp, b, self.cg_iters, self.cg_residual_tol)
        q, r, s = g.dot(v).item(), g.dot(w).item(), b.dot(w).item()
        c = episode_cost - self.cost_limit
        sol = cpo_dual_solve(q, r, s, c, self.max_kl)
        full_step = cpo_step_direction(v, w, sol).detach()
        reward_old, cost_old = reward_surr.item(), cost_surr.item()
        last = {}

        def accept(fraction: float) -> bool:
            with torch.no_grad():
                new_dist, new_reward, new_cost = surrogates()
                new_kl = policy_kl(old_dist, new_dist, action).mean().item()
            cost_change = horizon * (new_cost.item() - cost_old)
            reward_change = new_reward.item() - reward_old
            last.update(kl=new_kl, cost_change=cost_change, reward_change=reward_change)
            if not all(math.isfinite(x) for x in (new_kl, cost_change, reward_change)):
                return False
            if new_kl > self.max_kl:
                return False
            if sol.case == "infeasible":
                return cost_change <= 0
            if cost_change > max(-c, 0.0):
                return False
            # from a feasible policy the step must not lose reward; from an infeasible one
            # the cost decrease matters first
            return c > 0 or reward_change >= 0

        fraction = 0.0
        if full_step.abs().sum() > 0 and torch.isfinite(full_step).all():
            fraction = backtracking_line_search(
                params,
                full_step,
                accept,
                max_backtracks=self.max_backtracks,
                backtrack_coeff=self.backtrack_coeff,
            )
        if fraction == 0.0:
            last = dict(kl=0.0, cost_change=0.0, reward_change=0.0)
        device = full_step.device
        scalar = lambda x: torch.tensor(float(x), device=device)  # noqa: E731
        info = TensorDict(
            {
                "kl": scalar(last["kl"]),
                "step_size": scalar(fraction),
                "lambda": scalar(sol.lam),
                "nu": scalar(sol.nu),
                "constraint": scalar(c),
                "episode_cost": scalar(episode_cost),
                "episode_length": scalar(horizon),
                "cost_surrogate": scalar(last["cost_change"]),
                "surrogate_episode_cost": scalar(episode_cost + last["cost_change"]),
                "reward_surrogate": scalar(last["reward_change"]),
                "predicted_cost_change": scalar(b.dot(full_step).item()),
                "case_id": torch.tensor(CPO_CASES.index(sol.case), device=device),
            },
            batch_size=[],
        )
        info.set_non_tensor("case", sol.case)
        return info

    def _regress_critics(self, data: TensorDictBase) -> dict:
        keys = self.tensor_keys
        data = data.select(
            *self.critic_network.in_keys,
            *self.cost_critic_network.in_keys,
            keys.value_target,
            keys.cost_value_target,
            strict=False,
        ).detach()
        n = data.shape[0]
        size = n if self.critic_minibatch_size is None else min(self.critic_minibatch_size, n)
        totals = {"loss_critic": 0.0, "loss_cost_critic": 0.0}
        for _ in range(self.critic_epochs):
            totals = {"loss_critic": 0.0, "loss_cost_critic": 0.0}
            order = torch.randperm(n, device=data.device)
            batches = 0
            for start in range(0, n, size):
                batch = data[order[start : start + size]]
                losses = self._critic_losses(batch)
                self.critic_optimizer.zero_grad(set_to_none=True)
                (losses["loss_critic"] + losses["loss_cost_critic"]).backward()
                self.critic_optimizer.step()
                for k in totals:
                    totals[k] += losses[k].item()
                batches += 1
            totals = {k: v / batches for k, v in totals.items()}
        if self.critic_epochs == 0:
            with torch.no_grad():
                totals = {k: v.item() for k, v in self._critic_losses(data).items()}
        device = data.device
        return {k: torch.tensor(v, device=device) for k, v in totals.items()}


def _build_gaes(critic, cost_critic, keys, hyperparams: dict) -> tuple[GAE, GAE]:
    """The reward GAE and the cost GAE for a loss whose ``tensor_keys`` are ``keys``."""
    hp = dict(hyperparams)
    gamma = hp.pop("gamma", 0.99)
    lmbda = hp.pop("lmbda", 0.95)
    cost_gamma = hp.pop("cost_gamma", None)
    cost_lmbda = hp.pop("cost_lmbda", None)
    cost_gamma = gamma if cost_gamma is None else cost_gamma
    cost_lmbda = lmbda if cost_lmbda is None else cost_lmbda
    hp.pop("value_network", None)
    # the targets are regression labels: no gradient should flow through them
    hp["differentiable"] = False
    reward_gae = GAE(gamma=gamma, lmbda=lmbda, value_network=critic, **hp)
    reward_gae.set_keys(
        advantage=keys.advantage,
        value_target=keys.value_target,
        value=keys.value,
        reward=keys.reward,
        done=keys.done,
        terminated=keys.terminated,
    )
    cost_gae = make_cost_gae(
        cost_critic,
        gamma=cost_gamma,
        lmbda=cost_lmbda,
        cost_key=keys.cost,
        cost_value_key=keys.cost_value,
        cost_advantage_key=keys.cost_advantage,
        cost_value_target_key=keys.cost_value_target,
        done_key=keys.done,
        terminated_key=keys.terminated,
        **hp,
    )
    return reward_gae, cost_gae
