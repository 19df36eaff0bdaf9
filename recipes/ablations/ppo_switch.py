"""Ablation of Figure 4.9e-f (and 4.9b): the mixture's choice learned by PPO, model-free.

Instead of imitating the choice MPC on the learned model (Step III), the switch between the
pretrained pi_free (Step I) and pi_safe (Step II) of a curriculum ``run_dir`` is learned by
TorchRL's ``ClipPPOLoss`` in the real constrained task: the mixture
pi(a|s) = sum_i c(i|s) pi_i(a|s) samples its choice i ~ c(.|s) (``MixtureActor(mode="sample",
return_log_prob=True)``), the chosen sub-policy acts, and PPO treats the choice as its action
(``choice``, log-probability ``choice_log_prob``), with a value network over the policy inputs
and GAE on the task's own reward (no potential field, no model). Both sub-policies are frozen
and act deterministically, as in Step III's collection; only the choice is sampled, since PPO
needs a stochastic behaviour policy. The evaluations act deterministically (the argmax
choice, as the thesis' mixture does). Thesis section 4.5.3: "we use PPO-training instead of
model-based to learn the switching between two pretrained safe and performant policies".

The collector loop, the checkpoint per batch, the resume, the seeding, the evaluations and the
per-batch curve are the on-policy baselines' (``recipes.common.run_onpolicy``), on
``ablation.ppo_switch.total_frames`` real steps (default: the curriculum's Steps II and III).
The curve's ``cost_limit`` is 0 (the curriculum's target: no violation), so ``steps_to_limit``
is the first batch whose episodes did not violate.

Outputs in ``<run_dir>/ablation_ppo_switch/``: done.json and summary.json (real steps,
violations in training, final evaluation return and violations, the SAFE-choice share),
curve.json (per batch: steps, cumulative violations, episode return, PPO's diagnostics),
policy.pt, eval_rollouts.pt (the final evaluation's episodes), violating_rollout.pt (the
first violating episode of the final evaluation, else the last violating training episode;
absent if none violated), fig4_9e_return.png, fig4_9f_violations.png and, with a violating
episode, ppo_switch_violation.png (positions coloured by choice) and
fig4_9b_violating_path.png (its violating steps marked).

    python recipes/ablations/ppo_switch.py [run_dir=... task=... seed=...]
"""

from __future__ import annotations

import sys
from pathlib import Path

# the repository root, so that the shared recipe glue imports as recipes.common
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import hydra
import torch
from omegaconf import DictConfig
from step2_alone import curriculum_curves  # next to this script, on sys.path
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from recipes.common import (
    OnPolicySettings,
    OnPolicyUpdate,
    StepArtifacts,
    load_step1,
    make_safe_policy,
    mlp_over,
    run_onpolicy,
    set_num_threads,
    task_features,
)
from recipes.common.choice import make_choice_module
from recipes.common.config_schemas import check_recipe_config
from recipes.common.evaluation import episode_violations
from torchrl_safe.actors import MixtureActor
from torchrl_safe.diagnostics import plot_choice_paths, plot_curves, plot_violating_path
from torchrl_safe.envs import get_task, make_constraint

STEP = "ablation_ppo_switch"
# ClipPPOLoss's entries averaged over a batch's minibatches, logged and kept in curve.json
LOSS_KEYS = (
    "loss_objective",
    "loss_critic",
    "loss_entropy",
    "entropy",
    "clip_fraction",
    "kl_approx",
)


def rollout_keys(task: str) -> list:
    """What eval_rollouts.pt and violating_rollout.pt keep of an episode (Step III's keys,
    and the next observation that ``plot_violating_path`` draws)."""
    keys = ["observation", *get_task(task).context_keys, "choice", ("next", "observation")]
    return [*keys, ("next", "reward"), ("next", "cost"), ("next", "episode_violations")]


class Deterministic(TensorDictModuleBase):
    """Runs ``module`` under ``ExplorationType.DETERMINISTIC``, whatever the caller's type.

    The collector samples (``RANDOM``), which the mixture's choice needs; the pretrained
    sub-policies act as they do in Step III's collection and in evaluations.

    Args:
        module (TensorDictModuleBase): the policy, e.g. pi_free's ``ProbabilisticActor``.
    """

    def __init__(self, module: TensorDictModuleBase):
        super().__init__()
        self.module = module
        self.in_keys = module.in_keys
        self.out_keys = module.out_keys

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.module(tensordict)


def make_switch_agent(cfg: DictConfig, env: EnvBase):
    """The mixture of the frozen pi_free and pi_safe of ``cfg.run_dir`` under a fresh choice
    module (Step III's architecture), and a value network; no cost critic."""
    step2 = StepArtifacts(cfg.run_dir, "step2_safeguard")
    if not step2.is_done():
        raise FileNotFoundError(f"Step II is not finished in {step2.dir}: run it first.")
    pi_free, _, _ = load_step1(cfg, env)
    keys = ["observation", *get_task(cfg.env.task).context_keys]
    pi_safe = make_safe_policy(cfg, env, keys)
    pi_safe.load_state_dict(step2.load("pi_safe.pt"))
    choice = make_choice_module(cfg, env, keys)
    mixture = MixtureActor(
        choice, [Deterministic(pi_free), pi_safe], mode="sample", return_log_prob=True
    )
    p = cfg.ablation.ppo_switch
    critic = ValueOperator(
        mlp_over(
            env,
            keys,
            1,
            p.critic_hidden_sizes,
            cfg.network.activation,
            features=task_features(cfg),
        ),
        in_keys=keys,
    )
    with torch.no_grad():
        critic(env.fake_tensordict())
    return mixture, critic, None


class LastViolatingEpisode:
    """The training episode that violated last, found batch by batch.

    Episodes may span batches: each env's unfinished episode is carried on to the next batch.
    (A resumed run restarts the episodes that were running, so nothing is lost on resume.)

    Args:
        keys (list of NestedKey): what to keep of an episode; ``("next", "done")`` and
            ``("next", "episode_violations")`` (the ViolationCounter's) are kept too.
    """

    def __init__(self, keys):
        needed = [("next", "done"), ("next", "episode_violations")]
        self.keys = [*keys, *(k for k in needed if k not in keys)]
        self.open: dict[int, TensorDictBase] = {}

    def __call__(self, data: TensorDictBase) -> TensorDictBase | None:
        """The violating episode of ``data`` (``[envs, T]``) that ended last, or ``None``."""
        found, found_end = None, -1
        for env, row in enumerate(data.select(*self.keys).unbind(0)):
            carried = self.open.pop(env, None)
            offset = 0 if carried is None else carried.shape[0]
            if carried is not None:
                row = torch.cat([carried, row])
            start = 0
            for end in row["next", "done"].reshape(-1).nonzero().reshape(-1).tolist():
                episode = row[start : end + 1]
                if end - offset > found_end and episode_violations(episode) > 0:
                    found, found_end = episode, end - offset
                start = end + 1
            if start < row.shape[0]:
                self.open[env] = row[start:]
        return found


def build(cfg: DictConfig, art: StepArtifacts, mixture, critic, _cost_critic) -> OnPolicyUpdate:
    """ClipPPOLoss on the choice, GAE, one Adam over the choice module and the critic."""
    p = cfg.ablation.ppo_switch
    loss = ClipPPOLoss(
        mixture,
        critic,
        clip_epsilon=p.clip_epsilon,
        entropy_coeff=p.entropy_coeff,
        critic_coeff=p.critic_coeff,
        loss_critic_type="l2",
        normalize_advantage=True,  # the task's reward scale differs between tasks
    )
    loss.set_keys(action="choice", sample_log_prob="choice_log_prob")
    gae = GAE(gamma=p.gamma, lmbda=p.lmbda, value_network=critic, average_gae=False)
    params = [q for q in loss.parameters() if q.requires_grad]  # the sub-policies are frozen
    optimizer = torch.optim.Adam(params, lr=p.lr)
    keys = rollout_keys(cfg.env.task)
    last_violating = LastViolatingEpisode(keys)
    final_rollouts: list[TensorDictBase] = []

    def update(data: TensorDictBase) -> dict[str, float]:
        episode = last_violating(data)
        if episode is not None:  # kept as it comes: a run killed later still has it
            art.save("violating_rollout.pt", episode.select(*keys))
        with torch.no_grad():
            gae(data)
        flat = data.reshape(-1)
        sums, count = dict.fromkeys(LOSS_KEYS, 0.0), 0
        for _ in range(p.ppo_epochs):
            for index in torch.randperm(flat.numel()).split(p.mini_batch_size):
                out = loss(flat[index])
                total = out["loss_objective"] + out["loss_entropy"] + out["loss_critic"]
                optimizer.zero_grad(set_to_none=True)
                total.backward()
                torch.nn.utils.clip_grad_norm_(params, p.max_grad_norm)
                optimizer.step()
                for key in LOSS_KEYS:
                    sums[key] += float(out[key].detach().mean())
                count += 1
        share = float(data["choice"].float().mean())
        return {"safe_choice_share": share, **{k: v / count for k, v in sums.items()}}

    def summary() -> dict:
        """The final evaluation's episodes: saved, the SAFE share, the violating episode."""
        episodes = [r.select(*keys) for r in final_rollouts]
        art.save("eval_rollouts.pt", episodes)
        violations = [episode_violations(r) for r in episodes]
        source = "training" if art.path("violating_rollout.pt").exists() else None
        violating = [r for r, v in zip(episodes, violations, strict=True) if v > 0]
        if violating:  # a trajectory of the trained switch, as Figure 4.9b shows
            art.save("violating_rollout.pt", violating[0])
            source = "evaluation"
        return {
            "eval_steps": sum(r.numel() for r in episodes),
            "eval_violations": sum(violations),
            "eval_safe_choice_share": float(
                torch.cat([r["choice"] for r in episodes]).float().mean()
            ),
            "violating_rollout": source,
        }

    return OnPolicyUpdate(
        loss,
        update,
        optimizers={"optimizer": optimizer},
        progress_keys=("safe_choice_share",),
        summary=summary,
        final_rollouts=final_rollouts,
    )


def make_plots(cfg: DictConfig, art: StepArtifacts, summary: dict) -> None:
    """Figure 4.9e-f next to the curriculum's Steps II-III, and 4.9b if an episode violated."""
    curve = art.read_json("curve.json")
    trained = [(c["steps"], c["return"]) for c in curve if c["return"] is not None]
    ours = "PPO switch"
    returns = {f"{ours} (training episodes)": tuple(zip(*trained, strict=True)) or ([], [])}
    evals = summary["eval_curve"]
    returns[f"{ours} (evaluation)"] = ([e["steps"] for e in evals], [e["return"] for e in evals])
    violations = {ours: ([c["steps"] for c in curve], [c["cumulative_violations"] for c in curve])}
    reference = curriculum_curves(cfg)
    if reference is not None:
        x, v, points = reference
        returns["curriculum (pi_safe, mixture)"] = points
        violations["curriculum Steps II-III"] = (x, v)
    labels = {"xlabel": "real env steps (constrained task)", "markers": True}
    plot_curves(
        returns,
        art.path("fig4_9e_return.png"),
        ylabel="episode return",
        title=f"{cfg.env.task}: return, PPO switch",
        **labels,
    )
    plot_curves(
        violations,
        art.path("fig4_9f_violations.png"),
        ylabel="cumulative violations in training",
        title=f"{cfg.env.task}: violations, PPO switch",
        **labels,
    )
    if summary["violating_rollout"] is None:
        print(f"[{STEP}] no episode violated (training or evaluation): no Figure 4.9b")
        return
    episode = art.load("violating_rollout.pt")
    constraint = make_constraint(cfg.env.task)
    plot_choice_paths(cfg.env.task, [episode], constraint, art.path("ppo_switch_violation.png"))
    plot_violating_path(
        cfg.env.task,
        episode,
        constraint,
        art.path("fig4_9b_violating_path.png"),
        title=f"PPO switch ({summary['violating_rollout']}): "
        f"{episode_violations(episode)} violating steps",
    )


def run(cfg: DictConfig) -> dict:
    # the whole config, and the stored values of Steps I-II (whose artifacts it loads) and of
    # this ablation, before any work
    steps = ["step1_free", "step2_safeguard", STEP]
    check_recipe_config(cfg, recipe="ablations", steps=steps, store=STEP)
    set_num_threads(cfg)
    art = StepArtifacts(cfg.run_dir, STEP)
    p = cfg.ablation.ppo_switch
    settings = OnPolicySettings(
        total_frames=p.total_frames,
        frames_per_batch=p.frames_per_batch,
        num_envs=p.num_envs,
        eval_episodes=cfg.eval.episodes,
        eval_every_batches=p.eval_every_batches,
        cost_limit=0.0,
        stay_batches=1,
        curve_dir=str(art.dir),
    )
    summary = run_onpolicy(
        cfg,
        STEP,
        lambda cfg, *nets: build(cfg, art, *nets),
        settings=settings,
        agent=make_switch_agent,
    )
    if "interrupted_at" in summary:
        return summary
    make_plots(cfg, art, summary)
    print(
        f"\nPPO switch on {cfg.env.task} (seed {cfg.seed}): {summary['real_steps']} real steps, "
        f"{summary['cumulative_violations']:.0f} violations in training, final mixture return "
        f"{summary['final_eval_return']:.2f} with {summary['eval_violations']:.0f} violating "
        f"steps in {summary['eval_steps']} evaluation steps, SAFE chosen "
        f"{summary['eval_safe_choice_share']:.0%} of them"
    )
    return summary


@hydra.main(version_base="1.3", config_path="../curriculum", config_name="ablations")
def main(cfg: DictConfig):
    run(cfg)


if __name__ == "__main__":
    main()
