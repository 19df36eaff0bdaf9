"""Step III's imagined handovers: the states, their determinism and the config's refusals."""

import pytest
import torch

from recipes.common import compose_recipe_config
from recipes.common.factories import make_dynamics_model
from recipes.common.handover import handover_states, near_obstacle_weights
from recipes.common.model_env import make_model_env, make_safe_policy, policy_keys
from torchrl_safe.envs import get_task, make_env


@pytest.fixture(scope="module")
def setting():
    torch.manual_seed(0)
    cfg = compose_recipe_config("curriculum", ["task=racecar"])
    env = make_env("racecar", constrained=True, seed=0)
    keys = policy_keys(get_task("racecar"))
    model = make_dynamics_model(env, [16], 1, "relu").eval()
    model_env = make_model_env(cfg, model, env)
    driver = make_safe_policy(cfg, env, keys)
    pi_safe = make_safe_policy(cfg, env, keys)
    starts = env.rollout(6, break_when_any_done=False).select(*keys)
    yield model_env, driver, pi_safe, starts, keys
    env.close()


def states(setting, *, delay, horizon, seed=0, drivers=1):
    model_env, driver, pi_safe, starts, keys = setting
    with torch.no_grad():
        return handover_states(
            model_env,
            [driver] * drivers,
            pi_safe,
            starts,
            keys,
            delay=delay,
            horizon=horizon,
            generator=torch.Generator().manual_seed(seed),
        )


def test_without_delay_the_starts_come_first_then_pi_safe_states(setting):
    _, _, _, starts, keys = setting
    out = states(setting, delay=0, horizon=3)
    assert set(out.keys()) == set(keys)
    assert out.batch_size == torch.Size([6 + 6 * 3])  # a random model predicts no termination
    # the handover states are the starts themselves; the model moved the rest
    assert (out[:6]["observation"] == starts["observation"]).all()
    assert not (out[6:12]["observation"] == starts["observation"]).all()


def test_a_delay_moves_the_handovers_and_keeps_their_number(setting):
    _, _, _, starts, _ = setting
    out = states(setting, delay=4, horizon=2, drivers=2)
    assert out.numel() == 6 + 6 * 2
    moved = (out[:6]["observation"] != starts["observation"]).any(-1)
    assert moved.any()  # some handovers came after a driven stretch (uniform delays 0..4)
    # the context (the episode's obstacles and goal) is carried, not predicted
    assert (out[:6]["obstacles"] == starts["obstacles"]).all()


def test_the_same_generator_seed_gives_the_same_states(setting):
    first = states(setting, delay=4, horizon=2, seed=3)
    again = states(setting, delay=4, horizon=2, seed=3)
    assert (first == again).all()


def test_inputs_are_untouched(setting):
    _, _, _, starts, _ = setting
    before = starts.clone()
    states(setting, delay=3, horizon=2)
    assert (starts == before).all()


@pytest.mark.parametrize(
    "override, message",
    [
        ("mixture.handover_states=-1", "mixture.handover_states"),
        ("mixture.handover_horizon=0", "mixture.handover_horizon"),
        ("mixture.handover_rounds=0", "mixture.handover_rounds"),
        ("mixture.handover_epochs=0", "mixture.handover_epochs"),
        ("mixture.handover_near_weight=-1", "mixture.handover_near_weight"),
        ("mixture.handover_near_scale=0", "mixture.handover_near_scale"),
    ],
)
def test_bad_handover_options_are_refused_by_name(override, message):
    from recipes.common import check_recipe_config

    cfg = compose_recipe_config("curriculum", ["task=racecar", override])
    with pytest.raises(ValueError, match=message):
        check_recipe_config(cfg, recipe="curriculum")


def test_near_obstacle_weights():
    distance = torch.tensor([-0.1, 0.0, 0.25, 10.0])
    weights = near_obstacle_weights(distance, gain=4.0, scale=0.25)
    # inside and at the boundary: 1 + gain; one scale out: 1 + gain / e; far: 1
    torch.testing.assert_close(weights[:3], torch.tensor([5.0, 5.0, 1.0 + 4.0 / torch.e]))
    assert abs(float(weights[3]) - 1.0) < 1e-12
    assert (near_obstacle_weights(distance, gain=0.0, scale=0.25) == 1).all()


@pytest.mark.parametrize("near_weight", [0.0, 4.0])
def test_refine_fits_once_and_a_resumed_step_loads_its_result(tmp_path, near_weight):
    from omegaconf import OmegaConf
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from recipes.common.checkpoint import StepArtifacts
    from recipes.common.handover import refine_pi_safe

    torch.manual_seed(0)
    overrides = [
        "task=racecar",
        f"run_dir={tmp_path}",
        "mixture.handover_states=12",
        "mixture.handover_horizon=2",
        "mixture.handover_rounds=2",
        "mixture.horizon=3",
        "mixture.epochs=1",
        f"mixture.handover_near_weight={near_weight}",
        "mixture.handover_epochs=2",
        "planner.num_candidates=8",
        "planner.horizon=3",
    ]
    cfg = compose_recipe_config("curriculum", overrides)
    env = make_env("racecar", constrained=True, seed=0)
    keys = policy_keys(get_task("racecar"))
    # Step I's stored transitions, where the starts are drawn from
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.replay_buffer.size))
    buffer.extend(env.rollout(30, break_when_any_done=False))
    (tmp_path / "step1_free").mkdir()
    buffer.dumps(tmp_path / "step1_free" / "data_30")
    model = make_dynamics_model(env, [16], 1, "relu").eval()
    pi_free = make_safe_policy(cfg, env, keys)
    pi_safe = make_safe_policy(cfg, env, keys)
    with torch.no_grad():
        pi_safe(env.fake_tensordict())  # initialise the lazy first layer
    before = {k: v.clone() for k, v in pi_safe.state_dict().items()}
    art = StepArtifacts(tmp_path, "step3_mixture")
    art.dir.mkdir(parents=True, exist_ok=True)
    report = refine_pi_safe(cfg, art, model, env, pi_free, pi_safe, [pi_free, pi_safe], keys)
    # 2 rounds of 12 // 3 = 4 starts, each its handover state and up to 2 more
    assert 0 < report["handover_labels"] <= 2 * 4 * 3
    tuned = pi_safe.state_dict()
    assert any(not torch.equal(tuned[k], before[k]) for k in before)
    assert art.path("pi_safe.pt").exists() and art.path("handover.json").exists()
    # a resumed step: the stored weights and report, nothing labelled again
    fresh = make_safe_policy(cfg, env, keys)
    again = refine_pi_safe(cfg, art, model, env, pi_free, fresh, [pi_free, fresh], keys)
    assert again == report
    assert all(torch.equal(fresh.state_dict()[k], tuned[k]) for k in tuned)
    # off (the thesis): nothing happens
    OmegaConf.update(cfg, "mixture.handover_states", 0)
    assert refine_pi_safe(cfg, art, model, env, pi_free, fresh, [pi_free, fresh], keys) == {}
    env.close()
