"""``DAgger``: dataset aggregation (Ross et al. 2011) with a safety gate on learner actions."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

__all__ = ["DAgger", "BetaSchedule"]

#: what ``beta_schedule`` accepts: ``p`` (beta_i = p ** i), one value per round, or a function.
BetaSchedule = float | Sequence[float] | Callable[[int], float]


def _check_int(owner: str, name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{owner}: {name} must be an int >= {minimum}, got {value!r}.")
    return value


def _check_beta(owner: str, value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1:
        raise ValueError(
            f"{owner}: beta_schedule must give probabilities in [0, 1], got {value!r} {where}."
        )
    return float(value)


def _batch_flags(owner: str, name: str, value, batch: torch.Size) -> torch.Tensor:
    # Per-element flags may come as [*B] or [*B, 1] (TorchRL's done layout).
    if not isinstance(value, torch.Tensor) or value.dtype != torch.bool:
        raise ValueError(
            f"{owner}: {name} must return a bool tensor of shape [*B] = {list(batch)}, "
            f"got {type(value).__name__} {getattr(value, 'dtype', '')}."
        )
    if value.shape == (*batch, 1):
        value = value.squeeze(-1)
    if value.shape != batch:
        raise ValueError(
            f"{owner}: {name} must return a bool tensor of shape [*B] = {list(batch)}, "
            f"got {list(value.shape)}."
        )
    return value


class DAgger:
    """Dataset aggregation: roll out a mixed expert/learner policy, label every state, retrain.

    Ross, Gordon and Bagnell (2011) [RGB11]: in round :math:`i` the executed policy is the
    mixture :math:`\\pi_i = \\beta_i \\pi^* + (1 - \\beta_i) \\hat\\pi_i` of the expert and the
    current learner; every visited state is labelled by the expert; the labelled states are
    aggregated over all rounds, :math:`D = \\bigcup_{j \\le i} D_j`, and the learner is fit on
    the aggregate,

    .. math::

        \\hat\\pi_{i+1} = \\arg\\min_{\\pi} \\; \\mathbb{E}_{(s, y^*) \\in D}\\,
        \\ell\\big(\\pi(s), y^*\\big),

    where :math:`y^*` are the expert's labels at ``label_keys`` and :math:`\\ell` is the
    ``loss_module``. Steps II and III of the thesis (Algorithm 3, lines 4-14 and 15-26) are
    this loop with an MPC planner as the expert.

    **Safety gate.** :math:`\\beta_i` is, as in [RGB11], the probability that the *expert*
    acts; the learner is tried, per batch element and step, with probability
    :math:`1 - \\beta_i`. A tried learner action is executed only where ``is_safe`` (given
    the state with the learner's action at ``action_key``) returns ``True``; elsewhere the
    expert's action runs (the expert, a planner that ranks by predicted safety, is trusted).
    The thesis' rule "what runs in the real env must be predicted safe" is this predicate,
    which a recipe implements by rolling the learned model over the planning horizon.
    Without ``is_safe`` every tried learner action is executed.

    **A round** (:meth:`run` runs several): reset ``env``; for ``steps_per_round`` steps,
    evaluate the expert and the learner on the state (each on its own shallow copy), store
    the state with the expert's labels, execute the chosen action with
    ``env.step_and_maybe_reset``; then extend the replay buffer with the round's labelled
    states and take gradient steps of the loss on minibatches sampled from it. Rollouts run
    under ``torch.no_grad()`` and ``set_exploration_type(exploration_type)``.

    Each round's report (a dict, returned by :meth:`run`, kept in :attr:`history` and sent to
    ``logger`` as ``dagger/<name>`` at step = round index) holds: ``round``, ``beta``,
    ``steps`` (env steps), ``frames`` (transitions: steps times the env's batch size),
    ``violations`` (the sum of ``("next", cost_key)`` over the round, only if the env writes
    it), ``agreement`` (the fraction of visited states where the learner, as it was before
    this round's training, agrees with the expert: every label within ``atol`` for floats,
    equal for integers such as ``choice``), ``learner_tried``, ``learner_executed`` (fractions
    of states), ``learner_rejected`` (count of tried learner actions that ``is_safe``
    refused), ``loss`` (the mean over the round's updates of the sum of the loss module's
    ``loss_*`` entries), the mean of every other scalar the loss writes (``loss_bc``,
    ``choice_accuracy``, ...), ``updates`` and ``buffer_size``.

    **Checkpoints.** Nothing is held only in the loop: the replay buffer can be the caller's,
    and a round's labelled states are written to it even when the round fails part way
    (``try``/``finally``). :meth:`state_dict` and :meth:`load_state_dict` carry the round
    index, the history, the learner, the loss module, the optimiser, the buffer and the
    generator of the expert/learner coin, so a recipe resumes where it stopped: the next
    round has the next index (and its :math:`\\beta_i`). ``torch.save`` / ``torch.load``
    (``weights_only`` included) round-trip it.

    Args:
        env (EnvBase): the real env (any batch size; TorchRL's ``step_and_maybe_reset``
            handles the episodes' ends).
        expert (TensorDictModuleBase or callable): writes ``action_key`` and every label key
            into the tensordict it is given, e.g. an ``MPCPlannerBase`` planner.
        learner (TensorDictModuleBase): the policy being learned as it acts; writes
            ``action_key`` and the label keys (for the agreement), e.g. ``pi_safe`` in Step II
            or the ``MixtureActor`` in Step III.
        loss_module (LossModule): maps a minibatch of labelled states to ``loss_*`` entries and
            owns the trained parameters, e.g. ``BCLoss(pi_safe)`` or
            ``ChoiceImitationLoss(mixture.choice_module)``.

    Keyword Args:
        label_keys (sequence of NestedKey): the expert's outputs stored as labels (a nested
            key goes inside the sequence, ``[("a", "b")]``). Default ``("action",)``.
        action_key (NestedKey): the executed action. Default ``"action"``.
        is_safe (callable, optional): ``is_safe(td) -> bool tensor [*B]`` (or ``[*B, 1]``),
            called on the state with the learner's outputs, whenever some element tries the
            learner. Default ``None`` (no gate).
        beta_schedule (float, sequence or callable): :math:`\\beta_i`. A float ``p`` in
            [0, 1] gives :math:`\\beta_i = p^i` ([RGB11]'s decay; round 0 is expert-only, ``0``
            is their "expert in the first round only", ``1`` never tries the learner); a
            sequence gives one value per round, its last repeated; a callable maps the round
            index to a value. Default ``0.5``.
        replay_buffer (ReplayBuffer, optional): where the dataset aggregates. Default a
            ``TensorDictReplayBuffer`` on a ``LazyTensorStorage(buffer_size)`` on the env's
            device.
        buffer_size (int): the default buffer's capacity. Default ``1_000_000``.
        store_keys (sequence of NestedKey, optional): the state entries stored with the
            labels. Default the loss module's ``in_keys`` (plus the labels), or, for a loss
            without them, the whole state.
        optimizer (torch.optim.Optimizer, optional): Default Adam (lr 1e-3) over the loss
            module's parameters that require grad.
        num_epochs (int): gradient steps per round = ``ceil(num_epochs * len(buffer) /
            batch_size)`` (minibatches sampled by the buffer's sampler). Default 10.
        batch_size (int): minibatch size. Default 256.
        updates_per_round (int, optional): a fixed number of gradient steps per round instead.
        max_grad_norm (float, optional): clip the gradients' norm. Default ``None``.
        cost_key (NestedKey, optional): the per-step cost in ``"next"`` summed into
            ``violations``. Default ``"cost"``.
        atol (float): the tolerance of the agreement on float labels. Default 0.1.
        exploration_type (ExplorationType, optional): the rollouts' exploration type;
            ``None`` leaves the caller's context. Default ``DETERMINISTIC``.
        logger (torchrl.record.loggers.Logger, optional): receives the reports.
        progress_bar (bool): a tqdm bar over the rounds. Default ``False``.
        seed (int, optional): seeds the expert/learner coin. Default ``None`` (from torch's
            global generator).

    Bad configuration raises a ``ValueError`` naming the argument.

    Step II and Step III (recipes)::

        # Step II: pi_safe imitates the planner's actions; learner actions run only where
        # the learned model predicts them safe.
        DAgger(env, planner, pi_safe, BCLoss(pi_safe), is_safe=predicted_safe).run(10, 200)
        # Step III: the choice module imitates the ChoicePlanner's first choice.
        DAgger(env, choice_planner, mixture, ChoiceImitationLoss(mixture.choice_module),
               label_keys=["choice"], is_safe=predicted_safe).run(10, 200)

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.objectives import BCLoss
        >>> from torchrl_safe.envs import make_env
        >>> env = make_env("reacher", seed=0)
        >>> expert = TensorDictModule(  # damps the joint velocities
        ...     lambda obs: (-0.5 * obs[..., 4:6]).clamp(-1, 1),
        ...     in_keys=["observation"], out_keys=["action"],
        ... )
        >>> learner = TensorDictModule(
        ...     torch.nn.Linear(8, 2), in_keys=["observation"], out_keys=["action"]
        ... )
        >>> dagger = DAgger(env, expert, learner, BCLoss(learner), batch_size=16, seed=0)
        >>> reports = dagger.run(num_rounds=2, steps_per_round=10)
        >>> [r["round"] for r in reports], reports[0]["beta"], len(dagger.replay_buffer)
        ([0, 1], 1.0, 20)
        >>> sorted(reports[-1])[:4]
        ['agreement', 'beta', 'buffer_size', 'frames']
        >>> env.close()
    """

    def __init__(
        self,
        env: EnvBase,
        expert: Callable[[TensorDictBase], TensorDictBase],
        learner: TensorDictModuleBase,
        loss_module: nn.Module,
        *,
        label_keys: Sequence[NestedKey] = ("action",),
        action_key: NestedKey = "action",
        is_safe: Callable[[TensorDictBase], torch.Tensor] | None = None,
        beta_schedule: BetaSchedule = 0.5,
        replay_buffer: ReplayBuffer | None = None,
        buffer_size: int = 1_000_000,
        store_keys: Sequence[NestedKey] | None = None,
        optimizer: torch.optim.Optimizer | None = None,
        num_epochs: int = 10,
        batch_size: int = 256,
        updates_per_round: int | None = None,
        max_grad_norm: float | None = None,
        cost_key: NestedKey | None = "cost",
        atol: float = 0.1,
        exploration_type: ExplorationType | None = ExplorationType.DETERMINISTIC,
        logger=None,
        progress_bar: bool = False,
        seed: int | None = None,
    ):
        name = type(self).__name__
        if not isinstance(env, EnvBase):
            raise TypeError(f"{name}: env must be a TorchRL EnvBase, got {type(env).__name__}.")
        if not callable(expert):
            raise TypeError(f"{name}: expert must be a callable TensorDictModule.")
        if not isinstance(learner, TensorDictModuleBase):
            raise TypeError(
                f"{name}: learner must be a TensorDictModuleBase, got {type(learner).__name__}."
            )
        if not isinstance(loss_module, nn.Module):
            raise TypeError(
                f"{name}: loss_module must be an nn.Module (a TorchRL LossModule), "
                f"got {type(loss_module).__name__}."
            )
        # a bare string is one key; a nested key goes inside the sequence: [("a", "b")]
        label_keys = [label_keys] if isinstance(label_keys, str) else list(label_keys)
        if not label_keys:
            raise ValueError(f"{name}: label_keys must name at least one expert output.")
        if is_safe is not None and not callable(is_safe):
            raise ValueError(f"{name}: is_safe must be None or a callable td -> bool tensor.")
        self._check_schedule(beta_schedule)
        _check_int(name, "buffer_size", buffer_size, 1)
        _check_int(name, "num_epochs", num_epochs, 0)
        _check_int(name, "batch_size", batch_size, 1)
        if updates_per_round is not None:
            _check_int(name, "updates_per_round", updates_per_round, 0)
        if max_grad_norm is not None and not (
            isinstance(max_grad_norm, (int, float)) and max_grad_norm > 0
        ):
            raise ValueError(f"{name}: max_grad_norm must be None or > 0, got {max_grad_norm!r}.")
        if not (isinstance(atol, (int, float)) and not isinstance(atol, bool) and atol >= 0):
            raise ValueError(f"{name}: atol must be a number >= 0, got {atol!r}.")
        if exploration_type is not None:
            try:
                exploration_type = ExplorationType(exploration_type)
            except ValueError as err:
                raise ValueError(
                    f"{name}: exploration_type must be None or one of "
                    f"{[t.value for t in ExplorationType]}, got {exploration_type!r}."
                ) from err
        if not isinstance(progress_bar, bool):
            raise ValueError(f"{name}: progress_bar must be a bool, got {progress_bar!r}.")
        if replay_buffer is None:
            storage_kwargs = {} if env.device is None else {"device": env.device}
            replay_buffer = TensorDictReplayBuffer(
                storage=LazyTensorStorage(buffer_size, **storage_kwargs)
            )
        elif not isinstance(replay_buffer, ReplayBuffer):
            raise TypeError(
                f"{name}: replay_buffer must be a TorchRL ReplayBuffer, "
                f"got {type(replay_buffer).__name__}."
            )
        if optimizer is None:
            params = [p for p in loss_module.parameters() if p.requires_grad]
            if not params:
                raise ValueError(
                    f"{name}: loss_module has no trainable parameter; pass an optimizer or "
                    "unfreeze the learner."
                )
            optimizer = torch.optim.Adam(params, lr=1e-3)

        self.env = env
        self.expert = expert
        self.learner = learner
        self.loss_module = loss_module
        self.label_keys = label_keys
        self.action_key = action_key
        self.is_safe = is_safe
        self.beta_schedule = beta_schedule
        self.replay_buffer = replay_buffer
        self.store_keys = self._default_store_keys(store_keys)
        self.optimizer = optimizer
        self.num_epochs = num_epochs
        self.batch_size = batch_size
        self.updates_per_round = updates_per_round
        self.max_grad_norm = max_grad_norm
        self.cost_key = cost_key
        self.atol = float(atol)
        self.exploration_type = exploration_type
        self.logger = logger
        self.progress_bar = progress_bar
        # CPU generator whatever the env's device: the draws are moved, the state stays portable
        self.generator = torch.Generator()
        if seed is None:
            seed = int(torch.randint(2**62, (), dtype=torch.int64))
        self.generator.manual_seed(int(seed))
        #: number of completed rounds, the index of the next round.
        self.round = 0
        #: the reports of all completed rounds, restored by :meth:`load_state_dict`.
        self.history: list[dict[str, Any]] = []

    # ---- configuration --------------------------------------------------------------------

    def _check_schedule(self, schedule) -> None:
        name = type(self).__name__
        if callable(schedule):
            return  # checked per round, when called
        if isinstance(schedule, (int, float)):
            _check_beta(name, schedule, "(as p of beta_i = p ** i)")
            return
        if isinstance(schedule, Sequence) and not isinstance(schedule, str) and len(schedule):
            for i, value in enumerate(schedule):
                _check_beta(name, value, f"at index {i}")
            return
        raise ValueError(
            f"{name}: beta_schedule must be a float p in [0, 1] (beta_i = p ** i), a non-empty "
            f"sequence of probabilities or a callable round -> probability, got {schedule!r}."
        )

    def beta(self, round_index: int) -> float:
        """:math:`\\beta_i`, the probability that the expert acts in round ``round_index``."""
        schedule = self.beta_schedule
        if callable(schedule):
            return _check_beta(
                type(self).__name__, schedule(round_index), f"at round {round_index}"
            )
        if isinstance(schedule, (int, float)):
            return float(schedule) ** round_index
        return float(schedule[min(round_index, len(schedule) - 1)])

    def _default_store_keys(self, store_keys):
        if store_keys is None:
            in_keys = getattr(self.loss_module, "in_keys", None)
            if not in_keys:
                return None  # store the whole state
            store_keys = in_keys
        keys = [k for k in store_keys if k not in self.label_keys]
        return keys

    # ---- rollouts ---------------------------------------------------------------------------

    def _get(self, td: TensorDictBase, key: NestedKey, who: str) -> torch.Tensor:
        value = td.get(key, None)
        if value is None:
            raise KeyError(f"{type(self).__name__}: the {who} did not write {key!r}.")
        return value

    def _agreement(self, expert_td: TensorDictBase, learner_td: TensorDictBase) -> torch.Tensor:
        batch = expert_td.batch_size
        agree = None
        for key in self.label_keys:
            expert = self._get(expert_td, key, "expert")
            learner = self._get(learner_td, key, "learner")
            if expert.is_floating_point() or learner.is_floating_point():
                close = (expert.to(learner.dtype) - learner).abs() <= self.atol
            else:
                close = expert == learner
            close = close.reshape(*batch, -1).all(-1)
            agree = close if agree is None else agree & close
        return agree

    def _state_record(self, td: TensorDictBase) -> TensorDictBase:
        if self.store_keys is None:
            return td.exclude("next", *self.label_keys)
        missing = [k for k in self.store_keys if k not in td.keys(include_nested=True)]
        if missing:
            raise KeyError(
                f"{type(self).__name__}: the state lacks the store keys {missing} (store_keys "
                "defaults to the loss module's in_keys)."
            )
        return td.select(*self.store_keys)

    def _collect(self, steps: int, beta: float) -> dict[str, Any]:
        env = self.env
        records = []
        counts = {"agree": 0, "tried": 0, "executed": 0, "rejected": 0, "frames": 0}
        violations = None
        context = (
            set_exploration_type(self.exploration_type)
            if self.exploration_type is not None
            else contextlib.nullcontext()
        )
        try:
            with torch.no_grad(), context:
                td = env.reset()
                for _ in range(steps):
                    batch = td.batch_size
                    expert_td = self.expert(td.copy())
                    learner_td = self.learner(td.copy())
                    expert_action = self._get(expert_td, self.action_key, "expert")
                    learner_action = self._get(learner_td, self.action_key, "learner")
                    record = self._state_record(td)
                    for key in self.label_keys:
                        record.set(key, self._get(expert_td, key, "expert"))
                    # a copy: an env or planner may reuse (and overwrite) its output tensors
                    records.append(record.clone())

                    coin = torch.rand(batch, generator=self.generator).to(expert_action.device)
                    tried = coin >= beta  # probability 1 - beta
                    use = tried
                    if self.is_safe is not None and bool(tried.any()):
                        safe = _batch_flags(
                            type(self).__name__, "is_safe", self.is_safe(learner_td), batch
                        )
                        use = tried & safe
                        counts["rejected"] += int((tried & ~safe).sum())
                    mask = use.reshape(*batch, *([1] * (expert_action.ndim - len(batch))))
                    action = torch.where(
                        mask, learner_action.to(expert_action.dtype), expert_action
                    )

                    counts["agree"] += int(self._agreement(expert_td, learner_td).sum())
                    counts["tried"] += int(tried.sum())
                    counts["executed"] += int(use.sum())
                    counts["frames"] += batch.numel()

                    td.set(self.action_key, action)
                    td, next_root = env.step_and_maybe_reset(td)
                    if self.cost_key is not None:
                        cost = td.get(("next", self.cost_key), None)
                        if cost is not None:
                            violations = (violations or 0.0) + float(cost.sum())
                    td = next_root
        finally:
            # the labelled states are the expensive part (one planner call each): keep them
            if records:
                self.replay_buffer.extend(torch.stack(records).reshape(-1))
        frames = max(counts["frames"], 1)
        report = {
            "steps": steps,
            "frames": counts["frames"],
            "agreement": counts["agree"] / frames,
            "learner_tried": counts["tried"] / frames,
            "learner_executed": counts["executed"] / frames,
            "learner_rejected": counts["rejected"],
        }
        if violations is not None:
            report["violations"] = violations
        return report

    # ---- training ---------------------------------------------------------------------------

    def _train(self) -> dict[str, Any]:
        size = len(self.replay_buffer)
        if self.updates_per_round is not None:
            updates = self.updates_per_round
        else:
            updates = math.ceil(self.num_epochs * size / self.batch_size)
        if size == 0:
            updates = 0
        sums: dict[str, float] = {}
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        for _ in range(updates):
            batch = self.replay_buffer.sample(self.batch_size)
            out = self.loss_module(batch)
            loss_keys = [k for k in out.keys() if isinstance(k, str) and k.startswith("loss_")]
            if not loss_keys:
                raise KeyError(
                    f"{type(self).__name__}: the loss module wrote no 'loss_*' entry "
                    f"(got {list(out.keys())})."
                )
            loss = sum(out.get(k) for k in loss_keys)
            self.optimizer.zero_grad()
            loss.backward()
            if self.max_grad_norm is not None:
                nn.utils.clip_grad_norm_(params, self.max_grad_norm)
            self.optimizer.step()
            sums["loss"] = sums.get("loss", 0.0) + float(loss.detach())
            for key, value in out.items():
                if isinstance(key, str) and isinstance(value, torch.Tensor) and value.numel() == 1:
                    sums[key] = sums.get(key, 0.0) + float(value.detach())
        report = {k: v / updates for k, v in sums.items()} if updates else {"loss": math.nan}
        report["updates"] = updates
        report["buffer_size"] = size
        return report

    def run(self, num_rounds: int, steps_per_round: int) -> list[dict[str, Any]]:
        """Runs ``num_rounds`` more rounds of ``steps_per_round`` env steps each.

        Round indices continue from :attr:`round` (so after :meth:`load_state_dict`, from the
        checkpoint). Returns this call's reports; :attr:`history` holds all of them.
        """
        name = type(self).__name__
        _check_int(name, "num_rounds", num_rounds, 0)
        _check_int(name, "steps_per_round", steps_per_round, 1)
        reports = []
        bar = tqdm(range(num_rounds), desc="DAgger", disable=not self.progress_bar)
        for _ in bar:
            index = self.round
            beta = self.beta(index)
            report = {"round": index, "beta": beta}
            report.update(self._collect(steps_per_round, beta))
            report.update(self._train())
            self.round = index + 1
            self.history.append(report)
            reports.append(report)
            if self.logger is not None:
                for key, value in report.items():
                    if key != "round":
                        self.logger.log_scalar(f"dagger/{key}", value, step=index)
            bar.set_postfix(
                loss=f"{report['loss']:.3g}",
                agreement=f"{report['agreement']:.2f}",
                violations=report.get("violations", "-"),
            )
        return reports

    # ---- checkpoints ------------------------------------------------------------------------

    def state_dict(self, include_buffer: bool = True) -> dict[str, Any]:
        """Everything needed to resume: round index, history, learner, loss, optimiser, buffer.

        Args:
            include_buffer (bool): include the replay buffer's ``state_dict`` (its data). Pass
                ``False`` when the caller saves the buffer itself (e.g. ``buffer.dumps``).
        """
        state = {
            "round": self.round,
            "history": [dict(r) for r in self.history],
            "learner": self.learner.state_dict(),
            "loss_module": self.loss_module.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
        }
        if include_buffer:
            state["replay_buffer"] = self.replay_buffer.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores a :meth:`state_dict`; the buffer only if it was included."""
        missing = {"round", "learner", "loss_module", "optimizer"} - set(state)
        if missing:
            raise ValueError(
                f"{type(self).__name__}.load_state_dict: state lacks {sorted(missing)}."
            )
        self.learner.load_state_dict(state["learner"])
        self.loss_module.load_state_dict(state["loss_module"])
        self.optimizer.load_state_dict(state["optimizer"])
        if "generator" in state:
            self.generator.set_state(state["generator"])
        if "replay_buffer" in state:
            self.replay_buffer.load_state_dict(state["replay_buffer"])
        self.round = int(state["round"])
        self.history = [dict(r) for r in state.get("history", [])]
