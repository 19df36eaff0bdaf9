"""Trust-region building blocks: flat parameters, conjugate gradient, Fisher products, line search.

TorchRL 0.14 has no TRPO, so TRPO and CPO share these pieces. Each works on a plain list of
tensors and closures, so it needs no particular loss class; :class:`PolicySurrogates` ties
them to a policy and one batch. ``_TrustRegionUpdateBase`` is what
:class:`~torchrl_safe.objectives.TRPOUpdate` and :class:`~torchrl_safe.objectives.CPOUpdate`
share around them: their arguments, the batch's surrogates and the line search, on a loss
with the interface of ``_common._TrustRegionLossBase``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import distributions as d
from torchrl.modules.distributions.utils import has_analytic_kl

from torchrl_safe._utils import check_int, check_positive

__all__ = [
    "PolicySurrogates",
    "backtracking_line_search",
    "check_backtrack_coeff",
    "conjugate_gradient",
    "fisher_vector_product",
    "flat_grad",
    "flat_params",
    "make_fisher_vector_product",
    "policy_kl",
    "set_flat_params",
]


def _as_list(params: Iterable[torch.Tensor]) -> list[torch.Tensor]:
    params = list(params)
    if not params:
        raise ValueError("params must hold at least one tensor, got an empty sequence.")
    return params


def flat_params(params: Iterable[torch.Tensor]) -> torch.Tensor:
    """The detached values of ``params`` concatenated into one vector.

    Args:
        params (iterable of torch.Tensor): e.g. ``module.parameters()``.

    Examples:
        >>> net = torch.nn.Linear(2, 1)
        >>> flat_params(net.parameters()).shape
        torch.Size([3])
    """
    return torch.cat([p.detach().reshape(-1) for p in _as_list(params)])


def set_flat_params(params: Iterable[torch.Tensor], flat: torch.Tensor) -> None:
    """Writes the vector ``flat`` into ``params`` in place (the inverse of :func:`flat_params`).

    Args:
        params (iterable of torch.Tensor): the tensors to overwrite, in the order used to
            build ``flat``.
        flat (torch.Tensor): a 1-d tensor with as many elements as ``params`` together.

    Examples:
        >>> net = torch.nn.Linear(2, 1)
        >>> set_flat_params(net.parameters(), torch.zeros(3))
        >>> flat_params(net.parameters())
        tensor([0., 0., 0.])
    """
    params = _as_list(params)
    total = sum(p.numel() for p in params)
    if flat.ndim != 1 or flat.numel() != total:
        raise ValueError(
            f"flat must be a 1-d tensor of {total} elements to fill params, "
            f"got shape {tuple(flat.shape)}."
        )
    offset = 0
    with torch.no_grad():
        for p in params:
            n = p.numel()
            p.copy_(flat[offset : offset + n].view_as(p))
            offset += n


def flat_grad(
    output: torch.Tensor,
    params: Sequence[torch.Tensor],
    *,
    retain_graph: bool | None = None,
    create_graph: bool = False,
) -> torch.Tensor:
    """The gradient of the scalar ``output`` w.r.t. ``params`` as one vector.

    Parameters that ``output`` does not depend on get a zero gradient rather than an error:
    e.g. a policy's log-std head receives no gradient from a surrogate on deterministic data.

    Args:
        output (torch.Tensor): a scalar.
        params (sequence of torch.Tensor): tensors that require grad.

    Keyword Args:
        retain_graph (bool, optional): passed to :func:`torch.autograd.grad`.
        create_graph (bool): keep the graph of the gradient, for a second derivative.

    Examples:
        >>> w = torch.tensor([1.0, 2.0], requires_grad=True)
        >>> flat_grad((w**2).sum(), [w])
        tensor([2., 4.])
    """
    params = _as_list(params)
    if output.numel() != 1:
        raise ValueError(f"output must be a scalar, got shape {tuple(output.shape)}.")
    grads = torch.autograd.grad(
        output,
        params,
        retain_graph=retain_graph,
        create_graph=create_graph,
        allow_unused=True,
    )
    return torch.cat(
        [
            (torch.zeros_like(p) if g is None else g).reshape(-1)
            for g, p in zip(grads, params, strict=True)
        ]
    )


def conjugate_gradient(
    Avp_fn: Callable[[torch.Tensor], torch.Tensor],
    b: torch.Tensor,
    iters: int = 10,
    residual_tol: float = 1e-10,
) -> torch.Tensor:
    r"""Approximately solves :math:`A x = b` for a symmetric positive-definite :math:`A`.

    Only products :math:`A p` are needed, which is what makes TRPO affordable: the Fisher
    matrix of a policy is never formed. Starting from :math:`x_0 = 0`,

    .. math::

        \alpha_k = \frac{r_k^\top r_k}{p_k^\top A p_k}, \quad
        x_{k+1} = x_k + \alpha_k p_k, \quad r_{k+1} = r_k - \alpha_k A p_k, \quad
        p_{k+1} = r_{k+1} + \frac{r_{k+1}^\top r_{k+1}}{r_k^\top r_k} p_k ,

    stopping after ``iters`` iterations or once :math:`r^\top r <` ``residual_tol``.
    With ``iters`` at least the dimension, the solution is exact up to rounding.

    Args:
        Avp_fn (callable): maps a vector ``p`` to ``A @ p``.
        b (torch.Tensor): the right-hand side, a 1-d tensor.
        iters (int): the maximum number of iterations (>= 1).
        residual_tol (float): the squared-residual threshold (>= 0).

    Reference: Hestenes & Stiefel (1952); Nocedal & Wright, *Numerical Optimization*, Alg. 5.2.

    Examples:
        >>> A = torch.tensor([[4.0, 1.0], [1.0, 3.0]])
        >>> x = conjugate_gradient(lambda p: A @ p, torch.tensor([1.0, 2.0]), iters=2)
        >>> torch.allclose(A @ x, torch.tensor([1.0, 2.0]), atol=1e-5)
        True
    """
    if isinstance(iters, bool) or not isinstance(iters, int) or iters < 1:
        raise ValueError(f"iters must be an int >= 1, got {iters!r}.")
    if not residual_tol >= 0:
        raise ValueError(f"residual_tol must be >= 0, got {residual_tol!r}.")
    if b.ndim != 1:
        raise ValueError(f"b must be a 1-d tensor, got shape {tuple(b.shape)}.")
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = r.dot(r)
    for _ in range(iters):
        if rr < residual_tol:
            break
        Ap = Avp_fn(p)
        pAp = p.dot(Ap)
        if pAp <= 0:
            # A is not positive along p (rounding, or too little damping): stop with the
            # current iterate rather than step along a direction of negative curvature.
            break
        alpha = rr / pAp
        x = x + alpha * p
        r = r - alpha * Ap
        rr_new = r.dot(r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def policy_kl(
    old_dist: d.Distribution,
    new_dist: d.Distribution,
    actions: torch.Tensor | None = None,
) -> torch.Tensor:
    r"""Per-sample :math:`\mathrm{KL}(\pi_\text{old} \,\|\, \pi_\text{new})`.

    The closed form is used where torch registers one (TorchRL's ``TanhNormal`` and
    ``IndependentNormal`` resolve to the KL of their Gaussian bases, since the tanh
    bijection leaves it unchanged). Otherwise a one-sample estimate
    :math:`\log \pi_\text{old}(a) - \log \pi_\text{new}(a)` is taken at the data
    ``actions``, which were drawn from :math:`\pi_\text{old}`.

    Args:
        old_dist (torch.distributions.Distribution): the policy before the update (its
            parameters should carry no gradient).
        new_dist (torch.distributions.Distribution): the policy being optimised.
        actions (torch.Tensor, optional): needed only without a closed form.

    Examples:
        >>> from torchrl.modules import TanhNormal
        >>> old = TanhNormal(torch.zeros(4, 2), torch.ones(4, 2))
        >>> new = TanhNormal(torch.full((4, 2), 0.1), torch.ones(4, 2))
        >>> policy_kl(old, new)
        tensor([0.0100, 0.0100, 0.0100, 0.0100])
    """
    if has_analytic_kl(old_dist, new_dist):
        return d.kl_divergence(old_dist, new_dist)
    if actions is None:
        raise ValueError(
            f"policy_kl has no closed form for {type(old_dist).__name__} -> "
            f"{type(new_dist).__name__}; pass the sampled `actions` for a Monte-Carlo estimate."
        )
    return old_dist.log_prob(actions) - new_dist.log_prob(actions)


def make_fisher_vector_product(
    kl: torch.Tensor,
    params: Sequence[torch.Tensor],
    damping: float = 0.1,
) -> Callable[[torch.Tensor], torch.Tensor]:
    r"""A closure :math:`v \mapsto (F + \text{damping}\, I)\, v` for conjugate gradient.

    :math:`F` is the Hessian of the mean KL at the current parameters, which there equals the
    Fisher information of the policy. It is applied by double back-propagation (Pearlmutter,
    1994): :math:`F v = \nabla_\theta \big( (\nabla_\theta \mathrm{KL})^\top v \big)`. The
    first gradient is built once and reused by every product, so ``kl`` must keep its graph.

    Args:
        kl (torch.Tensor): the scalar mean KL, differentiable w.r.t. ``params``.
        params (sequence of torch.Tensor): the policy parameters.
        damping (float): the Tikhonov term (>= 0) that keeps the system well conditioned.

    Reference: Schulman et al., *Trust Region Policy Optimization*, ICML 2015, app. C.

    Examples:
        >>> w = torch.tensor([0.5, -1.0], requires_grad=True)
        >>> fvp = make_fisher_vector_product((w**2).sum(), [w], damping=0.0)
        >>> fvp(torch.tensor([1.0, 0.0]))
        tensor([2., 0.])
    """
    if not damping >= 0:
        raise ValueError(f"damping must be >= 0, got {damping!r}.")
    params = _as_list(params)
    grad_kl = flat_grad(kl, params, create_graph=True)
    if not grad_kl.requires_grad:
        # the KL does not depend on params at second order (e.g. a constant): F = 0
        return lambda v: damping * v

    def fvp(v: torch.Tensor) -> torch.Tensor:
        hv = flat_grad(grad_kl.dot(v.detach()), params, retain_graph=True)
        return hv + damping * v

    return fvp


def fisher_vector_product(
    kl: torch.Tensor,
    params: Sequence[torch.Tensor],
    vector: torch.Tensor,
    damping: float = 0.1,
) -> torch.Tensor:
    r"""One product :math:`(F + \text{damping}\, I)\, v`; see :func:`make_fisher_vector_product`.

    Args:
        kl (torch.Tensor): the scalar mean KL, differentiable w.r.t. ``params``.
        params (sequence of torch.Tensor): the policy parameters.
        vector (torch.Tensor): a 1-d tensor with as many elements as ``params`` together.
        damping (float): added multiple of the identity (>= 0).

    Examples:
        >>> w = torch.tensor([0.5, -1.0], requires_grad=True)
        >>> fisher_vector_product((w**2).sum(), [w], torch.tensor([0.0, 1.0]), damping=0.5)
        tensor([0.0000, 2.5000])
    """
    return make_fisher_vector_product(kl, params, damping)(vector)


def check_backtrack_coeff(value: object) -> float:
    """``value`` as the line search's shrink factor, a float in ``(0, 1)``, or a ValueError.

    Examples:
        >>> check_backtrack_coeff(0.8)
        0.8
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < 1:
        raise ValueError(f"backtrack_coeff must be in (0, 1), got {value!r}.")
    return float(value)


def backtracking_line_search(
    params: Sequence[torch.Tensor],
    full_step: torch.Tensor,
    accept: Callable[[float], bool],
    *,
    max_backtracks: int = 15,
    backtrack_coeff: float = 0.8,
) -> float:
    r"""Tries :math:`\theta_0 + \beta^k\, \Delta` for :math:`k = 0, 1, \dots` until ``accept``.

    ``params`` hold the candidate when ``accept(fraction)`` is called, so the callback only
    evaluates the policy (typically: KL within the trust region and the surrogate improved).
    If no fraction is accepted the original parameters are restored.

    Args:
        params (sequence of torch.Tensor): the parameters to move in place.
        full_step (torch.Tensor): the flat step :math:`\Delta`.
        accept (callable): ``accept(fraction) -> bool``, called with the candidate in place.

    Keyword Args:
        max_backtracks (int): the number of fractions tried (>= 1).
        backtrack_coeff (float): :math:`\beta \in (0, 1)`.

    Returns:
        float: the accepted fraction :math:`\beta^k`, or ``0.0`` when none was accepted.

    Examples:
        >>> w = torch.zeros(1)
        >>> backtracking_line_search([w], torch.ones(1), lambda f: float(w) < 0.5,
        ...                          backtrack_coeff=0.5)
        0.25
        >>> w
        tensor([0.2500])
    """
    if isinstance(max_backtracks, bool) or not isinstance(max_backtracks, int):
        raise ValueError(f"max_backtracks must be an int >= 1, got {max_backtracks!r}.")
    if max_backtracks < 1:
        raise ValueError(f"max_backtracks must be an int >= 1, got {max_backtracks!r}.")
    check_backtrack_coeff(backtrack_coeff)
    params = _as_list(params)
    theta0 = flat_params(params)
    fraction = 1.0
    for _ in range(max_backtracks):
        set_flat_params(params, theta0 + fraction * full_step)
        if accept(fraction):
            return fraction
        fraction *= backtrack_coeff
    set_flat_params(params, theta0)
    return 0.0


class PolicySurrogates:
    r"""The importance-sampled surrogates of one on-policy batch, and the KL they move by.

    Built at the policy :math:`\pi_k` that collected the batch, whose distribution on it is
    kept; called, it evaluates at the actor's parameters in place

    .. math::

        \bar D_\text{KL}(\pi_k \,\|\, \pi_\theta), \qquad
        L_i(\theta) = \mathbb{E}\Big[\frac{\pi_\theta(a|s)}{\pi_k(a|s)}\,\hat A_i\Big]
        \ \text{for each advantage } \hat A_i

    (TRPO's reward advantage; CPO's reward and cost ones). :meth:`linearize` gives what the
    natural-gradient step needs at :math:`\pi_k`, :meth:`measure` what a line search checks
    at a candidate.

    Args:
        actor (ProbabilisticActor): the policy; it must provide ``get_dist``.
        observation (TensorDictBase): the actor's inputs, batch ``[N]``.
        action (torch.Tensor): the actions taken, batch ``[N]`` first, detached.
        advantages (sequence of torch.Tensor): the advantages, each flat ``[N]`` and detached.

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor()),
        ...                      in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=TanhNormal)
        >>> obs = TensorDict({"observation": torch.randn(6, 3)}, [6])
        >>> problem = PolicySurrogates(actor, obs, torch.rand(6, 2) * 1.8 - 0.9, [torch.ones(6)])
        >>> problem.measure()  # at pi_k: no KL yet, and every ratio is 1
        (0.0, [1.0])
    """

    def __init__(
        self,
        actor,
        observation: TensorDictBase,
        action: torch.Tensor,
        advantages: Sequence[torch.Tensor],
    ):
        self.actor = actor
        self.observation = observation
        self.action = action
        self.advantages = tuple(advantages)
        self.params = [p for p in actor.parameters() if p.requires_grad]
        with torch.no_grad():
            self.old_dist = actor.get_dist(observation)
            self.old_log_prob = self.old_dist.log_prob(action).reshape(-1)

    def __call__(self) -> tuple[torch.Tensor, list[torch.Tensor]]:
        r"""The mean KL from :math:`\pi_k` and the surrogates, at the parameters in place."""
        dist = self.actor.get_dist(self.observation)
        ratio = (dist.log_prob(self.action).reshape(-1) - self.old_log_prob).exp()
        kl = policy_kl(self.old_dist, dist, self.action).mean()
        return kl, [(ratio * advantage).mean() for advantage in self.advantages]

    def linearize(
        self, damping: float
    ) -> tuple[list[float], list[torch.Tensor], Callable[[torch.Tensor], torch.Tensor]]:
        r"""The surrogates' values and flat gradients, and the damped Fisher-vector product.

        Call it at :math:`\pi_k`, where the Hessian of the KL is the Fisher matrix.
        """
        kl, surrogates = self()
        grads = [flat_grad(s, self.params, retain_graph=True) for s in surrogates]
        fvp = make_fisher_vector_product(kl, self.params, damping)
        return [s.item() for s in surrogates], grads, fvp

    @torch.no_grad()
    def measure(self) -> tuple[float, list[float]]:
        """The mean KL and the surrogates as floats, without a graph (a line-search check)."""
        kl, surrogates = self()
        return kl.item(), [s.item() for s in surrogates]


class _TrustRegionUpdateBase:
    """What TRPO's and CPO's policy steps share around their step direction.

    The arguments and their checks, the batch's :class:`PolicySurrogates`, conjugate
    gradient with the update's settings, the backtracking line search and the diagnostics.
    A subclass sets ``_loss_class`` and writes ``__call__``. Its loss offers ``actor_network``,
    ``tensor_keys.action``, ``has_targets``, ``compute_advantages``, ``valid_rows`` and
    ``surrogate_advantages``, as ``_common._TrustRegionLossBase`` does.
    """

    #: the loss class the update accepts
    _loss_class: type

    def __init__(
        self,
        loss,
        *,
        max_kl: float,
        damping: float,
        cg_iters: int,
        max_backtracks: int,
        backtrack_coeff: float,
        cg_residual_tol: float = 1e-10,
    ):
        if not isinstance(loss, self._loss_class):
            raise TypeError(
                f"loss must be a {self._loss_class.__name__}, got {type(loss).__name__}."
            )
        self.loss = loss
        self.max_kl = check_positive("max_kl", max_kl)
        self.damping = check_positive("damping", damping, allow_zero=True)
        self.cg_iters = check_int("cg_iters", cg_iters, minimum=1)
        self.cg_residual_tol = check_positive("cg_residual_tol", cg_residual_tol, allow_zero=True)
        self.max_backtracks = check_int("max_backtracks", max_backtracks, minimum=1)
        self.backtrack_coeff = check_backtrack_coeff(backtrack_coeff)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(max_kl={self.max_kl}, damping={self.damping}, "
            f"cg_iters={self.cg_iters}, max_backtracks={self.max_backtracks}, "
            f"backtrack_coeff={self.backtrack_coeff})"
        )

    def _write_targets(self, tensordict: TensorDictBase) -> None:
        # written into the caller's batch, so that the critics' regression reuses them
        if not self.loss.has_targets(tensordict):
            self.loss.compute_advantages(tensordict)

    def _surrogates(self, data: TensorDictBase) -> PolicySurrogates:
        """The surrogates of the valid rows ``data`` at the current policy."""
        loss = self.loss
        actor = loss.actor_network
        if not any(p.requires_grad for p in actor.parameters()):
            raise RuntimeError(
                f"{type(self).__name__}: the actor has no parameter that requires grad."
            )
        action_key = loss.tensor_keys.action
        action = data.get(action_key)
        if action.requires_grad:
            raise RuntimeError(f"the stored {action_key!r} requires grad; detach it.")
        observation = data.select(*actor.in_keys, strict=False)
        return PolicySurrogates(actor, observation, action, loss.surrogate_advantages(data))

    def _solve(self, fvp: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor) -> torch.Tensor:
        """:math:`H^{-1} b` by conjugate gradient with this update's settings."""
        return conjugate_gradient(fvp, b, self.cg_iters, self.cg_residual_tol)

    def _line_search(
        self,
        problem: PolicySurrogates,
        full_step: torch.Tensor,
        old_values: Sequence[float],
        admissible: Callable[[list[float]], bool],
    ) -> tuple[float, float, list[float]]:
        """Backtracks along ``full_step`` to the largest fraction the trust region admits.

        A candidate passes when its KL and the surrogates' changes from ``old_values`` are
        finite, the KL is at most ``max_kl`` and ``admissible(changes)`` holds. A zero or
        non-finite step is not tried.

        Returns:
            the accepted fraction with its KL and changes, or zeros (the actor unchanged).
        """
        last = {}

        def accept(_fraction: float) -> bool:
            kl, values = problem.measure()
            changes = [new - old for new, old in zip(values, old_values, strict=True)]
            last.update(kl=kl, changes=changes)
            if not all(math.isfinite(x) for x in (kl, *changes)):
                return False
            return kl <= self.max_kl and admissible(changes)

        fraction = 0.0
        if full_step.abs().sum() > 0 and torch.isfinite(full_step).all():
            fraction = backtracking_line_search(
                problem.params,
                full_step,
                accept,
                max_backtracks=self.max_backtracks,
                backtrack_coeff=self.backtrack_coeff,
            )
        if fraction == 0.0:
            return 0.0, 0.0, [0.0] * len(old_values)
        return fraction, last["kl"], last["changes"]

    @staticmethod
    def _diagnostics(values: dict[str, float], device: torch.device) -> TensorDict:
        """The step's diagnostics as float scalars on ``device``."""
        return TensorDict(
            {name: torch.tensor(float(value), device=device) for name, value in values.items()},
            batch_size=[],
        )
