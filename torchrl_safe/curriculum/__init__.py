"""What the curriculum recipes share: factories, checkpoints, evaluation.

The recipes in ``recipes/curriculum/`` import their ``make_*`` factories from here, as
TorchRL's sota-implementations import theirs from a ``utils.py``.
"""

from torchrl_safe.curriculum.checkpoint import StepArtifacts
from torchrl_safe.curriculum.evaluation import evaluate_policy
from torchrl_safe.curriculum.factories import (
    log_metrics,
    make_dynamics_model,
    make_logger,
    make_policy_network,
    make_replay_buffer,
    make_sac_agent,
    make_sac_loss,
    make_sac_optimizer,
)
from torchrl_safe.curriculum.model_env import load_step1, make_model_env
from torchrl_safe.curriculum.rounds import finish_step, make_step_logger, run_dagger_rounds
from torchrl_safe.diagnostics import plot_curves, plot_dynamics_history

__all__ = [
    "StepArtifacts",
    "finish_step",
    "make_step_logger",
    "run_dagger_rounds",
    "load_step1",
    "make_model_env",
    "evaluate_policy",
    "log_metrics",
    "make_dynamics_model",
    "make_logger",
    "make_policy_network",
    "make_replay_buffer",
    "make_sac_agent",
    "make_sac_loss",
    "make_sac_optimizer",
    "plot_curves",
    "plot_dynamics_history",
]

# the on-policy constrained baselines (recipes/cpo, recipes/ppo_lagrangian)
from torchrl_safe.curriculum.onpolicy import (  # noqa: E402
    STEPS_TO_LIMIT_DEFINITION,
    OnPolicyTracker,
    load_onpolicy_checkpoint,
    make_onpolicy_agent,
    make_onpolicy_env,
    save_onpolicy_checkpoint,
    scalar_info,
    steps_to_limit,
    total_violations,
    write_json_atomic,
)

__all__ += [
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
