"""The robot on a Zenoh network: ``servoflow/<robot>/...`` for the ``[zenoh]`` table.

    target   subscribed: target messages into the daemon's inbox (daemon/inputs/zenoh_target.py)
    state    published at state_hz, latest wins (congestion control "drop", express)
    joint_states  with ros2_joint_states: the same states as ROS 2 JointState CDR
                  (joint_state_cdr.py), published alongside
    status   queryable: what ``servoflow status --json`` shows
    meta     queryable: joints, limits, units, buses, groups, rate, version (robot_meta.py)
    alive    liveliness token, there while the daemon runs
    control  queryable with allow_control: the control socket's get, tune and step

This is the only module that imports zenoh, and the daemon imports it only for a config with
a ``[zenoh]`` table. The session is opened by :meth:`ZenohLink.open` before any servo is
touched (an endpoint in use fails the start there), the keys are declared by
:meth:`ZenohLink.start` once the loop runs. Zenoh's threads run our callbacks: a target goes
through the inbox's non-blocking put, a query into a bounded queue served by our own thread,
and the state is published from a thread of its own; none of them waits for the loop.
"""
from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable
from typing import Any

from servoflow.config.loader import zenoh_remote_endpoints
from servoflow.config.schema import RobotConfig, ZenohConfig, remote_endpoints

from ..base.errors import StartError
from ..inputs.common import TimeFn
from ..inputs.zenoh_target import ZenohTargets
from ..loop.targets import TargetInbox, TargetSchema
from .joint_state_cdr import joint_state_from_state
from .robot_meta import robot_meta
from .zenoh_queries import QueryServer, control_answer, json_answer, status_answer
from .zenoh_state import StateFeedLike, StatePublisher

log = logging.getLogger(__name__)


class ZenohStartError(StartError, RuntimeError):
    """The Zenoh session could not start: the dependency is missing, an endpoint is refused
    or in use. Names the endpoint or what to install."""


def session_settings(z: ZenohConfig) -> dict[str, Any]:
    """The Zenoh configuration of a robot's session, as (path, value) of Zenoh's config.

    Discovery follows ``scouting`` both ways: by multicast on the network, and by gossip
    (peers telling each other of the peers they know), so with it off only the endpoints
    listed are ever linked. The admin space stays off (Zenoh's default): it would tell
    anyone linked about this session's links and peers.
    """
    return {
        "mode": z.mode,
        "listen/endpoints": list(z.listen),
        "connect/endpoints": list(z.connect),
        "scouting/multicast/enabled": z.scouting,
        "scouting/gossip/enabled": z.scouting,
    }


def check_endpoints(z: ZenohConfig) -> None:
    """What the loader refuses, refused again for a config built in code (tests, the demo)."""
    if z.allow_remote:
        return
    for key, endpoints in (("listen", z.listen), ("connect", z.connect)):
        for _, endpoint, host in remote_endpoints(endpoints):
            raise ZenohStartError(f"zenoh.{key}: {endpoint!r} reaches {host!r}, beyond this "
                                  "machine; set allow_remote = true in [zenoh] if that is intended")
    if z.scouting:
        raise ZenohStartError("zenoh.scouting: discovers peers beyond this machine; set "
                              "allow_remote = true in [zenoh] if that is intended")


def open_session(z: ZenohConfig) -> Any:
    """A Zenoh session for ``z``; ZenohStartError when Zenoh is missing or refuses."""
    try:
        import zenoh
    except ImportError:
        raise ZenohStartError("[zenoh] needs the zenoh package: pip install 'servoflow[zenoh]'") from None
    cfg = zenoh.Config()
    try:
        for path, value in session_settings(z).items():
            cfg.insert_json5(path, json.dumps(value))
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        endpoints = ", ".join((*z.listen, *z.connect)) or "no endpoints"
        raise ZenohStartError(f"zenoh: cannot open the session ({z.mode}, {endpoints}): "
                              f"{_first_line(exc)}") from None


def direct_callback(zenoh: Any, fn: Callable[[Any], None]) -> Callable[[Any], None]:
    """``fn`` as a Zenoh callback run on the receiving thread itself. ``indirect`` is marked
    unstable in zenoh-python 1.x (pinned below 2 in pyproject.toml); without it, ``fn`` runs
    as before, on a thread of its own."""
    try:
        return zenoh.handlers.Callback(fn, indirect=False)
    except (AttributeError, TypeError):
        return fn


def _first_line(exc: BaseException) -> str:
    # Zenoh's messages end in the Rust source location; the first part says what happened.
    return str(exc).split(" at /", 1)[0].strip()


def with_joint_states(publish: Callable[[bytes], None],
                      publish_cdr: Callable[[bytes], None]) -> Callable[[bytes], None]:
    """``publish`` of a state's JSON, then ``publish_cdr`` of the same state as a ROS 2
    JointState (none while the state has no feedback read to report)."""
    def both(payload: bytes) -> None:
        publish(payload)
        cdr = joint_state_from_state(json.loads(payload))
        if cdr is not None:
            publish_cdr(cdr)
    return both


class ZenohLink:
    """One robot's Zenoh session and everything it serves.

    ``config`` returns the running config (a reload replaces it: meta follows);
    ``state_source`` the daemon's state feed (the state key subscribes to it), or None while
    it has none;
    ``control_path`` is the control socket the status and control queries are relayed to.
    """

    def __init__(self, zc: ZenohConfig, *, schema: TargetSchema, inbox: TargetInbox,
                 clock: TimeFn, control_path: str | os.PathLike[str],
                 config: Callable[[], RobotConfig],
                 state_source: Callable[[], StateFeedLike | None],
                 session_factory: Callable[[ZenohConfig], Any] = open_session) -> None:
        self.zc = zc
        self._schema, self._inbox, self._clock = schema, inbox, clock
        self._control_path = control_path
        self._config = config
        self._state_source = state_source
        self._session_factory = session_factory
        self.session: Any = None
        self.targets: ZenohTargets | None = None
        self.queries: QueryServer | None = None
        self.state: StatePublisher | None = None
        self._declared: list[Any] = []      # queryables and the liveliness token

    @property
    def keys(self) -> dict[str, str | None]:
        z = self.zc
        names = ("target", "state", "status", "meta", "alive")
        return {**{n: z.key(n) for n in names},
                "joint_states": z.key("joint_states") if z.ros2_joint_states else None,
                "control": z.key("control") if z.allow_control else None}

    # -- lifecycle --------------------------------------------------------------------------
    def open(self) -> None:
        """Open the session (listen, connect). Raises ZenohStartError; nothing is declared yet."""
        check_endpoints(self.zc)
        for warning in zenoh_remote_endpoints(self._config()):
            log.warning("%s", warning)
        self.session = self._session_factory(self.zc)
        log.info("zenoh: %s session %s as servoflow/%s (listen %s, connect %s)", self.zc.mode,
                 self.session.zid(), self.zc.robot, ", ".join(self.zc.listen) or "none",
                 ", ".join(self.zc.connect) or "none")

    def start(self) -> None:
        """Declare the keys: targets flow in, queries are answered, the state goes out."""
        import zenoh

        session, z = self.session, self.zc
        assert session is not None, "open() first"
        self.targets = ZenohTargets(z.key("target"), self._schema, self._inbox, self._clock,
                                    max_bytes=z.max_message_bytes, max_rate_hz=z.max_rate_hz,
                                    put_kind=zenoh.SampleKind.PUT)
        # On the thread that received the sample, not a Python thread it wakes for each one
        # (zenoh-python's default): the handler only decodes, checks and makes the inbox's
        # non-blocking put, and one thread hand-over per target less is CPU a fleet of
        # robots on one host needs (bench/README.md, "Fleet over Zenoh").
        self.targets.declare(session, direct_callback(zenoh, self.targets.on_sample))
        self.queries = QueryServer(encoding=zenoh.Encoding.APPLICATION_JSON)
        answers = {"status": status_answer(self._control_path),
                   "meta": json_answer(lambda: robot_meta(self._config(), self.keys))}
        if z.allow_control:
            answers["control"] = control_answer(self._control_path)
        self.queries.start()
        for leaf, answer in answers.items():
            key = z.key(leaf)
            self._declared.append(session.declare_queryable(key, self.queries.callback(key, answer)))
        def latest_wins(leaf: str, encoding: Any) -> Any:
            pub = session.declare_publisher(z.key(leaf), encoding=encoding, express=True,
                                            congestion_control=zenoh.CongestionControl.DROP)
            self._declared.append(pub)
            return pub

        publish = latest_wins("state", zenoh.Encoding.APPLICATION_JSON).put
        if z.ros2_joint_states:
            publish = with_joint_states(publish, latest_wins("joint_states",
                                                             zenoh.Encoding.APPLICATION_CDR).put)
        self.state = StatePublisher(self._state_source, publish, z.state_hz)
        self.state.start()
        # Last: whoever watches for robots sees this one once it answers.
        self._declared.append(session.liveliness().declare_token(z.key("alive")))

    def stop_targets(self) -> None:
        """Stop taking targets (the stop policy parks without a stream pulling at it)."""
        if self.targets is not None:
            self.targets.undeclare()

    def close(self) -> None:
        """Withdraw everything and close the session. Idempotent, never raises."""
        self.stop_targets()
        if self.state is not None:
            self.state.stop()
        for declared in reversed(self._declared):   # the liveliness token goes first
            try:
                declared.undeclare()
            except Exception as exc:
                log.debug("zenoh: undeclare failed: %s", exc)
        self._declared.clear()
        if self.queries is not None:
            self.queries.stop()
        session, self.session = self.session, None
        if session is not None:
            try:
                session.close()
            except Exception as exc:
                log.warning("zenoh: closing the session failed: %s", exc)

    # -- status -----------------------------------------------------------------------------
    def target_stats(self) -> list[dict[str, Any]]:
        """The target key as an entry of status's ``inputs`` (none before start)."""
        return [self.targets.stats()] if self.targets is not None else []

    def stats(self) -> dict[str, Any]:
        session = self.session
        out: dict[str, Any] = {
            "robot": self.zc.robot, "mode": self.zc.mode, "listen": list(self.zc.listen),
            "connect": list(self.zc.connect), "keys": self.keys,
            "session": str(session.zid()) if session is not None else None,
        }
        if session is not None:
            try:
                out["links"] = len(session.info.links())
            except Exception:   # closing under us
                out["links"] = None
        out["queries"] = self.queries.stats() if self.queries is not None else None
        out["state"] = self.state.stats() if self.state is not None else None
        return out

