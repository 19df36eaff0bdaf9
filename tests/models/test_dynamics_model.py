"""DynamicsModel: shapes, ensemble batching, member modes, normaliser, state and devices."""

import io

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_safe.models import DynamicsModel

OBS, ACT = 3, 2


def make(**kwargs):
    kwargs.setdefault("hidden_sizes", (16, 16))
    return DynamicsModel(OBS, ACT, **kwargs)


def fitted(seed=0, **kwargs):
    torch.manual_seed(seed)
    model = make(**kwargs)
    obs, act = 2.0 * torch.randn(64, OBS) + 1.0, torch.randn(64, ACT)
    model.fit_normalizer(obs, act, obs + 0.3 * torch.randn(64, OBS))
    return model


@pytest.mark.parametrize("batch", [(), (5,), (3, 4)])
@pytest.mark.parametrize("ensemble_size", [1, 5])
@pytest.mark.parametrize("mode", ["mean", "all", "random", "index"])
def test_output_shapes(batch, ensemble_size, mode):
    model = fitted(ensemble_size=ensemble_size, member_mode=mode, probabilistic=True)
    td = TensorDict(
        {"observation": torch.randn(*batch, OBS), "action": torch.randn(*batch, ACT)},
        batch_size=batch,
    )
    if mode == "index":
        td["ensemble_member"] = torch.randint(ensemble_size, batch)
    out = model(td)
    lead = (ensemble_size, *batch) if mode == "all" else batch
    assert out.batch_size == torch.Size(lead)
    assert out["observation"].shape == (*lead, OBS)
    assert out["observation_var"].shape == (*lead, OBS)
    assert (out["observation_var"] > 0).all()


def test_in_and_out_keys_are_configurable():
    model = fitted(
        in_keys=[("robot", "obs"), "act"], out_keys=[("next", "robot", "obs")], member_mode="index"
    )
    assert model.in_keys == [("robot", "obs"), "act", "ensemble_member"]
    assert model.out_keys == [("next", "robot", "obs")]
    td = TensorDict(
        {"robot": {"obs": torch.randn(4, OBS)}, "act": torch.randn(4, ACT)}, batch_size=[4]
    )
    td["ensemble_member"] = torch.zeros(4, 1, dtype=torch.long)
    out = model(td)
    assert out["next", "robot", "obs"].shape == (4, OBS)
    # the input is untouched: the prediction goes to the ("next", ...) key
    assert out["robot", "obs"] is td["robot", "obs"]
    model.member_mode = "mean"
    assert model.in_keys == [("robot", "obs"), "act"]
    prob = make(probabilistic=True, out_keys=[("next", "observation")])
    assert prob.out_keys == [("next", "observation"), ("next", "observation_var")]


def test_batched_ensemble_equals_members_evaluated_separately():
    model = fitted(ensemble_size=5, member_mode="all")
    obs, act = torch.randn(3, 4, OBS), torch.randn(3, 4, ACT)
    batched, _ = model.predict(obs, act)
    for e in range(5):
        # An independent evaluation with plain F.linear on member e's slices.
        x = (torch.cat([obs, act], -1) - model.input_mean) / model.input_std
        for i, layer in enumerate(model.layers):
            x = nn.functional.linear(x, layer.weight[e].T, layer.bias[e, 0])
            if i < len(model.layers) - 1:
                x = torch.relu(x)
        manual = obs + model.delta_mean + model.delta_std * x
        torch.testing.assert_close(batched[e], manual)
        torch.testing.assert_close(batched[e], model.extract_member(e).predict(obs, act)[0])
    mean, _ = model.predict(obs, act, member_mode="mean")
    torch.testing.assert_close(mean, batched.mean(0))


@pytest.mark.parametrize("probabilistic", [False, True])
def test_index_mode_picks_each_elements_member(probabilistic):
    model = fitted(ensemble_size=4, probabilistic=probabilistic)
    obs, act = torch.randn(2, 7, OBS), torch.randn(2, 7, ACT)
    member = torch.randint(4, (2, 7))
    member[0, 0] = 3  # make sure groups are uneven, so padding is exercised
    picked, var = model.predict(obs, act, member=member, member_mode="index")
    every, every_var = model.predict(obs, act, member_mode="all")
    expected = torch.gather(every, 0, member[None, ..., None].expand(1, 2, 7, OBS))[0]
    torch.testing.assert_close(picked, expected)
    if probabilistic:
        expected_var = torch.gather(every_var, 0, member[None, ..., None].expand(1, 2, 7, OBS))
        torch.testing.assert_close(var, expected_var[0])


def test_random_mode_uses_a_member_per_element():
    model = fitted(ensemble_size=3, member_mode="random")
    obs, act = torch.randn(200, OBS), torch.randn(200, ACT)
    pred, _ = model.predict(obs, act)
    every, _ = model.predict(obs, act, member_mode="all")
    match = (pred.unsqueeze(0) - every).abs().amax(-1) < 1e-5
    assert match.any(0).all()  # every row equals one of the members
    assert match.sum(-1).min() > 20  # and all members are used


def test_mixture_moments_in_mean_mode():
    model = fitted(ensemble_size=4, probabilistic=True)
    obs, act = torch.randn(6, OBS), torch.randn(6, ACT)
    mu, var = model.predict(obs, act, member_mode="all")
    m_mean, m_var = model.predict(obs, act, member_mode="mean")
    torch.testing.assert_close(m_mean, mu.mean(0))
    torch.testing.assert_close(m_var, var.mean(0) + mu.var(0, unbiased=False))


def test_sampling_draws_around_the_mean():
    model = fitted(ensemble_size=1, probabilistic=True, sample=True)
    obs, act = torch.zeros(20000, OBS), torch.zeros(20000, ACT)
    draws, var = model.predict(obs, act)
    model.sample = False
    mean, _ = model.predict(obs[:1], act[:1])
    torch.testing.assert_close(draws.mean(0), mean[0], atol=0.05, rtol=0.05)
    torch.testing.assert_close(draws.var(0), var[0], atol=0.0, rtol=0.1)


def test_normaliser_fit_and_std_floor():
    model = make()
    obs = torch.stack([torch.linspace(-1, 1, 50), torch.full((50,), 3.0), torch.zeros(50)], -1)
    act = torch.randn(50, ACT)
    model.fit_normalizer(obs, act, obs + torch.tensor([0.5, 0.0, 0.0]))
    torch.testing.assert_close(model.input_mean[:OBS], obs.mean(0))
    # constant input and delta dimensions get std 1, not ~0
    assert model.input_std[1] == 1.0 and model.input_std[2] == 1.0
    torch.testing.assert_close(model.delta_mean, torch.tensor([0.5, 0.0, 0.0]))
    torch.testing.assert_close(model.delta_std, torch.ones(OBS))
    assert bool(model.normalizer_fitted)
    huge = model.predict(torch.tensor([[0.0, 4.0, 1.0]]), torch.zeros(1, ACT))[0]
    assert torch.isfinite(huge).all() and huge.abs().max() < 100


def test_normaliser_buffers_in_state_dict_and_round_trip(tmp_path):
    model = fitted(ensemble_size=3, probabilistic=True)
    state = model.state_dict()
    for name in ("input_mean", "input_std", "delta_mean", "delta_std", "normalizer_fitted"):
        assert name in state
    path = tmp_path / "model.pt"
    torch.save(state, path)
    clone = make(ensemble_size=3, probabilistic=True)
    clone.load_state_dict(torch.load(path))
    obs, act = torch.randn(4, OBS), torch.randn(4, ACT)
    for mode in ("mean", "all"):
        a, av = model.predict(obs, act, member_mode=mode)
        b, bv = clone.predict(obs, act, member_mode=mode)
        assert torch.equal(a, b) and torch.equal(av, bv)
    # the whole module pickles too
    buffer = io.BytesIO()
    torch.save(model, buffer)
    buffer.seek(0)
    whole = torch.load(buffer, weights_only=False)
    assert torch.equal(whole.predict(obs, act)[0], model.predict(obs, act)[0])


def test_dtype_and_device_moves():
    model = fitted(ensemble_size=2)
    obs, act = torch.randn(4, OBS), torch.randn(4, ACT)
    ref, _ = model.predict(obs, act)
    model64 = model.to(torch.float64)
    assert model64.input_mean.dtype == torch.float64
    out64, _ = model64.predict(obs.double(), act.double())
    assert out64.dtype == torch.float64
    torch.testing.assert_close(out64.float(), ref)
    with pytest.raises(TypeError, match="float64"):
        model64.predict(obs, act)
    device = "cuda" if torch.cuda.is_available() else "meta"
    moved = fitted(ensemble_size=2).to(device)
    assert moved.delta_std.device.type == device
    out, _ = moved.predict(obs.to(device), act.to(device))
    assert out.device.type == device and out.shape == (4, OBS)


def test_constructor_and_input_validation():
    with pytest.raises(ValueError, match="ensemble_size"):
        make(ensemble_size=0)
    with pytest.raises(ValueError, match="member_mode"):
        make(member_mode="vote")
    with pytest.raises(ValueError, match="hidden_sizes"):
        make(hidden_sizes=(0,))
    with pytest.raises(TypeError, match="activation"):
        make(activation="relu")
    with pytest.raises(ValueError, match="sample=True"):
        make(sample=True)
    with pytest.raises(ValueError, match="out_keys"):
        make(out_keys=["a", "b"])
    model = make(ensemble_size=2)
    with pytest.raises(ValueError, match=r"observation must have shape \[\*batch, 3\]"):
        model.predict(torch.randn(4, 2), torch.randn(4, ACT))
    with pytest.raises(ValueError, match="leading"):
        model.predict(torch.randn(4, OBS), torch.randn(5, ACT))
    with pytest.raises(ValueError, match=r"ensemble_member.*\[0, 2\)"):
        model.predict(torch.randn(4, OBS), torch.randn(4, ACT), torch.full((4,), 2), "index")
    with pytest.raises(ValueError, match="needs a member index"):
        model.predict(torch.randn(4, OBS), torch.randn(4, ACT), member_mode="index")
    with pytest.raises(ValueError, match=r"member index.*shape \[\*B\] or \[\*B, 1\]"):
        model.predict(torch.randn(4, OBS), torch.randn(4, ACT), torch.zeros(4, 2).long(), "index")
    # a [*B, 1] index reads as [*B]
    obs, act, member = torch.randn(4, OBS), torch.randn(4, ACT), torch.tensor([0, 1, 1, 0])
    flat = model.predict(obs, act, member, "index")
    torch.testing.assert_close(model.predict(obs, act, member.unsqueeze(-1), "index"), flat)
    model.member_mode = "index"
    with pytest.raises(KeyError, match="ensemble_member"):
        model(TensorDict({"observation": torch.randn(OBS), "action": torch.randn(ACT)}))
    with pytest.raises(ValueError, match="next_observation holds non-finite"):
        model.fit_normalizer(
            torch.randn(4, OBS), torch.randn(4, ACT), torch.full((4, OBS), float("nan"))
        )


def test_works_as_world_model_of_model_based_env():
    from torchrl.data import Composite, Unbounded
    from torchrl.envs.model_based import ModelBasedEnvBase

    class ToyModelEnv(ModelBasedEnvBase):
        def __init__(self, world_model):
            super().__init__(world_model, batch_size=torch.Size([6]))
            self.observation_spec = Composite(observation=Unbounded((6, OBS)), shape=(6,))
            self.action_spec = Unbounded((6, ACT))
            self.reward_spec = Unbounded((6, 1))

        def _reset(self, tensordict=None, **kwargs):
            td = self.observation_spec.zero()
            # one ensemble member per trajectory, fixed for the episode (TS-inf)
            td["ensemble_member"] = torch.arange(6) % 3
            return td

        def _step(self, tensordict):
            out = super()._step(tensordict)
            out["reward"] = torch.zeros(6, 1)
            out["ensemble_member"] = tensordict["ensemble_member"]
            return out

    model = fitted(ensemble_size=3, member_mode="index")
    env = ToyModelEnv(model)
    rollout = env.rollout(4, break_when_any_done=False)
    assert rollout["next", "observation"].shape == (6, 4, OBS)
    step0 = model.predict(
        rollout["observation"][:, 0], rollout["action"][:, 0], rollout["ensemble_member"][:, 0]
    )[0]
    torch.testing.assert_close(rollout["next", "observation"][:, 0], step0)
