"""Shared fixtures: real robots (Pinocchio + MuJoCo twin from example-robot-data), loaded once."""

from __future__ import annotations

import functools
import os

import pytest

# The project's own use of Rerun never sends analytics, tests included.
os.environ.setdefault("RERUN_ANALYTICS", "0")
# The GEMM measured at first use is cached in a file of this session, never the user's cache (the
# processes the tests start inherit it)
if "TETHER_GEMM_CACHE" not in os.environ:
    import tempfile

    os.environ["TETHER_GEMM_CACHE"] = os.path.join(tempfile.mkdtemp(prefix="tether-test-cache-"), "gemm.json")

from tether.robots import SUPPORTED  # noqa: E402,F401


@functools.cache
def _robot(name: str):
    from tether.robots import load

    return load(name)


@pytest.fixture(scope="session")
def robot_factory():
    """A function name -> Robot that loads each robot once per session (do not mutate it)."""
    return _robot


@pytest.fixture(scope="session")
def panda():
    return _robot("panda")
