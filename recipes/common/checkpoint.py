"""Artifacts and checkpoints of one curriculum step, so that a run resumes where it stopped."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

__all__ = ["StepArtifacts"]


class StepArtifacts:
    """The folder of one step of a curriculum run: ``<run_dir>/<step>/``.

    A finished step holds ``done.json`` (its summary) next to its artifacts; an unfinished
    one may hold ``checkpoint.pt``, written atomically (to a temporary file, then renamed), so
    that a crash while saving never leaves a half-written checkpoint behind. Running a step
    again skips it when it is done and otherwise continues from its checkpoint.

    Args:
        run_dir (str or Path): the run's folder.
        step (str): the step's name, e.g. ``"step1_free"``.

    Examples:
        >>> import tempfile
        >>> art = StepArtifacts(tempfile.mkdtemp(), "step1_free")
        >>> art.is_done(), art.load_checkpoint() is None
        (False, True)
        >>> art.save_checkpoint({"frames": 10})
        >>> art.load_checkpoint()["frames"]
        10
        >>> art.mark_done({"frames": 20})
        >>> art.is_done(), art.summary()["frames"]
        (True, 20)
    """

    def __init__(self, run_dir: str | os.PathLike, step: str):
        self.dir = Path(run_dir) / step
        self.dir.mkdir(parents=True, exist_ok=True)
        self.step = step

    def path(self, name: str) -> Path:
        return self.dir / name

    # -- completion ---------------------------------------------------------------------
    def is_done(self) -> bool:
        return self.path("done.json").exists()

    def mark_done(self, summary: dict[str, Any]) -> None:
        self._atomic_write_text("done.json", json.dumps(summary, indent=2, default=float))
        checkpoint = self.path("checkpoint.pt")
        if checkpoint.exists():  # the artifacts supersede it
            checkpoint.unlink()

    def summary(self) -> dict[str, Any]:
        return json.loads(self.path("done.json").read_text())

    def skip(self) -> dict[str, Any]:
        """Says that the finished step is skipped, and returns its summary."""
        print(f"[{self.step}] already done: {self.dir}")
        return self.summary()

    # -- checkpoints and artifacts --------------------------------------------------------
    def save(self, name: str, obj: Any) -> Path:
        """``torch.save`` to ``<dir>/<name>`` atomically."""
        target = self.path(name)
        tmp = target.with_name(target.name + ".tmp")
        torch.save(obj, tmp)
        os.replace(tmp, target)
        return target

    def load(self, name: str) -> Any:
        path = self.path(name)
        if not path.exists():
            raise FileNotFoundError(
                f"{self.step} has no artifact {name!r} in {self.dir}: run that step first."
            )
        return torch.load(path, weights_only=False)

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        self.save("checkpoint.pt", state)

    def load_checkpoint(self) -> dict[str, Any] | None:
        path = self.path("checkpoint.pt")
        return torch.load(path, weights_only=False) if path.exists() else None

    def _atomic_write_text(self, name: str, text: str) -> None:
        target = self.path(name)
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, target)
