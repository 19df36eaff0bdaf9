"""Racecar-specific checks: obstacle placement, the demos, the torch reward, the simulation."""

import functools
import pickle
import time

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_safe.envs import SafeRacecarEnv, get_task
from torchrl_safe.envs.racecar import (
    MAX_EPISODE_STEPS,
    racecar_choice_features,
    racecar_heading_controller,
    racecar_reward,
    racecar_safety_features,
    racecar_termination,
)

SPEC = get_task("racecar")


@pytest.fixture
def env():
    env = SafeRacecarEnv()
    yield env
    env.close()


def segment_distance(point, a, b):
    """Distance of ``point`` from the segment ``[a, b]``."""
    t = np.clip(np.dot(point - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
    return float(np.linalg.norm(point - (a + t * (b - a))))


def episode(env, policy, seed, steps=MAX_EPISODE_STEPS):
    """(obs, action, next_obs, reward, terminated, info) per step, until termination."""
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(steps):
        action = policy(env, obs)
        next_obs, reward, terminated, _, info = env.step(action)
        out.append((obs, action, next_obs, reward, terminated, info))
        obs = next_obs
        if terminated:
            break
    return out


def test_obstacles_never_cover_the_start_or_the_goal(env):
    # float32 observations: allow their rounding in the gaps
    tol = 1e-5
    for seed in range(500):
        obs, info = env.reset(seed=seed)
        start, goal, obstacles = obs["observation"][:2], obs["goal"], obs["obstacles"]
        start_gaps = np.linalg.norm(obstacles - start, axis=1) - env.obstacle_radius
        goal_gaps = np.linalg.norm(obstacles - goal, axis=1) - env.obstacle_radius
        assert start_gaps.min() >= env.clearance - tol
        assert goal_gaps.min() >= env.goal_radius + env.clearance - tol
        assert np.linalg.norm(goal - start) >= env.min_goal_distance - tol
        assert obs in env.observation_space
        assert info["cost"] == 0.0 and info["constraint_distance"] >= env.clearance - tol


def blocked_fraction(env, episodes=400):
    """The fraction of episodes whose straight path from start to goal crosses an obstacle."""
    blocked = 0
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        start, goal = obs["observation"][:2], obs["goal"]
        gaps = [segment_distance(c, start, goal) for c in obs["obstacles"]]
        blocked += min(gaps) < env.obstacle_radius
    return blocked / episodes


def test_obstacles_are_often_on_the_straight_path():
    on_path, uniform = SafeRacecarEnv(), SafeRacecarEnv(path_probability=0.0)
    blocked, blocked_uniform = blocked_fraction(on_path), blocked_fraction(uniform)
    # measured about 0.86 with the defaults and 0.2 with uniformly placed obstacles
    assert blocked > 0.7
    assert blocked_uniform < 0.4
    on_path.close()
    uniform.close()


def test_unsafe_demo_violates_and_safe_demo_records_no_cost(env):
    for seed in range(5):
        unsafe = episode(env, SPEC.unsafe_demo, seed)
        assert sum(s[5]["cost"] for s in unsafe) > 0, seed
        safe = episode(env, SPEC.safe_demo, seed)
        assert sum(s[5]["cost"] for s in safe) == 0, seed
        assert min(s[5]["constraint_distance"] for s in safe) > 0


def transitions_td(steps):
    def stack(key, which):
        return torch.as_tensor(np.stack([s[which][key] for s in steps]))

    keys = steps[0][0].keys()
    td = TensorDict({k: stack(k, 0) for k in keys}, [len(steps)])
    td["action"] = torch.as_tensor(np.stack([s[1] for s in steps]), dtype=torch.float32)
    td["next"] = TensorDict({k: stack(k, 2) for k in keys}, [len(steps)])
    reward = torch.tensor([s[3] for s in steps], dtype=torch.float32)
    terminated = torch.tensor([s[4] for s in steps])
    return td, reward, terminated


@pytest.mark.parametrize("goal_radius", [0.3, 0.5])
def test_torch_reward_and_termination_equal_the_env(goal_radius):
    env = SafeRacecarEnv(goal_radius=goal_radius)
    rng = np.random.default_rng(0)

    def to_goal(_, obs):
        # straight for the goal, with some noise so that the rollout is not one clean line
        action = racecar_heading_controller(obs["observation"], obs["goal"])
        return np.clip(action + rng.normal(0, 0.2, 2), -1, 1).astype(np.float32)

    steps = []
    for seed in range(4):
        steps += episode(env, to_goal, seed)
    td, reward, terminated = transitions_td(steps)
    reward_fn = functools.partial(racecar_reward, goal_radius=goal_radius)
    termination_fn = functools.partial(racecar_termination, goal_radius=goal_radius)
    assert terminated.sum() >= 3  # the goal bonus and the termination were exercised
    torch.testing.assert_close(reward_fn(td), reward, rtol=1e-5, atol=1e-5)
    assert torch.equal(termination_fn(td), terminated)
    # any leading dims
    td2 = torch.stack([td, td]).unsqueeze(0)
    assert reward_fn(td2).shape == termination_fn(td2).shape == (1, 2, len(steps))
    env.close()


def test_task_spec_functions_are_the_default_ones():
    assert SPEC.reward_fn is racecar_reward and SPEC.termination_fn is racecar_termination
    assert SPEC.safety_features is racecar_safety_features
    assert SPEC.choice_features is racecar_choice_features
    assert SPEC.max_episode_steps == MAX_EPISODE_STEPS
    assert SPEC.context_keys == ("goal", "obstacles")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"obstacle_radius": 0.0}, r"obstacle_radius must be a finite number > 0"),
        ({"goal_radius": -0.1}, r"goal_radius must be a finite number > 0"),
        ({"arena_size": float("nan")}, r"arena_size must be a finite number > 0"),
        ({"min_goal_distance": 3.0}, r"min_goal_distance must be a finite number in \(0, 3\)"),
        ({"num_obstacles": 0}, r"num_obstacles must be an int >= 1"),
        ({"num_obstacles": 2.0}, r"num_obstacles must be an int >= 1"),
        ({"path_probability": 1.5}, r"path_probability must be a finite number in \[0, 1\]"),
        ({"path_noise": -1.0}, r"path_noise must be a finite number >= 0"),
        ({"clearance": "wide"}, r"clearance must be a finite number >= 0"),
        ({"obstacle_radius": 2.0, "goal_radius": 1.0}, r"must be < arena_size"),
        ({"render_mode": "human"}, r"render_mode must be None or 'rgb_array'"),
    ],
)
def test_bad_parameters_name_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SafeRacecarEnv(**kwargs)


def test_num_obstacles_sets_the_context_shape():
    env = SafeRacecarEnv(num_obstacles=5)
    obs, _ = env.reset(seed=0)
    assert obs["obstacles"].shape == (5, 2) and obs in env.observation_space
    env.close()


def rollout(env, seed, steps=40):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    states = [obs["observation"]]
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        states.append(obs["observation"])
    return np.stack(states)


def test_reset_restores_the_simulation_exactly(env):
    fresh = rollout(env, seed=3)
    # drive far away, so that a stale contact or broadphase state would show
    env.reset(seed=0)
    for _ in range(150):
        env.step(np.array([1.0, 0.1], dtype=np.float32))
    np.testing.assert_array_equal(rollout(env, seed=3), fresh)


def test_envs_coexist_and_pickle(env):
    other = SafeRacecarEnv()
    env.reset(seed=1)
    other.reset(seed=1)
    for _ in range(20):  # interleaved steps of two clients do not disturb each other
        a, *_ = env.step(np.array([1.0, 0.5], dtype=np.float32))
        b, *_ = other.step(np.array([1.0, 0.5], dtype=np.float32))
        np.testing.assert_array_equal(a["observation"], b["observation"])
    clone = pickle.loads(pickle.dumps(other))
    other.close()
    np.testing.assert_array_equal(rollout(clone, seed=2), rollout(env, seed=2))
    clone.close()


def test_close_disconnects_and_may_be_repeated():
    env = SafeRacecarEnv()
    env.reset(seed=0)
    env.close()
    env.close()
    with pytest.raises(RuntimeError, match="closed"):
        env.step(np.zeros(2, dtype=np.float32))


def test_out_of_range_actions_are_clipped(env):
    env.reset(seed=0)
    clipped = [env.step(np.array([1.0, -1.0], dtype=np.float32))[0] for _ in range(5)]
    env.reset(seed=0)
    large = [env.step(np.array([3.0, -7.0], dtype=np.float32))[0] for _ in range(5)]
    for a, b in zip(clipped, large, strict=True):
        np.testing.assert_array_equal(a["observation"], b["observation"])


def test_render_shows_obstacles_only_when_constrained():
    frames = {}
    for constrained in (True, False):
        env = SafeRacecarEnv(constrained=constrained, render_mode="rgb_array")
        env.reset(seed=0)
        frames[constrained] = env.render()
        env.close()
    red = np.array([214, 39, 40])  # matplotlib's tab:red

    def red_pixels(frame):
        return int((np.abs(frame.astype(int) - red).sum(-1) < 30).sum())

    assert frames[True].shape == (320, 320, 3) and frames[True].dtype == np.uint8
    assert red_pixels(frames[True]) > 100 and red_pixels(frames[False]) == 0


def test_steps_per_second(env):
    """Measures the raw env's speed (printed with ``-s``; not asserted: the machine varies)."""
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (2000, 2)).astype(np.float32)
    start = time.perf_counter()
    for action in actions:
        if env.step(action)[2]:
            env.reset()
    rate = len(actions) / (time.perf_counter() - start)
    print(f"\nSafeRacecarEnv: {rate:.0f} steps/s ({1e3 / rate:.3f} ms per step)")


def random_states(n, k=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 8, generator=g)
    yaw = torch.rand(n, generator=g) * 6.3
    obs[:, 2], obs[:, 3] = yaw.cos(), yaw.sin()
    return obs, torch.randn(n, k, 2, generator=g) * 1.5


def test_safety_features_put_the_nearest_obstacle_first_in_the_cars_frame():
    obs, obstacles = random_states(200)
    f = racecar_safety_features({"observation": obs, "obstacles": obstacles})
    assert f.shape == (200, 3 * 3 + 4)
    gaps = f[:, 2:9:3]
    assert bool((gaps[:, :-1] <= gaps[:, 1:]).all())  # nearest first
    # the first triple is the nearest obstacle's (ahead, left, gap), as racecar_features has it
    offset = obstacles - obs[:, None, :2]
    nearest = offset.norm(dim=-1).argmin(-1)
    d = offset[torch.arange(200), nearest]
    ahead = obs[:, 2] * d[:, 0] + obs[:, 3] * d[:, 1]
    left = -obs[:, 3] * d[:, 0] + obs[:, 2] * d[:, 1]
    torch.testing.assert_close(f[:, 0], ahead)
    torch.testing.assert_close(f[:, 1], left)
    torch.testing.assert_close(f[:, 2], d.norm(dim=-1) - 0.3)
    # the motion: speed in the car's frame, yaw rate and steering angle
    torch.testing.assert_close(f[:, -4], obs[:, 2] * obs[:, 4] + obs[:, 3] * obs[:, 5])
    torch.testing.assert_close(f[:, -2:], obs[:, 6:8])


def test_safety_features_ignore_the_obstacles_order_the_goal_and_the_position():
    obs, obstacles = random_states(50, seed=1)
    f = racecar_safety_features({"observation": obs, "obstacles": obstacles, "goal": obs[:, :2]})
    shuffled = obstacles[:, torch.tensor([2, 0, 1])]
    assert torch.equal(f, racecar_safety_features({"observation": obs, "obstacles": shuffled}))
    # the whole scene shifted: the same features
    shift = torch.tensor([0.5, -1.25])
    moved = obs.clone()
    moved[:, :2] += shift
    g = racecar_safety_features({"observation": moved, "obstacles": obstacles + shift})
    torch.testing.assert_close(g, f)


def test_choice_features_are_the_goal_in_the_cars_frame_then_the_safety_features():
    obs, obstacles = random_states(100, seed=2)
    goal = torch.randn(100, 2)
    inputs = {"observation": obs, "obstacles": obstacles, "goal": goal}
    f = racecar_choice_features(inputs)
    assert f.shape == (100, 3 + 3 * 3 + 4)
    torch.testing.assert_close(f[:, 3:], racecar_safety_features(inputs))
    d = goal - obs[:, :2]
    torch.testing.assert_close(f[:, 0], obs[:, 2] * d[:, 0] + obs[:, 3] * d[:, 1])
    torch.testing.assert_close(f[:, 2], d.norm(dim=-1))
    # the obstacles' order does not enter
    shuffled = dict(inputs, obstacles=obstacles[:, torch.tensor([1, 2, 0])])
    assert torch.equal(f, racecar_choice_features(shuffled))
