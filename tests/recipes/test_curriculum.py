"""The curriculum recipes end to end with tiny overrides, in subprocesses, with a resume."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
RECIPES = ROOT / "recipes" / "curriculum"

TINY = [
    "collector.total_frames=400",
    "collector.init_random_frames=100",
    "collector.frames_per_batch=100",
    "network.hidden_sizes=[32,32]",
    "network.safe_hidden_sizes=[16]",
    "network.choice_hidden_sizes=[16]",
    "dynamics.hidden_sizes=[32]",
    "dynamics.max_epochs=3",
    "planner.num_candidates=32",
    "planner.horizon=4",
    "safeguard.rounds=2",
    "safeguard.steps_per_round=60",
    "safeguard.epochs=2",
    "safeguard.prior_states=50",  # Step I states labelled by the expert (off by default)
    "safeguard.imagined_states=24",  # pi_safe's imagined states labelled (off by default)
    "safeguard.imagined_horizon=4",
    "safeguard.imagined_starts=mixed",  # from the round's states and from Step I's
    "mixture.rounds=2",
    "mixture.steps_per_round=60",
    "mixture.num_candidates=8",
    "mixture.horizon=4",
    "mixture.sequences=switches",  # every one-switch choice sequence first (off by default)
    "mixture.shield_fallback=planner",  # the shielded evaluation checks pi_safe too
    "mixture.epochs=2",
    # Reacher's and Racecar's task files fine-tune pi_safe on imagined handovers first
    "mixture.handover_states=20",
    "mixture.handover_horizon=3",
    "mixture.handover_rounds=2",
    "eval.episodes=1",
]


def run(script, run_dir, *overrides):
    cmd = [sys.executable, str(RECIPES / script), f"run_dir={run_dir}", *TINY, *overrides]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out.stdout


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("curriculum")


def test_step1_interrupted_then_resumed_keeps_every_transition(run_dir):
    out = run("step1_free.py", run_dir, "debug.stop_after_frames=200")
    assert "stopping after 200 frames" in out
    assert not (run_dir / "step1_free" / "done.json").exists()
    out = run("step1_free.py", run_dir)
    assert "resuming at 200 frames (200 transitions)" in out
    summary = json.loads((run_dir / "step1_free" / "done.json").read_text())
    # the transitions of both invocations are in the stored data
    assert summary["real_steps"] == 400 and summary["transitions"] == 400
    for name in ("pi_free.pt", "dynamics.pt", "dynamics_history.json", "dynamics_loss.png"):
        assert (run_dir / "step1_free" / name).exists(), name
    assert (run_dir / "logs" / "step1_free").is_dir()  # CSV logs by default


def test_step2_and_step3_scripts(run_dir):
    out = run("step2_safeguard.py", run_dir)
    assert "[step2_safeguard] done" in out
    # Step I states labelled by the expert's plans, in the buffer before round 0's states
    assert "[step2_safeguard] prior: 50 Step I states labelled by the expert" in out
    s2 = json.loads((run_dir / "step2_safeguard" / "done.json").read_text())
    assert s2["real_steps"] == 120
    history = json.loads((run_dir / "step2_safeguard" / "dagger_history.json").read_text())
    assert [r["round"] for r in history] == [0, 1] and "violations" in history[0]
    # each round adds its 60 real states and up to 6 x 4 imagined ones of pi_safe's
    extra = [r["extra_labels"] for r in history]
    assert all(0 < e <= 24 for e in extra), extra
    assert [r["buffer_size"] for r in history] == [50 + 60 + extra[0], 50 + 120 + sum(extra)]
    # the true task return of each round's finished episodes (Figure 4.7), and how many
    assert all(r["episodes"] >= 0 and "episode_return" in r for r in history)
    out = run("step3_mixture.py", run_dir)
    assert "[step3_mixture] done" in out
    s3 = json.loads((run_dir / "step3_mixture" / "done.json").read_text())
    assert s3["real_steps"] == 120 and 0.0 <= s3["mixture_safe_choice_share"] <= 1.0
    # the shield's fallback steps, of which Step II's planner took those pi_safe failed
    fallback, planner = s3["shielded_fallback_steps"], s3["shielded_planner_steps"]
    assert 0 <= planner <= fallback <= s3["shielded_eval_steps"]
    rollouts = torch.load(run_dir / "step3_mixture" / "eval_rollouts.pt", weights_only=False)
    assert "choice" in rollouts[0].keys()


def test_curriculum_skips_finished_steps_and_reports(run_dir):
    out = run("curriculum.py", run_dir)
    for step in ("step1_free", "step2_safeguard", "step3_mixture"):
        assert f"[{step}] already done" in out
    assert "mixture return, constrained task" in out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["real_steps_steps_2_3"] == 240
    for name in ("return_vs_steps.png", "violations_vs_steps.png", "choice_paths.png"):
        assert (run_dir / "plots" / name).stat().st_size > 0


def test_missing_step1_is_a_clear_error(tmp_path):
    cmd = [sys.executable, str(RECIPES / "step2_safeguard.py"), f"run_dir={tmp_path}", *TINY]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode != 0
    assert "Step I is not finished" in out.stderr + out.stdout


def test_step1_resumes_with_a_changed_budget_only_when_forced(tmp_path):
    run("step1_free.py", tmp_path, "debug.stop_after_frames=200")
    cmd = [sys.executable, str(RECIPES / "step1_free.py"), f"run_dir={tmp_path}", *TINY]
    longer = [*cmd, "collector.total_frames=600"]
    out = subprocess.run(longer, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode != 0 and "collector.total_frames: 400 -> 600" in out.stderr
    # a smaller buffer than the stored transitions cannot take them: refused by name
    smaller = [*cmd, "collector.total_frames=100", "resume=force"]
    out = subprocess.run(smaller, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode != 0 and "BufferSizeError" in out.stderr
    assert "more than the replay buffer's size 100" in out.stderr
    # forced, the run goes on with the new budget (the replay buffer grows with it)
    out = run("step1_free.py", tmp_path, "collector.total_frames=600", "resume=force")
    assert "resuming at 200 frames (200 transitions)" in out
    summary = json.loads((tmp_path / "step1_free" / "done.json").read_text())
    assert summary["real_steps"] == 600 and summary["transitions"] == 600


@pytest.mark.parametrize("task, measure", [("racecar", "goal_reached"), ("ant", "x_displacement")])
def test_each_task_runs_the_whole_curriculum_from_its_task_group(tmp_path, task, measure):
    # the pipeline's outputs on the task (its config group, context keys, plots), not targets
    # Racecar's task file gives its mixture two detours of pi_free (four sub-policies): TINY's
    # one-switch candidates then need 4 + 12 (k - 1) = 40 candidates
    # Ant's task file does not fine-tune pi_safe on handovers: TINY's 20 states are undone
    extra = ["mixture.num_candidates=40"] if task == "racecar" else ["mixture.handover_states=0"]
    out = run("curriculum.py", tmp_path, f"task={task}", *extra)
    assert f"Curriculum on {task} (seed 0)" in out
    # the task files' Step III: every Step I transition labelled by the model, a held choice
    assert "[step3_mixture] prior: 400 Step I states" in out
    s1 = json.loads((tmp_path / "step1_free" / "done.json").read_text())
    s2 = json.loads((tmp_path / "step2_safeguard" / "done.json").read_text())
    s3 = json.loads((tmp_path / "step3_mixture" / "done.json").read_text())
    assert s1["real_steps"] == 400
    assert s2["real_steps"] == 120 and s3["real_steps"] == 120
    # the task's own measure of every policy, next to its return
    for value in (
        s1["pi_free_metrics_free_twin"][measure],
        s2["pi_safe_metrics_constrained"][measure],
        s3["mixture_metrics_constrained"][measure],
    ):
        assert isinstance(value, float)
    if measure == "goal_reached":
        assert 0.0 <= s1["pi_free_metrics_free_twin"][measure] <= 1.0
    stored = (tmp_path / "step1_free" / "config.yaml").read_text()
    assert f"task: {task}" in stored
    if task == "racecar":  # its task file's Step I relabels goals (HERReplayBuffer)
        assert "hindsight_ratio: 0.5" in stored
        # the prior labels a detour where pi_free is predicted unsafe and a detour safe
        assert "% a detour" in out
        shares = s3["mixture_detour_choice_shares"]
        assert len(shares) == 2
        assert 0.0 <= sum(shares) + s3["mixture_safe_choice_share"] <= 1.0 + 1e-6
        choice = torch.load(tmp_path / "step3_mixture" / "choice.pt", weights_only=False)
        assert [v.shape[0] for v in choice.values()][-1] == 4  # logits for 4 sub-policies
        # 2 rounds of 5 starts, each its handover and up to 3 of pi_safe's states
        assert "[step3_mixture] handover round 1:" in out
        assert 0 < s3["handover_labels"] <= 2 * 5 * 4
        assert s3["refined_pi_safe_eval_steps"] > 0 and "refined_pi_safe_eval_violations" in s3
        tuned = torch.load(tmp_path / "step3_mixture" / "pi_safe.pt", weights_only=False)
        before = torch.load(tmp_path / "step2_safeguard" / "pi_safe.pt", weights_only=False)
        assert any(not torch.equal(tuned[k], before[k]) for k in before)
    else:
        assert "mixture_detour_choice_shares" not in s3 and "handover_labels" not in s3
    for name in ("return_vs_steps.png", "violations_vs_steps.png", "choice_paths.png"):
        assert (tmp_path / "plots" / name).stat().st_size > 0


def test_random_baseline_does_not_depend_on_what_ran_before():
    import importlib.util

    from omegaconf import OmegaConf

    sys.path.insert(0, str(RECIPES))  # the recipe imports its step scripts from its folder
    spec = importlib.util.spec_from_file_location("curriculum", RECIPES / "curriculum.py")
    curriculum = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(curriculum)
    cfg = OmegaConf.create({"seed": 3, "env": {"task": "reacher"}, "eval": {"episodes": 1}})
    first = curriculum.random_baseline(cfg)
    torch.rand(1000)  # a resumed invocation consumes the global generator differently
    state = torch.get_rng_state()
    assert curriculum.random_baseline(cfg) == first
    assert torch.equal(torch.get_rng_state(), state)  # and it leaves the generator alone
