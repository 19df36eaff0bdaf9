"""Racecar among random obstacles (PyBullet): drive to a goal without entering any disc.

Importing this module imports PyBullet; the task's torch functions are in ``racecar``.
"""

from __future__ import annotations

import math
import os

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle

from torchrl_safe._utils import check_int, check_positive, check_real
from torchrl_safe.envs.base import ConstrainedTaskMixin, check_action
from torchrl_safe.envs.racecar import (
    ARENA_SIZE,
    CLEARANCE,
    GOAL_BONUS,
    GOAL_RADIUS,
    MAX_STEERING,
    MAX_WHEEL_SPEED,
    MIN_GOAL_DISTANCE,
    NUM_OBSTACLES,
    OBSTACLE_RADIUS,
    PATH_NOISE,
    PATH_PROBABILITY,
    POSITION,
    PROGRESS_SCALE,
    RACECAR_OBS_DIM,
    SETTLE_STEPS,
    STEERING,
    SUBSTEPS,
    TIME_STEP,
    WHEEL_FORCE,
    WHEELS,
    racecar_constraint,
)
from torchrl_safe.envs.rendering import Canvas

try:  # PyBullet comes with the `tasks` extra: say so rather than fail on a bare install
    import pybullet
    import pybullet_data
    from pybullet_utils.bullet_client import BulletClient
except ImportError as error:
    raise ImportError(
        "The racecar task needs PyBullet: pip install 'torchrl_safe[tasks]'."
    ) from error

__all__ = ["SafeRacecarEnv"]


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
    clipped to it (the package's convention, see
    :func:`~torchrl_safe.envs.base.check_action`; the reward does not depend on it), scaled
    to a wheel speed of up to 30 rad/s (1.5 m/s, backwards for negative throttle) and a
    steering angle of up to 0.6 rad (positive turns left). One step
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
        self.obstacle_radius = check_positive("obstacle_radius", obstacle_radius)
        self.goal_radius = check_positive("goal_radius", goal_radius)
        self.arena_size = check_positive("arena_size", arena_size)
        self.min_goal_distance = check_real(
            "min_goal_distance",
            min_goal_distance,
            low=0.0,
            high=self.arena_size,
            low_open=True,
            high_open=True,
            hint="(from 0 to arena_size)",
        )
        self.num_obstacles = check_int("num_obstacles", num_obstacles, minimum=1)
        self.path_probability = check_real("path_probability", path_probability, low=0.0, high=1.0)
        self.path_noise = check_positive("path_noise", path_noise, allow_zero=True)
        self.clearance = check_positive("clearance", clearance, allow_zero=True)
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
        action = check_action(action, self.action_space)  # clipped to [-1, 1]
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
