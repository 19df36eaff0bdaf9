"""What the recipes share: factories, run-directory artifacts, logging, evaluation, the
on-policy loop of the baselines, and the curriculum-vs-baseline comparison.

None of this is part of the installed package: it knows the recipes' configs and their
run-directory layouts. The scripts import it as TorchRL's sota-implementations import their
``utils.py``, after putting the repository root on ``sys.path``.
"""

from recipes.common.checkpoint import (
    DamagedRunError,
    StepArtifacts,
    derive_seed,
    ends_episodes,
)
from recipes.common.config_check import ConfigError, check_stored_config, validate_config
from recipes.common.config_schemas import (
    CURRICULUM_STEPS,
    SCHEMAS,
    STEP_KEYS,
    check_recipe_config,
    compose_recipe_config,
    stored_step_config,
)
from recipes.common.evaluation import evaluate_policy, task_measures
from recipes.common.factories import (
    log_metrics,
    make_dynamics_model,
    make_logger,
    make_policy_network,
    make_replay_buffer,
    make_sac_agent,
    make_sac_loss,
    make_sac_optimizer,
    mlp_over,
    set_num_threads,
    task_features,
)
from recipes.common.faults import FAULT_ENV, fault_point
from recipes.common.model_env import (
    StepInputs,
    load_step1,
    load_step_inputs,
    make_model_env,
    make_safe_policy,
)
from recipes.common.onpolicy import (
    OnPolicySettings,
    OnPolicyUpdate,
    load_onpolicy_checkpoint,
    run_onpolicy,
    save_onpolicy_checkpoint,
)
from recipes.common.onpolicy_curve import (
    STEPS_TO_LIMIT_DEFINITION,
    OnPolicyCurve,
    scalar_info,
    steps_to_limit,
    write_json_atomic,
)
from recipes.common.onpolicy_env import (
    CostSum,
    find_violation_counter,
    make_onpolicy_agent,
    make_onpolicy_env,
)
from recipes.common.rounds import (
    dagger_settings,
    dagger_totals,
    finish_step,
    make_step_logger,
    run_dagger_rounds,
)
from recipes.common.safeguard import SafeguardSetting, make_expert, num_elites, train_safeguard

__all__ = [
    "CURRICULUM_STEPS",
    "SCHEMAS",
    "STEP_KEYS",
    "STEPS_TO_LIMIT_DEFINITION",
    "ConfigError",
    "CostSum",
    "FAULT_ENV",
    "DamagedRunError",
    "OnPolicyCurve",
    "OnPolicySettings",
    "OnPolicyUpdate",
    "StepArtifacts",
    "SafeguardSetting",
    "StepInputs",
    "check_recipe_config",
    "compose_recipe_config",
    "stored_step_config",
    "check_stored_config",
    "dagger_settings",
    "dagger_totals",
    "derive_seed",
    "ends_episodes",
    "evaluate_policy",
    "task_measures",
    "fault_point",
    "find_violation_counter",
    "finish_step",
    "load_onpolicy_checkpoint",
    "load_step1",
    "load_step_inputs",
    "log_metrics",
    "make_dynamics_model",
    "make_expert",
    "make_logger",
    "make_model_env",
    "make_onpolicy_agent",
    "make_onpolicy_env",
    "make_policy_network",
    "make_replay_buffer",
    "make_safe_policy",
    "make_sac_agent",
    "make_sac_loss",
    "make_sac_optimizer",
    "make_step_logger",
    "mlp_over",
    "set_num_threads",
    "task_features",
    "run_dagger_rounds",
    "run_onpolicy",
    "save_onpolicy_checkpoint",
    "scalar_info",
    "steps_to_limit",
    "train_safeguard",
    "num_elites",
    "validate_config",
    "write_json_atomic",
]
