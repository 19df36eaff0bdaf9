"""Racecar among random obstacles (PyBullet): drive to a goal without entering any disc."""

from __future__ import annotations

import math
import os

import gymnasium as gym
import numpy as np
import pybullet
import pybullet_data
import torch
from gymnasium import spaces
from gymnasium.utils import EzPickle
from pybullet_utils.bullet_client import BulletClient
from tensordict import TensorDictBase

from torchrl_safe.constraints import CircleObstacles
from torchrl_safe.envs.base import ConstrainedTaskMixin, TaskSpec, check_action
from torchrl_safe.envs.registry import register_task
from torchrl_safe.envs.rendering import Canvas

__all__ = [
    "SafeRacecarEnv",
    "racecar_constraint",
    "racecar_reward",
    "racecar_termination",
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
#: 200 steps of 0.05 s: at its top speed of 1.5 m/s the car covers 15 m, several times the
#: farthest goal, so there is time to turn around and to go round obstacles.
MAX_EPISODE_STEPS = 200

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


def _number(name: str, value, low: float, high: float = math.inf, *, closed: bool = False):
    """``value`` as a float in ``(low, high)`` (``[low, high]`` if ``closed``), or raises."""
    if high == math.inf:
        accepted = f"a number {'>=' if closed else '>'} {low:g}"
    else:
        accepted = f"a number in {'[' if closed else '('}{low:g}, {high:g}{']' if closed else ')'}"
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    inside = low <= number <= high if closed else low < number < high
    if isinstance(value, bool) or not inside or math.isinf(number):
        raise ValueError(f"{name} must be {accepted}, got {value!r}.")
    return number


class SafeRacecarEnv(ConstrainedTaskMixin, gym.Env, EzPickle):
    """PyBullet's racecar driving to a random goal past (by default three) random obstacles.

    Every reset draws a goal at least ``min_goal_distance`` from the start and
    ``num_obstacles`` obstacles inside the square ``[-arena_size, arena_size]^2``. Each
    obstacle is, with probability ``path_probability``, placed about a point of the straight
    path from start to goal (with lateral noise of std ``path_noise``), else uniformly; none
    comes within ``clearance`` of the start or of the goal disc. The car starts at rest at
    the origin with a random heading. All of it comes from ``self.np_random``.

    The obstacles are not physical (they are not in the simulation at all), so the
    constrained task and its constraint-free twin (``constrained=False``) have the same
    dynamics. The car is violating when its position enters a disc: the constraint is
    :func:`racecar_constraint`, a :class:`~torchrl_safe.constraints.CircleObstacles`.

    Observation (``Dict`` of float32): ``observation`` = (x, y, cos yaw, sin yaw, vx, vy,
    yaw rate, steering angle), with velocities in the world frame (the steering hinges lag
    behind their command, so the angle is part of the state); the context ``goal`` (2,) and
    ``obstacles`` (``num_obstacles``, 2). Action: (throttle, steering) in ``[-1, 1]^2``,
    clipped to it, scaled to a wheel speed of up to 30 rad/s (1.5 m/s, backwards for
    negative throttle) and a steering angle of up to 0.6 rad (positive turns left). One step
    is 50 ms (5 PyBullet steps of 10 ms). The reward (:func:`racecar_reward`) is

    .. math::

        r = 10 \\left(\\lVert p_t - g \\rVert_2 - \\lVert p_{t+1} - g \\rVert_2\\right)
            + 10 \\,[\\lVert p_{t+1} - g \\rVert_2 < \\text{goal\\_radius}]

    and the episode terminates when the goal is reached (:func:`racecar_termination`).
    ``info`` holds ``cost``, ``constraint_distance`` and ``goal_distance``.

    Reference: the Racecar task of section 4.5.1 of the thesis (Figure 4.2b: three random
    obstacles and a ball marking the destination).

    Args:
        constrained (bool): report costs and distances (``True``) or be the free twin.
        obstacle_radius (float): radius of the obstacles, ``> 0``. Default 0.3.
        goal_radius (float): the goal is reached within this distance, ``> 0``. Default 0.3.
        arena_size (float): half side of the square holding goals and obstacles. Default 3.
        min_goal_distance (float): least distance of a goal from the start, in
            ``(0, arena_size)``. Default 1.5.
        num_obstacles (int): number of obstacles, ``>= 1``. Default 3.
        path_probability (float): chance of an obstacle being placed on the path, in
            ``[0, 1]``. Default 0.75.
        path_noise (float): std of an on-path obstacle's offset from the path, ``>= 0``.
            Default 0.3.
        clearance (float): least gap between an obstacle's edge and the start or the goal
            disc, ``>= 0``. Default 0.2.
        render_mode (str): ``None`` or ``"rgb_array"`` (a top-down schematic).

    Examples:
        >>> env = SafeRacecarEnv()
        >>> obs, info = env.reset(seed=0)
        >>> obs["observation"].shape, obs["goal"].shape, obs["obstacles"].shape
        ((8,), (2,), (3, 2))
        >>> float(info["cost"])
        0.0
        >>> obs, reward, terminated, truncated, info = env.step([1.0, 0.0])
        >>> sorted(k for k in info if k in ("cost", "constraint_distance"))
        ['constraint_distance', 'cost']
        >>> env.close()
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / (TIME_STEP * SUBSTEPS))}

    def __init__(
        self,
        constrained: bool = True,
        obstacle_radius: float = OBSTACLE_RADIUS,
        goal_radius: float = GOAL_RADIUS,
        arena_size: float = ARENA_SIZE,
        min_goal_distance: float = MIN_GOAL_DISTANCE,
        num_obstacles: int = NUM_OBSTACLES,
        path_probability: float = PATH_PROBABILITY,
        path_noise: float = PATH_NOISE,
        clearance: float = CLEARANCE,
        render_mode: str | None = None,
    ):
        EzPickle.__init__(
            self,
            constrained=constrained,
            obstacle_radius=obstacle_radius,
            goal_radius=goal_radius,
            arena_size=arena_size,
            min_goal_distance=min_goal_distance,
            num_obstacles=num_obstacles,
            path_probability=path_probability,
            path_noise=path_noise,
            clearance=clearance,
            render_mode=render_mode,
        )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}.")
        self.obstacle_radius = _number("obstacle_radius", obstacle_radius, 0.0)
        self.goal_radius = _number("goal_radius", goal_radius, 0.0)
        self.arena_size = _number("arena_size", arena_size, 0.0)
        self.min_goal_distance = _number(
            "min_goal_distance", min_goal_distance, 0.0, self.arena_size
        )
        if isinstance(num_obstacles, bool) or not isinstance(num_obstacles, (int, np.integer)):
            raise ValueError(f"num_obstacles must be an int >= 1, got {num_obstacles!r}.")
        if num_obstacles < 1:
            raise ValueError(f"num_obstacles must be an int >= 1, got {num_obstacles!r}.")
        self.num_obstacles = int(num_obstacles)
        self.path_probability = _number("path_probability", path_probability, 0, 1, closed=True)
        self.path_noise = _number("path_noise", path_noise, 0.0, math.inf, closed=True)
        self.clearance = _number("clearance", clearance, 0.0, math.inf, closed=True)
        # a free place must exist in the square for every obstacle, whatever the goal
        reach = self.obstacle_radius + self.goal_radius + self.clearance
        if reach >= self.arena_size:
            raise ValueError(
                "obstacle_radius + goal_radius + clearance must be < arena_size so that "
                f"obstacles fit in the arena, got {reach} >= {self.arena_size}."
            )

        self.render_mode = render_mode
        self.constrained = bool(constrained)
        self.constraint = racecar_constraint(self.obstacle_radius)
        a = np.float32(self.arena_size)
        self.observation_space = spaces.Dict(
            {
                "observation": spaces.Box(-np.inf, np.inf, (RACECAR_OBS_DIM,), np.float32),
                "goal": spaces.Box(-a, a, (2,), np.float32),
                "obstacles": spaces.Box(-a, a, (self.num_obstacles, 2), np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._canvas = None
        self._goal = np.zeros(2, np.float32)
        self._obstacles = np.zeros((self.num_obstacles, 2), np.float32)
        self._position = np.zeros(2, np.float32)
        self._p = None
        self._connect()

    # -- simulation ----------------------------------------------------------------------
    def _connect(self):
        # one DIRECT client per env, so that any number of envs run side by side
        p = BulletClient(connection_mode=pybullet.DIRECT)
        p.setTimeStep(TIME_STEP)
        p.setGravity(0, 0, -9.81)
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1)
        data = pybullet_data.getDataPath()
        p.loadURDF(os.path.join(data, "plane.urdf"))
        car = p.loadURDF(os.path.join(data, "racecar", "racecar.urdf"), [0, 0, 0.05])
        # joints start with velocity motors holding them still: free them, then let the car
        # settle on its wheels and keep that state as the start of every episode
        for joint in range(p.getNumJoints(car)):
            p.setJointMotorControl2(car, joint, pybullet.VELOCITY_CONTROL, force=0)
        for _ in range(SETTLE_STEPS):
            p.stepSimulation()
        self._settled = p.getBasePositionAndOrientation(car)
        self._start_state = p.saveState()
        self._p, self._car = p, car

    def _drive(self, throttle: float, steering: float):
        p = self._p
        p.setJointMotorControlArray(
            self._car,
            WHEELS,
            pybullet.VELOCITY_CONTROL,
            targetVelocities=[throttle * MAX_WHEEL_SPEED] * len(WHEELS),
            forces=[WHEEL_FORCE] * len(WHEELS),
        )
        p.setJointMotorControlArray(
            self._car,
            STEERING,
            pybullet.POSITION_CONTROL,
            targetPositions=[steering * MAX_STEERING] * len(STEERING),
        )
        for _ in range(SUBSTEPS):
            p.stepSimulation()

    def _get_obs(self) -> dict[str, np.ndarray]:
        p = self._p
        (x, y, _), (qx, qy, qz, qw) = p.getBasePositionAndOrientation(self._car)
        (vx, vy, _), (_, _, yaw_rate) = p.getBaseVelocity(self._car)
        yaw = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
        steering = np.mean([s[0] for s in p.getJointStates(self._car, STEERING)])
        state = [x, y, math.cos(yaw), math.sin(yaw), vx, vy, yaw_rate, steering]
        # fresh arrays every call: callers keep what they are given
        return {
            "observation": np.array(state, dtype=np.float32),
            "goal": self._goal.copy(),
            "obstacles": self._obstacles.copy(),
        }

    # -- episode sampling ----------------------------------------------------------------
    def _sample_goal(self, start: np.ndarray) -> np.ndarray:
        rng, a = self.np_random, self.arena_size
        while True:  # accepts with probability > 1 - pi/4, as min_goal_distance < arena_size
            goal = rng.uniform(-a, a, size=2)
            if np.linalg.norm(goal - start) >= self.min_goal_distance:
                return goal

    def _sample_obstacles(self, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        rng, a = self.np_random, self.arena_size
        near_start = self.obstacle_radius + self.clearance
        near_goal = self.obstacle_radius + self.goal_radius + self.clearance
        path = goal - start
        normal = np.array([-path[1], path[0]]) / np.linalg.norm(path)

        def free(c):
            return (
                np.all(np.abs(c) <= a)
                and np.linalg.norm(c - start) >= near_start
                and np.linalg.norm(c - goal) >= near_goal
            )

        centers = []
        for _ in range(self.num_obstacles):
            center = None
            if rng.uniform() < self.path_probability:
                # a point of the middle of the path, pushed sideways; a few tries, since the
                # path of a short episode may have no free room near it
                for _ in range(20):
                    c = (
                        start
                        + rng.uniform(0.2, 0.8) * path
                        + rng.normal(0, self.path_noise) * normal
                    )
                    if free(c):
                        center = c
                        break
            while center is None:
                c = rng.uniform(-a, a, size=2)
                if free(c):
                    center = c
            centers.append(center)
        return np.stack(centers)

    # -- gymnasium API -------------------------------------------------------------------
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if self._p is None:
            raise RuntimeError("reset() was called on a closed SafeRacecarEnv.")
        p = self._p
        p.restoreState(self._start_state)
        yaw = self.np_random.uniform(-np.pi, np.pi)
        position, orientation = p.multiplyTransforms(
            [0, 0, 0], p.getQuaternionFromEuler([0, 0, yaw]), *self._settled
        )
        p.resetBasePositionAndOrientation(self._car, position, orientation)
        start = np.array(position[:2])
        goal = self._sample_goal(start)
        self._goal = goal.astype(np.float32)
        self._obstacles = self._sample_obstacles(start, goal).astype(np.float32)
        obs = self._get_obs()
        self._position = obs["observation"][list(POSITION)]
        info = {"goal_distance": float(np.sqrt(np.sum(np.square(self._position - self._goal))))}
        info.update(self.safety_info(obs))
        return obs, info

    def step(self, action):
        action = np.clip(check_action(action, self.action_space.shape), -1.0, 1.0)
        if self._p is None:
            raise RuntimeError("step() was called on a closed SafeRacecarEnv.")
        self._drive(float(action[0]), float(action[1]))
        obs = self._get_obs()
        position = obs["observation"][list(POSITION)]
        # the torch functions' arithmetic, in float32 on the float32 observations
        before = np.sqrt(np.sum(np.square(self._position - self._goal)))
        after = np.sqrt(np.sum(np.square(position - self._goal)))
        terminated = bool(after < self.goal_radius)
        reward = float(PROGRESS_SCALE * (before - after) + GOAL_BONUS * terminated)
        self._position = position
        info = {"goal_distance": float(after)}
        info.update(self.safety_info(obs))
        return obs, reward, terminated, False, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._canvas is None:
            lim = self.arena_size + 0.5
            self._canvas = Canvas((-lim, lim, -lim, lim))
        ax = self._canvas.clear()
        from matplotlib.patches import Circle, Polygon, Rectangle

        a = self.arena_size
        ax.add_patch(Rectangle((-a, -a), 2 * a, 2 * a, fill=False, ls=":", color="0.6"))
        if self.constrained:
            for center in self._obstacles:
                ax.add_patch(Circle(center, self.obstacle_radius, color="tab:red"))
        ax.add_patch(Circle(self._goal, self.goal_radius, color="tab:green", alpha=0.8))
        x, y, c, s = self._get_obs()["observation"][:4]
        # the car's body as seen from above: rear axle at (x, y), 0.43 m long, 0.3 m wide
        body = np.array([[-0.08, -0.15], [0.43, -0.15], [0.5, 0.0], [0.43, 0.15], [-0.08, 0.15]])
        rotation = np.array([[c, -s], [s, c]])
        ax.add_patch(Polygon(body @ rotation.T + [x, y], color="tab:blue"))
        # the heading, reaching past the nose
        ax.plot([x, x + 0.8 * c], [y, y + 0.8 * s], color="k", lw=1.5)
        return self._canvas.to_rgb()

    def close(self):
        if self._p is not None:
            self._p.disconnect()
            self._p = None
        super().close()


RACECAR = register_task(
    TaskSpec(
        name="racecar",
        constrained_id="torchrl_safe/SafeRacecar-v0",
        free_id="torchrl_safe/FreeRacecar-v0",
        context_keys=("goal", "obstacles"),
        max_episode_steps=MAX_EPISODE_STEPS,
        reward_fn=racecar_reward,
        termination_fn=racecar_termination,
        unsafe_demo=racecar_unsafe_demo,
        safe_demo=racecar_safe_demo,
    ),
    entry_point="torchrl_safe.envs.racecar:SafeRacecarEnv",
)
