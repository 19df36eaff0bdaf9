"""The config schemas of the chapter-3 recipes (``recipes/model_learning/``).

Merged into :data:`recipes.common.config_schemas.SCHEMAS`, ``STEP_KEYS`` and
``RECIPE_CONFIGS`` there, so that :func:`~recipes.common.config_schemas.check_recipe_config`
and :func:`~recipes.common.config_schemas.compose_recipe_config` take these recipes' names.
Each recipe's config is ``recipes/model_learning/<recipe>.yaml``.
"""

from __future__ import annotations

from recipes.common.config_check import (
    RESUME_MODES,
    CrossRule,
    Rule,
    Schema,
    boolean,
    int_list,
    integer,
    one_of,
    optional,
    real,
    string,
)
from recipes.common.factories import ACTIVATIONS, LOGGER_BACKENDS
from torchrl_safe.envs import LOCOMOTION_TASKS

__all__ = [
    "MODEL_LEARNING_CONFIGS",
    "MODEL_LEARNING_SCHEMAS",
    "MODEL_LEARNING_STEP_KEYS",
    "train_vs_val_step",
]

POSITIVE = real(0, low_open=True)
NON_NEGATIVE = real(0)
UNIT = real(0, 1)
COUNT = integer(minimum=1)
LOCOMOTION_ID = one_of(*sorted(LOCOMOTION_TASKS))

#: the keys every chapter-3 recipe has
ML_COMMON = {
    "seed": integer(minimum=0),
    "run_dir": string(),
    "resume": one_of(*RESUME_MODES),
    "num_threads": COUNT,
    "logger.backend": one_of(*LOGGER_BACKENDS),
    "logger.project": string(),
    "logger.wandb_mode": one_of("offline", "online", "disabled"),
    "debug.stop_after_iterations": optional(COUNT),
}

#: each chapter-3 recipe's Schema, by recipe name (filled below, one block per recipe)
MODEL_LEARNING_SCHEMAS: dict[str, Schema] = {}
#: the config keys each chapter-3 step's results depend on
MODEL_LEARNING_STEP_KEYS: dict[str, tuple[str, ...]] = {}
#: where each chapter-3 recipe's hydra config lives: (folder under recipes/, config name)
MODEL_LEARNING_CONFIGS: dict[str, tuple[str, str]] = {}


# -- train_vs_val: thesis Table 3.1 (recipes/model_learning/train_vs_val.py) -----------------
def _locomotion_ids(value) -> bool:
    return (
        isinstance(value, list)
        and bool(value)
        and all(v in LOCOMOTION_TASKS for v in value)
        and len(set(value)) == len(value)
    )


def train_vs_val_step(env_id: str) -> str:
    """The step name, and folder under ``run_dir``, of ``env_id``'s part of train_vs_val."""
    return f"train_vs_val_{env_id}"


MODEL_LEARNING_SCHEMAS["train_vs_val"] = Schema(
    {
        **ML_COMMON,
        "envs": Rule(
            _locomotion_ids,
            f"a non-empty list of distinct ids among {sorted(LOCOMOTION_TASKS)}",
        ),
        "results_dir": optional(string()),
        # the data-collecting policy: SAC, learning while it collects
        "sac.total_frames": COUNT,
        "sac.init_random_frames": integer(minimum=0),
        "sac.frames_per_batch": COUNT,
        "sac.utd_ratio": POSITIVE,
        "sac.batch_size": COUNT,
        "sac.hidden_sizes": int_list(minimum=1, nonempty=True),
        "sac.activation": one_of(*sorted(ACTIVATIONS)),
        "sac.gamma": UNIT,
        "sac.lr": POSITIVE,
        "sac.target_update_polyak": UNIT,
        "sac.alpha_init": POSITIVE,
        "sac.checkpoint_every": COUNT,
        # the dynamics model and its fit
        "model.hidden_sizes": int_list(minimum=1),
        "model.activation": one_of(*sorted(ACTIVATIONS)),
        "model.lr": POSITIVE,
        "model.weight_decay": NON_NEGATIVE,
        "model.batch_size": COUNT,
        "model.max_epochs": COUNT,
        "model.patience": optional(COUNT),
        "model.val_fraction": real(0, 1, low_open=True, high_open=True),
        "model.fit_fraction": real(0, 1, low_open=True),
        "model.include_init_random": boolean(),
        "random_data.steps": COUNT,
        "prediction_plot.env": optional(LOCOMOTION_ID),  # null: no prediction figure
        "prediction_plot.horizon": COUNT,
        "prediction_plot.dims": int_list(minimum=0, nonempty=True),
    },
    (
        CrossRule(
            ("sac.total_frames", "sac.frames_per_batch"),
            lambda total, batch: total % batch == 0,
            "sac.total_frames must be a multiple of sac.frames_per_batch",
        ),
        CrossRule(
            ("sac.init_random_frames", "sac.total_frames"),
            lambda init, total: init < total,
            "sac.init_random_frames must be < sac.total_frames (the policy must collect some)",
        ),
        CrossRule(
            ("prediction_plot.env", "envs"),
            lambda env, envs: env is None or env in envs,
            "prediction_plot.env must be null or one of envs",
        ),
        CrossRule(
            ("prediction_plot.env", "prediction_plot.dims"),
            lambda env, dims: (
                env is None or all(d < LOCOMOTION_TASKS[env].observation_dim for d in dims)
            ),
            "prediction_plot.dims must be observation indices of prediction_plot.env "
            "(sizes: "
            + ", ".join(f"{k} {t.observation_dim}" for k, t in LOCOMOTION_TASKS.items())
            + ")",
        ),
    ),
)
for _env_id in LOCOMOTION_TASKS:
    MODEL_LEARNING_STEP_KEYS[train_vs_val_step(_env_id)] = (
        "seed",
        "sac",
        "model",
        "random_data",
    )
MODEL_LEARNING_CONFIGS["train_vs_val"] = ("model_learning", "train_vs_val")

# -- ME-TRPO (recipes/model_learning/me_trpo.py) -------------------------------------------
_TRPO_IN_MODEL = {
    "network.hidden_sizes": int_list(minimum=1),
    "network.activation": one_of(*ACTIVATIONS),
    "network.init_scale": POSITIVE,
    "trpo.horizon": COUNT,
    "trpo.num_trajectories": COUNT,
    "trpo.gamma": UNIT,
    "trpo.lmbda": UNIT,
    "trpo.max_kl": POSITIVE,
    "trpo.damping": NON_NEGATIVE,
    "trpo.cg_iters": COUNT,
    "trpo.critic_lr": POSITIVE,
    "trpo.critic_epochs": COUNT,
    "trpo.critic_minibatch": COUNT,
    "trpo.bounds_margin": optional(NON_NEGATIVE),  # null: imagined rollouts are not bounded
}
_DYNAMICS = {
    "dynamics.hidden_sizes": int_list(minimum=1),
    "dynamics.ensemble_size": COUNT,
    "dynamics.lr": POSITIVE,
    "dynamics.batch_size": COUNT,
    "dynamics.max_epochs": COUNT,
    "dynamics.patience": COUNT,
    "dynamics.val_fraction": real(0, 1, low_open=True, high_open=True),
}
MODEL_LEARNING_SCHEMAS["me_trpo"] = Schema(
    {
        **ML_COMMON,
        "env.env_id": LOCOMOTION_ID,
        "collector.iterations": COUNT,
        "collector.steps_per_iteration": COUNT,
        **_DYNAMICS,
        **_TRPO_IN_MODEL,
        "trpo.max_iterations": COUNT,
        "trpo.start_states": one_of("initial", "buffer"),
        "trpo.initial_states": COUNT,
        "trpo.validation_starts": COUNT,
        "trpo.validate_every": COUNT,
        "trpo.improvement_ratio": UNIT,
        "eval.episodes": COUNT,
        "eval.horizon": COUNT,
    },
    cross=(
        CrossRule(
            ("trpo.validation_starts", "trpo.initial_states"),
            lambda a, b: a <= b,
            "trpo.validation_starts must be <= trpo.initial_states (they are drawn from them)",
        ),
    ),
)
MODEL_LEARNING_STEP_KEYS["me_trpo"] = (
    "seed",
    "env",
    "collector",
    "dynamics",
    "network",
    "trpo",
    "eval",
)
MODEL_LEARNING_CONFIGS["me_trpo"] = ("model_learning", "me_trpo")

# -- TRPO trained purely in a fitted model (train_policy_in_model): Table 3.2, exploration ---
_POLICY_IN_MODEL_RUN = {
    "trpo.initial_states": COUNT,
    "trpo.iterations": COUNT,
    "trpo.checkpoint_every": COUNT,
    "eval.episodes": COUNT,
    "eval.horizon": COUNT,
    "eval.model_starts": COUNT,
}
_MODEL_STARTS_RULE = CrossRule(
    ("eval.model_starts", "trpo.initial_states"),
    lambda a, b: a <= b,
    "eval.model_starts must be <= trpo.initial_states (they are drawn from them)",
)

# -- Table 3.2 (recipes/model_learning/random_data.py) ---------------------------------------
MODEL_LEARNING_SCHEMAS["random_data"] = Schema(
    {
        **ML_COMMON,
        "runs": COUNT,
        "env.env_id": LOCOMOTION_ID,
        "data.steps": COUNT,
        **_DYNAMICS,
        **_TRPO_IN_MODEL,
        **_POLICY_IN_MODEL_RUN,
    },
    cross=(_MODEL_STARTS_RULE,),
)
MODEL_LEARNING_STEP_KEYS["random_data"] = (
    "seed",
    "runs",
    "env",
    "data",
    "dynamics",
    "network",
    "trpo",
    "eval",
)
MODEL_LEARNING_CONFIGS["random_data"] = ("model_learning", "random_data")


# -- MBPO: Figures 3.3-3.4 (recipes/model_learning/mbpo.py) ---------------------------------
def _horizon_schedule(value) -> bool:
    # [epoch_a, epoch_b, k_a, k_b]: epochs a < b, horizons >= 1
    return (
        isinstance(value, list)
        and len(value) == 4
        and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        and 0 <= value[0] < value[1]
        and min(value[2:]) >= 1
    )


MODEL_LEARNING_SCHEMAS["mbpo"] = Schema(
    {
        **ML_COMMON,
        "env.env_id": LOCOMOTION_ID,
        "collector.total_steps": COUNT,
        "collector.init_random_steps": COUNT,
        "collector.steps_per_epoch": COUNT,
        "model.hidden_sizes": int_list(minimum=1),
        "model.ensemble_size": COUNT,
        "model.lr": POSITIVE,
        "model.weight_decay": NON_NEGATIVE,
        "model.batch_size": COUNT,
        "model.max_epochs": COUNT,
        "model.patience": COUNT,
        "model.val_fraction": real(0, 1, low_open=True, high_open=True),
        "model.train_every": COUNT,
        "rollout.per_step": COUNT,
        "rollout.branch_every": COUNT,
        "rollout.horizon": COUNT,
        "rollout.horizon_schedule": optional(
            Rule(_horizon_schedule, "a list [epoch_a, epoch_b, k_a, k_b] of ints, a < b, k >= 1")
        ),
        "rollout.retain_epochs": COUNT,
        "sac.hidden_sizes": int_list(minimum=1, nonempty=True),
        "sac.activation": one_of(*sorted(ACTIVATIONS)),
        "sac.utd": COUNT,
        "sac.batch_size": COUNT,
        "sac.real_ratio": UNIT,
        "sac.gamma": UNIT,
        "sac.lr": POSITIVE,
        "sac.target_update_polyak": UNIT,
        "sac.alpha_init": POSITIVE,
        "sac.target_entropy": optional(real()),
        "eval.episodes": COUNT,
        "eval.horizon": COUNT,
    },
    cross=(
        CrossRule(
            ("collector.total_steps", "collector.steps_per_epoch"),
            lambda total, epoch: total % epoch == 0,
            "collector.total_steps must be a multiple of collector.steps_per_epoch",
        ),
        CrossRule(
            ("collector.init_random_steps", "collector.total_steps"),
            lambda init, total: init < total,
            "collector.init_random_steps must be < collector.total_steps (the policy must act)",
        ),
        CrossRule(
            ("collector.init_random_steps", "model.train_every"),
            lambda init, every: init % every == 0,
            "collector.init_random_steps must be a multiple of model.train_every (the first "
            "fit comes at the end of the random steps)",
        ),
        CrossRule(
            ("model.train_every", "rollout.branch_every"),
            lambda train, branch: train % branch == 0,
            "model.train_every must be a multiple of rollout.branch_every (a refit is followed "
            "by a branch)",
        ),
    ),
)
MODEL_LEARNING_STEP_KEYS["mbpo"] = (
    "seed",
    "env",
    "collector",
    "model",
    "rollout",
    "sac",
    "eval",
)
MODEL_LEARNING_CONFIGS["mbpo"] = ("model_learning", "mbpo")

# -- the exploration experiment (recipes/model_learning/exploration.py) ----------------------
MODEL_LEARNING_SCHEMAS["exploration"] = Schema(
    {
        **ML_COMMON,
        "seeds": COUNT,
        "env.env_id": LOCOMOTION_ID,
        "data.steps": COUNT,
        "data.heldout_fraction": real(0, 1, low_open=True, high_open=True),
        "sac.total_frames": COUNT,
        "sac.init_random_frames": integer(minimum=0),
        "sac.frames_per_batch": COUNT,
        "sac.utd_ratio": POSITIVE,
        "sac.batch_size": COUNT,
        "sac.hidden_sizes": int_list(minimum=1),
        "sac.activation": one_of(*ACTIVATIONS),
        "sac.gamma": UNIT,
        "sac.lr": POSITIVE,
        "sac.target_update_polyak": UNIT,
        "sac.alpha_init": POSITIVE,
        "sac.checkpoint_every": COUNT,
        "exploration.alpha": POSITIVE,
        **_DYNAMICS,
        **_TRPO_IN_MODEL,
        **_POLICY_IN_MODEL_RUN,
    },
    cross=(
        _MODEL_STARTS_RULE,
        CrossRule(
            ("sac.frames_per_batch", "sac.total_frames"),
            lambda a, b: a <= b,
            "sac.frames_per_batch must be <= sac.total_frames",
        ),
    ),
)
MODEL_LEARNING_STEP_KEYS["exploration"] = (
    "seed",
    "seeds",
    "env",
    "data",
    "sac",
    "exploration",
    "dynamics",
    "network",
    "trpo",
    "eval",
)
MODEL_LEARNING_CONFIGS["exploration"] = ("model_learning", "exploration")
