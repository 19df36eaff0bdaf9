"""Shared fixtures of the transform tests."""

from __future__ import annotations

import pytest
from _toy_env import make_point_mass
from torchrl.envs import ParallelEnv


@pytest.fixture(scope="session")
def parallel_point_mass():
    """One 2-worker ParallelEnv of the point mass, shared by the tests that wrap it.

    Starting and stopping worker processes (TorchRL's default start method, spawn) takes
    seconds on a small machine, and a TransformedEnv does not own or close the env it wraps,
    so the tests that put a transform *around* a ParallelEnv share this one; each reseeds it.
    """
    env = ParallelEnv(2, make_point_mass)
    yield env
    env.close()
