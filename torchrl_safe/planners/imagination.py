"""Imagined rollouts on a model env, as one ``[*B, k]`` transition tensordict.

A planner needs the rewards, done flags and (for safety) constraint distances of ``B x k``
imagined steps, not ``EnvBase.rollout``'s per-step machinery. :func:`imagine_transitions`
gets them in one of two ways, with the same values:

* **batched**, when the base env implements the public batched-imagination hook
  (:class:`~torchrl_safe.envs.learned_model_env.BatchedImagination`, as
  :class:`~torchrl_safe.envs.LearnedModelEnv` does) and every transform over it declares that
  it is point-wise in time (:data:`~torchrl_safe.envs.learned_model_env.POINTWISE_IN_TIME`, as
  ``ConstraintDistance`` and ``PotentialFieldReward`` do): the env's
  :meth:`~torchrl_safe.envs.LearnedModelEnv.imagine_transitions` steps the model ``k`` times
  and fills in the task's reward and termination for all steps at once; then each transform's
  public ``forward`` runs once on the ``[*B, k]`` transitions.
* **step by step** otherwise (a stateful transform such as ``ViolationCounter``, or any other
  env, e.g. another ``ModelBasedEnvBase``): the public ``env.step`` and
  :func:`~torchrl.envs.utils.step_mdp`, ``k`` times, and the steps stacked along a new last
  batch dim, as ``env.rollout`` stacks them.

Keys are read from the transitions as TorchRL's ``CEMPlanner`` reads its rollout: the reward
is ``("next", "reward")``, the done flag ``("next", "done")``, the distance
``("next", "constraint_distance")``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase, Transform, TransformedEnv
from torchrl.envs.transforms import Compose
from torchrl.envs.utils import step_mdp

from torchrl_safe.envs.learned_model_env import BatchedImagination, is_pointwise_in_time

__all__ = [
    "imagine",
    "imagine_transitions",
    "Imagined",
    "mask_after_done",
    "pointwise_model_env",
    "rank_safe_first",
    "best_candidate",
    "NonFinitePlanError",
]

ActionFn = Callable[[int, TensorDictBase], torch.Tensor]


def _read(transitions: TensorDictBase, key: NestedKey, name: str) -> torch.Tensor:
    value = transitions.get(key, None)
    if value is None:
        raise KeyError(
            f"{name}={key!r} is not in the imagined transitions; it is a key of the "
            "transition tensordict (as in TorchRL's CEMPlanner), e.g. ('next', 'reward'). "
            f"The transitions hold {list(transitions.keys(True, True))}."
        )
    return value


class NonFinitePlanError(RuntimeError):
    """Every candidate plan of some state had a non-finite prediction (NaN or inf).

    Raised by the planners rather than acting on a plan the model cannot score: a model that
    predicts non-finite states or returns for all candidates is broken (its training diverged,
    say), not merely uncertain.
    """


def _scalar_per_step(value: torch.Tensor, batch_dims: int) -> torch.Tensor:
    # rewards and done flags are [*B, k, 1]; distances [*B, k]: bring all to [*B, k]
    return value.reshape(*value.shape[:batch_dims], -1)[..., 0]


class Imagined:
    """Per-step tensors of an imagined rollout, each ``[*B, k, ...]``, and its transitions.

    Args:
        transitions (TensorDictBase): the ``[*B, k]`` output of :func:`imagine_transitions`.

    Keyword Args:
        action_key, reward_key, done_key (NestedKey): keys of ``transitions``.
        distance_key (NestedKey): the constraint distance; ``None``, or absent from the
            transitions, leaves :attr:`distances` ``None``.
        observation_key (NestedKey): the predicted next observation; :attr:`observations` is
            ``None`` where it is absent.
    """

    def __init__(
        self,
        transitions: TensorDictBase,
        *,
        action_key: NestedKey = "action",
        reward_key: NestedKey = ("next", "reward"),
        done_key: NestedKey = ("next", "done"),
        distance_key: NestedKey | None = ("next", "constraint_distance"),
        observation_key: NestedKey = ("next", "observation"),
    ):
        dims = transitions.batch_dims
        self.transitions = transitions
        self.actions = _read(transitions, action_key, "action_key")
        self.rewards = _scalar_per_step(_read(transitions, reward_key, "reward_key"), dims)
        self.dones = _scalar_per_step(_read(transitions, done_key, "done_key"), dims)
        distance = None if distance_key is None else transitions.get(distance_key, None)
        self.distances = None if distance is None else _scalar_per_step(distance, dims)
        self.observations = transitions.get(observation_key, None)

    def returns(self) -> torch.Tensor:
        """Summed reward per trajectory, ignoring rewards after the first ``done``."""
        return mask_after_done(self.rewards, self.dones).sum(-1)

    def finite(self) -> torch.Tensor:
        """``[*B]`` bool: the trajectory's predictions are all usable numbers.

        That is: every entry of every predicted observation along the horizon is finite,
        the return is finite, and the smallest distance is neither NaN nor ``-inf`` (``+inf``
        is a distance: no unsafe set). Without observations only the return and distance
        are checked. The observations are checked through their sum per trajectory, which is
        not finite whenever one entry is not (nor when the sum overflows, which only a model
        that has diverged predicts): one reduction instead of a mask of every entry.
        """
        ok = torch.isfinite(self.returns())
        if self.observations is not None:
            dims = self.transitions.batch_dims  # [*B, k]: every entry of every step
            ok = ok & torch.isfinite(self.observations.flatten(dims - 1).sum(-1))
        distance = self.min_distance()
        if distance is not None:
            ok = ok & ~torch.isnan(distance) & (distance > -torch.inf)
        return ok

    def min_distance(self) -> torch.Tensor | None:
        """Smallest predicted constraint distance per trajectory (up to its first ``done``)."""
        if self.distances is None:
            return None
        alive = mask_after_done(torch.ones_like(self.distances), self.dones).bool()
        return torch.where(alive, self.distances, torch.full_like(self.distances, torch.inf)).amin(
            -1
        )


def rank_safe_first(
    returns: torch.Tensor,
    min_distance: torch.Tensor | None,
    margin: float | None,
    *,
    finite: torch.Tensor | None = None,
) -> torch.Tensor:
    """Scores that rank every candidate keeping ``min_distance > margin`` above every other.

    Within each group the order is by return. With ``margin=None`` (or no distances) the
    returns are the scores. Candidates where ``finite`` (same shape as ``returns``) is
    ``False`` score ``-inf``, below every other, and do not enter the other candidates'
    scores (a NaN return would otherwise make every score NaN, and ``argmax`` ranks NaN
    highest). Where all are finite the scores are those without ``finite``.
    """
    if finite is not None:
        # stand-in for the unusable returns: the smallest usable one, so that the span
        # below is that of the usable candidates
        fill = torch.where(finite, returns, torch.inf).amin(-1, keepdim=True)
        returns = torch.where(finite, returns, fill)
    if margin is None or min_distance is None:
        scores = returns
    else:
        safe = min_distance > margin
        span = (returns.amax(-1, keepdim=True) - returns.amin(-1, keepdim=True)) + 1.0
        scores = torch.where(safe, returns, returns - span)
    if finite is not None:
        scores = torch.where(finite, scores, -torch.inf)
    return scores


def best_candidate(
    returns: torch.Tensor,
    min_distance: torch.Tensor | None,
    margin: float | None,
    finite: torch.Tensor,
    *,
    owner: str = "the planner",
) -> torch.Tensor:
    """The index (``[*B]``) of the best candidate along the last dim, by :func:`rank_safe_first`.

    A candidate whose ``finite`` is ``False`` is never chosen; if that holds for every
    candidate of some batch element, a :class:`NonFinitePlanError` says so (``owner`` names
    the planner in the message).
    """
    usable = finite.any(-1)
    if not bool(usable.all()):
        bad, total = int((~usable).sum()), usable.numel()
        raise NonFinitePlanError(
            f"{owner}: the model predicted non-finite (NaN or inf) states, returns or "
            f"distances for all {finite.shape[-1]} candidate plans of {bad} of the {total} "
            "states planned from, so no plan can be chosen. Check the dynamics model: its "
            "training may have diverged (DynamicsTrainer warns when it does), or the states "
            "may lie far outside its training data."
        )
    return rank_safe_first(returns, min_distance, margin, finite=finite).argmax(-1)


def mask_after_done(values: torch.Tensor, dones: torch.Tensor) -> torch.Tensor:
    """Zeroes the entries that follow the first ``done`` along the last dim (the step at which
    ``done`` is first set is kept), as TorchRL's planners do."""
    done = dones.to(torch.int64)
    already_done = done.cumsum(-1) > done
    return torch.where(already_done, torch.zeros_like(values), values)


def _leaf_transforms(transform: Transform) -> list[Transform]:
    if isinstance(transform, Compose):
        return [leaf for t in transform.transforms for leaf in _leaf_transforms(t)]
    return [transform]


def pointwise_model_env(env: EnvBase) -> tuple[BatchedImagination, list[Transform]] | None:
    """``(base_env, transforms)`` if ``env`` can be imagined in batch, else ``None``.

    That is: ``env`` is a :class:`~torchrl_safe.envs.learned_model_env.BatchedImagination`
    env, or a (nested) ``TransformedEnv`` over one whose every transform is point-wise in time
    (:func:`~torchrl_safe.envs.learned_model_env.is_pointwise_in_time`). ``transforms`` are
    in the order the env applies them.
    """
    transforms: list[Transform] = []
    while isinstance(env, TransformedEnv):
        transforms = _leaf_transforms(env.transform) + transforms
        env = env.base_env
    if not isinstance(env, BatchedImagination):
        return None
    if not all(is_pointwise_in_time(t) for t in transforms):
        return None
    return env, transforms


def imagine_transitions(
    env: EnvBase,
    start: TensorDictBase,
    horizon: int,
    actions: torch.Tensor | ActionFn,
    *,
    action_key: NestedKey = "action",
) -> TensorDictBase:
    """Rolls ``start`` (a batch of states ``[*B]``) ``horizon`` steps through ``env``.

    Returns the ``[*B, k]`` transition tensordict (states and actions at the root, what the
    env's step returned in ``"next"``), batched or step by step (see the module doc); the two
    give the same values. All trajectories run the full horizon, past a predicted ``done``.

    Args:
        env (EnvBase): a batch-unlocked env, usually a (transformed)
            :class:`~torchrl_safe.envs.LearnedModelEnv`.
        start (TensorDictBase): the states to start from, batch ``[*B]``. Not modified.
        horizon (int): the number of imagined steps ``k``.
        actions (Tensor or callable): the action sequences ``[*B, k, *action_shape]``, or
            ``(t, state) -> action [*B, *action_shape]``, ``state`` holding the current
            (predicted) state; a policy reads it.

    Keyword Args:
        action_key (NestedKey): where the step-by-step path writes the action.
    """
    parts = pointwise_model_env(env)
    if parts is not None:
        base, transforms = parts
        transitions = base.imagine_transitions(start, actions, horizon=horizon)
        for transform in transforms:  # each transform's step, for all k steps at once
            transitions = transform(transitions)
        return transitions
    return _step_by_step(env, start, horizon, actions, action_key)


def _step_by_step(env, start, horizon, actions, action_key) -> TensorDictBase:
    dim = start.batch_dims
    if isinstance(actions, torch.Tensor):
        sequences = actions

        def actions(t, _):
            return sequences.select(dim, t)

    td = start.copy()  # the caller's tensordict gets no action
    steps = []
    for t in range(horizon):
        td.set(action_key, actions(t, td))
        td = env.step(td)
        steps.append(td)
        td = step_mdp(td, keep_other=True, exclude_action=True)
    # the root of the first step holds what the caller gave, later ones what the env returned:
    # keep the entries all steps share
    shared = set.intersection(*(set(s.exclude("next").keys(True, True)) for s in steps))
    keys = [k for k in steps[0].exclude("next").keys(True, True) if k in shared]
    return torch.stack([s.select(*keys, "next") for s in steps], dim=dim)


def imagine(
    env: EnvBase,
    start: TensorDictBase,
    horizon: int,
    actions: torch.Tensor | ActionFn,
    *,
    action_key: NestedKey = "action",
    reward_key: NestedKey = ("next", "reward"),
    done_key: NestedKey = ("next", "done"),
    distance_key: NestedKey | None = ("next", "constraint_distance"),
    observation_key: NestedKey = ("next", "observation"),
) -> Imagined:
    """:func:`imagine_transitions`, read into per-step tensors (:class:`Imagined`).

    Args:
        env, start, horizon, actions: as in :func:`imagine_transitions`.

    Keyword Args:
        action_key (NestedKey): the env's action.
        reward_key, done_key (NestedKey): keys of the transitions, as ``CEMPlanner``'s
            ``reward_key``. Defaults ``("next", "reward")``, ``("next", "done")``.
        distance_key (NestedKey): the constraint distance written by the env or a transform;
            ``None`` (or absent from the transitions) to skip it.
        observation_key (NestedKey): the predicted next observation.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_safe.envs import LearnedModelEnv, make_constraint, make_env
        >>> from torchrl_safe.models import DynamicsModel
        >>> from torchrl_safe.transforms import ConstraintDistance
        >>> real = make_env("reacher", seed=0)
        >>> env = TransformedEnv(
        ...     LearnedModelEnv(DynamicsModel(8, 2, hidden_sizes=(32,)), real, task="reacher"),
        ...     ConstraintDistance(make_constraint("reacher")),
        ... )
        >>> start = real.reset().expand(10).clone()
        >>> imagined = imagine(env, start, 4, env.action_spec.rand((10, 4)))
        >>> imagined.returns().shape, imagined.min_distance().shape
        (torch.Size([10]), torch.Size([10]))
    """
    transitions = imagine_transitions(env, start, horizon, actions, action_key=action_key)
    return Imagined(
        transitions,
        action_key=action_key,
        reward_key=reward_key,
        done_key=done_key,
        distance_key=distance_key,
        observation_key=observation_key,
    )
