"""MultiInputMLP's inputs: the raw entries, derived features appended, or the features alone."""

from __future__ import annotations

import pytest
import torch

from torchrl_safe.models import MultiInputMLP


def offset(inputs):
    return inputs["goal"] - inputs["observation"][..., :2]


def net(**kwargs):
    torch.manual_seed(0)
    return MultiInputMLP(
        [1, 1], out_features=3, num_cells=[8], input_names=["observation", "goal"], **kwargs
    )


def test_features_alone_feed_the_mlp_exactly():
    obs, goal = torch.randn(5, 4), torch.randn(5, 2)
    only = net(features=offset, raw_inputs=False)
    out = only(obs, goal)
    # the first layer was sized by the 2 derived inputs, not the 6 raw ones plus them
    assert only.mlp[0].in_features == 2
    torch.testing.assert_close(out, only.mlp(offset({"observation": obs, "goal": goal})))
    both = net(features=offset)
    assert both(obs, goal).shape == out.shape and both.mlp[0].in_features == 8


def test_features_alone_ignore_what_they_do_not_read():
    only = net(features=offset, raw_inputs=False)
    obs, goal = torch.randn(5, 4), torch.randn(5, 2)
    moved = obs.clone()
    moved[:, 2:] += 10.0  # entries the features do not read
    assert torch.equal(only(obs, goal), only(moved, goal))


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"raw_inputs": False}, ValueError, "raw_inputs=False needs features"),
        ({"raw_inputs": 0, "features": offset}, TypeError, "raw_inputs must be a bool"),
    ],
)
def test_bad_options_are_named(kwargs, error, match):
    with pytest.raises(error, match=match):
        net(**kwargs)


def test_a_wrong_number_of_inputs_is_named():
    only = net(features=offset, raw_inputs=False)
    with pytest.raises(ValueError, match="expects 2 inputs, got 1"):
        only(torch.randn(4))
