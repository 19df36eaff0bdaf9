"""The resumable DAgger round loop of Steps II and III, and the recipes' logger from a config.

A round is one batch of TorchRL's :class:`~torchrl.collectors.Collector` running a
:class:`~torchrl_safe.imitation.DAggerPolicy` on the real env, then
:func:`~torchrl_safe.imitation.aggregate_and_fit` on its labelled states.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase
from torchrl._utils import timeit
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType

from recipes.common.checkpoint import DamagedRunError, StepArtifacts, derive_seed
from recipes.common.factories import log_metrics, make_logger
from recipes.common.faults import fault_point
from recipes.common.onpolicy_curve import finished_values
from torchrl_safe.imitation import DAggerPolicy, aggregate_and_fit
from torchrl_safe.transforms import ViolationCounter

if TYPE_CHECKING:
    from omegaconf import DictConfig

__all__ = [
    "dagger_settings",
    "dagger_totals",
    "finish_step",
    "make_step_logger",
    "round_returns",
    "round_violations",
    "run_dagger_rounds",
]


def make_step_logger(cfg: DictConfig, step: str):
    """The logger of one step, under ``<run_dir>/logs/<step>``, configured by ``cfg.logger``."""
    return make_logger(
        cfg.logger.backend,
        step,
        f"{cfg.run_dir}/logs",
        project=cfg.logger.project,
        wandb_mode=cfg.logger.wandb_mode,
        config=OmegaConf.to_container(cfg, resolve=True),
    )


def round_violations(data: TensorDictBase, key: str = "total_violations") -> float:
    """The violations of one collected batch, read from the env's ViolationCounter alone.

    The counter's total never resets, so the batch's violations are its total after the last
    step minus its total before the first one (summed over the batch's envs).
    """
    for where in ((key,), ("next", key)):
        if where not in data.keys(True):
            raise KeyError(
                f"round_violations: the batch has no {where!r}; append a ViolationCounter "
                "to the real env."
            )
    before = data.get(key)[..., 0]
    after = data.get(("next", key))[..., -1]
    return float((after - before).sum())


def round_returns(data: TensorDictBase, key: str = "episode_reward") -> dict:
    """The true task returns of the episodes that ended in one collected batch.

    Read from ``("next", key)`` at the steps whose ``("next", "done")`` is set (``make_env``'s
    :class:`~torchrl.envs.RewardSum` writes the running return as ``episode_reward``); a
    round starts with a reset, so an episode still open at the batch's end is left out.
    Returns ``episode_return`` (their mean, NaN when none ended) and ``episodes`` (how many).
    This is Figure 4.7's quantity: the rewards the curriculum really collects while it learns.
    """
    if ("next", key) not in data.keys(True):
        raise KeyError(
            f"round_returns: the batch has no ('next', {key!r}); put a RewardSum on the "
            "real env (make_env does)."
        )
    ended = finished_values(data, key)
    mean = sum(ended) / len(ended) if ended else math.nan
    return {"episode_return": mean, "episodes": len(ended)}


def run_dagger_rounds(
    art: StepArtifacts,
    env: EnvBase,
    policy: DAggerPolicy,
    loss_module: torch.nn.Module,
    *,
    counter: ViolationCounter,
    rounds: int,
    steps_per_round: int,
    beta: float,
    epochs: int,
    batch_size: int = 256,
    logger=None,
    atol: float = 0.1,
    seed: int | None = None,
    tracked: Sequence[tuple[object, str]] = (),
    after_round: Callable[[int], dict] | None = None,
    prior: TensorDictBase | Callable[[], TensorDictBase | None] | None = None,
    extra_labels: Callable[[int, TensorDictBase], TensorDictBase | None] | None = None,
    extra_per_round: int = 0,
) -> list[dict]:
    """Runs DAgger rounds on ``env`` until ``rounds`` are done, checkpointing after each one.

    Round ``i`` collects ``steps_per_round`` env steps with ``policy.beta = beta ** i`` (round
    0 is expert-only), then aggregates its labelled states and refits ``loss_module`` on the
    whole buffer (Adam, lr 1e-3). Each round starts with a reset of ``env``, so that episodes
    (and an open-loop planner's queue, dropped at ``step_count == 0``) start fresh.

    A checkpoint of an earlier invocation (round index, history, learner, loss module,
    optimiser, replay buffer, the coin's generator and the env's violation ``counter``) is
    loaded first, so an interrupted step resumes after its last finished round; a round cut
    short is collected again. The per-round reports (``round``, ``beta``, ``steps``,
    ``frames``, ``agreement``, ``learner_tried``, ``learner_executed``, ``learner_rejected``,
    ``violations``, ``episode_return`` and ``episodes`` (:func:`round_returns`: the true task
    return of the round's finished episodes, where the env carries ``make_env``'s
    ``episode_reward``), ``loss``, the loss's own scalars, ``updates``, ``buffer_size``) go to
    ``logger`` as ``dagger/<name>`` and to ``dagger_history.json``.

    With ``seed``, ``env`` is reseeded before every round (``derive_seed(seed, step,
    round)``) and the checkpoint holds torch's random state too, so that a resumed step
    collects and fits exactly what an uninterrupted one does. ``tracked`` names plain
    counters the step reports, as ``(object, attribute)`` pairs (e.g. a planner's
    ``planned_calls``): they are checkpointed with the rounds and restored on resume.
    ``after_round(index)``, if given, runs after each round's fit; its entries join the
    round's report (e.g. an evaluation of the learner: a learning curve).

    ``prior``, if given, is a flat tensordict of labelled states (the entries
    ``policy.labelled`` writes) put in the buffer before round 0, so that every fit trains on
    them too: states the rounds may never visit, labelled by a cheaper rule. A resumed step
    finds them in its checkpointed buffer. ``prior`` may also be a function returning that
    tensordict (or ``None``): it is then called only when the step starts afresh, so that a
    resumed step does not label them again.

    ``extra_labels(index, labelled)``, if given, runs after round ``index`` is collected and
    labelled, before the fit: it gets the round's labelled states and returns more of them
    (the same entries; at most ``extra_per_round``, which sizes the buffer) or ``None``, and
    those join the buffer with the round's own (e.g. states the learner would reach in the
    learned model, labelled by the expert: no real steps). Their number is reported as
    ``extra_labels``; they are in the checkpointed buffer, so a resumed step keeps them.
    """
    frames = steps_per_round * max(env.batch_size.numel(), 1)
    checkpoint = art.load_checkpoint()
    if checkpoint is not None and "prior_size" in checkpoint:
        extra = checkpoint["prior_size"]  # the prior is in the checkpointed buffer already
    else:
        if callable(prior):  # no checkpoint (or one written before prior_size): label now
            prior = prior()
        extra = 0 if prior is None else prior.numel()
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(
            rounds * (frames + extra_per_round) + extra,
            **({"device": env.device} if env.device else {}),
        )
    )
    params = [p for p in loss_module.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=1e-3)
    history: list[dict] = []
    if checkpoint is not None:
        history = [dict(r) for r in checkpoint["history"]]
        policy.learner.load_state_dict(checkpoint["learner"])
        loss_module.load_state_dict(checkpoint["loss_module"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        buffer.extend(checkpoint["replay_buffer"])
        policy.generator.set_state(checkpoint["generator"])
        counter.load_state_dict(checkpoint["violation_counter"])
        for (owner, name), value in zip(tracked, checkpoint.get("tracked", ()), strict=True):
            setattr(owner, name, value)
        if seed is not None and "torch_rng" not in checkpoint:
            raise DamagedRunError(
                f"{art.path('checkpoint.pt')}: has no random state (written by another "
                f"version); delete {art.dir} to run step {art.step!r} again."
            )
        print(f"[{art.step}] resuming after round {checkpoint['round']}")
    elif prior is not None:
        buffer.extend(prior)
    start = len(history)
    if start < rounds:
        policy.beta = float(beta) ** start
        if seed is not None:  # the round's episodes, whether this run resumed or not
            env.set_seed(derive_seed(seed, art.step, start))
        # no buffers: the collector would run the policy (the planner) once to find its
        # outputs; the policy is trusted as it is (it runs under no_grad on the env's device)
        collector = Collector(
            env,
            policy,
            frames_per_batch=frames,
            total_frames=(rounds - start) * frames,
            exploration_type=ExplorationType.DETERMINISTIC,
            use_buffers=False,
            trust_policy=True,
            auto_register_policy_transforms=False,
        )
        if checkpoint is not None and seed is not None:
            torch.set_rng_state(checkpoint["torch_rng"])  # after the collector's start
        batches = iter(collector)
        try:
            for index in range(start, rounds):
                with timeit("dagger_round"):
                    data = next(batches)
                    fault_point(f"{art.step}/round_collected")
                    report = {"round": index, "beta": policy.beta, "steps": steps_per_round}
                    report.update(policy.round_report(data, atol=atol))
                    report["violations"] = round_violations(data)
                    if ("next", "episode_reward") in data.keys(True):
                        report.update(round_returns(data))
                    labelled = policy.labelled(data, loss_module.in_keys)
                    if extra_labels is not None:
                        more = extra_labels(index, labelled)
                        report["extra_labels"] = 0 if more is None else more.numel()
                        if more is not None and more.numel():
                            if more.numel() > extra_per_round:
                                raise ValueError(
                                    f"extra_labels returned {more.numel()} states for round "
                                    f"{index}, more than extra_per_round={extra_per_round}."
                                )
                            labelled = torch.cat([labelled, more.select(*labelled.keys())])
                    report.update(
                        aggregate_and_fit(
                            buffer,
                            labelled,
                            loss_module,
                            optimizer,
                            epochs=epochs,
                            batch_size=batch_size,
                        )
                    )
                if after_round is not None:
                    report.update(after_round(index))
                history.append(report)
                metrics = {f"dagger/{k}": v for k, v in report.items() if k != "round"}
                log_metrics(logger, metrics, index)
                scalars = ", ".join(f"{k}={v:.3g}" for k, v in report.items())
                print(f"[{art.step}] round {index}: {scalars}")
                art.save_checkpoint(
                    {
                        "round": index + 1,
                        "history": history,
                        "learner": policy.learner.state_dict(),
                        "loss_module": loss_module.state_dict(),
                        "optimizer": optimizer.state_dict(),
                        # the stored states, not the storage's state_dict: a rerun with more
                        # rounds gets a larger buffer, which a smaller saved storage would shrink
                        "replay_buffer": buffer[:],
                        "generator": policy.generator.get_state(),
                        "violation_counter": counter.state_dict(),
                        "torch_rng": torch.get_rng_state(),
                        "tracked": [getattr(owner, name) for owner, name in tracked],
                        "prior_size": extra,
                    }
                )
                if index + 1 < rounds:
                    policy.beta = float(beta) ** (index + 1)
                    if seed is not None:
                        env.set_seed(derive_seed(seed, art.step, index + 1))
                    collector.reset()  # the next round starts new episodes
        finally:
            collector.shutdown(close_env=False)
    art.write_json("dagger_history.json", history)
    return history


def dagger_settings(section) -> dict:
    """The round loop's settings from a config section (``safeguard`` of Step II,
    ``mixture`` of Step III): ``rounds``, ``steps_per_round``, ``beta`` and ``epochs``, as
    keywords of :func:`run_dagger_rounds`."""
    return {key: section[key] for key in ("rounds", "steps_per_round", "beta", "epochs")}


def dagger_totals(history: list[dict]) -> dict:
    """``real_steps`` and ``violations`` summed over the rounds of :func:`run_dagger_rounds`."""
    return {
        "real_steps": sum(r["frames"] for r in history),
        "violations": sum(r.get("violations", 0.0) for r in history),
    }


def finish_step(art: StepArtifacts, logger, summary: dict, step: int) -> dict:
    """Adds the step's ``timeit`` timings as ``times_s``, logs the summary's scalars as
    ``eval/*`` at ``step``, marks the step done and prints it.

    Lists and dicts (curves, timings) go to ``done.json`` only.
    """
    summary = {**summary, "times_s": timeit.todict()}
    scalars = {k: v for k, v in summary.items() if isinstance(v, (int, float))}
    log_metrics(logger, {f"eval/{k}": v for k, v in scalars.items()}, step)
    art.mark_done(summary)
    print(f"[{art.step}] done: {json.dumps(scalars)}")
    return summary
