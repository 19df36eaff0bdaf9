"""Unsafe-set shapes the tasks use: parallel barriers, boxes and circles."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_safe._utils import check_finite, check_positive, read_key
from torchrl_safe.constraints import _float32
from torchrl_safe.constraints.base import (
    ConstantCache,
    Constraint,
    PositionSelector,
    check_indices,
)

__all__ = ["ParallelBarriers", "BoxObstacle", "CircleObstacles"]


def _vector(name: str, value: Sequence[float], dims: int | None = None) -> tuple[float, ...]:
    try:
        out = tuple(check_finite(name, v) for v in value)
    except TypeError as err:
        raise TypeError(f"{name} must be a sequence of numbers, got {value!r}.") from err
    if not out or (dims is not None and len(out) != dims):
        raise ValueError(f"{name} must hold {dims or 'at least one'} numbers, got {value!r}.")
    return out


class ParallelBarriers(Constraint):
    """Two parallel barriers: safe strictly between ``low`` and ``high`` along one coordinate.

    With :math:`p` the coordinate ``position_index`` of ``position_key``:

    .. math::

        d(s) = \\min(p - \\text{low},\\; \\text{high} - p)

    The optional ``buffer_width`` marks the band of that width inside each barrier (between
    the barrier and an inner line) as the buffer area of the task: it is safe, and
    :meth:`in_buffer` tells whether a state lies in it.

    Args:
        low (float): position of the lower barrier.
        high (float): position of the upper barrier, ``> low``.
        position_index (int): the coordinate of ``position_key`` the barriers bound.

    Keyword Args:
        position_key (NestedKey): the entry holding the position. Default ``"observation"``.
        buffer_width (float): width of each buffer area, in ``[0, (high - low) / 2)``.
            Default ``0``.

    Reference: the Ant task of section 4.5.1 of the thesis (after Achiam et al. 2017).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> c = ParallelBarriers(low=-2.0, high=2.0, position_index=1, buffer_width=0.5)
        >>> td = TensorDict({"observation": torch.tensor([[0.0, 1.75], [0.0, -2.5]])}, [2])
        >>> c.distance(td)
        tensor([ 0.2500, -0.5000])
        >>> c.in_buffer(td)
        tensor([ True, False])
    """

    def __init__(
        self,
        low: float,
        high: float,
        position_index: int,
        *,
        position_key: NestedKey = "observation",
        buffer_width: float = 0.0,
    ):
        self.low = check_finite("low", low)
        self.high = check_finite("high", high)
        if not self.high > self.low:
            raise ValueError(f"high must be greater than low, got low={low}, high={high}.")
        (self.position_index,) = check_indices([position_index], 1)
        self._select = PositionSelector((self.position_index,))
        self.buffer_width = check_finite("buffer_width", buffer_width)
        if not 0.0 <= self.buffer_width < (self.high - self.low) / 2:
            raise ValueError(
                f"buffer_width must lie in [0, (high - low) / 2) = [0, {(high - low) / 2}), "
                f"got {buffer_width}."
            )
        self.position_key = position_key
        self.in_keys = [position_key]

    def _coordinate(self, td: TensorDictBase) -> torch.Tensor:
        value = read_key(td, self.position_key, self)
        return self._select(value)[..., 0]

    def distance(self, td: TensorDictBase) -> torch.Tensor:
        p = self._coordinate(td)
        return torch.minimum(p - self.low, self.high - p)

    def in_buffer(self, td: TensorDictBase) -> torch.Tensor:
        """``True`` for safe states within ``buffer_width`` of a barrier."""
        d = self.distance(td)
        return (d > 0) & (d <= self.buffer_width)

    def __repr__(self) -> str:
        return (
            f"ParallelBarriers(low={self.low}, high={self.high}, "
            f"position_index={self.position_index}, position_key={self.position_key!r}, "
            f"buffer_width={self.buffer_width})"
        )


class BoxObstacle(Constraint):
    """An axis-aligned box (a bar, when thin) that must not be entered.

    With :math:`p` the selected position, :math:`c` the centre and :math:`h` the half extents,
    :math:`q = |p - c| - h` and the signed distance of the box is

    .. math::

        d(s) = \\lVert \\max(q, 0) \\rVert_2 + \\min(\\max_i q_i, 0)

    positive outside the box and negative inside it.

    Args:
        center (sequence of float): the box centre, one number per position dimension.
        half_extents (sequence of float): positive half sizes, same length as ``center``.

    Keyword Args:
        position_key (NestedKey): the entry holding the position. Default ``"observation"``.
        position_indices (sequence of int): the coordinates of ``position_key`` that form
            the position. Default ``(0, 1)``, or ``range(len(center))``.

    Reference: the Reacher barrier of section 4.5.1 of the thesis.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> bar = BoxObstacle(center=[0.0, 0.0], half_extents=[0.1, 1.0])
        >>> td = TensorDict({"observation": torch.tensor([[0.4, 0.0], [0.05, 0.5]])}, [2])
        >>> bar.distance(td)
        tensor([ 0.3000, -0.0500])
    """

    def __init__(
        self,
        center: Sequence[float],
        half_extents: Sequence[float],
        *,
        position_key: NestedKey = "observation",
        position_indices: Sequence[int] | None = None,
    ):
        self.center = _vector("center", center)
        self.half_extents = _vector("half_extents", half_extents, len(self.center))
        if any(h <= 0 for h in self.half_extents):
            raise ValueError(f"half_extents must all be > 0, got {half_extents!r}.")
        if position_indices is None:
            position_indices = range(len(self.center))
        self.position_indices = check_indices(position_indices, len(self.center))
        self._select = PositionSelector(self.position_indices)
        self.position_key = position_key
        self.in_keys = [position_key]
        self._constants = ConstantCache(center=self.center, half=self.half_extents)
        # one 2-D state (a single env's step) is computed on Python floats: see _one_state
        self._one_state_constants = None
        if len(self.center) == 2 and min(self.half_extents) >= 1e-6:
            # (half extents of at least a micrometre keep every intermediate of the Python
            # path in float32's normal range, where no flush-to-zero mode can differ)
            try:
                cx, cy = (_float32.f32(v) for v in self.center)
                hx, hy = (_float32.f32(v) for v in self.half_extents)
            except _float32.Unsupported:
                pass  # a geometry beyond float32's range: torch handles it
            else:
                self._one_state_constants = (*self.position_indices, cx, cy, hx, hy)

    def distance(self, td: TensorDictBase) -> torch.Tensor:
        value = read_key(td, self.position_key, self)
        if value.ndim == 1:
            out = self._one_state(value)
            if out is not None:
                return out
        p = self._select(value)
        constants = self._constants.get(p)
        q = (p - constants["center"]).abs().sub_(constants["half"])
        inside = q.amax(-1).clamp_max(0)
        return torch.linalg.vector_norm(q.clamp_min(0), dim=-1) + inside

    def _finite_one_state(self, td: TensorDictBase) -> torch.Tensor | None:
        value = read_key(td, self.position_key, self)
        return self._one_state(value) if value.ndim == 1 else None

    def _one_state(self, value: torch.Tensor) -> torch.Tensor | None:
        """The distance of one 2-D float32 state on the CPU, or ``None`` where torch must
        compute it (other dtypes, devices, gradients, non-finite or extreme values).

        The dozen tensor operations above cost tens of microseconds of dispatch on one state,
        every real step (the env's own safety info and ``ConstraintDistance`` both score it),
        so the same float32 operations run on Python floats instead, bit for bit as torch
        rounds them (:mod:`~torchrl_safe.constraints._float32`), and one tensor is made of the
        result. With :math:`q = |p - c| - h`, :math:`\\max(q, 0)` and
        :math:`\\min(\\max_i q_i, 0)` are never both non-zero, so the distance is the norm
        where some :math:`q_i > 0` and :math:`\\max_i q_i` otherwise. With half extents of at
        least 1e-6 every :math:`q_i` is 0 or at least about 1e-13, so no intermediate is
        subnormal (where flush-to-zero modes would differ); a :math:`q_i` that overflows to
        infinity is positive and reaches the norm, whose checked roundings send the state
        back to torch.
        """
        constants = self._one_state_constants
        if (
            constants is None
            or value.dtype is not torch.float32
            or not value.is_cpu
            or value.requires_grad
            or torch.compiler.is_compiling()
        ):
            return None
        norm2 = _float32.norm2_mode()
        i, j, cx, cy, hx, hy = constants
        if norm2 is None or value.shape[0] <= max(i, j):
            return None  # no exact emulation here, or the selector's error to raise
        try:
            row = value.tolist()
        except RuntimeError:  # a tensor without data (a fake or functorch tensor)
            return None
        px, py = row[i], row[j]
        if not (math.isfinite(px) and math.isfinite(py)):
            return None  # NaN and inf follow torch's own rules
        pack, unpack = _float32._pack, _float32._unpack
        try:
            # q = |p - c| - h, each operation rounded to float32 as torch rounds it
            qx = unpack(pack(abs(unpack(pack(px - cx))[0]) - hx))[0]
            qy = unpack(pack(abs(unpack(pack(py - cy))[0]) - hy))[0]
            if qx > 0.0 or qy > 0.0:
                distance = norm2(qx if qx > 0.0 else 0.0, qy if qy > 0.0 else 0.0)
            else:
                distance = qx if qx > qy else qy
        except _float32.Unsupported:
            return None
        return _float32.tensor(distance, torch.float32)

    def __repr__(self) -> str:
        return (
            f"BoxObstacle(center={self.center}, half_extents={self.half_extents}, "
            f"position_key={self.position_key!r}, position_indices={self.position_indices})"
        )


class CircleObstacles(Constraint):
    """Discs (balls) whose centres are read from a context key, as random obstacles are.

    With :math:`p` the selected position, :math:`c_j` the centres and :math:`r` the radius:

    .. math::

        d(s) = \\min_j \\lVert p - c_j \\rVert_2 - r

    Args:
        radius (float): the obstacles' radius, ``> 0``.

    Keyword Args:
        centers_key (NestedKey): the entry holding the centres, shape ``[*B, K, D]``.
            Default ``"obstacles"``.
        position_key (NestedKey): the entry holding the position. Default ``"observation"``.
        position_indices (sequence of int): the ``D`` coordinates of ``position_key`` that
            form the position. Default ``(0, 1)``.

    Reference: the Racecar task of section 4.5.1 of the thesis.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> c = CircleObstacles(radius=0.5)
        >>> td = TensorDict(
        ...     {
        ...         "observation": torch.tensor([[0.0, 0.0, 7.0]]),
        ...         "obstacles": torch.tensor([[[3.0, 4.0], [1.0, 0.0]]]),
        ...     },
        ...     [1],
        ... )
        >>> c.distance(td)
        tensor([0.5000])
    """

    def __init__(
        self,
        radius: float,
        *,
        centers_key: NestedKey = "obstacles",
        position_key: NestedKey = "observation",
        position_indices: Sequence[int] = (0, 1),
    ):
        self.radius = check_positive("radius", radius)
        self.position_indices = check_indices(position_indices)
        self._select = PositionSelector(self.position_indices)
        self.centers_key = centers_key
        self.position_key = position_key
        self.in_keys = [position_key, centers_key]

    def distance(self, td: TensorDictBase) -> torch.Tensor:
        p = self._select(read_key(td, self.position_key, self))
        centers = read_key(td, self.centers_key, self)
        if centers.shape[-1] != p.shape[-1]:
            raise ValueError(
                f"{self.centers_key!r} must have shape [*B, K, {p.shape[-1]}], got "
                f"{tuple(centers.shape)}."
            )
        gaps = torch.linalg.vector_norm(p.unsqueeze(-2) - centers, dim=-1)
        return gaps.amin(-1) - self.radius

    def __repr__(self) -> str:
        return (
            f"CircleObstacles(radius={self.radius}, centers_key={self.centers_key!r}, "
            f"position_key={self.position_key!r}, position_indices={self.position_indices})"
        )
