"""``LearnedModelEnv``: a learned dynamics model as a batched TorchRL env."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite
from torchrl.envs import EnvBase
from torchrl.envs.model_based import ModelBasedEnvBase

from torchrl_safe.envs.registry import get_task

__all__ = [
    "LearnedModelEnv",
    "ENSEMBLE_MODES",
    "BatchedImagination",
    "POINTWISE_IN_TIME",
    "is_pointwise_in_time",
]

#: how an ensemble model is used: a member per trajectory, or the members' mean.
ENSEMBLE_MODES = ("per_trajectory", "mean")

#: The class attribute by which a ``Transform`` declares that it is point-wise in time: its
#: public ``forward`` on a transition tensordict ``[*B, k]`` (root = states and actions,
#: ``"next"`` = what the env's step returned) writes the same ``"next"`` entries as its step
#: inside a ``TransformedEnv`` would, for every step at once. That holds for a transform whose
#: step output depends on the current transition only (no state kept across steps, no
#: transformed inputs): :class:`~torchrl_safe.transforms.ConstraintDistance` and
#: :class:`~torchrl_safe.transforms.PotentialFieldReward` set it; a stateful transform such as
#: :class:`~torchrl_safe.transforms.ViolationCounter` does not. A subclass that changes how
#: the transform steps must set it back to ``False``.
POINTWISE_IN_TIME = "pointwise_in_time"

TensorDictFn = Callable[[TensorDictBase], torch.Tensor]
#: per-step actions: ``(t, state) -> action [*B, *A]``, ``state`` holding the predicted state
ActionFn = Callable[[int, TensorDictBase], torch.Tensor]


def is_pointwise_in_time(transform) -> bool:
    """Whether ``transform`` declares :data:`POINTWISE_IN_TIME` (``True``, not just truthy)."""
    return getattr(transform, POINTWISE_IN_TIME, False) is True


@runtime_checkable
class BatchedImagination(Protocol):
    """A model env that imagines ``k`` steps of a batch of states in one call.

    Implemented by :class:`LearnedModelEnv`; see
    :meth:`LearnedModelEnv.imagine_transitions` for the contract. Planners use it where the
    env (and every transform over it, see :data:`POINTWISE_IN_TIME`) allows, and step the env
    with ``env.step`` otherwise.
    """

    def imagine_transitions(
        self,
        start: TensorDictBase,
        actions: torch.Tensor | ActionFn,
        *,
        horizon: int | None = None,
    ) -> TensorDictBase: ...


class LearnedModelEnv(ModelBasedEnvBase):
    """A learned dynamics model as a TorchRL env, with the task's reward and termination.

    One step maps a batch of states and actions to predicted next states,

    .. math::

        \\hat s_{t+1} = \\hat f(s_t, a_t), \\qquad
        r_t = R(s_t, a_t, \\hat s_{t+1}), \\qquad d_t = D(s_t, a_t, \\hat s_{t+1}),

    where :math:`\\hat f` is the dynamics model and :math:`R`, :math:`D` are the task's torch
    reward and termination functions (:class:`~torchrl_safe.envs.TaskSpec`), so predicted
    trajectories are ranked by the real task reward, as PETS-style planners do. Context keys
    (``goal``, ``obstacles``) are carried forward unchanged. The specs are those of the real env
    (observation, context keys, action, reward, done), so the transforms of the real env
    (:class:`~torchrl_safe.transforms.ConstraintDistance`,
    :class:`~torchrl_safe.transforms.PotentialFieldReward`,
    :class:`~torchrl_safe.transforms.ViolationCounter`) run unchanged on top of it, on
    predicted states.

    The env is not batch-locked: it steps tensordicts of any batch size, e.g. the ``N``
    candidate trajectories of a planner. :meth:`reset` starts from the states given in the
    tensordict (a planner copies one real state ``N`` times); without states it draws them from
    ``initial_states`` (real states, e.g. from a replay buffer). Without either, only the
    automatic partial resets of a rollout that continues past a predicted ``done`` are
    possible; they restart the finished trajectories from zero states (planners ignore what
    follows a ``done``).

    With an ensemble (``dynamics_model.ensemble_size > 1``), ``ensemble_mode="per_trajectory"``
    draws a member per trajectory at reset (the ``"ensemble_member"`` entry, carried through the
    episode; PETS's TS-:math:`\\infty`) unless the reset tensordict gives it; a planner that
    wants all members replicates its candidates once per member and sets the entry itself.
    ``ensemble_mode="mean"`` steps with the members' mean.

    Planners imagine through the public batched hook :meth:`imagine_transitions` (``k`` steps
    of a batch in one call, the same values as ``k`` calls of ``env.step``) rather than
    ``step``; see :class:`BatchedImagination`.

    Args:
        dynamics_model (DynamicsModel): the model; it must offer
            ``predict(observation, action, member=None, member_mode=None)`` returning
            ``(next_observation, variance)``, and ``ensemble_size``.
        base_env (EnvBase): the real env whose specs are copied (any env of
            :func:`~torchrl_safe.envs.make_env` works).

    Keyword Args:
        task (str): the task whose ``reward_fn``, ``termination_fn`` and ``context_keys`` are
            used; or give those three directly.
        reward_fn, termination_fn: torch functions of a transition tensordict.
        context_keys (sequence of NestedKey): entries copied unchanged from step to step.
        observation_key (NestedKey): the entry the model predicts. Default ``"observation"``.
        ensemble_mode (str): ``"per_trajectory"`` (default) or ``"mean"``.
        initial_states (TensorDictBase): real states to draw from when :meth:`reset` is given
            none. Must hold the observation and context keys.
        batch_size (torch.Size): the default batch size. Default ``[]``.
        device: the env's device. Default: the model's.

    Reference: Algorithm 3 of the thesis (the learned dynamics :math:`\\hat f` used by MPC in
    Steps II and III).

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_safe.envs import make_env
        >>> from torchrl_safe.models import DynamicsModel
        >>> real = make_env("reacher", seed=0)
        >>> model = DynamicsModel(8, 2, hidden_sizes=(32,))
        >>> starts = real.rollout(10)
        >>> env = LearnedModelEnv(model, real, task="reacher", initial_states=starts)
        >>> check_env_specs(env)
        >>> td = env.reset(starts[0].expand(5).clone())  # 5 copies of one real state
        >>> env.rollout(4, auto_reset=False, tensordict=td)["next", "reward"].shape
        torch.Size([5, 4, 1])
    """

    def __init__(
        self,
        dynamics_model,
        base_env: EnvBase,
        *,
        task: str | None = None,
        reward_fn: TensorDictFn | None = None,
        termination_fn: TensorDictFn | None = None,
        context_keys: Sequence[NestedKey] | None = None,
        observation_key: NestedKey = "observation",
        ensemble_mode: str = "per_trajectory",
        initial_states: TensorDictBase | None = None,
        batch_size: torch.Size | Sequence[int] | None = None,
        device=None,
    ):
        if task is not None:
            spec = get_task(task)
            reward_fn = spec.reward_fn if reward_fn is None else reward_fn
            termination_fn = spec.termination_fn if termination_fn is None else termination_fn
            context_keys = spec.context_keys if context_keys is None else context_keys
        if reward_fn is None or termination_fn is None:
            raise ValueError(
                "LearnedModelEnv needs the task's reward and termination: give task= (one of "
                "the registered names) or both reward_fn= and termination_fn=."
            )
        if ensemble_mode not in ENSEMBLE_MODES:
            raise ValueError(
                f"ensemble_mode must be one of {ENSEMBLE_MODES}, got {ensemble_mode!r}."
            )
        if not hasattr(dynamics_model, "predict"):
            raise TypeError(
                "dynamics_model must offer predict(observation, action, member=None, "
                f"member_mode=None), as DynamicsModel does; got {type(dynamics_model).__name__}."
            )
        if device is None:
            param = next(iter(dynamics_model.parameters()), None)
            device = param.device if param is not None else base_env.device
        batch_size = torch.Size([] if batch_size is None else batch_size)
        super().__init__(dynamics_model, device=device, batch_size=batch_size)
        self.reward_fn = reward_fn
        self.termination_fn = termination_fn
        self.observation_key = observation_key
        self.context_keys = list(context_keys or ())
        self.ensemble_mode = ensemble_mode
        self.member_key = "ensemble_member"
        self.ensemble_size = int(getattr(dynamics_model, "ensemble_size", 1))
        self._set_specs(base_env)
        self.initial_states = None
        if initial_states is not None:
            missing = [k for k in self.state_keys if k not in initial_states.keys(True)]
            if missing:
                raise KeyError(f"initial_states lacks the entries {missing} that a state needs.")
            states = initial_states.select(*self.state_keys).reshape(-1).to(self.device).clone()
            states.names = None  # a rollout's "time" name must not leak into reset states
            self.initial_states = states

    @property
    def state_keys(self) -> list[NestedKey]:
        """The entries that make a state: the observation and the context keys."""
        return [self.observation_key, *self.context_keys]

    @property
    def uses_members(self) -> bool:
        return self.ensemble_size > 1 and self.ensemble_mode == "per_trajectory"

    def _set_specs(self, base_env: EnvBase) -> None:
        observation = base_env.observation_spec
        missing = [k for k in self.state_keys if k not in observation.keys(True)]
        if missing:
            raise KeyError(
                f"base_env's observation spec lacks {missing}; it has "
                f"{list(observation.keys(True, True))}."
            )
        # keep only what a model predicts or carries: the transforms on top add their own keys
        obs_spec = Composite(
            {k: observation[k].clone() for k in self.state_keys}, shape=observation.shape
        )
        if self.uses_members:
            obs_spec[self.member_key] = Bounded(
                0, self.ensemble_size - 1, shape=(), dtype=torch.int64
            )
        batch = self.batch_size

        def expand(spec):
            spec = spec.clone().to(self.device)
            return spec.expand(*batch, *spec.shape) if batch else spec

        self.observation_spec = expand(obs_spec)
        # the same entries as a state: a reset given states keeps them (TransformedEnv passes
        # only state entries on to the base env's reset), and steps read them
        self.state_spec = expand(obs_spec)
        self.action_spec = expand(base_env.full_action_spec[base_env.action_key])
        self.reward_spec = expand(base_env.full_reward_spec[base_env.reward_key])
        done = base_env.full_done_spec
        self.done_spec = expand(
            Composite({k: done[k].clone() for k in done.keys()}, shape=done.shape)
        )

    # -- stepping -------------------------------------------------------------------------
    def predict_next(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The model's next observation for the states and actions of ``tensordict``."""
        member = tensordict.get(self.member_key, None) if self.uses_members else None
        return self.predict_tensors(
            tensordict.get(self.observation_key), tensordict.get(self.action_key), member
        )

    def predict_tensors(
        self, observation: torch.Tensor, action: torch.Tensor, member: torch.Tensor | None = None
    ) -> torch.Tensor:
        """:meth:`predict_next` on tensors (``member``: the ensemble member per element)."""
        mode = "index" if member is not None else ("mean" if self.ensemble_size > 1 else None)
        next_obs, _ = self.world_model.predict(observation, action, member=member, member_mode=mode)
        return next_obs

    def task_outputs(self, transition: TensorDictBase) -> TensorDictBase:
        """Writes ``reward``, ``terminated``, ``done`` (and ``truncated``) into ``"next"``.

        ``transition`` holds the states, actions and predicted next states of any batch shape
        (one step of ``N`` candidates, or ``N x k`` steps at once).
        """
        next_td = transition.get("next")
        batch = transition.batch_size
        next_td.set("reward", self.reward_fn(transition).reshape(*batch, 1))
        terminated = self.termination_fn(transition).reshape(*batch, 1)
        next_td.set("terminated", terminated)
        next_td.set("done", terminated.clone())
        if "truncated" in self.done_spec.keys():
            next_td.set("truncated", torch.zeros_like(terminated))
        return transition

    # -- batched imagination ----------------------------------------------------------------
    def imagine_transitions(
        self,
        start: TensorDictBase,
        actions: torch.Tensor | ActionFn,
        *,
        horizon: int | None = None,
    ) -> TensorDictBase:
        """``k`` imagined steps from ``start``, as one transition tensordict ``[*B, k]``.

        The public batched-imagination hook (:class:`BatchedImagination`). The model rolls
        the ``k`` steps in one call of its ``predict_sequence`` where it has one
        (:meth:`~torchrl_safe.models.DynamicsModel.predict_sequence`: the normalisers folded
        into the layers, the inputs centred once for the whole rollout; equal to stepping to
        float rounding), else is stepped with ``predict`` ``k`` times; then the
        task's reward and termination (:meth:`task_outputs`) run once on all ``B x k``
        transitions. The result holds, like a rollout of
        :meth:`~torchrl.envs.EnvBase.step` calls stacked along a last batch dim, the
        observation, context keys, ensemble member and action at the root and the predicted
        observation, the carried entries, ``reward``, ``terminated``, ``done`` (and
        ``truncated``) in ``"next"``: the values ``env.step`` gives step by step (tested).
        Every trajectory runs the full horizon, past a predicted ``done`` (planners mask what
        follows it). The transforms of a ``TransformedEnv`` over this env are not applied:
        those that are point-wise in time (:data:`POINTWISE_IN_TIME`) can be, with their
        ``forward`` on the result (:func:`torchrl_safe.planners.imagine_transitions` does).

        Args:
            start (TensorDictBase): the start states, batch ``[*B]``: the observation, the
                context keys and, for a ``"per_trajectory"`` ensemble, ``"ensemble_member"``
                (without it the members' mean is used). Not modified.
            actions (Tensor or callable): the action sequences ``[*B, k, *action_shape]``, or
                ``(t, state) -> action [*B, *action_shape]``, called at each step with the
                predicted state (a policy reads it).

        Keyword Args:
            horizon (int): ``k``; required with a callable, else read from ``actions``.

        Examples:
            >>> import torch
            >>> from torchrl_safe.envs import make_env
            >>> from torchrl_safe.models import DynamicsModel
            >>> real = make_env("reacher", seed=0)
            >>> env = LearnedModelEnv(DynamicsModel(8, 2, hidden_sizes=(32,)), real, task="reacher")
            >>> start = real.reset().expand(5).clone()
            >>> out = env.imagine_transitions(start, env.action_spec.rand((5, 3)))
            >>> out.batch_size, out["next", "reward"].shape
            (torch.Size([5, 3]), torch.Size([5, 3, 1]))
        """
        obs_key = self.observation_key
        if obs_key not in start.keys(True):
            raise KeyError(
                f"{type(self).__name__}.imagine_transitions: start lacks {obs_key!r}; its keys "
                f"are {list(start.keys(True, True))}."
            )
        batch = start.batch_size
        dim = len(batch)
        if isinstance(actions, torch.Tensor):
            if (
                actions.dim() <= dim
                or actions.shape[:dim] != batch
                or (horizon is not None and actions.shape[dim] != horizon)
            ):
                k = "k" if horizon is None else str(horizon)
                raise ValueError(
                    f"{type(self).__name__}.imagine_transitions: actions must have the shape "
                    f"[*B, {k}, *action_shape] with B = {list(batch)}, got "
                    f"{list(actions.shape)}."
                )
            horizon = actions.shape[dim]
        elif not callable(actions):
            raise TypeError(
                "actions must be a tensor [*B, k, *action_shape] or a callable "
                f"(t, state) -> action; got {type(actions).__name__}."
            )
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be an int >= 1, got {horizon!r}.")
        carried = [k for k in self.context_keys if k in start.keys(True)]
        if self.uses_members and self.member_key in start.keys():
            carried.append(self.member_key)
        state = start.select(obs_key, *carried)
        if isinstance(actions, torch.Tensor):
            obs, taken = self._model_steps(state, actions, horizon)  # [*B, k + 1, obs]
        else:
            obs, taken = self._policy_steps(state, actions, horizon, carried)
        steps = torch.Size([*batch, horizon])
        # the context is constant in time: expanded views, no copies
        context = {
            k: start.get(k).unsqueeze(dim).expand(*steps, *start.get(k).shape[dim:])
            for k in carried
        }
        transitions = TensorDict(
            {
                obs_key: obs.narrow(dim, 0, horizon),
                self.action_key: taken,
                **context,
            },
            steps,
        )
        transitions.set(
            "next", TensorDict({obs_key: obs.narrow(dim, 1, horizon), **context}, steps)
        )
        return self.task_outputs(transitions)

    def _sequence_fn(self):
        """The model's batched rollout (``predict_sequence``, as :class:`DynamicsModel` offers),
        or ``None`` for a model that only steps (then :meth:`predict_tensors`, ``k`` times)."""
        fn = getattr(self.world_model, "predict_sequence", None)
        return fn if callable(fn) else None

    def _member_of(self, state):
        return state.get(self.member_key, None) if self.uses_members else None

    def _model_steps(self, state, sequences, horizon):
        # precomputed sequences: the model alone, on tensors
        obs = state.get(self.observation_key)
        member = self._member_of(state)
        dim = state.batch_dims
        rollout = self._sequence_fn()
        if rollout is not None:
            # one call for all k steps: normalisers folded, inputs centred once
            predicted = rollout(obs, sequences, member)  # [*B, k, obs]
            return torch.cat([obs.unsqueeze(dim), predicted], dim), sequences
        observations, taken = [obs], []
        for t in range(horizon):
            action = sequences.select(dim, t)
            obs = self.predict_tensors(obs, action, member)
            observations.append(obs)
            taken.append(action)
        return torch.stack(observations, dim), torch.stack(taken, dim)

    def _policy_steps(self, state, action_fn, horizon, carried):
        # actions from a function of the state (a policy): one small tensordict per step
        obs_key = self.observation_key
        rollout = self._sequence_fn()
        dim = state.batch_dims
        if rollout is not None:
            taken = []

            def actions(t, obs):
                current = state.select(*carried).set(obs_key, obs)
                action = action_fn(t, current)
                taken.append(action)
                return action

            obs = state.get(obs_key)
            predicted = rollout(obs, actions, self._member_of(state), horizon=horizon)
            return torch.cat([obs.unsqueeze(dim), predicted], dim), torch.stack(taken, dim)
        observations, taken = [state.get(obs_key)], []
        for t in range(horizon):
            action = action_fn(t, state)
            state.set(self.action_key, action)
            taken.append(action)
            next_obs = self.predict_next(state)
            state = state.select(*carried).set(obs_key, next_obs)
            observations.append(next_obs)
        return torch.stack(observations, dim), torch.stack(taken, dim)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        out = TensorDict(
            {self.observation_key: self.predict_next(tensordict)}, batch, device=self.device
        )
        carried = self.context_keys + ([self.member_key] if self.uses_members else [])
        for key in carried:
            value = tensordict.get(key, None)
            if value is not None:
                out.set(key, value)
        transition = tensordict.select(*self.state_keys, self.action_key, strict=False)
        transition.set("next", out)
        return self.task_outputs(transition).get("next")

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        given = tensordict is not None and self.observation_key in tensordict.keys(True)
        if given:
            batch = tensordict.batch_size
            state = tensordict.select(*self.state_keys).clone()
            missing = [k for k in self.state_keys if k not in state.keys(True)]
            if missing:
                raise KeyError(f"LearnedModelEnv.reset: the given states lack {missing}.")
        elif self.initial_states is None and tensordict is not None and "_reset" in tensordict:
            # an automatic partial reset inside a rollout (TorchRL's planners keep rolling
            # trajectories past a predicted done and mask their later rewards): restart the
            # finished ones from zero states, since no real state is at hand
            batch = tensordict.batch_size
            state = self.observation_spec.zero(batch[: len(batch) - len(self.batch_size)])
            state = state.select(*self.state_keys)
        else:
            if self.initial_states is None:
                raise ValueError(
                    "LearnedModelEnv.reset needs the start states in the tensordict "
                    f"({self.state_keys}) or initial_states= at construction."
                )
            batch = tensordict.batch_size if tensordict is not None else self.batch_size
            n = self.initial_states.shape[0]
            index = torch.randint(n, batch, device=self.device)
            state = self.initial_states[index.reshape(-1)].reshape(batch)
        if self.uses_members:
            member = tensordict.get(self.member_key, None) if tensordict is not None else None
            if member is None:
                member = torch.randint(self.ensemble_size, batch, device=self.device)
            state.set(self.member_key, member)
        for key, spec in self.full_done_spec.items():
            state.set(
                key, torch.zeros(*batch, *spec.shape[len(self.batch_size) :], dtype=spec.dtype)
            )
        return state.to(self.device)
