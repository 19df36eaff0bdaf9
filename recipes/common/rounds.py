"""The resumable round loop of Steps II and III and the recipes' logger from a config."""

from __future__ import annotations

import json

from omegaconf import DictConfig, OmegaConf
from torchrl._utils import timeit
from torchrl.envs import Transform

from recipes.common.checkpoint import StepArtifacts
from recipes.common.factories import log_metrics, make_logger
from torchrl_safe.imitation import DAgger

__all__ = ["make_step_logger", "run_dagger_rounds", "finish_step"]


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


def run_dagger_rounds(
    dagger: DAgger,
    art: StepArtifacts,
    num_rounds: int,
    steps_per_round: int,
    counter: Transform,
) -> list[dict]:
    """Runs DAgger until ``num_rounds`` rounds are done, checkpointing after each one.

    A checkpoint of an earlier invocation (the DAgger state with its replay buffer, and the
    real env's violation ``counter``) is loaded first, so an interrupted step resumes after its
    last finished round. The per-round reports are written to ``dagger_history.json``.
    """
    checkpoint = art.load_checkpoint()
    if checkpoint is not None:
        dagger.load_state_dict(checkpoint["dagger"])
        counter.load_state_dict(checkpoint["violation_counter"])
        print(f"[{art.step}] resuming after round {dagger.round}")
    while dagger.round < num_rounds:
        with timeit("dagger_round"):
            (report,) = dagger.run(1, steps_per_round)
        scalars = ", ".join(
            f"{k}={v:.3g}" for k, v in report.items() if isinstance(v, (int, float))
        )
        print(f"[{art.step}] round {report['round']}: {scalars}")
        art.save_checkpoint(
            {"dagger": dagger.state_dict(), "violation_counter": counter.state_dict()}
        )
    history = dagger.history
    art.path("dagger_history.json").write_text(json.dumps(history, indent=1, default=float))
    return history


def finish_step(art: StepArtifacts, logger, summary: dict, step: int) -> dict:
    """Logs the summary's scalars as ``eval/*`` at ``step``, marks the step done, prints it.

    Lists and dicts (curves, timings) go to ``done.json`` only.
    """
    scalars = {k: v for k, v in summary.items() if isinstance(v, (int, float))}
    log_metrics(logger, {f"eval/{k}": v for k, v in scalars.items()}, step)
    art.mark_done(summary)
    print(f"[{art.step}] done: {json.dumps(scalars)}")
    return summary
