"""A corpus of bad messages, sent through the parsers and through live servers, plus fuzzing.

Every entry must be rejected with a named error of the expected kind and counted, never raise
out of a server, and leave the server serving the next good message.
"""
from __future__ import annotations

import json
import math
import random
import socket
import struct
import time
from collections import Counter
from collections.abc import Iterator

import pytest
import serial
from hypothesis import given
from hypothesis import strategies as st
from pythonosc.osc_message_builder import OscMessageBuilder

from servoflow.config.schema import InputConfig
from servoflow.daemon.inputs import InputManager, LineFramer, parse_osc_packet
from servoflow.daemon.loop.targets import (
    ErrorCode,
    InputError,
    TargetInbox,
    TargetMessage,
    TargetSchema,
    parse_json_message,
)

HEAD = ("neck_yaw", "neck_pitch", "neck_roll")
E = ErrorCode
_rng = random.Random(20261213)

# (name, bytes, expected ErrorCode)
JSON_CORPUS: list[tuple[str, bytes, str]] = [
    ("trailing comma", b'{"targets": {"elbow": 1,}}', E.SYNTAX),
    ("unquoted keys", b"{targets: {elbow: 1}}", E.SYNTAX),
    ("single quotes", b"{'targets': {'elbow': 1}}", E.SYNTAX),
    ("python literal", b'{"targets": {"elbow": None}}', E.SYNTAX),
    ("hex number", b'{"targets": {"elbow": 0x10}}', E.SYNTAX),
    ("partial line", b'{"targets": {"elbow": ', E.SYNTAX),
    ("partial object", b'{"targets": {"elbow": 1}', E.SYNTAX),
    ("two objects", b'{"targets": {}}{"targets": {}}', E.SYNTAX),
    ("empty", b"", E.SYNTAX),
    ("whitespace only", b"   \t ", E.SYNTAX),
    ("control char in key", b'{"targets": {"el\x01bow": 1}}', E.SYNTAX),
    ("NaN", b'{"targets": {"elbow": NaN}}', E.NOT_FINITE),
    ("Infinity", b'{"targets": {"elbow": Infinity}}', E.NOT_FINITE),
    ("-Infinity", b'{"targets": {"elbow": -Infinity}}', E.NOT_FINITE),
    ("NaN velocity", b'{"targets": {"elbow": 1}, "velocities": {"elbow": NaN}}', E.NOT_FINITE),
    ("NaN in quaternion", b'{"targets": {"head": {"quat": [NaN, 0, 0, 1]}}}', E.NOT_FINITE),
    ("float overflow", b'{"targets": {"elbow": 1e400}}', E.RANGE),
    ("negative overflow", b'{"targets": {"elbow": -1e309}}', E.RANGE),
    ("huge integer", b'{"targets": {"elbow": ' + b"9" * 1000 + b"}}", E.RANGE),
    ("beyond a turn", b'{"targets": {"elbow": 1000}}', E.RANGE),
    ("absurd", b'{"targets": {"elbow": 1e300}}', E.RANGE),
    ("absurd velocity", b'{"targets": {"elbow": 0}, "velocities": {"elbow": 1e9}}', E.RANGE),
    ("unknown joint", b'{"targets": {"wrist": 1}}', E.UNKNOWN),
    ("unknown velocity joint", b'{"velocities": {"wrist": 1}}', E.UNKNOWN),
    ("code as a name", b'{"targets": {"__import__(\'os\').system(\'id\')": 1}}', E.UNKNOWN),
    ("lone surrogate name", b'{"targets": {"\\ud800": 1}}', E.UNKNOWN),
    ("string value", b'{"targets": {"elbow": "30"}}', E.TYPE),
    ("code as a value", b'{"targets": {"elbow": "__import__(\'os\').system(\'id\')"}}', E.TYPE),
    ("boolean value", b'{"targets": {"elbow": true}}', E.TYPE),
    ("null value", b'{"targets": {"elbow": null}}', E.TYPE),
    ("array value", b'{"targets": {"elbow": [1]}}', E.TYPE),
    ("object value", b'{"targets": {"elbow": {"value": 1}}}', E.TYPE),
    ("nested arrays value", b'{"targets": {"elbow": ' + b"[" * 20 + b"]" * 20 + b"}}", E.TYPE),
    ("nested to the depth limit", b'{"a":' * 32 + b"1" + b"}" * 32, E.STRUCTURE),
    ("brackets in a name", b'{"targets": {"' + b"[{" * 100 + b'": 1}}', E.UNKNOWN),
    ("escaped quote then brackets in a name",
     b'{"targets": {"\\\"' + b"[" * 100 + b'": 1}}', E.UNKNOWN),
    ("group as number", b'{"targets": {"head": 0.5}}', E.TYPE),
    ("targets not object", b'{"targets": [["elbow", 1]]}', E.STRUCTURE),
    ("velocities not object", b'{"targets": {}, "velocities": "fast"}', E.STRUCTURE),
    ("unknown top-level key", b'{"targets": {}, "exec": "rm -rf /"}', E.STRUCTURE),
    ("top-level array", b'[{"targets": {"elbow": 1}}]', E.STRUCTURE),
    ("top-level number", b"42", E.STRUCTURE),
    ("top-level string", b'"targets"', E.STRUCTURE),
    ("top-level null", b"null", E.STRUCTURE),
    ("top-level true", b"true", E.STRUCTURE),
    ("empty object", b"{}", E.STRUCTURE),
    ("duplicate joint", b'{"targets": {"elbow": 1, "elbow": 2}}', E.DUPLICATE),
    ("duplicate top-level", b'{"targets": {"elbow": 1}, "targets": {"elbow": 2}}', E.DUPLICATE),
    ("deeply nested", b"[" * 4000, E.SYNTAX),
    ("one past the depth limit", b'{"a":' * 33 + b"1" + b"}" * 33, E.SYNTAX),
    ("deeply nested objects", b'{"a":' * 600 + b"1" + b"}" * 600, E.SYNTAX),
    ("deeply nested in targets", b'{"targets": {"elbow": ' + b"[" * 4000, E.SYNTAX),
    ("deeply nested after a string", b'{"targets": {"a\\\\": ' + b"[" * 40 + b"]" * 40 + b"}}",
     E.SYNTAX),
    ("oversized", b'{"targets": {"elbow": 1}}' + b" " * 5000, E.SIZE),
    ("invalid UTF-8 byte", b'{"targets": {"elbow": 1}}\xff', E.ENCODING),
    ("truncated UTF-8", b'{"targets": {"\xc3": 1}}', E.ENCODING),
    ("overlong UTF-8", b'{"targets": {"\xc0\xaf": 1}}', E.ENCODING),
    ("UTF-8 surrogate", b'{"targets": {"\xed\xa0\x80": 1}}', E.ENCODING),
    ("UTF-16 JSON", '{"targets": {"elbow": 1}}'.encode("utf-16"), E.ENCODING),
    ("UTF-8 BOM", b'\xef\xbb\xbf{"targets": {"elbow": 1}}', E.SYNTAX),
    ("NUL bytes", b"\x00" * 64, E.SYNTAX),
    ("binary garbage", bytes(_rng.randrange(128, 256) for _ in range(300)), E.ENCODING),
    ("ascii garbage", bytes(_rng.randrange(33, 127) for _ in range(300)), E.SYNTAX),
    ("zero quaternion", b'{"targets": {"head": {"quat": [0, 0, 0, 0]}}}', E.QUATERNION),
    ("short quaternion", b'{"targets": {"head": {"quat": [1, 0, 0]}}}', E.QUATERNION),
    ("long quaternion", b'{"targets": {"head": {"quat": [1, 0, 0, 0, 0]}}}', E.QUATERNION),
    ("group and its joint", b'{"targets": {"head": {"quat": [1, 0, 0, 0]}, "neck_roll": 1}}',
     E.CONFLICT),
]

GOOD = b'{"targets": {"shoulder": 12.0}}'


def osc_message(address: str, tags: str, payload: bytes) -> bytes:
    def pad(b: bytes) -> bytes:
        b += b"\x00"
        return b + b"\x00" * (-len(b) % 4)
    return pad(address.encode()) + pad(tags.encode()) + payload


def osc_bundle(*elements: bytes) -> bytes:
    return b"#bundle\x00" + b"\x00" * 7 + b"\x01" + b"".join(
        struct.pack(">i", len(e)) + e for e in elements)


def nested_bundle(depth: int) -> bytes:
    inner = osc_message("/servoflow/elbow", ",f", struct.pack(">f", 1.0))
    for _ in range(depth):
        inner = osc_bundle(inner)
    return inner


F1 = struct.pack(">f", 1.0)
OSC_CORPUS: list[tuple[str, bytes, str]] = [
    ("empty", b"", E.SYNTAX),
    ("not OSC", b"hello world\x00", E.SYNTAX),
    ("JSON on the OSC port", GOOD, E.SYNTAX),
    ("no NUL", b"/servoflow/elbow", E.SYNTAX),
    ("no arguments", osc_message("/servoflow/elbow", ",", b""), E.TYPE),
    ("no type tag", b"/servoflow/elbow\x00\x00\x00\x00", E.TYPE),
    ("type tag without comma", osc_message("/servoflow/elbow", "f", F1), E.SYNTAX),
    ("truncated float", osc_message("/servoflow/elbow", ",d", b"\x00\x00"), E.SYNTAX),
    ("string argument", osc_message("/servoflow/elbow", ",s", b"1.0\x00"), E.TYPE),
    ("blob argument", osc_message("/servoflow/elbow", ",b", b"\x00\x00\x00\x04abcd"), E.TYPE),
    ("true argument", osc_message("/servoflow/elbow", ",T", b""), E.TYPE),
    ("nil argument", osc_message("/servoflow/elbow", ",N", b""), E.TYPE),
    ("unknown type tags", osc_message("/servoflow/elbow", ",zzzzzzzzzzzz", b""), E.TYPE),
    ("two numbers for a joint", osc_message("/servoflow/elbow", ",ff", F1 + F1), E.TYPE),
    ("NaN", osc_message("/servoflow/elbow", ",f", struct.pack(">f", math.nan)), E.NOT_FINITE),
    ("inf", osc_message("/servoflow/elbow", ",d", struct.pack(">d", math.inf)), E.NOT_FINITE),
    ("beyond a turn", osc_message("/servoflow/elbow", ",f", struct.pack(">f", 1e4)), E.RANGE),
    ("unknown joint", osc_message("/servoflow/wrist", ",f", F1), E.UNKNOWN),
    ("outside prefix", osc_message("/other/elbow", ",f", F1), E.UNKNOWN),
    ("wildcard address", osc_message("/servoflow/*", ",f", F1), E.UNKNOWN),
    ("invalid UTF-8 address", b"/servoflow/\xff\x00\x00\x00\x00,f\x00\x00" + F1, E.ENCODING),
    ("quaternion of 3", osc_message("/servoflow/head", ",fff", F1 * 3), E.QUATERNION),
    ("zero quaternion", osc_message("/servoflow/head", ",ffff", struct.pack(">f", 0.0) * 4),
     E.QUATERNION),
    ("bundle truncated", b"#bundle\x00\x00\x00", E.SYNTAX),
    ("bundle bad size", b"#bundle\x00" + b"\x00" * 8 + struct.pack(">i", 999) + b"/x\x00\x00",
     E.SYNTAX),
    ("bundle negative size", b"#bundle\x00" + b"\x00" * 8 + struct.pack(">i", -4), E.SYNTAX),
    ("bundle torn size", b"#bundle\x00" + b"\x00" * 8 + b"\x00\x00", E.SYNTAX),
    ("bundle deeply nested", nested_bundle(20), E.SYNTAX),
    ("bundle with a bad member", osc_bundle(osc_message("/servoflow/elbow", ",f", F1),
                                            osc_message("/servoflow/wrist", ",f", F1)), E.UNKNOWN),
    ("bundle naming a joint twice", osc_bundle(osc_message("/servoflow/elbow", ",f", F1),
                                               osc_message("/servoflow/elbow", ",f", F1)),
     E.DUPLICATE),
    ("oversized", osc_message("/servoflow/elbow", ",f", F1) + b"\x00" * 5000, E.SIZE),
]


@pytest.fixture
def schema() -> TargetSchema:
    joints = [("shoulder", -90.0, 90.0), ("elbow", -120.0, 120.0)] + [(j, -45.0, 45.0) for j in HEAD]
    return TargetSchema(joints, {"head": HEAD})


def ids(corpus: list[tuple[str, bytes, str]]) -> list[str]:
    return [name for name, _, _ in corpus]


@pytest.mark.parametrize("name, data, code", JSON_CORPUS, ids=ids(JSON_CORPUS))
def test_json_corpus_entry_rejected_with_named_error(schema: TargetSchema, name: str, data: bytes,
                                                     code: str) -> None:
    with pytest.raises(InputError) as info:
        parse_json_message(data, schema, 0.0, "corpus")
    err = info.value
    assert err.code == code, str(err)
    assert err.field and str(err).startswith(err.field + ": ") and err.reason
    assert len(str(err)) < 300 and str(err).isprintable()


@pytest.mark.parametrize("name, data, code", OSC_CORPUS, ids=ids(OSC_CORPUS))
def test_osc_corpus_entry_rejected_with_named_error(schema: TargetSchema, name: str, data: bytes,
                                                    code: str) -> None:
    with pytest.raises(InputError) as info:
        parse_osc_packet(data, schema, 0.0, "corpus")
    assert info.value.code == code, str(info.value)
    assert str(info.value).isprintable()


def test_python_osc_unknown_tags_do_not_flood_the_log(schema: TargetSchema,
                                                      caplog: pytest.LogCaptureFixture) -> None:
    """python-osc's own parser warns once per unknown tag; ours must stay silent."""
    with pytest.raises(InputError):
        parse_osc_packet(osc_message("/servoflow/elbow", "," + "z" * 500, b""), schema, 0.0, "x")
    assert caplog.records == []


# -- through live servers -----------------------------------------------------------------------


def expected_counts(corpus: list[tuple[str, bytes, str]]) -> Counter[str]:
    return Counter(code for _, _, code in corpus)


@pytest.fixture
def manager(schema: TargetSchema, tmp_path) -> Iterator[InputManager]:
    specs = [InputConfig(type=t, bind=b, name=t, max_rate_hz=1e6) for t, b in (
        ("udp", "127.0.0.1:0"), ("osc", "127.0.0.1:0"), ("tcp", "127.0.0.1:0"),
        ("unix", str(tmp_path / "corpus.sock")))]
    m = InputManager(specs, schema, TargetInbox(schema))
    m.start()
    yield m
    m.stop()


def wait_for(pred, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.005)


@pytest.mark.parametrize("kind, corpus", [("udp", JSON_CORPUS), ("osc", OSC_CORPUS)])
def test_datagram_servers_count_every_rejection_and_keep_serving(
        manager: InputManager, kind: str, corpus: list[tuple[str, bytes, str]]) -> None:
    inp = manager.input(kind)
    builder = OscMessageBuilder("/servoflow/shoulder")
    builder.add_arg(12.0)
    good = GOOD if kind == "udp" else builder.build().dgram
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for k, (_, data, _) in enumerate(corpus):
            s.sendto(data, inp.address)
            if k % 16 == 15:  # stay well inside the receive buffer: UDP may drop, not us
                wait_for(lambda n=k + 1: inp.counters.rejected >= n)
        s.sendto(good, inp.address)
        wait_for(lambda: inp.counters.accepted + inp.counters.rejected >= len(corpus) + 1)
    assert inp.counters.rejected == len(corpus)
    assert Counter(inp.counters.rejected_by) == expected_counts(corpus)
    assert inp.counters.accepted == 1
    assert manager.inbox.drain().targets[0] == 12.0
    assert manager.handler_errors == 0


@pytest.mark.parametrize("kind", ["tcp", "unix"])
def test_stream_servers_reply_to_every_bad_line_and_keep_the_connection(
        manager: InputManager, kind: str) -> None:
    # Lines cannot contain a newline and blank lines are keep-alives, not requests.
    corpus = [(n, d, c) for n, d, c in JSON_CORPUS if b"\n" not in d and d.strip(b" \t")]
    inp = manager.input(kind)
    if kind == "tcp":
        sock = socket.create_connection(inp.address)
    else:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.connect(inp.address)
    sock.settimeout(5)
    reader = sock.makefile("rb")
    try:
        for name, data, code in corpus:
            sock.sendall(data + b"\n")
            reply = json.loads(reader.readline())
            assert reply["ok"] is False, name
            assert reply["error"].split(":")[0], name
        sock.sendall(GOOD + b"\n")
        assert json.loads(reader.readline()) == {"ok": True}
    finally:
        reader.close()
        sock.close()
    assert inp.counters.rejected == len(corpus)
    assert Counter(inp.counters.rejected_by) == expected_counts(corpus)
    assert manager.handler_errors == 0


def test_serial_counts_every_rejection(schema: TargetSchema) -> None:
    corpus = [(n, d, c) for n, d, c in JSON_CORPUS if b"\n" not in d and d.strip(b" \t")]
    port = serial.serial_for_url("loop://", timeout=0.05)
    m = InputManager([InputConfig(type="serial", bind="loop://", name="serial", max_rate_hz=1e6)],
                     schema, TargetInbox(schema),
                     options={"serial": {"open_port": lambda url, **kw: port}})
    with m:
        ser = m.input("serial")
        wait_for(ser.port_open.is_set)
        for _, data, _ in corpus:
            port.write(data + b"\n")
        port.write(GOOD + b"\n")
        wait_for(lambda: ser.counters.accepted + ser.counters.rejected >= len(corpus) + 1)
    assert ser.counters.rejected == len(corpus) and ser.counters.accepted == 1
    assert Counter(ser.counters.rejected_by) == expected_counts(corpus)


# -- fuzzing --------------------------------------------------------------------------------------

NAMES = st.sampled_from(["shoulder", "elbow", "head", "neck_yaw", "quat", "targets",
                         "velocities", "wrist", ""])
JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-10**30, 10**30)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(NAMES | st.text(max_size=5),
                                                                inner, max_size=5),
    max_leaves=20,
)


def check_accepted(msg: TargetMessage, schema: TargetSchema) -> None:
    for name, value in msg.targets.items():
        lo, hi = schema.limits(name)
        assert math.isfinite(value) and lo - schema.turn <= value <= hi + schema.turn
        assert (name in msg.clamped) == (value < lo or value > hi)
    for value in msg.velocities.values():
        assert math.isfinite(value)
    for q in msg.orientations.values():
        assert math.isclose(math.hypot(*q), 1.0, rel_tol=1e-9)


@given(st.binary(max_size=300))
def test_fuzz_json_bytes_only_input_errors(data: bytes) -> None:
    schema = TargetSchema([("shoulder", -90.0, 90.0), ("elbow", -1.0, 1.0)] +
                          [(j, -45.0, 45.0) for j in HEAD], {"head": HEAD})
    try:
        check_accepted(parse_json_message(data, schema, 0.0, "fuzz"), schema)
    except InputError:
        pass


@given(st.dictionaries(st.sampled_from(["targets", "velocities", "x"]), JSON_VALUES, max_size=3))
def test_fuzz_json_documents_only_input_errors(doc: dict) -> None:
    schema = TargetSchema([("shoulder", -90.0, 90.0), ("elbow", -1.0, 1.0)] +
                          [(j, -45.0, 45.0) for j in HEAD], {"head": HEAD})
    data = json.dumps(doc).encode()  # allow_nan: emits NaN / Infinity literals too
    try:
        check_accepted(parse_json_message(data, schema, 0.0, "fuzz"), schema)
    except InputError:
        pass


OSC_ARGS = st.lists(st.one_of(st.floats(width=32), st.integers(-2**31, 2**31 - 1), st.booleans(),
                              st.text(max_size=4), st.none(), st.binary(min_size=1, max_size=4)),
                    max_size=5)


@given(st.sampled_from(["/servoflow/elbow", "/servoflow/head", "/servoflow/x", "/a", "/servoflow/"]),
       OSC_ARGS, st.binary(max_size=12), st.integers(0, 40))
def test_fuzz_osc_only_input_errors(address: str, args: list, tail: bytes, cut: int) -> None:
    schema = TargetSchema([("elbow", -120.0, 120.0)] + [(j, -45.0, 45.0) for j in HEAD],
                          {"head": HEAD})
    builder = OscMessageBuilder(address)
    for a in args:
        builder.add_arg(a)
    dgram = builder.build().dgram
    for data in (dgram, dgram[:cut], dgram + tail, osc_bundle(dgram), osc_bundle(dgram[:cut] + tail)):
        try:
            check_accepted(parse_osc_packet(data, schema, 0.0, "fuzz"), schema)
        except InputError:
            pass


@given(st.binary(max_size=200))
def test_fuzz_osc_raw_bytes(data: bytes) -> None:
    schema = TargetSchema([("elbow", -120.0, 120.0)])
    for candidate in (data, b"/servoflow/" + data, b"#bundle\x00" + data):
        try:
            parse_osc_packet(candidate, schema, 0.0, "fuzz")
        except InputError:
            pass


@given(st.lists(st.binary(min_size=0, max_size=12).map(lambda b: b.replace(b"\n", b"")),
                max_size=8),
       st.lists(st.integers(1, 30), min_size=1, max_size=10))
def test_fuzz_line_framer_is_independent_of_chunking(lines: list[bytes], cuts: list[int]) -> None:
    stream = b"".join(line + b"\n" for line in lines)
    whole = list(LineFramer(8).feed(stream))
    framer = LineFramer(8)
    pieces: list[bytes | object] = []
    pos, k = 0, 0
    while pos < len(stream):
        step = cuts[k % len(cuts)]
        pieces.extend(framer.feed(stream[pos:pos + step]))
        pos, k = pos + step, k + 1
    assert pieces == whole
    expected = [LineFramer.OVERSIZED if len(line) > 8 else line.strip(b"\r")
                for line in lines if len(line) > 8 or line.strip(b"\r").strip()]
    assert pieces == expected
