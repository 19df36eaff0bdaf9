"""The float32 emulation behind the one-state paths: exact roundings, checked against torch."""

from __future__ import annotations

import random
import struct
from fractions import Fraction

import pytest
import torch

from torchrl_safe.constraints import _float32 as F


def exact_f32(value: Fraction) -> float:
    """``value`` rounded to float32 (nearest, ties to even), by brute force on neighbours."""
    near = F.f32(float(value))
    bits = struct.unpack("<I", struct.pack("<f", near))[0]
    candidates = [struct.unpack("<f", struct.pack("<I", bits + k))[0] for k in (-1, 0, 1)]
    return min(candidates, key=lambda c: (abs(Fraction(c) - value), int(F.f32(c) != c)))


def random_f32(rng: random.Random, low: int = -6, high: int = 1) -> float:
    return F.f32(rng.random() * 10.0 ** rng.uniform(low, high))


def test_fma_rounds_once_from_the_exact_value():
    rng = random.Random(0)
    for _ in range(3000):
        a, b, c = random_f32(rng), random_f32(rng), random_f32(rng, -12, 0)
        assert F.fma(a, b, c) == exact_f32(Fraction(a) * Fraction(b) + Fraction(c))


def test_fma_breaks_the_double_sums_ties():
    # b * b = (2**24 + 2**13 + 1) * 2**-28 lies exactly halfway between two float32; a tiny
    # positive c decides the rounding, which a double sum (b * b + c) loses
    b, c = 4097 * 2.0**-14, 2.0**-80
    assert F.f32(b * b + c) < F.fma(b, b, c) == exact_f32(Fraction(b) ** 2 + Fraction(c))


def test_norm2_matches_torch():
    mode = F.norm2_mode()
    if mode is None:
        # nothing to compare: the callers then keep torch's path, which
        # test_without_a_matching_emulation_the_callers_keep_torchs_path checks on every build
        pytest.skip("this torch build computes the norm in a way the emulation does not cover")
    rng = random.Random(1)
    pairs = [(random_f32(rng), random_f32(rng)) for _ in range(2000)]
    expected = torch.linalg.vector_norm(torch.tensor(pairs), dim=-1).tolist()
    assert [mode(a, b) for a, b in pairs] == expected


def test_add_alpha_matches_torch():
    mode = F.add_alpha_mode()
    if mode is None:
        # as above: the callers keep torch's path (checked below on every build)
        pytest.skip("this torch build adds with alpha in a way the emulation does not cover")
    rng = random.Random(2)
    x = torch.tensor([-random_f32(rng) for _ in range(2000)])
    y = torch.tensor([-random_f32(rng, -3, 3) for _ in range(2000)])
    for weight in (0.3, 0.7, 2.5, 1e-3):
        expected = torch.add(x, y, alpha=weight).tolist()
        w = F.f32(weight)
        assert [mode(a, w, b) for a, b in zip(x.tolist(), y.tolist(), strict=True)] == expected


def test_f32_refuses_values_past_the_normal_range():
    assert F.f32(0.1) == struct.unpack("f", struct.pack("f", 0.1))[0]
    with pytest.raises(F.Unsupported):
        F.f32(1e39)
    with pytest.raises(F.Unsupported):
        F.f32(1e-40)  # subnormal: a flush-to-zero mode would change it
    assert F.f32(0.0) == 0.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.int64, torch.bool])
@pytest.mark.parametrize("shape", [(), (1,), (1, 1)])
def test_tensor_is_a_fresh_cpu_tensor(dtype, shape):
    out = F.tensor(1, dtype, shape)
    assert out.dtype == dtype and out.shape == shape and out.device.type == "cpu"
    assert out.item() == 1 and F.tensor(1, dtype, shape).data_ptr() != out.data_ptr()


def test_without_a_matching_emulation_the_callers_keep_torchs_path(monkeypatch):
    # as on a torch build whose kernels neither emulation reproduces: the modes are None
    from tensordict import TensorDict

    from torchrl_safe.constraints import BoxObstacle
    from torchrl_safe.transforms import PotentialFieldReward

    monkeypatch.setitem(F._MODES, "norm2", None)
    monkeypatch.setitem(F._MODES, "add_alpha", None)
    box = BoxObstacle([0.5, -1.0], [2.0, 0.25])
    state = torch.tensor([3.1, 0.7])
    assert box._one_state(state) is None
    # outside the box: the norm of how far each coordinate lies past its half extent
    expected = torch.linalg.vector_norm(torch.tensor([3.1 - 0.5 - 2.0, 0.7 + 1.0 - 0.25]))
    torch.testing.assert_close(box.distance(TensorDict({"observation": state}, [])), expected)
    field = PotentialFieldReward(coef=0.01, mode="add", weight=0.5)
    distance, task = torch.tensor(0.2), torch.tensor([-0.5])
    assert field._one_state(distance, task) is None
    td = field._call(TensorDict({"constraint_distance": distance, "reward": task}, []))
    torch.testing.assert_close(td["reward"], task + 0.5 * (-0.01 / 0.2**2))
