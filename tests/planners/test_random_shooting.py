"""RandomShootingPlanner and imagination: safety with an exact model, the plan in the
tensordict, specs, seeding, ensembles, the batched hook against env.step, the fallback."""

import pytest
import torch
from _point_mass import (
    WALL,
    PointMassEnv,
    PointMassModel,
    PointMassModelEnv,
    greedy_action,
    point_mass_reward,
    point_mass_termination,
)
from tensordict import TensorDict
from torchrl.envs import Transform, TransformedEnv

from torchrl_safe.envs import LearnedModelEnv, make_constraint, make_env
from torchrl_safe.models import DynamicsModel
from torchrl_safe.planners import (
    SAMPLING_DISTRIBUTIONS,
    RandomShootingPlanner,
    colored_noise,
    imagine,
    imagine_transitions,
    mask_after_done,
    pointwise_model_env,
)
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward, ViolationCounter


def point_mass_model_env(real, mode="add", coef=0.01, weight=1.0, generic=False):
    """The exact model as a LearnedModelEnv, or (``generic``) as a plain ModelBasedEnvBase."""
    base = (
        PointMassModelEnv()
        if generic
        else LearnedModelEnv(
            PointMassModel(),
            real,
            reward_fn=point_mass_reward,
            termination_fn=point_mass_termination,
            context_keys=["goal"],
        )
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
def test_output_in_spec_keys_untouched_and_plan_in_the_tensordict(batch):
    real, env = reacher_model_env()
    td = real.reset()
    if batch:
        td = td.expand(*batch).clone()
    before = td.clone()
    planner = RandomShootingPlanner(env, planning_horizon=4, num_candidates=32)
    out = planner(td)
    assert out["action"].shape == (*batch, 2)
    assert env.action_spec.is_in(out["action"])
    for key in before.keys(True, True):
        assert torch.equal(out[key], before[key]), key
    plan = out["plan"]
    assert set(plan.keys()) == {"actions", "return", "min_distance", "observations"}
    assert plan["actions"].shape == (*batch, 4, 2)
    assert env.action_spec.is_in(plan["actions"])
    assert torch.equal(plan["actions"][..., 0, :], out["action"])
    assert plan["return"].shape == plan["min_distance"].shape == batch
    assert plan["observations"].shape == (*batch, 4, 8)
    for key in (("plan", "actions"), ("plan", "return"), ("plan", "min_distance")):
        assert key in planner.out_keys
    # plan() gives the same plan under the same seed, without writing anything
    torch.manual_seed(0)
    first = planner(before.clone())["plan"]
    torch.manual_seed(0)
    again = planner.plan(before)
    assert (first == again).all()
    assert "plan" not in before.keys() and "action" not in before.keys()


def test_plan_key_is_configurable():
    real, env = reacher_model_env()
    out = RandomShootingPlanner(env, 3, 8, plan_key=("expert", "plan"))(real.reset())
    assert out["expert", "plan", "actions"].shape == (3, 2) and "plan" not in out.keys()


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


def sample_like_the_planner(spec, sampling, n, k):
    """The planner's candidate sequences, drawn again from the definition of ``sampling``."""
    if sampling == "uniform":
        return spec.rand(torch.Size([n, k]))
    centre, width = (spec.space.low + spec.space.high) / 2, spec.space.high - spec.space.low
    if sampling == "gaussian":  # CEMPlanner's first iteration: mean 0, std 1 on [-1, 1]
        noise = torch.randn(n, k, *spec.shape)
    else:
        noise = colored_noise((n, *spec.shape), k, 2.0).movedim(-1, 1)
    return spec.project(centre + 0.5 * width * noise)


@pytest.mark.parametrize("sampling", SAMPLING_DISTRIBUTIONS)
def test_plan_is_the_best_of_the_imagined_candidates(sampling):
    # the chosen plan's predicted return equals the best return of the same sampled sequences
    # stepped through env.step (the full TorchRL step machinery)
    real, env = reacher_model_env()
    td = real.reset()
    planner = RandomShootingPlanner(env, planning_horizon=6, num_candidates=50, sampling=sampling)
    torch.manual_seed(0)
    plan = planner(td.clone())["plan"]
    torch.manual_seed(0)
    sequences = sample_like_the_planner(env.action_spec, sampling, 50, 6)
    assert env.action_spec.is_in(sequences)
    start = td.select("observation", "goal").expand(50).clone()
    returns = torch.zeros(50)
    state = env.reset(start.clone())
    for t in range(6):
        state = env.step(state.set("action", sequences[:, t]))
        returns += state["next", "reward"].squeeze(-1)
        state = state["next"]
    torch.testing.assert_close(plan["return"], returns.max(), rtol=1e-5, atol=1e-5)
    assert torch.equal(plan["actions"], sequences[returns.argmax()])


def env_step_reference(env, start, actions):
    """Per-step rewards, dones, distances and next observations from env.step."""
    state = env.reset(start.clone())
    rewards, dones, distances, observations = [], [], [], []
    for t in range(actions.shape[1]):
        state = env.step(state.set("action", actions[:, t]))
        rewards.append(state["next", "reward"].squeeze(-1))
        dones.append(state["next", "done"].squeeze(-1))
        distances.append(state["next", "constraint_distance"])
        observations.append(state["next", "observation"])
        state = state["next"]
    return [torch.stack(x, 1) for x in (rewards, dones, distances, observations)]


@pytest.mark.parametrize("as_function", [False, True])
def test_batched_imagination_equals_env_step(as_function):
    real, env = reacher_model_env()
    assert pointwise_model_env(env) is not None  # both transforms declare pointwise_in_time
    start = real.reset().select("observation", "goal").expand(8).clone()
    before = start.clone()
    actions = env.action_spec.rand(torch.Size([8, 5]))
    given = (lambda t, _: actions[:, t]) if as_function else actions
    imagined = imagine(env, start, 5, given)
    assert (start == before).all() and "action" not in start.keys()  # inputs untouched
    rewards, dones, distances, observations = env_step_reference(env, start, actions)
    # the batched path folds the model's normalisers into its layers: float rounding only
    close = {"rtol": 1e-5, "atol": 1e-5}
    torch.testing.assert_close(imagined.rewards, rewards, **close)
    assert torch.equal(imagined.dones, dones)
    torch.testing.assert_close(imagined.distances, distances, **close)
    torch.testing.assert_close(imagined.observations, observations, **close)
    assert torch.equal(imagined.actions, actions)


def test_reward_key_is_a_key_of_the_step_output_as_in_cem():
    real, env = reacher_model_env()
    td = real.reset()
    by_field = RandomShootingPlanner(env, 4, 40, sampling="uniform")
    by_task = RandomShootingPlanner(
        env, 4, 40, sampling="uniform", reward_key=("next", "task_reward")
    )
    torch.manual_seed(0)
    field_plan = by_field.plan(td)
    torch.manual_seed(0)
    task_plan = by_task.plan(td)
    # the same candidates, ranked by another entry of the transitions
    start = td.select("observation", "goal").expand(40).clone()
    torch.manual_seed(0)
    sequences = env.action_spec.rand(torch.Size([40, 4]))
    transitions = imagine_transitions(env, start, 4, sequences)
    task_returns = transitions["next", "task_reward"].squeeze(-1).sum(-1)
    field_returns = transitions["next", "reward"].squeeze(-1).sum(-1)
    torch.testing.assert_close(task_plan["return"], task_returns.max())
    torch.testing.assert_close(field_plan["return"], field_returns.max())
    # a root-level key (the old meaning) is refused with the accepted form
    with pytest.raises(KeyError, match=r"reward_key='reward' is not in the imagined transitions"):
        RandomShootingPlanner(env, 4, 8, reward_key="reward")(td)


def test_ensemble_pessimistic_uses_every_member():
    real, env = reacher_model_env(ensemble_size=3)
    planner = RandomShootingPlanner(
        env, planning_horizon=3, num_candidates=10, ensemble_members=3, pessimistic=True
    )
    out = planner(real.reset())
    assert out["action"].shape == (2,)
    assert out["plan", "actions"].shape == (3, 2)
    assert env.action_spec.is_in(out["action"])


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
    rewards = torch.ones(2, 4)
    dones = torch.tensor([[False, True, False, True], [False, False, False, False]])
    assert mask_after_done(rewards, dones).tolist() == [[1, 1, 0, 0], [1, 1, 1, 1]]
    assert TensorDict({}, []).is_empty()


class Unmarked(Transform):
    """A transform that does not declare pointwise_in_time (it changes nothing)."""

    def _call(self, next_tensordict):
        return next_tensordict


@pytest.mark.parametrize("extra", ["violation_counter", "unmarked"])
def test_step_by_step_fallback_agrees_with_the_batched_path(extra):
    _, batched = reacher_model_env()
    real, stepped = reacher_model_env()
    # a stateful transform, or one that declares nothing, makes imagine step the env
    stepped = stepped.append_transform(ViolationCounter() if extra != "unmarked" else Unmarked())
    assert pointwise_model_env(stepped) is None
    start = real.reset().select("observation", "goal").expand(6).clone()
    before = start.clone()
    actions = batched.action_spec.rand(torch.Size([6, 4]))
    fast = imagine(batched, start, 4, actions)
    slow = imagine(stepped, start, 4, lambda t, _: actions[:, t])
    assert (start == before).all() and "action" not in start.keys()
    for name in ("rewards", "dones", "distances", "observations", "actions"):
        # float rounding apart (the batched path folds the normalisers into the layers)
        torch.testing.assert_close(getattr(fast, name), getattr(slow, name), rtol=1e-5, atol=1e-5)
    assert slow.transitions.batch_size == fast.transitions.batch_size == (6, 4)


def test_fallback_on_a_model_env_that_is_not_a_learned_model_env():
    real = PointMassEnv()
    learned = point_mass_model_env(real)
    generic = point_mass_model_env(real, generic=True)
    assert pointwise_model_env(learned) is not None and pointwise_model_env(generic) is None
    start = real.reset().expand(5).clone()
    actions = generic.action_spec.rand(torch.Size([5, 6]))
    rewards, dones, distances, observations = env_step_reference(generic, start, actions)
    imagined = imagine(generic, start, 6, actions)
    assert torch.equal(imagined.rewards, rewards) and torch.equal(imagined.dones, dones)
    assert torch.equal(imagined.distances, distances)
    assert torch.equal(imagined.observations, observations)
    # and a planner gives the same plan on either env under the same seed
    td = real.reset()
    plans = []
    for env in (learned, generic):
        planner = RandomShootingPlanner(env, planning_horizon=6, num_candidates=50)
        torch.manual_seed(2)
        out = planner(td.clone())
        assert env.action_spec.is_in(out["action"])
        plans.append(out["plan"])
    assert (plans[0] == plans[1]).all()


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
