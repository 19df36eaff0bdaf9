"""Frames per second of Step I's collector with 1 and 2 local workers (``collector.num_workers``).

Builds Step I's pieces as ``recipes/curriculum/step1_free.py`` does (the constraint-free twin,
the SAC actor and loss with the curriculum's default sizes) and times, for each number of
workers, the collector alone and Step I's loop (a batch, then ``utd_ratio x frames_per_batch``
SAC updates on the replay buffer, then the weights sent to the workers). The collector's
start-up (spawning the workers) and its first batch are timed apart, as a warm-up. Each
configuration runs ``--repeats`` times, interleaved; the table gives medians and the ratio to
one worker. The main process uses one torch thread (the curriculum's ``num_threads: 1``),
each worker one (TorchRL's default). Run by hand:

    python benchmarks/collectors.py [--task reacher] [--batches 4] [--repeats 3]
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recipes.common import make_replay_buffer, make_sac_agent, make_sac_loss, make_sac_optimizer
from recipes.common.factories import make_collector
from torchrl_safe.envs import get_task, make_env


def measure(task: str, workers: int, batches: int, frames_per_batch: int, train: bool) -> dict:
    """Seconds to start the collector, and frames/s over ``batches`` batches after the first."""
    torch.manual_seed(0)
    spec = get_task(task)
    env = make_env(task, constrained=False, seed=0)
    actor, qvalue = make_sac_agent(env, [256, 256], "relu", ["observation", *spec.context_keys])
    loss, target = make_sac_loss(actor, qvalue, 0.99, 0.995)
    optimizer = make_sac_optimizer(loss, 3e-4)
    buffer = make_replay_buffer(frames_per_batch * (batches + 1), 256)
    start = time.perf_counter()
    collector = make_collector(
        env,
        actor,
        frames_per_batch=frames_per_batch,
        total_frames=frames_per_batch * (batches + 1),
        num_workers=workers,
        env_fn=functools.partial(make_env, task, constrained=False),
        seed=0,
    )
    started = time.perf_counter()
    timed_from = None
    for i, data in enumerate(collector):
        buffer.extend(data.reshape(-1).exclude("collector"))
        if train:
            for _ in range(frames_per_batch // 2):  # utd_ratio 0.5
                out = loss(buffer.sample())
                total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
                optimizer.zero_grad(set_to_none=True)
                total.backward()
                optimizer.step()
                target.step()
            collector.update_policy_weights_()
        if i == 0:  # the first batch (warm-up) is not timed
            timed_from = time.perf_counter()
    elapsed = time.perf_counter() - timed_from
    collector.shutdown()
    env.close()
    return {"startup_s": started - start, "fps": batches * frames_per_batch / elapsed}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="reacher")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--batches", type=int, default=4, help="timed batches per run")
    parser.add_argument("--frames-per-batch", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    results = {}
    for _ in range(args.repeats):
        for train in (False, True):
            for workers in args.workers:
                torch.set_num_threads(1)  # a multi-process collector changes it at shutdown
                r = measure(args.task, workers, args.batches, args.frames_per_batch, train)
                results.setdefault((train, workers), []).append(r)
    print(
        f"{args.task}, frames_per_batch={args.frames_per_batch}, {args.batches} timed batches, "
        f"median of {args.repeats}"
    )
    header = f"{'loop':<28}{'workers':>8}{'start-up (s)':>14}{'frames/s':>10}{'vs 1 worker':>13}"
    print(header)
    print("-" * len(header))
    for train in (False, True):
        base = None
        for workers in args.workers:
            runs = results[(train, workers)]
            fps = statistics.median(r["fps"] for r in runs)
            startup = statistics.median(r["startup_s"] for r in runs)
            base = fps if base is None else base
            name = "collection + SAC updates" if train else "collection only"
            print(f"{name:<28}{workers:>8}{startup:>14.1f}{fps:>10.0f}{fps / base:>13.2f}")


if __name__ == "__main__":
    main()
