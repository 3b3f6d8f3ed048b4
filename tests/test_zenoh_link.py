"""The daemon on a Zenoh network, with real sessions on loopback (peer mode, scouting off).

Two daemons on the emulator, ``arm1`` (control allowed) and ``arm2`` (a low per-source rate
limit), link to one hub session that plays the remote controller: it puts targets, queries
status, meta and control, and watches liveliness. A session opens and closes in a few
milliseconds here, so the cost is the daemons' start (about 0.4 s each).
"""
from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import zenoh
from test_bad_input_corpus import JSON_CORPUS
from zenoh_rig import Hub, ZenohRobot, error_json, query, reply_json, wait_for, wait_matching

from servoflow.daemon.inputs.common import json_decoder
from servoflow.daemon.loop.targets import InputError
from servoflow.daemon.service.robot_meta import servoflow_version


@pytest.fixture(scope="module")
def hub() -> Iterator[Hub]:
    h = Hub()
    yield h
    h.close()


@pytest.fixture(scope="module")
def arm1(hub: Hub, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ZenohRobot]:
    r = ZenohRobot(tmp_path_factory.mktemp("arm1"), "arm1", hub, allow_control=True)
    yield r
    r.close()


@pytest.fixture(scope="module")
def arm2(hub: Hub, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ZenohRobot]:
    r = ZenohRobot(tmp_path_factory.mktemp("arm2"), "arm2", hub, max_rate_hz=20.0)
    yield r
    r.close()


def still(**targets: float) -> bytes:
    """A message that sets each joint to a target at rest (velocity 0): one-off targets a
    few hundred ms apart would otherwise read as a stream to extrapolate."""
    return json.dumps({"targets": targets, "velocities": dict.fromkeys(targets, 0.0)}).encode()


def publisher(hub: Hub, robot: ZenohRobot) -> zenoh.Publisher:
    pub = hub.session.declare_publisher(robot.key("target"))
    wait_matching(pub)
    return pub


# -- targets ---------------------------------------------------------------------------------

def test_a_remote_put_moves_the_emulated_servos(hub: Hub, arm1: ZenohRobot) -> None:
    pub = publisher(hub, arm1)
    pub.put(still(shoulder=30.0, elbow=-45.0))
    arm1.wait_goal("shoulder", 30.0)
    arm1.wait_goal("elbow", -45.0)
    counts = arm1.target_counts()
    assert counts["accepted"] >= 1 and counts["address"] == "servoflow/arm1/target"
    pub.undeclare()


def test_two_robots_never_see_each_others_targets(hub: Hub, arm1: ZenohRobot,
                                                   arm2: ZenohRobot) -> None:
    to_arm1, to_arm2 = publisher(hub, arm1), publisher(hub, arm2)
    before = arm2.target_counts()["bytes_in"]
    to_arm1.put(still(elbow=20.0))
    arm1.wait_goal("elbow", 20.0)
    to_arm2.put(still(elbow=-20.0))
    arm2.wait_goal("elbow", -20.0)
    # each saw exactly its own message: arm2's bytes are its message's, and arm1 kept 20
    assert arm2.target_counts()["bytes_in"] - before == len(still(elbow=-20.0))
    assert arm1.goal("elbow") == pytest.approx(20.0, abs=0.5)
    to_arm1.undeclare()
    to_arm2.undeclare()


def bad_messages(robot: ZenohRobot) -> list[bytes]:
    """The corpus entries this robot's decoder refuses (some "unknown joint" entries name
    joints it has)."""
    assert robot.config.zenoh is not None
    decode = json_decoder(robot.config.zenoh.max_message_bytes)
    bad = []
    for _name, data, _code in JSON_CORPUS:
        try:
            decode(data, robot.daemon.schema, 0.0, "probe")
        except InputError:
            bad.append(data)
    return bad


def test_bad_messages_are_counted_and_never_applied(hub: Hub, arm1: ZenohRobot) -> None:
    pub = publisher(hub, arm1)
    pub.put(still(shoulder=10.0))
    arm1.wait_goal("shoulder", 10.0)
    loop = arm1.daemon.loop
    assert loop is not None
    targets_before = loop.target.copy()
    before = arm1.target_counts()
    corpus = bad_messages(arm1)
    assert len(corpus) > 50
    oversized = b'{"targets": {"shoulder": 50.0}, "pad": "' + b"x" * 5000 + b'"}'
    for data in [*corpus, oversized]:
        pub.put(data)
    pub.delete()    # a delete on the key is no target either
    expected = len(corpus) + 2
    wait_for(lambda: arm1.target_counts()["rejected"] - before["rejected"] == expected,
             lambda: f"rejected {arm1.target_counts()['rejected'] - before['rejected']} of {expected}")
    after = arm1.target_counts()
    assert after["accepted"] == before["accepted"]
    assert after["rejected_by"].get("size", 0) - before["rejected_by"].get("size", 0) >= 1
    assert after["last_error"]
    assert (loop.target == targets_before).all()
    assert arm1.goal("shoulder") == pytest.approx(10.0, abs=0.5)
    pub.undeclare()


def test_each_named_source_has_its_own_rate_budget(hub: Hub, arm2: ZenohRobot) -> None:
    """arm2 takes 20 messages/s per source (burst 10): a flood from a session that names
    itself is cut, while messages from elsewhere (here: unnamed ones) still get through."""
    flood = publisher(hub, arm2)
    before = arm2.target_counts()
    for k in range(40):
        flood.put(still(shoulder=-1.0 - k / 100), source_info=zenoh.SourceInfo(flood.id, k))
    wait_for(lambda: arm2.target_counts()["accepted"] + arm2.target_counts()["rejected"]
             - before["accepted"] - before["rejected"] == 40, lambda: "40 messages counted")
    limited = arm2.target_counts()["rate_limited"] - before["rate_limited"]
    assert 20 <= limited < 40
    assert f"Zenoh session {hub.session.zid()}" in arm2.target_counts()["last_error"]
    flood.put(still(shoulder=42.0))     # no source_info: another budget
    arm2.wait_goal("shoulder", 42.0)
    flood.undeclare()


# -- queries ---------------------------------------------------------------------------------

def test_status_query_answers_what_status_json_shows(hub: Hub, arm1: ZenohRobot) -> None:
    status = reply_json(query(hub.session, arm1.key("status")))
    assert status["state"] == "running"
    assert [j["name"] for j in status["joints"]] == ["shoulder", "elbow"]
    assert status["zenoh"]["robot"] == "arm1" and status["zenoh"]["links"] == 1
    assert any(i["type"] == "zenoh" for i in status["inputs"])
    assert status.keys() == arm1.status().keys()


def test_meta_query_describes_the_robot(hub: Hub, arm1: ZenohRobot) -> None:
    meta = reply_json(query(hub.session, arm1.key("meta")))
    assert meta["robot"] == "arm1" and meta["units"] == "deg" and meta["rate_hz"] == 100.0
    assert meta["servoflow"] == servoflow_version()
    assert [(j["name"], j["min"], j["max"], j["model"]) for j in meta["joints"]] == [
        ("shoulder", -90.0, 90.0, "XL430-W250"), ("elbow", -120.0, 120.0, "XL430-W250")]
    assert meta["buses"] == [{"name": "a", "protocol": "dynamixel2", "baudrate": 1_000_000,
                              "feedback_hz": 50.0}]
    assert meta["keys"]["target"] == "servoflow/arm1/target"
    assert meta["keys"]["control"] == "servoflow/arm1/control"


def test_a_wildcard_query_reaches_every_robot(hub: Hub, arm1: ZenohRobot, arm2: ZenohRobot) -> None:
    querier = hub.session.declare_querier("servoflow/*/meta", timeout=5.0)
    for robot in (arm1, arm2):
        probe = hub.session.declare_querier(robot.key("meta"))
        wait_matching(probe)
        probe.undeclare()
    replies = [json.loads(r.ok.payload.to_bytes()) for r in querier.get() if r.ok]
    querier.undeclare()
    assert sorted(m["robot"] for m in replies) == ["arm1", "arm2"]


def test_control_answers_the_tuning_commands(hub: Hub, arm1: ZenohRobot) -> None:
    got = reply_json(query(hub.session, arm1.key("control"), b'{"cmd": "get", "name": "elbow"}'))
    assert got["ok"] is True and got["params"] == {"f": 4.0, "zeta": 1.0, "r": 0.0}
    tuned = reply_json(query(hub.session, arm1.key("control"),
                             b'{"cmd": "tune", "name": "elbow", "zeta": 0.8}'))
    assert tuned["ok"] is True and tuned["new"]["zeta"] == 0.8
    loop = arm1.daemon.loop
    assert loop is not None
    assert float(loop.follower.zeta[loop.names.index("elbow")]) == 0.8
    # the control socket's own validation and words
    refused = error_json(query(hub.session, arm1.key("control"),
                               b'{"cmd": "tune", "name": "elbow", "zeta": -1}'))
    assert refused["ok"] is False and "zeta" in refused["error"]
    assert float(loop.follower.zeta[loop.names.index("elbow")]) == 0.8
    # what is not a tuning command is not relayed
    for request in (b'{"cmd": "reboot", "name": "elbow"}', b'{"cmd": "reload"}', b"[1]",
                    b"{not json", b"", b"[" * 100 + b"]" * 100):
        error = error_json(query(hub.session, arm1.key("control"), request))
        assert error["ok"] is False and error["error"], request
    reply_json(query(hub.session, arm1.key("control"), b'{"cmd": "tune", "name": "elbow", "zeta": 1.0}'))


def test_control_is_not_served_without_allow_control(hub: Hub, arm2: ZenohRobot) -> None:
    reply_json(query(hub.session, arm2.key("meta")))   # arm2 answers on its keys ...
    replies = list(hub.session.get(arm2.key("control"), payload=b'{"cmd": "get"}', timeout=0.3))
    assert replies == []                                  # ... but has no control key


# -- liveliness, state, lifecycle ---------------------------------------------------------------

class CountingFeed:
    """A state feed whose state changes each time ``advance`` is called (handed at once to
    its subscriber, as the feed hands a new state to a subscriber due for it)."""

    def __init__(self) -> None:
        self.threaded = False       # encodes on the loop's thread: the publisher's own puts
        self.seq = 0
        self.sinks: list[Any] = []
        self.rates: list[float] = []

    def subscribe(self, sink: Any, rate_hz: float, name: str = "") -> Any:
        self.sinks.append(sink)
        self.rates.append(rate_hz)
        return sink

    def unsubscribe(self, sub: Any) -> None:
        self.sinks.remove(sub)

    def advance(self) -> None:
        self.seq += 1
        state = SimpleNamespace(json=json.dumps({"seq": self.seq, "time": 0.0, "units": "deg",
                                                 "joints": {}, "groups": {}}).encode())
        for sink in self.sinks:
            sink(state)


def test_liveliness_and_state_come_and_go_with_the_daemon(
        hub: Hub, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[tuple[str, str]] = []
    watcher = hub.session.liveliness().declare_subscriber(
        "servoflow/*/alive", lambda s: seen.append((str(s.key_expr), str(s.kind))), history=True)
    states: list[dict] = []
    listener = hub.session.declare_subscriber(
        "servoflow/arm3/state", lambda s: states.append(json.loads(s.payload.to_bytes())))
    source = CountingFeed()
    from servoflow.daemon.service.runtime import Daemon
    monkeypatch.setattr(Daemon, "_state_source", lambda self: source)
    robot = ZenohRobot(tmp_path / "arm3", "arm3", hub, state_hz=100.0)
    try:
        wait_for(lambda: ("servoflow/arm3/alive", "SampleKind.PUT") in seen, lambda: str(seen))
        assert source.rates == [100.0]     # the publisher subscribed at state_hz
        # each state the feed hands over goes out once
        for k in (1, 2, 3):
            source.advance()
            wait_for(lambda: states and states[-1]["seq"] == k, lambda: f"{states[-3:]}")
        assert robot.status()["zenoh"]["state"]["published"] == 3
        assert [s["seq"] for s in states] == [1, 2, 3]
    finally:
        robot.close()
    assert source.sinks == []              # unsubscribed when the daemon stopped
    wait_for(lambda: ("servoflow/arm3/alive", "SampleKind.DELETE") in seen, lambda: str(seen))
    assert list(hub.session.liveliness().get("servoflow/arm3/alive", timeout=1.0)) == []
    watcher.undeclare()
    listener.undeclare()


def test_the_state_key_carries_the_daemons_joint_state(hub: Hub, arm1: ZenohRobot) -> None:
    """Without a stand-in: the daemon's own state feed is what goes out on the state key,
    a new seq each publication, with every joint and where its servo is."""
    states: list[dict] = []
    listener = hub.session.declare_subscriber(
        arm1.key("state"), lambda s: states.append(json.loads(s.payload.to_bytes())))
    try:
        wait_for(lambda: len(states) >= 3, lambda: f"{len(states)} states")
        seqs = [s["seq"] for s in states[:3]]
        assert seqs == sorted(set(seqs))
        last = states[-1]
        assert last["units"] == "deg" and set(last["joints"]) == {j.name for j in arm1.config.joints}
        joint = arm1.config.joints[0].name
        assert math.isclose(last["joints"][joint]["commanded"], arm1.goal(joint), abs_tol=1.0)
        # the feed makes a state for the publisher at state_hz, each one goes out: hardly
        # one is replaced by the next before its put
        wait_for(lambda: arm1.status()["zenoh"]["state"]["published"] >= 20, lambda: "20 publications")
        counts = arm1.status()["zenoh"]["state"]
        assert counts["superseded"] <= counts["published"] // 5, counts
    finally:
        listener.undeclare()


def test_stopping_the_inputs_stops_zenoh_targets(hub: Hub, tmp_path: Path) -> None:
    """The park stop policy silences every stream before it parks, Zenoh's included."""
    robot = ZenohRobot(tmp_path / "arm4", "arm4", hub)
    try:
        pub = publisher(hub, robot)
        pub.put(still(shoulder=15.0))
        robot.wait_goal("shoulder", 15.0)
        robot.daemon._stop_inputs()
        wait_for(lambda: not pub.matching_status.matching, lambda: "subscriber still declared")
        pub.put(still(shoulder=-15.0))
        assert robot.target_counts()["accepted"] == 1
        assert math.isclose(robot.goal("shoulder"), 15.0, abs_tol=0.5)
        pub.undeclare()
    finally:
        robot.close()
