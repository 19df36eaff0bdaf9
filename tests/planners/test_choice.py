"""ChoicePlanner: picks the sub-policy whose imagined future is best; shapes, seeding, errors."""

import pytest
import torch
from _point_mass import (
    WALL,
    PointMassEnv,
    PointMassModel,
    greedy_action,
    point_mass_reward,
    point_mass_termination,
)
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv

from torchrl_safe.envs import LearnedModelEnv
from torchrl_safe.planners import ChoicePlanner, PredictedSafety
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward


def policies():
    free = TensorDictModule(
        lambda obs, goal: greedy_action({"observation": obs, "goal": goal}),
        in_keys=["observation", "goal"],
        out_keys=["action"],
    )
    # "safe": brake and steer up, away from the wall's centre line
    safe = TensorDictModule(
        lambda obs: torch.stack([-obs[..., 2].clamp(-1, 1), torch.ones_like(obs[..., 0])], dim=-1),
        in_keys=["observation"],
        out_keys=["action"],
    )
    return free, safe


def model_env(real):
    base = LearnedModelEnv(
        PointMassModel(),
        real,
        reward_fn=point_mass_reward,
        termination_fn=point_mass_termination,
        context_keys=["goal"],
    )
    env = TransformedEnv(base, ConstraintDistance(WALL))
    return env.append_transform(PotentialFieldReward(coef=0.05, mode="add", weight=1.0))


def test_chooses_free_far_from_the_wall_and_safe_in_front_of_it():
    real = PointMassEnv()
    planner = ChoicePlanner(model_env(real), policies(), planning_horizon=10, num_candidates=64)
    torch.manual_seed(0)
    td = real.reset()
    far = planner(td.clone())
    assert far["choice"].item() == 0  # nothing in the way yet: go for the goal
    # just in front of the wall, moving fast towards it: the free policy would crash
    near = td.clone()
    near["observation"] = torch.tensor([0.7, 0.0, 1.5, 0.0])
    out = planner(near)
    assert out["choice"].item() == 1
    safe_action = policies()[1](near.clone())["action"]
    torch.testing.assert_close(out["action"], safe_action)


def test_keys_shapes_seed_and_plan():
    real = PointMassEnv()
    planner = ChoicePlanner(model_env(real), policies(), planning_horizon=5, num_candidates=16)
    td = real.reset().expand(3).clone()
    before = td.clone()
    torch.manual_seed(1)
    out = planner(td)
    assert out["choice"].shape == (3,) and out["choice"].dtype == torch.int64
    assert out["action"].shape == (3, 2)
    assert planner.action_spec.is_in(out["action"])
    for key in before.keys(True, True):
        assert torch.equal(out[key], before[key])
    plan = out["plan"]
    assert set(plan.keys()) == {"choices", "actions", "return", "min_distance", "observations"}
    assert plan["choices"].shape == (3, 5) and plan["actions"].shape == (3, 5, 2)
    assert plan["return"].shape == plan["min_distance"].shape == (3,)
    assert torch.equal(plan["choices"][:, 0], out["choice"])
    assert torch.equal(plan["actions"][:, 0], out["action"])  # the policies act within bounds
    torch.manual_seed(1)
    again = planner(before.clone())
    assert (again["plan"] == plan).all() and torch.equal(again["choice"], out["choice"])


def test_plan_follows_the_chosen_policies_on_the_predicted_states():
    real = PointMassEnv()
    free, safe = policies()
    planner = ChoicePlanner(model_env(real), [free, safe], planning_horizon=4, num_candidates=8)
    torch.manual_seed(0)
    plan = planner.plan(real.reset())
    state = real.reset()
    state["observation"] = plan["observations"][0]  # the first predicted state
    chosen = [free, safe][int(plan["choices"][1])]
    torch.testing.assert_close(plan["actions"][1], chosen(state)["action"])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"policies": "one"}, "at least two sub-policies"),
        ({"num_candidates": 1}, "num_candidates must be >= the 2 policies"),
        ({"planning_horizon": -2}, "planning_horizon must be an int >= 1"),
        ({"first_choice": "last"}, "first_choice must be one of"),
        ({"first_choice": "committed", "include_constant": False}, "include_constant=True"),
        ({"first_choice": "committed"}, "needs a safety_margin"),
    ],
)
def test_bad_arguments(kwargs, match):
    env = model_env(PointMassEnv())
    args = {"policies": policies(), "planning_horizon": 3, "num_candidates": 8, **kwargs}
    if args["policies"] == "one":
        args["policies"] = policies()[:1]
    with pytest.raises(ValueError, match=match):
        ChoicePlanner(env, **args)


def test_committed_first_choice_switches_as_soon_as_free_alone_would_violate():
    # approaching the wall at speed: "best" keeps choosing FREE while a later switch to SAFE
    # still saves the sequence; "committed" chooses FREE only where FREE for the whole
    # horizon is predicted safe, so it switches earlier, and never later
    real = PointMassEnv()
    env = model_env(real)
    free, safe = policies()
    kwargs = {"planning_horizon": 10, "num_candidates": 64, "safety_margin": 0.0}
    best = ChoicePlanner(env, [free, safe], **kwargs)
    committed = ChoicePlanner(env, [free, safe], first_choice="committed", **kwargs)
    free_alone_safe = PredictedSafety(env, free, horizon=10, margin=0.0)
    td = real.reset()
    rows = []
    for x in torch.linspace(0.0, 0.7, 15).tolist():
        state = td.clone()
        state["observation"] = torch.tensor([x, 0.0, 1.5, 0.0])
        torch.manual_seed(0)
        by_best = int(best(state.clone())["choice"])
        torch.manual_seed(0)
        by_committed = int(committed(state.clone())["choice"])
        rows.append((x, by_best, by_committed, bool(free_alone_safe(free(state.clone())))))
    for x, by_best, by_committed, free_ok in rows:
        if by_committed == 0:
            assert free_ok, f"x={x}: committed chose FREE where FREE alone is predicted unsafe"
        if by_best == 1:
            assert by_committed == 1, f"x={x}: committed switched later than best"
    # the rules differ: somewhere "best" still chooses FREE although FREE alone would crash
    assert any(b == 0 and c == 1 and not ok for _, b, c, ok in rows), rows
