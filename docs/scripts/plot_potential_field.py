"""Plots the potential-field reward around the Reacher barrier and Racecar-like obstacles.

Writes ``docs/_static/potential_field.png``. The field is computed by the library itself: the
tasks' :class:`~torchrl_safe.constraints.Constraint` gives the signed distance on a grid of
positions and :meth:`PotentialFieldReward.field` turns it into the reward. The Racecar panel
uses a :class:`~torchrl_safe.constraints.CircleObstacles` with three example obstacle centres
(in the task they are drawn at random per episode). Run:

    python docs/scripts/plot_potential_field.py
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from torchrl_safe.constraints import CircleObstacles  # noqa: E402
from torchrl_safe.envs import make_constraint  # noqa: E402
from torchrl_safe.envs.reacher import LINK_LENGTHS  # noqa: E402
from torchrl_safe.transforms import PotentialFieldReward  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "_static" / "potential_field.png"

#: three example obstacle centres for the Racecar panel, and the task's obstacle radius.
RACECAR_CENTERS = [(1.0, 0.8), (-0.9, 0.2), (0.3, -1.1)]
RACECAR_RADIUS = 0.3


def grid(lo: float, hi: float, n: int = 401) -> tuple[torch.Tensor, torch.Tensor]:
    axis = torch.linspace(lo, hi, n)
    y, x = torch.meshgrid(axis, axis, indexing="ij")
    return x, y


def reacher_panel(ax, fig) -> None:
    constraint = make_constraint("reacher")
    field = PotentialFieldReward(coef=1e-3)
    x, y = grid(-0.25, 0.25)
    observation = torch.zeros(*x.shape, 8)
    # the fingertip position is observation[6:8]; the rest of the state does not matter
    observation[..., 6], observation[..., 7] = x, y
    td = TensorDict({"observation": observation}, x.shape)
    draw_field(ax, fig, x, y, constraint.distance(td), field, "Reacher: bar at the fingertip")
    (cx, cy), (hx, hy) = constraint.center, constraint.half_extents
    ax.add_patch(
        Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="tab:red", label="unsafe (bar)")
    )
    ax.add_patch(
        Circle((0, 0), sum(LINK_LENGTHS), fill=False, ls=":", color="0.3", label="arm's reach")
    )
    ax.set_xlabel("fingertip x [m]")
    ax.set_ylabel("fingertip y [m]")


def racecar_panel(ax, fig) -> None:
    constraint = CircleObstacles(RACECAR_RADIUS)
    field = PotentialFieldReward(coef=0.1)
    x, y = grid(-2.0, 2.0)
    centers = torch.tensor(RACECAR_CENTERS).expand(*x.shape, -1, -1)
    td = TensorDict({"observation": torch.stack([x, y], -1), "obstacles": centers}, x.shape)
    draw_field(ax, fig, x, y, constraint.distance(td), field, "Racecar: three obstacles")
    for i, center in enumerate(RACECAR_CENTERS):
        label = "unsafe (obstacle)" if i == 0 else None
        ax.add_patch(Circle(center, RACECAR_RADIUS, color="tab:red", label=label))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def draw_field(ax, fig, x, y, distance, field: PotentialFieldReward, title: str) -> None:
    reward = field.field(distance)
    # -R spans many decades (c/x^2), so the colours follow log10(-R); R = 0 far away
    magnitude = (-reward).clamp_min(1e-6).numpy()
    norm = LogNorm(vmin=field.coef / 4.0, vmax=field.coef * 1e4)
    mesh = ax.pcolormesh(x.numpy(), y.numpy(), magnitude, norm=norm, cmap="magma_r", shading="auto")
    levels = field.coef * np.array([1.0, 1e1, 1e2, 1e3])
    contours = ax.contour(x.numpy(), y.numpy(), magnitude, levels=levels, colors="w")
    ax.clabel(contours, fmt=lambda v: f"R={-v:.2g}", fontsize=7)
    fig.colorbar(mesh, ax=ax, label="-R(s) = c x^-2  (log scale)", shrink=0.85)
    ax.set_title(f"{title}\nc = {field.coef:g}, p = {field.power:g}, eps = {field.eps:g}")
    ax.set_aspect("equal")


def main() -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), constrained_layout=True)
    reacher_panel(axes[0], fig)
    racecar_panel(axes[1], fig)
    for ax in axes:
        ax.legend(loc="lower left", fontsize=7, framealpha=0.8)
    fig.suptitle("Potential-field reward R(s) = -c max(x, eps)^-2, x = constraint distance")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=110)
    print("wrote", OUT)


if __name__ == "__main__":
    main()
