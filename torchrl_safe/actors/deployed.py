"""Tensor-level deployment: a trained actor as a plain ``nn.Module`` from tensors to actions.

A TensorDict actor pays for its flexibility at every step: building and copying tensordicts,
building a distribution object, checking keys. At deployment, one state at a time, that
overhead is most of the latency of a small policy. :func:`deploy` reads the networks out of
a trained actor (a ``TensorDictModule``, a ``TensorDictSequential`` of them, TorchRL's
``ProbabilisticActor``, or a :class:`~torchrl_safe.actors.MixtureActor` over such
sub-policies) through their public attributes (``module``, ``in_keys``, ``out_keys``,
``distribution_class``, ``distribution_kwargs``) and returns a ``torch.nn.Module`` that maps
the input tensors to the action the actor writes under a deterministic exploration type
(``set_exploration_type(ExplorationType.DETERMINISTIC)``, how the policies are evaluated),
with no TensorDict and no distribution object in between. What it cannot reproduce exactly it
refuses when deploying, naming the part.

**Shared, not copied.** The deployed module holds the actor's networks themselves (their
parameters and buffers): training the actor further, ``actor.load_state_dict(...)`` (also
with ``assign=True``) or an optimiser step change what the deployed module computes, and
``deployed.to(device)`` moves the actor's networks too. The structure (which modules, the
distribution's bounds) is read once, when deploying: deploy again after changing it. For the
same reason a deployed module cannot be pickled or deep-copied (a ``TypeError``): save or
copy the actor, and deploy it where it is loaded.

**Speed** (one Reacher state, one CPU thread; ``benchmarks/deployment.py``). Two options,
both on by default, were measured to help, eager (no ``torch.compile`` / ``torch.jit``):

* ``fuse``: known feed-forward structures (``nn.Linear``, the common activations,
  ``nn.Sequential``, TorchRL's ``MLP``, :class:`~torchrl_safe.models.MultiInputMLP`,
  ``NormalParamExtractor``) run as the same torch functions called directly, without a
  module call per layer (one ``addmv`` per linear layer for one state, a ReLU or Tanh after
  it applied in place in the same step), and a ``NormalParamExtractor``'s scale, which the
  deterministic action does not read, is not computed. About 2.5 times faster per network
  than calling the modules (measured 27 against 64 us for pi_free, 32 against 59 us for
  pi_safe, on a loaded 2-core machine). Any other structure is called as a module. Hooks
  registered on a fused layer do not run (torch has no public way to list them): deploy
  with ``fuse=False`` to keep them. An actor whose modules form a chain (each reads only
  the output of the one before it: network, then distribution) runs as one function. In a
  :class:`DeployedMixture`, the fused ``MultiInputMLP`` networks over the same inputs (the
  choice MLP, pi_free and pi_safe over the same keys) concatenate them once per call, not
  once per network, and two sub-policies' actions are selected with one ``torch.where``:
  ``evaluate="all"`` 1.2 to 1.3 times faster for one state than running each network on
  its own (measured 88 against 112 and 127 against 157 us CPU time on Reacher's networks,
  interleaved in one process on a loaded 2-core machine), the same actions to the bit.
  (Fusing the first layers of those networks into one matrix product over their
  concatenated weights measured no faster once the outputs are split again, and would need
  a copy of the weights, which a shared deployed module cannot keep up to date.)
* ``inference_mode``: the call runs under :func:`torch.inference_mode` (no autograd
  bookkeeping), 10 to 25 % faster than under ``torch.no_grad()``. The outputs are then
  inference tensors (no in-place change outside inference mode, no autograd);
  ``inference_mode=False`` runs in the caller's autograd mode instead.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    NormalParamExtractor,
    ProbabilisticTensorDictModule,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torch.distributions import Normal
from torch.nn import functional as F
from torchrl.modules import MLP
from torchrl.modules.distributions import Delta, IndependentNormal, TanhNormal

from torchrl_safe._utils import check_bool
from torchrl_safe.actors.mixture import MixtureActor, deterministic_choice
from torchrl_safe.models import ConcatInputs, MultiInputMLP

__all__ = ["deploy", "DeployedPolicy", "DeployedMixture", "DEPLOYABLE_DISTRIBUTIONS"]


class _TanhNormalAction(nn.Module):
    # TanhNormal.deterministic_sample: the (optionally tanh-scaled) loc through the safe tanh
    # and the affine map onto [low, high], operation by operation as TorchRL computes it
    def __init__(self, kwargs: Mapping):
        super().__init__()
        low = kwargs.get("low", -1.0)
        high = kwargs.get("high", 1.0)
        low = low if isinstance(low, torch.Tensor) else torch.as_tensor(low)
        high = high if isinstance(high, torch.Tensor) else torch.as_tensor(high)
        if not bool((high > low).all()):
            raise ValueError(f"TanhNormal needs high > low, got low={low}, high={high}.")
        self.tanh_loc = bool(kwargs.get("tanh_loc", False))
        self.upscale = kwargs.get("upscale", 5.0)
        self.safe_tanh = bool(kwargs.get("safe_tanh", True))
        # TorchRL skips the affine map when the box is [-1, 1]
        self.affine = bool((high != 1.0).any() or (low != -1.0).any())
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.register_buffer("center", (high + low) / 2)
        self.register_buffer("radius", (high - low) / 2)

    def forward(self, loc: torch.Tensor) -> torch.Tensor:
        if self.tanh_loc:
            loc = (loc / self.upscale).tanh() * self.upscale
            if self.affine:
                loc = loc + (self.high - self.low) / 2 + self.low
        action = loc.tanh()
        if self.safe_tanh:
            lim = 1.0 - torch.finfo(action.dtype).resolution
            action = action.clamp(-lim, lim)
        if self.affine:
            action = self.center + self.radius * action
        return action


class _Identity(nn.Module):
    # the deterministic sample of a Normal (its mean) or a Delta (its parameter)
    def forward(self, param: torch.Tensor) -> torch.Tensor:
        return param


def _tanh_normal(kwargs: Mapping) -> nn.Module:
    return _TanhNormalAction(kwargs)


def _loc(kwargs: Mapping) -> nn.Module:
    if kwargs.get("tanh_loc", False):
        raise ValueError("IndependentNormal with tanh_loc=True is not deployable")
    return _Identity()


#: the distribution classes whose deterministic action :func:`deploy` computes, with the
#: distribution parameter it is a function of: ``TanhNormal`` (the squashed ``loc``),
#: ``IndependentNormal`` and torch's ``Normal`` (``loc``), ``Delta`` (``param``).
DEPLOYABLE_DISTRIBUTIONS = {
    TanhNormal: ("loc", _tanh_normal),
    IndependentNormal: ("loc", _loc),
    Normal: ("loc", lambda kwargs: _Identity()),
    Delta: ("param", lambda kwargs: _Identity()),
}
_KINDS = (
    "a TensorDictModule over an nn.Module, a TensorDictSequential of them, or a "
    "ProbabilisticActor / ProbabilisticTensorDictSequential whose distribution is one of "
    + ", ".join(cls.__name__ for cls in DEPLOYABLE_DISTRIBUTIONS)
)


def _flatten(module, what: str) -> list[tuple[TensorDictModuleBase, str]]:
    """The leaf modules of ``module`` in execution order, each with its path for errors."""
    # (read off the instance: a TensorDictModule's getattr falls back to its network's)
    if vars(module).get("safe", False):
        raise ValueError(
            f"{what} ({type(module).__name__}) projects its output onto its spec (safe=True), "
            "which a deployed policy does not reproduce; build it with safe=False."
        )
    # ProbabilisticActor is also a TensorDictModule: test the specific kinds first
    if isinstance(module, ProbabilisticTensorDictModule):
        return [(module, what)]
    if isinstance(module, TensorDictSequential):
        children = module.module
        items = children.items() if isinstance(children, nn.ModuleDict) else enumerate(children)
        leaves = []
        for name, child in items:
            leaves.extend(_flatten(child, f"{what}.module[{name!r}]"))
        return leaves
    if isinstance(module, TensorDictModule) and not isinstance(module.module, TensorDictModuleBase):
        if getattr(module, "_kwargs", None) is not None:
            raise ValueError(
                f"{what} ({type(module).__name__}) maps its in_keys to keyword arguments (a "
                "dict in_keys), which deploy does not support; use a list of in_keys."
            )
        method = module.method
        if not callable(module.module if method is None else getattr(module.module, method, None)):
            raise TypeError(f"{what}: its module {module.module!r} is not callable.")
        return [(module, what)]
    raise TypeError(f"{what} must be {_KINDS}; got {type(module).__name__}.")


class _Op:
    """One leaf module as a function of slots: ``slots[outs] = fn(*slots[ins], **kwargs)``."""

    __slots__ = ("fn", "kwargs", "ins", "outs", "out_keys", "what", "module", "method", "parts")

    def __init__(self, fn, kwargs, ins, outs, out_keys, what, module, method=None):
        self.fn, self.kwargs, self.ins, self.outs = fn, kwargs, ins, outs
        self.out_keys, self.what, self.module, self.method = out_keys, what, module, method
        # a fused MultiInputMLP's (event_dims, concat, body), see _multi_input_parts
        self.parts = None

    def outputs(self, out, owner) -> tuple:
        """``out`` as one value per out_key (a mapping by key, a tuple, or one value)."""
        if isinstance(out, Mapping):
            out = tuple(out[key] for key in self.out_keys)
        elif not isinstance(out, tuple):
            out = (out,)
        if len(out) != len(self.outs):
            raise RuntimeError(
                f"{type(owner).__name__}: {self.what} returned {len(out)} outputs for its "
                f"{len(self.outs)} out_keys {self.out_keys}."
            )
        return out


def _compile(
    module, in_keys: list, out_key: NestedKey, what: str, fuse: bool
) -> tuple[list, list, int]:
    """``(ops, modules, target)``: the leaf operations that ``out_key`` depends on, the
    ``nn.Module``s they call (to register), and the slot of ``out_key``."""
    slot_of = {key: i for i, key in enumerate(in_keys)}
    ops: list[_Op] = []
    n_slots = len(in_keys)
    for leaf, path in _flatten(module, what):
        if isinstance(leaf, ProbabilisticTensorDictModule):
            cls = leaf.distribution_class
            if cls not in DEPLOYABLE_DISTRIBUTIONS:
                raise TypeError(
                    f"{path} has distribution_class={getattr(cls, '__name__', cls)}, whose "
                    "deterministic action deploy does not know; the deployable ones are "
                    f"{', '.join(c.__name__ for c in DEPLOYABLE_DISTRIBUTIONS)}."
                )
            if leaf.num_samples is not None:
                raise ValueError(f"{path} draws num_samples={leaf.num_samples}: not deployable.")
            param, make = DEPLOYABLE_DISTRIBUTIONS[cls]
            dist_keys = [k[-1] if isinstance(k, tuple) else k for k in leaf.dist_keys]
            if param not in dist_keys:
                raise ValueError(
                    f"{path}: a {cls.__name__} needs its {param!r} from the in_keys, got "
                    f"dist_keys {leaf.dist_keys}."
                )
            sample_keys = list(leaf.dist_sample_keys)
            if len(sample_keys) != 1:
                raise ValueError(f"{path} writes {len(sample_keys)} samples; deploy needs one.")
            try:
                net = make(dict(leaf.distribution_kwargs))
            except ValueError as err:
                raise ValueError(f"{path}: {err}.") from None
            fn, method = net, None
            read = [unravel_key(leaf.in_keys[dist_keys.index(param)])]
            written, kwargs = [unravel_key(sample_keys[0])], {}
        else:
            net, method = leaf.module, leaf.method
            fn = net if method is None else getattr(net, method)
            read = [unravel_key(k) for k in leaf.in_keys]
            written = [unravel_key(k) for k in leaf.out_keys]
            kwargs = dict(leaf.method_kwargs)
        ins = []
        for key in read:
            if key not in slot_of:
                raise KeyError(
                    f"{path} reads {key!r}, which is neither an input ({in_keys}) nor written "
                    "by a module before it."
                )
            ins.append(slot_of[key])
        outs = []
        for key in written:
            if key == "_":
                outs.append(None)
                continue
            slot_of[key] = n_slots
            outs.append(n_slots)
            n_slots += 1
        ops.append(_Op(fn, kwargs, ins, outs, written, path, net, method))
    target = slot_of.get(unravel_key(out_key))
    if target is None or target < len(in_keys):
        written = [k for k in slot_of if slot_of[k] >= len(in_keys)]
        raise KeyError(f"{what} does not write {out_key!r}; it writes {written}.")
    # only what the output depends on runs (e.g. not a value head of the same sequence)
    live, kept = {target}, []
    for op in reversed(ops):
        needed = [o is not None and o in live for o in op.outs]
        if any(needed):
            kept.append(op)
            live.update(op.ins)
            if fuse and op.method is None and not op.kwargs:
                op.fn = _fused(op.module, needed) or op.fn
                module = op.module
                if type(module) is MultiInputMLP and type(module.concat) is ConcatInputs:
                    parts = _multi_input_parts(module, needed)
                    if parts is not None and len(parts[0]) == len(op.ins):
                        op.parts = parts
    kept.reverse()
    modules = []
    for op in kept:
        if isinstance(op.module, nn.Module) and all(op.module is not m for m in modules):
            modules.append(op.module)
    return kept, modules, target


def _straight(ops: list, target: int, n_inputs: int, first=None):
    """The ops as one function of the input list, when they form a chain (the first reads
    the inputs in order, every other one only an output of the one before it, the usual
    actor: network, then distribution), else ``None``. ``first`` replaces the first op's
    function (a MultiInputMLP's body, then called on the concatenated inputs)."""
    if not ops or ops[0].ins != list(range(n_inputs)) or any(op.kwargs for op in ops):
        return None
    steps = []
    for k, op in enumerate(ops):
        read = ops[k + 1].ins if k + 1 < len(ops) else [target]
        if len(read) != 1 or read[0] is None or read[0] not in op.outs:
            return None
        fn = first if k == 0 and first is not None else op.fn
        steps.append((fn, op.outs.index(read[0]), len(op.outs), op))
    (fn0, j0, n0, op0), rest = steps[0], steps[1:]

    def run(args, owner):
        out = fn0(*args)
        if n0 != 1 or not isinstance(out, torch.Tensor):
            out = out[j0] if type(out) is tuple and len(out) == n0 else op0.outputs(out, owner)[j0]
        for fn, j, n, op in rest:
            out = fn(out)
            if n != 1 or not isinstance(out, torch.Tensor):
                out = out[j] if type(out) is tuple and len(out) == n else op.outputs(out, owner)[j]
        return out

    return run


# --- fusion: known feed-forward structures as plain function chains -------------------------
#
# Calling a small network module by module costs more than its arithmetic: every
# ``nn.Module.__call__`` checks for hooks, TorchRL's ``MLP`` and ``MultiInputMLP`` add their own
# calls. For the structures below (exact types) the deployed module calls the same
# torch functions directly, reading the parameters from the modules at every call (so that a
# loaded state dict, an optimiser step or ``.to()`` is seen, as through the modules). Anything
# else is called as the module it is.

_ACTIVATIONS = {
    nn.ReLU: lambda m: torch.relu,
    nn.Tanh: lambda m: torch.tanh,
    nn.SiLU: lambda m: F.silu,
    nn.Sigmoid: lambda m: torch.sigmoid,
    nn.ELU: lambda m: lambda x: F.elu(x, m.alpha),
    nn.LeakyReLU: lambda m: lambda x: F.leaky_relu(x, m.negative_slope),
}
#: the in-place variants, applied to a linear layer's fresh output
_INPLACE = {nn.ReLU: torch.relu_, nn.Tanh: torch.tanh_}


def _linear(module: nn.Linear, activation=None):
    # ``activation``: an in-place activation applied to the fresh output, in the same call
    if activation is None:

        def linear(x):
            weight, bias = module.weight, module.bias  # read at every call: the live parameters
            if x.ndim == 1 and bias is not None:
                return torch.addmv(bias, weight, x)  # one state: one kernel instead of two
            return F.linear(x, weight, bias)

        return linear

    def linear_activation(x):
        weight, bias = module.weight, module.bias
        if x.ndim == 1 and bias is not None:
            return activation(torch.addmv(bias, weight, x))
        return activation(F.linear(x, weight, bias))

    return linear_activation


def _chain(children: list, needed) -> object:
    steps = []
    for i, child in enumerate(children):
        if type(child) is nn.Identity:
            continue
        kind = type(child)
        if steps and kind in _INPLACE and type(children[i - 1]) is nn.Linear:
            # the linear layer and its activation as one step
            steps[-1] = _linear(children[i - 1], _INPLACE[kind])
            continue
        last = i == len(children) - 1
        steps.append(_fused(child, needed if last else None) or child)
    if not steps:
        return lambda x: x
    if len(steps) == 1:
        return steps[0]

    def chain(x):
        for step in steps:
            x = step(x)
        return x

    return chain


def _fused(module, needed=None):
    """A function computing ``module(...)`` without its module calls, or ``None`` if the
    structure is not one of the known ones. ``needed`` (a list of bool, one per output of a
    module returning a tuple) lets an output nobody reads be skipped (returned as ``None``)."""
    if not isinstance(module, nn.Module):
        return None
    kind = type(module)
    if kind is _TanhNormalAction:
        return module.forward
    if kind is _Identity:
        return lambda x: x
    if kind is nn.Linear:
        return _linear(module)
    if kind in _ACTIVATIONS:
        return _ACTIVATIONS[kind](module)
    if kind is NormalParamExtractor:
        if needed is not None and list(needed) == [True, False]:
            # the deterministic action reads the location only
            return lambda x: (x.chunk(2, -1)[0], None)
        return None
    if kind is nn.Sequential:
        return _chain(list(module), needed)
    if kind is MLP and isinstance(module.out_features, int):
        chain = _chain(list(module), needed)
        return lambda *x: chain(x[0] if len(x) == 1 else torch.cat(x, -1))
    if kind is MultiInputMLP and type(module.concat) is ConcatInputs:
        return _multi_input_mlp(module, needed)
    return None


def _mlp(module):
    # TorchRL's MLP on one (concatenated) input: its layers' chain
    if type(module) is MLP and isinstance(module.out_features, int):
        return _chain(list(module), None)
    return _fused(module) or module


def _concat(event_dims: list):
    # ConcatInputs' computation: each input flattened over its event dims, concatenated
    if len(event_dims) == 1:
        return (lambda x: x.flatten(-event_dims[0])) if event_dims[0] > 1 else (lambda x: x)
    if all(n == 1 for n in event_dims):
        return lambda *inputs: torch.cat(inputs, dim=-1)

    def concat(*inputs):
        flat = [x.flatten(-n) if n > 1 else x for x, n in zip(inputs, event_dims, strict=True)]
        return torch.cat(flat, dim=-1)

    return concat


def _multi_input_parts(module: MultiInputMLP, needed):
    """``(event_dims, concat, body)`` with ``module(*x) == body(concat(*x))`` for a
    :class:`MultiInputMLP` without derived ``features`` (else ``None``), so that networks
    reading the same inputs can share ``concat``'s result (:class:`DeployedMixture`)."""
    if module.features is not None:
        return None
    event_dims = list(module.concat.event_dims)
    mlp, head = _mlp(module.mlp), module.head
    if type(head) is nn.Identity:
        return event_dims, _concat(event_dims), mlp
    head = _fused(head, needed) or head
    return event_dims, _concat(event_dims), lambda x: head(mlp(x))


def _multi_input_mlp(module: MultiInputMLP, needed):
    event_dims = list(module.concat.event_dims)
    n_inputs = len(event_dims)
    parts = _multi_input_parts(module, needed)
    if parts is not None:
        _, concat, body = parts

        def multi_input_mlp(*inputs):
            if len(inputs) != n_inputs:
                raise ValueError(f"ConcatInputs expects {n_inputs} inputs, got {len(inputs)}.")
            return body(concat(*inputs))

        return multi_input_mlp
    features, names = module.features, module.input_names
    mlp = _mlp(module.mlp)
    head = module.head
    head = None if type(head) is nn.Identity else _fused(head, needed) or head

    if not module.raw_inputs:  # the derived inputs alone

        def features_mlp(*inputs):
            if len(inputs) != n_inputs:
                raise ValueError(f"MultiInputMLP expects {n_inputs} inputs, got {len(inputs)}.")
            x = mlp(features(dict(zip(names, inputs, strict=True))))
            return x if head is None else head(x)

        return features_mlp

    def multi_input_features_mlp(*inputs):
        if len(inputs) != n_inputs:
            raise ValueError(f"ConcatInputs expects {n_inputs} inputs, got {len(inputs)}.")
        flat = [x.flatten(-n) if n > 1 else x for x, n in zip(inputs, event_dims, strict=True)]
        x = flat[0] if len(flat) == 1 else torch.cat(flat, dim=-1)
        derived = features(dict(zip(names, inputs, strict=True)))
        x = torch.cat([x, derived.to(x.dtype)], dim=-1)
        x = mlp(x)
        return x if head is None else head(x)

    return multi_input_features_mlp


def _inputs(owner: nn.Module, inputs: tuple) -> list:
    # positional tensors in the order of in_keys, or one mapping (dict, TensorDict) by key
    in_keys = owner.in_keys
    if len(inputs) == 1 and isinstance(inputs[0], (Mapping, TensorDictBase)):
        source = inputs[0]
        missing = [key for key in in_keys if key not in source]
        if missing:
            raise KeyError(
                f"{type(owner).__name__}: the inputs lack {missing}; it reads {in_keys}."
            )
        return [source[key] for key in in_keys]
    if len(inputs) != len(in_keys):
        raise TypeError(
            f"{type(owner).__name__} takes {len(in_keys)} tensors, in the order of in_keys "
            f"{in_keys} (or one dict / TensorDict of them), got {len(inputs)}."
        )
    for key, x in zip(in_keys, inputs, strict=True):
        if not isinstance(x, torch.Tensor):
            raise TypeError(
                f"{type(owner).__name__}: the input for {key!r} must be a tensor, got "
                f"{type(x).__name__}."
            )
    return list(inputs)


def _no_state(owner):
    # the compiled calls hold references to the actor's modules, which a copy would not follow
    raise TypeError(
        f"a {type(owner).__name__} cannot be pickled or copied: it holds the actor's networks "
        "themselves; save or copy the actor (its state_dict) and deploy it again."
    )


class DeployedPolicy(nn.Module):
    """A TensorDict actor as a plain module: its input tensors to its deterministic action.

    The actor's networks run as they are, on tensors; a distribution's deterministic action
    (what a ``ProbabilisticActor`` writes under ``ExplorationType.DETERMINISTIC``) is computed
    from its parameters without building the distribution: for a ``TanhNormal`` the squashed
    location :math:`\\frac{h + l}{2} + \\frac{h - l}{2}\\tanh(\\mu)` in the box
    :math:`[l, h]`, for ``IndependentNormal`` / ``Normal`` the location, for ``Delta`` its
    parameter (:data:`DEPLOYABLE_DISTRIBUTIONS`), with TorchRL's safe-tanh clamp. Only the
    modules the action depends on run (not, say, a value head in the same sequence).

    The networks are *shared* with ``actor``, not copied (see
    :mod:`torchrl_safe.actors.deployed`); the distribution's bounds (``low``, ``high``) are
    read once, here.

    Args:
        actor (TensorDictModuleBase): a ``TensorDictModule`` over an ``nn.Module`` (e.g. the
            deterministic pi_safe), a ``TensorDictSequential`` of such modules, or a
            ``ProbabilisticActor`` / ``ProbabilisticTensorDictSequential`` (e.g. SAC's
            pi_free) whose distribution is in :data:`DEPLOYABLE_DISTRIBUTIONS`. Anything else
            (e.g. a planner, a module with ``safe=True``) raises a ``TypeError`` or
            ``ValueError`` here, before any call.

    Keyword Args:
        out_key (NestedKey): the entry to return. Default ``"action"``.
        fuse (bool): run known network structures as direct torch calls (see
            :mod:`torchrl_safe.actors.deployed`). Default ``True``; ``False`` calls every
            network as its module.
        inference_mode (bool): run under ``torch.inference_mode()``. Default ``True``;
            ``False`` runs in the caller's autograd mode (e.g. to differentiate the action).

    Attributes:
        in_keys (list of NestedKey): ``actor.in_keys``, the order of the inputs.
        networks (nn.ModuleList): the actor's networks that the action depends on (shared),
            and the deterministic action of its distribution.

    Called as ``deployed(*tensors)`` with one tensor per entry of ``in_keys``, in that order
    (e.g. ``deployed(observation, goal)`` for Reacher's ``["observation", "goal"]``), or as
    ``deployed(inputs)`` with one dict or TensorDict holding them; batch dims ``[*B]`` are any
    that the networks accept (``[]`` for one state).

    Returns:
        torch.Tensor: the action ``[*B, *action_shape]``, computed as the actor computes it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> net = torch.nn.Sequential(torch.nn.Linear(5, 4), NormalParamExtractor())
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(net, ["observation"], ["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=TanhNormal,
        ...     distribution_kwargs={"low": -2.0, "high": 2.0},
        ... )
        >>> policy = DeployedPolicy(actor)
        >>> policy.in_keys
        ['observation']
        >>> obs = torch.randn(5)
        >>> action = policy(obs)
        >>> with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     expected = actor(TensorDict(observation=obs))["action"]
        >>> torch.testing.assert_close(action, expected)
        >>> action.shape
        torch.Size([2])
        >>> # shared parameters: the deployed policy follows the actor's updates
        >>> with torch.no_grad():
        ...     _ = net[0].bias.add_(1.0)
        ...     with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...         expected = actor(TensorDict(observation=obs))["action"]
        >>> torch.testing.assert_close(policy(obs), expected)
    """

    def __init__(
        self,
        actor: TensorDictModuleBase,
        *,
        out_key: NestedKey = "action",
        fuse: bool = True,
        inference_mode: bool = True,
    ):
        self._build(actor, out_key, "actor", fuse)
        self.inference_mode = check_bool("inference_mode", inference_mode, owner=DeployedPolicy)

    def _build(self, actor, out_key: NestedKey, what: str, fuse: bool) -> None:
        # ``what`` names the actor in error messages (a mixture's ``policies[i]``)
        if not isinstance(actor, TensorDictModuleBase):
            raise TypeError(f"{what} must be {_KINDS}; got {type(actor).__name__}.")
        check_bool("fuse", fuse, owner=DeployedPolicy)
        ops, modules, target = _compile(actor, list(actor.in_keys), out_key, what, fuse)
        super().__init__()
        self.in_keys = list(actor.in_keys)
        self.out_key = out_key
        # registered so that parameters(), state_dict() and to() see them (shared, not copied)
        self.networks = nn.ModuleList(modules)
        self._ops = ops
        self._target = target
        self._n_inputs = len(self.in_keys)
        self._n_slots = max([target, *(o for op in ops for o in op.outs if o is not None)]) + 1
        self.inference_mode = True
        # a chain of ops (the usual actor) runs as one function, without the slots
        self._run = _straight(ops, target, self._n_inputs)
        # for a first op that is a fused MultiInputMLP: its concatenation of the inputs and
        # the rest as a function of it (a mixture concatenates once for all its networks)
        parts = ops[0].parts if ops else None
        body = None if parts is None else _straight(ops, target, self._n_inputs, parts[2])
        self._concat = None if body is None else (tuple(parts[0]), parts[1])
        self._body = body

    def _act(self, inputs: list) -> torch.Tensor:
        # no input checks: the deployed mixture calls it with checked inputs
        run = self._run
        if run is not None:
            return run(inputs, self)
        slots = inputs + [None] * (self._n_slots - self._n_inputs)
        for op in self._ops:
            out = op.fn(*[slots[i] for i in op.ins], **op.kwargs)
            outs = op.outs
            if isinstance(out, torch.Tensor) and len(outs) == 1:
                slots[outs[0]] = out
                continue
            for slot, value in zip(outs, op.outputs(out, self), strict=True):
                if slot is not None:
                    slots[slot] = value
        return slots[self._target]

    def forward(self, *inputs) -> torch.Tensor:
        """The deterministic action for the inputs (tensors in the order of ``in_keys``)."""
        inputs = _inputs(self, inputs)
        if self.inference_mode:
            with torch.inference_mode():
                return self._act(inputs)
        return self._act(inputs)

    def __getstate__(self):
        _no_state(self)

    def extra_repr(self) -> str:
        return (
            f"in_keys={self.in_keys}, out_key={self.out_key!r}, "
            f"inference_mode={self.inference_mode}"
        )


class DeployedMixture(nn.Module):
    """A :class:`~torchrl_safe.actors.MixtureActor` as a plain module: inputs to action.

    It acts as the mixture does under a deterministic exploration type (evaluation): the
    choice is the argmax of the choice module's logits, without ``gated`` where its
    probability is not above ``gate_threshold``, overridden by ``prefer`` wherever its
    probability exceeds ``prefer_threshold`` (:func:`~torchrl_safe.actors.deterministic_choice`),
    held for ``hold_steps`` steps, and the action is the chosen sub-policy's deterministic
    action (:class:`DeployedPolicy`). The mixture's ``mode`` does not matter (``"sample"`` is
    the argmax under a deterministic exploration type too); ``evaluate`` is honoured:
    ``"all"`` runs every sub-policy and selects with ``torch.where`` (two sub-policies) or
    ``gather`` (no data-dependent control flow, no host synchronisation), ``"chosen"`` runs
    only the chosen one (for one state, the fastest; a batch is indexed per sub-policy).

    **Hold state.** With ``hold_steps > 0`` the steps left of a hold, MixtureActor's
    ``hold_key`` entry, are an explicit input and output: pass the ``hold`` returned by the
    previous step back in (int64 ``[*B]``), and ``None`` (or zeros,
    :meth:`initial_hold`) at an episode's start; zero the elements whose episode ended
    (``hold = hold.masked_fill(done, 0)``), as the mixture's ``TensorDictPrimer`` does on a
    reset. Without a hold, passing ``hold`` raises a ``ValueError``.

    The networks are *shared* with ``mixture``, not copied (see
    :mod:`torchrl_safe.actors.deployed`).

    Args:
        mixture (MixtureActor): the trained mixture; its choice module and sub-policies must
            each be deployable by :class:`DeployedPolicy` (a ``TypeError`` or
            ``ValueError`` naming ``mixture.choice_module`` or ``mixture.policies[i]``
            otherwise, here, before any call).

    Keyword Args:
        return_choice (bool): also return the choice (int64 ``[*B]``, the index of the
            sub-policy that acted: FREE = 0, SAFE = 1). Default ``False``.
        fuse (bool), inference_mode (bool): as for :class:`DeployedPolicy`. Default ``True``.

    Attributes:
        in_keys (list of NestedKey): ``mixture.in_keys``, the order of the inputs.
        choice (DeployedPolicy): the deployed choice module (inputs to logits ``[*B, n]``).
        policies (nn.ModuleList of DeployedPolicy): the deployed sub-policies.

    Called as ``deployed(*tensors, hold=None)``, the tensors in the order of ``in_keys`` (or
    one dict / TensorDict of them), batch ``[*B]``.

    Returns:
        the action ``[*B, *action_shape]`` alone, or a tuple ``(action, choice, hold)`` of
        the entries that apply: ``choice`` with ``return_choice=True``, ``hold`` (int64
        ``[*B]``, the steps left after this one) with ``hold_steps > 0``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_safe.actors import SAFE, MixtureActor
        >>> from torchrl_safe.models import MultiInputMLP
        >>> keys = ["observation", "goal"]  # observation [*B, 3], goal [*B, 2]
        >>> def mlp(out_key):
        ...     net = MultiInputMLP([1, 1], out_features=2, num_cells=[8], in_features=5)
        ...     return TensorDictModule(net, keys, [out_key])
        >>> mixture = MixtureActor(
        ...     mlp("choice_logits"), [mlp("action"), mlp("action")],
        ...     prefer=SAFE, prefer_threshold=0.3, hold_steps=2,
        ... )
        >>> deployed = DeployedMixture(mixture, return_choice=True)
        >>> deployed.in_keys
        ['observation', 'goal']
        >>> obs, goal = torch.randn(4, 3), torch.randn(4, 2)
        >>> td = TensorDict(observation=obs, goal=goal, batch_size=[4])
        >>> hold = None  # an episode's start
        >>> with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     for _ in range(3):
        ...         action, choice, hold = deployed(obs, goal, hold=hold)
        ...         td = mixture(td)
        ...         torch.testing.assert_close(action, td["action"])
        ...         assert torch.equal(choice, td["choice"])
        ...         assert torch.equal(hold, td["choice_hold"])
        >>> action.shape, choice.dtype, hold.shape
        (torch.Size([4, 2]), torch.int64, torch.Size([4]))
    """

    def __init__(
        self,
        mixture: MixtureActor,
        *,
        return_choice: bool = False,
        fuse: bool = True,
        inference_mode: bool = True,
    ):
        if not isinstance(mixture, MixtureActor):
            raise TypeError(
                f"DeployedMixture: mixture must be a MixtureActor, got {type(mixture).__name__}"
                " (deploy a single actor with DeployedPolicy)."
            )
        for name, value in (
            ("return_choice", return_choice),
            ("fuse", fuse),
            ("inference_mode", inference_mode),
        ):
            check_bool(name, value, owner=DeployedMixture)
        in_keys = list(mixture.in_keys)
        choice = _sub_policy(
            mixture.choice_module, mixture.logits_key, "mixture.choice_module", fuse
        )
        policies = [
            _sub_policy(p, mixture.action_key, f"mixture.policies[{i}]", fuse)
            for i, p in enumerate(mixture.policies)
        ]
        super().__init__()
        self.in_keys = in_keys
        self.choice = choice
        self.policies = nn.ModuleList(policies)
        self.num_policies = len(policies)
        self.prefer = mixture.prefer
        self.prefer_threshold = mixture.prefer_threshold
        self.gated = mixture.gated
        self.gate_threshold = mixture.gate_threshold
        self.hold_steps = mixture.hold_steps
        self.evaluate = mixture.evaluate
        self.return_choice = return_choice
        self.inference_mode = inference_mode
        for policy in (choice, *policies):
            policy.inference_mode = inference_mode
        # where each deployed module's inputs sit among the mixture's (None: all, in order)
        self._index = [
            None if p.in_keys == in_keys else [in_keys.index(k) for k in p.in_keys]
            for p in (choice, *policies)
        ]
        # networks that concatenate the same inputs the same way (fused MultiInputMLPs over
        # the same keys, e.g. pi_free, pi_safe and the choice MLP over Reacher's observation
        # and goal) share one concatenation per call: ``_shared`` lists the distinct ones,
        # ``_runs[i](inputs, concatenated)`` runs sub-module i (0: choice, then the policies)
        self._shared, self._runs = [], []
        groups = {}
        for which, policy in enumerate((choice, *policies)):
            index = self._index[which]
            group = None
            if policy._concat is not None:
                key = (None if index is None else tuple(index), policy._concat[0])
                if key not in groups:
                    groups[key] = len(self._shared)
                    self._shared.append((index, policy._concat[1]))
                group = groups[key]
            self._runs.append(_runner(policy, index, group))

    def _take(self, inputs: list, which: int) -> list:
        index = self._index[which]
        return list(inputs) if index is None else [inputs[i] for i in index]

    def _concatenate(self, inputs: list) -> list:
        # the shared concatenations of the inputs, one per group of networks
        return [
            concat(*(inputs if index is None else [inputs[i] for i in index]))
            for index, concat in self._shared
        ]

    def initial_hold(self, *batch_size: int, device=None) -> torch.Tensor:
        """Zeros, int64 ``[*batch_size]``: the hold state at an episode's start."""
        return torch.zeros(batch_size, dtype=torch.int64, device=device)

    def choose(
        self, *inputs, hold: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The deterministic choice ``[*B]`` and the hold after it (``None`` without a hold),
        without computing the action; inputs as for the call."""
        inputs = _inputs(self, inputs)
        if self.inference_mode:
            with torch.inference_mode():
                return self._choose(inputs, hold)
        return self._choose(inputs, hold)

    def _choose(self, inputs: list, hold: torch.Tensor | None, shared: list | None = None):
        if shared is None:
            shared = self._concatenate(inputs)
        logits = self._runs[0](inputs, shared)
        if logits.shape[-1:] != (self.num_policies,):
            raise ValueError(
                f"{type(self).__name__}: the choice module must write logits of shape "
                f"[*batch, {self.num_policies}], got {list(logits.shape)}."
            )
        prefer = self.prefer
        # the same decision as MixtureActor's
        choice = deterministic_choice(
            logits,
            prefer=prefer,
            prefer_threshold=self.prefer_threshold,
            gated=self.gated,
            gate_threshold=self.gate_threshold,
        )
        if not self.hold_steps:
            if hold is not None:
                raise ValueError(
                    f"{type(self).__name__}: got a hold state, but the mixture has no hold "
                    "(hold_steps=0)."
                )
            return choice, None
        chosen = choice == prefer
        if hold is None:  # an episode's start: no running hold
            return choice, chosen.long().mul_(self.hold_steps)
        if not isinstance(hold, torch.Tensor) or hold.dtype != torch.int64:
            raise TypeError(
                f"{type(self).__name__}: hold must be an int64 tensor of the batch shape "
                f"{list(choice.shape)} (the hold returned by the previous step), got "
                f"{getattr(hold, 'dtype', type(hold).__name__)}."
            )
        if hold.shape != choice.shape:
            raise ValueError(
                f"{type(self).__name__}: hold must have the batch shape {list(choice.shape)}, "
                f"got {list(hold.shape)}."
            )
        # MixtureActor's rule in fewer operations: where a hold runs the choice is the
        # preferred policy (already so where the rule chose it); a fresh hold starts wherever
        # the rule chose it, and a running one counts down
        held = choice.masked_fill(hold > 0, prefer)
        return held, (hold - 1).clamp_min_(0).masked_fill_(chosen, self.hold_steps)

    def _action_all(self, inputs: list, choice: torch.Tensor, shared: list) -> torch.Tensor:
        actions = [run(inputs, shared) for run in self._runs[1:]]
        if len(actions) == 2:
            # two sub-policies (pi_free, pi_safe): the choice, 0 or 1, selects with where
            first, second = actions
            batch = choice.ndim
            if (
                first.shape == second.shape
                and first.dtype == second.dtype
                and first.shape[:batch] == choice.shape
            ):
                select = choice.bool()
                if batch:  # one state: a 0-dim choice broadcasts as it is
                    select = select.reshape(*choice.shape, *(1,) * (first.ndim - batch))
                return torch.where(select, second, first)
        actions = torch.stack(actions)
        trailing = actions.shape[1 + choice.ndim :]
        index = choice.reshape(1, *choice.shape, *([1] * len(trailing)))
        return actions.gather(0, index.expand(1, *choice.shape, *trailing)).squeeze(0)

    def _action_chosen(self, inputs: list, choice: torch.Tensor, shared: list) -> torch.Tensor:
        if choice.numel() == 1:
            # one state: only the chosen sub-policy runs, on the inputs as they are
            return self._runs[int(choice) + 1](inputs, shared)
        if choice.numel() == 0:
            return self._action_all(inputs, choice, shared)
        batch = choice.shape
        flat = [x.reshape(-1, *x.shape[choice.ndim :]) for x in inputs]
        flat_choice = choice.reshape(-1)
        out = None
        for i, policy in enumerate(self.policies):
            index = (flat_choice == i).nonzero().squeeze(-1)
            if index.numel() == 0:
                continue
            action = policy._act(self._take([x[index] for x in flat], i + 1))
            if out is None:
                out = action.new_zeros((flat_choice.numel(), *action.shape[1:]))
            out[index] = action
        return out.reshape(*batch, *out.shape[1:])

    def forward(self, *inputs, hold: torch.Tensor | None = None):
        """The action (and the choice, the hold, as configured) for the inputs."""
        inputs = _inputs(self, inputs)
        if self.inference_mode:
            with torch.inference_mode():
                return self._forward(inputs, hold)
        return self._forward(inputs, hold)

    def _forward(self, inputs: list, hold: torch.Tensor | None):
        shared = self._concatenate(inputs)
        choice, hold = self._choose(inputs, hold, shared)
        if self.evaluate == "chosen":
            action = self._action_chosen(inputs, choice, shared)
        else:
            action = self._action_all(inputs, choice, shared)
        if self.return_choice:
            return (action, choice, hold) if self.hold_steps else (action, choice)
        return (action, hold) if self.hold_steps else action

    def __getstate__(self):
        _no_state(self)

    def extra_repr(self) -> str:
        prefer = "" if self.prefer is None else f", prefer={self.prefer}"
        prefer += f", prefer_threshold={self.prefer_threshold}" if prefer else ""
        if self.gated is not None:
            prefer += f", gated={self.gated}, gate_threshold={self.gate_threshold}"
        hold = f", hold_steps={self.hold_steps}" if self.hold_steps else ""
        return (
            f"in_keys={self.in_keys}, num_policies={self.num_policies}, "
            f"evaluate={self.evaluate!r}{prefer}{hold}"
        )


def _runner(policy: DeployedPolicy, index: list | None, group: int | None):
    # sub-module ``policy`` of a mixture as ``run(inputs, shared)``: on the shared
    # concatenation ``shared[group]``, or on its inputs (the mixture's at ``index``)
    if group is not None:
        body = policy._body
        return lambda inputs, shared: body((shared[group],), policy)
    act = policy._act
    if index is None:
        return lambda inputs, shared: act(list(inputs))
    return lambda inputs, shared: act([inputs[i] for i in index])


def _sub_policy(module, out_key: NestedKey, what: str, fuse: bool) -> DeployedPolicy:
    # a DeployedPolicy whose error messages name the mixture's argument
    deployed = DeployedPolicy.__new__(DeployedPolicy)
    deployed._build(module, out_key, what, fuse)
    return deployed


def deploy(
    actor: TensorDictModuleBase,
    *,
    return_choice: bool = False,
    fuse: bool = True,
    inference_mode: bool = True,
) -> DeployedPolicy | DeployedMixture:
    """A trained actor as a plain ``nn.Module`` from its input tensors to its action.

    A :class:`~torchrl_safe.actors.MixtureActor` gives a :class:`DeployedMixture`, any other
    deployable actor (a ``TensorDictModule``, ``TensorDictSequential`` or
    ``ProbabilisticActor``, e.g. pi_safe or pi_free) a :class:`DeployedPolicy`. Both act as
    the actor does under ``ExplorationType.DETERMINISTIC`` and share its networks.

    Args:
        actor (TensorDictModuleBase): the actor to deploy.

    Keyword Args:
        return_choice (bool): for a mixture, also return the choice. Default ``False``.
        fuse (bool): run known network structures as direct torch calls. Default ``True``.
        inference_mode (bool): run under ``torch.inference_mode()``. Default ``True``.

    Returns:
        DeployedPolicy or DeployedMixture: the deployed module; its ``in_keys`` give the order
        of its input tensors.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> pi_safe = TensorDictModule(
        ...     torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.Tanh()),
        ...     ["observation"], ["action"],
        ... )
        >>> policy = deploy(pi_safe)
        >>> policy(torch.zeros(3)).shape
        torch.Size([2])
    """
    if isinstance(actor, MixtureActor):
        return DeployedMixture(
            actor, return_choice=return_choice, fuse=fuse, inference_mode=inference_mode
        )
    if return_choice:
        raise ValueError(
            f"deploy: return_choice=True needs a MixtureActor, got {type(actor).__name__}."
        )
    return DeployedPolicy(actor, fuse=fuse, inference_mode=inference_mode)
