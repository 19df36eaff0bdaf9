"""The one-state (single env) paths of the transforms: bit for bit the tensor paths.

On a single env the transforms compute a step's entries on Python numbers; here every entry
is compared, bit for bit and with its dtype and shape, with what the tensor operations give
(the transforms' code before those paths, still run for batches and special values).
"""

from __future__ import annotations

import random

import pytest
import torch
from tensordict import TensorDict

from torchrl_safe.envs import make_constraint, make_env
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward, ViolationCounter


def same(got: torch.Tensor, want: torch.Tensor) -> bool:
    """Same dtype, shape and bits (so -0.0 and 0.0 differ, and NaNs compare)."""
    if got.dtype != want.dtype or got.shape != want.shape:
        return False
    if got.is_floating_point():
        view = torch.int32 if got.dtype == torch.float32 else torch.int64
        return torch.equal(got.view(view), want.view(view))
    return torch.equal(got, want)


def tensor_path(transform, monkeypatch):
    """``transform`` with its one-state path switched off."""
    monkeypatch.setattr(transform, "_one_state", lambda *args: None if len(args) < 3 else False)
    return transform


def distances(seed: int = 0, n: int = 400) -> list[float]:
    rng = random.Random(seed)
    values = [rng.uniform(-0.3, 0.3) for _ in range(n)] + [rng.uniform(0, 2e-3) for _ in range(n)]
    values += [1e-3, 0.0, -0.0, 1e-3 * (1 + 2**-23), 5e14, 2e15, float("inf"), -float("inf")]
    return values


@pytest.mark.parametrize(
    "kwargs",
    [
        {"coef": 0.01, "mode": "add"},
        {"coef": 0.01, "mode": "add", "weight": 0.3},
        {"coef": 0.01, "mode": "add", "weight": 0.0},
        {"coef": 1e-4},
        {"coef": 2.0, "eps": 0.05, "mode": "add", "weight": 1.7},
        {"coef": 0.01, "power": 3, "mode": "add"},  # no one-state path: both take tensors
    ],
)
@pytest.mark.parametrize("distance_shape", [(), (1,)])
def test_field_one_state_is_bit_identical(kwargs, distance_shape, monkeypatch):
    fast = PotentialFieldReward(**kwargs)
    reference = tensor_path(PotentialFieldReward(**kwargs), monkeypatch)
    rng = random.Random(1)
    for x in distances():
        task = torch.tensor([rng.uniform(-1.0, 0.0)])
        td = TensorDict({"constraint_distance": torch.tensor(x).reshape(distance_shape)}, [])
        got = fast._call(td.clone().set("reward", task.clone()))
        want = reference._call(td.clone().set("reward", task.clone()))
        for key in ("reward", "task_reward", "safety_reward"):
            assert same(got[key], want[key]), (kwargs, x, key, got[key], want[key])


@pytest.mark.parametrize("use_cost", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("threshold", [0.0, 0.1, -0.05])
def test_counter_one_state_is_bit_identical(use_cost, dtype, threshold, monkeypatch):
    make = ViolationCounter.from_cost if use_cost else ViolationCounter
    key = "cost" if use_cost else "constraint_distance"
    fast = make(key, threshold=threshold)
    reference = tensor_path(make(key, threshold=threshold), monkeypatch)
    root_fast = root_ref = TensorDict({}, [])
    values = distances(2) + [threshold, threshold + 1e-9, torch.tensor(threshold).item()]
    for x in values:
        step = TensorDict({key: torch.tensor(x, dtype=dtype)}, [])
        got = fast._step(root_fast, step.clone())
        want = reference._step(root_ref, step.clone())
        for out in ("violation", "episode_violations", "total_violations"):
            assert same(got[out], want[out]), (x, out, got[out], want[out])
        root_fast = got.select("episode_violations")
        root_ref = want.select("episode_violations")
    assert same(fast.total_violations, reference.total_violations)
    assert fast.total_violations.item() > 0


def test_counter_one_state_leaves_nan_to_the_tensor_path():
    counter = ViolationCounter()
    counter._step(TensorDict({}, []), TensorDict({"constraint_distance": torch.tensor(0.5)}, []))
    with pytest.raises(ValueError, match="NaN"):
        counter._step(
            TensorDict({}, []), TensorDict({"constraint_distance": torch.tensor(float("nan"))}, [])
        )


def test_reacher_rollout_is_bit_identical_to_the_tensor_paths(monkeypatch):
    """A real single-env rollout of all three against the same rollout on tensor paths."""
    rollouts = []
    for one_state in (True, False):
        constraint = make_constraint("reacher")
        transforms = [
            ConstraintDistance(constraint),
            PotentialFieldReward(coef=0.01, mode="add", weight=0.5),
            ViolationCounter(),
        ]
        env = make_env("reacher", seed=0)
        if not one_state:
            # the env's own safety info and the three transforms, all on tensor operations
            constraint._one_state_constants = None
            env.base_env._env.unwrapped.constraint = constraint
            tensor_path(transforms[1], monkeypatch)
            tensor_path(transforms[2], monkeypatch)
        for transform in transforms:
            env.append_transform(transform)
        torch.manual_seed(0)
        rollouts.append(env.rollout(120, break_when_any_done=False))
        env.close()
    fast, reference = rollouts
    keys = list(reference.keys(True, True))
    assert sorted(map(str, fast.keys(True, True))) == sorted(map(str, keys))
    assert fast["next", "violation"].any()  # the random arm sweeps through the bar
    for key in keys:
        assert same(fast[key], reference[key]), key


# -- the keyword-only opt-outs: fewer entries, the same values in the others -------------------
def lean_env(**counter_kwargs):
    env = make_env("reacher", seed=0)
    env.append_transform(ConstraintDistance(make_constraint("reacher")))
    env.append_transform(
        PotentialFieldReward(coef=0.01, mode="add", task_reward_key=None, safety_reward_key=None)
    )
    env.append_transform(ViolationCounter(**counter_kwargs))
    return env


@pytest.mark.parametrize(
    "counter_kwargs",
    [
        {},
        {"episode_violations_key": None},
        {"total_violations_key": None},
        {"episode_violations_key": None, "total_violations_key": None},
    ],
)
def test_opt_outs_leave_the_entries_out_and_the_rest_unchanged(counter_kwargs):
    from torchrl.envs.utils import check_env_specs

    full = make_env("reacher", seed=0)
    full.append_transform(ConstraintDistance(make_constraint("reacher")))
    full.append_transform(PotentialFieldReward(coef=0.01, mode="add"))
    full.append_transform(ViolationCounter())
    check_env_specs(lean_env(**counter_kwargs))
    lean = lean_env(**counter_kwargs)
    dropped = {"task_reward", "safety_reward"}
    dropped |= {k.replace("_key", "") for k, v in counter_kwargs.items() if v is None}
    observed = set(lean.observation_spec.keys()) | set(lean.state_spec.keys())
    assert not dropped & observed and lean.reward_key == "reward"
    rollouts = []
    for env in (full, lean):
        torch.manual_seed(0)
        rollouts.append(env.rollout(120, break_when_any_done=False))
        env.close()
    got, want = rollouts[1], rollouts[0]
    for key in want.keys(True, True):
        name = key if isinstance(key, str) else key[-1]
        if name in dropped:
            assert key not in got.keys(True, True)
        else:
            assert same(got[key], want[key]), key
    counter = lean.transform[-1]
    assert counter.total_violations.item() == want["next", "total_violations"][-1].item() > 0


def test_field_without_logging_entries_relabels_from_the_reward():
    field = PotentialFieldReward(coef=0.5, mode="add", task_reward_key=None, reward_spec=True)
    assert field.out_keys == ["reward", "safety_reward"]
    td = TensorDict(
        {"next": {"constraint_distance": torch.tensor([1.0]), "reward": torch.tensor([[1.0]])}},
        [1],
    )
    field(td)
    assert "task_reward" not in td["next"].keys()
    assert torch.equal(td["next", "reward"], torch.tensor([[0.5]]))
    assert torch.equal(td["next", "safety_reward"], torch.tensor([[-0.5]]))


def test_counter_without_counts_still_counts_the_total():
    counter = ViolationCounter(episode_violations_key=None, total_violations_key=None)
    assert counter.out_keys == ["violation"]
    root = TensorDict({}, [])
    for x in (0.5, -0.1, -0.2):
        step = counter._step(root, TensorDict({"constraint_distance": torch.tensor(x)}, []))
        assert set(step.keys()) == {"constraint_distance", "violation"}
    assert counter.total_violations.item() == 2
