"""Small helpers the safety transforms share (functions only, no public API)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey


def key_list(td: TensorDictBase) -> list[str]:
    """The leaf keys of ``td`` as sorted strings, for error messages."""
    return sorted(map(str, td.keys(include_nested=True, leaves_only=True)))


def missing_key(owner: object, key: NestedKey, td: TensorDictBase) -> KeyError:
    """The ``KeyError`` a transform raises when ``key`` is absent from ``td``."""
    return KeyError(
        f"{type(owner).__name__} reads the key {key!r}, which the tensordict lacks; "
        f"its keys are {key_list(td)}."
    )


def read(td: TensorDictBase, key: NestedKey, owner: object) -> torch.Tensor:
    """``td[key]``, or a ``KeyError`` naming the key and the transform ``owner``."""
    value = td.get(key, None)
    if value is None:
        raise missing_key(owner, key, td)
    return value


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
        f"{type(owner).__name__} expects {key!r} of shape {list(batch_size)} or "
        f"{[*batch_size, 1]} (the batch shape, optionally with a trailing 1), "
        f"got {list(shape)}."
    )


def check_not_nan(value: torch.Tensor, what: str, owner: object) -> None:
    """Raises a ``ValueError`` if ``value`` holds a NaN.

    ``+inf`` is accepted on purpose: it is what an unconstrained twin task reports (no unsafe
    set, infinitely far away). A NaN has no safe/unsafe meaning and would silently compare as
    safe or give a NaN reward, so it is refused.
    """
    if value.is_meta:
        # shape-only tensors (tracing, memory planning) have no values to test
        return
    if value.numel() == 1:
        # one value (a single env): one host read is cheaper than two reductions
        bad = math.isnan(value.item())
    else:
        # a NaN makes the sum NaN; only then is the (costlier) elementwise test needed,
        # since +inf and -inf together also sum to NaN
        bad = bool(torch.isnan(value.sum())) and bool(torch.isnan(value).any())
    if bad:
        raise ValueError(
            f"{type(owner).__name__} found a NaN in {what}: a signed distance must be a number "
            f"(+inf is allowed, meaning no unsafe set); got {value}."
        )


def positive_number(name: str, value: float, owner: str) -> float:
    """``value`` as a finite float ``> 0``, or a ``ValueError`` naming it."""
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{owner}: {name} must be a number > 0, got {value!r}.") from err
    if not math.isfinite(out) or out <= 0:
        raise ValueError(f"{owner}: {name} must be a finite number > 0, got {value!r}.")
    return out


def finite_number(name: str, value: float, owner: str) -> float:
    """``value`` as a finite float, or a ``ValueError`` naming it."""
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{owner}: {name} must be a finite number, got {value!r}.") from err
    if not math.isfinite(out):
        raise ValueError(f"{owner}: {name} must be a finite number, got {value!r}.")
    return out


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
