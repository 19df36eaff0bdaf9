"""LearnedModelEnv: specs of every task, resets from states, context, ensembles, planners."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules.planners import CEMPlanner, MPPIPlanner
from torchrl.objectives.value import TD0Estimator

from torchrl_safe.envs import TASKS, LearnedModelEnv, get_task, make_constraint, make_env
from torchrl_safe.models import DynamicsModel
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward, ViolationCounter


def build(task, ensemble_size=1, **kwargs):
    real = make_env(task, seed=0)
    obs_dim = real.observation_spec["observation"].shape[-1]
    act_dim = real.action_spec.shape[-1]
    torch.manual_seed(0)
    model = DynamicsModel(obs_dim, act_dim, hidden_sizes=(16,), ensemble_size=ensemble_size)
    starts = real.rollout(8)
    env = LearnedModelEnv(model, real, task=task, initial_states=starts, **kwargs)
    return real, env, starts


@pytest.mark.parametrize("task", sorted(TASKS))
def test_check_env_specs_with_the_safety_transforms(task):
    real, env, _ = build(task)
    check_env_specs(env)
    safe_env = TransformedEnv(env, ConstraintDistance(make_constraint(task)))
    safe_env.append_transform(PotentialFieldReward(coef=1e-3, mode="add"))
    safe_env.append_transform(ViolationCounter())
    check_env_specs(safe_env)
    real.close()


@pytest.mark.parametrize("task", sorted(TASKS))
def test_reset_from_states_carries_context_and_uses_task_reward(task):
    real, env, starts = build(task)
    spec = get_task(task)
    start = starts[3].expand(5).clone()
    td = env.reset(start)
    rollout = env.rollout(4, auto_reset=False, tensordict=td, break_when_any_done=False)
    assert rollout.batch_size == (5, 4)
    for key in spec.context_keys:
        # constant along the imagined trajectory, equal to the real state's
        assert torch.equal(
            rollout["next", key], start[key].unsqueeze(1).expand_as(rollout["next", key])
        )
    # every candidate starts from the same real state
    assert torch.equal(rollout["observation"][:, 0], start["observation"])
    torch.testing.assert_close(
        rollout["next", "reward"].squeeze(-1), spec.reward_fn(rollout), rtol=1e-6, atol=1e-6
    )
    real.close()


def test_predictions_are_the_models():
    real, env, starts = build("reacher")
    td = env.reset(starts[:4].clone())
    td["action"] = torch.rand(4, 2) * 2 - 1
    out = env.step(td)
    expected, _ = env.world_model.predict(td["observation"], td["action"])
    torch.testing.assert_close(out["next", "observation"], expected)


def test_reset_without_states_draws_initial_states_and_errors_without_them():
    real, env, starts = build("reacher")
    td = env.reset(TensorDict({}, [6]))
    assert td.batch_size == (6,)
    assert all((starts["observation"] == row).all(-1).any() for row in td["observation"])
    bare = LearnedModelEnv(env.world_model, real, task="reacher")
    with pytest.raises(ValueError, match="needs the start states"):
        bare.reset()


def test_ensemble_member_per_trajectory_is_kept():
    real, env, starts = build("reacher", ensemble_size=3)
    td = env.reset(starts[0].expand(20).clone())
    members = td["ensemble_member"].clone()
    assert members.min() >= 0 and members.max() < 3
    rollout = env.rollout(3, auto_reset=False, tensordict=td, break_when_any_done=False)
    assert (rollout["next", "ensemble_member"] == members.unsqueeze(-1)).all()
    mean_env = LearnedModelEnv(env.world_model, real, task="reacher", ensemble_mode="mean")
    assert "ensemble_member" not in mean_env.reset(starts[:2].clone()).keys()


def test_batch_size_option():
    real, env, starts = build("reacher", batch_size=[4])
    check_env_specs(env)
    assert env.reset()["observation"].shape == (4, 8)


def test_torchrl_planners_run_unchanged():
    real, env, _ = build("reacher")
    safe_env = TransformedEnv(env, ConstraintDistance(make_constraint("reacher")))
    safe_env.append_transform(PotentialFieldReward(coef=1e-3))
    state = real.reset()
    cem = CEMPlanner(safe_env, planning_horizon=4, optim_steps=2, num_candidates=16, top_k=4)
    assert safe_env.action_spec.is_in(cem(state.clone())["action"])
    value = TensorDictModule(torch.nn.Linear(8, 1), ["observation"], ["state_value"])
    mppi = MPPIPlanner(safe_env, TD0Estimator(gamma=0.9, value_network=value), 1.0, 4, 2, 16, 4)
    assert safe_env.action_spec.is_in(mppi(state.clone())["action"])
    # the planners run through the real env's loop as policies
    assert real.rollout(3, cem)["action"].shape == (3, 2)


def test_bad_arguments():
    real = make_env("reacher")
    model = DynamicsModel(8, 2, hidden_sizes=(4,))
    with pytest.raises(ValueError, match="give task="):
        LearnedModelEnv(model, real)
    with pytest.raises(
        ValueError, match=r"ensemble_mode must be one of \('per_trajectory', 'mean'\)"
    ):
        LearnedModelEnv(model, real, task="reacher", ensemble_mode="all")
    with pytest.raises(TypeError, match="dynamics_model must offer predict"):
        LearnedModelEnv(torch.nn.Linear(2, 2), real, task="reacher")
    with pytest.raises(ValueError, match="task must be one of"):
        LearnedModelEnv(model, real, task="hopper")
    with pytest.raises(KeyError, match="lacks"):
        LearnedModelEnv(model, real, task="racecar")  # reacher's specs have no obstacles


def test_rollout_past_a_predicted_done_without_initial_states():
    # TorchRL planners keep rolling after a predicted done: the model env must reset those
    # trajectories itself (the ant terminates when its predicted height leaves [0.2, 1])
    real = make_env("ant", seed=0)
    model = DynamicsModel(29, 8, hidden_sizes=(8,))
    env = LearnedModelEnv(model, real, task="ant")
    start = real.reset().expand(4).clone()
    start["observation"][:2, 2] = 5.0  # far too high: terminated at the first step
    td = env.reset(start.select("observation"))
    rollout = env.rollout(3, auto_reset=False, tensordict=td, break_when_any_done=False)
    assert rollout["next", "terminated"][:2, 0].all()
    assert rollout.batch_size == (4, 3)
    with pytest.raises(ValueError, match="needs the start states"):
        env.reset()


@pytest.mark.parametrize("task, ensemble_size", [("reacher", 1), ("racecar", 1), ("reacher", 3)])
@pytest.mark.parametrize("per_step", [False, True])
def test_imagine_transitions_equals_env_step(task, ensemble_size, per_step):
    # the batched hook, then the point-wise transforms' forward on its [B, k] output, gives
    # what env.step gives step by step: observations, rewards, dones, distances
    real, env, starts = build(task, ensemble_size=ensemble_size)
    # a fitted normaliser, so that folding it into the layers is exercised
    obs, act = starts["observation"], starts["action"]
    env.world_model.fit_normalizer(obs, act, starts["next", "observation"])
    safe_env = TransformedEnv(env, ConstraintDistance(make_constraint(task)))
    safe_env.append_transform(PotentialFieldReward(coef=1e-3, mode="add", weight=0.5))
    transforms = list(safe_env.transform)
    assert all(t.pointwise_in_time is True for t in transforms)
    start = safe_env.reset(starts[:5].clone())  # draws the ensemble members
    before = start.clone()
    k = 4
    actions = safe_env.action_spec.rand(torch.Size([5, k]))
    given = actions if not per_step else (lambda t, state: actions[:, t])
    out = env.imagine_transitions(start, given, horizon=None if not per_step else k)
    for transform in transforms:
        out = transform(out)
    assert out.batch_size == (5, k)
    assert (start == before).all()  # the start states are not modified
    keys = [
        "observation",
        "action",
        ("next", "observation"),
        ("next", "reward"),
        ("next", "task_reward"),
        ("next", "done"),
        ("next", "terminated"),
        ("next", "constraint_distance"),
    ]
    state, steps = start.clone(), []
    for t in range(k):
        state = safe_env.step(state.set("action", actions[:, t]))
        steps.append(state.select(*keys).clone())
        state = state["next"]
    reference = torch.stack(steps, 1)
    # the hook rolls the model with its normalisers folded into the layers
    # (DynamicsModel.predict_sequence): equal to env.step's predict up to float rounding
    for key in keys:
        torch.testing.assert_close(out[key], reference[key], rtol=1e-5, atol=1e-5, msg=str(key))
    real.close()


def test_imagine_transitions_bad_arguments():
    real, env, starts = build("reacher")
    start = starts[:3].clone()
    with pytest.raises(ValueError, match=r"actions must have the shape \[\*B, k, \*action_shape\]"):
        env.imagine_transitions(start, torch.zeros(4, 2, 2))
    with pytest.raises(ValueError, match=r"\[\*B, 5, \*action_shape\]"):
        env.imagine_transitions(start, torch.zeros(3, 2, 2), horizon=5)
    with pytest.raises(ValueError, match="horizon must be an int >= 1"):
        env.imagine_transitions(start, lambda t, s: torch.zeros(3, 2))
    with pytest.raises(TypeError, match="actions must be a tensor"):
        env.imagine_transitions(start, "zeros", horizon=2)
    with pytest.raises(KeyError, match="start lacks 'observation'"):
        env.imagine_transitions(start.exclude("observation"), torch.zeros(3, 2, 2))
