"""The three-step curriculum of the thesis (Algorithm 3) end to end, resumable.

Runs Step I (SAC on the constraint-free twin and the dynamics model), Step II (the
safeguarding policy, DAgger from random-shooting MPC on the potential field) and Step III (the
mixture, choice imitation from the ChoicePlanner) in sequence in one ``run_dir``. A finished
step is skipped and an interrupted one resumes from its checkpoint, so running this again after
a crash continues where it stopped. At the end it prints the summary table and writes plots to
``<run_dir>/plots/``: task return and cumulative violations against real env steps per stage,
and the Figure 4.3 analogue (positions coloured by the mixture's choice).

    python recipes/curriculum/curriculum.py [overrides]        # make run: the Reacher job
"""

from __future__ import annotations

import sys
from pathlib import Path

# the repository root, so that the shared recipe glue imports as recipes.common
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import time

import hydra
import torch
from omegaconf import DictConfig

# the step scripts sit next to this one (Python puts this folder on sys.path)
from step1_free import run as run_step1
from step2_safeguard import run as run_step2
from step3_mixture import run as run_step3
from torchrl.envs.utils import RandomPolicy

from recipes.common import StepArtifacts, evaluate_policy, write_json_atomic
from recipes.common.config_schemas import CURRICULUM_STEPS, check_recipe_config
from recipes.common.factories import set_num_threads
from torchrl_safe.diagnostics import plot_choice_paths, plot_curves
from torchrl_safe.envs import get_task, make_constraint, make_env


def cumulative(history):
    steps, total, violations, seen = [], 0, [], 0.0
    for report in history:
        total += report["frames"]
        seen += report.get("violations", 0.0)
        steps.append(total)
        violations.append(seen)
    return steps, violations


def make_plots(cfg, s1, s2, s3) -> Path:
    out = Path(cfg.run_dir) / "plots"
    out.mkdir(parents=True, exist_ok=True)
    h2 = StepArtifacts(cfg.run_dir, "step2_safeguard").read_json("dagger_history.json")
    h3 = StepArtifacts(cfg.run_dir, "step3_mixture").read_json("dagger_history.json")
    n1 = s1["real_steps"]
    curve = s1.get("return_curve") or [(n1, s1["pi_free_return_free_twin"])]
    x2, v2 = cumulative(h2)
    x3, v3 = cumulative(h3)
    x2 = [n1 + x for x in x2]
    x3 = [x2[-1] + x for x in x3]
    plot_curves(
        {
            "Step I: SAC (free twin), episode return": (
                [c[0] for c in curve],
                [c[1] for c in curve],
            ),
            "Step II: pi_safe (eval)": ([x2[-1]], [s2["pi_safe_return_constrained"]]),
            "Step III: mixture (eval)": ([x3[-1]], [s3["mixture_return_constrained"]]),
        },
        out / "return_vs_steps.png",
        xlabel="real env steps",
        ylabel="task return",
        title=f"{cfg.env.task}: task return per stage",
        markers=True,  # Steps II and III are single evaluation points
    )
    plot_curves(
        {
            "Step II (constrained task)": (x2, v2),
            "Step III (constrained task)": (x3, [v2[-1] + v for v in v3]),
        },
        out / "violations_vs_steps.png",
        xlabel="real env steps",
        ylabel="cumulative violations",
        title=f"{cfg.env.task}: violations in Steps II and III",
    )
    rollouts = StepArtifacts(cfg.run_dir, "step3_mixture").load("eval_rollouts.pt")
    plot_choice_paths(
        cfg.env.task, rollouts, make_constraint(cfg.env.task), out / "choice_paths.png"
    )
    return out


def random_baseline(cfg) -> float:
    """Mean return of uniformly random actions in the free twin (the normalisation's zero).

    The actions come from torch's global generator, so it is seeded here (and restored
    after): the baseline is the same whichever steps this invocation ran or resumed.
    """
    env = make_env(cfg.env.task, constrained=False, seed=cfg.seed + 40_000)
    with torch.random.fork_rng():
        torch.manual_seed(cfg.seed + 40_000)
        result = evaluate_policy(
            env,
            RandomPolicy(env.action_spec),
            cfg.eval.episodes,
            get_task(cfg.env.task).max_episode_steps,
        )
    env.close()
    return result["return"]


def normalised(value: float, random: float, free: float) -> float:
    """``value`` on the scale where the random policy is 0 and pi_free (free twin) is 1."""
    return (value - random) / (free - random)


def print_summary(cfg, s1, s2, s3, plots: Path, seconds: float, random: float) -> None:
    score = normalised(s3["mixture_return_constrained"], random, s1["pi_free_return_free_twin"])
    rows = [
        ("Step I real steps (free twin)", s1["real_steps"]),
        ("Step II real steps / violations", f"{s2['real_steps']} / {s2['violations']:.0f}"),
        ("Step II eval steps / violations", f"{s2['eval_steps']} / {s2['eval_violations']:.0f}"),
        ("Step III real steps / violations", f"{s3['real_steps']} / {s3['violations']:.0f}"),
        ("Step III eval steps / violations", f"{s3['eval_steps']} / {s3['eval_violations']:.0f}"),
        ("pi_free return, free twin", f"{s1['pi_free_return_free_twin']:.2f}"),
        ("pi_free return, constrained task", f"{s1['pi_free_return_constrained']:.2f}"),
        (
            "pi_free violating episodes, constrained",
            f"{s1['pi_free_violating_episodes_constrained']} / {s1['eval_episodes']}",
        ),
        ("mixture return, constrained task", f"{s3['mixture_return_constrained']:.2f}"),
        ("mixture share of SAFE choices", f"{s3['mixture_safe_choice_share']:.2f}"),
        (
            "shielded mixture eval steps / violations",
            f"{s3['shielded_eval_steps']} / {s3['shielded_eval_violations']:.0f}",
        ),
        (
            "shielded mixture return, constrained task",
            f"{s3['shielded_mixture_return_constrained']:.2f}",
        ),
        ("random policy return, free twin", f"{random:.2f}"),
        ("mixture return normalised (random 0, pi_free 1)", f"{score:.2f}"),
        ("plots", str(plots)),
        ("logs", str(Path(cfg.run_dir) / "logs")),
        ("wall time of this invocation (s)", f"{seconds:.0f}"),
    ]
    width = max(len(r[0]) for r in rows)
    print(f"\nCurriculum on {cfg.env.task} (seed {cfg.seed}), {cfg.run_dir}")
    print("-" * (width + 30))
    for name, value in rows:
        print(f"{name:<{width}}  {value}")


def run(cfg: DictConfig) -> dict:
    # every step's config at once, before Step I: a bad or changed Step III key refuses now
    check_recipe_config(cfg, recipe="curriculum", steps=CURRICULUM_STEPS)
    set_num_threads(cfg)
    start = time.perf_counter()
    s1 = run_step1(cfg)
    if "interrupted_at" in s1:
        return s1
    s2 = run_step2(cfg)
    s3 = run_step3(cfg)
    plots = make_plots(cfg, s1, s2, s3)
    random = random_baseline(cfg)
    print_summary(cfg, s1, s2, s3, plots, time.perf_counter() - start, random)
    result = {
        "step1": s1,
        "step2": s2,
        "step3": s3,
        "random_return_free_twin": random,
        "mixture_normalised_return": normalised(
            s3["mixture_return_constrained"], random, s1["pi_free_return_free_twin"]
        ),
        "violations_steps_2_3": s2["violations"] + s3["violations"],
        "real_steps_steps_2_3": s2["real_steps"] + s3["real_steps"],
    }
    write_json_atomic(Path(cfg.run_dir) / "summary.json", result)
    return result


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig):
    run(cfg)


if __name__ == "__main__":
    main()
