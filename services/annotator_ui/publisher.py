"""How the UI's decisions leave the base: Feedback to the robot, Annotation to the trainer.

The API depends on a :class:`Publisher` (a FastAPI dependency): the real one puts on Zenoh,
tests pass a recorder. Feedback is acknowledged: each robot's verdicts are numbered (``fseq``)
in the store, the filter applies them in that order and acks cumulatively on
``{p}/{robot}/feedback-ack``, and :class:`FeedbackSync` re-sends, oldest first, every verdict
above the acked one every ``[ui] feedback_resend_s`` until the ack comes (and at once when the
robot's filter token appears). Annotations are not acked: :class:`Redelivery` sends them all
again whenever a trainer's token appears. Receivers apply each id once, so a message that
arrives twice does no harm.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Protocol

import zenoh

from shared.wire.bus import Mailbox, put, subscribe
from shared.wire.protocol import Annotation, Feedback, FeedbackAck, Keys, ProtocolError, decode
from services.base.store import IMPORT_ROBOT, StoredAnnotation, StoredVerdict, Store
from services.runtime import Rejections

log = logging.getLogger("ui")


class Publisher(Protocol):
    def feedback(self, message: Feedback) -> None: ...
    def annotation(self, message: Annotation) -> None: ...
    def connected(self) -> bool: ...


def feedback_message(verdict: StoredVerdict, robot: str, seq: int, fseq: int, acked: int, epoch: str) -> Feedback:
    # a verdict published again after its ack (a repeated POST) carries the floor just below it
    return Feedback(robot, seq, "uninteresting", verdict.id, fseq, min(acked, fseq - 1), epoch)


def annotation_message(a: StoredAnnotation) -> Annotation:
    boxes = [{"box": [float(c) for c in b.box], "label": b.label, "score": 1.0} for b in a.boxes]
    return Annotation(a.id, a.robot, a.seq, a.image, a.width, a.height, boxes, a.stamp)


class ZenohPublisher:
    """Puts on the bus with the "control" QoS (reliable, express, ahead of scenes and frames)."""

    def __init__(self, session: zenoh.Session, keys: Keys):
        self.session, self.keys = session, keys

    def feedback(self, message: Feedback) -> None:
        put(self.session, self.keys.feedback(message.robot), message.encode(), "control")

    def annotation(self, message: Annotation) -> None:
        put(self.session, self.keys.annotation(), message.encode(), "control")

    def connected(self) -> bool:
        info = self.session.info
        return bool(list(info.routers_zid()) or list(info.peers_zid()))


def publish_safely(publish, message) -> bool:
    """Publish; a failure is logged, not raised: the verdict is stored and will be sent again."""
    try:
        publish(message)
        return True
    except Exception as e:  # zenoh raises its own error types when closed or unreachable
        log.warning("%s %s not published now (%s); it is sent again when its receiver appears",
                    type(message).__name__, message.id, e)
        return False


def publish_feedback(store: Store, publisher: Publisher, verdict: StoredVerdict) -> bool:
    """Publish a stored "uninteresting" verdict to its robot (True if nothing needs sending: a
    verdict on an imported image has no robot to tell)."""
    entry = store.feedback_entry(verdict.id)
    if entry is None:
        return True
    _, robot, seq, fseq = entry
    return publish_safely(publisher.feedback, feedback_message(verdict, robot, seq, fseq, store.feedback_acked(robot),
                                                               store.feedback_epoch))


def resend_unacked(store: Store, publisher: Publisher, robot: str, limit: int, older_than: float | None = None) -> int:
    """Publish the robot's verdicts above its acked fseq, oldest first, at most ``limit``; with
    ``older_than`` (Unix s) stop at the first decided later (it was just published live)."""
    acked, n = store.feedback_acked(robot), 0
    for verdict, seq, fseq in store.unacked_feedback(robot, limit):
        if older_than is not None and verdict.stamp > older_than:
            break
        n += publish_safely(publisher.feedback, feedback_message(verdict, robot, seq, fseq, acked, store.feedback_epoch))
    return n


def redeliver(store: Store, publisher: Publisher, robot: str, service: str, feedback_limit: int) -> int:
    """Send again what the service that just appeared should have: a robot's filter its unacked
    Feedback (oldest first, at most ``feedback_limit``), a trainer every Annotation. Returns how
    many were sent."""
    n = 0
    if service == "filter" and robot not in ("base", IMPORT_ROBOT):
        n = resend_unacked(store, publisher, robot, feedback_limit)
    elif service == "trainer":
        for a in store.annotations():  # all: small, precious, and the trainer skips known ids
            n += publish_safely(publisher.annotation, annotation_message(a))
    if n:
        log.info("%s/%s appeared: sent %d stored %s again", robot, service, n,
                 "feedback messages" if service == "filter" else "annotations")
    return n


class FeedbackSync:
    """The base's side of acknowledged feedback, in its own thread: records each robot's
    cumulative :class:`FeedbackAck` (durably, in the store) and re-sends unacked verdicts every
    ``period`` seconds, at most ``limit`` per robot and round. Acks are decoded here, not in the
    zenoh callback; a bad one is counted and dropped."""

    def __init__(self, session: zenoh.Session, keys: Keys, store: Store, publisher: Publisher,
                 period: float = 1.0, limit: int = 100):
        if period <= 0 or limit < 1:
            raise ValueError("feedback re-send period and limit must be positive")
        self.store, self.publisher, self.period, self.limit = store, publisher, float(period), int(limit)
        self.acks = Mailbox(1000)
        self.bad = Rejections(log)
        self.resent = self.acks_received = self.stale_acks = 0
        self._stop = threading.Event()
        self._sub = subscribe(session, keys.feedback_ack("*"), self.acks)
        self._thread = threading.Thread(target=self._run, name="feedback-sync", daemon=True)
        self._thread.start()

    def on_ack(self, key: str, payload: bytes) -> bool:
        try:
            ack = decode(FeedbackAck, payload)
        except ProtocolError as e:
            self.bad.reject("feedback_ack", key, e)
            return False
        self.acks_received += 1
        if ack.epoch != self.store.feedback_epoch:  # about another verdict log (this base's store was replaced)
            self.stale_acks += 1
            return False
        return self.store.ack_feedback(ack.robot, ack.fseq)

    def resend_round(self, now: float | None = None) -> int:
        """One round: every robot's unacked verdicts decided at least a period ago."""
        cutoff = (time.time() if now is None else now) - self.period
        n = sum(resend_unacked(self.store, self.publisher, robot, self.limit, older_than=cutoff)
                for robot in self.store.robots_with_unacked_feedback())
        self.resent += n
        return n

    def _run(self) -> None:
        next_round = time.monotonic() + self.period
        while not self._stop.is_set():
            self.acks.wait(min(0.1, max(0.0, next_round - time.monotonic())))
            try:
                for key, payload in self.acks.drain():
                    self.on_ack(key, payload)
                if time.monotonic() >= next_round:
                    self.resend_round()
                    next_round = time.monotonic() + self.period
            except Exception as e:  # a locked database must not end the thread
                log.warning("feedback sync failed this round: %s", e)
                next_round = time.monotonic() + self.period

    def counters(self) -> dict:
        return {"feedback_resent": self.resent, "feedback_acks": self.acks_received,
                "feedback_stale_acks": self.stale_acks, "bad_messages": self.bad.total}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._sub.undeclare()


class Redelivery:
    """Calls :func:`redeliver` (in its own thread) whenever a liveliness token appears."""

    def __init__(self, session: zenoh.Session, keys: Keys, store: Store, publisher: Publisher, feedback_limit: int):
        self.keys, self.store, self.publisher, self.limit = keys, store, publisher, feedback_limit
        self.appeared = Mailbox(1000)
        self.bad = Rejections(log)
        self._stop = threading.Event()
        self.sent = 0
        self._sub = session.liveliness().declare_subscriber(keys.alive_all(), self._on_token, history=True)
        self._thread = threading.Thread(target=self._run, name="redelivery", daemon=True)
        self._thread.start()

    def _on_token(self, sample: zenoh.Sample) -> None:  # copy and return: never block a zenoh callback
        if sample.kind == zenoh.SampleKind.PUT:
            self.appeared.offer(str(sample.key_expr), b"")

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self.appeared.wait(0.2):
                continue
            for key, _ in self.appeared.drain():
                where = self.keys.parse_alive(key)
                if where is None:
                    self.bad.reject("liveliness", key, ProtocolError("not an alive/{robot}/{service} key"))
                    continue
                try:
                    self.sent += redeliver(self.store, self.publisher, *where, self.limit)
                except Exception as e:  # a locked database must not end the thread
                    log.warning("redelivery for %s failed: %s", key, e)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._sub.undeclare()
