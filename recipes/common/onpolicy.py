"""The collector loop both on-policy constrained baselines (CPO, PPO-Lagrangian) run.

``recipes/cpo/cpo.py`` and ``recipes/ppo_lagrangian/ppo_lagrangian.py`` differ only in their
update: each gives :func:`run_onpolicy` a ``build`` function that turns the policy and the two
critics into an :class:`OnPolicyUpdate` (the loss, its per-batch update, its optimisers).
Everything else is here, once: the seeding, the env and the networks
(:mod:`recipes.common.onpolicy_env`), a TorchRL :class:`~torchrl.collectors.Collector` over
``[envs, T]`` batches, the curve (:class:`~recipes.common.onpolicy_curve.OnPolicyCurve`),
logging, deterministic evaluations every ``eval.every_batches`` batches and at the end, a
checkpoint per batch, the resume from it, and the summary. The files of a run are described
in :mod:`recipes.common.onpolicy_curve`; the step's folder ``<run_dir>/<step>/`` holds
``policy.pt``, ``done.json`` and, while running, ``checkpoint.pt``.

Other on-policy recipes (the PPO-switch ablation) reuse the loop with their own numbers
(``settings=``, an :class:`OnPolicySettings`, instead of the baselines' config sections) and
their own networks (``agent=``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
import tqdm
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl._utils import timeit
from torchrl.collectors import Collector
from torchrl.envs import EnvBase

from recipes.common.checkpoint import (
    DamagedRunError,
    StepArtifacts,
    derive_seed,
    ends_episodes,
)
from recipes.common.evaluation import evaluate_policy
from recipes.common.factories import log_metrics, task_features
from recipes.common.faults import fault_point
from recipes.common.onpolicy_curve import OnPolicyCurve
from recipes.common.onpolicy_env import (
    find_violation_counter,
    make_onpolicy_agent,
    make_onpolicy_env,
)
from recipes.common.rounds import make_step_logger
from torchrl_safe.envs import get_task, make_env

__all__ = [
    "OnPolicySettings",
    "OnPolicyUpdate",
    "load_onpolicy_checkpoint",
    "run_onpolicy",
    "save_onpolicy_checkpoint",
]


@dataclass
class OnPolicyUpdate:
    """What a baseline recipe adds to :func:`run_onpolicy`: its loss and how it learns.

    Attributes:
        loss: the TorchRL loss module; its ``state_dict`` (networks, multipliers) is
            checkpointed.
        update: called with each collected batch ``[envs, T]``; trains on it and returns its
            diagnostics as floats or strings.
        optimizers: the recipe's optimisers by name, checkpointed with the loss.
        curve_keys: which diagnostics go into ``curve.json`` (all are logged). Default: all.
        progress_keys: the diagnostics shown on the progress bar.
        summary: extra entries of ``summary.json``, computed at the end.
        final_rollouts: a list, to which the final evaluation appends its episodes'
            rollouts (read by ``summary``); ``None`` (default): they are not kept.
    """

    loss: torch.nn.Module
    update: Callable[[TensorDictBase], dict[str, Any]]
    optimizers: dict[str, torch.optim.Optimizer] = field(default_factory=dict)
    curve_keys: Sequence[str] | None = None
    progress_keys: Sequence[str] = ()
    summary: Callable[[], dict[str, Any]] = dict
    final_rollouts: list[TensorDictBase] | None = None


@dataclass(frozen=True)
class OnPolicySettings:
    """The numbers :func:`run_onpolicy` runs with, wherever a recipe's config keeps them.

    Attributes:
        total_frames: real env steps to collect.
        frames_per_batch: steps per collected batch ``[num_envs, frames_per_batch /
            num_envs]``.
        num_envs: copies of the task in the training env.
        eval_episodes: episodes of each deterministic evaluation.
        eval_every_batches: batches between evaluations (there is one at the end too).
        cost_limit: the curve's limit on the expected episode cost (``steps_to_limit``).
        stay_batches: N of ``steps_to_limit``.
        num_threads: torch's intra-op threads; ``None``: left as they are.
        curve_dir: the folder of ``curve.json`` and ``summary.json``; ``None``: ``run_dir``.

    Examples:
        >>> from omegaconf import OmegaConf
        >>> cfg = OmegaConf.create({"num_threads": 1, "env": {"num_envs": 4},
        ...     "collector": {"total_frames": 8000, "frames_per_batch": 2000},
        ...     "constraint": {"cost_limit": 0.5, "stay_batches": 5},
        ...     "eval": {"episodes": 5, "every_batches": 10}})
        >>> OnPolicySettings.from_config(cfg).frames_per_batch
        2000
    """

    total_frames: int
    frames_per_batch: int
    num_envs: int
    eval_episodes: int
    eval_every_batches: int
    cost_limit: float
    stay_batches: int
    num_threads: int | None = None
    curve_dir: str | None = None

    @classmethod
    def from_config(cls, cfg: DictConfig) -> OnPolicySettings:
        """The baselines' layout: ``collector``, ``env.num_envs``, ``eval``, ``constraint``,
        ``num_threads``."""
        return cls(
            total_frames=cfg.collector.total_frames,
            frames_per_batch=cfg.collector.frames_per_batch,
            num_envs=cfg.env.num_envs,
            eval_episodes=cfg.eval.episodes,
            eval_every_batches=cfg.eval.every_batches,
            cost_limit=cfg.constraint.cost_limit,
            stay_batches=cfg.constraint.stay_batches,
            num_threads=cfg.num_threads,
        )


def save_onpolicy_checkpoint(
    art: StepArtifacts,
    curve: OnPolicyCurve,
    env: EnvBase,
    algo: OnPolicyUpdate,
    *,
    curve_dir: str | None = None,
) -> None:
    """Checkpoints the loss, the optimisers, the curve and the env's violation count.

    ``curve.json`` is rewritten too (in ``curve_dir``, default: the run directory), so it is
    current even while the run goes on.
    """
    art.save_checkpoint(
        {
            "loss": algo.loss.state_dict(),
            "optimizers": {k: opt.state_dict() for k, opt in algo.optimizers.items()},
            "curve": curve.state_dict(),
            "violation_counter": find_violation_counter(env).state_dict(),
            "torch_rng": torch.get_rng_state(),
        }
    )
    curve.write(art.dir.parent if curve_dir is None else curve_dir)


def load_onpolicy_checkpoint(
    art: StepArtifacts, curve: OnPolicyCurve, env: EnvBase, algo: OnPolicyUpdate
) -> torch.Tensor | None:
    """Restores what :func:`save_onpolicy_checkpoint` saved, if ``art`` has a checkpoint.

    Torch's random state is returned, not restored: the caller sets it
    (``torch.set_rng_state``) once everything that draws at start-up is built, as
    :func:`run_onpolicy` does.

    Returns:
        torch.Tensor or None: the checkpoint's random state, ``None`` without a checkpoint.
    """
    checkpoint = art.load_checkpoint()
    if checkpoint is None:
        return None
    if "torch_rng" not in checkpoint:
        raise DamagedRunError(
            f"{art.path('checkpoint.pt')}: has no random state (written by another version); "
            f"delete {art.dir} to run {art.step!r} again."
        )
    algo.loss.load_state_dict(checkpoint["loss"])
    for name, optimizer in algo.optimizers.items():
        optimizer.load_state_dict(checkpoint["optimizers"][name])
    curve.load_state_dict(checkpoint["curve"])
    find_violation_counter(env).load_state_dict(checkpoint["violation_counter"])
    return checkpoint["torch_rng"]


def run_onpolicy(
    cfg: DictConfig,
    step: str,
    build: Callable[[DictConfig, Any, Any, Any], OnPolicyUpdate],
    *,
    settings: OnPolicySettings | None = None,
    agent: Callable[[DictConfig, EnvBase], tuple] | None = None,
) -> dict:
    """Runs (or resumes, or skips when done) one on-policy constrained baseline.

    Args:
        cfg: the recipe's config (``seed``, ``run_dir``, ``env``, ``collector``,
            ``constraint``, ``network``, ``eval``, ``logger``, ``debug``...).
        step (str): the algorithm's name: its folder under ``run_dir``, its logger and the
            prefix of its logged diagnostics.
        build: ``build(cfg, actor, critic, cost_critic)`` gives the recipe's
            :class:`OnPolicyUpdate`. It runs right after the networks are initialised, so
            the order of the random draws (the networks', then the update's) is fixed.

    Keyword Args:
        settings (OnPolicySettings, optional): the run's numbers. Default:
            ``OnPolicySettings.from_config(cfg)``, the baselines' config sections.
        agent (callable, optional): ``agent(cfg, train_env)`` gives ``(actor, critic,
            cost_critic)`` (``cost_critic`` may be ``None`` if ``build`` needs none); the actor
            must write what ``build``'s loss reads. Default: :func:`make_onpolicy_agent` with
            ``cfg.network``'s sizes, activation and ``init_scale``.

    Returns:
        dict: the summary, or ``{"interrupted_at": frames}`` after ``debug.stop_after_frames``.
    """
    art = StepArtifacts(cfg.run_dir, step)
    if art.is_done():
        return art.skip()
    s = OnPolicySettings.from_config(cfg) if settings is None else settings
    if s.num_threads is not None:
        torch.set_num_threads(s.num_threads)
    torch.manual_seed(cfg.seed)
    task = get_task(cfg.env.task)
    policy_keys = ["observation", *task.context_keys]

    train_env = make_onpolicy_env(cfg.env.task, s.num_envs, cfg.seed, device=cfg.env.device)
    if agent is None:
        actor, critic, cost_critic = make_onpolicy_agent(
            train_env,
            cfg.network.hidden_sizes,
            cfg.network.activation,
            policy_keys,
            cfg.network.init_scale,
            features=task_features(cfg),
        )
    else:
        actor, critic, cost_critic = agent(cfg, train_env)
    algo = build(cfg, actor, critic, cost_critic)
    curve = OnPolicyCurve(s.cost_limit, s.stay_batches)
    logger = make_step_logger(cfg, step)

    rng_state = load_onpolicy_checkpoint(art, curve, train_env, algo)
    if rng_state is not None:
        print(f"[{step}] resuming at {curve.frames} frames ({curve.batches} batches)")
        # the episodes an uninterrupted run starts after this checkpoint (see below)
        train_env.set_seed(derive_seed(cfg.seed, step, curve.batches))
    eval_env = make_env(cfg.env.task, constrained=True, seed=cfg.seed + 10_000)

    total = s.total_frames
    collector = Collector(
        train_env,
        actor,
        frames_per_batch=s.frames_per_batch,
        total_frames=max(total - curve.frames, s.frames_per_batch),
        auto_register_policy_transforms=False,
    )

    if rng_state is not None:  # after the collector, whose start may draw random numbers
        torch.set_rng_state(rng_state)

    def evaluate(rollouts=None) -> dict:
        # seeded per evaluation, so that a resumed run evaluates on the same episodes
        eval_env.set_seed(derive_seed(cfg.seed, step, "eval", curve.batches))
        return evaluate_policy(
            eval_env, actor, s.eval_episodes, task.max_episode_steps, rollouts=rollouts
        )

    def close():
        collector.shutdown()
        for env in (train_env, eval_env):
            if not env.is_closed:
                env.close()

    pbar = tqdm.tqdm(total=total, initial=curve.frames, desc=step)
    last = time.perf_counter()
    # a run killed after its last batch was checkpointed has nothing left to collect: not
    # even one batch is drawn (it would move the random state the next stage starts from)
    for data in collector if curve.frames < total else ():
        fault_point(f"{step}/collected")
        with timeit("train"):
            info = algo.update(data)
        collector.update_policy_weights_()
        keys = info.keys() if algo.curve_keys is None else algo.curve_keys
        point = curve.record(data, {k: info[k] for k in keys})
        pbar.update(data.numel())
        metrics = curve.metrics(point)
        metrics.update({f"{step}/{k}": v for k, v in info.items() if isinstance(v, float)})
        if curve.batches % s.eval_every_batches == 0 or curve.frames >= total:
            with timeit("eval"):
                result = evaluate(algo.final_rollouts if curve.frames >= total else None)
            evaluation = curve.record_eval(result)
            metrics["eval/return"] = evaluation["return"]
            metrics["eval/episode_cost"] = evaluation["episode_cost"]
        log_metrics(logger, metrics, curve.frames)
        postfix = {"cost": point["episode_cost"], **{k: info[k] for k in algo.progress_keys}}
        pbar.set_postfix({k: f"{v:.4g}" if isinstance(v, float) else v for k, v in postfix.items()})
        now = time.perf_counter()
        curve.elapsed_s += now - last
        last = now
        with timeit("checkpoint"):
            save_onpolicy_checkpoint(art, curve, train_env, algo, curve_dir=s.curve_dir)
        # Where the batch ended every env's episode, the next ones start from derived seeds,
        # which a run resumed from this checkpoint uses too: it then collects exactly what
        # this one does. (Mid-episode simulator states are not checkpointed: a resumed run
        # restarts the episodes that were running.)
        if ends_episodes(data) and curve.frames < total:
            train_env.set_seed(derive_seed(cfg.seed, step, curve.batches))
            collector.reset()
        stop = cfg.debug.stop_after_frames
        if stop is not None and curve.frames >= stop and curve.frames < total:
            print(f"[{step}] stopping after {curve.frames} frames (debug.stop_after_frames)")
            pbar.close()
            close()
            return {"interrupted_at": curve.frames}
    pbar.close()
    if algo.final_rollouts is not None and not algo.final_rollouts:
        # resumed after its last batch's checkpoint: the same final evaluation again (the
        # same seed, a deterministic policy), for its rollouts; the curve already has it
        with timeit("eval"):
            evaluate(algo.final_rollouts)
    close()

    art.save("policy.pt", actor.state_dict())
    summary = curve.summary(
        algorithm=step,
        task=cfg.env.task,
        seed=cfg.seed,
        eval_episodes=s.eval_episodes,
        **algo.summary(),
        times_s_per_call=timeit.todict(),
    )
    curve.write(cfg.run_dir if s.curve_dir is None else s.curve_dir, summary)
    art.mark_done(summary)
    skip = ("times_s_per_call", "eval_curve", "steps_to_limit_definition")
    brief = {k: v for k, v in summary.items() if k not in skip}
    print(f"[{step}] done: {json.dumps(brief, default=float)}")
    return summary
