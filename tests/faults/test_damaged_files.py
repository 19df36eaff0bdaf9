"""Each persisted file of a run truncated, emptied or removed in turn: the rerun refuses,
naming the file and what to do, before it uses anything (never zeros, never a bare error)."""

from __future__ import annotations

import shutil

import pytest
from fault_runs import BASELINES, CURRICULUM, copy_run, run
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from recipes.common import DamagedRunError, StepArtifacts

FIX = "To go on"  # every DamagedRunError says what to do after it


def damage(path, how: str) -> None:
    if how == "truncate":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    else:
        path.unlink()


@pytest.fixture(scope="session")
def interrupted(tmp_path_factory):
    """Step I killed after its second checkpoint, Step II after its first round's."""
    step1 = tmp_path_factory.mktemp("interrupted_step1")
    run("curriculum/step1_free.py", step1, CURRICULUM, fault="step1_free/collected:3")
    return step1


def refused(out, *names: str) -> None:
    text = out.stdout + out.stderr
    assert "DamagedRunError" in text and FIX in text, text[-3000:]
    for name in names:
        assert name in text, (name, text[-3000:])


def test_every_buffer_file_is_checked_against_the_checkpoint(tmp_path, interrupted):
    """In process, over every file of the dump: truncated and emptied files are both caught."""
    source = next((interrupted / "step1_free").glob("data_*"))
    files = sorted(p.relative_to(source) for p in source.rglob("*") if p.is_file())
    assert len(files) > 10
    for index, name in enumerate(files):
        run_dir = copy_run(interrupted, tmp_path / str(index), "step1_free")
        damage(run_dir / "step1_free" / source.name / name, ("truncate", "empty")[index % 2])
        buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(300))
        with pytest.raises(DamagedRunError, match=str(name)):
            StepArtifacts(run_dir, "step1_free").load_checkpoint(buffer=buffer)
        assert len(buffer) == 0  # nothing was loaded


@pytest.mark.parametrize(
    "name, how",
    [
        ("checkpoint.pt", "truncate"),
        ("checkpoint.pt", "empty"),
        ("storage/observation.memmap", "truncate"),  # the rows read back as zeros, before
        ("buffer_metadata.json", "empty"),  # what an interrupted dump left, before
        ("storage/next/reward.memmap", "remove"),
    ],
)
def test_step1_rerun_refuses_a_damaged_checkpoint(tmp_path, interrupted, name, how):
    run_dir = copy_run(interrupted, tmp_path, "step1_free")
    if name != "checkpoint.pt":
        name = f"{next((run_dir / 'step1_free').glob('data_*')).name}/{name}"
    damage(run_dir / "step1_free" / name, how)
    refused(run("curriculum/step1_free.py", run_dir, CURRICULUM, ok=False), name)


def test_step1_refuses_data_without_its_checkpoint(tmp_path, interrupted):
    run_dir = copy_run(interrupted, tmp_path, "step1_free")
    (run_dir / "step1_free" / "checkpoint.pt").unlink()
    data = next((run_dir / "step1_free").glob("data_*"))
    out = run("curriculum/step1_free.py", run_dir, CURRICULUM, ok=False)
    refused(out, data.name, "no checkpoint.pt")
    assert data.is_dir()  # not overwritten


@pytest.mark.parametrize(
    "script, steps, damaged, how",
    [
        ("curriculum.py", ["step1_free"], "step1_free/done.json", "truncate"),
        ("step2_safeguard.py", ["step1_free"], "step1_free/pi_free.pt", "truncate"),
        ("step2_safeguard.py", ["step1_free"], "step1_free/dynamics.pt", "empty"),
        ("step2_safeguard.py", ["step1_free"], "step1_free/config.yaml", "truncate"),
        (
            "step3_mixture.py",
            ["step1_free", "step2_safeguard"],
            "step2_safeguard/pi_safe.pt",
            "empty",
        ),
        (
            "curriculum.py",
            ["step1_free", "step2_safeguard", "step3_mixture"],
            "step3_mixture/dagger_history.json",
            "truncate",
        ),
        (
            "curriculum.py",
            ["step1_free", "step2_safeguard", "step3_mixture"],
            "step3_mixture/eval_rollouts.pt",
            "truncate",
        ),
    ],
)
def test_a_damaged_artifact_of_a_finished_step_is_named(
    tmp_path, reference, script, steps, damaged, how
):
    run_dir = copy_run(reference, tmp_path, *steps)
    damage(run_dir / damaged, how)
    refused(run(f"curriculum/{script}", run_dir, CURRICULUM, ok=False), damaged)


def test_a_damaged_dagger_checkpoint_is_named(tmp_path, reference):
    run_dir = copy_run(reference, tmp_path, "step1_free")
    fault = "step2_safeguard/checkpointed:1"
    run("curriculum/step2_safeguard.py", run_dir, CURRICULUM, fault=fault)
    damage(run_dir / "step2_safeguard" / "checkpoint.pt", "truncate")
    out = run("curriculum/step2_safeguard.py", run_dir, CURRICULUM, ok=False)
    refused(out, "step2_safeguard/checkpoint.pt")


def test_a_damaged_baseline_checkpoint_is_named(tmp_path):
    script, overrides = BASELINES["cpo"]
    run(script, tmp_path, overrides, fault="cpo/collected:2")
    damage(tmp_path / "cpo" / "checkpoint.pt", "empty")
    refused(run(script, tmp_path, overrides, ok=False), "cpo/checkpoint.pt")
    shutil.rmtree(tmp_path / "cpo")
