"""A recipe over a grid of tasks x seeds, each grid point a Ray task; resumable.

Every grid point runs the recipe's own script in a subprocess, in its own run directory
``<sweep_dir>/<folder>/<task>_seed<seed>``, with its output appended to ``<run_dir>/sweep.log``:
hydra, the config checks and the crash-safe resume are the recipe's own. Before Ray starts,
every point's full config is composed and checked, so a bad override fails here, naming the
key. Finished points are skipped; the others run (an interrupted one resumes: the recipes do);
a failed point is reported with its log and the others go on. As points finish a line says so;
at the end the summary table goes to ``<sweep_dir>/summary_<recipe>.md`` and to the screen, and
the exit status is 1 if any point failed.

    python recipes/sweep/sweep.py recipe=curriculum "grid.task=[reacher,racecar]" \\
        "grid.seed=[0,1,2]" "overrides=['collector.total_frames=3000']"
    python recipes/sweep/sweep.py ... ray.address=auto      # on a running Ray cluster

See docs/distributed.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

# the repository root, so that the shared recipe glue imports as recipes.common
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import ctypes
import datetime
import fcntl
import os
import shlex
import signal
import socket
import subprocess
import time

import hydra
from omegaconf import DictConfig

from recipes.common.checkpoint import write_text_atomic
from recipes.common.sweep_utils import (
    GridPoint,
    check_points,
    grid_points,
    summary_markdown,
)


def run_point(command: list[str], cwd: str, log: str, threads: int) -> dict:
    """Runs one grid point's command (in a Ray worker), its output appended to ``log``.

    Defined in the script, so that Ray ships it by value: a worker needs nothing of this
    repository importable to run it. The recipe is killed with its worker (``PR_SET_PDEATHSIG``
    on Linux; Ray runs a task on its worker's main thread, which lives as long as the worker):
    a sweep that is stopped leaves no recipe writing to its run dir.
    """

    def die_with_parent():  # in the child, before exec
        if sys.platform.startswith("linux"):
            ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG

    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONUNBUFFERED": "1"}
    start = time.perf_counter()
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as out:
        stamp = datetime.datetime.now().isoformat(timespec="seconds")
        host, nice = socket.gethostname(), os.nice(0)
        out.write(f"\n=== {stamp} on {host}, niceness {nice}: {shlex.join(command)}\n")
        out.flush()
        proc = subprocess.run(
            command,
            cwd=cwd,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            preexec_fn=die_with_parent,
        )
    return {"returncode": proc.returncode, "seconds": time.perf_counter() - start}


def lock_sweep(cfg: DictConfig):
    """An exclusive lock on this sweep (released when the process ends, even killed): two
    sweeps of one recipe in one ``sweep_dir`` would run the same points twice at once."""
    path = Path(cfg.sweep_dir) / f".{cfg.recipe}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    handle = open(path, "w")  # kept open for the lock's lifetime
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise SystemExit(
            f"[sweep] another sweep of {cfg.recipe} runs in {cfg.sweep_dir} ({path} is locked)"
        ) from None
    return handle


def start_ray(cfg: DictConfig):
    try:
        import ray
    except ImportError:
        raise SystemExit(
            "[sweep] Ray is not installed: pip install -e '.[distributed]' (or pip install ray)"
        ) from None
    if cfg.ray.address:
        ray.init(address=cfg.ray.address)
    else:
        ray.init(num_cpus=cfg.ray.num_cpus, include_dashboard=cfg.ray.include_dashboard)
    cpus = ray.cluster_resources().get("CPU", 0)
    where = cfg.ray.address or "a local Ray instance"
    print(f"[sweep] Ray: {where}, {cpus:g} CPUs, {cfg.ray.cpus_per_point:g} per point")
    return ray


def run_grid(ray, cfg: DictConfig, todo: list[GridPoint]) -> dict[str, dict]:
    """Runs ``todo`` as Ray tasks; prints a line as each finishes; returns the outcomes."""
    root = str(Path(__file__).resolve().parents[2])
    threads = max(1, int(cfg.ray.cpus_per_point))
    options = {"num_cpus": cfg.ray.cpus_per_point, "max_retries": 0}
    if cfg.ray.worker_niceness is not None:
        # Ray starts its workers at niceness 15, below every other job of the machine: the
        # worker_niceness setting through the task's runtime env (as Ray's job supervisor
        # sets it for itself) keeps a point at the driver's priority
        options["runtime_env"] = {"env_vars": {"RAY_worker_niceness": str(cfg.ray.worker_niceness)}}
    task = ray.remote(**options)(run_point)
    pending = {task.remote(p.command(), root, str(p.log), threads): p for p in todo}
    outcomes, started, done = {}, time.perf_counter(), 0
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=cfg.progress_every_s)
        if not ready:
            names = ", ".join(p.name for p in pending.values())
            minutes = (time.perf_counter() - started) / 60
            left = f"{len(pending)} point{'s' if len(pending) > 1 else ''} left"
            print(f"[sweep] {minutes:.0f} min: {left} ({names})", flush=True)
            continue
        point = pending.pop(ready[0])
        done += 1
        try:
            result = ray.get(ready[0])
        except Exception as err:  # the Ray task itself failed (a worker lost, ...)
            result = {"returncode": None, "seconds": None, "error": f"{type(err).__name__}"}
        if result["returncode"] == 0 and point.finished():
            status = "done"
        elif result["returncode"] == 0:  # e.g. debug.stop_after_frames: not finished yet
            status = "stopped before the end"
        elif result["returncode"] is None:
            status = f"failed (Ray: {result['error']})"
        else:
            status = f"failed (exit {result['returncode']})"
        outcomes[point.name] = {"status": status, "seconds": result["seconds"]}
        took = "" if result["seconds"] is None else f" in {result['seconds']:.0f} s"
        line = f"[sweep] {done}/{len(todo)} {point.name}: {status}{took}, log {point.log}"
        print(line, flush=True)
    return outcomes


def run(cfg: DictConfig) -> int:
    # every point's whole config before Ray starts: a bad override stops here, named
    points = grid_points(cfg)
    check_points(points)
    lock = lock_sweep(cfg)
    outcomes = {p.name: {"status": "finished before (skipped)"} for p in points if p.finished()}
    todo = [p for p in points if p.name not in outcomes]
    print(
        f"[sweep] {cfg.recipe}: {len(points)} grid points, {len(outcomes)} finished before "
        f"(skipped), {len(todo)} to run"
    )
    if todo:
        ray = start_ray(cfg)
        try:
            outcomes.update(run_grid(ray, cfg, todo))
        finally:
            ray.shutdown()
    text = summary_markdown(points, outcomes)
    path = Path(cfg.sweep_dir) / f"summary_{cfg.recipe}.md"
    write_text_atomic(path, text)
    print(f"\n{text}\n[sweep] summary written to {path}")
    lock.close()
    failed = [p for p in points if outcomes[p.name]["status"].startswith("failed")]
    for p in failed:
        print(f"[sweep] FAILED: {p.name}, see {p.log}")
    return 1 if failed else 0


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig):
    status = run(cfg)
    if status:
        raise SystemExit(status)


if __name__ == "__main__":
    main()
