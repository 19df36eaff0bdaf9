"""PPO-Lagrangian on a constrained task: a second model-free constrained baseline.

PPO-clip on the Lagrangian advantage (Ray et al., 2019;
``torchrl_safe.objectives.PPOLagrangianLoss``, TorchRL's ``ClipPPOLoss`` underneath) with a
cost multiplier learned by dual ascent or by its PID variant (Stooke et al., 2020), on
on-policy batches ``[envs, T]`` from a TorchRL ``Collector`` over ``env.num_envs`` copies of
the constrained task. The per-step cost is the env's ``("next", "cost")``; the limit
``constraint.cost_limit`` bounds the expected undiscounted episode cost. Per batch it logs
the real env steps, the mean task return and episode cost of the episodes that ended in the
batch, the cumulative violations (the sum of every cost so far), the Lagrange multiplier and
PPO's losses, clip fraction and approximate KL; every ``eval.every_batches`` batches it
evaluates the policy deterministically.

Files in ``<run_dir>``: ``curve.json``, ``summary.json`` (as ``recipes/cpo/cpo.py`` writes
them, see ``torchrl_safe.curriculum.onpolicy``), ``ppo_lagrangian/policy.pt``,
``ppo_lagrangian/done.json`` and, while running, ``ppo_lagrangian/checkpoint.pt`` (one per
batch, atomic). A rerun of a finished run does nothing; an interrupted one resumes from its
last checkpoint.

    python recipes/ppo_lagrangian/ppo_lagrangian.py [overrides]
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
    total_violations,
)
from torchrl_safe.envs import get_task, make_env
from torchrl_safe.objectives import LagrangeMultiplier, PIDLagrangeMultiplier, PPOLagrangianLoss

STEP = "ppo_lagrangian"
# the loss's entries averaged over a batch's minibatches, logged and kept in curve.json
LOSS_KEYS = (
    "loss_objective",
    "loss_critic",
    "loss_cost_critic",
    "loss_entropy",
    "entropy",
    "clip_fraction",
    "kl_approx",
)


def make_multiplier(cfg: DictConfig) -> LagrangeMultiplier:
    c = cfg.constraint
    if c.multiplier == "dual":
        return LagrangeMultiplier(initial_value=c.multiplier_init, lr=c.multiplier_lr)
    if c.multiplier == "pid":
        return PIDLagrangeMultiplier(kp=c.kp, ki=c.ki, kd=c.kd, initial_value=c.multiplier_init)
    raise ValueError(f"constraint.multiplier must be 'dual' or 'pid', got {c.multiplier!r}.")


def make_loss(cfg: DictConfig, actor, critic, cost_critic) -> PPOLagrangianLoss:
    loss = PPOLagrangianLoss(
        actor,
        critic,
        cost_critic,
        cost_limit=cfg.constraint.cost_limit,
        multiplier=make_multiplier(cfg),
        clip_epsilon=cfg.optim.clip_epsilon,
        entropy_coeff=cfg.optim.entropy_coeff,
        critic_coeff=cfg.optim.critic_coeff,
        loss_critic_type="l2",
    )
    loss.make_value_estimator(
        gamma=cfg.optim.gamma,
        lmbda=cfg.optim.lmbda,
        cost_gamma=cfg.optim.cost_gamma,
        cost_lmbda=cfg.optim.cost_lmbda,
    )
    return loss


def update(cfg: DictConfig, loss: PPOLagrangianLoss, optimizer, data) -> dict[str, float]:
    """The multiplier step, both GAEs on the whole batch, then PPO epochs over minibatches."""
    lam = loss.update_multiplier(data)  # the cost of the policy that collected the batch
    loss.compute_advantages(data)
    flat = data.reshape(-1)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    sums, count = dict.fromkeys(LOSS_KEYS, 0.0), 0
    for _ in range(cfg.optim.ppo_epochs):
        order = torch.randperm(flat.numel(), device=flat.device)
        for index in order.split(cfg.optim.mini_batch_size):
            out = loss(flat[index])
            total = (
                out["loss_objective"]
                + out["loss_entropy"]
                + out["loss_critic"]
                + out["loss_cost_critic"]
            )
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.optim.max_grad_norm)
            optimizer.step()
            for key in LOSS_KEYS:
                sums[key] += float(out.get(key, torch.zeros(())).detach().mean())
            count += 1
    return {"lagrange_multiplier": float(lam), **{k: v / max(count, 1) for k, v in sums.items()}}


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
    # the multiplier is a buffer, not a parameter: the optimiser never moves it
    optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.optim.lr)
    tracker = OnPolicyTracker(cfg.constraint.cost_limit, cfg.constraint.stay_batches)
    logger = make_step_logger(cfg, STEP)

    checkpoint = load_onpolicy_checkpoint(art, tracker, train_env)
    if checkpoint is not None:  # resume: weights, multiplier, optimiser, curve, violations
        loss.load_state_dict(checkpoint["loss"])
        optimizer.load_state_dict(checkpoint["optimizer"])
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
            info = update(cfg, loss, optimizer, data)
        collector.update_policy_weights_()
        point = tracker.record(data, info)
        pbar.update(data.numel())
        metrics = tracker.metrics(point)
        metrics["train/total_violations"] = total_violations(data)
        metrics.update({f"ppo_lagrangian/{k}": v for k, v in info.items()})
        if tracker.batches % cfg.eval.every_batches == 0 or tracker.frames >= total:
            with timeit("eval"):
                result = evaluate_policy(eval_env, actor, cfg.eval.episodes, task.max_episode_steps)
            evaluation = tracker.record_eval(result)
            metrics.update({"eval/return": evaluation["return"]})
            metrics.update({"eval/episode_cost": evaluation["episode_cost"]})
        log_metrics(logger, metrics, tracker.frames)
        pbar.set_postfix(
            cost=f"{point['episode_cost']:.2f}", lam=f"{point['lagrange_multiplier']:.3f}"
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
                optimizer=optimizer.state_dict(),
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
        final_lagrange_multiplier=float(loss.lagrange_multiplier),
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
