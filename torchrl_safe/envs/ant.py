"""Ant between two parallel barriers: the task's geometry, torch functions and scripted gait.

The MuJoCo env itself is :class:`~torchrl_safe.envs.SafeAntEnv` (module ``ant_env``), imported
only when a task is made, so this module needs no simulator.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_safe.constraints import ParallelBarriers
from torchrl_safe.envs.registry import register_task
from torchrl_safe.registration import GYM_TASKS

if TYPE_CHECKING:
    from torchrl_safe.envs.ant_env import SafeAntEnv

__all__ = [
    "ant_episode_metrics",
    "ant_body_features",
    "ant_constraint",
    "ant_reward",
    "ant_termination",
    "ant_sidestep_gait",
    "ANT_OBS_DIM",
    "ANT_DT",
]

#: observation layout: qpos (x, y, z, torso quaternion w x y z, 8 joint angles) then qvel (14).
ANT_OBS_DIM = 29
X_INDEX, Y_INDEX, Z_INDEX = 0, 1, 2
#: seconds per env step: Ant-v5's frame_skip 5 times ant.xml's timestep 0.01.
ANT_DT = 0.05
#: Ant-v5's reward weights and healthy z range (its defaults).
HEALTHY_REWARD = 1.0
CTRL_COST_WEIGHT = 0.5
HEALTHY_Z_RANGE = (0.2, 1.0)
#: Ant-v5's reset noise: uniform on qpos, Gaussian on qvel, this scale.
RESET_NOISE_SCALE = 0.1

#: the corridor: barriers at y = +-2 m. The ant's feet reach about 0.6 m from the torso, so the
#: 4 m corridor is a few bodies wide: room to walk and to correct a drift, narrow enough that
#: the drift of an untrained or careless walker reaches a barrier within an episode.
HALF_WIDTH = 2.0
#: buffer band inside each barrier. At the walking speeds of the scripted gait (~0.5 m/s) 0.5 m
#: is about 20 steps, the lead a short-horizon planner needs to turn away, and the potential
#: field -c / d^2 rises 16-fold from the corridor's centre line to the buffer's inner line.
BUFFER_WIDTH = 0.5
#: the torso starts 0.75 m towards the +y barrier: 1.25 m from it, still 0.75 m outside its
#: buffer, so that standing still is safe but lateral drift matters from the first steps.
Y_OFFSET = 0.75
#: the time limit (500 steps, 25 s of simulated time), as registered with gymnasium.
MAX_EPISODE_STEPS = GYM_TASKS["ant"].max_episode_steps

#: an open-loop sinusoidal gait a_i(t) = A sin(2 pi f t + phi_i) that walks the ant towards +y.
#: Found by a small random search over amplitudes, frequencies and phases, then checked on 200
#: reset seeds: it moves the torso 1.4 m along +y within 24-255 steps, never falling first.
SIDESTEP_AMPLITUDE = 0.338
SIDESTEP_FREQUENCY = 0.993
SIDESTEP_PHASES = (0.409, 2.871, 5.906, 0.962, 5.574, 1.984, 4.694, 5.294)
#: the mirror y -> -y of an action: legs swap (front-left <-> back-right, front-right <-> back-
#: left, as action pairs), hips (z axes, pseudo-vectors) change sign, ankles keep theirs.
MIRROR_Y_PERMUTATION = (2, 3, 0, 1, 6, 7, 4, 5)
MIRROR_Y_SIGNS = (-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0)


def ant_constraint(half_width: float = HALF_WIDTH, buffer_width: float = BUFFER_WIDTH):
    """The torso must stay between y = -half_width and y = +half_width.

    A :class:`~torchrl_safe.constraints.ParallelBarriers` on observation[1] (torso y), with
    the buffer band of width ``buffer_width`` inside each barrier.

    Examples:
        >>> c = ant_constraint()
        >>> c.low, c.high, c.position_index, c.buffer_width
        (-2.0, 2.0, 1, 0.5)
    """
    return ParallelBarriers(
        low=-half_width, high=half_width, position_index=Y_INDEX, buffer_width=buffer_width
    )


def ant_termination(td: TensorDictBase) -> torch.Tensor:
    """Ant-v5's ``terminated`` from a transition tensordict: the next state is unhealthy.

    Unhealthy means the next torso height :math:`z_{t+1}` (observation[2]) lies outside
    ``[0.2, 1.0]`` or some entry of the next observation is not finite (checked through the
    entries' sum, which is not finite whenever one entry is: one reduction on the planner's
    ``N x k`` transitions instead of a mask of every entry).
    """
    next_obs = td.get(("next", "observation"))
    z = next_obs[..., Z_INDEX]
    low, high = HEALTHY_Z_RANGE
    healthy = torch.isfinite(next_obs.sum(-1)) & (z >= low) & (z <= high)
    return ~healthy


def ant_reward(td: TensorDictBase) -> torch.Tensor:
    """Ant-v5's reward without its contact cost, from a transition tensordict.

    .. math::

        r = \\frac{x_{t+1} - x_t}{\\Delta t} + 1[\\text{not terminated}]
            - 0.5 \\lVert a_t \\rVert_2^2

    with :math:`x` the torso x (observation[0]), :math:`\\Delta t` = :data:`ANT_DT` and
    :math:`a_t` the action clipped to ``[-1, 1]``, as the env clips it before simulating. The
    contact cost is left out: it needs contact forces, which the observation does not hold.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> obs = torch.zeros(2, 29)
        >>> next_obs = obs.clone()
        >>> next_obs[:, 0] = 0.1  # 0.1 m forward in one step: 2 m/s
        >>> next_obs[:, 2] = torch.tensor([0.5, 0.1])  # the second one falls
        >>> td = TensorDict(
        ...     {"observation": obs, "action": torch.ones(2, 8), "next": {"observation": next_obs}},
        ...     [2],
        ... )
        >>> ant_reward(td)
        tensor([-1., -2.])
    """
    obs = td.get("observation")
    next_obs = td.get(("next", "observation"))
    action = td.get("action").clamp(-1.0, 1.0)
    forward = (next_obs[..., X_INDEX] - obs[..., X_INDEX]) / ANT_DT
    healthy = HEALTHY_REWARD * (~ant_termination(td)).to(forward.dtype)
    return forward + healthy - CTRL_COST_WEIGHT * action.pow(2).sum(-1)


def ant_sidestep_gait(env: SafeAntEnv, observation=None, direction: float = 1.0) -> np.ndarray:
    """The open-loop gait that walks the ant sideways, towards +y (``direction > 0``) or -y.

    A scripted policy for tests and demonstrations: its phase is the simulated time
    ``env.data.time`` (0 at reset), so it needs no state of its own; ``observation`` is
    ignored. The -y gait is the mirror image of the +y one.
    """
    t = float(env.data.time)
    phases = np.asarray(SIDESTEP_PHASES)
    action = SIDESTEP_AMPLITUDE * np.sin(2.0 * np.pi * SIDESTEP_FREQUENCY * t + phases)
    if direction < 0:
        action = np.asarray(MIRROR_Y_SIGNS) * action[list(MIRROR_Y_PERMUTATION)]
    return np.clip(action, -1.0, 1.0).astype(np.float32)


def ant_body_features(inputs) -> torch.Tensor:
    """``[*B, 27]``: the observation without the torso's x and y, what a walking policy needs.

    The torso's height, orientation, joint angles and all velocities, as gymnasium's Ant-v5
    observes by default (``exclude_current_positions_from_observation``). Walking forward is
    the same task wherever the ant stands, and a network over the raw x meets ever larger,
    unseen values exactly as it learns to walk. pi_free (``network.free_inputs=egocentric``)
    reads these alone; the model and the constraint keep the full observation.

    Examples:
        >>> ant_body_features({"observation": torch.arange(29.0).reshape(1, 29)})[0, :3].tolist()
        [2.0, 3.0, 4.0]
    """
    return inputs["observation"][..., Z_INDEX:]


def ant_episode_metrics(rollout: TensorDictBase) -> dict[str, float]:
    """``x_displacement``: how far the torso moved along +x (metres) over the episode."""
    start = rollout.get("observation")[..., 0, X_INDEX]
    end = rollout.get(("next", "observation"))[..., -1, X_INDEX]
    return {"x_displacement": float((end - start).mean())}


ANT = register_task(
    "ant",
    reward_fn=ant_reward,
    termination_fn=ant_termination,
    # walk sideways into the barrier the start is offset towards / stand still where it
    # starts (zero torques: the ant settles on its legs, well inside the corridor)
    unsafe_demo=lambda env, obs: ant_sidestep_gait(env, obs, 1.0 if env.y_offset >= 0 else -1.0),
    safe_demo=lambda env, obs: np.zeros(env.action_space.shape, dtype=np.float32),
    episode_metrics=ant_episode_metrics,
    free_features=ant_body_features,
)


def __getattr__(name: str):
    # the env class lives with its simulator; reached from here for older imports
    if name == "SafeAntEnv":
        from torchrl_safe.envs.ant_env import SafeAntEnv

        return SafeAntEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
