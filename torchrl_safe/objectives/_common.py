"""What the objectives share: the cost's handling and the trust-region losses' plumbing.

The constrained losses (CPO, PPO-Lagrangian) share the cost's validation, reshaping and GAE
(:class:`CostCriticMixin`); the losses whose policy moves by a trust-region step (TRPO, CPO)
share their networks' checks, keys, reward GAE and critic regression
(:class:`_TrustRegionLossBase`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, distance_loss
from torchrl.objectives.value import GAE

from torchrl_safe._utils import check_positive

__all__ = ["CostCriticMixin", "episode_cost_estimate"]

#: the distances TorchRL's ``distance_loss`` offers for a critic's regression
CRITIC_LOSS_TYPES = ("l2", "l1", "smooth_l1")

#: floor of the standard deviation when advantages are standardised: a batch whose cost is
#: identically zero has a zero-variance cost advantage, and dividing by 0 would give NaN.
STD_FLOOR = 1e-4


def check_cost_limit(cost_limit) -> float:
    """``cost_limit`` as a finite float ``>= 0``, or a ValueError naming it."""
    return check_positive(
        "cost_limit", cost_limit, allow_zero=True, hint="(a limit on the expected episode cost)"
    )


def read_next_cost(
    tensordict: TensorDictBase,
    cost_key: NestedKey,
    reward_key: NestedKey,
    loss_name: str,
) -> torch.Tensor:
    """``("next", cost_key)`` shaped and typed like ``("next", reward_key)``.

    The cost is ``[*B]`` as TorchRL's ``SafetyGymnasiumWrapper`` writes it (float64 there)
    or already ``[*B, 1]``; the value estimators need the reward layout ``[*B, 1]``.
    """
    key = unravel_key(("next", cost_key))
    cost = tensordict.get(key, None)
    if cost is None:
        raise KeyError(
            f"{loss_name} needs the per-step cost at {key!r} in its input tensordict, but it "
            f"is missing; set the key with {loss_name}.set_keys(cost=...) or cost_key=..."
        )
    reward_key = unravel_key(("next", reward_key))
    reward = tensordict.get(reward_key, None)
    target_shape = tensordict.batch_size + (1,) if reward is None else reward.shape
    dtype = torch.get_default_dtype() if reward is None else reward.dtype
    if cost.shape == target_shape[:-1]:
        cost = cost.unsqueeze(-1)
    elif cost.shape != target_shape:
        raise ValueError(
            f"{loss_name}: the cost at {key!r} must have shape {tuple(target_shape[:-1])} or "
            f"{tuple(target_shape)} (the reward's), got {tuple(cost.shape)}."
        )
    return cost.to(dtype)


def pop_cost_hyperparams(hyperparams: dict) -> tuple[float, float]:
    """Removes ``cost_gamma`` and ``cost_lmbda`` from ``hyperparams`` and returns them.

    Each defaults to the reward's (``gamma``, ``lmbda``; else 0.99 and 0.95), which stay in
    ``hyperparams`` for the reward estimator.
    """
    cost_gamma = hyperparams.pop("cost_gamma", None)
    cost_lmbda = hyperparams.pop("cost_lmbda", None)
    if cost_gamma is None:
        cost_gamma = hyperparams.get("gamma", 0.99)
    if cost_lmbda is None:
        cost_lmbda = hyperparams.get("lmbda", 0.95)
    return cost_gamma, cost_lmbda


def make_gae(value_network, keys, *, cost: bool, gamma: float, lmbda: float, **gae_kwargs) -> GAE:
    """TorchRL's GAE on a loss's ``tensor_keys``: of the reward, or of the cost with ``cost``.

    Bootstrapping follows TorchRL: a ``terminated`` step stops it, a step that is only
    ``done`` (truncated by a time limit) bootstraps from ``value_network`` at the next state.
    ``gae_kwargs`` are other keyword arguments of :class:`~torchrl.objectives.value.GAE`.
    """
    gae_kwargs.pop("value_network", None)
    # the targets are regression labels: no gradient should flow through them
    gae_kwargs["differentiable"] = False
    gae = GAE(gamma=gamma, lmbda=lmbda, value_network=value_network, **gae_kwargs)
    set_gae_keys(gae, keys, cost=cost)
    return gae


def set_gae_keys(gae: GAE | None, keys, *, cost: bool) -> None:
    """Points a GAE at a loss's reward keys, or its cost keys with ``cost`` set.

    ``keys`` is the loss's ``tensor_keys``; the cost ones carry a ``cost_`` prefix.
    """
    if gae is None:
        return
    prefix = "cost_" if cost else ""
    gae.set_keys(
        advantage=getattr(keys, f"{prefix}advantage"),
        value_target=getattr(keys, f"{prefix}value_target"),
        value=getattr(keys, f"{prefix}value"),
        reward=keys.cost if cost else keys.reward,
        done=keys.done,
        terminated=keys.terminated,
    )


def run_cost_gae(
    gae: GAE,
    tensordict: TensorDictBase,
    cost: torch.Tensor,
    cost_key: NestedKey,
) -> None:
    """Runs ``gae`` with the reshaped ``cost`` and writes its two outputs into ``tensordict``.

    The GAE runs on a shallow copy, so the caller's cost entry keeps its own shape.
    """
    work = tensordict.clone(False)
    key = unravel_key(("next", cost_key))
    work.set(key, cost)
    with torch.no_grad():
        gae(work)
    for out_key in (gae.tensor_keys.advantage, gae.tensor_keys.value_target):
        tensordict.set(out_key, work.get(out_key))
    valid = work.get("shifted_valid", None)
    if valid is not None:
        tensordict.set("shifted_valid", valid)


def holds_keys(tensordict: TensorDictBase, keys) -> bool:
    """Whether every one of ``keys`` (nested ones included) is in ``tensordict``."""
    present = tensordict.keys(True)
    return all(k in present for k in keys)


def critic_regression(
    critic: TensorDictModule,
    tensordict: TensorDictBase,
    value_key: NestedKey,
    target_key: NestedKey,
    loss_function: str,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A critic's target (detached), its prediction and their elementwise distance.

    The critic runs on a selection of ``tensordict``, which so receives no prediction.
    """
    target = tensordict.get(target_key).detach()
    prediction = critic(tensordict.select(*critic.in_keys, strict=False)).get(value_key)
    return target, prediction, distance_loss(target, prediction, loss_function=loss_function)


@dataclass
class CostKeys:
    """The cost's tensordict keys, which a constrained loss adds to its parent's.

    It goes first among the bases of the loss's ``_AcceptedKeys``: a dataclass takes its
    bases' fields from the last base on, so the parent's keys keep their order and the
    cost's follow.

    Attributes:
        cost_advantage (NestedKey): the cost advantage. Default: ``"cost_advantage"``.
        cost_value_target (NestedKey): the cost critic's target.
            Default: ``"cost_value_target"``.
        cost_value (NestedKey): the cost critic's output. Default: ``"cost_value"``.
        cost (NestedKey): the per-step cost, under ``"next"``. Default: ``"cost"``.
    """

    cost_advantage: NestedKey = "cost_advantage"
    cost_value_target: NestedKey = "cost_value_target"
    cost_value: NestedKey = "cost_value"
    cost: NestedKey = "cost"


class CostCriticMixin:
    """What a constrained loss with a cost critic and a cost GAE needs besides its parent.

    The host is a TorchRL ``LossModule`` with ``cost_critic_network``, ``loss_critic_type``
    and ``tensor_keys`` holding :class:`CostKeys` and ``reward``, ``done`` and
    ``terminated``. It sets ``_cost_value_estimator`` to ``None`` before
    ``LossModule.__init__`` and builds it in its ``make_value_estimator`` with
    :meth:`_make_cost_value_estimator`.
    """

    @property
    def cost_value_estimator(self) -> GAE:
        """TorchRL's GAE run on the cost with the cost critic (built on first use)."""
        # no class-level default: nn.Module keeps the GAE in _modules, which a class
        # attribute of the same name would shadow
        if getattr(self, "_cost_value_estimator", None) is None:
            self.make_value_estimator()
        return self._cost_value_estimator

    def _make_cost_value_estimator(self, gamma: float, lmbda: float, **gae_kwargs) -> None:
        """Builds the cost GAE (:func:`make_gae`), from the host's ``make_value_estimator``."""
        self._cost_value_estimator = make_gae(
            self.cost_critic_network,
            self.tensor_keys,
            cost=True,
            gamma=gamma,
            lmbda=lmbda,
            **gae_kwargs,
        )

    def _cost_in_keys(self) -> set:
        """The cost critic's inputs and the per-step cost under ``"next"``."""
        cost = self.tensor_keys.cost
        keys = set(self.cost_critic_network.in_keys)
        keys.add(unravel_key(("next", cost)))
        return keys

    def _read_cost(self, tensordict: TensorDictBase) -> torch.Tensor:
        keys = self.tensor_keys
        return read_next_cost(tensordict, keys.cost, keys.reward, type(self).__name__)

    def _compute_cost_advantage(self, tensordict: TensorDictBase, cost: torch.Tensor) -> None:
        run_cost_gae(self.cost_value_estimator, tensordict, cost, self.tensor_keys.cost)

    def _has_targets(self, tensordict: TensorDictBase, *, advantages: bool = True) -> bool:
        """Whether both GAEs' outputs are there already (the targets, and the advantages)."""
        keys = self.tensor_keys
        needed = [keys.value_target, keys.cost_value_target]
        if advantages:
            needed += [keys.advantage, keys.cost_advantage]
        return holds_keys(tensordict, needed)

    def _cost_critic_loss(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The elementwise regression loss of the cost critic on its (detached) target."""
        keys = self.tensor_keys
        _, _, loss = critic_regression(
            self.cost_critic_network,
            tensordict,
            keys.cost_value,
            keys.cost_value_target,
            self.loss_critic_type,
        )
        return loss

    def measure_episode_cost(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`episode_cost_estimate` of a batch, with this loss's cost and done keys.

        A missing cost raises a ``KeyError`` naming the key and the loss.
        """
        keys = self.tensor_keys
        self._read_cost(tensordict)
        return episode_cost_estimate(tensordict, keys.cost, keys.done)


def standardize(x: torch.Tensor) -> torch.Tensor:
    """``(x - mean) / std`` with the std floored at :data:`STD_FLOOR` (finite for constant x)."""
    if x.numel() < 2:
        return x - x.mean()
    return (x - x.mean()) / x.std().clamp_min(STD_FLOOR)


class _TrustRegionLossBase(LossModule):
    """The loss module of a method whose policy moves by a trust-region step (TRPO, CPO).

    Such a loss holds what the step reads and what a gradient moves outside it: the actor
    and the critics (with parameters of their own), the tensordict keys, TorchRL's GAE of
    the reward with the critic, the rows a loss mask keeps, the advantages of the step's
    surrogates and the critic's regression on its GAE target. The step is a separate object
    (see :mod:`torchrl_safe.objectives.trpo_utils`), as TorchRL keeps a target-network
    update out of its losses; the networks therefore run with their own parameters
    (``functional`` is ``False``).

    A subclass passes its networks, the actor first, to ``__init__`` by attribute name, sets
    ``_method`` (named in the errors) and, for more inputs than the reward's, extends
    ``_AcceptedKeys`` and ``_next_keys``; it writes its own :meth:`forward`.
    """

    @dataclass
    class _AcceptedKeys:
        """The reward's tensordict keys of a trust-region loss, configurable with ``set_keys``.

        Attributes:
            advantage (NestedKey): the (reward) advantage. Default: ``"advantage"``.
            value_target (NestedKey): the (reward) critic's target. Default: ``"value_target"``.
            value (NestedKey): the (reward) critic's output. Default: ``"state_value"``.
            action (NestedKey): the action taken. Default: ``"action"``.
            reward (NestedKey): the reward, under ``"next"``. Default: ``"reward"``.
            done (NestedKey): the episode end, under ``"next"``. Default: ``"done"``.
            terminated (NestedKey): the termination (no bootstrap), under ``"next"``.
                Default: ``"terminated"``.
        """

        advantage: NestedKey = "advantage"
        value_target: NestedKey = "value_target"
        value: NestedKey = "state_value"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.GAE

    #: the method named in the errors, e.g. ``"TRPO"``
    _method: str = "a trust-region method"
    #: the names, in ``tensor_keys``, of the entries read under ``"next"``
    _next_keys: tuple[str, ...] = ("reward", "done", "terminated")

    actor_network: TensorDictModule
    critic_network: TensorDictModule

    def __init__(
        self,
        networks: dict[str, TensorDictModule],
        *,
        normalize_advantage: bool,
        loss_critic_type: str,
    ):
        self._in_keys = None
        super().__init__()
        for name, net in networks.items():
            if not isinstance(net, torch.nn.Module):
                raise TypeError(f"{name} must be a TensorDictModule, got {type(net).__name__}.")
        actor = networks["actor_network"]
        if not hasattr(actor, "get_dist"):
            raise TypeError(
                "actor_network must provide get_dist (e.g. a torchrl ProbabilisticActor), "
                f"got {type(actor).__name__}."
            )
        # The policy step moves the actor alone and the regression the critics alone: a shared
        # trunk would be dragged along by the other update.
        for (name_a, net_a), (name_b, net_b) in itertools.combinations(networks.items(), 2):
            ids = {id(p) for p in net_a.parameters()}
            if any(id(p) in ids for p in net_b.parameters()):
                raise ValueError(
                    f"{name_a} and {name_b} share parameters; {self._method} updates them "
                    "separately and needs separate networks."
                )
        if loss_critic_type not in CRITIC_LOSS_TYPES:
            raise ValueError(
                f"loss_critic_type must be 'l2', 'l1' or 'smooth_l1', got {loss_critic_type!r}."
            )
        for name, net in networks.items():
            setattr(self, name, net)
        self._network_names = tuple(networks)
        self.normalize_advantage = bool(normalize_advantage)
        self.loss_critic_type = loss_critic_type

    @property
    def functional(self) -> bool:
        # the policy step writes into the networks' own parameters
        return False

    @property
    def in_keys(self):
        if self._in_keys is None:
            keys = set()
            for name in self._network_names:
                for key in getattr(self, name).in_keys:
                    keys.add(key)
                    keys.add(unravel_key(("next", key)))
            keys.add(self.tensor_keys.action)
            for name in self._next_keys:
                keys.add(unravel_key(("next", getattr(self.tensor_keys, name))))
            self._in_keys = sorted(keys, key=str)
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    @property
    def out_keys(self):
        return self._fixed_out_keys()

    @out_keys.setter
    def out_keys(self, values):
        raise AttributeError(f"{type(self).__name__}.out_keys are fixed.")

    def _fixed_out_keys(self) -> list[str]:
        return ["loss_critic"]

    # -- value estimation -------------------------------------------------------------------

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        set_gae_keys(self._value_estimator, self.tensor_keys, cost=False)
        self._in_keys = None

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """Builds TorchRL's GAE (``gamma``, ``lmbda``: default 0.99 and 0.95; any other
        keyword argument of :class:`~torchrl.objectives.value.GAE`)."""
        if value_type is None:
            value_type = self.default_value_estimator
        if value_type != ValueEstimators.GAE:
            raise NotImplementedError(
                f"{type(self).__name__} supports only ValueEstimators.GAE, got {value_type!r}."
            )
        hp = dict(hyperparams)
        gamma = hp.pop("gamma", 0.99)
        lmbda = hp.pop("lmbda", 0.95)
        self._value_estimator = make_gae(
            self.critic_network, self.tensor_keys, cost=False, gamma=gamma, lmbda=lmbda, **hp
        )
        self.value_type = value_type
        return self

    def compute_advantages(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the advantage and value target into ``tensordict`` (batch ``[*B, T]``)."""
        reward_path = unravel_key(("next", self.tensor_keys.reward))
        if reward_path not in tensordict.keys(True):
            raise KeyError(
                f"{type(self).__name__} needs the reward at {reward_path!r} in its input "
                "tensordict; it is missing."
            )
        with torch.no_grad():
            self.value_estimator(tensordict)
        return tensordict

    def _has_targets(self, tensordict: TensorDictBase, *, advantages: bool = True) -> bool:
        keys = self.tensor_keys
        needed = [keys.value_target, keys.advantage] if advantages else [keys.value_target]
        return holds_keys(tensordict, needed)

    def has_targets(self, tensordict: TensorDictBase) -> bool:
        """Whether ``tensordict`` already holds the advantages and the value targets."""
        # a cost-aware subclass's _has_targets (CostCriticMixin's) checks the cost's too
        return self._has_targets(tensordict)

    # -- what the policy step reads ---------------------------------------------------------

    def valid_rows(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The batch flattened to ``[N]``, without the rows a loss mask marks invalid.

        The masks are those TorchRL's losses honour (``loss_mask_key``, e.g. a collector's
        ``("collector", "mask")``).
        """
        data = tensordict.reshape(-1)
        for mask_key in self._loss_mask_keys():
            mask = data.get(mask_key, None)
            if mask is not None:
                data = data[mask.reshape(data.shape[0], -1).all(-1)]
        return data

    def surrogate_advantages(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, ...]:
        r"""The advantages of the policy step's surrogates, flat and detached.

        Here the reward's alone, :math:`\hat A_R`, standardised with ``normalize_advantage``
        (std floored).
        """
        advantage = tensordict.get(self.tensor_keys.advantage).reshape(-1).detach()
        if self.normalize_advantage:
            advantage = standardize(advantage)
        return (advantage,)


def episode_cost_estimate(
    tensordict: TensorDictBase,
    cost_key: NestedKey = "cost",
    done_key: NestedKey = "done",
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Mean episode cost and length of the policy that collected ``tensordict``.

    A batch of on-policy transitions rarely holds whole episodes (a collector's envs carry
    their episodes across batches), so this is the renewal-reward estimate: with :math:`N`
    transitions, per-step costs :math:`c_t` and :math:`E` episode ends (``("next", done)``),

    .. math::

        \hat J_C = \frac{\sum_t c_t}{E}, \qquad \hat T = \frac{N}{E},

    which is unbiased for fixed-length episodes and consistent otherwise. Without any
    episode end each batch row (the time dimension being the last) counts as one episode.

    Args:
        tensordict (TensorDictBase): transitions with ``("next", cost_key)`` and
            ``("next", done_key)``, batch ``[*B, T]``.
        cost_key (NestedKey): the per-step cost, shape ``[*B, T]`` or ``[*B, T, 1]``.
        done_key (NestedKey): the episode-end flag.

    Returns:
        (torch.Tensor, torch.Tensor): the mean episode cost and the mean episode length.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"next": {"cost": torch.tensor([[0., 1., 1., 0.]]),
        ...                           "done": torch.tensor([[False, True, False, True]])}}, [1, 4])
        >>> episode_cost_estimate(td)
        (tensor(1.), tensor(2.))
    """
    cost_path = unravel_key(("next", cost_key))
    done_path = unravel_key(("next", done_key))
    cost = tensordict.get(cost_path, None)
    if cost is None:
        raise KeyError(f"episode_cost_estimate needs the cost at {cost_path!r}; it is missing.")
    done = tensordict.get(done_path, None)
    if done is None:
        raise KeyError(f"episode_cost_estimate needs {done_path!r}; it is missing.")
    cost = cost.reshape(tensordict.batch_size.numel(), -1).sum(-1).to(torch.get_default_dtype())
    done = done.reshape(tensordict.batch_size.numel(), -1).any(-1)
    steps = torch.tensor(float(cost.numel()), device=cost.device)
    episodes = done.sum().to(cost.dtype)
    if episodes == 0:
        if tensordict.batch_dims == 0:
            episodes = torch.ones((), device=cost.device)
        else:
            episodes = torch.tensor(float(tensordict.batch_size[:-1].numel()), device=cost.device)
    return cost.sum() / episodes, steps / episodes
