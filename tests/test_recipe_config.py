"""The recipes' whole-config validation and their stored configs (issue 16, items 3 and 4)."""

import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from recipes.common import (
    CURRICULUM_STEPS,
    SCHEMAS,
    STEP_KEYS,
    ConfigError,
    DamagedRunError,
    check_recipe_config,
    check_stored_config,
    compose_recipe_config,
    validate_config,
)
from recipes.common.config_check import Schema, integer, one_of
from torchrl_safe.envs import TASKS

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
CONFIGS = {
    "curriculum": RECIPES / "curriculum" / "config.yaml",
    "cpo": RECIPES / "cpo" / "config.yaml",
    "ppo_lagrangian": RECIPES / "ppo_lagrangian" / "config.yaml",
    "compare": RECIPES / "compare" / "config.yaml",
    "ablations": RECIPES / "curriculum" / "ablations.yaml",  # extends the curriculum's
    # chapter 3
    **{
        name: RECIPES / "model_learning" / f"{name}.yaml"
        for name in ("train_vs_val", "me_trpo", "random_data", "mbpo", "exploration")
    },
}


def load(recipe, *overrides):
    """A recipe's config as hydra composes it (defaults, task group) from these overrides."""
    return compose_recipe_config(recipe, list(overrides))


def refusal(recipe, *overrides) -> str:
    with pytest.raises(ConfigError) as info:
        check_recipe_config(load(recipe, *overrides), recipe=recipe)
    return str(info.value)


# -- validation ------------------------------------------------------------------------------
@pytest.mark.parametrize("recipe", sorted(CONFIGS))
def test_every_shipped_config_passes_and_matches_its_schema_key_for_key(recipe):
    # passing means: no key the schema lacks, no schema key the file lacks, all values fine
    check_recipe_config(load(recipe), recipe=recipe)
    assert set(SCHEMAS) == set(CONFIGS)


@pytest.mark.parametrize(
    "override, expected",
    [
        ("planner.num_candidates=-5", "planner.num_candidates=-5: must be an int >= 1"),
        ("safeguard.rounds=0", "safeguard.rounds=0: must be an int >= 1"),
        (
            "planner.proposal=bogus",
            "planner.proposal='bogus': must be one of 'free', 'uniform'",
        ),
        ("collector.frames_per_batch=0", "collector.frames_per_batch=0: must be an int >= 1"),
        ("mixture.safe_class_weight=0", "mixture.safe_class_weight=0: must be a real > 0"),
        ("mixture.beta=1.5", "mixture.beta=1.5: must be a real in [0, 1]"),
        ("dynamics.val_fraction=1.0", "dynamics.val_fraction=1.0: must be a real in (0, 1)"),
        ("planner.open_loop=1", "planner.open_loop=1: must be true or false"),
        ("network.hidden_sizes=[64,0]", "network.hidden_sizes=[64, 0]: must be a list of ints"),
        ("eval.episodes=2.5", "eval.episodes=2.5: must be an int >= 1"),
        ("resume=always", "resume='always': must be one of 'auto', 'force'"),
        ("logger.backend=mlflow", "'csv', 'wandb', 'tensorboard', '', null"),
        ("env.device=gpu0", "env.device='gpu0': must be null or a torch device"),
        (
            "collector.init_random_frames=40000",
            "collector.init_random_frames=40000, collector.total_frames=30000: "
            "collector.init_random_frames must be <= collector.total_frames",
        ),
        ("optim.utd_ratio=0.001", "SAC updates per batch must be >= 1"),
    ],
)
def test_curriculum_defects_are_refused_before_any_work(override, expected):
    assert expected in refusal("curriculum", override)


def test_accepted_tasks_and_activations_come_from_the_code_that_reads_them():
    message = refusal("curriculum", "env.task=pendulum", "network.activation=gelu")
    tasks = ", ".join(repr(t) for t in sorted(TASKS))
    assert f"env.task='pendulum': must be one of {tasks}" in message
    assert "network.activation='gelu': must be one of 'elu', 'relu', 'silu', 'tanh'" in message


@pytest.mark.parametrize("recipe", ["cpo", "ppo_lagrangian"])
@pytest.mark.parametrize("frames", [0, -4000])
def test_baselines_refuse_non_positive_total_frames(recipe, frames):
    message = refusal(recipe, f"collector.total_frames={frames}")
    assert f"collector.total_frames={frames}: must be an int >= 1" in message


@pytest.mark.parametrize("recipe", ["cpo", "ppo_lagrangian"])
def test_baselines_frames_per_batch_rules_moved_into_the_schema(recipe):
    assert "collector.frames_per_batch=0: must be an int >= 1" in refusal(
        recipe, "collector.frames_per_batch=0"
    )  # a named error, not a ZeroDivisionError
    message = refusal(recipe, "collector.frames_per_batch=2001")
    assert "collector.frames_per_batch=2001, env.num_envs=4" in message
    assert "must be a multiple of num_envs" in message
    message = refusal(recipe, "collector.frames_per_batch=600000")
    assert "collector.frames_per_batch must be <= collector.total_frames" in message


def test_ppo_lagrangian_multiplier_choice():
    message = refusal("ppo_lagrangian", "constraint.multiplier=adam")
    assert "constraint.multiplier='adam': must be one of 'dual', 'pid'" in message


def test_one_error_names_every_bad_key():
    message = refusal(
        "curriculum",
        "planner.num_candidates=-5",
        "safeguard.rounds=0",
        "planner.proposal=bogus",
        "mixture.epochs=-1",
    )
    assert message.startswith("curriculum: 4 bad config keys (nothing has run):")
    for key in ("planner.num_candidates", "safeguard.rounds", "planner.proposal", "mixture.epochs"):
        assert key in message


def test_unknown_missing_and_unresolvable_keys_are_named():
    # a misspelt key added to the config ("+": hydra itself refuses unknown keys otherwise)
    cfg = load("curriculum", "+planner.num_candidate=5")
    OmegaConf.set_struct(cfg, False)
    del cfg.safeguard.epochs
    cfg.mixture.horizon = "${planner.nowhere}"
    with pytest.raises(ConfigError) as info:
        check_recipe_config(cfg, recipe="curriculum")
    message = str(info.value)
    assert "planner.num_candidate: unknown key (the curriculum recipe does not read it)" in message
    assert "safeguard.epochs: missing (must be an int >= 1)" in message
    assert "mixture.horizon: cannot be read" in message


def test_interpolations_are_checked_resolved():
    # replay_buffer.size is ${collector.total_frames}: the resolved value is what is checked
    assert "replay_buffer.size=-3: must be an int >= 1" in refusal(
        "curriculum", "collector.total_frames=-3"
    )


def test_switch_sequences_need_room_for_every_one_switch_sequence():
    message = refusal(
        "curriculum",
        "mixture.sequences=switches",
        "mixture.horizon=10",
        "mixture.num_candidates=19",
    )
    assert "2 * mixture.horizon without detours" in message
    assert "mixture.sequences='sobol': must be one of 'random', 'switches'" in refusal(
        "curriculum", "mixture.sequences=sobol"
    )
    cfg = load("curriculum", "mixture.sequences=switches", "mixture.horizon=10")
    check_recipe_config(cfg, recipe="curriculum")  # the default 64 candidates are enough
    # with two detours, 4 sub-policies: 4 + 12 (k - 1) one-switch sequences
    racecar = ("task=racecar", "mixture.detours=[60,-60]", "mixture.sequences=switches")
    message = refusal("curriculum", *racecar, "mixture.horizon=4", "mixture.num_candidates=39")
    assert "P = 2 + len(mixture.detours) sub-policies" in message
    check_recipe_config(
        load("curriculum", *racecar, "mixture.horizon=4", "mixture.num_candidates=40"),
        recipe="curriculum",
    )
    message = refusal("curriculum", *racecar[:2], "mixture.num_candidates=3")
    assert "mixture.num_candidates must be >= 2 + len(mixture.detours)" in message


@pytest.mark.parametrize(
    "detours, accepted",
    [
        ("[]", True),
        ("[60,-60]", True),
        ("[180]", True),
        ("[0]", False),  # pi_free itself
        ("[60,60]", False),  # the same sub-policy twice
        ("[-180]", False),  # 180 already
        ("[270]", False),
        ("60", False),
    ],
)
def test_detours_are_distinct_nonzero_angles(detours, accepted):
    overrides = ("task=racecar", f"mixture.detours={detours}")
    if accepted:
        check_recipe_config(load("curriculum", *overrides), recipe="curriculum")
    else:
        message = refusal("curriculum", *overrides)
        assert "mixture.detours=" in message
        assert "must be a list of distinct, nonzero degrees in (-180, 180]" in message


def test_detours_need_a_task_with_a_goal():
    message = refusal("curriculum", "mixture.detours=[60,-60]")  # Reacher
    assert "mixture.detours needs a task with a goal (racecar)" in message
    assert "use mixture.detours=[]" in message


def test_compare_config_rules():
    message = refusal(
        "compare",
        "seeds=[0,1]",
        "curriculum.run_dir=runs/cur",
        "aggregate=median",
        "baselines.cpo.enabled=maybe",
    )
    assert "curriculum.run_dir must contain '{seed}' when comparing several seeds" in message
    assert "aggregate='median': must be one of 'mean', 'per_seed'" in message
    assert "baselines.cpo.enabled='maybe': must be true or false" in message
    message = refusal(
        "compare", "seeds=[0,1]", "curriculum.results=[a]", "baselines.cpo.results=docs/x"
    )
    assert "curriculum.results must list one committed run per seed, or be null" in message
    assert "baselines.cpo.results='docs/x': must be null or a list of strings" in message
    check_recipe_config(
        load("compare", "seeds=[0,1]", "curriculum.run_dir='c_{seed}'"), recipe="compare"
    )


def test_validate_config_with_a_small_schema():
    schema = Schema({"a": integer(minimum=0), "b.c": one_of("x", "y")})
    validate_config(OmegaConf.create({"a": 0, "b": {"c": "x"}}), schema, recipe="toy")
    with pytest.raises(ConfigError, match=r"toy: 1 bad config key .*\n  b.c='z': must be one of"):
        validate_config(OmegaConf.create({"a": 0, "b": {"c": "z"}}), schema, recipe="toy")


# -- stored configs --------------------------------------------------------------------------
def start(run_dir, step, *overrides, recipe="curriculum", steps=None, resume="auto"):
    """What a step's run(cfg) does first; then the step 'starts' (leaves a checkpoint)."""
    cfg = load(recipe, f"run_dir={run_dir}", f"resume={resume}", *overrides)
    check_recipe_config(cfg, recipe=recipe, steps=steps or [step], store=step)
    (Path(run_dir) / step / "checkpoint.pt").touch()


def stored(run_dir, step):
    return OmegaConf.load(Path(run_dir) / step / "config.yaml")


def test_a_step_stores_only_the_sections_its_results_depend_on(tmp_path):
    start(tmp_path, "step1_free", "collector.total_frames=4000")
    conf = stored(tmp_path, "step1_free")
    assert conf.collector.total_frames == 4000 and conf.replay_buffer.size == 4000  # resolved
    assert set(conf.keys()) == {
        "seed", "env", "collector", "replay_buffer", "optim", "network", "dynamics", "eval"
    }  # fmt: skip
    assert set(conf.network.keys()) == {
        "hidden_sizes",
        "activation",
        "task_features",
        "free_inputs",
    }
    assert set(conf.eval.keys()) == {"episodes"}  # eval.checkpoint_every is not a result
    assert sorted(p.name for p in (tmp_path / "step1_free").iterdir()) == [
        "checkpoint.pt",
        "config.yaml",
    ]


def test_a_changed_config_refuses_naming_every_key_then_force_goes_on(tmp_path):
    start(tmp_path, "step1_free", "collector.total_frames=4000")
    before = (tmp_path / "step1_free" / "config.yaml").read_text()
    changed = ["collector.total_frames=8000", "network.hidden_sizes=[32]", "seed=3"]
    cfg = load("curriculum", f"run_dir={tmp_path}", *changed)
    with pytest.raises(ConfigError) as info:
        check_recipe_config(cfg, recipe="curriculum", steps=["step1_free"], store="step1_free")
    message = str(info.value)
    assert "step1_free: collector.total_frames: 4000 -> 8000" in message
    assert "step1_free: network.hidden_sizes: [256, 256] -> [32]" in message
    assert "step1_free: seed: 0 -> 3" in message
    assert "replay_buffer.size: 4000 -> 8000" in message  # the interpolation follows
    assert "Use a new run_dir" in message and "resume=force" in message
    assert (tmp_path / "step1_free" / "config.yaml").read_text() == before  # untouched

    cfg.resume = "force"
    with pytest.warns(UserWarning, match="resume=force") as record:
        check_recipe_config(cfg, recipe="curriculum", steps=["step1_free"], store="step1_free")
    assert "collector.total_frames: 4000 -> 8000" in str(record[0].message)
    assert stored(tmp_path, "step1_free").collector.total_frames == 8000  # the new values
    assert not list((tmp_path / "step1_free").glob("*.tmp"))
    cfg.resume = "auto"  # the forced values are now the stored ones
    check_recipe_config(cfg, recipe="curriculum", steps=["step1_free"], store="step1_free")


def test_logging_debug_and_resume_keys_are_never_compared(tmp_path):
    start(tmp_path, "step1_free")
    cfg = load(
        "curriculum",
        f"run_dir={tmp_path}",
        "logger.backend=''",
        "debug.stop_after_frames=100",
        "eval.checkpoint_every=5",
        "resume=auto",
    )
    check_recipe_config(cfg, recipe="curriculum", steps=["step1_free"], store="step1_free")


def test_a_step_that_has_not_started_just_stores(tmp_path):
    cfg = load("curriculum", f"run_dir={tmp_path}")
    check_recipe_config(
        cfg, recipe="curriculum", steps=["step2_safeguard"], store="step2_safeguard"
    )
    # it failed before leaving anything (say, Step I was missing): a new config is no conflict
    cfg.planner.num_candidates = 64
    check_recipe_config(
        cfg, recipe="curriculum", steps=["step2_safeguard"], store="step2_safeguard"
    )
    assert stored(tmp_path, "step2_safeguard").planner.num_candidates == 64
    # an older run dir without a stored config is not refused either
    (tmp_path / "step1_free").mkdir()
    (tmp_path / "step1_free" / "checkpoint.pt").touch()
    check_recipe_config(cfg, recipe="curriculum", steps=["step1_free"], store="step1_free")
    assert (tmp_path / "step1_free" / "config.yaml").exists()


def test_changing_step3_keys_refuses_only_step3(tmp_path):
    start(tmp_path, "step1_free")
    start(tmp_path, "step2_safeguard", steps=["step1_free", "step2_safeguard"])
    changed = load("curriculum", f"run_dir={tmp_path}", "mixture.rounds=9")
    # Step III has not started: the curriculum's check of all three steps passes
    check_recipe_config(changed, recipe="curriculum", steps=CURRICULUM_STEPS)
    start(tmp_path, "step3_mixture", steps=CURRICULUM_STEPS)  # with Reacher's mixture.rounds=3
    # Steps I and II (run alone, or by the curriculum) are not refused...
    for step, steps in [("step1_free", ["step1_free"]), ("step2_safeguard", CURRICULUM_STEPS[:2])]:
        check_recipe_config(changed, recipe="curriculum", steps=steps, store=step)
    # ...but the curriculum refuses before Step I runs, naming Step III's key alone
    with pytest.raises(ConfigError) as info:
        check_recipe_config(changed, recipe="curriculum", steps=CURRICULUM_STEPS)
    assert "step3_mixture: mixture.rounds: 3 -> 9" in str(info.value)
    assert "step1_free:" not in str(info.value) and "step2_safeguard:" not in str(info.value)


def test_a_downstream_step_checks_the_steps_whose_artifacts_it_loads(tmp_path):
    start(tmp_path, "step1_free")
    cfg = load("curriculum", f"run_dir={tmp_path}", "dynamics.hidden_sizes=[64]")
    # Step II, run alone and not started, would load a model of another size: refused
    with pytest.raises(ConfigError, match=r"step1_free: dynamics.hidden_sizes: \[200, 200, 200\]"):
        check_recipe_config(
            cfg,
            recipe="curriculum",
            steps=["step1_free", "step2_safeguard"],
            store="step2_safeguard",
        )
    assert not (tmp_path / "step2_safeguard").exists()  # refused before storing anything


def test_step3_ignores_the_step2_only_planner_keys(tmp_path):
    start(tmp_path, "step3_mixture", steps=["step3_mixture"])
    cfg = load("curriculum", f"run_dir={tmp_path}", "planner.proposal_noise=0.1")
    check_recipe_config(cfg, recipe="curriculum", steps=["step3_mixture"], store="step3_mixture")
    cfg.planner.safety_margin = 0.5  # Step III's safety checks read this one
    with pytest.raises(ConfigError, match="planner.safety_margin: 0.02 -> 0.5"):
        check_recipe_config(cfg, recipe="curriculum", steps=["step3_mixture"])


def test_a_finished_step_keeps_its_stored_config_when_forced(tmp_path):
    start(tmp_path, "step1_free")
    (tmp_path / "step1_free" / "done.json").write_text("{}")
    cfg = load("curriculum", f"run_dir={tmp_path}", "eval.episodes=3", "resume=force")
    with pytest.warns(UserWarning, match="eval.episodes: 40 -> 3"):  # Reacher's task file: 40
        check_recipe_config(cfg, recipe="curriculum", steps=["step1_free"], store="step1_free")
    assert stored(tmp_path, "step1_free").eval.episodes == 40  # what made its results


@pytest.mark.parametrize("recipe", ["cpo", "ppo_lagrangian"])
def test_baselines_compare_everything_but_where_and_how_they_log(tmp_path, recipe):
    start(tmp_path, recipe, recipe=recipe)
    same = load(recipe, f"run_dir={tmp_path}", "num_threads=2", "logger.backend=tensorboard")
    check_recipe_config(same, recipe=recipe, steps=[recipe], store=recipe)
    changed = load(recipe, f"run_dir={tmp_path}", "eval.every_batches=3", "optim.gamma=0.9")
    with pytest.raises(ConfigError) as info:
        check_recipe_config(changed, recipe=recipe, steps=[recipe], store=recipe)
    assert f"{recipe}: eval.every_batches: 10 -> 3" in str(info.value)
    assert f"{recipe}: optim.gamma: 0.99 -> 0.9" in str(info.value)
    assert set(stored(tmp_path, recipe).keys()) == set(STEP_KEYS[recipe])


@pytest.mark.parametrize("damage", ["unparsable", "cut short", "emptied"])
def test_a_damaged_stored_config_is_named_and_force_replaces_it(tmp_path, damage):
    start(tmp_path, "step1_free")
    path = tmp_path / "step1_free" / "config.yaml"
    text = path.read_text()
    path.write_text(
        {"unparsable": "seed: [unclosed\n", "cut short": text[: len(text) // 2]}.get(damage, "")
    )
    cfg = load("curriculum", f"run_dir={tmp_path}")
    match = "step1_free/config.yaml: the stored config (cannot be read|is cut short)"
    with pytest.raises(DamagedRunError, match=match):
        check_recipe_config(cfg, recipe="curriculum", steps=["step1_free"], store="step1_free")
    cfg.resume = "force"
    with pytest.warns(UserWarning, match="replaced"):
        check_recipe_config(cfg, recipe="curriculum", steps=["step1_free"], store="step1_free")
    assert path.read_text() == text


def test_check_stored_config_arguments(tmp_path):
    cfg = OmegaConf.create({"seed": 0})
    with pytest.raises(ValueError, match="resume must be one of 'auto', 'force'"):
        check_stored_config(tmp_path, cfg, {"s": ["seed"]}, resume="yes")
    with pytest.raises(ValueError, match="store must be None or one of the steps"):
        check_stored_config(tmp_path, cfg, {"s": ["seed"]}, store="t")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing to warn about on a first start
        check_stored_config(tmp_path, cfg, {"s": ["seed"]}, store="s")


# -- the scripts refuse at once --------------------------------------------------------------
@pytest.mark.parametrize(
    "script, override, key",
    [
        ("curriculum/curriculum.py", "planner.num_candidates=-5", "planner.num_candidates"),
        ("cpo/cpo.py", "collector.total_frames=0", "collector.total_frames"),
    ],
)
def test_script_with_a_bad_override_exits_at_once_writing_nothing(tmp_path, script, override, key):
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(RECIPES / script), f"run_dir={run_dir}", override]
    began = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    seconds = time.perf_counter() - began
    assert out.returncode != 0
    assert f"{override}: must be an int >= 1" in out.stderr
    assert key in out.stderr and "Traceback" not in out.stdout
    # only hydra's own output folder, which hydra creates before the recipe is called
    found = sorted(p.name for p in run_dir.iterdir()) if run_dir.exists() else []
    assert found in ([], ["hydra"]), found
    assert seconds < 60, seconds  # start-up time only: the check comes before any work


def test_the_ablations_check_their_own_section_and_the_curriculum_keys():
    message = refusal(
        "ablations",
        "ablation.combined_weights=[]",
        "ablation.ppo_switch.frames_per_batch=999",
        "planner.num_candidates=0",
    )
    assert "ablation.combined_weights=[]: must be a non-empty list of reals > 0" in message
    assert "frames_per_batch must be a multiple of its num_envs" in message
    assert "planner.num_candidates=0: must be an int >= 1" in message


# -- task groups -----------------------------------------------------------------------------
@pytest.mark.parametrize("recipe", ["curriculum", "ablations", "cpo", "ppo_lagrangian"])
@pytest.mark.parametrize("task", sorted(TASKS))
def test_task_group_sets_the_task_and_its_settings(recipe, task):
    cfg = load(recipe, f"task={task}")
    assert cfg.env.task == task and cfg.env.settings == task
    check_recipe_config(cfg, recipe=recipe)


def test_task_groups_differ_where_the_tasks_need_it():
    reacher, racecar, ant = (load("curriculum", f"task={t}") for t in ("reacher", "racecar", "ant"))
    assert reacher.collector.total_frames < racecar.collector.total_frames
    assert racecar.collector.total_frames <= ant.collector.total_frames
    assert load("curriculum").env.task == "reacher"  # no task=...: the Reacher job


def test_env_task_alone_is_refused_naming_the_task_group():
    message = refusal("curriculum", "env.task=racecar")
    assert "env.task must equal env.settings" in message
    assert "task=<name>" in message
    assert "env.task must equal env.settings" in refusal("cpo", "env.task=ant")


def test_ablations_take_the_curriculum_task_group():
    cfg = load("ablations", "task=racecar")
    assert cfg.collector.total_frames == load("curriculum", "task=racecar").collector.total_frames
    assert "ablation" in cfg


@pytest.mark.parametrize(
    "made_with, stored_line, changed, refused",
    [
        # as stored by the code before safeguard.prior_states existed (0: no prior)
        (
            [],
            "  prior_states: 0\n",
            "safeguard.prior_states=100",
            r"safeguard.prior_states: 0 -> 100",
        ),
        # before safeguard.imagined_states existed (0: real states only; Ant's task file's)
        (
            ["task=ant"],
            "  imagined_states: 0\n",
            "safeguard.imagined_states=100",
            r"safeguard.imagined_states: 0 -> 100",
        ),
        # before network.safe_inputs existed (task: pi_free's inputs)
        ([], "  safe_inputs: task\n", None, None),
    ],
)
def test_a_run_stored_before_an_added_key_resumes_as_if_it_held_its_neutral_value(
    tmp_path, made_with, stored_line, changed, refused
):
    start(tmp_path, "step1_free", *made_with)
    start(tmp_path, "step2_safeguard", *made_with, steps=["step1_free", "step2_safeguard"])
    path = tmp_path / "step2_safeguard" / "config.yaml"
    text = path.read_text()
    assert stored_line in text
    path.write_text(text.replace(stored_line, ""))
    check_recipe_config(
        load("curriculum", f"run_dir={tmp_path}", *made_with),
        recipe="curriculum",
        steps=CURRICULUM_STEPS,
    )  # the added key's neutral value is what that run did
    if changed is not None:
        with pytest.raises(ConfigError, match=refused):
            check_recipe_config(
                load("curriculum", f"run_dir={tmp_path}", *made_with, changed),
                recipe="curriculum",
                steps=CURRICULUM_STEPS,
            )


@pytest.mark.parametrize(
    "made_with, stored_line, changed",
    [
        # before replay_buffer.hindsight_ratio existed (0: plain replay); Racecar's is 0.5 now
        (
            ["task=racecar", "replay_buffer.hindsight_ratio=0.0"],
            "  hindsight_ratio: 0.0\n",
            "replay_buffer.hindsight_ratio=0.5",
        ),
        # before network.free_inputs existed (task: the raw entries)
        (
            ["task=ant", "network.free_inputs=task"],
            "  free_inputs: task\n",
            "network.free_inputs=egocentric",
        ),
    ],
)
def test_a_step1_stored_before_an_added_key_resumes_as_if_it_held_its_neutral_value(
    tmp_path, made_with, stored_line, changed
):
    start(tmp_path, "step1_free", *made_with)
    path = tmp_path / "step1_free" / "config.yaml"
    text = path.read_text()
    assert stored_line in text
    path.write_text(text.replace(stored_line, ""))
    steps = ["step1_free"]
    check_recipe_config(
        load("curriculum", f"run_dir={tmp_path}", *made_with), recipe="curriculum", steps=steps
    )
    key, value = changed.split("=")
    with pytest.raises(ConfigError, match=rf"{key}: \S+ -> '?{value}"):
        check_recipe_config(
            load("curriculum", f"run_dir={tmp_path}", made_with[0], changed),
            recipe="curriculum",
            steps=steps,
        )


def test_safe_and_choice_inputs_are_checked_against_the_task_before_any_work():
    assert load("curriculum", "task=racecar").network.safe_inputs == "safety"
    assert load("curriculum", "task=reacher").network.safe_inputs == "task"
    message = refusal("curriculum", "network.safe_inputs=sorted")
    assert "network.safe_inputs='sorted': must be one of 'task', 'safety'" in message
    message = refusal("curriculum", "task=ant", "network.safe_inputs=safety")
    assert "network.safe_inputs=safety needs a task with safety features (racecar)" in message
    assert "network.safe_inputs=task" in message
    assert load("curriculum", "task=racecar").network.choice_inputs == "egocentric"
    assert load("curriculum", "task=ant").network.choice_inputs == "task"
    message = refusal("curriculum", "network.choice_inputs=egocentric")
    assert "network.choice_inputs=egocentric needs a task with choice features" in message
    message = refusal("ablations", "network.choice_inputs=goal")
    assert "network.choice_inputs='goal': must be one of 'task', 'egocentric'" in message


def test_stored_step_config_rebuilds_a_step_as_it_was_made(tmp_path):
    from recipes.common import stored_step_config

    start(tmp_path, "step1_free", "task=racecar", "seed=3")
    start(
        tmp_path, "step2_safeguard", "task=racecar", "seed=3", "safeguard.epochs=7",
        steps=["step1_free", "step2_safeguard"],
    )  # fmt: skip
    path = tmp_path / "step2_safeguard" / "config.yaml"
    # as stored before safeguard.imagined_states existed
    path.write_text(path.read_text().replace("  imagined_states: 2000\n", ""))
    cfg = stored_step_config(tmp_path, "step2_safeguard")
    assert (cfg.env.task, cfg.seed, cfg.safeguard.epochs) == ("racecar", 3, 7)
    assert cfg.safeguard.imagined_states == 0  # what that code did
    assert cfg.network.safe_inputs == "safety"  # the task file's own value
    with pytest.raises(FileNotFoundError, match="step3_mixture"):
        stored_step_config(tmp_path, "step3_mixture")
