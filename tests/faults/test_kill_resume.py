"""Each recipe killed with SIGKILL at a fault point, then rerun: it resumes, and ends with the
summary of a run that was never interrupted (same seed), with every transition once."""

from __future__ import annotations

import pytest
import torch
from fault_runs import (
    BASELINES,
    CURRICULUM,
    copy_run,
    run,
    summary,
    without_timings,
)
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

STEP1 = "curriculum/step1_free.py"


def step1_buffer(run_dir):
    from recipes.common import StepArtifacts

    folders = sorted((run_dir / "step1_free").glob("data_*"))
    assert len(folders) == 1, folders  # older dumps are gone
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(300))  # replay_buffer.size
    buffer.loads(folders[0])
    assert StepArtifacts(run_dir, "step1_free").is_done()
    return buffer[:]


@pytest.mark.parametrize(
    "fault",
    [
        "step1_free/collected:2",  # a batch collected, not yet checkpointed
        "step1_free/dumped:2",  # the new buffer dump written, its checkpoint not
        "step1_free/saving checkpoint.pt:3",  # the checkpoint's temporary file written
        "step1_free/dynamics:1",  # every batch collected, the model not yet trained
    ],
)
def test_step1_killed_then_resumed_equals_uninterrupted(tmp_path, reference, fault):
    run(STEP1, tmp_path, CURRICULUM, fault=fault)
    out = run(STEP1, tmp_path, CURRICULUM)
    assert "resuming at" in out.stdout
    assert summary(tmp_path, "step1_free") == summary(reference, "step1_free")
    # no transition lost or duplicated: the stored data is the uninterrupted run's
    mine, theirs = step1_buffer(tmp_path), step1_buffer(reference)
    assert mine.batch_size == theirs.batch_size == torch.Size([300])
    assert (mine == theirs).all()
    assert not list((tmp_path / "step1_free").glob("*.tmp"))


@pytest.mark.parametrize(
    "step, script, fault",
    [
        ("step2_safeguard", "step2_safeguard.py", "step2_safeguard/round_collected:2"),
        ("step2_safeguard", "step2_safeguard.py", "step2_safeguard/checkpointed:2"),
        ("step3_mixture", "step3_mixture.py", "step3_mixture/checkpointed:1"),
    ],
)
def test_dagger_step_killed_then_resumed_equals_uninterrupted(
    tmp_path, reference, step, script, fault
):
    before = ["step1_free"] + (["step2_safeguard"] if step == "step3_mixture" else [])
    copy_run(reference, tmp_path, *before)
    run(f"curriculum/{script}", tmp_path, CURRICULUM, fault=fault)
    out = run(f"curriculum/{script}", tmp_path, CURRICULUM)
    assert "resuming after round" in out.stdout
    assert summary(tmp_path, step) == summary(reference, step)


def test_curriculum_killed_in_step1_then_rerun_equals_uninterrupted(tmp_path, reference):
    run("curriculum/curriculum.py", tmp_path, CURRICULUM, fault="step1_free/collected:2")
    run("curriculum/curriculum.py", tmp_path, CURRICULUM)
    for step in ("step1_free", "step2_safeguard", "step3_mixture"):
        assert summary(tmp_path, step) == summary(reference, step), step


@pytest.mark.parametrize(
    "name, fault",
    [("cpo", "cpo/collected:2"), ("ppo_lagrangian", "ppo_lagrangian/saving checkpoint.pt:2")],
)
def test_baseline_killed_then_resumed_equals_uninterrupted(
    tmp_path, baseline_reference, name, fault
):
    import json

    script, overrides = BASELINES[name]
    run(script, tmp_path, overrides, fault=fault)
    out = run(script, tmp_path, overrides)
    assert "resuming at" in out.stdout
    assert summary(tmp_path, name) == summary(baseline_reference[name], name)
    curve = json.loads((tmp_path / "curve.json").read_text())
    reference_curve = json.loads((baseline_reference[name] / "curve.json").read_text())
    assert without_timings(curve) == without_timings(reference_curve)
