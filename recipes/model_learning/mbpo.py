"""MBPO (thesis Algorithm 2; Janner et al., 2019): SAC on real and branched model data.

Real steps come one at a time from the SAC policy (uniformly random actions for the first
``collector.init_random_steps``). Every ``model.train_every`` real steps a probabilistic
ensemble is refitted on all real data with a validation split (its validation loss is Figure
3.4); every ``rollout.branch_every`` steps ``rollout.per_step * rollout.branch_every``
rollouts of ``k = rollout.horizon`` steps are branched from real states into the model buffer
(:class:`~torchrl_safe.envs.BranchedRollouts`); every real step runs ``sac.utd`` SAC updates
on minibatches of ``sac.real_ratio`` real and model rows. At the end of every epoch
(``collector.steps_per_epoch`` real steps) the deterministic policy is evaluated (Figure 3.3),
and the run is checkpointed; a rerun resumes from there and equals an uninterrupted run.

Files in ``<run_dir>/mbpo/``: ``curve.json`` (one record per epoch), ``fits.json`` (one per
model refit), ``mbpo.png`` (both figures), ``done.json`` (the summary: returns, steps/s of the
whole loop and where the time went), ``policy.pt``; while running ``checkpoint.pt`` (weights,
optimisers, the model buffer) and ``data_<n>/`` (the real buffer).

    python recipes/model_learning/mbpo.py [overrides, e.g. collector.total_steps=5000]
"""

from __future__ import annotations

import sys
import time
from collections import defaultdict
from pathlib import Path

# the repository root, so that the shared recipe glue imports as recipes.common
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import hydra
import torch
from omegaconf import DictConfig
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type

from recipes.common import (
    StepArtifacts,
    derive_seed,
    log_metrics,
    make_sac_agent,
    make_sac_loss,
    make_sac_optimizer,
    make_step_logger,
    set_num_threads,
)
from recipes.common.config_schemas import check_recipe_config
from recipes.common.factories import sac_update
from recipes.common.model_based_trpo import (
    fit_dynamics,
    make_locomotion_model_env,
    real_episode_rewards,
)
from recipes.common.onpolicy_curve import write_json_atomic
from torchrl_safe.diagnostics.mbpo import plot_mbpo
from torchrl_safe.envs import TRANSITION_KEYS, BranchedRollouts, make_locomotion_env
from torchrl_safe.models import DynamicsModel, DynamicsTrainer

STEP = "mbpo"
PARTS = ("env_s", "model_s", "rollout_s", "sac_s", "eval_s", "checkpoint_s")


def horizon_at(cfg, epoch: int) -> int:
    """MBPO's rollout length at ``epoch``: linear from k_a to k_b between epochs a and b."""
    schedule = cfg.rollout.horizon_schedule
    if schedule is None:
        return cfg.rollout.horizon
    a, b, k_a, k_b = schedule
    frac = min(max((epoch - a) / (b - a), 0.0), 1.0)
    return int(round(k_a + frac * (k_b - k_a)))


def make_model(cfg, env) -> tuple[DynamicsModel, DynamicsTrainer]:
    obs_dim = env.observation_spec["observation"].shape[-1]
    model = DynamicsModel(
        obs_dim,
        env.action_spec.shape[-1],
        hidden_sizes=tuple(cfg.model.hidden_sizes),
        ensemble_size=cfg.model.ensemble_size,
        probabilistic=True,
        sample=True,  # MBPO's rollouts sample each next state from the member's Gaussian
    )
    trainer = DynamicsTrainer(
        model,
        lr=cfg.model.lr,
        weight_decay=cfg.model.weight_decay,
        batch_size=cfg.model.batch_size,
        max_epochs=cfg.model.max_epochs,
        val_fraction=cfg.model.val_fraction,
        patience=cfg.model.patience,
        seed=cfg.seed,
    )
    return model, trainer


def run(cfg: DictConfig) -> dict:
    check_recipe_config(cfg, recipe="mbpo", steps=[STEP], store=STEP)
    set_num_threads(cfg)
    art = StepArtifacts(cfg.run_dir, STEP)
    if art.is_done():
        return art.skip()
    torch.manual_seed(cfg.seed)
    env_id, col = cfg.env.env_id, cfg.collector
    env = make_locomotion_env(env_id, seed=cfg.seed)
    eval_env = make_locomotion_env(env_id, seed=derive_seed(cfg.seed, "eval"))
    actor, qvalue = make_sac_agent(env, cfg.sac.hidden_sizes, cfg.sac.activation)
    loss, target_updater = make_sac_loss(
        actor,
        qvalue,
        cfg.sac.gamma,
        cfg.sac.target_update_polyak,
        cfg.sac.alpha_init,
        target_entropy=cfg.sac.target_entropy,
    )
    optimizer = make_sac_optimizer(loss, cfg.sac.lr)
    model, trainer = make_model(cfg, env)
    generator = torch.Generator()
    epochs = col.total_steps // col.steps_per_epoch
    branched = BranchedRollouts(
        make_locomotion_model_env(model, env, env_id),
        actor,
        horizon=horizon_at(cfg, 0),
        retain_epochs=cfg.rollout.retain_epochs,
        starts_per_epoch=cfg.rollout.per_step * col.steps_per_epoch,
        generator=generator,
    )
    # sampled with explicit sizes (the real share of each minibatch): no default batch size
    real = TensorDictReplayBuffer(storage=LazyTensorStorage(col.total_steps))
    logger = make_step_logger(cfg, STEP)

    curve, fits, start, timer = [], [], 0, defaultdict(float)
    state = art.load_checkpoint(buffer=real)
    if state is not None:
        loss.load_state_dict(state["loss"])
        optimizer.load_state_dict(state["optimizer"])
        model.load_state_dict(state["model"])
        trainer.optimizer.load_state_dict(state["model_optimizer"])  # warm-started fits
        branched.load_state_dict(state["branched"])
        curve, fits, start = state["curve"], state["fits"], state["epoch"]
        timer.update(state["timer"])
        print(f"[{STEP}] resuming at epoch {start} ({len(real)} real steps)")

    def tick(part, t0):
        timer[part] += time.perf_counter() - t0
        return time.perf_counter()

    for epoch in range(start, epochs):
        # every epoch starts from seeds of its own: a resumed run draws what an uninterrupted
        # one would (an epoch of 1,000 steps is one HalfCheetah episode: nothing is cut)
        seed = derive_seed(cfg.seed, STEP, epoch)
        torch.manual_seed(seed)
        generator.manual_seed(seed)
        env.set_seed(derive_seed(seed, "env"))
        eval_env.set_seed(derive_seed(seed, "eval"))
        branched.set_horizon(horizon_at(cfg, epoch))
        td = env.reset()
        returns, stats, info = [], defaultdict(list), None
        for _ in range(col.steps_per_epoch):
            t0 = time.perf_counter()
            steps = len(real)
            with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
                td = env.rand_action(td) if steps < col.init_random_steps else actor(td)
                td, next_td = env.step_and_maybe_reset(td)
            real.extend(td.select(*TRANSITION_KEYS).unsqueeze(0))
            if td["next", "done"].item():
                returns.append(float(td["next", "episode_reward"]))
            td, steps = next_td, steps + 1
            t0 = tick("env_s", t0)
            if steps < col.init_random_steps:
                continue
            if steps % cfg.model.train_every == 0:
                fit = fit_dynamics(trainer, real)
                fits.append({"real_steps": steps, **fit})
                t0 = tick("model_s", t0)
            if steps % cfg.rollout.branch_every == 0:
                num = cfg.rollout.per_step * cfg.rollout.branch_every
                for key, value in branched.branch(real, num).items():
                    stats[key].append(value)
                t0 = tick("rollout_s", t0)
            for _ in range(cfg.sac.utd):
                batch = branched.sample(real, cfg.sac.batch_size, cfg.sac.real_ratio)
                info = sac_update(loss, optimizer, target_updater, batch)
            tick("sac_s", t0)

        t0 = time.perf_counter()
        rewards = real_episode_rewards(eval_env, actor, cfg.eval.episodes, cfg.eval.horizon)
        eval_returns = [float(r.sum()) for r in rewards]
        t0 = tick("eval_s", t0)
        last_fit = fits[-1] if fits else {}
        record = {
            "epoch": epoch + 1,
            "real_steps": len(real),
            "eval_return": sum(eval_returns) / len(eval_returns),
            "train_return": sum(returns) / len(returns) if returns else float("nan"),
            "horizon": branched.horizon,
            "model_rows": len(branched),
            "model_val_loss": last_fit.get("val_loss", float("nan")),
            "model_val_mse": last_fit.get("val_mse", float("nan")),
            "imagined_reward": _mean(stats["mean_reward"]),
            "ended_early": sum(stats["ended_early"]),
            "loss_actor": float(info["loss_actor"].detach()) if info is not None else float("nan"),
            "loss_qvalue": float(info["loss_qvalue"].detach())
            if info is not None
            else float("nan"),
            "alpha": float(info["alpha"].detach()) if info is not None else float("nan"),
            **{k: timer[k] for k in PARTS},  # cumulative seconds of each part of the loop
        }
        curve.append(record)
        log_metrics(logger, {k: v for k, v in record.items() if k != "epoch"}, len(real))
        print(
            f"[{STEP}] epoch {epoch + 1}/{epochs}: {len(real)} steps, eval return "
            f"{record['eval_return']:.1f}, val loss {record['model_val_loss']:.3f}, "
            f"{len(branched)} model rows, {sum(timer.values()):.0f} s so far",
            flush=True,
        )
        write_json_atomic(art.path("curve.json"), curve)
        write_json_atomic(art.path("fits.json"), fits)
        timer["checkpoint_s"] += time.perf_counter() - t0  # this save's own time: the next one's
        art.save_checkpoint(
            {
                "loss": loss.state_dict(),
                "optimizer": optimizer.state_dict(),
                "model": model.state_dict(),
                "model_optimizer": trainer.optimizer.state_dict(),
                "branched": branched.state_dict(),
                "curve": curve,
                "fits": fits,
                "epoch": epoch + 1,
                "timer": dict(timer),
            },
            buffer=real,
        )
        stop = cfg.debug.stop_after_iterations
        if stop is not None and epoch + 1 >= stop and epoch + 1 < epochs:
            print(f"[{STEP}] debug.stop_after_iterations={stop}: stopping here")
            sys.exit(3)

    art.save("policy.pt", actor.state_dict())
    plot_mbpo(curve, fits, art.path("mbpo.png"))
    loop_s = sum(timer.values())
    summary = {
        "env_id": env_id,
        "real_steps": len(real),
        "epochs": len(curve),
        "final_eval_return": curve[-1]["eval_return"],
        "best_eval_return": max(r["eval_return"] for r in curve),
        "eval_return_at": {str(r["real_steps"]): r["eval_return"] for r in curve},
        "model_fits": len(fits),
        "first_val_loss": fits[0]["val_loss"] if fits else None,
        "final_val_loss": fits[-1]["val_loss"] if fits else None,
        "final_val_mse": fits[-1]["val_mse"] if fits else None,
        "loop_s": loop_s,
        "steps_per_s": len(real) / loop_s if loop_s else None,
        "time_s": {k: timer[k] for k in PARTS},
        "time_share": {k: timer[k] / loop_s for k in PARTS} if loop_s else {},
    }
    art.mark_done(summary)
    for e in (env, eval_env):
        e.close()
    return summary


def _mean(values) -> float:
    values = [v for v in values if v == v]
    return sum(values) / len(values) if values else float("nan")


@hydra.main(config_path=".", config_name="mbpo", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
