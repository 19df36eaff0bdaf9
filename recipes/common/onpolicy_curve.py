"""The learning curve of an on-policy constrained run, its summary, and the files they go to.

Files of a run (``<run_dir>``): ``curve.json`` (one dict per batch: ``batch``, ``steps``,
``return``, ``episode_cost``, ``episodes``, ``cumulative_violations`` and the update's
diagnostics) and ``summary.json`` (:meth:`OnPolicyCurve.summary`), both rewritten
atomically. ``recipes/common/compare.py`` and ``benchmarks/curriculum_results.py`` read them.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from recipes.common.checkpoint import write_text_atomic
from torchrl_safe.objectives import episode_cost_estimate

__all__ = [
    "STEPS_TO_LIMIT_DEFINITION",
    "OnPolicyCurve",
    "scalar_info",
    "steps_to_limit",
    "write_json_atomic",
]

#: what ``steps_to_limit`` in a summary means (written next to the number).
STEPS_TO_LIMIT_DEFINITION = (
    "real env steps collected up to and including the first batch k such that the logged "
    "mean episode cost of batches k, k+1, ..., k+N-1 is <= cost_limit (N = stay_batches); "
    "null if no N consecutive batches satisfy it"
)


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
    """The entries of a diagnostics tensordict as floats (strings stay strings).

    Examples:
        >>> from tensordict import TensorDict
        >>> info = TensorDict({"kl": torch.tensor(0.5)}, [])
        >>> info.set_non_tensor("case", "feasible")  # doctest: +ELLIPSIS
        TensorDict(...)
        >>> scalar_info(info)
        {'kl': 0.5, 'case': 'feasible'}
    """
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
    """``obj`` as JSON to ``path``, atomically (:func:`write_text_atomic`)."""
    return write_text_atomic(path, json.dumps(obj, indent=1, default=float))


def finished_values(data: TensorDictBase, key) -> list[float]:
    """``("next", key)`` at the steps that end an episode, in row-major order, as floats."""
    done = data.get(("next", "done"))
    value = data.get(("next", key))
    done = done.reshape(value.shape) if done.numel() == value.numel() else done.squeeze(-1)
    return value[done].double().tolist()


class OnPolicyCurve:
    """The per-batch curve of an on-policy constrained run, with its evaluations; checkpointable.

    Each collected batch ``[envs, T]`` (:meth:`record`) adds a point: the real env steps so
    far, the mean task return and mean episode cost of the episodes that ended in the batch,
    and the cumulative violations. Everything is read from what the env's transforms wrote,
    nothing is counted here: the returns from ``("next", "episode_reward")`` (``make_env``'s
    ``RewardSum``), the episode costs from ``("next", "episode_cost")`` (a ``RewardSum`` on
    the cost, which carries open episodes across batches), and the violations from the
    :class:`~torchrl_safe.transforms.ViolationCounter`'s ``("next", "total_violations")`` at
    the batch's last step, summed over the envs (a checkpoint restores the counter, so the
    count spans resumes). When no episode ended in a batch, its episode cost is the renewal
    estimate of :func:`~torchrl_safe.objectives.episode_cost_estimate` and its return is
    ``None``. Deterministic evaluations go to :meth:`record_eval`.

    Args:
        cost_limit (float): the limit on the expected episode cost.
        stay_batches (int): N of :func:`steps_to_limit`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([[False, True, False, True]]).unsqueeze(-1)
        >>> batch = TensorDict({"next": {
        ...     "cost": torch.tensor([[1.0, 0.0, 1.0, 1.0]]), "done": done,
        ...     "episode_cost": torch.tensor([[1.0, 1.0, 1.0, 2.0]]),
        ...     "total_violations": torch.tensor([[1, 1, 2, 3]]),
        ...     "episode_reward": torch.tensor([[-1.0, -2.0, -1.0, -3.0]]).unsqueeze(-1)}}, [1, 4])
        >>> curve = OnPolicyCurve(cost_limit=1.0, stay_batches=2)
        >>> point = curve.record(batch, {"kl": 0.01})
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

    def record(self, data: TensorDictBase, extra: dict[str, Any] | None = None) -> dict:
        """Books one collected batch; returns its curve point (also appended to :attr:`curve`).

        Args:
            data: the batch, ``[envs, T]`` with the time last.
            extra: scalars to store with the point (the update's diagnostics).

        Returns:
            dict: ``batch``, ``steps``, ``return`` (``None`` if no episode ended),
            ``episode_cost``, ``episodes``, ``cumulative_violations`` and ``extra``'s entries.
        """
        returns = finished_values(data, "episode_reward")
        costs = finished_values(data, "episode_cost")
        total = data.get(("next", "total_violations"))
        time_dim = data.batch_size[-1] if data.batch_dims else 1
        self.cumulative_violations = float(total.reshape(-1, time_dim)[:, -1].sum())
        self.frames += data.numel()
        self.batches += 1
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
        """The bookkeeping entries of a curve point (not the update's), named for a logger.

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
            "steps_to_limit": self.steps_to_limit(),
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
