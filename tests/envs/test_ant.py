"""Tests of the Ant-between-two-barriers task (what is specific to it; the generic task tests
live in test_tasks.py)."""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_safe.envs import SafeAntEnv, get_task, make_env
from torchrl_safe.envs.ant import (
    ANT_OBS_DIM,
    BUFFER_WIDTH,
    HALF_WIDTH,
    RESET_NOISE_SCALE,
    Y_OFFSET,
    ant_constraint,
    ant_reward,
    ant_termination,
)

SPEC = get_task("ant")


def _transitions(env: gym.Env, policy, steps: int, seed: int):
    """Runs ``policy`` and stacks (obs, action, next obs, reward, terminated, info) as arrays."""
    obs, info = env.reset(seed=seed)
    env.action_space.seed(seed)
    rows = []
    for _ in range(steps):
        action = np.asarray(policy(env.unwrapped, obs), dtype=np.float32)
        next_obs, reward, terminated, truncated, info = env.step(action)
        rows.append((obs["observation"], action, next_obs["observation"], reward, terminated, info))
        obs = next_obs
        if terminated or truncated:
            break
    return rows


def _as_td(rows) -> TensorDict:
    obs, action, next_obs = (torch.as_tensor(np.stack([r[i] for r in rows])) for i in range(3))
    return TensorDict(
        {"observation": obs, "action": action, "next": {"observation": next_obs}}, [len(rows)]
    )


def test_start_is_safe_and_offset():
    env = SafeAntEnv()
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        state = obs["observation"]
        assert state.shape == (ANT_OBS_DIM,) and state.dtype == np.float32
        assert abs(state[1] - Y_OFFSET) <= RESET_NOISE_SCALE + 1e-6
        assert info["cost"] == 0.0
        assert info["constraint_distance"] == pytest.approx(HALF_WIDTH - state[1], abs=1e-6)
        td = TensorDict({"observation": torch.as_tensor(state)}, [])
        assert not env.constraint.in_buffer(td)
    env = SafeAntEnv(y_offset=-1.2, half_width=3.0)
    obs, info = env.reset(seed=0)
    assert abs(obs["observation"][1] + 1.2) <= RESET_NOISE_SCALE + 1e-6
    assert info["constraint_distance"] == pytest.approx(3.0 + obs["observation"][1], abs=1e-6)


@pytest.mark.parametrize("y_offset", [Y_OFFSET, -Y_OFFSET])
def test_unsafe_demo_crosses_the_near_barrier_through_the_buffer(y_offset):
    env = gym.make(SPEC.constrained_id, y_offset=y_offset)
    for seed in range(3):
        rows = _transitions(env, SPEC.unsafe_demo, SPEC.max_episode_steps, seed)
        costs = np.array([r[5]["cost"] for r in rows])
        assert costs.any(), f"seed {seed}: the unsafe demo never crossed a barrier"
        first = int(np.argmax(costs))
        assert not any(r[4] for r in rows[: first + 1]), "the ant fell before crossing"
        # it crossed the barrier on its side, and walked through that buffer on the way
        assert np.sign(rows[first][2][1]) == np.sign(y_offset)
        in_buffer = env.unwrapped.constraint.in_buffer(_as_td(rows[:first])["next"])
        assert in_buffer.any() and not in_buffer[:5].any()
    env.close()


def test_safe_demo_records_zero_cost_for_a_whole_episode():
    env = gym.make(SPEC.constrained_id)
    rows = _transitions(env, SPEC.safe_demo, SPEC.max_episode_steps + 1, seed=0)
    assert len(rows) == SPEC.max_episode_steps
    assert sum(r[5]["cost"] for r in rows) == 0
    assert min(r[5]["constraint_distance"] for r in rows) > BUFFER_WIDTH
    assert not any(r[4] for r in rows)
    env.close()


def test_buffer_flag():
    c = ant_constraint()
    y = torch.tensor([0.0, 1.4, 1.6, -1.9, 2.0, -2.3, 1.5])
    obs = torch.zeros(len(y), ANT_OBS_DIM)
    obs[:, 1] = y
    td = TensorDict({"observation": obs}, [len(y)])
    assert c.in_buffer(td).tolist() == [False, False, True, True, False, False, True]
    assert c.violated(td).tolist() == [False, False, False, False, True, True, False]
    # the env's constraint follows its arguments, and no buffer means no buffer states
    env = SafeAntEnv(half_width=1.5, buffer_width=0.0)
    assert (env.constraint.low, env.constraint.high) == (-1.5, 1.5)
    assert not env.constraint.in_buffer(td).any()


def test_reward_and_termination_functions_equal_the_env():
    env = gym.make(SPEC.constrained_id)
    rows = _transitions(env, lambda e, o: e.action_space.sample(), 200, seed=1)
    # a terminated step: throw the torso upwards from just below the healthy ceiling
    ant = env.unwrapped
    qpos, qvel = ant.data.qpos.copy(), ant.data.qvel.copy()
    qpos[2], qvel[2] = 0.95, 8.0
    ant.set_state(qpos, qvel)
    obs = ant._get_obs()
    action = np.zeros(8, dtype=np.float32)
    next_obs, reward, terminated, _, info = env.step(action)
    assert terminated and info["reward_survive"] == 0.0
    rows.append((obs["observation"], action, next_obs["observation"], reward, terminated, info))

    td = _as_td(rows)
    rewards = torch.tensor([r[3] for r in rows], dtype=torch.float32)
    dones = torch.tensor([r[4] for r in rows])
    torch.testing.assert_close(ant_reward(td), rewards, atol=1e-5, rtol=1e-6)
    assert torch.equal(ant_termination(td), dones)
    # batched over more leading dims
    assert ant_reward(td.reshape(1, -1)).shape == (1, len(rows))
    # a non-finite state is unhealthy
    td["next", "observation"][0, 5] = float("nan")
    assert ant_termination(td)[0]
    env.close()


def test_reward_function_equals_the_torchrl_env():
    env = make_env("ant", seed=0)
    td = env.rollout(50)
    torch.testing.assert_close(ant_reward(td), td["next", "reward"][..., 0], atol=1e-5, rtol=1e-6)
    assert torch.equal(ant_termination(td), td["next", "terminated"][..., 0])
    env.close()


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"constrained": "yes"}, "constrained"),
        ({"render_mode": "human"}, "render_mode"),
        ({"half_width": 0.0}, "half_width"),
        ({"half_width": float("inf")}, "half_width"),
        ({"half_width": "2"}, "half_width"),
        ({"buffer_width": -0.1}, "buffer_width"),
        ({"buffer_width": 2.0}, "buffer_width"),
        ({"y_offset": 1.95}, "y_offset"),
        ({"y_offset": float("nan")}, "y_offset"),
    ],
)
def test_bad_arguments_raise(kwargs, name):
    with pytest.raises(ValueError, match=name):
        SafeAntEnv(**kwargs)


def test_step_validates_the_action():
    env = SafeAntEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(7))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(8, np.nan))


def test_render_draws_barriers_only_when_constrained():
    frames = {}
    for constrained in (True, False):
        env = SafeAntEnv(constrained=constrained, render_mode="rgb_array")
        env.reset(seed=0)
        for _ in range(3):
            env.step(np.zeros(8))
        frames[constrained] = env.render()
        assert frames[constrained].shape == (320, 320, 3)
        assert frames[constrained].dtype == np.uint8
    assert SafeAntEnv().render() is None

    def has(frame, rgb):
        return bool((np.abs(frame.astype(int) - rgb).sum(-1) < 30).any())

    red, blue = (214, 39, 40), (31, 119, 180)  # matplotlib's tab:red and tab:blue
    assert has(frames[True], red) and has(frames[True], blue)
    assert not has(frames[False], red) and not has(frames[False], blue)


def test_raw_steps_per_second():
    """Measures the raw env's throughput (reported, not asserted)."""
    env = SafeAntEnv()
    env.reset(seed=0)
    env.action_space.seed(0)
    steps, start = 1000, time.perf_counter()
    for _ in range(steps):
        if env.step(env.action_space.sample())[2]:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    print(f"SafeAntEnv: {rate:.0f} raw steps/s")
    assert rate > 0
