"""The flat-observation ids: the whole state in one ``observation`` Box, for stock recipes."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymEnv
from torchrl.envs.utils import check_env_specs

from torchrl_safe.envs import TASKS, ConcatObservation, get_task, make_constraint, make_gym_env
from torchrl_safe.registration import GYM_TASKS, flat_id

#: observation size + context sizes of each task with its defaults
FLAT_SIZES = {"reacher": 8 + 2, "racecar": 8 + 2 + 3 * 2, "ant": 29}


@pytest.mark.parametrize("task", sorted(TASKS))
@pytest.mark.parametrize("constrained", [True, False])
def test_flat_observation_is_the_concatenation(task, constrained):
    spec = get_task(task)
    env_id = spec.constrained_id if constrained else spec.free_id
    flat, plain = gym.make(flat_id(env_id)), make_gym_env(task, constrained)
    assert flat.observation_space.shape == (FLAT_SIZES[task],)
    assert flat.spec.max_episode_steps == spec.max_episode_steps
    rng = np.random.default_rng(0)
    obs_f, info_f = flat.reset(seed=3)
    obs_p, info_p = plain.reset(seed=3)
    for _ in range(5):
        keys = ("observation", *spec.context_keys)
        expected = np.concatenate([np.ravel(obs_p[k]) for k in keys])
        np.testing.assert_array_equal(obs_f, expected)
        assert obs_f in flat.observation_space
        assert info_f["cost"] == info_p["cost"]
        assert info_f["constraint_distance"] == info_p["constraint_distance"]
        action = rng.uniform(-1, 1, size=flat.action_space.shape).astype(np.float32)
        obs_f, r_f, *_, info_f = flat.step(action)
        obs_p, r_p, *_, info_p = plain.step(action)
        assert r_f == r_p
    flat.close()
    plain.close()


def test_robot_state_keeps_its_indices():
    """The constraint's position indices apply to the flat vector: observation comes first."""
    env = gym.make("torchrl_safe/SafeReacherFlat-v0")
    constraint = make_constraint("reacher")
    obs, info = env.reset(seed=0)
    distance = float(constraint.distance(TensorDict({"observation": torch.as_tensor(obs)}, [])))
    assert distance == pytest.approx(float(info["constraint_distance"]), abs=1e-6)
    env.close()


def test_stock_torchrl_gym_env_sees_the_goal():
    """What a stock recipe builds from ``env.name=torchrl_safe:torchrl_safe/...Flat-v0``."""
    env = GymEnv("torchrl_safe:torchrl_safe/SafeRacecarFlat-v0")
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].shape == (16,)
    assert set(env.observation_spec.keys()) == {"observation"}
    env.close()


def test_every_task_has_flat_ids_registered():
    for task in GYM_TASKS.values():
        for env_id in (task.constrained_id, task.free_id):
            wrappers = gym.spec(flat_id(env_id)).additional_wrappers
            assert [w.name for w in wrappers] == ["ConcatObservation"]
            assert wrappers[0].kwargs == {"keys": ("observation", *task.context_keys)}


def test_bad_arguments_are_named():
    env = make_gym_env("reacher")
    with pytest.raises(ValueError, match=r"keys must be among \['goal', 'observation'\]"):
        ConcatObservation(env, keys=("observation", "obstacles"))
    with pytest.raises(ValueError, match="keys must be a non-empty sequence"):
        ConcatObservation(env, keys="observation")
    with pytest.raises(TypeError, match="Dict observation space"):
        ConcatObservation(gym.make("torchrl_safe/SafeReacherFlat-v0"), keys=("observation",))
    with pytest.raises(ValueError, match="env_id must be a torchrl_safe id"):
        flat_id("Reacher-v5")
    env.close()
