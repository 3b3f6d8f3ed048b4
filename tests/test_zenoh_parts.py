"""The Zenoh link's parts without a network: the state publisher's hand-over, the query
queue, and the target input's guards (fake samples and queries stand in for Zenoh's)."""
from __future__ import annotations

import json
import threading
from dataclasses import dataclass, field
from typing import Any

import pytest

from servoflow.daemon.inputs.zenoh_target import ANONYMOUS, ZenohTargets, sample_source
from servoflow.daemon.loop.targets import TargetInbox, TargetSchema
from servoflow.daemon.service.zenoh_queries import (
    QueryRefused,
    QueryServer,
    control_request,
    json_answer,
)
from servoflow.daemon.service.zenoh_state import StatePublisher

from service_rig import config, joint

PUT, DELETE = "put", "delete"


class FakeFeed:
    """The state feed as the publisher sees it: a subscription, and states handed to it."""

    def __init__(self, threaded: bool = False) -> None:
        self.threaded = threaded        # False: the loop thread encodes (and must not put)
        self.subs: list[tuple[Any, float, str]] = []
        self.gone: list[Any] = []

    def subscribe(self, sink: Any, rate_hz: float, name: str = "") -> Any:
        self.subs.append((sink, rate_hz, name))
        return len(self.subs)

    def unsubscribe(self, sub: Any) -> None:
        self.gone.append(sub)


@dataclass
class FakeEncoded:
    seq: int

    @property
    def json(self) -> bytes:
        return json.dumps({"seq": self.seq}).encode()


def test_publishes_each_state_once_the_newest_first() -> None:
    sent: list[bytes] = []
    pub = StatePublisher(lambda: None, sent.append, 50.0)
    assert pub.publish_pending() is False       # nothing offered yet
    pub.offer(FakeEncoded(1))
    assert pub.publish_pending() is True
    assert pub.publish_pending() is False       # the same state: not again
    pub.offer(FakeEncoded(2))
    pub.offer(FakeEncoded(3))                   # before 2 went out: 3 replaces it
    assert pub.publish_pending() is True
    assert [json.loads(s)["seq"] for s in sent] == [1, 3]
    assert pub.stats() == {"state_hz": 50.0, "published": 2, "superseded": 1, "errors": 0}


def test_a_failing_publish_is_counted_not_raised() -> None:
    def broken(_payload: bytes) -> None:
        raise RuntimeError("boom")
    pub = StatePublisher(lambda: None, broken, 10.0)
    pub.offer(FakeEncoded(1))
    assert pub.publish_pending() is False and pub.errors == 1
    with pytest.raises(ValueError):
        StatePublisher(lambda: None, broken, 0.0)


def test_subscribes_at_its_rate_and_publishes_from_its_own_thread() -> None:
    """No polling: the thread sleeps until the feed hands it a state."""
    feed = FakeFeed()
    got = threading.Event()
    threads: list[str] = []

    def publish(_payload: bytes) -> None:
        threads.append(threading.current_thread().name)
        got.set()

    pub = StatePublisher(lambda: feed, publish, 20.0)
    pub.start()
    try:
        assert [(rate, name) for _, rate, name in feed.subs] == [(20.0, "zenoh")]
        sink = feed.subs[0][0]
        sink(FakeEncoded(7))                    # as the feed's encoding thread does
        assert got.wait(10.0)                   # a bound, not a timing
        assert threads == ["servoflow-zenoh-state"] and pub.published == 1
    finally:
        pub.stop()
    assert feed.gone == [1]                     # unsubscribed on stop
    assert not pub._runner.alive


def test_a_feed_with_a_thread_of_its_own_publishes_from_it() -> None:
    """No publisher thread to wake per state: the feed's encoding thread does the put."""
    feed = FakeFeed(threaded=True)
    threads: list[str] = []
    pub = StatePublisher(lambda: feed, lambda _payload: threads.append(threading.current_thread().name), 20.0)
    pub.start()
    try:
        sink = feed.subs[0][0]
        sink(FakeEncoded(7))                    # as the feed's encoding thread does
        sink(FakeEncoded(8))
        assert threads == [threading.current_thread().name] * 2 and pub.published == 2
        assert pub.superseded == 0 and not pub._runner.alive
    finally:
        pub.stop()
    assert feed.gone == [1]


# -- the query queue --------------------------------------------------------------------------

@dataclass
class FakePayload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data

    def __len__(self) -> int:
        return len(self.data)


@dataclass
class FakeQuery:
    payload: FakePayload | None = None
    replies: list[tuple[str, bytes]] = field(default_factory=list)
    errors: list[bytes] = field(default_factory=list)
    dropped: bool = False

    def reply(self, key: str, payload: bytes, *, encoding: Any = None) -> None:
        self.replies.append((key, payload))

    def reply_err(self, payload: bytes, *, encoding: Any = None) -> None:
        self.errors.append(payload)

    def drop(self) -> None:
        self.dropped = True


def test_a_full_queue_drops_queries_at_once_and_stop_lets_the_rest_go() -> None:
    server = QueryServer(capacity=2)
    on_query = server.callback("servoflow/a/meta", json_answer(lambda: {"x": 1}))
    queries = [FakeQuery() for _ in range(3)]
    for q in queries:
        on_query(q)                 # not started: the queue fills
    assert server.dropped == 1 and queries[2].dropped and not queries[0].dropped
    server.stop()
    assert all(q.dropped for q in queries) and not any(q.replies for q in queries)


def test_answers_and_refusals_go_back_and_failures_do_not_stop_the_thread() -> None:
    server = QueryServer()

    def refuse(_payload: bytes | None) -> bytes:
        raise QueryRefused("cmd: no")

    def broken(_payload: bytes | None) -> bytes:
        raise KeyError("bug")

    ok, refused, failed = FakeQuery(), FakeQuery(), FakeQuery()
    server.start()
    server.callback("k", lambda p: b"[1]")(ok)
    server.callback("k", refuse)(refused)
    server.callback("k", broken)(failed)
    after = FakeQuery()
    server.callback("k", lambda p: b"[2]")(after)
    server.stop()
    assert ok.replies == [("k", b"[1]")] and after.replies == [("k", b"[2]")]
    assert json.loads(refused.errors[0]) == {"ok": False, "error": "cmd: no"}
    assert failed.replies == [] and failed.errors == []
    assert all(q.dropped for q in (ok, refused, failed, after))
    assert server.stats() == {"answered": 2, "refused": 1, "dropped": 0, "failed": 1}


@pytest.mark.parametrize("payload, words", [
    (None, "carries its request"), (b"", "carries its request"), (b"\xff", "not valid JSON"),
    (b"[" * 200 + b"]" * 200, "not valid JSON"), (b'"get"', "must be a JSON object"),
    (b'{"cmd": "reload"}', "'reload' is not served over Zenoh"),
    (b'{"cmd": "trace"}', "'trace' is not served"), (b"{}", "None is not served"),
    (b'{"cmd": "get", "pad": "' + b"x" * 70_000 + b'"}', "request longer than"),
])
def test_control_requests_are_checked_before_they_are_relayed(payload: bytes | None, words: str) -> None:
    with pytest.raises(QueryRefused) as info:
        control_request(payload)
    assert words in str(info.value)
    assert control_request(b'{"cmd": "tune", "name": "a", "f": 2}')["cmd"] == "tune"


# -- the target input ----------------------------------------------------------------------------

@dataclass
class FakeSample:
    payload: FakePayload
    kind: str = PUT
    source_info: Any = None


@dataclass
class FakeSubscriber:
    undeclared: bool = False

    def undeclare(self) -> None:
        self.undeclared = True


class FakeSession:
    def __init__(self) -> None:
        self.subscribers: list[tuple[str, Any, FakeSubscriber]] = []

    def declare_subscriber(self, key: str, handler: Any) -> FakeSubscriber:
        sub = FakeSubscriber()
        self.subscribers.append((key, handler, sub))
        return sub


def targets(**kw: Any) -> tuple[ZenohTargets, TargetInbox]:
    cfg = config((joint("shoulder", 1),))
    schema = TargetSchema.from_config(cfg)
    inbox = TargetInbox(schema)
    options = {"max_bytes": 256, "max_rate_hz": 1000.0, "put_kind": PUT, **kw}
    return ZenohTargets("servoflow/a/target", schema, inbox, lambda: 0.0, **options), inbox


def put(zt: ZenohTargets, data: bytes, **kw: Any) -> None:
    zt.on_sample(FakeSample(FakePayload(data), **kw))


def test_samples_go_through_the_intake_once_declared_and_not_after() -> None:
    zt, inbox = targets()
    put(zt, b'{"targets": {"shoulder": 5}}')        # not declared yet: ignored
    session = FakeSession()
    zt.declare(session)
    assert session.subscribers[0][0] == "servoflow/a/target"
    put(zt, b'{"targets": {"shoulder": 5}}')
    put(zt, b'{"targets": {"shoulder": 5}}', kind=DELETE)
    put(zt, b"x" * 300)
    put(zt, b'{"targets": {"knee": 5}}')
    c = zt.counters
    assert (c.accepted, c.rejected) == (1, 3)
    assert c.rejected_by == {"structure": 1, "size": 1, "unknown": 1}
    zt.undeclare()
    assert session.subscribers[0][2].undeclared
    put(zt, b'{"targets": {"shoulder": 6}}')
    assert c.accepted == 1
    assert zt.stats()["type"] == "zenoh" and zt.stats()["accepted"] == 1


def test_all_sources_together_are_bounded() -> None:
    # real time stands still: 30 puts taking over 10 ms on a busy host would earn a token
    zt, _ = targets(max_total_rate_hz=100.0, real_time=lambda: 5.0)
    zt.declare(FakeSession())
    for _ in range(30):     # the total burst is 10
        put(zt, b'{"targets": {"shoulder": 5}}')
    assert zt.counters.accepted == 10 and zt.counters.rate_limited == 20


def test_a_sample_names_its_session_when_it_says() -> None:
    @dataclass
    class Entity:
        zid: str
        eid: int = 3

    @dataclass
    class Info:
        source_id: Entity

    anonymous = FakeSample(FakePayload(b""))
    assert sample_source(anonymous)[0] == ANONYMOUS
    key, words = sample_source(FakeSample(FakePayload(b""), source_info=Info(Entity("ab12"))))
    assert key == ("zid", "ab12") and words == "Zenoh session ab12"


def test_targets_are_handled_on_the_thread_that_received_them() -> None:
    """Not on a Python thread zenoh-python would wake for each sample (its default)."""
    zenoh = pytest.importorskip("zenoh")
    from servoflow.daemon.service.zenoh_link import direct_callback

    def on_sample(sample: Any) -> None:
        pass

    handler = direct_callback(zenoh, on_sample)
    assert isinstance(handler, zenoh.handlers.Callback)
    assert handler.indirect is False and handler.callback is on_sample

    class OlderZenoh:       # no handlers module (or no ``indirect``): the bare function
        pass

    assert direct_callback(OlderZenoh(), on_sample) is on_sample
