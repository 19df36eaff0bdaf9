"""What the fault-injection tests share: tiny recipe runs in subprocesses, killed with SIGKILL
at named fault points (``recipes/common/faults.py``), and summary comparison. (A module of its
own name, not ``conftest``, so that the tests import it unambiguously.)"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

from recipes.common.sweep_utils import without_timings

ROOT = Path(__file__).resolve().parents[2]
RECIPES = ROOT / "recipes"

# Reacher episodes are 50 steps, so every batch below ends on an episode boundary and a
# resumed run can match an uninterrupted one exactly.
CURRICULUM = [
    "collector.total_frames=300",
    "collector.init_random_frames=100",
    "collector.frames_per_batch=100",
    "network.hidden_sizes=[16]",
    "network.safe_hidden_sizes=[16]",
    "network.choice_hidden_sizes=[8]",
    "dynamics.hidden_sizes=[16]",
    "dynamics.max_epochs=2",
    "planner.num_candidates=16",
    "planner.horizon=3",
    "safeguard.rounds=3",
    "safeguard.steps_per_round=50",
    "safeguard.epochs=1",
    # pi_safe's imagined states, labelled by the expert each round: resumed runs label the same
    "safeguard.imagined_states=12",
    "safeguard.imagined_horizon=3",
    "safeguard.imagined_starts=mixed",
    "mixture.rounds=2",
    "mixture.steps_per_round=50",
    "mixture.num_candidates=4",
    "mixture.horizon=3",
    "mixture.epochs=1",
    # Reacher's task file fine-tunes pi_safe on imagined handovers: a few of them here
    "mixture.handover_states=12",
    "mixture.handover_horizon=3",
    "mixture.handover_rounds=1",
    "eval.episodes=1",
    "logger.backend=",
]
BASELINE = [
    "collector.total_frames=600",
    "collector.frames_per_batch=200",
    "env.num_envs=2",
    "network.hidden_sizes=[8]",
    "eval.episodes=1",
    "eval.every_batches=2",
    "logger.backend=",
]
BASELINES = {
    "cpo": ("cpo/cpo.py", [*BASELINE, "optim.critic_epochs=1", "optim.cg_iters=2"]),
    "ppo_lagrangian": (
        "ppo_lagrangian/ppo_lagrangian.py",
        [*BASELINE, "optim.ppo_epochs=1", "optim.mini_batch_size=100"],
    ),
}


def run(script: str, run_dir: Path, overrides, *, fault: str | None = None, ok: bool = True):
    """Runs ``recipes/<script>`` on ``run_dir``; with ``fault``, expects a SIGKILL there."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("TORCHRL_SAFE_FAULT", None)
    if fault is not None:
        env["TORCHRL_SAFE_FAULT"] = fault
    cmd = [sys.executable, str(RECIPES / script), f"run_dir={run_dir}", *overrides]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    text = out.stdout[-4000:] + out.stderr[-4000:]
    if fault is not None:
        assert out.returncode == -signal.SIGKILL, f"not killed at {fault}:\n{text}"
        assert "[fault] SIGKILL" in out.stdout
    elif ok:
        assert out.returncode == 0, text
    else:
        assert out.returncode != 0, text
    return out


def summary(run_dir: Path, step: str) -> dict:
    return without_timings(json.loads((run_dir / step / "done.json").read_text()))


def copy_run(source: Path, target: Path, *steps: str) -> Path:
    """A new run directory holding ``steps`` of ``source`` (finished steps to start from)."""
    target.mkdir(parents=True, exist_ok=True)
    for step in steps:
        shutil.copytree(source / step, target / step)
    return target
