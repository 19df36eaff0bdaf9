"""PotentialFieldReward: TorchRL's TransformBase contract plus the field itself."""

from __future__ import annotations

import math
import pickle
from functools import partial

import pytest
import torch
from _toy_env import WALLS, ImaginedPointMassEnv, make_point_mass, transformed, up_policy
from tensordict import TensorDict, assert_close
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import Compose, ParallelEnv, RewardSum, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_safe.envs import make_env
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward

BATCHES = [(), (2,), (2, 4)]
NESTED = ("safety", "distance")


def pipeline(**kwargs) -> Compose:
    """The distance, then the field (on the point mass' walls)."""
    in_key = kwargs.get("in_key", "constraint_distance")
    return Compose(ConstraintDistance(WALLS, out_key=in_key), PotentialFieldReward(0.1, **kwargs))


def expected_field(x, coef, power=2.0, eps=1e-3):
    return -coef * x.clamp_min(eps) ** -power


def transition(batch, distance_shape_extra=(), seed=0):
    """A root/next pair with a distance and a reward, as an env step leaves them."""
    gen = torch.Generator().manual_seed(seed)
    distance = torch.randn((*batch, *distance_shape_extra), generator=gen)
    next_td = TensorDict(
        {"constraint_distance": distance, "reward": torch.randn((*batch, 1), generator=gen)},
        batch,
    )
    return TensorDict({}, batch), next_td


class TestPotentialFieldReward:
    @pytest.mark.parametrize("batch", BATCHES)
    @pytest.mark.parametrize("mode", ["replace", "add"])
    @pytest.mark.parametrize("reward_spec", [False, True])
    def test_single_trans_env_check(self, batch, mode, reward_spec):
        env = TransformedEnv(make_point_mass(batch), pipeline(mode=mode, reward_spec=reward_spec))
        check_env_specs(env)
        logged = env.full_reward_spec if reward_spec else env.full_observation_spec
        for key in ("task_reward", "safety_reward"):
            assert logged[key].shape == (*batch, 1)
        assert env.full_reward_spec["reward"].shape == (*batch, 1)
        if reward_spec:
            assert env.reward_keys == ["reward", "safety_reward", "task_reward"]
        else:
            assert env.reward_keys == ["reward"]
            assert "task_reward" not in env.full_reward_spec.keys()

    def test_reward_key_with_the_field_on_the_env(self):
        # the default keeps "reward" the env's only reward key, as TorchRL's losses expect
        env = TransformedEnv(make_point_mass((2,)), PotentialFieldReward(0.1))
        assert env.reward_key == "reward"
        assert TransformedEnv(make_point_mass(), pipeline(mode="add")).reward_key == "reward"
        # with the logging entries in the reward spec, TorchRL cannot pick one
        listed = TransformedEnv(make_point_mass(), pipeline(reward_spec=True))
        with pytest.raises(KeyError):
            _ = listed.reward_key

    def test_options_are_keyword_only(self):
        with pytest.raises(TypeError):
            PotentialFieldReward(0.1, 2)
        with pytest.raises(TypeError, match="in_key"):
            PotentialFieldReward(0.1, in_key=None)
        with pytest.raises(TypeError, match="reward_spec"):
            PotentialFieldReward(0.1, reward_spec=1)

    def test_single_trans_env_check_reacher(self):
        env = make_env("reacher", seed=0)
        env.append_transform(PotentialFieldReward(0.01, mode="add", weight=0.5))
        check_env_specs(env)
        env.close()

    def test_serial_trans_env_check(self):
        env = SerialEnv(2, partial(transformed, make_point_mass, pipeline))
        check_env_specs(env)
        env.close()

    def test_parallel_trans_env_check(self):
        inside = ParallelEnv(
            2, partial(transformed, make_point_mass, partial(pipeline, mode="add"))
        )
        outside = TransformedEnv(SerialEnv(2, make_point_mass), pipeline(mode="add"))
        try:
            check_env_specs(inside)
            results = []
            for env in (inside, outside):
                env.set_seed(1)
                results.append(env.rollout(5, up_policy, break_when_any_done=False))
            assert_close(results[0], results[1])
        finally:
            inside.close()
            outside.close()

    def test_trans_serial_env_check(self):
        env = TransformedEnv(
            SerialEnv(2, partial(make_env, "reacher")), PotentialFieldReward(0.01, mode="add")
        )
        check_env_specs(env)
        td = env.rollout(3)
        torch.testing.assert_close(
            td["next", "reward"], td["next", "task_reward"] + td["next", "safety_reward"]
        )
        env.close()

    def test_trans_parallel_env_check(self, parallel_point_mass):
        outside = TransformedEnv(parallel_point_mass, pipeline())
        inside = SerialEnv(2, partial(transformed, make_point_mass, pipeline))
        try:
            check_env_specs(outside)
            results = []
            for env in (outside, inside):
                env.set_seed(2)
                results.append(env.rollout(5, up_policy, break_when_any_done=False))
            assert_close(results[0], results[1])
        finally:
            inside.close()

    @pytest.mark.parametrize("batch", BATCHES)
    @pytest.mark.parametrize("extra", [(), (1,)], ids=["distance[*B]", "distance[*B,1]"])
    @pytest.mark.parametrize("power", [1, 2, 3.5])
    def test_transform_no_env(self, batch, extra, power):
        t = PotentialFieldReward(0.3, power=power)
        root, next_td = transition(batch, extra)
        reward = next_td["reward"].clone()
        distance = next_td["constraint_distance"].reshape(*batch, 1)
        out = t._step(root, next_td)
        field = expected_field(distance, 0.3, power)
        for key in ("reward", "task_reward", "safety_reward"):
            assert out[key].shape == (*batch, 1)
        torch.testing.assert_close(out["reward"], field)
        torch.testing.assert_close(out["safety_reward"], field)
        torch.testing.assert_close(out["task_reward"], reward)

    def test_field_values(self):
        t = PotentialFieldReward(coef=2.0, eps=0.01)
        x = torch.tensor([4.0, 0.5, 0.01, 0.005, 0.0, -3.0, math.inf, -math.inf])
        expected = torch.tensor([-0.125, -8.0, -2e4, -2e4, -2e4, -2e4, 0.0, -2e4])
        torch.testing.assert_close(t.field(x), expected)
        assert t.floor == -2e4
        # monotone: nearer the unsafe set is never better, a violation never beats safety
        grid = torch.linspace(-1, 1, 201)
        assert (t.field(grid).diff() >= 0).all()

    @pytest.mark.parametrize("weight", [0.0, 0.25, 3.0])
    def test_add_mode(self, weight):
        t = PotentialFieldReward(0.1, mode="add", weight=weight)
        root, next_td = transition((3,), (1,))
        task = next_td["reward"].clone()
        out = t._step(root, next_td)
        field = expected_field(out["constraint_distance"], 0.1)
        torch.testing.assert_close(out["reward"], task + weight * field)
        torch.testing.assert_close(out["task_reward"], task)
        torch.testing.assert_close(out["safety_reward"], field)

    @pytest.mark.parametrize("batch", BATCHES)
    @pytest.mark.parametrize("distance_extra", [(), (1,)])
    def test_add_mode_unit_weight_is_exact(self, batch, distance_extra):
        # weight 1 (the default) takes a plain sum: the same bits as task + 1 * field
        t = PotentialFieldReward(0.1, mode="add")
        root, next_td = transition(batch, distance_extra)
        task = next_td["reward"].clone()
        out = t._step(root, next_td)
        assert out["safety_reward"].shape == out["reward"].shape == (*batch, 1)
        assert torch.equal(out["reward"], torch.add(task, out["safety_reward"], alpha=1.0))
        assert torch.equal(
            out["safety_reward"], t.field(out["constraint_distance"]).reshape(task.shape)
        )

    @pytest.mark.parametrize("batch", BATCHES)
    def test_transform_compose(self, batch):
        t = Compose(PotentialFieldReward(0.1, mode="add"))
        root, next_td = transition(batch)
        task = next_td["reward"].clone()
        out = t._step(root, next_td)
        torch.testing.assert_close(out["reward"], task + out["safety_reward"])
        flat = t(transition(batch)[1])  # forward on a flat batch of states
        torch.testing.assert_close(flat["reward"], flat["task_reward"] + flat["safety_reward"])

    def test_transform_env(self):
        bare = make_point_mass((2, 4))
        env = TransformedEnv(make_point_mass((2, 4)), pipeline())
        # the logging entries are observations: a reset writes zeros (no step taken)
        reset = env.reset()
        for key in ("task_reward", "safety_reward"):
            torch.testing.assert_close(reset[key], torch.zeros(2, 4, 1))
        # in the reward spec they belong to steps only
        listed = TransformedEnv(make_point_mass((2, 4)), pipeline(reward_spec=True))
        assert "safety_reward" not in listed.reset().keys()
        results = []
        for e in (bare, env):
            e.set_seed(0)
            results.append(e.rollout(6, up_policy, break_when_any_done=False))
        plain, shaped = results
        nxt = shaped["next"]
        torch.testing.assert_close(nxt["task_reward"], plain["next", "reward"])
        field = expected_field(WALLS.distance(nxt).unsqueeze(-1), 0.1)
        torch.testing.assert_close(nxt["reward"], field)
        assert (nxt["constraint_distance"] <= 0).any()
        assert torch.isfinite(nxt["reward"]).all()
        # every violating state gets the floor -coef * eps**-power
        violated = nxt["reward"][nxt["constraint_distance"] <= 0]
        torch.testing.assert_close(violated, torch.full_like(violated, -0.1 * 1e-3**-2))
        # TorchRL carries the last step's entries to the root, as for any observation
        torch.testing.assert_close(
            shaped["safety_reward"][..., 1:, :], nxt["safety_reward"][..., :-1, :]
        )
        assert (shaped["safety_reward"][..., 0, :] == 0).all()

    def test_partial_reset(self):
        env = TransformedEnv(make_point_mass((2, 4)), pipeline(mode="add"))
        env.set_seed(0)
        last = env.rollout(3, up_policy)[..., -1]["next"].clone()
        before = last["safety_reward"].clone()
        assert (before != 0).all()
        mask = torch.tensor([[True, False, True, False], [False, False, True, True]])
        last["_reset"] = mask.unsqueeze(-1)
        reset = env.reset(last)
        for key in ("safety_reward", "task_reward"):
            torch.testing.assert_close(reset[key], torch.where(mask.unsqueeze(-1), 0.0, last[key]))

    def test_native_autoreset_hook(self):
        # envs that reset inside step hand the live tensordict with a _reset mask to the hook
        t = PotentialFieldReward(0.1)
        td = TensorDict(
            {
                "task_reward": torch.tensor([[1.0], [2.0], [3.0]]),
                "safety_reward": torch.tensor([[-1.0], [-2.0], [-3.0]]),
                "_reset": torch.tensor([[True], [False], [True]]),
            },
            [3],
        )
        out = t._reset_on_native_autoreset(td, td)
        torch.testing.assert_close(out["task_reward"], torch.tensor([[0.0], [2.0], [0.0]]))
        torch.testing.assert_close(out["safety_reward"], torch.tensor([[0.0], [-2.0], [0.0]]))

    def test_transform_env_reacher(self):
        results = []
        for transforms in ([], [PotentialFieldReward(0.01, mode="add", weight=0.5)]):
            env = make_env("reacher", seed=0)
            for t in transforms:
                env.append_transform(t)
            torch.manual_seed(0)
            results.append(env.rollout(5))
            env.close()
        plain, shaped = results
        torch.testing.assert_close(shaped["next", "task_reward"], plain["next", "reward"])
        distance = shaped["next", "constraint_distance"].unsqueeze(-1)
        torch.testing.assert_close(shaped["next", "safety_reward"], expected_field(distance, 0.01))
        torch.testing.assert_close(
            shaped["next", "reward"],
            plain["next", "reward"] + 0.5 * shaped["next", "safety_reward"],
        )

    def test_reward_sum_after(self):
        # RewardSum sums reward-spec entries: the logging entries go there with reward_spec
        env = TransformedEnv(make_point_mass((2,)), pipeline(mode="add", reward_spec=True))
        env.append_transform(RewardSum())
        check_env_specs(env)
        td = env.rollout(4, up_policy, break_when_any_done=False)
        for key in ("reward", "task_reward", "safety_reward"):
            torch.testing.assert_close(
                td["next", f"episode_{key}"][:, -1], td["next", key].sum(1), rtol=1e-5, atol=1e-3
            )

    def test_transform_model(self):
        t = PotentialFieldReward(0.1)
        critic = TensorDictModule(lambda r: 2 * r, ["reward"], ["value"])
        td = nn.Sequential(t, critic)(transition((4,))[1])
        torch.testing.assert_close(td["value"], 2 * td["safety_reward"])

    @pytest.mark.parametrize("rbclass", [ReplayBuffer, TensorDictReplayBuffer])
    def test_transform_rb(self, rbclass):
        rb = rbclass(storage=LazyTensorStorage(20))
        root, next_td = transition((10,))
        data = root.update({"next": next_td})
        rb.extend(data)
        rb.append_transform(PotentialFieldReward(0.1, mode="add"))
        sample = rb.sample(8)
        nxt = sample["next"]
        torch.testing.assert_close(nxt["reward"], nxt["task_reward"] + nxt["safety_reward"])
        torch.testing.assert_close(
            nxt["safety_reward"], expected_field(nxt["constraint_distance"].unsqueeze(-1), 0.1)
        )

    def test_relabel_is_idempotent(self):
        # data collected through the transform, relabelled with another coef: the task reward
        # is read from task_reward, so the old field is not added twice
        root, next_td = transition((6,))
        task = next_td["reward"].clone()
        data = root.update({"next": next_td})
        PotentialFieldReward(0.1, mode="add").forward(data)
        relabel = PotentialFieldReward(0.5, mode="add")
        relabel.forward(data)
        relabel.forward(data)
        field = expected_field(data["next", "constraint_distance"].unsqueeze(-1), 0.5)
        torch.testing.assert_close(data["next", "reward"], task + field)

    def test_transform_inverse(self):
        pytest.skip("PotentialFieldReward is not invertible: a reward is not fed back to the env.")

    # -- beyond the contract ---------------------------------------------------------------
    def test_nested_keys(self):
        t = Compose(
            ConstraintDistance(WALLS, out_key=NESTED),
            PotentialFieldReward(
                0.1, in_key=NESTED, mode="add", safety_reward_key=("safety", "reward")
            ),
        )
        env = TransformedEnv(make_point_mass((2, 4)), t)
        check_env_specs(env)
        td = env.rollout(3, up_policy)
        nxt = td["next"]
        torch.testing.assert_close(nxt["reward"], nxt["task_reward"] + nxt["safety", "reward"])
        assert ("safety", "reward") in env.full_observation_spec.keys(True)
        assert env.reward_keys == ["reward"]

    def test_imagined_states(self):
        # a batch of N imagined next states through a model-like (unlocked) env
        env = TransformedEnv(ImaginedPointMassEnv(), pipeline(mode="add"))
        start = env.reset().expand(32).clone()
        start["observation"] = torch.linspace(-1.2, 1.2, 32).unsqueeze(-1).expand(32, 2).clone()
        rollout = env.rollout(2, up_policy, tensordict=start, auto_reset=False)
        nxt = rollout["next"]
        assert nxt["reward"].shape == (32, 2, 1)
        field = expected_field(WALLS.distance(nxt).unsqueeze(-1), 0.1)
        torch.testing.assert_close(nxt["reward"], nxt["task_reward"] + field)

    @pytest.mark.parametrize(
        "kwargs, match",
        [
            ({"coef": 0.0}, "coef"),
            ({"coef": -1.0}, "coef"),
            ({"coef": float("nan")}, "coef"),
            ({"coef": 1.0, "eps": 0.0}, "eps"),
            ({"coef": 1.0, "eps": -1e-3}, "eps"),
            ({"coef": 1.0, "power": 0}, "power"),
            ({"coef": 1.0, "mode": "multiply"}, r"mode.*\('replace', 'add'\).*'multiply'"),
            ({"coef": 1.0, "mode": "add", "weight": -1.0}, "weight"),
            ({"coef": 1.0, "weight": 0.5}, "weight=0.5.*mode='add'"),
            ({"coef": 1.0, "eps": 1e-30, "power": 2}, "overflows float32"),
        ],
    )
    def test_bad_arguments(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            PotentialFieldReward(**kwargs)

    def test_missing_keys(self):
        t = PotentialFieldReward(0.1, in_key=NESTED)
        with pytest.raises(KeyError, match=r"PotentialFieldReward.*\('safety', 'distance'\)"):
            t._step(TensorDict(), TensorDict({"reward": torch.zeros(1)}))
        with pytest.raises(KeyError, match="PotentialFieldReward reads the key .*reward"):
            t(TensorDict({NESTED: torch.zeros(())}))
        t.set_missing_tolerance(True)
        assert "safety_reward" not in t._call(TensorDict({"reward": torch.zeros(1)})).keys()
        # an env without the reward key in its spec
        with pytest.raises(KeyError, match="PotentialFieldReward.*'score'"):
            env = TransformedEnv(make_point_mass(), PotentialFieldReward(0.1, reward_key="score"))
            check_env_specs(env)

    @pytest.mark.parametrize("batch", [(), (3,)])
    def test_nan_distance(self, batch):
        root, next_td = transition(batch)
        next_td["constraint_distance"] = torch.full(batch, float("nan"))
        with pytest.raises(ValueError, match="NaN"):
            PotentialFieldReward(0.1)._step(root, next_td)

    def test_bad_distance_shape(self):
        root, next_td = transition((3,))
        next_td["constraint_distance"] = torch.zeros(3, 2)
        with pytest.raises(ValueError, match=r"\[3\] or \[3, 1\]"):
            PotentialFieldReward(0.1)._step(root, next_td)

    def test_float64_reward(self):
        root, next_td = transition((3,))
        next_td["reward"] = next_td["reward"].double()
        out = PotentialFieldReward(0.1, mode="add")._step(root, next_td)
        assert out["reward"].dtype == out["safety_reward"].dtype == torch.float64

    def test_changed_coef_and_dtypes_after_use(self):
        # the field's coefficient is cached as a 0-d tensor per dtype: a changed coef and a
        # float64 reward after a float32 one must both be honoured
        t = PotentialFieldReward(0.1)
        root, next_td = transition((3,))
        t._step(root, next_td.clone())
        t.coef = 0.5
        out = t._step(root, next_td.clone())
        torch.testing.assert_close(
            out["safety_reward"].squeeze(-1), expected_field(next_td["constraint_distance"], 0.5)
        )
        double = next_td.clone()
        double["reward"] = double["reward"].double()
        double["constraint_distance"] = double["constraint_distance"].double()
        out = t._step(root, double)
        assert out["safety_reward"].dtype == torch.float64
        assert torch.equal(
            out["safety_reward"].squeeze(-1),
            -0.5 * double["constraint_distance"].clamp_min(1e-3) ** -2.0,
        )

    def test_clone_rebind_to_state_dict_pickle(self):
        env = TransformedEnv(make_point_mass((2,)), pipeline(mode="add"))
        t = env.transform[1]
        twin = t.clone()
        assert twin.parent is None
        rebound = TransformedEnv(make_point_mass((2, 4)), Compose(env.transform[0].clone(), twin))
        check_env_specs(rebound)
        assert t.to(torch.float64) is t and t.to("meta") is t
        check_env_specs(env)
        assert t.state_dict() == {}
        revived = pickle.loads(pickle.dumps(t.clone()))
        assert repr(revived) == repr(t) and revived.parent is None
        root, next_td = transition((3,))
        torch.testing.assert_close(
            revived._step(root, next_td.clone())["reward"], t._step(root, next_td)["reward"]
        )
