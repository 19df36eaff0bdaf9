"""Step II of the curriculum: a safeguarding policy distilled from MPC on the learned model.

On the constrained task, the reward is the potential field R(s) = -c x^-2 of the constraint
distance x. A RandomShootingPlanner on the LearnedModelEnv of Step I is the expert; a plan
predicted safe for its whole horizon is executed open loop (OpenLoopPlanner). DAgger distils
the expert into pi_safe: the learner's action is executed only where the model predicts that
it (followed by pi_safe) stays safe. Every real step's violations are counted (thesis
Algorithm 3, lines 4-14). Artifacts in ``<run_dir>/step2_safeguard/``: pi_safe.pt,
dagger_history.json, done.json. A rerun resumes after the last finished DAgger round.

    python recipes/curriculum/step2_safeguard.py [overrides]
"""

from __future__ import annotations

import sys
from pathlib import Path

# the repository root, so that the shared recipe glue imports as recipes.common
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import hydra
from omegaconf import DictConfig
from torchrl._utils import timeit

from recipes.common import (
    StepArtifacts,
    dagger_settings,
    dagger_totals,
    evaluate_policy,
    finish_step,
    load_step_inputs,
    make_model_env,
    make_safe_policy,
    make_step_logger,
    run_dagger_rounds,
)
from recipes.common.config_schemas import check_recipe_config
from torchrl_safe.envs import make_env
from torchrl_safe.imitation import BCLoss, DAggerPolicy
from torchrl_safe.planners import OpenLoopPlanner, PredictedSafety, RandomShootingPlanner

STEP = "step2_safeguard"


def make_expert(cfg, model_env, proposal):
    planner = RandomShootingPlanner(
        model_env,
        planning_horizon=cfg.planner.horizon,
        num_candidates=cfg.planner.num_candidates,
        proposal=proposal,
        proposal_noise=cfg.planner.proposal_noise,
        proposal_fraction=cfg.planner.proposal_fraction,
    )
    return OpenLoopPlanner(
        planner,
        margin=cfg.planner.safety_margin,
        tolerance=cfg.planner.open_loop_tolerance,
        open_loop=cfg.planner.open_loop,
    )


def run(cfg: DictConfig) -> dict:
    # the whole config, and the stored values of this step and of Step I (whose artifacts it
    # loads), before any work
    check_recipe_config(cfg, recipe="curriculum", steps=["step1_free", STEP], store=STEP)
    art = StepArtifacts(cfg.run_dir, STEP)
    if art.is_done():
        return art.skip()
    task, keys, real_env, pi_free, model = load_step_inputs(cfg, seed_offset=1)
    model_env = make_model_env(cfg, model, real_env, mode="replace")
    pi_safe = make_safe_policy(cfg, real_env, keys)
    proposal = pi_free if cfg.planner.proposal == "free" else None
    expert = make_expert(cfg, model_env, proposal)
    logger = make_step_logger(cfg, STEP)
    dagger = DAggerPolicy(
        expert,
        pi_safe,
        is_safe=PredictedSafety(model_env, pi_safe, cfg.planner.horizon, cfg.planner.safety_margin),
        seed=cfg.seed,
    )
    history = run_dagger_rounds(
        art,
        real_env,
        dagger,
        BCLoss(pi_safe),
        counter=real_env.transform[-1],
        logger=logger,
        seed=cfg.seed,
        tracked=[(expert, "planned_calls"), (expert, "open_loop_calls")],
        **dagger_settings(cfg.safeguard),
    )
    art.save("pi_safe.pt", pi_safe.state_dict())

    with timeit("eval"):
        eval_env = make_env(cfg.env.task, constrained=True, seed=cfg.seed + 20_000)
        safe_eval = evaluate_policy(eval_env, pi_safe, cfg.eval.episodes, task.max_episode_steps)
        eval_env.close()
    summary = {
        **dagger_totals(history),
        "eval_steps": int(safe_eval["length"] * cfg.eval.episodes),
        "eval_violations": safe_eval["violations"] * cfg.eval.episodes,
        "pi_safe_return_constrained": safe_eval["return"],
        "final_agreement": history[-1]["agreement"],
        "planned_calls": expert.planned_calls,
        "open_loop_calls": expert.open_loop_calls,
    }
    real_env.close()
    return finish_step(art, logger, summary, summary["real_steps"])


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig):
    run(cfg)


if __name__ == "__main__":
    main()
