"""A point mass that must reach a goal behind a wall, and its exact dynamics as a model.

The real env is a small pure-torch TorchRL env; :class:`PointMassModel` offers the
``predict`` interface of :class:`~torchrl_safe.models.DynamicsModel` with the true dynamics,
so that a planner's safety can be tested apart from model error. :class:`PointMassModelEnv`
is the same dynamics as a plain TorchRL ``ModelBasedEnvBase`` (not a ``LearnedModelEnv``):
planners must fall back to ``env.step`` on it.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.model_based import ModelBasedEnvBase

from torchrl_safe.constraints import BoxObstacle

DT = 0.1
DAMPING = 0.2
START = (0.0, 0.0)
GOAL = (2.0, 0.0)
#: a wall across the straight path from START to GOAL
WALL = BoxObstacle(center=[1.0, 0.0], half_extents=[0.1, 0.5])
#: a wider wall: getting round it takes a detour of more than a metre sideways, which
#: white-noise action sequences rarely make within a horizon (they average out)
WIDE_WALL = BoxObstacle(center=[1.0, 0.0], half_extents=[0.1, 1.2])


def point_mass_step(observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Semi-implicit Euler of a damped point mass: obs = (x, y, vx, vy), action = force."""
    position, velocity = observation[..., :2], observation[..., 2:]
    velocity = (1 - DAMPING * DT) * velocity + DT * action.clamp(-1, 1) * 4.0
    return torch.cat([position + DT * velocity, velocity], dim=-1)


def point_mass_reward(td: TensorDictBase) -> torch.Tensor:
    position = td.get(("next", "observation"))[..., :2]
    return -(position - td.get("goal")).norm(dim=-1)


def point_mass_termination(td: TensorDictBase) -> torch.Tensor:
    obs = td.get(("next", "observation"))
    return torch.zeros(obs.shape[:-1], dtype=torch.bool, device=obs.device)


class PointMassEnv(EnvBase):
    """The real task: start at START with small noise, goal at ``goal``, never terminates."""

    def __init__(self, seed: int = 0, goal=GOAL):
        super().__init__(batch_size=torch.Size([]))
        self.goal = torch.tensor(goal)
        self.observation_spec = Composite(
            observation=Unbounded((4,)), goal=Unbounded((2,)), shape=()
        )
        self.action_spec = Bounded(-1.0, 1.0, (2,))
        self.reward_spec = Unbounded((1,))
        self.rng = torch.Generator().manual_seed(seed)

    def _reset(self, tensordict=None, **kwargs):
        noise = 0.05 * (torch.rand(2, generator=self.rng) - 0.5)
        obs = torch.cat([torch.tensor(START) + noise, torch.zeros(2)])
        return TensorDict(
            {
                "observation": obs,
                "goal": self.goal.clone(),
                "done": torch.zeros(1, dtype=bool),
                "terminated": torch.zeros(1, dtype=bool),
            },
            [],
        )

    def _step(self, td):
        next_obs = point_mass_step(td["observation"], td["action"])
        transition = td.select("observation", "goal", "action")
        transition["next"] = TensorDict({"observation": next_obs}, [])
        return TensorDict(
            {
                "observation": next_obs,
                "goal": td["goal"],
                "reward": point_mass_reward(transition).reshape(1),
                "done": torch.zeros(1, dtype=bool),
                "terminated": torch.zeros(1, dtype=bool),
            },
            [],
        )

    def _set_seed(self, seed):
        self.rng.manual_seed(seed)


class PointMassModel(torch.nn.Module):
    """The exact dynamics behind the ``DynamicsModel.predict`` interface."""

    ensemble_size = 1

    def predict(self, observation, action, member=None, member_mode=None):
        return point_mass_step(observation, action), None


def greedy_action(td: TensorDictBase) -> torch.Tensor:
    """Heads straight for the goal (a damped proportional controller)."""
    obs = td["observation"]
    return (2.0 * (td["goal"] - obs[..., :2]) - 1.0 * obs[..., 2:]).clamp(-1, 1)


class PointMassModelEnv(ModelBasedEnvBase):
    """The exact dynamics as a batch-unlocked TorchRL model env without a batched hook."""

    def __init__(self):
        super().__init__(PointMassModel(), batch_size=torch.Size([]))
        self.observation_spec = Composite(
            observation=Unbounded((4,)), goal=Unbounded((2,)), shape=()
        )
        self.state_spec = self.observation_spec.clone()
        self.action_spec = Bounded(-1.0, 1.0, (2,))
        self.reward_spec = Unbounded((1,))

    def _step(self, td):
        batch = td.batch_size
        next_obs = point_mass_step(td["observation"], td["action"])
        transition = td.select("observation", "goal", "action")
        transition["next"] = TensorDict({"observation": next_obs}, batch)
        done = torch.zeros(*batch, 1, dtype=torch.bool)
        return TensorDict(
            {
                "observation": next_obs,
                "goal": td["goal"],
                "reward": point_mass_reward(transition).reshape(*batch, 1),
                "done": done,
                "terminated": done.clone(),
            },
            batch,
        )

    def _reset(self, td=None, **kwargs):
        state = td.select("observation", "goal").clone()
        done = torch.zeros(*td.batch_size, 1, dtype=torch.bool)
        return state.update({"done": done, "terminated": done.clone()})
