"""The env and the networks of the on-policy constrained baselines (CPO, PPO-Lagrangian).

:func:`make_onpolicy_env` stacks ``make_env(task)`` copies in a TorchRL ``SerialEnv`` and adds
what the baselines read from the collected data: the
:class:`~torchrl_safe.transforms.ViolationCounter`'s ``episode_violations`` and
``total_violations``, and the running episode cost ``episode_cost`` (TorchRL's ``RewardSum``
on the cost, through :class:`CostSum`). :func:`make_onpolicy_agent` builds the policy and the
two critics.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale
from torchrl.data import TensorSpec
from torchrl.envs import Compose, EnvBase, RewardSum, SerialEnv, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ValueOperator

from recipes.common.factories import mlp_over, tanh_normal_actor
from torchrl_safe.envs import make_env
from torchrl_safe.transforms import ViolationCounter

__all__ = ["CostSum", "find_violation_counter", "make_onpolicy_agent", "make_onpolicy_env"]


class CostSum(RewardSum):
    """TorchRL's :class:`~torchrl.envs.RewardSum` over an observation entry such as ``cost``.

    Compatibility shim for torchrl 0.14.1: ``RewardSum`` sums any entry along an episode
    and resets it per element, but it looks the summed entry up in the env's *reward* spec
    (for the spec of its output and for the first reset's zeros), while the cost is an
    observation, where TorchRL's own ``SafetyGymnasiumWrapper`` and ``make_env`` put it. This
    subclass takes that spec from the observation spec instead; the summing, the partial
    resets and the keys are ``RewardSum``'s.

    Args:
        in_keys (list of NestedKey): the observation entries to sum. Default: ``["cost"]``.
        out_keys (list of NestedKey): the running sums. Default: ``["episode_cost"]``.

    Examples:
        >>> env = make_env("reacher", seed=0)
        >>> env.append_transform(CostSum())  # doctest: +ELLIPSIS
        TransformedEnv(...)
        >>> td = env.rollout(3)
        >>> td["next", "episode_cost"].shape
        torch.Size([3])
        >>> env.close()
    """

    def __init__(
        self,
        in_keys: Sequence | None = None,
        out_keys: Sequence | None = None,
    ):
        in_keys = ["cost"] if in_keys is None else list(in_keys)
        out_keys = ["episode_cost"] if out_keys is None else list(out_keys)
        super().__init__(in_keys=in_keys, out_keys=out_keys)

    def _summed_specs(self) -> dict:
        observation_spec = self.parent.full_observation_spec
        specs = {}
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            if in_key not in observation_spec.keys(True, True):
                raise KeyError(
                    f"CostSum sums {in_key!r}, which is not in the env's observation spec."
                )
            specs[out_key] = observation_spec[in_key].clone()
        return specs

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        for out_key, spec in self._summed_specs().items():
            observation_spec[out_key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec: TensorSpec) -> TensorSpec:
        # a state entry, as RewardSum's: the collector carries the running sum between steps
        state_spec = input_spec["full_state_spec"]
        for out_key, spec in self._summed_specs().items():
            state_spec[out_key] = spec
        input_spec["full_state_spec"] = state_spec
        return input_spec

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        # RewardSum takes the zeros of a first reset from the reward spec: give it the sum's
        if any(key not in tensordict.keys(True) for key in self.out_keys):
            tensordict = tensordict.clone(False)
            for out_key, spec in self._summed_specs().items():
                if out_key not in tensordict.keys(True):
                    tensordict.set(out_key, spec.zero())
        return super()._reset(tensordict, tensordict_reset)


def make_onpolicy_env(
    task: str, num_envs: int, seed: int, *, device=None, constrained: bool = True
) -> TransformedEnv:
    """``num_envs`` copies of ``make_env(task)`` in a :class:`~torchrl.envs.SerialEnv`.

    On top: ``ViolationCounter.from_cost("cost")`` (a
    :class:`~torchrl_safe.transforms.ViolationCounter`; writes
    ``violation``, ``episode_violations`` and ``total_violations``; the total is in its
    ``state_dict``, see :func:`find_violation_counter`) and :class:`CostSum`
    (``episode_cost``). Serial rather than parallel workers: the task steps cost far less than
    a process hop, and the machine stays free.

    Examples:
        >>> env = make_onpolicy_env("reacher", num_envs=2, seed=0)
        >>> td = env.rollout(3)
        >>> td.batch_size, td["next", "total_violations"].shape, td["next", "episode_cost"].shape
        (torch.Size([2, 3]), torch.Size([2, 3]), torch.Size([2, 3]))
        >>> env.close()
    """
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}.")
    create = functools.partial(make_env, task, constrained, device=device)
    env = TransformedEnv(
        SerialEnv(num_envs, create),
        Compose(
            ViolationCounter.from_cost("cost"),
            CostSum(in_keys=["cost"], out_keys=["episode_cost"]),
        ),
    )
    env.set_seed(seed)
    return env


def _transforms(env: EnvBase):
    """Every transform of ``env``: its chain, nested Composes and wrapped TransformedEnvs."""
    while isinstance(env, TransformedEnv):
        stack = [env.transform]
        while stack:
            transform = stack.pop(0)
            if isinstance(transform, Compose):
                stack[:0] = list(transform)
            elif isinstance(transform, Transform):
                yield transform
        env = env.base_env


def find_violation_counter(env: EnvBase) -> ViolationCounter:
    """The :class:`~torchrl_safe.transforms.ViolationCounter` among ``env``'s transforms.

    Searched in the env's transform chain (in a ``Compose`` or not) and those of the
    TransformedEnvs it wraps; a batched env's workers are not searched (each would hold its
    own count).

    Raises:
        LookupError: if there is none, or more than one (the count would be ambiguous).
    """
    found = [t for t in _transforms(env) if isinstance(t, ViolationCounter)]
    if len(found) != 1:
        raise LookupError(
            f"expected one ViolationCounter in the env's transforms, found {len(found)}; "
            "build the env with make_onpolicy_env or append one."
        )
    return found[0]


def make_onpolicy_agent(
    env: EnvBase,
    hidden_sizes: Sequence[int],
    activation: str = "tanh",
    in_keys: Sequence[str] = ("observation",),
    init_scale: float = 0.5,
    *,
    features=None,
):
    """A tanh-Gaussian policy, a reward critic and a cost critic for ``env``.

    The policy's standard deviation (before the tanh) is a learned, state-independent
    parameter starting at ``init_scale``, as usual for TRPO-style methods: the trust region
    then also bounds how fast exploration shrinks. The policy writes ``action_log_prob``
    (PPO's ratio needs the collector's log-probabilities). The three networks share no
    parameters (CPO updates the policy and the critics separately). All are initialised
    on the env's fake tensordict and moved to its device.

    Returns:
        ``(actor, critic, cost_critic)``: the critics write ``state_value`` and ``cost_value``.
    """
    if not init_scale > 0:
        raise ValueError(f"init_scale must be > 0, got {init_scale!r}.")
    in_keys = list(in_keys)
    action_spec = env.action_spec_unbatched
    act_dim = action_spec.shape[-1]
    scale = AddStateIndependentNormalScale(act_dim, init_value=math.log(init_scale))
    net = mlp_over(env, in_keys, act_dim, hidden_sizes, activation, scale, features=features)
    actor = tanh_normal_actor(net, in_keys, action_spec, return_log_prob=True)

    def critic(out_key: str) -> ValueOperator:
        mlp = mlp_over(env, in_keys, 1, hidden_sizes, activation, features=features)
        return ValueOperator(mlp, in_keys=in_keys, out_keys=[out_key])

    value, cost_value = critic("state_value"), critic("cost_value")
    if env.device is not None:
        actor, value, cost_value = (m.to(env.device) for m in (actor, value, cost_value))
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = env.fake_tensordict()
        actor(td)
        value(td)
        cost_value(td)
    return actor, value, cost_value
