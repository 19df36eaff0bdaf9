"""Step III's expert acting alone in the real task, with or without detours of pi_free.

Before a change to Step III's sub-policies is worth a training run, the expert that labels
the choice must itself do what the mixture should learn: reach the goal without violating.
This script loads ``RUN``'s Steps I-II the way Step III does (its stored config), builds the
Step III expert (the choice MPC over ``[pi_free, pi_safe, *detours]`` with Step II's
safeguard where no choice sequence is predicted safe) and lets it act, deterministically, on
the episodes Step III evaluates on (env seed ``seed + 30,000``). It prints one line per
episode and the totals: goal rate, violating steps, how often each sub-policy was chosen and
how often the safeguard acted.

    python benchmarks/choice_expert.py --run RUNS/racecar_s1 [--detours 60 -60] [--episodes 10]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf
from torchrl.envs.utils import ExplorationType, set_exploration_type

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recipes.common import check_recipe_config, stored_step_config  # noqa: E402
from recipes.common.choice import make_choice_expert, mixture_policies  # noqa: E402
from recipes.common.model_env import (  # noqa: E402
    load_step1,
    make_model_env,
    make_safe_policy,
    policy_keys,
)
from torchrl_safe.envs import get_task, make_env  # noqa: E402
from torchrl_safe.transforms import ViolationCounter  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a run dir with Step II done")
    parser.add_argument(
        "--detours", type=float, nargs="*", default=[], help="degrees (mixture.detours)"
    )
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args(argv)
    if not (args.run / "step2_safeguard" / "done.json").exists():
        parser.error(
            f"--run {args.run}: Step II is not finished there (no step2_safeguard/done.json)"
        )
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    torch.set_num_threads(1)
    cfg = stored_step_config(args.run, "step2_safeguard")
    OmegaConf.update(cfg, "mixture.detours", list(args.detours))
    check_recipe_config(cfg, recipe="curriculum")  # the detours' angles and task, by name
    torch.manual_seed(cfg.seed)
    task = get_task(cfg.env.task)
    env = make_env(cfg.env.task, constrained=True, seed=cfg.seed + 30_000)
    env.append_transform(ViolationCounter.from_cost("cost"))
    pi_free, model, _ = load_step1(cfg, env)
    pi_safe = make_safe_policy(cfg, env, policy_keys(task))
    pi_safe.load_state_dict(torch.load(args.run / "step2_safeguard" / "pi_safe.pt"))
    model_env = make_model_env(cfg, model, env, mode="add", weight=cfg.mixture.safety_weight)
    policies = mixture_policies(cfg, task, pi_free, pi_safe)
    expert, fallback, _ = make_choice_expert(cfg, model, env, model_env, policies)
    print(f"Step III expert of {args.run} ({cfg.env.task}), detours {list(args.detours)}")
    start = time.perf_counter()
    goals = violations = steps = 0
    chosen = torch.zeros(len(policies), dtype=torch.long)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for episode in range(args.episodes):
            td = env.rollout(task.max_episode_steps, expert, break_when_any_done=True)
            measures = task.episode_metrics(td) if task.episode_metrics else {}
            bad = int(td["next", "cost"].gt(0).sum())
            counts = torch.bincount(td["choice"].reshape(-1), minlength=len(policies))
            goals += measures.get("goal_reached", 0.0)
            violations += bad
            steps += td.numel()
            chosen += counts
            print(
                f"episode {episode}: {td.numel()} steps, {measures}, {bad} violating, "
                f"choices {counts.tolist()}"
            )
    env.close()
    print(
        f"total: goal reached in {goals:.0f} of {args.episodes}, {violations} violating steps "
        f"in {steps}, choices {chosen.tolist()} ([pi_free, pi_safe, *detours]), safeguard "
        f"{fallback.fallback_calls} steps, {time.perf_counter() - start:.0f} s"
    )


if __name__ == "__main__":
    main()
