"""`servoflow reboot JOINT`: clear a servo's hardware-error fault and bring the joint back.

A Dynamixel Protocol 2.0 servo that tripped (overload, overheating, input voltage) switches
its torque off and stays that way until it is rebooted. This command asks the running daemon
over its control socket to reboot it and restart the joint from its present position; what
the daemon does, for every family, is described in :mod:`servoflow.daemon.service.reboot`.
"""
from __future__ import annotations

import argparse

from ..service.reboot import LONGEST_REBOOT
from .errors import fail

from .common_args import config_and_socket


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "reboot",
        help="reboot a faulted servo (Protocol 2.0) and restart its joint from where it is",
        description="Clear a hardware-error fault of JOINT on the running daemon: reboot the "
        "servo (Dynamixel Protocol 2.0), check the error is gone, and restart the joint from its "
        "present position. Other joints keep running.",
    )
    p.add_argument("joint", metavar="JOINT", help="joint name from the robot file")
    config_and_socket(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from .control_client import CommandError, ControlClient

    try:
        client = ControlClient.from_args(args)
        client.timeout = LONGEST_REBOOT
        reply = client.call("reboot", joint=args.joint)
    except CommandError as exc:
        return fail("reboot", exc)
    print(reply.get("message", "done"))
    return 0
