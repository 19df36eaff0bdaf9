"""The fault-injection suite's fixtures: the uninterrupted runs every killed run is compared
with (session-scoped: each is made once)."""

from __future__ import annotations

from pathlib import Path

import pytest
from fault_runs import BASELINES, CURRICULUM, run


@pytest.fixture(scope="session")
def reference(tmp_path_factory) -> Path:
    """The uninterrupted tiny curriculum (all three steps) every killed run is compared with."""
    run_dir = tmp_path_factory.mktemp("reference")
    run("curriculum/curriculum.py", run_dir, CURRICULUM)
    return run_dir


@pytest.fixture(scope="session")
def baseline_reference(tmp_path_factory):
    """Uninterrupted tiny runs of both baselines, by name."""
    runs = {}
    for name, (script, overrides) in BASELINES.items():
        runs[name] = tmp_path_factory.mktemp(f"reference_{name}")
        run(script, runs[name], overrides)
    return runs
