"""Shared pytest settings."""
from __future__ import annotations

import gc
import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

# Property tests are derandomised so every run (CI or a developer's) sees the same examples.
settings.register_profile(
    "servoflow", derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("servoflow")


@pytest.fixture(autouse=True)
def _short_gc_pauses() -> None:
    """Collect, then freeze what survives, before each test. The emulator answers from a
    thread of this process, so a collection pause holds its reply back while the driver's
    deadline runs on, and a full collection of the session's heap took 112 ms, longer than
    the emulator tests' 100 ms reply margin. Frozen objects are not scanned again, so a pause
    inside a test covers that test's own objects only. (A daemon's GcPolicy unfreezes the
    heap when it stops; the next test's collection is then a full one, outside any test.)"""
    gc.collect()
    gc.freeze()


@pytest.fixture(autouse=True, scope="session")
def _own_port_locks(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """Port locks of this test session in a folder of its own (inherited by the daemons and
    emulators the tests start as processes): pseudo-terminal names are reused by the
    kernel, so a lock in the shared /run/lock held by another program on this machine --
    another test run, a developer's emulator -- could otherwise refuse a test's port."""
    folder = tmp_path_factory.mktemp("port-locks")
    old = os.environ.get("SERVOFLOW_LOCK_DIR")
    os.environ["SERVOFLOW_LOCK_DIR"] = str(folder)
    yield folder
    if old is None:
        os.environ.pop("SERVOFLOW_LOCK_DIR", None)
    else:
        os.environ["SERVOFLOW_LOCK_DIR"] = old
