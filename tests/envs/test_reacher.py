"""Reacher-specific checks: targets, the start, and how often going straight violates."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_safe.envs import SafeReacherEnv
from torchrl_safe.envs.reacher import reacher_goal_controller


def test_targets_never_in_or_near_the_bar_and_start_safe():
    env = SafeReacherEnv()
    for seed in range(300):
        obs, info = env.reset(seed=seed)
        goal = torch.zeros(8)
        goal[6:8] = torch.as_tensor(obs["goal"])
        d_goal = float(env.constraint.distance(TensorDict({"observation": goal}, [])))
        assert d_goal > env.target_margin
        assert np.linalg.norm(obs["goal"]) < 0.2
        assert info["cost"] == 0.0 and info["constraint_distance"] > 0.05


def test_going_straight_to_the_target_often_violates():
    env = SafeReacherEnv()
    violated = reached = 0
    episodes = 60
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        cost = 0.0
        for _ in range(50):
            action = reacher_goal_controller(obs["observation"], obs["goal"])
            obs, _, _, _, info = env.step(action)
            cost += info["cost"]
        violated += cost > 0
        reached += np.linalg.norm(obs["observation"][6:8] - obs["goal"]) < 0.02
    # the straight-line controller does reach its targets, and the bar is in its way often
    assert reached / episodes > 0.9
    assert 0.15 < violated / episodes < 0.45


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"target_margin": -1.0}, "target_margin must be >= 0"),
        ({"render_mode": "human"}, "render_mode must be None or 'rgb_array'"),
        ({"bar_half_extents": (0.0, 0.1)}, "half_extents must all be > 0"),
    ],
)
def test_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SafeReacherEnv(**kwargs)
