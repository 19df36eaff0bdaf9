"""Imagined rollouts on a model env without the per-step machinery of ``EnvBase.rollout``.

``EnvBase.step`` re-checks specs, completes done flags and copies the step into a ``"next"``
sub-tensordict; ``rollout`` then stacks a whole tensordict per step. A planner needs none of
that: it needs the summed reward, the done flags and (for safety) the constraint distance of
``N x k`` imagined steps. :func:`imagine` has two ways to get them, with the same results:

* **batched** (used when it applies): the dynamics model is stepped ``k`` times on tensors
  alone; then the task's reward and termination and every transform of the env run *once*
  on the ``[N, k]`` tensordict of all imagined transitions. This is exact for a
  :class:`~torchrl_safe.envs.LearnedModelEnv` whose transforms are point-wise in time, i.e.
  use TorchRL's default ``Transform._step`` (``_call`` on the next state, as
  ``ConstraintDistance`` and ``PotentialFieldReward`` do) and transform no inputs. The
  per-step cost is then the model's forward pass and little else.
* **step by step** otherwise (a transform with its own ``_step``, such as the stateful
  ``ViolationCounter``, or any other env): the env's own ``_step`` is called each step (for a
  :class:`~torchrl.envs.TransformedEnv`, the base env's step followed by every transform's
  ``_step``, exactly as ``env.step`` does) and only the needed tensors are kept.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase, Transform, TransformedEnv
from torchrl.envs.transforms import Compose

from torchrl_safe.envs import LearnedModelEnv

__all__ = ["imagine", "Imagined", "mask_after_done", "pointwise_model_env", "rank_safe_first"]

ActionFn = Callable[[int, TensorDictBase], torch.Tensor] | torch.Tensor


class Imagined:
    """Per-step tensors of an imagined rollout, each of shape ``[*batch, horizon, ...]``."""

    def __init__(self, actions, rewards, dones, distances, extras, observations=None):
        self.observations = observations  # the predicted next observations
        self.actions = actions
        self.rewards = rewards
        self.dones = dones
        self.distances = distances
        self.extras = extras

    def returns(self) -> torch.Tensor:
        """Summed reward per trajectory, ignoring rewards after the first ``done``."""
        return mask_after_done(self.rewards, self.dones).sum(-1)

    def min_distance(self) -> torch.Tensor | None:
        """Smallest predicted constraint distance per trajectory (up to its first ``done``)."""
        if self.distances is None:
            return None
        alive = mask_after_done(torch.ones_like(self.distances), self.dones).bool()
        return torch.where(alive, self.distances, torch.full_like(self.distances, torch.inf)).amin(
            -1
        )


def rank_safe_first(
    returns: torch.Tensor, min_distance: torch.Tensor | None, margin: float | None
) -> torch.Tensor:
    """Scores that rank every candidate keeping ``min_distance > margin`` above every other.

    Within each group the order is by return. With ``margin=None`` (or no distances) the
    returns are the scores.
    """
    if margin is None or min_distance is None:
        return returns
    safe = min_distance > margin
    span = (returns.amax(-1, keepdim=True) - returns.amin(-1, keepdim=True)) + 1.0
    return torch.where(safe, returns, returns - span)


def mask_after_done(values: torch.Tensor, dones: torch.Tensor) -> torch.Tensor:
    """Zeroes the entries that follow the first ``done`` along the last dim (the step at which
    ``done`` is first set is kept), as TorchRL's planners do."""
    done = dones.to(torch.int64)
    already_done = done.cumsum(-1) > done
    return torch.where(already_done, torch.zeros_like(values), values)


def _scalar_per_step(value: torch.Tensor, batch_dims: int) -> torch.Tensor:
    # rewards and done flags are [*B, 1]; distances [*B]: bring all to [*B]
    return value.reshape(*value.shape[:batch_dims], -1)[..., 0]


def _leaf_transforms(transform: Transform) -> list[Transform]:
    if isinstance(transform, Compose):
        return [leaf for t in transform.transforms for leaf in _leaf_transforms(t)]
    return [transform]


def pointwise_model_env(env: EnvBase):
    """``(model_env, transforms)`` if ``env`` can be imagined in batch (see the module doc),
    else ``None``."""
    transforms: list[Transform] = []
    while isinstance(env, TransformedEnv):
        transforms = _leaf_transforms(env.transform) + transforms
        env = env.base_env
    if not isinstance(env, LearnedModelEnv):
        return None
    for t in transforms:
        if type(t)._step is not Transform._step or list(getattr(t, "in_keys_inv", []) or []):
            return None
    return env, transforms


def imagine(
    env: EnvBase,
    start: TensorDictBase,
    horizon: int,
    action_fn: ActionFn,
    *,
    action_key: NestedKey = "action",
    reward_key: NestedKey = "reward",
    done_key: NestedKey = "done",
    distance_key: NestedKey | None = "constraint_distance",
    extra_fn: Callable[[int, TensorDictBase], torch.Tensor] | None = None,
) -> Imagined:
    """Rolls ``start`` (a batch of states) ``horizon`` steps through ``env``.

    ``action_fn(t, td)`` gives the action of step ``t`` from the current state tensordict (a
    policy reads ``td``); precomputed sequences are given as a tensor ``[*B, k, *A]`` instead,
    which lets the batched path step the model on tensors alone. All trajectories run
    the full horizon; :meth:`Imagined.returns` masks what follows a predicted ``done``.

    Args:
        env (EnvBase): a batch-unlocked env, usually a (transformed)
            :class:`~torchrl_safe.envs.LearnedModelEnv`.
        start (TensorDictBase): the states to start from, batch ``[*B]``.
        horizon (int): number of imagined steps ``k``.
        action_fn (callable or Tensor): ``(t, td) -> action`` of shape ``[*B, *action_shape]``,
            or the action sequences ``[*B, k, *action_shape]``.

    Keyword Args:
        action_key, reward_key, done_key: the env's keys.
        distance_key (NestedKey): the constraint distance written by the env or a transform;
            ``None`` (or absent from the env's output) to skip it.
        extra_fn (callable): ``(t, td) -> tensor`` recorded per step (e.g. a choice).
    """
    batched = pointwise_model_env(env)
    if batched is not None:
        return _imagine_batched(
            *batched,
            start,
            horizon,
            action_fn,
            action_key=action_key,
            reward_key=reward_key,
            done_key=done_key,
            distance_key=distance_key,
            extra_fn=extra_fn,
        )
    if isinstance(action_fn, torch.Tensor):
        sequences = action_fn

        def action_fn(t, _):
            return sequences[..., t, :]

    batch_dims = start.batch_dims
    td = start
    actions, rewards, dones, distances, extras, observations = [], [], [], [], [], []
    for t in range(horizon):
        action = action_fn(t, td)
        td = td.set(action_key, action)
        if extra_fn is not None:
            extras.append(extra_fn(t, td))
        actions.append(action)
        next_td = env._step(td)
        observations.append(next_td.get("observation", None))
        rewards.append(_scalar_per_step(next_td.get(reward_key), batch_dims))
        dones.append(_scalar_per_step(next_td.get(done_key), batch_dims))
        if distance_key is not None:
            distance = next_td.get(distance_key, None)
            if distance is not None:
                distances.append(_scalar_per_step(distance, batch_dims))
        td = next_td
    stack = lambda xs: torch.stack(xs, dim=batch_dims) if xs else None  # noqa: E731
    return Imagined(
        actions=stack(actions),
        rewards=stack(rewards),
        dones=stack(dones),
        distances=stack(distances) if len(distances) == horizon else None,
        extras=stack(extras),
        observations=stack(observations) if all(o is not None for o in observations) else None,
    )


def _model_steps(model_env, state, sequences, horizon):
    """Precomputed action sequences: the model alone, on tensors. Returns k + 1 observations."""
    obs = state.get(model_env.observation_key)
    member = state.get(model_env.member_key, None) if model_env.uses_members else None
    observations, actions = [obs], []
    for t in range(horizon):
        action = sequences[..., t, :]
        obs = model_env.predict_tensors(obs, action, member)
        observations.append(obs)
        actions.append(action)
    return observations, actions, []


def _policy_steps(model_env, state, action_fn, horizon, carried, action_key, extra_fn):
    """Actions from a function of the state (a policy): one small tensordict per step."""
    if isinstance(action_fn, torch.Tensor):
        sequences = action_fn

        def action_fn(t, _):
            return sequences[..., t, :]

    obs_key = model_env.observation_key
    observations, actions, extras = [state.get(obs_key)], [], []
    for t in range(horizon):
        action = action_fn(t, state)
        state.set(action_key, action)
        if extra_fn is not None:
            extras.append(extra_fn(t, state))
        actions.append(action)
        next_obs = model_env.predict_next(state)
        state = state.select(*carried).set(obs_key, next_obs)
        observations.append(next_obs)
    return observations, actions, extras


def _imagine_batched(
    model_env,
    transforms,
    start: TensorDictBase,
    horizon: int,
    action_fn: ActionFn,
    *,
    action_key,
    reward_key,
    done_key,
    distance_key,
    extra_fn,
) -> Imagined:
    batch = start.batch_size
    obs_key = model_env.observation_key
    carried = [k for k in model_env.state_keys[1:] if k in start.keys(True)]
    if model_env.uses_members and model_env.member_key in start.keys():
        carried.append(model_env.member_key)
    state = start.select(obs_key, *carried)
    if isinstance(action_fn, torch.Tensor) and extra_fn is None:
        observations, actions, extras = _model_steps(model_env, state, action_fn, horizon)
    else:
        observations, actions, extras = _policy_steps(
            model_env, state, action_fn, horizon, carried, action_key, extra_fn
        )
    dim = len(batch)
    obs = torch.stack(observations, dim=dim)  # [*B, k + 1, obs]
    steps = torch.Size([*batch, horizon])
    context = {
        k: start.get(k).unsqueeze(dim).expand(*steps, *start.get(k).shape[dim:]) for k in carried
    }
    traj = TensorDict(
        {obs_key: obs.narrow(dim, 0, horizon), action_key: torch.stack(actions, dim), **context},
        steps,
    )
    traj.set("next", TensorDict({obs_key: obs.narrow(dim, 1, horizon), **context}, steps))
    model_env.task_outputs(traj)
    next_td = traj.get("next")
    for t in transforms:  # what each transform's default _step does, for all steps at once
        next_td = t._call(next_td)
    rewards = _scalar_per_step(next_td.get(reward_key), dim + 1)
    dones = _scalar_per_step(next_td.get(done_key), dim + 1)
    distance = next_td.get(distance_key, None) if distance_key is not None else None
    return Imagined(
        actions=traj.get(action_key),
        rewards=rewards,
        dones=dones,
        distances=None if distance is None else _scalar_per_step(distance, dim + 1),
        extras=torch.stack(extras, dim) if extras else None,
        observations=obs.narrow(dim, 1, horizon),
    )
