"""Step I of the curriculum: SAC on the constraint-free twin, and the dynamics model.

SAC (TorchRL's SACLoss) learns pi_free on the task's constraint-free twin; every transition
goes to a replay buffer; then a DynamicsModel is fitted on all of them with a held-out
validation split and early stopping (thesis Algorithm 3, lines 1-3). Artifacts in
``<run_dir>/step1_free/``: pi_free.pt, dynamics.pt, data_<n>/ (the transitions),
dynamics_history.json and dynamics_loss.png, done.json (the summary). A rerun skips a finished
step and otherwise resumes from its last checkpoint (one per collector batch) without losing
collected transitions.

    python recipes/curriculum/step1_free.py [overrides, e.g. collector.total_frames=5000]
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

# the repository root, so that the shared recipe glue imports as recipes.common
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


import hydra
import torch
import tqdm
from omegaconf import DictConfig
from torchrl._utils import timeit

from recipes.common import (
    StepArtifacts,
    derive_seed,
    ends_episodes,
    evaluate_policy,
    fault_point,
    finish_step,
    log_metrics,
    make_dynamics_model,
    make_replay_buffer,
    make_sac_loss,
    make_sac_optimizer,
    make_step_logger,
    set_num_threads,
    task_measures,
)
from recipes.common.config_schemas import check_recipe_config
from recipes.common.factories import (
    make_collector,
    make_free_agent,
    reseed_collector,
    sac_update,
)
from recipes.common.hindsight import (
    add_achieved_goals,
    make_hindsight_replay_buffer,
    rescore_terminations,
)
from torchrl_safe.diagnostics import plot_dynamics_history
from torchrl_safe.envs import get_task, make_env
from torchrl_safe.models import DynamicsTrainer, train_val_gap

STEP = "step1_free"


def run(cfg: DictConfig) -> dict:
    # the whole config, and the values this run_dir's Step I was made with, before any work
    check_recipe_config(cfg, recipe="curriculum", steps=[STEP], store=STEP)
    set_num_threads(cfg)
    art = StepArtifacts(cfg.run_dir, STEP)
    if art.is_done():
        return art.skip()
    task = get_task(cfg.env.task)
    policy_keys = ["observation", *task.context_keys]
    torch.manual_seed(cfg.seed)

    train_env = make_env(cfg.env.task, constrained=False, seed=cfg.seed, device=cfg.env.device)
    # pi_free and its critics: the raw entries with the task's features, or the task's free
    # features alone (network.free_inputs)
    actor, qvalue = make_free_agent(cfg, train_env, policy_keys)
    loss, target_updater = make_sac_loss(
        actor, qvalue, cfg.optim.gamma, cfg.optim.target_update_polyak, cfg.optim.alpha_init
    )
    optimizer = make_sac_optimizer(loss, cfg.optim.lr)
    # on a goal task, a share of every SAC batch can take a goal the episode reached later
    # (recipes/common/hindsight.py); the storage keeps the transitions as collected
    hindsight = cfg.replay_buffer.hindsight_ratio > 0
    if hindsight:
        replay_buffer = make_hindsight_replay_buffer(
            cfg.replay_buffer.size,
            cfg.replay_buffer.batch_size,
            task,
            cfg.replay_buffer.hindsight_ratio,
        )
    else:
        replay_buffer = make_replay_buffer(cfg.replay_buffer.size, cfg.replay_buffer.batch_size)
    logger = make_step_logger(cfg, STEP)

    collected, batches, curve = 0, 0, []  # curve: (real steps, mean episode return)
    # resume: weights, optimiser, counters, the random state and every transition, checked
    # against what the checkpoint recorded (a damaged or orphaned buffer is refused)
    checkpoint = art.load_checkpoint(buffer=replay_buffer)
    if checkpoint is not None:
        loss.load_state_dict(checkpoint["loss"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        collected, batches = checkpoint["collected"], checkpoint["batches"]
        curve = checkpoint["curve"]
        print(f"[{STEP}] resuming at {collected} frames ({len(replay_buffer)} transitions)")
        # the episodes an uninterrupted run starts after this checkpoint (see below)
        train_env.set_seed(derive_seed(cfg.seed, STEP, batches))

    total = cfg.collector.total_frames
    collector = make_collector(
        train_env,
        actor,
        frames_per_batch=cfg.collector.frames_per_batch,
        total_frames=max(total - collected, cfg.collector.frames_per_batch),
        init_random_frames=max(cfg.collector.init_random_frames - collected, 0),
        # num_workers > 1: processes, each with its own free twin, seeded from `seed`
        num_workers=cfg.collector.num_workers,
        env_fn=functools.partial(make_env, cfg.env.task, constrained=False, device=cfg.env.device),
        seed=cfg.seed if checkpoint is None else derive_seed(cfg.seed, STEP, batches),
    )
    if checkpoint is not None:  # after the collector, whose start may draw random numbers
        torch.set_rng_state(checkpoint["torch_rng"])
    updates_per_batch = int(cfg.collector.frames_per_batch * cfg.optim.utd_ratio)
    pbar = tqdm.tqdm(total=total, initial=collected, desc=STEP)
    # a run killed after its last batch was checkpointed has nothing left to collect: not
    # even one batch is drawn (it would move the random state the next stage starts from)
    for data in collector if collected < total else ():
        with timeit("collect/extend"):
            boundary = ends_episodes(data)
            # the collector's trajectory ids restart with a resumed collector: not stored
            data = data.reshape(-1).exclude("collector")
            if hindsight:
                add_achieved_goals(data, task)
            replay_buffer.extend(data)
        collected += data.numel()
        batches += 1
        fault_point(f"{STEP}/collected")
        pbar.update(data.numel())
        metrics = {}
        if collected >= cfg.collector.init_random_frames:
            with timeit("train"):
                for _ in range(updates_per_batch):
                    batch = replay_buffer.sample()
                    if hindsight:  # a relabelled step that reaches its new goal ends there
                        rescore_terminations(batch, task)
                    loss_td = sac_update(loss, optimizer, target_updater, batch)
            collector.update_policy_weights_()
            metrics.update(
                {
                    "train/loss_actor": loss_td["loss_actor"],
                    "train/loss_qvalue": loss_td["loss_qvalue"],
                    "train/alpha": loss_td["alpha"],
                }
            )
        done = data["next", "done"].squeeze(-1)
        if done.any():
            episode_rewards = data["next", "episode_reward"][done]
            metrics["train/episode_reward"] = episode_rewards
            curve.append((collected, float(episode_rewards.mean())))
        log_metrics(logger, metrics, collected)
        if batches % cfg.eval.checkpoint_every == 0 or collected >= total:
            with timeit("checkpoint"):
                art.save_checkpoint(
                    {
                        "loss": loss.state_dict(),
                        "optimizer": optimizer.state_dict(),
                        "collected": collected,
                        "batches": batches,
                        "curve": curve,
                        "torch_rng": torch.get_rng_state(),
                    },
                    buffer=replay_buffer,
                )
                # Where the batch ended every episode, the next ones start from derived seeds,
                # which a run resumed from this checkpoint uses too: it then collects exactly
                # what this one does. (A simulator's mid-episode state is not checkpointed: a
                # resumed run restarts the episodes that were running.)
                if boundary and collected < total:
                    reseed_collector(collector, train_env, derive_seed(cfg.seed, STEP, batches))
        stop = cfg.debug.stop_after_frames
        if stop is not None and collected >= stop and collected < total:
            print(f"[{STEP}] stopping after {collected} frames (debug.stop_after_frames)")
            collector.shutdown()
            train_env.close()
            return {"interrupted_at": collected}
    pbar.close()
    collector.shutdown()
    train_env.close()

    with timeit("dynamics"):
        model = make_dynamics_model(
            train_env,
            cfg.dynamics.hidden_sizes,
            cfg.dynamics.ensemble_size,
            cfg.network.activation,
        )
        trainer = DynamicsTrainer(
            model,
            lr=cfg.dynamics.lr,
            batch_size=cfg.dynamics.batch_size,
            max_epochs=cfg.dynamics.max_epochs,
            patience=cfg.dynamics.patience,
            val_fraction=cfg.dynamics.val_fraction,
            seed=cfg.seed,
            logger=logger,
        )
        fault_point(f"{STEP}/dynamics")
        history = trainer.fit(replay_buffer)
    art.save("dynamics.pt", model.state_dict())
    art.save("pi_free.pt", actor.state_dict())
    art.write_json("dynamics_history.json", history)
    plot_dynamics_history(history, art.path("dynamics_loss.png"))

    with timeit("eval"):
        episodes, steps = cfg.eval.episodes, task.max_episode_steps
        free_env = make_env(cfg.env.task, constrained=False, seed=cfg.seed + 10_000)
        metrics = task.episode_metrics
        free = evaluate_policy(free_env, actor, episodes, steps, metrics=metrics)
        constrained_env = make_env(cfg.env.task, constrained=True, seed=cfg.seed + 10_000)
        constrained = evaluate_policy(constrained_env, actor, episodes, steps, metrics=metrics)
        free_env.close()
        constrained_env.close()
    gap = train_val_gap(history)
    summary = {
        "real_steps": collected,
        "transitions": len(replay_buffer),
        "pi_free_return_free_twin": free["return"],
        "pi_free_return_constrained": constrained["return"],
        "pi_free_violations_per_episode_constrained": constrained["violations"],
        "pi_free_violating_episodes_constrained": constrained["violating_episodes"],
        # the task's own measures of pi_free (Racecar: goal_reached, Ant: x_displacement)
        "pi_free_metrics_free_twin": task_measures(free),
        "pi_free_metrics_constrained": task_measures(constrained),
        "eval_episodes": episodes,
        "dynamics_epochs": len(history),
        "dynamics_best_val_loss": gap["best_val_loss"],
        "dynamics_best_train_loss": gap["best_train_loss"],
        "return_curve": curve,
    }
    return finish_step(art, logger, summary, collected)


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig):
    run(cfg)


if __name__ == "__main__":
    main()
