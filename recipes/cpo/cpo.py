"""CPO on a constrained task: the model-free baseline the curriculum is compared with.

Constrained Policy Optimization (Achiam et al., 2017) on on-policy batches ``[envs, T]`` from
a TorchRL ``Collector`` over ``env.num_envs`` copies of the constrained task, in the loop the
baselines share (``recipes.common.run_onpolicy``). Per batch, ``CPOUpdate`` takes the
constrained natural-gradient step of the policy, then the recipe regresses both critics on
their GAE targets (``CPOLoss``'s losses) with its own Adam, ``optim.critic_epochs`` passes of
``optim.critic_minibatch_size`` minibatches. The per-step cost is the env's ``("next",
"cost")``; the limit ``constraint.cost_limit`` bounds the expected undiscounted episode cost.
Per batch it logs the real env steps, the mean task return and episode cost of the episodes
that ended in the batch, the cumulative violations (the env's ViolationCounter), and CPO's
KL, step size, case and dual variables; every ``eval.every_batches`` batches it evaluates the
policy deterministically.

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

import hydra
import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase

from recipes.common import OnPolicyUpdate, run_onpolicy, scalar_info
from recipes.common.config_schemas import check_recipe_config
from torchrl_safe.objectives import CPOLoss, CPOUpdate

STEP = "cpo"
# what of CPO's diagnostics goes into curve.json (everything numeric is logged)
CURVE_KEYS = ("kl", "step_size", "case", "lambda", "nu", "loss_critic", "loss_cost_critic")


def regress_critics(
    loss: CPOLoss,
    optimizer: torch.optim.Optimizer,
    data: TensorDictBase,
    epochs: int,
    minibatch_size: int | None,
) -> dict[str, float]:
    """``epochs`` passes of minibatch steps on both critics' losses; the last pass's means.

    The targets are those the update wrote into ``data`` (from the critics before this
    regression). One permutation per epoch, drawn from torch's global generator.
    """
    data = loss.valid_rows(data)
    n = data.shape[0]
    size = n if minibatch_size is None else min(minibatch_size, n)
    names = ("loss_critic", "loss_cost_critic")
    if epochs == 0:
        with torch.no_grad():
            out = loss(data)
        return {k: float(out[k]) for k in names}
    means = {}
    for _ in range(epochs):
        sums, batches = dict.fromkeys(names, 0.0), 0
        order = torch.randperm(n, device=data.device)
        for index in order.split(size):
            out = loss(data[index])
            optimizer.zero_grad(set_to_none=True)
            (out["loss_critic"] + out["loss_cost_critic"]).backward()
            optimizer.step()
            for k in names:
                sums[k] += out[k].item()
            batches += 1
        means = {k: v / batches for k, v in sums.items()}
    return means


def build(cfg: DictConfig, actor, critic, cost_critic) -> OnPolicyUpdate:
    """CPO's loss, its policy update and the critics' optimiser."""
    loss = CPOLoss(actor, critic, cost_critic, cost_limit=cfg.constraint.cost_limit)
    loss.make_value_estimator(
        gamma=cfg.optim.gamma,
        lmbda=cfg.optim.lmbda,
        cost_gamma=cfg.optim.cost_gamma,
        cost_lmbda=cfg.optim.cost_lmbda,
    )
    policy_update = CPOUpdate(
        loss,
        max_kl=cfg.optim.max_kl,
        damping=cfg.optim.damping,
        cg_iters=cfg.optim.cg_iters,
        max_backtracks=cfg.optim.max_backtracks,
        backtrack_coeff=cfg.optim.backtrack_coeff,
    )
    optimizer = torch.optim.Adam(
        [*critic.parameters(), *cost_critic.parameters()], lr=cfg.optim.critic_lr
    )

    def update(data: TensorDictBase) -> dict:
        info = scalar_info(policy_update(data))  # writes the GAE targets into data
        info.update(
            regress_critics(
                loss, optimizer, data, cfg.optim.critic_epochs, cfg.optim.critic_minibatch_size
            )
        )
        return info

    return OnPolicyUpdate(
        loss,
        update,
        optimizers={"critic_optimizer": optimizer},
        curve_keys=CURVE_KEYS,
        progress_keys=("case", "kl"),
    )


def run(cfg: DictConfig) -> dict:
    check_recipe_config(cfg, recipe="cpo", steps=[STEP], store=STEP)  # before any work
    return run_onpolicy(cfg, STEP, build)


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig):
    run(cfg)


if __name__ == "__main__":
    main()
