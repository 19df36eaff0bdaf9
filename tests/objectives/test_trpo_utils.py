"""The trust-region pieces: conjugate gradient, the Fisher-vector product, the line search."""

from __future__ import annotations

import pytest
import torch
from _cmdp import one_torch_thread  # noqa: F401 (autouse fixture)
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal

from torchrl_safe.objectives.trpo_utils import (
    backtracking_line_search,
    conjugate_gradient,
    fisher_vector_product,
    flat_grad,
    flat_params,
    make_fisher_vector_product,
    policy_kl,
    set_flat_params,
)


def _spd(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    m = torch.randn(n, n, generator=g, dtype=torch.float64)
    return m @ m.T + 0.5 * torch.eye(n, dtype=torch.float64)


@pytest.mark.parametrize("n, seed", [(1, 0), (5, 1), (12, 2)])
def test_conjugate_gradient_solves_an_spd_system(n, seed):
    A = _spd(n, seed)
    b = torch.randn(n, generator=torch.Generator().manual_seed(seed + 10), dtype=torch.float64)
    # in exact arithmetic CG is exact after n iterations; a few more absorb rounding
    x = conjugate_gradient(lambda p: A @ p, b, iters=2 * n, residual_tol=1e-20)
    torch.testing.assert_close(x, torch.linalg.solve(A, b), rtol=1e-8, atol=1e-10)


def test_conjugate_gradient_iterates_descend_the_quadratic_and_zero_rhs_gives_zero():
    # CG minimises f(x) = x^T A x / 2 - b^T x over growing Krylov spaces: f never increases
    # with more iterations (the residual norm itself may)
    A = _spd(20, 3)
    b = torch.ones(20, dtype=torch.float64)
    values = [
        float(x @ A @ x / 2 - b @ x)
        for x in (conjugate_gradient(lambda p: A @ p, b, iters=k) for k in range(1, 8))
    ]
    assert values[0] < 0
    assert all(
        later <= earlier + 1e-12 for earlier, later in zip(values[:-1], values[1:], strict=True)
    )
    assert conjugate_gradient(lambda p: A @ p, torch.zeros(20), iters=5).abs().sum() == 0


@pytest.mark.parametrize("kwargs", [{"iters": 0}, {"iters": 2.5}, {"residual_tol": -1.0}])
def test_conjugate_gradient_rejects_bad_arguments(kwargs):
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name):
        conjugate_gradient(lambda p: p, torch.ones(2), **kwargs)


def _tiny_actor(distribution_class) -> ProbabilisticActor:
    net = torch.nn.Sequential(
        torch.nn.Linear(3, 4), torch.nn.Tanh(), torch.nn.Linear(4, 4), NormalParamExtractor()
    )
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module, in_keys=["loc", "scale"], distribution_class=distribution_class
    ).double()


@pytest.mark.parametrize("distribution_class", [TanhNormal, IndependentNormal])
def test_fisher_vector_product_matches_the_explicit_hessian_of_the_mean_kl(
    distribution_class,
):
    """F v by double back-propagation equals H v, H the autograd Hessian at the parameters."""
    torch.manual_seed(0)
    actor = _tiny_actor(distribution_class)
    obs = TensorDict({"observation": torch.randn(16, 3, dtype=torch.float64)}, [16])
    params = list(actor.parameters())
    names = [name for name, _ in actor.named_parameters()]
    shapes = [p.shape for p in params]
    with torch.no_grad():
        old = actor.get_dist(obs.clone())

    def mean_kl(theta: torch.Tensor) -> torch.Tensor:
        # the same policy, run with the parameters given as one flat vector
        chunks = theta.split([s.numel() for s in shapes])
        values = {n: c.view(s) for n, c, s in zip(names, chunks, shapes, strict=True)}
        with TensorDict(values, []).unflatten_keys(".").to_module(actor):
            return policy_kl(old, actor.get_dist(obs.clone())).mean()

    theta0 = flat_params(params)
    hessian = torch.autograd.functional.hessian(mean_kl, theta0)
    kl = policy_kl(old, actor.get_dist(obs.clone())).mean()
    fvp = make_fisher_vector_product(kl, params, damping=0.0)
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        v = torch.randn(theta0.numel(), generator=g, dtype=torch.float64)
        torch.testing.assert_close(fvp(v), hessian @ v, rtol=1e-9, atol=1e-12)
    # the whole matrix, column by column; symmetric positive semi-definite as a Fisher is
    basis = torch.eye(theta0.numel(), dtype=torch.float64)
    fisher = torch.stack([fvp(e) for e in basis], 1)
    torch.testing.assert_close(fisher, hessian, rtol=1e-9, atol=1e-12)
    assert torch.linalg.eigvalsh((fisher + fisher.T) / 2).min() > -1e-10
    # damping adds a multiple of the identity
    v = torch.randn(theta0.numel(), generator=g, dtype=torch.float64)
    damped = fisher_vector_product(
        policy_kl(old, actor.get_dist(obs.clone())).mean(), params, v, damping=0.3
    )
    torch.testing.assert_close(damped, hessian @ v + 0.3 * v, rtol=1e-9, atol=1e-12)


def test_policy_kl_falls_back_to_the_sampled_actions_without_a_closed_form():
    old = torch.distributions.Beta(torch.full((4,), 2.0), torch.full((4,), 3.0))
    new = torch.distributions.Kumaraswamy(torch.full((4,), 2.0), torch.full((4,), 3.0))
    actions = torch.full((4,), 0.3)
    expected = old.log_prob(actions) - new.log_prob(actions)
    torch.testing.assert_close(policy_kl(old, new, actions), expected)
    with pytest.raises(ValueError, match="actions"):
        policy_kl(old, new)


def test_flat_helpers_round_trip_and_zero_fill_unused_parameters():
    net = torch.nn.Linear(3, 2)
    theta = torch.arange(8.0)
    set_flat_params(net.parameters(), theta)
    torch.testing.assert_close(flat_params(net.parameters()), theta)
    unused = torch.nn.Parameter(torch.ones(2))
    grad = flat_grad(net(torch.ones(3)).sum(), [*net.parameters(), unused])
    assert grad.shape == (10,) and grad[-2:].abs().sum() == 0
    with pytest.raises(ValueError, match="flat"):
        set_flat_params(net.parameters(), torch.zeros(7))


def test_backtracking_line_search_shrinks_then_restores_when_nothing_is_accepted():
    w = torch.zeros(2)
    tried = []

    def accept(fraction):
        tried.append((fraction, w.clone()))
        return w.sum() < 0.5

    assert backtracking_line_search([w], torch.ones(2), accept, backtrack_coeff=0.5) == 0.125
    # the candidate is in place when accept is called
    torch.testing.assert_close(tried[-1][1], torch.full((2,), 0.125))
    torch.testing.assert_close(w, torch.full((2,), 0.125))
    w.zero_()
    assert backtracking_line_search([w], torch.ones(2), lambda f: False, max_backtracks=3) == 0.0
    assert w.abs().sum() == 0
    with pytest.raises(ValueError, match="backtrack_coeff"):
        backtracking_line_search([w], torch.ones(2), lambda f: True, backtrack_coeff=1.0)
