"""The curriculum against CPO: thesis Figures 4.6, 4.7 and 4.8 from finished run dirs.

For every seed it reads the curriculum's run dir (``recipes/curriculum/curriculum.py``) and
each enabled baseline's (``recipes/cpo/cpo.py``, optionally
``recipes/ppo_lagrangian/ppo_lagrangian.py``). A run dir that is missing or unfinished is
produced first by running that recipe in a subprocess with the same task and seed (and the
configured extra overrides), unless ``run_missing=false``; a partly finished one resumes, as
the recipes do. Then it writes to ``out_dir``:

* ``fig4_6_return_violations.png``: task return and cumulative violations against real env
  steps, every method on the same axes (mean over seeds or one line per seed);
* ``fig4_8_sample_complexity.png``: real env steps per curriculum stage against the
  baselines' steps (and the steps until their episode cost stayed under the limit);
* ``fig4_7_curriculum_rewards.png``: the curriculum's own true rewards (Step I's curve, each
  DAgger round's return, the evaluations), with a close view of Steps II and III;
* ``comparison.json``: the numbers behind them, one row per run, also printed as a table.

A method whose ``results`` lists committed files (``docs/results/...``, one stem per seed:
``<stem>.json`` with the ``_step2_history.json`` / ``_step3_history.json`` or ``_curve.json``
beside it) is read from them instead, and nothing is run for it: the figures of
``docs/results.md`` are redrawn that way from what the repository holds.

Only training interactions count as real env steps, for every method (evaluation episodes do
not), and Step I of the curriculum runs in the constraint-free twin, where nothing violates.

    python recipes/compare/compare.py seeds=[0,1,2] [env.task=racecar]
    python recipes/compare/compare.py env.task=ant 'seeds=[0,1]' run_missing=false \
        'curriculum.results=[docs/results/A/curriculum_ant_s0,docs/results/B/curriculum_ant_s1]' \
        'baselines.cpo.results=[docs/results/A/cpo_ant_s0,docs/results/B/cpo_ant_s1]'
"""

from __future__ import annotations

import sys
from pathlib import Path

# the repository root, so that the shared recipe glue imports as recipes.common
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import subprocess
import time

import hydra
from omegaconf import DictConfig
from torchrl._utils import timeit

from recipes.common import write_json_atomic
from recipes.common.compare import (
    load_baseline_results,
    load_baseline_run,
    load_curriculum_results,
    load_curriculum_run,
    plot_curriculum_rewards,
    plot_return_and_violations,
    plot_stage_steps,
)
from recipes.common.config_schemas import check_recipe_config

ROOT = Path(__file__).resolve().parents[2]  # the scripts' paths are relative to the repo
CURRICULUM_STEPS = ("step1_free", "step2_safeguard", "step3_mixture")


def run_dir_for(template: str, seed: int, seeds, what: str) -> Path:
    if len(seeds) > 1 and "{seed}" not in template:
        raise ValueError(
            f"{what}.run_dir must contain '{{seed}}' when comparing several seeds, got "
            f"{template!r}: every seed would read the same run."
        )
    return Path(template.replace("{seed}", str(seed))).resolve()


def curriculum_finished(run_dir: Path) -> bool:
    needed = [run_dir / step / "done.json" for step in CURRICULUM_STEPS]
    needed += [run_dir / step / "dagger_history.json" for step in CURRICULUM_STEPS[1:]]
    return all(p.exists() for p in needed)


def baseline_finished(run_dir: Path) -> bool:
    return (run_dir / "summary.json").exists() and (run_dir / "curve.json").exists()


def ensure_run(cfg: DictConfig, spec: DictConfig, run_dir: Path, seed: int, finished) -> None:
    """Runs ``spec.script`` into ``run_dir`` unless ``finished(run_dir)`` already holds."""
    if finished(run_dir):
        return
    if not cfg.run_missing:
        raise FileNotFoundError(
            f"{spec.label}: no finished run in {run_dir} (seed {seed}); run "
            f"{spec.script} there or set run_missing=true."
        )
    cmd = [
        sys.executable,
        str(ROOT / spec.script),
        f'run_dir="{run_dir}"',
        f"seed={seed}",
        f"task={cfg.env.task}",  # the recipe's task group: env.task and its budgets
        f"resume={cfg.resume}",  # a changed config refuses there, unless forced here
        *spec.overrides,
    ]
    print(f"[compare] running {spec.label} (seed {seed}): {' '.join(cmd)}", flush=True)
    with timeit(f"run/{spec.label}"):
        done = subprocess.run(cmd, cwd=Path.cwd())
    if done.returncode != 0:
        raise RuntimeError(f"{spec.label} (seed {seed}) failed with exit code {done.returncode}.")
    if not finished(run_dir):
        raise RuntimeError(
            f"{spec.label} (seed {seed}) exited without finishing {run_dir} (an interruption "
            "such as debug.stop_after_frames?); run compare again to resume it."
        )


def check_results(results, seeds, what: str) -> None:
    """``results`` (committed stems, one per seed) must match ``seeds`` one to one."""
    if results is not None and len(results) != len(seeds):
        raise ValueError(
            f"{what}.results must list one committed run per seed ({len(seeds)} for "
            f"seeds={list(seeds)}), got {len(results)}: {list(results)}; or null to read "
            "run dirs."
        )


def load_method(cfg, spec, seed: int, index: int, seeds, *, curriculum: bool):
    """One method's run for one seed: its committed results where ``spec.results`` lists
    them (nothing runs then), otherwise its run dir, run first if missing."""
    if spec.results is not None:
        stem = spec.results[index]
        if curriculum:
            return load_curriculum_results(stem, seed=seed, method=spec.label)
        return load_baseline_results(stem, method=spec.label, seed=seed)
    run_dir = run_dir_for(spec.run_dir, seed, seeds, spec.label)
    if curriculum:
        ensure_run(cfg, spec, run_dir, seed, curriculum_finished)
        return load_curriculum_run(run_dir, seed=seed, method=spec.label)
    ensure_run(cfg, spec, run_dir, seed, baseline_finished)
    return load_baseline_run(run_dir, method=spec.label, seed=seed)


def row(run) -> dict:
    returns = [r for r in run.returns if r is not None]
    return {
        "method": run.method,
        "seed": run.seed,
        "real_steps": run.total_steps,
        "stage_steps": run.stage_steps,
        "cumulative_violations": run.total_violations,
        "final_return": returns[-1] if returns else None,
        "steps_to_limit": run.steps_to_limit,
    }


def print_table(rows: list[dict], task: str, out_dir: Path, seconds: float) -> None:
    def fmt(value, spec=""):
        return "-" if value is None else format(value, spec)

    print(f"\nCurriculum vs baselines on {task}, {out_dir}")
    header = f"{'method':<16}{'seed':>5}{'real steps':>12}{'violations':>12}"
    header += f"{'final return':>14}{'steps to limit':>16}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['method']:<16}{r['seed']:>5}{r['real_steps']:>12}"
            f"{fmt(r['cumulative_violations'], '.0f'):>12}{fmt(r['final_return'], '.2f'):>14}"
            f"{fmt(r['steps_to_limit']):>16}"
        )
    print(f"wall time of this invocation: {seconds:.0f} s")


def run(cfg: DictConfig) -> dict:
    check_recipe_config(cfg, recipe="compare")  # before any run or plot
    start = time.perf_counter()
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seeds = list(cfg.seeds)
    if not seeds:
        raise ValueError("seeds must list at least one seed, e.g. seeds=[0].")
    baselines = [b for b in cfg.baselines.values() if b.enabled]
    for what, spec in (("curriculum", cfg.curriculum), *((b.label, b) for b in baselines)):
        check_results(spec.results, seeds, what)
    runs = []
    for i, seed in enumerate(seeds):
        runs.append(load_method(cfg, cfg.curriculum, seed, i, seeds, curriculum=True))
        for spec in baselines:
            runs.append(load_method(cfg, spec, seed, i, seeds, curriculum=False))

    names = " vs ".join([cfg.curriculum.label, *(b.label for b in baselines)])
    with timeit("plots"):
        plot_return_and_violations(
            runs,
            out_dir / "fig4_6_return_violations.png",
            aggregate=cfg.aggregate,
            title=f"{cfg.env.task}: {names} (seeds {seeds})",
        )
        plot_stage_steps(
            runs,
            out_dir / "fig4_8_sample_complexity.png",
            title=f"{cfg.env.task}: real env steps per stage",
        )
        plot_curriculum_rewards(
            runs,
            out_dir / "fig4_7_curriculum_rewards.png",
            title=f"{cfg.env.task}: the curriculum's true rewards (seeds {seeds})",
        )
    rows = [row(r) for r in runs]
    write_json_atomic(out_dir / "comparison.json", rows)
    print_table(rows, cfg.env.task, out_dir, time.perf_counter() - start)
    return {"rows": rows, "out_dir": str(out_dir)}


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig):
    run(cfg)


if __name__ == "__main__":
    main()
