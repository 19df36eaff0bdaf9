"""ConstraintDistance: TorchRL's TransformBase contract plus its own behaviour."""

from __future__ import annotations

import copy
import pickle
from functools import partial

import pytest
import torch
from _toy_env import (
    WALLS,
    ImaginedPointMassEnv,
    make_point_mass,
    transformed,
    up_policy,
)
from tensordict import TensorDict, assert_close
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_safe.constraints import BoxObstacle
from torchrl_safe.envs import make_constraint, make_env
from torchrl_safe.transforms import ConstraintDistance

BATCHES = [(), (2,), (2, 4)]


class Keyed:
    """A plain callable ``td -> distance`` with ``in_keys``: the walls' distance."""

    def __init__(self, in_keys, trailing=False, result=None):
        self.in_keys = in_keys
        self.trailing = trailing
        self.result = result

    def __call__(self, td):
        if self.result is not None:
            return self.result
        distance = WALLS.distance(td)
        return distance.unsqueeze(-1) if self.trailing else distance


def states(batch, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return TensorDict({"observation": 3 * torch.rand(*batch, 2, generator=gen) - 1.5}, batch)


def reacher_env(out_key="constraint_distance", seed=0):
    env = make_env("reacher", seed=seed)
    env.append_transform(ConstraintDistance(make_constraint("reacher"), out_key=out_key))
    return env


class TestConstraintDistance:
    @pytest.mark.parametrize("batch", BATCHES)
    @pytest.mark.parametrize("out_key", ["constraint_distance", ("safety", "distance")])
    def test_single_trans_env_check(self, batch, out_key):
        env = TransformedEnv(make_point_mass(batch), ConstraintDistance(WALLS, out_key=out_key))
        check_env_specs(env)
        spec = env.observation_spec[out_key]
        assert spec.shape == torch.Size(batch) and spec.dtype == torch.float32

    def test_single_trans_env_check_reacher(self):
        # make_env writes constraint_distance itself: the transform overwrites it, same values
        env = reacher_env()
        check_env_specs(env)
        env.close()

    def test_serial_trans_env_check(self):
        env = SerialEnv(
            2, partial(transformed, make_point_mass, partial(ConstraintDistance, WALLS))
        )
        check_env_specs(env)
        env.close()

    def test_parallel_trans_env_check(self):
        inside = ParallelEnv(
            2, partial(transformed, make_point_mass, partial(ConstraintDistance, WALLS))
        )
        outside = TransformedEnv(SerialEnv(2, make_point_mass), ConstraintDistance(WALLS))
        try:
            check_env_specs(inside)
            results = []
            for env in (inside, outside):
                env.set_seed(3)
                results.append(env.rollout(4, up_policy, break_when_any_done=False))
            assert_close(results[0], results[1])
        finally:
            inside.close()
            outside.close()

    def test_trans_serial_env_check(self):
        env = TransformedEnv(
            SerialEnv(2, partial(make_env, "reacher")),
            ConstraintDistance(make_constraint("reacher"), out_key="distance"),
        )
        check_env_specs(env)
        td = env.rollout(3)
        assert td["next", "distance"].shape == (2, 3)
        # the same function as the task's own info entry
        torch.testing.assert_close(td["next", "distance"], td["next", "constraint_distance"])
        env.close()

    def test_trans_parallel_env_check(self, parallel_point_mass):
        outside = TransformedEnv(parallel_point_mass, ConstraintDistance(WALLS))
        inside = SerialEnv(
            2, partial(transformed, make_point_mass, partial(ConstraintDistance, WALLS))
        )
        try:
            check_env_specs(outside)
            results = []
            for env in (outside, inside):
                env.set_seed(5)
                results.append(env.rollout(4, up_policy, break_when_any_done=False))
            assert_close(results[0], results[1])
        finally:
            inside.close()

    @pytest.mark.parametrize("batch", BATCHES)
    def test_transform_no_env(self, batch):
        t = ConstraintDistance(WALLS)
        td = states(batch)
        td["next"] = states(batch, seed=1)
        t(td)
        assert td["constraint_distance"].shape == torch.Size(batch)
        torch.testing.assert_close(td["constraint_distance"], WALLS.distance(td))
        torch.testing.assert_close(td["next", "constraint_distance"], WALLS.distance(td["next"]))
        # the env-side entry points agree with forward
        step = t._step(td, states(batch, seed=1))
        torch.testing.assert_close(step["constraint_distance"], td["next", "constraint_distance"])
        reset = t._reset(td.empty(), states(batch))
        torch.testing.assert_close(reset["constraint_distance"], td["constraint_distance"])

    @pytest.mark.parametrize("batch", BATCHES)
    def test_transform_compose(self, batch):
        t = Compose(ConstraintDistance(WALLS, out_key=("safety", "distance")))
        td = t(states(batch))
        torch.testing.assert_close(td["safety", "distance"], WALLS.distance(td))
        next_td = t._step(td, states(batch, seed=2))
        torch.testing.assert_close(next_td["safety", "distance"], WALLS.distance(next_td))

    def test_transform_env(self):
        env = TransformedEnv(make_point_mass((2, 4)), ConstraintDistance(WALLS))
        env.set_seed(0)
        reset = env.reset()
        torch.testing.assert_close(reset["constraint_distance"], WALLS.distance(reset))
        step = env.rand_step(reset)
        torch.testing.assert_close(
            step["next", "constraint_distance"], WALLS.distance(step["next"])
        )
        rollout = env.rollout(6, up_policy, break_when_any_done=False)
        assert (rollout["next", "constraint_distance"] <= 0).any()  # it crosses the wall
        torch.testing.assert_close(
            rollout["next", "constraint_distance"], WALLS.distance(rollout["next"])
        )
        # a real task: the transform reproduces the env's own entry
        env = reacher_env(out_key=("safety", "distance"))
        rollout = env.rollout(5)
        torch.testing.assert_close(
            rollout["next", "safety", "distance"], rollout["next", "constraint_distance"]
        )
        torch.testing.assert_close(rollout["safety", "distance"], rollout["constraint_distance"])
        env.close()

    def test_transform_model(self):
        t = ConstraintDistance(WALLS)
        penalty = TensorDictModule(lambda d: d.clamp_max(0), ["constraint_distance"], ["penalty"])
        model = nn.Sequential(t, penalty)
        td = model(states((5,)))
        torch.testing.assert_close(td["penalty"], WALLS.distance(td).clamp_max(0))

    @pytest.mark.parametrize("rbclass", [ReplayBuffer, TensorDictReplayBuffer])
    def test_transform_rb(self, rbclass):
        rb = rbclass(storage=LazyTensorStorage(20))
        data = states((10,))
        data["next"] = states((10,), seed=4)
        rb.extend(data)
        rb.append_transform(ConstraintDistance(WALLS))
        sample = rb.sample(6)
        torch.testing.assert_close(sample["constraint_distance"], WALLS.distance(sample))
        torch.testing.assert_close(
            sample["next", "constraint_distance"], WALLS.distance(sample["next"])
        )

    def test_transform_inverse(self):
        pytest.skip("ConstraintDistance is not invertible: it only writes an observation.")

    # -- beyond the contract ---------------------------------------------------------------
    def test_imagined_states_same_instance(self):
        # the instance living in a real env scores a batch of N predicted states as well
        env = reacher_env()
        t = env.transform[-1]
        n = 1000
        gen = torch.Generator().manual_seed(0)
        imagined = TensorDict({"observation": torch.rand(n, 8, generator=gen) - 0.5}, [n])
        t(imagined)
        torch.testing.assert_close(
            imagined["constraint_distance"], make_constraint("reacher").distance(imagined)
        )
        env.close()

    def test_unlocked_model_env(self):
        # a learned-model env is stepped with any batch of imagined states
        env = TransformedEnv(ImaginedPointMassEnv(), ConstraintDistance(WALLS))
        start = env.reset().expand(16).clone()
        rollout = env.rollout(3, up_policy, tensordict=start, auto_reset=False)
        assert rollout["next", "constraint_distance"].shape == (16, 3)
        torch.testing.assert_close(
            rollout["next", "constraint_distance"], WALLS.distance(rollout["next"])
        )

    def test_missing_key(self):
        t = ConstraintDistance(BoxObstacle([0.0], [1.0], position_key=("robot", "pos")))
        with pytest.raises(KeyError, match=r"ConstraintDistance.*\('robot', 'pos'\)"):
            t(TensorDict({"observation": torch.zeros(3, 1)}, [3]))
        with pytest.raises(KeyError, match=r"ConstraintDistance.*\('robot', 'pos'\)"):
            t._step(TensorDict(), TensorDict({"observation": torch.zeros(1)}))
        t.set_missing_tolerance(True)
        td = t._call(TensorDict({"observation": torch.zeros(3, 1)}, [3]))
        assert "constraint_distance" not in td.keys()

    def test_nan_and_inf(self):
        t = ConstraintDistance(WALLS)
        with pytest.raises(ValueError, match="NaN"):
            t(TensorDict({"observation": torch.tensor([[0.0, float("nan")], [0.0, 0.0]])}, [2]))
        with pytest.raises(ValueError, match="NaN"):
            t(TensorDict({"observation": torch.tensor([0.0, float("nan")])}, []))

    def test_bad_constraint(self):
        with pytest.raises(TypeError, match="Constraint.*callable.*in_keys.*TensorDictModule"):
            ConstraintDistance(lambda td: td["observation"])
        with pytest.raises(TypeError, match="ConstraintDistance: constraint must be"):
            ConstraintDistance(WALLS.distance)  # a bound method has no in_keys
        two = TensorDictModule(lambda x: (x, x), ["observation"], ["a", "b"])
        with pytest.raises(TypeError, match=r"one entry.*\['a', 'b'\]"):
            ConstraintDistance(two)
        with pytest.raises(TypeError, match="in_keys"):
            ConstraintDistance(Keyed(in_keys=[]))
        with pytest.raises(TypeError, match="in_keys"):
            ConstraintDistance(Keyed(in_keys="observation"))
        with pytest.raises(TypeError, match="out_key"):
            ConstraintDistance(WALLS, out_key=None)
        with pytest.raises(TypeError):
            ConstraintDistance(WALLS, "distance")  # out_key is keyword-only
        bad = ConstraintDistance(Keyed(in_keys=["observation"], result=[0.0]))
        with pytest.raises(TypeError, match="must return a tensor"):
            bad(states((1,)))

    @pytest.mark.parametrize("batch", BATCHES)
    @pytest.mark.parametrize("trailing", [False, True])
    def test_callable_with_in_keys(self, batch, trailing):
        fn = Keyed(in_keys=["observation"], trailing=trailing)
        env = TransformedEnv(make_point_mass(batch), ConstraintDistance(fn))
        check_env_specs(env)
        env.set_seed(0)
        rollout = env.rollout(4, up_policy)
        torch.testing.assert_close(
            rollout["next", "constraint_distance"], WALLS.distance(rollout["next"])
        )
        assert env.transform.in_keys == ["observation"]

    @pytest.mark.parametrize("batch", BATCHES)
    def test_tensordict_module(self, batch):
        # e.g. a learned distance: a module with in_keys and one out_key
        net = nn.Linear(2, 1)
        module = TensorDictModule(net, ["observation"], [("model", "distance")])
        t = ConstraintDistance(module, out_key=("safety", "distance"))
        env = TransformedEnv(make_point_mass(batch), t)
        check_env_specs(env)
        rollout = env.rollout(3, up_policy)
        nxt = rollout["next"]
        with torch.no_grad():
            expected = net(nxt["observation"]).squeeze(-1)
        torch.testing.assert_close(nxt["safety", "distance"], expected)
        assert nxt["safety", "distance"].shape == (*batch, 3)
        # the module's own out-key is not left in the data; its parameters are the transform's
        assert ("model", "distance") not in nxt.keys(True)
        assert set(t.state_dict()) == {"constraint.module.weight", "constraint.module.bias"}
        with pytest.raises(KeyError, match="ConstraintDistance.*observation"):
            t(TensorDict({"x": torch.zeros(2)}, [2]))

    def test_float64_states_give_float32(self):
        td = ConstraintDistance(WALLS)(states((3,)).double())
        assert td["constraint_distance"].dtype == torch.float32

    def test_clone_rebind_to_device_state_dict_pickle(self):
        env = TransformedEnv(make_point_mass((2,)), ConstraintDistance(WALLS))
        t = env.transform
        twin = t.clone()
        assert twin.parent is None and twin.constraint is t.constraint
        other = TransformedEnv(make_point_mass((2, 4)), twin)
        check_env_specs(other)
        assert t.to("cpu") is t and t.to(torch.float64) is t
        check_env_specs(env)
        meta = copy.deepcopy(twin).to("meta")
        assert meta(states((2,)).to("meta"))["constraint_distance"].device.type == "meta"
        assert t.state_dict() == {}
        revived = pickle.loads(pickle.dumps(ConstraintDistance(WALLS, out_key=("a", "b"))))
        torch.testing.assert_close(revived(states((2,)))["a", "b"], WALLS.distance(states((2,))))
