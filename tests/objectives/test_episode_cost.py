"""The shared cost helpers: the episode-cost estimate, the cost GAE both losses run, and the
test CMDP itself."""

from __future__ import annotations

import pytest
import torch
from _cmdp import (
    HAZARD_CENTER,
    HAZARD_RADIUS,
    collect,
    make_actor,
    make_critic,
    make_env,
    one_torch_thread,  # noqa: F401 (autouse fixture)
)
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_safe.objectives import CPOLoss, PPOLagrangianLoss, episode_cost_estimate


def test_episode_cost_estimate_counts_cost_per_episode_end():
    cost = torch.tensor([[0.0, 1.0, 1.0, 0.0, 1.0, 0.0], [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]])
    done = torch.zeros(2, 6, 1, dtype=torch.bool)
    done[:, 2] = True
    done[:, 5] = True
    td = TensorDict({"next": {"cost": cost, "done": done}}, [2, 6])
    episode_cost, episode_length = episode_cost_estimate(td)
    assert episode_cost.item() == pytest.approx(5 / 4)
    assert episode_length.item() == pytest.approx(3.0)
    # [*B, 1] costs and no episode end: each row is one episode
    td = TensorDict({"next": {"cost": cost.unsqueeze(-1), "done": torch.zeros_like(done)}}, [2, 6])
    episode_cost, episode_length = episode_cost_estimate(td)
    assert episode_cost.item() == pytest.approx(2.5)
    assert episode_length.item() == pytest.approx(6.0)
    with pytest.raises(KeyError, match="safety_cost"):
        episode_cost_estimate(td, cost_key="safety_cost")


def test_the_hazard_cmdp_is_a_valid_env_whose_episodes_end_truncated():
    env = make_env(4, horizon=6)
    check_env_specs(env)
    data = collect(env, make_actor(), 6)
    assert data["next", "cost"].shape == (4, 6)  # [*B], as SafetyGymnasiumWrapper writes it
    assert data["next", "truncated"][:, -1].all() and not data["next", "terminated"].any()
    # heading straight for the goal crosses the hazard
    data = collect(make_env(4, horizon=20), make_actor(scale=0.05), 20)
    inside = (data["next", "observation"] - torch.tensor(HAZARD_CENTER)).norm(dim=-1)
    assert ((inside < HAZARD_RADIUS) == data["next", "cost"].bool()).all()
    assert data["next", "cost"].sum(-1).min() > 3


def test_both_losses_share_the_cost_gae_and_its_defaults():
    """CPOLoss and PPOLagrangianLoss run the same cost GAE (objectives/_common.py)."""
    torch.manual_seed(0)
    cost_critic = make_critic("cost_value")
    cpo = CPOLoss(make_actor(), make_critic(), cost_critic, cost_limit=1.0)
    ppo = PPOLagrangianLoss(make_actor(), make_critic(), cost_critic, cost_limit=1.0)
    for loss in (cpo, ppo):
        loss.make_value_estimator(gamma=0.9, lmbda=0.8)  # the cost's default to these
        assert loss.cost_value_estimator.gamma == pytest.approx(0.9)
        assert loss.cost_value_estimator.lmbda == pytest.approx(0.8)
    data = collect(make_env(4, horizon=6), make_actor(), 6)
    a, b = cpo.compute_advantages(data.clone()), ppo.compute_advantages(data.clone())
    for key in ("cost_advantage", "cost_value_target"):
        torch.testing.assert_close(a[key], b[key])
    assert cpo.measure_episode_cost(data) == ppo.measure_episode_cost(data)
