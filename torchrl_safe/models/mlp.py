"""An MLP over several tensordict entries: the networks of policies, critics and choice modules.

TorchRL's :class:`~torchrl.modules.MLP` already concatenates several inputs along their last
dim. The tasks' context keys are not all vectors, though (Racecar's ``obstacles`` is
``[*B, K, 2]``), so :class:`MultiInputMLP` first flattens each input over its own event dims,
then runs the MLP and an optional output head. :meth:`MultiInputMLP.from_spec` reads those
event dims off an env's specs, so a policy over ``["observation", "goal", "obstacles"]`` is one
line.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Composite
from torchrl.modules import MLP

__all__ = ["ConcatInputs", "MultiInputMLP"]


class ConcatInputs(nn.Module):
    """Flattens each input over its trailing event dims and concatenates them.

    ``event_dims[i]`` is the number of trailing dims that make one value of input ``i``: 1
    for a vector ``[*B, n]``, 2 for a set of points ``[*B, K, 2]``.

    Args:
        event_dims (sequence of int): one entry per input, each >= 1.

    Examples:
        >>> import torch
        >>> cat = ConcatInputs([1, 2])
        >>> cat(torch.zeros(5, 3), torch.zeros(5, 4, 2)).shape
        torch.Size([5, 11])
    """

    def __init__(self, event_dims: Sequence[int]):
        super().__init__()
        event_dims = list(event_dims)
        if not event_dims or any(
            isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in event_dims
        ):
            raise ValueError(f"event_dims must be a non-empty list of ints >= 1, got {event_dims}.")
        self.event_dims = event_dims

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if len(inputs) != len(self.event_dims):
            raise ValueError(
                f"ConcatInputs expects {len(self.event_dims)} inputs, got {len(inputs)}."
            )
        flat = [x.flatten(-n) if n > 1 else x for x, n in zip(inputs, self.event_dims, strict=True)]
        return flat[0] if len(flat) == 1 else torch.cat(flat, dim=-1)

    def extra_repr(self) -> str:
        return f"event_dims={self.event_dims}"


class MultiInputMLP(nn.Module):
    """``head(MLP(concat(flatten(x_1), ..., flatten(x_n))))``: an MLP over several inputs.

    The MLP is TorchRL's :class:`~torchrl.modules.MLP` (lazy first layer unless
    ``in_features`` is given), so the network is initialised on its first call, typically on
    an env's ``fake_tensordict()``.

    Args:
        event_dims (sequence of int): trailing event dims of each input (see
            :class:`ConcatInputs`).

    Keyword Args:
        out_features (int): the MLP's output size.
        num_cells (sequence of int): hidden layer sizes.
        activation_class (type): the hidden activation. Default :class:`torch.nn.Tanh`, as in
            TorchRL's MLP.
        head (nn.Module, optional): applied to the MLP's output (e.g. a
            :class:`~tensordict.nn.distributions.NormalParamExtractor`, or a squashing into an
            action box). May return a tuple.
        features (callable, optional): derived inputs, ``features(inputs) -> [*B, F]`` of the
            inputs by name (``input_names``), appended to the concatenation: task knowledge
            a network would otherwise have to learn, such as the goal and the obstacles in
            the car's own frame (:func:`~torchrl_safe.envs.racecar.racecar_features`). It
            holds no parameters, so the state dict is that of the MLP.
        input_names (sequence of NestedKey, optional): the name of each input, in order;
            required with ``features`` (:meth:`from_spec` passes its ``in_keys``).
        raw_inputs (bool): feed the concatenated inputs to the MLP (with ``features``
            appended). ``False`` feeds it ``features`` alone: the inputs are read only to
            derive them, as for a safeguarding policy that should see the constraint and not
            the goal or the absolute position
            (:func:`~torchrl_safe.envs.racecar.racecar_safety_features`). Requires
            ``features``. Default ``True``.
        **mlp_kwargs: passed on to :class:`~torchrl.modules.MLP`.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Composite, Unbounded
        >>> spec = Composite(observation=Unbounded(3), obstacles=Unbounded((4, 2)))
        >>> net = MultiInputMLP.from_spec(spec, ["observation", "obstacles"],
        ...                               out_features=2, num_cells=[16])
        >>> module = TensorDictModule(net, ["observation", "obstacles"], ["logits"])
        >>> td = module(spec.zero((5,)))
        >>> td["logits"].shape
        torch.Size([5, 2])
    """

    def __init__(
        self,
        event_dims: Sequence[int],
        *,
        out_features: int,
        num_cells: Sequence[int],
        activation_class: type[nn.Module] = nn.Tanh,
        head: nn.Module | None = None,
        features=None,
        input_names: Sequence[NestedKey] | None = None,
        raw_inputs: bool = True,
        **mlp_kwargs,
    ):
        super().__init__()
        if not isinstance(raw_inputs, bool):
            raise TypeError(f"raw_inputs must be a bool, got {raw_inputs!r}.")
        if not raw_inputs and features is None:
            raise ValueError("raw_inputs=False needs features: the MLP would have no input.")
        self.raw_inputs = raw_inputs
        if features is not None:
            if not callable(features):
                raise TypeError(f"features must be callable or None, got {features!r}.")
            if input_names is None or len(input_names) != len(event_dims):
                raise ValueError(
                    "features needs input_names, one name per input "
                    f"({len(event_dims)}), got {input_names!r}."
                )
        self.features = features
        self.input_names = None if input_names is None else list(input_names)
        if isinstance(out_features, bool) or not isinstance(out_features, int) or out_features < 1:
            raise ValueError(f"out_features must be an int >= 1, got {out_features!r}.")
        self.concat = ConcatInputs(event_dims)
        self.mlp = MLP(
            out_features=out_features,
            num_cells=list(num_cells),
            activation_class=activation_class,
            **mlp_kwargs,
        )
        self.head = head if head is not None else nn.Identity()

    @classmethod
    def from_spec(cls, spec: Composite, in_keys: Sequence[NestedKey], **kwargs) -> MultiInputMLP:
        """A network over ``in_keys`` whose event dims are read off an unbatched ``spec``.

        Pass an env's ``full_observation_spec_unbatched`` (updated with its action spec when
        the action is an input, as for a Q-network).
        """
        missing = [k for k in in_keys if k not in spec.keys(True, True)]
        if missing:
            raise KeyError(
                f"in_keys {missing} are not in the spec; it has "
                f"{sorted(map(str, spec.keys(True, True)))}."
            )
        kwargs.setdefault("input_names", list(in_keys))
        return cls([max(len(spec[k].shape), 1) for k in in_keys], **kwargs)

    def forward(self, *inputs: torch.Tensor):
        if not self.raw_inputs:
            expected = len(self.concat.event_dims)
            if len(inputs) != expected:
                raise ValueError(f"MultiInputMLP expects {expected} inputs, got {len(inputs)}.")
            derived = self.features(dict(zip(self.input_names, inputs, strict=True)))
            return self.head(self.mlp(derived))
        x = self.concat(*inputs)
        if self.features is not None:
            derived = self.features(dict(zip(self.input_names, inputs, strict=True)))
            x = torch.cat([x, derived.to(x.dtype)], dim=-1)
        return self.head(self.mlp(x))
