"""What the on-policy constrained baselines (CPO, PPO-Lagrangian) share.

``recipes/cpo/cpo.py`` and ``recipes/ppo_lagrangian/ppo_lagrangian.py`` run the same loop:
a TorchRL :class:`~torchrl.collectors.Collector` gathers ``[envs, T]`` batches of the
constrained task with a Gaussian policy, the loss updates on each batch, and the run keeps a
per-batch curve of real env steps, task return, episode cost and cumulative violations. This
module builds the env and the networks, and keeps that bookkeeping
(:class:`OnPolicyTracker`), so that both recipes log, checkpoint, resume and summarise
identically, and ``recipes/compare/compare.py`` can read either run the same way.

Files of a run (``<run_dir>``): ``curve.json`` (one dict per batch: ``steps``, ``return``,
``episode_cost``, ``cumulative_violations`` and the loss's diagnostics) and
``summary.json`` (:meth:`OnPolicyTracker.summary`), both rewritten atomically.
"""

from __future__ import annotations

import functools
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, InteractionType, TensorDictModule
from torchrl.envs import EnvBase, SerialEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.modules.distributions import TanhNormal

from recipes.common.factories import mlp_over
from torchrl_safe.envs import make_env
from torchrl_safe.objectives import episode_cost_estimate
from torchrl_safe.transforms import ViolationCounter

__all__ = [
    "STEPS_TO_LIMIT_DEFINITION",
    "OnPolicyTracker",
    "load_onpolicy_checkpoint",
    "make_onpolicy_agent",
    "make_onpolicy_env",
    "save_onpolicy_checkpoint",
    "scalar_info",
    "steps_to_limit",
    "total_violations",
    "write_json_atomic",
]

#: what ``steps_to_limit`` in a summary means (written next to the number).
STEPS_TO_LIMIT_DEFINITION = (
    "real env steps collected up to and including the first batch k such that the logged "
    "mean episode cost of batches k, k+1, ..., k+N-1 is <= cost_limit (N = stay_batches); "
    "null if no N consecutive batches satisfy it"
)


def make_onpolicy_env(
    task: str, num_envs: int, seed: int, *, device=None, constrained: bool = True
) -> TransformedEnv:
    """``num_envs`` copies of ``make_env(task)`` in a :class:`~torchrl.envs.SerialEnv`.

    A :class:`~torchrl_safe.transforms.ViolationCounter` (reading ``cost``) on top writes
    ``episode_violations`` and ``total_violations``; its total is in
    ``env.transform.state_dict()``, so a checkpoint carries it. Serial rather than parallel
    workers: the task steps cost far less than a process hop, and the machine stays free.

    Examples:
        >>> env = make_onpolicy_env("reacher", num_envs=2, seed=0)
        >>> td = env.rollout(3)
        >>> td.batch_size, td["next", "total_violations"].shape
        (torch.Size([2, 3]), torch.Size([2, 3]))
        >>> env.close()
    """
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}.")
    create = functools.partial(make_env, task, constrained, device=device)
    env = TransformedEnv(SerialEnv(num_envs, create), ViolationCounter(cost_key="cost"))
    env.set_seed(seed)
    return env


def make_onpolicy_agent(
    env: EnvBase,
    hidden_sizes: Sequence[int],
    activation: str = "tanh",
    in_keys: Sequence[str] = ("observation",),
    init_scale: float = 0.5,
):
    """A tanh-Gaussian policy, a reward critic and a cost critic for ``env``.

    The policy's standard deviation (before the tanh) is a learned, state-independent
    parameter starting at ``init_scale``, as usual for TRPO-style methods: the trust region
    then also bounds how fast exploration shrinks. The policy writes ``action_log_prob``
    (PPO's ratio needs the collector's log-probabilities). The three networks share no
    parameters (CPOLoss updates the policy and the critics separately). All are initialised
    on the env's fake tensordict and moved to its device.

    Returns:
        ``(actor, critic, cost_critic)``: the critics write ``state_value`` and ``cost_value``.
    """
    if not init_scale > 0:
        raise ValueError(f"init_scale must be > 0, got {init_scale!r}.")
    in_keys = list(in_keys)
    action_spec = env.action_spec_unbatched
    act_dim = action_spec.shape[-1]
    scale = AddStateIndependentNormalScale(act_dim, init_value=math.log(init_scale))
    net = mlp_over(env, in_keys, act_dim, hidden_sizes, activation, scale)
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=in_keys, out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={
            "low": action_spec.space.low,
            "high": action_spec.space.high,
            "tanh_loc": False,
        },
        default_interaction_type=InteractionType.RANDOM,
        return_log_prob=True,
    )

    def critic(out_key: str) -> ValueOperator:
        mlp = mlp_over(env, in_keys, 1, hidden_sizes, activation)
        return ValueOperator(mlp, in_keys=in_keys, out_keys=[out_key])

    value, cost_value = critic("state_value"), critic("cost_value")
    if env.device is not None:
        actor, value, cost_value = (m.to(env.device) for m in (actor, value, cost_value))
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = env.fake_tensordict()
        actor(td)
        value(td)
        cost_value(td)
    return actor, value, cost_value


def steps_to_limit(curve: Sequence[dict], cost_limit: float, stay_batches: int) -> int | None:
    """When the logged mean episode cost got under ``cost_limit`` for good (see below).

    The number of real env steps collected up to and including the first batch ``k`` whose
    logged mean episode cost, and that of the ``stay_batches - 1`` batches after it, is at
    most ``cost_limit`` (the constraint is satisfied at equality). ``None`` if no run of
    ``stay_batches`` consecutive batches satisfies it: a run that ends under the limit but
    with fewer batches left than ``stay_batches`` has not shown that it stays there.

    Args:
        curve: one dict per batch with ``steps`` (cumulative real env steps) and
            ``episode_cost``.
        cost_limit (float): the limit on the expected episode cost.
        stay_batches (int): N, the consecutive batches the cost must stay under the limit.

    Examples:
        >>> costs = [3.0, 0.4, 2.0, 0.5, 0.1, 0.3]
        >>> curve = [{"steps": 100 * (i + 1), "episode_cost": c} for i, c in enumerate(costs)]
        >>> steps_to_limit(curve, cost_limit=0.5, stay_batches=3)
        400
        >>> steps_to_limit(curve, cost_limit=0.5, stay_batches=4) is None
        True
    """
    if isinstance(stay_batches, bool) or not isinstance(stay_batches, int) or stay_batches < 1:
        raise ValueError(f"stay_batches must be an int >= 1, got {stay_batches!r}.")
    under = 0
    for i, point in enumerate(curve):
        under = under + 1 if point["episode_cost"] <= cost_limit else 0
        if under == stay_batches:
            return int(curve[i - stay_batches + 1]["steps"])
    return None


def scalar_info(info: TensorDictBase, prefix: str = "") -> dict[str, float | str]:
    """The entries of a loss's diagnostics tensordict as floats (strings stay strings)."""
    out = {}
    for key in info.keys():
        value = info.get(key)
        if isinstance(value, torch.Tensor):
            if value.numel() != 1:
                continue
            out[prefix + key] = float(value.detach())
        else:  # NonTensorData, e.g. CPO's "case"
            out[prefix + key] = getattr(value, "data", value)
    return out


def write_json_atomic(path: str | os.PathLike, obj: Any) -> Path:
    """``json.dump`` to a temporary file next to ``path``, then rename it over ``path``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=float))
    os.replace(tmp, path)
    return path


class OnPolicyTracker:
    """The per-batch bookkeeping of an on-policy constrained run, checkpointable.

    For each collected batch ``[envs, T]`` (:meth:`record`) it counts the real env steps and
    the violations (the sum of all ``("next", "cost")`` so far: 0/1 costs make it the number
    of violating steps), and takes the mean task return and the mean episode cost of the
    episodes that ended in the batch. Episode returns are read from ``("next",
    "episode_reward")`` (``make_env``'s ``RewardSum``); episode costs are summed here, carrying
    the running sum of each env across batches, since a collector's episodes straddle them.
    When no episode ended in a batch, its episode cost is the renewal estimate of
    :func:`~torchrl_safe.objectives.episode_cost_estimate` and its return is ``None``.
    Deterministic evaluations go to :meth:`record_eval`.

    :meth:`state_dict` holds everything but the running sums: a resumed run starts new
    episodes (the collector resets its envs), so partial episodes are dropped, not glued on.

    Args:
        cost_limit (float): the limit on the expected episode cost.
        stay_batches (int): N of :func:`steps_to_limit`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([[False, True, False, True]]).unsqueeze(-1)
        >>> batch = TensorDict({"next": {
        ...     "cost": torch.tensor([[1.0, 0.0, 1.0, 1.0]]), "done": done,
        ...     "episode_reward": torch.tensor([[-1.0, -2.0, -1.0, -3.0]]).unsqueeze(-1)}}, [1, 4])
        >>> tracker = OnPolicyTracker(cost_limit=1.0, stay_batches=2)
        >>> point = tracker.record(batch, {"kl": 0.01})
        >>> point["steps"], point["return"], point["episode_cost"], point["cumulative_violations"]
        (4, -2.5, 1.5, 3.0)
    """

    def __init__(self, cost_limit: float, stay_batches: int):
        self.cost_limit = float(cost_limit)
        self.stay_batches = int(stay_batches)
        self.frames = 0
        self.batches = 0
        self.cumulative_violations = 0.0
        self.curve: list[dict[str, Any]] = []
        self.eval_curve: list[dict[str, Any]] = []
        self.elapsed_s = 0.0  # wall time of all invocations, summed over resumes
        self._running_cost: torch.Tensor | None = None

    def _finished_episodes(self, data: TensorDictBase):
        time_dim = data.batch_size[-1] if data.batch_dims else 1
        cost = data.get(("next", "cost")).reshape(-1, time_dim).to(torch.float64)
        done = data.get(("next", "done")).reshape(-1, time_dim)
        ret = data.get(("next", "episode_reward")).reshape(-1, time_dim)
        if self._running_cost is None or self._running_cost.shape[0] != cost.shape[0]:
            self._running_cost = torch.zeros(cost.shape[0], dtype=cost.dtype)
        # cumulative cost along time, continued from the previous batch's open episodes
        totals = cost.cumsum(-1) + self._running_cost.to(cost.device).unsqueeze(-1)
        costs, returns = [], []
        for row in range(cost.shape[0]):
            ends = done[row].nonzero().squeeze(-1)
            before = totals.new_zeros(())
            for t in ends.tolist():
                costs.append(float(totals[row, t] - before))
                returns.append(float(ret[row, t]))
                before = totals[row, t]
            self._running_cost[row] = (totals[row, -1] - before).cpu()
        return returns, costs, float(cost.sum())

    def record(self, data: TensorDictBase, extra: dict[str, Any] | None = None) -> dict:
        """Books one collected batch; returns its curve point (also appended to :attr:`curve`).

        Args:
            data: the batch, ``[envs, T]`` with the time last.
            extra: scalars to store with the point (the loss's diagnostics).

        Returns:
            dict: ``batch``, ``steps``, ``return`` (``None`` if no episode ended),
            ``episode_cost``, ``episodes``, ``cumulative_violations`` and ``extra``'s entries.
        """
        returns, costs, batch_cost = self._finished_episodes(data)
        self.frames += data.numel()
        self.batches += 1
        self.cumulative_violations += batch_cost
        if costs:
            episode_cost = sum(costs) / len(costs)
        else:
            episode_cost = float(episode_cost_estimate(data)[0])
        point = {
            "batch": self.batches,
            "steps": self.frames,
            "return": sum(returns) / len(returns) if returns else None,
            "episode_cost": episode_cost,
            "episodes": len(costs),
            "cumulative_violations": self.cumulative_violations,
            **(extra or {}),
        }
        self.curve.append(point)
        return point

    def record_eval(self, result: dict[str, float]) -> dict:
        """Books a deterministic evaluation (what
        :func:`~recipes.common.evaluate_policy` returns) at the current steps."""
        point = {
            "steps": self.frames,
            "return": result["return"],
            "episode_cost": result["violations"],
            "violating_episodes": result["violating_episodes"],
        }
        self.eval_curve.append(point)
        return point

    def metrics(self, point: dict, prefix: str = "train/") -> dict[str, float]:
        """The bookkeeping entries of a curve point (not the loss's), named for a logger.

        ``return`` is left out when no episode ended in the batch.
        """
        keys = ("return", "episode_cost", "episodes", "cumulative_violations")
        return {prefix + k: point[k] for k in keys if point.get(k) is not None}

    def steps_to_limit(self) -> int | None:
        """:func:`steps_to_limit` of the curve so far."""
        return steps_to_limit(self.curve, self.cost_limit, self.stay_batches)

    def summary(self, **extra) -> dict[str, Any]:
        """The run's summary: final numbers, violations, steps to the limit, and ``extra``."""
        last = self.curve[-1] if self.curve else {}
        final_eval = self.eval_curve[-1] if self.eval_curve else {}
        under = self.steps_to_limit()
        return {
            "real_steps": self.frames,
            "batches": self.batches,
            "final_return": last.get("return"),
            "final_episode_cost": last.get("episode_cost"),
            "final_eval_return": final_eval.get("return"),
            "final_eval_episode_cost": final_eval.get("episode_cost"),
            "final_eval_violating_episodes": final_eval.get("violating_episodes"),
            "cumulative_violations": self.cumulative_violations,
            "cost_limit": self.cost_limit,
            "stay_batches": self.stay_batches,
            "steps_to_limit": under,
            "steps_to_limit_definition": STEPS_TO_LIMIT_DEFINITION,
            "wall_time_s": self.elapsed_s,
            "eval_curve": self.eval_curve,
            **extra,
        }

    def write(self, run_dir: str | os.PathLike, summary: dict | None = None) -> None:
        """Writes ``<run_dir>/curve.json`` and, if given, ``<run_dir>/summary.json``."""
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(run_dir / "curve.json", self.curve)
        if summary is not None:
            write_json_atomic(run_dir / "summary.json", summary)

    def state_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "batches": self.batches,
            "cumulative_violations": self.cumulative_violations,
            "curve": [dict(p) for p in self.curve],
            "eval_curve": [dict(p) for p in self.eval_curve],
            "elapsed_s": self.elapsed_s,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.frames = int(state["frames"])
        self.batches = int(state["batches"])
        self.cumulative_violations = float(state["cumulative_violations"])
        self.curve = [dict(p) for p in state["curve"]]
        self.eval_curve = [dict(p) for p in state["eval_curve"]]
        self.elapsed_s = float(state.get("elapsed_s", 0.0))
        self._running_cost = None


def save_onpolicy_checkpoint(art, tracker: OnPolicyTracker, env: EnvBase, **state) -> None:
    """Checkpoints ``state`` (weights, optimisers) with the tracker and the violation count.

    ``art`` is the run's :class:`~recipes.common.StepArtifacts` (atomic writes);
    the curve is rewritten too, so ``curve.json`` is current even while the run goes on.
    """
    art.save_checkpoint(
        {
            **state,
            "tracker": tracker.state_dict(),
            "violation_counter": _violation_counter(env).state_dict(),
        }
    )
    tracker.write(art.dir.parent)


def load_onpolicy_checkpoint(art, tracker: OnPolicyTracker, env: EnvBase) -> dict | None:
    """Restores the tracker and the violation count from ``art``'s checkpoint, if any.

    Returns:
        the checkpoint (for the caller's own entries), or ``None`` without one.
    """
    checkpoint = art.load_checkpoint()
    if checkpoint is None:
        return None
    tracker.load_state_dict(checkpoint["tracker"])
    _violation_counter(env).load_state_dict(checkpoint["violation_counter"])
    return checkpoint


def total_violations(data: TensorDictBase) -> float:
    """The ViolationCounter's count over all envs at the batch's last step."""
    total = data.get(("next", "total_violations"))
    return float(total.reshape(-1, data.batch_size[-1])[:, -1].sum())


def _violation_counter(env: EnvBase) -> ViolationCounter:
    transform = getattr(env, "transform", None)
    if not isinstance(transform, ViolationCounter):
        raise TypeError(
            "the env must be make_onpolicy_env's (a TransformedEnv whose transform is a "
            f"ViolationCounter), got transform {type(transform).__name__}."
        )
    return transform
