"""CPOLoss and CPOUpdate: the dual solve in closed form, the update on a small CMDP, keys,
bad input, NaN."""

from __future__ import annotations

import math
import time

import pytest
import torch
from _cmdp import (
    collect,
    make_actor,
    make_critic,
    make_env,
    mean_episode_cost,
    one_torch_thread,  # noqa: F401 (autouse fixture)
)
from tensordict import TensorDict
from torchrl.modules import ValueOperator
from torchrl.objectives.utils import ValueEstimators

from torchrl_safe.objectives import (
    CPO_CASES,
    CPOLoss,
    CPOUpdate,
    cpo_dual_solve,
    cpo_step_direction,
    episode_cost_estimate,
)

# -- the dual solve -------------------------------------------------------------------------
#
# With H = I in two dimensions and max_kl = 1/2 the trust region 1/2 |x|^2 <= 1/2 is the unit
# disk, so every case has a closed form. The reward gradient is g = (1, 0): "go right".

DELTA = 0.5
G = torch.tensor([1.0, 0.0], dtype=torch.float64)
ROOT = math.sqrt(1.75)


def _solve(b, c):
    b = torch.tensor(b, dtype=torch.float64)
    sol = cpo_dual_solve(G @ G, G @ b, b @ b, c, DELTA)
    return sol, cpo_step_direction(G, b, sol), b


def test_feasible_policy_active_constraint():
    # constraint -1/2 + x1 + x2 <= 0: the unconstrained step (1, 0) violates it, so the step
    # is where the line x1 + x2 = 1/2 meets the unit circle, on the right
    sol, x, b = _solve([1.0, 1.0], -0.5)
    assert sol.case == "feasible"
    torch.testing.assert_close(x, torch.tensor([0.25 + ROOT / 2, 0.25 - ROOT / 2]).double())
    # x = (g - nu b) / lam  =>  1 / lam = x1 - x2 and nu / lam = -x2
    assert sol.lam == pytest.approx(1 / ROOT)
    assert sol.nu == pytest.approx(0.5 - 0.25 / ROOT)
    assert -0.5 + b @ x == pytest.approx(0.0, abs=1e-9)  # active
    assert x @ x == pytest.approx(1.0)  # on the trust-region boundary


def test_infeasible_policy_recoverable_within_the_trust_region():
    # c = 1/2 > 0 but B = 2 delta - c^2 / s = 7/8 >= 0: the line x1 + x2 = -1/2 crosses the disk
    sol, x, b = _solve([1.0, 1.0], 0.5)
    assert sol.case == "feasible"
    torch.testing.assert_close(x, torch.tensor([(-0.5 + ROOT) / 2, (-0.5 - ROOT) / 2]).double())
    assert sol.lam == pytest.approx(1 / ROOT)
    assert sol.nu == pytest.approx(0.5 + 0.25 / ROOT)
    assert 0.5 + b @ x == pytest.approx(0.0, abs=1e-9)


def test_infeasible_recovery_step_only_decreases_the_cost():
    # c = 2, s = 2: B = 1 - 4 / 2 < 0, no point of the disk satisfies 2 + x1 + x2 <= 0;
    # the step is the steepest cost descent to the boundary, x = -sqrt(2 delta / s) b
    sol, x, b = _solve([1.0, 1.0], 2.0)
    assert sol.case == "infeasible"
    assert sol.nu == pytest.approx(math.sqrt(2 * DELTA / 2))
    torch.testing.assert_close(x, -torch.tensor([1.0, 1.0]).double() / math.sqrt(2))


@pytest.mark.parametrize(
    "b, c",
    [
        ([1.0, 1.0], -2.0),  # B < 0 and c < 0: the constraint never binds in the disk
        ([-1.0, 1.0], -0.5),  # r < 0: the TRPO step already decreases the cost
        ([0.0, 0.0], -0.5),  # s = 0: the cost does not depend on the policy
        ([0.0, 0.0], 0.0),
    ],
)
def test_inactive_constraint_gives_the_trpo_step(b, c):
    sol, x, _ = _solve(b, c)
    assert sol.case == "inactive"
    assert sol.nu == 0.0
    assert sol.lam == pytest.approx(math.sqrt((G @ G).item() / (2 * DELTA)))  # = 1
    torch.testing.assert_close(x, torch.tensor([1.0, 0.0]).double())  # sqrt(2 delta/q) g


@pytest.mark.parametrize("seed", range(4))
def test_dual_step_is_the_best_feasible_point_of_the_trust_region(seed):
    """With a random Fisher, the dual's step beats every sampled feasible point."""
    gen = torch.Generator().manual_seed(seed)
    m = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    H = m @ m.T + 0.3 * torch.eye(3, dtype=torch.float64)
    g, b = torch.randn(2, 3, generator=gen, dtype=torch.float64)
    H_inv = torch.linalg.inv(H)
    v, w = H_inv @ g, H_inv @ b
    s = float(b @ w)
    delta = 0.05
    c = 0.5 * math.sqrt(2 * delta * s) * (2 * torch.rand((), generator=gen).item() - 1)
    sol = cpo_dual_solve(g @ v, g @ w, s, c, delta)
    assert sol.case in ("feasible", "inactive")
    x = cpo_step_direction(v, w, sol)
    assert 0.5 * x @ H @ x <= delta * (1 + 1e-6)
    assert c + b @ x <= 1e-6
    # points of the ellipsoid 1/2 y^T H y <= delta: y = sqrt(2 delta) L^-T u, |u| <= 1
    L = torch.linalg.cholesky(H)
    u = torch.randn(20000, 3, generator=gen, dtype=torch.float64)
    u = u / u.norm(dim=-1, keepdim=True) * torch.rand(20000, 1, generator=gen).double() ** (1 / 3)
    y = math.sqrt(2 * delta) * torch.linalg.solve_triangular(L.T, u.T, upper=True).T
    feasible = y[c + y @ b <= 0]
    assert feasible.shape[0] > 100
    assert g @ x >= (feasible @ g).max() - 1e-9


def test_dual_solve_rejects_non_finite_input_and_bad_max_kl():
    with pytest.raises(ValueError, match="non-finite"):
        cpo_dual_solve(1.0, float("nan"), 1.0, 0.0, 0.01)
    with pytest.raises(ValueError, match="max_kl"):
        cpo_dual_solve(1.0, 0.0, 1.0, 0.0, 0.0)


# -- the loss and the update ------------------------------------------------------------------

UPDATE_OPTIONS = ("max_kl", "damping", "cg_iters", "cg_residual_tol", "max_backtracks")


def _loss(**kwargs) -> CPOLoss:
    kwargs.setdefault("cost_limit", 2.0)
    return CPOLoss(make_actor(), make_critic(), make_critic("cost_value"), **kwargs)


def _cpo(**kwargs) -> tuple[CPOLoss, CPOUpdate]:
    """A loss and its update; the update's options go to CPOUpdate, the others to CPOLoss."""
    options = {k: kwargs.pop(k) for k in (*UPDATE_OPTIONS, "backtrack_coeff") if k in kwargs}
    loss = _loss(**kwargs)
    return loss, CPOUpdate(loss, **options)


def _batch(num_envs=8, horizon=10, actor=None):
    env = make_env(num_envs, horizon)
    return collect(env, actor if actor is not None else make_actor(), horizon)


def _regress_critics(loss, optimizer, data, epochs, minibatch_size=None) -> dict[str, float]:
    """What a CPO recipe does after the policy step: epochs of minibatch Adam on the critics."""
    flat = loss.valid_rows(data)
    n = flat.shape[0]
    size = n if minibatch_size is None else min(minibatch_size, n)
    means = {}
    for _ in range(epochs):
        sums, batches = {"loss_critic": 0.0, "loss_cost_critic": 0.0}, 0
        for index in torch.randperm(n).split(size):
            out = loss(flat[index])
            optimizer.zero_grad(set_to_none=True)
            (out["loss_critic"] + out["loss_cost_critic"]).backward()
            optimizer.step()
            for key in sums:
                sums[key] += out[key].item()
            batches += 1
        means = {k: v / batches for k, v in sums.items()}
    return means


def _critic_optimizer(loss, lr=1e-3):
    params = [*loss.critic_network.parameters(), *loss.cost_critic_network.parameters()]
    return torch.optim.Adam(params, lr=lr)


def test_cpo_brings_the_episode_cost_under_its_limit_on_the_hazard_cmdp():
    """From a policy heading straight through the hazard (~8 cost per episode, limit 2).

    Budget: 20 updates of 32 envs x 30 steps = 19,200 env steps (about 4 s on 2 CPU cores).
    Measured when written (seed 0): the batch costs go 8.1, 6.9, 4.4, 2.3, ... and the last
    five average 1.5; seeds 0-4 give 1.0 to 1.7, while the return stays above the start's.
    """
    torch.manual_seed(0)
    horizon, limit, max_kl = 30, 2.0, 0.02
    env = make_env(32, horizon)
    actor = make_actor()
    loss = CPOLoss(actor, make_critic(), make_critic("cost_value"), cost_limit=limit)
    loss.make_value_estimator(gamma=0.99, lmbda=0.95)
    update = CPOUpdate(loss, max_kl=max_kl)
    optimizer = _critic_optimizer(loss)
    costs, returns, cases = [], [], []
    start = time.perf_counter()
    for _ in range(20):
        data = collect(env, actor, horizon)
        costs.append(mean_episode_cost(data))
        returns.append(data["next", "reward"].sum(-2).mean().item())
        info = update(data)
        _regress_critics(loss, optimizer, data, epochs=20, minibatch_size=256)
        cases.append(info["case"])
        assert info["kl"] <= max_kl
        assert all(torch.isfinite(value).all() for value in info.values() if torch.is_tensor(value))
    elapsed = time.perf_counter() - start
    assert costs[0] > 3 * limit  # the test starts far from feasible...
    assert "infeasible" in cases[:3]  # ...so CPO starts with recovery steps
    last = sum(costs[-5:]) / 5
    assert last <= limit, f"mean episode cost of the last 5 batches {last:.2f} > {limit}"
    assert sum(returns[-5:]) / 5 > 0.9 * returns[0]  # safe, and still heading for the goal
    assert elapsed < 60


def test_the_loss_holds_no_optimizer_and_its_losses_give_critic_gradients_only():
    torch.manual_seed(0)
    loss = _loss()
    assert not any(isinstance(v, torch.optim.Optimizer) for v in vars(loss).values())
    assert not hasattr(loss, "critic_optimizer")
    data = _batch()
    out = loss(data)
    assert {"loss_critic", "loss_cost_critic"} <= set(out.keys())
    assert set(loss.out_keys) == set(out.keys())
    for key, value in out.items():
        assert value.shape == () and torch.isfinite(value), key
        # diagnostics are detached, as in TorchRL's losses; the losses are not
        assert value.requires_grad == key.startswith("loss_"), key
    (out["loss_critic"] + out["loss_cost_critic"]).backward()
    for net in (loss.critic_network, loss.cost_critic_network):
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())
    # the targets are labels: no gradient reaches the actor, and none flows through them
    assert all(p.grad is None for p in loss.actor_network.parameters())
    # forward leaves its input alone; given the targets, it does not recompute them
    assert "value_target" not in data.keys()
    loss.compute_advantages(data)
    data["value_target"] = torch.zeros_like(data["value_target"])
    prediction = loss.critic_network(data.select("observation"))["state_value"]
    expected = (prediction**2).mean()
    torch.testing.assert_close(loss(data)["loss_critic"], expected)
    without = _loss(log_explained_variance=False)
    assert set(without(_batch()).keys()) == {"loss_critic", "loss_cost_critic"}


def test_update_reports_its_diagnostics_and_writes_the_advantages():
    torch.manual_seed(0)
    loss, update = _cpo()
    data = _batch()
    critics = [p.detach().clone() for p in loss.critic_network.parameters()]
    info = update(data)
    expected = {
        "kl",
        "step_size",
        "lambda",
        "nu",
        "constraint",
        "episode_cost",
        "episode_length",
        "cost_surrogate",
        "surrogate_episode_cost",
        "reward_surrogate",
        "predicted_cost_change",
        "case",
        "case_id",
    }
    assert expected == set(info.keys())
    assert info["case"] == CPO_CASES[info["case_id"].item()]
    assert 0.0 <= info["step_size"] <= 1.0
    cost, length = episode_cost_estimate(data)
    assert info["episode_cost"] == pytest.approx(cost.item())
    assert info["episode_length"] == pytest.approx(10.0)
    assert info["constraint"] == pytest.approx(cost.item() - 2.0)
    for key in ("advantage", "value_target", "cost_advantage", "cost_value_target"):
        assert data[key].shape == (8, 10, 1)
    # the update moves the actor only
    for p, q in zip(loss.critic_network.parameters(), critics, strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    assert update.step == update.__call__
    assert "max_kl=0.01" in repr(update)


def test_update_respects_the_kl_bound_and_the_case_logic():
    """On the CMDP, far over the limit and far under it."""
    torch.manual_seed(0)
    for limit, case in ((0.0, "infeasible"), (100.0, "inactive")):
        loss, update = _cpo(cost_limit=limit, max_kl=0.005)
        data = _batch(num_envs=16, horizon=20)
        before = torch.nn.utils.parameters_to_vector(loss.actor_network.parameters()).clone()
        info = update(data)
        assert info["case"] == case
        assert info["step_size"] > 0 and 0 < info["kl"] <= 0.005
        moved = torch.nn.utils.parameters_to_vector(loss.actor_network.parameters())
        assert not torch.equal(before, moved)
        if case == "infeasible":
            # a recovery step: the cost surrogate must go down, whatever the reward does
            assert info["nu"] > 0 and info["lambda"] == 0
            assert info["cost_surrogate"] <= 0 and info["predicted_cost_change"] < 0
        else:
            assert info["nu"] == 0 and info["reward_surrogate"] >= 0


def test_episode_cost_given_to_the_update_overrides_the_batch_estimate():
    torch.manual_seed(0)
    _, update = _cpo()
    info = update(_batch(), episode_cost=10.0, episode_length=10.0)
    assert info["constraint"] == pytest.approx(8.0)
    with pytest.raises(ValueError, match="episode_cost"):
        update(_batch(), episode_cost=float("nan"))
    with pytest.raises(ValueError, match="episode_length"):
        update(_batch(), episode_cost=1.0, episode_length=0.0)


def test_failed_line_search_leaves_the_policy_unchanged(monkeypatch):
    # the KL of the step and of its line search is computed in trpo_utils (PolicySurrogates)
    import torchrl_safe.objectives.trpo_utils as trpo_utils_module

    real_kl = trpo_utils_module.policy_kl

    def kl_too_large_in_the_line_search(old, new, actions=None):
        # the Fisher (built with grad) is the true one; every candidate (no grad) looks too far
        kl = real_kl(old, new, actions)
        return kl if torch.is_grad_enabled() else kl + 1.0

    monkeypatch.setattr(trpo_utils_module, "policy_kl", kl_too_large_in_the_line_search)
    torch.manual_seed(0)
    loss, update = _cpo(max_backtracks=3)
    before = [p.detach().clone() for p in loss.actor_network.parameters()]
    info = update(_batch())
    assert info["step_size"] == 0.0 and info["kl"] == 0.0
    for p, q in zip(loss.actor_network.parameters(), before, strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_cost_of_shape_b_or_b1_and_float64_give_the_same_advantages():
    torch.manual_seed(0)
    loss = _loss()
    data = _batch()
    assert data["next", "cost"].shape == (8, 10)  # the SafetyGymnasiumWrapper layout
    a = loss.compute_advantages(data.clone())
    trailing = data.clone()
    trailing["next", "cost"] = data["next", "cost"].unsqueeze(-1)
    b = loss.compute_advantages(trailing)
    wide = data.clone()
    wide["next", "cost"] = data["next", "cost"].double()
    c = loss.compute_advantages(wide)
    for other in (b, c):
        torch.testing.assert_close(a["cost_advantage"], other["cost_advantage"])
        torch.testing.assert_close(a["cost_value_target"], other["cost_value_target"])
    # the caller's cost keeps its own layout
    assert data["next", "cost"].shape == (8, 10)
    bad = data.clone()
    bad["next", "cost"] = torch.zeros(8, 10, 2)
    with pytest.raises(ValueError, match="cost"):
        loss.compute_advantages(bad)


def test_cost_key_is_configurable():
    torch.manual_seed(0)
    data = _batch()
    data["next", "hazard_cost"] = data["next"].pop("cost")
    by_set_keys = _loss()
    by_set_keys.set_keys(cost="hazard_cost")
    for loss in (_loss(cost_key="hazard_cost"), by_set_keys):
        assert loss.tensor_keys.cost == "hazard_cost"
        assert ("next", "hazard_cost") in loss.in_keys
        info = CPOUpdate(loss)(data.clone())
        assert torch.isfinite(info["constraint"])


def test_truncated_episodes_bootstrap_from_the_cost_critic_and_terminated_ones_do_not():
    loss = _loss()
    critic = loss.cost_critic_network
    with torch.no_grad():  # a cost critic that says 3 everywhere
        for p in critic.parameters():
            p.zero_()
        critic.module[-1].bias.fill_(3.0)
    loss.make_value_estimator(gamma=0.9, lmbda=0.95)
    data = _batch(num_envs=2, horizon=4)
    data["next", "cost"].zero_()
    assert data["next", "truncated"][:, -1].all() and not data["next", "terminated"].any()
    truncated = loss.compute_advantages(data.clone())
    # last step of a truncated episode: 0 cost + gamma * V(next) = 2.7
    torch.testing.assert_close(truncated["cost_value_target"][:, -1], torch.full((2, 1), 0.9 * 3.0))
    ended = data.clone()
    ended["next", "terminated"] = ended["next", "done"].clone()
    terminated = loss.compute_advantages(ended)
    torch.testing.assert_close(terminated["cost_value_target"][:, -1], torch.zeros(2, 1))


def test_no_nan_with_truncated_episodes_and_zero_cost():
    torch.manual_seed(0)
    loss, update = _cpo(cost_limit=0.0)
    optimizer = _critic_optimizer(loss)
    actor = loss.actor_network
    for _ in range(3):
        data = _batch(actor=actor)
        data["next", "cost"].zero_()  # cost identically zero, every episode truncated
        info = update(data)
        losses = _regress_critics(loss, optimizer, data, epochs=3)
        assert all(math.isfinite(v) for v in losses.values())
        for key, value in info.items():
            if torch.is_tensor(value):
                assert torch.isfinite(value).all(), key
        assert torch.isfinite(data["cost_advantage"]).all()
        for net in (loss.actor_network, loss.critic_network, loss.cost_critic_network):
            assert all(torch.isfinite(p).all() for p in net.parameters())
    # zero-variance advantages: the std guard keeps the step finite (and zero here)
    data = _batch(actor=actor)
    data["advantage"] = torch.zeros(8, 10, 1)
    data["value_target"] = torch.zeros(8, 10, 1)
    data["cost_advantage"] = torch.zeros(8, 10, 1)
    data["cost_value_target"] = torch.zeros(8, 10, 1)
    before = [p.detach().clone() for p in actor.parameters()]
    info = update(data)
    assert info["case"] == "inactive" and info["step_size"] == 0.0
    for p, q in zip(actor.parameters(), before, strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


@pytest.mark.parametrize("limit", [-1.0, float("nan"), float("inf"), "2", None])
def test_bad_cost_limit_raises_value_error_naming_it(limit):
    with pytest.raises(ValueError, match="cost_limit"):
        _loss(cost_limit=limit)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"max_kl": 0.0}, "max_kl"),
        ({"damping": -1.0}, "damping"),
        ({"cg_iters": 0}, "cg_iters"),
        ({"max_backtracks": 0}, "max_backtracks"),
        ({"backtrack_coeff": 1.5}, "backtrack_coeff"),
        ({"backtrack_coeff": "0.5"}, "backtrack_coeff"),
        ({"loss_critic_type": "huber"}, "loss_critic_type"),
    ],
)
def test_bad_hyperparameters_raise_value_errors_naming_them(kwargs, name):
    with pytest.raises(ValueError, match=name):
        _cpo(**kwargs)


def test_the_update_needs_a_cpo_loss():
    with pytest.raises(TypeError, match="CPOLoss"):
        CPOUpdate(make_critic())


def test_shared_parameters_are_rejected():
    critic = make_critic()
    with pytest.raises(ValueError, match="critic_network and cost_critic_network share"):
        CPOLoss(make_actor(), critic, critic, cost_limit=1.0)
    actor = make_actor()
    trunk = actor.module[0].module[0][0]  # the actor's first layer, reused by a critic
    shared = ValueOperator(torch.nn.Sequential(trunk, torch.nn.Linear(32, 1)), ["observation"])
    with pytest.raises(ValueError, match="actor_network and critic_network share"):
        CPOLoss(actor, shared, make_critic("cost_value"), cost_limit=1.0)


def test_missing_cost_raises_key_error_naming_the_key_and_the_loss():
    loss, update = _cpo()
    data = _batch()
    del data["next", "cost"]
    for call in (update, loss, loss.compute_advantages):
        with pytest.raises(KeyError, match=r"CPOLoss.*'next', 'cost'"):
            call(data.clone())
    # with the advantages already there, the batch's episode cost still needs the cost
    ready = loss.compute_advantages(_batch())
    del ready["next", "cost"]
    with pytest.raises(KeyError, match=r"CPOLoss.*'next', 'cost'"):
        update(ready)
    loss.set_keys(cost=("safety", "cost"))
    with pytest.raises(KeyError, match=r"'next', 'safety', 'cost'"):
        loss(data)


def test_missing_reward_raises_key_error():
    loss = _loss()
    data = _batch()
    del data["next", "reward"]
    with pytest.raises(KeyError, match="reward"):
        loss.compute_advantages(data)


def test_default_gaes_are_built_on_first_use_and_can_be_rebuilt():
    torch.manual_seed(0)
    loss, update = _cpo()
    td = TensorDict(_batch(num_envs=2, horizon=3).to_dict(), [2, 3])
    assert update(td)["case"] in CPO_CASES
    assert loss.value_estimator.gamma == pytest.approx(0.99)
    assert loss.cost_value_estimator.lmbda == pytest.approx(0.95)
    loss.make_value_estimator(gamma=0.9, lmbda=0.8, cost_gamma=1.0)
    assert loss.value_estimator.gamma == pytest.approx(0.9)
    assert loss.cost_value_estimator.gamma == pytest.approx(1.0)
    assert loss.cost_value_estimator.lmbda == pytest.approx(0.8)
    with pytest.raises(NotImplementedError, match="GAE"):
        loss.make_value_estimator(ValueEstimators.TD0)
