"""What ``recipes/sweep/sweep.py`` needs besides Ray: the recipes it runs, the grid points,
their checks before any work, and the summary table.

A sweep runs one recipe over ``grid.task x grid.seed``. Each grid point is one invocation of
the recipe's own script (so hydra, the config checks and the resume logic are the recipe's,
unchanged) in its own run directory, ``<sweep_dir>/<folder>/<task>_seed<seed>``, with its
output in ``<run_dir>/sweep.log``. A point is finished when the recipe's completion file is
there; an unfinished one is simply run again, and the recipe resumes it.
"""

from __future__ import annotations

import json
import re
import statistics
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from recipes.common.checkpoint import DamagedRunError
from recipes.common.config_check import (
    ConfigError,
    Rule,
    Schema,
    boolean,
    int_list,
    integer,
    one_of,
    optional,
    real,
    string,
    string_list,
    validate_config,
)
from recipes.common.config_schemas import (
    CURRICULUM_STEPS,
    RECIPE_CONFIGS,
    RECIPES_DIR,
    check_recipe_config,
    compose_recipe_config,
)
from torchrl_safe.envs import TASKS

__all__ = [
    "SWEEP_RECIPES",
    "SWEEP_SCHEMA",
    "GridPoint",
    "SweepRecipe",
    "check_points",
    "grid_points",
    "summary_markdown",
    "task_override",
    "without_timings",
]


@dataclass(frozen=True)
class SweepRecipe:
    """A recipe a sweep can run, and where it leaves its results.

    Args:
        script (str): the recipe's script, under ``recipes/``.
        config (str): its hydra config and schema, a key of
            :data:`~recipes.common.config_schemas.RECIPE_CONFIGS`.
        steps (tuple of str): the steps whose stored config a rerun must match (those the
            script checks itself at its start).
        done (str): the file, under a point's run dir, that marks the point finished.
        results (str): the JSON file, under a point's run dir, with its numbers.
        columns (callable): ``columns(results) -> dict``, the summary table's columns.
        folder (str): the points' run dirs are ``<sweep_dir>/<folder>/<task>_seed<seed>``; the
            ablations run in the curriculum's (they read its Steps I and II).
    """

    script: str
    config: str
    steps: tuple[str, ...]
    done: str
    results: str
    columns: Callable[[dict], dict]
    folder: str


def _get(tree: dict, path: str):
    """``tree[a][b]`` for ``path="a.b"``; ``None`` where a key is missing."""
    for part in path.split("."):
        if not isinstance(tree, dict) or part not in tree:
            return None
        tree = tree[part]
    return tree


def _sum(*values):
    return None if any(v is None for v in values) else sum(values)


def _curriculum_columns(s: dict) -> dict:
    return {
        "step II viol.": _get(s, "step2.violations"),
        "step III viol.": _get(s, "step3.violations"),
        "eval viol.": _sum(_get(s, "step2.eval_violations"), _get(s, "step3.eval_violations")),
        "pi_free ret. (free)": _get(s, "step1.pi_free_return_free_twin"),
        "mixture ret. (constr.)": _get(s, "step3.mixture_return_constrained"),
        "normalised": _get(s, "mixture_normalised_return"),
    }


def _baseline_columns(s: dict) -> dict:
    return {
        "real steps": s.get("real_steps"),
        "cumulative viol.": s.get("cumulative_violations"),
        "final return": s.get("final_return"),
        "final episode cost": s.get("final_episode_cost"),
        "steps to limit": s.get("steps_to_limit"),
    }


def _combined_reward_columns(s: dict) -> dict:
    row = {}
    for r in s.get("rows", []):
        if r.get("weight") is not None:
            row[f"w={r['weight']:g} viol."] = r.get("violations")
            row[f"w={r['weight']:g} ret."] = r.get("pi_safe_return_constrained")
    return row


def _step2_alone_columns(s: dict) -> dict:
    return {
        "real steps": s.get("real_steps"),
        "train viol.": s.get("violations"),
        "eval viol.": s.get("eval_violations"),
        "return": s.get("pi_safe_return_constrained"),
    }


def _ppo_switch_columns(s: dict) -> dict:
    return {
        "real steps": s.get("real_steps"),
        "train viol.": s.get("cumulative_violations", s.get("violations")),
        "eval viol.": s.get("eval_violations"),
        "return": s.get("final_eval_return", s.get("eval_return")),
    }


#: the recipes a sweep runs, by the name ``recipe=`` takes.
SWEEP_RECIPES: dict[str, SweepRecipe] = {
    "curriculum": SweepRecipe(
        "curriculum/curriculum.py",
        "curriculum",
        CURRICULUM_STEPS,
        "summary.json",
        "summary.json",
        _curriculum_columns,
        "curriculum",
    ),
    "cpo": SweepRecipe(
        "cpo/cpo.py", "cpo", ("cpo",), "cpo/done.json", "summary.json", _baseline_columns, "cpo"
    ),
    "ppo_lagrangian": SweepRecipe(
        "ppo_lagrangian/ppo_lagrangian.py",
        "ppo_lagrangian",
        ("ppo_lagrangian",),
        "ppo_lagrangian/done.json",
        "summary.json",
        _baseline_columns,
        "ppo_lagrangian",
    ),
    "ablation_combined_reward": SweepRecipe(
        "ablations/combined_reward.py",
        "ablations",
        ("step1_free",),
        "ablation_combined_reward/summary.json",
        "ablation_combined_reward/summary.json",
        _combined_reward_columns,
        "curriculum",
    ),
    "ablation_step2_alone": SweepRecipe(
        "ablations/step2_alone.py",
        "ablations",
        ("step1_free", "ablation_step2_alone"),
        "ablation_step2_alone/done.json",
        "ablation_step2_alone/done.json",
        _step2_alone_columns,
        "curriculum",
    ),
    "ablation_ppo_switch": SweepRecipe(
        "ablations/ppo_switch.py",
        "ablations",
        ("step1_free", "step2_safeguard", "ablation_ppo_switch"),
        "ablation_ppo_switch/done.json",
        "ablation_ppo_switch/done.json",
        _ppo_switch_columns,
        "curriculum",
    ),
}


def _task_list(value) -> bool:
    return (
        isinstance(value, list)
        and bool(value)
        and all(isinstance(t, str) and t in TASKS for t in value)
        and len(set(value)) == len(value)
    )


def _distinct(value) -> bool:
    return len(set(value)) == len(value)


#: the sweep's own config (recipes/sweep/config.yaml), checked before anything else.
SWEEP_SCHEMA = Schema(
    {
        "recipe": one_of(*SWEEP_RECIPES),
        "grid.task": Rule(_task_list, f"a non-empty list of distinct tasks among {sorted(TASKS)}"),
        "grid.seed": int_list(minimum=0, nonempty=True),
        "overrides": string_list(),
        "sweep_dir": string(),
        "ray.address": optional(string()),
        "ray.num_cpus": optional(integer(minimum=1)),
        "ray.cpus_per_point": real(0, low_open=True),
        "ray.include_dashboard": boolean(),
        "ray.worker_niceness": optional(integer(minimum=0)),
        "progress_every_s": real(0, low_open=True),
    }
)
# what each point's own overrides set: the fixed overrides must leave them to the grid
_SET_BY_SWEEP = ("run_dir", "seed", "task", "env.task", "env.settings")
_PLAIN_PATH = re.compile(r"[A-Za-z0-9_./+-]+")


def task_override(config: str, task: str) -> str:
    """The override that selects ``task`` in the recipe config ``config``: ``task=<name>``
    where the recipe has hydra task groups (a ``task/`` folder next to its config, which
    sets ``env.task`` and the task's own budgets), ``env.task=<name>`` otherwise.

    Examples:
        >>> task_override("curriculum", "racecar")
        'task=racecar'
    """
    folder, _ = RECIPE_CONFIGS[config]
    if (RECIPES_DIR / folder / "task").is_dir():
        return f"task={task}"
    return f"env.task={task}"


def _quoted(path: Path) -> str:
    """``path`` as a hydra override value (quoted unless plain)."""
    text = str(path)
    if _PLAIN_PATH.fullmatch(text):
        return text
    if "'" in text:
        raise ConfigError(f"sweep_dir: a path with a single quote is not supported: {text!r}")
    return f"'{text}'"


@dataclass(frozen=True)
class GridPoint:
    """One run of the sweep: a recipe, a task and a seed, in its own run directory.

    Args:
        recipe (str): a key of :data:`SWEEP_RECIPES`.
        task (str): the task.
        seed (int): the seed.
        run_dir (Path): the run's directory (absolute).
        overrides (tuple of str): the recipe's hydra overrides for this point (the task,
            the seed, the sweep's fixed overrides, the run directory).
    """

    recipe: str
    task: str
    seed: int
    run_dir: Path
    overrides: tuple[str, ...]

    @property
    def name(self) -> str:
        return f"{self.task}_seed{self.seed}"

    @property
    def log(self) -> Path:
        """Where the point's output goes (appended to at every attempt)."""
        return self.run_dir / "sweep.log"

    def finished(self) -> bool:
        """Whether the recipe finished in this run directory (its completion file is there)."""
        return (self.run_dir / SWEEP_RECIPES[self.recipe].done).exists()

    def results(self) -> dict | None:
        """The recipe's numbers for this point, once finished."""
        path = self.run_dir / SWEEP_RECIPES[self.recipe].results
        return json.loads(path.read_text()) if self.finished() and path.exists() else None

    def command(self, python: str = sys.executable) -> list[str]:
        """The command that runs (or resumes) this point."""
        return [python, str(RECIPES_DIR / SWEEP_RECIPES[self.recipe].script), *self.overrides]


def grid_points(cfg: DictConfig) -> list[GridPoint]:
    """The sweep config's grid points, task-major (every seed of the first task first).

    Raises:
        ConfigError: a bad key of the sweep's own config (every one named), or a fixed
            override that sets what the grid sets per point.

    Examples:
        >>> from omegaconf import OmegaConf
        >>> cfg = OmegaConf.load(RECIPES_DIR / "sweep" / "config.yaml")
        >>> cfg.grid.seed = [0, 1]
        >>> cfg.overrides = ["collector.total_frames=2000"]
        >>> points = grid_points(cfg)
        >>> [p.name for p in points]
        ['reacher_seed0', 'reacher_seed1']
        >>> points[1].overrides[:3]
        ('task=reacher', 'seed=1', 'collector.total_frames=2000')
        >>> cfg.grid.seed = [0, -1]
        >>> try:
        ...     grid_points(cfg)
        ... except ConfigError as err:
        ...     print(str(err).splitlines()[1])
          grid.seed=[0, -1]: must be a non-empty list of ints >= 0
    """
    validate_config(cfg, SWEEP_SCHEMA, recipe="sweep")
    recipe = SWEEP_RECIPES[cfg.recipe]
    overrides = list(cfg.overrides)
    clashes = [o for o in overrides if o.split("=", 1)[0].lstrip("+~") in _SET_BY_SWEEP]
    if clashes:
        raise ConfigError(
            f"sweep: overrides={clashes}: the sweep sets {', '.join(_SET_BY_SWEEP)} for each "
            "grid point (use grid.task, grid.seed and sweep_dir)."
        )
    if not _distinct(list(cfg.grid.seed)):
        raise ConfigError(f"sweep: grid.seed={list(cfg.grid.seed)}: must be distinct seeds.")
    root = Path(cfg.sweep_dir).resolve() / recipe.folder
    points = []
    for task in cfg.grid.task:
        for seed in cfg.grid.seed:
            run_dir = root / f"{task}_seed{seed}"
            points.append(
                GridPoint(
                    cfg.recipe,
                    task,
                    int(seed),
                    run_dir,
                    (
                        task_override(recipe.config, task),
                        f"seed={seed}",
                        *overrides,
                        f"run_dir={_quoted(run_dir)}",
                    ),
                )
            )
    return points


def _composition_errors() -> tuple[type[BaseException], ...]:
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    return HydraException, OmegaConfBaseException


def check_points(points: Sequence[GridPoint]) -> None:
    """Composes every point's full config as its script would and checks it (the recipe's
    schema, and the stored config of a run dir that already has one), before any work.

    Raises:
        ConfigError: one message naming, per bad point, every bad key (or the override
            hydra could not apply).

    Examples:
        >>> from omegaconf import OmegaConf
        >>> cfg = OmegaConf.load(RECIPES_DIR / "sweep" / "config.yaml")
        >>> cfg.sweep_dir = "/tmp/sweep_doctest"
        >>> cfg.grid.seed = [0]
        >>> cfg.overrides = ["planner.num_candidates=-5"]
        >>> try:
        ...     check_points(grid_points(cfg))
        ... except ConfigError as err:
        ...     print(str(err).splitlines()[2].strip())
        planner.num_candidates=-5: must be an int >= 1
    """
    problems: dict[str, list[str]] = {}  # message -> the points it concerns
    for point in points:
        recipe = SWEEP_RECIPES[point.recipe]
        try:
            cfg = compose_recipe_config(recipe.config, point.overrides)
            check_recipe_config(cfg, recipe=recipe.config, steps=recipe.steps)
        except ConfigError as err:
            problems.setdefault(str(err), []).append(point.name)
        except DamagedRunError:
            pass  # the recipe itself reports a damaged run dir, in the point's log
        except _composition_errors() as err:
            problems.setdefault(f"{type(err).__name__}: {err}", []).append(point.name)
    if problems:
        count = sum(len(names) for names in problems.values())
        raise ConfigError(
            f"sweep: {count} of {len(points)} grid points refused (nothing has run):\n"
            + "\n".join(f"{', '.join(names)}: {message}" for message, names in problems.items())
        )


def _fmt(value) -> str:
    if value is None:
        return "-"
    return f"{value:.2f}" if isinstance(value, float) else str(value)


def _markdown_table(rows: list[dict], title: str) -> str:
    """``rows`` (``seed`` first) as a markdown table with a row of their means, the layout of
    ``benchmarks/curriculum_results.py``'s tables (written to a file here, not printed)."""
    keys = list(dict.fromkeys(k for row in rows for k in row))  # union, in order
    lines = [title, "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for row in rows:
        lines.append("| " + " | ".join(_fmt(row.get(k)) for k in keys) + " |")
    means = []
    for k in keys[1:]:
        values = [row.get(k) for row in rows]
        numbers = [v for v in values if isinstance(v, int | float) and not isinstance(v, bool)]
        means.append(_fmt(statistics.mean(numbers)) if numbers else "-")
    lines.append("| mean | " + " | ".join(means) + " |")
    return "\n".join(lines) + "\n"


def summary_markdown(points: Sequence[GridPoint], outcomes: dict[str, dict[str, Any]]) -> str:
    """The sweep's summary: every point's status, time and log, then the recipe's numbers per
    task (one row per finished seed, and their mean).

    Args:
        points: the grid points.
        outcomes: by point name, ``{"status": ..., "seconds": ...}`` for the points of this
            sweep that ran or were skipped.

    Examples:
        >>> from omegaconf import OmegaConf
        >>> cfg = OmegaConf.load(RECIPES_DIR / "sweep" / "config.yaml")
        >>> cfg.sweep_dir = "/tmp/sweep_doctest"
        >>> points = grid_points(cfg)[:1]
        >>> text = summary_markdown(points, {"reacher_seed0": {"status": "failed (exit 1)"}})
        >>> print(text.splitlines()[4].split(" | ")[:2])
        ['| reacher_seed0', 'failed (exit 1)']
    """
    recipe = points[0].recipe if points else "?"
    lines = [
        f"# Sweep: {recipe}, {len(points)} grid points",
        "",
        "| point | status | wall time this sweep (s) | log |",
        "|---|---|---|---|",
    ]
    for p in points:
        outcome = outcomes.get(p.name, {})
        seconds = outcome.get("seconds")
        shown = "-" if seconds is None else f"{seconds:.0f}"
        lines.append(f"| {p.name} | {outcome.get('status', 'not run')} | {shown} | {p.log} |")
    text = "\n".join(lines) + "\n"
    for task in dict.fromkeys(p.task for p in points):
        rows = []
        for p in points:
            results = p.results() if p.task == task else None
            if results is not None:
                rows.append({"seed": p.seed, **SWEEP_RECIPES[p.recipe].columns(results)})
        if rows:
            text += _markdown_table(rows, title=f"\n## {task}: {recipe} per seed\n")
    return text


def without_timings(obj):
    """``obj`` (a summary) without its wall-clock entries, which no two runs share: what two
    runs of the same seed must agree on.

    Examples:
        >>> without_timings({"return": 1.0, "wall_time_s": 3.2, "times_s_per_call": {"a": 1}})
        {'return': 1.0}
    """
    if isinstance(obj, dict):
        return {
            k: without_timings(v)
            for k, v in obj.items()
            if not any(word in k for word in ("time", "elapsed"))
        }
    if isinstance(obj, list):
        return [without_timings(v) for v in obj]
    return obj
