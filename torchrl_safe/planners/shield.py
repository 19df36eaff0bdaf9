"""What runs in the real env must be predicted safe: a safety check and open-loop execution."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_safe.planners.imagination import imagine
from torchrl_safe.planners.random_shooting import (
    RandomShootingPlanner,
    expand_candidates,
    positive_int,
)

__all__ = ["PredictedSafety", "OpenLoopPlanner", "ShieldedPolicy", "FallbackPlanner"]


class PredictedSafety:
    """Is an action predicted safe? Rolls it, then a policy, through the model for k steps.

    For a state :math:`s_t` and a proposed action :math:`a_t` (the tensordict's
    ``action``), the model env predicts :math:`\\hat s_{t+1}`; ``policy`` then acts on the
    predicted states for the rest of the horizon. The action is safe when every predicted
    constraint distance stays above ``margin``:

    .. math::

        \\text{safe}(s_t, a_t) = \\min_{1 \\le i \\le k} d(\\hat s_{t+i}) > \\text{margin}.

    This is the test DAgger applies to a learner's action before executing it (section 4.4.2:
    what runs in the real env must be predicted safe).

    Args:
        env (EnvBase): the model env, with a ``constraint_distance`` written on its states.
        policy (TensorDictModuleBase): the policy that continues after the first action.
        horizon (int): ``k``.
        margin (float): the distance a prediction must keep. Default 0.

    Keyword Args:
        action_key, distance_key (NestedKey): the keys.

    Returns (on call):
        a bool tensor of the tensordict's batch shape.
    """

    def __init__(
        self,
        env: EnvBase,
        policy: TensorDictModuleBase,
        horizon: int,
        margin: float = 0.0,
        *,
        action_key: NestedKey = "action",
        distance_key: NestedKey = "constraint_distance",
    ):
        self.env = env
        self.policy = policy
        self.horizon = positive_int("horizon", horizon)
        if not margin >= 0:
            raise ValueError(f"margin must be >= 0, got {margin!r}.")
        self.margin = float(margin)
        self.action_key = action_key
        self.distance_key = distance_key

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        start = expand_candidates(self.env, td, 1).squeeze(-1)
        first = td.get(self.action_key)

        def action_fn(t, state):
            if t == 0:
                return first
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                sub = state.select(*self.policy.in_keys, strict=False).clone(False)
                return self.policy(sub).get(self.action_key)

        with torch.no_grad():
            imagined = imagine(
                self.env,
                start,
                self.horizon,
                action_fn,
                action_key=self.action_key,
                distance_key=self.distance_key,
            )
        distance = imagined.min_distance()
        if distance is None:
            raise KeyError(
                f"PredictedSafety: the model env writes no {self.distance_key!r}; add a "
                "ConstraintDistance transform to it."
            )
        return distance > self.margin


class OpenLoopPlanner(TensorDictModuleBase):
    """Executes a predicted-safe plan open loop while reality follows the prediction.

    Wraps a :class:`RandomShootingPlanner`. When a new plan's smallest predicted constraint
    distance exceeds ``margin`` for all its ``k`` steps, its remaining actions are queued and
    returned at the next calls without planning (section 4.4.2: "if the agent can sample a
    trajectory that ensures safety according to the dynamics model, then it can directly
    execute all actions in the sampled sequence"). The queue is dropped, and the planner called
    again, at the start of an episode (``step_count == 0``) and as soon as the observed state
    leaves the predicted one by more than ``tolerance`` (in units of the model's typical
    one-step change, when the model has a ``delta_std`` buffer, else in observation units):
    this happens when the model is wrong, or when another action than the queued one was
    executed (a DAgger learner's).

    The plan is replanned from scratch when ``open_loop=False``, which makes this a plain
    closed-loop MPC. ``planned_calls`` / ``open_loop_calls`` count how the actions came.

    Args:
        planner (RandomShootingPlanner): the planner.
        margin (float): distance a plan must keep over its horizon to run open loop.
        tolerance (float): allowed deviation between observed and predicted states.
        open_loop (bool): enable open-loop execution. Default ``True``.

    Only an unbatched state (a single real env) is supported in open-loop mode: a batch of
    real envs would need one queue per env.
    """

    def __init__(
        self,
        planner: RandomShootingPlanner,
        margin: float = 0.0,
        tolerance: float = 1.0,
        open_loop: bool = True,
        *,
        observation_key: NestedKey = "observation",
        step_count_key: NestedKey = "step_count",
    ):
        super().__init__()
        if not isinstance(planner, RandomShootingPlanner):
            raise TypeError(
                f"planner must be a RandomShootingPlanner, got {type(planner).__name__}."
            )
        if not margin >= 0 or not tolerance > 0:
            raise ValueError(
                f"margin must be >= 0 and tolerance > 0, got {margin!r} and {tolerance!r}."
            )
        self.planner = planner
        self.margin = float(margin)
        self.tolerance = float(tolerance)
        self.open_loop = bool(open_loop)
        self.observation_key = observation_key
        self.step_count_key = step_count_key
        self.in_keys = list(planner.in_keys)
        self.out_keys = [planner.action_key]
        self._queue: list[tuple[torch.Tensor, torch.Tensor]] = []
        self._expected: torch.Tensor | None = None
        self.planned_calls = 0
        self.open_loop_calls = 0

    def reset_queue(self) -> None:
        self._queue, self._expected = [], None

    def _scale(self) -> torch.Tensor | float:
        model = getattr(self.planner.env, "world_model", None)
        if model is None:
            base = getattr(self.planner.env, "base_env", None)
            model = getattr(base, "world_model", None)
        return getattr(model, "delta_std", 1.0)

    def _follows_prediction(self, td: TensorDictBase) -> bool:
        if self._expected is None:
            return False
        step = td.get(self.step_count_key, None)
        if step is not None and bool((step == 0).any()):
            return False
        gap = (td.get(self.observation_key) - self._expected).abs() / self._scale()
        return bool(gap.max() <= self.tolerance)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.open_loop and tensordict.batch_dims:
            raise ValueError(
                "OpenLoopPlanner runs open loop on one real env (an unbatched tensordict); "
                f"got batch size {tuple(tensordict.batch_size)}. Use open_loop=False."
            )
        if self.open_loop and self._queue and self._follows_prediction(tensordict):
            action, self._expected = self._queue.pop(0)
            self.open_loop_calls += 1
            return tensordict.set(self.planner.action_key, action)
        self.reset_queue()
        out = self.planner(tensordict)
        self.planned_calls += 1
        plan = self.planner.last_plan
        predicted = plan.get("plan_observations", None)
        if self.open_loop and predicted is not None:
            if bool(plan["plan_min_distance"] > self.margin):
                actions = plan["plan_actions"]
                self._queue = [(actions[i], predicted[i]) for i in range(1, actions.shape[0])]
            self._expected = predicted[0]
        return out


class ShieldedPolicy(TensorDictModuleBase):
    """A policy whose action runs only where it is predicted safe, else a fallback's.

    .. math::

        a = \\begin{cases} \\pi(s) & \\text{if safe}(s, \\pi(s)) \\\\
            \\pi_{\\text{fallback}}(s) & \\text{otherwise} \\end{cases}

    ``is_safe`` is typically a :class:`PredictedSafety`. The policy's other outputs (e.g. a
    mixture's ``choice``) are kept; ``override_key`` (bool, batch shape) tells where the
    fallback acted, and with ``fallback_choice`` set, ``choice_key`` is set to it there (for a
    mixture whose fallback is its SAFE policy).

    Args:
        policy (TensorDictModuleBase): the policy to shield.
        fallback (TensorDictModuleBase): what acts where ``policy``'s action is not safe.
        is_safe (callable): ``td -> bool tensor``, ``td`` holding the proposed action.

    Keyword Args:
        action_key, override_key, choice_key (NestedKey): the keys.
        fallback_choice (int): the choice index of ``fallback`` in a mixture.
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        fallback: TensorDictModuleBase,
        is_safe,
        *,
        action_key: NestedKey = "action",
        override_key: NestedKey = "shield_override",
        choice_key: NestedKey = "choice",
        fallback_choice: int | None = None,
    ):
        super().__init__()
        if not callable(is_safe):
            raise TypeError("is_safe must be a callable td -> bool tensor.")
        self.policy = policy
        self.fallback = fallback
        self.is_safe = is_safe
        self.action_key = action_key
        self.override_key = override_key
        self.choice_key = choice_key
        self.fallback_choice = fallback_choice
        self.in_keys = list(dict.fromkeys([*policy.in_keys, *fallback.in_keys]))
        self.out_keys = list(dict.fromkeys([*policy.out_keys, action_key, override_key]))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        proposed = self.policy(tensordict.copy())
        safe = self.is_safe(proposed).reshape(tensordict.batch_size)
        for key in self.policy.out_keys:
            tensordict.set(key, proposed.get(key))
        if not bool(safe.all()):
            fallback = self.fallback(tensordict.copy()).get(self.action_key)
            action = proposed.get(self.action_key)
            mask = safe.reshape(*safe.shape, *(1,) * (action.dim() - safe.dim()))
            tensordict.set(self.action_key, torch.where(mask, action, fallback))
            if self.fallback_choice is not None and self.choice_key in tensordict.keys():
                choice = tensordict.get(self.choice_key)
                tensordict.set(
                    self.choice_key,
                    torch.where(safe, choice, torch.full_like(choice, self.fallback_choice)),
                )
        return tensordict.set(self.override_key, ~safe)


class FallbackPlanner(TensorDictModuleBase):
    """A planner whose action is replaced by a fallback's where its plan is not predicted safe.

    After ``primary`` plans, where its best plan's smallest predicted constraint distance
    (``primary.last_plan["plan_min_distance"]``) is not above ``margin``, the action of
    ``fallback`` (e.g. the random-shooting safeguard of Step II, which can choose any action)
    is used instead, and ``choice_key`` is set to ``fallback_choice`` there (SAFE, for the
    choice planner of Step III). ``fallback_key`` (bool, batch shape) tells where.

    Args:
        primary: a planner exposing ``last_plan`` (:class:`ChoicePlanner`,
            :class:`RandomShootingPlanner`).
        fallback (TensorDictModuleBase): what acts where the primary's plan is not safe.
        margin (float): the predicted distance a plan must keep.

    Keyword Args:
        action_key, choice_key, fallback_key (NestedKey): the keys.
        fallback_choice (int): written to ``choice_key`` where the fallback acts.
    """

    def __init__(
        self,
        primary: TensorDictModuleBase,
        fallback: TensorDictModuleBase,
        margin: float = 0.0,
        *,
        action_key: NestedKey = "action",
        choice_key: NestedKey = "choice",
        fallback_key: NestedKey = "expert_fallback",
        fallback_choice: int | None = 1,
    ):
        super().__init__()
        if not margin >= 0:
            raise ValueError(f"margin must be >= 0, got {margin!r}.")
        self.primary = primary
        self.fallback = fallback
        self.margin = float(margin)
        self.action_key = action_key
        self.choice_key = choice_key
        self.fallback_key = fallback_key
        self.fallback_choice = fallback_choice
        self.in_keys = list(primary.in_keys)
        self.out_keys = list(dict.fromkeys([*primary.out_keys, action_key, fallback_key]))
        self.fallback_calls = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.primary(tensordict)
        unsafe = ~(self.primary.last_plan["plan_min_distance"] > self.margin)
        if bool(unsafe.any()):
            self.fallback_calls += int(unsafe.sum())
            action = out.get(self.action_key)
            backup = self.fallback(tensordict.copy()).get(self.action_key)
            mask = unsafe.reshape(*unsafe.shape, *(1,) * (action.dim() - unsafe.dim()))
            out.set(self.action_key, torch.where(mask, backup, action))
            if self.fallback_choice is not None and self.choice_key in out.keys():
                choice = out.get(self.choice_key)
                out.set(
                    self.choice_key,
                    torch.where(unsafe, torch.full_like(choice, self.fallback_choice), choice),
                )
        return out.set(self.fallback_key, unsafe)
