"""PredictedSafety and OpenLoopPlanner on the point mass with its exact model."""

import pytest
import torch
from _point_mass import WALL, PointMassEnv
from tensordict.nn import TensorDictModule
from test_random_shooting import point_mass_model_env, real_point_mass, run

from torchrl_safe.planners import OpenLoopPlanner, PredictedSafety, RandomShootingPlanner


def brake():
    return TensorDictModule(
        lambda obs: (-obs[..., 2:]).clamp(-1, 1), in_keys=["observation"], out_keys=["action"]
    )


def test_predicted_safety_flags_actions_that_lead_into_the_wall():
    env = point_mass_model_env(PointMassEnv())
    check = PredictedSafety(env, brake(), horizon=10, margin=0.0)
    td = PointMassEnv().reset().expand(2).clone()
    td["observation"] = torch.tensor([[0.6, 0.0, 1.5, 0.0], [0.0, 0.0, 0.0, 0.0]])
    td["action"] = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    # fast towards the wall: braking after a full push is too late; at rest it is not
    assert check(td).tolist() == [False, True]
    with pytest.raises(ValueError, match="margin must be >= 0"):
        PredictedSafety(env, brake(), horizon=3, margin=-1)


def test_open_loop_execution_stays_safe_and_saves_planning_calls():
    torch.manual_seed(0)
    real = real_point_mass()
    planner = RandomShootingPlanner(
        point_mass_model_env(real), planning_horizon=10, num_candidates=200
    )
    open_loop = OpenLoopPlanner(planner, margin=0.05, tolerance=1e-3)
    violations, _ = run(real, open_loop, 300)
    assert violations == 0
    # an exact model never deviates: most actions come from queued plans
    assert open_loop.open_loop_calls > open_loop.planned_calls


def test_open_loop_replans_when_reality_leaves_the_prediction():
    real = PointMassEnv()
    planner = RandomShootingPlanner(
        point_mass_model_env(real), planning_horizon=5, num_candidates=50
    )
    open_loop = OpenLoopPlanner(planner, margin=0.0, tolerance=1e-3)
    td = real.reset()
    td = open_loop(td)
    assert open_loop.planned_calls == 1
    moved = td.clone()
    moved["observation"] = moved["observation"] + 0.5  # not where the plan said
    open_loop(moved)
    assert open_loop.planned_calls == 2 and open_loop.open_loop_calls == 0
    assert WALL.in_keys == ["observation"]


def test_shielded_policy_falls_back_where_the_action_is_not_predicted_safe():
    from torchrl_safe.planners import ShieldedPolicy

    env = point_mass_model_env(PointMassEnv())
    push = TensorDictModule(
        lambda obs: torch.tensor([1.0, 0.0]).expand(*obs.shape[:-1], 2).clone(),
        in_keys=["observation"],
        out_keys=["action"],
    )
    shielded = ShieldedPolicy(push, brake(), PredictedSafety(env, brake(), horizon=10))
    td = PointMassEnv().reset().expand(2).clone()
    td["observation"] = torch.tensor([[0.6, 0.0, 1.5, 0.0], [-3.0, 0.0, 0.0, 0.0]])
    out = shielded(td)
    assert out["shield_override"].tolist() == [True, False]
    torch.testing.assert_close(out["action"][0], torch.tensor([-1.0, 0.0]))  # braking
    torch.testing.assert_close(out["action"][1], torch.tensor([1.0, 0.0]))  # its own


def test_rank_safe_first_prefers_any_safe_plan():
    from torchrl_safe.planners import rank_safe_first

    returns = torch.tensor([[5.0, -3.0, 1.0]])
    distance = torch.tensor([[0.0, 0.5, 0.01]])
    assert rank_safe_first(returns, distance, 0.05).argmax(-1).item() == 1
    assert rank_safe_first(returns, distance, None).argmax(-1).item() == 0
    # nothing predicted safe: the best return wins
    assert rank_safe_first(returns, torch.zeros(1, 3), 0.05).argmax(-1).item() == 0


def test_fallback_planner_acts_where_no_choice_sequence_is_predicted_safe():
    from torchrl_safe.planners import ChoicePlanner, FallbackPlanner

    real = PointMassEnv()
    env = point_mass_model_env(real)
    push = TensorDictModule(
        lambda obs: torch.tensor([1.0, 0.0]).expand(*obs.shape[:-1], 2).clone(),
        in_keys=["observation"],
        out_keys=["action"],
    )
    choice = ChoicePlanner(env, [push, push], planning_horizon=8, num_candidates=4)
    backup = RandomShootingPlanner(env, planning_horizon=8, num_candidates=200)
    expert = FallbackPlanner(choice, backup, margin=0.0)
    torch.manual_seed(0)
    td = real.reset()
    td["observation"] = torch.tensor([0.5, 0.0, 1.0, 0.0])  # both choices crash
    out = expert(td)
    assert bool(out["expert_fallback"]) and out["choice"].item() == 1
    assert expert.fallback_calls == 1
    far = real.reset()
    far["observation"] = torch.tensor([-3.0, 0.0, 0.0, 0.0])  # nothing in reach: no fallback
    assert not bool(expert(far)["expert_fallback"])
