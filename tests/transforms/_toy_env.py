"""A pure-torch batched test env: a 2-D point mass between two walls.

It stands in for a learned-model env (any batch size, ``[]``, ``[2]``, ``[2, 4]``, no gym)
and for Safety-Gymnasium (``cost_dtype=torch.float64`` writes ``cost`` as
``SafetyGymnasiumWrapper`` does: float64, one value per env, 0 on reset).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv

from torchrl_safe.constraints import ParallelBarriers

#: the walls at y = -1 and y = 1; the point must stay strictly between them.
WALLS = ParallelBarriers(low=-1.0, high=1.0, position_index=1)
#: how far one step moves the point at full action.
STEP = 0.25


class PointMassEnv(EnvBase):
    """``observation`` = (x, y); ``action`` in [-1, 1]^2 moves it by ``STEP * action``.

    Reward: minus the distance to ``goal`` = (0, 0.8), near the upper wall. ``cost`` (0/1,
    shape ``[*B]``) is 1 where the next state is outside the walls. It never terminates.
    Reset draws x, y uniformly in [-0.5, 0.5] from the env's generator.
    """

    def __init__(self, batch_size=(), device=None, cost_dtype=torch.float32):
        super().__init__(batch_size=torch.Size(batch_size), device=device)
        shape = self.batch_size
        self.cost_dtype = cost_dtype
        self.observation_spec = Composite(
            observation=Unbounded((*shape, 2), device=self.device),
            cost=Unbounded(shape, dtype=cost_dtype, device=self.device),
            shape=shape,
            device=self.device,
        )
        self.action_spec = Bounded(-1.0, 1.0, (*shape, 2), device=self.device)
        self.reward_spec = Unbounded((*shape, 1), device=self.device)
        self.goal = torch.tensor([0.0, 0.8], device=self.device)
        self.rng = torch.Generator().manual_seed(0)

    def _cost(self, td: TensorDictBase) -> torch.Tensor:
        return (WALLS.distance(td) <= 0).to(self.cost_dtype)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        shape = self.batch_size
        position = torch.rand((*shape, 2), generator=self.rng) - 0.5
        out = TensorDict(
            {"observation": position.to(self.device)}, batch_size=shape, device=self.device
        )
        out.set("cost", torch.zeros(shape, dtype=self.cost_dtype, device=self.device))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        # the tensordict's batch, not the env's: an unlocked (model-like) env takes any batch
        batch = tensordict.batch_size
        position = tensordict["observation"] + STEP * tensordict["action"].clamp(-1.0, 1.0)
        out = TensorDict({"observation": position}, batch_size=batch)
        out.set("cost", self._cost(out))
        out.set("reward", -(position - self.goal).norm(dim=-1, keepdim=True))
        done = torch.zeros((*batch, 1), dtype=torch.bool, device=self.device)
        out.set("done", done)
        out.set("terminated", done.clone())
        return out

    def _set_seed(self, seed: int | None) -> None:
        self.rng = torch.Generator().manual_seed(0 if seed is None else int(seed))


class ImaginedPointMassEnv(PointMassEnv):
    """The point mass as a learned-model env is: not batch-locked, so a planner can step a
    batch of N imagined states through an env whose own batch size is ``[]``."""

    def __new__(cls, *args, **kwargs):
        return super().__new__(cls, *args, _batch_locked=False, **kwargs)


def up_policy(td: TensorDictBase) -> TensorDictBase:
    """Pushes every point up at 0.6 of full action: it crosses y = 1 after a few steps."""
    action = torch.zeros((*td.batch_size, 2), device=td.device)
    action[..., 1] = 0.6
    td.set("action", action)
    return td


def make_point_mass(batch_size=(), cost_dtype=torch.float32) -> PointMassEnv:
    """A seeded :class:`PointMassEnv` (top-level, so batched-env workers can import it)."""
    env = PointMassEnv(batch_size, cost_dtype=cost_dtype)
    env.set_seed(0)
    return env


def transformed(env_fn, transform_fn) -> TransformedEnv:
    """``TransformedEnv(env_fn(), transform_fn())``: a picklable batched-env worker factory."""
    return TransformedEnv(env_fn(), transform_fn())
