"""DAgger (Ross et al. 2011) as a policy a TorchRL collector runs, with a shield on the learner.

:class:`DAggerPolicy` is what acts in the real env during a round: the expert labels every
state, and the executed action is the expert's or the (shielded) learner's. The round loop is
then a plain TorchRL :class:`~torchrl.collectors.Collector` over it, followed by
:func:`aggregate_and_fit` on the labelled batch.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.data import ReplayBuffer

from torchrl_safe._utils import check_int, check_real
from torchrl_safe.actors import ShieldedPolicy

__all__ = ["DAggerPolicy", "aggregate_and_fit", "LEARNER_TRIED", "EXPERT_ACTED"]

#: bool ``[*B]``: the coin chose the learner (probability ``1 - beta``).
LEARNER_TRIED = ("dagger", "learner_tried")
#: bool ``[*B]``: the expert's action was executed (the coin chose it, or the shield refused
#: the learner's).
EXPERT_ACTED = ("dagger", "expert_acted")


def _group(group: str, key: NestedKey) -> tuple[str, ...]:
    key = unravel_key(key)
    return (group, key) if isinstance(key, str) else (group, *key)


def _get(owner: str, td: TensorDictBase, key: NestedKey, who: str) -> torch.Tensor:
    value = td.get(key, None)
    if value is None:
        raise KeyError(
            f"{owner}: the {who} did not write {key!r}; it wrote {list(td.keys(True, True))}."
        )
    return value


class _LearnerLabels(TensorDictModuleBase):
    """Runs the learner and copies its label outputs to ``("learner", key)``.

    The shield then executes (and writes at ``action``) the learner's or the expert's action;
    the copies keep what the learner itself proposed, for the agreement.
    """

    def __init__(self, learner: TensorDictModuleBase, label_keys: list[NestedKey]):
        super().__init__()
        self.learner = learner
        self.label_keys = label_keys
        self.in_keys = list(learner.in_keys)
        copies = [_group("learner", k) for k in label_keys]
        self.out_keys = list(dict.fromkeys([*learner.out_keys, *copies]))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.learner(tensordict)
        for key in self.label_keys:
            out.set(_group("learner", key), _get("DAggerPolicy", out, key, "learner"))
        return out


class _ExpertAction(TensorDictModuleBase):
    """The shield's fallback: the expert's action, already computed, at the action key."""

    def __init__(self, action_key: NestedKey):
        super().__init__()
        self.action_key = action_key
        self.in_keys = [_group("expert", action_key)]
        self.out_keys = [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(self.action_key, tensordict.get(self.in_keys[0]))


class _LearnerGate:
    """The shield's safety check: the learner acts where the coin chose it and it is safe.

    ``is_safe`` is only called when some element tried the learner (it rolls the model out,
    and may draw random numbers: skipping it keeps an expert-only round free of both).
    """

    def __init__(self, is_safe: Callable[[TensorDictBase], torch.Tensor] | None):
        self.is_safe = is_safe

    def __call__(self, tensordict: TensorDictBase) -> torch.Tensor:
        tried = tensordict.get(LEARNER_TRIED)
        if self.is_safe is None or not bool(tried.any()):
            return tried
        batch = tensordict.batch_size
        safe = self.is_safe(tensordict)
        if not isinstance(safe, torch.Tensor) or safe.dtype != torch.bool:
            raise ValueError(
                f"DAggerPolicy: is_safe must return a bool tensor of shape [*B] = "
                f"{list(batch)}, got {type(safe).__name__} {getattr(safe, 'dtype', '')}."
            )
        if safe.shape == (*batch, 1):  # TorchRL's done layout is accepted too
            safe = safe.squeeze(-1)
        if safe.shape != batch:
            raise ValueError(
                f"DAggerPolicy: is_safe must return a bool tensor of shape [*B] = "
                f"{list(batch)}, got {list(safe.shape)}."
            )
        return tried & safe


class DAggerPolicy(TensorDictModuleBase):
    """The executed policy of a DAgger round: the expert labels, the shielded learner may act.

    Ross, Gordon and Bagnell (2011) [RGB11]: in round :math:`i` the executed policy is the
    mixture :math:`\\pi_i = \\beta_i \\pi^* + (1 - \\beta_i) \\hat\\pi_i` of the expert and the
    current learner, every visited state is labelled by the expert, the labelled states are
    aggregated over the rounds, :math:`D = \\bigcup_{j \\le i} D_j`, and the learner is refit
    on :math:`D` (:func:`aggregate_and_fit`). Here, per batch element and step:

    .. math::

        a = \\begin{cases} \\hat\\pi(s) & \\text{if } u \\ge \\beta \\text{ and }
            \\text{is\\_safe}(s, \\hat\\pi(s)) \\\\ \\pi^*(s) & \\text{otherwise}
            \\end{cases}, \\qquad u \\sim U[0, 1)

    with :math:`u` drawn from the policy's own :attr:`generator`. The safety gate is a
    :class:`~torchrl_safe.actors.ShieldedPolicy` with the expert's action as its fallback: a
    learner action runs in the real env only where the model predicts it stays safe (thesis
    Algorithm 3, Steps II and III; ``is_safe`` is a
    :class:`~torchrl_safe.planners.PredictedSafety`), and the expert, a planner that ranks by
    predicted safety, is trusted. Without ``is_safe`` every tried learner action runs.

    A TorchRL collector runs it on the real env (see ``recipes/common/rounds.py``). Every call
    writes, for the state it is given:

    * ``("expert", key)`` for each label key and for ``action_key``: the expert's outputs,
      the labels :meth:`labelled` moves to ``key`` for the loss;
    * ``("learner", key)`` for each label key: what the learner proposed (for the agreement);
    * ``action_key``: the executed action; the learner's other outputs (a mixture's
      ``choice``, ...) at their own keys, as the learner wrote them;
    * :data:`LEARNER_TRIED` and :data:`EXPERT_ACTED` (bool ``[*B]``): what the coin chose,
      and where the expert's action ran.

    It runs under ``torch.no_grad()``; the exploration type is the caller's (a collector's
    ``exploration_type``). The coin's generator is part of :meth:`state_dict` (as extra
    state, with :attr:`beta`), so a checkpoint resumes the same draws.

    Args:
        expert (TensorDictModuleBase or callable): writes ``action_key`` and every label key,
            e.g. an MPC planner; called on a shallow copy of the state.
        learner (TensorDictModuleBase): the policy being learned, as it acts; writes
            ``action_key`` and the label keys, e.g. ``pi_safe`` (Step II) or the
            :class:`~torchrl_safe.actors.MixtureActor` (Step III).

    Keyword Args:
        is_safe (callable, optional): ``is_safe(td) -> bool tensor [*B]`` (or ``[*B, 1]``),
            called on the state holding the learner's outputs, whenever some element tried
            the learner. Default ``None`` (no gate).
        beta (float): :math:`\\beta`, the probability that the expert acts, in [0, 1]; set it
            per round (``policy.beta = p ** i`` is [RGB11]'s decay). Default 1 (expert only).
        label_keys (sequence of NestedKey): the expert's outputs used as labels (a nested key
            goes inside the sequence, ``[("a", "b")]``). Default ``("action",)``; Step III
            uses ``["choice"]``.
        action_key (NestedKey): the executed action. Default ``"action"``.
        seed (int, optional): seeds the coin. Default ``None`` (a seed drawn from torch's
            global generator).

    Reference: thesis Algorithm 3, lines 4-14 (Step II) and 15-26 (Step III); Ross, Gordon
    and Bagnell, "A Reduction of Imitation Learning and Structured Prediction to No-Regret
    Online Learning", AISTATS 2011.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.collectors import Collector
        >>> from torchrl.envs.utils import ExplorationType
        >>> from torchrl_safe.envs import make_env
        >>> env = make_env("reacher", seed=0)
        >>> expert = TensorDictModule(  # damps the joint velocities
        ...     lambda obs: (-0.5 * obs[..., 4:6]).clamp(-1, 1),
        ...     in_keys=["observation"], out_keys=["action"],
        ... )
        >>> learner = TensorDictModule(
        ...     torch.nn.Linear(8, 2), in_keys=["observation"], out_keys=["action"]
        ... )
        >>> policy = DAggerPolicy(expert, learner, beta=0.5, seed=0)
        >>> collector = Collector(
        ...     env, policy, frames_per_batch=10, total_frames=10, use_buffers=False,
        ...     trust_policy=True, exploration_type=ExplorationType.DETERMINISTIC,
        ...     auto_register_policy_transforms=False,
        ... )
        >>> data = next(iter(collector))
        >>> collector.shutdown(close_env=False)
        >>> labels = policy.labelled(data, ["observation", "action"])
        >>> torch.equal(labels["action"], data["expert", "action"])
        True
        >>> sorted(policy.round_report(data))
        ['agreement', 'frames', 'learner_executed', 'learner_rejected', 'learner_tried']
        >>> env.close()
    """

    def __init__(
        self,
        expert: Callable[[TensorDictBase], TensorDictBase],
        learner: TensorDictModuleBase,
        *,
        is_safe: Callable[[TensorDictBase], torch.Tensor] | None = None,
        beta: float = 1.0,
        label_keys: Sequence[NestedKey] = ("action",),
        action_key: NestedKey = "action",
        seed: int | None = None,
    ):
        super().__init__()
        name = type(self).__name__
        if not callable(expert):
            raise TypeError(f"{name}: expert must be a callable TensorDictModule.")
        if not isinstance(learner, TensorDictModuleBase):
            raise TypeError(
                f"{name}: learner must be a TensorDictModuleBase, got {type(learner).__name__}."
            )
        if is_safe is not None and not callable(is_safe):
            raise ValueError(f"{name}: is_safe must be None or a callable td -> bool tensor.")
        # a bare string is one key; a nested key goes inside the sequence: [("a", "b")]
        label_keys = [label_keys] if isinstance(label_keys, str) else list(label_keys)
        if not label_keys:
            raise ValueError(f"{name}: label_keys must name at least one expert output.")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise ValueError(f"{name}: seed must be an int or None, got {seed!r}.")
        self.expert = expert
        self.learner = learner
        self.label_keys = label_keys
        self.action_key = action_key
        self.beta = beta
        # the expert writes the action even where it is no label: the shield falls back on it
        self._expert_keys = list(dict.fromkeys([*label_keys, action_key]))
        self.shield = ShieldedPolicy(
            _LearnerLabels(learner, label_keys),
            _ExpertAction(action_key),
            _LearnerGate(is_safe),
            action_key=action_key,
            override_key=EXPERT_ACTED,
        )
        #: the coin's generator, on the CPU whatever the env's device (a portable state).
        self.generator = torch.Generator()
        if seed is None:
            seed = int(torch.randint(2**62, (), dtype=torch.int64))
        self.generator.manual_seed(seed)
        expert_in = list(getattr(expert, "in_keys", []))
        self.in_keys = list(dict.fromkeys([*expert_in, *learner.in_keys]))
        self.out_keys = list(
            dict.fromkeys(
                [
                    *self.shield.out_keys,
                    *(_group("expert", k) for k in self._expert_keys),
                    LEARNER_TRIED,
                ]
            )
        )

    @property
    def is_safe(self) -> Callable[[TensorDictBase], torch.Tensor] | None:
        """The learner's safety check, or ``None``."""
        return self.shield.is_safe.is_safe

    @property
    def beta(self) -> float:
        """:math:`\\beta`, the probability that the expert acts; settable, in [0, 1]."""
        return self._beta

    @beta.setter
    def beta(self, value: float) -> None:
        self._beta = check_real(
            "beta", value, low=0.0, high=1.0, owner=self, hint="(a probability)"
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Labels the state with the expert, then executes the expert's or learner's action."""
        with torch.no_grad():
            expert_td = self.expert(tensordict.copy())
            for key in self._expert_keys:
                value = _get(type(self).__name__, expert_td, key, "expert")
                # a copy: a planner may reuse (and overwrite) its output tensors next step
                tensordict.set(_group("expert", key), value.clone())
            action = tensordict.get(_group("expert", self.action_key))
            coin = torch.rand(tensordict.batch_size, generator=self.generator)
            tensordict.set(LEARNER_TRIED, coin.to(action.device) >= self._beta)
            return self.shield(tensordict)

    # ---- what a round's data says ------------------------------------------------------

    def labelled(self, data: TensorDictBase, keys: Sequence[NestedKey]) -> TensorDictBase:
        """The visited states with the expert's labels, flattened to ``[N]``, for a buffer.

        Args:
            data (TensorDictBase): what this policy acted on (a collector's batch).
            keys (sequence of NestedKey): the entries to keep, e.g. the loss module's
                ``in_keys``; the label keys among them are taken from ``("expert", key)``.
        """
        flat = data.reshape(-1)
        state = [k for k in keys if unravel_key(k) not in map(unravel_key, self.label_keys)]
        missing = [k for k in state if k not in flat.keys(True)]
        if missing:
            raise KeyError(
                f"{type(self).__name__}.labelled: the states lack {missing}; they hold "
                f"{list(flat.keys(True, True))}."
            )
        out = flat.select(*state)
        for key in self.label_keys:
            out.set(key, flat.get(_group("expert", key)))
        return out

    def round_report(self, data: TensorDictBase, *, atol: float = 0.1) -> dict[str, Any]:
        """How the learner did on the states of ``data``, as it was when it acted.

        Returns ``frames`` (the number of states), ``agreement`` (the fraction where the
        learner's proposal matches the expert's label at every label key: within ``atol``
        for floats, equal for integers such as ``choice``), ``learner_tried`` and
        ``learner_executed`` (fractions of states) and ``learner_rejected`` (the count of
        tried learner actions the shield refused).
        """
        if isinstance(atol, bool) or not isinstance(atol, (int, float)) or not atol >= 0:
            raise ValueError(f"{type(self).__name__}: atol must be a number >= 0, got {atol!r}.")
        batch = data.batch_size
        agree = torch.ones(batch, dtype=torch.bool, device=data.device)
        for key in self.label_keys:
            expert = data.get(_group("expert", key))
            learner = data.get(_group("learner", key))
            if expert.is_floating_point() or learner.is_floating_point():
                close = (expert.to(learner.dtype) - learner).abs() <= atol
            else:
                close = expert == learner
            agree = agree & close.reshape(*batch, -1).all(-1)
        tried, expert_acted = data.get(LEARNER_TRIED), data.get(EXPERT_ACTED)
        frames = batch.numel()
        per = max(frames, 1)
        return {
            "frames": frames,
            "agreement": int(agree.sum()) / per,
            "learner_tried": int(tried.sum()) / per,
            "learner_executed": int((~expert_acted).sum()) / per,
            "learner_rejected": int((tried & expert_acted).sum()),
        }

    # ---- checkpoints -----------------------------------------------------------------------

    def get_extra_state(self) -> dict[str, Any]:
        return {"beta": self._beta, "generator": self.generator.get_state()}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        self.beta = state["beta"]
        self.generator.set_state(state["generator"])


def aggregate_and_fit(
    buffer: ReplayBuffer,
    data: TensorDictBase,
    loss_module: nn.Module,
    optimizer: torch.optim.Optimizer,
    *,
    epochs: int = 10,
    batch_size: int = 256,
    updates: int | None = None,
    max_grad_norm: float | None = None,
) -> dict[str, Any]:
    """Aggregates labelled states into ``buffer`` and refits the learner on all of it.

    DAgger's training step: :math:`D \\leftarrow D \\cup D_i`, then gradient steps of the
    summed ``loss_*`` entries of ``loss_module`` on minibatches sampled from the whole of
    :math:`D` by the buffer's sampler:
    ``updates = ceil(epochs * len(buffer) / batch_size)`` unless given.

    Args:
        buffer (ReplayBuffer): the aggregate dataset (e.g. a ``TensorDictReplayBuffer``).
        data (TensorDictBase): this round's labelled states, ``[N]`` (see
            :meth:`DAggerPolicy.labelled`).
        loss_module (LossModule): maps a minibatch to ``loss_*`` entries, e.g. ``BCLoss`` or
            :class:`~torchrl_safe.imitation.ChoiceImitationLoss`.
        optimizer (torch.optim.Optimizer): over the learner's parameters.

    Keyword Args:
        epochs (int): passes over the buffer (in expectation), >= 0. Default 10.
        batch_size (int): minibatch size, >= 1. Default 256.
        updates (int, optional): a fixed number of gradient steps instead, >= 0.
        max_grad_norm (float, optional): clip the gradients' norm. Default ``None``.

    Returns:
        ``loss`` (the mean over the updates of the summed ``loss_*``; NaN without updates),
        the mean of every other scalar the loss writes (``loss_bc``, ``choice_accuracy``,
        ...), ``updates`` and ``buffer_size``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_safe.imitation import BCLoss
        >>> learner = TensorDictModule(torch.nn.Linear(2, 2), ["observation"], ["action"])
        >>> loss = BCLoss(learner)
        >>> buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
        >>> obs = torch.randn(40, 2)
        >>> data = TensorDict({"observation": obs, "action": -obs}, [40])
        >>> opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
        >>> report = aggregate_and_fit(buffer, data, loss, opt, epochs=2, batch_size=16)
        >>> report["updates"], report["buffer_size"], sorted(report)
        (5, 40, ['buffer_size', 'loss', 'loss_bc', 'updates'])
    """
    name = "aggregate_and_fit"
    if not isinstance(buffer, ReplayBuffer):
        raise TypeError(
            f"{name}: buffer must be a TorchRL ReplayBuffer, got {type(buffer).__name__}."
        )
    if not isinstance(loss_module, nn.Module):
        raise TypeError(
            f"{name}: loss_module must be an nn.Module (a TorchRL LossModule), "
            f"got {type(loss_module).__name__}."
        )
    check_int("epochs", epochs, minimum=0, owner=name)
    check_int("batch_size", batch_size, minimum=1, owner=name)
    if updates is not None:
        check_int("updates", updates, minimum=0, owner=name)
    if max_grad_norm is not None and not (
        isinstance(max_grad_norm, (int, float)) and max_grad_norm > 0
    ):
        raise ValueError(f"{name}: max_grad_norm must be None or > 0, got {max_grad_norm!r}.")
    if data.batch_size.numel():  # (TensorDict.numel() of an empty batch is 1)
        buffer.extend(data.reshape(-1))
    size = len(buffer)
    if updates is None:
        updates = math.ceil(epochs * size / batch_size)
    if size == 0:
        updates = 0
    sums: dict[str, float] = {}
    params = [p for group in optimizer.param_groups for p in group["params"]]
    for _ in range(updates):
        out = loss_module(buffer.sample(batch_size))
        loss_keys = [k for k in out.keys() if isinstance(k, str) and k.startswith("loss_")]
        if not loss_keys:
            raise KeyError(
                f"{name}: the loss module wrote no 'loss_*' entry (got {list(out.keys())})."
            )
        loss = sum(out.get(k) for k in loss_keys)
        optimizer.zero_grad()
        loss.backward()
        if max_grad_norm is not None:
            nn.utils.clip_grad_norm_(params, max_grad_norm)
        optimizer.step()
        sums["loss"] = sums.get("loss", 0.0) + float(loss.detach())
        for key, value in out.items():
            if isinstance(key, str) and isinstance(value, torch.Tensor) and value.numel() == 1:
                sums[key] = sums.get(key, 0.0) + float(value.detach())
    report = {k: v / updates for k, v in sums.items()} if updates else {"loss": math.nan}
    report["updates"] = updates
    report["buffer_size"] = size
    return report
