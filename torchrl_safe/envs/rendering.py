"""Top-down schematic rendering shared by the tasks.

The tasks render ``rgb_array`` frames with matplotlib's Agg canvas instead of MuJoCo's or
PyBullet's OpenGL renderers: it needs no display and no GPU, and it draws what matters for
safety (the unsafe region, the goal, the robot) in the plane where the constraint lives.
"""

from __future__ import annotations

import numpy as np

__all__ = ["Canvas"]


class Canvas:
    """A square top-down view of ``[xmin, xmax] x [ymin, ymax]`` that renders to RGB."""

    def __init__(self, limits: tuple[float, float, float, float], size: int = 320):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.size = size
        self.figure = Figure(figsize=(size / 80, size / 80), dpi=80)
        FigureCanvasAgg(self.figure)
        self.axes = self.figure.add_axes((0, 0, 1, 1))
        self.limits = limits

    def clear(self):
        ax = self.axes
        ax.clear()
        ax.set_xlim(self.limits[0], self.limits[1])
        ax.set_ylim(self.limits[2], self.limits[3])
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_facecolor("white")
        return ax

    def to_rgb(self) -> np.ndarray:
        self.figure.canvas.draw()
        rgba = np.asarray(self.figure.canvas.buffer_rgba())
        return np.ascontiguousarray(rgba[..., :3])
