"""Step III's glue: the sub-policies, the choice MPC's expert and margin, and the prior of
labelled Step I states."""

from __future__ import annotations

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type

from recipes.common.factories import mlp_over, network_inputs
from recipes.common.model_env import make_model_env, step1_states
from recipes.common.safeguard import num_elites
from torchrl_safe.actors import FREE, SAFE, ChoiceOverride, GoalDetour
from torchrl_safe.planners import (
    ChoicePlanner,
    FallbackPlanner,
    PredictedSafety,
    RandomShootingPlanner,
)

__all__ = [
    "choice_margin",
    "choice_prior",
    "free_gate",
    "make_choice_expert",
    "make_choice_module",
    "mixture_policies",
]


def choice_margin(cfg: DictConfig) -> float:
    """The ChoicePlanner's safety margin: ``mixture.safety_margin``, or Step II's margin.

    A larger margin than the one that guards real actions makes the expert's labels switch to
    SAFE earlier, leaving the imitated choice room for its errors near the boundary."""
    margin = cfg.mixture.get("safety_margin")
    return cfg.planner.safety_margin if margin is None else margin


def free_gate(threshold: float | None) -> dict:
    """MixtureActor's keywords for ``mixture.free_threshold``: pi_free chosen only where
    ``c(FREE | s)`` exceeds it (``gated=FREE``), none when it is ``None`` (the argmax)."""
    return {} if threshold is None else {"gated": FREE, "gate_threshold": threshold}


def mixture_policies(cfg: DictConfig, task, pi_free, pi_safe) -> list:
    """The mixture's sub-policies: ``[pi_free, pi_safe]`` (FREE = 0, SAFE = 1), then pi_free on
    its goal turned by each of ``mixture.detours`` (:class:`~torchrl_safe.actors.GoalDetour`,
    about the agent's position, ``task.achieved_goal``)."""
    detours = [
        GoalDetour(pi_free, angle, position_fn=task.achieved_goal, goal_key=task.goal_key)
        for angle in cfg.mixture.detours
    ]
    return [pi_free, pi_safe, *detours]


def make_choice_module(cfg, env, keys, num_choices: int = 2):
    """An MLP over the policy inputs writing ``choice_logits`` for ``num_choices`` sub-policies
    ({FREE, SAFE} and the detours): over what pi_free reads (``network.choice_inputs=task``)
    or the task's ``choice_features`` alone (``egocentric``)."""
    features, raw_inputs = network_inputs(cfg, "choice_inputs")
    net = mlp_over(
        env,
        keys,
        num_choices,
        cfg.network.choice_hidden_sizes,
        cfg.network.activation,
        features=features,
        raw_inputs=raw_inputs,
    )
    module = TensorDictModule(net, in_keys=keys, out_keys=["choice_logits"])
    with torch.no_grad():
        module(env.fake_tensordict())  # initialise the lazy first layer
    return module


def make_choice_expert(cfg: DictConfig, model, real_env, model_env, policies):
    """Step III's expert: ``(expert, fallback, safeguard)``.

    The :class:`~torchrl_safe.planners.ChoicePlanner` over ``policies`` on ``model_env`` (task
    reward plus the weighted field), and where none of its choice sequences keeps the choice
    margin Step II's random-shooting safeguard (on the field alone, free to pick any action),
    its steps labelled SAFE (:class:`~torchrl_safe.actors.ChoiceOverride`): what runs in the
    real env must be predicted safe. ``fallback`` counts the safeguard's steps
    (``fallback_calls``); ``safeguard`` is the planner itself, the shield's last resort.
    """
    choice_planner = ChoicePlanner(
        model_env,
        policies,
        planning_horizon=cfg.mixture.horizon,
        num_candidates=cfg.mixture.num_candidates,
        safety_margin=choice_margin(cfg),
        first_choice=cfg.mixture.first_choice,
        sequences=cfg.mixture.sequences,
    )
    safeguard = RandomShootingPlanner(
        make_model_env(cfg, model, real_env, mode="replace"),
        planning_horizon=cfg.planner.horizon,
        num_candidates=cfg.planner.num_candidates,
        safety_margin=cfg.planner.safety_margin,
        num_elites=num_elites(cfg),
        action_penalty=cfg.planner.action_penalty,
        sampling=cfg.planner.sampling,
    )
    fallback = FallbackPlanner(choice_planner, safeguard, margin=choice_margin(cfg))
    expert = TensorDictSequential(fallback, ChoiceOverride(fallback.fallback_key, SAFE))
    return expert, fallback, safeguard


def choice_prior(
    cfg: DictConfig, step: str, model_env, pi_free, state_keys, policies=None
) -> TensorDictBase | None:
    """``mixture.prior_states`` of Step I's states, labelled by the model: SAFE where pi_free's
    own continuation (``mixture.horizon`` steps) is predicted to come within the choice MPC's
    margin, else FREE. ``None`` when the option is 0 (the thesis: DAgger's states only).

    With ``policies`` (every sub-policy, ``[pi_free, pi_safe, *detours]``, when the mixture
    has detours), a state where pi_free is predicted unsafe is labelled with the sub-policy
    whose own continuation is predicted safe and returns the most (a
    :class:`~torchrl_safe.planners.ChoicePlanner` over the constant sequences alone), SAFE
    where none is: labelling those states SAFE would teach the choice to stop where the
    expert takes a detour.

    Step I's free-twin episodes run through obstacles and start anywhere: they hold the
    states (an obstacle right ahead at the start, say) that a few DAgger rounds rarely visit
    and where a choice module trained on them alone is confidently wrong.
    """
    count = cfg.mixture.prior_states
    if not count:
        return None
    states = step1_states(cfg, step, count, state_keys, option="mixture.prior_states")
    margin = choice_margin(cfg)
    check = PredictedSafety(model_env, pi_free, cfg.mixture.horizon, margin)
    constants = None
    if policies is not None and len(policies) > 2:
        constants = ChoicePlanner(
            model_env,
            policies,
            planning_horizon=cfg.mixture.horizon,
            num_candidates=len(policies),  # the constant sequences only
            safety_margin=margin,
        )
    labelled = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for chunk in states.split(4096):
            free_ok = check(pi_free(chunk.clone()))
            unsafe = torch.full_like(free_ok, SAFE, dtype=torch.int64)
            if constants is not None:
                plan = constants.plan(chunk)
                kept = plan.get("min_distance") > margin
                unsafe = torch.where(kept, plan.get("choices")[..., 0], unsafe)
            labels = torch.where(free_ok, FREE, unsafe).to(torch.int64)
            labelled.append(chunk.set("choice", labels))
    prior = torch.cat(labelled)
    share = float((prior["choice"] == SAFE).float().mean())
    detour = float((prior["choice"] > SAFE).float().mean())
    print(
        f"[{step}] prior: {prior.numel()} Step I states, {share:.1%} labelled SAFE"
        + (f", {detour:.1%} a detour" if constants is not None else "")
    )
    return prior
