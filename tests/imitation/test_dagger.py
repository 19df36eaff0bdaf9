"""DAgger: convergence, the safety gate, aggregation, resumption, Step III usage, bad config."""

from __future__ import annotations

import pytest
import torch
from _dagger_env import expert_action, linear_expert, make_toy_env
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_safe.actors import SAFE, MixtureActor
from torchrl_safe.imitation import BCLoss, ChoiceImitationLoss, DAgger

# TorchRL's own BCLoss lacks an annotation it looks up (not ours to fix)
pytestmark = pytest.mark.filterwarnings("ignore:The name target_actor_network_params")

STEPS = 10  # env steps per round; the toy env has 16 elements, so 160 labelled states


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


def make_dagger(env, learner=None, **kwargs) -> DAgger:
    learner = learner if learner is not None else mlp_learner()
    kwargs.setdefault("batch_size", 64)
    kwargs.setdefault("seed", 0)
    return DAgger(env, linear_expert(), learner, BCLoss(learner), **kwargs)


def executed(env):
    """States and actions that really ran, stacked over steps."""
    states, actions = zip(*env.base_env.executed, strict=True)
    return torch.stack(states), torch.stack(actions)


def test_converges_on_a_linear_expert():
    env = make_toy_env()
    learner = mlp_learner()
    dagger = make_dagger(env, learner, beta_schedule=0.5, num_epochs=30, atol=0.1)
    reports = dagger.run(num_rounds=4, steps_per_round=STEPS)
    first, last = reports[0], reports[-1]
    assert [r["round"] for r in reports] == [0, 1, 2, 3]
    assert [r["beta"] for r in reports] == [1.0, 0.5, 0.25, 0.125]
    # agreement is measured before each round's training, on the states that round visits;
    # measured: 0.06, 0.20, 1.00, 1.00, and the round's mean BC loss 0.10 -> 2e-4
    assert first["agreement"] < 0.5
    assert last["agreement"] > 0.95
    assert last["loss"] < 1e-3 < first["loss"]
    assert last["learner_executed"] > 0.8  # no gate: the learner ran where it was tried
    # and it generalises over the reset distribution
    obs = torch.rand(256, 2) * 2 - 1
    with torch.no_grad():
        assert (learner.module(obs) - expert_action(obs)).abs().max() < 0.2
    assert {"violations", "loss_bc", "frames", "updates", "buffer_size"} <= set(last)
    assert last["frames"] == STEPS * 16


def test_a_predicate_rejecting_everything_executes_only_the_expert():
    env = make_toy_env()
    learner = mlp_learner()
    seen = []

    def reject_all(td):
        seen.append((td["observation"].clone(), td["action"].clone()))
        return torch.zeros(td.batch_size, dtype=torch.bool)

    # beta = 0: the learner is tried at every state, and refused at every state
    # no training (num_epochs=0), so the learner the predicate saw is the one checked below
    dagger = make_dagger(env, learner, beta_schedule=[0.0], is_safe=reject_all, num_epochs=0)
    reports = dagger.run(num_rounds=2, steps_per_round=STEPS)
    states, actions = executed(env)
    torch.testing.assert_close(actions, expert_action(states))
    for r in reports:
        assert r["learner_tried"] == 1.0 and r["learner_executed"] == 0.0
        assert r["learner_rejected"] == STEPS * 16
    # the predicate was shown the learner's action, not the expert's
    assert len(seen) == 2 * STEPS
    with torch.no_grad():
        for obs, action in seen:
            torch.testing.assert_close(action, learner.module(obs))


def test_a_partial_predicate_gates_per_element():
    env = make_toy_env()
    learner = mlp_learner()

    def left_is_safe(td):
        return (td["observation"][..., 0] < 0).unsqueeze(-1)  # [*B, 1] is accepted too

    dagger = make_dagger(env, learner, beta_schedule=[0.0], is_safe=left_is_safe, num_epochs=0)
    dagger.run(num_rounds=1, steps_per_round=STEPS)  # no training: the learner stays fixed
    states, actions = executed(env)
    with torch.no_grad():
        learner_actions = learner.module(states)
    expected = torch.where(states[..., :1] < 0, learner_actions, expert_action(states))
    torch.testing.assert_close(actions, expected)
    assert 0 < int((states[..., 0] < 0).sum()) < states[..., 0].numel()


def test_without_a_predicate_tried_learner_actions_run():
    env = make_toy_env()
    learner = mlp_learner()
    dagger = make_dagger(env, learner, beta_schedule=[0.0], num_epochs=0)
    dagger.run(num_rounds=1, steps_per_round=STEPS)
    states, actions = executed(env)
    with torch.no_grad():
        torch.testing.assert_close(actions, learner.module(states))


def test_the_buffer_aggregates_expert_labels_across_rounds():
    env = make_toy_env()
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000))
    dagger = make_dagger(env, beta_schedule=[1.0, 0.0], replay_buffer=buffer, num_epochs=1)
    for i in range(3):
        (report,) = dagger.run(num_rounds=1, steps_per_round=STEPS)
        assert report["buffer_size"] == len(buffer) == (i + 1) * STEPS * 16
    assert dagger.replay_buffer is buffer
    data = buffer[:].exclude("index")  # the buffer adds the sample indices
    assert set(data.keys()) == {"observation", "action"}
    # every visited state is labelled by the expert, also in rounds where the learner acted
    torch.testing.assert_close(data["action"], expert_action(data["observation"]))


def test_resume_from_state_dict(tmp_path):
    env = make_toy_env()
    first = make_dagger(env, beta_schedule=0.5, num_epochs=2)
    first.run(num_rounds=2, steps_per_round=STEPS)
    path = tmp_path / "dagger.pt"
    torch.save(first.state_dict(), path)

    # a fresh process: new learner, new optimiser, new (empty) buffer
    learner = mlp_learner(seed=1)
    resumed = make_dagger(make_toy_env(), learner, beta_schedule=0.5, num_epochs=2)
    resumed.load_state_dict(torch.load(path))
    assert resumed.round == 2 and len(resumed.history) == 2
    assert len(resumed.replay_buffer) == 2 * STEPS * 16
    torch.testing.assert_close(resumed.replay_buffer[:], first.replay_buffer[:])
    for p, q in zip(learner.parameters(), first.learner.parameters(), strict=True):
        torch.testing.assert_close(p, q)
    assert resumed.optimizer.state_dict()["state"]  # Adam's moments came back

    (report,) = resumed.run(num_rounds=1, steps_per_round=STEPS)
    assert report["round"] == 2 and report["beta"] == 0.25
    assert [r["round"] for r in resumed.history] == [0, 1, 2]
    assert len(resumed.replay_buffer) == 3 * STEPS * 16

    light = first.state_dict(include_buffer=False)
    assert "replay_buffer" not in light


def test_a_crash_mid_round_keeps_the_labelled_states():
    env = make_toy_env()
    calls = {"n": 0}

    def flaky_expert(td):
        calls["n"] += 1
        if calls["n"] > 4:
            raise RuntimeError("planner failed")
        td.set("action", expert_action(td["observation"]))
        return td

    learner = mlp_learner()
    dagger = DAgger(env, flaky_expert, learner, BCLoss(learner), seed=0)
    with pytest.raises(RuntimeError, match="planner failed"):
        dagger.run(num_rounds=1, steps_per_round=STEPS)
    assert len(dagger.replay_buffer) == 4 * 16
    assert dagger.round == 0  # the round did not complete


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
        td.set("choice", choice)
        td.set("action", action)
        return td

    loss = ChoiceImitationLoss(mixture.choice_module)
    dagger = DAgger(
        make_toy_env(),
        choice_expert,
        mixture,
        loss,
        label_keys=["choice"],
        beta_schedule=0.5,
        num_epochs=20,
        batch_size=64,
        optimizer=torch.optim.Adam(loss.parameters(), lr=1e-2),
        seed=0,
    )
    reports = dagger.run(num_rounds=4, steps_per_round=STEPS)
    assert reports[-1]["agreement"] > 0.9  # measured 0.66, 0.86, 0.99, 0.98
    assert reports[-1]["choice_accuracy"] > 0.9
    data = dagger.replay_buffer[:].exclude("index")
    assert set(data.keys()) == {"observation", "choice"}
    assert data["choice"].dtype == torch.int64
    # the frozen sub-policies did not move: only the choice module is trained
    assert all(not p.requires_grad for p in mixture.policies.parameters())


def test_reacher_smoke():
    from torchrl_safe.envs import make_env

    env = make_env("reacher", seed=0)
    expert = TensorDictModule(
        lambda obs: (-0.5 * obs[..., 4:6]).clamp(-1, 1), ["observation"], ["action"]
    )
    learner = TensorDictModule(nn.Linear(8, 2), ["observation"], ["action"])
    dagger = DAgger(env, expert, learner, BCLoss(learner), batch_size=8, seed=0)
    (report,) = dagger.run(num_rounds=1, steps_per_round=5)
    assert report["frames"] == 5 and len(dagger.replay_buffer) == 5
    assert report["violations"] >= 0  # the env writes ("next", "cost")
    env.close()


def test_logger_and_progress_bar(tmp_path):
    from torchrl.record.loggers import CSVLogger

    logger = CSVLogger("dagger", log_dir=str(tmp_path))
    dagger = make_dagger(make_toy_env(), logger=logger, progress_bar=True, num_epochs=1)
    dagger.run(num_rounds=2, steps_per_round=2)
    logged = {p.stem for p in tmp_path.rglob("*.csv")}
    assert {"agreement", "loss", "violations", "beta"} <= logged


def test_beta_schedules():
    env = make_toy_env()
    assert [make_dagger(env, beta_schedule=0.0).beta(i) for i in range(3)] == [1.0, 0.0, 0.0]
    seq = make_dagger(env, beta_schedule=[1.0, 0.3])
    assert [seq.beta(i) for i in range(4)] == [1.0, 0.3, 0.3, 0.3]
    fn = make_dagger(env, beta_schedule=lambda i: 1.0 / (i + 1))
    assert fn.beta(3) == 0.25
    bad = make_dagger(env, beta_schedule=lambda i: 2.0)
    with pytest.raises(ValueError, match="beta_schedule"):
        bad.run(num_rounds=1, steps_per_round=1)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"beta_schedule": 1.5}, "beta_schedule"),
        ({"beta_schedule": []}, "beta_schedule"),
        ({"beta_schedule": [0.5, -0.1]}, "beta_schedule"),
        ({"label_keys": []}, "label_keys"),
        ({"batch_size": 0}, "batch_size"),
        ({"num_epochs": -1}, "num_epochs"),
        ({"updates_per_round": 1.5}, "updates_per_round"),
        ({"atol": -0.1}, "atol"),
        ({"max_grad_norm": 0.0}, "max_grad_norm"),
        ({"exploration_type": "greedy"}, "exploration_type"),
        ({"is_safe": True}, "is_safe"),
        ({"progress_bar": "yes"}, "progress_bar"),
    ],
)
def test_bad_config_names_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        make_dagger(make_toy_env(), **kwargs)


def test_bad_run_arguments_and_predicate_output():
    dagger = make_dagger(make_toy_env())
    with pytest.raises(ValueError, match="steps_per_round"):
        dagger.run(num_rounds=1, steps_per_round=0)
    with pytest.raises(ValueError, match="num_rounds"):
        dagger.run(num_rounds=-1, steps_per_round=1)
    wrong = make_dagger(
        make_toy_env(), beta_schedule=[0.0], is_safe=lambda td: torch.ones(td.batch_size)
    )
    with pytest.raises(ValueError, match="is_safe must return a bool tensor"):
        wrong.run(num_rounds=1, steps_per_round=1)
