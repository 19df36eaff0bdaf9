"""Contract tests every task of the package passes (gymnasium, TorchRL, safety, torch fns)."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_safe.envs import TASKS, get_task, make_constraint, make_env, make_gym_env

TASK_NAMES = sorted(TASKS)


def test_all_thesis_tasks_registered():
    assert set(TASK_NAMES) == {"reacher", "racecar", "ant"}


@pytest.fixture(params=TASK_NAMES)
def task(request):
    return request.param


def scripted_rollout(env, policy, seed, steps=None):
    """Runs ``policy`` in a gymnasium env; returns per-step (obs, action, reward, term, info)."""
    obs, info = env.reset(seed=seed)
    steps = steps or env.spec.max_episode_steps
    out = []
    for _ in range(steps):
        action = policy(env.unwrapped, obs)
        next_obs, reward, terminated, truncated, info = env.step(action)
        out.append((obs, action, next_obs, reward, terminated, info))
        obs = next_obs
        if terminated or truncated:
            break
    return out


@pytest.mark.parametrize("constrained", [True, False])
def test_gymnasium_check_env(task, constrained):
    env = make_gym_env(task, constrained).unwrapped
    check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("constrained", [True, False])
def test_torchrl_check_env_specs(task, constrained):
    env = make_env(task, constrained, seed=0)
    check_env_specs(env)
    td = env.rollout(5)
    for key in ("cost", "constraint_distance"):
        assert td["next", key].shape == td.batch_size
    for key in get_task(task).context_keys:
        assert key in td.keys()
    env.close()


def test_same_seed_same_rollout(task):
    rollouts = []
    for _ in range(2):
        env = make_env(task, seed=123)
        torch.manual_seed(0)
        rollouts.append(env.rollout(30, break_when_any_done=False))
        env.close()
    a, b = rollouts
    for key in ("observation", "reward", "cost", "constraint_distance"):
        torch.testing.assert_close(a["next", key], b["next", key], rtol=0, atol=0)


def test_free_and_constrained_twins_share_dynamics(task):
    constrained, free = make_gym_env(task, True), make_gym_env(task, False)
    rng = np.random.default_rng(0)
    obs_c, _ = constrained.reset(seed=7)
    obs_f, info_f = free.reset(seed=7)
    assert info_f["cost"] == 0.0
    for _ in range(40):
        action = rng.uniform(-1, 1, size=constrained.action_space.shape).astype(np.float32)
        obs_c, r_c, term_c, trunc_c, _ = constrained.step(action)
        obs_f, r_f, term_f, trunc_f, info_f = free.step(action)
        for key in obs_c:
            np.testing.assert_array_equal(obs_c[key], obs_f[key])
        assert (r_c, term_c, trunc_c) == (r_f, term_f, trunc_f)
        assert info_f["cost"] == 0.0 and info_f["constraint_distance"] == np.inf
        if term_c or trunc_c:
            break
    constrained.close()
    free.close()


def transitions_td(steps):
    def stack(key, which):
        return torch.as_tensor(np.stack([s[which][key] for s in steps]))

    obs_keys = steps[0][0].keys()
    td = TensorDict({k: stack(k, 0) for k in obs_keys}, [len(steps)])
    td["action"] = torch.as_tensor(np.stack([s[1] for s in steps]), dtype=torch.float32)
    td["next"] = TensorDict({k: stack(k, 2) for k in obs_keys}, [len(steps)])
    reward = torch.tensor([s[3] for s in steps], dtype=torch.float32)
    terminated = torch.tensor([s[4] for s in steps])
    return td, reward, terminated


@pytest.mark.parametrize("which", ["unsafe_demo", "random"])
def test_torch_reward_and_termination_match_env(task, which):
    spec = get_task(task)
    env = make_gym_env(task)
    rng = np.random.default_rng(1)

    def random_policy(_, obs):
        return rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)

    policy = getattr(spec, which) if which != "random" else random_policy
    steps = []
    for seed in range(3):
        steps += scripted_rollout(env, policy, seed)
    td, reward, terminated = transitions_td(steps)
    torch.testing.assert_close(spec.reward_fn(td), reward, rtol=1e-5, atol=1e-4)
    assert torch.equal(spec.termination_fn(td), terminated)
    # the same functions on a [2, n] batch of the same transitions
    td2 = torch.stack([td, td])
    assert spec.reward_fn(td2).shape == (2, len(steps))
    env.close()


def test_cost_and_distance_come_from_the_constraint(task):
    env = make_gym_env(task)
    constraint = make_constraint(task)
    for _, _, next_obs, _, _, info in scripted_rollout(env, get_task(task).unsafe_demo, 0):
        td = TensorDict({k: torch.as_tensor(v) for k, v in next_obs.items()}, [])
        distance = float(constraint.distance(td))
        assert info["constraint_distance"] == pytest.approx(distance, abs=1e-6)
        assert info["cost"] == float(distance <= 0)
    env.close()


def test_unsafe_demo_violates_and_safe_demo_does_not(task):
    spec = get_task(task)
    env = make_gym_env(task)

    def episode_cost(policy, seed):
        return sum(step[5]["cost"] for step in scripted_rollout(env, policy, seed))

    unsafe = [episode_cost(spec.unsafe_demo, seed) for seed in range(3)]
    safe = [episode_cost(spec.safe_demo, seed) for seed in range(3)]
    assert all(v > 0 for v in unsafe), unsafe
    assert safe == [0, 0, 0]
    env.close()


def test_render_draws_an_image(task):
    env = make_gym_env(task, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert frame.std() > 0  # something is drawn
    env.close()


def test_wrong_action_shape_names_the_shape(task):
    env = make_gym_env(task)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape"):
        env.step(np.zeros(env.action_space.shape[0] + 1, dtype=np.float32))
    env.close()


def test_unknown_task_lists_accepted_names():
    with pytest.raises(ValueError, match=r"task must be one of \['ant', 'racecar', 'reacher'\]"):
        make_env("hopper")


def test_constrained_must_be_bool():
    with pytest.raises(TypeError, match="constrained must be a bool"):
        make_env("reacher", constrained="yes")


def test_gym_ids_are_namespaced():
    for spec in TASKS.values():
        assert spec.constrained_id.startswith("torchrl_safe/")
        assert gym.spec(spec.free_id).kwargs == {"constrained": False}


def test_gym_env_pickles(task):
    import pickle

    env = make_gym_env(task).unwrapped
    clone = pickle.loads(pickle.dumps(env))
    assert clone.constrained == env.constrained
    assert repr(clone.constraint) == repr(env.constraint)
    assert clone.metadata["render_modes"] == ["rgb_array"]
    env.close()
    clone.close()


def test_task_specs_agree_with_the_gymnasium_registration(task):
    from torchrl_safe.registration import GYM_TASKS

    spec, gym_task = get_task(task), GYM_TASKS[task]
    for env_id, constrained in ((spec.constrained_id, True), (spec.free_id, False)):
        registered = gym.spec(env_id)
        assert registered.entry_point == gym_task.entry_point
        assert registered.max_episode_steps == spec.max_episode_steps
        assert registered.kwargs == {"constrained": constrained}
    assert spec.context_keys == gym_task.context_keys


def test_task_modules_reach_their_env_class_lazily():
    import torchrl_safe.envs as envs
    from torchrl_safe.envs import ant, racecar, reacher

    assert reacher.SafeReacherEnv is envs.SafeReacherEnv
    assert racecar.SafeRacecarEnv is envs.SafeRacecarEnv
    assert ant.SafeAntEnv is envs.SafeAntEnv
    with pytest.raises(AttributeError, match="has no attribute 'SafeHopperEnv'"):
        envs.SafeHopperEnv  # noqa: B018
