"""The MBPO recipe (Figures 3.3-3.4) end to end with tiny overrides on Swimmer: interrupted,
resumed and equal to an uninterrupted run, and its config refused before any work when a value
is bad."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from recipes.common.config_check import ConfigError
from recipes.common.config_schemas import check_recipe_config, compose_recipe_config

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "recipes" / "model_learning" / "mbpo.py"

TINY = [
    "env.env_id=Swimmer-v5",  # the cheapest simulator of the three
    "collector.total_steps=300",
    "collector.init_random_steps=100",
    "collector.steps_per_epoch=100",
    "model.hidden_sizes=[16]",
    "model.ensemble_size=2",
    "model.max_epochs=2",
    "model.train_every=50",
    "rollout.per_step=4",
    "rollout.branch_every=10",
    "rollout.horizon_schedule=[1,2,1,2]",  # k = 1, then 2 in the last epoch
    "rollout.retain_epochs=1",
    "sac.hidden_sizes=[16]",
    "sac.utd=1",
    "sac.batch_size=20",
    "sac.target_entropy=-1.0",
    "eval.horizon=30",
]
TIMERS = ("env_s", "model_s", "rollout_s", "sac_s", "eval_s", "checkpoint_s")


def run(*args, expect=0):
    out = subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300, cwd=ROOT
    )
    assert out.returncode == expect, out.stdout[-3000:] + out.stderr[-3000:]
    return out.stdout


def read(step, name):
    return json.loads((step / name).read_text())


def test_interrupted_run_resumes_and_equals_an_uninterrupted_one(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    out = run(f"run_dir={a}", *TINY, "debug.stop_after_iterations=2", expect=3)
    assert "stopping here" in out
    first = read(a / "mbpo", "curve.json")
    assert [r["epoch"] for r in first] == [1, 2]
    assert (a / "mbpo" / "checkpoint.pt").exists() and not (a / "mbpo" / "done.json").exists()

    out = run(f"run_dir={a}", *TINY)
    assert "resuming at epoch 2 (200 real steps)" in out
    curve, fits = read(a / "mbpo", "curve.json"), read(a / "mbpo", "fits.json")
    assert curve[:2] == first  # the interrupted invocation's epochs are kept
    assert [r["real_steps"] for r in curve] == [100, 200, 300]
    assert [r["horizon"] for r in curve] == [1, 1, 2]
    # a refit every 50 real steps from the end of the random ones: 100, 150, ..., 300
    assert [f["real_steps"] for f in fits] == [100, 150, 200, 250, 300]
    assert all(math.isfinite(f["val_loss"]) and f["val_mse"] > 0 for f in fits)
    # 4 starts per step, branched every 10 steps, 1 step each until the last epoch (2 steps);
    # the model buffer keeps one epoch of them (retain_epochs=1: 4 * 100 * k rows)
    assert curve[1]["model_rows"] == 400 and curve[2]["model_rows"] == 800
    for r in curve:
        assert math.isfinite(r["eval_return"])
    assert all(math.isfinite(r["loss_qvalue"]) for r in curve)

    run(f"run_dir={b}", *TINY)  # uninterrupted
    strip = lambda c: [{k: v for k, v in r.items() if k not in TIMERS} for r in c]  # noqa: E731
    assert strip(read(b / "mbpo", "curve.json")) == strip(curve)
    assert read(b / "mbpo", "fits.json") == fits

    summary = read(a / "mbpo", "done.json")
    assert summary["real_steps"] == 300 and summary["epochs"] == 3
    assert summary["final_eval_return"] == curve[-1]["eval_return"]
    assert summary["eval_return_at"] == {str(r["real_steps"]): r["eval_return"] for r in curve}
    assert summary["final_val_loss"] == fits[-1]["val_loss"]
    assert set(summary["time_s"]) == set(TIMERS)
    assert summary["steps_per_s"] == pytest.approx(300 / summary["loop_s"])
    assert sum(summary["time_share"].values()) == pytest.approx(1.0)
    for name in ("mbpo.png", "policy.pt"):
        assert (a / "mbpo" / name).exists()
    assert not (a / "mbpo" / "checkpoint.pt").exists()
    assert "already done" in run(f"run_dir={a}", *TINY)


@pytest.mark.parametrize(
    "override, key",
    [
        ("env.env_id=HalfCheetah-v4", "env.env_id"),
        ("sac.real_ratio=1.5", "sac.real_ratio"),
        ("sac.target_entropy=low", "sac.target_entropy"),
        ("rollout.horizon_schedule=[5,2,1,4]", "rollout.horizon_schedule"),
        ("collector.steps_per_epoch=300", "collector.total_steps"),  # 20,000 % 300 != 0
        ("model.train_every=300", "collector.init_random_steps"),  # 5,000 % 300 != 0
        ("rollout.branch_every=300", "model.train_every"),  # 500 % 300 != 0
    ],
)
def test_bad_values_are_refused_before_any_work(tmp_path, override, key):
    cfg = compose_recipe_config("mbpo", [f"run_dir={tmp_path}", override])
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        check_recipe_config(cfg, recipe="mbpo")
    assert not any(tmp_path.iterdir())  # nothing written


def test_bad_override_fails_the_script_naming_the_key(tmp_path):
    out = subprocess.run(
        [sys.executable, str(SCRIPT), f"run_dir={tmp_path}", "sac.utd=0"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert out.returncode != 0 and "sac.utd=0" in out.stderr + out.stdout
    assert not (tmp_path / "mbpo").exists()
