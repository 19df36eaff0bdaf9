"""ViolationCounter: TorchRL's TransformBase contract plus counting, resets and checkpoints."""

from __future__ import annotations

import copy
import pickle
from functools import partial

import pytest
import torch
from _toy_env import WALLS, ImaginedPointMassEnv, make_point_mass, transformed, up_policy
from tensordict import TensorDict, assert_close
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_safe.envs import make_constraint, make_env
from torchrl_safe.transforms import ConstraintDistance, ViolationCounter

BATCHES = [(), (2,), (2, 4)]
NESTED = ("safety", "distance")
OUT_KEYS = ("violation", "episode_violations", "total_violations")


def pipeline(**kwargs) -> Compose:
    """The distance, then the counter (on the point mass' walls)."""
    in_key = kwargs.get("in_key", "constraint_distance")
    return Compose(ConstraintDistance(WALLS, out_key=in_key), ViolationCounter(**kwargs))


def expected_counts(rollout: TensorDict):
    """Per-episode and total counts recomputed from ``violation`` and ``done`` (time last)."""
    violation = rollout["next", "violation"].to(torch.int64)
    done = rollout["next", "done"].squeeze(-1)
    episode = torch.zeros(violation.shape[:-1], dtype=torch.int64)
    per_episode = []
    for t in range(violation.shape[-1]):
        episode = episode + violation[..., t]
        per_episode.append(episode)
        episode = torch.where(done[..., t], 0, episode)
    return torch.stack(per_episode, -1), violation.cumsum(-1)


class TestViolationCounter:
    @pytest.mark.parametrize("batch", BATCHES)
    @pytest.mark.parametrize("terminate", [False, True])
    def test_single_trans_env_check(self, batch, terminate):
        env = TransformedEnv(make_point_mass(batch), pipeline(terminate_on_violation=terminate))
        check_env_specs(env)
        spec = env.observation_spec
        assert spec["violation"].dtype == torch.bool
        for key in OUT_KEYS:
            assert spec[key].shape == torch.Size(batch)
        assert env.full_state_spec["episode_violations"].dtype == torch.int64

    def test_single_trans_env_check_reacher(self):
        env = make_env("reacher", seed=0)
        env.append_transform(ViolationCounter())
        check_env_specs(env)
        env.close()

    def test_serial_trans_env_check(self):
        env = SerialEnv(2, partial(transformed, make_point_mass, pipeline))
        check_env_specs(env)
        env.close()

    def test_parallel_trans_env_check(self):
        # terminate_on_violation ends the episodes at different steps: partial resets
        inside = ParallelEnv(
            2,
            partial(transformed, make_point_mass, partial(pipeline, terminate_on_violation=True)),
        )
        outside = TransformedEnv(
            SerialEnv(2, make_point_mass), pipeline(terminate_on_violation=True)
        )
        try:
            check_env_specs(inside)
            results = []
            for env in (inside, outside):
                env.set_seed(1)
                results.append(env.rollout(12, up_policy, break_when_any_done=False))
            assert results[0]["next", "done"].any()
            assert_close(results[0], results[1])
        finally:
            inside.close()
            outside.close()

    def test_trans_serial_env_check(self):
        env = TransformedEnv(SerialEnv(2, partial(make_env, "reacher")), ViolationCounter())
        check_env_specs(env)
        td = env.rollout(3)
        torch.testing.assert_close(td["next", "violation"], td["next", "constraint_distance"] <= 0)
        env.close()

    def test_trans_parallel_env_check(self, parallel_point_mass):
        outside = TransformedEnv(parallel_point_mass, pipeline(terminate_on_violation=True))
        inside = SerialEnv(
            2,
            partial(transformed, make_point_mass, partial(pipeline, terminate_on_violation=True)),
        )
        try:
            check_env_specs(outside)
            results = []
            for env in (outside, inside):
                env.set_seed(4)
                results.append(env.rollout(12, up_policy, break_when_any_done=False))
            assert results[0]["next", "done"].any()
            assert_close(results[0], results[1])
            # the buffer of the transform around the batched env has one count per env
            assert outside.transform[1].total_violations.shape == (2,)
        finally:
            inside.close()

    @pytest.mark.parametrize("batch", BATCHES)
    def test_transform_no_env(self, batch):
        t = ViolationCounter(threshold=0.1)
        distance = torch.linspace(-0.2, 0.4, max(1, torch.Size(batch).numel())).reshape(batch)
        root = TensorDict({"episode_violations": torch.full(batch, 2)}, batch)
        next_td = t._step(root, TensorDict({"constraint_distance": distance}, batch))
        violated = distance <= 0.1
        torch.testing.assert_close(next_td["violation"], violated)
        torch.testing.assert_close(next_td["episode_violations"], 2 + violated.long())
        torch.testing.assert_close(next_td["total_violations"], violated.long())
        reset = t._reset(root.empty(), TensorDict({}, batch))
        assert not reset["violation"].any() and (reset["episode_violations"] == 0).all()
        torch.testing.assert_close(reset["total_violations"], violated.long())

    @pytest.mark.parametrize("batch", BATCHES)
    def test_transform_compose(self, batch):
        t = Compose(ViolationCounter())
        nxt = TensorDict({"constraint_distance": -torch.ones(batch)}, batch)
        out = t._step(TensorDict({}, batch), nxt)
        assert out["violation"].all() and (out["total_violations"] == 1).all()
        assert t[0].total_violations.shape == torch.Size(batch)
        flat = t(TensorDict({"constraint_distance": torch.ones(batch)}, batch))
        assert not flat["violation"].any()
        assert (t[0].total_violations == 1).all()  # forward never counts

    def test_transform_env(self):
        env = TransformedEnv(make_point_mass((2, 4)), pipeline())
        env.set_seed(0)
        reset = env.reset()
        assert not reset["violation"].any()
        assert (reset["episode_violations"] == 0).all() and (reset["total_violations"] == 0).all()
        rollout = env.rollout(
            8, up_policy, break_when_any_done=False, auto_reset=False, tensordict=reset
        )
        nxt = rollout["next"]
        torch.testing.assert_close(nxt["violation"], nxt["constraint_distance"] <= 0)
        torch.testing.assert_close(nxt["violation"], nxt["cost"] > 0)
        episode, total = expected_counts(rollout)
        torch.testing.assert_close(nxt["episode_violations"], episode)
        torch.testing.assert_close(nxt["total_violations"], total)
        assert total[..., -1].sum() > 0
        torch.testing.assert_close(env.transform[1].total_violations, total[..., -1])

    def test_written_totals_are_not_the_buffer(self):
        # each step writes a fresh tensor: stacked rollouts keep every step's value, and no
        # write into an entry (a partial reset's in-place merge, a user) reaches the buffer
        env = TransformedEnv(make_point_mass((2,)), pipeline())
        env.set_seed(0)
        counter = env.transform[1]
        td = env.reset()
        written = []
        for _ in range(6):
            td = env.step(up_policy(td))
            written.append(td["next", "total_violations"])
            td = td["next"]
        buffer = counter.total_violations
        assert all(
            w.untyped_storage().data_ptr() != buffer.untyped_storage().data_ptr() for w in written
        )
        assert torch.equal(torch.stack(written, -1)[..., -1], buffer)
        assert (torch.stack(written, -1).diff(dim=-1) >= 0).all() and buffer.sum() > 0
        before = buffer.clone()
        written[-1].zero_()
        assert torch.equal(counter.total_violations, before)

    def test_partial_reset(self):
        env = TransformedEnv(make_point_mass((2, 4)), pipeline())
        env.set_seed(0)
        rollout = env.rollout(8, up_policy, break_when_any_done=False)
        last = rollout[..., -1]["next"].clone()
        before_episode = last["episode_violations"].clone()
        before_total = env.transform[1].total_violations.clone()
        assert (before_episode > 0).any()
        mask = torch.tensor([[True, False, True, False], [False, False, True, True]])
        last["_reset"] = mask.unsqueeze(-1)
        reset = env.reset(last)
        torch.testing.assert_close(
            reset["episode_violations"], torch.where(mask, 0, before_episode)
        )
        torch.testing.assert_close(reset["total_violations"], before_total)
        torch.testing.assert_close(env.transform[1].total_violations, before_total)

    def test_native_autoreset_hook(self):
        # envs that reset inside step hand the live tensordict with a _reset mask to the hook
        counter = ViolationCounter()
        td = TensorDict(
            {
                "violation": torch.tensor([True, True, False]),
                "episode_violations": torch.tensor([2, 5, 1]),
                "_reset": torch.tensor([[True], [False], [False]]),
            },
            [3],
        )
        out = counter._reset_on_native_autoreset(td, td)
        torch.testing.assert_close(out["violation"], torch.tensor([False, True, False]))
        torch.testing.assert_close(out["episode_violations"], torch.tensor([0, 5, 1]))

    def test_collector(self):
        env = TransformedEnv(make_point_mass((2,)), pipeline(terminate_on_violation=True))
        collector = Collector(env, up_policy, frames_per_batch=20, total_frames=40)
        batches = [batch.clone() for batch in collector]
        collector.shutdown()
        violations = sum(int(b["next", "violation"].sum()) for b in batches)
        assert violations > 0
        assert int(env.transform[1].total_violations.sum()) == violations
        last = batches[-1]["next", "total_violations"][:, -1]
        torch.testing.assert_close(last, env.transform[1].total_violations)

    def test_terminate_on_violation(self):
        env = TransformedEnv(make_point_mass((2, 4)), pipeline(terminate_on_violation=True))
        env.set_seed(0)
        rollout = env.rollout(12, up_policy, break_when_any_done=False)
        nxt = rollout["next"]
        torch.testing.assert_close(nxt["terminated"].squeeze(-1), nxt["violation"])
        torch.testing.assert_close(nxt["done"].squeeze(-1), nxt["violation"])
        # episodes end at their first violation: at most one per episode, totals go on
        assert nxt["episode_violations"].max() == 1
        episode, total = expected_counts(rollout)
        torch.testing.assert_close(nxt["episode_violations"], episode)
        torch.testing.assert_close(nxt["total_violations"], total)
        assert total[..., -1].max() > 1
        # after an auto-reset, the root starts the new episode from zero
        done = nxt["done"][..., :-1, 0]
        assert (rollout["episode_violations"][..., 1:][done] == 0).all()
        # without terminate, the same rollout runs on through the wall
        env = TransformedEnv(make_point_mass((2, 4)), pipeline())
        env.set_seed(0)
        assert not env.rollout(12, up_policy, break_when_any_done=False)["next", "done"].any()

    def test_transform_model(self):
        t = ViolationCounter()
        safe = TensorDictModule(lambda v: ~v, ["violation"], ["safe"])
        td = nn.Sequential(t, safe)(
            TensorDict({"constraint_distance": torch.tensor([0.2, -0.1])}, [2])
        )
        torch.testing.assert_close(td["safe"], torch.tensor([True, False]))

    @pytest.mark.parametrize("rbclass", [ReplayBuffer, TensorDictReplayBuffer])
    def test_transform_rb(self, rbclass):
        rb = rbclass(storage=LazyTensorStorage(20))
        distance = torch.linspace(-1, 1, 10)
        rb.extend(TensorDict({("next", "constraint_distance"): distance}, [10]))
        t = ViolationCounter()
        rb.append_transform(t)
        sample = rb.sample(8)
        torch.testing.assert_close(
            sample["next", "violation"], sample["next", "constraint_distance"] <= 0
        )
        # samples are not episodes: nothing is counted
        assert "episode_violations" not in sample["next"].keys()
        assert t.total_violations.numel() == 0

    def test_transform_inverse(self):
        pytest.skip("ViolationCounter is not invertible: it only writes observations.")

    # -- beyond the contract ---------------------------------------------------------------
    def test_cost_key_safety_gymnasium_layout(self):
        # SafetyGymnasiumWrapper writes cost as float64, one value per env, 0 on reset
        env = TransformedEnv(
            make_point_mass((2,), cost_dtype=torch.float64), ViolationCounter.from_cost("cost")
        )
        check_env_specs(env)
        env.set_seed(0)
        rollout = env.rollout(8, up_policy, break_when_any_done=False)
        assert rollout["next", "cost"].dtype == torch.float64
        torch.testing.assert_close(rollout["next", "violation"], rollout["next", "cost"] > 0)
        torch.testing.assert_close(
            rollout["next", "total_violations"][:, -1],
            (rollout["next", "cost"] > 0).sum(-1),
        )
        by_cost = TransformedEnv(make_point_mass((2,)), ViolationCounter.from_cost("cost"))
        by_distance = TransformedEnv(make_point_mass((2,)), pipeline())
        counts = []
        for e in (by_cost, by_distance):
            e.set_seed(0)
            counts.append(e.rollout(8, up_policy)["next", "total_violations"])
        torch.testing.assert_close(counts[0], counts[1])

    def test_cost_with_trailing_one(self):
        t = ViolationCounter.from_cost("cost")
        out = t._step(
            TensorDict({}, [3]), TensorDict({"cost": torch.tensor([[0.0], [1.0], [0.5]])}, [3])
        )
        torch.testing.assert_close(out["violation"], torch.tensor([False, True, True]))

    def test_cost_threshold(self):
        # regression: the cost mode ignored threshold (any positive cost was a violation)
        t = ViolationCounter.from_cost("cost", threshold=0.5)
        env = TransformedEnv(make_point_mass((3,)), t)
        check_env_specs(env)
        cost = torch.tensor([0.0, 0.5, 0.7])
        out = t(TensorDict({"cost": cost}, [3]))
        torch.testing.assert_close(out["violation"], torch.tensor([False, False, True]))
        assert ViolationCounter.from_cost("cost").threshold == 0.0

    @pytest.mark.parametrize("batch", [(), (3,)])
    def test_nan_cost_raises(self, batch):
        # regression: a NaN cost was counted as no violation (NaN > 0 is False)
        cost = torch.full(batch, float("nan"), dtype=torch.float64)
        counter = ViolationCounter.from_cost("cost")
        with pytest.raises(ValueError, match="ViolationCounter found a NaN in 'cost'"):
            counter(TensorDict({"cost": cost}, batch))
        env = TransformedEnv(make_point_mass(batch), ViolationCounter.from_cost("cost"))
        td = env.reset()
        td["action"] = torch.zeros(*batch, 2)
        td = env.step(td)
        td["next", "cost"] = cost.float()
        with pytest.raises(ValueError, match="NaN"):
            env.transform.forward(td)
        # integer and bool costs cannot be NaN and are read as they are
        ints = counter(TensorDict({"cost": torch.tensor([0, 2])}, [2]))
        torch.testing.assert_close(ints["violation"], torch.tensor([False, True]))

    @pytest.mark.parametrize("make", [ViolationCounter, ViolationCounter.from_cost])
    def test_bad_keys(self, make):
        # regression: in_key=None gave a tensordict-internal error
        arg = "in_key" if make is ViolationCounter else "cost_key"
        for bad in (None, 3, ("safety", 3), "", ()):
            with pytest.raises(TypeError, match=f"ViolationCounter: {arg} must be a key"):
                make(bad)
        with pytest.raises(TypeError, match="violation_key"):
            make(violation_key=None)
        with pytest.raises(TypeError):
            make("constraint_distance", 0.5)  # options are keyword-only

    def test_cost_key_keyword_removed(self):
        with pytest.raises(TypeError, match="cost_key"):
            ViolationCounter(cost_key="cost")

    def test_repr(self):
        assert repr(ViolationCounter(threshold=0.1)) == (
            "ViolationCounter(in_key='constraint_distance', threshold=0.1, "
            "terminate_on_violation=False)"
        )
        counter = ViolationCounter.from_cost(("safety", "cost"), terminate_on_violation=True)
        assert repr(counter) == (
            "ViolationCounter.from_cost(('safety', 'cost'), threshold=0.0, "
            "terminate_on_violation=True)"
        )
        clone = counter.clone()
        assert clone.use_cost and repr(clone) == repr(counter)
        assert repr(pickle.loads(pickle.dumps(counter))) == repr(counter)

    def test_nested_keys(self):
        t = pipeline(
            in_key=NESTED,
            violation_key=("safety", "violation"),
            episode_violations_key=("safety", "episode"),
            total_violations_key=("safety", "total"),
        )
        env = TransformedEnv(make_point_mass((2, 4)), t)
        check_env_specs(env)
        env.set_seed(0)
        rollout = env.rollout(6, up_policy)
        nxt = rollout["next"]
        torch.testing.assert_close(nxt["safety", "violation"], nxt[NESTED] <= 0)
        assert nxt["safety", "total"][..., -1].sum() > 0
        assert ("safety", "episode") in env.full_state_spec.keys(True)

    def test_imagined_states(self):
        # a model-like (unlocked) env steps N imagined states; the same real-env instance's
        # forward flags a batch of predicted states without counting them
        env = TransformedEnv(ImaginedPointMassEnv(), pipeline())
        start = env.reset().expand(64).clone()
        start["observation"] = torch.linspace(-1.2, 1.2, 64).unsqueeze(-1).expand(64, 2).clone()
        rollout = env.rollout(3, up_policy, tensordict=start, auto_reset=False)
        torch.testing.assert_close(
            rollout["next", "violation"], rollout["next", "constraint_distance"] <= 0
        )
        assert env.transform[1].total_violations.shape == (64,)
        # the next planning call may bring another number of candidates: a new count
        start = env.reset().expand(8).clone()
        start["observation"][:, 1] = 0.9
        rollout = env.rollout(2, up_policy, tensordict=start, auto_reset=False)
        torch.testing.assert_close(env.transform[1].total_violations, torch.full((8,), 2))

        real = make_env("reacher", seed=0)
        real.append_transform(ViolationCounter())
        real.rollout(3)
        counter = real.transform[-1]
        total = counter.total_violations.clone()
        imagined = TensorDict({"observation": torch.rand(1000, 8) - 0.5}, [1000])
        ConstraintDistance(make_constraint("reacher"))(imagined)
        counter(imagined)
        torch.testing.assert_close(imagined["violation"], imagined["constraint_distance"] <= 0)
        torch.testing.assert_close(counter.total_violations, total)
        real.close()

    def test_checkpoint(self):
        env = TransformedEnv(make_point_mass((2, 4)), pipeline())
        env.set_seed(0)
        env.rollout(8, up_policy)
        counter = env.transform[1]
        total = counter.total_violations.clone()
        assert total.sum() > 0
        state = counter.state_dict()
        torch.testing.assert_close(state["total_violations"], total)
        assert any(k.endswith("total_violations") for k in env.state_dict())
        # a fresh counter (unsized) takes the checkpoint's size and values
        fresh = ViolationCounter()
        fresh.load_state_dict(state)
        torch.testing.assert_close(fresh.total_violations, total)
        resumed = TransformedEnv(make_point_mass((2, 4)), Compose(ConstraintDistance(WALLS), fresh))
        resumed.set_seed(0)
        rollout = resumed.rollout(8, up_policy)
        torch.testing.assert_close(rollout["total_violations"][..., 0], total)
        torch.testing.assert_close(fresh.total_violations, 2 * total)
        # pickling and deepcopy keep the total; clone gives a fresh one for another env
        standalone = copy.deepcopy(fresh)
        standalone.reset_parent()
        torch.testing.assert_close(
            pickle.loads(pickle.dumps(standalone)).total_violations, 2 * total
        )
        twin = fresh.clone()
        assert twin.total_violations.numel() == 0 and twin.parent is None
        assert fresh.total_violations.sum() == 2 * total.sum()
        other = TransformedEnv(make_point_mass((3,)), Compose(ConstraintDistance(WALLS), twin))
        check_env_specs(other)
        assert twin.total_violations.shape == (3,)

    def test_device_and_dtype_moves(self):
        counter = ViolationCounter()
        counter._step(TensorDict({}, [2]), TensorDict({"constraint_distance": -torch.ones(2)}, [2]))
        counter.double()
        assert counter.total_violations.dtype == torch.int64  # counts stay integers
        assert counter.to("cpu") is counter
        meta = copy.deepcopy(counter).to("meta")
        assert meta.total_violations.device.type == "meta"
        out = meta._step(
            TensorDict({}, [2], device="meta"),
            TensorDict({"constraint_distance": torch.zeros(2, device="meta")}, [2], device="meta"),
        )
        assert out["total_violations"].device.type == "meta"
        torch.testing.assert_close(counter.total_violations, torch.tensor([1, 1]))

    def test_batch_mismatch_and_reset_total(self):
        counter = ViolationCounter()
        counter._step(TensorDict({}, [2]), TensorDict({"constraint_distance": -torch.ones(2)}, [2]))
        with pytest.raises(RuntimeError, match=r"ViolationCounter.*\[2\].*\[3\].*reset_total"):
            counter._step(
                TensorDict({}, [3]), TensorDict({"constraint_distance": torch.ones(3)}, [3])
            )
        counter.reset_total()
        out = counter._step(
            TensorDict({}, [3]), TensorDict({"constraint_distance": -torch.ones(3)}, [3])
        )
        torch.testing.assert_close(out["total_violations"], torch.ones(3, dtype=torch.int64))

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.int64])
    def test_changed_threshold_after_use(self, dtype):
        # the threshold is cached as a 0-d tensor of the input's dtype: a changed threshold
        # must be honoured, and an integer cost compared with the float threshold as it is
        counter = ViolationCounter.from_cost("cost", threshold=0.0)
        cost = torch.tensor([0, 1, 2, 3]).to(dtype)
        step = lambda: counter._step(  # noqa: E731
            TensorDict({}, [4]), TensorDict({"cost": cost}, [4])
        )["violation"]
        assert step().tolist() == [False, True, True, True]
        counter.threshold = 1.5
        assert step().tolist() == [False, False, True, True]
        distance = ViolationCounter(threshold=0.5)
        td = TensorDict({"constraint_distance": torch.tensor([0.25, 0.5, 0.75]).to(dtype)}, [3])
        flags = distance._step(TensorDict({}, [3]), td)["violation"].tolist()
        assert flags == ([True, True, True] if dtype == torch.int64 else [True, True, False])

    def test_bad_input(self):
        with pytest.raises(KeyError, match=r"ViolationCounter.*\('safety', 'distance'\)"):
            ViolationCounter(in_key=NESTED)._step(TensorDict(), TensorDict({"x": torch.zeros(())}))
        with pytest.raises(KeyError, match="ViolationCounter reads the key .*cost"):
            ViolationCounter.from_cost("cost")(TensorDict({"x": torch.zeros(())}))
        with pytest.raises(ValueError, match="NaN"):
            ViolationCounter()._step(
                TensorDict({}, [2]),
                TensorDict({"constraint_distance": torch.tensor([0.0, float("nan")])}, [2]),
            )
        with pytest.raises(ValueError, match="threshold"):
            ViolationCounter(threshold=float("inf"))
        with pytest.raises(TypeError, match="terminate_on_violation"):
            ViolationCounter(terminate_on_violation=1)
        tolerant = ViolationCounter()
        tolerant.set_missing_tolerance(True)
        out = tolerant._step(TensorDict(), TensorDict({"x": torch.zeros(())}))
        assert "violation" not in out.keys()
        assert "violation" not in tolerant(TensorDict({"x": torch.zeros(())})).keys()
