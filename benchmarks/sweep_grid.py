"""Wall time of a seed grid of the curriculum run one seed after another vs as one Ray sweep.

Serial: ``recipes/curriculum/curriculum.py`` once per seed, in turn (what one runs by hand).
Ray: ``recipes/sweep/sweep.py`` over the same seeds on a local Ray instance. Both start from
empty run directories under ``--out``, with the same overrides (``--overrides``: a reduced
budget by default, see docs/distributed.md), and the per-seed ``summary.json`` files of the
two are compared without their timings: they must be equal (a run is deterministic under its
seed). Prints the wall times, their ratio and the comparison. Run by hand:

    python benchmarks/sweep_grid.py --out /tmp/grid [--seeds 0 1 2] [--num-cpus 2]

The phases' wall times are kept in ``<out>/timings.json`` as they end; ``--ray-only`` times
the Ray sweep again against the serial phase already there (after removing ``<out>/ray``),
e.g. when something else ran on the machine during the first sweep.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recipes.common.sweep_utils import without_timings

ROOT = Path(__file__).resolve().parents[1]

#: the reduced Reacher budget docs/distributed.md reports (the full grid was not timed)
REDUCED = [
    "collector.total_frames=3000",
    "safeguard.rounds=1",
    "safeguard.steps_per_round=300",
    "mixture.rounds=1",
    "mixture.steps_per_round=300",
    "eval.episodes=2",
    "logger.backend=",
]


def timed(cmd: list[str], log: Path) -> float:
    start = time.perf_counter()
    with open(log, "w") as out:
        subprocess.run(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, check=True)
    return time.perf_counter() - start


def write_timings(out: Path, **seconds: float) -> None:
    """The phases' wall times so far, in ``<out>/timings.json`` (kept if the run is cut)."""
    (out / "timings.json").write_text(json.dumps(seconds, indent=1))


def run_serial(args, out: Path, python: str) -> float:
    """The recipe once per seed, in turn; returns the summed wall time."""
    serial = 0.0
    for seed in args.seeds:
        run_dir = out / "serial" / f"{args.task}_seed{seed}"
        cmd = [
            python,
            str(ROOT / "recipes" / "curriculum" / "curriculum.py"),
            f"task={args.task}",
            f"seed={seed}",
            f"run_dir={run_dir}",
            *args.overrides,
        ]
        run_dir.mkdir(parents=True)
        serial += timed(cmd, run_dir / "serial.log")
    return serial


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="an empty or new folder")
    parser.add_argument("--task", default="reacher")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--num-cpus", type=int, default=2, help="the local Ray instance's")
    parser.add_argument("--overrides", nargs="*", default=REDUCED)
    parser.add_argument(
        "--ray-only",
        action="store_true",
        help="keep the serial phase of an earlier run in --out (its timings.json and run "
        "dirs) and time the Ray sweep again, from an empty ray/ folder",
    )
    args = parser.parse_args(argv)
    out = args.out.resolve()
    python = sys.executable
    if args.ray_only:
        serial = json.loads((out / "timings.json").read_text())["serial"]
        if (out / "ray").exists():
            parser.error(f"--ray-only: remove {out / 'ray'} first (the points would resume)")
    else:
        if out.exists() and any(out.iterdir()):
            parser.error(f"--out {out} is not empty: the runs would resume instead of running")
        out.mkdir(parents=True, exist_ok=True)
        serial = run_serial(args, out, python)
    listed = ",".join(f"'{o}'" for o in args.overrides)
    cmd = [
        python,
        str(ROOT / "recipes" / "sweep" / "sweep.py"),
        f"sweep_dir={out / 'ray'}",
        f"grid.task=[{args.task}]",
        f"grid.seed=[{','.join(map(str, args.seeds))}]",
        f"ray.num_cpus={args.num_cpus}",
        f"overrides=[{listed}]",
    ]
    write_timings(out, serial=serial)
    ray = timed(cmd, out / "sweep_driver.log")
    write_timings(out, serial=serial, ray=ray)

    print(f"{args.task}, seeds {args.seeds}, overrides: {' '.join(args.overrides)}")
    print(f"{'run':<34}{'wall time (s)':>14}{'vs serial':>11}")
    print("-" * 59)
    print(f"{'serial (one seed after another)':<34}{serial:>14.0f}{1:>11.2f}")
    name = f"Ray sweep, {args.num_cpus} CPUs"
    print(f"{name:<34}{ray:>14.0f}{ray / serial:>11.2f}")
    for seed in args.seeds:
        a, b = (
            json.loads((out / mode / sub / f"{args.task}_seed{seed}" / "summary.json").read_text())
            for mode, sub in (("serial", ""), ("ray", "curriculum"))
        )
        same = without_timings(a) == without_timings(b)
        print(f"seed {seed}: summaries (timings excluded) {'equal' if same else 'DIFFER'}")


if __name__ == "__main__":
    main()
