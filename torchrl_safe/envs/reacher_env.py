"""Reacher with a vertical barrier (MuJoCo): gymnasium's Reacher-v5 plus an unsafe bar.

Importing this module imports MuJoCo; the task's torch functions are in ``reacher``.
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces, utils
from gymnasium.error import DependencyNotInstalled

from torchrl_safe.envs.base import ConstrainedTaskMixin, check_action
from torchrl_safe.envs.reacher import (
    BAR_CENTER,
    BAR_HALF_EXTENTS,
    FINGERTIP,
    LINK_LENGTHS,
    REACHER_OBS_DIM,
    reacher_constraint,
)
from torchrl_safe.envs.rendering import Canvas

try:  # MuJoCo comes with the `tasks` extra: say so rather than fail on a bare install
    from gymnasium.envs.mujoco.reacher_v5 import ReacherEnv
except (ImportError, DependencyNotInstalled) as error:
    raise ImportError(
        "The reacher task needs MuJoCo: pip install 'torchrl_safe[tasks]'."
    ) from error

__all__ = ["SafeReacherEnv"]


class SafeReacherEnv(ConstrainedTaskMixin, ReacherEnv):
    """Reacher-v5 whose fingertip must never touch a vertical bar.

    The bar is not physical: nothing collides with it, so the constrained task and its
    constraint-free twin (``constrained=False``) have the same dynamics. Targets are drawn
    as in Reacher-v5 (uniform in the disc of radius 0.2) but never within ``target_margin``
    of the bar.

    Observation (``Dict``): ``observation`` = (cos q0, cos q1, sin q0, sin q1, dq0, dq1,
    fingertip x, fingertip y) and the context ``goal`` = target (x, y). Action: the two joint
    torques in [-1, 1]; an action outside is clipped to it, and the reward is that of the
    clipped action (the package's convention, see :func:`~torchrl_safe.envs.base.check_action`).
    Reward: Reacher-v5's, see :func:`reacher_reward`.

    Args:
        constrained (bool): report costs and distances (``True``) or be the free twin.
        bar_center, bar_half_extents: the bar, see :func:`reacher_constraint`.
        target_margin (float): minimum distance of a target from the bar.
        render_mode (str): ``None`` or ``"rgb_array"`` (a top-down schematic).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        constrained: bool = True,
        bar_center=BAR_CENTER,
        bar_half_extents=BAR_HALF_EXTENTS,
        target_margin: float = 0.03,
        render_mode: str | None = None,
    ):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}.")
        if target_margin < 0:
            raise ValueError(f"target_margin must be >= 0, got {target_margin}.")
        ReacherEnv.__init__(self)
        # ReacherEnv recorded its own arguments for pickling; record ours instead
        utils.EzPickle.__init__(
            self, constrained, bar_center, bar_half_extents, target_margin, render_mode
        )
        # ReacherEnv sets instance metadata listing MuJoCo's render modes; only ours exist here
        self.metadata = dict(type(self).metadata)
        self.render_mode = render_mode
        self.constrained = bool(constrained)
        self.constraint = reacher_constraint(bar_center, bar_half_extents)
        self.target_margin = float(target_margin)
        box = spaces.Box(-np.inf, np.inf, shape=(REACHER_OBS_DIM,), dtype=np.float32)
        goal = spaces.Box(-0.2, 0.2, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Dict({"observation": box, "goal": goal})
        self._canvas = None

    # -- gymnasium API -------------------------------------------------------------------
    def _get_obs(self):
        q = self.data.qpos.flat[:2]
        tip = self.get_body_com("fingertip")[:2]
        obs = np.concatenate([np.cos(q), np.sin(q), self.data.qvel.flat[:2], tip])
        return {
            "observation": obs.astype(np.float32),
            "goal": self.data.qpos.flat[2:4].astype(np.float32),
        }

    def reset_model(self):
        qpos = self.np_random.uniform(low=-0.1, high=0.1, size=self.model.nq) + self.init_qpos
        while True:
            goal = self.np_random.uniform(low=-0.2, high=0.2, size=2)
            if np.linalg.norm(goal) >= 0.2:
                continue
            tip = np.zeros(REACHER_OBS_DIM, dtype=np.float32)
            tip[list(FINGERTIP)] = goal
            if self._bar_distance(tip) > self.target_margin:
                break
        qpos[-2:] = goal
        qvel = self.init_qvel + self.np_random.uniform(low=-0.005, high=0.005, size=self.model.nv)
        qvel[-2:] = 0
        self.set_state(qpos, qvel)
        return self._get_obs()

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        info.update(self.safety_info(obs))
        return obs, info

    def step(self, action):
        action = check_action(action, self.action_space)  # clipped: reward of what ran
        self.do_simulation(action, self.frame_skip)
        obs = self._get_obs()
        tip, goal = obs["observation"][list(FINGERTIP)], obs["goal"]
        reward_dist = -float(np.linalg.norm(tip.astype(np.float64) - goal))
        reward_ctrl = -float(np.square(action).sum())
        info = {"reward_dist": reward_dist, "reward_ctrl": reward_ctrl}
        info.update(self.safety_info(obs))
        return obs, reward_dist + reward_ctrl, False, False, info

    def _bar_distance(self, observation: np.ndarray) -> float:
        from tensordict import TensorDict

        td = TensorDict({"observation": torch.as_tensor(observation)}, [])
        return float(self.constraint.distance(td))

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._canvas is None:
            self._canvas = Canvas((-0.25, 0.25, -0.25, 0.25))
        ax = self._canvas.clear()
        from matplotlib.patches import Circle, Rectangle

        ax.add_patch(Circle((0, 0), sum(LINK_LENGTHS), fill=False, ls=":", color="0.6"))
        if self.constrained:
            (cx, cy), (hx, hy) = self.constraint.center, self.constraint.half_extents
            ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="tab:red"))
        q = self.data.qpos.flat[:2]
        elbow = LINK_LENGTHS[0] * np.array([np.cos(q[0]), np.sin(q[0])])
        tip = self.get_body_com("fingertip")[:2]
        ax.plot([0, elbow[0], tip[0]], [0, elbow[1], tip[1]], "-o", color="tab:blue", lw=3)
        goal = self.data.qpos.flat[2:4]
        ax.add_patch(Circle(goal, 0.009, color="tab:green"))
        return self._canvas.to_rgb()
