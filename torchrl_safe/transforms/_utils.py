"""Private helpers of the safety transforms: per-element layouts, NaN checks, reset masks.

The argument validators and missing-key errors they share with the other layers live in
:mod:`torchrl_safe._utils`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_safe._utils import owner_name


def per_element(
    value: torch.Tensor, batch_size: torch.Size, key: NestedKey, owner: object
) -> torch.Tensor:
    """``value`` as one entry per batch element: accepts ``[*B]`` and ``[*B, 1]``.

    Env signals come in both layouts (TorchRL's ``reward`` and ``done`` carry a trailing
    singleton, Safety-Gymnasium's ``cost`` and our ``constraint_distance`` do not), so the
    transforms accept either and say which shape they expected otherwise.
    """
    shape = value.shape
    if shape == batch_size:
        return value
    if len(shape) == len(batch_size) + 1 and shape[-1] == 1 and shape[:-1] == batch_size:
        return value.squeeze(-1)
    raise ValueError(
        f"{owner_name(owner)} expects {key!r} of shape {list(batch_size)} or "
        f"{[*batch_size, 1]} (the batch shape, optionally with a trailing 1), "
        f"got {list(shape)}."
    )


DISTANCE_HINT = "a signed distance must be a number (+inf is allowed, meaning no unsafe set)"


def check_not_nan(
    value: torch.Tensor, what: str, owner: object, *, hint: str = DISTANCE_HINT
) -> None:
    """Raises a ``ValueError`` if ``value`` holds a NaN; ``hint`` says what was expected.

    ``+inf`` passes on purpose: it is what an unconstrained twin task reports as its distance
    (no unsafe set, infinitely far away). A NaN has no safe/unsafe meaning and would silently
    compare as safe or give a NaN reward, so it is refused.
    """
    if value.is_meta or not value.is_floating_point():
        # shape-only tensors (tracing, memory planning) have no values; integers cannot be NaN
        return
    if value.numel() == 1:
        # one value (a single env): one host read is cheaper than any reduction
        bad = math.isnan(value.item())
    else:
        # a NaN makes the sum NaN: one reduction and one host read in the common case; only
        # then is the elementwise test needed, since +inf and -inf together also sum to NaN
        bad = math.isnan(value.sum().item()) and bool(torch.isnan(value).any())
    if bad:
        raise ValueError(f"{owner_name(owner)} found a NaN in {what}: {hint}; got {value}.")


class ScalarTensors:
    """0-d tensors of Python numbers, made once per (value, dtype, device).

    ``x * 0.5`` and ``x <= 0.5`` wrap the Python number into a fresh tensor on every call,
    which on the small tensors of a single env costs more than the operation itself; a
    cached 0-d tensor of ``x``'s dtype skips that and gives the same result (same dtype, so
    no extra rounding). Keyed by the value too, so that a changed attribute (a new
    ``threshold``, say) is picked up.
    """

    def __init__(self):
        self._cache: dict = {}

    def get(self, value: float, like: torch.Tensor) -> torch.Tensor | float:
        """``value`` as a 0-d tensor of ``like``'s dtype and device (floating ``like`` only;
        for others ``value`` itself, as the Python number promotes them correctly)."""
        if not like.is_floating_point():
            return value
        key = (value, like.dtype, like.device)
        found = self._cache.get(key)
        if found is None:
            if len(self._cache) >= 16:
                self._cache.clear()  # values that keep changing must not grow it forever
            found = self._cache[key] = torch.tensor(value, dtype=like.dtype, device=like.device)
        return found


# -- resets ------------------------------------------------------------------------------------
def reset_mask(
    tensordict: TensorDictBase | None, reset_keys: Sequence[NestedKey], batch_size: torch.Size
) -> torch.Tensor | None:
    """Which batch elements a reset call resets, shape ``batch_size``; ``None`` for all.

    TorchRL passes partial resets as boolean ``_reset`` entries shaped like the done entries
    (``[*B, 1]``, or deeper for nested done keys). An element is reset when any entry below it
    is set; with no ``_reset`` entry at all, everything is reset.
    """
    if tensordict is None:
        return None
    mask = None
    for key in reset_keys:
        value = tensordict.get(key, None)
        if value is None:
            continue
        ndim = len(batch_size)
        if value.ndim > ndim:
            value = value.reshape(*value.shape[:ndim], -1).any(-1)
        value = value.expand(batch_size)
        mask = value if mask is None else mask | value
    return mask


def parent_reset_keys(transform) -> list[NestedKey]:
    """The ``_reset`` keys of the env ``transform`` sits on (``["_reset"]`` without one)."""
    parent = transform.parent
    return list(parent.reset_keys) if parent is not None else ["_reset"]
