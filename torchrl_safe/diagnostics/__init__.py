"""Diagnostics: the model-learning plots of chapter 3 and the curriculum's curves."""

from torchrl_safe.diagnostics.plots import (
    POSITION_INDICES,
    plot_choice_paths,
    plot_curves,
    plot_dynamics_history,
)

__all__ = ["plot_dynamics_history", "plot_curves", "plot_choice_paths", "POSITION_INDICES"]

# the curriculum-versus-baseline comparison (recipes/compare): Figures 4.6 and 4.8
from torchrl_safe.diagnostics.compare import (  # noqa: E402
    MethodRun,
    load_baseline_run,
    load_curriculum_run,
    plot_return_and_violations,
    plot_stage_steps,
)

__all__ += [
    "MethodRun",
    "load_baseline_run",
    "load_curriculum_run",
    "plot_return_and_violations",
    "plot_stage_steps",
]
