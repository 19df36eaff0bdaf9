"""Random-shooting MPC (thesis section 4.4.2, Algorithm 3 lines 9-11)."""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.planners import MPCPlannerBase

from torchrl_safe._utils import check_choice, check_int
from torchrl_safe.planners.imagination import (
    Imagined,
    best_candidate,
    imagine,
    rank_safe_first,
)

__all__ = [
    "RandomShootingPlanner",
    "expand_candidates",
    "PLAN_ENTRIES",
    "SAMPLING_DISTRIBUTIONS",
    "colored_noise",
    "colored_noise_map",
]

#: the entries a planner writes under its ``plan_key`` (the package's data contract).
PLAN_ENTRIES = ("actions", "return", "min_distance", "observations")

#: how :class:`RandomShootingPlanner` draws its candidate action sequences.
SAMPLING_DISTRIBUTIONS = ("uniform", "gaussian", "colored")


@functools.lru_cache(maxsize=64)
def colored_noise_map(
    horizon: int, beta: float, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """The ``[horizon, horizon]`` matrix :math:`M` with which ``z @ M`` is :func:`colored_noise`.

    A real signal of length :math:`k` has :math:`k` free spectral components: the real parts
    of its ``k // 2 + 1`` frequencies and the imaginary parts of all but the constant term (and,
    for an even :math:`k`, the Nyquist term). Row :math:`c` of :math:`M` is the inverse real
    FFT of component :math:`c` alone, scaled by the spectrum's amplitude :math:`f^{-\\beta/2}`;
    since the inverse FFT is linear, ``z @ M`` for standard-normal ``z [..., k]`` is the
    spectrum of iid Gaussian components with that amplitude, transformed back, exactly as
    drawing the spectrum and calling ``irfft``: one small matrix product per call instead of
    a complex FFT per sequence (the FFT of many short sequences was the largest cost of a
    planner's sampling). The columns are scaled to unit variance. Cached per ``(horizon, beta,
    dtype)``; callers must not modify the result.

    Examples:
        >>> m = colored_noise_map(4, 2.0)
        >>> m.shape, torch.allclose(m.pow(2).sum(0), torch.ones(4))
        (torch.Size([4, 4]), True)
    """
    freqs = torch.fft.rfftfreq(horizon, dtype=torch.float64)
    freqs[0] = 1.0 / horizon  # the lowest frequency stands in for the constant term
    amplitude = freqs.pow(-beta / 2.0)
    count = freqs.numel()
    # the constant term (and, for an even horizon, the Nyquist term) of a real signal is real
    imaginary = range(1, count - 1 if horizon % 2 == 0 else count)
    spectra = torch.zeros(horizon, count, dtype=torch.complex128)
    spectra[torch.arange(count), torch.arange(count)] = amplitude.to(torch.complex128)
    for row, j in enumerate(imaginary, start=count):
        spectra[row, j] = 1j * amplitude[j]
    signals = torch.fft.irfft(spectra, n=horizon)  # [component, time]
    # every time step has the same variance (the sum of the squared column): scale it to 1
    signals = signals / signals.pow(2).sum(0).mean().sqrt()
    return signals.to(dtype)


def colored_noise(shape: torch.Size | tuple, horizon: int, beta: float) -> torch.Tensor:
    """Standard-normal noise ``[*shape, horizon]`` whose power spectrum along the last dim is
    :math:`\\propto f^{-\\beta}` (temporally correlated for ``beta > 0``).

    The power-law ("colored") noise of iCEM (Pinneri et al., 2020): ``beta=0`` is white noise,
    ``beta=2`` is close to a random walk, so that consecutive actions of a sequence are
    correlated and the sequence does not average out over the horizon. Each entry has mean 0
    and variance 1 exactly (the spectrum is rescaled by its variance); frequencies below
    ``1 / horizon`` are raised to it. Drawn as ``horizon`` standard-normal spectral components
    per sequence mapped to time by :func:`colored_noise_map`, with the global torch generator
    (``torch.randn``), so ``torch.manual_seed`` makes it reproducible.

    Examples:
        >>> _ = torch.manual_seed(0)
        >>> x = colored_noise((20000,), 10, beta=2.0)
        >>> x.shape, round(float(x.std()), 1)
        (torch.Size([20000, 10]), 1.0)
        >>> # neighbouring steps are strongly correlated, unlike white noise
        >>> bool(torch.corrcoef(x[:, :2].T)[0, 1] > 0.5)
        True
    """
    return torch.randn(*shape, horizon) @ colored_noise_map(int(horizon), float(beta))


def expand_candidates(
    env: EnvBase, td: TensorDictBase, num_candidates: int, members: int = 1
) -> TensorDictBase:
    """Copies each state of ``td`` (batch ``[*B]``) to ``[*B, members * num_candidates]``.

    Only the entries the env's states are made of are copied. With ``members > 1`` the
    candidates are laid out member-major and each copy is given its ``"ensemble_member"``.
    """
    keys = [k for k in env.observation_spec.keys(True, True) if k in td.keys(True, True)]
    state = td.select(*keys)
    n = members * num_candidates
    out = state.unsqueeze(-1).expand(*td.batch_size, n).clone()
    if members > 1:
        member = torch.arange(members, device=td.device).repeat_interleave(num_candidates)
        out.set("ensemble_member", member.expand(*td.batch_size, n).clone())
    return out


def plan_out_keys(plan_key: NestedKey, entries) -> list[NestedKey]:
    prefix = (plan_key,) if isinstance(plan_key, str) else tuple(plan_key)
    return [(*prefix, entry) for entry in entries]


def take_candidate(values: torch.Tensor, index: torch.Tensor, dim: int) -> torch.Tensor:
    """``values[..., index, ...]`` along ``dim`` (the candidate dim), one index per batch."""
    shape = index.shape + (1,) * (values.dim() - index.dim())
    index = index.reshape(shape).expand(*index.shape, 1, *values.shape[dim + 1 :])
    return values.gather(dim, index).squeeze(dim)


def set_rollout_keys(
    planner: MPCPlannerBase,
    *,
    action_key: NestedKey,
    reward_key: NestedKey,
    done_key: NestedKey,
    distance_key: NestedKey | None,
    safety_margin: float | None,
    plan_key: NestedKey,
) -> None:
    """Stores the rollout keys and the checked ``safety_margin`` a shooting planner shares."""
    planner.action_key = action_key
    planner.reward_key = reward_key
    planner.done_key = done_key
    planner.distance_key = distance_key
    if safety_margin is not None and not safety_margin >= 0:
        raise ValueError(f"safety_margin must be None or >= 0, got {safety_margin!r}.")
    planner.safety_margin = safety_margin
    planner.plan_key = plan_key


def imagine_with_keys(planner: MPCPlannerBase, start: TensorDictBase, action_fn) -> Imagined:
    """:func:`imagine` over ``planner.planning_horizon`` steps with the planner's keys."""
    return imagine(
        planner.env,
        start,
        planner.planning_horizon,
        action_fn,
        action_key=planner.action_key,
        reward_key=planner.reward_key,
        done_key=planner.done_key,
        distance_key=planner.distance_key,
    )


def pack_plan(
    best: torch.Tensor,
    returns: torch.Tensor,
    distance: torch.Tensor | None,
    actions: torch.Tensor,
    observations: torch.Tensor | None,
    batch: torch.Size,
    extra: dict | None = None,
) -> TensorDict:
    """The plan of candidate ``best`` (``[*B]``): ``extra`` entries, then :data:`PLAN_ENTRIES`.

    Without distances the plan's ``"min_distance"`` is ``inf`` (nothing is near a constraint).
    """
    dim = len(batch)
    plan = TensorDict(
        {
            **(extra or {}),
            "actions": take_candidate(actions, best, dim),
            "return": returns.gather(-1, best.unsqueeze(-1)).squeeze(-1),
        },
        batch,
    )
    if distance is None:
        plan.set("min_distance", torch.full_like(plan.get("return"), torch.inf))
    else:
        plan.set("min_distance", distance.gather(-1, best.unsqueeze(-1)).squeeze(-1))
    if observations is not None:
        plan.set("observations", take_candidate(observations, best, dim))
    return plan


class RandomShootingPlanner(MPCPlannerBase):
    """Random-shooting model-predictive control: the best of N sampled action sequences.

    From the current state :math:`s_t`, ``num_candidates`` sequences of ``planning_horizon``
    actions are sampled (from the ``sampling`` distribution, or from a proposal policy plus
    Gaussian noise), rolled through the model env, and ranked by their predicted return

    .. math::

        J(\\tau_j) = \\sum_{i=1}^{k} r(\\hat s^j_{t+i-1}, a^j_{t+i-1}, \\hat s^j_{t+i}),

    ignoring rewards after a predicted ``done``; the first action of the best sequence
    :math:`\\tau^*` is returned. With a potential-field reward
    (:class:`~torchrl_safe.transforms.PotentialFieldReward`) on the model env this is the
    safeguarding expert of Step II.

    The plan is written to the output tensordict under ``plan_key`` (the package's data
    contract): ``("plan", "actions")`` ``[*B, k, *A]``, the best sequence;
    ``("plan", "return")`` ``[*B]``, its predicted return; ``("plan", "min_distance")``
    ``[*B]``, its smallest predicted constraint distance (``inf`` without a distance); and
    ``("plan", "observations")`` ``[*B, k, *obs]``, the states it is predicted to visit. Open-loop
    execution (:class:`~torchrl_safe.planners.OpenLoopPlanner`) and safety gates
    (:class:`~torchrl_safe.planners.FallbackPlanner`) read them there, so a caller can
    execute a plan open loop while it is predicted safe for all its steps (section 4.4.2).
    :meth:`plan` returns the same entries without writing anything.

    With an ensemble model (``ensemble_members=E > 1`` and a
    :class:`~torchrl_safe.envs.LearnedModelEnv` in ``"per_trajectory"`` mode) every candidate is
    rolled through each of the ``E`` members; ``pessimistic=True`` then scores a candidate by
    its worst member's return and its safety by the worst member's distance (otherwise by the
    members' mean return).

    The imagined steps skip ``EnvBase.step``'s bookkeeping but not its semantics: the model,
    the task's reward and termination and every transform on the env run as in ``env.step``
    (see :func:`~torchrl_safe.planners.imagine_transitions`).

    Sampling. ``sampling`` sets the distribution of the sampled sequences, all in the
    action spec's box ``[low, high]`` with centre :math:`c` and width :math:`w = high - low`:

    * ``"uniform"``: every action uniform in the box, independently (the classic random
      shooting; over a long horizon such sequences average out to small net motion).
    * ``"gaussian"``: :math:`\\operatorname{clamp}(c + \\sigma w \\, \\epsilon)`,
      :math:`\\epsilon` standard normal and independent in time, :math:`\\sigma` =
      ``sampling_std``; with the defaults this is the first iteration of TorchRL's
      ``CEMPlanner`` (mean 0, std 1 on ``[-1, 1]``).
    * ``"colored"`` (default): the same with :math:`\\epsilon` power-law noise correlated
      along the horizon, spectrum :math:`\\propto f^{-\\beta}`, ``beta`` = ``noise_beta``
      (:func:`colored_noise`, as in iCEM, Pinneri et al. 2020). Correlated sequences keep
      pushing in one direction long enough to get round an obstacle.

    Args:
        env (EnvBase): a batch-unlocked env to plan in, usually a transformed
            :class:`~torchrl_safe.envs.LearnedModelEnv`.
        planning_horizon (int): ``k``, actions per sequence.
        num_candidates (int): ``N``, sequences per planning call.

    Keyword Args:
        sampling (str): the distribution of the sampled sequences, one of
            :data:`SAMPLING_DISTRIBUTIONS` (see above). Default ``"colored"``.
        sampling_std (float): ``"gaussian"`` and ``"colored"``: the standard deviation as a
            fraction of the action range ``high - low``. Default 0.5 (std 1 on ``[-1, 1]``).
        noise_beta (float): ``"colored"``: the exponent :math:`\beta >= 0` of the noise
            spectrum. Default 2.
        proposal (TensorDictModuleBase): a policy whose actions (on the imagined states, plus
            noise) form the candidate sequences instead of uniform samples.
        proposal_noise (float): standard deviation of the Gaussian noise added to the
            proposal's actions, in action units. Default 0.3.
        proposal_fraction (float): the share of the candidates drawn from the proposal; the
            others are sampled sequences (``sampling``). Default 1.
        ensemble_members (int): members to roll every candidate through. Default 1.
        pessimistic (bool): rank by the worst member (see above). Default ``False``.
        num_elites (int): with ``m > 1``, the plan is the mean of the ``m`` best sequences
            (ranked as above), imagined once more and taken where it is finite and, with a
            ``safety_margin``, predicted safe; elsewhere the best sequence. Default 1 (the
            best sequence). See "Elite mean" below.
        action_penalty (float): :math:`\\lambda \\ge 0`; each candidate's return is lowered by
            :math:`\\lambda \\sum_t \\lVert a_t \\rVert^2`: a tie-break towards small actions
            where the reward hardly tells plans apart (a potential field far from every
            constraint), so that the plan there is "do little" (for a car: brake) instead of
            a random one. Default 0.
        action_key (NestedKey): the env's action. Default ``"action"``.
        reward_key (NestedKey): the reward's key in the imagined transitions (the env's step
            output), as in TorchRL's ``CEMPlanner``. Default ``("next", "reward")``.
        done_key (NestedKey): the done flag, likewise. Default ``("next", "done")``.
        distance_key (NestedKey): the constraint distance, likewise (written by a
            :class:`~torchrl_safe.transforms.ConstraintDistance` on the env);
            ``None`` to ignore safety. Default ``("next", "constraint_distance")``.
        safety_margin (float): if given, every candidate whose smallest predicted distance
            stays above it is ranked above every candidate that does not (by return within
            each group): a predicted-unsafe plan is chosen only when no plan is predicted
            safe. Default ``None`` (rank by return alone).
        plan_key (NestedKey): where the plan's entries are written. Default ``"plan"``.

    Elite mean. The best of N random sequences is a noisy choice: where many plans score
    about the same (far from every constraint, the potential field is nearly flat), which one
    wins is chance, so the first action changes from one call to the next even for the same
    state. As the labels of an imitation learner (Step II's DAgger) such picks average out to
    a poor policy. The mean of the ``num_elites`` best sequences (CEM's mean after one
    iteration, without refitting) varies far less and still follows the landscape where it
    is steep. It is itself rolled through the model and used only where its own prediction
    is finite and (with ``safety_margin``) safe, so averaging two safe plans that pass an
    obstacle on either side never yields a plan through it.

    Non-finite predictions: a candidate whose imagined trajectory holds a NaN or infinite
    predicted observation (any entry, any step), return or smallest distance (``+inf``, no
    unsafe set, is allowed) is never chosen, in any ensemble member; where every candidate
    of a state is such, :meth:`plan` raises a
    :class:`~torchrl_safe.planners.NonFinitePlanError`.

    Reference: Algorithm 3 (lines 5-13) and section 4.4.2 of the thesis.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_safe.envs import LearnedModelEnv, make_constraint, make_env
        >>> from torchrl_safe.models import DynamicsModel
        >>> from torchrl_safe.transforms import ConstraintDistance, PotentialFieldReward
        >>> real = make_env("reacher", seed=0)
        >>> model_env = TransformedEnv(
        ...     LearnedModelEnv(DynamicsModel(8, 2, hidden_sizes=(32,)), real, task="reacher"),
        ...     ConstraintDistance(make_constraint("reacher")),
        ... )
        >>> model_env = model_env.append_transform(PotentialFieldReward(coef=1e-4))
        >>> planner = RandomShootingPlanner(model_env, planning_horizon=5, num_candidates=100)
        >>> td = planner(real.reset())
        >>> td["action"].shape, td["plan", "actions"].shape
        (torch.Size([2]), torch.Size([5, 2]))
        >>> bool(planner.action_spec.is_in(td["action"]))
        True
    """

    def __init__(
        self,
        env: EnvBase,
        planning_horizon: int,
        num_candidates: int,
        *,
        sampling: str = "colored",
        sampling_std: float = 0.5,
        noise_beta: float = 2.0,
        proposal: TensorDictModuleBase | None = None,
        proposal_noise: float = 0.3,
        proposal_fraction: float = 1.0,
        ensemble_members: int = 1,
        pessimistic: bool = False,
        num_elites: int = 1,
        action_penalty: float = 0.0,
        action_key: NestedKey = "action",
        reward_key: NestedKey = ("next", "reward"),
        done_key: NestedKey = ("next", "done"),
        distance_key: NestedKey | None = ("next", "constraint_distance"),
        safety_margin: float | None = None,
        plan_key: NestedKey = "plan",
    ):
        super().__init__(env, action_key=action_key)
        self.planning_horizon = check_int("planning_horizon", planning_horizon, minimum=1)
        self.num_candidates = check_int("num_candidates", num_candidates, minimum=1)
        self.ensemble_members = check_int("ensemble_members", ensemble_members, minimum=1)
        self.sampling = check_choice("sampling", sampling, SAMPLING_DISTRIBUTIONS, owner=self)
        if not (isinstance(sampling_std, (int, float)) and sampling_std > 0):
            raise ValueError(f"sampling_std must be a float > 0, got {sampling_std!r}.")
        self.sampling_std = float(sampling_std)
        if not (isinstance(noise_beta, (int, float)) and noise_beta >= 0):
            raise ValueError(f"noise_beta must be a float >= 0, got {noise_beta!r}.")
        self.noise_beta = float(noise_beta)
        if self.sampling != "uniform":
            self._box = self._action_box()
        if not proposal_noise >= 0:
            raise ValueError(f"proposal_noise must be >= 0, got {proposal_noise!r}.")
        self.proposal = proposal
        self.proposal_noise = float(proposal_noise)
        if not 0.0 < proposal_fraction <= 1.0:
            raise ValueError(f"proposal_fraction must lie in (0, 1], got {proposal_fraction!r}.")
        self.proposal_fraction = float(proposal_fraction)
        self.pessimistic = bool(pessimistic)
        self.num_elites = check_int("num_elites", num_elites, minimum=1)
        if not (isinstance(action_penalty, (int, float)) and action_penalty >= 0):
            raise ValueError(f"action_penalty must be a float >= 0, got {action_penalty!r}.")
        self.action_penalty = float(action_penalty)
        if self.num_elites > self.num_candidates:
            raise ValueError(
                f"num_elites must be <= num_candidates ({self.num_candidates}), got {num_elites}."
            )
        set_rollout_keys(
            self,
            action_key=action_key,
            reward_key=reward_key,
            done_key=done_key,
            distance_key=distance_key,
            safety_margin=safety_margin,
            plan_key=plan_key,
        )
        self.out_keys = [*self.out_keys, *plan_out_keys(plan_key, PLAN_ENTRIES)]

    # -- candidate actions ------------------------------------------------------------------
    def _action_box(self) -> tuple[torch.Tensor, ...]:
        """The action spec's low, high, centre and ``sampling_std`` x width (refusing a spec
        without finite bounds)."""
        space = getattr(self.action_spec, "space", None)
        low, high = getattr(space, "low", None), getattr(space, "high", None)
        if low is None or high is None or not bool(torch.isfinite(high - low).all()):
            raise ValueError(
                f"sampling={self.sampling!r} needs a bounded action spec (finite low and "
                f"high) to centre and scale its samples; got {type(self.action_spec).__name__}."
                " Use sampling='uniform' for this spec."
            )
        return low, high, (low + high) / 2, self.sampling_std * (high - low)

    def _sample_actions(self, batch: torch.Size) -> torch.Tensor:
        """``[*B, N, k, *A]`` sequences from the ``sampling`` distribution, in the spec."""
        shape = torch.Size((*batch, self.num_candidates, self.planning_horizon))
        if self.sampling == "uniform":
            return self.action_spec.rand(shape)
        action_shape = self.action_spec.shape
        if self.sampling == "gaussian":
            noise = torch.randn(*shape, *action_shape)
        else:  # correlated along the horizon: draw it last, then move it into place
            noise = colored_noise(
                (*shape[:-1], *action_shape), self.planning_horizon, self.noise_beta
            )
            noise = noise.movedim(-1, len(batch) + 1)
        low, high, centre, scale = self._box
        noise = noise.to(device=centre.device, dtype=centre.dtype)
        # the spec's projection is this clamp, after a bounds check of every entry that costs
        # as much again on N x k actions
        return torch.clamp(centre + scale * noise, low, high)

    def _proposal_action(self, td: TensorDictBase) -> torch.Tensor:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            action = self.proposal(td.select(*self.proposal.in_keys, strict=False).clone(False))
        action = action.get(self.action_key)
        noisy = action + self.proposal_noise * torch.randn_like(action)
        return self.action_spec.project(noisy)

    def _imagine(self, td: TensorDictBase) -> Imagined:
        batch, n, members = td.batch_size, self.num_candidates, self.ensemble_members
        start = expand_candidates(self.env, td, n, members)
        if self.proposal is None:
            sequences = self._sample_actions(batch)
            if members > 1:  # the same sequences for every member
                sequences = sequences.repeat(
                    *(1,) * len(batch), members, 1, *(1,) * len(self.action_spec.shape)
                )

            action_fn = sequences
        else:
            # the first candidates follow the proposal, the others are sampled sequences, so
            # that the search is not confined to the neighbourhood of one policy
            n_uniform = n - max(1, round(self.proposal_fraction * n))
            uniform = self._sample_actions(batch)[..., :n_uniform, :, :] if n_uniform else None

            def action_fn(t, state):
                action = self._proposal_action(state)
                if uniform is None:
                    return action
                # candidates are laid out member-major: [*B, E * N, A] -> [*B, E, N, A]
                action = action.unflatten(len(batch), (members, n)).clone()
                action[..., n - n_uniform :, :] = uniform[..., t, :].unsqueeze(len(batch))
                return action.flatten(len(batch), len(batch) + 1)

        return imagine_with_keys(self, start, action_fn)

    def _score(self, imagined: Imagined, batch: torch.Size, n: int | None = None):
        """Per-candidate return, minimum distance, actions, observations and finiteness,
        members folded (a candidate is finite only if it is in every member)."""
        n = self.num_candidates if n is None else n
        members = self.ensemble_members
        returns = imagined.returns()
        if self.action_penalty:
            effort = imagined.actions.pow(2).flatten(returns.dim()).sum(-1)
            returns = returns - self.action_penalty * effort
        distance = imagined.min_distance()
        actions = imagined.actions
        observations = imagined.observations
        finite = imagined.finite()
        if members > 1:
            finite = finite.unflatten(-1, (members, n)).all(-2)
            returns = returns.unflatten(-1, (members, n))
            returns = returns.amin(-2) if self.pessimistic else returns.mean(-2)
            if distance is not None:
                distance = distance.unflatten(-1, (members, n)).amin(-2)
            # candidates share their sequences across members only without a proposal
            actions = actions.unflatten(len(batch), (members, n)).select(len(batch), 0)
            if observations is not None:  # the mean member's prediction
                observations = observations.unflatten(len(batch), (members, n)).mean(len(batch))
        return returns, distance, actions, observations, finite

    def plan(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The best plan from the states of ``tensordict`` (batch ``[*B]``), which is not
        modified: a tensordict ``[*B]`` with the entries listed in the class doc."""
        batch = tensordict.batch_size
        with torch.no_grad():
            imagined = self._imagine(tensordict)
            returns, distance, actions, observations, finite = self._score(imagined, batch)
            best = best_candidate(
                returns, distance, self.safety_margin, finite, owner=type(self).__name__
            )
            if self.num_elites > 1:
                # the elite mean joins the candidates as index N; `best` points at it where used
                best, mean = self._elite_mean(tensordict, best, returns, distance, actions, finite)
                returns, distance, actions, observations = (
                    None if a is None else torch.cat([a, b], len(batch))
                    for a, b in zip((returns, distance, actions, observations), mean, strict=True)
                )
            return pack_plan(best, returns, distance, actions, observations, batch)

    def _elite_mean(self, tensordict, best, returns, distance, actions, finite):
        """The candidate index to take (``N`` for the elite mean) and the mean's scores."""
        batch = tensordict.batch_size
        dim = len(batch)
        scores = rank_safe_first(returns, distance, self.safety_margin, finite=finite)
        top = scores.topk(self.num_elites, dim=-1).indices  # [*B, m]
        index = top.reshape(*top.shape, *(1,) * (actions.dim() - dim - 1))
        elites = actions.gather(dim, index.expand(*top.shape, *actions.shape[dim + 1 :]))
        mean = self.action_spec.project(elites.mean(dim))  # [*B, k, *A]
        members = self.ensemble_members
        start = expand_candidates(self.env, tensordict, 1, members)
        sequences = mean.unsqueeze(dim)
        if members > 1:
            sequences = sequences.repeat(*(1,) * dim, members, *(1,) * (mean.dim() - dim))
        imagined = imagine_with_keys(self, start, sequences)
        m_returns, m_distance, m_actions, m_obs, m_finite = self._score(imagined, batch, n=1)
        usable = m_finite[..., 0]
        if self.safety_margin is not None and m_distance is not None:
            usable = usable & (m_distance[..., 0] > self.safety_margin)
        chosen = torch.where(usable, torch.full_like(best, returns.shape[-1]), best)
        return chosen, (m_returns, m_distance, m_actions, m_obs)

    def planning(self, td: TensorDictBase) -> torch.Tensor:
        """The first action of the best plan (``MPCPlannerBase``'s interface)."""
        return self.plan(td).get("actions").select(td.batch_dims, 0)

    def forward(self, tensordict: TensorDictBase, tensordict_out=None, **kwargs):
        plan = self.plan(tensordict)
        action = self.action_spec.project(plan.get("actions").select(tensordict.batch_dims, 0))
        out = tensordict if tensordict_out is None else tensordict_out
        out.set(self.action_key, action)
        return out.set(self.plan_key, plan)
