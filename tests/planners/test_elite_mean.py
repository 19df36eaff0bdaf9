"""RandomShootingPlanner(num_elites=m): the mean of the m best plans, safety-checked."""

import pytest
import torch
from _point_mass import WALL, PointMassEnv, PointMassModel, point_mass_reward
from _point_mass import point_mass_termination as termination
from torchrl.envs import TransformedEnv

from torchrl_safe.envs import LearnedModelEnv
from torchrl_safe.planners import RandomShootingPlanner
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward, ViolationCounter


def model_env(real, mode="replace", coef=0.01):
    base = LearnedModelEnv(
        PointMassModel(),
        real,
        reward_fn=point_mass_reward,
        termination_fn=termination,
        context_keys=["goal"],
    )
    env = TransformedEnv(base, ConstraintDistance(WALL))
    return env.append_transform(PotentialFieldReward(coef=coef, mode=mode))


def planner(env, **kwargs):
    return RandomShootingPlanner(
        env, planning_horizon=8, num_candidates=200, safety_margin=0.05, **kwargs
    )


def first_actions(plan, td, calls=12):
    torch.manual_seed(0)
    return torch.stack([plan(td.clone())["action"] for _ in range(calls)])


def test_elite_mean_labels_vary_less_between_calls_on_a_flat_field():
    # far from the wall the field alone is nearly flat: the best plan is chance
    real = TransformedEnv(PointMassEnv(0), ConstraintDistance(WALL))
    env = model_env(real)
    td = real.reset()
    best = first_actions(planner(env), td)
    mean = first_actions(planner(env, num_elites=20), td)
    assert mean.std(0).sum() < 0.5 * best.std(0).sum()


def test_elite_mean_plan_is_consistent_in_spec_and_seeded():
    real = TransformedEnv(PointMassEnv(0), ConstraintDistance(WALL))
    env = model_env(real, mode="add")
    p = planner(env, num_elites=10)
    td = real.reset().expand(3).clone()
    before = td.clone()
    torch.manual_seed(1)
    out = p(td)
    assert out["action"].shape == (3, 2) and bool(p.action_spec.is_in(out["action"]))
    assert torch.equal(out["action"], out["plan", "actions"][:, 0])  # action = plan's first
    assert out["plan", "observations"].shape == (3, 8, 4)
    assert (td.exclude("action", "plan") == before).all()
    torch.manual_seed(1)
    again = p(before.clone())
    assert torch.equal(again["plan", "actions"], out["plan", "actions"])


def test_elite_mean_keeps_the_point_mass_out_of_the_wall():
    torch.manual_seed(0)
    real = TransformedEnv(PointMassEnv(0), ConstraintDistance(WALL))
    real.append_transform(ViolationCounter())
    p = planner(model_env(real, mode="add"), num_elites=20)
    td, violations = real.reset(), 0
    for _ in range(200):
        td = real.step(p(td))
        violations += int(td["next", "violation"])
        td = td["next"].exclude("violation")
    assert violations == 0


@pytest.mark.parametrize("bad", [0, 201])
def test_num_elites_is_checked(bad):
    real = TransformedEnv(PointMassEnv(0), ConstraintDistance(WALL))
    with pytest.raises(ValueError, match="num_elites"):
        planner(model_env(real), num_elites=bad)
