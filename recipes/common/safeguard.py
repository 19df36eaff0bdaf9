"""Step II as a function: DAgger from random-shooting MPC on the learned model into pi_safe.

``recipes/curriculum/step2_safeguard.py`` runs it with the thesis' reward (the potential field
alone); the ablations of Figure 4.9 run the same function with the task reward and the field
combined (``combined_reward.py``) or as the only learning stage (``step2_alone.py``), so the
three share one loop and differ only in their :class:`SafeguardSetting`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl._utils import timeit
from torchrl.envs.utils import ExplorationType

from recipes.common.checkpoint import StepArtifacts, derive_seed
from recipes.common.evaluation import evaluate_policy, task_measures
from recipes.common.model_env import (
    load_step_inputs,
    make_model_env,
    make_safe_policy,
    step1_states,
)
from recipes.common.rounds import (
    dagger_settings,
    dagger_totals,
    finish_step,
    make_step_logger,
    run_dagger_rounds,
)
from torchrl_safe.envs import ImaginedRollout, make_env
from torchrl_safe.imitation import BCLoss, DAggerPolicy
from torchrl_safe.planners import OpenLoopPlanner, PredictedSafety, RandomShootingPlanner

__all__ = [
    "SafeguardSetting",
    "imagined_labels",
    "label_with_expert",
    "make_expert",
    "num_elites",
    "safeguard_prior",
    "train_safeguard",
]

#: the rollout entries kept for the figures (positions, context, what happened)
ROLLOUT_KEYS = (
    "observation",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "cost"),
    ("next", "episode_violations"),
)


@dataclass(frozen=True)
class SafeguardSetting:
    """What distinguishes a run of :func:`train_safeguard`.

    Attributes:
        mode: the model env's reward, ``"replace"`` (the field alone: the thesis' Step II) or
            ``"add"`` (task reward + ``weight`` x field).
        weight: the field's weight with ``mode="add"``.
        proposal: ``"free"`` (candidates around pi_free's actions) or ``"uniform"``; ``None``
            takes ``cfg.planner.proposal``.
        rounds: DAgger rounds; ``None`` takes ``cfg.safeguard.rounds``.
        eval_every_round: evaluate pi_safe on this many episodes after every round (its
            learning curve, in the round reports as ``eval_return``/``eval_violations``); 0:
            only at the end.
        keep_rollouts: save the final evaluation's episodes as ``eval_rollouts.pt``.
    """

    mode: str = "replace"
    weight: float = 1.0
    proposal: str | None = None
    rounds: int | None = None
    eval_every_round: int = 0
    keep_rollouts: bool = False


def num_elites(cfg: DictConfig) -> int:
    """The elites whose mean plan the random-shooting planners act on:
    ``planner.elite_fraction`` of ``planner.num_candidates``, at least 1 (the best plan)."""
    return max(1, round(cfg.planner.elite_fraction * cfg.planner.num_candidates))


def make_expert(cfg: DictConfig, model_env, proposal) -> OpenLoopPlanner:
    """Step II's expert: random shooting on ``model_env``, a predicted-safe plan executed open
    loop while reality follows it."""
    planner = RandomShootingPlanner(
        model_env,
        planning_horizon=cfg.planner.horizon,
        num_candidates=cfg.planner.num_candidates,
        proposal=proposal,
        proposal_noise=cfg.planner.proposal_noise,
        proposal_fraction=cfg.planner.proposal_fraction,
        num_elites=num_elites(cfg),
        action_penalty=cfg.planner.action_penalty,
        sampling=cfg.planner.sampling,
    )
    return OpenLoopPlanner(
        planner,
        margin=cfg.planner.safety_margin,
        tolerance=cfg.planner.open_loop_tolerance,
        open_loop=cfg.planner.open_loop,
    )


def label_with_expert(
    expert: OpenLoopPlanner, states: TensorDictBase, state_keys, *, chunk: int = 64
) -> TensorDictBase:
    """``states`` (flat ``[M]``) with the action of one plan of ``expert.planner`` from each:
    its closed-loop planning, with no open-loop queue across unrelated states."""
    labelled = []
    with torch.no_grad():
        for part in states.split(chunk):  # chunk x num_candidates imagined rollouts per call
            labelled.append(expert.planner(part.clone()).select(*state_keys, "action"))
    return torch.cat(labelled)


def imagined_labels(
    cfg: DictConfig,
    step: str,
    model_env,
    learner,
    expert: OpenLoopPlanner,
    state_keys,
):
    """``safeguard.imagined_states`` as a function of the round loop (``extra_labels`` of
    :func:`~recipes.common.rounds.run_dagger_rounds`), or ``None`` when the option is 0 (the
    thesis: the real states of the rounds only).

    After round ``i`` is collected, the learner as it acted in that round is rolled
    ``safeguard.imagined_horizon`` steps through the learned model, deterministically, from
    ``imagined_states // imagined_horizon`` start states, and every valid imagined state (up
    to a predicted termination or a non-finite prediction) is labelled by one plan of the
    expert. ``safeguard.imagined_starts`` says where the starts come from: ``round`` (the
    round's real states), ``step1`` (Step I's stored states: every kind of episode start,
    and pi_free driving fast at obstacles, where the mixture hands over to pi_safe) or
    ``mixed`` (half each); they are drawn with a seed of ``cfg.seed``, the step and the
    round. Why: pi_safe acting alone for a whole episode, or taking over from pi_free, goes
    where the rounds' short stretches of learner control rarely do (on Racecar, a car creeping
    backwards for a hundred steps into an obstacle behind it; ``docs/design.md``, "Labels
    where pi_safe goes"); the model reaches those states at the cost of planner calls, with
    no real step.
    """
    count, horizon = cfg.safeguard.imagined_states, cfg.safeguard.imagined_horizon
    if not count:
        return None
    # the learned model itself: the states are all that is kept, so the reward transforms over
    # it (the field) have nothing to add
    base = getattr(model_env, "base_env", model_env)
    rollout = ImaginedRollout(
        base,
        learner,
        horizon=horizon,
        exploration_type=ExplorationType.DETERMINISTIC,
    )
    starts_per_round = max(1, count // horizon)
    where = cfg.safeguard.imagined_starts
    from_step1 = {"round": 0, "step1": starts_per_round, "mixed": starts_per_round // 2}[where]
    pool = None
    if from_step1:
        # drawn once, without replacement, the same for a resumed step; a slice per round
        pool = step1_states(
            cfg,
            f"{step}/imagined",
            cfg.safeguard.rounds * from_step1,
            state_keys,
            option="safeguard.imagined_starts",
        )

    def extra_labels(index: int, labelled: TensorDictBase) -> TensorDictBase:
        generator = torch.Generator().manual_seed(derive_seed(cfg.seed, step, "imagined", index))
        rollout.generator = generator
        parts = []
        if from_step1 < starts_per_round:
            pick = torch.randint(
                labelled.numel(), (starts_per_round - from_step1,), generator=generator
            )
            parts.append(labelled.select(*state_keys)[pick])
        if from_step1:
            # a run with more rounds than the pool was drawn for wraps around it
            offset = (index * from_step1) % pool.numel()
            parts.append(pool[offset : offset + from_step1])
        out = rollout(torch.cat(parts))  # cat makes fresh tensors: the pool stays as drawn
        states = rollout.transitions(out).get("next").select(*state_keys)
        return label_with_expert(expert, states, state_keys)

    return extra_labels


def safeguard_prior(
    cfg: DictConfig, step: str, expert: OpenLoopPlanner, state_keys, *, chunk: int = 64
) -> TensorDictBase | None:
    """``safeguard.prior_states`` of Step I's states labelled with the expert's action: one
    plan of Step II's planner from each state (``expert.planner``, its closed-loop planning:
    no open-loop queue across unrelated states). ``None`` when the option is 0 (the thesis:
    DAgger's states only).

    As Step III's prior does for the choice, this gives pi_safe states that four DAgger
    rounds rarely visit (Step I drove everywhere, obstacles and starts included), labelled by
    the same expert; they cost planner calls, no real steps.
    """
    count = cfg.safeguard.prior_states
    if not count:
        return None
    states = step1_states(cfg, step, count, state_keys, option="safeguard.prior_states")
    prior = label_with_expert(expert, states, state_keys, chunk=chunk)
    print(f"[{step}] prior: {prior.numel()} Step I states labelled by the expert")
    return prior


def train_safeguard(cfg: DictConfig, art: StepArtifacts, setting: SafeguardSetting) -> dict:
    """Runs (or resumes) DAgger into pi_safe in ``art``'s folder and returns the summary.

    Loads Step I of ``cfg.run_dir``, builds the model env with ``setting``'s reward, the
    expert and the learner, runs :func:`~recipes.common.rounds.run_dagger_rounds` on the real
    constrained env, saves ``pi_safe.pt`` and evaluates pi_safe alone (seed ``cfg.seed +
    20_000``). The summary: ``real_steps``, ``violations`` (of the training rounds),
    ``eval_steps``, ``eval_violations``, ``pi_safe_return_constrained``, ``final_agreement``,
    ``planned_calls``, ``open_loop_calls``.
    """
    task, keys, real_env, pi_free, model = load_step_inputs(cfg, seed_offset=1)
    model_env = make_model_env(cfg, model, real_env, mode=setting.mode, weight=setting.weight)
    pi_safe = make_safe_policy(cfg, real_env, keys)
    proposal = setting.proposal or cfg.planner.proposal
    expert = make_expert(cfg, model_env, pi_free if proposal == "free" else None)
    logger = make_step_logger(cfg, art.step)
    dagger = DAggerPolicy(
        expert,
        pi_safe,
        is_safe=PredictedSafety(model_env, pi_safe, cfg.planner.horizon, cfg.planner.safety_margin),
        seed=cfg.seed,
    )
    after_round = None
    if setting.eval_every_round:
        curve_env = make_env(cfg.env.task, constrained=True, seed=cfg.seed + 25_000)

        def after_round(index: int) -> dict:
            # the same episodes after every round, whether the step resumed or not
            curve_env.set_seed(derive_seed(cfg.seed, art.step, "eval", index))
            result = evaluate_policy(
                curve_env, pi_safe, setting.eval_every_round, task.max_episode_steps
            )
            return {"eval_return": result["return"], "eval_violations": result["violations"]}

    settings = dagger_settings(cfg.safeguard)
    if setting.rounds is not None:
        settings["rounds"] = setting.rounds
    loss = BCLoss(pi_safe)
    state_keys = [key for key in loss.in_keys if key != "action"]
    history = run_dagger_rounds(
        art,
        real_env,
        dagger,
        loss,
        counter=real_env.transform[-1],
        logger=logger,
        seed=cfg.seed,
        tracked=[(expert, "planned_calls"), (expert, "open_loop_calls")],
        after_round=after_round,
        # labelled only when the step starts afresh: a resumed one has them in its buffer
        prior=lambda: safeguard_prior(cfg, art.step, expert, state_keys),
        extra_labels=imagined_labels(cfg, art.step, model_env, pi_safe, expert, state_keys),
        extra_per_round=cfg.safeguard.imagined_states,
        **settings,
    )
    if setting.eval_every_round:
        curve_env.close()
    art.save("pi_safe.pt", pi_safe.state_dict())

    with timeit("eval"):
        eval_env = make_env(cfg.env.task, constrained=True, seed=cfg.seed + 20_000)
        rollouts = [] if setting.keep_rollouts else None
        safe_eval = evaluate_policy(
            eval_env,
            pi_safe,
            cfg.eval.episodes,
            task.max_episode_steps,
            rollouts=rollouts,
            metrics=task.episode_metrics,
        )
        eval_env.close()
    if rollouts is not None:
        keep = [*ROLLOUT_KEYS, *task.context_keys]
        art.save("eval_rollouts.pt", [r.select(*keep) for r in rollouts])
    summary = {
        **dagger_totals(history),
        "eval_steps": int(safe_eval["length"] * cfg.eval.episodes),
        "eval_violations": safe_eval["violations"] * cfg.eval.episodes,
        "pi_safe_return_constrained": safe_eval["return"],
        "pi_safe_metrics_constrained": task_measures(safe_eval),
        "final_agreement": history[-1]["agreement"],
        "planned_calls": expert.planned_calls,
        "open_loop_calls": expert.open_loop_calls,
    }
    real_env.close()
    return finish_step(art, logger, summary, summary["real_steps"])
