r"""The CPO policy step (Achiam et al., 2017): the dual solve, the step, and :class:`CPOUpdate`.

:class:`~torchrl_safe.objectives.CPOLoss` holds the networks, the keys and the critics' losses;
this module moves the policy. As TorchRL keeps a target-network update (``SoftUpdate``) out of
its losses, the constrained natural-gradient step is an object of its own here, built on the
loss and called once per collected batch.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from tensordict import TensorDictBase

from torchrl_safe._utils import check_finite, check_positive
from torchrl_safe.objectives.cpo import CPOLoss
from torchrl_safe.objectives.trpo_utils import _TrustRegionUpdateBase

__all__ = ["CPO_CASES", "CPODualSolution", "CPOUpdate", "cpo_dual_solve", "cpo_step_direction"]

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


class CPOUpdate(_TrustRegionUpdateBase):
    r"""The constrained natural-gradient step of CPO, applied to a :class:`CPOLoss`'s actor.

    On a batch collected by :math:`\pi_k` it solves

    .. math::

        \pi_{k+1} = \arg\max_\pi\; \mathbb{E}\Big[\frac{\pi(a|s)}{\pi_k(a|s)}\, \hat A_R\Big]
        \ \text{s.t.}\ \hat J_C(\pi_k) + \hat T\, \mathbb{E}\Big[\frac{\pi(a|s)}{\pi_k(a|s)}\,
        \hat A_C\Big] \le d, \quad \bar D_\text{KL}(\pi_k \,\|\, \pi) \le \delta,

    linearising the objective and the constraint and taking the quadratic model of the KL:
    with :math:`g` and :math:`b` the gradients of the two surrogates (:math:`b` scaled by the
    episode length :math:`\hat T`), conjugate gradient on Fisher-vector products gives
    :math:`H^{-1} g` and :math:`H^{-1} b`, :func:`cpo_dual_solve` the multipliers and
    :func:`cpo_step_direction` the step :math:`x^*`. A backtracking line search then keeps the
    largest :math:`\beta^j x^*` whose sample KL is at most :math:`\delta`, whose cost change
    :math:`\hat T\, \Delta \mathbb{E}[\rho \hat A_C]` is at most :math:`\max(-c, 0)` (negative
    in the infeasible case), and, when :math:`\pi_k` is feasible, whose reward surrogate does
    not decrease; if none passes, the actor is left as it was. The critics are not touched:
    the recipe regresses them on ``loss(batch)`` with an optimiser of its own.

    :math:`\hat J_C(\pi_k)` and :math:`\hat T` come from
    :func:`~torchrl_safe.objectives.episode_cost_estimate` on the batch unless given.

    Args:
        loss (CPOLoss): the loss whose ``actor_network`` is updated; its ``cost_limit``,
            advantage options and keys define the step problem.

    Keyword Args:
        max_kl (float): :math:`\delta`, the trust-region size. Default: 0.01.
        damping (float): added to the Fisher matrix in conjugate gradient. Default: 0.1.
        cg_iters (int): conjugate-gradient iterations. Default: 10.
        cg_residual_tol (float): conjugate-gradient tolerance. Default: 1e-10.
        max_backtracks (int): line-search fractions tried. Default: 15.
        backtrack_coeff (float): line-search shrink factor, in (0, 1). Default: 0.8.

    Reference: J. Achiam, D. Held, A. Tamar, P. Abbeel, *Constrained Policy Optimization*,
    ICML 2017, arXiv:1705.10528, section 6 and Algorithm 1.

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
        >>> update = CPOUpdate(loss, max_kl=0.01)
        >>> B, T = 4, 5
        >>> done = torch.zeros(B, T, 1, dtype=torch.bool); done[:, -1] = True  # time limit
        >>> data = TensorDict({
        ...     "observation": torch.randn(B, T, 3),
        ...     "action": torch.rand(B, T, 2) * 1.8 - 0.9,
        ...     "next": {"observation": torch.randn(B, T, 3), "reward": torch.randn(B, T, 1),
        ...              "cost": (torch.rand(B, T) < 0.3).float(), "done": done,
        ...              "terminated": torch.zeros_like(done)}}, [B, T])
        >>> info = update(data)  # moves the actor; writes the advantages into data
        >>> info["case"] in CPO_CASES, bool(info["kl"] <= 0.01)
        (True, True)
    """

    _loss_class = CPOLoss

    def __init__(
        self,
        loss: CPOLoss,
        *,
        max_kl: float = 0.01,
        damping: float = 0.1,
        cg_iters: int = 10,
        cg_residual_tol: float = 1e-10,
        max_backtracks: int = 15,
        backtrack_coeff: float = 0.8,
    ):
        super().__init__(
            loss,
            max_kl=max_kl,
            damping=damping,
            cg_iters=cg_iters,
            cg_residual_tol=cg_residual_tol,
            max_backtracks=max_backtracks,
            backtrack_coeff=backtrack_coeff,
        )

    def __call__(
        self,
        tensordict: TensorDictBase,
        *,
        episode_cost: float | torch.Tensor | None = None,
        episode_length: float | torch.Tensor | None = None,
    ) -> TensorDictBase:
        r"""One CPO policy step on a batch of the current policy.

        Args:
            tensordict (TensorDictBase): on-policy transitions of the current policy, batch
                ``[*B, T]`` with the time last (as a collector or ``env.rollout`` gives them).
                The advantages and value targets are written into it if absent, so the
                critics' regression can use them afterwards.

        Keyword Args:
            episode_cost (float, optional): :math:`\hat J_C(\pi_k)`, the mean undiscounted
                episode cost of the current policy (e.g. from a ``RewardSum`` on the cost).
                Default: estimated from the batch.
            episode_length (float, optional): :math:`\hat T`. Default: estimated from
                the batch.

        Returns:
            TensorDict: diagnostics: ``kl``, ``step_size`` (accepted line-search fraction,
            0 if none), ``lambda`` and ``nu`` (the dual multipliers of the trust region and
            of the cost), ``case`` (``"feasible"``, ``"infeasible"`` or ``"inactive"``) and
            ``case_id`` (its index in :data:`CPO_CASES`), ``constraint`` (:math:`c = \hat
            J_C - d`), ``episode_cost``, ``episode_length``, ``cost_surrogate`` (the accepted
            step's sample estimate of the change of the episode cost, :math:`\hat T\,
            \Delta \mathbb{E}[\rho \hat A_C]`), ``surrogate_episode_cost`` (``episode_cost``
            plus that change: what the constraint compares with the limit),
            ``reward_surrogate`` (the change of the reward surrogate) and
            ``predicted_cost_change`` (:math:`b^\top x` of the full step).
        """
        loss = self.loss
        self._write_targets(tensordict)
        est_cost, est_length = None, None
        if episode_cost is None or episode_length is None:
            est_cost, est_length = loss.measure_episode_cost(tensordict)
        episode_cost = check_finite(
            "episode_cost", est_cost if episode_cost is None else episode_cost
        )
        episode_length = check_positive(
            "episode_length", est_length if episode_length is None else episode_length
        )
        return self._policy_step(loss.valid_rows(tensordict), episode_cost, episode_length)

    step = __call__

    def _policy_step(self, data: TensorDictBase, episode_cost: float, horizon: float):
        problem = self._surrogates(data)
        (reward_old, cost_old), (g, b), fvp = problem.linearize(self.damping)
        # b is the gradient of the linearised *episode* cost: per-step surrogate times T
        b = b * horizon
        v = self._solve(fvp, g)
        w = self._solve(fvp, b)
        q, r, s = g.dot(v).item(), g.dot(w).item(), b.dot(w).item()
        c = episode_cost - self.loss.cost_limit
        sol = cpo_dual_solve(q, r, s, c, self.max_kl)
        full_step = cpo_step_direction(v, w, sol).detach()

        def admissible(changes: list[float]) -> bool:
            reward_change, cost_change = changes[0], horizon * changes[1]
            if sol.case == "infeasible":
                return cost_change <= 0
            if cost_change > max(-c, 0.0):
                return False
            # from a feasible policy the step must not lose reward; from an infeasible one
            # the cost decrease matters first
            return c > 0 or reward_change >= 0

        fraction, kl, (reward_change, cost_change) = self._line_search(
            problem, full_step, [reward_old, cost_old], admissible
        )
        cost_change = horizon * cost_change
        device = full_step.device
        info = self._diagnostics(
            {
                "kl": kl,
                "step_size": fraction,
                "lambda": sol.lam,
                "nu": sol.nu,
                "constraint": c,
                "episode_cost": episode_cost,
                "episode_length": horizon,
                "cost_surrogate": cost_change,
                "surrogate_episode_cost": episode_cost + cost_change,
                "reward_surrogate": reward_change,
                "predicted_cost_change": b.dot(full_step).item(),
            },
            device=device,
        )
        info.set("case_id", torch.tensor(CPO_CASES.index(sol.case), device=device))
        info.set_non_tensor("case", sol.case)
        return info
