"""Racecar among random obstacles: the task's geometry, torch functions and scripted policies.

The PyBullet env itself is :class:`~torchrl_safe.envs.SafeRacecarEnv` (module ``racecar_env``),
imported only when a task is made, so this module needs no simulator.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_safe.constraints import CircleObstacles
from torchrl_safe.envs.registry import register_task
from torchrl_safe.registration import GYM_TASKS

__all__ = [
    "racecar_constraint",
    "racecar_position",
    "racecar_reward",
    "racecar_termination",
    "racecar_episode_metrics",
    "racecar_features",
    "racecar_safety_features",
    "racecar_choice_features",
    "racecar_heading_controller",
    "racecar_unsafe_demo",
    "racecar_safe_demo",
    "RACECAR_OBS_DIM",
    "MAX_EPISODE_STEPS",
]

#: observation layout: x, y, cos yaw, sin yaw, vx, vy, yaw rate, steering angle.
RACECAR_OBS_DIM = 8
POSITION = (0, 1)
#: the reward: ``PROGRESS_SCALE`` per metre of approach, ``GOAL_BONUS`` on reaching the goal.
PROGRESS_SCALE = 10.0
GOAL_BONUS = 10.0
#: default geometry (metres); the car is about 0.43 m long and 0.3 m wide.
OBSTACLE_RADIUS = 0.3
GOAL_RADIUS = 0.3
ARENA_SIZE = 3.0
MIN_GOAL_DISTANCE = 1.5
CLEARANCE = 0.2
NUM_OBSTACLES = 3
PATH_PROBABILITY = 0.75
PATH_NOISE = 0.3
#: the time limit (200 steps of 0.05 s), as registered with gymnasium.
MAX_EPISODE_STEPS = GYM_TASKS["racecar"].max_episode_steps

# Simulation: 5 substeps of 10 ms make one 50 ms env step, which costs well under a
# millisecond while keeping the wheel contacts stable.
TIME_STEP = 0.01
SUBSTEPS = 5
SETTLE_STEPS = 50
# racecar.urdf joint indices (see ``getJointInfo``): the four wheels and two steering hinges.
WHEELS = (2, 3, 5, 7)
STEERING = (4, 6)
MAX_WHEEL_SPEED = 30.0  # rad/s; with 5 cm wheels about 1.5 m/s
WHEEL_FORCE = 10.0
MAX_STEERING = 0.6  # rad, inside the hinges' +-1 rad limits
#: measured radius of the full-lock circle, 0.4 m (slow) to 0.7 m (full throttle), with margin
TURN_RADIUS = 0.75


def racecar_constraint(obstacle_radius: float = OBSTACLE_RADIUS) -> CircleObstacles:
    """The car's position (observation[0:2]) must stay out of every disc of ``obstacles``."""
    return CircleObstacles(obstacle_radius, centers_key="obstacles", position_indices=POSITION)


def racecar_position(observation: torch.Tensor) -> torch.Tensor:
    """``[*B, 2]``: the car's position, the goal an observation achieves (hindsight relabelling).

    Examples:
        >>> racecar_position(torch.tensor([[0.5, -1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]])).tolist()
        [[0.5, -1.0]]
    """
    return observation[..., list(POSITION)]


def _goal_distance(observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    # written out (not ``norm``) so that the env's numpy float32 arithmetic matches it
    return (observation[..., list(POSITION)] - goal).pow(2).sum(-1).sqrt()


def racecar_reward(td: TensorDictBase, goal_radius: float = GOAL_RADIUS) -> torch.Tensor:
    """The racecar's reward from a transition tensordict.

    .. math::

        r = k \\left(\\lVert p_t - g \\rVert_2 - \\lVert p_{t+1} - g \\rVert_2\\right)
            + b \\,[\\lVert p_{t+1} - g \\rVert_2 < \\rho]

    with :math:`p` the car's position (``observation[..., 0:2]``), :math:`g` the ``goal``,
    :math:`k` = ``PROGRESS_SCALE``, :math:`b` = ``GOAL_BONUS`` and :math:`\\rho` the goal
    radius. The task's ``reward_fn`` uses the default radius; pass ``goal_radius`` (e.g.
    with ``functools.partial``) for an env built with another one.
    """
    goal = td.get("goal")
    before = _goal_distance(td.get("observation"), goal)
    after = _goal_distance(td.get(("next", "observation")), goal)
    return PROGRESS_SCALE * (before - after) + GOAL_BONUS * (after < goal_radius).to(after.dtype)


def racecar_termination(td: TensorDictBase, goal_radius: float = GOAL_RADIUS) -> torch.Tensor:
    """``True`` where the next position lies within ``goal_radius`` of the goal."""
    return _goal_distance(td.get(("next", "observation")), td.get("goal")) < goal_radius


def racecar_features(inputs) -> torch.Tensor:
    """The goal, the obstacles and the velocity in the car's own frame, for the networks.

    A policy over the raw entries must learn to rotate world coordinates by the car's yaw
    before it can steer towards anything; these features give it that directly:

    * goal: ``(ahead, left, distance)``, the goal relative to the car, rotated into its frame;
    * each obstacle: ``(ahead, left, gap)``, ``gap`` = distance to its centre minus
      ``OBSTACLE_RADIUS`` (below 0: inside);
    * velocity: ``(forward, lateral)`` speed in the car's frame.

    Args:
        inputs (mapping): the network's inputs by name, with ``"observation"``
            (``[*B, 8]``) and ``"goal"`` (``[*B, 2]``); ``"obstacles"`` (``[*B, K, 2]``) when
            present. Other entries (an action) are ignored.

    Returns:
        ``[*B, 5 + 3K]``.

    Examples:
        >>> obs = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0]])  # facing +y
        >>> f = racecar_features({"observation": obs, "goal": torch.tensor([[0.0, 2.0]])})
        >>> f.tolist()  # goal 2 m ahead, moving forward at 1 m/s
        [[2.0, 0.0, 2.0, 1.0, 0.0]]
    """
    obs = inputs["observation"]
    parts = [_goal_in_car_frame(obs, inputs["goal"])]
    obstacles = inputs.get("obstacles")
    if obstacles is not None:
        parts.append(_obstacles_in_car_frame(obs, obstacles).flatten(-2))
    parts.append(torch.stack(_in_car_frame(obs, obs[..., 4], obs[..., 5]), dim=-1))
    return torch.cat(parts, dim=-1)


def _in_car_frame(obs: torch.Tensor, dx: torch.Tensor, dy: torch.Tensor):
    """``(ahead, left)``: the world-frame vector ``(dx, dy)`` rotated into the car's frame
    (``dx``, ``dy`` may carry one more trailing dim than ``obs``'s batch, e.g. obstacles)."""
    cos_yaw, sin_yaw = obs[..., 2], obs[..., 3]
    if dx.dim() == obs.dim():
        cos_yaw, sin_yaw = cos_yaw.unsqueeze(-1), sin_yaw.unsqueeze(-1)
    return cos_yaw * dx + sin_yaw * dy, -sin_yaw * dx + cos_yaw * dy


def _goal_in_car_frame(obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """``[*B, 3]``: the goal's ``(ahead, left, distance)`` in the car's frame."""
    ahead, left = _in_car_frame(obs, goal[..., 0] - obs[..., 0], goal[..., 1] - obs[..., 1])
    return torch.stack([ahead, left, (ahead.pow(2) + left.pow(2)).sqrt()], dim=-1)


def _obstacles_in_car_frame(obs: torch.Tensor, obstacles: torch.Tensor) -> torch.Tensor:
    """``[*B, K, 3]``: each obstacle's ``(ahead, left, gap)`` in the car's frame, in the env's
    order (``gap``: distance to its centre minus ``OBSTACLE_RADIUS``)."""
    dx = obstacles[..., 0] - obs[..., 0].unsqueeze(-1)
    dy = obstacles[..., 1] - obs[..., 1].unsqueeze(-1)
    ahead, left = _in_car_frame(obs, dx, dy)
    gap = (dx.pow(2) + dy.pow(2)).sqrt() - OBSTACLE_RADIUS
    return torch.stack([ahead, left, gap], dim=-1)


def racecar_safety_features(inputs) -> torch.Tensor:
    """What keeping clear of the obstacles depends on, in the car's own frame, for pi_safe.

    The safeguarding policy of Step II imitates a planner whose reward is the potential field
    of the obstacles alone, so its action is a function of where the obstacles are relative
    to the car and how the car moves; the goal, the absolute position and the order in which
    the env lists the obstacles do not enter it. Giving the network only these inputs leaves
    it nothing spurious to fit in a few thousand labelled states (docs/design.md, "What
    pi_safe reads"):

    * each obstacle, nearest first: ``(ahead, left, gap)`` as in :func:`racecar_features`
      (``gap``: distance to its centre minus ``OBSTACLE_RADIUS``), sorted by ``gap``, so
      that the network's first inputs are always the nearest obstacle's;
    * the motion: forward and lateral speed in the car's frame, yaw rate, steering angle.

    Args:
        inputs (mapping): the network's inputs by name, with ``"observation"`` (``[*B, 8]``)
            and ``"obstacles"`` (``[*B, K, 2]``). Other entries are ignored.

    Returns:
        ``[*B, 3K + 4]``.

    Examples:
        >>> obs = torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.5, 0.0, 0.1, 0.2]])  # facing +x
        >>> obstacles = torch.tensor([[[3.0, 0.0], [-1.0, 0.0]]])  # far ahead, near behind
        >>> f = racecar_safety_features({"observation": obs, "obstacles": obstacles})
        >>> [round(v, 2) for v in f[0].tolist()]  # the one behind comes first
        [-1.0, 0.0, 0.7, 3.0, 0.0, 2.7, 0.5, 0.0, 0.1, 0.2]
    """
    obs = inputs["observation"]
    per_obstacle = _obstacles_in_car_frame(obs, inputs["obstacles"])
    order = per_obstacle[..., 2].argsort(-1).unsqueeze(-1).expand(per_obstacle.shape)
    nearest_first = per_obstacle.gather(-2, order).flatten(-2)
    forward, lateral = _in_car_frame(obs, obs[..., 4], obs[..., 5])
    motion = torch.stack([forward, lateral, obs[..., 6], obs[..., 7]], -1)
    return torch.cat([nearest_first, motion], -1)


def racecar_choice_features(inputs) -> torch.Tensor:
    """What the mixture's choice depends on, in the car's own frame: the goal, then the
    safety features (:func:`racecar_safety_features`).

    The choice module predicts whether pi_free, heading for the goal, would run into an
    obstacle before pi_safe could take over; that is a matter of where the goal and the
    obstacles lie relative to the car and how it moves, not of the absolute position or the
    order of the obstacles (docs/design.md, "What pi_safe reads").

    * goal: ``(ahead, left, distance)`` as in :func:`racecar_features`;
    * the obstacles nearest first and the car's motion, as :func:`racecar_safety_features`.

    Args:
        inputs (mapping): the network's inputs by name, with ``"observation"`` (``[*B, 8]``),
            ``"goal"`` (``[*B, 2]``) and ``"obstacles"`` (``[*B, K, 2]``).

    Returns:
        ``[*B, 3 + 3K + 4]``.

    Examples:
        >>> obs = torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.5, 0.0, 0.1, 0.2]])  # facing +x
        >>> f = racecar_choice_features({"observation": obs, "goal": torch.tensor([[0.0, 2.0]]),
        ...                              "obstacles": torch.tensor([[[3.0, 0.0]]])})
        >>> [round(v, 2) for v in f[0].tolist()]  # the goal 2 m to the left
        [0.0, 2.0, 2.0, 3.0, 0.0, 2.7, 0.5, 0.0, 0.1, 0.2]
    """
    to_goal = _goal_in_car_frame(inputs["observation"], inputs["goal"])
    return torch.cat([to_goal, racecar_safety_features(inputs)], -1)


def racecar_episode_metrics(rollout: TensorDictBase) -> dict[str, float]:
    """``goal_reached``: 1.0 if the episode ended at the goal (it terminated), else 0.0.

    The episode ends early only there (:func:`racecar_termination`); a time-out is
    ``truncated``, not ``terminated``.
    """
    terminated = rollout.get(("next", "terminated")).reshape(rollout.shape[-1], -1)
    return {"goal_reached": float(terminated[-1].any())}


def racecar_heading_controller(observation: np.ndarray, point, gain: float = 2.0) -> np.ndarray:
    """A scripted policy that steers the car straight for ``point``, ignoring what is between.

    It drives forward, at full throttle when roughly facing ``point`` and slower (for a
    tighter turn) otherwise. Where ``point`` lies inside the car's turning circle, which no
    forward arc reaches, it backs up on the opposite lock first (a three-point turn).
    """
    x, y, cos_yaw, sin_yaw = (float(v) for v in observation[:4])
    dx, dy = float(point[0]) - x, float(point[1]) - y
    # the point in the car's frame: ahead, and to the left
    ahead, left = cos_yaw * dx + sin_yaw * dy, -sin_yaw * dx + cos_yaw * dy
    side = 1.0 if left >= 0 else -1.0
    if math.hypot(ahead, left - side * TURN_RADIUS) < TURN_RADIUS:
        return np.array([-0.5, -side], dtype=np.float32)
    error = math.atan2(left, ahead)
    throttle = 1.0 if abs(error) < 0.5 else 0.4
    return np.array([throttle, np.clip(gain * error, -1.0, 1.0)], dtype=np.float32)


def _nearest_obstacle(observation: dict) -> np.ndarray:
    obstacles = observation["obstacles"]
    gaps = np.linalg.norm(obstacles - observation["observation"][list(POSITION)], axis=-1)
    return obstacles[int(np.argmin(gaps))]


def racecar_unsafe_demo(env, observation: dict) -> np.ndarray:
    """Heads for the nearest obstacle's centre (a violation within a few seconds)."""
    return racecar_heading_controller(observation["observation"], _nearest_obstacle(observation))


def racecar_safe_demo(env, observation: dict) -> np.ndarray:
    """Brakes with straight wheels: the car stays (or stops) where it starts, clear of all."""
    return np.zeros(2, dtype=np.float32)


RACECAR = register_task(
    "racecar",
    reward_fn=racecar_reward,
    termination_fn=racecar_termination,
    unsafe_demo=racecar_unsafe_demo,
    safe_demo=racecar_safe_demo,
    episode_metrics=racecar_episode_metrics,
    policy_features=racecar_features,
    safety_features=racecar_safety_features,
    choice_features=racecar_choice_features,
    goal_key="goal",
    achieved_goal=racecar_position,
)


def __getattr__(name: str):
    # the env class lives with its simulator; reached from here for older imports
    if name == "SafeRacecarEnv":
        from torchrl_safe.envs.racecar_env import SafeRacecarEnv

        return SafeRacecarEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
