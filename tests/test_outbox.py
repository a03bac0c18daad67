"""The durable outbox: bounds, eviction order, send order, re-send, restart, verdict store."""
import time

import torch

from services.robot.outbox import Outbox, PendingScene

JPEG = b"\xff\xd8" + b"\0" * 98  # 100 bytes


def scene(seq, score, nbytes=100):
    return PendingScene(seq, seq, 1000.0 + seq, score, score, "memory", 32, 32, JPEG[:2] + b"\0" * (nbytes - 2), [], 0)


def test_evicts_lowest_score_when_count_is_full(tmp_path):
    ob = Outbox(tmp_path / "o.sqlite", max_count=3)
    for seq, s in enumerate([0.5, 0.9, 0.2]):
        assert ob.add(scene(seq, s)) == []
    assert ob.add(scene(3, 0.7)) == [2]          # 0.2 goes
    assert ob.add(scene(4, 0.1)) == [4]          # the newcomer is the least interesting: it goes
    assert sorted(ob.seqs()) == [0, 1, 3]
    assert ob.counter("evicted") == 2 and ob.counter("selected") == 5


def test_evicts_by_bytes(tmp_path):
    ob = Outbox(tmp_path / "o.sqlite", max_count=100, max_bytes=250)
    ob.add(scene(0, 0.3))
    ob.add(scene(1, 0.6))
    assert ob.add(scene(2, 0.5)) == [0]
    assert ob.nbytes == 200


def test_sends_highest_first_within_in_flight_window(tmp_path):
    ob = Outbox(tmp_path / "o.sqlite", in_flight=2, resend_timeout_s=5)
    for seq, s in enumerate([0.1, 0.8, 0.5, 0.9]):
        ob.add(scene(seq, s))
    due = ob.due(now=100.0)
    assert [p.seq for p in due] == [3, 1]
    for p in due:
        ob.mark_sent(p.seq, now=100.0)
    assert ob.due(now=101.0) == []              # window full until an ack or a timeout
    ob.ack(3)
    assert [p.seq for p in ob.due(now=101.0)] == [2]


def test_resends_after_missed_ack(tmp_path):
    ob = Outbox(tmp_path / "o.sqlite", in_flight=4, resend_timeout_s=5)
    ob.add(scene(0, 0.5))
    ob.mark_sent(0, now=100.0)
    assert ob.due(now=104.9) == []
    again = ob.due(now=105.1)
    assert [p.seq for p in again] == [0] and again[0].attempts == 1
    ob.mark_sent(0, now=105.1)
    assert ob.counter("resent") == 1 and ob.counter("sent") == 2
    assert ob.ack(0) is True and ob.ack(0) is False    # a duplicate ack is harmless
    assert len(ob) == 0 and ob.counter("acked") == 1


def test_survives_restart(tmp_path):
    path = tmp_path / "o.sqlite"
    ob = Outbox(path, first_seq=0)
    seqs = [ob.next_seq() for _ in range(3)]
    for seq, s in zip(seqs, [0.3, 0.6, 0.9]):
        ob.add(scene(seq, s))
    ob.keep_features(seqs[0], torch.ones(4, 2, 2))
    ob.record_feedback("fb-1", seqs[0])
    ob.close()
    ob = Outbox(path, first_seq=0)                 # first_seq only applies to a fresh outbox
    assert ob.seqs() == [2, 1, 0]
    assert ob.next_seq() == 3                      # scene ids never repeat
    assert torch.equal(ob.features(seqs[0]), torch.ones(4, 2, 2))
    assert ob.feedback_applied("fb-1") and not ob.feedback_applied("fb-2")
    assert ob.due()[0].jpeg.startswith(b"\xff\xd8")


def test_a_wiped_robot_numbers_its_scenes_above_its_earlier_life(tmp_path):
    # The base de-duplicates by (robot, seq): a robot whose data dir was lost must not count from 0
    # again, or its new scenes would be acked as re-sends of old ones and dropped.
    old = Outbox(tmp_path / "a" / "o.sqlite")
    before = []
    for _ in range(3):  # at a robot's pace (the ids stay apart at under 1000 scenes a second)
        before.append(old.next_seq())
        time.sleep(0.01)
    old.close()
    (tmp_path / "a" / "o.sqlite").unlink()
    fresh = Outbox(tmp_path / "a" / "o.sqlite")
    after = fresh.next_seq()
    assert before == list(range(before[0], before[0] + 3))
    assert after > before[-1]


def test_feature_store_is_bounded(tmp_path):
    ob = Outbox(tmp_path / "o.sqlite", feature_store=2)
    for seq in range(4):
        ob.keep_features(seq, torch.full((2, 1, 1), float(seq)))
    assert ob.features(0) is None and ob.features(1) is None
    assert ob.features(3)[0, 0, 0].item() == 3.0


def test_resend_now_makes_every_unacked_scene_due_best_first(tmp_path):
    ob = Outbox(tmp_path / "o.sqlite", in_flight=2, resend_timeout_s=60)
    for seq, s in enumerate([0.2, 0.9, 0.5]):
        ob.add(scene(seq, s))
    for p in ob.due(now=100.0):
        ob.mark_sent(p.seq, now=100.0)
    assert ob.due(now=101.0) == []
    assert ob.resend_now() == 2
    assert [p.seq for p in ob.due(now=101.0)] == [1, 2]
