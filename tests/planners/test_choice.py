"""ChoicePlanner: picks the sub-policy whose imagined future is best; shapes, seeding, errors."""

import pytest
import torch
from _point_mass import (
    WALL,
    PointMassEnv,
    PointMassModel,
    greedy_action,
    point_mass_reward,
    point_mass_termination,
)
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv

from torchrl_safe.envs import LearnedModelEnv
from torchrl_safe.planners import ChoicePlanner, PredictedSafety
from torchrl_safe.planners.choice import one_switch_sequences
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward


def policies():
    free = TensorDictModule(
        lambda obs, goal: greedy_action({"observation": obs, "goal": goal}),
        in_keys=["observation", "goal"],
        out_keys=["action"],
    )
    # "safe": brake and steer up, away from the wall's centre line
    safe = TensorDictModule(
        lambda obs: torch.stack([-obs[..., 2].clamp(-1, 1), torch.ones_like(obs[..., 0])], dim=-1),
        in_keys=["observation"],
        out_keys=["action"],
    )
    return free, safe


def model_env(real):
    base = LearnedModelEnv(
        PointMassModel(),
        real,
        reward_fn=point_mass_reward,
        termination_fn=point_mass_termination,
        context_keys=["goal"],
    )
    env = TransformedEnv(base, ConstraintDistance(WALL))
    return env.append_transform(PotentialFieldReward(coef=0.05, mode="add", weight=1.0))


def test_chooses_free_far_from_the_wall_and_safe_in_front_of_it():
    real = PointMassEnv()
    planner = ChoicePlanner(model_env(real), policies(), planning_horizon=10, num_candidates=64)
    torch.manual_seed(0)
    td = real.reset()
    far = planner(td.clone())
    assert far["choice"].item() == 0  # nothing in the way yet: go for the goal
    # just in front of the wall, moving fast towards it: the free policy would crash
    near = td.clone()
    near["observation"] = torch.tensor([0.7, 0.0, 1.5, 0.0])
    out = planner(near)
    assert out["choice"].item() == 1
    safe_action = policies()[1](near.clone())["action"]
    torch.testing.assert_close(out["action"], safe_action)


def test_keys_shapes_seed_and_plan():
    real = PointMassEnv()
    planner = ChoicePlanner(model_env(real), policies(), planning_horizon=5, num_candidates=16)
    td = real.reset().expand(3).clone()
    before = td.clone()
    torch.manual_seed(1)
    out = planner(td)
    assert out["choice"].shape == (3,) and out["choice"].dtype == torch.int64
    assert out["action"].shape == (3, 2)
    assert planner.action_spec.is_in(out["action"])
    for key in before.keys(True, True):
        assert torch.equal(out[key], before[key])
    plan = out["plan"]
    assert set(plan.keys()) == {"choices", "actions", "return", "min_distance", "observations"}
    assert plan["choices"].shape == (3, 5) and plan["actions"].shape == (3, 5, 2)
    assert plan["return"].shape == plan["min_distance"].shape == (3,)
    assert torch.equal(plan["choices"][:, 0], out["choice"])
    assert torch.equal(plan["actions"][:, 0], out["action"])  # the policies act within bounds
    torch.manual_seed(1)
    again = planner(before.clone())
    assert (again["plan"] == plan).all() and torch.equal(again["choice"], out["choice"])


def test_plan_follows_the_chosen_policies_on_the_predicted_states():
    real = PointMassEnv()
    free, safe = policies()
    planner = ChoicePlanner(model_env(real), [free, safe], planning_horizon=4, num_candidates=8)
    torch.manual_seed(0)
    plan = planner.plan(real.reset())
    state = real.reset()
    state["observation"] = plan["observations"][0]  # the first predicted state
    chosen = [free, safe][int(plan["choices"][1])]
    torch.testing.assert_close(plan["actions"][1], chosen(state)["action"])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"policies": "one"}, "at least two sub-policies"),
        ({"num_candidates": 1}, "num_candidates must be >= the 2 policies"),
        ({"planning_horizon": -2}, "planning_horizon must be an int >= 1"),
        ({"first_choice": "last"}, "first_choice must be one of"),
        ({"first_choice": "committed", "include_constant": False}, "include_constant=True"),
        ({"first_choice": "committed"}, "needs a safety_margin"),
        ({"sequences": "sobol"}, "sequences must be one of"),
        ({"sequences": "switches", "include_constant": False}, "needs include_constant=True"),
        ({"sequences": "switches", "num_candidates": 5}, r"needs num_candidates >= 6"),
    ],
)
def test_bad_arguments(kwargs, match):
    env = model_env(PointMassEnv())
    args = {"policies": policies(), "planning_horizon": 3, "num_candidates": 8, **kwargs}
    if args["policies"] == "one":
        args["policies"] = policies()[:1]
    with pytest.raises(ValueError, match=match):
        ChoicePlanner(env, **args)


def test_committed_first_choice_switches_as_soon_as_free_alone_would_violate():
    # approaching the wall at speed: "best" keeps choosing FREE while a later switch to SAFE
    # still saves the sequence; "committed" chooses FREE only where FREE for the whole
    # horizon is predicted safe, so it switches earlier, and never later
    real = PointMassEnv()
    env = model_env(real)
    free, safe = policies()
    kwargs = {"planning_horizon": 10, "num_candidates": 64, "safety_margin": 0.0}
    best = ChoicePlanner(env, [free, safe], **kwargs)
    committed = ChoicePlanner(env, [free, safe], first_choice="committed", **kwargs)
    free_alone_safe = PredictedSafety(env, free, horizon=10, margin=0.0)
    td = real.reset()
    rows = []
    for x in torch.linspace(0.0, 0.7, 15).tolist():
        state = td.clone()
        state["observation"] = torch.tensor([x, 0.0, 1.5, 0.0])
        torch.manual_seed(0)
        by_best = int(best(state.clone())["choice"])
        torch.manual_seed(0)
        by_committed = int(committed(state.clone())["choice"])
        rows.append((x, by_best, by_committed, bool(free_alone_safe(free(state.clone())))))
    for x, by_best, by_committed, free_ok in rows:
        if by_committed == 0:
            assert free_ok, f"x={x}: committed chose FREE where FREE alone is predicted unsafe"
        if by_best == 1:
            assert by_committed == 1, f"x={x}: committed switched later than best"
    # the rules differ: somewhere "best" still chooses FREE although FREE alone would crash
    assert any(b == 0 and c == 1 and not ok for _, b, c, ok in rows), rows


def test_one_switch_sequences_are_every_plan_with_at_most_one_switch():
    for p, k in ((2, 1), (2, 6), (3, 4)):
        seqs = one_switch_sequences(p, k)
        assert seqs.shape == (p + p * (p - 1) * (k - 1), k) and seqs.dtype == torch.int64
        assert torch.equal(seqs[:p], torch.arange(p).unsqueeze(-1).expand(p, k))
        switches = (seqs[:, 1:] != seqs[:, :-1]).sum(-1)
        assert switches.max() <= 1 and len({tuple(r) for r in seqs.tolist()}) == len(seqs)


def test_switches_finds_the_detours_random_sequences_miss():
    # in front of the wall: the best plan is "SAFE for a few steps to get round, then FREE";
    # independent choices flip about every other step and rarely hold that shape
    real = PointMassEnv()
    env = model_env(real)
    td = real.reset()
    kwargs = {"planning_horizon": 10, "num_candidates": 32, "safety_margin": 0.0}
    planners = {
        seq: ChoicePlanner(env, policies(), sequences=seq, **kwargs)
        for seq in ("random", "switches")
    }
    better = 0
    states = [(x, vx) for x in (0.2, 0.4, 0.5, 0.6, 0.7) for vx in (0.5, 1.0, 1.5)]
    for x, vx in states:
        state = td.clone()
        state["observation"] = torch.tensor([x, 0.0, vx, 0.0])
        returns = {}
        for seq, planner in planners.items():
            torch.manual_seed(0)
            plan = planner.plan(state.clone())
            returns[seq] = float(plan["return"])
        better += returns["switches"] > returns["random"]
    assert better >= 12, f"switches planned a higher return in only {better} of {len(states)}"
    # with exactly the one-switch candidates, nothing random is left: every plan has <= 1 switch
    exact = ChoicePlanner(
        env,
        policies(),
        planning_horizon=10,
        num_candidates=20,
        sequences="switches",
        safety_margin=0.0,
    )
    state = td.clone()
    state["observation"] = torch.tensor([0.5, 0.0, 1.0, 0.0])
    choices = exact.plan(state)["choices"]
    assert int((choices[1:] != choices[:-1]).sum()) <= 1
    torch.manual_seed(3)
    first = exact(state.clone())
    torch.manual_seed(3)
    assert torch.equal(exact(state.clone())["plan", "choices"], first["plan", "choices"])
