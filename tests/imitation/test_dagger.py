"""DAggerPolicy under a TorchRL Collector, and aggregate_and_fit: the gate, labels, the coin."""

from __future__ import annotations

import io
import math

import pytest
import torch
from _dagger_env import expert_action, linear_expert, make_toy_env
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType

from torchrl_safe.actors import SAFE, MixtureActor
from torchrl_safe.imitation import (
    EXPERT_ACTED,
    LEARNER_TRIED,
    BCLoss,
    ChoiceImitationLoss,
    DAggerPolicy,
    aggregate_and_fit,
)

# TorchRL's own BCLoss lacks an annotation it looks up (not ours to fix)
pytestmark = pytest.mark.filterwarnings("ignore:The name target_actor_network_params")

STEPS = 10  # env steps per round; the toy env has 16 elements, so 160 labelled states
N_ENV = 16


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # Tiny nets on shared cores: extra intra-op threads only contend and make timings erratic.
    # (A fixture here, not in a conftest.py: --doctest-modules imports every conftest.py as a
    # module named "conftest", and two of them in rootdir-style test folders clash.)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def mlp_learner(seed: int = 0) -> TensorDictModule:
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(2, 32), nn.Tanh(), nn.Linear(32, 2))
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"])


def make_collector(env, policy, rounds: int = 1) -> Collector:
    return Collector(
        env,
        policy,
        frames_per_batch=STEPS * N_ENV,
        total_frames=rounds * STEPS * N_ENV,
        exploration_type=ExplorationType.DETERMINISTIC,
        use_buffers=False,
        trust_policy=True,
        auto_register_policy_transforms=False,
    )


def collect(env, policy, rounds: int = 1):
    """All batches at once (so with the policy as it is now)."""
    collector = make_collector(env, policy, rounds)
    try:
        return list(collector)
    finally:
        collector.shutdown(close_env=False)


def executed(env):
    """States and actions that really ran, stacked over steps."""
    states, actions = zip(*env.base_env.executed, strict=True)
    return torch.stack(states), torch.stack(actions)


def test_beta_one_runs_only_the_expert_and_never_asks_the_gate():
    env = make_toy_env()
    calls = []

    def gate(td):
        calls.append(1)
        return torch.ones(td.batch_size, dtype=torch.bool)

    policy = DAggerPolicy(linear_expert(), mlp_learner(), is_safe=gate, beta=1.0, seed=0)
    (data,) = collect(env, policy)
    states, actions = executed(env)
    torch.testing.assert_close(actions, expert_action(states))
    assert not calls  # an expert-only round needs no safety rollouts
    assert not data[LEARNER_TRIED].any() and data[EXPERT_ACTED].all()
    report = policy.round_report(data)
    assert report["frames"] == STEPS * N_ENV
    assert report["learner_tried"] == report["learner_executed"] == 0.0


def test_beta_zero_runs_the_learner_where_the_gate_allows_it():
    env = make_toy_env()
    learner = mlp_learner()
    seen = []

    def left_is_safe(td):
        seen.append((td["observation"].clone(), td["action"].clone()))
        return (td["observation"][..., 0] < 0).unsqueeze(-1)  # [*B, 1] is accepted too

    policy = DAggerPolicy(linear_expert(), learner, is_safe=left_is_safe, beta=0.0, seed=0)
    (data,) = collect(env, policy)
    states, actions = executed(env)
    with torch.no_grad():
        learner_actions = learner.module(states)
        # the gate was shown the learner's action, not the expert's
        for obs, action in seen:
            torch.testing.assert_close(action, learner.module(obs))
    expected = torch.where(states[..., :1] < 0, learner_actions, expert_action(states))
    torch.testing.assert_close(actions, expected)
    left = int((states[..., 0] < 0).sum())
    assert 0 < left < states[..., 0].numel()
    report = policy.round_report(data)
    assert report["learner_tried"] == 1.0
    assert report["learner_executed"] == left / (STEPS * N_ENV)
    assert report["learner_rejected"] == STEPS * N_ENV - left
    # the collected action is the executed one; the learner's proposal is kept apart
    torch.testing.assert_close(data["learner", "action"], learner.module(data["observation"]))


def test_a_gate_rejecting_everything_executes_only_the_expert():
    env = make_toy_env()
    reject = lambda td: torch.zeros(td.batch_size, dtype=torch.bool)  # noqa: E731
    policy = DAggerPolicy(linear_expert(), mlp_learner(), is_safe=reject, beta=0.0, seed=0)
    (data,) = collect(env, policy)
    states, actions = executed(env)
    torch.testing.assert_close(actions, expert_action(states))
    report = policy.round_report(data)
    assert report["learner_tried"] == 1.0 and report["learner_executed"] == 0.0
    assert report["learner_rejected"] == STEPS * N_ENV


def test_without_a_gate_tried_learner_actions_run():
    env = make_toy_env()
    learner = mlp_learner()
    collect(env, DAggerPolicy(linear_expert(), learner, beta=0.0, seed=0))
    states, actions = executed(env)
    with torch.no_grad():
        torch.testing.assert_close(actions, learner.module(states))


def test_labels_are_always_the_experts():
    env = make_toy_env()
    policy = DAggerPolicy(linear_expert(), mlp_learner(), beta=0.5, seed=0)
    (data,) = collect(env, policy)
    tried = data[LEARNER_TRIED]
    assert 0.3 < tried.float().mean() < 0.7  # the learner did act
    torch.testing.assert_close(data["expert", "action"], expert_action(data["observation"]))
    labelled = policy.labelled(data, ["observation", "action"])
    assert labelled.batch_size == (STEPS * N_ENV,)
    assert set(labelled.keys()) == {"observation", "action"}
    torch.testing.assert_close(labelled["action"], expert_action(labelled["observation"]))
    with pytest.raises(KeyError, match="lack"):
        policy.labelled(data, ["observation", "goal"])


def test_the_coin_is_seeded_and_its_state_round_trips():
    def tried_flags(policy, rounds=1):
        return [d[LEARNER_TRIED] for d in collect(make_toy_env(), policy, rounds)]

    a = DAggerPolicy(linear_expert(), mlp_learner(), beta=0.5, seed=3)
    b = DAggerPolicy(linear_expert(), mlp_learner(), beta=0.5, seed=3)
    assert torch.equal(tried_flags(a)[0], tried_flags(b)[0])

    # a checkpoint after one round, into a fresh policy (torch.save, weights_only load)
    buffer = io.BytesIO()
    torch.save(a.state_dict(), buffer)
    buffer.seek(0)
    fresh = DAggerPolicy(linear_expert(), mlp_learner(seed=1), beta=1.0, seed=99)
    fresh.load_state_dict(torch.load(buffer, weights_only=True))
    assert fresh.beta == 0.5
    for p, q in zip(fresh.learner.parameters(), a.learner.parameters(), strict=True):
        torch.testing.assert_close(p, q)
    assert torch.equal(tried_flags(fresh)[0], tried_flags(a)[0])


def test_dagger_rounds_converge_on_a_linear_expert():
    """Collector batches + aggregate_and_fit, beta_i = 0.5 ** i, a fresh reset per round."""
    env = make_toy_env()
    learner = mlp_learner()
    loss = BCLoss(learner)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000))
    policy = DAggerPolicy(linear_expert(), learner, seed=0)
    collector = make_collector(env, policy, rounds=4)
    reports = []
    try:
        for i, data in enumerate(collector):
            report = {"beta": policy.beta, **policy.round_report(data)}
            labelled = policy.labelled(data, loss.in_keys)
            report.update(
                aggregate_and_fit(buffer, labelled, loss, optimizer, epochs=30, batch_size=64)
            )
            reports.append(report)
            policy.beta = 0.5 ** (i + 1)
            collector.reset()
    finally:
        collector.shutdown(close_env=False)
    first, last = reports[0], reports[-1]
    assert [r["beta"] for r in reports] == [1.0, 0.5, 0.25, 0.125]
    assert [r["buffer_size"] for r in reports] == [160, 320, 480, 640]
    # agreement is measured before each round's training, on the states that round visits
    assert first["agreement"] < 0.5
    assert last["agreement"] > 0.95
    assert last["loss"] < 1e-3 < first["loss"]
    assert last["learner_executed"] > 0.8  # no gate: the learner ran where it was tried
    obs = torch.rand(256, 2) * 2 - 1  # and it generalises over the reset distribution
    with torch.no_grad():
        assert (learner.module(obs) - expert_action(obs)).abs().max() < 0.2
    # every stored state is labelled by the expert, also where the learner acted
    stored = buffer[:]
    torch.testing.assert_close(stored["action"], expert_action(stored["observation"]))


def test_step_iii_choice_imitation_with_a_mixture_learner():
    """The Step III wiring: a ChoicePlanner-like expert labels choices, the choice module learns.

    The scripted expert picks SAFE where s_0 > 0 (near the costly side) and executes the chosen
    sub-policy's action, as the ChoicePlanner does.
    """
    torch.manual_seed(0)
    pi_free = TensorDictModule(
        lambda obs: torch.full_like(obs, 0.5), in_keys=["observation"], out_keys=["action"]
    )
    pi_safe = linear_expert()
    choice_net = TensorDictModule(
        nn.Sequential(nn.Linear(2, 16), nn.Tanh(), nn.Linear(16, 2)),
        in_keys=["observation"],
        out_keys=["choice_logits"],
    )
    mixture = MixtureActor(choice_net, [pi_free, pi_safe])

    def choice_expert(td):
        choice = (td["observation"][..., 0] > 0).long()
        action = torch.where(
            (choice == SAFE).unsqueeze(-1),
            expert_action(td["observation"]),
            torch.full_like(td["observation"], 0.5),
        )
        return td.set("choice", choice).set("action", action)

    loss = ChoiceImitationLoss(mixture.choice_module)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000))
    policy = DAggerPolicy(choice_expert, mixture, label_keys=["choice"], beta=0.5, seed=0)
    reports = []
    collector = make_collector(make_toy_env(), policy, rounds=4)
    for data in collector:  # lazily: each batch is collected after the previous fit
        report = policy.round_report(data)
        labelled = policy.labelled(data, loss.in_keys)
        report.update(
            aggregate_and_fit(buffer, labelled, loss, optimizer, epochs=20, batch_size=64)
        )
        reports.append(report)
    collector.shutdown()
    assert reports[-1]["agreement"] > 0.9
    assert reports[-1]["choice_accuracy"] > 0.9
    stored = buffer[:].exclude("index")
    assert set(stored.keys()) == {"observation", "choice"}
    assert stored["choice"].dtype == torch.int64
    torch.testing.assert_close(stored["choice"], (stored["observation"][..., 0] > 0).long())
    # the frozen sub-policies did not move: only the choice module is trained
    assert all(not p.requires_grad for p in mixture.policies.parameters())


def test_aggregate_and_fit_counts_updates_and_aggregates():
    learner = mlp_learner()
    loss = BCLoss(learner)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000))
    obs = torch.randn(100, 2)
    data = TensorDict({"observation": obs, "action": expert_action(obs)}, [100])
    first = aggregate_and_fit(buffer, data, loss, optimizer, epochs=3, batch_size=32)
    assert first["updates"] == math.ceil(3 * 100 / 32) and first["buffer_size"] == 100
    assert {"loss", "loss_bc"} <= set(first)
    second = aggregate_and_fit(buffer, data[:50], loss, optimizer, updates=2, batch_size=32)
    assert second["updates"] == 2 and second["buffer_size"] == 150
    none = aggregate_and_fit(buffer, data[:0], loss, optimizer, epochs=0)
    assert none["updates"] == 0 and math.isnan(none["loss"])


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"epochs": -1}, "epochs"),
        ({"batch_size": 0}, "batch_size"),
        ({"updates": 1.5}, "updates"),
        ({"max_grad_norm": 0.0}, "max_grad_norm"),
    ],
)
def test_aggregate_and_fit_bad_arguments(kwargs, name):
    learner = mlp_learner()
    loss = BCLoss(learner)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    data = TensorDict({"observation": torch.zeros(2, 2), "action": torch.zeros(2, 2)}, [2])
    with pytest.raises(ValueError, match=name):
        aggregate_and_fit(buffer, data, loss, torch.optim.SGD(loss.parameters(), 0.1), **kwargs)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"beta": 1.5}, "beta"),
        ({"beta": True}, "beta"),
        ({"label_keys": []}, "label_keys"),
        ({"is_safe": True}, "is_safe"),
        ({"seed": 0.5}, "seed"),
    ],
)
def test_bad_configuration_names_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        DAggerPolicy(linear_expert(), mlp_learner(), **kwargs)


def test_bad_beta_assignment_and_outputs():
    policy = DAggerPolicy(linear_expert(), mlp_learner(), seed=0)
    with pytest.raises(ValueError, match="beta"):
        policy.beta = -0.1
    state = TensorDict({"observation": torch.zeros(4, 2)}, [4])
    wrong = DAggerPolicy(
        linear_expert(), mlp_learner(), beta=0.0, is_safe=lambda td: torch.ones(td.batch_size)
    )
    with pytest.raises(ValueError, match="is_safe must return a bool tensor"):
        wrong(state.clone())
    mute = TensorDictModule(lambda obs: obs, ["observation"], ["other"])
    with pytest.raises(KeyError, match="expert did not write 'action'"):
        DAggerPolicy(mute, mlp_learner())(state.clone())
    with pytest.raises(ValueError, match="atol"):
        policy.round_report(policy(state.clone()), atol=-1)
