"""Step III of the curriculum: the mixture policy, its choice learned by imitating MPC.

The MixtureActor pi(a|s) = sum_i c(i|s) pi_i(a|s) over {pi_free, pi_safe} (and, with
``mixture.detours``, pi_free on its goal turned by each angle) acts with the highest-ranked
choice. A ChoicePlanner on the learned model samples choice sequences, lets the
chosen sub-policy act on the predicted states, ranks them by task reward plus the weighted
potential field, and labels each visited state with its first choice; DAgger trains the choice
module on these labels, executing the mixture's own action only where the model predicts it
(followed by the mixture) stays safe (thesis Algorithm 3, lines 15-26). With
``mixture.handover_states``, pi_safe is first fine-tuned on imagined handovers
(``recipes/common/handover.py``). Artifacts in ``<run_dir>/step3_mixture/``: choice.pt,
dagger_history.json, eval_rollouts.pt, done.json (and pi_safe.pt, handover.json).

    python recipes/curriculum/step3_mixture.py [overrides]
"""

from __future__ import annotations

import sys
from pathlib import Path

# the repository root, so that the shared recipe glue imports as recipes.common
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import hydra
import torch
from omegaconf import DictConfig
from torchrl._utils import timeit
from torchrl.envs.utils import ExplorationType, set_exploration_type

from recipes.common import (
    StepArtifacts,
    dagger_settings,
    dagger_totals,
    finish_step,
    load_step_inputs,
    make_model_env,
    make_safe_policy,
    make_step_logger,
    run_dagger_rounds,
    set_num_threads,
)
from recipes.common.choice import (
    choice_prior,
    free_gate,
    make_choice_expert,
    make_choice_module,
    mixture_policies,
)
from recipes.common.config_schemas import CURRICULUM_STEPS, check_recipe_config
from recipes.common.evaluation import episode_violations, evaluate_policy, mean_measures
from recipes.common.handover import refine_pi_safe
from torchrl_safe.actors import SAFE, MixtureActor, ShieldedPolicy
from torchrl_safe.envs import make_env
from torchrl_safe.imitation import ChoiceImitationLoss, DAggerPolicy
from torchrl_safe.planners import PredictedSafety
from torchrl_safe.transforms import ViolationCounter

STEP = "step3_mixture"


def run(cfg: DictConfig) -> dict:
    # the whole config, and the stored values of this step and of Steps I-II (whose artifacts
    # it loads), before any work
    check_recipe_config(cfg, recipe="curriculum", steps=CURRICULUM_STEPS, store=STEP)
    set_num_threads(cfg)
    art = StepArtifacts(cfg.run_dir, STEP)
    if art.is_done():
        return art.skip()
    step2 = StepArtifacts(cfg.run_dir, "step2_safeguard")
    if not step2.is_done():
        raise FileNotFoundError(f"Step II is not finished in {step2.dir}: run it first.")
    task, keys, real_env, pi_free, model = load_step_inputs(cfg, seed_offset=2)
    pi_safe = make_safe_policy(cfg, real_env, keys)
    pi_safe.load_state_dict(step2.load("pi_safe.pt"))
    model_env = make_model_env(cfg, model, real_env, mode="add", weight=cfg.mixture.safety_weight)
    # FREE = 0 and SAFE = 1, then pi_free's detours (docs/design.md, "Detours")
    policies = mixture_policies(cfg, task, pi_free, pi_safe)
    # with mixture.handover_states: pi_safe fine-tuned on imagined handovers first, while its
    # weights can still train (the mixture freezes its sub-policies; docs/design.md)
    with timeit("handover"):
        handover = refine_pi_safe(cfg, art, model, real_env, pi_free, pi_safe, policies, keys)
    choice = make_choice_module(cfg, real_env, keys, len(policies))
    mixture = MixtureActor(
        choice,
        policies,
        mode="argmax",
        prefer=SAFE,
        prefer_threshold=cfg.mixture.safe_threshold,
        **free_gate(cfg.mixture.free_threshold),
        hold_steps=cfg.mixture.hold_steps,
    )
    expert, fallback, safeguard = make_choice_expert(cfg, model, real_env, model_env, policies)
    counter = real_env.transform[-1]
    if cfg.mixture.hold_steps:
        # the mixture's hold is state: TorchRL carries it between steps through a primer
        real_env.append_transform(mixture.make_tensordict_primer())
    logger = make_step_logger(cfg, STEP)
    dagger = DAggerPolicy(
        expert,
        mixture,
        is_safe=PredictedSafety(model_env, mixture, cfg.mixture.horizon, cfg.planner.safety_margin),
        label_keys=["choice"],
        seed=cfg.seed,
    )
    # SAFE labels are rare (most states are far from danger): weigh them up; the detours'
    # labels (at the obstacles, where pi_free alone is predicted unsafe) are rare too
    detours = [cfg.mixture.detour_class_weight] * (len(policies) - 2)
    weights = [1.0, cfg.mixture.safe_class_weight, *detours]
    loss = ChoiceImitationLoss(choice, class_weights=weights)
    state_keys = [key for key in loss.in_keys if key != "choice"]
    history = run_dagger_rounds(
        art,
        real_env,
        dagger,
        loss,
        counter=counter,
        logger=logger,
        seed=cfg.seed,
        tracked=[(fallback, "fallback_calls")],
        # labelled only when the step starts afresh: a resumed one has them in its buffer
        prior=lambda: choice_prior(cfg, STEP, model_env, pi_free, state_keys, policies),
        **dagger_settings(cfg.mixture),
    )
    art.save("choice.pt", choice.state_dict())

    # the final mixture in the constrained task (these steps count too): acting alone, and
    # shielded (its action only where predicted safe, else pi_safe's; with
    # shield_fallback=planner pi_safe's too is checked, and Step II's planner acts where it
    # is not: no unchecked action runs, as in training)
    safe_fallback = pi_safe
    if cfg.mixture.shield_fallback == "planner":
        check = PredictedSafety(model_env, pi_safe, cfg.planner.horizon, cfg.planner.safety_margin)
        safe_fallback = ShieldedPolicy(pi_safe, safeguard, check)
    shielded = ShieldedPolicy(
        mixture,
        safe_fallback,
        PredictedSafety(model_env, mixture, cfg.mixture.horizon, cfg.planner.safety_margin),
        fallback_choice=SAFE,
    )
    with timeit("eval"), torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        eval_env = make_env(cfg.env.task, constrained=True, seed=cfg.seed + 30_000)
        eval_env.append_transform(ViolationCounter.from_cost("cost"))
        if cfg.mixture.hold_steps:
            eval_env.append_transform(mixture.make_tensordict_primer())
        rollouts = [
            eval_env.rollout(task.max_episode_steps, mixture, break_when_any_done=True)
            for _ in range(cfg.eval.episodes)
        ]
        eval_env.set_seed(cfg.seed + 30_000)  # the same episodes, shielded
        shielded_rollouts = [
            eval_env.rollout(task.max_episode_steps, shielded, break_when_any_done=True)
            for _ in range(cfg.eval.episodes)
        ]
        eval_env.close()
        refined = {}
        if handover:
            # the fine-tuned pi_safe alone, on Step II's evaluation episodes
            safe_env = make_env(cfg.env.task, constrained=True, seed=cfg.seed + 20_000)
            result = evaluate_policy(safe_env, pi_safe, cfg.eval.episodes, task.max_episode_steps)
            safe_env.close()
            refined = {
                "handover_labels": handover["handover_labels"],
                "refined_pi_safe_eval_steps": int(result["length"] * cfg.eval.episodes),
                "refined_pi_safe_eval_violations": result["violations"] * cfg.eval.episodes,
                "refined_pi_safe_return_constrained": result["return"],
            }
    keep = ["observation", *task.context_keys, "choice", ("next", "reward"), ("next", "cost")]
    keep.append(("next", "episode_violations"))
    art.save("eval_rollouts.pt", [r.select(*keep) for r in rollouts])
    art.save("eval_rollouts_shielded.pt", [r.select(*keep) for r in shielded_rollouts])

    def episode_stats(episodes):
        returns = [float(r["next", "reward"].sum()) for r in episodes]
        violations = [episode_violations(r) for r in episodes]
        choices = torch.cat([r["choice"].reshape(-1) for r in episodes])
        shares = torch.bincount(choices, minlength=len(policies)).float() / choices.numel()
        return sum(returns) / len(returns), violations, shares

    mixture_return, eval_violations, shares = episode_stats(rollouts)
    shielded_return, shielded_violations, shielded_shares = episode_stats(shielded_rollouts)
    summary = {
        **dagger_totals(history),
        "eval_steps": sum(r.numel() for r in rollouts),
        "eval_violations": sum(eval_violations),
        "mixture_return_constrained": mixture_return,
        "mixture_safe_choice_share": float(shares[SAFE]),
        "mixture_violating_episodes": sum(v > 0 for v in eval_violations),
        "shielded_eval_steps": sum(r.numel() for r in shielded_rollouts),
        "shielded_eval_violations": sum(shielded_violations),
        "shielded_mixture_return_constrained": shielded_return,
        "shielded_safe_choice_share": float(shielded_shares[SAFE]),
        # evaluation steps on which the shield's fallback acted, and of those Step II's planner
        "shielded_fallback_steps": shielded.fallback_calls,
        "shielded_planner_steps": getattr(safe_fallback, "fallback_calls", 0),
        # the task's own measures (goal reached, distance walked), averaged over episodes
        "mixture_metrics_constrained": mean_measures(task.episode_metrics, rollouts),
        "shielded_mixture_metrics_constrained": mean_measures(
            task.episode_metrics, shielded_rollouts
        ),
        "final_choice_agreement": history[-1]["agreement"],
        **(
            {
                # the evaluation steps on which each detour acted, in mixture.detours' order
                "mixture_detour_choice_shares": shares[SAFE + 1 :].tolist(),
                "shielded_detour_choice_shares": shielded_shares[SAFE + 1 :].tolist(),
            }
            if len(policies) > 2
            else {}
        ),
        "expert_fallback_calls": fallback.fallback_calls,
        **refined,
    }
    real_env.close()
    return finish_step(art, logger, summary, summary["real_steps"])


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig):
    run(cfg)


if __name__ == "__main__":
    main()
