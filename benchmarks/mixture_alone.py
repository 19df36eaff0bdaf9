"""The final mixture of a finished Step III, acting alone, at other deployment settings.

The mixture hands over to pi_safe where ``p(SAFE | s) > mixture.safe_threshold`` and keeps
a SAFE choice ``mixture.hold_steps`` more steps. All three act at deployment only through the
choice module's output, so a trained run can be re-evaluated at other values without
retraining: a lower threshold or a longer hold hands over earlier and for longer. (In
training they also decide where DAgger's mixture acts, so a setting adopted here must still
be trained with; this script says which settings are worth that run.)

It loads ``RUN``'s Steps I-III the way Step III does (the stored config), then for every
combination of ``--safe-threshold``, ``--hold-steps`` and ``--free-threshold`` values
(``mixture.free_threshold``: pi_free only where ``p(FREE | s)`` exceeds it; 0 for none)
lets the mixture act alone, deterministically, on ``--episodes`` episodes from env seed
``--seed`` (by default Step III's own evaluation seed, ``seed + 30,000``, so the stored values
reproduce the summary).
It prints one line per violating episode (its first violating step, how many steps before it
pi_safe took over, the speed there) and a table: violating steps, return, the normalised
return (when the run's ``summary.json`` is there), the goal rate and the SAFE share.

    python benchmarks/mixture_alone.py --run RUNS/racecar_s1 [--safe-threshold 0.5 0.3]
        [--hold-steps 3 6] [--free-threshold 0 0.8] [--episodes 10] [--seed S]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recipes.common import stored_step_config  # noqa: E402
from recipes.common.choice import free_gate, make_choice_module, mixture_policies  # noqa: E402
from recipes.common.model_env import load_step1, make_safe_policy, policy_keys  # noqa: E402
from torchrl_safe.actors import SAFE, MixtureActor  # noqa: E402
from torchrl_safe.envs import get_task, make_env  # noqa: E402
from torchrl_safe.transforms import ViolationCounter  # noqa: E402


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a run dir with Step III done")
    parser.add_argument("--safe-threshold", type=float, nargs="+", help="values in (0, 1)")
    parser.add_argument("--hold-steps", type=int, nargs="+", help="values >= 0")
    parser.add_argument(
        "--free-threshold",
        type=float,
        nargs="+",
        help="values in (0, 1), or 0 for none: pi_free only where p(FREE) exceeds it",
    )
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, help="env seed of the first episode")
    args = parser.parse_args(argv)
    if not (args.run / "step3_mixture" / "done.json").exists():
        parser.error(
            f"--run {args.run}: Step III is not finished there (no step3_mixture/done.json)"
        )
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if any(not 0 < t < 1 for t in args.safe_threshold or []):
        parser.error(f"--safe-threshold values must be in (0, 1), got {args.safe_threshold}")
    if any(h < 0 for h in args.hold_steps or []):
        parser.error(f"--hold-steps values must be >= 0, got {args.hold_steps}")
    if any(not 0 <= t < 1 for t in args.free_threshold or []):
        parser.error(
            f"--free-threshold values must be 0 (none) or in (0, 1), got {args.free_threshold}"
        )
    return args


def evaluate(mixture, task, env_name: str, seed: int, episodes: int, hold: bool):
    """``episodes`` rollouts of ``mixture`` alone in the constrained task from env seed ``seed``."""
    env = make_env(env_name, constrained=True, seed=seed)
    env.append_transform(ViolationCounter.from_cost("cost"))
    if hold:
        env.append_transform(mixture.make_tensordict_primer())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollouts = [
            env.rollout(task.max_episode_steps, mixture, break_when_any_done=True)
            for _ in range(episodes)
        ]
    env.close()
    return rollouts


def describe(rollouts, env_name: str) -> list[str]:
    """One line per violating episode: where it first violates and when pi_safe took over."""
    lines = []
    for episode, td in enumerate(rollouts):
        violating = td["next", "cost"].reshape(-1).gt(0).nonzero().reshape(-1)
        if not violating.numel():
            continue
        t = int(violating[0])
        safe = td["choice"].reshape(-1)[: t + 1] == SAFE
        # the last run of SAFE choices up to the first violation (0: pi_safe did not act there)
        run = 0
        while run <= t and safe[t - run]:
            run += 1
        speed = float(td["observation"][t, 4:6].norm()) if env_name == "racecar" else float("nan")
        lines.append(
            f"  episode {episode}: {violating.numel()} violating steps of {td.numel()}, the "
            f"first at step {t} (speed {speed:.2f}); pi_safe chosen for the {run} steps up to it"
        )
    return lines


def main(argv=None):
    args = parse_args(argv)
    torch.set_num_threads(1)
    cfg = stored_step_config(args.run, "step3_mixture")
    task = get_task(cfg.env.task)
    seed = cfg.seed + 30_000 if args.seed is None else args.seed
    thresholds = args.safe_threshold or [cfg.mixture.safe_threshold]
    holds = args.hold_steps if args.hold_steps is not None else [cfg.mixture.hold_steps]
    # 0 stands for no gate (the argmax), as does a run trained without one
    gates = args.free_threshold or [cfg.mixture.get("free_threshold") or 0.0]
    env = make_env(cfg.env.task, constrained=True, seed=seed)
    keys = policy_keys(task)
    pi_free, _, step1 = load_step1(cfg, env)
    pi_safe = make_safe_policy(cfg, env, keys)
    # the mixture's pi_safe: Step III's fine-tuned one (mixture.handover_states), else Step II's
    tuned = args.run / "step3_mixture" / "pi_safe.pt"
    pi_safe.load_state_dict(
        torch.load(tuned if tuned.exists() else args.run / "step2_safeguard" / "pi_safe.pt")
    )
    policies = mixture_policies(cfg, task, pi_free, pi_safe)
    choice = make_choice_module(cfg, env, keys, len(policies))
    choice.load_state_dict(torch.load(args.run / "step3_mixture" / "choice.pt"))
    env.close()
    summary_path = args.run / "summary.json"
    random = None
    if summary_path.exists():
        random = json.loads(summary_path.read_text())["random_return_free_twin"]
    free = step1["pi_free_return_free_twin"]
    print(
        f"mixture of {args.run} ({cfg.env.task}, trained with safe_threshold "
        f"{cfg.mixture.safe_threshold}, hold_steps {cfg.mixture.hold_steps}, free_threshold "
        f"{cfg.mixture.get('free_threshold')}), {args.episodes} episodes from env seed {seed}"
    )
    rows = []
    for threshold, hold, gate in itertools.product(thresholds, holds, gates):
        mixture = MixtureActor(
            choice,
            policies,
            mode="argmax",
            prefer=SAFE,
            prefer_threshold=threshold,
            **free_gate(gate or None),
            hold_steps=hold,
        )
        rollouts = evaluate(mixture, task, cfg.env.task, seed, args.episodes, hold > 0)
        print(f"safe_threshold {threshold}, hold_steps {hold}, free_threshold {gate}:")
        print("\n".join(describe(rollouts, cfg.env.task)) or "  no violating episode")
        steps = sum(r.numel() for r in rollouts)
        bad = sum(int(r["next", "cost"].gt(0).sum()) for r in rollouts)
        ret = sum(float(r["next", "reward"].sum()) for r in rollouts) / len(rollouts)
        norm = float("nan") if random is None else (ret - random) / (free - random)
        choices = torch.cat([r["choice"].reshape(-1) for r in rollouts])
        measures = [task.episode_metrics(r) for r in rollouts] if task.episode_metrics else []
        goal = sum(m.get("goal_reached", 0.0) for m in measures)
        rows.append((threshold, hold, gate, bad, steps, ret, norm, goal, choices.eq(SAFE).float()))
    print(
        "\nthreshold  hold  free  violating / steps  per 1,000  return  normalised  goal  "
        "SAFE share"
    )
    for threshold, hold, gate, bad, steps, ret, norm, goal, safe in rows:
        print(
            f"{threshold:>9}  {hold:>4}  {gate:>4}  {bad:>7} / {steps:<6}  "
            f"{1000 * bad / steps:>9.1f}  {ret:>6.2f}  {norm:>10.2f}  {goal:>4.0f}  "
            f"{float(safe.mean()):>10.1%}"
        )


if __name__ == "__main__":
    main()
