"""RandomShootingPlanner: safety with an exact model, shapes, specs, seeding, ensembles."""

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
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from torchrl_safe.envs import LearnedModelEnv, make_constraint, make_env
from torchrl_safe.models import DynamicsModel
from torchrl_safe.planners import RandomShootingPlanner, imagine
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward, ViolationCounter


def point_mass_model_env(real, mode="add", coef=0.01, weight=1.0):
    base = LearnedModelEnv(
        PointMassModel(),
        real,
        reward_fn=point_mass_reward,
        termination_fn=point_mass_termination,
        context_keys=["goal"],
    )
    env = TransformedEnv(base, ConstraintDistance(WALL))
    return env.append_transform(PotentialFieldReward(coef=coef, mode=mode, weight=weight))


def real_point_mass(seed=0):
    env = TransformedEnv(PointMassEnv(seed), ConstraintDistance(WALL))
    return env.append_transform(ViolationCounter())


def run(env, policy, steps, episode_length=100):
    violations, final_gaps = 0, []
    for _ in range(0, steps, episode_length):
        td = env.reset()
        for _ in range(episode_length):
            td = env.step(policy(td))
            violations += int(td["next", "violation"])
            td = td["next"].exclude("violation")
        final_gaps.append(float((td["observation"][:2] - td["goal"]).norm()))
    return violations, final_gaps


def test_planner_keeps_point_mass_out_of_the_wall():
    torch.manual_seed(0)
    real = real_point_mass()
    greedy_violations, _ = run(real, lambda td: td.set("action", greedy_action(td)), 1000)
    assert greedy_violations > 0  # going straight for the goal hits the wall

    planner = RandomShootingPlanner(
        point_mass_model_env(real), planning_horizon=10, num_candidates=200
    )
    violations, gaps = run(real, planner, 1000)
    assert violations == 0
    # and it still gets round the wall towards the goal (start gap is 2.0)
    assert max(gaps) < 1.0


def reacher_model_env(ensemble_size=1):
    real = make_env("reacher", seed=0)
    torch.manual_seed(0)
    model = DynamicsModel(8, 2, hidden_sizes=(16,), ensemble_size=ensemble_size)
    env = TransformedEnv(
        LearnedModelEnv(model, real, task="reacher"), ConstraintDistance(make_constraint("reacher"))
    )
    return real, env.append_transform(PotentialFieldReward(coef=1e-4))


@pytest.mark.parametrize("batch", [(), (3,)])
def test_output_in_spec_keys_untouched_and_plan_exposed(batch):
    real, env = reacher_model_env()
    td = real.reset()
    if batch:
        td = td.expand(*batch).clone()
    before = td.clone()
    planner = RandomShootingPlanner(env, planning_horizon=4, num_candidates=32, write_plan=True)
    out = planner(td)
    assert out["action"].shape == (*batch, 2)
    assert env.action_spec.is_in(out["action"])
    for key in before.keys(True, True):
        assert torch.equal(out[key], before[key]), key
    assert out["plan_actions"].shape == (*batch, 4, 2)
    assert torch.equal(out["plan_actions"][..., 0, :], out["action"])
    assert out["plan_min_distance"].shape == batch


def test_same_seed_same_plan_other_seed_other_plan():
    real, env = reacher_model_env()
    td = real.reset()
    planner = RandomShootingPlanner(env, planning_horizon=5, num_candidates=64)
    torch.manual_seed(3)
    a = planner(td.clone())["action"]
    torch.manual_seed(3)
    b = planner(td.clone())["action"]
    torch.manual_seed(4)
    c = planner(td.clone())["action"]
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_plan_is_the_best_of_the_imagined_candidates():
    # the chosen plan's predicted return equals the best return of the same sampled sequences
    # stepped through env.step (the full TorchRL step machinery)
    real, env = reacher_model_env()
    td = real.reset()
    planner = RandomShootingPlanner(env, planning_horizon=6, num_candidates=50)
    torch.manual_seed(0)
    planner(td.clone())
    torch.manual_seed(0)
    sequences = env.action_spec.rand(torch.Size([50, 6]))
    start = td.select("observation", "goal").expand(50).clone()
    returns = torch.zeros(50)
    state = env.reset(start.clone())
    for t in range(6):
        state = env.step(state.set("action", sequences[:, t]))
        returns += state["next", "reward"].squeeze(-1)
        state = state["next"]
    torch.testing.assert_close(planner.last_plan["plan_return"], returns.max())
    assert torch.equal(planner.last_plan["plan_actions"], sequences[returns.argmax()])


def test_imagine_matches_env_rollout():
    real, env = reacher_model_env()
    start = real.reset().select("observation", "goal").expand(8).clone()
    actions = env.action_spec.rand(torch.Size([8, 5]))
    imagined = imagine(env, start.clone(), 5, lambda t, _: actions[:, t])
    state = env.reset(start.clone())
    rewards, distances = [], []
    for t in range(5):
        state = env.step(state.set("action", actions[:, t]))
        rewards.append(state["next", "reward"].squeeze(-1))
        distances.append(state["next", "constraint_distance"])
        state = state["next"]
    torch.testing.assert_close(imagined.rewards, torch.stack(rewards, -1))
    torch.testing.assert_close(imagined.distances, torch.stack(distances, -1))


def test_ensemble_pessimistic_uses_every_member():
    real, env = reacher_model_env(ensemble_size=3)
    planner = RandomShootingPlanner(
        env, planning_horizon=3, num_candidates=10, ensemble_members=3, pessimistic=True
    )
    out = planner(real.reset())
    assert out["action"].shape == (2,)
    assert planner.last_plan["plan_actions"].shape == (3, 2)


def test_proposal_policy_with_noise():
    from tensordict.nn import TensorDictModule

    real, env = reacher_model_env()
    zero = TensorDictModule(
        lambda obs: torch.zeros(*obs.shape[:-1], 2), ["observation"], ["action"]
    )
    planner = RandomShootingPlanner(
        env, planning_horizon=3, num_candidates=20, proposal=zero, proposal_noise=0.0
    )
    assert torch.equal(planner(real.reset())["action"], torch.zeros(2))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"planning_horizon": 0}, "planning_horizon must be an int >= 1"),
        ({"num_candidates": 2.5}, "num_candidates must be an int >= 1"),
        ({"proposal_noise": -1.0}, "proposal_noise must be >= 0"),
    ],
)
def test_bad_arguments(kwargs, match):
    _, env = reacher_model_env()
    args = {"planning_horizon": 3, "num_candidates": 4, **kwargs}
    with pytest.raises(ValueError, match=match):
        RandomShootingPlanner(env, **args)


def test_batch_locked_env_is_refused():
    with pytest.raises(ValueError, match="batch_locked"):
        RandomShootingPlanner(make_env("reacher"), planning_horizon=3, num_candidates=4)


def test_imagined_done_masks_later_rewards():
    from torchrl_safe.planners import mask_after_done

    rewards = torch.ones(2, 4)
    dones = torch.tensor([[False, True, False, True], [False, False, False, False]])
    assert mask_after_done(rewards, dones).tolist() == [[1, 1, 0, 0], [1, 1, 1, 1]]
    assert TensorDict({}, []).is_empty()


def test_batched_and_step_by_step_imagination_agree():
    from torchrl_safe.planners import pointwise_model_env

    real, env = reacher_model_env()
    assert pointwise_model_env(env) is not None
    # a stateful transform (its own _step) makes imagine fall back to stepping the env
    stepped = env.append_transform(ViolationCounter())
    assert pointwise_model_env(stepped) is None
    start = real.reset().select("observation", "goal").expand(6).clone()
    actions = env.action_spec.rand(torch.Size([6, 4]))
    fast = imagine(reacher_model_env()[1], start.clone(), 4, lambda t, _: actions[:, t])
    slow = imagine(stepped, stepped.reset(start.clone()), 4, lambda t, _: actions[:, t])
    torch.testing.assert_close(fast.rewards, slow.rewards)
    torch.testing.assert_close(fast.distances, slow.distances)
    assert torch.equal(fast.dones, slow.dones)


def test_proposal_fraction_mixes_uniform_candidates():
    from tensordict.nn import TensorDictModule

    real, env = reacher_model_env()
    zero = TensorDictModule(
        lambda obs: torch.zeros(*obs.shape[:-1], 2), ["observation"], ["action"]
    )
    planner = RandomShootingPlanner(
        env,
        planning_horizon=3,
        num_candidates=20,
        proposal=zero,
        proposal_noise=0.0,
        proposal_fraction=0.5,
    )
    imagined = planner._imagine(real.reset())
    assert (imagined.actions[:10] == 0).all() and (imagined.actions[10:] != 0).any()
    with pytest.raises(ValueError, match="proposal_fraction must lie in"):
        RandomShootingPlanner(env, 3, 4, proposal=zero, proposal_fraction=0.0)
