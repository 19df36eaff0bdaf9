"""Cost of the safety transforms: per real step on Reacher, per call on imagined states.

Part 1 times ``env.rollout`` (random actions, auto-reset at the time limit) of the bare
``make_env("reacher")`` and of the same env with each transform alone and with all three
(with their default entries; "lean": without the field's ``task_reward`` and
``safety_reward``, "leaner": also without ``episode_violations``, "minimal": also without
``total_violations``, the keyword-only opt-outs; "reward spec": the field's two entries
in the reward spec, which ``step_mdp`` does not carry to the next root),
and with a stand-in that writes six constant entries (as many as the three add) and computes
nothing: the share of the overhead that is TorchRL carrying the entries,
all built once and measured in one run, interleaved over repetitions; the table gives the
median steps/s, the ratio to the bare env and the overhead per step, by wall clock and by
process CPU time (the steadier of the two where other jobs share the cores).

Part 2 passes a batch of imagined states through each transform's public ``forward``: on a
flat TensorDict of shape ``[N]`` (default 1000; what a planner scores) and on a transition
TensorDict (root and ``"next"``, what a replay buffer samples and batched imagination
scores), and gives the median time per call. All timings go through public calls only. Run
by hand:

    python benchmarks/transforms.py [--steps 250] [--repeats 25] [--batch 1000]
        [--paths rollout collector]

``--paths collector`` takes Part 1's steps through a TorchRL ``Collector`` (preallocated
buffers, as the recipes collect) instead of ``env.rollout``, whose stacking of every step's
TensorDict at the end is part of what carrying an entry costs there.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Unbounded
from torchrl.envs import StepCounter, Transform

from torchrl_safe.envs import make_constraint, make_env
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward, ViolationCounter


class ConstantEntries(Transform):
    """A stand-in that writes fresh constant tensors under ``keys`` on every step and reset,
    as observations, and computes nothing: what TorchRL's carrying of that many entries costs
    by itself (set in ``"next"``, copied to the root by ``step_mdp``, stacked by the rollout).
    """

    def __init__(self, entries: dict[str, torch.dtype]):
        super().__init__(in_keys=[], out_keys=list(entries))
        self.entries = entries

    def _write(self, td):
        for key, dtype in self.entries.items():
            td.set(key, torch.zeros((), dtype=dtype))
        return td

    def _step(self, tensordict, next_tensordict):
        return self._write(next_tensordict)

    def _reset(self, tensordict, tensordict_reset):
        return self._write(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        for key, dtype in self.entries.items():
            observation_spec[key] = Unbounded(shape=(), dtype=dtype)
        return observation_spec


#: the entries the three transforms add by default: constraint_distance, the field's task_reward
#: and safety_reward, the counter's violation, episode_violations and total_violations
DEFAULT_ENTRIES = {
    "c_distance": torch.float32,
    "c_task_reward": torch.float32,
    "c_safety_reward": torch.float32,
    "c_violation": torch.bool,
    "c_episode_violations": torch.int64,
    "c_total_violations": torch.int64,
}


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
        # the keyword-only opt-outs: the same three without the field's two logging entries
        # (task_reward, safety_reward), then also without the episode count
        "all three, lean": [
            distance,
            PotentialFieldReward(
                coef=0.01, mode="add", weight=1.0, task_reward_key=None, safety_reward_key=None
            ),
            counter,
        ],
        "all three, leaner": [
            distance,
            PotentialFieldReward(
                coef=0.01, mode="add", weight=1.0, task_reward_key=None, safety_reward_key=None
            ),
            ViolationCounter(episode_violations_key=None),
        ],
        # every optional entry off: the distance, the shaped reward and the violation flag
        # only (the total stays in the counter's buffer)
        "all three, minimal": [
            distance,
            PotentialFieldReward(
                coef=0.01, mode="add", weight=1.0, task_reward_key=None, safety_reward_key=None
            ),
            ViolationCounter(episode_violations_key=None, total_violations_key=None),
        ],
        # the same entries as "all three", the field's two in the reward spec: rewards are
        # not copied to the next root by step_mdp (TorchRL's RewardSum-style placement)
        "all three, reward spec": [
            distance,
            PotentialFieldReward(coef=0.01, mode="add", weight=1.0, reward_spec=True),
            counter,
        ],
        # the floor: the same number of entries as "all three", written as constants
        "6 constant entries": [ConstantEntries(DEFAULT_ENTRIES)],
    }[which]


CONFIGS = [
    "bare",
    "ConstraintDistance",
    "PotentialFieldReward",
    "ViolationCounter",
    "all three",
    "field + counter",
    "TorchRL StepCounter",
    "all three, lean",
    "all three, leaner",
    "all three, minimal",
    "all three, reward spec",
    "6 constant entries",
]


def build_env(which: str, constraint, seed: int):
    env = make_env("reacher", seed=seed)
    for transform in make_transforms(which, constraint):
        env.append_transform(transform)
    return env


#: how the real steps are taken: ``env.rollout`` (steps stacked into one TensorDict at the
#: end), or a TorchRL ``Collector`` with ``use_buffers=True`` (each step written into a
#: preallocated batch), the way the recipes collect
PATHS = ("rollout", "collector")


class RolloutSteps:
    """``steps`` random-action steps of ``env`` per call, through ``env.rollout``."""

    def __init__(self, env, steps: int):
        self.env, self.steps = env, steps
        env.rollout(20, break_when_any_done=False)  # warm-up: lazy spec and key caches

    def __call__(self, seed: int) -> None:
        torch.manual_seed(seed)
        self.env.rollout(self.steps, break_when_any_done=False)

    def close(self) -> None:
        self.env.close()


class CollectorSteps:
    """``steps`` random-action steps of ``env`` per call: one batch of a TorchRL
    ``Collector`` (no policy: random actions from the spec) with preallocated buffers."""

    def __init__(self, env, steps: int):
        self.collector = Collector(
            env, None, frames_per_batch=steps, total_frames=-1, use_buffers=True
        )
        self.batches = iter(self.collector)
        next(self.batches)  # warm-up: the buffers are allocated on the first batch

    def __call__(self, seed: int) -> None:
        next(self.batches)

    def close(self) -> None:
        self.collector.shutdown()


def time_steps(run, steps: int, seed: int) -> tuple[float, float]:
    """Wall-clock and process-CPU seconds per step of one call of ``run``."""
    wall, cpu = time.perf_counter(), time.process_time()
    run(seed)
    return (time.perf_counter() - wall) / steps, (time.process_time() - cpu) / steps


def real_steps(steps: int, repeats: int, seed: int, path: str = "rollout") -> None:
    constraint = make_constraint("reacher")
    runner = {"rollout": RolloutSteps, "collector": CollectorSteps}[path]
    runs = {which: runner(build_env(which, constraint, seed), steps) for which in CONFIGS}
    wall = {which: [] for which in CONFIGS}
    cpu = {which: [] for which in CONFIGS}
    for rep in range(repeats):
        # a different order each repetition, so drifts of the machine hit every config alike
        order = CONFIGS[rep % len(CONFIGS) :] + CONFIGS[: rep % len(CONFIGS)]
        for which in order:
            w, c = time_steps(runs[which], steps, seed + rep)
            wall[which].append(w)
            cpu[which].append(c)
    for run in runs.values():
        run.close()

    bare_wall = statistics.median(wall["bare"])
    bare_cpu, best_bare_cpu = statistics.median(cpu["bare"]), min(cpu["bare"])
    how = {
        "rollout": f"make_env('reacher').rollout({steps})",
        "collector": f"Collector(make_env('reacher'), frames_per_batch={steps}, use_buffers=True)",
    }[path]
    print(f"\nReal steps: {how}, random actions, {repeats} interleaved repetitions")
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
    flat = TensorDict(
        {"observation": observation + 0.01, "reward": -torch.rand(batch, 1, generator=gen)},
        [batch],
    )
    transition = TensorDict({"observation": observation, "next": flat.clone()}, [batch])
    distance = ConstraintDistance(constraint)
    # the other two read the distance this writes
    distance.forward(flat)
    distance.forward(transition)
    field = PotentialFieldReward(coef=0.01, mode="add")
    counter = ViolationCounter()
    # forward relabels from task_reward once present, so repeated calls do the same work
    field.forward(flat)
    field.forward(transition)
    cases = [
        ("ConstraintDistance", distance.forward),
        ("PotentialFieldReward", field.forward),
        ("ViolationCounter", counter.forward),
    ]
    print(
        f"\nImagined states: one forward call on {batch} states, median of {repeats}; "
        f"flat [{batch}] and transition [{batch}] (root + 'next')"
    )
    print(f"{'call':<32}{'flat us':>10}{'ns/state':>10}{'trans. us':>11}{'ns/state':>10}")
    for name, forward in cases:
        flat_us = median_call_us(lambda f=forward: f(flat), repeats, number=200)
        trans_us = median_call_us(lambda f=forward: f(transition), repeats, number=200)
        print(
            f"{name + '.forward':<32}{flat_us:>10.1f}{1000 * flat_us / batch:>10.2f}"
            f"{trans_us:>11.1f}{1000 * trans_us / batch:>10.2f}"
        )
    print("(ConstraintDistance scores both levels of a transition; the other two only 'next'.)")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=250)
    parser.add_argument("--repeats", type=int, default=25)
    parser.add_argument("--batch", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--paths",
        nargs="+",
        default=["rollout"],
        help=f"how the real steps are taken, any of {PATHS}",
    )
    args = parser.parse_args(argv)
    bad = [p for p in args.paths if p not in PATHS]
    if bad:
        parser.error(f"--paths: {bad} not among the accepted values {PATHS}")
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, 1 thread")
    for path in args.paths:
        real_steps(args.steps, args.repeats, args.seed, path)
    imagined_states(args.batch, args.repeats, args.seed)


if __name__ == "__main__":
    main()
