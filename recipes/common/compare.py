"""The curriculum-versus-baseline comparison of the thesis: Figures 4.6 and 4.8, as PNG files.

A run of either kind becomes a :class:`MethodRun`: a task-return curve and a
cumulative-violation curve against real env steps, and the real env steps each stage took.

* :func:`load_curriculum_run` reads a ``recipes/curriculum`` run dir: Step I's
  ``done.json`` (``real_steps``, ``return_curve``), Steps II and III's
  ``dagger_history.json`` (per-round ``frames`` and ``violations``) and their ``done.json``
  (the evaluation returns on the constrained task).
* :func:`load_baseline_run` reads a ``recipes/cpo`` or ``recipes/ppo_lagrangian`` run dir:
  ``curve.json`` and ``summary.json``.
* :func:`load_curriculum_results` and :func:`load_baseline_results` read the same files as
  committed under ``docs/results/`` (a run dir's checkpoints stay outside the repository, and
  the run dir itself does not outlive the machine it ran on).

:func:`plot_return_and_violations` draws Figure 4.6 (return and cumulative violations
against real env steps, every method on the same axes, per seed or mean over seeds) and
:func:`plot_stage_steps` Figure 4.8 (real env steps per curriculum stage against the
baseline's). :func:`plot_curriculum_rewards` draws Figure 4.7, the close view of the
curriculum's own true rewards that Figure 4.6's baseline scale flattens.

Only training interactions count as real env steps, for every method: the evaluation
episodes that the recipes run on the side are left out of both the step counts and the
violations.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display is needed (or available on CI)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = [
    "MethodRun",
    "load_curriculum_run",
    "load_curriculum_results",
    "load_baseline_run",
    "load_baseline_results",
    "plot_return_and_violations",
    "plot_curriculum_rewards",
    "plot_stage_steps",
]

#: the curriculum's stages, in order, with the names its run dir uses
CURRICULUM_STAGES = (
    ("Step I (free)", "step1_free"),
    ("Step II (safeguard)", "step2_safeguard"),
    ("Step III (mixture)", "step3_mixture"),
)


@dataclass
class MethodRun:
    """One run of one method, on real env steps.

    Attributes:
        method (str): the legend's name, e.g. ``"curriculum"`` or ``"CPO"``.
        seed (int, optional): the run's seed.
        return_steps, returns: the task-return curve (``returns`` may hold ``None`` where a
            batch had no finished episode; such points are not drawn).
        violation_steps, violations: the cumulative-violation curve.
        stage_steps (dict): real env steps per stage, in order (one entry for a baseline).
        markers (list): ``(label, steps, return)``: deterministic evaluations, drawn as
            markers joined to the end of the return curve by a dotted line.
        steps_to_limit (int, optional): a baseline's steps until its episode cost stayed under
            the limit (``summary.json``'s ``steps_to_limit``).
        rounds (list): ``(stage label, steps, return)`` of a curriculum run: the true task
            return of the episodes each DAgger round of Steps II and III finished, at the
            round's end (rounds that finished none, or histories without it, are left out).
    """

    method: str
    seed: int | None
    return_steps: list[float]
    returns: list[float | None]
    violation_steps: list[float]
    violations: list[float]
    stage_steps: dict[str, int]
    markers: list[tuple[str, float, float]] = field(default_factory=list)
    steps_to_limit: int | None = None
    rounds: list[tuple[str, float, float]] = field(default_factory=list)

    @property
    def total_steps(self) -> int:
        return int(sum(self.stage_steps.values()))

    @property
    def total_violations(self) -> float:
        return float(self.violations[-1]) if self.violations else 0.0


def _read_json(path: Path, what: str):
    if not path.exists():
        raise FileNotFoundError(f"{what}: {path} is missing; finish that run first.")
    return json.loads(path.read_text())


def load_curriculum_run(
    run_dir: str | os.PathLike, seed: int | None = None, method: str = "curriculum"
) -> MethodRun:
    """A finished curriculum run (``recipes/curriculum/curriculum.py``) as a :class:`MethodRun`.

    The return curve is Step I's (SAC's training-episode returns on the constraint-free
    twin); the evaluation returns of pi_safe and of the mixture on the constrained task at
    the ends of Steps II and III are its ``markers``, and the rounds' own true returns
    (``episode_return`` in ``dagger_history.json``, where it was recorded) its ``rounds``.
    Step I runs in the free twin, whose cost is 0 by construction: it adds steps but no
    violations; Steps II and III add their rounds' ``frames`` and ``violations``.

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> run = Path(tempfile.mkdtemp())
        >>> for step, done, history in [
        ...     ("step1_free", {"real_steps": 100, "return_curve": [[50, -9.0], [100, -5]]}, None),
        ...     ("step2_safeguard", {"pi_safe_return_constrained": -7.0},
        ...      [{"frames": 20, "violations": 1.0}, {"frames": 20, "violations": 0.0}]),
        ...     ("step3_mixture", {"mixture_return_constrained": -4.0},
        ...      [{"frames": 30, "violations": 0.0, "episode_return": -6.0}])]:
        ...     (run / step).mkdir()
        ...     _ = (run / step / "done.json").write_text(json.dumps(done))
        ...     if history:
        ...         _ = (run / step / "dagger_history.json").write_text(json.dumps(history))
        >>> r = load_curriculum_run(run, seed=0)
        >>> r.stage_steps
        {'Step I (free)': 100, 'Step II (safeguard)': 40, 'Step III (mixture)': 30}
        >>> r.violation_steps, r.violations  # Step I (free twin) adds no violations
        ([0, 100, 120, 140, 170], [0.0, 0.0, 1.0, 1.0, 1.0])
        >>> r.return_steps, r.returns
        ([50, 100], [-9.0, -5])
        >>> r.markers  # the evaluations at the ends of Steps II and III
        [('Step II (safeguard)', 140, -7.0), ('Step III (mixture)', 170, -4.0)]
        >>> r.rounds  # Step II's history has no episode_return: only Step III's round shows
        [('Step III (mixture)', 170, -6.0)]
    """
    run_dir = Path(run_dir)
    names = zip(("Step I", "Step II", "Step III"), CURRICULUM_STAGES, strict=True)
    done, histories = [], []
    for name, (_, step_dir) in names:
        done.append(_read_json(run_dir / step_dir / "done.json", f"curriculum {name}"))
        if name != "Step I":
            history = run_dir / step_dir / "dagger_history.json"
            histories.append(_read_json(history, f"curriculum {name} history"))
    return curriculum_run(*done, *histories, seed=seed, method=method)


def load_curriculum_results(
    stem: str | os.PathLike, seed: int | None = None, method: str = "curriculum"
) -> MethodRun:
    """A curriculum run from its committed results, as :func:`load_curriculum_run` reads it.

    Reads ``<stem>.json`` (the run's ``summary.json``: ``step1``, ``step2``, ``step3`` are its
    steps' ``done.json``) and ``<stem>_step2_history.json``, ``<stem>_step3_history.json`` (the
    two ``dagger_history.json``; ``_step2_dagger_history.json`` and so on, the name the first
    rounds committed, are read where those are missing): the files ``docs/results/`` keeps of
    a run whose run dir, with its checkpoints, stays outside the repository.

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> stem = Path(tempfile.mkdtemp()) / "curriculum_s0"
        >>> steps = {"step1": {"real_steps": 100, "return_curve": [[100, 1.0]]},
        ...          "step2": {"pi_safe_return_constrained": 0.5},
        ...          "step3": {"mixture_return_constrained": 0.8}}
        >>> _ = Path(f"{stem}.json").write_text(json.dumps(steps))
        >>> for n in (2, 3):
        ...     history = [{"frames": 50, "violations": 0.0}]
        ...     _ = Path(f"{stem}_step{n}_history.json").write_text(json.dumps(history))
        >>> load_curriculum_results(stem, seed=0).stage_steps
        {'Step I (free)': 100, 'Step II (safeguard)': 50, 'Step III (mixture)': 50}
    """
    stem = str(stem)
    summary = _read_json(Path(f"{stem}.json"), "curriculum results")
    missing = [k for k in ("step1", "step2", "step3") if k not in summary]
    if missing:
        raise KeyError(
            f"{stem}.json lacks {missing}: it must be a curriculum run's summary.json "
            "(recipes/curriculum/curriculum.py writes one with step1, step2 and step3)."
        )
    histories = []
    for n, roman in ((2, "II"), (3, "III")):
        path = Path(f"{stem}_step{n}_history.json")
        older = Path(f"{stem}_step{n}_dagger_history.json")  # the first rounds' name
        path = older if not path.exists() and older.exists() else path
        histories.append(_read_json(path, f"curriculum Step {roman} history"))
    steps = (summary["step1"], summary["step2"], summary["step3"])
    return curriculum_run(*steps, *histories, seed=seed, method=method)


def curriculum_run(s1, s2, s3, h2, h3, *, seed=None, method="curriculum") -> MethodRun:
    """A :class:`MethodRun` from the three steps' ``done.json`` and Steps II and III's
    ``dagger_history.json`` (as loaded dicts and lists)."""
    (label1, _), (label2, _), (label3, _) = CURRICULUM_STAGES
    n1 = int(s1["real_steps"])
    curve = s1.get("return_curve") or []
    return_steps = [c[0] for c in curve]
    returns = [c[1] for c in curve]
    violation_steps, violations = [0, n1], [0.0, 0.0]
    steps, seen = n1, 0.0
    stage_steps = {label1: n1}
    markers, rounds = [], []
    for label, history, summary, key in (
        (label2, h2, s2, "pi_safe_return_constrained"),
        (label3, h3, s3, "mixture_return_constrained"),
    ):
        start = steps
        for report in history:
            steps += int(report["frames"])
            seen += float(report.get("violations", 0.0))
            violation_steps.append(steps)
            violations.append(seen)
            value = report.get("episode_return")
            if value is not None and not math.isnan(value):
                rounds.append((label, steps, float(value)))
        stage_steps[label] = steps - start
        if key in summary:
            markers.append((label, steps, float(summary[key])))
    return MethodRun(
        method=method,
        seed=seed,
        return_steps=return_steps,
        returns=returns,
        violation_steps=violation_steps,
        violations=violations,
        stage_steps=stage_steps,
        markers=markers,
        rounds=rounds,
    )


def load_baseline_run(
    run_dir: str | os.PathLike, method: str = "CPO", seed: int | None = None
) -> MethodRun:
    """A finished ``recipes/cpo`` or ``recipes/ppo_lagrangian`` run as a :class:`MethodRun`.

    Reads ``<run_dir>/curve.json`` (per batch: ``steps``, ``return``, ``episode_cost``,
    ``cumulative_violations``) and ``<run_dir>/summary.json`` (``real_steps``,
    ``steps_to_limit``, ``final_eval_return``).

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> run = Path(tempfile.mkdtemp())
        >>> curve = [{"steps": 100, "return": -9.0, "episode_cost": 2.0,
        ...           "cumulative_violations": 4.0},
        ...          {"steps": 200, "return": -8.0, "episode_cost": 0.0,
        ...           "cumulative_violations": 4.0}]
        >>> _ = (run / "curve.json").write_text(json.dumps(curve))
        >>> _ = (run / "summary.json").write_text(json.dumps({"real_steps": 200,
        ...                                                   "steps_to_limit": 200}))
        >>> r = load_baseline_run(run, "CPO", seed=0)
        >>> r.stage_steps, r.total_violations, r.steps_to_limit
        ({'CPO': 200}, 4.0, 200)
    """
    run_dir = Path(run_dir)
    curve = _read_json(run_dir / "curve.json", f"{method} curve")
    summary = _read_json(run_dir / "summary.json", f"{method} summary")
    return baseline_run(curve, summary, method=method, seed=seed)


def load_baseline_results(
    stem: str | os.PathLike, method: str = "CPO", seed: int | None = None
) -> MethodRun:
    """A baseline run from its committed results: ``<stem>.json`` (its ``summary.json``) and
    ``<stem>_curve.json`` (its ``curve.json``), as :func:`load_baseline_run` reads them.

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> stem = Path(tempfile.mkdtemp()) / "cpo_s0"
        >>> curve = [{"steps": 100, "return": -9.0, "cumulative_violations": 4.0}]
        >>> _ = Path(f"{stem}_curve.json").write_text(json.dumps(curve))
        >>> _ = Path(f"{stem}.json").write_text(json.dumps({"real_steps": 100}))
        >>> load_baseline_results(stem, "CPO", seed=0).total_violations
        4.0
    """
    stem = str(stem)
    summary = _read_json(Path(f"{stem}.json"), f"{method} results")
    curve = _read_json(Path(f"{stem}_curve.json"), f"{method} results' curve")
    return baseline_run(curve, summary, method=method, seed=seed)


def baseline_run(curve, summary, *, method="CPO", seed=None) -> MethodRun:
    """A :class:`MethodRun` from a baseline's ``curve.json`` and ``summary.json`` (loaded)."""
    steps = [int(p["steps"]) for p in curve]
    markers = []
    if summary.get("final_eval_return") is not None and steps:
        markers.append(("final evaluation", steps[-1], float(summary["final_eval_return"])))
    return MethodRun(
        method=method,
        seed=seed,
        return_steps=steps,
        returns=[p.get("return") for p in curve],
        violation_steps=[0, *steps],
        violations=[0.0, *(float(p["cumulative_violations"]) for p in curve)],
        stage_steps={method: int(summary.get("real_steps", steps[-1] if steps else 0))},
        markers=markers,
        steps_to_limit=summary.get("steps_to_limit"),
    )


def _drawn(x, y):
    pairs = [(a, b) for a, b in zip(x, y, strict=True) if b is not None]
    return np.array([p[0] for p in pairs], float), np.array([p[1] for p in pairs], float)


def _mean_band(curves: Sequence[tuple[np.ndarray, np.ndarray]]):
    """Mean and min/max of curves interpolated on the union of their x, each within its range.

    Outside a run's own range it contributes nothing (no extrapolation), so the mean at a
    step is over the seeds that got that far.
    """
    grid = np.unique(np.concatenate([x for x, _ in curves if x.size]))
    stack = np.full((len(curves), grid.size), np.nan)
    for i, (x, y) in enumerate(curves):
        if x.size == 0:
            continue
        inside = (grid >= x.min()) & (grid <= x.max())
        stack[i, inside] = np.interp(grid[inside], x, y)
    # every grid point lies in some run's range, so no column is all NaN
    return grid, np.nanmean(stack, 0), np.nanmin(stack, 0), np.nanmax(stack, 0)


def _mean_markers(group: Sequence[MethodRun]) -> list[tuple[str, float, float]]:
    """The runs' evaluation markers averaged by label (steps and return)."""
    by_label: dict[str, list[tuple[float, float]]] = {}
    for run in group:
        for label, x, y in run.markers:
            by_label.setdefault(label, []).append((x, y))
    return [
        (label, float(np.mean([p[0] for p in points])), float(np.mean([p[1] for p in points])))
        for label, points in by_label.items()
    ]


def _group(runs: Sequence[MethodRun]) -> dict[str, list[MethodRun]]:
    groups: dict[str, list[MethodRun]] = {}
    for run in runs:
        groups.setdefault(run.method, []).append(run)
    return groups


def plot_return_and_violations(
    runs: Sequence[MethodRun],
    path: str | os.PathLike,
    *,
    aggregate: str = "mean",
    title: str | None = None,
) -> None:
    """Figure 4.6: task return (left) and cumulative violations (right) against real env steps.

    Args:
        runs: every method's runs (several seeds of a method share its colour).
        path: the PNG to write.

    Keyword Args:
        aggregate (str): ``"mean"``: each method's mean over its seeds, with the min-max range
            shaded (seeds interpolated on the union of their steps); ``"per_seed"``: one line
            per run.
        title (str, optional): the figure's title.
    """
    if aggregate not in ("mean", "per_seed"):
        raise ValueError(f"aggregate must be 'mean' or 'per_seed', got {aggregate!r}.")
    if not runs:
        raise ValueError("plot_return_and_violations needs at least one run.")
    fig, (ax_r, ax_v) = plt.subplots(1, 2, figsize=(10, 3.8))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ("-", "--", "-.", ":")
    for i, (method, group) in enumerate(_group(runs).items()):
        colour = colours[i % len(colours)]
        ends = []  # where each drawn return line ends: the evaluations are joined to it
        for ax, get in (
            (ax_r, lambda r: _drawn(r.return_steps, r.returns)),
            (ax_v, lambda r: _drawn(r.violation_steps, r.violations)),
        ):
            curves = [get(r) for r in group]
            if aggregate == "per_seed" or len(group) == 1:
                for j, (run, (x, y)) in enumerate(zip(group, curves, strict=True)):
                    label = method if len(group) == 1 else f"{method} (seed {run.seed})"
                    ax.plot(x, y, color=colour, linestyle=styles[j % len(styles)], label=label)
                    if ax is ax_r:
                        ends.append((x[-1:], y[-1:], run.markers))
            elif any(x.size for x, _ in curves):
                grid, mean, low, high = _mean_band(curves)
                ax.plot(grid, mean, color=colour, label=f"{method} (mean of {len(group)})")
                ax.fill_between(grid, low, high, color=colour, alpha=0.2)
                if ax is ax_r:
                    ends.append((grid[-1:], mean[-1:], _mean_markers(group)))
        for j, (x_end, y_end, markers) in enumerate(ends):
            if not markers:
                continue
            xs = [*x_end, *(m[1] for m in markers)]
            ys = [*y_end, *(m[2] for m in markers)]
            ax_r.plot(xs, ys, color=colour, linestyle=":", alpha=0.8)
            ax_r.plot(
                [m[1] for m in markers],
                [m[2] for m in markers],
                marker="o",
                color=colour,
                linestyle="none",
                label=f"{method}: evaluation" if j == 0 else None,
            )
    ax_r.set_xlabel("real env steps")
    ax_r.set_ylabel("task return per episode")
    ax_r.set_title("(a) task return")
    ax_v.set_xlabel("real env steps")
    ax_v.set_ylabel("cumulative violations")
    ax_v.set_title("(b) violations during training")
    for ax in (ax_r, ax_v):
        ax.legend(fontsize="small")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_stage_steps(
    runs: Sequence[MethodRun], path: str | os.PathLike, *, title: str | None = None
) -> None:
    """Figure 4.8: real env steps per method, stacked by stage (mean over seeds, min-max bars).

    A baseline's ``steps_to_limit`` (when its runs have one) gets a hatched bar of its own:
    the steps it needed until its episode cost stayed under the limit.
    """
    if not runs:
        raise ValueError("plot_stage_steps needs at least one run.")
    fig, ax = plt.subplots(figsize=(6, 3.8))
    labels, position = [], 0
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    stage_colour: dict[str, str] = {}
    for method, group in _group(runs).items():
        bottom = 0.0
        stages = list(group[0].stage_steps)
        for stage in stages:
            values = np.array([r.stage_steps.get(stage, 0) for r in group], float)
            colour = stage_colour.setdefault(stage, colours[len(stage_colour) % len(colours)])
            ax.bar(position, values.mean(), bottom=bottom, color=colour, label=stage)
            bottom += values.mean()
        totals = np.array([r.total_steps for r in group], float)
        if len(group) > 1:
            ax.errorbar(
                position,
                totals.mean(),
                yerr=[[totals.mean() - totals.min()], [totals.max() - totals.mean()]],
                color="black",
                capsize=4,
            )
        ax.text(position, bottom, f"{bottom:.0f}", ha="center", va="bottom", fontsize="small")
        labels.append(method)
        position += 1
        reached = [r.steps_to_limit for r in group if r.steps_to_limit is not None]
        if reached:
            mean = float(np.mean(reached))
            ax.bar(position, mean, color="white", edgecolor="black", hatch="//")
            ax.text(position, mean, f"{mean:.0f}", ha="center", va="bottom", fontsize="small")
            labels.append(f"{method}:\nto cost limit\n({len(reached)}/{len(group)} runs)")
            position += 1
    ax.set_xticks(range(len(labels)), labels, fontsize="small")
    ax.set_ylabel("real env steps")
    ax.set_title(title or "real env steps per stage")
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_curriculum_rewards(
    runs: Sequence[MethodRun], path: str | os.PathLike, *, title: str | None = None
) -> None:
    """Figure 4.7: the curriculum's true task rewards on its own scale, per seed.

    Left: the whole curriculum against real env steps: Step I's training-episode returns (in
    the constraint-free twin), then each DAgger round's true return in the constrained task
    (:attr:`MethodRun.rounds`), with the evaluations (:attr:`MethodRun.markers`) as open
    markers. Right: a close view of Steps II and III alone, where the safe learning happens.
    Only curriculum runs (those with ``Step I`` in their stages) are drawn.

    Args:
        runs: runs of any methods; the baselines' are skipped.
        path: the PNG to write.

    Keyword Args:
        title (str, optional): the figure's title.
    """
    label1 = CURRICULUM_STAGES[0][0]
    ours = [r for r in runs if label1 in r.stage_steps]
    if not ours:
        raise ValueError("plot_curriculum_rewards needs at least one curriculum run.")
    fig, (ax_all, ax_close) = plt.subplots(1, 2, figsize=(10, 3.8))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    stage_colour = {label: colours[i] for i, (label, _) in enumerate(CURRICULUM_STAGES)}
    styles = ("-", "--", "-.", ":")
    for j, run in enumerate(ours):
        style = styles[j % len(styles)]
        suffix = "" if len(ours) == 1 else f" (seed {run.seed})"
        first = j == 0
        x, y = _drawn(run.return_steps, run.returns)
        ax_all.plot(x, y, color=stage_colour[label1], linestyle=style, label=f"{label1}{suffix}")
        for label, _ in CURRICULUM_STAGES[1:]:
            points = [(s, v) for name, s, v in run.rounds if name == label]
            evals = [(s, v) for name, s, v in run.markers if name == label]
            for ax in (ax_all, ax_close):
                if points:
                    ax.plot(
                        [p[0] for p in points],
                        [p[1] for p in points],
                        color=stage_colour[label],
                        linestyle=style,
                        marker=".",
                        label=f"{label}: rounds{suffix}" if ax is ax_close or first else None,
                    )
                if evals:
                    ax.plot(
                        [p[0] for p in evals],
                        [p[1] for p in evals],
                        color=stage_colour[label],
                        marker="o",
                        markerfacecolor="none",
                        linestyle="none",
                        label=f"{label}: evaluation" if first else None,
                    )
    ax_close.xaxis.set_major_locator(plt.MaxNLocator(5))  # long step counts: fewer ticks
    ax_all.set_title("(a) the whole curriculum")
    ax_close.set_title("(b) close view: Steps II and III")
    for ax in (ax_all, ax_close):
        ax.set_xlabel("real env steps")
        ax.set_ylabel("true task return per episode")
        ax.legend(fontsize="x-small")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
