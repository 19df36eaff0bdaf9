r"""Fitting a :class:`~torchrl_safe.models.DynamicsModel` to real transitions (Algorithm 3, line 3).

The loop is the one of thesis chapter 3: minibatch regression of the next state, with a held-out
validation split whose loss decides when to stop, because Table 3.1 shows the training loss alone
says little about how well the model generalises.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import ReplayBuffer

from torchrl_safe._utils import check_int, check_real
from torchrl_safe.models.dynamics import DynamicsModel, _check_finite
from torchrl_safe.models.loss import DynamicsLoss

__all__ = ["DynamicsTrainer", "train_val_gap", "transitions_from"]


def _next_key(key: NestedKey) -> NestedKey:
    return unravel_key(("next", key))


def transitions_from(
    data: TensorDictBase | ReplayBuffer,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    next_observation_key: NestedKey | None = None,
    drop_done: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r"""Flattens stored transitions into ``(observation, action, next_observation)`` rows.

    Each row's target is its *own* ``("next", "observation")``, never the ``observation`` of the
    following row: in TorchRL, a step that ends an episode stores the real final state under
    ``("next", "observation")`` while the next row starts from a reset state, so pairing
    :math:`s_T` of one episode with :math:`s_0` of the next cannot happen here. A dataset
    without ``next_observation_key`` is refused rather than completed from ``obs[t + 1]``.

    Args:
        data (TensorDictBase or ReplayBuffer): transitions of any batch shape (e.g. a
            collector's ``[n_envs, T]`` batch), or a replay buffer holding them (all stored
            items are used).
        observation_key, action_key (NestedKey): the state and action entries.
        next_observation_key (NestedKey, optional): the target; defaults to
            ``("next", observation_key)``.
        drop_done (bool): also drop rows whose ``("next", "done")`` (or ``("next",
            "terminated")`` / ``("next", "truncated")``) is set. Only needed for data from a
            source that writes the reset state, not the final one, into the next observation.

    Returns:
        three tensors ``[N, observation_dim]``, ``[N, action_dim]``, ``[N, observation_dim]``.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict(
        ...     {"observation": torch.zeros(2, 3, 4), "action": torch.zeros(2, 3, 1),
        ...      "next": {"observation": torch.ones(2, 3, 4)}},
        ...     batch_size=[2, 3],
        ... )
        >>> [t.shape for t in transitions_from(td)]
        [torch.Size([6, 4]), torch.Size([6, 1]), torch.Size([6, 4])]
    """
    if isinstance(data, ReplayBuffer):
        if len(data) == 0:
            raise ValueError("the replay buffer is empty: there are no transitions to fit.")
        data = data[:]
    if not isinstance(data, TensorDictBase):
        raise TypeError(
            "data must be a TensorDict of transitions or a torchrl ReplayBuffer holding "
            f"them, got {type(data).__name__}."
        )
    next_observation_key = (
        _next_key(observation_key) if next_observation_key is None else next_observation_key
    )
    keys = {
        "observation": unravel_key(observation_key),
        "action": unravel_key(action_key),
        "next observation": unravel_key(next_observation_key),
    }
    present = set(data.keys(include_nested=True, leaves_only=True))
    for role, key in keys.items():
        if key not in present:
            hint = (
                " The trainer never builds targets from observation[t + 1], which would pair "
                "the last state of one episode with the reset state of the next; store each "
                "transition's own next observation."
                if role == "next observation"
                else ""
            )
            raise KeyError(
                f"the transitions lack the {role} entry {key!r}; their keys are "
                f"{sorted(map(str, present))}.{hint}"
            )
    obs = data.get(keys["observation"])
    act = data.get(keys["action"])
    next_obs = data.get(keys["next observation"])
    lead = obs.shape[:-1]
    if act.shape[:-1] != lead or next_obs.shape[:-1] != lead:
        raise ValueError(
            "observation, action and next observation must share their leading dimensions, "
            f"got {tuple(obs.shape)}, {tuple(act.shape)} and {tuple(next_obs.shape)}."
        )
    n = lead.numel()
    obs, act, next_obs = (t.reshape(n, t.shape[-1]) for t in (obs, act, next_obs))
    if drop_done:
        keep = ~_done_mask(data, present, n)
        obs, act, next_obs = obs[keep], act[keep], next_obs[keep]
    return obs, act, next_obs


def _done_mask(data: TensorDictBase, present: set, n: int) -> torch.Tensor:
    """``("next", "done")``, or terminated | truncated, flattened to ``[n]``."""
    if ("next", "done") in present:
        return data.get(("next", "done")).reshape(n, -1).any(-1)
    flags = [k for k in (("next", "terminated"), ("next", "truncated")) if k in present]
    if not flags:
        raise KeyError(
            "drop_done=True needs ('next', 'done') or ('next', 'terminated') / "
            "('next', 'truncated') in the transitions."
        )
    mask = torch.zeros(n, dtype=torch.bool, device=data.device)
    for k in flags:
        mask |= data.get(k).reshape(n, -1).any(-1)
    return mask


class DynamicsTrainer:
    r"""Fits a :class:`DynamicsModel` by minibatch regression with early stopping.

    Algorithm 3 line 3 (and thesis chapter 3) learns :math:`\hat f` on minibatches of the
    collected :math:`D = \{(s, a, s')\}` by minimising, per member,

    .. math::

        \mathcal L = \frac{1}{u}\sum_{i=1}^{u}
        \Big\lVert \frac{s'_i - s_i - \mu_\Delta}{\sigma_\Delta} - f_\theta(\tilde x_i)
        \Big\rVert^2 / d_s

    (mean squared error of the normalised delta, which is the thesis's squared error on
    :math:`s'` rescaled per dimension); a probabilistic model uses its Gaussian NLL plus
    ``log_var_bound_weight`` times its log-variance bound penalty. Both are the
    :class:`~torchrl_safe.models.DynamicsLoss` held in :attr:`loss_module`, whose
    ``loss_dynamics`` is what each step minimises. A seeded ``val_fraction``
    of the transitions is held out: after every epoch its loss is computed, and training stops
    once it has not improved by more than ``min_delta`` for ``patience`` epochs; the weights of
    the best epoch are then restored. Each ensemble member sees its own shuffle of the training
    split (or a bootstrap resample, ``bootstrap=True``), so members differ by data order as
    well as by initialisation.

    Transitions are read as rows with their own next observation (see
    :func:`transitions_from`), so training never crosses an episode boundary. They are checked
    for NaN and inf, then moved to the model's device and dtype once per :meth:`fit` (the
    whole dataset lives there during training).

    :meth:`fit` returns one dict per epoch with ``epoch``, ``train_loss`` (mean of that
    epoch's minibatch losses), ``val_loss`` (the same objective on the validation split, after
    the epoch) and ``val_mse`` (mean squared error of the predicted next observation in the
    data's original units, averaged over members, dimensions and rows) and ``diverged``.
    Losses are means over members. The same values go to ``logger.log_scalar`` as
    ``{log_prefix}/train_loss`` etc.

    Divergence: training stops at the first epoch whose training loss (of any minibatch; no
    step is taken on it), validation loss or ``val_mse`` is NaN or infinite. That epoch's
    record has ``diverged=True`` (every other one ``False``), :attr:`diverged` is set, the
    weights of the best finite epoch are restored, the optimiser's state is cleared, and a
    ``RuntimeWarning`` names the epoch and its losses. If no epoch was finite a
    ``RuntimeError`` is raised instead, and the model keeps the weights it had before
    :meth:`fit`.

    Args:
        model (DynamicsModel): the model to fit (in place).
        lr (float): Adam learning rate, > 0. Defaults to 1e-3.
        weight_decay (float): Adam weight decay, >= 0. Defaults to 0.
        batch_size (int): minibatch size ``u`` per member, > 0. Defaults to 256.
        max_epochs (int): most passes over the training split, >= 1. Defaults to 100.
        val_fraction (float): held-out share of transitions, in (0, 1). Defaults to 0.1.
        patience (int or None): epochs without improvement before stopping, >= 1; ``None``
            never stops early. Defaults to 5.
        min_delta (float): smallest decrease of the validation loss that counts as an
            improvement, >= 0. Defaults to 0.
        seed (int or None): seeds the split and the shuffles (not the model's initialisation).
        refit_normalizer (bool): fit the model's normaliser on the training split at the
            start of every :meth:`fit`. Defaults to ``True``.
        bootstrap (bool): draw each member's epoch with replacement. Defaults to ``False``.
        drop_done (bool): see :func:`transitions_from`. Defaults to ``False``.
        log_var_bound_weight (float): weight of the log-variance bound penalty, >= 0.
        eval_batch_size (int): rows per chunk when evaluating. Defaults to 8192.
        logger (torchrl.record.loggers.Logger, optional): receives ``log_scalar`` calls.
        log_prefix (str): prefix of the logged names. Defaults to ``"dynamics"``.
        progress (bool): show a tqdm bar over epochs. Defaults to ``False``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_safe.models import DynamicsModel, DynamicsTrainer
        >>> _ = torch.manual_seed(0)
        >>> s, a = torch.randn(512, 2), torch.randn(512, 1)
        >>> data = TensorDict(
        ...     {"observation": s, "action": a, "next": {"observation": 0.9 * s + a}},
        ...     batch_size=[512],
        ... )
        >>> model = DynamicsModel(2, 1, hidden_sizes=())
        >>> trainer = DynamicsTrainer(model, lr=5e-2, batch_size=32, max_epochs=20)
        >>> history = trainer.fit(data)
        >>> history[-1]["val_mse"] < 1e-6
        True
    """

    def __init__(
        self,
        model: DynamicsModel,
        *,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        batch_size: int = 256,
        max_epochs: int = 100,
        val_fraction: float = 0.1,
        patience: int | None = 5,
        min_delta: float = 0.0,
        seed: int | None = 0,
        refit_normalizer: bool = True,
        bootstrap: bool = False,
        drop_done: bool = False,
        log_var_bound_weight: float = 0.01,
        eval_batch_size: int = 8192,
        logger: Any | None = None,
        log_prefix: str = "dynamics",
        progress: bool = False,
    ):
        if not isinstance(model, DynamicsModel):
            raise TypeError(f"model must be a DynamicsModel, got {type(model).__name__}.")
        self.model = model
        self.lr = check_real("lr", lr, low=0.0, low_open=True)
        self.weight_decay = check_real("weight_decay", weight_decay, low=0.0)
        self.batch_size = check_int("batch_size", batch_size, minimum=1)
        self.max_epochs = check_int("max_epochs", max_epochs, minimum=1)
        self.val_fraction = check_real(
            "val_fraction", val_fraction, low=0.0, high=1.0, low_open=True, high_open=True
        )
        if patience is not None:
            patience = check_int(
                "patience", patience, minimum=1, hint="or None (no early stopping)"
            )
        self.patience = patience
        self.min_delta = check_real("min_delta", min_delta, low=0.0)
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise ValueError(f"seed must be an int or None, got {seed!r}.")
        self.seed = seed
        self.refit_normalizer = bool(refit_normalizer)
        self.bootstrap = bool(bootstrap)
        self.drop_done = bool(drop_done)
        self.log_var_bound_weight = check_real(
            "log_var_bound_weight", log_var_bound_weight, low=0.0
        )
        self.eval_batch_size = check_int("eval_batch_size", eval_batch_size, minimum=1)
        if logger is not None and not callable(getattr(logger, "log_scalar", None)):
            raise TypeError(
                "logger must be a torchrl.record.loggers.Logger (an object with log_scalar), "
                f"got {type(logger).__name__}."
            )
        self.logger = logger
        self.log_prefix = str(log_prefix)
        self.progress = bool(progress)
        #: the objective: ``loss_dynamics`` is minimised, ``member_loss`` logged and validated.
        self.loss_module = DynamicsLoss(model, log_var_bound_weight=self.log_var_bound_weight)
        self.optimizer = torch.optim.Adam(
            model.parameters(), lr=self.lr, weight_decay=self.weight_decay
        )
        self.history: list[dict[str, float]] = []
        self.best_epoch: int | None = None
        self.best_val_loss: float = math.inf
        self.stopped_early = False
        #: whether the last :meth:`fit` stopped on a non-finite loss (see the class doc)
        self.diverged = False
        self.train_indices: torch.Tensor | None = None
        self.val_indices: torch.Tensor | None = None
        self._logged_epochs = 0

    # ------------------------------------------------------------------ data
    def _transitions(self, data) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        obs, act, next_obs = transitions_from(
            data,
            observation_key=self.model.observation_key,
            action_key=self.model.action_key,
            drop_done=self.drop_done,
        )
        for name, value in (
            (f"observation {self.model.observation_key!r}", obs),
            (f"action {self.model.action_key!r}", act),
            (f"next observation {_next_key(self.model.observation_key)!r}", next_obs),
        ):
            _check_finite(name, value)
        ref = self.model.input_mean
        return tuple(t.to(device=ref.device, dtype=ref.dtype) for t in (obs, act, next_obs))

    def _split(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        n_val = max(1, round(self.val_fraction * n))
        if n - n_val < 1:
            raise ValueError(
                f"{n} transitions cannot be split with val_fraction={self.val_fraction}: "
                "both splits need at least one transition."
            )
        perm = torch.randperm(n, generator=self._generator())
        return perm[n_val:], perm[:n_val]

    def _generator(self) -> torch.Generator:
        # A CPU generator keeps the split identical across devices for a given seed.
        g = torch.Generator()
        if self.seed is None:
            g.seed()
        else:
            g.manual_seed(self.seed)
        return g

    # ------------------------------------------------------------------ evaluation
    def _as_tensordict(
        self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor
    ) -> TensorDictBase:
        keys = self.loss_module.tensor_keys
        td = TensorDict(batch_size=obs.shape[:1], device=obs.device)
        td.set(keys.observation, obs)
        td.set(keys.action, act)
        td.set(keys.next_observation, next_obs)
        return td

    @torch.no_grad()
    def _evaluate(self, data: TensorDictBase) -> tuple[float, float]:
        model, keys = self.model, self.loss_module.tensor_keys
        was_training = model.training
        model.eval()
        loss_sum, sq_sum = 0.0, 0.0
        n = data.shape[0]
        for start in range(0, n, self.eval_batch_size):
            chunk = data[start : start + self.eval_batch_size]
            rows = chunk.shape[0]
            loss_sum += float(self.loss_module(chunk).get("member_loss").mean()) * rows
            obs, next_obs = chunk.get(keys.observation), chunk.get(keys.next_observation)
            mean, _ = model.ensemble_forward(model.normalize_inputs(obs, chunk.get(keys.action)))
            pred = obs + model.delta_mean + model.delta_std * mean
            sq_sum += float((pred - next_obs).pow(2).mean()) * rows
        model.train(was_training)
        return loss_sum / n, sq_sum / n

    def evaluate(self, data: TensorDictBase | ReplayBuffer) -> dict[str, float]:
        """The objective (``loss``) and original-unit next-state MSE (``mse``) on ``data``.

        Uses the model's current normaliser; does not train.
        """
        loss, mse = self._evaluate(self._as_tensordict(*self._transitions(data)))
        return {"loss": loss, "mse": mse}

    # ------------------------------------------------------------------ training
    def fit(self, data: TensorDictBase | ReplayBuffer) -> list[dict[str, float]]:
        """Trains on ``data`` until early stopping or ``max_epochs``; returns this fit's history.

        Args:
            data (TensorDictBase or ReplayBuffer): transitions with ``observation``,
                ``action`` and ``("next", "observation")`` (keys follow the model's
                ``in_keys``).

        Returns:
            a list with one dict per epoch (also appended to :attr:`history`).
        """
        model = self.model
        obs, act, next_obs = self._transitions(data)
        train_idx, val_idx = self._split(obs.shape[0])
        self.train_indices, self.val_indices = train_idx, val_idx
        dev = obs.device
        train_idx_d, val_idx_d = train_idx.to(dev), val_idx.to(dev)
        if self.refit_normalizer:
            model.fit_normalizer(obs[train_idx_d], act[train_idx_d], next_obs[train_idx_d])
        # raw transitions: the loss normalises each minibatch with the (refitted) normaliser
        transitions = self._as_tensordict(obs, act, next_obs)
        train, val = transitions[train_idx_d], transitions[val_idx_d]

        n_train, E = train.shape[0], model.ensemble_size
        generator = self._generator()
        best_state = copy.deepcopy(model.state_dict())
        best_val, best_epoch, since_best = math.inf, None, 0
        self.stopped_early = self.diverged = False
        history: list[dict[str, float]] = []

        epochs = range(1, self.max_epochs + 1)
        bar = None
        if self.progress:
            from tqdm.auto import tqdm

            bar = tqdm(epochs, desc="dynamics", leave=False)
            epochs = bar
        model.train()
        for epoch in epochs:
            if self.bootstrap:
                order = torch.randint(n_train, (E, n_train), generator=generator)
            else:
                order = torch.argsort(torch.rand(E, n_train, generator=generator), dim=1)
            order = order.to(dev)
            loss_sum, steps, bad_loss = 0.0, 0, None
            for start in range(0, n_train, self.batch_size):
                # [E, u]: member e is fitted on its own shuffle
                out = self.loss_module(train[order[:, start : start + self.batch_size]])
                loss = out.get("loss_dynamics")
                if not torch.isfinite(loss):
                    # diverged: no step on a non-finite loss, and the epoch ends here
                    bad_loss = float(loss.detach())
                    break
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                loss_sum += float(out.get("member_loss").mean())
                steps += 1
            train_loss = loss_sum / steps if bad_loss is None else bad_loss
            val_loss, val_mse = self._evaluate(val)
            diverged = not all(math.isfinite(v) for v in (train_loss, val_loss, val_mse))
            record = {
                "epoch": epoch,
                "train_loss": train_loss,
                "val_loss": val_loss,
                "val_mse": val_mse,
                "diverged": diverged,
            }
            history.append(record)
            self._log(record)
            if bar is not None:
                bar.set_postfix(train=f"{train_loss:.3g}", val=f"{val_loss:.3g}")
            if diverged:
                self.diverged = True
                break

            if val_loss < best_val - self.min_delta:
                best_val, best_epoch, since_best = val_loss, epoch, 0
                best_state = copy.deepcopy(model.state_dict())
            else:
                since_best += 1
                if self.patience is not None and since_best >= self.patience:
                    self.stopped_early = True
                    break
        if bar is not None:
            bar.close()
        # the best epoch's weights, or (nothing finite) those the fit started from
        model.load_state_dict(best_state)
        self.best_epoch, self.best_val_loss = best_epoch, best_val
        self.history.extend(history)
        if self.diverged:
            # Adam's moments may hold what made the losses blow up: the next fit starts afresh
            self.optimizer.state.clear()
            self._report_divergence(history[-1], best_epoch)
        return history

    def _report_divergence(self, record: Mapping[str, Any], best_epoch: int | None) -> None:
        losses = ", ".join(f"{k}={record[k]}" for k in ("train_loss", "val_loss", "val_mse"))
        advice = f"lower lr (now {self.lr}) or check the scale of the data"
        if best_epoch is None:
            raise RuntimeError(
                f"DynamicsTrainer: training diverged at epoch {record['epoch']}, a non-finite "
                f"loss ({losses}), before any epoch had finite losses, so there are no "
                "weights to keep; the model keeps the weights it had before fit(). "
                f"{advice.capitalize()}."
            )
        warnings.warn(
            f"DynamicsTrainer: training diverged at epoch {record['epoch']}, a non-finite "
            f"loss ({losses}); "
            f"stopped there and kept the weights of epoch {best_epoch}, the best finite one. "
            f"To train further, {advice}.",
            RuntimeWarning,
            stacklevel=3,
        )

    def _log(self, record: Mapping[str, float]) -> None:
        self._logged_epochs += 1
        if self.logger is None:
            return
        for name in ("train_loss", "val_loss", "val_mse"):
            self.logger.log_scalar(
                f"{self.log_prefix}/{name}", record[name], step=self._logged_epochs
            )


def train_val_gap(
    history: Sequence[Mapping[str, float]],
) -> dict[str, float]:
    r"""The training/validation loss gap of a fit, as in thesis Table 3.1.

    .. math::

        \text{gap} = \mathcal L_{val} - \mathcal L_{train}, \qquad
        \text{ratio} = \mathcal L_{val} / \mathcal L_{train}

    reported at the last epoch (``final_*``) and at the epoch of lowest validation loss
    (``best_*``, the weights early stopping keeps; an epoch marked ``diverged`` or with a
    non-finite validation loss is never the best). A large positive gap is the overfitting
    chapter 3 describes. The ratio is meaningful for non-negative losses (MSE), not for the
    Gaussian NLL, which can be negative.

    Args:
        history (sequence of dict): records with ``epoch``, ``train_loss`` and ``val_loss``,
            as returned by :meth:`DynamicsTrainer.fit`.

    Examples:
        >>> h = [{"epoch": 1, "train_loss": 1.0, "val_loss": 2.0},
        ...      {"epoch": 2, "train_loss": 0.5, "val_loss": 1.5},
        ...      {"epoch": 3, "train_loss": 0.2, "val_loss": 1.8}]
        >>> gap = train_val_gap(h)
        >>> gap["best_epoch"], gap["best_gap"], round(gap["final_gap"], 6)
        (2, 1.0, 1.6)
    """
    if not history:
        raise ValueError("history is empty: train_val_gap needs at least one epoch record.")
    for i, rec in enumerate(history):
        missing = [k for k in ("train_loss", "val_loss") if k not in rec]
        if missing:
            raise KeyError(f"history[{i}] lacks {missing}; records need train_loss and val_loss.")
    # the best epoch is one whose weights a fit can keep: a diverged (non-finite) one is not
    kept = [
        i
        for i, rec in enumerate(history)
        if not rec.get("diverged", False) and math.isfinite(float(rec["val_loss"]))
    ]
    best_i = min(kept or range(len(history)), key=lambda i: history[i]["val_loss"])

    def summary(prefix: str, rec: Mapping[str, float], i: int) -> dict[str, float]:
        train, val = float(rec["train_loss"]), float(rec["val_loss"])
        return {
            f"{prefix}_epoch": int(rec.get("epoch", i + 1)),
            f"{prefix}_train_loss": train,
            f"{prefix}_val_loss": val,
            f"{prefix}_gap": val - train,
            f"{prefix}_ratio": val / train if train != 0 else math.inf,
        }

    return {
        **summary("final", history[-1], len(history) - 1),
        **summary("best", history[best_i], best_i),
    }
