"""MixtureActor: choice, selection, sampling statistics, log-probabilities, gradients, collector."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torch.distributions import Normal
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_safe.actors import FREE, SAFE, MixtureActor

OBS, ACT = 3, 2


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # Tiny nets on shared cores: extra intra-op threads only contend and make timings erratic.
    # (A fixture here, not in a conftest.py: --doctest-modules imports every conftest.py as a
    # module named "conftest", and two of them in rootdir-style test folders clash.)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


class FixedLogits(nn.Module):
    """Logits that do not depend on the state (a trainable parameter), broadcast to the batch."""

    def __init__(self, logits):
        super().__init__()
        self.logits = nn.Parameter(torch.as_tensor(logits, dtype=torch.float32))

    def forward(self, obs):
        return self.logits.expand(*obs.shape[:-1], -1)


def constant_policy(value: float) -> TensorDictModule:
    return TensorDictModule(
        lambda obs: torch.full((*obs.shape[:-1], ACT), value),
        in_keys=["observation"],
        out_keys=["action"],
    )


def linear_choice(n: int = 2) -> TensorDictModule:
    return TensorDictModule(nn.Linear(OBS, n), in_keys=["observation"], out_keys=["choice_logits"])


def linear_policy() -> TensorDictModule:
    return TensorDictModule(nn.Linear(OBS, ACT), in_keys=["observation"], out_keys=["action"])


def gaussian_policy(loc: float, scale: float) -> ProbabilisticActor:
    """A ProbabilisticActor with a Normal of fixed, state-independent loc and scale."""
    params = TensorDictModule(
        lambda obs: (
            torch.full((*obs.shape[:-1], ACT), loc),
            torch.full((*obs.shape[:-1], ACT), scale),
        ),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    )
    return ProbabilisticActor(params, in_keys=["loc", "scale"], distribution_class=Normal)


def observation(batch) -> TensorDict:
    return TensorDict({"observation": torch.randn(*batch, OBS)}, batch)


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
@pytest.mark.parametrize("evaluate", ["all", "chosen"])
def test_keys_shapes_and_selection(batch, evaluate):
    torch.manual_seed(0)
    actor = MixtureActor(
        linear_choice(), [constant_policy(-1.0), constant_policy(1.0)], evaluate=evaluate
    )
    td = actor(observation(batch))
    assert td["choice_logits"].shape == (*batch, 2)
    assert td["choice_probs"].shape == (*batch, 2)
    assert td["choice"].shape == batch and td["choice"].dtype == torch.int64
    assert td["action"].shape == (*batch, ACT)
    torch.testing.assert_close(td["choice_probs"].sum(-1), torch.ones(batch))
    # argmax mode: the choice is the most probable one, and the action is its policy's
    assert torch.equal(td["choice"], td["choice_logits"].argmax(-1))
    expected = torch.where(td["choice"] == SAFE, 1.0, -1.0).unsqueeze(-1).expand(*batch, ACT)
    assert torch.equal(td["action"], expected)
    assert set(actor.out_keys) == {"choice_logits", "choice_probs", "choice", "action"}
    assert actor.in_keys == ["observation"]


def test_all_and_chosen_agree_with_real_subpolicies():
    torch.manual_seed(0)
    choice, free, safe = linear_choice(), linear_policy(), linear_policy()
    td = observation((64,))
    a_all = MixtureActor(choice, [free, safe], evaluate="all")(td.clone())
    a_chosen = MixtureActor(choice, [free, safe], evaluate="chosen")(td.clone())
    torch.testing.assert_close(a_all["action"], a_chosen["action"])
    # both choices occur, so the selection is really per element
    assert 0 < int(a_all["choice"].sum()) < 64


def test_sample_frequencies_follow_choice_probs():
    probs = torch.tensor([0.2, 0.5, 0.3])
    actor = MixtureActor(
        TensorDictModule(FixedLogits(probs.log()), ["observation"], ["choice_logits"]),
        [constant_policy(0.0), constant_policy(1.0), constant_policy(2.0)],
        mode="sample",
    )
    n = 20_000
    torch.manual_seed(0)
    td = actor(observation((n,)))
    freq = torch.bincount(td["choice"], minlength=3).float() / n
    # 4 standard errors of a frequency, sqrt(p (1 - p) / n) <= 0.0036
    torch.testing.assert_close(freq, probs, atol=0.015, rtol=0)
    torch.testing.assert_close(td["choice_probs"][0], probs)
    # the action follows the sampled choice
    assert torch.equal(td["action"][:, 0], td["choice"].float())


def test_exploration_type_interaction():
    logits = torch.tensor([0.0, 0.3])  # SAFE is the argmax, FREE has probability 0.43
    module = TensorDictModule(FixedLogits(logits), ["observation"], ["choice_logits"])
    sampler = MixtureActor(module, [constant_policy(0.0), constant_policy(1.0)], mode="sample")
    argmax = MixtureActor(module, [constant_policy(0.0), constant_policy(1.0)], mode="argmax")
    torch.manual_seed(0)
    for kind in (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN):
        with set_exploration_type(kind):
            assert bool((sampler(observation((200,)))["choice"] == SAFE).all())
    with set_exploration_type(ExplorationType.RANDOM):
        sampled = sampler(observation((200,)))["choice"]
        assert 0 < int((sampled == FREE).sum()) < 200  # RANDOM: mode="sample" samples
        assert bool((argmax(observation((200,)))["choice"] == SAFE).all())  # argmax stays


def test_log_prob_choice_and_action_by_hand():
    logits = torch.tensor([0.4, -0.2])
    (loc0, s0), (loc1, s1) = (0.5, 0.7), (-1.0, 0.3)
    actor = MixtureActor(
        TensorDictModule(FixedLogits(logits), ["observation"], ["choice_logits"]),
        [gaussian_policy(loc0, s0), gaussian_policy(loc1, s1)],
        return_log_prob=True,
    )
    td = TensorDict(
        {
            "observation": torch.zeros(4, OBS),
            "action": torch.tensor([[0.1, 0.2], [-1.0, -0.9], [2.0, 0.0], [0.5, -1.0]]),
            "choice": torch.tensor([0, 1, 1, 0]),
        },
        [4],
    )
    c = torch.softmax(logits, 0)
    # log c(choice | s)
    torch.testing.assert_close(actor.log_prob(td), c.log()[td["choice"]])

    def normal_density(a, loc, scale):  # a product over the action's dimensions
        z = (a - loc) / scale
        return torch.exp(-0.5 * z**2).prod(-1) / (scale * math.sqrt(2 * math.pi)) ** ACT

    a = td["action"]
    expected = torch.log(c[0] * normal_density(a, loc0, s0) + c[1] * normal_density(a, loc1, s1))
    torch.testing.assert_close(actor.log_prob(td, of="action"), expected)
    # the forward's log-prob is that of the choice it made
    out = actor(td.exclude("choice", "action"))
    torch.testing.assert_close(out["choice_log_prob"], c.log()[out["choice"]])
    assert actor.get_dist(td).probs.shape == (4, 2)


def test_log_prob_of_action_needs_probabilistic_subpolicies():
    actor = MixtureActor(linear_choice(), [linear_policy(), linear_policy()])
    td = actor(observation((3,)))
    with pytest.raises(TypeError, match="get_dist"):
        actor.log_prob(td, of="action")
    with pytest.raises(ValueError, match="of must be one of"):
        actor.log_prob(td, of="policy")


def test_frozen_subpolicies_get_no_grad_and_the_choice_module_does():
    torch.manual_seed(0)
    choice = linear_choice()
    params = TensorDictModule(
        nn.Sequential(nn.Linear(OBS, 2 * ACT), NormalParamExtractor()),
        ["observation"],
        ["loc", "scale"],
    )
    free = ProbabilisticActor(params, in_keys=["loc", "scale"], distribution_class=TanhNormal)
    safe = linear_policy()
    actor = MixtureActor(choice, [free, safe])
    assert all(not p.requires_grad for p in actor.policies.parameters())
    assert all(p.requires_grad for p in choice.parameters())
    td = actor(observation((8,)))
    loss = actor.log_prob(td).sum() + td["choice_probs"].sum() + td["action"].pow(2).sum()
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in choice.parameters())
    assert all(p.grad is None for p in actor.policies.parameters())
    # not frozen: the chosen sub-policies receive the action's gradient
    unfrozen = MixtureActor(
        linear_choice(), [linear_policy(), linear_policy()], freeze_subpolicies=False
    )
    unfrozen(observation((32,)))["action"].sum().backward()
    assert any(p.grad is not None for p in unfrozen.policies.parameters())


def test_collector_and_rollout_on_reacher():
    from torchrl_safe.envs import make_env

    env = make_env("reacher", seed=0)
    obs_dim = env.observation_spec["observation"].shape[-1]
    choice = TensorDictModule(nn.Linear(obs_dim, 2), ["observation"], ["choice_logits"])
    free = TensorDictModule(
        nn.Sequential(nn.Linear(obs_dim, 2), nn.Tanh()), ["observation"], ["action"]
    )
    safe = TensorDictModule(
        lambda obs: torch.zeros(*obs.shape[:-1], 2), ["observation"], ["action"]
    )
    actor = MixtureActor(choice, [free, safe], mode="sample")
    # no recurrent part: nothing for the collector to add to the env (silences its v0.15 notice)
    collector = Collector(
        env, actor, frames_per_batch=4, total_frames=8, auto_register_policy_transforms=False
    )
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    for batch in batches:
        assert batch["choice"].shape == (4,) and batch["choice"].dtype == torch.int64
        assert batch["choice_probs"].shape == (4, 2)
        assert env.action_spec.is_in(batch["action"][0])
    rollout = env.rollout(3, actor)
    assert rollout["choice"].shape == (3,)
    env.close()


def test_bad_input_raises():
    choice, p = linear_choice(), linear_policy()
    with pytest.raises(ValueError, match=r"mode must be one of \('argmax', 'sample'\)"):
        MixtureActor(choice, [p, p], mode="greedy")
    with pytest.raises(ValueError, match="evaluate must be one of"):
        MixtureActor(choice, [p, p], evaluate="some")
    with pytest.raises(ValueError, match="policies must be a sequence of at least 2"):
        MixtureActor(choice, [p])
    with pytest.raises(ValueError, match="policies must be a sequence of at least 2"):
        MixtureActor(choice, p)
    with pytest.raises(TypeError, match="policies\\[1\\]"):
        MixtureActor(choice, [p, nn.Linear(3, 2)])
    actor = MixtureActor(linear_choice(3), [p, p])  # 3 logits for 2 policies
    with pytest.raises(ValueError, match="shape"):
        actor(observation((2,)))


def test_ppo_over_choices_uses_get_dist():
    """The PPO-switch ablation: TorchRL's ClipPPOLoss with ``choice`` as the action."""
    from torchrl.modules import ValueOperator
    from torchrl.objectives import ClipPPOLoss

    torch.manual_seed(0)
    choice = linear_choice()
    actor = MixtureActor(
        choice, [linear_policy(), linear_policy()], mode="sample", return_log_prob=True
    )
    loss = ClipPPOLoss(actor, ValueOperator(nn.Linear(OBS, 1), in_keys=["observation"]))
    loss.set_keys(action="choice", sample_log_prob="choice_log_prob")
    with torch.no_grad():
        td = actor(observation((8,)))
    td["advantage"] = torch.randn(8, 1)
    td["value_target"] = torch.randn(8, 1)
    out = loss(td)
    # the behaviour log-prob is the current one: every ratio is 1
    torch.testing.assert_close(out["mean_ratio"], torch.tensor(1.0))
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    assert choice.module.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in actor.policies.parameters())


def test_prefer_switches_to_the_preferred_policy_above_its_threshold():
    # logits giving p(SAFE) = 0.3: the argmax is FREE; with prefer=1 and threshold 0.2, SAFE
    logit = torch.log(torch.tensor(0.3 / 0.7))
    choice = TensorDictModule(
        lambda obs: torch.stack([torch.zeros(obs.shape[0]), logit.expand(obs.shape[0])], -1),
        in_keys=["observation"],
        out_keys=["choice_logits"],
    )
    free = TensorDictModule(lambda o: torch.zeros(o.shape[0], 1), ["observation"], ["action"])
    safe = TensorDictModule(lambda o: torch.ones(o.shape[0], 1), ["observation"], ["action"])
    td = TensorDict({"observation": torch.zeros(4, 3)}, [4])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        argmax = MixtureActor(choice, [free, safe])(td.clone())
        low = MixtureActor(choice, [free, safe], prefer=1, prefer_threshold=0.2)(td.clone())
        high = MixtureActor(choice, [free, safe], prefer=1, prefer_threshold=0.4)(td.clone())
    assert (argmax["choice"] == 0).all() and (high["choice"] == 0).all()
    assert (low["choice"] == 1).all() and (low["action"] == 1).all()


@pytest.mark.parametrize("bad", [{"prefer": 2}, {"prefer": True}, {"prefer_threshold": 1.0}])
def test_prefer_arguments_are_checked(bad):
    choice = TensorDictModule(nn.Linear(3, 2), ["observation"], ["choice_logits"])
    free = TensorDictModule(nn.Linear(3, 1), ["observation"], ["action"])
    with pytest.raises(ValueError, match="prefer"):
        MixtureActor(choice, [free, free], **bad)


def _constant_policies(probs):
    """A choice module giving ``probs`` on every state and one constant-action policy per
    entry (policy i acts ``i``)."""
    logits = torch.tensor(probs).log()
    choice = TensorDictModule(
        lambda obs: logits.expand(obs.shape[0], -1), ["observation"], ["choice_logits"]
    )
    policies = [
        TensorDictModule(
            lambda o, i=i: torch.full((o.shape[0], 1), float(i)), ["observation"], ["action"]
        )
        for i in range(len(probs))
    ]
    return choice, policies


def test_gated_policy_acts_only_where_its_probability_exceeds_the_threshold():
    # FREE the most probable (0.4) but not confident: the others hold 0.6 between them
    choice, policies = _constant_policies([0.4, 0.25, 0.35])
    td = TensorDict({"observation": torch.zeros(4, 3)}, [4])

    def act(**kwargs):
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return MixtureActor(choice, policies, **kwargs)(td.clone())

    assert (act()["choice"] == 0).all()  # the argmax
    assert (act(gated=0, gate_threshold=0.3)["choice"] == 0).all()  # 0.4 > 0.3
    gated = act(gated=0, gate_threshold=0.5)
    # without FREE the most probable of the others, and its action
    assert (gated["choice"] == 2).all() and (gated["action"] == 2).all()
    # the probabilities written are the choice module's own
    torch.testing.assert_close(gated["choice_probs"][0], torch.tensor([0.4, 0.25, 0.35]))
    # prefer reads the probabilities renormalised without the gated policy: p(SAFE) = 0.25 /
    # 0.6 = 0.42 there, above a threshold of 0.4 (and below it among all three)
    assert (act(gated=0, gate_threshold=0.5, prefer=1, prefer_threshold=0.4)["choice"] == 1).all()
    assert (act(prefer=1, prefer_threshold=0.3)["choice"] == 0).all()
    # sampling is not affected
    torch.manual_seed(0)
    sampled = MixtureActor(choice, policies, mode="sample", gated=0, gate_threshold=0.9)(
        TensorDict({"observation": torch.zeros(400, 3)}, [400])
    )
    assert (sampled["choice"] == 0).float().mean() > 0.3


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"gated": 3}, "gated must be None or a policy index"),
        ({"gated": True}, "gated must be None or a policy index"),
        ({"gated": 0, "gate_threshold": 0.0}, "gate_threshold must be a float in"),
        ({"gate_threshold": 1.5}, "gate_threshold must be a float in"),
        ({"gated": 1, "prefer": 1}, "gated and prefer must be different"),
    ],
)
def test_gate_arguments_are_checked(bad, match):
    choice, policies = _constant_policies([0.4, 0.25, 0.35])
    with pytest.raises(ValueError, match=match):
        MixtureActor(choice, policies, **bad)


def _first_step_safe_choice() -> TensorDictModule:
    # SAFE on an episode's first step only (step_count 0), FREE afterwards
    def logits(step_count):
        first = (step_count.reshape(step_count.shape[:-1]) == 0).float()
        return torch.stack([1.0 - first, first], -1) * 4.0

    return TensorDictModule(logits, in_keys=["step_count"], out_keys=["choice_logits"])


def test_hold_keeps_the_preferred_choice_across_steps_and_resets_with_the_episode():
    from torchrl.envs.utils import check_env_specs

    from torchrl_safe.envs import make_env

    free = TensorDictModule(
        lambda o: torch.full((*o.shape[:-1], 2), 0.5), ["observation"], ["action"]
    )
    safe = TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], 2), ["observation"], ["action"])
    actor = MixtureActor(_first_step_safe_choice(), [free, safe], prefer=SAFE, hold_steps=2)
    assert actor.out_keys[-1] == "choice_hold"
    env = make_env("reacher", seed=0)
    env.append_transform(actor.make_tensordict_primer())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(2):  # the second episode starts with the hold at 0 again
            rollout = env.rollout(6, actor)
            assert rollout["choice"].tolist() == [SAFE, SAFE, SAFE, FREE, FREE, FREE]
            assert rollout["choice_hold"].tolist() == [2, 1, 0, 0, 0, 0]
            assert torch.equal(rollout["action"][:3], torch.zeros(3, 2))
        # the primer declares the state and zeroes it at every reset
        check_env_specs(env)
        assert env.reset()["choice_hold"].item() == 0
    env.close()


def test_hold_applies_to_a_batch_element_by_element():
    choice = TensorDictModule(lambda o: o[..., :2], ["observation"], ["choice_logits"])
    free, safe = constant_policy(0.0), constant_policy(1.0)
    actor = MixtureActor(choice, [free, safe], prefer=SAFE, hold_steps=3)
    # element 0 prefers FREE with 2 held steps left, element 1 chooses SAFE itself, element 2
    # prefers FREE with nothing left
    td = TensorDict(
        {
            "observation": torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
            "choice_hold": torch.tensor([2, 0, 0]),
        },
        [3],
    )
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(td)
    assert out["choice"].tolist() == [SAFE, SAFE, FREE]
    assert out["choice_hold"].tolist() == [1, 3, 0]
    assert out["action"][:, 0].tolist() == [1.0, 1.0, 0.0]


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"hold_steps": -1, "prefer": SAFE}, "hold_steps must be an int >= 0"),
        ({"hold_steps": True, "prefer": SAFE}, "hold_steps must be an int >= 0"),
        ({"hold_steps": 2}, "needs prefer"),
    ],
)
def test_hold_arguments_are_checked(bad, match):
    choice = TensorDictModule(nn.Linear(3, 2), ["observation"], ["choice_logits"])
    free = TensorDictModule(nn.Linear(3, 1), ["observation"], ["action"])
    with pytest.raises(ValueError, match=match):
        MixtureActor(choice, [free, free], **bad)
