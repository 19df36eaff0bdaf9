"""Named fault points, where the fault-injection tests kill a recipe with SIGKILL.

A recipe calls :func:`fault_point` at the moments a crash would hurt most (a batch collected
but not checkpointed, a buffer dumped but its checkpoint not written, a DAgger round
finished...). Nothing happens unless the environment variable ``TORCHRL_SAFE_FAULT`` names
the point: ``TORCHRL_SAFE_FAULT=step1_free/collected:3`` kills the process, with a real
``SIGKILL`` (no cleanup, no ``finally``), the third time ``step1_free/collected`` is reached.
``tests/faults/`` uses it to check that every such crash resumes without loss.
"""

from __future__ import annotations

import os
import signal
from collections import Counter

__all__ = ["FAULT_ENV", "fault_point"]

FAULT_ENV = "TORCHRL_SAFE_FAULT"
_reached: Counter[str] = Counter()


def fault_point(name: str) -> None:
    """Kills this process with SIGKILL if ``TORCHRL_SAFE_FAULT`` is ``name[:n]`` and this is
    the ``n``-th time (default 1) the point is reached; otherwise does nothing.

    Examples:
        >>> fault_point("step1_free/collected")  # the variable is not set: nothing happens
    """
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    target, _, count = spec.partition(":")
    if target != name:
        return
    _reached[name] += 1
    if _reached[name] == int(count or 1):
        print(f"[fault] SIGKILL at {name} (time {_reached[name]})", flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
