"""Zenoh plumbing shared by every service: the session factory, QoS mapping, non-blocking sinks.

A zenoh callback that blocks stalls every subscriber of its session, so callbacks here only
copy the payload into a bounded sink (:class:`Mailbox` FIFO or :class:`LatestSlot`) and return;
the service's worker thread decodes and acts. Decoding errors are the worker's to count.
"""
from __future__ import annotations

import collections
import json
import threading
import time
from typing import TYPE_CHECKING, Any, Callable, Sequence

import zenoh

from shared.wire.qos import QOS

if TYPE_CHECKING:
    from shared.config import ZenohSection


def zenoh_config(zcfg: ZenohSection, mode: str | None = None, connect: Sequence[str] | None = None,
                 listen: Sequence[str] | None = None) -> zenoh.Config:
    """A zenoh.Config from our ``[zenoh]`` section; explicit arguments win over it."""
    mode = mode or zcfg.mode
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"zenoh mode must be client, peer or router, got {mode!r}")
    connect = list(zcfg.connect if connect is None else connect)
    listen = list(zcfg.listen if listen is None else listen)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    # Multicast scouting would let any zenoh node on the LAN join; we only go where told.
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/delay", "0")  # otherwise a router's open() waits 0.5 s
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(bool(zcfg.shared_memory)))
    conf.insert_json5("transport/link/tx/lease", str(int(zcfg.lease_ms)))
    conf.insert_json5("transport/link/tx/keep_alive", str(int(zcfg.keep_alive)))
    retry = {"period_init_ms": int(zcfg.connect_retry_ms), "period_max_ms": int(zcfg.connect_retry_ms),
             "period_increase_factor": 1.0}
    conf.insert_json5("connect/retry", json.dumps(retry))
    conf.insert_json5("connect/timeout_ms", str(int(zcfg.connect_timeout_ms)))
    # A client must not die because its router is not up yet: services start in any order.
    conf.insert_json5("connect/exit_on_failure", "false")
    return conf


def open_session(zcfg: ZenohSection, **overrides) -> zenoh.Session:
    """Open a session (close it: non-daemon zenoh threads otherwise hang interpreter exit)."""
    return zenoh.open(zenoh_config(zcfg, **overrides))


def qos_kwargs(name: str) -> dict[str, Any]:
    """``put``/``declare_publisher`` keyword arguments for a row of the QoS table."""
    q = QOS[name]
    return {"priority": getattr(zenoh.Priority, q.priority),
            "congestion_control": getattr(zenoh.CongestionControl, q.congestion),
            "express": q.express}


def declare_publisher(session: zenoh.Session, key: str, qos: str) -> zenoh.Publisher:
    reliability = zenoh.Reliability.RELIABLE if QOS[qos].reliable else zenoh.Reliability.BEST_EFFORT
    return session.declare_publisher(key, reliability=reliability, **qos_kwargs(qos))


def put(session: zenoh.Session, key: str, payload: bytes, qos: str) -> None:
    """One-off put (keys that change per message, e.g. ``scene/{seq}``)."""
    session.put(key, payload, **qos_kwargs(qos))


class Mailbox:
    """Bounded FIFO of ``(key, payload)`` filled by zenoh callbacks without blocking.

    When full, the new item is refused and counted (``overflowed``): control traffic is small
    and the worker drains it every loop, so overflow means a flood and dropping it is right.
    """

    def __init__(self, maxlen: int = 10_000):
        self._items: collections.deque = collections.deque()
        self._maxlen = maxlen
        self._cond = threading.Condition()
        self.overflowed = 0

    def offer(self, key: str, payload: bytes) -> None:
        with self._cond:
            if len(self._items) >= self._maxlen:
                self.overflowed += 1
                return
            self._items.append((key, payload))
            self._cond.notify()

    def drain(self) -> list[tuple[str, bytes]]:
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items

    def wait(self, timeout: float) -> bool:
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            return bool(self._items)

    def __len__(self) -> int:
        return len(self._items)


class LatestSlot:
    """Holds only the newest ``(key, payload)``: a slow consumer never builds a backlog."""

    def __init__(self):
        self._item: tuple[str, bytes] | None = None
        self._cond = threading.Condition()
        self.replaced = 0  # items overwritten before anyone took them (frames skipped)

    def offer(self, key: str, payload: bytes) -> None:
        with self._cond:
            if self._item is not None:
                self.replaced += 1
            self._item = (key, payload)
            self._cond.notify()

    def take(self, timeout: float = 0.0) -> tuple[str, bytes] | None:
        with self._cond:
            if self._item is None and timeout > 0:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item


def subscribe(session: zenoh.Session, key: str, sink: Mailbox | LatestSlot) -> zenoh.Subscriber:
    """Subscribe ``key`` into ``sink``; the callback copies bytes and returns at once."""

    def on_sample(sample: zenoh.Sample) -> None:
        sink.offer(str(sample.key_expr), sample.payload.to_bytes())

    return session.declare_subscriber(key, on_sample)


class RateMeter:
    """Events per second over a sliding window (for status fps)."""

    def __init__(self, window_s: float = 5.0):
        self.window_s = window_s
        self._stamps: collections.deque = collections.deque()

    def tick(self, now: float | None = None) -> None:
        self._stamps.append(time.monotonic() if now is None else now)

    def rate(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        while self._stamps and now - self._stamps[0] > self.window_s:
            self._stamps.popleft()
        if len(self._stamps) < 2:
            return 0.0
        span = max(now - self._stamps[0], 1e-6)
        return (len(self._stamps) - 1) / span


def wait_until(predicate: Callable[[], bool], timeout: float, period: float = 0.05) -> bool:
    """Poll ``predicate`` until true or ``timeout`` seconds passed (tests and start-up)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return predicate()
