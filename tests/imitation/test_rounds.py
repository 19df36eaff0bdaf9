"""The recipes' DAgger round loop (recipes/common/rounds.py) on the toy env: history, resume."""

from __future__ import annotations

import json
import math

import pytest
import torch
from _dagger_env import make_toy_env
from tensordict.nn import TensorDictModule
from torch import nn

from recipes.common.checkpoint import StepArtifacts
from recipes.common.rounds import run_dagger_rounds
from torchrl_safe.imitation import BCLoss, DAggerPolicy
from torchrl_safe.transforms import ViolationCounter

pytestmark = pytest.mark.filterwarnings("ignore:The name target_actor_network_params")

STEPS = 5


@pytest.fixture(autouse=True)
def _one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def setup(seed: int = 0):
    torch.manual_seed(seed)
    env = make_toy_env()
    counter = ViolationCounter.from_cost("cost")
    env.append_transform(counter)
    net = nn.Sequential(nn.Linear(2, 16), nn.Tanh(), nn.Linear(16, 2))
    learner = TensorDictModule(net, in_keys=["observation"], out_keys=["action"])
    # an expert that pushes s_0 past 0.8, the toy env's cost threshold: violations to count
    push = TensorDictModule(lambda obs: torch.full_like(obs, 2.0), ["observation"], ["action"])
    policy = DAggerPolicy(push, learner, seed=0)
    return env, counter, policy, BCLoss(learner)


def far_labels(n: int):
    """``n`` labelled states the rounds never visit: observation (5, 5) -> action (-1, -1)."""
    from tensordict import TensorDict

    return TensorDict(
        {"observation": torch.full((n, 2), 5.0), "action": torch.full((n, 2), -1.0)}, [n]
    )


def pulled_down(policy) -> bool:
    """Every visited state is labelled +2 (the expert's push): only far labels pull the
    learner's action at (5, 5) below zero."""
    from tensordict import TensorDict

    far = TensorDict({"observation": torch.full((1, 2), 5.0)}, [1])
    with torch.no_grad():
        return bool((policy.learner(far)["action"] < 0).all())


def rounds(art, env, counter, policy, loss, n):
    return run_dagger_rounds(
        art, env, policy, loss, counter=counter, rounds=n, steps_per_round=STEPS, beta=0.5,
        epochs=2, batch_size=32,
    )  # fmt: skip


def test_rounds_report_and_resume(tmp_path):
    art = StepArtifacts(tmp_path, "step")
    env, counter, policy, loss = setup()
    history = rounds(art, env, counter, policy, loss, 2)
    assert [r["round"] for r in history] == [0, 1]
    assert [r["beta"] for r in history] == [1.0, 0.5]
    assert [r["buffer_size"] for r in history] == [80, 160]
    assert history[0]["frames"] == STEPS * 16 and history[0]["learner_tried"] == 0.0
    # violations come from the ViolationCounter, whose total never resets
    assert sum(r["violations"] for r in history) == float(counter.total_violations.sum()) > 0
    on_disk = json.loads(art.path("dagger_history.json").read_text())
    assert on_disk == json.loads(json.dumps(history))
    trained = [p.detach().clone() for p in policy.learner.parameters()]
    coin = policy.generator.get_state()

    # a new process: fresh learner, optimiser, buffer, coin and counter, from the checkpoint
    env2, counter2, policy2, loss2 = setup(seed=1)
    before = float(counter.total_violations.sum())
    history2 = rounds(art, env2, counter2, policy2, loss2, 2)  # all done: nothing runs
    assert history2 == history and not env2.base_env.executed
    for p, q in zip(policy2.learner.parameters(), trained, strict=True):
        torch.testing.assert_close(p, q)
    assert torch.equal(policy2.generator.get_state(), coin)
    assert float(counter2.total_violations.sum()) == before

    history3 = rounds(art, env2, counter2, policy2, loss2, 3)
    assert [r["round"] for r in history3] == [0, 1, 2]
    assert history3[:2] == history
    assert history3[2]["beta"] == 0.25 and history3[2]["buffer_size"] == 240
    total = sum(r["violations"] for r in history3)
    assert total == float(counter2.total_violations.sum())
    assert 0.0 < history3[2]["learner_tried"] < 1.0


def test_prior_states_are_trained_on_from_the_first_round_and_kept_on_resume(tmp_path):
    art = StepArtifacts(tmp_path, "step")
    env, counter, policy, loss = setup()
    prior = far_labels(64)
    kwargs = {"counter": counter, "steps_per_round": STEPS, "beta": 0.5, "batch_size": 32}
    history = run_dagger_rounds(art, env, policy, loss, rounds=1, epochs=30, prior=prior, **kwargs)
    assert history[0]["buffer_size"] == 64 + STEPS * 16
    assert pulled_down(policy)
    # resumed with one more round: the checkpointed buffer holds the prior once
    env2, counter2, policy2, loss2 = setup(seed=1)
    kwargs["counter"] = counter2
    history2 = run_dagger_rounds(
        art, env2, policy2, loss2, rounds=2, epochs=2, prior=prior, **kwargs
    )
    assert history2[1]["buffer_size"] == 64 + 2 * STEPS * 16


def test_a_prior_given_as_a_function_is_labelled_only_when_starting_afresh(tmp_path):

    art = StepArtifacts(tmp_path, "step")
    env, counter, policy, loss = setup()
    calls = []

    def prior():
        calls.append(1)
        return far_labels(64)

    kwargs = {"counter": counter, "steps_per_round": STEPS, "beta": 0.5, "batch_size": 32}
    history = run_dagger_rounds(art, env, policy, loss, rounds=1, epochs=2, prior=prior, **kwargs)
    assert calls == [1] and history[0]["buffer_size"] == 64 + STEPS * 16
    env2, counter2, policy2, loss2 = setup(seed=1)
    kwargs["counter"] = counter2
    history2 = run_dagger_rounds(
        art, env2, policy2, loss2, rounds=2, epochs=2, prior=prior, **kwargs
    )
    # resumed: not labelled again, and the buffer (sized from the checkpoint) holds it once
    assert calls == [1] and history2[1]["buffer_size"] == 64 + 2 * STEPS * 16


def test_extra_labels_join_each_round_and_are_kept_on_resume(tmp_path):
    art = StepArtifacts(tmp_path, "step")
    env, counter, policy, loss = setup()
    seen = []

    def extra(index, labelled):
        # what a model-based labeller gets: the round's labelled states, before the fit
        seen.append((index, labelled.numel(), sorted(labelled.keys())))
        return far_labels(10)

    kwargs = {"counter": counter, "steps_per_round": STEPS, "beta": 0.5, "batch_size": 32}
    history = run_dagger_rounds(
        art, env, policy, loss, rounds=2, epochs=30, extra_labels=extra, extra_per_round=10,
        **kwargs,
    )  # fmt: skip
    assert seen == [(0, STEPS * 16, ["action", "observation"]), (1, STEPS * 16, seen[0][2])]
    assert [r["extra_labels"] for r in history] == [10, 10]
    assert [r["buffer_size"] for r in history] == [STEPS * 16 + 10, 2 * (STEPS * 16 + 10)]
    assert pulled_down(policy)
    # resumed with one more round: the first two rounds' extra labels are in the checkpoint
    env2, counter2, policy2, loss2 = setup(seed=1)
    kwargs["counter"] = counter2
    history2 = run_dagger_rounds(
        art, env2, policy2, loss2, rounds=3, epochs=2, extra_labels=extra, extra_per_round=10,
        **kwargs,
    )  # fmt: skip
    assert [i for i, *_ in seen] == [0, 1, 2]
    assert history2[2]["buffer_size"] == 3 * (STEPS * 16 + 10)


def test_more_extra_labels_than_announced_are_refused(tmp_path):
    env, counter, policy, loss = setup()

    def extra(index, labelled):
        return far_labels(11)

    with pytest.raises(ValueError, match="more than extra_per_round=10"):
        run_dagger_rounds(
            StepArtifacts(tmp_path, "step"), env, policy, loss, counter=counter, rounds=1,
            steps_per_round=STEPS, beta=0.5, epochs=1, extra_labels=extra, extra_per_round=10,
        )  # fmt: skip


def test_round_returns_reads_the_finished_episodes():
    from tensordict import TensorDict

    from recipes.common.rounds import round_returns

    # two envs x 4 steps: env 0 ends one episode at step 1 (return 3) and leaves one open;
    # env 1 ends one at step 3 (return -1)
    done = torch.tensor([[0, 1, 0, 0], [0, 0, 0, 1]], dtype=torch.bool).unsqueeze(-1)
    running = torch.tensor([[1.0, 3.0, 0.5, 0.7], [-0.2, -0.5, -0.8, -1.0]]).unsqueeze(-1)
    data = TensorDict({"next": {"done": done, "episode_reward": running}}, [2, 4])
    out = round_returns(data)
    assert out["episodes"] == 2
    assert out["episode_return"] == pytest.approx(1.0)
    none_ended = round_returns(data[:, :1])
    assert none_ended["episodes"] == 0 and math.isnan(none_ended["episode_return"])
    with pytest.raises(KeyError, match="episode_reward"):
        round_returns(TensorDict({"next": {"done": done}}, [2, 4]))
