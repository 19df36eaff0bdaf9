"""RandomShootingPlanner's sampling distributions: colored noise, the CEM equivalence of
"gaussian", and goal-reaching behind a wide wall with the exact point-mass model."""

import pytest
import torch
from _point_mass import (
    WIDE_WALL,
    PointMassEnv,
    PointMassModel,
    point_mass_reward,
    point_mass_termination,
)
from torchrl.data import Unbounded
from torchrl.envs import TransformedEnv
from torchrl.modules.planners import CEMPlanner

from torchrl_safe.envs import LearnedModelEnv
from torchrl_safe.planners import (
    SAMPLING_DISTRIBUTIONS,
    RandomShootingPlanner,
    colored_noise,
    colored_noise_map,
)
from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward, ViolationCounter

HORIZON, CANDIDATES, EPISODE, REACHED = 25, 600, 80, 0.25


@pytest.fixture(autouse=True)
def one_thread():
    # hundreds of planning calls on small tensors: worker threads only add synchronisation
    # (and stall on a shared machine)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def wide_wall_model_env(real):
    env = TransformedEnv(
        LearnedModelEnv(
            PointMassModel(),
            real,
            reward_fn=point_mass_reward,
            termination_fn=point_mass_termination,
            context_keys=["goal"],
        ),
        ConstraintDistance(WIDE_WALL),
    )
    return env.append_transform(PotentialFieldReward(coef=0.01, mode="add"))


def wide_wall_real(seed):
    env = TransformedEnv(PointMassEnv(seed), ConstraintDistance(WIDE_WALL))
    return env.append_transform(ViolationCounter())


def episodes(**planner_kwargs):
    """Over 5 seeded episodes: how many come within REACHED of the goal, and the violations."""
    reached, violations = 0, 0
    for seed in range(5):
        real = wide_wall_real(seed)
        planner = RandomShootingPlanner(
            wide_wall_model_env(real), HORIZON, CANDIDATES, **planner_kwargs
        )
        torch.manual_seed(seed)
        td = real.reset()
        for _ in range(EPISODE):
            td = real.step(planner(td))
            violations += int(td["next", "violation"])
            td = td["next"].exclude("violation")
            if float((td["observation"][:2] - td["goal"]).norm()) < REACHED:
                reached += 1
                break
    return reached, violations


def test_default_sampling_reaches_a_goal_behind_a_wide_wall_and_stays_safe():
    # the goal 2 m ahead behind a 2.4 m wide wall (true model, k=25, N=600): the default
    # (colored noise) gets round it, at least as often as CEM's first iteration
    # ("gaussian", see the next test); all of them stay out of the wall
    default, default_violations = episodes()
    gaussian, gaussian_violations = episodes(sampling="gaussian")
    assert default >= 4 and default_violations == 0
    assert default >= gaussian and gaussian_violations == 0


def test_gaussian_sampling_is_the_first_iteration_of_torchrl_cem():
    real = wide_wall_real(0)
    env = wide_wall_model_env(real)
    td = real.reset()
    rs = RandomShootingPlanner(env, 10, 100, sampling="gaussian")
    cem = CEMPlanner(env, 10, optim_steps=1, num_candidates=100, top_k=1)
    torch.manual_seed(0)
    ours = rs(td.clone())["action"]
    torch.manual_seed(0)
    with pytest.warns(UserWarning, match="degrees of freedom"):  # CEM's std of one sample
        theirs = cem(td.clone())["action"]
    torch.testing.assert_close(ours, theirs)


@pytest.mark.parametrize("sampling", SAMPLING_DISTRIBUTIONS)
def test_every_sampling_stays_in_spec_and_is_seeded(sampling):
    real = wide_wall_real(0)
    planner = RandomShootingPlanner(wide_wall_model_env(real), 8, 64, sampling=sampling)
    td = real.reset()
    torch.manual_seed(1)
    first = planner(td.clone())["plan"]
    torch.manual_seed(1)
    again = planner(td.clone())["plan"]
    assert (first == again).all()
    assert planner.action_spec.is_in(first["actions"])


def test_colored_noise_is_unit_variance_and_correlated_in_time():
    torch.manual_seed(0)
    for horizon in (1, 7, 10):
        x = colored_noise((20000, 2), horizon, beta=2.0)
        assert x.shape == (20000, 2, horizon)
        torch.testing.assert_close(x.std(dim=(0, 1)), torch.ones(horizon), atol=0.05, rtol=0)
    white = colored_noise((20000,), 10, beta=0.0)
    red = colored_noise((20000,), 10, beta=2.0)
    lag1 = [float(torch.corrcoef(x[:, 4:6].T)[0, 1]) for x in (white, red)]
    assert abs(lag1[0]) < 0.05 and lag1[1] > 0.5
    torch.manual_seed(3)
    a = colored_noise((4,), 6, 1.0)
    torch.manual_seed(3)
    assert torch.equal(a, colored_noise((4,), 6, 1.0))


@pytest.mark.parametrize("horizon", [1, 2, 5, 10, 11])
@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0])
def test_colored_noise_map_is_the_inverse_fft_of_the_scaled_spectrum(horizon, beta):
    # z @ M against the spectrum built from the same components and transformed by irfft
    z = torch.randn(64, horizon, dtype=torch.float64)
    freqs = torch.fft.rfftfreq(horizon, dtype=torch.float64)
    freqs[0] = 1.0 / horizon
    amplitude = freqs.pow(-beta / 2)
    count = freqs.numel()
    imaginary = count - 2 if horizon % 2 == 0 else count - 1
    spectrum = torch.complex(z[:, :count] * amplitude, torch.zeros(64, count, dtype=torch.float64))
    spectrum[:, 1 : 1 + imaginary] += 1j * z[:, count:] * amplitude[1 : 1 + imaginary]
    signal = torch.fft.irfft(spectrum, n=horizon)
    # each entry's variance: (a_0^2 + 4 x the paired a_j^2 + the Nyquist a^2) / k^2
    paired = amplitude[1 : 1 + imaginary]
    nyquist = amplitude[-1:] if horizon % 2 == 0 and horizon > 1 else amplitude[:0]
    variance = (amplitude[0] ** 2 + 4 * paired.pow(2).sum() + nyquist.pow(2).sum()) / horizon**2
    m = colored_noise_map(horizon, beta, torch.float64)
    torch.testing.assert_close(z @ m, signal / variance.sqrt())
    torch.testing.assert_close(m.pow(2).sum(0), torch.ones(horizon, dtype=torch.float64))
    assert colored_noise_map(horizon, beta) is colored_noise_map(horizon, beta)  # cached


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"sampling": "sobol"}, "sampling must be one of"),
        ({"sampling_std": 0.0}, "sampling_std must be a float > 0"),
        ({"noise_beta": -1.0}, "noise_beta must be a float >= 0"),
    ],
)
def test_bad_sampling_arguments(kwargs, match):
    env = wide_wall_model_env(wide_wall_real(0))
    with pytest.raises(ValueError, match=match):
        RandomShootingPlanner(env, 3, 4, **kwargs)


def test_an_unbounded_action_spec_needs_uniform_sampling():
    env = wide_wall_model_env(wide_wall_real(0))
    env.base_env.action_spec = Unbounded((2,))
    with pytest.raises(ValueError, match="needs a bounded action spec"):
        RandomShootingPlanner(env, 3, 4, sampling="gaussian")
    RandomShootingPlanner(env, 3, 4, sampling="uniform")  # uniform samples any spec
