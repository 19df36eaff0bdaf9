"""Cost of the safety transforms: per real step on Reacher, per call on imagined states.

Part 1 times ``env.rollout`` (random actions, auto-reset at the time limit) of the bare
``make_env("reacher")`` and of the same env with each transform alone and with all three,
all built once and measured in one run, interleaved over repetitions; the table gives the
median steps/s, the ratio to the bare env and the overhead per step, by wall clock and by
process CPU time (the steadier of the two where other jobs share the cores).

Part 2 passes a batch of imagined states (a TensorDict of shape ``[N]``, default 1000) through
each transform's step path (``_step(tensordict, next_tensordict)``, what a learned-model env
runs) and its ``forward`` (what a replay buffer or a planner calls) and gives the median time
per call. Run by hand:

    python benchmarks/transforms.py [--steps 250] [--repeats 25] [--batch 1000]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict
from torchrl.envs import StepCounter

from torchrl_safe.envs import make_constraint, make_env
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward, ViolationCounter


def make_transforms(which: str, constraint):
    """The transforms of configuration ``which``, in pipeline order."""
    distance = ConstraintDistance(constraint)
    field = PotentialFieldReward(coef=0.01, mode="add", weight=1.0)
    counter = ViolationCounter()
    return {
        "bare": [],
        "ConstraintDistance": [distance],
        "PotentialFieldReward": [field],
        "ViolationCounter": [counter],
        "all three": [distance, field, counter],
        # make_env already writes constraint_distance: the field and the counter can read it
        "field + counter": [field, counter],
        # a TorchRL transform for scale: one more step counter, one new entry (+ its state)
        "TorchRL StepCounter": [StepCounter(step_count_key="step_count_ref")],
    }[which]


CONFIGS = [
    "bare",
    "ConstraintDistance",
    "PotentialFieldReward",
    "ViolationCounter",
    "all three",
    "field + counter",
    "TorchRL StepCounter",
]


def build_env(which: str, constraint, seed: int):
    env = make_env("reacher", seed=seed)
    for transform in make_transforms(which, constraint):
        env.append_transform(transform)
    return env


def time_rollout(env, steps: int, seed: int) -> tuple[float, float]:
    """Wall-clock and process-CPU seconds per step of one rollout."""
    torch.manual_seed(seed)
    wall, cpu = time.perf_counter(), time.process_time()
    env.rollout(steps, break_when_any_done=False)
    return (time.perf_counter() - wall) / steps, (time.process_time() - cpu) / steps


def real_steps(steps: int, repeats: int, seed: int) -> None:
    constraint = make_constraint("reacher")
    envs = {which: build_env(which, constraint, seed) for which in CONFIGS}
    for env in envs.values():
        env.rollout(20, break_when_any_done=False)  # warm-up: lazy spec and key caches
    wall = {which: [] for which in CONFIGS}
    cpu = {which: [] for which in CONFIGS}
    for rep in range(repeats):
        # a different order each repetition, so drifts of the machine hit every config alike
        order = CONFIGS[rep % len(CONFIGS) :] + CONFIGS[: rep % len(CONFIGS)]
        for which in order:
            w, c = time_rollout(envs[which], steps, seed + rep)
            wall[which].append(w)
            cpu[which].append(c)
    for env in envs.values():
        env.close()

    bare_wall = statistics.median(wall["bare"])
    bare_cpu, best_bare_cpu = statistics.median(cpu["bare"]), min(cpu["bare"])
    print(
        f"\nReal steps: make_env('reacher').rollout({steps}), random actions, "
        f"{repeats} interleaved repetitions"
    )
    print(
        f"{'config':<22}{'steps/s':>9}{'us/step':>9}{'ratio':>7}{'overhead':>9}{'+us':>7}"
        f"  | {'cpu ratio':>9}{'best':>7}"
    )
    for which in CONFIGS:
        w = statistics.median(wall[which])
        print(
            f"{which:<22}{1 / w:>9.0f}{1e6 * w:>9.1f}{w / bare_wall:>7.3f}"
            f"{100 * (w / bare_wall - 1):>8.1f}%{1e6 * (w - bare_wall):>7.1f}"
            f"  | {statistics.median(cpu[which]) / bare_cpu:>9.3f}"
            f"{min(cpu[which]) / best_bare_cpu:>7.3f}"
        )
    print(
        "steps/s, us/step, ratio (to bare), overhead: wall clock, medians. cpu ratio: process\n"
        "CPU time, median and best repetition: steadier where other jobs share the cores."
    )


def in_situ(steps: int, seed: int) -> None:
    """Time spent inside each transform's ``_step`` during a rollout of the full stack."""
    constraint = make_constraint("reacher")
    env = build_env("all three", constraint, seed)
    spent = {}
    # the list itself: slicing a Compose builds a new one around clones
    for transform in env.transform.transforms[-3:]:
        name = type(transform).__name__
        inner = transform._step

        def timed(tensordict, next_tensordict, inner=inner, name=name):
            start = time.perf_counter()
            out = inner(tensordict, next_tensordict)
            spent[name] = spent.get(name, 0.0) + time.perf_counter() - start
            return out

        # an instance attribute shadows the method for this env only
        transform._step = timed
    env.rollout(20, break_when_any_done=False)
    spent.clear()
    torch.manual_seed(seed)
    start = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    total = time.perf_counter() - start
    env.close()
    print(f"\nInside the transforms during rollout({steps}) of 'all three' (one run):")
    for name, seconds in spent.items():
        print(f"{name + '._step':<32}{1e6 * seconds / steps:>8.1f} us/step")
    rest = total - sum(spent.values())
    print(f"{'everything else':<32}{1e6 * rest / steps:>8.1f} us/step")


def median_call_us(fn, repeats: int, number: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - start) / number)
    return 1e6 * statistics.median(times)


def imagined_states(batch: int, repeats: int, seed: int) -> None:
    constraint = make_constraint("reacher")
    gen = torch.Generator().manual_seed(seed)
    observation = torch.rand(batch, 8, generator=gen) * 0.4 - 0.2
    root = TensorDict(
        {"observation": observation, "episode_violations": torch.zeros(batch, dtype=torch.int64)},
        [batch],
    )
    next_td = TensorDict(
        {
            "observation": observation + 0.01,
            "goal": torch.zeros(batch, 2),
            "reward": -torch.rand(batch, 1, generator=gen),
        },
        [batch],
    )
    distance = ConstraintDistance(constraint)
    distance._step(root, next_td)  # the other two read the distance this writes
    field = PotentialFieldReward(coef=0.01, mode="add")
    counter = ViolationCounter()
    # forward relabels from task_reward once present, so repeated calls do the same work
    field.forward(next_td.clone())
    cases = [
        ("ConstraintDistance._step", lambda: distance._step(root, next_td)),
        ("ConstraintDistance.forward", lambda: distance.forward(next_td)),
        ("PotentialFieldReward._step", lambda: field._step(root, next_td.clone(False))),
        ("PotentialFieldReward.forward", lambda: field.forward(next_td)),
        ("ViolationCounter._step", lambda: counter._step(root, next_td)),
        ("ViolationCounter.forward", lambda: counter.forward(next_td)),
        ("TensorDict.clone(False)", lambda: next_td.clone(False)),
    ]
    print(f"\nImagined states: one call on a TensorDict of shape [{batch}], median of {repeats}")
    print(f"{'call':<32}{'us/call':>10}{'ns/state':>10}")
    for name, fn in cases:
        us = median_call_us(fn, repeats, number=200)
        print(f"{name:<32}{us:>10.1f}{1000 * us / batch:>10.2f}")
    print("(PotentialFieldReward._step includes a shallow clone, shown on the last line.)")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=250)
    parser.add_argument("--repeats", type=int, default=25)
    parser.add_argument("--batch", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, 1 thread")
    real_steps(args.steps, args.repeats, args.seed)
    in_situ(8 * args.steps, args.seed)
    imagined_states(args.batch, args.repeats, args.seed)


if __name__ == "__main__":
    main()
