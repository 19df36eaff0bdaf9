"""Artifacts and checkpoints of one recipe step, so that a run resumes where it stopped.

What a run directory promises (``docs/resume.md`` says it for users):

- **Atomic files.** Every file a step writes goes to a temporary name first and is renamed
  into place, so a crash leaves either the old file or the new one, never half of one.
- **One commit point.** ``checkpoint.pt`` is written last. A replay buffer checkpointed with
  it is dumped first into a fresh ``data_<n>/`` folder, whose file sizes and SHA-256 digests
  the checkpoint records; the previous folder is deleted only after the new checkpoint is in
  place. A crash during the dump leaves the previous checkpoint and its folder intact.
- **Damage is named.** A file that cannot be read back, or buffer files that differ from what
  the checkpoint recorded (truncated, emptied, missing), raise :class:`DamagedRunError` naming
  the file and what to do. Buffer data without a checkpoint is refused too, rather than
  overwritten.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from recipes.common.faults import fault_point

__all__ = [
    "BufferSizeError",
    "DamagedRunError",
    "StepArtifacts",
    "derive_seed",
    "ends_episodes",
    "file_digest",
    "write_text_atomic",
]

_DATA_PREFIX = "data_"


class DamagedRunError(RuntimeError):
    """A file of a run directory that cannot be trusted: the message names it and the fix."""


def derive_seed(seed: int, *names: object) -> int:
    """A 31-bit seed derived from ``seed`` and ``names`` (a step, a batch index...).

    The recipes reseed their envs at every checkpoint with it, in uninterrupted and resumed
    runs alike, so that a resumed run draws the same episodes as one that never stopped.

    Examples:
        >>> derive_seed(0, "step1_free", 3) == derive_seed(0, "step1_free", 3)
        True
        >>> derive_seed(0, "step1_free", 3) != derive_seed(1, "step1_free", 3)
        True
    """
    text = "/".join(str(part) for part in (seed, *names))
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little") >> 1


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Writes ``text`` to a temporary file next to ``path``, then renames it over ``path``:
    a crash leaves the old file or the new one, never half of one."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def ends_episodes(batch) -> bool:
    """Whether every env of a collected batch (``[T]`` or ``[envs, T]``) ended an episode on
    its last step: a checkpoint there loses no simulator state, so a run resumed from it can
    continue exactly as an uninterrupted one does.

    Examples:
        >>> from tensordict import TensorDict
        >>> done = torch.zeros(2, 3, 1, dtype=torch.bool)
        >>> done[:, -1] = True
        >>> ends_episodes(TensorDict({("next", "done"): done}, [2, 3]))
        True
    """
    return bool(batch["next", "done"][..., -1, :].all())


def file_digest(path: str | os.PathLike) -> str:
    """The SHA-256 hex digest of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _manifest(folder: Path) -> dict[str, dict[str, Any]]:
    return {
        str(path.relative_to(folder)): {"size": path.stat().st_size, "sha256": file_digest(path)}
        for path in sorted(folder.rglob("*"))
        if path.is_file()
    }


class StepArtifacts:
    """The folder of one step of a run: ``<run_dir>/<step>/``.

    A finished step holds ``done.json`` (its summary) next to its artifacts; an unfinished
    one may hold ``checkpoint.pt`` and, when the step checkpoints a replay buffer, the
    ``data_<n>/`` folder that checkpoint names. Running a step again skips it when it is done
    and otherwise continues from its checkpoint. See the module's docstring for what is
    guaranteed after a crash.

    Args:
        run_dir (str or Path): the run's folder.
        step (str): the step's name, e.g. ``"step1_free"``.

    Examples:
        >>> import tempfile
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from tensordict import TensorDict
        >>> art = StepArtifacts(tempfile.mkdtemp(), "step1_free")
        >>> art.is_done(), art.load_checkpoint() is None
        (False, True)
        >>> buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
        >>> _ = buffer.extend(TensorDict({"x": torch.arange(4.0)}, [4]))
        >>> art.save_checkpoint({"frames": 4}, buffer=buffer)
        >>> restored = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
        >>> art.load_checkpoint(buffer=restored)["frames"], len(restored)
        (4, 4)
        >>> art.mark_done({"frames": 20})
        >>> art.is_done(), art.summary()["frames"], art.load_checkpoint() is None
        (True, 20, True)
        >>> [p.name for p in art.dir.iterdir() if p.is_dir()]
        ['data_0']
    """

    def __init__(self, run_dir: str | os.PathLike, step: str):
        self.dir = Path(run_dir) / step
        self.dir.mkdir(parents=True, exist_ok=True)
        self.step = step

    def path(self, name: str) -> Path:
        return self.dir / name

    def _damaged(self, name: str, problem: str, fix: str | None = None) -> DamagedRunError:
        fix = fix or (
            f"delete {self.dir} to run step {self.step!r} again from its start "
            "(or restore the file from a copy)"
        )
        return DamagedRunError(f"{self.path(name)}: {problem}. To go on, {fix}.")

    # -- completion ---------------------------------------------------------------------
    def is_done(self) -> bool:
        return self.path("done.json").exists()

    def mark_done(self, summary: dict[str, Any]) -> None:
        """Writes ``done.json``; the checkpoint is superseded and goes (a checkpointed buffer
        stays, as the step's data)."""
        self.write_json("done.json", summary)
        checkpoint = self.path("checkpoint.pt")
        if checkpoint.exists():
            checkpoint.unlink()

    def summary(self) -> dict[str, Any]:
        return self.read_json("done.json")

    def skip(self) -> dict[str, Any]:
        """Says that the finished step is skipped, and returns its summary."""
        summary = self.summary()
        print(f"[{self.step}] already done: {self.dir}")
        return summary

    # -- files ----------------------------------------------------------------------------
    def save(self, name: str, obj: Any) -> Path:
        """``torch.save`` to ``<dir>/<name>`` atomically."""
        target = self.path(name)
        tmp = target.with_name(target.name + ".tmp")
        torch.save(obj, tmp)
        fault_point(f"{self.step}/saving {name}")
        os.replace(tmp, target)
        return target

    def load(self, name: str) -> Any:
        """``torch.load`` of ``<dir>/<name>``; a missing or unreadable file is named."""
        path = self.path(name)
        if not path.exists():
            raise FileNotFoundError(
                f"{self.step} has no artifact {name!r} in {self.dir}: run that step first."
            )
        try:
            return torch.load(path, weights_only=False)
        except Exception as error:  # truncated zip, empty file, bad pickle: all unusable
            raise self._damaged(
                name, f"cannot be read ({type(error).__name__}: {error})"
            ) from error

    def write_json(self, name: str, obj: Any) -> Path:
        """Writes ``obj`` as JSON to ``<dir>/<name>`` atomically."""
        return write_text_atomic(self.path(name), json.dumps(obj, indent=1, default=float))

    def read_json(self, name: str) -> Any:
        """Reads ``<dir>/<name>`` as JSON; a missing or unreadable file is named."""
        path = self.path(name)
        if not path.exists():
            raise FileNotFoundError(f"{self.step} has no {name!r} in {self.dir}.")
        try:
            return json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError) as error:
            raise self._damaged(name, f"is not valid JSON ({error})") from error

    # -- checkpoints ----------------------------------------------------------------------
    def _data_folders(self) -> list[Path]:
        found = [p for p in self.dir.glob(_DATA_PREFIX + "*") if p.is_dir()]
        legacy = self.path("data")  # the single folder of earlier versions
        return sorted(found) + ([legacy] if legacy.is_dir() else [])

    def data_folder(self) -> Path | None:
        """The newest replay-buffer dump of this step (``data_<n>/``), or ``None``.

        Step I keeps its last one when it finishes: every transition it collected, which
        later steps may read with TorchRL's ``ReplayBuffer.loads``.
        """
        folders = self._data_folders()
        return folders[-1] if folders else None

    def save_checkpoint(self, state: dict[str, Any], *, buffer=None) -> None:
        """Writes ``checkpoint.pt`` atomically, with ``buffer`` (a replay buffer) if given.

        The buffer goes to a new ``data_<n>/`` folder (TorchRL's ``dumps``) whose manifest
        (file sizes and digests) is stored in the checkpoint under ``"data"``; older folders
        are removed once the checkpoint is in place.
        """
        state = dict(state)
        previous = self._data_folders()
        if buffer is not None:
            index = 1 + max((_data_index(p) for p in previous), default=-1)
            folder = self.path(f"{_DATA_PREFIX}{index}")
            if folder.exists():  # a dump interrupted before its checkpoint: not referenced
                shutil.rmtree(folder)
            buffer.dumps(folder)
            state["data"] = {
                "folder": folder.name,
                "manifest": _manifest(folder),
                # what a resume with another buffer size (resume=force) must know to copy it
                "max_size": buffer.storage.max_size,
                "length": len(buffer),
            }
            fault_point(f"{self.step}/dumped")
        self.save("checkpoint.pt", state)
        fault_point(f"{self.step}/checkpointed")
        keep = state["data"]["folder"] if buffer is not None else None
        for folder in previous:
            if folder.name != keep:
                shutil.rmtree(folder)

    def load_checkpoint(self, *, buffer=None) -> dict[str, Any] | None:
        """The last checkpoint's state, or ``None`` when the step never checkpointed.

        With ``buffer``, the checkpoint must name a buffer dump: its files are checked against
        the manifest (sizes, then digests) and loaded into ``buffer`` (TorchRL's ``loads``).

        Raises:
            DamagedRunError: the checkpoint cannot be read, a buffer file is missing or
                differs from what was checkpointed, or buffer data lies there without a
                checkpoint that names it.
        """
        folders = self._data_folders()
        if not self.path("checkpoint.pt").exists():
            if folders and buffer is not None:
                raise self._damaged(
                    folders[-1].name,
                    "holds replay-buffer data but the step has no checkpoint.pt to resume from "
                    "(it was deleted or never written); starting over would overwrite it",
                )
            return None
        state = self.load("checkpoint.pt")
        if buffer is None:
            return state
        data = state.get("data")
        if data is None:
            raise self._damaged(
                "checkpoint.pt", "names no replay-buffer data (written by another version?)"
            )
        folder = self.path(data["folder"])
        for name, expected in data["manifest"].items():
            where = f"{data['folder']}/{name}"
            path = folder / name
            if not path.is_file():
                raise self._damaged(where, "is missing (the checkpoint recorded it)")
            size = path.stat().st_size
            if size != expected["size"]:
                raise self._damaged(
                    where,
                    f"has {size} bytes where the checkpoint recorded {expected['size']} "
                    "(truncated or overwritten)",
                )
            if file_digest(path) != expected["sha256"]:
                raise self._damaged(where, "differs from the checkpointed bytes (SHA-256)")
        try:
            _load_buffer(buffer, folder, data)
        except BufferSizeError:
            raise
        except Exception as error:
            raise self._damaged(
                data["folder"], f"cannot be loaded ({type(error).__name__}: {error})"
            ) from error
        return state


class BufferSizeError(ValueError):
    """A checkpointed replay buffer holds more transitions than the buffer it should go into."""


def _load_buffer(buffer, folder: Path, data: dict) -> None:
    """TorchRL's ``loads`` into ``buffer``; where the run's buffer size changed since the dump
    (a resume with ``resume=force``), the stored transitions are copied over instead."""
    stored_size = data.get("max_size", buffer.storage.max_size)
    if stored_size == buffer.storage.max_size:
        buffer.loads(folder)  # exactly the dumped state: storage, writer and sampler
        return
    length = data["length"]
    if length > buffer.storage.max_size:
        raise BufferSizeError(
            f"{folder} holds {length} transitions, more than the replay buffer's size "
            f"{buffer.storage.max_size} (replay_buffer.size): use a size of at least {length}, "
            "or a new run_dir."
        )
    stored = TensorDictReplayBuffer(storage=LazyTensorStorage(stored_size))
    stored.loads(folder)
    buffer.extend(stored[:length])  # in storage order (the same as insertion order unless
    # the old buffer had wrapped around, which a buffer of the run's size never does)


def _data_index(folder: Path) -> int:
    suffix = folder.name[len(_DATA_PREFIX) :]
    return int(suffix) if suffix.isdigit() else -1
