"""DynamicsTrainer: fitting, early stopping, episode boundaries, bad data, Gaussian head."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer

from torchrl_safe.models import DynamicsModel, DynamicsTrainer, train_val_gap, transitions_from

OBS, ACT = 3, 2


def linear_system(seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.eye(OBS) + 0.1 * torch.randn(OBS, OBS, generator=g)
    B = 0.2 * torch.randn(OBS, ACT, generator=g)
    return A, B


def transitions(n, seed=0, noise=0.0):
    A, B = linear_system()
    g = torch.Generator().manual_seed(seed + 1)
    s = torch.rand(n, OBS, generator=g) * 2 - 1
    a = torch.rand(n, ACT, generator=g) * 2 - 1
    nxt = s @ A.T + a @ B.T + noise * torch.randn(n, OBS, generator=g)
    done = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(
        {"observation": s, "action": a, "next": {"observation": nxt, "done": done}},
        batch_size=[n],
    )


def episodes(n_episodes, length, seed=0):
    """Trajectories of the linear system, TorchRL layout: ``[n_episodes, length]``.

    ``("next", "observation")`` of the last step holds the true final state, while each
    episode restarts far away (offset +-5 per episode), so ``observation[t + 1]`` across a
    boundary is nowhere near ``A s + B a``.
    """
    A, B = linear_system()
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n_episodes, OBS, generator=g) * 2 - 1
    s = s + 5.0 * torch.sign(torch.randn(n_episodes, 1, generator=g))
    obs, act, nxt = [], [], []
    for _ in range(length):
        a = torch.rand(n_episodes, ACT, generator=g) * 2 - 1
        s_next = s @ A.T + a @ B.T
        obs.append(s)
        act.append(a)
        nxt.append(s_next)
        s = s_next
    done = torch.zeros(n_episodes, length, 1, dtype=torch.bool)
    done[:, -1] = True
    return TensorDict(
        {
            "observation": torch.stack(obs, 1),
            "action": torch.stack(act, 1),
            "next": {"observation": torch.stack(nxt, 1), "done": done},
        },
        batch_size=[n_episodes, length],
    )


def test_fits_a_linear_system_to_small_validation_mse():
    torch.manual_seed(0)
    data = transitions(1000)
    model = DynamicsModel(OBS, ACT, hidden_sizes=(64,), activation=torch.nn.SiLU)
    trainer = DynamicsTrainer(model, lr=1e-2, batch_size=32, max_epochs=40, patience=10)
    history = trainer.fit(data)
    assert {"epoch", "train_loss", "val_loss", "val_mse"} <= set(history[0])
    # mse: mean over rows and dims of (s'_pred - s')^2 in the data's own (unnormalised) units,
    # for the restored best weights on the held-out split
    val = trainer.evaluate(data[trainer.val_indices])
    assert val["mse"] < 1e-4, history[-5:]
    assert history[0]["val_loss"] > 10 * trainer.best_val_loss


@pytest.mark.parametrize("kind", ["tensordict_rb", "rb"])
def test_fits_from_a_replay_buffer(kind):
    data = transitions(600)
    cls = TensorDictReplayBuffer if kind == "tensordict_rb" else ReplayBuffer
    rb = cls(storage=LazyTensorStorage(1000))
    rb.extend(data)
    torch.manual_seed(0)
    model = DynamicsModel(OBS, ACT, hidden_sizes=(), ensemble_size=3)
    trainer = DynamicsTrainer(model, lr=5e-2, batch_size=32, max_epochs=15)
    history = trainer.fit(rb)
    assert history[-1]["val_mse"] < 1e-5
    assert len(trainer.train_indices) + len(trainer.val_indices) == 600


def test_early_stopping_restores_the_best_weights():
    # Targets are noise independent of the inputs: the validation loss cannot improve for
    # long while a wide net memorises the small training split.
    torch.manual_seed(0)
    data = transitions(200)
    data["next", "observation"] = torch.randn(200, OBS)
    model = DynamicsModel(OBS, ACT, hidden_sizes=(128, 128))
    trainer = DynamicsTrainer(
        model, lr=1e-2, batch_size=32, max_epochs=200, patience=3, val_fraction=0.25
    )
    history = trainer.fit(data)
    assert trainer.stopped_early and len(history) < 200
    assert len(history) == trainer.best_epoch + 3
    assert history[-1]["val_loss"] >= trainer.best_val_loss
    # the model now holds the best epoch's weights: recompute its val loss
    flat = data.reshape(-1)
    again = trainer.evaluate(flat[trainer.val_indices])["loss"]
    assert math.isclose(again, trainer.best_val_loss, rel_tol=1e-5)
    assert again < history[-1]["val_loss"] or history[-1]["val_loss"] == trainer.best_val_loss
    gap = train_val_gap(history)
    assert gap["best_epoch"] == trainer.best_epoch
    assert gap["final_gap"] > 0  # memorising noise: the gap of thesis Table 3.1


def test_min_delta_counts_only_real_improvements():
    torch.manual_seed(0)
    model = DynamicsModel(OBS, ACT, hidden_sizes=())
    trainer = DynamicsTrainer(model, lr=5e-2, max_epochs=50, patience=2, min_delta=10.0)
    history = trainer.fit(transitions(300))
    # no epoch can beat the first by 10: stop after 1 + patience epochs
    assert len(history) == 3 and trainer.best_epoch == 1


def test_never_trains_across_episode_boundaries():
    data = episodes(n_episodes=40, length=10)
    torch.manual_seed(0)
    model = DynamicsModel(OBS, ACT, hidden_sizes=())
    trainer = DynamicsTrainer(model, lr=5e-2, batch_size=32, max_epochs=40, patience=None)
    history = trainer.fit(data)
    # a linear model fits the linear system exactly; a single cross-boundary pair
    # (s_T, s_0 of the next episode) would leave a residual of order 1 to 10
    assert history[-1]["val_mse"] < 1e-6
    last = data[:-1, -1]
    pred, _ = model.predict(last["observation"], last["action"])
    torch.testing.assert_close(pred, last["next", "observation"], atol=1e-3, rtol=0)
    reset_states = data[1:, 0]["observation"]
    assert (pred - reset_states).abs().amax(-1).min() > 1.0
    # the check has teeth: pairing each row with the following row's observation, as a
    # naive flat-trajectory reader would, leaves a large error
    flat = data.reshape(-1)
    naive = flat[:-1].clone()
    naive["next", "observation"] = flat[1:]["observation"]
    torch.manual_seed(0)
    wrong = DynamicsModel(OBS, ACT, hidden_sizes=())
    naive_history = DynamicsTrainer(wrong, lr=5e-2, batch_size=32, max_epochs=40).fit(naive)
    assert min(r["val_mse"] for r in naive_history) > 1e-2
    # a dataset without the rows' own next observation is refused, not patched with obs[t+1]
    with pytest.raises(KeyError, match=r"observation\[t \+ 1\]"):
        trainer.fit(data.exclude(("next", "observation")))


def test_drop_done_removes_final_transitions():
    data = episodes(n_episodes=4, length=5)
    obs, _, _ = transitions_from(data, drop_done=True)
    assert obs.shape[0] == 4 * 4
    flags = data.exclude(("next", "done"))
    flags["next", "terminated"] = data["next", "done"]
    assert transitions_from(flags, drop_done=True)[0].shape[0] == 16
    with pytest.raises(KeyError, match="drop_done"):
        transitions_from(data.exclude(("next", "done")), drop_done=True)


@pytest.mark.parametrize("key", ["observation", "action", ("next", "observation")])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_data_is_refused(key, bad):
    data = transitions(50)
    data.get(key)[7, 0] = bad
    trainer = DynamicsTrainer(DynamicsModel(OBS, ACT, hidden_sizes=(8,)), max_epochs=1)
    name = key if isinstance(key, str) else "next observation"
    with pytest.raises(
        ValueError, match=rf"{name}.*non-finite.*{'1 NaN' if bad != bad else '1 inf'}"
    ):
        trainer.fit(data)


def test_non_finite_loss_is_refused():
    data = transitions(100)
    model = DynamicsModel(OBS, ACT, hidden_sizes=(8,))
    trainer = DynamicsTrainer(model, lr=1e30, max_epochs=20, patience=None)
    with pytest.raises(RuntimeError, match="non-finite"):
        trainer.fit(data)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"val_fraction": 0.0}, r"val_fraction must be a finite number in \(0, 1\)"),
        ({"val_fraction": 1.0}, "val_fraction"),
        ({"batch_size": 0}, "batch_size must be an int >= 1"),
        ({"patience": 0}, "patience must be an int >= 1 or None"),
        ({"max_epochs": 1.5}, "max_epochs"),
        ({"lr": -1.0}, "lr"),
        ({"min_delta": -0.1}, "min_delta"),
        ({"seed": "a"}, "seed"),
    ],
)
def test_argument_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DynamicsTrainer(DynamicsModel(OBS, ACT, hidden_sizes=(8,)), **kwargs)


def test_bad_inputs_are_refused():
    with pytest.raises(TypeError, match="DynamicsModel"):
        DynamicsTrainer(torch.nn.Linear(2, 2))
    trainer = DynamicsTrainer(DynamicsModel(OBS, ACT, hidden_sizes=(8,)))
    with pytest.raises(TypeError, match="TensorDict"):
        trainer.fit({"observation": torch.zeros(3, OBS)})
    with pytest.raises(ValueError, match="empty"):
        trainer.fit(ReplayBuffer(storage=LazyTensorStorage(10)))
    with pytest.raises(ValueError, match="both splits"):
        trainer.fit(transitions(1))


def test_gaussian_head_trains_and_predicts_a_variance():
    torch.manual_seed(0)
    noise = 0.1
    data = transitions(1500, noise=noise)
    model = DynamicsModel(OBS, ACT, hidden_sizes=(32,), ensemble_size=3, probabilistic=True)
    trainer = DynamicsTrainer(model, lr=1e-2, batch_size=64, max_epochs=10, patience=None)
    model.fit_normalizer(*transitions_from(data))
    untrained = trainer.evaluate(data)["loss"]
    history = trainer.fit(data)
    assert history[-1]["val_loss"] < untrained - 0.5  # the NLL decreases
    assert history[-1]["train_loss"] < history[0]["train_loss"]
    obs, act = torch.rand(100, OBS) * 2 - 1, torch.rand(100, ACT) * 2 - 1
    with torch.no_grad():
        mean, var = model.predict(obs, act, member_mode="all")
    assert var.shape == (3, 100, OBS) and (var > 0).all()
    # the predicted aleatoric variance matches the injected noise within a factor of 2
    ratio = var.mean() / noise**2
    assert 0.5 < float(ratio) < 2.0


def test_logger_and_progress(tmp_path):
    calls = []

    class Recorder:
        def log_scalar(self, name, value, step=None):
            calls.append((name, value, step))

    model = DynamicsModel(OBS, ACT, hidden_sizes=(8,))
    trainer = DynamicsTrainer(model, max_epochs=2, patience=None, logger=Recorder(), progress=True)
    trainer.fit(transitions(100))
    trainer.fit(transitions(100))
    names = {c[0] for c in calls}
    assert names == {"dynamics/train_loss", "dynamics/val_loss", "dynamics/val_mse"}
    assert sorted({c[2] for c in calls}) == [1, 2, 3, 4]  # steps continue across fits
    assert len(trainer.history) == 4

    from torchrl.record.loggers import CSVLogger

    csv = CSVLogger("dyn", log_dir=str(tmp_path))
    DynamicsTrainer(model, max_epochs=1, logger=csv).fit(transitions(100))
    with pytest.raises(TypeError, match="logger"):
        DynamicsTrainer(model, logger=object())


def test_seeded_split_is_reproducible():
    data = transitions(100)
    a = DynamicsTrainer(DynamicsModel(OBS, ACT, hidden_sizes=(8,)), max_epochs=1, seed=3)
    b = DynamicsTrainer(DynamicsModel(OBS, ACT, hidden_sizes=(8,)), max_epochs=1, seed=3)
    a.fit(data)
    b.fit(data)
    assert torch.equal(a.val_indices, b.val_indices) and len(a.val_indices) == 10


def test_train_val_gap_validation():
    with pytest.raises(ValueError, match="empty"):
        train_val_gap([])
    with pytest.raises(KeyError, match="val_loss"):
        train_val_gap([{"train_loss": 1.0}])
