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

# Imported on first use (PEP 562): the control socket needs only the line framer and should
# not pay for every transport. Rate limiting lives in servoflow.daemon.base.ratelimit.
_WHERE = {
    "InputCounters": "common", "InputStartError": "common", "Intake": "common", "LineFramer": "common",
    "InputManager": "manager", "build_input": "manager", "parse_osc_packet": "osc",
    "SerialInput": "serial_input", "StreamInput": "stream_server", "DatagramInput": "udp",
}


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{module}", __name__), name)


__all__ = [
    "DatagramInput", "InputCounters", "InputManager", "InputStartError", "Intake", "LineFramer",
    "SerialInput", "StreamInput", "build_input", "parse_osc_packet",
]
