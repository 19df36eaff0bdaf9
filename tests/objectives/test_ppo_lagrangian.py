"""PPOLagrangianLoss and its multipliers: the rule, the CMDP, keys, bad input, NaN."""

from __future__ import annotations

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
from torchrl.objectives import ClipPPOLoss

from torchrl_safe.objectives import (
    LagrangeMultiplier,
    PIDLagrangeMultiplier,
    PPOLagrangianLoss,
    episode_cost_estimate,
)


def _loss(**kwargs) -> PPOLagrangianLoss:
    kwargs.setdefault("cost_limit", 2.0)
    return PPOLagrangianLoss(make_actor(), make_critic(), make_critic("cost_value"), **kwargs)


def _batch(num_envs=8, horizon=10, actor=None):
    return collect(make_env(num_envs, horizon), actor or make_actor(), horizon)


def _ppo_epochs(loss, optim, data, epochs=4, minibatch=240):
    loss.compute_advantages(data)
    flat = data.reshape(-1)
    for _ in range(epochs):
        for idx in torch.randperm(flat.shape[0]).split(minibatch):
            out = loss(flat[idx])
            total = (
                out["loss_objective"]
                + out["loss_entropy"]
                + out["loss_critic"]
                + out["loss_cost_critic"]
            )
            optim.zero_grad()
            total.backward()
            optim.step()


# -- the multipliers ------------------------------------------------------------------------


def test_dual_ascent_projects_onto_nonnegative_values():
    m = LagrangeMultiplier(initial_value=0.5, lr=0.1, max_value=1.0)
    assert m.update(2.0).item() == pytest.approx(0.7)  # 0.5 + 0.1 * 2
    assert m.update(10.0).item() == pytest.approx(1.0)  # capped
    assert m.update(-30.0).item() == 0.0  # clamped at 0, not below
    assert m.update(-1.0).item() == 0.0
    assert m.update(1.0).item() == pytest.approx(0.1)  # and rises at once from 0
    state = m.state_dict()
    other = LagrangeMultiplier()
    other.load_state_dict(state)
    assert other().item() == pytest.approx(0.1)


def test_pid_multiplier_follows_stooke_et_al():
    m = PIDLagrangeMultiplier(kp=1.0, ki=0.5, kd=2.0)
    # k=0: I = 0.5 * 2 = 1, P = 2, no derivative yet
    assert m.update(2.0).item() == pytest.approx(3.0)
    # k=1: I = 1 + 0.5 * 3 = 2.5, P = 3, D = 2 * (3 - 2) = 2
    assert m.update(3.0).item() == pytest.approx(7.5)
    # k=2: I = 2.5 + 0.5 = 3.0, P = 1, D = 2 * (1 - 3)_+ = 0: a falling cost is not damped
    assert m.update(1.0).item() == pytest.approx(4.0)
    # k=3: I = 3 - 0.5 * 10 -> 0 (projected), P = -10: lambda = 0
    assert m.update(-10.0).item() == 0.0
    assert m.integral.item() == 0.0
    smooth = PIDLagrangeMultiplier(kp=1.0, ki=0.0, kd=0.0, ema_alpha_p=0.5)
    smooth.update(2.0)
    assert smooth.update(0.0).item() == pytest.approx(1.0)  # P on 0.5 * 2 + 0.5 * 0


@pytest.mark.parametrize(
    "factory, name",
    [
        (lambda: LagrangeMultiplier(lr=0.0), "lr"),
        (lambda: LagrangeMultiplier(initial_value=-1.0), "initial_value"),
        (lambda: LagrangeMultiplier(initial_value=2.0, max_value=1.0), "max_value"),
        (lambda: PIDLagrangeMultiplier(kp=-1.0), "kp"),
        (lambda: PIDLagrangeMultiplier(ema_alpha_d=1.0), "ema_alpha_d"),
    ],
)
def test_bad_multiplier_arguments_raise_value_errors_naming_them(factory, name):
    with pytest.raises(ValueError, match=name):
        factory()


def test_multiplier_rejects_a_nan_violation_and_keeps_its_value():
    m = LagrangeMultiplier(initial_value=0.3)
    with pytest.raises(ValueError, match="violation"):
        m.update(float("nan"))
    assert m().item() == pytest.approx(0.3)


# -- the loss ---------------------------------------------------------------------------------


def test_is_a_clip_ppo_loss_on_the_lagrangian_advantage():
    torch.manual_seed(0)
    loss = _loss(multiplier=LagrangeMultiplier(initial_value=1.5), normalize_advantage=False)
    assert isinstance(loss, ClipPPOLoss)
    data = loss.compute_advantages(_batch())
    out = loss(data)
    assert out["lagrange_multiplier"].item() == pytest.approx(1.5)
    # the same number from TorchRL's ClipPPOLoss fed (A_r - lam A_c) / (1 + lam) directly
    reference = ClipPPOLoss(loss.actor_network, loss.critic_network, normalize_advantage=False)
    combined = data.clone()
    centered = data["cost_advantage"] - data["cost_advantage"].mean()
    combined["advantage"] = (data["advantage"] - 1.5 * centered) / 2.5
    expected = reference(combined)
    torch.testing.assert_close(out["loss_objective"], expected["loss_objective"])
    torch.testing.assert_close(out["loss_critic"], expected["loss_critic"])
    assert out["loss_cost_critic"] > 0
    (out["loss_objective"] + out["loss_cost_critic"]).backward()
    assert all(p.grad is not None for p in loss.cost_critic_network.parameters())


def test_multiplier_rises_while_the_cost_is_over_the_limit_on_the_hazard_cmdp():
    """PPO-Lagrangian from the straight-through-the-hazard policy (cost ~8, limit 2).

    Budget: 10 updates of 32 envs x 30 steps = 9,600 env steps (about 1.5 s here), 4 epochs
    of minibatch 240 each. Measured when written: the multiplier climbs 0.61, 1.13, 1.57,
    2.03, 2.16 while the batch cost falls 8.1, 7.2, 6.4, 6.6, 3.3, then it falls once the
    cost is under the limit (1.3, 0.4, ...).
    """
    torch.manual_seed(0)
    horizon, limit = 30, 2.0
    env = make_env(32, horizon)
    actor = make_actor()
    loss = PPOLagrangianLoss(
        actor,
        make_critic(),
        make_critic("cost_value"),
        cost_limit=limit,
        multiplier=LagrangeMultiplier(lr=0.1),
        entropy_coeff=0.0,
    )
    loss.make_value_estimator(gamma=0.99, lmbda=0.95)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
    costs, lams = [], [loss.lagrange_multiplier.item()]
    for _ in range(10):
        data = collect(env, actor, horizon)
        costs.append(mean_episode_cost(data))
        lams.append(loss.update_multiplier(data).item())
        _ppo_epochs(loss, optim, data)
    assert costs[0] > 3 * limit
    for k, cost in enumerate(costs):
        if cost > limit:
            assert lams[k + 1] > lams[k], (k, costs, lams)
        else:
            assert lams[k + 1] <= lams[k], (k, costs, lams)
    assert max(lams) > 1.0
    assert min(costs[-3:]) < limit  # the multiplier did its job


def test_pid_multiplier_integral_rises_while_over_the_limit():
    torch.manual_seed(0)
    loss = _loss(multiplier=PIDLagrangeMultiplier(kp=0.05, ki=0.05, kd=0.05))
    integrals = [0.0]
    for episode_cost in (8.0, 7.0, 6.0, 3.0):
        lam = loss.update_multiplier(episode_cost)
        integrals.append(loss.multiplier.integral.item())
        assert torch.isfinite(lam) and lam > 0
    assert all(b > a for a, b in zip(integrals[:-1], integrals[1:], strict=True))


def test_update_multiplier_from_a_batch_uses_the_episode_cost_estimate():
    torch.manual_seed(0)
    loss = _loss(multiplier=LagrangeMultiplier(lr=1.0))
    data = _batch()
    cost, _ = episode_cost_estimate(data)
    lam = loss.update_multiplier(data)
    assert lam.item() == pytest.approx(max(cost.item() - 2.0, 0.0))
    with pytest.raises(ValueError, match="episode_cost"):
        loss.update_multiplier(float("inf"))


def test_no_nan_with_truncated_episodes_and_zero_cost():
    torch.manual_seed(0)
    loss = _loss(cost_limit=1.0, multiplier=LagrangeMultiplier(initial_value=1.0, lr=0.5))
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    actor = loss.actor_network
    for _ in range(3):
        data = _batch(actor=actor)
        data["next", "cost"].zero_()
        assert data["next", "truncated"][:, -1].all()
        lam = loss.update_multiplier(data)
        assert torch.isfinite(lam)
        _ppo_epochs(loss, optim, data, epochs=2, minibatch=40)
        assert torch.isfinite(data["cost_advantage"]).all()
        assert torch.isfinite(data["cost_value_target"]).all()
        out = loss(data)
        for key in ("loss_objective", "loss_critic", "loss_cost_critic", "lagrange_multiplier"):
            assert torch.isfinite(out[key]).all(), key
        assert all(torch.isfinite(p).all() for p in loss.parameters())
    assert loss.lagrange_multiplier.item() == 0.0  # 1 - 0.5 - 0.5, then projected at 0
    # exactly constant advantages (zero variance) with both standardisations on
    loss = _loss(normalize_cost_advantage=True, multiplier=LagrangeMultiplier(initial_value=2.0))
    data = _batch()
    for key in ("advantage", "cost_advantage", "value_target", "cost_value_target"):
        data[key] = torch.ones(8, 10, 1)
    out = loss(data)
    assert torch.isfinite(out["loss_objective"]) and out["loss_objective"].abs() < 1e-6


def test_cost_of_shape_b_or_b1_give_the_same_losses():
    torch.manual_seed(0)
    loss = _loss()
    data = _batch()
    a = loss(data.clone())
    trailing = data.clone()
    trailing["next", "cost"] = data["next", "cost"].unsqueeze(-1).double()
    b = loss(trailing)
    for key in ("loss_objective", "loss_cost_critic"):
        torch.testing.assert_close(a[key], b[key])


def test_cost_key_is_configurable():
    torch.manual_seed(0)
    data = _batch()
    data["next", "hazard_cost"] = data["next"].pop("cost")
    by_set_keys = _loss()
    by_set_keys.set_keys(cost="hazard_cost")
    for loss in (_loss(cost_key="hazard_cost"), by_set_keys):
        assert ("next", "hazard_cost") in loss.in_keys
        assert torch.isfinite(loss(data.clone())["loss_cost_critic"])
        loss.update_multiplier(data)


def test_bad_input():
    for limit in (-0.5, float("nan"), "1"):
        with pytest.raises(ValueError, match="cost_limit"):
            _loss(cost_limit=limit)
    with pytest.raises(TypeError, match="multiplier"):
        _loss(multiplier=0.1)
    with pytest.raises(ValueError, match="advantage_norm"):
        _loss(advantage_norm=object())
    loss = _loss()
    data = _batch()
    del data["next", "cost"]
    for call in (loss, loss.compute_advantages, loss.update_multiplier):
        with pytest.raises(KeyError, match=r"PPOLagrangianLoss.*'next', 'cost'"):
            call(data.clone())
    loss.set_keys(cost="hazard")
    with pytest.raises(KeyError, match=r"'next', 'hazard'"):
        loss(data)
