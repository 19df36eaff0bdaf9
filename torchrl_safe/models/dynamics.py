r"""The learned dynamics model of Step I: an MLP (or an ensemble of them) predicting state deltas.

Chapter 3 of the thesis fits :math:`\tilde f_\theta(s, a) \approx s'` by minibatch regression on
real transitions; Algorithm 3 line 3 reuses that model for planning in Steps II and III. This
module holds the network; :mod:`torchrl_safe.models.loss` its objective and
:mod:`torchrl_safe.models.trainer` the fitting loop.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn

from torchrl_safe._utils import batch_entry, check_int, read_key

__all__ = ["DynamicsModel", "EnsembleLinear", "MEMBER_MODES"]

#: The accepted values of :attr:`DynamicsModel.member_mode`.
MEMBER_MODES = ("mean", "all", "random", "index")


class EnsembleLinear(nn.Module):
    r"""``E`` independent affine layers evaluated in one batched matrix product.

    .. math::

        y_e = x_e W_e + b_e, \qquad W \in \mathbb{R}^{E \times d_{in} \times d_{out}},
        \; b \in \mathbb{R}^{E \times 1 \times d_{out}}

    Each member is initialised as :class:`torch.nn.Linear` would initialise it on its own
    (uniform in :math:`\pm 1/\sqrt{d_{in}}`), so an ensemble of one is an ordinary linear layer.

    Args:
        ensemble_size (int): number of members ``E``.
        in_features (int): input width.
        out_features (int): output width.
        device, dtype: where and how the parameters are created.

    Examples:
        >>> layer = EnsembleLinear(3, in_features=4, out_features=2)
        >>> layer(torch.randn(3, 10, 4)).shape
        torch.Size([3, 10, 2])
    """

    def __init__(
        self,
        ensemble_size: int,
        in_features: int,
        out_features: int,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ):
        super().__init__()
        kwargs = {"device": device, "dtype": dtype}
        self.ensemble_size = ensemble_size
        self.in_features = in_features
        self.out_features = out_features
        self.weight = nn.Parameter(torch.empty(ensemble_size, in_features, out_features, **kwargs))
        self.bias = nn.Parameter(torch.empty(ensemble_size, 1, out_features, **kwargs))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # nn.Linear's default (kaiming_uniform with a=sqrt(5)) reduces to this bound.
        bound = 1.0 / math.sqrt(self.in_features) if self.in_features > 0 else 0.0
        with torch.no_grad():
            self.weight.uniform_(-bound, bound)
            self.bias.uniform_(-bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # baddbmm fuses the bias add into the batched GEMM; x must be [E, N, in].
        return torch.baddbmm(self.bias, x, self.weight)

    def extra_repr(self) -> str:
        return (
            f"ensemble_size={self.ensemble_size}, in_features={self.in_features}, "
            f"out_features={self.out_features}"
        )


def _make_activation(activation: type[nn.Module] | nn.Module | Callable) -> nn.Module:
    if isinstance(activation, type) and issubclass(activation, nn.Module):
        return activation()
    if isinstance(activation, nn.Module):
        return activation
    raise TypeError(
        "activation must be an nn.Module subclass (e.g. nn.ReLU) or an nn.Module instance, "
        f"got {activation!r}."
    )


class DynamicsModel(TensorDictModuleBase):
    r"""An MLP ensemble that predicts the next observation from (observation, action).

    Every member predicts the normalised state delta, so the network output is of order one
    whatever the scale of the task:

    .. math::

        \hat s' = s + \mu_\Delta + \sigma_\Delta \odot
                  f_\theta\!\left(\frac{[s, a] - \mu_{in}}{\sigma_{in}}\right)

    :math:`\mu_{in}, \sigma_{in}` are the mean and standard deviation of the concatenated inputs
    and :math:`\mu_\Delta, \sigma_\Delta` those of :math:`s' - s`; :meth:`fit_normalizer` fits
    them from data and they are registered buffers, so ``state_dict`` and ``.to()`` carry them.
    Before it is called they are 0 and 1. A standard deviation below ``min_std`` is replaced by
    1 (the convention of PETS and mbrl-lib): a dimension constant in the data is then centred
    but not divided by ~0, so an unseen value cannot blow up the network input.

    This is the model of thesis chapter 3 and Algorithm 3 line 3, fitted by
    :class:`~torchrl_safe.models.DynamicsTrainer`, whose
    :class:`~torchrl_safe.models.DynamicsLoss` is, for a deterministic model,
    :math:`\frac{1}{u}\sum_i \lVert \hat s'_i - s'_i \rVert^2` (in normalised delta units). With
    ``probabilistic=True`` each member instead outputs a Gaussian: a mean and a log-variance
    softly bounded between learnable limits (as in PETS),

    .. math::

        \log\sigma^2 = l_{min} + \operatorname{softplus}\!\big(l_{max}
        - \operatorname{softplus}(l_{max} - v) - l_{min}\big),

    and is trained by Gaussian negative log-likelihood (also
    :class:`~torchrl_safe.models.DynamicsLoss`).

    The ``E = ensemble_size`` members are evaluated in one call: each layer keeps its weights as
    a ``[E, in, out]`` tensor and uses :func:`torch.baddbmm` (there is no Python loop over
    members). How the members' predictions become one output is set by ``member_mode``:

    * ``"mean"``: the average over members. A probabilistic ensemble returns the moments of the
      mixture, :math:`\bar\mu = \frac1E\sum_e\mu_e`,
      :math:`\bar\sigma^2 = \frac1E\sum_e \sigma_e^2 + \frac1E\sum_e(\mu_e - \bar\mu)^2`.
    * ``"all"``: every member; tensors gain a leading ``E`` dimension and the tensordict
      returned by :meth:`forward` is a new one of batch size ``[E, *batch]`` (the inputs are
      expanded views).
    * ``"random"``: each batch element uses a member drawn uniformly at every call (PETS's TS-1).
    * ``"index"``: each batch element uses the member named by the integer entry ``member_key``
      (shape ``[*batch]`` or ``[*batch, 1]``), which is then one of :attr:`in_keys`. A
      model env sets it once per trajectory at reset (PETS's TS-:math:`\infty`). Indices
      outside ``[0, E)`` raise a ``ValueError`` (the range check reads back from the device).

    In ``"random"`` and ``"index"`` each element runs through its own member only: the inputs
    are grouped by member and padded to the largest group, so the cost is that of one member
    on the whole batch when the groups are balanced (finding the largest group reads one
    number back from the device).

    Inputs may have any leading batch dimensions; ``observation`` and ``action`` must share
    them. As the world model of :class:`~torchrl.envs.model_based.ModelBasedEnvBase`, whose
    ``_step`` calls ``world_model(tensordict)`` and keeps the observation keys of the result,
    the default ``out_keys=["observation"]`` is what is needed; for datasets write
    ``("next", "observation")`` instead.

    Args:
        observation_dim (int): size of the (last dimension of the) observation.
        action_dim (int): size of the action.
        hidden_sizes (sequence of int): widths of the hidden layers; ``()`` gives a linear
            model. Defaults to ``(200, 200, 200)``.
        activation (nn.Module subclass or instance): hidden-layer non-linearity.
            Defaults to :class:`torch.nn.ReLU`.
        ensemble_size (int): number of members ``E >= 1``.
        probabilistic (bool): whether each member predicts a Gaussian (mean and log-variance).
        member_mode (str): one of ``"mean"``, ``"all"``, ``"random"``, ``"index"`` (see above).
        sample (bool): probabilistic models only; whether the prediction is a sample of the
            predicted Gaussian rather than its mean.
        in_keys (pair of NestedKey): the observation and action keys.
            Defaults to ``["observation", "action"]``.
        out_keys (sequence of NestedKey): where the predicted next observation is written and,
            for a probabilistic model, its variance (in original units). Defaults to
            ``["observation"]`` (plus ``"observation_var"`` when probabilistic); if only the
            first is given, the variance key appends ``"_var"`` to its last element.
        member_key (NestedKey): the member-index entry read in ``"index"`` mode.
            Defaults to ``"ensemble_member"``.
        min_std (float): standard deviations below this are replaced by 1 in the normaliser.
        min_log_var, max_log_var (float): initial soft bounds of the log-variance, in
            normalised delta units. Defaults to -10 and 0.5 (PETS).
        device, dtype: where and how the parameters and buffers are created.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> model = DynamicsModel(3, 2, hidden_sizes=(16,), ensemble_size=4, member_mode="all")
        >>> obs, act = torch.randn(100, 3), torch.randn(100, 2)
        >>> _ = model.fit_normalizer(obs, act, obs + 0.1 * act.sum(-1, keepdim=True))
        >>> td = TensorDict({"observation": obs[:5], "action": act[:5]}, batch_size=[5])
        >>> model(td)["observation"].shape
        torch.Size([4, 5, 3])
        >>> model.member_mode = "index"
        >>> td["ensemble_member"] = torch.tensor([0, 1, 2, 3, 0])
        >>> model(td)["observation"].shape
        torch.Size([5, 3])
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        *,
        hidden_sizes: Sequence[int] = (200, 200, 200),
        activation: type[nn.Module] | nn.Module = nn.ReLU,
        ensemble_size: int = 1,
        probabilistic: bool = False,
        member_mode: str = "mean",
        sample: bool = False,
        in_keys: Sequence[NestedKey] = ("observation", "action"),
        out_keys: Sequence[NestedKey] | None = None,
        member_key: NestedKey = "ensemble_member",
        min_std: float = 1e-6,
        min_log_var: float = -10.0,
        max_log_var: float = 0.5,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ):
        super().__init__()
        self.observation_dim = check_int("observation_dim", observation_dim, minimum=1)
        self.action_dim = check_int("action_dim", action_dim, minimum=0)
        self.ensemble_size = check_int("ensemble_size", ensemble_size, minimum=1)
        try:
            hidden = tuple(int(h) for h in hidden_sizes)
        except TypeError as err:
            raise TypeError(
                f"hidden_sizes must be a sequence of ints, got {hidden_sizes!r}."
            ) from err
        if any(h < 1 for h in hidden):
            raise ValueError(f"hidden_sizes must hold positive ints, got {hidden_sizes!r}.")
        self.hidden_sizes = hidden
        if not (isinstance(min_std, (int, float)) and min_std >= 0):
            raise ValueError(f"min_std must be a float >= 0, got {min_std!r}.")
        self.min_std = float(min_std)
        if not min_log_var < max_log_var:
            raise ValueError(
                f"min_log_var must be < max_log_var, got {min_log_var!r} and {max_log_var!r}."
            )
        self.probabilistic = bool(probabilistic)
        if sample and not self.probabilistic:
            raise ValueError(
                "sample=True needs probabilistic=True: a deterministic model has "
                "no distribution to sample."
            )
        self.sample = bool(sample)

        in_keys = [unravel_key(k) for k in in_keys]
        if len(in_keys) != 2:
            raise ValueError(f"in_keys must be [observation_key, action_key], got {in_keys!r}.")
        self._base_in_keys = in_keys
        self.member_key = unravel_key(member_key)
        self.out_keys = self._resolve_out_keys(out_keys)

        in_dim = self.observation_dim + self.action_dim
        head = 2 * self.observation_dim if self.probabilistic else self.observation_dim
        sizes = (in_dim, *hidden, head)
        kwargs = {"device": device, "dtype": dtype}
        self.layers = nn.ModuleList(
            EnsembleLinear(self.ensemble_size, sizes[i], sizes[i + 1], **kwargs)
            for i in range(len(sizes) - 1)
        )
        self.activation = _make_activation(activation)
        if self.probabilistic:
            shape = (self.ensemble_size, 1, self.observation_dim)
            self.max_log_var = nn.Parameter(torch.full(shape, float(max_log_var), **kwargs))
            self.min_log_var = nn.Parameter(torch.full(shape, float(min_log_var), **kwargs))
        else:
            self.register_parameter("max_log_var", None)
            self.register_parameter("min_log_var", None)

        self.register_buffer("input_mean", torch.zeros(in_dim, **kwargs))
        self.register_buffer("input_std", torch.ones(in_dim, **kwargs))
        self.register_buffer("delta_mean", torch.zeros(self.observation_dim, **kwargs))
        self.register_buffer("delta_std", torch.ones(self.observation_dim, **kwargs))
        self.register_buffer("normalizer_fitted", torch.zeros((), dtype=torch.bool, device=device))
        self.member_mode = member_mode

    # ------------------------------------------------------------------ configuration
    def _resolve_out_keys(self, out_keys: Sequence[NestedKey] | None) -> list[NestedKey]:
        if out_keys is None:
            out_keys = ["observation"]
        out_keys = [unravel_key(k) for k in out_keys]
        wanted = 2 if self.probabilistic else 1
        if len(out_keys) == 1 and wanted == 2:
            key = out_keys[0]
            var_key = key + "_var" if isinstance(key, str) else (*key[:-1], key[-1] + "_var")
            out_keys.append(var_key)
        if len(out_keys) != wanted:
            raise ValueError(
                f"out_keys must hold {wanted} key(s) "
                f"({'next observation, its variance' if wanted == 2 else 'next observation'})"
                f" for probabilistic={self.probabilistic}, got {out_keys!r}."
            )
        return out_keys

    @property
    def member_mode(self) -> str:
        """How the members' predictions combine: one of :data:`MEMBER_MODES`."""
        return self._member_mode

    @member_mode.setter
    def member_mode(self, value: str) -> None:
        if value not in MEMBER_MODES:
            raise ValueError(f"member_mode must be one of {MEMBER_MODES}, got {value!r}.")
        self._member_mode = value
        # The member index is an input only in "index" mode; keeping in_keys exact lets
        # TorchRL select/check inputs correctly.
        keys = list(self._base_in_keys)
        if value == "index":
            keys.append(self.member_key)
        self.in_keys = keys

    @property
    def observation_key(self) -> NestedKey:
        return self._base_in_keys[0]

    @property
    def action_key(self) -> NestedKey:
        return self._base_in_keys[1]

    @property
    def input_dim(self) -> int:
        return self.observation_dim + self.action_dim

    # ------------------------------------------------------------------ normalisation
    @torch.no_grad()
    def fit_normalizer(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        next_observation: torch.Tensor,
    ) -> DynamicsModel:
        r"""Fits the input and delta normalisers from transitions (any leading dims).

        .. math::

            \mu_{in}, \sigma_{in} = \operatorname{mean}, \operatorname{std}([s, a]), \qquad
            \mu_\Delta, \sigma_\Delta = \operatorname{mean}, \operatorname{std}(s' - s)

        Statistics are computed in float64 and stored in the buffers' dtype; a std below
        ``min_std`` becomes 1.

        Args:
            observation (Tensor): ``[*B, observation_dim]``.
            action (Tensor): ``[*B, action_dim]``.
            next_observation (Tensor): ``[*B, observation_dim]``.

        Returns:
            the model itself.

        Examples:
            >>> m = DynamicsModel(2, 1, hidden_sizes=(8,))
            >>> s = torch.tensor([[0.0, 1.0], [2.0, 1.0]])
            >>> _ = m.fit_normalizer(s, torch.zeros(2, 1), s + 1.0)
            >>> m.input_mean, m.input_std
            (tensor([1., 1., 0.]), tensor([1.4142, 1.0000, 1.0000]))
        """
        obs, act = self._check_inputs(observation, action, check_dtype=False)
        next_obs = self._check_tensor("next_observation", next_observation, self.observation_dim)
        if next_obs.shape != obs.shape:
            raise ValueError(
                f"next_observation must have the shape of observation {tuple(obs.shape)}, "
                f"got {tuple(next_obs.shape)}."
            )
        inputs = torch.cat([obs, act], dim=-1).reshape(-1, self.input_dim)
        delta = (next_obs - obs).reshape(-1, self.observation_dim)
        if inputs.shape[0] < 2:
            raise ValueError(f"fit_normalizer needs at least 2 transitions, got {inputs.shape[0]}.")
        for name, value in (
            ("observation", obs),
            ("action", act),
            ("next_observation", next_obs),
        ):
            _check_finite(name, value)
        self.input_mean.copy_(inputs.double().mean(0))
        self.input_std.copy_(self._floored_std(inputs))
        self.delta_mean.copy_(delta.double().mean(0))
        self.delta_std.copy_(self._floored_std(delta))
        self.normalizer_fitted.fill_(True)
        return self

    def _floored_std(self, x: torch.Tensor) -> torch.Tensor:
        std = x.double().std(0)
        return torch.where(std < self.min_std, torch.ones_like(std), std)

    def normalize_inputs(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``([s, a] - input_mean) / input_std``, shape ``[*B, observation_dim + action_dim]``."""
        obs, act = self._check_inputs(observation, action)
        return (torch.cat([obs, act], dim=-1) - self.input_mean) / self.input_std

    def normalize_target(
        self, observation: torch.Tensor, next_observation: torch.Tensor
    ) -> torch.Tensor:
        """The regression target ``(s' - s - delta_mean) / delta_std``."""
        return (next_observation - observation - self.delta_mean) / self.delta_std

    # ------------------------------------------------------------------ network
    def ensemble_forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Runs every member on normalised inputs and returns normalised outputs.

        Args:
            x (Tensor): ``[N, input_dim]`` (shared by all members) or ``[E, N, input_dim]``
                (one batch per member, as the trainer feeds differently shuffled minibatches).

        Returns:
            ``(mean, log_var)``, each ``[E, N, observation_dim]`` in normalised delta units;
            ``log_var`` is ``None`` for a deterministic model.
        """
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.ensemble_size, -1, -1)
        if x.dim() != 3 or x.shape[0] != self.ensemble_size or x.shape[-1] != self.input_dim:
            raise ValueError(
                f"ensemble_forward expects [N, {self.input_dim}] or "
                f"[{self.ensemble_size}, N, {self.input_dim}], got {tuple(x.shape)}."
            )
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < last:
                x = self.activation(x)
        if not self.probabilistic:
            return x, None
        mean, raw = x.split(self.observation_dim, dim=-1)
        # Smooth bounds keep gradients alive at the limits, unlike clamping.
        log_var = self.max_log_var - nn.functional.softplus(self.max_log_var - raw)
        log_var = self.min_log_var + nn.functional.softplus(log_var - self.min_log_var)
        return mean, log_var

    # ------------------------------------------------------------------ prediction
    def predict(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        member: torch.Tensor | None = None,
        member_mode: str | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Predicts the next observation (and its variance) from tensors.

        Args:
            observation (Tensor): ``[*B, observation_dim]``.
            action (Tensor): ``[*B, action_dim]``.
            member (Tensor, optional): integer member per element, ``[*B]`` or ``[*B, 1]``;
                required in ``"index"`` mode.
            member_mode (str, optional): overrides :attr:`member_mode` for this call.

        Returns:
            ``(next_observation, variance)``: ``[*B, observation_dim]`` (``[E, *B, ...]`` in
            ``"all"`` mode); ``variance`` is in original units and ``None`` for a
            deterministic model.
        """
        mode = self.member_mode if member_mode is None else member_mode
        if mode not in MEMBER_MODES:
            raise ValueError(f"member_mode must be one of {MEMBER_MODES}, got {mode!r}.")
        obs, act = self._check_inputs(observation, action)
        batch = obs.shape[:-1]
        x = ((torch.cat([obs, act], dim=-1) - self.input_mean) / self.input_std).reshape(
            -1, self.input_dim
        )
        n, E = x.shape[0], self.ensemble_size

        if mode in ("all", "mean"):
            mean, log_var = self.ensemble_forward(x)
            var = None if log_var is None else log_var.exp()
            if mode == "mean" and E == 1:  # nothing to average: skip the reduction's copy
                mean = mean[0]
                var = None if var is None else var[0]
            elif mode == "mean":
                if var is not None:
                    # Moments of the equal-weight mixture: aleatoric plus epistemic spread,
                    # written as a sum of two non-negative terms to stay >= 0 under rounding.
                    var = var.mean(0) + mean.var(0, unbiased=False)
                mean = mean.mean(0)
        else:
            if mode == "random":
                idx = torch.randint(E, (n,), device=x.device)
            else:
                if member is None:
                    raise ValueError(
                        f"member_mode='index' needs a member index (the {self.member_key!r} "
                        "entry, or predict(..., member=...))."
                    )
                idx = self._check_member(member, batch)
            mean, log_var = self._forward_selected(x, idx)
            var = None if log_var is None else log_var.exp()

        # mean is [N, d], or [E, N, d] in "all" mode; obs broadcasts against both.
        next_obs = obs.reshape(-1, self.observation_dim) + self.delta_mean + self.delta_std * mean
        if var is not None:
            var = self.delta_std.pow(2) * var
            if self.sample:
                next_obs = next_obs + var.sqrt() * torch.randn_like(next_obs)
        out_shape = (E, *batch, self.observation_dim) if mode == "all" else obs.shape
        next_obs = next_obs.reshape(out_shape)
        return next_obs, None if var is None else var.reshape(out_shape)

    def _forward_selected(
        self, x: torch.Tensor, idx: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Runs row ``i`` of ``x`` through member ``idx[i]`` only, in one batched call."""
        E = self.ensemble_size
        if E == 1:
            mean, log_var = self.ensemble_forward(x)
            return mean[0], None if log_var is None else log_var[0]
        n = x.shape[0]
        counts = torch.bincount(idx, minlength=E)
        rows = int(counts.max()) if n else 0
        order = torch.argsort(idx, stable=True)
        member = idx[order]
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.arange(n, device=x.device) - starts[member]
        # Pad each member's group to the largest one so that one baddbmm serves all groups.
        padded = x.new_zeros(E, rows, x.shape[-1])
        padded[member, slot] = x[order]
        mean_p, log_var_p = self.ensemble_forward(padded)
        mean = torch.empty(n, self.observation_dim, dtype=x.dtype, device=x.device)
        mean[order] = mean_p[member, slot]
        if log_var_p is None:
            return mean, None
        log_var = torch.empty_like(mean)
        log_var[order] = log_var_p[member, slot]
        return mean, log_var

    # ------------------------------------------------------------------ inference fast path
    def inference_layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        r"""The layers' ``(weight [E, in, out], bias [E, 1, out])`` with the normalisers folded in.

        The input scaling moves into the first layer,
        :math:`W_1' = \operatorname{diag}(1/\sigma_{in}) W_1`, and the output's
        :math:`\mu_\Delta + \sigma_\Delta \odot (\cdot)` into the last layer's mean columns
        (the log-variance columns are dropped: they do not enter the predicted mean). The
        network with these layers, on the centred inputs :math:`[s, a] - \mu_{in}`, gives
        :math:`\hat s' - s` directly. The centring stays out of the weights on purpose:
        folded into the bias, :math:`b_1 - (\mu_{in}/\sigma_{in}) W_1` would cancel against
        the input term and lose digits wherever :math:`|\mu| \gg \sigma`; a rollout instead
        runs in centred coordinates (:meth:`predict_sequence`), since :math:`s' - \mu_s =
        (s - \mu_s) + \Delta`. Computed from the current weights and buffers at every call
        (a few elementwise operations on the weights), so it cannot go stale after training
        or :meth:`fit_normalizer`; differentiable.

        Examples:
            >>> m = DynamicsModel(3, 1, hidden_sizes=(8,))
            >>> _ = m.fit_normalizer(torch.randn(50, 3), torch.randn(50, 1), torch.randn(50, 3))
            >>> (w1, b1), (w2, b2) = m.inference_layers()
            >>> s, a = torch.randn(4, 3), torch.randn(4, 1)
            >>> x = torch.cat([s, a], -1) - m.input_mean
            >>> delta = torch.relu(x @ w1[0] + b1[0]) @ w2[0] + b2[0]
            >>> torch.allclose(s + delta, m.predict(s, a)[0], atol=1e-5)
            True
        """
        layers = [(layer.weight, layer.bias) for layer in self.layers]
        weight, bias = layers[0]
        layers[0] = (weight / self.input_std.unsqueeze(-1), bias)
        weight, bias = layers[-1]
        d = self.observation_dim
        layers[-1] = (
            weight[..., :d] * self.delta_std,
            bias[..., :d] * self.delta_std + self.delta_mean,
        )
        return layers

    def predict_sequence(
        self,
        observation: torch.Tensor,
        actions: torch.Tensor | Callable[[int, torch.Tensor], torch.Tensor],
        member: torch.Tensor | None = None,
        *,
        horizon: int | None = None,
    ) -> torch.Tensor:
        r"""Rolls the model ``k`` steps from ``observation``: next observations ``[*B, k, obs]``.

        The same values (up to float rounding, ~1e-6) as ``k`` calls of :meth:`predict` with
        ``member_mode="index"`` (``member`` given) or ``"mean"`` (``member=None``), each fed
        the previous prediction, at a fraction of their cost: the normalisers are folded into
        the first and last layers once (:meth:`inference_layers`), the inputs stay centred
        for the whole rollout (no normalisation per step), and an ensemble's rows are grouped
        by member once for the whole rollout, not per step. A
        model that samples its predictions (``sample=True``) is stepped with :meth:`predict`.

        Args:
            observation (Tensor): the start observations ``[*B, observation_dim]``.
            actions (Tensor or callable): ``[*B, k, action_dim]``, or ``(t, observation) ->
                action [*B, action_dim]`` called with the predicted observation of step ``t``.
            member (Tensor, optional): the ensemble member of each trajectory, ``[*B]``;
                ``None`` averages the members' predictions.

        Keyword Args:
            horizon (int): ``k``; required with a callable.

        Examples:
            >>> m = DynamicsModel(3, 2, hidden_sizes=(16,), ensemble_size=2)
            >>> s, a = torch.randn(5, 3), torch.randn(5, 4, 2)
            >>> out = m.predict_sequence(s, a, member=torch.tensor([0, 1, 1, 0, 1]))
            >>> out.shape
            torch.Size([5, 4, 3])
            >>> step = m.predict(s, a[:, 0], member=torch.tensor([0, 1, 1, 0, 1]),
            ...                  member_mode="index")[0]
            >>> torch.allclose(out[:, 0], step, atol=1e-5)
            True
        """
        obs = self._check_tensor("observation", observation, self.observation_dim)
        batch = obs.shape[:-1]
        if isinstance(actions, torch.Tensor):
            act = self._check_tensor("actions", actions, self.action_dim)
            self._check_inputs(obs, act.select(-2, 0))  # dtypes
            if act.shape[: len(batch)] != batch or act.dim() != obs.dim() + 1:
                raise ValueError(
                    f"actions must have the shape [*B, k, {self.action_dim}] with B = "
                    f"{list(batch)}, got {list(act.shape)}."
                )
            horizon = act.shape[-2]
        elif not callable(actions):
            raise TypeError(
                "actions must be a tensor [*B, k, action_dim] or a callable (t, observation) "
                f"-> action; got {type(actions).__name__}."
            )
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be an int >= 1, got {horizon!r}.")
        if member is not None:
            idx = self._check_member(member, batch)
        if self.sample:  # a fresh sample per step: nothing to fold
            return self._predict_steps(obs, actions, member, horizon)
        n, E, d = batch.numel(), self.ensemble_size, self.observation_dim
        # centred coordinates (see inference_layers): s - mu_s, a - mu_a
        obs_mean, act_mean = self.input_mean[:d], self.input_mean[d:]
        centred = (obs - obs_mean).reshape(n, d)
        if isinstance(actions, torch.Tensor):
            inputs = (actions - act_mean).reshape(n, horizon, self.action_dim)
        else:

            def inputs(t, current):  # centred flat rows in and out, the caller's shapes between
                a = actions(t, (current + obs_mean).reshape(obs.shape))
                self._check_inputs(obs, a)
                return (a - act_mean).reshape(n, self.action_dim)

        if member is None or E == 1:
            out = self._rollout_shared(centred, inputs, horizon)
        else:
            out = self._rollout_grouped(centred, inputs, horizon, idx)
        return (out + obs_mean).reshape(*batch, horizon, d)

    def _predict_steps(self, obs, actions, member, horizon) -> torch.Tensor:
        # the reference path: predict, k times
        mode = "index" if member is not None else "mean"
        out = []
        for t in range(horizon):
            if isinstance(actions, torch.Tensor):
                action = actions.select(-2, t)
            else:
                action = actions(t, obs)
            obs = self.predict(obs, action, member=member, member_mode=mode)[0]
            out.append(obs)
        return torch.stack(out, -2)

    def _hidden(self, h: torch.Tensor, layers, matmul) -> torch.Tensor:
        # activation, then the layers between the first and the last
        relu = isinstance(self.activation, nn.ReLU)
        for weight, bias in layers:
            h = h.relu_() if relu else self.activation(h)
            h = matmul(bias, h, weight)
        return h

    def _rollout_shared(self, obs, actions, horizon) -> torch.Tensor:
        """Every row through every member (their mean): ``[n, k, obs]``, centred inputs and
        outputs."""
        layers = self.inference_layers()
        (w_in, b_in), rest = layers[0], layers[1:]
        E = self.ensemble_size
        if E == 1:  # plain matrices: one member needs no batched products
            w_in, b_in = w_in[0], b_in[0]
            rest = [(w[0], b[0]) for w, b in rest]
            matmul = torch.addmm
        else:
            matmul = torch.baddbmm
        out = []
        for t in range(horizon):
            # the first layer on [s_t, a_t] in one product per step, as a plain MLP does: an
            # action term for all n x k actions at once is a product with an inner size of
            # the action's (2 on Reacher) plus an [k, n, h] sum, slower than k small products
            a = actions[:, t] if isinstance(actions, torch.Tensor) else actions(t, obs)
            x = torch.cat([obs, a], -1)
            h = matmul(b_in, x.unsqueeze(0).expand(E, -1, -1) if E > 1 else x, w_in)
            delta = self._hidden(h, rest, matmul) if rest else h
            if E > 1:
                delta = delta.mean(0)
            obs = obs + delta
            out.append(obs)
        return torch.stack(out, 1)

    def _rollout_grouped(self, obs, actions, horizon, idx) -> torch.Tensor:
        """Row ``i`` through member ``idx[i]`` only: ``[n, k, obs]``, centred inputs and outputs.

        The rows are grouped by member (and padded to the largest group) once for the whole
        rollout, as :meth:`_forward_selected` does per step.
        """
        layers = self.inference_layers()
        (w_in, b_in), rest = layers[0], layers[1:]
        d, E, n = self.observation_dim, self.ensemble_size, obs.shape[0]
        counts = torch.bincount(idx, minlength=E)
        rows = int(counts.max()) if n else 0
        order = torch.argsort(idx, stable=True)
        member = idx[order]
        slot = torch.arange(n, device=obs.device) - (torch.cumsum(counts, 0) - counts)[member]
        x = obs.new_zeros(E, rows, d)
        x[member, slot] = obs[order]
        if isinstance(actions, torch.Tensor):
            padded = actions.new_zeros(E, rows, horizon, actions.shape[-1])
            padded[member, slot] = actions[order]
        out = []
        for t in range(horizon):
            # the first layer on [s_t, a_t] per step, as in _rollout_shared
            if isinstance(actions, torch.Tensor):
                a = padded[:, :, t]
            else:
                current = obs.new_empty(n, d)
                current[order] = x[member, slot]
                step = actions(t, current)
                a = step.new_zeros(E, rows, step.shape[-1])
                a[member, slot] = step[order]
            h = torch.baddbmm(b_in, torch.cat([x, a], -1), w_in)
            delta = self._hidden(h, rest, torch.baddbmm) if rest else h
            x = x + delta
            out.append(x)
        result = obs.new_empty(n, horizon, d)
        result[order] = torch.stack(out, 2)[member, slot]  # [E, rows, k, d] -> [n, k, d]
        return result

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Reads :attr:`in_keys`, writes the prediction to :attr:`out_keys`.

        Writes into ``tensordict`` and returns it, except in ``"all"`` mode, where the result
        is a new tensordict of batch size ``[E, *tensordict.batch_size]``.
        """
        obs = read_key(tensordict, self.observation_key, self)
        act = read_key(tensordict, self.action_key, self)
        member = None
        if self.member_mode == "index":
            member = read_key(tensordict, self.member_key, self)
        next_obs, var = self.predict(obs, act, member=member)
        if self.member_mode == "all":
            tensordict = tensordict.expand(self.ensemble_size, *tensordict.batch_size)
        tensordict.set(self.out_keys[0], next_obs)
        if var is not None:
            tensordict.set(self.out_keys[1], var)
        return tensordict

    # ------------------------------------------------------------------ utilities
    @torch.no_grad()
    def extract_member(self, index: int) -> DynamicsModel:
        """A new ensemble-of-one holding copies of member ``index``'s weights and the normaliser.

        Examples:
            >>> m = DynamicsModel(3, 1, hidden_sizes=(8,), ensemble_size=3, member_mode="all")
            >>> s, a = torch.randn(4, 3), torch.randn(4, 1)
            >>> one = m.extract_member(2)
            >>> torch.allclose(one.predict(s, a)[0], m.predict(s, a)[0][2])
            True
        """
        if not (isinstance(index, int) and -self.ensemble_size <= index < self.ensemble_size):
            raise IndexError(f"index must be an int in [0, {self.ensemble_size}), got {index!r}.")
        ref = self.layers[0].weight
        single = DynamicsModel(
            self.observation_dim,
            self.action_dim,
            hidden_sizes=self.hidden_sizes,
            activation=self.activation,
            ensemble_size=1,
            probabilistic=self.probabilistic,
            member_mode="mean",
            sample=self.sample,
            in_keys=self._base_in_keys,
            out_keys=self.out_keys,
            member_key=self.member_key,
            min_std=self.min_std,
            device=ref.device,
            dtype=ref.dtype,
        )
        index = index % self.ensemble_size
        state = {}
        for name, value in self.state_dict().items():
            # Parameters carry the member dim first; normaliser buffers are shared.
            per_member = name.startswith("layers.") or name.endswith("_log_var")
            state[name] = (value[index : index + 1] if per_member else value).clone()
        single.load_state_dict(state)
        return single

    def _check_tensor(self, name: str, value: object, dim: int) -> torch.Tensor:
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}.")
        if value.dim() < 1 or value.shape[-1] != dim:
            raise ValueError(f"{name} must have shape [*batch, {dim}], got {tuple(value.shape)}.")
        if not value.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got {value.dtype}.")
        return value

    def _check_inputs(
        self, observation: torch.Tensor, action: torch.Tensor, check_dtype: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]:
        obs = self._check_tensor("observation", observation, self.observation_dim)
        act = self._check_tensor("action", action, self.action_dim)
        if obs.shape[:-1] != act.shape[:-1]:
            raise ValueError(
                "observation and action must share their leading (batch) dimensions, got "
                f"{tuple(obs.shape)} and {tuple(act.shape)}."
            )
        if check_dtype:
            dtype = self.input_mean.dtype
            if obs.dtype != dtype or act.dtype != dtype:
                # Fail loudly rather than cast: a silent cast would hide a dtype mismatch
                # between the env specs and the model.
                raise TypeError(
                    f"DynamicsModel holds {dtype} parameters but got observation "
                    f"{obs.dtype} and action {act.dtype}; cast the inputs or call "
                    f"model.to({obs.dtype})."
                )
        return obs, act

    def _check_member(self, member: torch.Tensor, batch: torch.Size) -> torch.Tensor:
        if (
            not isinstance(member, torch.Tensor)
            or member.is_floating_point()
            or (member.dtype == torch.bool)
        ):
            raise TypeError(
                f"the member index ({self.member_key!r}) must be an integer tensor, got "
                f"{member.dtype if isinstance(member, torch.Tensor) else type(member).__name__}."
            )
        member = batch_entry(member, batch, f"the member index ({self.member_key!r})")
        member = member.reshape(-1).long()
        if member.numel() and (member.min() < 0 or member.max() >= self.ensemble_size):
            raise ValueError(
                f"the member index ({self.member_key!r}) must lie in [0, {self.ensemble_size}),"
                f" got values in [{int(member.min())}, {int(member.max())}]."
            )
        return member


def _check_finite(name: str, value: torch.Tensor) -> None:
    """Raises a ``ValueError`` naming ``name`` and how many entries are NaN or infinite."""
    finite = torch.isfinite(value)
    if not bool(finite.all()):
        n_nan = int(torch.isnan(value).sum())
        n_inf = int(torch.isinf(value).sum())
        raise ValueError(
            f"{name} holds non-finite values ({n_nan} NaN, {n_inf} inf out of "
            f"{value.numel()} entries); clean the data before fitting the dynamics model."
        )
