"""ShieldedPolicy and ChoiceOverride: gating an action by a safety check, relabelling choices."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from torchrl_safe.actors import FREE, SAFE, ChoiceOverride, MixtureActor, ShieldedPolicy


def constant(value):
    return TensorDictModule(
        lambda obs: torch.full((*obs.shape[:-1], 2), value), ["observation"], ["action"]
    )


def stays_inside(td):
    # "predicted safe": one step of x' = x + a keeps the first coordinate below 1
    return (td["observation"][..., 0] + td["action"][..., 0]) < 1.0


def states():
    return TensorDict({"observation": torch.tensor([[-0.5, 0.0], [0.5, 0.0], [0.9, 1.0]])}, [3])


def test_shielded_policy_falls_back_where_the_action_is_not_safe():
    shielded = ShieldedPolicy(constant(1.0), constant(-1.0), stays_inside)
    td = states()
    before = td.clone()
    out = shielded(td)
    assert out["shield_override"].tolist() == [False, True, True]
    assert out["action"][:, 0].tolist() == [1.0, -1.0, -1.0]
    assert torch.equal(out["observation"], before["observation"])
    assert "choice" not in out.keys()  # no fallback_choice: nothing relabelled


def test_shields_chain_and_count_where_their_fallback_acted():
    # push (+1) where safe; else stay (0) where that is safe; else back off (-1.5)
    stay = ShieldedPolicy(constant(0.0), constant(-1.5), stays_inside)
    shielded = ShieldedPolicy(constant(1.0), stay, stays_inside)
    td = TensorDict({"observation": torch.tensor([[-0.5, 0.0], [0.5, 0.0], [1.2, 0.0]])}, [3])
    out = shielded(td)
    assert out["action"][:, 0].tolist() == [1.0, 0.0, -1.5]
    assert out["shield_override"].tolist() == [False, True, True]  # the outer shield's
    assert (shielded.fallback_calls, stay.fallback_calls) == (2, 1)
    shielded(td[:1])  # nothing unsafe: no fallback call
    assert (shielded.fallback_calls, stay.fallback_calls) == (2, 1)


def test_shielded_mixture_labels_the_fallback_safe():
    logits = TensorDictModule(
        lambda obs: torch.tensor([5.0, 0.0]).expand(*obs.shape[:-1], 2),
        ["observation"],
        ["choice_logits"],
    )
    mixture = MixtureActor(logits, [constant(1.0), constant(-1.0)])  # always picks FREE
    shielded = ShieldedPolicy(mixture, constant(-1.0), stays_inside, fallback_choice=SAFE)
    out = shielded(states())
    assert out["choice"].tolist() == [FREE, SAFE, SAFE]
    assert out["choice_probs"].shape == (3, 2)  # the mixture's other outputs are kept
    all_safe = ShieldedPolicy(mixture, constant(-1.0), lambda td: torch.ones(3, dtype=bool))
    assert all_safe(states())["choice"].tolist() == [FREE] * 3


def test_choice_override_after_a_gate():
    def gate_fn(obs):
        return torch.zeros(*obs.shape[:-1], dtype=torch.long), obs[..., 0] > 0.7

    gate = TensorDictModule(gate_fn, ["observation"], ["choice", "expert_fallback"])
    expert = TensorDictSequential(gate, ChoiceOverride("expert_fallback"))
    assert expert(states())["choice"].tolist() == [FREE, FREE, SAFE]
    # absent flag: nothing to do; flag without a choice: a clear error
    assert ChoiceOverride("expert_fallback")(states())["observation"].shape == (3, 2)
    flagged = states().set("expert_fallback", torch.tensor([True, False, False]))
    with pytest.raises(KeyError, match="there is no 'choice' to relabel"):
        ChoiceOverride("expert_fallback")(flagged)


@pytest.mark.parametrize("bad", [-1, 1.0, True, "safe"])
def test_bad_choice_indices(bad):
    with pytest.raises(ValueError, match=r"must be an int >= 0 \(a sub-policy index"):
        ChoiceOverride("flag", bad)
    with pytest.raises(ValueError, match=r"fallback_choice must be an int >= 0 \(a sub-policy"):
        ShieldedPolicy(constant(1.0), constant(0.0), stays_inside, fallback_choice=bad)
    with pytest.raises(TypeError, match="is_safe must be a callable"):
        ShieldedPolicy(constant(1.0), constant(0.0), "yes")
