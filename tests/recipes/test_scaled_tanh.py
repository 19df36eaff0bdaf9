"""pi_safe's head, ``ScaledTanh``: the real line onto the action box, in two kernels."""

from __future__ import annotations

import torch

from recipes.common.factories import ScaledTanh


def box():
    return torch.tensor([-1.0, 0.0, -0.5]), torch.tensor([1.0, 3.0, 0.25])


def test_maps_onto_the_box_as_the_textbook_formula():
    low, high = box()
    head = ScaledTanh(low, high)
    x = torch.randn(500, 3) * 3
    expected = low + (high - low) * (torch.tanh(x) + 1) / 2
    torch.testing.assert_close(head(x), expected, atol=1e-6, rtol=0)
    saturated = head(torch.tensor([[60.0, 60.0, 60.0], [-60.0, -60.0, -60.0]]))
    torch.testing.assert_close(saturated, torch.stack([high, low]))


def test_saves_only_the_box_and_rederives_after_loading():
    low, high = box()
    head = ScaledTanh(low, high)
    # the checkpoints of earlier runs hold low and high only: they still load strictly
    assert list(head.state_dict()) == ["low", "high"]
    other = ScaledTanh(torch.zeros(3), torch.ones(3))
    other.load_state_dict(head.state_dict())
    x = torch.randn(20, 3)
    assert torch.equal(other(x), head(x))


def test_follows_the_module_to_another_dtype():
    low, high = box()
    head = ScaledTanh(low, high).double()
    assert head(torch.randn(4, 3, dtype=torch.float64)).dtype == torch.float64
