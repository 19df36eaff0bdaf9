"""Step III's glue: the choice MPC's margin and the prior of labelled Step I states."""

from __future__ import annotations

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from recipes.common.model_env import step1_states
from torchrl_safe.actors import FREE, SAFE
from torchrl_safe.planners import PredictedSafety

__all__ = ["choice_margin", "choice_prior"]


def choice_margin(cfg: DictConfig) -> float:
    """The ChoicePlanner's safety margin: ``mixture.safety_margin``, or Step II's margin.

    A larger margin than the one that guards real actions makes the expert's labels switch to
    SAFE earlier, leaving the imitated choice room for its errors near the boundary."""
    margin = cfg.mixture.get("safety_margin")
    return cfg.planner.safety_margin if margin is None else margin


def choice_prior(
    cfg: DictConfig, step: str, model_env, pi_free, state_keys
) -> TensorDictBase | None:
    """``mixture.prior_states`` of Step I's states, labelled by the model: SAFE where pi_free's
    own continuation (``mixture.horizon`` steps) is predicted to come within the choice MPC's
    margin, else FREE. ``None`` when the option is 0 (the thesis: DAgger's states only).

    Step I's free-twin episodes run through obstacles and start anywhere: they hold the
    states (an obstacle right ahead at the start, say) that a few DAgger rounds rarely visit
    and where a choice module trained on them alone is confidently wrong.
    """
    count = cfg.mixture.prior_states
    if not count:
        return None
    states = step1_states(cfg, step, count, state_keys, option="mixture.prior_states")
    check = PredictedSafety(model_env, pi_free, cfg.mixture.horizon, choice_margin(cfg))
    labelled = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for chunk in states.split(4096):
            free_ok = check(pi_free(chunk.clone()))
            labels = torch.where(free_ok, FREE, SAFE).to(torch.int64)
            labelled.append(chunk.set("choice", labels))
    prior = torch.cat(labelled)
    share = float((prior["choice"] == SAFE).float().mean())
    print(f"[{step}] prior: {prior.numel()} Step I states, {share:.1%} labelled SAFE")
    return prior
