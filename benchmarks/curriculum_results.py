"""Tables of the curriculum's and the baselines' results over seeds, from run dirs or commits.

Prints the numbers that ``docs/results.md`` quotes: per seed and their mean, for the curriculum
(violations and real steps of Steps II and III, returns, the normalised return) and for the
constrained-RL baselines (cumulative violations, final return and cost, steps to the limit).
Run the jobs first, e.g. for seed s:

    python recipes/curriculum/curriculum.py seed=s run_dir=RUNS/reacher_s{s}
    python recipes/cpo/cpo.py seed=s run_dir=RUNS/cpo_s{s} collector.total_frames=100000

and the ablations (``recipes/ablations/*.py run_dir=RUNS/reacher_s{s} seed=s``), then
``python benchmarks/curriculum_results.py --runs RUNS --seeds 0 1 2``.

``--results DIR [DIR ...]`` reads the same numbers from the files committed under
``docs/results/`` instead (run dirs do not outlive the machine they ran on):
``curriculum_<task>_s<seed>.json`` (a run's ``summary.json``), ``cpo_<task>_s<seed>.json``,
``ppol_<task>_s<seed>.json`` and ``ablation_<name>_<task>_s<seed>.json``; on Reacher also
without ``_<task>`` (``cpo_s0.json``), the first rounds' names. Where several of the
directories hold a file, the last one listed wins, so list the rounds oldest first:

    python benchmarks/curriculum_results.py --tasks ant --seeds 0 1 2 \
        --results docs/results/tasks_round3 docs/results/tasks_round5 docs/results/tasks_round6
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def mean(values):
    values = [v for v in values if v is not None]
    return statistics.mean(values) if values else None


def fmt(value, digits=2):
    if value is None:
        return "-"
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def print_table(rows: list[dict], title: str | None = None) -> None:
    """A markdown table of ``rows`` (one per seed, ``seed`` first) and a row of their means."""
    if not rows:
        return
    if title is not None:
        print(title)
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for row in rows:
        print("| " + " | ".join(fmt(row[k]) for k in keys) + " |")
    print("| mean | " + " | ".join(fmt(mean([r[k] for r in rows])) for k in keys[1:]) + " |")


#: a run dir's file for each kind of result: (the run dir's prefix, the file in it); the
#: ablations' files sit in the curriculum run dir they started from
RUN_DIR_FILES = {
    "curriculum": ("{task}", "summary.json"),
    "cpo": ("cpo_{task}", "summary.json"),
    "ppol": ("ppol_{task}", "summary.json"),
    "ablation_combined_reward": ("{task}", "ablation_combined_reward/summary.json"),
    "ablation_step2_alone": ("{task}", "ablation_step2_alone/done.json"),
    "ablation_ppo_switch": ("{task}", "ablation_ppo_switch/done.json"),
}


class RunDirs:
    """Results read from run dirs ``<runs>/<prefix>_s<seed>/`` (Reacher's baselines:
    ``cpo_s<seed>``, the other tasks' ``cpo_<task>_s<seed>``)."""

    def __init__(self, runs: Path):
        self.runs = runs

    def get(self, kind: str, task: str, seed: int) -> dict | None:
        prefix, name = RUN_DIR_FILES[kind]
        prefix = prefix.format(task=task)
        if task == "reacher" and kind in ("cpo", "ppol"):
            prefix = kind
        return load(self.runs / f"{prefix}_s{seed}" / name)


class Committed:
    """Results read from committed files ``<dir>/<kind>_<task>_s<seed>.json`` (Reacher also
    ``<kind>_s<seed>.json``); the last of ``dirs`` that holds a file wins."""

    def __init__(self, dirs):
        self.dirs = list(dirs)
        missing = [str(d) for d in self.dirs if not Path(d).is_dir()]
        if missing:
            raise SystemExit(f"--results: no such directory: {', '.join(missing)}")

    def get(self, kind: str, task: str, seed: int) -> dict | None:
        names = [f"{kind}_{task}_s{seed}.json"]
        if task == "reacher":
            names.append(f"{kind}_s{seed}.json")
        found = None
        for folder in self.dirs:
            for name in names:
                if (Path(folder) / name).exists():
                    found = Path(folder) / name
                    break
        return load(found) if found is not None else None


def summaries(source, seeds, kind: str, task: str, label: str):
    """``(seed, summary)`` of each seed whose result ``source`` holds; says which have none."""
    for seed in seeds:
        s = source.get(kind, task, seed)
        if s is None:
            print(f"(no {label} summary for seed {seed})")
            continue
        yield seed, s


def task_columns(s1: dict, s2: dict, s3: dict) -> dict:
    """The task's own measures (Racecar: goal reached, Ant: x displacement), if recorded."""
    columns = {}
    for name, summary, key in (
        ("pi_free (free)", s1, "pi_free_metrics_free_twin"),
        ("pi_safe", s2, "pi_safe_metrics_constrained"),
        ("mixture", s3, "mixture_metrics_constrained"),
        ("shielded", s3, "shielded_mixture_metrics_constrained"),
    ):
        for measure, value in (summary.get(key) or {}).items():
            columns[f"{name} {measure}"] = value
    return columns


def curriculum_table(source, seeds, task: str = "reacher") -> None:
    rows = []
    for seed, s in summaries(source, seeds, "curriculum", task, "curriculum"):
        s1, s2, s3 = s["step1"], s["step2"], s["step3"]
        rows.append(
            {
                "seed": seed,
                "step I steps": s1["real_steps"],
                "step II steps": s2["real_steps"],
                "step II viol.": s2["violations"],
                "step III steps": s3["real_steps"],
                "step III viol.": s3["violations"],
                "eval steps": s2["eval_steps"] + s3["eval_steps"],
                "eval viol.": s2["eval_violations"] + s3["eval_violations"],
                "pi_free ret. (free)": s1["pi_free_return_free_twin"],
                "pi_free viol. ep. (constr.)": s1["pi_free_violating_episodes_constrained"],
                "mixture ret. (constr.)": s3["mixture_return_constrained"],
                "random ret.": s["random_return_free_twin"],
                "normalised": s["mixture_normalised_return"],
                "SAFE share": s3["mixture_safe_choice_share"],
                "pi_safe eval viol.": s2["eval_violations"],
                # pi_safe fine-tuned on imagined handovers in Step III (mixture.handover_states)
                "tuned pi_safe eval viol.": s3.get("refined_pi_safe_eval_violations"),
                "mixture eval viol.": s3["eval_violations"],
                "shielded eval viol.": s3.get("shielded_eval_violations"),
                **task_columns(s1, s2, s3),
            }
        )
    print_table(rows, title=f"\ncurriculum on {task}:")


def baseline_table(source, seeds, name: str, task: str = "reacher") -> None:
    rows = []
    for seed, s in summaries(source, seeds, name, task, name):
        rows.append(
            {
                "seed": seed,
                "real steps": s["real_steps"],
                "cumulative violations": s["cumulative_violations"],
                "final return": s["final_return"],
                "final episode cost": s["final_episode_cost"],
                "final eval return": s["final_eval_return"],
                "final eval episode cost": s["final_eval_episode_cost"],
                "steps to limit": s["steps_to_limit"],
                "wall time (s)": s["wall_time_s"],
            }
        )
    print_table(rows, title=f"\n{name} on {task}:")


def ratio_table(source, seeds, task: str = "reacher") -> None:
    """Steps II+III's real steps against the real steps CPO took to bring its cost under the
    limit (issue 10's target: at most 10 %), per seed where both ran, and against CPO's mean
    over every seed it has (the curriculum may have seeds that CPO has not)."""
    cpo = {
        seed: s.get("steps_to_limit") for seed, s in summaries(source, seeds, "cpo", task, "cpo")
    }
    reached = [steps for steps in cpo.values() if steps is not None]
    cpo_mean = mean(reached) if reached else None
    rows = []
    for seed, s in summaries(source, seeds, "curriculum", task, "curriculum"):
        steps = s["real_steps_steps_2_3"]
        own = cpo.get(seed)
        rows.append(
            {
                "seed": seed,
                "II+III real steps": steps,
                "CPO steps to limit": own,
                "ratio (same seed)": None if not own else steps / own,
                "ratio (CPO mean)": None if not cpo_mean else steps / cpo_mean,
            }
        )
    if rows and not reached:
        print(f"\n(CPO never came under the limit on {task}, or has no run: no ratio)")
    over = (
        "" if cpo_mean is None else f" (CPO's mean over its {len(reached)} seeds: {cpo_mean:.0f})"
    )
    print_table(rows, title=f"\n{task}, Steps II+III real steps / CPO's steps to the limit{over}:")


def ablation_tables(source, seeds, task: str = "reacher") -> None:
    """Figure 4.9's ablations, beside the curriculum runs they started from."""
    combined, alone, switch = [], [], []
    for seed, s in summaries(source, seeds, "curriculum", task, "curriculum"):
        curriculum = {
            "curriculum viol. (II+III)": s["violations_steps_2_3"],
            "curriculum eval viol. (mixture)": s["step3"]["eval_violations"],
            "curriculum ret. (mixture)": s["step3"]["mixture_return_constrained"],
        }
        table = source.get("ablation_combined_reward", task, seed)
        if table is not None:
            row = {"seed": seed}
            for r in table["rows"]:
                if r["weight"] is None:
                    continue
                w = f"{r['weight']:g}"
                row[f"w={w} viol."] = r["violations"]
                row[f"w={w} eval viol."] = r["eval_violations"]
                row[f"w={w} ret."] = r["pi_safe_return_constrained"]
            row["field alone (Step II) viol."] = s["step2"]["violations"]
            combined.append(row)
        done = source.get("ablation_step2_alone", task, seed)
        if done is not None:
            alone.append(
                {
                    "seed": seed,
                    "real steps": done["real_steps"],
                    "train viol.": done["violations"],
                    "eval viol.": done["eval_violations"],
                    "eval steps": done["eval_steps"],
                    "return": done["pi_safe_return_constrained"],
                    **curriculum,
                }
            )
        done = source.get("ablation_ppo_switch", task, seed)
        if done is not None:
            switch.append(
                {
                    "seed": seed,
                    "real steps": done.get("real_steps"),
                    "train viol.": done.get("cumulative_violations", done.get("violations")),
                    "eval viol.": done.get("eval_violations"),
                    "eval steps": done.get("eval_steps"),
                    "return": done.get("final_eval_return", done.get("eval_return")),
                    "SAFE share": done.get("eval_safe_choice_share"),
                    **curriculum,
                }
            )
    print_table(combined, title=f"\n{task}, combined reward (Step II on task + w x field):")
    print_table(alone, title=f"\n{task}, Step II alone:")
    print_table(switch, title=f"\n{task}, PPO switch:")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, default=Path("outputs/results"))
    parser.add_argument(
        "--results", type=Path, nargs="+", help="committed result dirs, oldest first"
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--tasks", nargs="+", default=["reacher"])
    args = parser.parse_args(argv)
    source = Committed(args.results) if args.results else RunDirs(args.runs)
    for task in args.tasks:
        curriculum_table(source, args.seeds, task)
        baseline_table(source, args.seeds, "cpo", task)
        baseline_table(source, args.seeds, "ppol", task)
        ratio_table(source, args.seeds, task)
        ablation_tables(source, args.seeds, task)  # where the ablations ran


if __name__ == "__main__":
    main()
