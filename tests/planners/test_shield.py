"""PredictedSafety, OpenLoopPlanner and FallbackPlanner on the point mass with its exact
model; the last two read the plan from the tensordict."""

import pytest
import torch
from _point_mass import WALL, PointMassEnv
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from test_random_shooting import point_mass_model_env, real_point_mass, run

from torchrl_safe.actors import SAFE, ChoiceOverride
from torchrl_safe.planners import (
    ChoicePlanner,
    FallbackPlanner,
    OpenLoopPlanner,
    PredictedSafety,
    RandomShootingPlanner,
    rank_safe_first,
)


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
    before = td.clone()
    # fast towards the wall: braking after a full push is too late; at rest it is not
    assert check(td).tolist() == [False, True]
    assert (td == before).all()
    # the same answer on the plain model env (the env.step path)
    generic = point_mass_model_env(PointMassEnv(), generic=True)
    assert PredictedSafety(generic, brake(), horizon=10)(td).tolist() == [False, True]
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


def test_open_loop_executes_the_plan_it_reads_from_the_tensordict():
    real = PointMassEnv()
    planner = RandomShootingPlanner(point_mass_model_env(real), 4, 50)
    open_loop = OpenLoopPlanner(planner, margin=0.0, tolerance=1e-4)
    td = open_loop(real.reset())
    plan = td["plan"].clone()
    assert bool(plan["min_distance"] > 0)  # far from the wall: predicted safe
    for i in range(1, 4):  # the exact model: reality follows the prediction
        td = open_loop(real.step(td)["next"])
        assert torch.equal(td["action"], plan["actions"][i])
        # every call writes the plan being executed, so every output has the same entries
        assert (td["plan"] == plan).all()
    assert open_loop.planned_calls == 1 and open_loop.open_loop_calls == 3
    open_loop(real.step(td)["next"])  # the plan is used up: plan again
    assert open_loop.planned_calls == 2
    with pytest.raises(TypeError, match="planner must be an MPCPlannerBase"):
        OpenLoopPlanner(brake())


def test_rank_safe_first_prefers_any_safe_plan():
    returns = torch.tensor([[5.0, -3.0, 1.0]])
    distance = torch.tensor([[0.0, 0.5, 0.01]])
    assert rank_safe_first(returns, distance, 0.05).argmax(-1).item() == 1
    assert rank_safe_first(returns, distance, None).argmax(-1).item() == 0
    # nothing predicted safe: the best return wins
    assert rank_safe_first(returns, torch.zeros(1, 3), 0.05).argmax(-1).item() == 0


def push():
    return TensorDictModule(
        lambda obs: torch.tensor([1.0, 0.0]).expand(*obs.shape[:-1], 2).clone(),
        in_keys=["observation"],
        out_keys=["action"],
    )


def test_fallback_planner_acts_where_no_choice_sequence_is_predicted_safe():
    real = PointMassEnv()
    env = point_mass_model_env(real)
    choice = ChoicePlanner(env, [push(), push()], planning_horizon=8, num_candidates=4)
    backup = RandomShootingPlanner(env, planning_horizon=8, num_candidates=200)
    fallback = FallbackPlanner(choice, backup, margin=0.0)
    # the SAFE label where the fallback acted is the actors' business: a ChoiceOverride after it
    expert = TensorDictSequential(fallback, ChoiceOverride(fallback.fallback_key, SAFE))
    torch.manual_seed(0)
    td = real.reset()
    td["observation"] = torch.tensor([0.5, 0.0, 1.0, 0.0])  # both choices crash
    alone = fallback(td.clone())
    assert bool(alone["expert_fallback"]) and alone["choice"].item() == 0  # no relabelling
    assert not torch.equal(alone["action"], torch.tensor([1.0, 0.0]))  # the backup's action
    assert alone["plan", "min_distance"] <= 0  # the primary's plan, kept
    assert fallback.fallback_calls == 1
    out = expert(td)
    assert bool(out["expert_fallback"]) and out["choice"].item() == SAFE
    assert fallback.fallback_calls == 2
    far = real.reset()
    far["observation"] = torch.tensor([-3.0, 0.0, 0.0, 0.0])  # nothing in reach: no fallback
    out = expert(far)
    assert not bool(out["expert_fallback"]) and out["choice"].item() == 0


def test_fallback_planner_reads_the_plan_from_the_tensordict():
    # any module that writes ("plan", "min_distance") can be gated
    def primary_fn(obs):
        return torch.zeros(*obs.shape[:-1], 2), obs[..., 0]

    primary = TensorDictModule(primary_fn, ["observation"], ["action", ("plan", "min_distance")])
    fallback = FallbackPlanner(primary, push(), margin=0.1)
    td = TensorDict({"observation": torch.tensor([[0.5, 0, 0, 0], [0.05, 0, 0, 0]])}, [2])
    out = fallback(td)
    assert out["expert_fallback"].tolist() == [False, True]
    assert out["action"].tolist() == [[0.0, 0.0], [1.0, 0.0]]
    no_plan = TensorDictModule(lambda obs: obs[..., :2], ["observation"], ["action"])
    with pytest.raises(KeyError, match=r"lacks \('plan', 'min_distance'\)"):
        FallbackPlanner(no_plan, push())(td.exclude("plan"))
