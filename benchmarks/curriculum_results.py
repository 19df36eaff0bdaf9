"""Tables of the curriculum's and the baselines' results over seeds, read from their run dirs.

Prints the numbers that ``docs/results.md`` quotes: per seed and their mean, for the curriculum
(violations and real steps of Steps II and III, returns, the normalised return) and for the
constrained-RL baselines (cumulative violations, final return and cost, steps to the limit).
Run the jobs first, e.g. for seed s:

    python recipes/curriculum/curriculum.py seed=s run_dir=RUNS/reacher_s{s}
    python recipes/cpo/cpo.py seed=s run_dir=RUNS/cpo_s{s} collector.total_frames=100000

and the ablations (``recipes/ablations/*.py run_dir=RUNS/reacher_s{s} seed=s``), then
``python benchmarks/curriculum_results.py --runs RUNS --seeds 0 1 2``.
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


def summaries(runs: Path, seeds, prefix: str, label: str):
    """``(seed, summary)`` of each ``<runs>/<prefix>_s<seed>/summary.json`` there is; says which
    seeds have none."""
    for seed in seeds:
        s = load(runs / f"{prefix}_s{seed}" / "summary.json")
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


def curriculum_table(runs: Path, seeds, task: str = "reacher") -> None:
    rows = []
    for seed, s in summaries(runs, seeds, task, "curriculum"):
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
                "mixture eval viol.": s3["eval_violations"],
                "shielded eval viol.": s3.get("shielded_eval_violations"),
                **task_columns(s1, s2, s3),
            }
        )
    print_table(rows, title=f"\ncurriculum on {task}:")


def baseline_table(runs: Path, seeds, name: str, task: str = "reacher") -> None:
    rows = []
    # Reacher's baseline runs are <name>_s<seed>; the other tasks' <name>_<task>_s<seed>
    prefix = name if task == "reacher" else f"{name}_{task}"
    for seed, s in summaries(runs, seeds, prefix, name):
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


def ablation_tables(runs: Path, seeds, task: str = "reacher") -> None:
    """Figure 4.9's ablations, read from the curriculum run dirs they started from."""
    combined, alone, switch = [], [], []
    for seed, s in summaries(runs, seeds, task, "curriculum"):
        run = runs / f"{task}_s{seed}"
        curriculum = {
            "curriculum viol. (II+III)": s["violations_steps_2_3"],
            "curriculum eval viol. (mixture)": s["step3"]["eval_violations"],
            "curriculum ret. (mixture)": s["step3"]["mixture_return_constrained"],
        }
        table = load(run / "ablation_combined_reward" / "summary.json")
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
        done = load(run / "ablation_step2_alone" / "done.json")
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
        done = load(run / "ablation_ppo_switch" / "done.json")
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
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--tasks", nargs="+", default=["reacher"])
    args = parser.parse_args(argv)
    for task in args.tasks:
        curriculum_table(args.runs, args.seeds, task)
        baseline_table(args.runs, args.seeds, "cpo", task)
        baseline_table(args.runs, args.seeds, "ppol", task)
        ablation_tables(args.runs, args.seeds, task)  # where the ablations ran


if __name__ == "__main__":
    main()
