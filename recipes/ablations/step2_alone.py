"""Ablation of Figure 4.9c-d: learning with Step II alone, on the combined reward.

No constraint-free policy proposes actions and no mixture follows: the planner samples
uniform action sequences, ranks them by the task reward plus ``mixture.safety_weight`` times
the potential field, and DAgger distils it into one policy for ``ablation.alone_rounds``
rounds (the rounds of the curriculum's Steps II and III together, so the same real-step
budget). It starts from the dynamics model of the curriculum's Step I in ``run_dir`` (the
model has to come from somewhere; its data came from the free twin). After every round the
policy is evaluated alone: the learning curves of return and violations against real steps,
drawn next to the curriculum's. Outputs in ``<run_dir>/ablation_step2_alone/``: done.json, the
round history (dagger_history.json), pi_safe.pt, eval_rollouts.pt, fig4_9c_return.png and
fig4_9d_violations.png. Resumable like the curriculum.

    python recipes/ablations/step2_alone.py [run_dir=... seed=... task=...]
"""

from __future__ import annotations

import sys
from pathlib import Path

# the repository root, so that the shared recipe glue imports as recipes.common
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import hydra
from omegaconf import DictConfig

from recipes.common import SafeguardSetting, StepArtifacts, train_safeguard
from recipes.common.config_schemas import check_recipe_config
from recipes.common.factories import set_num_threads
from torchrl_safe.diagnostics import plot_curves

STEP = "ablation_step2_alone"


def cumulative(history: list[dict], start: int = 0):
    """Real steps, cumulative training violations and eval return after each round."""
    steps, violations, returns, seen, total = [], [], [], 0.0, start
    for report in history:
        total += report["frames"]
        seen += report["violations"]
        steps.append(total)
        violations.append(seen)
        returns.append(report.get("eval_return"))
    return steps, violations, returns


def curriculum_curves(cfg: DictConfig):
    """The curriculum's Steps II-III in ``run_dir`` as (steps, violations, return points)."""
    arts = [StepArtifacts(cfg.run_dir, s) for s in ("step2_safeguard", "step3_mixture")]
    if not all(a.is_done() for a in arts):
        return None
    h2 = arts[0].read_json("dagger_history.json")
    h3 = arts[1].read_json("dagger_history.json")
    x2, v2, _ = cumulative(h2)
    x3, v3, _ = cumulative(h3, start=x2[-1])
    returns = (
        [x2[-1], x3[-1]],
        [
            arts[0].summary()["pi_safe_return_constrained"],
            arts[1].summary()["mixture_return_constrained"],
        ],
    )
    return x2 + x3, v2 + [v2[-1] + v for v in v3], returns


def run(cfg: DictConfig) -> dict:
    # the whole config, and the stored values of Step I and of this ablation, before any work
    check_recipe_config(cfg, recipe="ablations", steps=["step1_free", STEP], store=STEP)
    set_num_threads(cfg)
    art = StepArtifacts(cfg.run_dir, STEP)
    if art.is_done():
        summary = art.skip()
    else:
        setting = SafeguardSetting(
            mode="add",
            weight=cfg.mixture.safety_weight,
            proposal="uniform",
            rounds=cfg.ablation.alone_rounds,
            eval_every_round=cfg.ablation.alone_eval_episodes,
            keep_rollouts=True,
        )
        summary = train_safeguard(cfg, art, setting)
    steps, violations, returns = cumulative(art.read_json("dagger_history.json"))
    ours = "Step II alone (task + field)"
    return_series = {ours: (steps, returns)}
    violation_series = {ours: (steps, violations)}
    reference = curriculum_curves(cfg)
    if reference is not None:
        x, v, (rx, ry) = reference
        return_series["curriculum (pi_safe, mixture)"] = (rx, ry)
        violation_series["curriculum Steps II-III"] = (x, v)
    plot_curves(
        return_series,
        art.path("fig4_9c_return.png"),
        xlabel="real env steps (constrained task)",
        ylabel="evaluation return",
        title=f"{cfg.env.task}: return, Step II alone",
        markers=True,
    )
    plot_curves(
        violation_series,
        art.path("fig4_9d_violations.png"),
        xlabel="real env steps (constrained task)",
        ylabel="cumulative violations in training",
        title=f"{cfg.env.task}: violations, Step II alone",
        markers=True,
    )
    print(
        f"\nStep II alone on {cfg.env.task} (seed {cfg.seed}): {summary['real_steps']} real steps, "
        f"{summary['violations']:.0f} violations in training, final policy return "
        f"{summary['pi_safe_return_constrained']:.2f} with {summary['eval_violations']:.0f} "
        f"violating steps in {summary['eval_steps']} evaluation steps"
    )
    return summary


@hydra.main(version_base="1.3", config_path="../curriculum", config_name="ablations")
def main(cfg: DictConfig):
    run(cfg)


if __name__ == "__main__":
    main()
