"""TargetSchema, the JSON message rules and the TargetInbox."""
from __future__ import annotations

import json
import math
import threading
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from servoflow.config.schema import (
    BusConfig,
    DaemonConfig,
    GroupConfig,
    JointConfig,
    RobotConfig,
)
from servoflow.daemon.loop.targets import (
    ErrorCode,
    InputError,
    TargetInbox,
    TargetMessage,
    TargetSchema,
    parse_json_message,
)

HEAD = ("neck_yaw", "neck_pitch", "neck_roll")


@pytest.fixture
def schema() -> TargetSchema:
    joints = [("shoulder", -90.0, 90.0), ("elbow", -120.0, 120.0)] + [(j, -45.0, 45.0) for j in HEAD]
    return TargetSchema(joints, {"head": HEAD})


def parse(schema: TargetSchema, doc: object | bytes, **kw: object) -> TargetMessage:
    data = doc if isinstance(doc, bytes) else json.dumps(doc).encode()
    return parse_json_message(data, schema, 12.5, "test", **kw)  # type: ignore[arg-type]


def rejected(schema: TargetSchema, doc: object | bytes) -> InputError:
    with pytest.raises(InputError) as info:
        parse(schema, doc)
    return info.value


# -- schema ---------------------------------------------------------------------------------


def test_schema_direct_construction(schema: TargetSchema) -> None:
    assert schema.joint_names == ("shoulder", "elbow", *HEAD)
    assert schema.group_names == ("head",)
    assert schema.joint_index("elbow") == 1
    assert schema.limits("elbow") == (-120.0, 120.0)
    assert schema.group_joints["head"] == HEAD
    assert schema.turn == 360.0


def test_schema_group_names_only_and_radians() -> None:
    s = TargetSchema([("a", -1.0, 1.0)], ["gaze"], units="rad")
    assert s.group_names == ("gaze",) and s.group_joints["gaze"] == ()
    assert s.turn == pytest.approx(2 * math.pi)
    # One turn in radians is the tolerance: 1 + 6 is clamped, 1 + 7 refused.
    assert parse(s, {"targets": {"a": 7.0}}).clamped == ("a",)
    assert rejected(s, {"targets": {"a": 7.5}}).code == ErrorCode.RANGE


@pytest.mark.parametrize(
    "joints, groups, text",
    [
        ([("a", 0.0, 1.0), ("a", 0.0, 1.0)], {}, "duplicate joint"),
        ([("a", 1.0, 1.0)], {}, "min < max"),
        ([("a", 0.0, math.inf)], {}, "min < max"),
        ([("a", 0.0, 1.0)], {"a": ()}, "same name as a joint"),
        ([("a", 0.0, 1.0)], {"g": ("b",)}, "unknown joint 'b'"),
    ],
)
def test_schema_refuses_inconsistent_definitions(joints: list, groups: dict, text: str) -> None:
    with pytest.raises(ValueError, match=text):
        TargetSchema(joints, groups)


def test_schema_refuses_unknown_units() -> None:
    with pytest.raises(ValueError, match="units"):
        TargetSchema([("a", 0.0, 1.0)], units="grad")


def test_schema_from_config() -> None:
    def joint(name: str, jid: int, lo: float, hi: float) -> JointConfig:
        return JointConfig(name=name, bus="arm", id=jid, min=lo, max=hi, f=2.0, zeta=0.5, r=1.0)

    cfg = RobotConfig(
        daemon=DaemonConfig(rate_hz=200, units="rad"),
        buses=(BusConfig(name="arm", protocol="dynamixel2", port="loop://", baudrate=1_000_000),),
        joints=(joint("yaw", 1, -1.0, 1.0), joint("pitch", 2, -0.5, 0.5), joint("jaw", 3, 0.0, 0.8),
                JointConfig(name="spin", bus="arm", id=4, min=-3.2, max=3.2, f=1.0, zeta=1.0, r=0.0,
                            period=2 * math.pi)),
        groups=(GroupConfig(name="head", joints=("yaw", "pitch"), euler="zyx", f=2.0, zeta=0.7,
                            r=0.0),),
    )
    s = TargetSchema.from_config(cfg)
    assert s.joint_names == ("yaw", "pitch", "jaw", "spin")
    assert s.wrapping == {"spin"}
    assert s.limits("jaw") == (0.0, 0.8)
    assert s.group_joints == {"head": ("yaw", "pitch")}
    assert s.units == "rad"


@pytest.mark.parametrize("example", ["head.toml", "demo.toml"])
def test_schema_from_shipped_example_configs(example: str) -> None:
    from servoflow.config.loader import load_config

    cfg = load_config(Path(__file__).resolve().parents[1] / "config" / "examples" / example)
    s = TargetSchema.from_config(cfg)
    assert s.joint_names == tuple(j.name for j in cfg.joints)
    assert s.group_joints == {g.name: tuple(g.joints) for g in cfg.groups}
    assert s.group_names  # both examples have an orientation group
    for j in cfg.joints:
        assert s.limits(j.name) == (j.min, j.max)


# -- accepted messages ------------------------------------------------------------------------


def test_targets_and_velocities(schema: TargetSchema) -> None:
    msg = parse(schema, {"targets": {"shoulder": 30, "elbow": -12.5}, "velocities": {"elbow": 4}})
    assert msg.targets == {"shoulder": 30.0, "elbow": -12.5}
    assert all(type(v) is float for v in msg.targets.values())
    assert msg.velocities == {"elbow": 4.0}
    assert msg.received == 12.5 and msg.source == "test" and msg.clamped == ()


def test_partial_and_empty_updates_are_normal(schema: TargetSchema) -> None:
    assert parse(schema, {"targets": {"elbow": 1}}).targets == {"elbow": 1.0}
    assert parse(schema, {"targets": {}}).targets == {}
    assert parse(schema, {"velocities": {"shoulder": 1.5}}).velocities == {"shoulder": 1.5}


def test_whitespace_and_crlf_tolerated(schema: TargetSchema) -> None:
    assert parse(schema, b'  {"targets": {"elbow": 2}}\r\n').targets == {"elbow": 2.0}


def test_outside_limits_is_accepted_and_flagged_clamped(schema: TargetSchema) -> None:
    msg = parse(schema, {"targets": {"shoulder": 100.0, "elbow": -120.0}})
    assert msg.targets["shoulder"] == 100.0  # the loop clamps; the inbox keeps what was asked
    assert msg.clamped == ("shoulder",)  # exactly on the limit is not clamped


def test_one_turn_outside_limits_is_the_boundary(schema: TargetSchema) -> None:
    assert parse(schema, {"targets": {"shoulder": 450.0}}).clamped == ("shoulder",)
    err = rejected(schema, {"targets": {"shoulder": 450.001}})
    assert err.field == "targets.shoulder" and err.code == ErrorCode.RANGE
    assert "limits -90..90 deg" in err.reason
    assert rejected(schema, {"targets": {"shoulder": -450.5}}).code == ErrorCode.RANGE


def test_continuous_joints_take_any_angle() -> None:
    s = TargetSchema([("wheel", -180.0, 180.0), ("arm", -90.0, 90.0)], wrapping=["wheel"])
    msg = parse(s, {"targets": {"wheel": 7200.0}})
    assert msg.targets == {"wheel": 7200.0} and msg.clamped == ()
    err = rejected(s, {"targets": {"wheel": 2e6}})
    assert "continuous joint" in str(err) and err.code == ErrorCode.RANGE
    with pytest.raises(ValueError, match="not a joint"):
        TargetSchema([("arm", -1.0, 1.0)], wrapping=["wheel"])


def test_quaternion_is_normalised(schema: TargetSchema) -> None:
    msg = parse(schema, {"targets": {"head": {"quat": [2, 0, 0, 0]}}})
    assert msg.orientations == {"head": (1.0, 0.0, 0.0, 0.0)}
    q = parse(schema, {"targets": {"head": {"quat": [1, 1, 1, 1]}}}).orientations["head"]
    assert q == pytest.approx((0.5, 0.5, 0.5, 0.5))


def test_group_and_unrelated_joint_together(schema: TargetSchema) -> None:
    msg = parse(schema, {"targets": {"head": {"quat": [1, 0, 0, 0]}, "shoulder": 3}})
    assert msg.targets == {"shoulder": 3.0} and "head" in msg.orientations


# -- rejected messages: each names its field ----------------------------------------------------


@pytest.mark.parametrize(
    "data, field, code, text",
    [
        (b'{"targets": {"elbow": NaN}}', "targets.elbow", ErrorCode.NOT_FINITE,
         "not a finite number (got NaN)"),
        (b'{"targets": {"elbow": Infinity}}', "targets.elbow", ErrorCode.NOT_FINITE, "Infinity"),
        (b'{"targets": {"elbow": -Infinity}}', "targets.elbow", ErrorCode.NOT_FINITE, "-Infinity"),
        (b'{"targets": {"elbow": 1e400}}', "targets.elbow", ErrorCode.RANGE, "got 1e400"),
        (b'{"targets": {"elbow": ' + b"9" * 500 + b"}}", "targets.elbow", ErrorCode.RANGE,
         "out of range"),
        (b'{"targets": {"elbow": 2e6}}', "targets.elbow", ErrorCode.RANGE, "out of range"),
        (b'{"targets": {"elbow": true}}', "targets.elbow", ErrorCode.TYPE, "got true"),
        (b'{"targets": {"elbow": null}}', "targets.elbow", ErrorCode.TYPE, "got null"),
        (b'{"targets": {"elbow": "12"}}', "targets.elbow", ErrorCode.TYPE, 'got string "12"'),
        (b'{"targets": {"elbow": [1]}}', "targets.elbow", ErrorCode.TYPE, "got array"),
        (b'{"targets": {"elbow": {"quat": [1,0,0,0]}}}', "targets.elbow", ErrorCode.TYPE,
         "got object"),
        (b'{"targets": {"wrist": 1}}', "targets.wrist", ErrorCode.UNKNOWN,
         "unknown joint or group (known: shoulder, elbow, neck_yaw, neck_pitch, neck_roll, head)"),
        (b'{"velocities": {"wrist": 1}}', "velocities.wrist", ErrorCode.UNKNOWN,
         "unknown joint (known: shoulder, elbow,"),
        (b'{"velocities": {"head": 1}}', "velocities.head", ErrorCode.UNKNOWN,
         "orientation group; velocities are for joints only"),
        (b'{"velocities": {"elbow": 1e5}}', "velocities.elbow", ErrorCode.RANGE, "deg/s"),
        (b'{"velocities": {"elbow": NaN}}', "velocities.elbow", ErrorCode.NOT_FINITE, "NaN"),
        (b'{"targets": [1, 2]}', "targets", ErrorCode.STRUCTURE, "expected an object (got array)"),
        (b'{"velocities": 3}', "velocities", ErrorCode.STRUCTURE, "expected an object"),
        (b'{"target": {"elbow": 1}}', "message", ErrorCode.STRUCTURE, 'unknown field "target"'),
        (b"{}", "message", ErrorCode.STRUCTURE, '"targets" or "velocities"'),
        (b"[]", "message", ErrorCode.STRUCTURE, "expected a JSON object (got array)"),
        (b"42", "message", ErrorCode.STRUCTURE, "expected a JSON object"),
        (b'"x"', "message", ErrorCode.STRUCTURE, "expected a JSON object"),
        (b'{"targets": {"elbow": 1, "elbow": 2}}', "message", ErrorCode.DUPLICATE,
         'duplicate key "elbow"'),
        (b'{"targets": {"elbow": 1}', "message", ErrorCode.SYNTAX, "invalid JSON"),
        (b'{"targets": {"elbow": 1}} x', "message", ErrorCode.SYNTAX, "Extra data"),
        (b"", "message", ErrorCode.SYNTAX, "invalid JSON"),
        (b'{"targets": {"elbow": 1}}\xff', "message", ErrorCode.ENCODING,
         "not valid UTF-8 (byte 0xff at offset 25)"),
        (b"[" * 3000, "message", ErrorCode.SYNTAX, "nested too deeply"),
        (b'{"targets": {"head": 1}}', "targets.head", ErrorCode.TYPE,
         'orientation group expects {"quat": [w, x, y, z]}'),
        (b'{"targets": {"head": {"quat": [1, 0, 0]}}}', "targets.head.quat",
         ErrorCode.QUATERNION, "needs 4 numbers"),
        (b'{"targets": {"head": {"quat": [0, 0, 0, 0]}}}', "targets.head.quat",
         ErrorCode.QUATERNION, "zero-length"),
        (b'{"targets": {"head": {"quat": [1, 0, NaN, 0]}}}', "targets.head.quat[2]",
         ErrorCode.NOT_FINITE, "NaN"),
        (b'{"targets": {"head": {"quat": [1, 0, true, 0]}}}', "targets.head.quat[2]",
         ErrorCode.TYPE, "got true"),
        (b'{"targets": {"head": {"quat": "1,0,0,0"}}}', "targets.head.quat", ErrorCode.TYPE,
         "expected an array"),
        (b'{"targets": {"head": {"quat": [1,0,0,0], "euler": 1}}}', "targets.head",
         ErrorCode.STRUCTURE, 'unknown field "euler"'),
        (b'{"targets": {"head": {"quat": [1,0,0,0]}, "neck_yaw": 1}}', "targets.neck_yaw",
         ErrorCode.CONFLICT, "driven by orientation group head"),
    ],
)
def test_rejections_name_field_and_reason(schema: TargetSchema, data: bytes, field: str,
                                          code: str, text: str) -> None:
    err = rejected(schema, data)
    assert err.field == field
    assert err.code == code
    assert text in str(err)
    assert str(err).startswith(f"{field}: ")


def test_size_cap(schema: TargetSchema) -> None:
    doc = b'{"targets": {"elbow": 1}}' + b" " * 100
    assert parse(schema, doc, max_bytes=len(doc)).targets == {"elbow": 1.0}
    with pytest.raises(InputError, match=r"too large \(125 bytes; at most 124\)") as info:
        parse(schema, doc, max_bytes=len(doc) - 1)
    assert info.value.code == ErrorCode.SIZE


def test_hostile_names_are_escaped_in_errors(schema: TargetSchema) -> None:
    err = rejected(schema, {"targets": {"a\nb" + "x" * 100: 1}})
    assert "\n" not in str(err) and len(err.field) < 80


def test_known_list_is_elided_for_big_robots() -> None:
    s = TargetSchema([(f"j{i}", -1.0, 1.0) for i in range(20)])
    err = rejected(s, {"targets": {"nope": 0}})
    assert "j0, j1, j2, j3, j4, j5, j6, j7, ..." in str(err)


def test_bad_message_is_atomic(schema: TargetSchema) -> None:
    """One bad field rejects everything: the good fields do not reach the inbox either."""
    inbox = TargetInbox(schema)
    with pytest.raises(InputError):
        parse(schema, {"targets": {"shoulder": 10, "elbow": "x"}})
    assert inbox.drain().messages == 0


# -- the inbox -----------------------------------------------------------------------------------


def msg(targets: dict | None = None, velocities: dict | None = None,
        orientations: dict | None = None, t: float = 0.0) -> TargetMessage:
    return TargetMessage(targets or {}, velocities or {}, orientations or {}, t, "test")


def test_drain_reports_latest_per_joint_with_arrival_time(schema: TargetSchema) -> None:
    inbox = TargetInbox(schema)
    inbox.put(msg({"shoulder": 1.0, "elbow": 2.0}, t=1.0))
    inbox.put(msg({"shoulder": 5.0}, t=2.0))
    snap = inbox.drain()
    assert snap.messages == 2
    assert snap.changed_targets(schema) == {"shoulder": 5.0, "elbow": 2.0}
    assert snap.target_received[0] == 2.0 and snap.target_received[1] == 1.0
    assert not snap.target_changed[2:].any()
    assert np.isnan(snap.targets[2:]).all()  # never received


def test_drain_clears_changes_but_keeps_latest_values(schema: TargetSchema) -> None:
    inbox = TargetInbox(schema)
    inbox.put(msg({"elbow": 2.0}, t=1.0))
    inbox.drain()
    snap = inbox.drain()
    assert snap.messages == 0 and not snap.target_changed.any()
    assert snap.targets[1] == 2.0  # still the latest target for a loop that asks


def test_velocity_belongs_to_its_target(schema: TargetSchema) -> None:
    inbox = TargetInbox(schema)
    inbox.put(msg({"elbow": 2.0}, {"elbow": 10.0}))
    snap = inbox.drain()
    assert snap.velocities[1] == 10.0 and snap.velocity_changed[1]
    inbox.put(msg({"elbow": 3.0}))  # a target without velocity: no stale feed-forward
    snap = inbox.drain()
    assert np.isnan(snap.velocities[1]) and snap.velocity_changed[1]
    inbox.put(msg(velocities={"elbow": -1.0}))  # velocity only: target unchanged
    snap = inbox.drain()
    assert snap.velocities[1] == -1.0 and not snap.target_changed[1]


def test_orientations(schema: TargetSchema) -> None:
    inbox = TargetInbox(schema)
    inbox.put(msg(orientations={"head": (0.0, 1.0, 0.0, 0.0)}, t=3.0))
    snap = inbox.drain()
    assert snap.orientation_changed[0] and snap.orientation_received[0] == 3.0
    assert tuple(snap.orientations[0]) == (0.0, 1.0, 0.0, 0.0)


def test_clamped_counted(schema: TargetSchema) -> None:
    inbox = TargetInbox(schema)
    inbox.put(parse(schema, {"targets": {"shoulder": 120, "elbow": 130}}))
    assert inbox.drain().clamped == 2 and inbox.counters.clamped == 2


def test_drain_reuses_its_snapshot_and_does_not_allocate(schema: TargetSchema) -> None:
    inbox = TargetInbox(schema)
    first = inbox.drain()
    message = msg({"shoulder": 1.0, "elbow": 2.0}, {"elbow": 1.0})
    inbox.put(message)
    inbox.drain()
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        for _ in range(200):
            inbox.put(message)
            snap = inbox.drain()
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    assert snap is first and snap.targets is first.targets
    grown = sum(s.size_diff for s in after.compare_to(before, "filename")
                if "targets.py" in str(s.traceback))
    assert grown < 1024  # nothing accumulates per put/drain


def test_put_and_drain_concurrently_never_split_a_message(schema: TargetSchema) -> None:
    """Writers put (k, -k) pairs; a drain must never see one half of a pair."""
    inbox = TargetInbox(schema)
    stop = threading.Event()

    def writer() -> None:
        k = 0
        while not stop.is_set():
            k += 1
            inbox.put(msg({"shoulder": float(k), "elbow": float(-k)}))

    threads = [threading.Thread(target=writer) for _ in range(2)]
    for t in threads:
        t.start()
    try:
        seen = 0
        for _ in range(3000):
            snap = inbox.drain()
            if snap.target_changed[0]:
                seen += 1
                assert snap.targets[0] == -snap.targets[1]
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert seen > 0
    assert inbox.counters.messages >= seen
