"""Cost handling shared by the constrained losses: validation, reshaping, GAE on the cost."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value import GAE

from torchrl_safe._utils import check_positive

__all__ = ["CostCriticMixin", "episode_cost_estimate"]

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


def make_cost_gae(cost_critic, keys, *, gamma: float, lmbda: float, **gae_kwargs) -> GAE:
    """TorchRL's GAE with the cost in the place of the reward, on a loss's ``tensor_keys``.

    Bootstrapping follows TorchRL: a ``terminated`` step stops it, a step that is only
    ``done`` (truncated by a time limit) bootstraps from the cost critic at the next state.
    ``gae_kwargs`` are other keyword arguments of :class:`~torchrl.objectives.value.GAE`.
    """
    gae_kwargs.pop("value_network", None)
    # the targets are regression labels: no gradient should flow through them
    gae_kwargs["differentiable"] = False
    gae = GAE(gamma=gamma, lmbda=lmbda, value_network=cost_critic, **gae_kwargs)
    set_gae_keys(gae, keys, cost=True)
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


class CostCriticMixin:
    """What a constrained loss with a cost critic and a cost GAE needs besides its parent.

    The host is a TorchRL ``LossModule`` with ``cost_critic_network``, ``loss_critic_type``
    and ``tensor_keys`` holding ``cost``, ``cost_value``, ``cost_advantage``,
    ``cost_value_target``, ``reward``, ``done`` and ``terminated``. It sets
    ``_cost_value_estimator`` to ``None`` before ``LossModule.__init__`` and builds it in its
    ``make_value_estimator`` with :func:`make_cost_gae`.
    """

    @property
    def cost_value_estimator(self) -> GAE:
        """TorchRL's GAE run on the cost with the cost critic (built on first use)."""
        # no class-level default: nn.Module keeps the GAE in _modules, which a class
        # attribute of the same name would shadow
        if getattr(self, "_cost_value_estimator", None) is None:
            self.make_value_estimator()
        return self._cost_value_estimator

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
        """Whether the GAE outputs are there already (the targets, and the advantages)."""
        keys = self.tensor_keys
        needed = [keys.value_target, keys.cost_value_target]
        if advantages:
            needed += [keys.advantage, keys.cost_advantage]
        present = tensordict.keys(True)
        return all(k in present for k in needed)

    def _cost_critic_loss(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The elementwise regression loss of the cost critic on its (detached) target."""
        keys = self.tensor_keys
        target = tensordict.get(keys.cost_value_target).detach()
        critic = self.cost_critic_network
        prediction = critic(tensordict.select(*critic.in_keys, strict=False)).get(keys.cost_value)
        return distance_loss(target, prediction, loss_function=self.loss_critic_type)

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
