"""Reacher with a vertical barrier: the task's geometry, torch functions and scripted policies.

The MuJoCo env itself is :class:`~torchrl_safe.envs.SafeReacherEnv` (module ``reacher_env``),
imported only when a task is made, so this module needs no simulator.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_safe.constraints import BoxObstacle
from torchrl_safe.envs.registry import register_task

__all__ = [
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

    with :math:`p_{t+1}` the next fingertip position, :math:`g` the ``goal`` and :math:`a_t`
    the action clipped to ``[-1, 1]``, as the env clips it before simulating (so an
    imagined out-of-range action is scored as the real env scores it).
    """
    tip = td.get(("next", "observation"))[..., list(FINGERTIP)]
    goal = td.get("goal")
    action = td.get("action").clamp(-1.0, 1.0)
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


REACHER = register_task(
    "reacher",
    reward_fn=reacher_reward,
    termination_fn=reacher_termination,
    # straight for the middle of the bar / hold the arm where it starts (far from the bar)
    unsafe_demo=lambda env, obs: reacher_goal_controller(obs["observation"], env.constraint.center),
    safe_demo=lambda env, obs: reacher_goal_controller(obs["observation"], (0.2, -0.02)),
)


def __getattr__(name: str):
    # the env class lives with its simulator; reached from here for older imports
    if name == "SafeReacherEnv":
        from torchrl_safe.envs.reacher_env import SafeReacherEnv

        return SafeReacherEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
