"""Private helpers of the safety transforms: argument validators, missing-key errors, masks.

The validators take the ``owner`` (the class, its name or an instance) only to name it in the
message, so a bad argument always reads ``"Owner: name must be ..., got ..."``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key


def owner_name(owner: object) -> str:
    """The name an error message gives ``owner``: a string as is, else its class' name."""
    if isinstance(owner, str):
        return owner
    return owner.__name__ if isinstance(owner, type) else type(owner).__name__


# -- argument validators ---------------------------------------------------------------------
def finite_number(name: str, value: float, owner: object) -> float:
    """``value`` as a finite float, or a ``ValueError`` naming it."""
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"{owner_name(owner)}: {name} must be a finite number, got {value!r}."
        ) from err
    if not math.isfinite(out):
        raise ValueError(f"{owner_name(owner)}: {name} must be a finite number, got {value!r}.")
    return out


def positive_number(name: str, value: float, owner: object) -> float:
    """``value`` as a finite float ``> 0``, or a ``ValueError`` naming it."""
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"{owner_name(owner)}: {name} must be a number > 0, got {value!r}."
        ) from err
    if not math.isfinite(out) or out <= 0:
        raise ValueError(f"{owner_name(owner)}: {name} must be a finite number > 0, got {value!r}.")
    return out


def non_negative_number(name: str, value: float, owner: object) -> float:
    """``value`` as a finite float ``>= 0``, or a ``ValueError`` naming it."""
    out = finite_number(name, value, owner)
    if out < 0:
        raise ValueError(f"{owner_name(owner)}: {name} must be >= 0, got {value!r}.")
    return out


def integer(name: str, value: int, owner: object, *, minimum: int | None = None) -> int:
    """``value`` as an ``int`` (``bool`` refused), at least ``minimum`` if given.

    A wrong type raises a ``TypeError``, a value below ``minimum`` a ``ValueError``.
    """
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{owner_name(owner)}: {name} must be an int, got {value!r}.")
    if minimum is not None and value < minimum:
        raise ValueError(f"{owner_name(owner)}: {name} must be an int >= {minimum}, got {value!r}.")
    return value


def boolean(name: str, value: bool, owner: object) -> bool:
    """``value`` if it is a ``bool``, else a ``TypeError`` naming it (``0``/``1`` refused)."""
    if not isinstance(value, bool):
        raise TypeError(f"{owner_name(owner)}: {name} must be a bool, got {value!r}.")
    return value


def nested_key(name: str, value: NestedKey, owner: object) -> NestedKey:
    """``value`` as a flat :data:`NestedKey` (``unravel_key``), or a ``TypeError`` naming it.

    Accepted: a non-empty string, or a non-empty tuple of them (tuples may nest). Checked here
    because ``unravel_key`` itself reports ``None`` with a tensordict-internal message and
    silently drops non-string tuple items.
    """

    def parts(key) -> list:
        if isinstance(key, str):
            return [key]
        if isinstance(key, tuple):
            return [p for item in key for p in parts(item)]
        return [None]

    flat = parts(value)
    if not flat or any(not isinstance(p, str) or not p for p in flat):
        raise TypeError(
            f"{owner_name(owner)}: {name} must be a key of a tensordict (a non-empty string or "
            f"a tuple of them, e.g. 'cost' or ('safety', 'cost')), got {value!r}."
        )
    return unravel_key(value)


# -- reading entries ---------------------------------------------------------------------------
def key_list(td: TensorDictBase) -> list[str]:
    """The leaf keys of ``td`` as sorted strings, for error messages."""
    return sorted(map(str, td.keys(include_nested=True, leaves_only=True)))


def missing_key(owner: object, key: NestedKey, td: TensorDictBase) -> KeyError:
    """The ``KeyError`` a transform raises when ``key`` is absent from ``td``."""
    return KeyError(
        f"{owner_name(owner)} reads the key {key!r}, which the tensordict lacks; "
        f"its keys are {key_list(td)}."
    )


def read(td: TensorDictBase, key: NestedKey, owner: object) -> torch.Tensor:
    """``td[key]``, or the :func:`missing_key` error naming the key and ``owner``."""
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
        # one value (a single env): one host read is cheaper than two reductions
        bad = math.isnan(value.item())
    else:
        # a NaN makes the sum NaN; only then is the (costlier) elementwise test needed,
        # since +inf and -inf together also sum to NaN
        bad = bool(torch.isnan(value.sum())) and bool(torch.isnan(value).any())
    if bad:
        raise ValueError(f"{owner_name(owner)} found a NaN in {what}: {hint}; got {value}.")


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
