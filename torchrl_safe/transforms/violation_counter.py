"""``ViolationCounter``: per-step violations, their count per episode and in total."""

from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite
from torchrl.envs.transforms import Transform

from torchrl_safe._utils import (
    check_bool,
    check_finite,
    check_nested_key,
    missing_key,
    read_key,
)
from torchrl_safe.constraints import _float32
from torchrl_safe.transforms._utils import (
    ScalarTensors,
    check_not_nan,
    parent_reset_keys,
    per_element,
    reset_mask,
)

__all__ = ["ViolationCounter"]

_INT64_MAX = torch.iinfo(torch.int64).max
_COST_HINT = "a cost must be a number (a NaN is neither safe nor unsafe)"


class ViolationCounter(Transform):
    """Flags constraint violations and counts them per episode and over the transform's life.

    A step violates the constraint when its next state's signed distance :math:`x` (read from
    ``in_key``) is at most the ``threshold`` :math:`\\tau` or, for a counter built with
    :meth:`from_cost`, when its cost exceeds the threshold (the form Safety-Gymnasium and
    TorchRL's ``SafetyGymnasiumWrapper`` report):

    .. math::

        v_t = [\\,x_{t+1} \\le \\tau\\,] \\;\\text{or}\\;
        v_t = [\\,\\text{cost}_t > \\tau\\,],
        \\qquad E_t = \\sum_{k \\le t \\text{ in the episode}} v_k, \\qquad
        T_t = \\sum_{k \\le t} v_k .

    The thesis' goal for Steps II and III (section 4.4.2 onwards) is :math:`T = 0` in every
    real step. Written entries, all of the batch shape ``[*B]`` (no trailing 1, the layout of
    ``cost`` and ``constraint_distance``):

    * ``violation`` (bool): :math:`v_t`. A reset writes ``False`` for the elements it resets:
      no step was taken, so nothing was violated yet (the reset state's own distance stays
      readable in ``constraint_distance``).
    * ``episode_violations`` (int64): :math:`E_t`, zeroed by a reset of that element only
      (partial resets through the ``_reset`` mask are honoured). It is part of the state spec,
      as TorchRL's ``StepCounter`` keeps ``step_count``, so that it travels into batched-env
      workers and through partial resets.
    * ``total_violations`` (int64): :math:`T_t`, never reset. It is kept in the registered
      buffer :attr:`total_violations`, one count per batch element, sized by the first step
      (or by :meth:`load_state_dict`), so it is in the ``state_dict``, follows ``.to()`` and
      survives a checkpoint. A reset reports it (zeros before the first step, or where the
      reset's batch differs from the counted one, as when a learned-model env is reset with
      its own batch and then stepped with N imagined states). In a batched env whose workers
      hold the transform, each worker's buffer holds its own count; the written entries are
      the same either way.

    The three entries are observations (``violation`` a ``Categorical(2)`` bool spec, the
    counts ``Bounded`` in ``[0, 2**63 - 1]``). With ``terminate_on_violation=True`` a violating
    step also sets ``terminated`` and ``done``, ending the episode.

    Args:
        in_key (NestedKey): the signed distance, ``[*B]`` or ``[*B, 1]``.
            Default ``"constraint_distance"``. (For a cost, use :meth:`from_cost`.)

    Keyword Args:
        threshold (float): :math:`\\tau`, a distance at or below which the step counts as a
            violation. Default 0, the constraint's own boundary.
        terminate_on_violation (bool): end the episode on a violation. Default ``False``.
        violation_key, episode_violations_key, total_violations_key (NestedKey): where the
            three entries are written. Defaults ``"violation"``, ``"episode_violations"``,
            ``"total_violations"``. ``episode_violations_key=None`` and
            ``total_violations_key=None`` leave that count out (entry and spec): each entry
            costs a single env a few percent of a step, as TorchRL carries it through
            ``step_mdp`` and the rollout's stack. Without the episode count nothing is kept
            per episode; the total is counted in the buffer either way.

    Outside an env (``forward``: a replay buffer, a module, imagined states) only
    ``violation`` is written, in ``"next"`` if present and at the root otherwise: samples are
    not episodes, so they are not counted, and they never add to the total.
    :meth:`clone` gives the same configuration with a fresh, unsized total (a clone is meant
    for another env); ``copy.deepcopy``, pickling and ``state_dict`` keep the total.

    Bad input: a key that is not a string or tuple of strings (``in_key=None``, say) raises a
    ``TypeError`` naming the argument, a non-finite ``threshold`` a ``ValueError``; a missing
    key raises a ``KeyError`` naming it and the transform, a NaN distance or cost a
    ``ValueError``, a step whose batch shape differs from the total's a ``RuntimeError``
    (call :meth:`reset_total` first), except on an env that is not batch-locked (a
    learned-model env), where a new batch of imagined states starts its own total from zero.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs import Compose, PendulumEnv, TransformedEnv
        >>> from torchrl_safe.transforms import ConstraintDistance
        >>> # the unsafe set of this example: the pendulum more than 2 rad from upright
        >>> upright = TensorDictModule(lambda th: 2.0 - th.abs(), ["th"], ["distance"])
        >>> env = TransformedEnv(
        ...     PendulumEnv(), Compose(ConstraintDistance(upright), ViolationCounter())
        ... )
        >>> _ = env.set_seed(0)
        >>> step = env.rollout(10)["next"]
        >>> torch.equal(step["violation"], step["constraint_distance"] <= 0)
        True
        >>> torch.equal(step["total_violations"], step["violation"].cumsum(0))
        True
        >>> counter = env.transform[1]
        >>> torch.equal(counter.state_dict()["total_violations"], step["total_violations"][-1])
        True
        >>> # Safety-Gymnasium style: a violation is a positive cost
        >>> ViolationCounter.from_cost("cost")
        ViolationCounter.from_cost('cost', threshold=0.0, terminate_on_violation=False)
    """

    invertible = False

    def __init__(
        self,
        in_key: NestedKey = "constraint_distance",
        *,
        threshold: float = 0.0,
        terminate_on_violation: bool = False,
        violation_key: NestedKey = "violation",
        episode_violations_key: NestedKey | None = "episode_violations",
        total_violations_key: NestedKey | None = "total_violations",
    ):
        name = type(self).__name__
        self.threshold = check_finite("threshold", threshold, owner=name)
        self.terminate_on_violation = check_bool(
            "terminate_on_violation", terminate_on_violation, owner=name
        )
        #: read violations as ``cost > threshold`` (set by :meth:`from_cost`)
        self.use_cost = False

        def optional(arg, key):  # None: the entry is not written
            return None if key is None else check_nested_key(arg, key, owner=name)

        keys = [
            check_nested_key("violation_key", violation_key, owner=name),
            optional("episode_violations_key", episode_violations_key),
            optional("total_violations_key", total_violations_key),
        ]
        super().__init__(
            in_keys=[check_nested_key("in_key", in_key, owner=name)],
            out_keys=[key for key in keys if key is not None],
        )
        self._in_key = self.in_keys[0]
        self._in_key_repr = repr(self._in_key)  # the NaN message's subject, made once
        self._violation_key, self._episode_key, self._total_key = keys
        # shape [0] means "not sized yet"; the first step sizes it to the batch
        self.register_buffer("total_violations", torch.zeros(0, dtype=torch.int64))
        self._scalars = ScalarTensors()

    @classmethod
    def from_cost(
        cls,
        cost_key: NestedKey = "cost",
        *,
        threshold: float = 0.0,
        terminate_on_violation: bool = False,
        violation_key: NestedKey = "violation",
        episode_violations_key: NestedKey | None = "episode_violations",
        total_violations_key: NestedKey | None = "total_violations",
    ) -> ViolationCounter:
        """A counter that reads violations from a per-step cost: ``cost > threshold``.

        Args:
            cost_key (NestedKey): the cost entry, ``[*B]`` or ``[*B, 1]``, any dtype (the
                float64 scalars of Safety-Gymnasium work as they are). Default ``"cost"``.

        Keyword Args:
            threshold (float): :math:`\\tau`, a cost above which the step is a violation.
                Default 0: any positive cost.
            terminate_on_violation, violation_key, episode_violations_key,
                total_violations_key: as in the class.

        A NaN cost raises a ``ValueError``: it is neither safe nor unsafe.

        Examples:
            >>> counter = ViolationCounter.from_cost("cost", threshold=0.5)
            >>> counter.in_keys, counter.use_cost
            (['cost'], True)
        """
        # checked here so that a bad key is reported as cost_key, not in_key
        cost_key = check_nested_key("cost_key", cost_key, owner=cls.__name__)
        counter = cls(
            cost_key,
            threshold=threshold,
            terminate_on_violation=terminate_on_violation,
            violation_key=violation_key,
            episode_violations_key=episode_violations_key,
            total_violations_key=total_violations_key,
        )
        counter.use_cost = True
        return counter

    # -- the total -------------------------------------------------------------------------
    def reset_total(self) -> None:
        """Forgets the total and its size; the next step sizes it anew."""
        self.total_violations = self.total_violations.new_zeros(0)

    def _total_for(self, batch_size: torch.Size, device: torch.device | None) -> torch.Tensor:
        total = self.total_violations
        if total.shape != batch_size:
            parent = self.parent if total.shape != (0,) else None
            if parent is not None and not parent.batch_locked:
                # a learned-model env steps whatever batch of imagined states it is given: a
                # new batch is a new set of imagined trajectories, counted from zero
                total = self.total_violations = total.new_zeros(0)
            if total.shape != (0,):
                raise RuntimeError(
                    f"{type(self).__name__} counts violations for a batch of shape "
                    f"{list(total.shape)} but got a tensordict of batch shape "
                    f"{list(batch_size)}; call reset_total() (or use clone()) to count for "
                    f"the new batch."
                )
            # sized on the data's device the first time, so a plain CPU module follows the env
            total = torch.zeros(batch_size, dtype=torch.int64, device=device)
            self.total_violations = total
        return total

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args, **kwargs):
        # a fresh counter has no size yet: take the checkpoint's instead of refusing it
        saved = state_dict.get(prefix + "total_violations", None)
        if saved is not None and saved.shape != self.total_violations.shape:
            self.total_violations = self.total_violations.new_zeros(saved.shape)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def clone(self) -> ViolationCounter:
        twin = super().clone()
        # Transform.clone copies the buffer dict but shares its tensors: a shared total would
        # count two envs at once, so the clone gets its own, unsized one
        twin._buffers["total_violations"] = self.total_violations.new_zeros(0)
        return twin

    # -- computation -----------------------------------------------------------------------
    def _violation(self, td: TensorDictBase) -> torch.Tensor:
        return self._flags(read_key(td, self._in_key, self), td.batch_size)

    def _flags(self, value: torch.Tensor, batch_size: torch.Size) -> torch.Tensor:
        """The violation flags of ``value``, the entry read from ``in_key``."""
        if value.shape != batch_size:
            value = per_element(value, batch_size, self._in_key, self)
        # a cached 0-d threshold: a Python number would be wrapped anew on every step
        threshold = self._scalars.get(self.threshold, value)
        if self.use_cost:
            check_not_nan(value, self._in_key_repr, self, hint=_COST_HINT)
            return value > threshold
        check_not_nan(value, self._in_key_repr, self)
        return value <= threshold

    @property
    def _done_keys(self) -> list[NestedKey]:
        keys = self.__dict__.get("_done_keys_cache", None)
        if keys is None:
            parent = self.parent
            candidates = parent.done_keys if parent is not None else ["terminated", "done"]
            keys = [k for k in candidates if (k if isinstance(k, str) else k[-1]) != "truncated"]
            self.__dict__["_done_keys_cache"] = keys
        return keys

    def empty_cache(self) -> None:
        self.__dict__.pop("_done_keys_cache", None)
        super().empty_cache()

    def reset_parent(self) -> None:
        self.__dict__.pop("_done_keys_cache", None)
        super().reset_parent()

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # the hot path of every real step: four tensor ops and three writes, so the Python
        # around them is kept flat (no helper layers between the read and the counts)
        value = next_tensordict.get(self._in_key, None)
        if value is None:
            # TorchRL's missing tolerance: skip instead of failing (checked only on a miss)
            if self.missing_tolerance:
                return next_tensordict
            raise missing_key(self, self._in_key, next_tensordict)
        batch_size = next_tensordict.batch_size
        episode_key = self._episode_key
        previous = None if episode_key is None else tensordict.get(episode_key, None)
        if not batch_size and self._one_state(value, previous, next_tensordict):
            return next_tensordict
        violation = self._flags(value, batch_size)
        # bool + int64 promotes to int64: no separate cast of the flags is needed
        if previous is None:
            episode = violation.long()
        else:
            if previous.shape != batch_size:
                previous = previous.reshape(batch_size)
            episode = previous + violation
        # the buffer dict directly: nn.Module's attribute lookup is slower, on every step
        total = self._buffers["total_violations"]
        if total.shape != batch_size:
            total = self._total_for(batch_size, violation.device)
        if total.device == violation.device:
            # a new tensor is written (a rollout stacks the entries of every step) and copied
            # into the buffer, which stays private to the counter; a same-dtype copy_ is
            # cheaper than the mixed-dtype in-place add and clone it replaces
            written = total + violation
            total.copy_(written)
        else:
            total.add_(violation.to(total.device))
            written = total.to(violation.device)
        next_tensordict.set(self._violation_key, violation)
        if episode_key is not None:
            next_tensordict.set(episode_key, episode)
        if self._total_key is not None:
            next_tensordict.set(self._total_key, written)
        if self.terminate_on_violation:
            for key in self._done_keys:
                flag = next_tensordict.get(key, None)
                if flag is not None:
                    next_tensordict.set(key, flag | violation.reshape(flag.shape))
        return next_tensordict

    def _one_state(
        self,
        value: torch.Tensor,
        previous: torch.Tensor | None,
        next_tensordict: TensorDictBase,
    ) -> bool:
        """One env's step on Python numbers: writes the three entries and returns ``True``,
        or returns ``False`` (writing nothing) where the tensor path must run.

        On one state each of the step's four tensor operations costs more dispatch than
        arithmetic. The comparison is made against the threshold rounded to the value's
        dtype, as torch compares, and the counts are the same integers, so the entries are
        those of the tensor path (the same values, dtypes and shapes); the buffer is only
        written on a violation. Only the common case takes this path: a float32 or float64
        value and int64 counts on the CPU, a number (not NaN, whose error the tensor path
        raises), a total already sized for the batch, no ``terminate_on_violation``.
        """
        dtype = value.dtype
        total = self._buffers["total_violations"]
        if (
            (dtype is not torch.float32 and dtype is not torch.float64)
            or value.numel() != 1
            or value.ndim > 1
            or not value.is_cpu
            or total.shape
            or not total.is_cpu
            or self.terminate_on_violation
            or torch.compiler.is_compiling()
        ):
            return False
        if previous is not None and (
            previous.dtype is not torch.int64 or previous.numel() != 1 or not previous.is_cpu
        ):
            return False
        try:
            x = value.item()
            count = 0 if previous is None else previous.item()
            before = total.item()
        except RuntimeError:  # a tensor without data (a fake or functorch tensor)
            return False
        if math.isnan(x):
            return False
        threshold = self.threshold
        if dtype is torch.float32:
            try:
                threshold = _float32.f32(threshold)
            except _float32.Unsupported:
                return False
        violated = x > threshold if self.use_cost else x <= threshold
        if violated:
            count += 1
            before += 1
            total.fill_(before)
        tensor = _float32.tensor
        next_tensordict.set(self._violation_key, tensor(violated, torch.bool))
        if self._episode_key is not None:
            next_tensordict.set(self._episode_key, tensor(count, torch.int64))
        if self._total_key is not None:
            next_tensordict.set(self._total_key, tensor(before, torch.int64))
        return True

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        batch_size = tensordict_reset.batch_size
        device = tensordict_reset.device
        if device is None:
            # a tensordict without a device: put the new entries where its data is
            leaf = next(iter(tensordict_reset.values(True, True)), None)
            device = leaf.device if isinstance(leaf, torch.Tensor) else None
        mask = reset_mask(tensordict, parent_reset_keys(self), batch_size)
        episode_key = self._episode_key
        previous = (
            None if tensordict is None or episode_key is None else tensordict.get(episode_key, None)
        )
        if previous is None or mask is None:
            episode = torch.zeros(batch_size, dtype=torch.int64, device=device)
        else:
            # only the elements being reset start a new episode
            episode = previous.reshape(batch_size).masked_fill(mask.to(previous.device), 0)
        # a reset only reports the total; the buffer is sized by the first step, because a
        # learned-model env is reset with its own batch and then stepped with N imagined states
        total = self.total_violations
        if total.shape == batch_size:
            total = total.to(episode.device, copy=True)
        else:
            total = torch.zeros_like(episode)
        # a reset element has taken no step yet; the others keep their flag (TorchRL merges
        # them back after a reset, but a native auto-reset hands us the live tensordict)
        flags = (
            None
            if tensordict is None or mask is None
            else tensordict.get(self._violation_key, None)
        )
        if flags is None:
            flags = torch.zeros(batch_size, dtype=torch.bool, device=episode.device)
        else:
            flags = flags.reshape(batch_size) & ~mask.to(flags.device)
        tensordict_reset.set(self._violation_key, flags)
        if episode_key is not None:
            tensordict_reset.set(episode_key, episode)
        if self._total_key is not None:
            tensordict_reset.set(self._total_key, total)
        return tensordict_reset

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        # envs that reset themselves inside step still pass the ``_reset`` mask: same rules
        return self._reset(tensordict, tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes ``violation`` only, in ``"next"`` if present, else at the root."""
        target = tensordict.get("next", None)
        if not isinstance(target, TensorDictBase):
            target = tensordict
        if self.missing_tolerance and target.get(self._in_key, None) is None:
            return tensordict
        target.set(self._violation_key, self._violation(target))
        return tensordict

    # -- specs -----------------------------------------------------------------------------
    def _count_spec(self, spec: Composite) -> Bounded:
        return Bounded(
            low=0, high=_INT64_MAX, shape=spec.shape, dtype=torch.int64, device=spec.device
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self._violation_key] = Categorical(
            2, shape=observation_spec.shape, dtype=torch.bool, device=observation_spec.device
        )
        for key in (self._episode_key, self._total_key):
            if key is not None:
                observation_spec[key] = self._count_spec(observation_spec)
        return observation_spec

    def transform_state_spec(self, state_spec: Composite) -> Composite:
        # the episode count is read back from the root tensordict on the next step and reset
        if self._episode_key is not None:
            state_spec[self._episode_key] = self._count_spec(state_spec)
        return state_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        if input_spec.get("full_state_spec", None) is None:
            input_spec["full_state_spec"] = Composite(
                shape=input_spec.shape, device=input_spec.device
            )
        return super().transform_input_spec(input_spec)

    def transform_done_spec(self, done_spec: Composite) -> Composite:
        if self.terminate_on_violation and not any(
            (k if isinstance(k, str) else k[-1]) == "terminated" for k in done_spec.keys(True, True)
        ):
            raise KeyError(
                f"{type(self).__name__}(terminate_on_violation=True) sets 'terminated', which "
                f"the env's done spec lacks; its keys are {list(done_spec.keys(True, True))}."
            )
        return done_spec

    def __repr__(self) -> str:
        options = (
            f"threshold={self.threshold}, terminate_on_violation={self.terminate_on_violation}"
        )
        if self.use_cost:
            return f"{type(self).__name__}.from_cost({self._in_key!r}, {options})"
        return f"{type(self).__name__}(in_key={self._in_key!r}, {options})"
