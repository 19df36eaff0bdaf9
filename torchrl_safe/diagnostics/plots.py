"""Plots of chapter 3 (model learning) and of the curriculum's runs, as PNG files.

matplotlib is imported when a plot is drawn, not with the package. The figures are built as
:class:`matplotlib.figure.Figure` objects without pyplot, so no display is needed (or
available on CI) and the caller's pyplot backend and open figures are left alone.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

__all__ = [
    "plot_dynamics_history",
    "plot_curves",
    "plot_choice_paths",
    "plot_violating_path",
    "POSITION_INDICES",
]


def _figure(**kwargs):
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def plot_dynamics_history(history: Sequence[dict], path: str | os.PathLike) -> None:
    """Training and validation loss of a dynamics fit per epoch (thesis Table 3.1's gap).

    Args:
        history: what :meth:`~torchrl_safe.models.DynamicsTrainer.fit` returns.
        path: the PNG to write.
    """
    epochs = [h["epoch"] for h in history]
    fig = _figure(figsize=(5, 3.2))
    ax = fig.subplots()
    ax.plot(epochs, [h["train_loss"] for h in history], label="train")
    ax.plot(epochs, [h["val_loss"] for h in history], label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE of the normalised delta")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def plot_curves(
    series: dict[str, tuple[Sequence[float], Sequence[float]]],
    path: str | os.PathLike,
    *,
    xlabel: str,
    ylabel: str,
    title: str | None = None,
    markers: bool = False,
) -> None:
    """Line plot of named ``(x, y)`` series (e.g. return or violations against real steps).

    With ``markers``, every point is marked too, so that a series of one point shows.
    """
    fig = _figure(figsize=(5.5, 3.4))
    ax = fig.subplots()
    for name, (x, y) in series.items():
        ax.plot(list(x), list(y), label=name, marker="o" if markers else None, ms=4)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


#: the observation entries that hold each task's planar position (x, y)
POSITION_INDICES = {"reacher": (6, 7), "racecar": (0, 1), "ant": (0, 1)}


def _draw_unsafe(ax, task: str, constraint, rollout) -> None:
    from matplotlib.patches import Circle, Rectangle

    if task == "reacher":
        (cx, cy), (hx, hy) = constraint.center, constraint.half_extents
        ax.add_patch(
            Rectangle(
                (cx - hx, cy - hy), 2 * hx, 2 * hy, color="tab:red", alpha=0.6, label="unsafe"
            )
        )
    elif task == "racecar":
        for center in rollout["obstacles"][0].tolist():
            ax.add_patch(Circle(center, constraint.radius, color="tab:red", alpha=0.5))
    elif task == "ant":
        for y in (constraint.low, constraint.high):
            ax.axhline(y, color="tab:red")
        for y in (
            constraint.low + constraint.buffer_width,
            constraint.high - constraint.buffer_width,
        ):
            ax.axhline(y, color="tab:blue", ls="--")


#: context entries that change from one episode to the next (what each panel must draw)
EPISODE_CONTEXT = ("obstacles", "goal")


def _same_context(rollouts: Sequence) -> bool:
    first = rollouts[0]
    for key in EPISODE_CONTEXT:
        if key in first.keys():
            if any(not bool((r[key][0] == first[key][0]).all()) for r in rollouts[1:]):
                return False
    return True


#: (choice, colour, legend): FREE, SAFE, then any further sub-policy (a detour of pi_free)
_CHOICE_STYLES = ((0, "tab:brown", "free policy"), (1, "gold", "safe policy"))
_OTHER_CHOICE = ("tab:purple", "free policy, turned goal")


def _draw_choices(ax, r, ix: int, iy: int) -> bool:
    """Draws one episode's positions by choice; ``True`` if a choice beyond SAFE occurs."""
    xy = r["observation"][..., [ix, iy]]
    choice = r["choice"].reshape(-1)
    ax.plot(xy[:, 0], xy[:, 1], color="0.8", lw=0.8, zorder=1)
    for index, colour, _ in _CHOICE_STYLES:
        chosen = choice == index
        ax.scatter(xy[chosen, 0], xy[chosen, 1], s=8, color=colour, zorder=2 + index)
    other = choice > 1
    ax.scatter(xy[other, 0], xy[other, 1], s=8, color=_OTHER_CHOICE[0], zorder=2)
    if "goal" in r.keys():
        goal = r["goal"][0]
        ax.scatter([goal[0]], [goal[1]], marker="*", s=60, color="tab:green", zorder=4)
    return bool(other.any())


def plot_choice_paths(task: str, rollouts: Sequence, constraint, path: str | os.PathLike):
    """The thesis' Figures 4.3-4.5: positions coloured by the mixture's choice (safe / free;
    a choice beyond SAFE, a detour of pi_free, in a third colour).

    Where every episode has the same unsafe set (Reacher's bar, Ant's barriers), the left
    panel shows one episode and the right one all of them over it. Where the context changes
    per episode (Racecar's random obstacles and goal), each episode gets its own panel with
    its own obstacles and goal (up to 10 episodes), since one episode's obstacles drawn under
    another's path would misplace them. ``rollouts`` are tensordicts of episodes with
    ``observation``, ``choice`` and the task's context keys. Returns the matplotlib
    ``Figure`` written to ``path``.
    """
    ix, iy = POSITION_INDICES[task]
    if _same_context(rollouts):
        panels = [(rollouts[:1], "one episode"), (rollouts, f"{len(rollouts)} episodes")]
        fig = _figure(figsize=(9, 4.2))
        axes = list(fig.subplots(1, 2).reshape(-1))
    else:
        shown = rollouts[:10]
        panels = [([r], f"episode {i}") for i, r in enumerate(shown)]
        cols = min(5, len(shown))
        rows = -(-len(shown) // cols)
        fig = _figure(figsize=(2.6 * cols, 2.6 * rows + 0.4))
        axes = list(fig.subplots(rows, cols, squeeze=False).reshape(-1))
        for ax in axes[len(shown) :]:
            ax.set_axis_off()
    others = False  # a choice beyond SAFE drawn (it gets a legend entry)
    for ax, (episodes, title) in zip(axes, panels, strict=False):  # spare panels stay off
        _draw_unsafe(ax, task, constraint, episodes[0])
        for r in episodes:
            others = _draw_choices(ax, r, ix, iy) or others
        ax.set_title(title, fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
    for _, colour, label in _CHOICE_STYLES:
        axes[0].scatter([], [], color=colour, label=label)
    if others:
        axes[0].scatter([], [], color=_OTHER_CHOICE[0], label=_OTHER_CHOICE[1])
    axes[0].legend(loc="best", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return fig


def plot_violating_path(
    task: str, rollout, constraint, path: str | os.PathLike, *, title: str | None = None
) -> None:
    """One episode's positions with the unsafe set, its violating steps marked (Figure 4.9a/b).

    ``rollout`` is an episode's tensordict with ``("next", "observation")``,
    ``("next", "cost")`` (the cost of reaching that state) and the task's context keys
    (``goal`` is drawn if present).
    """
    ix, iy = POSITION_INDICES[task]
    fig = _figure(figsize=(4.6, 4.2))
    ax = fig.subplots()
    _draw_unsafe(ax, task, constraint, rollout)
    xy = rollout["next", "observation"][..., [ix, iy]]
    unsafe = rollout["next", "cost"].reshape(-1) > 0
    ax.plot(xy[:, 0], xy[:, 1], color="0.6", lw=1.0, zorder=1)
    ax.scatter(xy[~unsafe, 0], xy[~unsafe, 1], s=8, color="tab:blue", label="safe", zorder=2)
    ax.scatter(xy[unsafe, 0], xy[unsafe, 1], s=14, color="black", label="violation", zorder=3)
    if "goal" in rollout.keys():
        goal = rollout["goal"][0]
        ax.scatter([goal[0]], [goal[1]], marker="*", s=60, color="tab:green", zorder=4)
    ax.set_title(title or f"{int(unsafe.sum())} violating steps")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
