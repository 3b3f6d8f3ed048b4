"""Shared pytest settings."""
from __future__ import annotations

import gc
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, settings

from servoflow.drivers.portlock import LOCK_DIR_ENV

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


@pytest.fixture(scope="session", autouse=True)
def _port_locks_of_this_session(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Port locks (servoflow.drivers.portlock) in a directory of this session, inherited by
    the processes it starts. A lock's key is a device path, and the emulator's
    pseudo-terminals are numbered machine-wide and their numbers reused at once: in the shared
    system directory, another session's daemon waiting for its unplugged emulated adapter holds
    the lock of the /dev/pts number this session's next emulator is given."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(LOCK_DIR_ENV, str(tmp_path_factory.mktemp("port-locks")))
        yield
