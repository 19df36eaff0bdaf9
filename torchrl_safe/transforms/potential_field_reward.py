"""``PotentialFieldReward``: the artificial potential field of the thesis as a reward."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_safe._utils import (
    check_bool,
    check_choice,
    check_nested_key,
    check_positive,
    missing_key,
)
from torchrl_safe.constraints import _float32
from torchrl_safe.transforms._utils import (
    ScalarTensors,
    check_not_nan,
    parent_reset_keys,
    per_element,
    reset_mask,
)

__all__ = ["PotentialFieldReward"]

MODES = ("replace", "add")


class PotentialFieldReward(Transform):
    """Rewards the distance to the unsafe set with an artificial potential field.

    With :math:`x` the signed constraint distance of the *next* state (read from ``in_key``),
    :math:`c` = ``coef``, :math:`p` = ``power`` and :math:`\\varepsilon` = ``eps``, the safety
    reward of a step is the potential field of section 4.4.2 of the thesis (after Khatib 1985),
    with :math:`x` clamped at :math:`\\varepsilon`:

    .. math::

        R_\\text{safe}(s') = -c \\, \\max(x, \\varepsilon)^{-p},
        \\qquad -c\\,\\varepsilon^{-p} \\le R_\\text{safe} \\le 0 .

    It is near 0 far from the unsafe set and falls steeply close to it, which leaves the agent
    a buffer area in which it can still try several actions. The clamp is the one deliberate
    exception to "never clamp silently": it keeps the reward finite at and beyond the
    boundary. Every state with :math:`x \\le \\varepsilon` gets the floor value
    :math:`-c\\,\\varepsilon^{-p}`, the most negative the field takes, so a violated state
    (:math:`x \\le 0`) is never preferred to a safe one. The default
    :math:`\\varepsilon = 10^{-3}` is a millimetre in the tasks' metre units: small against
    the sizes of their unsafe sets (centimetres to metres) and against how far a state moves
    in a few control steps, so the clamp only affects states practically on the boundary;
    with :math:`c = 1, p = 2` the floor is :math:`-10^6`, far from float32 overflow.
    :math:`x = +\\infty` (no unsafe set, as in the constraint-free twins) gives 0.

    The env reward becomes, for ``mode="replace"`` (Step II, the reward only encodes the
    constraint) and ``mode="add"`` (Step III, a weighted sum with the task reward):

    .. math::

        r = R_\\text{safe}(s') \\quad\\text{or}\\quad
        r = r_\\text{task} + w \\, R_\\text{safe}(s').

    In both modes the env's own reward is kept as ``task_reward`` and the field as
    ``safety_reward`` (unweighted), next to ``reward`` and of its shape (``[*B, 1]``), for
    logging. Where they go in the specs is chosen by ``reward_spec``, as in TorchRL's
    :class:`~torchrl.envs.RewardSum`:

    * ``reward_spec=False`` (default): they are **observations**, so ``reward`` stays the env's
      only reward key and ``env.reward_key`` keeps working. Like ``RewardSum``'s episode
      entries, an observation needs a value at reset: a reset writes zeros (no step taken yet)
      for the elements it resets, and after each step TorchRL carries the last values to the
      root, next to the next observation.
    * ``reward_spec=True``: they join ``reward`` in the **reward spec**, appear in ``"next"``
      only and a ``RewardSum`` placed after this transform can sum them per episode; the env
      then has three reward keys, so ``env.reward_key`` raises (name ``"reward"`` where TorchRL
      asks for one).

    Either way ``reward``'s spec becomes ``Unbounded``, as the field leaves any bounds the task
    reward had.

    Args:
        coef (float): :math:`c > 0`, the strength of the field.

    Keyword Args:
        power (float): :math:`p > 0`. Default 2, as in the thesis.
        eps (float): :math:`\\varepsilon > 0`, the clamp of the distance. Default ``1e-3``.
        mode (str): ``"replace"`` (default) or ``"add"``.
        weight (float): :math:`w \\ge 0`, the weight of the field in ``mode="add"``.
            Default 1; must stay 1 with ``mode="replace"``.
        in_key (NestedKey): the signed distance, shape ``[*B]`` or ``[*B, 1]``, as written by
            :class:`~torchrl_safe.transforms.ConstraintDistance` or the env.
            Default ``"constraint_distance"``.
        reward_key (NestedKey): the env reward. Default ``"reward"``.
        task_reward_key (NestedKey or None): where the env's reward is kept. Default
            ``"task_reward"``; ``None`` writes no such entry (see "Leaner steps" below).
        safety_reward_key (NestedKey or None): where the field is written. Default
            ``"safety_reward"``; ``None`` writes no such entry.
        reward_spec (bool): register ``task_reward`` and ``safety_reward`` in the reward spec
            (``True``) or in the observation spec (``False``, default); see above.
        allow_nan (bool): give a NaN field for a NaN distance instead of raising. Meant for
            a learned model's imagined states (with ``ConstraintDistance(allow_nan=True)``):
            the planners never choose a candidate whose return is not finite. Default
            ``False``.

    Leaner steps: the two logging entries cost a single env about as much per step as the
    field itself (TorchRL carries every observation through ``step_mdp`` and the rollout's
    stack). ``task_reward_key=None`` and ``safety_reward_key=None`` leave them out, entries
    and specs alike; ``reward`` is the same either way. Without ``task_reward``, ``forward``
    reads the task reward from ``reward`` (so do not relabel data twice).

    Outside an env (``forward``: a replay buffer, a module, a batch of imagined states), the
    transform works on the ``"next"`` sub-tensordict if there is one (a transition's reward
    belongs to its next state) and on the root otherwise. There the task reward is taken from
    ``task_reward`` when present, so relabelling data collected through this transform (say,
    with another ``coef``) does not add the field twice.

    Bad input: ``coef``, ``power`` or ``eps`` not > 0, an unknown ``mode`` or a negative
    ``weight`` raise a ``ValueError``, a key that is not a string or tuple of strings a
    ``TypeError``; a missing ``in_key`` or reward a ``KeyError`` naming the key and the
    transform; a NaN distance a ``ValueError`` (never a NaN reward), unless ``allow_nan``.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs import Compose, PendulumEnv, TransformedEnv
        >>> from torchrl_safe.transforms import ConstraintDistance
        >>> # the unsafe set of this example: the pendulum more than 2 rad from upright
        >>> distance = TensorDictModule(lambda th: 2.0 - th.abs(), ["th"], ["distance"])
        >>> env = TransformedEnv(
        ...     PendulumEnv(),
        ...     Compose(ConstraintDistance(distance), PotentialFieldReward(0.01, mode="add")),
        ... )
        >>> env.reward_key
        'reward'
        >>> _ = env.set_seed(0)
        >>> step = env.rollout(5)["next"]
        >>> step["reward"].shape, step["task_reward"].shape, step["safety_reward"].shape
        (torch.Size([5, 1]), torch.Size([5, 1]), torch.Size([5, 1]))
        >>> torch.allclose(step["reward"], step["task_reward"] + step["safety_reward"])
        True
        >>> field = PotentialFieldReward(0.01).field
        >>> field(torch.tensor([1.0, 0.1, -0.2]))
        tensor([-1.0000e-02, -1.0000e+00, -1.0000e+04])
    """

    invertible = False
    pointwise_in_time = True  # forward on [*B, k] transitions = its steps (batched imagination)

    def __init__(
        self,
        coef: float,
        *,
        power: float = 2,
        eps: float = 1e-3,
        mode: str = "replace",
        weight: float = 1.0,
        in_key: NestedKey = "constraint_distance",
        reward_key: NestedKey = "reward",
        task_reward_key: NestedKey | None = "task_reward",
        safety_reward_key: NestedKey | None = "safety_reward",
        reward_spec: bool = False,
        allow_nan: bool = False,
    ):
        name = type(self).__name__
        self.coef = check_positive("coef", coef, owner=name)
        self.power = check_positive("power", power, owner=name)
        self.eps = check_positive("eps", eps, owner=name)
        self.mode = check_choice("mode", mode, MODES, owner=name)
        self.weight = check_positive("weight", weight, owner=name, allow_zero=True)
        if mode == "replace" and self.weight != 1.0:
            raise ValueError(
                f"{name}: weight={weight!r} has no effect with mode='replace'; use mode='add' "
                f"to weight the field against the task reward (accepted modes: {MODES})."
            )
        floor = self.coef * self.eps**-self.power
        if not math.isfinite(floor) or floor > torch.finfo(torch.float32).max:
            raise ValueError(
                f"{name}: coef * eps ** -power = {floor!r} overflows float32; choose a larger "
                f"eps or a smaller power or coef."
            )
        self.reward_spec = check_bool("reward_spec", reward_spec, owner=name)
        self.allow_nan = check_bool("allow_nan", allow_nan, owner=name)
        keys = {
            "in_key": in_key,
            "reward_key": reward_key,
            "task_reward_key": task_reward_key,
            "safety_reward_key": safety_reward_key,
        }
        optional = ("task_reward_key", "safety_reward_key")  # None: the entry is not written
        keys = {
            arg: None if key is None and arg in optional else check_nested_key(arg, key, owner=name)
            for arg, key in keys.items()
        }
        super().__init__(
            in_keys=[keys["in_key"], keys["reward_key"]],
            out_keys=[keys["reward_key"]]
            + [keys[arg] for arg in optional if keys[arg] is not None],
        )
        self._scalars = ScalarTensors()
        # plain attributes: read on every step, faster than the key properties
        self._in_key, self._reward_key = self.in_keys
        self._task_key, self._safety_key = keys["task_reward_key"], keys["safety_reward_key"]
        #: the logging entries written: (key, is the field) for each key that is not None
        self._logged = [
            (key, is_field)
            for key, is_field in ((self._task_key, False), (self._safety_key, True))
            if key is not None
        ]
        self._in_key_repr = repr(self._in_key)  # the NaN message's subject, made once

    @property
    def floor(self) -> float:
        """The most negative value of the field, :math:`-c\\,\\varepsilon^{-p}`."""
        return -self.coef * self.eps**-self.power

    def field(self, distance: torch.Tensor) -> torch.Tensor:
        """The potential field :math:`-c \\max(x, \\varepsilon)^{-p}` of a distance tensor."""
        if not self.allow_nan:
            check_not_nan(distance, self._in_key_repr, self)
        # clamp_min allocates a fresh tensor, so the rest can work in place on it; -c as a
        # cached 0-d tensor, as a Python number would be wrapped anew on every call
        field = distance.clamp_min(self.eps).pow_(-self.power)
        return field.mul_(self._scalars.get(-self.coef, field))

    # -- computation -----------------------------------------------------------------------
    def _one_state(self, distance: torch.Tensor, task: torch.Tensor) -> tuple | None:
        """``(safety, reward)`` of one env's step, or ``None`` where torch must compute them.

        On one state the five tensor operations of :meth:`_write` cost far more dispatch than
        arithmetic, so the same float32 operations run on Python floats, bit for bit as torch
        rounds them (``clamp_min``, ``pow(-2)`` as ``1 / (x * x)``, the product with
        :math:`-c` and the sum with the task reward; see
        :mod:`~torchrl_safe.constraints._float32`), and the two results are made as tensors
        shaped like the task reward. Only the common case takes this path: float32 CPU
        tensors without gradients, ``power=2``, finite values of a normal float32 size.
        """
        if (
            distance.dtype is not torch.float32
            or task.dtype is not torch.float32
            or not (distance.is_cpu and task.is_cpu)
            or distance.requires_grad
            or task.requires_grad
            or self.power != 2
            or distance.ndim > 1
            or task.numel() != 1
            or distance.numel() != 1
            or torch.compiler.is_compiling()
        ):
            return None
        try:
            x, t = distance.item(), task.item()
        except RuntimeError:  # a tensor without data (a fake or functorch tensor)
            return None
        if not (math.isfinite(x) and math.isfinite(t) and x < 1e15):
            return None  # non-finite values and huge distances follow torch's own rules
        f32 = _float32.f32
        try:
            eps = f32(self.eps)
            if eps < 1e-15:
                return None  # its square would leave float32's normal range
            # clamp_min(eps), then pow(-2) as torch computes it, 1 / (x * x), then * -c
            x = x if x > eps else eps
            safety = f32(f32(1.0 / f32(x * x)) * f32(-self.coef))
            if self.mode == "replace":
                reward = safety
            elif self.weight == 1.0:
                reward = f32(t + safety)
            else:
                add_alpha = _float32.add_alpha_mode()
                if add_alpha is None:
                    return None
                reward = add_alpha(t, f32(self.weight), safety)
        except _float32.Unsupported:
            return None
        shape = task.shape
        safety = _float32.tensor(safety, torch.float32, shape)
        if self.mode == "replace":
            return safety, safety
        return safety, _float32.tensor(reward, torch.float32, shape)

    def _write(self, td: TensorDictBase, task_key: NestedKey) -> TensorDictBase:
        # this runs on every real and imagined step: two reads, five tensor ops, three writes
        distance = td.get(self._in_key, None)
        if distance is None:
            raise missing_key(self, self._in_key, td)
        task = td.get(task_key, None)
        if task is None:
            raise missing_key(self, task_key, td)
        if not td.batch_size:
            # one env's step: on Python floats, bit for bit (see _one_state)
            out = self._one_state(distance, task)
            if out is not None:
                for key, is_field in self._logged:
                    td.set(key, out[0] if is_field else task)
                td.set(self._reward_key, out[1])
                return td
        distance = per_element(distance, td.batch_size, self._in_key, self)
        # computed in the reward's dtype (the no-op cast is skipped)
        if distance.dtype != task.dtype:
            distance = distance.to(task.dtype)
        safety = self.field(distance)
        shape = task.shape
        if safety.shape != shape:
            # [*B] distances against [*B, 1] rewards: the field is viewed in the reward's shape
            # (unsqueeze is the cheaper view for that common case)
            if shape[-1:] == (1,) and shape[:-1] == safety.shape:
                safety = safety.unsqueeze(-1)
            else:
                safety = safety.reshape(shape)
        if self.mode == "replace":
            reward = safety
        elif self.weight == 1.0:
            # task + 1 * field: the same values as torch.add(..., alpha=1), a cheaper call
            reward = task + safety
        else:
            # one fused kernel for task + w * field
            reward = torch.add(task, safety, alpha=self.weight)
        for key, is_field in self._logged:
            td.set(key, safety if is_field else task)
        td.set(self._reward_key, reward)
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.missing_tolerance and (
            next_tensordict.get(self._in_key, None) is None
            or next_tensordict.get(self._reward_key, None) is None
        ):
            return next_tensordict
        return self._write(next_tensordict, self._reward_key)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        if self.reward_spec or not self._logged:
            # reward entries belong to steps only: a reset writes none
            return tensordict_reset
        # observations need a value at reset: zeros, as no step was taken (TorchRL merges them
        # into the reset elements only, keeping the others' last values)
        zeros = self._zeros(tensordict_reset)
        for i, (key, _) in enumerate(self._logged):
            tensordict_reset.set(key, zeros if i == 0 else zeros.clone())
        return tensordict_reset

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        if self.reward_spec:
            return tensordict_reset
        # an env that resets itself inside step hands the live tensordict with the _reset
        # mask: zero the reset elements, keep the others' values
        batch_size = tensordict_reset.batch_size
        mask = reset_mask(tensordict, parent_reset_keys(self), batch_size)
        for key, _ in self._logged:
            value = tensordict_reset.get(key, None)
            if value is None or mask is None:
                tensordict_reset.set(key, self._zeros(tensordict_reset))
            else:
                # the mask is [*B]; the entries carry the reward's trailing dims
                trailing = [1] * (value.ndim - len(batch_size))
                mask_b = mask.to(value.device).reshape(*batch_size, *trailing)
                tensordict_reset.set(key, value.masked_fill(mask_b, 0))
        return tensordict_reset

    def _zeros(self, tensordict_reset: TensorDictBase) -> torch.Tensor:
        """Zeros shaped like the env reward for the reset's batch (which may be the env's or,
        on a learned-model env, a batch of start states)."""
        parent = self.parent
        spec = None if parent is None else parent.full_reward_spec.get(self._reward_key, None)
        if spec is None:
            tail, dtype = (1,), torch.float32
        else:
            tail, dtype = spec.shape[len(parent.batch_size) :], spec.dtype
        device = tensordict_reset.device
        if device is None and spec is not None:
            device = spec.device
        return torch.zeros((*tensordict_reset.batch_size, *tail), dtype=dtype, device=device)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Applies the field to ``"next"`` if present, else to the root (see the class doc)."""
        target = tensordict.get("next", None)
        if not isinstance(target, TensorDictBase):
            target = tensordict
        task_key = self._task_key
        if task_key is None or task_key not in target.keys(True):
            task_key = self._reward_key
        self._write(target, task_key)
        return tensordict

    # -- specs -----------------------------------------------------------------------------
    def _env_reward_spec(self, reward_spec: Composite):
        if self._reward_key not in reward_spec.keys(True):
            raise KeyError(
                f"{type(self).__name__} writes the reward {self._reward_key!r}, which the env's "
                f"reward spec lacks; its keys are {list(reward_spec.keys(True, True))}."
            )
        return reward_spec[self._reward_key]

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        task_spec = self._env_reward_spec(reward_spec)
        like = {"shape": task_spec.shape, "dtype": task_spec.dtype, "device": task_spec.device}
        if self.reward_spec:
            for key, is_field in self._logged:
                reward_spec[key] = Unbounded(**like) if is_field else task_spec.clone()
        # the field takes the reward outside any bounds the task reward may have had
        reward_spec[self._reward_key] = Unbounded(**like)
        return reward_spec

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        if not self.reward_spec:
            # the logging entries are observations here; they are added before Transform's
            # own method runs, as it checks that every out_key is in the specs (on a clone:
            # the spec handed in may be the parent env's cached one)
            output_spec = output_spec.clone()
            task_spec = self._env_reward_spec(output_spec["full_reward_spec"])
            like = {"shape": task_spec.shape, "dtype": task_spec.dtype, "device": task_spec.device}
            observation_spec = output_spec["full_observation_spec"]
            # Unbounded, not a copy of the task reward's spec: the zeros a reset writes may lie
            # outside the bounds a task reward has
            for key, _ in self._logged:
                observation_spec[key] = Unbounded(**like)
        return super().transform_output_spec(output_spec)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(coef={self.coef}, power={self.power}, eps={self.eps}, "
            f"mode={self.mode!r}, weight={self.weight}, in_key={self._in_key!r}, "
            f"reward_spec={self.reward_spec})"
        )
