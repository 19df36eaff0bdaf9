"""The :class:`Constraint` interface: a signed distance to an unsafe set, as a torch function."""

from __future__ import annotations

import abc
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["Constraint", "UnionConstraint", "select_position"]


def select_position(value: torch.Tensor, indices: tuple[int, ...]) -> torch.Tensor:
    """The entries ``indices`` of the last dimension of ``value`` (shape ``[*B, len(indices)]``)."""
    return PositionSelector(indices)(value)


class PositionSelector:
    """:func:`select_position` for fixed ``indices``, with its plan made once.

    A constraint's distance runs on every real and imagined step; on one state the Python
    around three tensor ops costs as much as the ops, so the index check's bound and the
    choice between a view (consecutive indices) and a gather are settled at construction.
    """

    def __init__(self, indices: tuple[int, ...]):
        self.indices = tuple(indices)
        self._bound = max(self.indices)
        first = self.indices[0]
        if self.indices == tuple(range(first, first + len(self.indices))):
            self._slice = slice(first, first + len(self.indices))  # a view: no gather
        else:
            self._slice = list(self.indices)

    def __call__(self, value: torch.Tensor) -> torch.Tensor:
        if value.shape[-1] <= self._bound:
            raise ValueError(
                f"position_indices={self.indices} do not fit an entry whose last dimension is "
                f"{value.shape[-1]}."
            )
        return value[..., self._slice]


class ConstantCache:
    """Geometric constants as tensors, made once per (dtype, device) rather than per call."""

    def __init__(self, **values):
        self.values = values
        self._cache: dict = {}

    def get(self, like: torch.Tensor) -> dict[str, torch.Tensor]:
        key = (like.dtype, like.device)
        found = self._cache.get(key)
        if found is None:
            found = {
                k: torch.as_tensor(v, dtype=like.dtype, device=like.device)
                for k, v in self.values.items()
            }
            self._cache[key] = found
        return found


def check_indices(position_indices: Sequence[int], dims: int | None = None) -> tuple[int, ...]:
    """Validates ``position_indices``: non-negative distinct ints, ``dims`` of them if given."""
    try:
        indices = tuple(int(i) for i in position_indices)
    except TypeError as err:
        raise TypeError(
            f"position_indices must be a sequence of ints, got {position_indices!r}."
        ) from err
    if not indices or any(i < 0 for i in indices) or len(set(indices)) != len(indices):
        raise ValueError(
            f"position_indices must be distinct non-negative ints, got {position_indices!r}."
        )
    if dims is not None and len(indices) != dims:
        raise ValueError(
            f"position_indices must hold {dims} indices, got {len(indices)}: {indices}."
        )
    return indices


class Constraint(abc.ABC):
    """A state constraint given as a signed distance to an unsafe set.

    ``distance(td)`` is a pure torch function of the entries named in :attr:`in_keys`: it
    has no env, no gym and no numpy in it, so that the same object scores real states and
    the states a learned model predicts. The sign convention is

    .. math::

        d(s) > 0 \\;\\text{(safe)}, \\qquad d(s) \\le 0 \\;\\text{(violated)}.

    The result has the leading shape of the entries it reads (for a tensordict holding
    vectors, its ``batch_size``). Two constraints combine with ``|`` into a
    :class:`UnionConstraint`, whose distance is the minimum.

    Subclasses set :attr:`in_keys` and implement :meth:`distance`.
    """

    in_keys: list[NestedKey]

    @abc.abstractmethod
    def distance(self, td: TensorDictBase) -> torch.Tensor:
        """Signed distance of every state in ``td`` to the unsafe set."""

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        return self.distance(td)

    def _finite_one_state(self, td: TensorDictBase) -> torch.Tensor | None:
        """``distance(td)`` where a shape computes one state's distance on Python numbers,
        else ``None``: a fresh float32 0-d tensor, bit for bit the tensor path's result, and
        finite (so :class:`~torchrl_safe.transforms.ConstraintDistance` needs no NaN check).
        Shapes without such a path keep this default."""
        return None

    def violated(self, td: TensorDictBase) -> torch.Tensor:
        """Boolean mask, ``True`` where ``distance(td) <= 0``."""
        return self.distance(td) <= 0

    def __or__(self, other: Constraint) -> UnionConstraint:
        if not isinstance(other, Constraint):
            return NotImplemented
        return UnionConstraint([self, other])


class UnionConstraint(Constraint):
    """The union of several unsafe sets: the distance is the minimum of the members'.

    .. math::

        d(s) = \\min_j d_j(s)

    Args:
        constraints (sequence of Constraint): the members, at least one.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_safe.constraints import BoxObstacle, ParallelBarriers
        >>> walls = ParallelBarriers(low=-1.0, high=1.0, position_index=1)
        >>> box = BoxObstacle(center=[2.0, 0.0], half_extents=[0.5, 0.5])
        >>> union = walls | box
        >>> td = TensorDict({"observation": torch.tensor([[2.0, 0.2], [0.0, 0.0]])}, [2])
        >>> union.distance(td)
        tensor([-0.3000,  1.0000])
    """

    def __init__(self, constraints: Sequence[Constraint]):
        constraints = list(constraints)
        if not constraints or not all(isinstance(c, Constraint) for c in constraints):
            raise TypeError(
                f"constraints must be a non-empty sequence of Constraint, got {constraints!r}."
            )
        flat = []
        for c in constraints:
            flat.extend(c.constraints if isinstance(c, UnionConstraint) else [c])
        self.constraints = flat
        keys = []
        for c in flat:
            keys.extend(k for k in c.in_keys if k not in keys)
        self.in_keys = keys

    def distance(self, td: TensorDictBase) -> torch.Tensor:
        distances = torch.stack([c.distance(td) for c in self.constraints], dim=-1)
        return distances.min(dim=-1).values

    def __repr__(self) -> str:
        return f"UnionConstraint({self.constraints!r})"
