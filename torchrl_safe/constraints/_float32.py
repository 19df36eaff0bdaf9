"""Float32 arithmetic on Python numbers, bit for bit as torch computes it on one element.

A single env hands the safety code one state at a time, where every torch operation costs
microseconds of dispatch for one multiply. The constraints and transforms therefore compute a
single state's result on Python floats and make one tensor of it, and for that they need
the exact float32 results torch gives.

Float32 sums, differences, products, quotients and square roots are emulated exactly by
computing in double precision and rounding to float32 once (double has more than twice
float32's precision plus two bits, so the double rounding is innocuous). A fused
multiply-add rounds once from the exact value, which double cannot always hold, so
:func:`fma` corrects the double sum with its exact error. Which of these torch's kernels use
(the vectorized CPU kernels fuse multiply-adds where the CPU has FMA) depends on the build
and the CPU, so each emulated kernel is checked against torch once per process
(:func:`norm2_mode`, :func:`add_alpha_mode`); where none matches, callers keep the torch
path. Values outside float32's finite normal range make the helpers raise
:class:`Unsupported`, on which callers also keep the torch path.

The results are made into tensors by :func:`tensor`, through a NumPy scalar: of the public
ways to make a fresh one-element CPU tensor it has the least overhead.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import torch

__all__ = [
    "Unsupported",
    "f32",
    "fma",
    "norm2",
    "norm2_mode",
    "add_alpha",
    "add_alpha_mode",
    "tensor",
]

_FLOAT32 = struct.Struct("f")
_pack, _unpack = _FLOAT32.pack, _FLOAT32.unpack
_NUMPY_DTYPES = {
    torch.float32: np.float32,
    torch.float64: np.float64,
    torch.int64: np.int64,
    torch.bool: np.bool_,
}


def tensor(value, dtype: torch.dtype, shape: tuple = ()) -> torch.Tensor:
    """A fresh CPU tensor of ``dtype`` and the one-element ``shape`` holding ``value``.

    (``torch.from_numpy`` of a NumPy scalar array: about a microsecond less than
    ``new_full`` or ``torch.full``, on every entry a single env's step writes.)
    """
    array = np.array(value, _NUMPY_DTYPES[dtype])
    return torch.from_numpy(array.reshape(shape) if shape else array)


#: float32's smallest normal number: below it the hardware may flush to zero
TINY = 1.1754943508222875e-38
#: float32's largest finite number
HUGE = 3.4028234663852886e38


class Unsupported(ArithmeticError):
    """A value the Python path does not emulate (overflow, subnormal, non-finite)."""


def f32(x: float) -> float:
    """``x`` rounded to the nearest float32 (ties to even), as a Python float.

    Raises :class:`Unsupported` where the result is not a finite float32 (an ``x`` past its
    range, which ``struct`` rounds to infinity, or not finite itself) and for non-zero
    results below its normal range (which a flush-to-zero mode would change).
    """
    y = _unpack(_pack(x))[0]
    if -TINY < y < TINY:
        if y != 0.0:
            raise Unsupported(x)
    elif not -HUGE <= y <= HUGE:
        raise Unsupported(x)
    return y


def fma(a: float, b: float, c: float) -> float:
    """``a * b + c`` rounded once to float32, for float32 values ``a``, ``b``, ``c``."""
    p = a * b  # exact: two float32 significands fit in a double's
    s = p + c
    # TwoSum: the exact error of the double sum, so that s + e = p + c exactly
    bv = s - p
    e = (p - (s - bv)) + (c - bv)
    r = f32(s)
    if e != 0.0 and r != s:
        # the double sum only misleads where it lies exactly halfway between two float32s
        # (its rounding then ties to even); the exact value lies on e's side of it
        other = 2.0 * s - r
        if other != r and f32(other) == other and ((e > 0.0) == (other > r)):
            return other
    return r


def norm2(a: float, b: float) -> float:
    """The float32 2-norm of ``(a, b)`` as torch's fused CPU reduction computes it."""
    return f32(math.sqrt(fma(b, b, f32(a * a))))


def _norm2_plain(a: float, b: float) -> float:
    """The 2-norm with separate roundings (kernels without fused multiply-adds)."""
    return f32(math.sqrt(f32(f32(a * a) + f32(b * b))))


def add_alpha(x: float, alpha: float, y: float) -> float:
    """``torch.add(x, y, alpha=alpha)`` on float32 values, fused: ``x + alpha * y``."""
    return fma(alpha, y, x)


def _add_alpha_plain(x: float, alpha: float, y: float) -> float:
    return f32(x + f32(alpha * y))


# -- the once-per-process checks against torch ----------------------------------------------
_MODES: dict = {}


def _probes(n: int, seed: int) -> list[float]:
    """``n`` float32 numbers spread over magnitudes 1e-4 to 10 (where roundings differ)."""
    gen = torch.Generator().manual_seed(seed)
    mantissa = torch.rand(n, generator=gen, dtype=torch.float64)
    scale = 10.0 ** (torch.rand(n, generator=gen, dtype=torch.float64) * 5 - 4)
    return (mantissa * scale).to(torch.float32).tolist()


def _calibrate(name: str, candidates: dict, reference):
    """The first of ``candidates`` (result: emulation of ``reference(x, y)``) whose
    emulation equals torch's result on every probe, else ``None``; stored in ``_MODES``."""
    xs, ys = _probes(256, 1), _probes(256, 2)
    found = None
    try:
        expected = [reference(x, y) for x, y in zip(xs, ys, strict=True)]
        for result, emulation in candidates.items():
            if all(emulation(x, y) == want for x, y, want in zip(xs, ys, expected, strict=True)):
                found = result
                break
    except Unsupported:
        found = None
    _MODES[name] = found
    return found


def _norm2_reference(a: float, b: float) -> float:
    return torch.linalg.vector_norm(torch.tensor([a, b], dtype=torch.float32)).item()


def norm2_mode():
    """The emulation ``f(a, b)`` of ``torch.linalg.vector_norm`` on a float32 ``[2]`` tensor
    that matches this process's torch, or ``None`` (then callers compute it with torch)."""
    found = _MODES.get("norm2", _MODES)
    if found is _MODES:
        candidates = {norm2: norm2, _norm2_plain: _norm2_plain}
        found = _calibrate("norm2", candidates, _norm2_reference)
    return found


_ALPHA_PROBE = 0.30000001192092896  # 0.3 in float32


def _add_alpha_reference(x: float, y: float) -> float:
    x, y = (torch.tensor([v], dtype=torch.float32) for v in (x, -y))
    return torch.add(x, y, alpha=_ALPHA_PROBE).item()


def add_alpha_mode():
    """The emulation ``f(x, alpha, y)`` of ``torch.add(x, y, alpha=alpha)`` on float32
    ``[1]`` tensors that matches this process's torch, or ``None``."""
    found = _MODES.get("add_alpha", _MODES)
    if found is _MODES:
        candidates = {
            f: (lambda x, y, f=f: f(x, _ALPHA_PROBE, -y)) for f in (add_alpha, _add_alpha_plain)
        }
        found = _calibrate("add_alpha", candidates, _add_alpha_reference)
    return found
