"""CPO on a constrained task: the model-free baseline the curriculum is compared with.

Constrained Policy Optimization (Achiam et al., 2017; ``torchrl_safe.objectives.CPOLoss``)
on on-policy batches ``[envs, T]`` from a TorchRL ``Collector`` over ``env.num_envs`` copies
of the constrained task. The per-step cost is the env's ``("next", "cost")``; the limit
``constraint.cost_limit`` bounds the expected undiscounted episode cost. Per batch it logs the
real env steps, the mean task return and episode cost of the episodes that ended in the
batch, the cumulative violations (the sum of every cost so far), and CPO's KL, step size,
case and dual variables; every ``eval.every_batches`` batches it evaluates the policy
deterministically.

Files in ``<run_dir>``: ``curve.json`` (one dict per batch: steps, return, episode_cost,
cumulative_violations, ...), ``summary.json`` (final numbers, the cumulative violations and
``steps_to_limit``: the real env steps up to the first batch from which the logged mean
episode cost stayed <= the limit for ``constraint.stay_batches`` batches in a row),
``cpo/policy.pt``, ``cpo/done.json`` and, while running, ``cpo/checkpoint.pt`` (one per
batch, atomic). A rerun of a finished run does nothing; an interrupted one resumes from its
last checkpoint.

    python recipes/cpo/cpo.py [overrides, e.g. collector.total_frames=30000]
"""

from __future__ import annotations

import sys
from pathlib import Path

# the repository root, so that the shared recipe glue imports as recipes.common
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import json
import time

import hydra
import torch
import tqdm
from omegaconf import DictConfig
from torchrl._utils import timeit
from torchrl.collectors import Collector

from recipes.common import (
    OnPolicyTracker,
    StepArtifacts,
    evaluate_policy,
    load_onpolicy_checkpoint,
    log_metrics,
    make_onpolicy_agent,
    make_onpolicy_env,
    make_step_logger,
    save_onpolicy_checkpoint,
    scalar_info,
    total_violations,
)
from torchrl_safe.envs import get_task, make_env
from torchrl_safe.objectives import CPOLoss

STEP = "cpo"
# what of CPO's diagnostics goes into curve.json (everything numeric is logged)
CURVE_KEYS = ("kl", "step_size", "case", "lambda", "nu", "loss_critic", "loss_cost_critic")


def make_loss(cfg: DictConfig, actor, critic, cost_critic) -> CPOLoss:
    loss = CPOLoss(
        actor,
        critic,
        cost_critic,
        cost_limit=cfg.constraint.cost_limit,
        max_kl=cfg.optim.max_kl,
        damping=cfg.optim.damping,
        cg_iters=cfg.optim.cg_iters,
        max_backtracks=cfg.optim.max_backtracks,
        backtrack_coeff=cfg.optim.backtrack_coeff,
        critic_lr=cfg.optim.critic_lr,
        critic_epochs=cfg.optim.critic_epochs,
        critic_minibatch_size=cfg.optim.critic_minibatch_size,
    )
    loss.make_value_estimator(
        gamma=cfg.optim.gamma,
        lmbda=cfg.optim.lmbda,
        cost_gamma=cfg.optim.cost_gamma,
        cost_lmbda=cfg.optim.cost_lmbda,
    )
    return loss


def run(cfg: DictConfig) -> dict:
    art = StepArtifacts(cfg.run_dir, STEP)
    if art.is_done():
        print(f"[{STEP}] already done: {art.dir}")
        return art.summary()
    if cfg.collector.frames_per_batch % cfg.env.num_envs:
        raise ValueError(
            f"collector.frames_per_batch ({cfg.collector.frames_per_batch}) must be a multiple "
            f"of env.num_envs ({cfg.env.num_envs}): each env contributes one row of T steps."
        )
    torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    task = get_task(cfg.env.task)
    policy_keys = ["observation", *task.context_keys]

    train_env = make_onpolicy_env(cfg.env.task, cfg.env.num_envs, cfg.seed, device=cfg.env.device)
    actor, critic, cost_critic = make_onpolicy_agent(
        train_env,
        cfg.network.hidden_sizes,
        cfg.network.activation,
        policy_keys,
        cfg.network.init_scale,
    )
    loss = make_loss(cfg, actor, critic, cost_critic)
    tracker = OnPolicyTracker(cfg.constraint.cost_limit, cfg.constraint.stay_batches)
    logger = make_step_logger(cfg, STEP)

    checkpoint = load_onpolicy_checkpoint(art, tracker, train_env)
    if checkpoint is not None:  # resume: weights, critic optimiser, curve, violation count
        loss.load_state_dict(checkpoint["loss"])
        loss.critic_optimizer.load_state_dict(checkpoint["critic_optimizer"])
        print(f"[{STEP}] resuming at {tracker.frames} frames ({tracker.batches} batches)")
        train_env.set_seed(cfg.seed + tracker.frames)  # fresh episodes, not a replay of old ones
    eval_env = make_env(cfg.env.task, constrained=True, seed=cfg.seed + 10_000 + tracker.frames)

    total = cfg.collector.total_frames
    collector = Collector(
        train_env,
        actor,
        frames_per_batch=cfg.collector.frames_per_batch,
        total_frames=max(total - tracker.frames, cfg.collector.frames_per_batch),
        auto_register_policy_transforms=False,
    )

    def close():
        collector.shutdown()
        for env in (train_env, eval_env):
            if not env.is_closed:
                env.close()

    pbar = tqdm.tqdm(total=total, initial=tracker.frames, desc=STEP)
    last = time.perf_counter()
    for data in collector:
        if tracker.frames >= total:
            break
        with timeit("train"):
            info = scalar_info(loss.step(data))
        collector.update_policy_weights_()
        point = tracker.record(data, {k: info[k] for k in CURVE_KEYS})
        pbar.update(data.numel())
        metrics = tracker.metrics(point)
        metrics["train/total_violations"] = total_violations(data)
        metrics.update(
            {f"cpo/{k}": v for k, v in info.items() if isinstance(v, float) and k != "case"}
        )
        if tracker.batches % cfg.eval.every_batches == 0 or tracker.frames >= total:
            with timeit("eval"):
                result = evaluate_policy(eval_env, actor, cfg.eval.episodes, task.max_episode_steps)
            evaluation = tracker.record_eval(result)
            metrics.update({"eval/return": evaluation["return"]})
            metrics.update({"eval/episode_cost": evaluation["episode_cost"]})
        log_metrics(logger, metrics, tracker.frames)
        pbar.set_postfix(
            cost=f"{point['episode_cost']:.2f}", case=point["case"], kl=f"{point['kl']:.4f}"
        )
        now = time.perf_counter()
        tracker.elapsed_s += now - last
        last = now
        with timeit("checkpoint"):
            save_onpolicy_checkpoint(
                art,
                tracker,
                train_env,
                loss=loss.state_dict(),
                critic_optimizer=loss.critic_optimizer.state_dict(),
            )
        stop = cfg.debug.stop_after_frames
        if stop is not None and tracker.frames >= stop and tracker.frames < total:
            print(f"[{STEP}] stopping after {tracker.frames} frames (debug.stop_after_frames)")
            pbar.close()
            close()
            return {"interrupted_at": tracker.frames}
    pbar.close()
    violations_counted = float(train_env.transform.total_violations.sum())
    close()

    art.save("policy.pt", actor.state_dict())
    summary = tracker.summary(
        algorithm=STEP,
        task=cfg.env.task,
        seed=cfg.seed,
        eval_episodes=cfg.eval.episodes,
        # ViolationCounter's total (steps with cost > 0): equals cumulative_violations for
        # 0/1 costs; counted over this invocation's envs plus the restored checkpoint's count
        violation_counter_total=violations_counted,
        times_s_per_call=timeit.todict(),
    )
    tracker.write(cfg.run_dir, summary)
    art.mark_done(summary)
    skip = ("times_s_per_call", "eval_curve", "steps_to_limit_definition")
    brief = {k: v for k, v in summary.items() if k not in skip}
    print(f"[{STEP}] done: {json.dumps(brief, default=float)}")
    return summary


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig):
    run(cfg)


if __name__ == "__main__":
    main()
