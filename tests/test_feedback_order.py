"""Acknowledged feedback without a network: the robot's in-order application (FeedbackOrder on a
real outbox database), the base's feedback log (Store), and both joined by a lossy, reordering,
duplicating channel: every verdict takes effect exactly once, in posting order."""
from __future__ import annotations

import random
import sqlite3

import pytest

from shared.wire.protocol import Feedback, FeedbackAck
from services.annotator_ui.publisher import publish_feedback, resend_unacked
from services.base.store import Store
from services.robot.feedback import FeedbackOrder
from services.robot.outbox import Outbox
from tests.basestation import RecordingPublisher, make_scene


def fb(fseq: int, acked: int = 0, epoch: str = "log-a", robot: str = "r1") -> Feedback:
    return Feedback(robot, 100 + fseq, "uninteresting", f"v{fseq}", fseq, acked, epoch)


class Robot:
    """FeedbackOrder over a real outbox; records what took effect."""

    def __init__(self, path, max_buffered: int = 256):
        self.path, self.max_buffered = path, max_buffered
        self.applied: list[str] = []
        self.open()

    def open(self) -> None:
        self.outbox = Outbox(self.path)
        self.order = FeedbackOrder(self.outbox, "r1", self._apply, self.max_buffered)

    def _apply(self, f: Feedback) -> bool:
        self.applied.append(f.id)
        return True

    def offer(self, f: Feedback) -> list[int]:
        return [x.fseq for x in self.order.offer(f)]


@pytest.fixture
def robot(tmp_path):
    r = Robot(tmp_path / "outbox.sqlite")
    yield r
    r.outbox.close()


def test_in_order_buffering_duplicates_and_cumulative_ack(robot):
    assert robot.order.ack() is None                         # nothing to ack before the first verdict
    assert robot.offer(fb(2)) == [] and robot.offer(fb(3)) == []
    assert robot.order.ack() == FeedbackAck("r1", 0, "log-a")
    assert robot.order.counters()["feedback_buffered"] == 2
    assert robot.offer(fb(1)) == [1, 2, 3]                    # the gap filled: its successors follow
    assert robot.offer(fb(2)) == [] and robot.offer(fb(3)) == []   # duplicates: ignored ...
    assert robot.order.ack() == FeedbackAck("r1", 3, "log-a")      # ... but acked again
    assert robot.offer(fb(5)) == [] and robot.offer(fb(5)) == []
    assert robot.offer(fb(4)) == [4, 5]
    assert robot.applied == ["v1", "v2", "v3", "v4", "v5"]
    c = robot.order.counters()
    assert (c["feedback_fseq"], c["feedback_buffered"], c["feedback_duplicates"]) == (5, 0, 3)
    assert robot.outbox.counter("feedback_applied") == 5
    assert robot.outbox.feedback_position() == ("log-a", 5)


def test_position_survives_a_restart(robot):
    robot.offer(fb(1))
    robot.offer(fb(2))
    robot.offer(fb(4))                                       # buffered only: lost with the process
    robot.outbox.close()
    robot.open()
    assert robot.order.ack() == FeedbackAck("r1", 2, "log-a")
    assert robot.offer(fb(2)) == [] and robot.offer(fb(4)) == []
    assert robot.offer(fb(3)) == [3, 4]
    assert robot.applied == ["v1", "v2", "v3", "v4"]


def test_a_fresh_robot_starts_at_the_bases_acked_floor(robot):
    # the robot's data dir was wiped; the base has acks up to 7 and sends 8 first, 9 ahead of it
    assert robot.offer(fb(9, acked=7)) == []
    assert robot.offer(fb(8, acked=7)) == [8, 9]
    assert robot.applied == ["v8", "v9"] and robot.order.counters()["feedback_jumps"] == 0


def test_a_rolled_back_robot_jumps_to_the_floor(robot):
    robot.offer(fb(1))
    robot.offer(fb(5))                                       # buffered, then the floor passes it
    assert robot.offer(fb(7, acked=6)) == [7]                # 2..6 were acked (by a newer state): never re-sent
    assert robot.applied == ["v1", "v7"] and robot.order.counters()["feedback_jumps"] == 1
    assert robot.outbox.feedback_position() == ("log-a", 7)


def test_a_new_verdict_log_is_adopted_from_its_floor(robot):
    for i in (1, 2, 3):
        robot.offer(fb(i))
    # the base's store was replaced: a new log whose fseq 1 is a new verdict, not a duplicate
    assert robot.offer(Feedback("r1", 200, "uninteresting", "w1", 1, 0, "log-b")) == [1]
    assert robot.order.ack() == FeedbackAck("r1", 1, "log-b")
    assert robot.applied[-1] == "w1" and robot.order.counters()["feedback_jumps"] == 1


def test_an_id_already_applied_is_not_applied_again_but_advances(robot):
    robot.outbox.record_feedback("v1", 101)                  # applied by a filter of the unordered era
    assert robot.offer(fb(1)) == [] and robot.offer(fb(2)) == [2]
    assert robot.applied == ["v2"] and robot.order.ack().fseq == 2


def test_the_buffer_is_bounded_and_keeps_the_verdicts_nearest_the_gap(tmp_path):
    r = Robot(tmp_path / "o.sqlite", max_buffered=3)
    for i in (6, 5, 4, 3, 2):
        r.offer(fb(i))
    assert sorted(r.order.buffer) == [2, 3, 4] and r.order.counters()["feedback_overflowed"] == 2
    assert r.offer(fb(1)) == [1, 2, 3, 4]
    assert r.offer(fb(5)) == [5] and r.offer(fb(6)) == [6]   # the dropped ones come again: the base re-sends
    r.outbox.close()


# ---------------------------------------------------------------------------------------------
# The base's feedback log
# ---------------------------------------------------------------------------------------------
def judge(store: Store, robot: str, seq: int, vid: str | None = None):
    scene_id, _ = store.add_scene(make_scene(robot, seq))
    return store.decide(scene_id, "uninteresting", verdict_id=vid).verdict


def test_fseq_is_contiguous_per_robot_and_acks_only_move_forward(tmp_path):
    store = Store(tmp_path / "base")
    for i in range(1, 4):
        judge(store, "r1", i)
        judge(store, "r2", i)
    sid, _ = store.add_scene(make_scene("r1", 9))
    store.decide(sid, "interesting")                        # annotations are not robot feedback
    assert [f for _, _, f in store.unacked_feedback("r1", 10)] == [1, 2, 3]
    assert [s for _, s, _ in store.unacked_feedback("r2", 10)] == [1, 2, 3]
    assert store.robots_with_unacked_feedback() == ["r1", "r2"]
    assert store.ack_feedback("r1", 2) and not store.ack_feedback("r1", 1) and not store.ack_feedback("r1", 2)
    assert store.ack_feedback("r2", 99) and store.feedback_acked("r2") == 3     # clamped to the log's end
    assert not store.ack_feedback("nobody", 5)
    assert [f for _, _, f in store.unacked_feedback("r1", 10)] == [3]
    assert store.robots_with_unacked_feedback() == ["r1"]
    epoch = store.feedback_epoch
    store.close()
    store = Store(tmp_path / "base")                         # durable: the same log and acks
    assert store.feedback_epoch == epoch and store.feedback_acked("r1") == 2
    judge(store, "r1", 4)
    assert [f for _, _, f in store.unacked_feedback("r1", 10)] == [3, 4]
    store.close()


def test_verdicts_of_a_schema_1_store_join_the_log_in_decision_order(tmp_path):
    store = Store(tmp_path / "base")
    for i in (1, 2, 3):
        judge(store, "r1", i, f"old{i}")
    store.close()
    db = sqlite3.connect(tmp_path / "base" / "base.sqlite")  # what a schema-1 store had: no log at all
    db.executescript("DROP TABLE feedback; DROP TABLE feedback_acks; DROP TABLE meta;")
    db.close()
    store = Store(tmp_path / "base")
    assert [(v.id, f) for v, _, f in store.unacked_feedback("r1", 10)] == [("old1", 1), ("old2", 2), ("old3", 3)]
    store.close()


def test_publish_feedback_carries_the_floor_and_epoch(tmp_path):
    store, pub = Store(tmp_path / "base"), RecordingPublisher()
    v1, v2 = judge(store, "r1", 1), judge(store, "r1", 2)
    store.ack_feedback("r1", 1)
    assert publish_feedback(store, pub, v2) and publish_feedback(store, pub, v1)
    assert [(m.fseq, m.acked, m.epoch) for m in pub.feedback_sent] == [(2, 1, store.feedback_epoch),
                                                                       (1, 0, store.feedback_epoch)]
    assert resend_unacked(store, pub, "r1", 10) == 1 and pub.feedback_sent[-1].id == v2.id
    store.close()


# ---------------------------------------------------------------------------------------------
# Both ends over a bad channel
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(5))
def test_exactly_once_in_order_over_a_lossy_reordering_channel(tmp_path, seed):
    rng = random.Random(seed)
    store, robot = Store(tmp_path / "base"), Robot(tmp_path / "outbox.sqlite", max_buffered=8)
    wire = RecordingPublisher()                              # base -> robot, in flight
    posted: list[str] = []

    def deliver() -> None:
        batch, wire.feedback_sent = wire.feedback_sent, []
        batch = [m for m in batch if rng.random() > 0.4]     # 40 % lost
        batch += [m for m in batch if rng.random() < 0.2]    # some duplicated
        rng.shuffle(batch)                                   # and reordered
        for m in batch:
            robot.order.offer(m)
        ack = robot.order.ack()
        if ack and rng.random() > 0.4:                       # acks are lost too
            store.ack_feedback(ack.robot, ack.fseq)

    for i in range(1, 61):
        v = judge(store, "r1", i, f"v{i}")
        posted.append(v.id)
        publish_feedback(store, wire, v)                     # live
        if i % 3 == 0:
            deliver()
        if i % 5 == 0:
            resend_unacked(store, wire, "r1", 10)            # the periodic round
        if i == 30:                                          # the robot restarts (buffer lost)
            robot.outbox.close()
            robot.open()
    for _ in range(200):
        if store.feedback_acked("r1") == len(posted):
            break
        resend_unacked(store, wire, "r1", 10)
        deliver()
    assert store.feedback_acked("r1") == len(posted)
    assert robot.applied == posted                           # each once, in posting order
    robot.outbox.close()
    store.close()
