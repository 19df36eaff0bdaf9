"""The choice-path figure draws each episode over its own context where the context varies."""

import torch
from tensordict import TensorDict

from torchrl_safe.diagnostics import plot_choice_paths
from torchrl_safe.envs import make_constraint


def episode(obstacles, goal, steps=6):
    obs = torch.zeros(steps, 8)
    obs[:, 0] = torch.linspace(0, 1, steps)
    return TensorDict(
        {
            "observation": obs,
            "choice": torch.arange(steps) % 2,
            "obstacles": obstacles.expand(steps, 3, 2),
            "goal": goal.expand(steps, 2),
        },
        [steps],
    )


def drawn_panels(fig):
    return [ax for ax in fig.axes if ax.axison]


def test_racecar_episodes_get_one_panel_each_with_their_own_obstacles(tmp_path):
    episodes = [episode(torch.rand(3, 2) * 3, torch.rand(2)) for _ in range(3)]
    fig = plot_choice_paths("racecar", episodes, make_constraint("racecar"), tmp_path / "p.png")
    panels = drawn_panels(fig)
    assert len(panels) == 3 and (tmp_path / "p.png").stat().st_size > 0
    for ax, r in zip(panels, episodes, strict=True):
        centres = sorted(tuple(round(v, 5) for v in p.center) for p in ax.patches)
        expected = sorted(tuple(round(v, 5) for v in c) for c in r["obstacles"][0].tolist())
        assert centres == expected  # this episode's obstacles, not the first one's


def test_a_shared_context_keeps_the_one_and_all_episodes_panels(tmp_path):
    obstacles, goal = torch.rand(3, 2) * 3, torch.rand(2)
    episodes = [episode(obstacles, goal) for _ in range(4)]
    fig = plot_choice_paths("racecar", episodes, make_constraint("racecar"), tmp_path / "p.png")
    assert [ax.get_title() for ax in drawn_panels(fig)] == ["one episode", "4 episodes"]
