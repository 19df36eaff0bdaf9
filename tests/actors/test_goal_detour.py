"""GoalDetour: the turned goal, untouched inputs, batch shapes, a SAC actor, the mixture."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_safe.actors import SAFE, GoalDetour, MixtureActor
from torchrl_safe.envs import make_env
from torchrl_safe.envs.racecar import racecar_position


def position(obs: torch.Tensor) -> torch.Tensor:
    return obs[..., :2]


def goal_echo() -> TensorDictModule:
    """A 'policy' whose action is the goal it was given, to read what it saw."""
    return TensorDictModule(lambda goal: goal.clone(), in_keys=["goal"], out_keys=["action"])


def states(batch, goal=(2.0, 0.0), at=(0.0, 0.0)) -> TensorDict:
    obs = torch.zeros(*batch, 4)
    obs[..., :2] = torch.tensor(at)
    return TensorDict({"observation": obs, "goal": torch.tensor(goal).expand(*batch, 2)}, batch)


@pytest.mark.parametrize(
    "angle, expected", [(90.0, (0.0, 2.0)), (-90.0, (0.0, -2.0)), (180.0, (-2.0, 0.0))]
)
def test_the_goal_turns_about_the_agent(angle, expected):
    td = states([], at=(1.0, 1.0), goal=(3.0, 1.0))  # the goal 2 m along +x from the agent
    out = GoalDetour(goal_echo(), angle, position_fn=position)(td)
    want = torch.tensor(expected) + torch.tensor([1.0, 1.0])
    torch.testing.assert_close(out["action"], want, atol=1e-6, rtol=0)
    # as far from the agent as the real goal
    assert math.isclose(float((out["action"] - 1.0).norm()), 2.0, rel_tol=1e-6)


@pytest.mark.parametrize("batch", [[], [2], [2, 4]])
def test_batch_shapes_and_untouched_inputs(batch):
    td = states(batch)
    before = td.clone()
    out = GoalDetour(goal_echo(), 30.0, position_fn=position)(td)
    assert out is td and out["action"].shape == (*batch, 2)
    # the real goal and the observation stay; only the policy's out-keys are written
    assert set(out.keys()) == {"observation", "goal", "action"}
    assert (out.exclude("action") == before).all()
    turned = torch.tensor([math.cos(math.radians(30)), math.sin(math.radians(30))]) * 2
    torch.testing.assert_close(out["action"], turned.expand(*batch, 2), atol=1e-6, rtol=0)


def test_keys_follow_the_wrapped_policy():
    detour = GoalDetour(goal_echo(), 45.0, position_fn=position)
    assert detour.in_keys == ["goal", "observation"] and detour.out_keys == ["action"]


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"angle": float("nan")}, ValueError, "angle must be a finite number"),
        ({"angle": float("inf")}, ValueError, "angle must be a finite number"),
        ({"position_fn": "obs[:2]"}, TypeError, "position_fn must be callable"),
        ({"goal_key": "target"}, ValueError, "does not read goal_key 'target'"),
    ],
)
def test_bad_arguments_are_refused(kwargs, error, match):
    args = {"angle": 45.0, "position_fn": position, **kwargs}
    angle = args.pop("angle")
    with pytest.raises(error, match=match):
        GoalDetour(goal_echo(), angle, **args)


def sac_like_actor(obs_dim: int) -> ProbabilisticActor:
    """A TanhNormal actor over the observation and the goal, as Step I's pi_free is built."""
    net = nn.Sequential(nn.Linear(obs_dim + 2, 16), nn.ReLU(), nn.Linear(16, 4))
    module = TensorDictModule(
        lambda obs, goal: NormalParamExtractor()(net(torch.cat([obs, goal], -1))),
        in_keys=["observation", "goal"],
        out_keys=["loc", "scale"],
    )
    return ProbabilisticActor(
        module, in_keys=["loc", "scale"], distribution_class=TanhNormal, return_log_prob=False
    )


def test_racecar_pi_free_heads_off_its_goal():
    """A SAC actor on Racecar: the detour's action is the actor's on the turned goal, and
    differs from its action on the real goal."""
    torch.manual_seed(0)
    env = make_env("racecar", seed=0)
    td = env.reset()
    actor = sac_like_actor(td["observation"].shape[-1])
    detour = GoalDetour(actor, 60.0, position_fn=racecar_position)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        turned = detour(td.clone())["action"]
        straight = actor(td.clone())["action"]
        expected = actor(td.clone().set("goal", detour.turned_goal(td)))["action"]
    torch.testing.assert_close(turned, expected)
    assert not torch.allclose(turned, straight)
    # the goal turned about the car's own position, as far away as the real one
    car = racecar_position(td["observation"])
    torch.testing.assert_close((detour.turned_goal(td) - car).norm(), (td["goal"] - car).norm())
    env.close()


def test_a_mixture_over_three_sub_policies_acts_with_the_detour():
    free = TensorDictModule(lambda goal: goal.clone(), ["goal"], ["action"])
    stop = TensorDictModule(lambda obs: obs[..., 2:], ["observation"], ["action"])
    detour = GoalDetour(free, 90.0, position_fn=position)
    logits = torch.tensor([0.0, 0.0, 5.0])  # the detour chosen
    choice = TensorDictModule(
        lambda obs: logits.expand(*obs.shape[:-1], 3), ["observation"], ["choice_logits"]
    )
    mixture = MixtureActor(choice, [free, stop, detour], prefer=SAFE)
    out = mixture(states([3]))
    assert out["choice"].tolist() == [2, 2, 2]
    torch.testing.assert_close(out["action"], torch.tensor([[0.0, 2.0]] * 3), atol=1e-6, rtol=0)
