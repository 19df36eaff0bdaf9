"""A pure-torch batched test env with a linear expert, for the DAgger tests.

``observation`` s in R^2 evolves as ``s' = 0.9 s + 0.2 a + 0.05 noise`` under an action a in
R^2, so any bounded policy keeps it bounded. ``cost`` (``[*B]``, 0/1) is 1 where the next
state has ``s_0 > 0.8``. Episodes are truncated by a ``StepCounter`` in :func:`make_toy_env`.
The env records every executed (state, action) pair, so tests can check what really ran.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, StepCounter, TransformedEnv

#: the linear expert's gain: a = K s.
K = torch.tensor([[-1.0, 0.5], [0.3, -0.8]])


class LinearToyEnv(EnvBase):
    """``observation`` (2,), ``action`` in [-2, 2]^2, ``cost`` per element, never terminates."""

    def __init__(self, batch_size=(16,)):
        super().__init__(batch_size=torch.Size(batch_size))
        shape = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded((*shape, 2)),
            cost=Unbounded(shape),
            shape=shape,
        )
        self.action_spec = Bounded(-2.0, 2.0, (*shape, 2))
        self.reward_spec = Unbounded((*shape, 1))
        self.rng = torch.Generator().manual_seed(0)
        #: (state, action) of every step, in order
        self.executed: list[tuple[torch.Tensor, torch.Tensor]] = []

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        shape = self.batch_size
        obs = 2 * torch.rand((*shape, 2), generator=self.rng) - 1
        return TensorDict({"observation": obs, "cost": torch.zeros(shape)}, shape)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, action = tensordict["observation"], tensordict["action"]
        self.executed.append((obs.clone(), action.clone()))
        noise = torch.randn(obs.shape, generator=self.rng)
        nxt = 0.9 * obs + 0.2 * action.clamp(-2, 2) + 0.05 * noise
        done = torch.zeros((*self.batch_size, 1), dtype=torch.bool)
        return TensorDict(
            {
                "observation": nxt,
                "cost": (nxt[..., 0] > 0.8).float(),
                "reward": -nxt.norm(dim=-1, keepdim=True),
                "done": done,
                "terminated": done.clone(),
            },
            self.batch_size,
        )

    def _set_seed(self, seed: int | None) -> None:
        self.rng = torch.Generator().manual_seed(0 if seed is None else int(seed))


def make_toy_env(batch_size=(16,), max_steps: int = 4) -> TransformedEnv:
    """A :class:`LinearToyEnv` whose episodes are truncated after ``max_steps`` steps."""
    return TransformedEnv(LinearToyEnv(batch_size), StepCounter(max_steps=max_steps))


def expert_action(obs: torch.Tensor) -> torch.Tensor:
    """The linear expert a = K s."""
    return obs @ K.T


def linear_expert() -> TensorDictModule:
    return TensorDictModule(expert_action, in_keys=["observation"], out_keys=["action"])
