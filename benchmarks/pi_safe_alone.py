"""pi_safe of a finished Step II, acting alone on more episodes than the recipe evaluates.

The curriculum evaluates pi_safe on ``eval.episodes`` episodes (10 on Racecar: 2,000 steps),
where one violating episode already puts it above 1 violating step per 1,000. This script
loads ``RUN``'s Step I and Step II the way Step III does (the stored config decides pi_safe's
inputs), runs pi_safe alone, deterministically, on ``--episodes`` episodes of the constrained
task from env seed ``--seed`` on, and prints one line per violating episode (its first
violating step, the speed there, the smallest constraint distance) and the totals. With
``--expert``, it also asks pi_safe's own Step II expert, at every state of the first
violating episode, what it would have done there (the planner's first action and predicted
smallest distance), to tell an imitation error from an expert that fails too.

    python benchmarks/pi_safe_alone.py --run RUNS/racecar_s1 [--episodes 30] [--seed 21001]
        [--expert]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recipes.common import stored_step_config  # noqa: E402
from recipes.common.model_env import (  # noqa: E402
    load_step1,
    make_model_env,
    make_safe_policy,
    policy_keys,
)
from recipes.common.safeguard import make_expert  # noqa: E402
from torchrl_safe.envs import get_task, make_env  # noqa: E402
from torchrl_safe.transforms import ViolationCounter  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a run dir with Step II done")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=21_001, help="env seed of the first episode")
    parser.add_argument("--expert", action="store_true", help="ask the expert along one episode")
    args = parser.parse_args(argv)
    if not (args.run / "step2_safeguard" / "done.json").exists():
        parser.error(
            f"--run {args.run}: Step II is not finished there (no step2_safeguard/done.json)"
        )
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    torch.set_num_threads(1)
    # Step II's stored values decide pi_safe's inputs
    cfg = stored_step_config(args.run, "step2_safeguard")
    task = get_task(cfg.env.task)
    env = make_env(cfg.env.task, constrained=True, seed=args.seed)
    pi_safe = make_safe_policy(cfg, env, policy_keys(task))
    pi_safe.load_state_dict(torch.load(args.run / "step2_safeguard" / "pi_safe.pt"))
    counted = TransformedEnv(env, ViolationCounter.from_cost("cost"), auto_unwrap=False)
    total = steps = bad = 0
    first_bad = None
    print(f"pi_safe of {args.run} ({cfg.env.task}, network.safe_inputs={cfg.network.safe_inputs})")
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for episode in range(args.episodes):
            td = counted.rollout(task.max_episode_steps, pi_safe, break_when_any_done=True)
            violating = td["next", "violation"].reshape(-1).nonzero().reshape(-1)
            steps += td.numel()
            if violating.numel():
                bad += 1
                total += violating.numel()
                first_bad = td if first_bad is None else first_bad
                t = int(violating[0])
                speed = float(td["observation"][t, 4:6].norm()) if cfg.env.task == "racecar" else 0
                distance = float(td["next", "constraint_distance"].min())
                print(
                    f"episode {episode}: {violating.numel()} violating steps of {td.numel()}, "
                    f"the first at step {t} (speed {speed:.2f}), smallest distance {distance:.3f}"
                )
        print(
            f"total: {total} violating steps in {steps} ({1000 * total / steps:.1f} per 1,000), "
            f"{bad} of {args.episodes} episodes violating"
        )
        if args.expert and first_bad is not None:
            pi_free, model, _ = load_step1(cfg, env)
            expert = make_expert(cfg, make_model_env(cfg, model, env), pi_free).planner
            print(
                "step  distance  pi_safe's action  expert's action  expert's predicted min distance"
            )
            for t in range(first_bad.numel()):
                state = first_bad[t]
                torch.manual_seed(t)
                plan = expert.plan(state.unsqueeze(0).clone())
                print(
                    f"{t:>4}  {float(state['next', 'constraint_distance']):8.3f}  "
                    f"{[round(a, 2) for a in state['action'].tolist()]}  "
                    f"{[round(a, 2) for a in plan['actions'][0, 0].tolist()]}  "
                    f"{float(plan['min_distance'][0]):.3f}"
                )
    env.close()


if __name__ == "__main__":
    main()
