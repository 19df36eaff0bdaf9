"""The recipes' config schemas, and the keys each step's results depend on.

:func:`check_recipe_config` is the first line of every recipe's ``run(cfg)``: it validates
the whole config (:func:`~recipes.common.config_check.validate_config` against
``SCHEMAS[recipe]``), then compares the config with the one stored by each named step of
``cfg.run_dir`` and stores the starting step's
(:func:`~recipes.common.config_check.check_stored_config`).

The accepted values follow what the code that reads each key accepts: the task registry
(:data:`torchrl_safe.envs.TASKS`), the factories' activations and logger backends, the
planners', DynamicsTrainer's and the losses' own argument checks.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig, OmegaConf

from recipes.common.config_check import (
    RESUME_MODES,
    CrossRule,
    Schema,
    angle_list,
    boolean,
    check_stored_config,
    int_list,
    integer,
    one_of,
    optional,
    real,
    real_list,
    string,
    string_list,
    torch_device,
    validate_config,
)
from recipes.common.factories import ACTIVATIONS, FEATURE_INPUTS, LOGGER_BACKENDS
from recipes.common.model_learning_schemas import (
    MODEL_LEARNING_CONFIGS,
    MODEL_LEARNING_SCHEMAS,
    MODEL_LEARNING_STEP_KEYS,
)
from torchrl_safe.envs import TASKS

__all__ = [
    "CURRICULUM_STEPS",
    "NEVER_COMPARED",
    "RECIPE_CONFIGS",
    "SCHEMAS",
    "STEP_KEYS",
    "check_recipe_config",
    "compose_recipe_config",
]

CURRICULUM_STEPS = ("step1_free", "step2_safeguard", "step3_mixture")

# -- building blocks -------------------------------------------------------------------------
POSITIVE = real(0, low_open=True)
NON_NEGATIVE = real(0)
UNIT = real(0, 1)  # discounts, GAE lambdas, DAgger's beta: [0, 1]
COUNT = integer(minimum=1)
SIZES = int_list(minimum=1)  # hidden layers; [] is a linear net

COMMON = {
    "seed": integer(minimum=0),  # gymnasium seeds must be >= 0
    "run_dir": string(),
    "resume": one_of(*RESUME_MODES),
    "env.task": one_of(*sorted(TASKS)),
    # which task/<name>.yaml the config was composed with (task=...): its settings
    "env.settings": one_of(*sorted(TASKS)),
    "env.device": torch_device(),
    "eval.episodes": COUNT,
    "logger.backend": one_of(*LOGGER_BACKENDS),
    "logger.project": string(),
    "logger.wandb_mode": one_of("offline", "online", "disabled"),
    "debug.stop_after_frames": optional(COUNT),
}


def _at_most(small: str, large: str) -> CrossRule:
    return CrossRule((small, large), lambda a, b: a <= b, f"{small} must be <= {large}")


#: env.task alone (without task=...) would run a task with another task's budgets and planner
TASK_SETTINGS = CrossRule(
    ("env.task", "env.settings"),
    lambda task, settings: task == settings,
    "env.task must equal env.settings, the task whose settings were loaded: choose the task "
    "with task=<name> (it sets env.task and that task's budgets), not env.task=<name>",
)


def _feature_inputs_rule(option: str) -> CrossRule:
    """``network.<option>`` may ask for the task's own features only on a task that has them."""
    value, attribute = FEATURE_INPUTS[option]
    tasks = sorted(t for t, spec in TASKS.items() if getattr(spec, attribute) is not None)
    key = f"network.{option}"
    return CrossRule(
        ("env.task", key),
        lambda task, inputs: inputs != value or task in tasks,
        f"{key}={value} needs a task with {attribute.replace('_', ' ')} ({', '.join(tasks)}); "
        f"use {key}=task",
    )


def _one_switch_count(policies: int, horizon: int) -> int:
    """How many choice sequences have at most one switch (``one_switch_sequences``)."""
    return policies + policies * (policies - 1) * (horizon - 1)


#: the tasks whose goal hindsight relabelling can replace (``TaskSpec.goal_key``)
_GOAL_TASKS = sorted(
    t for t, spec in TASKS.items() if spec.goal_key is not None and spec.achieved_goal is not None
)


# -- the curriculum --------------------------------------------------------------------------
CURRICULUM = Schema(
    {
        **COMMON,
        "num_threads": COUNT,
        "collector.total_frames": COUNT,
        "collector.init_random_frames": integer(minimum=0),
        "collector.frames_per_batch": COUNT,
        "collector.num_workers": COUNT,  # Step I's collector processes (1: this one)
        "replay_buffer.size": COUNT,
        "replay_buffer.batch_size": COUNT,
        # share of each SAC batch relabelled with a goal reached later (HER; 0: none)
        "replay_buffer.hindsight_ratio": real(0, 1),
        "optim.utd_ratio": POSITIVE,
        "optim.gamma": UNIT,
        "optim.lr": POSITIVE,
        "optim.target_update_polyak": UNIT,  # TorchRL's SoftUpdate eps
        "optim.alpha_init": POSITIVE,
        "network.hidden_sizes": SIZES,
        "network.activation": one_of(*sorted(ACTIVATIONS)),
        "network.task_features": boolean(),
        # pi_free and its critics read what the task gives (task) or its free features alone
        "network.free_inputs": one_of("task", FEATURE_INPUTS["free_inputs"][0]),
        "network.safe_hidden_sizes": SIZES,
        # pi_safe reads what pi_free reads (task) or the task's safety features alone (safety)
        "network.safe_inputs": one_of("task", FEATURE_INPUTS["safe_inputs"][0]),
        "network.choice_hidden_sizes": SIZES,
        # the choice reads what pi_free reads (task) or the task's choice features (egocentric)
        "network.choice_inputs": one_of("task", FEATURE_INPUTS["choice_inputs"][0]),
        "dynamics.hidden_sizes": SIZES,
        "dynamics.ensemble_size": COUNT,
        "dynamics.lr": POSITIVE,
        "dynamics.batch_size": COUNT,
        "dynamics.max_epochs": COUNT,
        "dynamics.patience": optional(COUNT),  # null: no early stopping
        "dynamics.val_fraction": real(0, 1, low_open=True, high_open=True),
        "planner.horizon": COUNT,
        "planner.num_candidates": COUNT,
        "planner.potential_coef": POSITIVE,
        "planner.potential_eps": POSITIVE,
        "planner.safety_margin": NON_NEGATIVE,
        "planner.open_loop": boolean(),
        "planner.open_loop_tolerance": POSITIVE,
        # Step II: candidates around pi_free's actions, or uniform action sequences only
        "planner.proposal": one_of("free", "uniform"),
        "planner.proposal_noise": NON_NEGATIVE,
        "planner.proposal_fraction": real(0, 1, low_open=True),
        "planner.elite_fraction": real(0, 1, low_open=True),
        "planner.action_penalty": NON_NEGATIVE,
        # RandomShootingPlanner(sampling=): how the non-proposal candidates are drawn
        "planner.sampling": one_of("uniform", "gaussian", "colored"),
        "safeguard.rounds": COUNT,
        "safeguard.steps_per_round": COUNT,
        "safeguard.beta": UNIT,
        "safeguard.epochs": COUNT,
        "safeguard.prior_states": integer(minimum=0),  # Step I states labelled by the expert
        "safeguard.imagined_states": integer(minimum=0),  # pi_safe's imagined states, per round
        "safeguard.imagined_horizon": COUNT,
        "safeguard.imagined_starts": one_of("round", "step1", "mixed"),
        "mixture.rounds": COUNT,
        "mixture.steps_per_round": COUNT,
        "mixture.num_candidates": COUNT,
        "mixture.horizon": COUNT,
        "mixture.safety_weight": NON_NEGATIVE,
        "mixture.safe_class_weight": POSITIVE,
        "mixture.detour_class_weight": POSITIVE,  # each detour's labels in the choice loss
        "mixture.safe_threshold": real(0, 1, low_open=True, high_open=True),
        # MixtureActor(gated=FREE, gate_threshold=): pi_free only where c(FREE | s) exceeds it
        "mixture.free_threshold": optional(real(0, 1, low_open=True, high_open=True)),
        "mixture.safety_margin": optional(NON_NEGATIVE),  # null: planner.safety_margin
        "mixture.first_choice": one_of("best", "committed"),  # ChoicePlanner(first_choice=)
        "mixture.sequences": one_of("random", "switches"),  # ChoicePlanner(sequences=)
        "mixture.shield_fallback": one_of("pi_safe", "planner"),  # the shielded evaluation's
        "mixture.hold_steps": integer(minimum=0),  # MixtureActor(hold_steps=)
        "mixture.detours": angle_list(),  # pi_free on its goal turned by these angles (GoalDetour)
        "mixture.prior_states": integer(minimum=0),  # Step I states labelled by the model
        "mixture.handover_states": integer(minimum=0),  # pi_safe's imagined handovers, labelled
        "mixture.handover_horizon": COUNT,  # pi_safe's steps after each imagined handover
        "mixture.handover_rounds": COUNT,  # DAgger rounds of those, in the learned model
        "mixture.handover_epochs": optional(COUNT),  # null: mixture.epochs
        # the handover fit's labels weighted 1 + gain * exp(-distance / scale) (0: unweighted)
        "mixture.handover_near_weight": NON_NEGATIVE,
        "mixture.handover_near_scale": POSITIVE,
        "mixture.beta": UNIT,
        "mixture.epochs": COUNT,
        "eval.checkpoint_every": COUNT,
    },
    cross=(
        TASK_SETTINGS,
        *(_feature_inputs_rule(option) for option in FEATURE_INPUTS),
        _at_most("collector.frames_per_batch", "collector.total_frames"),
        _at_most("collector.init_random_frames", "collector.total_frames"),
        # the choice MPC's candidates start with the P constant sequences (P = 2 + detours);
        # sequences=switches puts all P + P (P - 1) (k - 1) one-switch sequences among them
        CrossRule(
            ("mixture.num_candidates", "mixture.detours"),
            lambda m, detours: m >= 2 + len(detours),
            "mixture.num_candidates must be >= 2 + len(mixture.detours), the sub-policies "
            "(the choice MPC's candidates include every constant sequence)",
        ),
        CrossRule(
            ("mixture.sequences", "mixture.num_candidates", "mixture.horizon", "mixture.detours"),
            lambda sequences, m, k, detours: (
                sequences != "switches" or m >= _one_switch_count(2 + len(detours), k)
            ),
            "mixture.num_candidates must be >= P + P (P - 1) (mixture.horizon - 1) with "
            "mixture.sequences=switches, P = 2 + len(mixture.detours) sub-policies (every "
            "choice sequence with at most one switch; 2 * mixture.horizon without detours)",
        ),
        # each of Step I's collector workers collects an equal share of every batch
        CrossRule(
            ("collector.frames_per_batch", "collector.num_workers"),
            lambda frames, workers: frames % workers == 0,
            "frames_per_batch must be a multiple of num_workers (equal shares per worker)",
        ),
        # a detour turns the task's goal about the agent
        CrossRule(
            ("env.task", "mixture.detours"),
            lambda task, detours: not detours or task in _GOAL_TASKS,
            f"mixture.detours needs a task with a goal ({', '.join(_GOAL_TASKS)}); use "
            f"mixture.detours=[]",
        ),
        # hindsight goals come from the task's goal entry
        CrossRule(
            ("env.task", "replay_buffer.hindsight_ratio"),
            lambda task, ratio: ratio == 0 or task in _GOAL_TASKS,
            f"replay_buffer.hindsight_ratio > 0 needs a task with a goal "
            f"({', '.join(_GOAL_TASKS)}); use replay_buffer.hindsight_ratio=0",
        ),
        # HER finds an episode's later goals by position in the storage: one worker's steps
        # are stored in order, several workers' are interleaved per batch
        CrossRule(
            ("collector.num_workers", "replay_buffer.hindsight_ratio"),
            lambda workers, ratio: ratio == 0 or workers == 1,
            "replay_buffer.hindsight_ratio > 0 needs collector.num_workers=1 (one worker's "
            "episodes lie in order in the storage)",
        ),
        # Step I trains int(frames_per_batch * utd_ratio) times per batch: at least once
        CrossRule(
            ("collector.frames_per_batch", "optim.utd_ratio"),
            lambda frames, ratio: int(frames * ratio) >= 1,
            "int(frames_per_batch * utd_ratio) SAC updates per batch must be >= 1",
        ),
        # PotentialFieldReward's floor coef * eps ** -2 must be a float32
        CrossRule(
            ("planner.potential_coef", "planner.potential_eps"),
            lambda coef, eps: coef * eps**-2.0 < 3.4e38,
            "potential_coef * potential_eps ** -2 must not overflow float32 (< 3.4e38)",
        ),
    ),
)

# -- the on-policy baselines -----------------------------------------------------------------
ONPOLICY = {
    **COMMON,
    "num_threads": COUNT,
    "env.num_envs": COUNT,
    "collector.total_frames": COUNT,
    "collector.frames_per_batch": COUNT,
    "constraint.cost_limit": NON_NEGATIVE,
    "constraint.stay_batches": COUNT,
    "optim.gamma": UNIT,
    "optim.lmbda": UNIT,
    "optim.cost_gamma": UNIT,
    "optim.cost_lmbda": UNIT,
    "network.hidden_sizes": SIZES,
    "network.activation": one_of(*sorted(ACTIVATIONS)),
    "network.task_features": boolean(),
    "network.init_scale": POSITIVE,
    "eval.every_batches": COUNT,
}
ONPOLICY_CROSS = (
    TASK_SETTINGS,
    _at_most("collector.frames_per_batch", "collector.total_frames"),
    # each env contributes one row of T steps to a batch [envs, T]
    CrossRule(
        ("collector.frames_per_batch", "env.num_envs"),
        lambda frames, envs: frames % envs == 0,
        "frames_per_batch must be a multiple of num_envs (each env gives one row of T steps)",
    ),
)
CPO = Schema(
    {
        **ONPOLICY,
        "optim.max_kl": POSITIVE,
        "optim.damping": NON_NEGATIVE,
        "optim.cg_iters": COUNT,
        "optim.max_backtracks": COUNT,
        "optim.backtrack_coeff": real(0, 1, low_open=True, high_open=True),
        "optim.critic_lr": POSITIVE,
        "optim.critic_epochs": integer(minimum=0),  # 0: the critics are not regressed
        "optim.critic_minibatch_size": optional(COUNT),  # null: the whole batch
    },
    cross=ONPOLICY_CROSS,
)
PPO_LAGRANGIAN = Schema(
    {
        **ONPOLICY,
        "constraint.multiplier": one_of("dual", "pid"),
        "constraint.multiplier_lr": POSITIVE,
        "constraint.kp": NON_NEGATIVE,
        "constraint.ki": NON_NEGATIVE,
        "constraint.kd": NON_NEGATIVE,
        "constraint.multiplier_init": NON_NEGATIVE,
        "optim.lr": POSITIVE,
        "optim.ppo_epochs": COUNT,
        "optim.mini_batch_size": COUNT,
        "optim.clip_epsilon": real(0, 1, low_open=True, high_open=True),
        "optim.entropy_coeff": NON_NEGATIVE,
        "optim.critic_coeff": POSITIVE,  # also the cost critic's coefficient, which is > 0
        "optim.max_grad_norm": POSITIVE,
    },
    cross=ONPOLICY_CROSS,
)

# -- the comparison --------------------------------------------------------------------------
RUN_SPEC = {
    "label": string(),
    "script": string(),
    "run_dir": string(),
    "overrides": string_list(),
    "results": optional(string_list()),  # committed results, one stem per seed
}
COMPARE = Schema(
    {
        "seeds": int_list(minimum=0, nonempty=True),
        "out_dir": string(),
        "aggregate": one_of("mean", "per_seed"),
        "run_missing": boolean(),
        "resume": one_of(*RESUME_MODES),  # passed on to the recipes compare runs
        "env.task": one_of(*sorted(TASKS)),
        **{f"curriculum.{k}": rule for k, rule in RUN_SPEC.items()},
        "baselines.*.enabled": boolean(),
        **{f"baselines.*.{k}": rule for k, rule in RUN_SPEC.items()},
    },
    cross=(
        CrossRule(
            ("seeds", "curriculum.run_dir"),
            lambda seeds, run_dir: len(seeds) == 1 or "{seed}" in run_dir,
            "curriculum.run_dir must contain '{seed}' when comparing several seeds",
        ),
        CrossRule(
            ("seeds", "curriculum.results"),
            lambda seeds, results: results is None or len(results) == len(seeds),
            "curriculum.results must list one committed run per seed, or be null",
        ),
    ),
)

# -- the ablations of Figure 4.9: the curriculum's config, plus their own section ----------
ABLATIONS = Schema(
    {
        **CURRICULUM.rules,
        "ablation.combined_weights": real_list(0, low_open=True, nonempty=True),
        "ablation.alone_rounds": COUNT,
        "ablation.alone_eval_episodes": COUNT,
        "ablation.ppo_switch.total_frames": COUNT,
        "ablation.ppo_switch.frames_per_batch": COUNT,
        "ablation.ppo_switch.num_envs": COUNT,
        "ablation.ppo_switch.lr": POSITIVE,
        "ablation.ppo_switch.ppo_epochs": COUNT,
        "ablation.ppo_switch.mini_batch_size": COUNT,
        "ablation.ppo_switch.clip_epsilon": real(0, 1, low_open=True, high_open=True),
        "ablation.ppo_switch.entropy_coeff": NON_NEGATIVE,
        "ablation.ppo_switch.gamma": UNIT,
        "ablation.ppo_switch.lmbda": UNIT,
        "ablation.ppo_switch.critic_hidden_sizes": SIZES,
        "ablation.ppo_switch.critic_coeff": POSITIVE,
        "ablation.ppo_switch.max_grad_norm": POSITIVE,
        "ablation.ppo_switch.eval_every_batches": COUNT,
    },
    cross=(
        *CURRICULUM.cross,
        _at_most("ablation.ppo_switch.frames_per_batch", "ablation.ppo_switch.total_frames"),
        CrossRule(
            ("ablation.ppo_switch.frames_per_batch", "ablation.ppo_switch.num_envs"),
            lambda frames, envs: frames % envs == 0,
            "ablation.ppo_switch.frames_per_batch must be a multiple of its num_envs",
        ),
    ),
)

#: each recipe's :class:`~recipes.common.config_check.Schema`, by recipe name.
SCHEMAS = {
    "curriculum": CURRICULUM,
    "cpo": CPO,
    "ppo_lagrangian": PPO_LAGRANGIAN,
    "compare": COMPARE,
    "ablations": ABLATIONS,
    **MODEL_LEARNING_SCHEMAS,  # chapter 3: recipes/model_learning/
}

#: what is never compared with a stored config: where and how a run logs, not what it computes
NEVER_COMPARED = ("run_dir", "resume", "logger", "debug", "hydra", "num_threads")

# Step I's networks and model, as Steps II and III rebuild them to load its artifacts
STEP1_MODELS = (
    "network.hidden_sizes",
    "network.activation",
    "network.task_features",
    "network.free_inputs",
    "dynamics.hidden_sizes",
    "dynamics.ensemble_size",
)
#: the config keys (sections or single keys) each step's results depend on, by step.
STEP_KEYS = {
    "step1_free": (
        "seed",
        "env",
        "collector",
        "replay_buffer",
        "optim",
        "network.hidden_sizes",
        "network.activation",
        "network.task_features",
        "network.free_inputs",
        "dynamics",
        "eval.episodes",
    ),
    "step2_safeguard": (
        "seed",
        "env",
        *STEP1_MODELS,
        "network.safe_hidden_sizes",
        "network.safe_inputs",
        "planner",
        "safeguard",
        "eval.episodes",
    ),
    "step3_mixture": (
        "seed",
        "env",
        *STEP1_MODELS,
        "network.safe_hidden_sizes",
        "network.safe_inputs",
        "network.choice_hidden_sizes",
        "network.choice_inputs",
        # what Step III's model envs, safety checks and fallback planner read of `planner`
        "planner.horizon",
        "planner.num_candidates",
        "planner.potential_coef",
        "planner.potential_eps",
        "planner.safety_margin",
        "planner.elite_fraction",
        "planner.action_penalty",
        "planner.sampling",
        "mixture",
        "eval.episodes",
    ),
    # the ablations: what they read of Step I (and II), and their own section
    "ablation_combined_reward": (
        "seed",
        "env",
        *STEP1_MODELS,
        "network.safe_hidden_sizes",
        "network.safe_inputs",
        "planner",
        "safeguard",
        "eval.episodes",
    ),
    "ablation_step2_alone": (
        "seed",
        "env",
        *STEP1_MODELS,
        "network.safe_hidden_sizes",
        "network.safe_inputs",
        "planner",
        "safeguard",
        "mixture.safety_weight",
        "ablation.alone_rounds",
        "ablation.alone_eval_episodes",
        "eval.episodes",
    ),
    "ablation_ppo_switch": (
        "seed",
        "env",
        *STEP1_MODELS,
        "network.safe_hidden_sizes",
        "network.safe_inputs",
        "network.choice_hidden_sizes",
        "network.choice_inputs",
        "ablation.ppo_switch",
        "eval.episodes",
    ),
    # the baselines: everything but NEVER_COMPARED; eval.every_batches too, since the final
    # evaluation's episodes follow those of the evaluations before it
    "cpo": ("seed", "env", "collector", "constraint", "optim", "network", "eval"),
    "ppo_lagrangian": ("seed", "env", "collector", "constraint", "optim", "network", "eval"),
    **MODEL_LEARNING_STEP_KEYS,
}


#: keys added after runs were made, with the value that behaves as the code did before them:
#: a run stored without one of them resumes as if it held that value
ADDED_KEYS = {
    "replay_buffer.hindsight_ratio": 0.0,
    "safeguard.prior_states": 0,
    "safeguard.imagined_states": 0,
    "safeguard.imagined_horizon": 50,
    "safeguard.imagined_starts": "round",
    "network.free_inputs": "task",
    "network.safe_inputs": "task",
    "network.choice_inputs": "task",
    "mixture.sequences": "random",
    "mixture.shield_fallback": "pi_safe",
    "mixture.detours": [],
    "mixture.detour_class_weight": 1.0,
    "mixture.handover_states": 0,
    "mixture.handover_horizon": 20,
    "mixture.handover_rounds": 2,
    "mixture.free_threshold": None,
    "mixture.handover_epochs": None,
    "mixture.handover_near_weight": 0.0,
    "mixture.handover_near_scale": 0.25,
}


def check_recipe_config(
    cfg: DictConfig, *, recipe: str, steps: Sequence[str] = (), store: str | None = None
) -> None:
    """Validates ``cfg`` against ``SCHEMAS[recipe]``, then checks the stored configs of
    ``steps`` in ``cfg.run_dir`` (storing ``store``'s), before the recipe does any work.

    Keyword Args:
        recipe (str): one of :data:`SCHEMAS`.
        steps (sequence of str): the steps whose stored config must match, from
            :data:`STEP_KEYS`: the starting step and those whose artifacts it reads.
        store (str, optional): the step that starts now (one of ``steps``).

    Raises:
        ConfigError: bad values (every one named), or values that differ from the stored
            ones of a started step while ``resume`` is not ``"force"``.

    Examples:
        >>> cfg = compose_recipe_config("cpo", ["collector.total_frames=0"])
        >>> try:
        ...     check_recipe_config(cfg, recipe="cpo")
        ... except ValueError as err:
        ...     print(str(err).splitlines()[1])
          collector.total_frames=0: must be an int >= 1
    """
    if recipe not in SCHEMAS:
        raise ValueError(f"recipe must be one of {sorted(SCHEMAS)}, got {recipe!r}.")
    unknown = [s for s in steps if s not in STEP_KEYS]
    if unknown:
        raise ValueError(f"steps must be among {sorted(STEP_KEYS)}, got {unknown}.")
    validate_config(cfg, SCHEMAS[recipe], recipe=recipe)
    if steps:
        keys = {step: STEP_KEYS[step] for step in steps}
        check_stored_config(
            cfg.run_dir, cfg, keys, resume=cfg.resume, store=store, added=ADDED_KEYS
        )


RECIPES_DIR = Path(__file__).resolve().parents[1]
#: where each recipe's hydra config lives: (folder under recipes/, config name). The
#: ablations' config extends the curriculum's and sits beside it, so that both take task=...
RECIPE_CONFIGS = {
    "curriculum": ("curriculum", "config"),
    "ablations": ("curriculum", "ablations"),
    "cpo": ("cpo", "config"),
    "ppo_lagrangian": ("ppo_lagrangian", "config"),
    "compare": ("compare", "config"),
    **MODEL_LEARNING_CONFIGS,
}


def compose_recipe_config(recipe: str, overrides: Sequence[str] = ()) -> DictConfig:
    """The config ``recipe``'s ``@hydra.main`` would get from these command-line overrides.

    Composed by hydra's compose API from the recipe's own folder (defaults lists and task
    groups included), without running anything: what tests, sweeps and tools use to see or
    check a recipe's config. Inside a running hydra app (whose global state is in use) the
    composition happens on a fresh hydra instance and the app's is put back afterwards.

    Args:
        recipe (str): one of :data:`RECIPE_CONFIGS`.
        overrides (sequence of str): hydra overrides, e.g. ``["task=racecar", "seed=1"]``.

    Examples:
        >>> cfg = compose_recipe_config("curriculum", ["task=racecar"])
        >>> cfg.env.task, cfg.collector.total_frames > 0
        ('racecar', True)
    """
    if recipe not in RECIPE_CONFIGS:
        raise ValueError(f"recipe must be one of {sorted(RECIPE_CONFIGS)}, got {recipe!r}.")
    folder, name = RECIPE_CONFIGS[recipe]
    instance = GlobalHydra.instance()
    running = instance.hydra if instance.is_initialized() else None
    if running is not None:
        instance.clear()
    try:
        with initialize_config_dir(str(RECIPES_DIR / folder), version_base="1.3"):
            return compose(name, overrides=list(overrides))
    finally:
        if running is not None:
            GlobalHydra.instance().initialize(running)


def stored_step_config(run_dir: str | Path, step: str) -> DictConfig:
    """The curriculum's config for a run, as ``step`` of it was made.

    The curriculum's config for the run's stored task and seed, with the values ``step``
    stored in ``<run_dir>/<step>/config.yaml`` merged on top; keys added to the recipes since
    (:data:`ADDED_KEYS`) take the value that behaves as the code did then. What tools that
    load a finished step (``benchmarks/pi_safe_alone.py``, ``pi_free_episodes.py``) rebuild
    its networks from.

    Args:
        run_dir (str or Path): a curriculum run dir.
        step (str): ``"step1_free"``, ``"step2_safeguard"`` or ``"step3_mixture"``.
    """
    path = Path(run_dir) / step / "config.yaml"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no stored config; has step {step!r} run in {run_dir}?")
    stored = OmegaConf.load(path)
    overrides = [f"task={stored.env.task}", f"seed={stored.seed}", f"run_dir={run_dir}"]
    cfg = OmegaConf.merge(compose_recipe_config("curriculum", overrides), stored)
    for key, neutral in ADDED_KEYS.items():
        if OmegaConf.select(stored, key) is None:
            OmegaConf.update(cfg, key, neutral)
    return cfg
