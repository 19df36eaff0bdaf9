"""The ablations of Figure 4.9 end to end, tiny, in subprocesses, on the Step I and II of one
tiny curriculum run: combined reward, Step II alone, PPO switch (and its search for the
violating training episode)."""

import importlib
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[2]
STEP = "ablation_ppo_switch"

# Reacher episodes are 50 steps: every batch [2, 100] ends two episodes per env
CURRICULUM = [
    "collector.total_frames=200",
    "collector.init_random_frames=100",
    "collector.frames_per_batch=100",
    "network.hidden_sizes=[16]",
    "network.safe_hidden_sizes=[16]",
    "network.choice_hidden_sizes=[8]",
    "dynamics.hidden_sizes=[16]",
    "dynamics.max_epochs=2",
    "planner.num_candidates=16",
    "planner.horizon=3",
    "safeguard.rounds=2",
    "safeguard.steps_per_round=50",
    "safeguard.epochs=1",
    "eval.episodes=1",
    "logger.backend=",
]
SWITCH = [
    "ablation.ppo_switch.total_frames=400",
    "ablation.ppo_switch.frames_per_batch=200",
    "ablation.ppo_switch.ppo_epochs=2",
    "ablation.ppo_switch.mini_batch_size=100",
    "ablation.ppo_switch.critic_hidden_sizes=[8]",
    "ablation.ppo_switch.eval_every_batches=1",
]


def run(script, run_dir, *overrides, ok=True):
    cmd = [sys.executable, str(ROOT / "recipes" / script), f"run_dir={run_dir}", *CURRICULUM]
    env_vars = {**os.environ, "OMP_NUM_THREADS": "1"}
    env_vars.pop("TORCHRL_SAFE_FAULT", None)
    out = subprocess.run(
        [*cmd, *overrides], capture_output=True, text=True, timeout=300, cwd=ROOT, env=env_vars
    )
    assert (out.returncode == 0) == ok, out.stdout[-3000:] + out.stderr[-3000:]
    return out


def without_timings(obj):
    if isinstance(obj, dict):
        return {k: without_timings(v) for k, v in obj.items() if "time" not in k}
    if isinstance(obj, list):
        return [without_timings(v) for v in obj]
    return obj


@pytest.fixture(scope="module")
def curriculum(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("ablations")
    run("curriculum/step1_free.py", run_dir)
    run("curriculum/step2_safeguard.py", run_dir)
    return run_dir


def test_combined_reward_runs_each_weight_next_to_the_curriculum(curriculum):
    out = run("ablations/combined_reward.py", curriculum, "ablation.combined_weights=[0.01,1]")
    summary = json.loads((curriculum / "ablation_combined_reward" / "summary.json").read_text())
    assert [r["weight"] for r in summary["rows"]] == [None, 0.01, 1.0]  # curriculum first
    step2 = json.loads((curriculum / "step2_safeguard" / "done.json").read_text())
    assert summary["rows"][0]["violations"] == step2["violations"]
    for row in summary["rows"][1:]:
        assert row["real_steps"] == 100 and row["eval_steps"] == 50
        done = curriculum / "ablation_combined_reward" / f"w{row['weight']:g}" / "done.json"
        assert json.loads(done.read_text())["violations"] == row["violations"]
    assert "Combined-reward ablation on reacher" in out.stdout
    # a rerun skips every finished weight; a changed Step II setting is refused for them
    out = run("ablations/combined_reward.py", curriculum, "ablation.combined_weights=[0.01,1]")
    assert out.stdout.count("already done") == 2
    out = run(
        "ablations/combined_reward.py",
        curriculum,
        "ablation.combined_weights=[0.01]",
        "planner.horizon=4",
        ok=False,
    )
    assert "planner.horizon: 3 -> 4" in out.stderr


def test_step2_alone_records_a_learning_curve(curriculum):
    run(
        "ablations/step2_alone.py",
        curriculum,
        "ablation.alone_rounds=3",
        "ablation.alone_eval_episodes=1",
    )
    folder = curriculum / "ablation_step2_alone"
    done = json.loads((folder / "done.json").read_text())
    assert done["real_steps"] == 150
    history = json.loads((folder / "dagger_history.json").read_text())
    assert [r["round"] for r in history] == [0, 1, 2]
    assert all("eval_return" in r and "eval_violations" in r for r in history)
    for name in ("fig4_9c_return.png", "fig4_9d_violations.png", "pi_safe.pt"):
        assert (folder / name).stat().st_size > 0


def test_ppo_switch_trains_the_choice_and_resumes_exactly(curriculum, tmp_path):
    out = run("ablations/ppo_switch.py", curriculum, *SWITCH)
    folder = curriculum / STEP
    done = json.loads((folder / "done.json").read_text())
    assert done["real_steps"] == 400 and done["batches"] == 2
    assert done["eval_steps"] == 50  # one Reacher episode
    assert 0.0 <= done["eval_safe_choice_share"] <= 1.0
    assert done["violating_rollout"] in (None, "training", "evaluation")
    assert [e["steps"] for e in done["eval_curve"]] == [200, 400]
    curve = json.loads((folder / "curve.json").read_text())
    assert [c["steps"] for c in curve] == [200, 400]
    assert curve[-1]["cumulative_violations"] == done["cumulative_violations"]
    for point in curve:  # PPO's diagnostics of each batch
        assert 0.0 <= point["safe_choice_share"] <= 1.0
        assert math.isfinite(point["kl_approx"]) and math.isfinite(point["loss_critic"])
    # the curriculum's files are left alone: the curve goes into the ablation's folder
    assert not (curriculum / "curve.json").exists()
    rollouts = torch.load(folder / "eval_rollouts.pt", weights_only=False)
    assert len(rollouts) == 1 and rollouts[0]["choice"].shape == (50,)
    assert rollouts[0]["next", "episode_violations"][-1] == done["eval_violations"]
    names = ["fig4_9e_return.png", "fig4_9f_violations.png", "policy.pt"]
    if done["violating_rollout"] is not None:
        episode = torch.load(folder / "violating_rollout.pt", weights_only=False)
        assert episode["next", "episode_violations"][-1] > 0
        names += ["ppo_switch_violation.png", "fig4_9b_violating_path.png"]
    else:
        assert "no Figure 4.9b" in out.stdout
    for name in names:
        assert (folder / name).stat().st_size > 0
    # only the choice module learned: the sub-policies in policy.pt are Steps I and II's
    policy = torch.load(folder / "policy.pt", weights_only=False)
    pi_safe = torch.load(curriculum / "step2_safeguard" / "pi_safe.pt", weights_only=False)
    pi_free = torch.load(curriculum / "step1_free" / "pi_free.pt", weights_only=False)
    for key, value in pi_free.items():  # wrapped to act deterministically
        assert torch.equal(policy[f"policies.0.module.{key}"], value)
    for key, value in pi_safe.items():
        assert torch.equal(policy[f"policies.1.{key}"], value)

    # a rerun skips it
    out = run("ablations/ppo_switch.py", curriculum, *SWITCH)
    assert "already done" in out.stdout

    # interrupted after its first batch and resumed, it ends as the uninterrupted run
    resumed = tmp_path / "resumed"
    for step in ("step1_free", "step2_safeguard"):
        shutil.copytree(curriculum / step, resumed / step)
    run("ablations/ppo_switch.py", resumed, *SWITCH, "debug.stop_after_frames=200")
    assert (resumed / STEP / "checkpoint.pt").exists()
    assert not (resumed / STEP / "done.json").exists()
    run("ablations/ppo_switch.py", resumed, *SWITCH)
    for name in ("done.json", "curve.json"):
        ours = json.loads((resumed / STEP / name).read_text())
        reference = json.loads((folder / name).read_text())
        assert without_timings(ours) == without_timings(reference)


def test_last_violating_episode_carries_episodes_across_batches(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "recipes" / "ablations"))
    ppo_switch = importlib.import_module("ppo_switch")
    find = ppo_switch.LastViolatingEpisode(["observation"])

    def batch(done_at, violations):  # one env, 4 steps
        done = torch.zeros(1, 4, 1, dtype=torch.bool)
        done[0, done_at] = True
        td = TensorDict(
            {
                "observation": torch.arange(4.0).reshape(1, 4, 1),
                "next": {"done": done, "episode_violations": torch.tensor([violations])},
            },
            [1, 4],
        )
        return td

    assert find(batch([3], [0, 0, 0, 0])) is None  # ends without violating
    assert find(batch([], [0, 0, 1, 1])) is None  # violates, runs on into the next batch
    episode = find(batch([1], [1, 1, 0, 0]))
    assert episode.batch_size == (6,)  # the 4 steps of the batch before, and 2
    assert episode["observation"].reshape(-1).tolist() == [0.0, 1.0, 2.0, 3.0, 0.0, 1.0]
    # of two violating episodes in a batch, the one that ended last
    episode = find(batch([0, 3], [1, 0, 1, 2]))
    assert episode["next", "episode_violations"].tolist() == [0, 1, 2]
