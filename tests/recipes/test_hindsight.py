"""Step I's hindsight relabelling: TorchRL's HERReplayBuffer with the task's reward and
termination, and the config rules that keep it to goal tasks with one collector worker."""

import pytest
import torch
from tensordict import TensorDict

from recipes.common.config_check import ConfigError
from recipes.common.config_schemas import check_recipe_config, compose_recipe_config
from recipes.common.hindsight import (
    ACHIEVED_GOAL_KEY,
    add_achieved_goals,
    check_hindsight_task,
    make_hindsight_replay_buffer,
    rescore_terminations,
)
from torchrl_safe.envs import get_task

RACECAR = get_task("racecar")


def episodes(lengths, goal=(5.0, 5.0)):
    """Racecar transitions of episodes of ``lengths``: the car moves 0.1 m along x per step,
    each episode from x = 100 * its index (so that a goal names its episode), with a far goal."""
    rows = []
    for e, length in enumerate(lengths):
        x = 100.0 * e + 0.1 * torch.arange(length + 1, dtype=torch.float32)
        obs = torch.zeros(length + 1, 8)
        obs[:, 0] = x
        obs[:, 2] = 1.0  # cos(yaw): facing +x
        done = torch.zeros(length, 1, dtype=torch.bool)
        done[-1] = True
        goal_t = torch.tensor(goal).expand(length, 2)
        rows.append(
            TensorDict(
                {
                    "observation": obs[:-1],
                    "goal": goal_t,
                    "action": torch.zeros(length, 2),
                    "next": {
                        "observation": obs[1:],
                        "goal": goal_t,
                        "reward": torch.zeros(length, 1),
                        "terminated": torch.zeros(length, 1, dtype=torch.bool),
                        "truncated": done.clone(),
                        "done": done,
                    },
                },
                [length],
            )
        )
    return add_achieved_goals(torch.cat(rows), RACECAR)


def test_relabelled_goals_are_reached_later_in_the_same_episode():
    torch.manual_seed(0)
    rb = make_hindsight_replay_buffer(1000, 400, RACECAR, ratio=0.5)
    rb.extend(episodes([30, 40, 50]))
    batch = rescore_terminations(rb.sample(), RACECAR)
    relabelled = (batch["goal"] != torch.tensor([5.0, 5.0])).any(-1)
    # TorchRL relabels the first ratio * batch_size rows
    assert relabelled[:200].all() and not relabelled[200:].any()
    goal_x, start_x = batch["goal"][:, 0], batch["observation"][:, 0]
    # the same episode (x // 100), and a position the car reached at or after the next state
    assert torch.equal((goal_x[:200] // 100), (start_x[:200] // 100))
    assert (goal_x[:200] >= batch["next", "observation"][:200, 0] - 1e-5).all()
    assert torch.equal(batch["goal"], batch["next", "goal"])
    # relabelled rows get the task's reward for their new goal, the others keep theirs (0 here)
    reward = batch["next", "reward"].squeeze(-1)
    torch.testing.assert_close(reward[:200], RACECAR.reward_fn(batch)[:200])
    assert not reward[200:].any()
    # terminations are the task's for the goal each row now holds
    reached = RACECAR.termination_fn(batch)
    assert torch.equal(batch["next", "terminated"].squeeze(-1), reached)
    assert reached[:200].any() and not reached[200:].any()  # the far goal is never reached
    assert torch.equal(
        batch["next", "done"], batch["next", "terminated"] | batch["next", "truncated"]
    )


def test_the_storage_keeps_the_transitions_as_collected():
    torch.manual_seed(0)
    rb = make_hindsight_replay_buffer(1000, 64, RACECAR, ratio=1.0)
    data = episodes([20, 20])
    rb.extend(data)
    rb.sample()
    stored = rb[:]
    assert torch.equal(stored["goal"], data["goal"])
    assert torch.equal(stored["next", "reward"], data["next", "reward"])
    assert torch.equal(stored[ACHIEVED_GOAL_KEY], data["next", "observation"][:, :2])


def test_a_task_without_a_goal_and_bad_ratios_are_refused():
    with pytest.raises(ValueError, match="hindsight_ratio=0"):
        check_hindsight_task(get_task("reacher"))
    for ratio in (0.0, 1.5):
        with pytest.raises(ValueError, match="ratio must be in"):
            make_hindsight_replay_buffer(10, 2, RACECAR, ratio)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["replay_buffer.hindsight_ratio=0.5"], "needs a task with a goal"),
        (["task=racecar", "replay_buffer.hindsight_ratio=1.5"], "replay_buffer.hindsight_ratio"),
        (
            [
                "task=racecar",
                "replay_buffer.hindsight_ratio=0.5",
                "collector.num_workers=2",
            ],
            "needs collector.num_workers=1",
        ),
    ],
)
def test_the_config_check_refuses_hindsight_where_it_cannot_work(tmp_path, overrides, message):
    cfg = compose_recipe_config("curriculum", [f"run_dir={tmp_path}", *overrides])
    with pytest.raises(ConfigError, match=message):
        check_recipe_config(cfg, recipe="curriculum")
