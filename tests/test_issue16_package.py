"""Regression tests of issue 16, items 5 and 6 (package side).

Non-finite model predictions never reach a planner's plan; ViolationCounter's cost path
(NaN, threshold, bad keys); DynamicsTrainer stops on divergence, keeping the best finite
weights; the three tasks clip out-of-range actions and score the clipped action.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, TransformedEnv

from torchrl_safe.envs import LearnedModelEnv, get_task, make_gym_env
from torchrl_safe.models import DynamicsModel, DynamicsTrainer, train_val_gap
from torchrl_safe.planners import (
    ChoicePlanner,
    NonFinitePlanError,
    PredictedSafety,
    RandomShootingPlanner,
)
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward, ViolationCounter

# -- a toy model env whose model breaks down for large actions ---------------------------------
#: candidates whose first action entry exceeds this get a broken prediction
BREAK = 0.5


class _Specs(EnvBase):
    """Only the specs a LearnedModelEnv copies: observation (2,), action (1,) in [-1, 1]."""

    def __init__(self):
        super().__init__(batch_size=torch.Size([]))
        self.observation_spec = Composite(observation=Unbounded((2,)), shape=())
        self.action_spec = Bounded(-1.0, 1.0, (1,))
        self.reward_spec = Unbounded((1,))

    def _reset(self, tensordict=None, **kwargs):
        return TensorDict({"observation": torch.tensor([0.0, -1.0])}, [])

    def _step(self, tensordict):
        raise NotImplementedError

    def _set_seed(self, seed):
        pass


class BrokenModel(torch.nn.Module):
    """Keeps the state, except that where ``action[0] > BREAK`` (in ``members``) it predicts
    ``bad`` for observation[1] (or for everything, ``everywhere=True``)."""

    def __init__(self, bad: float, *, everywhere=False, ensemble_size=1, members=None):
        super().__init__()
        self.bad, self.everywhere = bad, everywhere
        self.ensemble_size = ensemble_size
        self.members = members

    def predict(self, observation, action, member=None, member_mode=None):
        broken = action[..., 0] > BREAK
        if self.everywhere:
            broken = torch.ones_like(broken)
        if self.members is not None and member is not None:
            broken = broken & torch.isin(member, torch.tensor(self.members))
        next_obs = observation.clone()
        column = next_obs[..., 1]
        next_obs[..., 1] = torch.where(broken, torch.full_like(column, self.bad), column)
        if self.everywhere:
            next_obs[..., 0] = torch.where(broken, self.bad, next_obs[..., 0])
        return next_obs, None


def action_reward(td):
    """Rewards the first action entry: the broken candidates have the best returns."""
    return td.get("action")[..., 0]


def never_done(td):
    obs = td.get(("next", "observation"))
    return torch.zeros(obs.shape[:-1], dtype=torch.bool)


def model_env(model, *, distance=False):
    env = LearnedModelEnv(model, _Specs(), reward_fn=action_reward, termination_fn=never_done)
    if distance:
        # observation[1] is the distance: the start (-1) is unsafe, +inf "infinitely safe"
        module = TensorDictModule(lambda obs: obs[..., 1], ["observation"], ["d"])
        env = TransformedEnv(env, ConstraintDistance(module))
    return env


def start():
    return TensorDict({"observation": torch.tensor([0.0, -1.0])}, [])


def assert_plan_finite(td):
    first = td["plan", "actions"][0]
    assert float(first[0]) <= BREAK, "a broken candidate was chosen"
    assert torch.isfinite(td["plan", "observations"]).all()
    assert math.isfinite(float(td["plan", "return"]))
    assert torch.isfinite(td["action"]).all()


# the finite-plan tests reason about uniformly drawn candidates (the planner's sampling
# before the colored default), e.g. that the best finite first action is above 0.5
class TestFinitePlans:
    @pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
    def test_random_shooting_never_picks_a_non_finite_state(self, bad):
        torch.manual_seed(0)
        planner = RandomShootingPlanner(
            model_env(BrokenModel(bad)), planning_horizon=3, num_candidates=64, sampling="uniform"
        )
        td = planner(start())
        assert_plan_finite(td)
        # the best finite candidate by return: the largest first action <= BREAK
        assert float(td["plan", "return"]) > 0.5

    def test_inf_state_is_not_infinitely_safe(self):
        # regression: +inf predictions gave distance +inf, ranked above every real plan
        torch.manual_seed(0)
        planner = RandomShootingPlanner(
            model_env(BrokenModel(float("inf")), distance=True),
            planning_horizon=3,
            num_candidates=64,
            safety_margin=0.0,
            sampling="uniform",
        )
        td = planner(start())
        assert_plan_finite(td)
        assert float(td["plan", "min_distance"]) == -1.0  # the real (unsafe) prediction

    def test_nan_through_the_safety_transforms_is_dropped_not_raised(self):
        # with allow_nan, a NaN state gives a NaN distance and field: the candidate is
        # dropped by the planner instead of the transform raising mid-plan
        torch.manual_seed(0)
        module = TensorDictModule(lambda obs: obs[..., 1], ["observation"], ["d"])
        env = TransformedEnv(
            LearnedModelEnv(
                BrokenModel(float("nan")),
                _Specs(),
                reward_fn=action_reward,
                termination_fn=never_done,
            ),
            Compose(
                ConstraintDistance(module, allow_nan=True),
                PotentialFieldReward(1e-3, mode="add", allow_nan=True),
            ),
        )
        planner = RandomShootingPlanner(
            env, planning_horizon=3, num_candidates=64, sampling="uniform"
        )
        assert_plan_finite(planner(start()))
        strict = TransformedEnv(
            LearnedModelEnv(
                BrokenModel(float("nan")),
                _Specs(),
                reward_fn=action_reward,
                termination_fn=never_done,
            ),
            ConstraintDistance(module),
        )
        with pytest.raises(ValueError, match="NaN"):
            RandomShootingPlanner(
                strict, planning_horizon=3, num_candidates=64, sampling="uniform"
            )(start())

    def test_ensemble_member_breaking_rejects_the_candidate(self):
        torch.manual_seed(0)
        model = BrokenModel(float("inf"), ensemble_size=2, members=[1])
        planner = RandomShootingPlanner(
            model_env(model),
            planning_horizon=3,
            num_candidates=32,
            ensemble_members=2,
            sampling="uniform",
        )
        assert_plan_finite(planner(start()))

    def test_all_candidates_non_finite_raises(self):
        planner = RandomShootingPlanner(
            model_env(BrokenModel(float("nan"), everywhere=True)),
            planning_horizon=3,
            num_candidates=16,
            sampling="uniform",
        )
        with pytest.raises(NonFinitePlanError, match=r"RandomShootingPlanner.*all 16 candidate"):
            planner(start())
        assert issubclass(NonFinitePlanError, RuntimeError)
        with pytest.raises(NonFinitePlanError, match="Check the dynamics model"):
            planner.plan(start().expand(3).clone())

    def test_choice_planner_never_picks_a_non_finite_state(self):
        torch.manual_seed(0)
        # sub-policy 0 pushes the model past BREAK (best reward, NaN states), 1 does not
        push = TensorDictModule(
            lambda obs: torch.ones(*obs.shape[:-1], 1), ["observation"], ["action"]
        )
        rest = TensorDictModule(
            lambda obs: torch.zeros(*obs.shape[:-1], 1), ["observation"], ["action"]
        )
        env = model_env(BrokenModel(float("nan")))
        planner = ChoicePlanner(env, [push, rest], planning_horizon=3, num_candidates=8)
        td = planner(start())
        assert td["plan", "choices"].tolist() == [1, 1, 1] and int(td["choice"]) == 1
        assert torch.isfinite(td["plan", "observations"]).all()
        broken = ChoicePlanner(
            model_env(BrokenModel(float("nan"), everywhere=True)),
            [push, rest],
            planning_horizon=3,
            num_candidates=8,
        )
        with pytest.raises(NonFinitePlanError, match="ChoicePlanner"):
            broken(start())

    def test_predicted_safety_refuses_non_finite_predictions(self):
        env = model_env(BrokenModel(float("inf")), distance=True)
        stay = TensorDictModule(
            lambda obs: torch.zeros(*obs.shape[:-1], 1), ["observation"], ["action"]
        )
        check = PredictedSafety(env, stay, horizon=3, margin=0.0)
        td = TensorDict(
            {
                "observation": torch.tensor([[0.0, 1.0], [0.0, 1.0]]),
                "action": torch.tensor([[0.0], [1.0]]),
            },
            [2],
        )
        # a finite safe prediction is safe; an +inf one is not "infinitely safe"
        assert check(td).tolist() == [True, False]

    def test_finite_models_plan_as_before(self):
        # with every prediction finite, the plan is that of the plain argmax of the returns
        torch.manual_seed(3)
        planner = RandomShootingPlanner(
            model_env(BrokenModel(0.0)), planning_horizon=2, num_candidates=20, sampling="uniform"
        )
        torch.manual_seed(3)
        sequences = planner.action_spec.rand(torch.Size((20, 2)))
        torch.manual_seed(3)
        plan = planner.plan(start())
        expected = sequences[sequences[:, :, 0].sum(-1).argmax()]
        torch.testing.assert_close(plan["actions"], expected, rtol=0, atol=0)


# -- ViolationCounter's cost path --------------------------------------------------------------
class TestViolationCounterCost:
    def test_nan_cost_raises_like_a_nan_distance(self):
        cost = TensorDict({"next": {"cost": torch.tensor([0.0, float("nan")])}}, [2])
        with pytest.raises(ValueError, match="NaN in 'cost'"):
            ViolationCounter.from_cost("cost")(cost)
        distance = TensorDict({"next": {"d": torch.tensor([1.0, float("nan")])}}, [2])
        with pytest.raises(ValueError, match="NaN in 'd'"):
            ViolationCounter("d")(distance)

    def test_threshold_is_honoured_for_costs(self):
        td = TensorDict({"cost": torch.tensor([0.0, 0.5, 0.7, 2.0], dtype=torch.float64)}, [4])
        counter = ViolationCounter.from_cost("cost", threshold=0.5)
        assert counter(td)["violation"].tolist() == [False, False, True, True]
        assert ViolationCounter.from_cost("cost")(td)["violation"].tolist() == [
            False,
            True,
            True,
            True,
        ]

    @pytest.mark.parametrize("bad", [None, 3, ""])
    def test_bad_keys_name_the_argument(self, bad):
        with pytest.raises(TypeError, match="in_key must be a key of a tensordict"):
            ViolationCounter(in_key=bad)
        with pytest.raises(ValueError, match="cost_key must be a key of a tensordict"):
            ViolationCounter.from_cost(bad)

    def test_from_cost_is_a_plain_construction(self):
        counter = ViolationCounter.from_cost(("safety", "cost"), threshold=0.25)
        assert type(counter) is ViolationCounter and counter.use_cost
        assert counter.in_keys == [("safety", "cost")] and counter.threshold == 0.25
        assert counter.total_violations.shape == (0,)
        assert not ViolationCounter().use_cost


# -- DynamicsTrainer and divergence ------------------------------------------------------------
def transitions(n=200, scale=1.0):
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(n, 3, generator=g), torch.randn(n, 1, generator=g)
    nxt = 0.9 * obs + 0.1 * act
    return TensorDict(
        {"observation": scale * obs, "action": act, "next": {"observation": scale * nxt}}, [n]
    )


class TestDivergence:
    def test_divergence_warns_stops_and_keeps_the_best_weights(self):
        torch.manual_seed(0)
        model = DynamicsModel(3, 1, hidden_sizes=(16,))
        kept = {}

        class BlowUpAfterEpoch2:
            """A logger that, once epoch 2 is logged, sets a learning rate that diverges."""

            def log_scalar(self, name, value, step):
                if name.endswith("val_loss") and step == 2:
                    kept.update({k: v.clone() for k, v in model.state_dict().items()})
                    for group in trainer.optimizer.param_groups:
                        group["lr"] = 1e20

        trainer = DynamicsTrainer(
            model, lr=1e-2, batch_size=32, max_epochs=10, patience=None, logger=BlowUpAfterEpoch2()
        )
        with pytest.warns(RuntimeWarning, match=r"diverged at epoch 3, a non-finite loss"):
            history = trainer.fit(transitions())
        assert [r["epoch"] for r in history] == [1, 2, 3]
        assert [r["diverged"] for r in history] == [False, False, True]
        assert trainer.diverged and not math.isfinite(history[-1]["train_loss"])
        # the best finite epoch's weights are restored (here epoch 2's, the last finite one)
        assert trainer.best_epoch == 2
        for k, v in model.state_dict().items():
            torch.testing.assert_close(v, kept[k], rtol=0, atol=0)
        assert train_val_gap(history)["best_epoch"] == 2
        # the trainer can fit again, from a cleared optimiser state
        for group in trainer.optimizer.param_groups:
            group["lr"] = 1e-2
        assert not trainer.optimizer.state
        trainer.logger = None
        trainer.fit(transitions())
        assert not trainer.diverged

    def test_no_finite_epoch_raises(self):
        torch.manual_seed(0)
        model = DynamicsModel(3, 1, hidden_sizes=(16,))
        before = {k: v.clone() for k, v in model.state_dict().items()}
        trainer = DynamicsTrainer(model, lr=1e30, max_epochs=5, patience=None)
        with pytest.raises(RuntimeError, match="diverged at epoch 1.*before any epoch"):
            trainer.fit(transitions())
        assert trainer.diverged and trainer.history[-1]["diverged"]
        for k, v in model.state_dict().items():
            if k.startswith("layers."):  # (the normaliser is refitted, as in any fit)
                torch.testing.assert_close(v, before[k], rtol=0, atol=0)

    def test_huge_data_gives_infinite_val_mse_and_raises(self):
        # regression: val_mse=inf (squares overflow float32) ended training without a word
        torch.manual_seed(0)
        trainer = DynamicsTrainer(DynamicsModel(3, 1, hidden_sizes=(8,)), max_epochs=2)
        with pytest.raises(RuntimeError, match="val_mse=inf"):
            trainer.fit(transitions(scale=1e30))

    def test_finite_training_is_unchanged(self):
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            torch.manual_seed(0)
            model = DynamicsModel(3, 1, hidden_sizes=(8,))
            trainer = DynamicsTrainer(model, lr=1e-2, max_epochs=4)
            history = trainer.fit(transitions())
        assert not trainer.diverged and [r["diverged"] for r in history] == [False] * 4


# -- out-of-range actions ----------------------------------------------------------------------
def _step_twice(task, action, clipped, seed=0):
    out = []
    for a in (action, clipped):
        env = make_gym_env(task)
        env.reset(seed=seed)
        for _ in range(2):  # a step from rest, then one with velocities
            obs, reward, terminated, _, info = env.step(a)
        out.append((obs, reward, terminated, info))
        env.close()
    return out


@pytest.mark.parametrize("task", ["reacher", "racecar", "ant"])
def test_out_of_range_action_acts_and_scores_as_the_clipped_one(task):
    env = make_gym_env(task)
    shape, low, high = env.action_space.shape, env.action_space.low, env.action_space.high
    env.close()
    action = np.where(np.arange(shape[0]) % 2 == 0, 3.0, -5.0).astype(np.float32)
    action[0] = 0.5 * high[0]  # one entry within range stays as it is
    clipped = np.clip(action, low, high)
    (obs_a, r_a, t_a, info_a), (obs_c, r_c, t_c, info_c) = _step_twice(task, action, clipped)
    for key in obs_a:
        np.testing.assert_array_equal(obs_a[key], obs_c[key])
    assert r_a == r_c and t_a == t_c
    assert info_a["cost"] == info_c["cost"]
    # the torch reward of the model env scores the out-of-range action as the env does
    spec = get_task(task)

    def transition(a):
        td = TensorDict(
            {
                "observation": torch.zeros(obs_a["observation"].shape),
                "action": torch.as_tensor(a),
                "next": {"observation": torch.as_tensor(obs_a["observation"])},
            },
            [],
        )
        for key in spec.context_keys:
            td[key] = torch.as_tensor(obs_a[key])
        return td

    torch.testing.assert_close(
        spec.reward_fn(transition(action)), spec.reward_fn(transition(clipped))
    )
