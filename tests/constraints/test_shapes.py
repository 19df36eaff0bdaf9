"""Constraint geometry: hand-computed distances, sign properties, shapes and bad input."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from torchrl_safe.constraints import (
    BoxObstacle,
    CircleObstacles,
    Constraint,
    ParallelBarriers,
    UnionConstraint,
)

coords = st.floats(min_value=-10, max_value=10, allow_nan=False, allow_infinity=False)


def obs_td(points, **extra):
    points = torch.as_tensor(points, dtype=torch.float32)
    return TensorDict({"observation": points, **extra}, points.shape[:-1])


class TestParallelBarriers:
    def test_hand_computed(self):
        c = ParallelBarriers(-1.0, 3.0, position_index=1, buffer_width=0.5)
        td = obs_td([[9.0, 0.0], [0.0, 2.9], [0.0, -1.0], [0.0, 4.0], [0.0, 1.0]])
        torch.testing.assert_close(c.distance(td), torch.tensor([1.0, 0.1, 0.0, -1.0, 2.0]))
        assert c.violated(td).tolist() == [False, False, True, True, False]
        assert c.in_buffer(td).tolist() == [False, True, False, False, False]

    @given(y=coords)
    def test_sign_matches_membership(self, y):
        c = ParallelBarriers(-2.0, 2.0, position_index=0)
        d = float(c.distance(obs_td([[y]])))
        assert (d > 0) == (-2.0 < float(torch.tensor(y)) < 2.0)

    @pytest.mark.parametrize(
        "kwargs, match",
        [
            ({"low": 1.0, "high": 1.0, "position_index": 0}, "high must be greater"),
            ({"low": 0.0, "high": float("nan"), "position_index": 0}, "high must be a finite"),
            ({"low": 0.0, "high": 1.0, "position_index": -1}, "position_indices"),
            ({"low": 0.0, "high": 1.0, "position_index": 0, "buffer_width": 0.5}, "buffer_width"),
        ],
    )
    def test_bad_parameters(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            ParallelBarriers(**kwargs)


class TestBoxObstacle:
    def test_hand_computed(self):
        box = BoxObstacle(center=[1.0, 1.0], half_extents=[1.0, 0.5])
        td = obs_td([[1.0, 1.0], [2.5, 1.0], [5.0, 5.5], [1.0, 1.25], [0.0, 1.5]])
        # centre: -0.5 (nearest face); right: 0.5; corner: 3-4-5 triangle; inside 0.25 deep;
        # exactly on a corner: 0
        expected = torch.tensor([-0.5, 0.5, 5.0, -0.25, 0.0])
        torch.testing.assert_close(box.distance(td), expected)

    def test_reads_selected_indices(self):
        box = BoxObstacle([0.0, 0.0], [0.1, 0.1], position_indices=(2, 0))
        td = obs_td([[0.5, 9.0, 0.0]])  # position = (obs[2], obs[0]) = (0, 0.5)
        torch.testing.assert_close(box.distance(td), torch.tensor([0.4]))

    @settings(max_examples=200)
    @given(x=coords, y=coords)
    def test_sign_matches_membership(self, x, y):
        box = BoxObstacle([0.5, -1.0], [2.0, 0.25])
        d = float(box.distance(obs_td([[x, y]])))
        p = torch.tensor([x, y], dtype=torch.float32)
        inside = bool((p - torch.tensor([0.5, -1.0])).abs().le(torch.tensor([2.0, 0.25])).all())
        assert (d <= 0) == inside

    @given(x=coords, y=coords)
    def test_distance_is_exact_outside(self, x, y):
        # outside an axis-aligned box the distance is the Euclidean gap to the nearest point
        box = BoxObstacle([0.0, 0.0], [1.0, 1.0])
        d = float(box.distance(obs_td([[x, y]])))
        nearest = (min(max(x, -1.0), 1.0), min(max(y, -1.0), 1.0))
        gap = math.hypot(x - nearest[0], y - nearest[1])
        if gap > 0:
            assert d == pytest.approx(gap, rel=1e-5, abs=1e-5)

    def test_bad_parameters(self):
        with pytest.raises(ValueError, match="half_extents must all be > 0"):
            BoxObstacle([0.0, 0.0], [1.0, 0.0])
        with pytest.raises(ValueError, match="half_extents must hold 2"):
            BoxObstacle([0.0, 0.0], [1.0])
        with pytest.raises(ValueError, match="position_indices must hold 2"):
            BoxObstacle([0.0, 0.0], [1.0, 1.0], position_indices=(0,))
        with pytest.raises(TypeError, match="center must be a sequence"):
            BoxObstacle(1.0, [1.0])


class TestCircleObstacles:
    def test_hand_computed(self):
        c = CircleObstacles(radius=1.0)
        centers = torch.tensor([[[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]]]).expand(3, 3, 2)
        td = obs_td([[3.0, 4.0], [9.5, 0.0], [0.0, 7.0]], obstacles=centers)
        torch.testing.assert_close(c.distance(td), torch.tensor([4.0, -0.5, 2.0]))

    @given(x=coords, y=coords, cx=coords, cy=coords)
    def test_sign_matches_membership(self, x, y, cx, cy):
        c = CircleObstacles(radius=0.5)
        td = obs_td([[x, y]], obstacles=torch.tensor([[[cx, cy]]]))
        d = float(c.distance(td))
        p = torch.tensor([x, y]) - torch.tensor([cx, cy])
        assert (d <= 0) == bool(p.norm() <= 0.5)

    def test_centres_shape_checked(self):
        c = CircleObstacles(radius=0.5)
        td = obs_td([[0.0, 0.0]], obstacles=torch.zeros(1, 3, 3))
        with pytest.raises(ValueError, match=r"'obstacles' must have shape \[\*B, K, 2\]"):
            c.distance(td)

    def test_bad_radius(self):
        with pytest.raises(ValueError, match="radius must be a finite number > 0"):
            CircleObstacles(radius=0.0)


class TestUnion:
    def test_minimum_and_flattening(self):
        walls = ParallelBarriers(-1.0, 1.0, position_index=1)
        box = BoxObstacle([2.0, 0.0], [0.5, 0.5])
        circles = CircleObstacles(0.1)
        union = walls | box | circles
        assert isinstance(union, UnionConstraint) and len(union.constraints) == 3
        assert union.in_keys == ["observation", "obstacles"]
        td = obs_td([[2.0, 0.0], [0.0, 0.0]], obstacles=torch.tensor([[[5.0, 0.0]], [[0.0, 0.3]]]))
        torch.testing.assert_close(union.distance(td), torch.tensor([-0.5, 0.2]))

    def test_bad_members(self):
        with pytest.raises(TypeError, match="non-empty sequence of Constraint"):
            UnionConstraint([])
        with pytest.raises(TypeError, match="non-empty sequence of Constraint"):
            UnionConstraint([1.0])


@pytest.mark.parametrize("batch", [(), (3,), (2, 4)])
def test_any_leading_shape(batch):
    constraints = [
        ParallelBarriers(-1.0, 1.0, position_index=1),
        BoxObstacle([0.0, 0.0], [0.5, 0.5]),
        CircleObstacles(0.3),
    ]
    td = TensorDict(
        {"observation": torch.randn(*batch, 4), "obstacles": torch.randn(*batch, 3, 2)}, batch
    )
    for c in constraints:
        assert c.distance(td).shape == torch.Size(batch)


def test_missing_key_names_key_and_constraint():
    c = BoxObstacle([0.0, 0.0], [0.5, 0.5], position_key=("robot", "pos"))
    with pytest.raises(KeyError, match=r"BoxObstacle reads the key \('robot', 'pos'\)"):
        c.distance(obs_td([[0.0, 0.0]]))


def test_nested_key_and_short_observation():
    c = BoxObstacle([0.0, 0.0], [0.5, 0.5], position_key=("robot", "pos"))
    td = TensorDict({"robot": {"pos": torch.tensor([[1.0, 0.0]])}}, [1])
    torch.testing.assert_close(c.distance(td), torch.tensor([0.5]))
    short = BoxObstacle([0.0, 0.0], [0.5, 0.5], position_indices=(6, 7))
    with pytest.raises(ValueError, match="do not fit an entry whose last dimension is 2"):
        short.distance(obs_td([[0.0, 0.0]]))


def test_gradients_flow_through_distance():
    # planners and learned models may differentiate through the distance
    c = CircleObstacles(1.0) | BoxObstacle([3.0, 3.0], [0.5, 0.5])
    points = torch.tensor([[2.0, 0.0]], requires_grad=True)
    td = TensorDict({"observation": points, "obstacles": torch.zeros(1, 1, 2)}, [1])
    c.distance(td).sum().backward()
    torch.testing.assert_close(points.grad, torch.tensor([[1.0, 0.0]]))


def test_constraint_is_abstract():
    with pytest.raises(TypeError):
        Constraint()


# -- one state on Python floats: bit for bit the tensor path -----------------------------------
def _tensor_path_twin(box: BoxObstacle) -> BoxObstacle:
    twin = BoxObstacle(box.center, box.half_extents, position_indices=box.position_indices)
    twin._one_state_constants = None  # always the tensor operations
    return twin


def _bits(x: torch.Tensor) -> list[int]:
    return x.reshape(-1).view(torch.int32).tolist()


def test_box_one_state_is_bit_identical_to_the_tensor_path():
    from torchrl_safe.envs import make_constraint

    box = make_constraint("reacher")
    reference = _tensor_path_twin(box)
    gen = torch.Generator().manual_seed(0)
    n = 20000
    obs = torch.rand(n, 8, generator=gen) * 0.5 - 0.25
    # states on and near the bar's faces and corners, where the roundings matter
    obs[: n // 4, 6] = 0.045 + (torch.rand(n // 4, generator=gen) - 0.5) * 1e-3
    obs[n // 4 : n // 2, 7] = 0.01 + (torch.rand(n // 4, generator=gen) - 0.5) * 1e-4
    obs[n // 2 : n // 2 + 100, 6] = 0.045
    obs[n // 2 + 100 : n // 2 + 200, 7] = 0.25
    obs[n // 2 + 200 : n // 2 + 300, 6:8] = torch.tensor([0.06, 0.13])  # the centre
    fast_used = 0
    for state in obs:
        td = TensorDict({"observation": state.clone()}, [])
        got, want = box.distance(td), reference.distance(td)
        assert got.dtype == want.dtype and got.shape == want.shape == ()
        assert _bits(got) == _bits(want), state
        fast_used += box._finite_one_state(td) is not None
    assert fast_used == n  # every one of them took the Python path


@pytest.mark.parametrize(
    "position",
    [
        [float("nan"), 0.0],
        [float("inf"), 0.0],
        [0.0, -float("inf")],
        [3e38, 0.0],
        [-3.4e38, 3.4e38],
        [1e-41, 0.1],
    ],
)
@pytest.mark.parametrize("center", [[0.0, 0.0], [1e38, 0.0]])
def test_box_one_state_leaves_special_values_to_torch(position, center):
    box = BoxObstacle(center=center, half_extents=[0.1, 1.0])
    td = TensorDict({"observation": torch.tensor(position)}, [])
    got, want = box.distance(td), _tensor_path_twin(box).distance(td)
    assert torch.equal(got.isnan(), want.isnan()) and (got.isnan().all() or torch.equal(got, want))


def test_box_one_state_keeps_other_dtypes_and_gradients_on_the_tensor_path():
    box = BoxObstacle(center=[0.0, 0.0], half_extents=[0.1, 1.0])
    td = TensorDict({"observation": torch.tensor([0.4, 0.0], dtype=torch.float64)}, [])
    assert box.distance(td).dtype == torch.float64 and box._finite_one_state(td) is None
    position = torch.tensor([0.4, 0.2], requires_grad=True)
    distance = box.distance(TensorDict({"observation": position}, []))
    distance.backward()
    assert distance.requires_grad and position.grad is not None
