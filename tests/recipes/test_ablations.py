"""The combined-reward and Step-II-alone ablations end to end, tiny, in subprocesses, on the
Step I and II of a tiny curriculum run."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

SMALL = [
    "collector.total_frames=200",
    "collector.init_random_frames=100",
    "collector.frames_per_batch=100",
    "network.hidden_sizes=[16]",
    "network.safe_hidden_sizes=[16]",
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


def run(script, run_dir, *overrides, ok=True):
    cmd = [sys.executable, str(ROOT / "recipes" / script), f"run_dir={run_dir}", *SMALL]
    out = subprocess.run([*cmd, *overrides], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert (out.returncode == 0) == ok, out.stdout[-3000:] + out.stderr[-3000:]
    return out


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
