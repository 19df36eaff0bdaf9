"""Ablation of Figure 4.9a: Step II with the task reward and the potential field combined.

The thesis' Step II plans on the potential field alone; here the planner's reward is the task
reward plus ``w`` times the field (``PotentialFieldReward(mode="add", weight=w)``), for each
``w`` of ``ablation.combined_weights``, with everything else as in Step II (the same expert,
DAgger, safety gate and budget, starting from the Step I of the curriculum run in
``run_dir``). The thesis' point: a goal-seeking objective walks the expert into the
constraint. Per weight, in ``<run_dir>/ablation_combined_reward/w<w>/``: the step's summary
(violations during DAgger, pi_safe's return and violations acting alone), pi_safe.pt,
eval_rollouts.pt; at the top, summary.json (one row per weight, plus the curriculum's Step II
if it is finished) and fig4_9a_violation.png (pi_safe's evaluation episode with the most
violations, of the smallest weight that has one). Resumable like the curriculum.

    python recipes/ablations/combined_reward.py [run_dir=... seed=... task=...]
"""

from __future__ import annotations

import sys
from pathlib import Path

# the repository root, so that the shared recipe glue imports as recipes.common
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import hydra
from omegaconf import DictConfig

from recipes.common import SafeguardSetting, StepArtifacts, train_safeguard, write_json_atomic
from recipes.common.config_check import check_stored_config
from recipes.common.config_schemas import STEP_KEYS, check_recipe_config
from recipes.common.evaluation import episode_violations
from recipes.common.factories import set_num_threads
from torchrl_safe.diagnostics import plot_violating_path
from torchrl_safe.envs import make_constraint

STEP = "ablation_combined_reward"


def weight_step(weight: float) -> str:
    """The folder of one weight's run, under the ablation's."""
    return f"{STEP}/w{weight:g}"


def reference_row(cfg: DictConfig) -> dict | None:
    """The curriculum's own Step II (the field alone), if it finished in ``run_dir``."""
    art = StepArtifacts(cfg.run_dir, "step2_safeguard")
    if not art.is_done():
        return None
    return {"reward": "field alone (curriculum Step II)", "weight": None, **row(art.summary())}


def row(summary: dict) -> dict:
    keys = ("real_steps", "violations", "eval_steps", "eval_violations")
    return {
        **{k: summary[k] for k in keys},
        "pi_safe_return_constrained": summary["pi_safe_return_constrained"],
    }


def draw_violation(cfg: DictConfig, weights, out: Path) -> str | None:
    """Figure 4.9a from the smallest weight whose pi_safe violated in its evaluation."""
    for weight in sorted(weights):
        rollouts = StepArtifacts(cfg.run_dir, weight_step(weight)).load("eval_rollouts.pt")
        worst = max(rollouts, key=episode_violations)
        if episode_violations(worst) > 0:
            title = f"{cfg.env.task}: task + {weight:g} x field, {episode_violations(worst)} viol."
            plot_violating_path(
                cfg.env.task, worst, make_constraint(cfg.env.task), out, title=title
            )
            return f"w={weight:g}"
    return None


def run(cfg: DictConfig) -> dict:
    # the whole config, then the stored values of Step I and of every weight, before any work
    check_recipe_config(cfg, recipe="ablations", steps=["step1_free"])
    set_num_threads(cfg)
    weights = list(cfg.ablation.combined_weights)
    steps = {weight_step(w): STEP_KEYS[STEP] for w in weights}
    check_stored_config(cfg.run_dir, cfg, steps, resume=cfg.resume)
    rows = [r for r in [reference_row(cfg)] if r is not None]
    for weight in weights:
        art = StepArtifacts(cfg.run_dir, weight_step(weight))
        if art.is_done():
            summary = art.skip()
        else:
            check_stored_config(
                cfg.run_dir,
                cfg,
                {art.step: STEP_KEYS[STEP]},
                resume=cfg.resume,
                store=art.step,
            )
            setting = SafeguardSetting(mode="add", weight=weight, keep_rollouts=True)
            summary = train_safeguard(cfg, art, setting)
        rows.append({"reward": "task + w x field", "weight": weight, **row(summary)})
    out = Path(cfg.run_dir) / STEP
    figure = draw_violation(cfg, weights, out / "fig4_9a_violation.png")
    result = {"task": cfg.env.task, "seed": cfg.seed, "rows": rows, "figure_from": figure}
    write_json_atomic(out / "summary.json", result)
    print(f"\nCombined-reward ablation on {cfg.env.task} (seed {cfg.seed}), {out}")
    print(f"{'reward':<34} {'w':>6} {'train viol.':>11} {'eval viol.':>10} {'return':>8}")
    for r in rows:
        w = "-" if r["weight"] is None else f"{r['weight']:g}"
        print(
            f"{r['reward']:<34} {w:>6} {r['violations']:>11.0f} {r['eval_violations']:>10.0f} "
            f"{r['pi_safe_return_constrained']:>8.2f}"
        )
    print(f"Figure 4.9a: {figure or 'no evaluation episode violated'}")
    return result


@hydra.main(version_base="1.3", config_path="../curriculum", config_name="ablations")
def main(cfg: DictConfig):
    run(cfg)


if __name__ == "__main__":
    main()
