"""Behaviour-cloning losses: ChoiceImitationLoss by hand, BCLoss's MSE and Gaussian NLL, and
WeightedBCLoss's weighted mean."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torch.distributions import Normal
from torchrl.modules import ProbabilisticActor

from torchrl_safe.imitation import BCLoss, ChoiceImitationLoss, WeightedBCLoss

pytestmark = pytest.mark.filterwarnings("ignore:The name target_actor_network_params")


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
    def __init__(self, logits):
        super().__init__()
        self.logits = nn.Parameter(torch.as_tensor(logits, dtype=torch.float32))

    def forward(self, obs):
        return self.logits.expand(*obs.shape[:-1], -1)


def fixed_choice(logits) -> TensorDictModule:
    return TensorDictModule(FixedLogits(logits), ["observation"], ["choice_logits"])


def labelled(choice, batch) -> TensorDict:
    return TensorDict(
        {"observation": torch.zeros(*batch, 3), "choice": torch.as_tensor(choice)}, batch
    )


def test_choice_loss_by_hand():
    logits = torch.tensor([1.0, -0.5])
    log_c = logits.log_softmax(0)
    data = labelled([0, 1, 1, 0, 1], [5])
    out = ChoiceImitationLoss(fixed_choice(logits))(data)
    expected = -(log_c[data["choice"]]).mean()
    torch.testing.assert_close(out["loss_choice"], expected)
    assert float(out["choice_accuracy"]) == pytest.approx(2 / 5)  # argmax is 0

    # class weights: the weighted mean of cross_entropy
    weighted = ChoiceImitationLoss(fixed_choice(logits), class_weights=[1.0, 3.0])(data)
    w = torch.tensor([1.0, 3.0])[data["choice"]]
    torch.testing.assert_close(
        weighted["loss_choice"], -(w * log_c[data["choice"]]).sum() / w.sum()
    )


def test_choice_loss_shapes_and_keys():
    loss = ChoiceImitationLoss(fixed_choice([0.0, 0.0, 1.0]), reduction="none")
    out = loss(labelled(torch.zeros(2, 3, 1, dtype=torch.long), [2, 3]))  # [*B, 1] labels
    assert out["loss_choice"].shape == (2, 3)
    torch.testing.assert_close(
        out["loss_choice"], torch.full((2, 3), -torch.tensor([0.0, 0.0, 1.0]).log_softmax(0)[0])
    )
    unbatched = ChoiceImitationLoss(fixed_choice([0.0, 1.0]))(labelled(1, []))
    assert unbatched["loss_choice"].shape == ()

    renamed = ChoiceImitationLoss(fixed_choice([0.0, 1.0]))
    renamed.set_keys(choice="expert_choice")
    assert "expert_choice" in renamed.in_keys
    data = TensorDict(
        {"observation": torch.zeros(4, 3), "expert_choice": torch.ones(4).long()}, [4]
    )
    assert float(renamed(data)["choice_accuracy"]) == 1.0


def test_choice_loss_trains_the_shared_network():
    torch.manual_seed(0)
    net = TensorDictModule(nn.Linear(3, 2), ["observation"], ["choice_logits"])
    loss = ChoiceImitationLoss(net)
    optim = torch.optim.Adam(loss.parameters(), lr=0.05)
    obs = torch.randn(256, 3)
    data = TensorDict({"observation": obs, "choice": (obs[:, 0] > 0).long()}, [256])
    before = net.module.weight.detach().clone()
    for _ in range(100):
        value = loss(data)["loss_choice"]
        optim.zero_grad()
        value.backward()
        optim.step()
    assert not torch.equal(before, net.module.weight)  # the caller's module moved
    assert float(loss(data)["choice_accuracy"]) > 0.95


def test_choice_loss_bad_input():
    with pytest.raises(ValueError, match="reduction must be one of"):
        ChoiceImitationLoss(fixed_choice([0.0, 1.0]), reduction="max")
    with pytest.raises(ValueError, match="label_smoothing"):
        ChoiceImitationLoss(fixed_choice([0.0, 1.0]), label_smoothing=1.0)
    with pytest.raises(ValueError, match="class_weights"):
        ChoiceImitationLoss(fixed_choice([0.0, 1.0]), class_weights=[1.0, -1.0])
    with pytest.raises(TypeError, match="choice_network"):
        ChoiceImitationLoss(nn.Linear(3, 2))
    loss = ChoiceImitationLoss(fixed_choice([0.0, 1.0]))
    with pytest.raises(ValueError, match="integer tensor"):
        loss(labelled([0.0, 1.0], [2]))
    with pytest.raises(ValueError, match="class_weights has 3 entries"):
        ChoiceImitationLoss(fixed_choice([0.0, 1.0]), class_weights=[1, 1, 1])(
            labelled([0, 1], [2])
        )


def test_bc_loss_is_mse_for_a_deterministic_learner():
    learner = TensorDictModule(nn.Linear(3, 2), ["observation"], ["action"])
    data = TensorDict({"observation": torch.randn(6, 3), "action": torch.randn(6, 2)}, [6])
    with torch.no_grad():
        pred = learner.module(data["observation"])
    value = BCLoss(learner)(data)["loss_bc"]
    torch.testing.assert_close(value, (pred - data["action"]).pow(2).mean())


def test_bc_loss_is_the_gaussian_nll_for_a_loc_scale_learner():
    torch.manual_seed(0)
    params = TensorDictModule(
        nn.Sequential(nn.Linear(3, 4), NormalParamExtractor()), ["observation"], ["loc", "scale"]
    )
    learner = ProbabilisticActor(params, in_keys=["loc", "scale"], distribution_class=Normal)
    data = TensorDict({"observation": torch.randn(6, 3), "action": torch.randn(6, 2)}, [6])
    with torch.no_grad():
        out = params(data.clone())
    z = (data["action"] - out["loc"]) / out["scale"]
    nll = 0.5 * z**2 + out["scale"].log() + 0.5 * math.log(2 * math.pi)
    torch.testing.assert_close(BCLoss(learner)(data)["loss_bc"], nll.mean())


def weighted_data(weight):
    torch.manual_seed(0)
    weight = torch.as_tensor(weight, dtype=torch.float32)
    batch = weight.shape[:1]
    return TensorDict(
        {
            "observation": torch.randn(*batch, 3),
            "action": torch.randn(*batch, 2),
            "bc_weight": weight,
        },
        batch,
    )


def test_weighted_bc_loss_by_hand():
    learner = TensorDictModule(nn.Linear(3, 2), ["observation"], ["action"])
    data = weighted_data([3.0, 1.0, 0.0, 2.0])
    with torch.no_grad():
        per_state = (learner.module(data["observation"]) - data["action"]).pow(2).mean(-1)
    out = WeightedBCLoss(learner)(data)
    expected = (torch.tensor([3.0, 1.0, 0.0, 2.0]) * per_state).sum() / 6.0
    torch.testing.assert_close(out["loss_bc"], expected)
    torch.testing.assert_close(out["bc_weight_mean"], torch.tensor(1.5))
    # equal weights: TorchRL's BCLoss, whatever their value; a [B, 1] weight reads the same
    for weight in (torch.ones(4), torch.full((4,), 7.0), torch.full((4, 1), 0.5)):
        data.set("bc_weight", weight)
        torch.testing.assert_close(
            WeightedBCLoss(learner)(data)["loss_bc"], BCLoss(learner)(data)["loss_bc"]
        )


def test_weighted_bc_loss_ignores_zero_weight_states_in_the_gradient():
    learner = TensorDictModule(nn.Linear(3, 2), ["observation"], ["action"])
    data = weighted_data([1.0, 0.0])
    loss = WeightedBCLoss(learner)
    loss(data)["loss_bc"].backward()
    grad = learner.module.weight.grad.clone()
    learner.zero_grad()
    changed = data.clone()
    changed["action"][1] += 100.0  # a zero-weight label, however far off, changes nothing
    loss(changed)["loss_bc"].backward()
    torch.testing.assert_close(learner.module.weight.grad, grad)


def test_weighted_bc_loss_weighs_a_probabilistic_learner_nll():
    torch.manual_seed(0)
    params = TensorDictModule(
        nn.Sequential(nn.Linear(3, 4), NormalParamExtractor()), ["observation"], ["loc", "scale"]
    )
    learner = ProbabilisticActor(params, in_keys=["loc", "scale"], distribution_class=Normal)
    data = weighted_data([1.0, 0.0, 1.0])
    value = WeightedBCLoss(learner)(data)["loss_bc"]
    kept = data[torch.tensor([0, 2])]
    torch.testing.assert_close(value, BCLoss(learner)(kept)["loss_bc"])


def test_weighted_bc_loss_reads_its_weight_key_and_refuses_bad_weights():
    learner = TensorDictModule(nn.Linear(3, 2), ["observation"], ["action"])
    loss = WeightedBCLoss(learner, weight_key=("labels", "w"))
    assert ("labels", "w") in loss.in_keys
    data = weighted_data([1.0, 2.0])
    with pytest.raises(KeyError, match="weight_key"):
        loss(data)
    data.set(("labels", "w"), torch.ones(2, 3))
    with pytest.raises(ValueError, match=r"weight.*shape \[\*B\] or \[\*B, 1\]"):
        loss(data)
    data.set(("labels", "w"), torch.tensor([1.0, 2.0]))
    torch.testing.assert_close(
        loss(data)["loss_bc"], WeightedBCLoss(learner)(weighted_data([1.0, 2.0]))["loss_bc"]
    )
