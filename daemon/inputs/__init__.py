"""Target inputs: udp, tcp, unix, osc and serial transports feeding one TargetInbox.

    manager = InputManager(config.inputs, TargetSchema.from_config(config), inbox)
    manager.start()   # binds (loopback unless allow_remote), serves in the background
    ...
    manager.stats()   # per input: accepted, rejected (by reason), rate_limited, clamped, ...
    manager.stop()
"""
from __future__ import annotations

import importlib
from typing import Any

# Imported on first use (PEP 562): a bus worker process needs only the rate-limited log and
# should not pay for every transport and the config stack.
_WHERE = {
    "InputCounters": "common", "InputStartError": "common", "Intake": "common", "LineFramer": "common",
    "InputManager": "manager", "build_input": "manager", "parse_osc_packet": "osc",
    "RateLimitedLog": "ratelimit", "SourceLimiter": "ratelimit", "TokenBucket": "ratelimit",
    "SerialInput": "serial_input", "StreamInput": "stream_server", "DatagramInput": "udp",
}


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{module}", __name__), name)


__all__ = [
    "DatagramInput", "InputCounters", "InputManager", "InputStartError", "Intake", "LineFramer",
    "RateLimitedLog", "SerialInput", "SourceLimiter", "StreamInput", "TokenBucket", "build_input",
    "parse_osc_packet",
]
