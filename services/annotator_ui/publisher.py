"""How the UI's decisions leave the base: Feedback to the robot, Annotation to the trainer.

The API depends on a :class:`Publisher` (a FastAPI dependency): the real one puts on Zenoh,
tests pass a recorder. Zenoh has no acknowledgement for these messages, so :class:`Redelivery`
sends the stored ones again whenever their receiver's liveliness token appears (a robot's
filter coming back, a trainer starting, this UI restarting after a crash between storing and
publishing). Receivers apply each id once, so a message that arrives twice does no harm.
"""
from __future__ import annotations

import logging
import threading
from typing import Protocol

import zenoh

from shared.bus import Mailbox, put
from shared.protocol import Annotation, Feedback, Keys
from services.base.store import IMPORT_ROBOT, StoredAnnotation, StoredVerdict, Store

log = logging.getLogger("ui")


class Publisher(Protocol):
    def feedback(self, message: Feedback) -> None: ...
    def annotation(self, message: Annotation) -> None: ...
    def connected(self) -> bool: ...


def feedback_message(verdict: StoredVerdict, robot: str, seq: int) -> Feedback:
    return Feedback(robot, seq, "uninteresting", verdict.id)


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


def redeliver(store: Store, publisher: Publisher, robot: str, service: str, feedback_limit: int) -> int:
    """Send again what the service that just appeared should have: a robot's filter its newest
    ``feedback_limit`` Feedback messages, a trainer every Annotation. Returns how many were sent."""
    n = 0
    if service == "filter" and robot not in ("base", IMPORT_ROBOT):
        for verdict, seq in store.recent_feedback(robot, feedback_limit):
            n += publish_safely(publisher.feedback, feedback_message(verdict, robot, seq))
    elif service == "trainer":
        for a in store.annotations():  # all: small, precious, and the trainer skips known ids
            n += publish_safely(publisher.annotation, annotation_message(a))
    if n:
        log.info("%s/%s appeared: sent %d stored %s again", robot, service, n,
                 "feedback messages" if service == "filter" else "annotations")
    return n


class Redelivery:
    """Calls :func:`redeliver` (in its own thread) whenever a liveliness token appears."""

    def __init__(self, session: zenoh.Session, keys: Keys, store: Store, publisher: Publisher, feedback_limit: int):
        self.keys, self.store, self.publisher, self.limit = keys, store, publisher, feedback_limit
        self.appeared = Mailbox(1000)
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
                    continue
                try:
                    self.sent += redeliver(self.store, self.publisher, *where, self.limit)
                except Exception as e:  # a locked database must not end the thread
                    log.warning("redelivery for %s failed: %s", key, e)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._sub.undeclare()
