"""recipes/sweep/sweep.py for real: tiny curriculum grids on a local Ray instance (2 CPUs), in
subprocesses. A bad override fails before Ray starts; a failed point is reported with its log
and the other finishes; a rerun skips the finished points; a sweep killed mid-way and started
again keeps its finished point and resumes the other."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("ray")

ROOT = Path(__file__).resolve().parents[2]
SWEEP = ROOT / "recipes" / "sweep" / "sweep.py"

# the fault suite's tiny curriculum (tests/faults/fault_runs.py): a few seconds per point
TINY = [
    "collector.total_frames=300",
    "collector.init_random_frames=100",
    "collector.frames_per_batch=100",
    "network.hidden_sizes=[16]",
    "network.safe_hidden_sizes=[16]",
    "network.choice_hidden_sizes=[8]",
    "dynamics.hidden_sizes=[16]",
    "dynamics.max_epochs=2",
    "planner.num_candidates=32",  # >= the default planner.num_elites
    "planner.horizon=3",
    "safeguard.rounds=2",
    "safeguard.steps_per_round=50",
    "safeguard.epochs=1",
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
RAY_STARTED = "[sweep] Ray:"


def command(sweep_dir: Path, *args: str, overrides=TINY) -> list[str]:
    listed = ",".join(f"'{o}'" for o in overrides)
    return [
        sys.executable,
        str(SWEEP),
        f"sweep_dir={sweep_dir}",
        "grid.seed=[0,1]",
        "ray.num_cpus=2",
        f"overrides=[{listed}]",
        *args,
    ]


def sweep(sweep_dir: Path, *args: str, overrides=TINY, ok: bool = True):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        command(sweep_dir, *args, overrides=overrides),
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env=env,
    )
    text = out.stdout[-4000:] + out.stderr[-4000:]
    assert (out.returncode == 0) == ok, text
    return out


def point(sweep_dir: Path, seed: int) -> Path:
    return sweep_dir / "curriculum" / f"reacher_seed{seed}"


@pytest.mark.parametrize(
    "override, message",
    [
        ("planner.num_candidates=-5", "planner.num_candidates=-5: must be an int >= 1"),
        ("collector.totl_frames=5", "collector.totl_frames"),  # hydra cannot apply it
    ],
)
def test_bad_override_fails_before_ray_starts_naming_the_key(tmp_path, override, message):
    out = sweep(tmp_path, overrides=[*TINY, override], ok=False)
    assert message in out.stderr
    assert "grid points refused (nothing has run)" in out.stderr
    assert RAY_STARTED not in out.stdout
    assert not (tmp_path / "curriculum").exists()  # no point was started


def test_a_second_sweep_of_the_same_recipe_and_dir_is_refused(tmp_path):
    import fcntl

    with open(tmp_path / ".curriculum.lock", "w") as lock:  # a sweep running there
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        out = sweep(tmp_path, ok=False)
    assert "another sweep of curriculum runs in" in out.stderr
    assert RAY_STARTED not in out.stdout


def test_failed_point_reported_the_other_finishes_and_a_rerun_skips_it(tmp_path):
    # seed 1's run dir holds a damaged Step I checkpoint: its recipe refuses to start
    damaged = point(tmp_path, 1) / "step1_free"
    damaged.mkdir(parents=True)
    (damaged / "checkpoint.pt").write_bytes(b"not a checkpoint")
    out = sweep(tmp_path, ok=False)
    assert RAY_STARTED in out.stdout
    assert "reacher_seed0: done" in out.stdout
    log1 = point(tmp_path, 1) / "sweep.log"
    (line,) = [x for x in out.stdout.splitlines() if "reacher_seed1: failed" in x]
    assert "failed (exit 1)" in line and line.endswith(f"log {log1}")
    assert "DamagedRunError" in log1.read_text()
    # the point ran at the sweep's priority, not at the niceness 15 of Ray's workers
    assert f", niceness {os.nice(0)}: " in (point(tmp_path, 0) / "sweep.log").read_text()
    summary0 = point(tmp_path, 0) / "summary.json"
    assert json.loads(summary0.read_text())["real_steps_steps_2_3"] == 200
    table = (tmp_path / "summary_curriculum.md").read_text()
    assert "| reacher_seed1 | failed (exit 1) |" in table and "| mean |" in table

    # repaired, the sweep runs seed 1 alone: seed 0 is skipped, untouched
    stamp, log0 = summary0.stat().st_mtime_ns, (point(tmp_path, 0) / "sweep.log").read_text()
    for f in damaged.iterdir():
        f.unlink()
    damaged.rmdir()
    out = sweep(tmp_path)
    assert "2 grid points, 1 finished before (skipped), 1 to run" in out.stdout
    assert "1/1 reacher_seed1: done" in out.stdout
    assert summary0.stat().st_mtime_ns == stamp
    assert (point(tmp_path, 0) / "sweep.log").read_text() == log0
    table = (tmp_path / "summary_curriculum.md").read_text()
    assert "| reacher_seed0 | finished before (skipped) |" in table
    assert "| reacher_seed1 | done |" in table
    # every point finished: nothing to run, Ray is not even started
    out = sweep(tmp_path)
    assert "2 finished before (skipped), 0 to run" in out.stdout
    assert RAY_STARTED not in out.stdout


def recipes_running(run_dir: Path) -> list[int]:
    """The pids of processes whose command line names ``run_dir``."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if f"run_dir={run_dir}" in cmdline:
            pids.append(int(proc.name))
    return pids


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sweep_killed_mid_way_then_restarted_keeps_finished_points_and_resumes(tmp_path):
    # one point at a time, and a longer Step I, so that the kill falls inside seed 1's run
    longer = [*TINY, "collector.total_frames=800", "safeguard.rounds=1", "mixture.rounds=1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = command(tmp_path, "ray.num_cpus=1", overrides=longer)
    driver = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    first, second = point(tmp_path, 0), point(tmp_path, 1)
    # Ray runs either seed first: wait for one to finish and the other's Step I checkpoint
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and driver.poll() is None:
        finished = [p for p in (first, second) if (p / "summary.json").exists()]
        started = [p for p in (first, second) if (p / "step1_free" / "checkpoint.pt").exists()]
        if finished and any(p not in finished for p in started):
            break
        time.sleep(0.2)
    assert driver.poll() is None, "the sweep ended before it could be killed"
    assert finished and started, "no point finished, or none started after it, in time"
    (done,) = finished
    (interrupted,) = [p for p in (first, second) if p is not done]
    driver.send_signal(signal.SIGKILL)  # the sweep dies without any clean-up of its own
    driver.wait()
    # the interrupted recipe dies with its Ray worker: nothing keeps writing to its run dir
    deadline = time.monotonic() + 60
    while recipes_running(interrupted) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not recipes_running(interrupted)
    assert not (interrupted / "summary.json").exists()
    stamp = (done / "summary.json").stat().st_mtime_ns

    out = sweep(tmp_path, "ray.num_cpus=1", overrides=longer)
    assert "2 grid points, 1 finished before (skipped), 1 to run" in out.stdout
    assert f"1/1 {interrupted.name}: done" in out.stdout
    assert (done / "summary.json").stat().st_mtime_ns == stamp
    log = (interrupted / "sweep.log").read_text()
    assert log.count("\n=== ") == 2  # two attempts
    assert "[step1_free] resuming at" in log or "[step1_free] already done" in log
    s = json.loads((interrupted / "summary.json").read_text())
    assert s["step1"]["real_steps"] == 800 and s["step1"]["transitions"] == 800
