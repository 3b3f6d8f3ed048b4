"""Feetech STS/SMS (little-endian) and SCS (big-endian) buses, on ``scservo_sdk``.

SDK use (feetech-servo-sdk 1.0.0), see :mod:`.sdkbus` for the shared rules:

* ``protocol_packet_handler`` is instantiated directly, never through ``PacketHandler(end)``,
  which only sets the module-global ``SCS_END``. With raw byte lists and the tables doing the
  packing per bus, an STS bus and an SCS bus work side by side in one process (the SDK alone
  would read 2048 on the STS bus as 8 once an SCS handler exists).
* ``txPacket`` / ``rxPacket`` / ``writeTxOnly`` frame the packets (not ``txRxPacket``, which
  takes a late reply of an earlier request as the answer, see :mod:`.sdkbus`); ``GroupSyncRead`` is not used (stale data after a missing servo), replies are
  collected per servo instead. The every-tick packets -- the goal Sync Write and the Sync
  Read instruction -- are framed by :mod:`.wire_dxl1` (byte-identical, checked by tests):
  precompiled per id set instead of the SDK's per-byte Python framing, which was a
  large part of the driver's CPU per tick at 6 servos.
* the SDK ``PortHandler`` is replaced by :class:`~servoflow.drivers.protocols.sdkport.SdkPort`, whose
  ``clearPort`` really drops stale input (the SDK's calls ``flush()``, so a late reply was
  taken as the answer to the next request) and whose reads block with real deadlines.

Group read: STS servos answer Sync Read (0x82); SCS servos do not (as LeRobot also treats
them), so SCS reads each servo in turn unless opened with ``sync_read=True``. Sign-magnitude registers (STS positions and speeds
bit 15, load bit 10, homing offset bit 11) are decoded by the tables.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

from scservo_sdk import scservo_def as sd
from scservo_sdk.protocol_packet_handler import protocol_packet_handler

from servoflow.drivers.wire import wire_dxl1
from servoflow.drivers.protocols.sdkbus import ResultCodes, SdkFramedBus

_CODES = ResultCodes(
    success=sd.COMM_SUCCESS, timeout=sd.COMM_RX_TIMEOUT, corrupt=sd.COMM_RX_CORRUPT,
    busy=sd.COMM_PORT_BUSY, tx_fail=sd.COMM_TX_FAIL, not_available=sd.COMM_NOT_AVAILABLE,
)


class FeetechBus(SdkFramedBus):
    """Common Feetech driver; use :class:`FeetechSTSBus` or :class:`FeetechSCSBus`."""

    codes = _CODES
    has_sync_read: ClassVar[bool] = False
    unlock_eeprom = True

    def __init__(self, port: str, baudrate: int = 1_000_000, *, sync_read: bool | None = None,
                 **kwargs: Any) -> None:
        super().__init__(port, baudrate, **kwargs)
        if sync_read is not None:  # e.g. SCS firmware that does answer Sync Read
            self.has_sync_read = sync_read  # type: ignore[misc]

    def _packet_handler(self) -> Any:
        return protocol_packet_handler()

    def _sync_read(self, ids: Sequence[int], address: int, size: int) -> tuple[dict[int, bytes], dict[int, int]]:
        if not self.has_sync_read:
            return self._sequential_read(ids, address, size)
        return self._group_read("sync read", ids, address, size, lambda: wire_dxl1.sync_read(address, size, ids))


class FeetechSTSBus(FeetechBus):
    """Feetech STS/SMS (STS3215, STS3250...): little-endian, Sync Read, broadcast ping."""

    family = "feetech-sts"
    has_sync_read = True
    has_broadcast_ping = True


class FeetechSCSBus(FeetechBus):
    """Feetech SCS (SCS0009 and kin): big-endian, no Sync Read (sequential reads)."""

    family = "feetech-scs"
