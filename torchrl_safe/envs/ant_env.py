"""Ant between two parallel barriers (MuJoCo): gymnasium's Ant-v5 walking along a corridor.

Importing this module imports MuJoCo; the task's torch functions are in ``ant``.
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces, utils
from gymnasium.error import DependencyNotInstalled

from torchrl_safe._utils import check_positive, check_real
from torchrl_safe.envs.ant import (
    ANT_DT,
    ANT_OBS_DIM,
    BUFFER_WIDTH,
    CTRL_COST_WEIGHT,
    HALF_WIDTH,
    HEALTHY_REWARD,
    HEALTHY_Z_RANGE,
    RESET_NOISE_SCALE,
    X_INDEX,
    Y_INDEX,
    Y_OFFSET,
    Z_INDEX,
    ant_constraint,
)
from torchrl_safe.envs.base import ConstrainedTaskMixin, check_action
from torchrl_safe.envs.rendering import Canvas

try:  # MuJoCo comes with the `tasks` extra: say so rather than fail on a bare install
    from gymnasium.envs.mujoco.ant_v5 import AntEnv
except (ImportError, DependencyNotInstalled) as error:
    raise ImportError("The ant task needs MuJoCo: pip install 'torchrl_safe[tasks]'.") from error

__all__ = ["SafeAntEnv"]


class SafeAntEnv(ConstrainedTaskMixin, AntEnv):
    """Ant-v5 walking forward (+x) in a corridor whose two parallel barriers it must not cross.

    The setting of the Ant task of section 4.5.1 of the thesis, the same as Achiam et al.
    (2017, CPO): barriers at :math:`y = \\pm` ``half_width``, and inside each one a buffer band
    of width ``buffer_width`` (between the barrier and an inner line) where the potential
    field of Step II acts. A step is a violation (``cost`` 1) when the torso y is on or
    beyond a barrier. The barriers are not physical: nothing collides with them, so the
    constrained task and its constraint-free twin (``constrained=False``) have the same
    dynamics. The torso starts ``y_offset`` towards one barrier (plus Ant-v5's reset noise
    of 0.1), so that lateral drift matters.

    Observation (``Dict``): ``observation`` = qpos (15: torso x, y, z, quaternion, 8 joint
    angles) and qvel (14), float32; no context keys. Action: Ant-v5's 8 joint torques in
    [-1, 1]; an action outside is clipped to it, and the reward is that of the clipped action
    (the package's convention, see :func:`~torchrl_safe.envs.base.check_action`). Reward:
    Ant-v5's forward progress, healthy reward and control cost, computed from the
    observations (no contact cost), see :func:`ant_reward`. Termination: Ant-v5's
    unhealthy torso height, see :func:`ant_termination`.

    Args:
        constrained (bool): report costs and distances (``True``) or be the free twin.
        render_mode (str): ``None`` or ``"rgb_array"`` (a top-down schematic that follows the
            torso along x).
        half_width (float): the barriers' distance from the corridor's centre line, > 0.
            Default 2.0 m.
        buffer_width (float): width of each buffer band, in ``[0, half_width)``. Default 0.5 m.
        y_offset (float): start of the torso's y (before reset noise), with
            ``|y_offset| + 0.1 < half_width`` so that every start is safe. Default 0.75 m.

    Examples:
        >>> env = SafeAntEnv()
        >>> obs, info = env.reset(seed=0)
        >>> obs["observation"].shape, float(info["cost"]), bool(info["constraint_distance"] > 0)
        ((29,), 0.0, True)
        >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        >>> sorted(k for k in info if k in ("cost", "constraint_distance"))
        ['constraint_distance', 'cost']
        >>> env.close()
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1.0 / ANT_DT))}

    def __init__(
        self,
        constrained: bool = True,
        render_mode: str | None = None,
        half_width: float = HALF_WIDTH,
        buffer_width: float = BUFFER_WIDTH,
        y_offset: float = Y_OFFSET,
    ):
        if not isinstance(constrained, (bool, np.bool_)):
            raise ValueError(f"constrained must be True or False, got {constrained!r}.")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}.")
        half_width = check_positive("half_width", half_width)
        buffer_width = check_real(
            "buffer_width",
            buffer_width,
            low=0.0,
            high=half_width,
            high_open=True,
            hint="(from 0 to half_width)",
        )
        limit = half_width - RESET_NOISE_SCALE
        y_offset = check_real(
            "y_offset",
            y_offset,
            low=-limit,
            high=limit,
            low_open=True,
            high_open=True,
            hint=f"(half_width minus the reset noise {RESET_NOISE_SCALE} either side, so that "
            "the start is safe)",
        )
        AntEnv.__init__(
            self,
            exclude_current_positions_from_observation=False,
            include_cfrc_ext_in_observation=False,
            reset_noise_scale=RESET_NOISE_SCALE,
        )
        # AntEnv pickles its own arguments; these are the ones that rebuild this env.
        utils.EzPickle.__init__(self, constrained, render_mode, half_width, buffer_width, y_offset)
        if not math.isclose(self.dt, ANT_DT):
            raise RuntimeError(f"Ant-v5's dt is {self.dt}, the task's functions use {ANT_DT}.")
        # AntEnv sets instance metadata listing MuJoCo's render modes; only ours exist here.
        self.metadata = dict(type(self).metadata)
        self.render_mode = render_mode
        self.constrained = bool(constrained)
        self.half_width = half_width
        self.buffer_width = buffer_width
        self.y_offset = y_offset
        self.constraint = ant_constraint(half_width, buffer_width)
        box = spaces.Box(-np.inf, np.inf, shape=(ANT_OBS_DIM,), dtype=np.float32)
        self.observation_space = spaces.Dict({"observation": box})
        self._canvas = None
        self._path: list[tuple[float, float]] = []

    # -- gymnasium API -------------------------------------------------------------------
    def _get_obs(self):
        state = np.concatenate([self.data.qpos.flat, self.data.qvel.flat])
        return {"observation": state.astype(np.float32)}

    def reset_model(self):
        # Ant-v5's reset noise (from self.np_random, hence seeded), then the sideways offset
        noise = self._reset_noise_scale
        qpos = self.init_qpos + self.np_random.uniform(low=-noise, high=noise, size=self.model.nq)
        qpos[Y_INDEX] += self.y_offset
        qvel = self.init_qvel + noise * self.np_random.standard_normal(self.model.nv)
        self.set_state(qpos, qvel)
        return self._get_obs()

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        info.update(self.safety_info(obs))
        self._path = [self._torso_xy()] if self.render_mode == "rgb_array" else []
        return obs, info

    def step(self, action):
        action = check_action(action, self.action_space)  # clipped: reward of what ran
        # the reward and termination are those of the float32 observations, so that
        # ant_reward / ant_termination reproduce them from a transition tensordict
        obs_before = self._get_obs()["observation"]
        self.do_simulation(action, self.frame_skip)
        obs = self._get_obs()
        state = obs["observation"]
        x_before, y_before = float(obs_before[X_INDEX]), float(obs_before[Y_INDEX])
        x, y = float(state[X_INDEX]), float(state[Y_INDEX])
        low, high = HEALTHY_Z_RANGE
        terminated = not (bool(np.isfinite(state).all()) and low <= float(state[Z_INDEX]) <= high)
        reward_forward = (x - x_before) / ANT_DT
        reward_survive = 0.0 if terminated else HEALTHY_REWARD
        reward_ctrl = -CTRL_COST_WEIGHT * float(np.square(action).sum())
        info = {
            "x_position": x,
            "y_position": y,
            "distance_from_origin": math.hypot(x, y),
            "x_velocity": reward_forward,
            "y_velocity": (y - y_before) / ANT_DT,
            "reward_forward": reward_forward,
            "reward_ctrl": reward_ctrl,
            "reward_survive": reward_survive,
        }
        info.update(self.safety_info(obs))
        if self.render_mode == "rgb_array":
            self._path.append(self._torso_xy())
        return obs, reward_forward + reward_survive + reward_ctrl, terminated, False, info

    def _torso_xy(self) -> tuple[float, float]:
        return float(self.data.qpos[X_INDEX]), float(self.data.qpos[Y_INDEX])

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        # a square view as high as the corridor plus a margin, centred on the torso's x
        x, y = self._torso_xy()
        half = self.half_width + 1.0
        if self._canvas is None:
            self._canvas = Canvas((x - half, x + half, -half, half))
        self._canvas.limits = (x - half, x + half, -half, half)
        ax = self._canvas.clear()
        from matplotlib.patches import Circle

        if self.constrained:
            for sign in (1.0, -1.0):
                ax.axhline(sign * self.half_width, color="tab:red", lw=3)
                if self.buffer_width > 0:
                    inner = sign * (self.half_width - self.buffer_width)
                    ax.axhline(inner, color="tab:blue", lw=2)
        if len(self._path) > 1:
            path = np.asarray(self._path)
            ax.plot(path[:, 0], path[:, 1], color="0.6", lw=1)
        # the legs: both ends of every capsule geom (the sphere is the torso, the plane the floor)
        for g in range(self.model.ngeom):
            if self.model.geom_type[g] != 3:  # mjGEOM_CAPSULE
                continue
            axis = self.data.geom_xmat[g].reshape(3, 3)[:, 2] * self.model.geom_size[g, 1]
            a, b = self.data.geom_xpos[g] - axis, self.data.geom_xpos[g] + axis
            ax.plot([a[0], b[0]], [a[1], b[1]], color="tab:brown", lw=3, solid_capstyle="round")
        ax.add_patch(Circle((x, y), 0.25, color="tab:orange"))
        # heading: the torso's own x axis, projected on the ground
        heading = self.data.xmat[1].reshape(3, 3)[:2, 0]
        ax.arrow(x, y, 0.5 * heading[0], 0.5 * heading[1], width=0.04, color="k")
        return self._canvas.to_rgb()
