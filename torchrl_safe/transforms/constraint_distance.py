"""``ConstraintDistance``: writes a signed distance to the unsafe set into the tensordicts."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_safe._utils import check_bool, check_nested_key, key_list
from torchrl_safe.constraints import Constraint
from torchrl_safe.transforms._utils import check_not_nan, per_element

__all__ = ["ConstraintDistance"]


class ConstraintDistance(Transform):
    """Writes the signed distance of every state to the unsafe set of a constraint.

    On reset and after every step (on the next state) the transform evaluates the constraint
    on the tensordict and writes the result to ``out_key``:

    .. math::

        x(s) = d(s), \\qquad x > 0 \\;\\text{safe}, \\quad x \\le 0 \\;\\text{violated},

    as a float32 entry of the batch shape (``[*B]``, no trailing 1, as TorchRL's
    ``SafetyGymnasiumWrapper`` writes ``cost``). It is the distance :math:`x` of the
    potential field :math:`R(s) = -c\\,x^{-2}` of section 4.4.2 of the thesis (see
    :class:`~torchrl_safe.transforms.PotentialFieldReward`). The entry is added to the
    observation spec (``Unbounded``, float32, the env's batch shape); where the env already
    writes that key (``make_env`` does) the transform overwrites it with the same values.

    The constraint can be

    * a :class:`~torchrl_safe.constraints.Constraint` (the package's shapes);
    * any callable ``td -> distance`` with an ``in_keys`` attribute (the keys it reads), e.g.
      a user-written class;
    * a :class:`~tensordict.nn.TensorDictModule` (or any ``TensorDictModuleBase``) with
      ``in_keys`` and one ``out_keys`` entry, the distance it writes (e.g. a learned distance
      network; its parameters then belong to the transform's ``state_dict``).

    Its ``in_keys`` are the transform's ``in_keys``; a callable's or module's distance may
    come as ``[*B]`` or ``[*B, 1]``. A pure torch constraint scores real states and batches
    of states a learned model predicts (any leading batch shape) alike.

    Args:
        constraint (Constraint, callable or TensorDictModuleBase): the unsafe set, as above.

    Keyword Args:
        out_key (NestedKey): where the distance is written. Default ``"constraint_distance"``.
        allow_nan (bool): pass NaN distances on instead of raising. Meant for the states a
            learned model imagines, where a NaN prediction must reach the planner, which then
            never chooses that candidate (real envs keep the default). Default ``False``.

    Outside an env (``forward``, e.g. in a replay buffer or a module), the distance is written
    at the root and in the ``"next"`` sub-tensordict, at each level that holds the
    constraint's inputs.

    Bad input: a constraint of another kind (or without ``in_keys``, or a module with other
    than one out-key) raises a ``TypeError`` saying what is accepted. A missing input raises
    a ``KeyError`` naming the key and the transform (unless ``set_missing_tolerance(True)``),
    a NaN distance a ``ValueError`` (unless ``allow_nan``); ``+inf`` (no unsafe set, as in the
    constraint-free twins) passes.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs import PendulumEnv, TransformedEnv
        >>> from torchrl_safe.constraints import ParallelBarriers
        >>> # on an env: the pendulum is unsafe more than 2 rad away from upright
        >>> upright = TensorDictModule(lambda th: 2.0 - th.abs(), ["th"], ["distance"])
        >>> env = TransformedEnv(PendulumEnv(), ConstraintDistance(upright))
        >>> _ = env.set_seed(0)
        >>> rollout = env.rollout(4)
        >>> rollout["next", "constraint_distance"].shape
        torch.Size([4])
        >>> torch.equal(rollout["next", "constraint_distance"], 2.0 - rollout["next", "th"].abs())
        True
        >>> # on a batch of states (a model's predictions, a replay buffer's samples)
        >>> walls = ParallelBarriers(low=-1.0, high=1.0, position_index=1)
        >>> td = TensorDict({"observation": torch.tensor([[0.0, 0.5], [0.0, 1.5]])}, [2])
        >>> ConstraintDistance(walls)(td)["constraint_distance"]
        tensor([ 0.5000, -0.5000])
    """

    invertible = False
    pointwise_in_time = True  # forward on [*B, k] transitions = its steps (batched imagination)

    def __init__(
        self, constraint, *, out_key: NestedKey = "constraint_distance", allow_nan: bool = False
    ):
        name = type(self).__name__
        accepted = (
            "a torchrl_safe Constraint, a callable td -> distance with an in_keys attribute, "
            "or a TensorDictModule with in_keys and one out_key"
        )
        in_keys = getattr(constraint, "in_keys", None)
        if isinstance(constraint, TensorDictModuleBase):
            out_keys = list(getattr(constraint, "out_keys", []))
            if len(out_keys) != 1:
                raise TypeError(
                    f"{name}: a TensorDictModule constraint must write one entry, the "
                    f"distance; got out_keys={out_keys} (accepted: {accepted})."
                )
            # the module writes its distance here; read back and moved to out_key
            self._module_key = out_keys[0]
        elif callable(constraint) and in_keys is not None:
            self._module_key = None
        else:
            raise TypeError(f"{name}: constraint must be {accepted}; got {constraint!r}.")
        if isinstance(in_keys, (str, tuple)) or not in_keys:
            raise TypeError(
                f"{name}: the constraint's in_keys must be a non-empty list of keys, got "
                f"{in_keys!r} from {constraint!r}."
            )
        in_keys = [check_nested_key("constraint.in_keys", key, owner=name) for key in in_keys]
        super().__init__(
            in_keys=in_keys, out_keys=[check_nested_key("out_key", out_key, owner=name)]
        )
        self.constraint = constraint
        self.allow_nan = check_bool("allow_nan", allow_nan, owner=name)
        # a Constraint's distance is called directly: one call layer less on every step
        self._is_constraint = isinstance(constraint, Constraint)
        # kept as a plain attribute: the key is read on every step, the property is slower
        self._out_key = self.out_keys[0]
        # the NaN message's subject, made once rather than on every step
        self._nan_what = f"the distance {type(constraint).__name__} computed"

    # -- computation -----------------------------------------------------------------------
    def _has_inputs(self, td: TensorDictBase) -> bool:
        keys = td.keys(include_nested=True)
        return all(key in keys for key in self.in_keys)

    def _evaluate(self, td: TensorDictBase) -> torch.Tensor:
        constraint = self.constraint
        if self._module_key is not None:
            # on a shallow selection: the module's own out-key is not left in the data
            return constraint(td.select(*self.in_keys)).get(self._module_key)
        return constraint(td)

    def _distance(self, td: TensorDictBase) -> torch.Tensor:
        try:
            if self._is_constraint:
                # one state that the shape computes on Python numbers (a single env's step):
                # float32 and finite by contract, so neither check below is needed
                distance = self.constraint._finite_one_state(td)
                if distance is not None:
                    return distance
                # the common case, on every real and imagined step: one call, no checks (a
                # Constraint returns [*B] by contract, also on a tensordict whose batch is
                # shorter than its data, which the shape check below would refuse)
                distance = self.constraint.distance(td)
            else:
                distance = self._evaluate(td)
        except KeyError as err:
            raise KeyError(
                f"ConstraintDistance cannot evaluate {self.constraint!r}, which reads the keys "
                f"{self.in_keys}: {err.args[0] if err.args else err}; the tensordict's keys are "
                f"{key_list(td)}."
            ) from err
        if not self._is_constraint:
            # a user's callable or module: check what it returns, and accept [*B, 1] as well
            if not isinstance(distance, torch.Tensor):
                raise TypeError(
                    f"ConstraintDistance: the constraint {self.constraint!r} must return a "
                    f"tensor of distances, got {type(distance).__name__}."
                )
            distance = per_element(distance, td.batch_size, "the distance", self)
        if not self.allow_nan:
            check_not_nan(distance, self._nan_what, self)
        # the spec says float32; skipping a no-op cast saves a dispatch on every step
        return distance if distance.dtype == torch.float32 else distance.to(torch.float32)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.missing_tolerance and not self._has_inputs(next_tensordict):
            return next_tensordict
        next_tensordict.set(self._out_key, self._distance(next_tensordict))
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        # the state a reset produces is scored like any other: it is the root of the first step
        return self._call(tensordict_reset)

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        # after an env-side auto-reset, the reset elements hold new states: score them all
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the distance at the root and in ``"next"``, wherever the inputs are."""
        levels = [tensordict]
        next_td = tensordict.get("next", None)
        if isinstance(next_td, TensorDictBase):
            levels.append(next_td)
        done = False
        for level in levels:
            if self._has_inputs(level):
                level.set(self._out_key, self._distance(level))
                done = True
        if not done and not self.missing_tolerance:
            # no level holds the inputs: let the constraint name the missing key
            self._distance(tensordict)
        return tensordict

    # -- specs -----------------------------------------------------------------------------
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self._out_key] = Unbounded(
            shape=observation_spec.shape, dtype=torch.float32, device=observation_spec.device
        )
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(constraint={self.constraint!r}, out_key={self._out_key!r})"
