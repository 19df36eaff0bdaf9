"""What runs in the real env must be predicted safe: a model-based safety check, open-loop
execution of a predicted-safe plan, and a planner gated by the safety of its plan.

All read a plan from the tensordict, under the keys the planners write (``("plan",
"actions")``, ``("plan", "min_distance")``, ``("plan", "observations")``). The policies that
gate one action by another and the mixture's choice labels live in :mod:`torchrl_safe.actors`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.planners import MPCPlannerBase

from torchrl_safe._utils import check_int
from torchrl_safe.planners.imagination import imagine
from torchrl_safe.planners.random_shooting import expand_candidates

__all__ = ["PredictedSafety", "OpenLoopPlanner", "FallbackPlanner"]


class PredictedSafety:
    """Is an action predicted safe? Rolls it, then a policy, through the model for k steps.

    For a state :math:`s_t` and a proposed action :math:`a_t` (the tensordict's
    ``action``), the model env predicts :math:`\\hat s_{t+1}`; ``policy`` then acts on the
    predicted states for the rest of the horizon. The action is safe when every predicted
    constraint distance stays above ``margin``:

    .. math::

        \\text{safe}(s_t, a_t) = \\min_{1 \\le i \\le k} d(\\hat s_{t+i}) > \\text{margin}.

    An action whose imagined trajectory holds a non-finite prediction (a NaN or infinite
    observation entry or distance, ``+inf`` distance allowed) is not safe.

    This is the test DAgger applies to a learner's action before executing it, and the one a
    :class:`~torchrl_safe.actors.ShieldedPolicy` gates with (section 4.4.2: what runs in the
    real env must be predicted safe). It stays with the planners because it is a model-based
    check: it imagines, as they do (:func:`~torchrl_safe.planners.imagine_transitions`).

    Args:
        env (EnvBase): the model env, with a ``constraint_distance`` written on its states.
        policy (TensorDictModuleBase): the policy that continues after the first action.
        horizon (int): ``k``.
        margin (float): the distance a prediction must keep. Default 0.

    Keyword Args:
        action_key (NestedKey): the proposed action. Default ``"action"``.
        distance_key (NestedKey): the distance's key in the imagined transitions (the env's
            step output), as the planners' ``distance_key``. Default
            ``("next", "constraint_distance")``.

    Returns (on call):
        a bool tensor of the tensordict's batch shape.

    Reference: section 4.4.2 and Algorithm 3 (line 12) of the thesis.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_safe.envs import LearnedModelEnv, make_constraint, make_env
        >>> from torchrl_safe.models import DynamicsModel
        >>> from torchrl_safe.transforms import ConstraintDistance
        >>> real = make_env("reacher", seed=0)
        >>> model_env = TransformedEnv(
        ...     LearnedModelEnv(DynamicsModel(8, 2, hidden_sizes=(32,)), real, task="reacher"),
        ...     ConstraintDistance(make_constraint("reacher")),
        ... )
        >>> policy = TensorDictModule(torch.nn.Linear(8, 2), ["observation"], ["action"])
        >>> check = PredictedSafety(model_env, policy, horizon=5)
        >>> td = policy(real.reset())
        >>> check(td).shape, check(td).dtype
        (torch.Size([]), torch.bool)
    """

    def __init__(
        self,
        env: EnvBase,
        policy: TensorDictModuleBase,
        horizon: int,
        margin: float = 0.0,
        *,
        action_key: NestedKey = "action",
        distance_key: NestedKey = ("next", "constraint_distance"),
    ):
        self.env = env
        self.policy = policy
        self.horizon = check_int("horizon", horizon, minimum=1)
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
        # a NaN or infinite prediction says nothing about safety: never "predicted safe"
        return (distance > self.margin) & imagined.finite()


def _plan_entry(td: TensorDictBase, key: NestedKey, owner: str, what: str) -> torch.Tensor:
    value = td.get(key, None)
    if value is None:
        raise KeyError(
            f"{owner}: the planner's output lacks {key!r} ({what}); planners write their plan "
            "under ('plan', ...) (RandomShootingPlanner, ChoicePlanner). The output holds "
            f"{list(td.keys(True, True))}."
        )
    return value


def _as_key(plan_key: NestedKey, entry: str) -> tuple:
    return (plan_key, entry) if isinstance(plan_key, str) else (*plan_key, entry)


class OpenLoopPlanner(TensorDictModuleBase):
    """Executes a predicted-safe plan open loop while reality follows the prediction.

    Wraps a planner that writes its plan to the tensordict (a
    :class:`~torchrl_safe.planners.RandomShootingPlanner`). When a new plan's smallest
    predicted constraint distance (``("plan", "min_distance")``) exceeds ``margin`` for all
    its ``k`` steps, its remaining actions (``("plan", "actions")``) are queued with the states
    they are predicted to reach (``("plan", "observations")``) and returned at the next calls
    without planning (section 4.4.2: "if the agent can sample a trajectory that ensures safety
    according to the dynamics model, then it can directly execute all actions in the sampled
    sequence"). The queue is dropped, and the planner called again, at the start of an episode
    (``step_count == 0``) and as soon as the observed state leaves the predicted one by more
    than ``tolerance`` (in units of the model's typical one-step change, when the model has a
    ``delta_std`` buffer, else in observation units): this happens when the model is wrong, or
    when another action than the queued one was executed (a DAgger learner's).

    Every call writes the action and the plan being executed (the planner's entries under
    ``plan_key``, from the call that planned it), so the output has the same entries whether
    the action was planned or queued. The plan is replanned from scratch when
    ``open_loop=False``, which makes this a plain closed-loop MPC. ``planned_calls`` /
    ``open_loop_calls`` count how the actions came.

    Args:
        planner (MPCPlannerBase): the planner, writing its plan under ``plan_key``.
        margin (float): distance a plan must keep over its horizon to run open loop.
        tolerance (float): allowed deviation between observed and predicted states.
        open_loop (bool): enable open-loop execution. Default ``True``.

    Keyword Args:
        observation_key, step_count_key (NestedKey): the real env's keys.
        plan_key (NestedKey): where the planner writes its plan. Default: the planner's
            ``plan_key``, else ``"plan"``.

    Only an unbatched state (a single real env) is supported in open-loop mode: a batch of
    real envs would need one queue per env.

    Reference: section 4.4.2 of the thesis.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_safe.envs import LearnedModelEnv, make_constraint, make_env
        >>> from torchrl_safe.models import DynamicsModel
        >>> from torchrl_safe.planners import RandomShootingPlanner
        >>> from torchrl_safe.transforms import ConstraintDistance
        >>> real = make_env("reacher", seed=0)
        >>> model_env = TransformedEnv(
        ...     LearnedModelEnv(DynamicsModel(8, 2, hidden_sizes=(32,)), real, task="reacher"),
        ...     ConstraintDistance(make_constraint("reacher")),
        ... )
        >>> planner = RandomShootingPlanner(model_env, planning_horizon=5, num_candidates=50)
        >>> expert = OpenLoopPlanner(planner, margin=0.0)
        >>> td = expert(real.reset())
        >>> td["action"].shape, td["plan", "actions"].shape, expert.planned_calls
        (torch.Size([2]), torch.Size([5, 2]), 1)
    """

    def __init__(
        self,
        planner: MPCPlannerBase,
        margin: float = 0.0,
        tolerance: float = 1.0,
        open_loop: bool = True,
        *,
        observation_key: NestedKey = "observation",
        step_count_key: NestedKey = "step_count",
        plan_key: NestedKey | None = None,
    ):
        super().__init__()
        if not isinstance(planner, MPCPlannerBase):
            raise TypeError(
                "planner must be an MPCPlannerBase that writes its plan (e.g. a "
                f"RandomShootingPlanner), got {type(planner).__name__}."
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
        self.plan_key = getattr(planner, "plan_key", "plan") if plan_key is None else plan_key
        self.in_keys = list(planner.in_keys)
        self.out_keys = list(planner.out_keys)
        self._queue: list[tuple[torch.Tensor, torch.Tensor]] = []
        self._expected: torch.Tensor | None = None
        self._plan: TensorDictBase | None = None
        self.planned_calls = 0
        self.open_loop_calls = 0

    def reset_queue(self) -> None:
        """Drops the queued actions: the next call plans."""
        self._queue, self._expected, self._plan = [], None, None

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
        action_key = self.planner.action_key
        if self.open_loop and self._queue and self._follows_prediction(tensordict):
            action, self._expected = self._queue.pop(0)
            self.open_loop_calls += 1
            tensordict.set(action_key, action)
            return tensordict.set(self.plan_key, self._plan.clone())
        self.reset_queue()
        out = self.planner(tensordict)
        self.planned_calls += 1
        if not self.open_loop:
            return out
        name = type(self).__name__
        plan = out.get(self.plan_key, None)
        predicted = None if plan is None else plan.get("observations", None)
        if predicted is not None:
            distance = _plan_entry(
                out, _as_key(self.plan_key, "min_distance"), name, "its smallest distance"
            )
            if bool(distance > self.margin):
                actions = _plan_entry(out, _as_key(self.plan_key, "actions"), name, "the plan")
                self._queue = [(actions[i], predicted[i]) for i in range(1, actions.shape[0])]
            self._expected = predicted[0]
            self._plan = plan.clone()
        return out


class FallbackPlanner(TensorDictModuleBase):
    """A planner whose action is replaced by a fallback's where its plan is not predicted safe.

    After ``primary`` plans, where its plan's smallest predicted constraint distance (read from
    its output, ``("plan", "min_distance")``) is not above ``margin``, the action of
    ``fallback`` (e.g. the random-shooting safeguard of Step II, which can choose any action)
    is used instead. ``fallback_key`` (bool, batch shape) tells where; the primary's other
    outputs (its ``choice``, its plan) are kept as they are. To label a mixture's choice SAFE
    where the fallback acted, follow this module with a
    :class:`~torchrl_safe.actors.ChoiceOverride` (in a ``TensorDictSequential``), as Step III
    does.

    .. math::

        a = \\begin{cases} a_\\text{primary} & \\text{if } \\min_i d(\\hat s_{t+i}) >
            \\text{margin} \\\\ a_\\text{fallback} & \\text{otherwise} \\end{cases}

    Args:
        primary (TensorDictModuleBase): a planner writing its plan to the tensordict
            (:class:`~torchrl_safe.planners.ChoicePlanner`,
            :class:`~torchrl_safe.planners.RandomShootingPlanner`).
        fallback (TensorDictModuleBase): what acts where the primary's plan is not safe.
        margin (float): the predicted distance a plan must keep.

    Keyword Args:
        action_key (NestedKey): the action. Default ``"action"``.
        min_distance_key (NestedKey): the primary's predicted smallest distance. Default
            ``("plan", "min_distance")``.
        fallback_key (NestedKey): where the bool "the fallback acted" is written. Default
            ``"expert_fallback"``.

    ``fallback_calls`` counts the batch elements the fallback acted on.

    Reference: Algorithm 3 of the thesis (what runs in the real env must be predicted safe).

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_safe.envs import LearnedModelEnv, make_constraint, make_env
        >>> from torchrl_safe.models import DynamicsModel
        >>> from torchrl_safe.planners import ChoicePlanner, RandomShootingPlanner
        >>> from torchrl_safe.transforms import ConstraintDistance
        >>> real = make_env("reacher", seed=0)
        >>> model_env = TransformedEnv(
        ...     LearnedModelEnv(DynamicsModel(8, 2, hidden_sizes=(32,)), real, task="reacher"),
        ...     ConstraintDistance(make_constraint("reacher")),
        ... )
        >>> free = TensorDictModule(torch.nn.Linear(8, 2), ["observation"], ["action"])
        >>> safe = TensorDictModule(torch.nn.Linear(8, 2), ["observation"], ["action"])
        >>> expert = FallbackPlanner(
        ...     ChoicePlanner(model_env, [free, safe], planning_horizon=5, num_candidates=8),
        ...     RandomShootingPlanner(model_env, planning_horizon=5, num_candidates=50),
        ... )
        >>> td = expert(real.reset())
        >>> td["expert_fallback"].dtype, td["action"].shape
        (torch.bool, torch.Size([2]))
    """

    def __init__(
        self,
        primary: TensorDictModuleBase,
        fallback: TensorDictModuleBase,
        margin: float = 0.0,
        *,
        action_key: NestedKey = "action",
        min_distance_key: NestedKey = ("plan", "min_distance"),
        fallback_key: NestedKey = "expert_fallback",
    ):
        super().__init__()
        if not margin >= 0:
            raise ValueError(f"margin must be >= 0, got {margin!r}.")
        self.primary = primary
        self.fallback = fallback
        self.margin = float(margin)
        self.action_key = action_key
        self.min_distance_key = min_distance_key
        self.fallback_key = fallback_key
        self.in_keys = list(primary.in_keys)
        self.out_keys = list(dict.fromkeys([*primary.out_keys, action_key, fallback_key]))
        self.fallback_calls = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.primary(tensordict)
        distance = _plan_entry(
            out, self.min_distance_key, type(self).__name__, "the plan's smallest distance"
        )
        unsafe = ~(distance > self.margin)
        if bool(unsafe.any()):
            self.fallback_calls += int(unsafe.sum())
            action = out.get(self.action_key)
            # a shallow copy: the fallback's own outputs (its plan) stay out of ``out``
            backup = self.fallback(tensordict.copy()).get(self.action_key)
            mask = unsafe.reshape(*unsafe.shape, *(1,) * (action.dim() - unsafe.dim()))
            out.set(self.action_key, torch.where(mask, backup, action))
        return out.set(self.fallback_key, unsafe)
