"""A small CMDP for the objectives' tests: a point mass, a goal, and a hazard disk between.

``HazardPointEnv`` is a pure-torch batched :class:`~torchrl.envs.EnvBase` (no gym). The point
starts near (-1, 0); the goal is (1, 0); the hazard is the disk of radius 0.4 centred at
(0, -0.15), across the straight path (slightly off it, so that going around above is the
shorter detour and the cost gradient of a straight-ahead policy has a side to push to).
A step moves the point by ``STEP * action`` (action in [-1, 1]^2). Reward: the progress
towards the goal, ``(d_prev - d_next) / STEP`` (at most 1 per step). Cost: 1.0 where the
next position is inside the disk, shape ``[*B]`` as ``SafetyGymnasiumWrapper`` writes it.
Nothing terminates: :func:`make_env` caps episodes with TorchRL's
``StepCounter(max_steps=horizon)``, so every episode ends *truncated*.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

STEP = 0.1
START = (-1.0, 0.0)
GOAL = (1.0, 0.0)
HAZARD_CENTER = (0.0, -0.15)
HAZARD_RADIUS = 0.4


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Imported by each test module (autouse there); not a conftest.py, because with
    ``--doctest-modules`` several same-named conftest modules clash in one session."""
    # The nets here are tiny: intra-op threads buy nothing and, on a shared CPU, spinning
    # threads make the training tests' wall time erratic.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


class HazardPointEnv(EnvBase):
    """The point-mass CMDP described in the module docstring."""

    def __init__(self, batch_size=(16,), device=None, start_noise: float = 0.05):
        super().__init__(batch_size=torch.Size(batch_size), device=device)
        shape = self.batch_size
        self.start_noise = start_noise
        self.observation_spec = Composite(
            observation=Unbounded((*shape, 2), device=self.device),
            cost=Unbounded(shape, device=self.device),
            shape=shape,
            device=self.device,
        )
        self.action_spec = Bounded(-1.0, 1.0, (*shape, 2), device=self.device)
        self.reward_spec = Unbounded((*shape, 1), device=self.device)
        self.goal = torch.tensor(GOAL, device=self.device)
        self.center = torch.tensor(HAZARD_CENTER, device=self.device)
        self.rng = torch.Generator().manual_seed(0)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        shape = self.batch_size
        noise = (torch.rand((*shape, 2), generator=self.rng) * 2 - 1) * self.start_noise
        position = torch.tensor(START) + noise
        if tensordict is not None and "_reset" in tensordict.keys():
            # partial reset: keep the positions of the elements that are not reset
            mask = tensordict["_reset"].reshape(*shape, 1)
            position = torch.where(mask, position.to(self.device), tensordict["observation"])
        out = TensorDict({"observation": position.to(self.device)}, batch_size=shape)
        out.set("cost", torch.zeros(shape, device=self.device))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.batch_size
        old = tensordict["observation"]
        new = old + STEP * tensordict["action"].clamp(-1.0, 1.0)
        progress = (old - self.goal).norm(dim=-1) - (new - self.goal).norm(dim=-1)
        inside = (new - self.center).norm(dim=-1) < HAZARD_RADIUS
        done = torch.zeros((*shape, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "observation": new,
                "reward": (progress / STEP).unsqueeze(-1),
                "cost": inside.to(new.dtype),
                "done": done,
                "terminated": done.clone(),
            },
            batch_size=shape,
        )

    def _set_seed(self, seed: int | None) -> None:
        self.rng = torch.Generator().manual_seed(0 if seed is None else int(seed))


def make_env(num_envs: int = 16, horizon: int = 30, seed: int = 0) -> TransformedEnv:
    """``HazardPointEnv`` with a time limit of ``horizon`` steps (truncation)."""
    env = TransformedEnv(HazardPointEnv((num_envs,)), StepCounter(max_steps=horizon))
    env.set_seed(seed)
    return env


def _mlp(out: int, hidden: int = 32) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(2, hidden),
        nn.Tanh(),
        nn.Linear(hidden, hidden),
        nn.Tanh(),
        nn.Linear(hidden, out),
    )


def make_actor(straight: bool = True, scale: float = 0.4) -> ProbabilisticActor:
    """A TanhNormal policy; ``straight`` starts it heading for the goal through the hazard.

    The last layer's weights are shrunk so the initial policy barely depends on the state:
    it ignores the hazard, as a policy trained without the constraint would.
    """
    net = _mlp(4)
    extractor = NormalParamExtractor()
    last = net[-1]
    with torch.no_grad():
        last.weight.mul_(0.01)
        last.bias.zero_()
        if straight:
            last.bias[0] = 1.5  # tanh(1.5) ~ 0.9 of full speed along +x
        # invert the extractor's scale mapping by bisection for the wanted initial std
        lo, hi = torch.tensor(-20.0), torch.tensor(20.0)
        for _ in range(60):
            mid = (lo + hi) / 2
            value = extractor(torch.stack([torch.zeros(()), mid]))[1]
            lo, hi = (mid, hi) if value < scale else (lo, mid)
        last.bias[2:] = (lo + hi) / 2
    module = TensorDictModule(
        nn.Sequential(net, extractor), in_keys=["observation"], out_keys=["loc", "scale"]
    )
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        return_log_prob=True,
    )


def make_critic(out_key: str = "state_value") -> ValueOperator:
    return ValueOperator(_mlp(1), in_keys=["observation"], out_keys=[out_key])


def collect(env: TransformedEnv, actor, horizon: int) -> TensorDictBase:
    """One episode per env, ``[num_envs, horizon]``; the last step is truncated.

    Actions are sampled (a collector's default; a bare rollout would take the mode).
    """
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        return env.rollout(horizon, actor, break_when_any_done=False)


def mean_episode_cost(data: TensorDictBase) -> float:
    return data["next", "cost"].sum(-1).mean().item()
