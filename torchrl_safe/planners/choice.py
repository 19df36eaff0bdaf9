"""MPC over choice sequences between sub-policies (thesis 4.4.3, Algorithm 3 lines 19-25)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.planners import MPCPlannerBase

from torchrl_safe._utils import check_int
from torchrl_safe.planners.imagination import best_candidate
from torchrl_safe.planners.random_shooting import (
    PLAN_ENTRIES,
    expand_candidates,
    imagine_with_keys,
    pack_plan,
    plan_out_keys,
    set_rollout_keys,
)

__all__ = ["ChoicePlanner", "CHOICE_SEQUENCES", "FIRST_CHOICE_RULES", "one_switch_sequences"]

#: accepted values of ``first_choice``.
FIRST_CHOICE_RULES = ("best", "committed")
#: accepted values of ``sequences``.
CHOICE_SEQUENCES = ("random", "switches")


def one_switch_sequences(policies: int, horizon: int, device=None) -> torch.Tensor:
    """Every choice sequence with at most one switch: ``[P + P (P - 1) (k - 1), k]``.

    First the ``P`` constant sequences (policy ``p`` for all ``k`` steps, in order), then, for
    each switch step ``j = 1 .. k-1`` and each ordered pair ``a != b``, policy ``a`` for the
    first ``j`` steps and ``b`` after.

    Examples:
        >>> one_switch_sequences(2, 3)
        tensor([[0, 0, 0],
                [1, 1, 1],
                [0, 1, 1],
                [1, 0, 0],
                [0, 0, 1],
                [1, 1, 0]])
    """
    steps = torch.arange(horizon, device=device)
    rows = [torch.full((horizon,), p, dtype=torch.int64, device=device) for p in range(policies)]
    for j in range(1, horizon):
        for a in range(policies):
            for b in range(policies):
                if a != b:
                    rows.append(torch.where(steps < j, a, b).to(torch.int64))
    return torch.stack(rows)


class ChoicePlanner(MPCPlannerBase):
    """MPC whose decision is which sub-policy acts: the best of M sampled choice sequences.

    ``num_candidates`` sequences of choices :math:`m^j_{t..t+k-1} \\in \\{0, .., P-1\\}` (for the
    mixture of the thesis, 0 = FREE and 1 = SAFE) are sampled; at each imagined step the action
    is that of the chosen sub-policy on the predicted state, :math:`a^j_{t+i} =
    \\pi_{m^j_{t+i}}(\\hat s^j_{t+i})`. The sequences are ranked by their predicted return
    (with the Step III reward, task reward plus weighted potential field), and the first choice
    of the best one, :math:`m^*_t`, is returned with its action (the chosen sub-policy's action
    at the real state). The first ``P`` candidates are the constant sequences (always FREE,
    always SAFE) when ``include_constant=True``, so that sticking to one sub-policy is always
    among the options.

    The output tensordict gets ``action`` and ``choice`` (int64, shape ``[*B]``), and under
    ``plan_key`` the plan, as :class:`~torchrl_safe.planners.RandomShootingPlanner` writes it
    (``("plan", "actions")``, ``"return"``, ``"min_distance"``, ``"observations"``) plus
    ``("plan", "choices")`` ``[*B, k]``, the best choice sequence. :meth:`plan` returns these
    entries without writing anything.

    Args:
        env (EnvBase): a batch-unlocked env to plan in, usually a transformed
            :class:`~torchrl_safe.envs.LearnedModelEnv`.
        policies (sequence of TensorDictModuleBase): the sub-policies, each writing
            ``action_key``; at least two.
        planning_horizon (int): ``k``.
        num_candidates (int): ``M``, choice sequences per call (at least ``P`` with
            ``include_constant``).

    Keyword Args:
        choice_key (NestedKey): where the first choice is written. Default ``"choice"``.
        include_constant (bool): include the ``P`` constant sequences. Default ``True``.
        sequences (str): how the candidates are drawn. ``"random"`` (default, the thesis):
            each choice uniform and independent of the others. ``"switches"``: every
            sequence with at most one switch first (:func:`one_switch_sequences`: keep one
            policy for ``j`` steps, then the other, for every ``j``), the remaining
            candidates random as above. With two sub-policies and ``k = 10`` that is 20 of
            the ``M`` candidates. Independent choices switch about every other step, so a
            plan such as "SAFE for four steps to get round, then FREE" is rarely among them,
            although it is the plan a detour needs; every such plan is among these. Needs
            ``include_constant`` and ``M >= P + P (P - 1) (k - 1)``.
        deterministic_policies (bool): run the sub-policies under
            ``ExplorationType.DETERMINISTIC`` while planning. Default ``True``.
        first_choice (str): ``"best"`` (default, the thesis): the first choice of the best
            predicted-safe sequence. ``"committed"``: a sequence counts as predicted safe
            only if its first policy's constant sequence (that policy for the whole horizon)
            is predicted safe too, wherever some constant sequence is. The first choice then
            turns to another policy as soon as the current one's own continuation is
            predicted to violate, not at the last step at which a later switch could still
            save it: the labels an imitated choice learns from keep a horizon's slack. Where
            no constant sequence is predicted safe the rule is ``"best"``'s. Needs
            ``include_constant``.
        action_key, reward_key, done_key, distance_key, safety_margin, plan_key: as in
            :class:`~torchrl_safe.planners.RandomShootingPlanner` (``reward_key`` is the
            reward's key in the env's step output, ``("next", "reward")``, as in TorchRL's
            ``CEMPlanner``).

    Non-finite predictions: a choice sequence whose imagined trajectory holds a NaN or
    infinite predicted observation, return or smallest distance (``+inf`` allowed) is never
    chosen; where every sequence of a state is such, :meth:`plan` raises a
    :class:`~torchrl_safe.planners.NonFinitePlanError`.

    Reference: Algorithm 3 (lines 17-25) and section 4.4.3 of the thesis.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_safe.envs import LearnedModelEnv, make_env
        >>> from torchrl_safe.models import DynamicsModel
        >>> real = make_env("reacher", seed=0)
        >>> model = DynamicsModel(8, 2, hidden_sizes=(32,))
        >>> model_env = LearnedModelEnv(model, real, task="reacher")
        >>> free = TensorDictModule(torch.nn.Linear(8, 2), ["observation"], ["action"])
        >>> safe = TensorDictModule(torch.nn.Linear(8, 2), ["observation"], ["action"])
        >>> planner = ChoicePlanner(model_env, [free, safe], planning_horizon=5, num_candidates=64)
        >>> td = planner(real.reset())
        >>> td["choice"].item() in (0, 1), td["action"].shape, td["plan", "choices"].shape
        (True, torch.Size([2]), torch.Size([5]))
        >>> bool(td["plan", "choices"][0] == td["choice"])
        True
    """

    def __init__(
        self,
        env: EnvBase,
        policies: Sequence[TensorDictModuleBase],
        planning_horizon: int,
        num_candidates: int,
        *,
        choice_key: NestedKey = "choice",
        include_constant: bool = True,
        sequences: str = "random",
        deterministic_policies: bool = True,
        first_choice: str = "best",
        action_key: NestedKey = "action",
        reward_key: NestedKey = ("next", "reward"),
        done_key: NestedKey = ("next", "done"),
        distance_key: NestedKey | None = ("next", "constraint_distance"),
        safety_margin: float | None = None,
        plan_key: NestedKey = "plan",
    ):
        super().__init__(env, action_key=action_key)
        policies = list(policies)
        if len(policies) < 2:
            raise ValueError(f"policies must hold at least two sub-policies, got {len(policies)}.")
        self.policies = torch.nn.ModuleList(policies)
        self.planning_horizon = check_int("planning_horizon", planning_horizon, minimum=1)
        self.num_candidates = check_int("num_candidates", num_candidates, minimum=1)
        self.include_constant = bool(include_constant)
        if self.include_constant and self.num_candidates < len(policies):
            raise ValueError(
                f"num_candidates must be >= the {len(policies)} policies when include_constant "
                f"is set, got {num_candidates}."
            )
        self.deterministic_policies = bool(deterministic_policies)
        if first_choice not in FIRST_CHOICE_RULES:
            raise ValueError(
                f"first_choice must be one of {FIRST_CHOICE_RULES}, got {first_choice!r}."
            )
        if first_choice == "committed" and not self.include_constant:
            raise ValueError(
                "first_choice='committed' needs include_constant=True (it reads the constant "
                "sequences' predicted safety)."
            )
        self.first_choice = first_choice
        if sequences not in CHOICE_SEQUENCES:
            raise ValueError(f"sequences must be one of {CHOICE_SEQUENCES}, got {sequences!r}.")
        if sequences == "switches":
            if not self.include_constant:
                raise ValueError(
                    "sequences='switches' starts with the constant sequences: it needs "
                    "include_constant=True."
                )
            p, k = len(policies), self.planning_horizon
            needed = p + p * (p - 1) * (k - 1)
            if self.num_candidates < needed:
                raise ValueError(
                    f"sequences='switches' with {p} policies and planning_horizon={k} needs "
                    f"num_candidates >= {needed} (every sequence with at most one switch), "
                    f"got {num_candidates}."
                )
        self.sequences = sequences
        if sequences == "switches":
            # the set depends on P and k only: built once, not on every planning call
            # (non-persistent, so state dicts stay as they were; moved by .to() with the module)
            switches = one_switch_sequences(len(policies), self.planning_horizon)
            self.register_buffer("_switches", switches, persistent=False)
        self.choice_key = choice_key
        set_rollout_keys(
            self,
            action_key=action_key,
            reward_key=reward_key,
            done_key=done_key,
            distance_key=distance_key,
            safety_margin=safety_margin,
            plan_key=plan_key,
        )
        if first_choice == "committed" and (safety_margin is None or distance_key is None):
            raise ValueError(
                "first_choice='committed' ranks by predicted safety: it needs a safety_margin "
                f"and a distance_key, got safety_margin={safety_margin!r}, "
                f"distance_key={distance_key!r}."
            )
        plan_keys = plan_out_keys(plan_key, (*PLAN_ENTRIES, "choices"))
        self.out_keys = [*self.out_keys, choice_key, *plan_keys]

    def _sample_choices(self, batch: torch.Size, device) -> torch.Tensor:
        p, m, k = len(self.policies), self.num_candidates, self.planning_horizon
        choices = torch.randint(p, (*batch, m, k), device=device)
        if self.sequences == "switches":
            fixed = self._switches.to(device)  # the constants first, as below
            choices[..., : fixed.shape[0], :] = fixed
        elif self.include_constant:
            constant = torch.arange(p, device=device).unsqueeze(-1).expand(p, k)
            choices[..., :p, :] = constant
        return choices

    def _policy_actions(self, state: TensorDictBase) -> torch.Tensor:
        """Every sub-policy's action on ``state``: ``[*batch, P, *action_shape]``."""
        actions = []
        exploration = (
            ExplorationType.DETERMINISTIC if self.deterministic_policies else ExplorationType.RANDOM
        )
        with set_exploration_type(exploration):
            for policy in self.policies:
                sub = state.select(*policy.in_keys, strict=False).clone(False)
                actions.append(policy(sub).get(self.action_key))
        return torch.stack(actions, dim=state.batch_dims)

    def _committed_distance(
        self, choices: torch.Tensor, distance: torch.Tensor, finite: torch.Tensor
    ) -> torch.Tensor:
        """``distance`` for ranking under ``first_choice="committed"``: capped at the margin
        (so ranked unsafe) for the sequences whose first policy's constant sequence is not
        predicted safe, in the states where some constant sequence is."""
        margin = self.safety_margin
        p = len(self.policies)
        constant_safe = (distance[..., :p] > margin) & finite[..., :p]  # [*B, P]
        first_ok = constant_safe.gather(-1, choices[..., 0])  # [*B, M]
        demote = ~first_ok & constant_safe.any(-1, keepdim=True)
        return torch.where(demote, distance.clamp_max(margin), distance)

    def plan(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The best choice sequence from the states of ``tensordict`` (batch ``[*B]``), which
        is not modified: a tensordict ``[*B]`` with the entries listed in the class doc."""
        td = tensordict
        batch = td.batch_size
        action_dims = len(self.action_spec.shape)
        with torch.no_grad():
            choices = self._sample_choices(batch, td.device)
            start = expand_candidates(self.env, td, self.num_candidates)

            def action_fn(t, state):
                options = self._policy_actions(state)  # [*B, M, P, *A]
                index = choices[..., t].reshape(*choices.shape[:-1], 1, *(1,) * action_dims)
                index = index.expand(
                    *options.shape[: -1 - action_dims], 1, *options.shape[-action_dims:]
                )
                return options.gather(-1 - action_dims, index).squeeze(-1 - action_dims)

            imagined = imagine_with_keys(self, start, action_fn)
            returns = imagined.returns()  # [*B, M]
            distance = imagined.min_distance()
            finite = imagined.finite()
            ranked = distance
            if self.first_choice == "committed":
                ranked = self._committed_distance(choices, distance, finite)
            best = best_candidate(
                returns,
                ranked,
                self.safety_margin,
                finite,
                owner=type(self).__name__,
            )
            pick = best.reshape(*batch, 1, 1)
            best_choices = choices.gather(len(batch), pick.expand(*batch, 1, self.planning_horizon))
            return pack_plan(
                best,
                returns,
                distance,
                imagined.actions,
                imagined.observations,
                batch,
                extra={"choices": best_choices.squeeze(len(batch))},
            )

    def planning(self, td: TensorDictBase) -> torch.Tensor:
        """The first action of the best plan (``MPCPlannerBase``'s interface)."""
        return self.plan(td).get("actions").select(td.batch_dims, 0)

    def forward(self, tensordict: TensorDictBase, tensordict_out=None, **kwargs):
        plan = self.plan(tensordict)
        first = tensordict.batch_dims
        action = self.action_spec.project(plan.get("actions").select(first, 0))
        out = tensordict if tensordict_out is None else tensordict_out
        out.set(self.action_key, action)
        out.set(self.choice_key, plan.get("choices").select(first, 0))
        return out.set(self.plan_key, plan)
