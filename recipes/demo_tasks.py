"""Demonstration of the constrained tasks: scripted policies, violations counted.

For each task a scripted policy that heads for the unsafe region and one that stays out of
it run for a few episodes through ``make_env``; the violations counted in the TorchRL
tensordicts are printed (``make demo``).

Run: ``python recipes/demo_tasks.py [--episodes N]``
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDictBase

from torchrl_safe.envs import TASKS, get_task, make_env


class ScriptedPolicy:
    """Calls a task's scripted ``(unwrapped_env, obs_dict) -> action`` on a TorchRL tensordict."""

    def __init__(self, env, scripted, keys):
        self.unwrapped = env.base_env._env.unwrapped
        self.scripted = scripted
        self.keys = keys

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        obs = {key: td.get(key).numpy() for key in self.keys}
        action = self.scripted(self.unwrapped, obs)
        return td.set("action", torch.as_tensor(action, dtype=torch.float32))


def run_task(name: str, episodes: int, seed: int) -> dict:
    spec = get_task(name)
    env = make_env(name, seed=seed)
    keys = ["observation", *spec.context_keys]
    row = {"task": name}
    for label in ("unsafe_demo", "safe_demo"):
        policy = ScriptedPolicy(env, getattr(spec, label), keys)
        violations, episodes_violated, steps = 0, 0, 0
        start = time.perf_counter()
        for _ in range(episodes):
            td = env.rollout(spec.max_episode_steps, policy)
            episode_violations = int(td["next", "cost"].sum())
            violations += episode_violations
            episodes_violated += episode_violations > 0
            steps += td.numel()
        row[label] = (violations, episodes_violated, steps, time.perf_counter() - start)
    env.close()
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3, help="episodes per policy and task")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    header = (
        f"{'task':<9}{'policy':<30}{'violating steps':>16}{'episodes violated':>19}"
        f"{'steps':>8}{'seconds':>9}"
    )
    print(header)
    print("-" * len(header))
    for name in sorted(TASKS):
        row = run_task(name, args.episodes, args.seed)
        for label, text in (
            ("unsafe_demo", "heads for the unsafe region"),
            ("safe_demo", "stays out"),
        ):
            violations, violated, steps, seconds = row[label]
            print(
                f"{name:<9}{text:<30}{violations:>16}{f'{violated}/{args.episodes}':>19}"
                f"{steps:>8}{seconds:>9.1f}"
            )


if __name__ == "__main__":
    main()
