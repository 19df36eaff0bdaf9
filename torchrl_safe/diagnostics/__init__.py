"""Diagnostics: the model-learning plots of chapter 3 and the curriculum's curves."""

from torchrl_safe.diagnostics.plots import (
    POSITION_INDICES,
    plot_choice_paths,
    plot_curves,
    plot_dynamics_history,
    plot_violating_path,
)

__all__ = [
    "plot_dynamics_history",
    "plot_curves",
    "plot_choice_paths",
    "plot_violating_path",
    "POSITION_INDICES",
]
