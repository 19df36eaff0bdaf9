"""Shields: a policy's action gated by a safety check, with another policy as the fallback,
and the relabelling of a mixture's choice where a fallback acted."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_safe._utils import check_int
from torchrl_safe.actors.mixture import SAFE

__all__ = ["ShieldedPolicy", "ChoiceOverride"]


#: what a choice is, for error messages
_CHOICE_HINT = "(a sub-policy index: FREE = 0, SAFE = 1)"


def _override(td: TensorDictBase, where: torch.Tensor, choice_key: NestedKey, choice: int):
    current = td.get(choice_key)
    td.set(choice_key, torch.where(where, torch.full_like(current, choice), current))


class ChoiceOverride(TensorDictModuleBase):
    """Sets a mixture's choice to one sub-policy wherever a bool entry says it acted.

    .. math::

        m \\leftarrow \\begin{cases} \\text{choice} & \\text{where flag} \\\\ m &
            \\text{elsewhere} \\end{cases}

    In Step III the expert is a :class:`~torchrl_safe.planners.ChoicePlanner` whose action is
    replaced by the Step II safeguard's where no choice sequence is predicted safe
    (:class:`~torchrl_safe.planners.FallbackPlanner`, which writes ``"expert_fallback"``);
    there the state is labelled :data:`~torchrl_safe.actors.SAFE`, the sub-policy that imitates
    that safeguard. Chain it after the planner: ``TensorDictSequential(expert,
    ChoiceOverride("expert_fallback"))``. Where ``flag_key`` is absent it does nothing; where
    the flag is set but ``choice_key`` is absent it raises a ``KeyError``.

    Args:
        flag_key (NestedKey): a bool entry of the batch shape.
        choice (int): the index written where the flag is set. Default :data:`SAFE` (1).

    Keyword Args:
        choice_key (NestedKey): the choice entry. Default ``"choice"``.

    Reference: thesis section 4.4.3 (the choice labels of Step III).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> flag = torch.tensor([True, False, False])
        >>> td = TensorDict({"choice": torch.tensor([0, 0, 1]), "expert_fallback": flag}, [3])
        >>> ChoiceOverride("expert_fallback")(td)["choice"]
        tensor([1, 0, 1])
    """

    def __init__(
        self, flag_key: NestedKey, choice: int = SAFE, *, choice_key: NestedKey = "choice"
    ):
        super().__init__()
        self.flag_key = flag_key
        self.choice = check_int(
            "choice", choice, minimum=0, owner=type(self).__name__, hint=_CHOICE_HINT
        )
        self.choice_key = choice_key
        self.in_keys = [flag_key, choice_key]
        self.out_keys = [choice_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        flag = tensordict.get(self.flag_key, None)
        if flag is None or not bool(flag.any()):
            return tensordict
        if self.choice_key not in tensordict.keys(True):
            raise KeyError(
                f"{type(self).__name__}: {self.flag_key!r} is set but there is no "
                f"{self.choice_key!r} to relabel; the keys are {list(tensordict.keys(True, True))}."
            )
        _override(tensordict, flag.reshape(tensordict.batch_size), self.choice_key, self.choice)
        return tensordict

    def extra_repr(self) -> str:
        return f"flag_key={self.flag_key!r}, choice={self.choice}"


class ShieldedPolicy(TensorDictModuleBase):
    """A policy whose action runs only where it is predicted safe, else a fallback's.

    .. math::

        a = \\begin{cases} \\pi(s) & \\text{if safe}(s, \\pi(s)) \\\\
            \\pi_{\\text{fallback}}(s) & \\text{otherwise} \\end{cases}

    ``is_safe`` is typically a :class:`~torchrl_safe.planners.PredictedSafety`. The policy's
    other outputs (e.g. a mixture's ``choice``) are kept; ``override_key`` (bool, batch shape)
    tells where the fallback acted, and with ``fallback_choice`` set, ``choice_key`` is set to
    it there (for a :class:`~torchrl_safe.actors.MixtureActor` whose fallback is its SAFE
    policy: ``fallback_choice=SAFE``).

    Args:
        policy (TensorDictModuleBase): the policy to shield.
        fallback (TensorDictModuleBase): what acts where ``policy``'s action is not safe.
        is_safe (callable): ``td -> bool tensor`` of the batch shape, ``td`` holding the
            proposed action.

    Keyword Args:
        action_key, override_key, choice_key (NestedKey): the keys. Defaults ``"action"``,
            ``"shield_override"``, ``"choice"``.
        fallback_choice (int): the choice index of ``fallback`` in a mixture; ``None``
            (default) leaves ``choice_key`` alone.

    ``fallback_calls`` counts the batch elements the fallback acted on. Shields chain: a
    fallback may itself be a ``ShieldedPolicy`` (say pi_safe, shielded by an MPC planner), so
    that no action runs unchecked.

    Reference: thesis section 4.4.2 (what runs in the real env must be predicted safe).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> push = TensorDictModule(lambda x: torch.ones_like(x), ["observation"], ["action"])
        >>> stop = TensorDictModule(lambda x: torch.zeros_like(x), ["observation"], ["action"])
        >>> below_one = lambda td: (td["observation"] + td["action"]).abs().amax(-1) < 1
        >>> shielded = ShieldedPolicy(push, stop, below_one)
        >>> td = shielded(TensorDict({"observation": torch.tensor([[-0.5], [0.5]])}, [2]))
        >>> td["action"].squeeze(-1), td["shield_override"], shielded.fallback_calls
        (tensor([1., 0.]), tensor([False,  True]), 1)
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        fallback: TensorDictModuleBase,
        is_safe: Callable[[TensorDictBase], torch.Tensor],
        *,
        action_key: NestedKey = "action",
        override_key: NestedKey = "shield_override",
        choice_key: NestedKey = "choice",
        fallback_choice: int | None = None,
    ):
        super().__init__()
        name = type(self).__name__
        if not callable(is_safe):
            raise TypeError(f"{name}: is_safe must be a callable td -> bool tensor.")
        if fallback_choice is not None:
            check_int("fallback_choice", fallback_choice, minimum=0, owner=name, hint=_CHOICE_HINT)
        self.policy = policy
        self.fallback = fallback
        self.is_safe = is_safe
        self.action_key = action_key
        self.override_key = override_key
        self.choice_key = choice_key
        self.fallback_choice = fallback_choice
        self.fallback_calls = 0
        self.in_keys = list(dict.fromkeys([*policy.in_keys, *fallback.in_keys]))
        self.out_keys = list(dict.fromkeys([*policy.out_keys, action_key, override_key]))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        proposed = self.policy(tensordict.copy())
        safe = self.is_safe(proposed).reshape(tensordict.batch_size)
        for key in self.policy.out_keys:
            tensordict.set(key, proposed.get(key))
        if not bool(safe.all()):
            self.fallback_calls += int((~safe).sum())
            fallback = self.fallback(tensordict.copy()).get(self.action_key)
            action = proposed.get(self.action_key)
            mask = safe.reshape(*safe.shape, *(1,) * (action.dim() - safe.dim()))
            tensordict.set(self.action_key, torch.where(mask, action, fallback))
            if self.fallback_choice is not None and self.choice_key in tensordict.keys(True):
                _override(tensordict, ~safe, self.choice_key, self.fallback_choice)
        return tensordict.set(self.override_key, ~safe)
