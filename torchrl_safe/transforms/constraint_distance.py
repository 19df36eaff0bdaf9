"""``ConstraintDistance``: writes a :class:`Constraint`'s signed distance into the tensordicts."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_safe.constraints import Constraint
from torchrl_safe.transforms._utils import check_not_nan, key_list

__all__ = ["ConstraintDistance"]


class ConstraintDistance(Transform):
    """Writes the signed distance of every state to the unsafe set of a :class:`Constraint`.

    On reset and after every step (on the next state) the transform evaluates
    ``constraint.distance`` on the tensordict and writes the result to ``out_key``:

    .. math::

        x(s) = d(s), \\qquad x > 0 \\;\\text{safe}, \\quad x \\le 0 \\;\\text{violated},

    as a float32 entry of the batch shape (``[*B]``, no trailing 1, as TorchRL's
    ``SafetyGymnasiumWrapper`` writes ``cost``). It is the distance :math:`x` of the
    potential field :math:`R(s) = -c\\,x^{-2}` of section 4.4.2 of the thesis (see
    :class:`~torchrl_safe.transforms.PotentialFieldReward`). The entry is added to the
    observation spec (``Unbounded``, float32, the env's batch shape); where the env already
    writes that key (``make_env`` does) the transform overwrites it with the same values.

    The constraint is a pure torch function, so the same transform scores real states and
    batches of states a learned model predicts (any leading batch shape).

    Args:
        constraint (Constraint): the unsafe set; its ``in_keys`` are the transform's ``in_keys``.
        out_key (NestedKey): where the distance is written. Default ``"constraint_distance"``.

    Outside an env (``forward``, e.g. in a replay buffer or a module), the distance is written
    at the root and in the ``"next"`` sub-tensordict, at each level that holds the
    constraint's inputs.

    A missing input raises a ``KeyError`` naming the key and the transform (unless
    ``set_missing_tolerance(True)``), a NaN distance a ``ValueError``; ``+inf`` (no unsafe
    set, as in the constraint-free twins) passes.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_safe.constraints import ParallelBarriers
        >>> walls = ParallelBarriers(low=-1.0, high=1.0, position_index=1)
        >>> t = ConstraintDistance(walls)
        >>> td = TensorDict({"observation": torch.tensor([[0.0, 0.5], [0.0, 1.5]])}, [2])
        >>> t(td)["constraint_distance"]
        tensor([ 0.5000, -0.5000])
    """

    invertible = False

    def __init__(self, constraint: Constraint, out_key: NestedKey = "constraint_distance"):
        if not isinstance(constraint, Constraint):
            raise TypeError(
                f"ConstraintDistance: constraint must be a torchrl_safe Constraint, got "
                f"{constraint!r}."
            )
        super().__init__(in_keys=list(constraint.in_keys), out_keys=[out_key])
        self.constraint = constraint
        # kept as a plain attribute: the key is read on every step, the property is slower
        self._out_key = self.out_keys[0]

    # -- computation -----------------------------------------------------------------------
    def _has_inputs(self, td: TensorDictBase) -> bool:
        keys = td.keys(include_nested=True)
        return all(key in keys for key in self.in_keys)

    def _distance(self, td: TensorDictBase) -> torch.Tensor:
        try:
            distance = self.constraint.distance(td)
        except KeyError as err:
            raise KeyError(
                f"ConstraintDistance cannot evaluate {self.constraint!r}, which reads the keys "
                f"{self.in_keys}: {err.args[0] if err.args else err}; the tensordict's keys are "
                f"{key_list(td)}."
            ) from err
        check_not_nan(distance, f"the distance {type(self.constraint).__name__} computed", self)
        # the spec says float32; skipping a no-op cast saves a dispatch on every step
        return distance if distance.dtype == torch.float32 else distance.to(torch.float32)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.missing_tolerance and not self._has_inputs(next_tensordict):
            return next_tensordict
        next_tensordict.set(self._out_key, self._distance(next_tensordict))
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        # the state a reset produces is scored like any other: it is the root of the first step
        return self._call(tensordict_reset)

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        # after an env-side auto-reset, the reset elements hold new states: score them all
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the distance at the root and in ``"next"``, wherever the inputs are."""
        levels = [tensordict]
        next_td = tensordict.get("next", None)
        if isinstance(next_td, TensorDictBase):
            levels.append(next_td)
        done = False
        for level in levels:
            if self._has_inputs(level):
                level.set(self._out_key, self._distance(level))
                done = True
        if not done and not self.missing_tolerance:
            # no level holds the inputs: let the constraint name the missing key
            self._distance(tensordict)
        return tensordict

    # -- specs -----------------------------------------------------------------------------
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self._out_key] = Unbounded(
            shape=observation_spec.shape, dtype=torch.float32, device=observation_spec.device
        )
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(constraint={self.constraint!r}, out_key={self._out_key!r})"
