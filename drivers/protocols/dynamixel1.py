"""Dynamixel Protocol 1.0 bus (AX-12A, MX-28 on 1.0 firmware), on ``dynamixel_sdk``.

SDK use (dynamixel-sdk 4.1.0), see :mod:`.sdkbus` for the shared rules:

* ``Protocol1PacketHandler`` frames everything: ``txPacket`` + ``rxPacket`` (ping, read,
  write: see :mod:`.sdkbus` for why not ``txRxPacket``), ``syncWriteTxOnly``, ``bulkReadTx``. Protocol 1.0 has no
  byte stuffing, so the SDK's packets are right.
* ``GroupBulkRead`` is not used: in 4.1.0 its ``txPacket`` passes four arguments to the
  three-argument P1 ``bulkReadTx`` and raises TypeError. We call ``bulkReadTx`` ourselves
  with the P1 parameter block (``[len, id, addr]...``) and collect the status packets one by
  one, so a missing servo does not hide the others.
* there is no Sync Read, no reboot and no broadcast ping in Protocol 1.0. Present positions
  of MX servos come from one Bulk Read; AX servos (no Bulk Read in their firmware) are read
  one after another.
* the port is :class:`~servoflow.drivers.protocols.sdkport.SdkPort` (blocking reads, real deadlines).
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from dynamixel_sdk import robotis_def as rd
from dynamixel_sdk.protocol1_packet_handler import Protocol1PacketHandler

from servoflow.drivers.wire import wire_dxl1
from servoflow.drivers.protocols.sdkbus import ResultCodes, SdkFramedBus

_CODES = ResultCodes(
    success=rd.COMM_SUCCESS, timeout=rd.COMM_RX_TIMEOUT, corrupt=rd.COMM_RX_CORRUPT,
    busy=rd.COMM_PORT_BUSY, tx_fail=rd.COMM_TX_FAIL, not_available=rd.COMM_NOT_AVAILABLE,
)

#: Models whose firmware has no Bulk Read (e-manual; the ROS Protocol1PacketHandler docs).
NO_BULK_READ = frozenset({"AX-12A", "AX-12W", "AX-18A"})


class Dynamixel1Bus(SdkFramedBus):
    """Dynamixel Protocol 1.0: see the module docstring."""

    family = "dynamixel1"
    codes = _CODES

    def _packet_handler(self) -> Any:
        return Protocol1PacketHandler()

    def _sync_read(self, ids: Sequence[int], address: int, size: int) -> tuple[dict[int, bytes], dict[int, int]]:
        bulk = [i for i in ids if self.model_of(i).name not in NO_BULK_READ]
        rest = [i for i in ids if i not in set(bulk)]
        got: dict[int, bytes] = {}
        errs: dict[int, int] = {}
        if bulk:
            got, errs = self._group_read("bulk read", bulk, address, size,
                                         lambda: wire_dxl1.bulk_read([(i, address, size) for i in bulk]))
        if rest:
            more, more_errs = self._sequential_read(rest, address, size)
            got.update(more)
            errs.update(more_errs)
        return got, errs
