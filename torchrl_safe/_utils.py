"""Private helpers shared by every layer: argument validators and missing-key errors.

It imports nothing from the package, so any layer may import it. Each validator returns the
checked value (converted: a number to ``float``, a key to its flat form) or raises an error
whose message names the argument, what is accepted and what was given. ``owner`` (a class,
its name or an instance) only prefixes the message, ``"Owner: name must be ..., got ..."``.

A value of the wrong type raises :class:`ArgumentTypeError`, which is both a ``TypeError``
and a ``ValueError``: some validators this module replaced raised the one, some the other,
and callers catching either keep working. A value of the right type out of range raises a
``ValueError``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from numbers import Integral, Real

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key

__all__ = [
    "ArgumentTypeError",
    "owner_name",
    "check_int",
    "check_real",
    "check_positive",
    "check_finite",
    "check_bool",
    "check_nested_key",
    "check_choice",
    "key_list",
    "missing_key",
    "read_key",
]


class ArgumentTypeError(TypeError, ValueError):
    """An argument of the wrong type (a ``TypeError`` that callers may also catch as a
    ``ValueError``)."""


def owner_name(owner: object) -> str:
    """The name an error message gives ``owner``: a string as is, else its class' name."""
    if isinstance(owner, str):
        return owner
    return owner.__name__ if isinstance(owner, type) else type(owner).__name__


def _prefix(owner: object | None) -> str:
    return "" if owner is None else f"{owner_name(owner)}: "


def check_int(
    name: str, value: object, *, minimum: int | None = None, owner: object = None, hint: str = ""
) -> int:
    """``value`` as an ``int`` (any integral number, ``bool`` refused) ``>= minimum`` if given.

    ``hint`` (e.g. ``"(FREE = 0, SAFE = 1)"``) is added to the message after the bound.
    """
    more = f" {hint}" if hint else ""
    bound = "" if minimum is None else f" >= {minimum}"
    message = f"{_prefix(owner)}{name} must be an int{bound}{more}, got {value!r}."
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise ArgumentTypeError(message)
    if minimum is not None and value < minimum:
        raise ValueError(message)
    return int(value)


def _interval(low, high, low_open, high_open) -> str:
    if low is None and high is None:
        return "a finite number"
    if high is None:
        return f"a finite number {'>' if low_open else '>='} {low:g}"
    if low is None:
        return f"a finite number {'<' if high_open else '<='} {high:g}"
    left = "(" if low_open else "["
    right = ")" if high_open else "]"
    return f"a finite number in {left}{low:g}, {high:g}{right}"


def check_real(
    name: str,
    value: object,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    owner: object = None,
    hint: str = "",
) -> float:
    """``value`` as a finite ``float`` in the interval from ``low`` to ``high``.

    Accepted: a real number (``bool`` refused) or a one-element tensor. A bound left ``None``
    is unbounded; ``low_open``/``high_open`` exclude the bound itself. ``hint`` says what the
    number means, e.g. ``"(a limit on the expected episode cost)"``.
    """
    accepted = _interval(low, high, low_open, high_open) + (f" {hint}" if hint else "")
    message = f"{_prefix(owner)}{name} must be {accepted}, got {value!r}."
    if isinstance(value, torch.Tensor):
        if value.numel() != 1:
            raise ValueError(
                f"{_prefix(owner)}{name} must be {accepted} (a scalar), "
                f"got a tensor of shape {tuple(value.shape)}."
            )
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, Real):
        raise ArgumentTypeError(message)
    out = float(value)
    inside = math.isfinite(out)
    if inside and low is not None:
        inside = out > low if low_open else out >= low
    if inside and high is not None:
        inside = out < high if high_open else out <= high
    if not inside:
        raise ValueError(message)
    return out


def check_positive(
    name: str, value: object, *, allow_zero: bool = False, owner: object = None, hint: str = ""
) -> float:
    """``value`` as a finite ``float > 0`` (``>= 0`` with ``allow_zero``)."""
    return check_real(name, value, low=0.0, low_open=not allow_zero, owner=owner, hint=hint)


def check_finite(name: str, value: object, *, owner: object = None, hint: str = "") -> float:
    """``value`` as a finite ``float``."""
    return check_real(name, value, owner=owner, hint=hint)


def check_bool(name: str, value: object, *, owner: object = None) -> bool:
    """``value`` if it is a ``bool`` (``0``/``1`` refused)."""
    if not isinstance(value, bool):
        raise ArgumentTypeError(f"{_prefix(owner)}{name} must be a bool, got {value!r}.")
    return value


def check_nested_key(name: str, value: object, *, owner: object = None) -> NestedKey:
    """``value`` as a flat :data:`NestedKey` (``unravel_key``), or an error naming it.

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
        raise ArgumentTypeError(
            f"{_prefix(owner)}{name} must be a key of a tensordict (a non-empty string or "
            f"a tuple of them, e.g. 'cost' or ('safety', 'cost')), got {value!r}."
        )
    return unravel_key(value)


def check_choice(name: str, value: object, accepted: Iterable, *, owner: object = None):
    """``value`` if it is one of ``accepted``, else a ``ValueError`` listing them."""
    accepted = tuple(accepted)
    if value not in accepted:
        raise ValueError(f"{_prefix(owner)}{name} must be one of {accepted!r}, got {value!r}.")
    return value


def key_list(td: TensorDictBase) -> list[str]:
    """The leaf keys of ``td`` as sorted strings, for error messages."""
    return sorted(map(str, td.keys(include_nested=True, leaves_only=True)))


def missing_key(owner: object, key: NestedKey, td: TensorDictBase) -> KeyError:
    """The ``KeyError`` raised when ``owner`` needs ``key`` and ``td`` lacks it."""
    return KeyError(
        f"{owner_name(owner)} reads the key {key!r}, which the tensordict lacks; "
        f"its keys are {key_list(td)}."
    )


def read_key(td: TensorDictBase, key: NestedKey, owner: object) -> torch.Tensor:
    """``td[key]``, or the :func:`missing_key` error naming the key and ``owner``."""
    value = td.get(key, None)
    if value is None:
        raise missing_key(owner, key, td)
    return value


def batch_entry(value: torch.Tensor, batch: torch.Size, what: str) -> torch.Tensor:
    """``value`` as a ``[*B]`` tensor for the batch size ``batch``: a ``[*B, 1]`` one (TorchRL's
    usual trailing unit dim) is squeezed, any other shape is refused with ``what`` named."""
    if value.shape == (*batch, 1):
        value = value.squeeze(-1)
    if value.shape != batch:
        raise ValueError(
            f"{what} must have shape [*B] or [*B, 1] = {list(batch)}, got {list(value.shape)}."
        )
    return value
