"""SAC updates per second: Step I's update block against the loop of TorchRL's SAC example.

Both loops train the same networks (``recipes.common.factories.make_sac_agent`` with the
curriculum's sizes, built twice from the same seed) with TorchRL's ``SACLoss`` (two Q nets,
delayed Q targets) and ``SoftUpdate``, on replay buffers holding the same transitions of the
constraint-free twin, with the curriculum's batch size:

* ``step1_free``: the update block of ``recipes/curriculum/step1_free.py`` as it is
  (``make_sac_optimizer``; sample, loss, sum of the three losses, zero_grad, backward, one
  optimiser step, target update), with ``make_replay_buffer``'s buffer.
* ``torchrl sac``: the update of ``sota-implementations/sac/sac.py`` of the ``pytorch/rl``
  repository, re-written here from reading it: one Adam each for the actor, the critic
  (``qvalue_network_params``) and the temperature (``log_alpha``, lr 3e-4), grouped with
  ``torchrl.objectives.group_optimizers``; backward of the summed losses, the grouped step,
  ``zero_grad(set_to_none=True)``, target update; its buffer samples with ``prefetch=3``.
  Without ``torch.compile`` (its config's default; compiling is a GPU option there).

Each loop runs ``--updates`` updates per repetition, the two interleaved over ``--repeats``
repetitions; the table gives the median updates/s and the ratio. One torch thread (the
curriculum's ``num_threads: 1``) unless ``--threads``. Run by hand:

    python benchmarks/sac_updates.py [--task reacher] [--updates 200] [--repeats 5]
        [--batch-size 256] [--hidden 256 256] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import group_optimizers

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the recipes package

from recipes.common.factories import (  # noqa: E402
    make_replay_buffer,
    make_sac_agent,
    make_sac_loss,
    make_sac_optimizer,
)
from torchrl_safe.envs import get_task, make_env  # noqa: E402


def transitions(task: str, frames: int, seed: int):
    """``frames`` random-action transitions of the constraint-free twin."""
    env = make_env(task, constrained=False, seed=seed)
    data = env.rollout(frames, break_when_any_done=False)
    env.close()
    return data.reshape(-1)


def build(task: str, hidden, seed: int):
    env = make_env(task, constrained=False, seed=seed)
    keys = ["observation", *get_task(task).context_keys]
    torch.manual_seed(seed)
    actor, qvalue = make_sac_agent(env, hidden, "relu", keys)
    env.close()
    return make_sac_loss(actor, qvalue, gamma=0.99, polyak=0.995, alpha_init=1.0)


def step1_loop(loss, target_updater, buffer, lr):
    """Step I's update block (recipes/curriculum/step1_free.py)."""
    optimizer = make_sac_optimizer(loss, lr)

    def update():
        loss_td = loss(buffer.sample())
        total_loss = loss_td["loss_actor"] + loss_td["loss_qvalue"] + loss_td["loss_alpha"]
        optimizer.zero_grad(set_to_none=True)
        total_loss.backward()
        optimizer.step()
        target_updater.step()

    return update


def torchrl_loop(loss, target_updater, buffer, lr):
    """The update of TorchRL's SAC example: an optimiser per loss part, grouped."""
    critic = list(loss.qvalue_network_params.flatten_keys().values())
    actor = list(loss.actor_network_params.flatten_keys().values())
    optimizer = group_optimizers(
        torch.optim.Adam(actor, lr=lr, weight_decay=0.0, eps=1e-8),
        torch.optim.Adam(critic, lr=lr, weight_decay=0.0, eps=1e-8),
        torch.optim.Adam([loss.log_alpha], lr=3.0e-4),
    )

    def update():
        loss_td = loss(buffer.sample())
        (loss_td["loss_actor"] + loss_td["loss_qvalue"] + loss_td["loss_alpha"]).sum().backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        target_updater.step()

    return update


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="reacher")
    parser.add_argument("--updates", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--hidden", nargs="+", type=int, default=[256, 256])
    parser.add_argument("--frames", type=int, default=5000, help="transitions in the buffers")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    data = transitions(args.task, args.frames, args.seed)
    ours_buffer = make_replay_buffer(args.frames, args.batch_size)
    theirs_buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(args.frames), batch_size=args.batch_size, prefetch=3
    )
    ours_buffer.extend(data.clone())
    theirs_buffer.extend(data.clone())
    loops = {
        "step1_free": step1_loop(*build(args.task, args.hidden, args.seed), ours_buffer, 3e-4),
        "torchrl sac": torchrl_loop(*build(args.task, args.hidden, args.seed), theirs_buffer, 3e-4),
    }
    rates = {name: [] for name in loops}
    for update in loops.values():  # warm-up
        for _ in range(10):
            update()
    for rep in range(args.repeats):
        order = list(loops) if rep % 2 == 0 else list(loops)[::-1]
        for name in order:
            start = time.perf_counter()
            for _ in range(args.updates):
                loops[name]()
            rates[name].append(args.updates / (time.perf_counter() - start))

    print(
        f"SAC updates/s on {args.task}: batch {args.batch_size}, hidden {args.hidden}, "
        f"torch threads {torch.get_num_threads()}, {args.updates} updates x {args.repeats} "
        "interleaved repetitions (median)"
    )
    ours, theirs = (statistics.median(rates[n]) for n in ("step1_free", "torchrl sac"))
    print(f"{'loop':<14}{'updates/s':>11}{'min':>8}{'max':>8}")
    for name in loops:
        r = rates[name]
        print(f"{name:<14}{statistics.median(r):>11.1f}{min(r):>8.1f}{max(r):>8.1f}")
    print(f"step1_free / torchrl sac = {ours / theirs:.3f}")


if __name__ == "__main__":
    main()
