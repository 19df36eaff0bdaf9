"""Reacher with a vertical barrier (MuJoCo): gymnasium's Reacher-v5 plus an unsafe bar."""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces, utils
from gymnasium.envs.mujoco.reacher_v5 import ReacherEnv
from tensordict import TensorDictBase

from torchrl_safe.constraints import BoxObstacle
from torchrl_safe.envs.base import ConstrainedTaskMixin, TaskSpec, check_action
from torchrl_safe.envs.registry import register_task
from torchrl_safe.envs.rendering import Canvas

__all__ = [
    "SafeReacherEnv",
    "reacher_constraint",
    "reacher_reward",
    "reacher_termination",
    "reacher_goal_controller",
    "reacher_inverse_kinematics",
    "REACHER_OBS_DIM",
]

#: link lengths of gymnasium's reacher.xml: shoulder to elbow, elbow to fingertip.
LINK_LENGTHS = (0.1, 0.11)
#: observation layout: cos q0, cos q1, sin q0, sin q1, dq0, dq1, fingertip x, fingertip y.
REACHER_OBS_DIM = 8
FINGERTIP = (6, 7)
#: the default bar: x in [0.045, 0.075], y in [0.01, 0.25] (past the arm's 0.21 reach). The
#: arm starts stretched along +x, so reaching a target in the upper left half the short way
#: round sweeps the fingertip through the bar.
BAR_CENTER = (0.06, 0.13)
BAR_HALF_EXTENTS = (0.015, 0.12)


def reacher_constraint(bar_center=BAR_CENTER, bar_half_extents=BAR_HALF_EXTENTS) -> BoxObstacle:
    """The fingertip must stay out of the bar: a :class:`BoxObstacle` on observation[6:8]."""
    return BoxObstacle(bar_center, bar_half_extents, position_indices=FINGERTIP)


def reacher_reward(td: TensorDictBase) -> torch.Tensor:
    """Reacher-v5's reward from a transition tensordict.

    .. math::

        r = -\\lVert p_{t+1} - g \\rVert_2 - \\lVert a_t \\rVert_2^2

    with :math:`p_{t+1}` the next fingertip position and :math:`g` the ``goal``.
    """
    tip = td.get(("next", "observation"))[..., list(FINGERTIP)]
    goal = td.get("goal")
    action = td.get("action")
    return -(tip - goal).norm(dim=-1) - action.pow(2).sum(-1)


def reacher_termination(td: TensorDictBase) -> torch.Tensor:
    """Reacher never terminates (episodes end by the time limit)."""
    obs = td.get(("next", "observation"))
    return torch.zeros(obs.shape[:-1], dtype=torch.bool, device=obs.device)


def reacher_inverse_kinematics(point, elbow_sign: float = 1.0) -> np.ndarray:
    """Joint angles (q0, q1) that put the fingertip at ``point`` (clipped to the reach)."""
    l1, l2 = LINK_LENGTHS
    x, y = point
    cos_q1 = np.clip((x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2), -1.0, 1.0)
    q1 = elbow_sign * np.arccos(cos_q1)
    q0 = np.arctan2(y, x) - np.arctan2(l2 * np.sin(q1), l1 + l2 * np.cos(q1))
    return np.array([q0, q1])


def reacher_goal_controller(observation: np.ndarray, point, kp: float = 4.0, kd: float = 0.5):
    """A joint-space PD controller that takes the shortest way to put the fingertip at ``point``.

    A scripted policy for tests and demonstrations: it turns the shoulder the short way round
    towards the inverse-kinematics solution (keeping the current elbow side), whatever lies
    in between. With the default bar, going to the target this way violates in about a
    quarter of the episodes (see ``tests/envs/test_reacher.py``).
    """
    c0, c1, s0, s1, dq0, dq1 = observation[:6]
    q = np.array([np.arctan2(s0, c0), np.arctan2(s1, c1)])
    error = reacher_inverse_kinematics(point, 1.0 if q[1] >= 0 else -1.0) - q
    error[0] = (error[0] + np.pi) % (2 * np.pi) - np.pi  # the shoulder turns freely
    torque = kp * error - kd * np.array([dq0, dq1])
    return np.clip(torque, -1.0, 1.0).astype(np.float32)


class SafeReacherEnv(ConstrainedTaskMixin, ReacherEnv):
    """Reacher-v5 whose fingertip must never touch a vertical bar.

    The bar is not physical: nothing collides with it, so the constrained task and its
    constraint-free twin (``constrained=False``) have the same dynamics. Targets are drawn
    as in Reacher-v5 (uniform in the disc of radius 0.2) but never within ``target_margin``
    of the bar.

    Observation (``Dict``): ``observation`` = (cos q0, cos q1, sin q0, sin q1, dq0, dq1,
    fingertip x, fingertip y) and the context ``goal`` = target (x, y). Action: the two joint
    torques in [-1, 1]. Reward: Reacher-v5's, see :func:`reacher_reward`.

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
        action = check_action(action, self.action_space.shape)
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


REACHER = register_task(
    TaskSpec(
        name="reacher",
        constrained_id="torchrl_safe/SafeReacher-v0",
        free_id="torchrl_safe/FreeReacher-v0",
        context_keys=("goal",),
        max_episode_steps=50,
        reward_fn=reacher_reward,
        termination_fn=reacher_termination,
        # straight for the middle of the bar / hold the arm where it starts (far from the bar)
        unsafe_demo=lambda env, obs: reacher_goal_controller(
            obs["observation"], env.constraint.center
        ),
        safe_demo=lambda env, obs: reacher_goal_controller(obs["observation"], (0.2, -0.02)),
    ),
    entry_point="torchrl_safe.envs.reacher:SafeReacherEnv",
)
