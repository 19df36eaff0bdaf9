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

from recipes.common import SafeguardSetting, StepArtifacts, train_safeguard
from recipes.common.config_schemas import check_recipe_config
from recipes.common.factories import set_num_threads

STEP = "step2_safeguard"


def run(cfg: DictConfig) -> dict:
    # the whole config, and the stored values of this step and of Step I (whose artifacts it
    # loads), before any work
    check_recipe_config(cfg, recipe="curriculum", steps=["step1_free", STEP], store=STEP)
    set_num_threads(cfg)
    art = StepArtifacts(cfg.run_dir, STEP)
    if art.is_done():
        return art.skip()
    # the thesis' Step II: the potential field alone is the planner's reward
    return train_safeguard(cfg, art, SafeguardSetting(mode="replace"))


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig):
    run(cfg)


if __name__ == "__main__":
    main()
