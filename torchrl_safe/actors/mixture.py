"""``MixtureActor``: the factored policy of Step III, a choice module over sub-policies."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torch.distributions import Categorical
from torchrl.envs.utils import ExplorationType, exploration_type

__all__ = ["MixtureActor", "FREE", "SAFE", "MODES", "EVALUATE", "deterministic_choice"]

#: index of the constraint-free (performant) sub-policy in the thesis' two-policy mixture.
FREE = 0
#: index of the safeguarding sub-policy.
SAFE = 1
#: accepted values of ``mode``.
MODES = ("argmax", "sample")
#: accepted values of ``evaluate``.
EVALUATE = ("all", "chosen")
#: accepted values of ``of`` in :meth:`MixtureActor.log_prob`.
_LOG_PROB_OF = ("choice", "action")
#: exploration types under which the choice is always the argmax, whatever ``mode`` says.
_DETERMINISTIC_TYPES = (
    ExplorationType.DETERMINISTIC,
    ExplorationType.MODE,
    ExplorationType.MEAN,
    ExplorationType.MEDIAN,
)


def deterministic_choice(
    logits: torch.Tensor,
    *,
    prefer: int | None = None,
    prefer_threshold: float = 0.5,
    gated: int | None = None,
    gate_threshold: float = 0.5,
) -> torch.Tensor:
    """The deterministic choice ``[*B]`` from choice logits ``[*B, n]`` (before any hold).

    The argmax, with two cost-sensitive rules. ``gated``: that policy is chosen only where
    its probability exceeds ``gate_threshold``; elsewhere it is out of the choice, and the
    others' probabilities are renormalised without it. ``prefer``: that policy is chosen
    wherever its (renormalised) probability exceeds ``prefer_threshold``, whatever the
    argmax says. :class:`MixtureActor` and :class:`~torchrl_safe.actors.DeployedMixture`
    both decide with it.

    Examples:
        >>> logits = torch.tensor([[0.4, 0.3, 0.3]]).log()  # FREE most probable, not confidently
        >>> deterministic_choice(logits).tolist()
        [0]
        >>> deterministic_choice(logits, gated=FREE, gate_threshold=0.5).tolist()  # then 1 or 2
        [1]
        >>> deterministic_choice(logits, gated=FREE, gate_threshold=0.3).tolist()
        [0]
    """
    if gated is not None:
        # out of the choice where not confident enough: its logit to -inf, the softmax below
        # then renormalises the others without it
        vetoed = logits.softmax(-1)[..., gated] <= gate_threshold
        column = logits[..., gated].masked_fill(vetoed, float("-inf"))
        logits = logits.clone()
        logits[..., gated] = column
    choice = logits.argmax(-1)
    if prefer is not None:
        preferred = logits.softmax(-1)[..., prefer] > prefer_threshold
        choice = choice.masked_fill(preferred, prefer)
    return choice


def _unique_keys(groups) -> list:
    # Order-preserving union: the collector and the loss modules read ``in_keys`` as a list.
    keys = []
    for group in groups:
        for key in group:
            if key not in keys:
                keys.append(key)
    return keys


class MixtureActor(TensorDictModuleBase):
    """The factored policy of equation 4.1: a choice over sub-policies, then the chosen action.

    .. math::

        \\pi_\\theta(a \\mid s) = \\sum_{i \\in C} c_\\theta(i \\mid s)\\, \\pi_i(a \\mid s)

    The choice module maps the observation keys to ``choice_logits``, the logits of the
    categorical :math:`c_\\theta(\\cdot \\mid s)` over the sub-policies; each sub-policy writes
    an ``action``. The thesis (section 4.4.3) acts with the highest-ranked choice, so a step
    is: compute the logits, pick the choice :math:`m`, execute :math:`a \\sim \\pi_m(s)`. With
    the thesis' two policies the order is ``[pi_free, pi_safe]``: choice :data:`FREE` = 0,
    :data:`SAFE` = 1 (the package's data contract).

    Written entries, for a batch ``[*B]`` and ``n`` sub-policies:

    * ``choice_logits`` (float, ``[*B, n]``): the choice module's output.
    * ``choice_probs`` (float, ``[*B, n]``): :math:`c_\\theta(i \\mid s)`, their softmax.
    * ``choice`` (int64, ``[*B]``): the index of the sub-policy whose action is executed.
    * ``action``: the chosen sub-policy's action, per batch element.
    * ``choice_log_prob`` (float, ``[*B]``), only with ``return_log_prob=True``:
      :math:`\\log c_\\theta(\\text{choice} \\mid s)`, the behaviour log-probability that an
      on-policy loss over choices (the PPO-switch ablation) needs.

    Other entries the sub-policies write (``loc``, ``scale``, ...) are not copied out: they
    need not exist for every sub-policy.

    **Mode and exploration type.** ``mode="argmax"`` takes the most probable choice (the
    thesis), ``mode="sample"`` draws it from :math:`c_\\theta` (torch's global generator, so
    ``torch.manual_seed`` makes it reproducible). TorchRL's exploration context
    (:func:`torchrl.envs.utils.set_exploration_type`) can only make the choice *more*
    deterministic: under ``DETERMINISTIC``, ``MODE``, ``MEAN`` or ``MEDIAN`` the choice is the
    argmax whatever ``mode`` says (evaluation runs are deterministic); under ``RANDOM`` or
    with no context set, ``mode`` decides. ``RANDOM`` does not force sampling because it is
    the collectors' default, and the thesis' policy keeps acting by argmax while it collects.
    The sub-policies read the same context themselves (a ``ProbabilisticActor`` samples its
    action under ``RANDOM``).

    **Evaluation.** ``evaluate="all"`` runs every sub-policy on the whole batch and selects
    each element's action with ``gather``: ``n`` batched calls, no indexing, the fastest for
    small nets and for vectorised batches. ``evaluate="chosen"`` runs each sub-policy only on
    the elements that chose it (flattened and indexed), which is cheaper when a sub-policy is
    expensive (e.g. an MPC planner as a sub-policy) or the choice is very unbalanced; it
    requires sub-policies that treat batch elements independently.

    **Log-probabilities** (:meth:`log_prob`): ``of="choice"`` gives
    :math:`\\log c_\\theta(\\text{choice} \\mid s)`, always available; ``of="action"`` gives
    :math:`\\log \\sum_i c_\\theta(i \\mid s)\\, \\pi_i(a \\mid s)` by ``logsumexp``, which needs
    every sub-policy to expose ``get_dist`` (TorchRL's ``ProbabilisticActor`` does); a
    deterministic sub-policy is a Dirac, whose mixture has no density, so it raises a
    ``TypeError``. :meth:`get_dist` returns the choice distribution, so TorchRL's PPO losses
    can treat ``choice`` as the action (``loss.set_keys(action="choice",
    sample_log_prob="choice_log_prob")``). Both are the densities of the sampled mixture; with
    ``mode="argmax"`` the behaviour policy is the deterministic argmax instead.

    Args:
        choice_module (TensorDictModuleBase): reads the observation keys and writes
            ``logits_key`` with a last dimension of ``len(policies)``. Trainable.
        policies (sequence of TensorDictModuleBase): the sub-policies, each writing
            ``action_key``; at least two, e.g. ``[pi_free, pi_safe]``.

    Keyword Args:
        mode (str): ``"argmax"`` (default, the thesis) or ``"sample"``.
        evaluate (str): ``"all"`` (default) or ``"chosen"``, see above.
        freeze_subpolicies (bool): set ``requires_grad=False`` on the sub-policies'
            parameters, so that only the choice module trains (Step III). Default ``True``.
            The parameters are shared, not copied: a sub-policy used elsewhere is frozen there
            too.
        return_log_prob (bool): also write ``log_prob_key``. Default ``False``.
        prefer (int, optional): a policy to choose, in the deterministic (argmax) choice,
            wherever its probability exceeds ``prefer_threshold``, whatever the argmax says:
            with ``prefer=SAFE`` and a threshold below 0.5 the mixture switches to pi_safe
            on weaker evidence, trading return for fewer missed switches. Default ``None``
            (the argmax, the thesis' rule). Sampling (``mode="sample"``) is not affected.
        prefer_threshold (float): in ``(0, 1)``. Default 0.5.
        gated (int, optional): a policy that the deterministic choice takes only where its
            probability exceeds ``gate_threshold``; elsewhere the choice is made among the
            others, their probabilities renormalised without it (``prefer``'s threshold then
            reads those). With more than two sub-policies the argmax can pick pi_free at
            ``c(FREE | s) = 0.4`` while the policies that avoid what it is heading for hold the
            other 0.6: ``gated=FREE`` lets pi_free act only where the choice module is
            confident it may. Default ``None`` (the argmax). Not with ``gated == prefer``;
            sampling is not affected. See :func:`deterministic_choice`.
        gate_threshold (float): in ``(0, 1)``. Default 0.5.
        hold_steps (int): once the deterministic choice picks ``prefer`` (by the argmax or
            the threshold), keep it for this many further steps whatever the choice module
            says. A choice probability near the boundary otherwise alternates between the
            policies step by step, and the alternation of, say, pi_free's throttle and
            pi_safe's brake is neither policy's behaviour. Needs ``prefer``. The steps left
            are state, ``hold_key`` (int64 ``[*B]``), read from the input and written back:
            add :meth:`make_tensordict_primer` to the env, so that the env's specs declare it
            and every reset (partial ones too) zeroes it, as for TorchRL's recurrent modules
            (a missing entry counts as 0). Default 0 (no hold, the thesis' per-step choice).
        logits_key, probs_key, choice_key, action_key, log_prob_key, hold_key (NestedKey):
            the entries' names. Defaults ``"choice_logits"``, ``"choice_probs"``,
            ``"choice"``, ``"action"``, ``"choice_log_prob"``, ``"choice_hold"``.

    Reference: thesis section 4.4.3, equation 4.1 and Figure 4.1.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> choice = TensorDictModule(
        ...     torch.nn.Linear(3, 2), in_keys=["observation"], out_keys=["choice_logits"]
        ... )
        >>> pi_free = TensorDictModule(
        ...     torch.nn.Linear(3, 2), in_keys=["observation"], out_keys=["action"]
        ... )
        >>> pi_safe = TensorDictModule(
        ...     lambda obs: torch.zeros(*obs.shape[:-1], 2),
        ...     in_keys=["observation"], out_keys=["action"],
        ... )
        >>> actor = MixtureActor(choice, [pi_free, pi_safe])
        >>> td = actor(TensorDict({"observation": torch.randn(5, 3)}, [5]))
        >>> td["choice"].shape, td["choice"].dtype, td["choice_probs"].shape, td["action"].shape
        (torch.Size([5]), torch.int64, torch.Size([5, 2]), torch.Size([5, 2]))
        >>> bool((td["action"][td["choice"] == 1] == 0).all())
        True
        >>> actor.log_prob(td).shape
        torch.Size([5])
    """

    def __init__(
        self,
        choice_module: TensorDictModuleBase,
        policies: Sequence[TensorDictModuleBase],
        *,
        mode: str = "argmax",
        evaluate: str = "all",
        freeze_subpolicies: bool = True,
        return_log_prob: bool = False,
        prefer: int | None = None,
        prefer_threshold: float = 0.5,
        gated: int | None = None,
        gate_threshold: float = 0.5,
        hold_steps: int = 0,
        logits_key: NestedKey = "choice_logits",
        probs_key: NestedKey = "choice_probs",
        choice_key: NestedKey = "choice",
        action_key: NestedKey = "action",
        log_prob_key: NestedKey = "choice_log_prob",
        hold_key: NestedKey = "choice_hold",
    ):
        name = type(self).__name__
        if mode not in MODES:
            raise ValueError(f"{name}: mode must be one of {MODES}, got {mode!r}.")
        if evaluate not in EVALUATE:
            raise ValueError(f"{name}: evaluate must be one of {EVALUATE}, got {evaluate!r}.")
        if isinstance(policies, nn.Module) and not isinstance(policies, nn.ModuleList):
            raise ValueError(
                f"{name}: policies must be a sequence of at least 2 TensorDictModules, "
                f"got a single module {type(policies).__name__}."
            )
        policies = list(policies)
        if len(policies) < 2:
            raise ValueError(
                f"{name}: policies must be a sequence of at least 2 TensorDictModules "
                f"(e.g. [pi_free, pi_safe]), got {len(policies)}."
            )
        for i, module in enumerate([choice_module, *policies]):
            if not isinstance(module, TensorDictModuleBase):
                what = "choice_module" if i == 0 else f"policies[{i - 1}]"
                raise TypeError(
                    f"{name}: {what} must be a TensorDictModuleBase, got {type(module).__name__}."
                )
        for flag, value in (
            ("freeze_subpolicies", freeze_subpolicies),
            ("return_log_prob", return_log_prob),
        ):
            if not isinstance(value, bool):
                raise TypeError(f"{name}: {flag} must be a bool, got {value!r}.")
        for what, index in (("prefer", prefer), ("gated", gated)):
            if index is not None and (
                isinstance(index, bool)
                or not isinstance(index, int)
                or not 0 <= index < len(policies)
            ):
                raise ValueError(
                    f"{name}: {what} must be None or a policy index in [0, {len(policies)}), "
                    f"got {index!r}."
                )
        for what, value in (
            ("prefer_threshold", prefer_threshold),
            ("gate_threshold", gate_threshold),
        ):
            if isinstance(value, bool) or not (
                isinstance(value, (int, float)) and 0.0 < value < 1.0
            ):
                raise ValueError(f"{name}: {what} must be a float in (0, 1), got {value!r}.")
        if gated is not None and gated == prefer:
            raise ValueError(
                f"{name}: gated and prefer must be different policies, got {gated} for both."
            )
        if isinstance(hold_steps, bool) or not isinstance(hold_steps, int) or hold_steps < 0:
            raise ValueError(f"{name}: hold_steps must be an int >= 0, got {hold_steps!r}.")
        if hold_steps and prefer is None:
            raise ValueError(
                f"{name}: hold_steps={hold_steps} needs prefer (the policy to hold), got None."
            )
        super().__init__()
        self.hold_steps = hold_steps
        self.hold_key = hold_key
        self.choice_module = choice_module
        self.policies = nn.ModuleList(policies)
        self.prefer = prefer
        self.prefer_threshold = float(prefer_threshold)
        self.gated = gated
        self.gate_threshold = float(gate_threshold)
        self.mode = mode
        self.evaluate = evaluate
        self.return_log_prob = return_log_prob
        self.logits_key = logits_key
        self.probs_key = probs_key
        self.choice_key = choice_key
        self.action_key = action_key
        self.log_prob_key = log_prob_key
        self.in_keys = _unique_keys([choice_module.in_keys, *(p.in_keys for p in policies)])
        out_keys = [logits_key, probs_key, choice_key, action_key]
        if return_log_prob:
            out_keys.append(log_prob_key)
        if hold_steps:
            out_keys.append(hold_key)
        self.out_keys = out_keys
        if freeze_subpolicies:
            self.policies.requires_grad_(False)

    def make_tensordict_primer(self):
        """A :class:`~torchrl.envs.TensorDictPrimer` for ``hold_key``: append it to the env
        the mixture acts in, so that the steps left of a hold carry over from one step to the
        next and start at 0 in every episode (as TorchRL's recurrent modules' primers do)."""
        from torchrl.data import Unbounded
        from torchrl.envs import TensorDictPrimer

        return TensorDictPrimer(
            {self.hold_key: Unbounded(shape=(), dtype=torch.int64)}, default_value=0
        )

    @property
    def num_policies(self) -> int:
        """The number of sub-policies, the size of the choice's categorical."""
        return len(self.policies)

    def choice_logits(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The choice module's logits ``[*B, n]`` for ``tensordict`` (which is not modified)."""
        # A copy, so that intermediate entries of a composite choice module do not leak out.
        logits = self.choice_module(tensordict.copy()).get(self.logits_key)
        batch = tensordict.batch_size
        if logits.shape != (*batch, self.num_policies):
            raise ValueError(
                f"{type(self).__name__}: the choice module must write {self.logits_key!r} of "
                f"shape [*batch, n_policies] = {[*batch, self.num_policies]}, got "
                f"{list(logits.shape)}."
            )
        return logits

    def get_dist(self, tensordict: TensorDictBase) -> Categorical:
        """The choice distribution :math:`c_\\theta(\\cdot \\mid s)` as a torch ``Categorical``."""
        return Categorical(logits=self.choice_logits(tensordict))

    def _hold(self, tensordict: TensorDictBase, choice: torch.Tensor) -> torch.Tensor:
        # steps left of a running hold; a fresh one starts wherever the preferred policy is
        # chosen by the rule itself, and the held steps count down
        left = tensordict.get(self.hold_key, None)
        if left is None:
            left = torch.zeros_like(choice)
        chosen = choice == self.prefer
        held = ~chosen & (left > 0)
        left = torch.where(
            chosen, torch.full_like(choice, self.hold_steps), (left - 1).clamp_min(0)
        )
        tensordict.set(self.hold_key, left)
        return torch.where(held, torch.full_like(choice, self.prefer), choice)

    def _deterministic(self) -> bool:
        return self.mode == "argmax" or exploration_type() in _DETERMINISTIC_TYPES

    def _actions_all(self, tensordict: TensorDictBase, choice: torch.Tensor) -> torch.Tensor:
        actions = [self._action_of(p, tensordict) for p in self.policies]
        first = actions[0]
        if choice.ndim == 0 and all(
            a.shape == first.shape and a.dtype == first.dtype for a in actions
        ):
            # one state (deployment): pick the chosen tensor, no stack and gather (the
            # check keeps stack's error on mismatched actions and its dtype promotion)
            return actions[int(choice)]
        actions = torch.stack(actions)
        # gather needs the index broadcast over the action's trailing dims
        trailing = actions.shape[1 + choice.ndim :]
        index = choice.reshape(1, *choice.shape, *([1] * len(trailing))).expand(
            1, *choice.shape, *trailing
        )
        return actions.gather(0, index).squeeze(0)

    def _actions_chosen(self, tensordict: TensorDictBase, choice: torch.Tensor) -> torch.Tensor:
        if choice.numel() == 1:
            # one state: only the chosen sub-policy runs, on the state as it is (no flattening
            # and indexing, whose tensordict machinery costs more than a small network)
            return self._action_of(self.policies[int(choice)], tensordict)
        batch = tensordict.batch_size
        flat_td = tensordict.reshape(-1)
        flat_choice = choice.reshape(-1)
        out = None
        for i, policy in enumerate(self.policies):
            index = (flat_choice == i).nonzero().squeeze(-1)
            if index.numel() == 0:
                continue
            action = self._action_of(policy, flat_td[index])
            if out is None:
                out = action.new_zeros((flat_choice.numel(), *action.shape[1:]))
            out[index] = action
        return out.reshape(*batch, *out.shape[1:])

    def _action_of(self, policy: TensorDictModuleBase, tensordict: TensorDictBase):
        # Each sub-policy writes into its own shallow copy: their other outputs must not clash.
        action = policy(tensordict.copy()).get(self.action_key, None)
        if action is None:
            raise KeyError(
                f"{type(self).__name__}: a sub-policy ({type(policy).__name__}) did not write "
                f"{self.action_key!r}."
            )
        return action

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the choice entries and the chosen sub-policy's action into ``tensordict``."""
        logits = self.choice_logits(tensordict)
        if self._deterministic():
            # the argmax, with the cost-sensitive rules (prefer's threshold of 0.5 with two
            # policies is the argmax itself)
            choice = deterministic_choice(
                logits,
                prefer=self.prefer,
                prefer_threshold=self.prefer_threshold,
                gated=self.gated,
                gate_threshold=self.gate_threshold,
            )
            if self.hold_steps:
                choice = self._hold(tensordict, choice)
        else:
            choice = Categorical(logits=logits).sample()
        if self.evaluate == "chosen" and tensordict.numel() > 0:
            action = self._actions_chosen(tensordict, choice)
        else:
            action = self._actions_all(tensordict, choice)
        tensordict.set(self.logits_key, logits)
        tensordict.set(self.probs_key, logits.softmax(-1))
        tensordict.set(self.choice_key, choice)
        tensordict.set(self.action_key, action)
        if self.return_log_prob:
            log_c = logits.log_softmax(-1).gather(-1, choice.unsqueeze(-1)).squeeze(-1)
            tensordict.set(self.log_prob_key, log_c)
        return tensordict

    def log_prob(self, tensordict: TensorDictBase, of: str = "choice") -> torch.Tensor:
        """Log-probability ``[*B]`` of the entries in ``tensordict`` under the mixture.

        .. math::

            \\text{of="choice"}: \\log c_\\theta(m \\mid s), \\qquad
            \\text{of="action"}: \\log \\sum_i \\exp\\big(\\log c_\\theta(i \\mid s)
            + \\log \\pi_i(a \\mid s)\\big)

        Args:
            tensordict: the state, with ``choice_key`` (``of="choice"``) or ``action_key``
                (``of="action"``) to evaluate; the logits are recomputed, so gradients reach
                the choice module.
            of (str): ``"choice"`` (default) or ``"action"``.
        """
        if of not in _LOG_PROB_OF:
            raise ValueError(
                f"{type(self).__name__}.log_prob: of must be one of {_LOG_PROB_OF}, got {of!r}."
            )
        log_c = self.choice_logits(tensordict).log_softmax(-1)
        if of == "choice":
            choice = tensordict.get(self.choice_key).long()
            return log_c.gather(-1, choice.unsqueeze(-1)).squeeze(-1)
        action = tensordict.get(self.action_key)
        batch_dims = tensordict.batch_dims
        log_pi = []
        for i, policy in enumerate(self.policies):
            if not hasattr(policy, "get_dist"):
                raise TypeError(
                    f"{type(self).__name__}.log_prob(of='action') needs sub-policies with "
                    f"get_dist (e.g. a ProbabilisticActor); policies[{i}] "
                    f"({type(policy).__name__}) is deterministic, whose mixture has no density."
                )
            lp = policy.get_dist(tensordict.copy()).log_prob(action)
            # a non-Independent distribution returns one log-density per action dimension
            while lp.ndim > batch_dims:
                lp = lp.sum(-1)
            log_pi.append(lp)
        return torch.logsumexp(log_c + torch.stack(log_pi, -1), dim=-1)

    def extra_repr(self) -> str:
        hold = f", hold_steps={self.hold_steps}" if self.hold_steps else ""
        return (
            f"num_policies={self.num_policies}, mode={self.mode!r}, evaluate={self.evaluate!r}"
            f"{hold}"
        )
