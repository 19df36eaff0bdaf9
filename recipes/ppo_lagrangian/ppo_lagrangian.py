"""PPO-Lagrangian on a constrained task: a second model-free constrained baseline.

PPO-clip on the Lagrangian advantage (Ray et al., 2019;
``torchrl_safe.objectives.PPOLagrangianLoss``, TorchRL's ``ClipPPOLoss`` underneath) with a
cost multiplier learned by dual ascent or by its PID variant (Stooke et al., 2020), on
on-policy batches ``[envs, T]`` from a TorchRL ``Collector`` over ``env.num_envs`` copies of
the constrained task. The per-step cost is the env's ``("next", "cost")``; the limit
``constraint.cost_limit`` bounds the expected undiscounted episode cost. Per batch it logs
the real env steps, the mean task return and episode cost of the episodes that ended in the
batch, the cumulative violations (the env's ViolationCounter), the Lagrange multiplier and
PPO's losses, clip fraction and approximate KL; every ``eval.every_batches`` batches it
evaluates the policy deterministically.

The collector loop, the logging, the evaluations, the checkpoints and the files are those
both baselines share (``recipes.common.run_onpolicy``); this script only builds the loss, the
multiplier and the optimiser, and says what one update does.

Files in ``<run_dir>``: ``curve.json``, ``summary.json`` (as ``recipes/cpo/cpo.py`` writes
them, see ``recipes/common/onpolicy_curve.py``), ``ppo_lagrangian/policy.pt``,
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

import hydra
import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase

from recipes.common import OnPolicyUpdate, run_onpolicy
from recipes.common.config_schemas import check_recipe_config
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


def update(
    cfg: DictConfig, loss: PPOLagrangianLoss, optimizer, data: TensorDictBase
) -> dict[str, float]:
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


def build(cfg: DictConfig, actor, critic, cost_critic) -> OnPolicyUpdate:
    """The loss with its multiplier, and one Adam over its parameters."""
    loss = make_loss(cfg, actor, critic, cost_critic)
    # the multiplier is a buffer, not a parameter: the optimiser never moves it
    optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.optim.lr)
    return OnPolicyUpdate(
        loss,
        lambda data: update(cfg, loss, optimizer, data),
        optimizers={"optimizer": optimizer},
        progress_keys=("lagrange_multiplier",),
        summary=lambda: {"final_lagrange_multiplier": float(loss.lagrange_multiplier)},
    )


def run(cfg: DictConfig) -> dict:
    check_recipe_config(cfg, recipe="ppo_lagrangian", steps=[STEP], store=STEP)  # before any work
    return run_onpolicy(cfg, STEP, build)


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig):
    run(cfg)


if __name__ == "__main__":
    main()
