"""CPO and PPO-Lagrangian recipes end to end (tiny, with a resume), and the comparison plots."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from recipes.common import (
    CostSum,
    OnPolicyCurve,
    find_violation_counter,
    make_onpolicy_env,
    steps_to_limit,
)
from recipes.common.compare import (
    load_baseline_results,
    load_baseline_run,
    load_curriculum_results,
    load_curriculum_run,
    plot_curriculum_rewards,
)
from torchrl_safe.envs import make_env
from torchrl_safe.objectives import CPO_CASES

ROOT = Path(__file__).resolve().parents[2]
RECIPES = ROOT / "recipes"

TINY = [
    "collector.total_frames=400",
    "collector.frames_per_batch=200",  # 2 envs x 100 steps: two whole Reacher episodes each
    "env.num_envs=2",
    "network.hidden_sizes=[16]",
    "eval.episodes=1",
    "eval.every_batches=1",
]
CPO_TINY = [*TINY, "optim.critic_epochs=1", "optim.cg_iters=3"]
PPO_TINY = [*TINY, "optim.ppo_epochs=1", "optim.mini_batch_size=100"]


def run(script, *args):
    cmd = [sys.executable, str(RECIPES / script), *args]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out.stdout


@pytest.mark.parametrize(
    "script, overrides, step",
    [
        ("cpo/cpo.py", CPO_TINY, "cpo"),
        ("ppo_lagrangian/ppo_lagrangian.py", PPO_TINY, "ppo_lagrangian"),
    ],
)
def test_recipe_interrupted_then_resumed(tmp_path, script, overrides, step):
    args = [f"run_dir={tmp_path}", *overrides]
    out = run(script, *args, "debug.stop_after_frames=200")
    assert "stopping after 200 frames" in out
    assert not (tmp_path / "summary.json").exists()
    assert (tmp_path / step / "checkpoint.pt").exists()
    first = json.loads((tmp_path / "curve.json").read_text())  # written at every checkpoint
    assert [p["steps"] for p in first] == [200]
    # the checkpoint holds the ViolationCounter's per-env totals: the curve's count is theirs
    checkpoint = torch.load(tmp_path / step / "checkpoint.pt", weights_only=False)
    counted = checkpoint["violation_counter"]["total_violations"]
    assert counted.shape == (2,) and float(counted.sum()) == first[0]["cumulative_violations"]

    out = run(script, *args)
    assert "resuming at 200 frames (1 batches)" in out
    curve = json.loads((tmp_path / "curve.json").read_text())
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert curve[0] == first[0]  # the interrupted invocation's batch is kept as it was
    assert [p["steps"] for p in curve] == [200, 400]
    for point in curve:
        assert {"steps", "return", "episode_cost", "cumulative_violations"} <= point.keys()
        assert point["episodes"] == 4  # 2 envs x 2 episodes of 50 steps per batch
    assert curve[1]["cumulative_violations"] >= curve[0]["cumulative_violations"]
    assert summary["real_steps"] == 400 and summary["batches"] == 2
    assert summary["cumulative_violations"] == curve[-1]["cumulative_violations"]
    assert summary["final_return"] == curve[-1]["return"]
    assert summary["steps_to_limit"] == steps_to_limit(
        curve, summary["cost_limit"], summary["stay_batches"]
    )
    assert len(summary["eval_curve"]) == 2 and summary["final_eval_return"] is not None
    assert not (tmp_path / step / "checkpoint.pt").exists()  # superseded by the artifacts
    assert (tmp_path / step / "done.json").exists() and (tmp_path / step / "policy.pt").exists()
    assert (tmp_path / "logs" / step / "scalars" / "train").is_dir()  # CSV logs by default
    if step == "cpo":
        assert all(p["case"] in CPO_CASES and p["kl"] >= 0 for p in curve)
    else:
        assert all(p["lagrange_multiplier"] >= 0 for p in curve)
        assert summary["final_lagrange_multiplier"] == pytest.approx(
            curve[-1]["lagrange_multiplier"]
        )


def test_steps_to_limit_needs_n_batches_in_a_row_at_or_under_the_limit():
    curve = [{"steps": s, "episode_cost": c} for s, c in [(10, 2), (20, 1), (30, 1), (40, 0)]]
    assert steps_to_limit(curve, cost_limit=1.0, stay_batches=3) == 20  # <= counts as under
    assert steps_to_limit(curve, cost_limit=0.5, stay_batches=1) == 40
    assert steps_to_limit(curve, cost_limit=0.5, stay_batches=2) is None  # not long enough
    with pytest.raises(ValueError, match="stay_batches"):
        steps_to_limit(curve, 1.0, 0)


def test_curve_reads_episode_costs_and_violations_from_the_env_transforms():
    curve = OnPolicyCurve(cost_limit=1.0, stay_batches=1)

    def batch(cost, episode_cost, total, done):
        done = torch.tensor([done]).unsqueeze(-1)
        reward = torch.full_like(done, -1.0, dtype=torch.float32)
        nxt = {
            "cost": torch.tensor([cost]),
            "episode_cost": torch.tensor([episode_cost]),
            "total_violations": torch.tensor([total]),
            "done": done,
            "episode_reward": reward,
        }
        return TensorDict({"next": nxt}, [1, len(cost)])

    first = curve.record(batch([1.0, 1.0, 0.0], [1.0, 2.0, 0.0], [1, 2, 2], [False, True, False]))
    assert first["episode_cost"] == 2.0 and first["episodes"] == 1
    assert first["cumulative_violations"] == 2.0
    # the running sum of the open episode is the env's (RewardSum's), carried across batches
    second = curve.record(batch([1.0, 1.0, 0.0], [1.0, 2.0, 0.0], [3, 4, 4], [False, True, False]))
    assert second["episode_cost"] == 2.0 and second["cumulative_violations"] == 4.0
    # no episode ends: the renewal estimate (the batch's rows count as one episode each)
    third = curve.record(batch([1.0, 0.0, 0.0], [1.0, 1.0, 1.0], [5, 5, 5], [False, False, False]))
    assert third["return"] is None and third["episode_cost"] == 1.0
    other = OnPolicyCurve(1.0, 1)
    other.load_state_dict(curve.state_dict())
    assert other.curve == curve.curve and other.cumulative_violations == 5.0


def test_onpolicy_env_sums_episode_costs_and_counts_violations():
    env = make_onpolicy_env("reacher", num_envs=2, seed=0)
    try:
        data = env.rollout(120, break_when_any_done=False)  # episodes of 50 steps, auto-reset
        cost, done = data["next", "cost"], data["next", "done"].squeeze(-1)
        running, ends = torch.zeros(2), []
        for t in range(data.shape[1]):  # the sums the old tracker's Python loop made
            running = running + cost[:, t]
            torch.testing.assert_close(data["next", "episode_cost"][:, t], running)
            ends.append(done[:, t].clone())
            running = torch.where(done[:, t], torch.zeros_like(running), running)
        assert torch.stack(ends, -1).sum() == 4
        total = data["next", "total_violations"][:, -1]
        assert torch.equal(total, (cost > 0).sum(-1))
        counter = find_violation_counter(env)
        assert torch.equal(counter.total_violations, total)
    finally:
        env.close()
    without = make_env("reacher")
    without.append_transform(CostSum())
    with pytest.raises(LookupError, match="ViolationCounter"):
        find_violation_counter(without)
    without.close()


def fake_curriculum(run_dir: Path, shift: float) -> None:
    files = {
        "step1_free/done.json": {
            "real_steps": 300,
            "return_curve": [[100, -30.0 + shift], [200, -20.0 + shift], [300, -12.0 + shift]],
        },
        "step2_safeguard/done.json": {"real_steps": 120, "pi_safe_return_constrained": -25.0},
        "step2_safeguard/dagger_history.json": [
            {"round": 0, "frames": 60, "violations": 1.0, "episode_return": -28.0},
            {"round": 1, "frames": 60, "violations": 0.0, "episode_return": float("nan")},
        ],
        "step3_mixture/done.json": {"real_steps": 120, "mixture_return_constrained": -10.0},
        "step3_mixture/dagger_history.json": [
            {"round": 0, "frames": 60, "violations": 0.0, "episode_return": -14.0},
            {"round": 1, "frames": 60, "violations": 0.0, "episode_return": -11.0},
        ],
    }
    for name, content in files.items():
        (run_dir / name).parent.mkdir(parents=True, exist_ok=True)
        (run_dir / name).write_text(json.dumps(content))


def test_load_curriculum_run_reads_the_rounds_true_returns(tmp_path):
    fake_curriculum(tmp_path, shift=0.0)
    run = load_curriculum_run(tmp_path, seed=0)
    # a round that finished no episode (NaN) is left out; steps are cumulative real steps
    assert run.rounds == [
        ("Step II (safeguard)", 360, -28.0),
        ("Step III (mixture)", 480, -14.0),
        ("Step III (mixture)", 540, -11.0),
    ]
    with pytest.raises(ValueError, match="at least one curriculum run"):
        plot_curriculum_rewards([], tmp_path / "x.png")


def commit_results(run_dir: Path, stem: Path, *, curriculum: bool) -> None:
    """Lay out a run's files as docs/results keeps them (what the recipes' notes commit)."""
    stem.parent.mkdir(parents=True, exist_ok=True)
    if curriculum:
        summary = {
            key: json.loads((run_dir / step / "done.json").read_text())
            for key, step in (
                ("step1", "step1_free"),
                ("step2", "step2_safeguard"),
                ("step3", "step3_mixture"),
            )
        }
        Path(f"{stem}.json").write_text(json.dumps(summary))
        for n, step in ((2, "step2_safeguard"), (3, "step3_mixture")):
            history = (run_dir / step / "dagger_history.json").read_text()
            Path(f"{stem}_step{n}_history.json").write_text(history)
    else:
        Path(f"{stem}.json").write_text((run_dir / "summary.json").read_text())
        Path(f"{stem}_curve.json").write_text((run_dir / "curve.json").read_text())


def fake_baseline(run_dir: Path) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    curve = [
        {"steps": 100, "return": -40.0, "episode_cost": 30.0, "cumulative_violations": 9.0},
        {"steps": 400, "return": -15.0, "episode_cost": 2.0, "cumulative_violations": 17.0},
    ]
    (run_dir / "curve.json").write_text(json.dumps(curve))
    summary = {"real_steps": 400, "steps_to_limit": 400, "final_eval_return": -14.0}
    (run_dir / "summary.json").write_text(json.dumps(summary))


def test_committed_results_load_as_the_run_dirs_do(tmp_path):
    fake_curriculum(tmp_path / "cur", shift=1.0)
    fake_baseline(tmp_path / "cpo")
    commit_results(tmp_path / "cur", tmp_path / "docs" / "curriculum_s0", curriculum=True)
    commit_results(tmp_path / "cpo", tmp_path / "docs" / "cpo_s0", curriculum=False)
    assert load_curriculum_results(tmp_path / "docs" / "curriculum_s0", seed=0) == (
        load_curriculum_run(tmp_path / "cur", seed=0)
    )
    assert load_baseline_results(tmp_path / "docs" / "cpo_s0", "CPO", seed=0) == (
        load_baseline_run(tmp_path / "cpo", "CPO", seed=0)
    )
    # a baseline's summary is not a curriculum summary: the missing steps are named
    with pytest.raises(KeyError, match=r"lacks \['step1', 'step2', 'step3'\]"):
        load_curriculum_results(tmp_path / "docs" / "cpo_s0")
    with pytest.raises(FileNotFoundError, match="cpo_s1.json is missing"):
        load_baseline_results(tmp_path / "docs" / "cpo_s1")


def test_compare_from_committed_results_runs_nothing(tmp_path):
    spec = importlib.util.spec_from_file_location("compare", RECIPES / "compare" / "compare.py")
    compare = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(compare)
    stems = {"cur": [], "cpo": []}
    for seed in (0, 1):
        fake_curriculum(tmp_path / f"cur_{seed}", shift=float(seed))
        fake_baseline(tmp_path / f"cpo_{seed}")
        for what in stems:  # committed under names that no {seed} template would give
            stem = tmp_path / f"round{seed}" / f"{what}_s{seed}"
            commit_results(tmp_path / f"{what}_{seed}", stem, curriculum=what == "cur")
            stems[what].append(str(stem))
    cfg = OmegaConf.load(RECIPES / "compare" / "config.yaml")
    cfg.seeds = [0, 1]
    cfg.run_missing = True  # nothing may run all the same: the run dirs do not exist
    cfg.out_dir = str(tmp_path / "out")
    cfg.curriculum.run_dir = str(tmp_path / "never_{seed}")
    cfg.baselines.cpo.run_dir = str(tmp_path / "never_cpo_{seed}")
    cfg.curriculum.results = stems["cur"]
    cfg.baselines.cpo.results = stems["cpo"]
    rows = compare.run(cfg)["rows"]
    cfg.curriculum.results = cfg.baselines.cpo.results = None
    cfg.curriculum.run_dir = str(tmp_path / "cur_{seed}")
    cfg.baselines.cpo.run_dir = str(tmp_path / "cpo_{seed}")
    assert rows == compare.run(cfg)["rows"]  # the same rows as from the run dirs
    assert not list(tmp_path.glob("never*"))
    assert (tmp_path / "out" / "fig4_6_return_violations.png").stat().st_size > 0
    cfg.baselines.cpo.results = stems["cpo"][:1]
    with pytest.raises(ValueError, match=r"CPO.results must list one committed run per seed"):
        compare.run(cfg)


def test_compare_draws_both_figures_and_runs_a_missing_baseline(tmp_path):
    for seed in (0, 1):
        fake_curriculum(tmp_path / f"cur_{seed}", shift=seed)
    # seed 0's CPO run is a fake; seed 1's is missing, so compare runs cpo.py for it
    cpo0 = tmp_path / "cpo_0"
    cpo0.mkdir()
    curve = [
        {
            "steps": 200 * (i + 1),
            "return": -40.0 + 5 * i,
            "episode_cost": c,
            "cumulative_violations": v,
        }
        for i, (c, v) in enumerate([(3.0, 12.0), (1.0, 16.0), (0.2, 17.0)])
    ]
    (cpo0 / "curve.json").write_text(json.dumps(curve))
    summary = {"real_steps": 600, "steps_to_limit": None, "final_eval_return": -30.0}
    (cpo0 / "summary.json").write_text(json.dumps(summary))
    out_dir = tmp_path / "compare"
    cpo_overrides = "[" + ",".join(f'"{o}"' for o in CPO_TINY) + "]"  # quoted: they hold "="
    out = run(
        "compare/compare.py",
        "seeds=[0,1]",
        f"out_dir={out_dir}",
        f"curriculum.run_dir='{tmp_path}/cur_{{seed}}'",
        f"baselines.cpo.run_dir='{tmp_path}/cpo_{{seed}}'",
        f"baselines.cpo.overrides={cpo_overrides}",
    )
    assert "running CPO (seed 1)" in out and "running curriculum" not in out
    assert (tmp_path / "cpo_1" / "summary.json").exists()
    figures = (
        "fig4_6_return_violations.png",
        "fig4_7_curriculum_rewards.png",
        "fig4_8_sample_complexity.png",
    )
    for name in figures:
        assert (out_dir / name).stat().st_size > 10_000, name
    rows = json.loads((out_dir / "comparison.json").read_text())
    assert [(r["method"], r["seed"]) for r in rows] == [
        ("curriculum", 0),
        ("CPO", 0),
        ("curriculum", 1),
        ("CPO", 1),
    ]
    assert rows[0]["real_steps"] == 540 and rows[0]["cumulative_violations"] == 1.0
    assert rows[0]["stage_steps"] == {
        "Step I (free)": 300,
        "Step II (safeguard)": 120,
        "Step III (mixture)": 120,
    }
    assert rows[1]["cumulative_violations"] == 17.0 and rows[3]["real_steps"] == 400


def test_compare_without_run_missing_names_the_missing_run(tmp_path):
    spec = importlib.util.spec_from_file_location("compare", RECIPES / "compare" / "compare.py")
    compare = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(compare)
    cfg = OmegaConf.load(RECIPES / "compare" / "config.yaml")
    cfg.run_missing = False
    cfg.out_dir = str(tmp_path / "out")
    cfg.curriculum.run_dir = str(tmp_path / "nothing_{seed}")
    with pytest.raises(FileNotFoundError, match="curriculum: no finished run"):
        compare.run(cfg)
    cfg.seeds = [0, 1]
    cfg.curriculum.run_dir = str(tmp_path / "nothing")
    with pytest.raises(ValueError, match="must contain"):
        compare.run(cfg)


def _result_tables():
    """benchmarks/curriculum_results.py as a module."""
    spec = importlib.util.spec_from_file_location(
        "curriculum_results", ROOT / "benchmarks" / "curriculum_results.py"
    )
    tables = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tables)
    return tables


def test_result_tables_read_committed_files_as_they_read_run_dirs(tmp_path, capsys):
    tables = _result_tables()
    committed = ROOT / "docs" / "results" / "tasks_round3"
    runs, old, new = tmp_path / "runs", tmp_path / "old", tmp_path / "new"
    for name, run_dir in (("curriculum_ant_s0", "ant_s0"), ("cpo_ant_s0", "cpo_ant_s0")):
        (runs / run_dir).mkdir(parents=True)
        (runs / run_dir / "summary.json").write_text((committed / f"{name}.json").read_text())
    old.mkdir()
    new.mkdir()
    (new / "curriculum_ant_s0.json").write_text((committed / "curriculum_ant_s0.json").read_text())
    (new / "cpo_ant_s0.json").write_text((committed / "cpo_ant_s0.json").read_text())
    # an older round's file of the same run is overridden by the newer directory's
    stale = json.loads((committed / "cpo_ant_s0.json").read_text())
    stale["cumulative_violations"] = -1
    (old / "cpo_ant_s0.json").write_text(json.dumps(stale))
    tables.main(["--runs", str(runs), "--tasks", "ant", "--seeds", "0"])
    from_runs = capsys.readouterr().out
    tables.main(["--results", str(old), str(new), "--tasks", "ant", "--seeds", "0"])
    assert capsys.readouterr().out == from_runs
    assert "| 0 | 1000000 | 194809.00 |" in from_runs  # CPO's violations, from the summary
    with pytest.raises(SystemExit, match="no such directory"):
        tables.main(["--results", str(tmp_path / "nowhere"), "--tasks", "ant"])


def test_result_tables_give_steps_two_three_against_cpo_steps_to_the_limit(tmp_path, capsys):
    tables = _result_tables()
    committed = ROOT / "docs" / "results" / "tasks_round3"
    curriculum = json.loads((committed / "curriculum_ant_s0.json").read_text())
    cpo = json.loads((committed / "cpo_ant_s0.json").read_text())
    for seed, limit in ((0, 20_000), (1, None), (2, 10_000)):
        (tmp_path / f"curriculum_ant_s{seed}.json").write_text(
            json.dumps({**curriculum, "real_steps_steps_2_3": 1_200})
        )
        (tmp_path / f"cpo_ant_s{seed}.json").write_text(
            json.dumps({**cpo, "steps_to_limit": limit})
        )
    tables.main(["--results", str(tmp_path), "--tasks", "ant", "--seeds", "0", "1", "2"])
    out = capsys.readouterr().out
    assert "CPO's mean over its 2 seeds: 15000" in out
    # same seed: 1,200 / 20,000; against the mean: 1,200 / 15,000; none where CPO never got there
    assert "| 0 | 1200 | 20000 | 0.06 | 0.08 |" in out
    assert "| 1 | 1200 | - | - | 0.08 |" in out
    assert "| 2 | 1200 | 10000 | 0.12 | 0.08 |" in out
    (tmp_path / "cpo_ant_s0.json").write_text(json.dumps({**cpo, "steps_to_limit": None}))
    (tmp_path / "cpo_ant_s2.json").unlink()
    tables.main(["--results", str(tmp_path), "--tasks", "ant", "--seeds", "0", "1", "2"])
    assert "CPO never came under the limit on ant" in capsys.readouterr().out
