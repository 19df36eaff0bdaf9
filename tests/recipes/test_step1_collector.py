"""Step I's collector on several local processes (``collector.num_workers``): TorchRL's
MultiSyncCollector behind ``make_collector``, the batches Step I stores, the weights it
sends, and a killed multi-worker Step I that resumes as if never interrupted."""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from recipes.common import ConfigError, check_recipe_config, compose_recipe_config
from recipes.common.factories import make_collector, reseed_collector
from torchrl_safe.envs import make_env

ROOT = Path(__file__).resolve().parents[2]
FREE_REACHER = functools.partial(make_env, "reacher", constrained=False)


def constant_policy(env, value: float) -> TensorDictModule:
    """A policy whose action is ``value`` everywhere (a zero-weight linear layer)."""
    layer = nn.Linear(env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1])
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.fill_(value)
    return TensorDictModule(layer, in_keys=["observation"], out_keys=["action"])


def run_a(seed: int, policy_seed: int = 0):
    """Two batches on two workers seeded ``seed``: the first with action 0.2, then new weights
    (action -0.3) sent to the workers and the envs reseeded with 11, as Step I does at a
    checkpoint, and the second batch."""
    env = make_env("reacher", constrained=False, seed=0)
    policy = constant_policy(env, 0.2)
    collector = make_collector(
        env,
        policy,
        frames_per_batch=100,
        total_frames=200,
        num_workers=2,
        env_fn=FREE_REACHER,
        seed=seed,
    )
    batches = []
    for data in collector:
        batches.append(data.clone())
        with torch.no_grad():
            policy.module.bias.fill_(-0.3)
        collector.update_policy_weights_()
        reseed_collector(collector, env, 11)
    collector.shutdown()
    return batches


@pytest.fixture(scope="module")
def runs():
    return run_a(3), run_a(3)


def test_two_workers_give_step1_batches_of_the_same_shape_and_keys(runs):
    env = make_env("reacher", constrained=False, seed=0)
    one = next(
        iter(make_collector(env, constant_policy(env, 0.2), frames_per_batch=100, total_frames=100))
    )
    two = runs[0][0]
    assert one.shape == torch.Size([100]) and two.shape == torch.Size([2, 50])
    flat = two.reshape(-1).exclude("collector")  # as Step I stores a batch
    assert flat.shape == one.shape
    assert set(flat.keys(True, True)) == set(one.exclude("collector").keys(True, True))
    # each worker has its own env, seeded apart: different episodes
    assert not torch.equal(two[0]["observation"], two[1]["observation"])


def test_seeded_workers_collect_the_same_data_again(runs):
    for a, b in zip(*runs, strict=True):
        assert (a.exclude("collector") == b.exclude("collector")).all()


def test_updated_weights_reach_the_workers(runs):
    first, second = runs[0]
    assert torch.allclose(first["action"], torch.tensor(0.2))
    assert torch.allclose(second["action"], torch.tensor(-0.3))


def test_reseeding_starts_the_same_episodes_as_a_fresh_collector(runs):
    env = make_env("reacher", constrained=False, seed=0)
    fresh = make_collector(  # what a Step I resumed at that checkpoint makes
        env,
        constant_policy(env, -0.3),
        frames_per_batch=100,
        total_frames=100,
        num_workers=2,
        env_fn=FREE_REACHER,
        seed=11,
    )
    first = next(iter(fresh))
    fresh.shutdown()
    assert (runs[0][1].exclude("collector") == first.exclude("collector")).all()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_workers": 0}, "num_workers must be an int >= 1, got 0"),
        ({"num_workers": 3, "env_fn": FREE_REACHER}, "num_workers=3 must divide"),
        ({"num_workers": 2}, "env_fn is required with num_workers=2"),
    ],
)
def test_bad_arguments_are_named(kwargs, message):
    env = make_env("reacher", constrained=False, seed=0)
    with pytest.raises(ValueError, match=message):
        make_collector(env, None, frames_per_batch=100, total_frames=100, **kwargs)


def test_config_refuses_workers_that_do_not_divide_a_batch():
    cfg = compose_recipe_config(
        "curriculum", ["collector.frames_per_batch=100", "collector.num_workers=3"]
    )
    with pytest.raises(ConfigError, match="frames_per_batch must be a multiple of num_workers"):
        check_recipe_config(cfg, recipe="curriculum")


# the fault suite's tiny Step I (tests/faults/fault_runs.py), on two workers
TINY = [
    "collector.total_frames=300",
    "collector.init_random_frames=100",
    "collector.frames_per_batch=100",
    "collector.num_workers=2",
    "network.hidden_sizes=[16]",
    "dynamics.hidden_sizes=[16]",
    "dynamics.max_epochs=2",
    "eval.episodes=1",
    "logger.backend=",
]


def step1(run_dir: Path, fault: str | None = None):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("TORCHRL_SAFE_FAULT", None)
    if fault:
        env["TORCHRL_SAFE_FAULT"] = fault
    cmd = [
        sys.executable,
        str(ROOT / "recipes" / "curriculum" / "step1_free.py"),
        f"run_dir={run_dir}",
        *TINY,
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    expected = -signal.SIGKILL if fault else 0
    assert out.returncode == expected, out.stdout[-3000:] + out.stderr[-3000:]
    return out.stdout


def stored(run_dir: Path):
    import json

    (folder,) = sorted((run_dir / "step1_free").glob("data_*"))
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(300))
    buffer.loads(folder)
    summary = json.loads((run_dir / "step1_free" / "done.json").read_text())
    return summary, buffer[:]


def test_two_worker_step1_killed_then_resumed_equals_uninterrupted(tmp_path):
    step1(tmp_path / "reference")
    step1(tmp_path / "killed", fault="step1_free/collected:2")
    assert "resuming at 100 frames" in step1(tmp_path / "killed")
    (s_ref, data_ref), (s, data) = stored(tmp_path / "reference"), stored(tmp_path / "killed")
    timing = ("time", "elapsed")
    assert {k: v for k, v in s.items() if not any(w in k for w in timing)} == {
        k: v for k, v in s_ref.items() if not any(w in k for w in timing)
    }
    assert data.batch_size == torch.Size([300]) and (data == data_ref).all()
