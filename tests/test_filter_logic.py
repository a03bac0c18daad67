"""The filter's logic with the real backbone and memory, without Zenoh."""
import time

import cv2
import numpy as np
import pytest

from shared.vision.backbone import Backbone
from shared.config import load_config
from shared.vision.interest import InterestScorer
from shared.vision.memory import VisualMemory
from shared.wire.protocol import Feedback, FeedbackAck, Frame
from services.robot.filter import RobotFilter
from services.robot.outbox import Outbox


@pytest.fixture(scope="module")
def backbone():
    import torch

    torch.set_num_threads(1)
    return Backbone("local", 320)


def scenes(n=6, seed=3):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        img = np.full((240, 320, 3), [int(c) for c in rng.integers(0, 255, 3)], np.uint8)
        for _ in range(4):
            x, y = int(rng.integers(0, 260)), int(rng.integers(0, 180))
            cv2.circle(img, (x, y), int(rng.integers(10, 60)), [int(c) for c in rng.integers(0, 255, 3)], -1)
        out.append(cv2.imencode(".jpg", img)[1].tobytes())
    return out


def make_filter(backbone, tmp_path, name):
    cfg = load_config(env={}).override({("filter", "threshold_mode"): "fixed", ("filter", "threshold"): 0.0,
                                        ("bus", "robot_id"): "r1"})
    memory = VisualMemory(20, *backbone.feature_shape(), seed=0)
    return RobotFilter(cfg, InterestScorer(backbone, memory), Outbox(tmp_path / f"{name}.sqlite"))


def frame(seq, jpeg):
    return Frame("r1", seq, time.time(), jpeg, 320, 240).encode()


def test_feedback_makes_a_similar_scene_score_lower(backbone, tmp_path):
    jpegs = scenes()
    with_fb, without = make_filter(backbone, tmp_path, "a"), make_filter(backbone, tmp_path, "b")
    seqs = {}
    for f in (with_fb, without):
        for i, j in enumerate(jpegs):
            seqs[id(f), i] = f.on_frame("k", frame(i, j))
    assert with_fb.on_feedback("k", Feedback("r1", seqs[id(with_fb), 0], "uninteresting", "fb-1", 1, 0, "e").encode())
    assert with_fb.ack_due
    assert not with_fb.on_feedback("k", Feedback("r1", seqs[id(with_fb), 0], "uninteresting", "fb-1", 1, 0, "e").encode())
    assert with_fb.feedback_ack() == FeedbackAck("r1", 1, "e") and not with_fb.ack_due
    assert with_fb.counters()["feedback_fseq"] == 1 and with_fb.counters()["feedback_duplicates"] == 1
    with_fb.on_frame("k", frame(10, jpegs[0]))
    without.on_frame("k", frame(10, jpegs[0]))
    assert with_fb.last_score < without.last_score - 1e-3, (with_fb.last_score, without.last_score)
    assert with_fb.outbox.counter("feedback_applied") == 1


def test_repetition_lowers_interest(backbone, tmp_path):
    jpeg = scenes(1, seed=9)[0]
    f = make_filter(backbone, tmp_path, "c")
    scores = []
    for i in range(6):
        f.on_frame("k", frame(i + 10, jpeg))
        scores.append(f.last_score)
        # what it publishes on {prefix}/r1/score: one FrameScore per scored frame, taken once
        msg = f.frame_score()
        assert (msg.robot, msg.seq, msg.memory, msg.fused, msg.count) == ("r1", i + 10, f.last_score, f.last_score, i + 1)
        assert f.frame_score() is None
    assert all(b <= a + 1e-6 for a, b in zip(scores, scores[1:])), scores
    assert scores[-1] < scores[0]


def test_feedback_for_unknown_or_other_robot_is_ignored(backbone, tmp_path):
    f = make_filter(backbone, tmp_path, "d")
    assert not f.on_feedback("k", Feedback("r1", 999, "uninteresting", "x", 1, 0, "e").encode())   # features unknown
    assert f.feedback_ack() == FeedbackAck("r1", 1, "e")                   # ... but it is done with: no stall
    assert not f.on_feedback("k", Feedback("r2", 0, "uninteresting", "y", 2, 0, "e").encode())     # not ours
    assert not f.ack_due and f.counters()["feedback_fseq"] == 1
    assert f.on_frame("k", frame(0, b"\xff\xd8garbage")) is None
    assert f.frame_score() is None                                     # not scored: no score to publish
    for bad in (b"", b"\xc1", Feedback("r1", 1, "uninteresting", "z", 2, 0, "e").encode()[:-3],
                FeedbackAck("r1", 1, "e").encode()):                   # garbage, truncated, wrong type
        assert not f.on_feedback("k", bad)
    assert f.bad.counts == {"frame": 1, "feedback": 4} and f.counters()["feedback_fseq"] == 1


def test_inbox_presence_repairs_a_stale_delete_and_ignores_replies_older_than_a_delete():
    """The filter's view of the base inbox (services/robot/filter.py, InboxPresence): events decide at
    once; while it seems gone a query is due every recheck_s, and only a reply to a query asked after
    the last DELETE brings it back (a stale DELETE, or a PUT lost, must not hold the outbox for good)."""
    from services.robot.filter import InboxPresence

    p = InboxPresence(5.0, now=0.0)                          # a session's start: its subscriber's history tells
    assert p.query_due(online=False, now=4.9) is None        # ... so the first query waits recheck_s
    assert p.query_due(online=False, now=5.0) == 0
    assert p.query_due(online=False, now=9.9) is None        # ... and so does the next
    assert p.on_event(True) is True                          # the history's PUT
    assert p.query_due(online=True, now=100.0) is None       # seen: no queries
    assert p.on_event(False) is False                        # a DELETE (real or stale)
    tag = p.query_due(online=False, now=100.0)
    assert tag == 1 and p.queries == 2
    assert p.on_reply(0) is None                             # asked before that DELETE: older news
    assert p.on_reply(tag) is True                           # the token is there after all
    late = p.query_due(online=False, now=200.0)
    assert p.on_event(False) is False and p.on_reply(late) is None   # a DELETE overtook the reply
    with pytest.raises(ValueError, match="inbox_recheck_s"):
        InboxPresence(0, now=0.0)
