"""DynamicsLoss: the per-member objective by hand, layouts, the NLL penalty, keys, bad input."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_safe.models import DynamicsLoss, DynamicsModel, DynamicsTrainer

OBS, ACT = 3, 2


def transitions(n: int, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    s, a = torch.randn(n, OBS, generator=g), torch.randn(n, ACT, generator=g)
    nxt = s + 0.3 * a.sum(-1, keepdim=True) + 0.05 * torch.randn(n, OBS, generator=g)
    return TensorDict({"observation": s, "action": a, "next": {"observation": nxt}}, [n])


def fitted(**kwargs) -> tuple[DynamicsModel, TensorDict]:
    torch.manual_seed(0)
    data = transitions(64)
    model = DynamicsModel(OBS, ACT, hidden_sizes=(8,), **kwargs)
    model.fit_normalizer(data["observation"], data["action"], data["next", "observation"])
    return model, data


def by_hand(model: DynamicsModel, data: TensorDict) -> torch.Tensor:
    """The per-member loss, from the normaliser and the network by hand."""
    s, a, nxt = data["observation"], data["action"], data["next", "observation"]
    x = (torch.cat([s, a], -1) - model.input_mean) / model.input_std
    y = (nxt - s - model.delta_mean) / model.delta_std
    mean, log_var = model.ensemble_forward(x)
    if log_var is None:
        return (mean - y).pow(2).mean((-2, -1))
    return 0.5 * ((mean - y).pow(2) * (-log_var).exp() + log_var).mean((-2, -1))


def test_shared_rows_deterministic_ensemble():
    model, data = fitted(ensemble_size=3)
    out = DynamicsLoss(model)(data)
    expected = by_hand(model, data)
    torch.testing.assert_close(out["member_loss"], expected.detach())
    torch.testing.assert_close(out["loss_dynamics"], expected.sum())
    assert not out["member_loss"].requires_grad
    out["loss_dynamics"].backward()
    assert all(p.grad is not None for p in model.layers.parameters())


def test_one_row_set_per_member():
    model, data = fitted(ensemble_size=2)
    idx = torch.stack([torch.arange(0, 32), torch.arange(32, 64)])
    out = DynamicsLoss(model)(data[idx])  # [E, N]: member e scored on rows idx[e] only
    for e in range(2):
        rows = data[idx[e]]
        mean, _ = model.ensemble_forward(
            model.normalize_inputs(rows["observation"], rows["action"])
        )
        y = model.normalize_target(rows["observation"], rows["next", "observation"])
        torch.testing.assert_close(out["member_loss"][e], (mean[e] - y).pow(2).mean().detach())


def test_probabilistic_nll_and_the_bound_penalty():
    model, data = fitted(ensemble_size=2, probabilistic=True)
    nll = by_hand(model, data)
    penalty = model.max_log_var.sum() - model.min_log_var.sum()
    out = DynamicsLoss(model, log_var_bound_weight=0.1)(data)
    torch.testing.assert_close(out["member_loss"], nll.detach())
    torch.testing.assert_close(out["loss_dynamics"], nll.sum() + 0.1 * penalty)
    out["loss_dynamics"].backward()
    assert model.max_log_var.grad is not None  # the penalty reaches the learnable bounds
    plain = DynamicsLoss(model, log_var_bound_weight=0.0)(data)
    torch.testing.assert_close(plain["loss_dynamics"], nll.sum())


def test_keys_follow_the_model_and_set_keys():
    model = DynamicsModel(OBS, ACT, hidden_sizes=(8,), in_keys=[("robot", "obs"), "u"])
    loss = DynamicsLoss(model)
    assert loss.in_keys == [("robot", "obs"), "u", ("next", "robot", "obs")]
    data = transitions(16)
    renamed = TensorDict(
        {
            "robot": {"obs": data["observation"]},
            "u": data["action"],
            "target": data["next", "observation"],
        },
        [16],
    )
    loss.set_keys(next_observation="target")
    assert loss.in_keys[-1] == "target"
    out = loss(renamed)
    s, a, nxt = data["observation"], data["action"], data["next", "observation"]
    mean, _ = model.ensemble_forward(model.normalize_inputs(s, a))
    expected = (mean - model.normalize_target(s, nxt)).pow(2).mean((-2, -1))
    torch.testing.assert_close(out["member_loss"], expected.detach())


def test_the_trainer_minimises_this_loss():
    model, data = fitted(ensemble_size=2)
    trainer = DynamicsTrainer(model, max_epochs=2, patience=None, refit_normalizer=False)
    assert isinstance(trainer.loss_module, DynamicsLoss) and trainer.loss_module.model is model
    evaluated = trainer.evaluate(data)["loss"]
    with torch.no_grad():
        direct = float(trainer.loss_module(data)["member_loss"].mean())
    assert evaluated == pytest.approx(direct, rel=1e-6)


def test_bad_input():
    model, data = fitted(ensemble_size=2)
    with pytest.raises(TypeError, match="model must be a DynamicsModel"):
        DynamicsLoss(torch.nn.Linear(2, 2))
    for bad in (-1.0, True, "0.1"):
        with pytest.raises(ValueError, match="log_var_bound_weight"):
            DynamicsLoss(model, log_var_bound_weight=bad)
    loss = DynamicsLoss(model)
    with pytest.raises(ValueError, match=r"\[N\].*\[E, N\]"):
        loss(data.reshape(4, 16))  # 4 is not the ensemble size
    with pytest.raises(ValueError, match="batch size"):
        loss(data.reshape(2, 2, 16))
