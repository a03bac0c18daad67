"""Robot side over real Zenoh: router, camera and filter processes, and a test base on loopback."""
from __future__ import annotations

import dataclasses
import re
import signal
import time

import cv2
import msgpack
import numpy as np
import pytest

from shared.wire.bus import Mailbox, open_session, put, subscribe, wait_until
from shared.config import load_config
from shared.wire.protocol import (Detections, Feedback, FeedbackAck, FrameScore, Keys, Scene, SceneAck,
                                  Status, decode)
from tests.badinput import bad_payloads
from tests.procs import Service, free_port

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]
KEYS = Keys("airint")
ROBOT = "testbot"


@pytest.fixture
def router():
    port = free_port()
    cfg = load_config(env={})
    endpoint = f"tcp/127.0.0.1:{port}"
    session = open_session(cfg.zenoh, mode="router", listen=[endpoint], connect=[])
    yield endpoint
    session.close()


@pytest.fixture
def frames_dir(tmp_path):
    """12 distinct scenes: coloured blocks on noise, so the backbone sees real differences."""
    rng = np.random.default_rng(1)
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(12):
        img = rng.integers(0, 60, (240, 320, 3), dtype=np.uint8)
        x, y = (i * 23) % 200, (i * 37) % 140
        cv2.rectangle(img, (x, y), (x + 100, y + 80), [int(c) for c in rng.integers(80, 255, 3)], -1)
        cv2.imwrite(str(d / f"{i:03d}.jpg"), img)
    return d


class ProbeBase:
    """A stand-in for the base station: receives scenes, acks them (or not), reads status."""

    def __init__(self, endpoint: str, ack: bool = True, present: bool = True):
        self.session = open_session(load_config(env={}).zenoh, connect=[endpoint])
        # the filter sends only while the base inbox's liveliness token is on the bus
        self.token = self.session.liveliness().declare_token(KEYS.alive("base", "inbox")) if present else None
        self.scenes, self.status = Mailbox(), Mailbox()
        self.received: list[Scene] = []
        self.latest_status: dict = {}
        self.ack = ack
        self.ignore_first = False
        self._seen: set[int] = set()
        self.subs = [subscribe(self.session, KEYS.scenes(ROBOT), self.scenes),
                     subscribe(self.session, KEYS.status(ROBOT), self.status)]

    def pump(self) -> None:
        for _, payload in self.scenes.drain():
            scene = decode(Scene, payload)
            self.received.append(scene)
            first = scene.seq not in self._seen
            self._seen.add(scene.seq)
            if self.ack and not (self.ignore_first and first):
                put(self.session, KEYS.scene_ack(ROBOT), SceneAck(ROBOT, scene.seq).encode(), "control")
        for _, payload in self.status.drain():
            st = decode(Status, payload)
            self.latest_status[st.service] = st.counters

    def filter_counter(self, name: str) -> float:
        self.pump()
        return self.latest_status.get("filter", {}).get(name, -1)

    def wait(self, predicate, timeout: float = 60.0) -> bool:
        return wait_until(lambda: (self.pump(), predicate())[1], timeout, 0.1)

    def close(self) -> None:
        if self.token is not None:
            self.token.undeclare()
        for s in self.subs:
            s.undeclare()
        self.session.close()


def filter_args(endpoint, state_dir, *extra):
    return ["robot", "filter", "--robot-id", ROBOT, "--connect", endpoint, "--state-dir", str(state_dir),
            "--threshold-mode", "fixed", "--threshold", "0.0", *extra]


# The product's camera rate. At 8 frames/s a loaded two-core machine made the filter skip frames (it
# scores the latest one), and these tests count scored and selected frames.
def camera_args(endpoint, source, fps=5, loop=False):
    return ["robot", "camera", "--robot-id", ROBOT, "--connect", endpoint, "--source", str(source),
            "--fps", str(fps), "--loop" if loop else "--no-loop"]


FAST_RESEND = {"AIRINT__OUTBOX__RESEND_TIMEOUT_S": "1.0", "AIRINT__RUNTIME__STATUS_PERIOD_S": "0.2"}


def test_camera_filter_base_with_acks(router, frames_dir, tmp_path):
    base = ProbeBase(router)
    recorded = Mailbox()  # what `airint eval mission` records on the robot: the filter's scores
    score_sub = subscribe(base.session, KEYS.score(ROBOT), recorded)
    scores: list[FrameScore] = []
    filt = Service("filter", filter_args(router, tmp_path / "state"), FAST_RESEND)
    try:
        assert filt.wait_for_output("scoring frames", 60), filt.output
        cam = Service("camera", camera_args(router, frames_dir))
        assert cam.proc.wait(30) == 0, cam.output
        assert base.wait(lambda: base.filter_counter("frames_scored") >= 10
                         and base.filter_counter("acked") == base.filter_counter("selected")
                         and base.filter_counter("outbox_count") == 0, 60), (base.latest_status, filt.output)
        seqs = sorted({s.seq for s in base.received})
        # consecutive scene ids (a fresh outbox starts at the clock in ms: services/robot/outbox.py)
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and len(seqs) >= 10
        scene = base.received[0]
        img = cv2.imdecode(np.frombuffer(scene.jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (scene.height, scene.width, 3) == (320, 320, 3)
        assert all(0.0 <= s.score <= 2.0 and s.source == "memory" for s in base.received)
        assert "[filter]" in filt.output                       # log lines carry the service name
        # one FrameScore per scored frame, in frame order, numbered 1, 2, ... (none lost on loopback)
        assert wait_until(lambda: (scores.extend(decode(FrameScore, p) for _, p in recorded.drain()),
                                   len(scores) >= base.filter_counter("frames_scored"))[1], 10), (scores, base.latest_status)
        assert [s.count for s in scores] == list(range(1, int(base.filter_counter("frames_scored")) + 1))
        assert [s.seq for s in scores] == sorted({s.seq for s in scores}) and scores[-1].seq <= 11
        assert all(s.robot == ROBOT and s.fused == s.memory for s in scores)   # no detector: nothing fused
        by_frame = {s.seq: s for s in scores}
        assert all(by_frame[sc.frame_seq].fused == pytest.approx(sc.score) for sc in base.received)  # what it sent
    finally:
        score_sub.undeclare()
        filt.stop()
        base.close()
    assert filt.proc.returncode == 0


def test_malformed_payloads_on_every_key_are_survived(router, frames_dir, tmp_path):
    base = ProbeBase(router)
    filt = Service("filter", filter_args(router, tmp_path / "state"), FAST_RESEND)
    try:
        assert filt.wait_for_output("scoring frames", 60), filt.output
        garbage = [b"", b"\xc1\xc1", b"\x93\x01\x02", b"\x81\xa1v\x63", b"\xff" * 1000]
        for key in (KEYS.frame(ROBOT), KEYS.scene_ack(ROBOT), KEYS.feedback(ROBOT)):
            for g in garbage:
                put(base.session, key, g, "control")
        # a valid message with a wrong image inside
        from shared.wire.protocol import Frame
        put(base.session, KEYS.frame(ROBOT), Frame(ROBOT, 0, time.time(), b"\xff\xd8notajpeg", 10, 10).encode(), "frame")
        # feedback: truncated, the wrong type, out of range (fseq 0)
        good = Feedback(ROBOT, 0, "uninteresting", "x", 1, 0, "e").to_wire()
        for bad in (Feedback(ROBOT, 0, "uninteresting", "x", 1, 0, "e").encode()[:-3],
                    FeedbackAck(ROBOT, 1, "e").encode(), msgpack.packb({**good, "fseq": 0})):
            put(base.session, KEYS.feedback(ROBOT), bad, "control")
        # scene ack: truncated, the wrong type; both control keys: unknown schema version, oversized
        oversized = b"\x92" + b"\xff" * (9 * 1024 * 1024)
        for bad in (SceneAck(ROBOT, 1).encode()[:-2], FeedbackAck(ROBOT, 1, "e").encode()):
            put(base.session, KEYS.scene_ack(ROBOT), bad, "control")
        for key, wire in ((KEYS.scene_ack(ROBOT), SceneAck(ROBOT, 1).to_wire()), (KEYS.feedback(ROBOT), good)):
            for bad in (msgpack.packb({**wire, "v": 99}), oversized):
                put(base.session, key, bad, "control")
        # the onboard detector's detections: garbage, truncated, the wrong type, version 99, oversized
        det = Detections(ROBOT, 0, time.time(), [{"box": [1.0, 1.0, 50.0, 50.0], "label": "stingray", "score": 0.9}],
                         1, "m", 320, 240, 0.0, ["stingray"])
        bad_dets = [*garbage, det.encode()[:-5], Status(ROBOT, "detector", 1.0, 0.0, {}).encode(),
                    msgpack.packb({**det.to_wire(), "v": 99}), oversized]
        for bad in bad_dets:
            put(base.session, KEYS.detections(ROBOT), bad, "status")
        # frames are latest-wins, so only some garbage frames reach the decoder; every other one does
        control_bad = 2 * len(garbage) + 4 + 6
        assert base.wait(lambda: base.filter_counter("bad_messages") >= control_bad + len(bad_dets), 30), filt.output
        assert base.wait(lambda: (base.filter_counter("bad_detections"), base.filter_counter("bad_scene_ack"),
                                  base.filter_counter("bad_feedback")) == (len(bad_dets), len(garbage) + 4,
                                                                           len(garbage) + 5), 10), base.latest_status
        assert base.filter_counter("feedback_fseq") == 0
        assert filt.alive()
        # frames one at a time (a latest-wins slot): each of the six kinds is counted before the next
        good_frame = Frame(ROBOT, 0, time.time(), cv2.imencode(".jpg", np.zeros((32, 32, 3), np.uint8))[1].tobytes(),
                           32, 32).encode()
        for kind, bad in bad_payloads(good_frame, ROBOT).items():
            before = base.filter_counter("bad_frame")
            put(base.session, KEYS.frame(ROBOT), bad, "frame")
            assert base.wait(lambda: base.filter_counter("bad_frame") == before + 1, 10), (kind, filt.output)
        # good detections afterwards are fused: the camera's frames are selected by memory and detector
        for seq in range(12):
            put(base.session, KEYS.detections(ROBOT), dataclasses.replace(det, seq=seq).encode(), "status")
        time.sleep(0.5)
        cam = Service("camera", camera_args(router, frames_dir))
        assert cam.proc.wait(30) == 0
        assert base.wait(lambda: base.filter_counter("frames_scored") >= 8, 30), filt.output
        assert base.wait(lambda: any(s.source == "memory+detector" for s in base.received), 30), filt.output
        for kind in ("frame", "feedback", "scene_ack", "detections"):
            assert f"rejected {kind}" in filt.output
    finally:
        filt.stop()
        base.close()


def test_resend_after_missed_ack(router, frames_dir, tmp_path):
    base = ProbeBase(router)
    base.ignore_first = True        # every scene's first delivery "gets lost"
    filt = Service("filter", filter_args(router, tmp_path / "state"), FAST_RESEND)
    try:
        assert filt.wait_for_output("scoring frames", 60), filt.output
        cam = Service("camera", camera_args(router, frames_dir))
        assert cam.proc.wait(30) == 0
        assert base.wait(lambda: base.filter_counter("selected") >= 10
                         and base.filter_counter("acked") == base.filter_counter("selected"), 90), base.latest_status
        assert base.filter_counter("resent") >= base.filter_counter("selected")
        counts = {}
        for s in base.received:
            counts[s.seq] = counts.get(s.seq, 0) + 1
        assert all(c >= 2 for c in counts.values())
    finally:
        filt.stop()
        base.close()


def test_outbox_survives_filter_kill(router, frames_dir, tmp_path):
    state = tmp_path / "state"
    base = ProbeBase(router, ack=False)
    filt = Service("filter", filter_args(router, state), FAST_RESEND)
    try:
        assert filt.wait_for_output("scoring frames", 60), filt.output
        cam = Service("camera", camera_args(router, frames_dir))
        assert cam.proc.wait(30) == 0
        assert base.wait(lambda: base.filter_counter("selected") >= 8, 30), filt.output
        selected = int(base.filter_counter("selected"))
        filt.kill()                                    # SIGKILL: no chance to clean up
        waiting = {s.seq for s in base.received}
        base.ack = True
        base.received.clear()
        base.latest_status.clear()
        filt = Service("filter", filter_args(router, state), FAST_RESEND)
        assert filt.wait_for_output("outbox holds", 60), filt.output
        assert base.wait(lambda: base.filter_counter("outbox_count") == 0, 60), filt.output
        delivered = {s.seq for s in base.received}
        # `selected` was read from a status message before the kill: the filter may have selected
        # (and stored) more since. The restarted outbox says how many it kept; every one arrives.
        held = int(re.search(r"outbox holds (\d+) scenes", filt.output).group(1))
        assert held >= selected and len(delivered) == held and waiting <= delivered
    finally:
        filt.stop()
        base.close()


def test_feedback_over_zenoh_is_applied_once_in_order_and_acked(router, frames_dir, tmp_path):
    base = ProbeBase(router)
    acks = Mailbox()
    ack_sub = subscribe(base.session, KEYS.feedback_ack(ROBOT), acks)
    filt = Service("filter", filter_args(router, tmp_path / "state"), FAST_RESEND)
    try:
        assert filt.wait_for_output("scoring frames", 60), filt.output
        cam = Service("camera", camera_args(router, frames_dir))
        assert cam.proc.wait(30) == 0
        assert base.wait(lambda: len({s.seq for s in base.received}) >= 3, 30)
        seqs = sorted({s.seq for s in base.received})[:3]
        fbs = [Feedback(ROBOT, seq, "uninteresting", f"verdict-{n}", n, 0, "log-1").encode()
               for n, seq in enumerate(seqs, 1)]

        def ack_fseqs() -> list[int]:
            return [decode(FeedbackAck, p).fseq for _, p in acks.drain()]

        put(base.session, KEYS.feedback(ROBOT), fbs[2], "control")       # 3 first: it waits for 1 and 2
        assert acks.wait(10) and ack_fseqs() == [0]
        assert base.wait(lambda: base.filter_counter("feedback_buffered") == 1, 10), filt.output
        for f in (fbs[0], fbs[0], fbs[1], fbs[1]):                        # duplicates change nothing more
            put(base.session, KEYS.feedback(ROBOT), f, "control")
        got: list[int] = []
        assert wait_until(lambda: got.extend(ack_fseqs()) or 3 in got, 10), got
        assert got == sorted(got)                                         # cumulative: never backwards
        assert base.wait(lambda: base.filter_counter("feedback_applied") == 3
                         and base.filter_counter("feedback_fseq") == 3, 20), filt.output
        time.sleep(1.0)
        assert base.filter_counter("feedback_applied") == 3 and base.filter_counter("feedback_buffered") == 0
        marks = [filt.output.index(f"scene {seq} marked uninteresting (feedback {n})") for n, seq in enumerate(seqs, 1)]
        assert marks == sorted(marks), filt.output                        # applied in fseq order
        put(base.session, KEYS.feedback(ROBOT), fbs[1], "control")        # a lost ack is repaired by the re-send
        assert acks.wait(10) and ack_fseqs() == [3]
    finally:
        filt.stop(signal.SIGINT)
        ack_sub.undeclare()
        base.close()
    assert filt.proc.returncode == 0
    filt = Service("filter", filter_args(router, tmp_path / "state"), FAST_RESEND)   # the position is durable
    base = ProbeBase(router)
    acks = Mailbox()
    ack_sub = subscribe(base.session, KEYS.feedback_ack(ROBOT), acks)
    try:
        assert filt.wait_for_output("scoring frames", 60), filt.output
        time.sleep(0.5)
        put(base.session, KEYS.feedback(ROBOT), fbs[0], "control")
        assert acks.wait(10) and [decode(FeedbackAck, p).fseq for _, p in acks.drain()] == [3]
        assert base.wait(lambda: base.filter_counter("feedback_fseq") == 3, 10)
        assert base.filter_counter("feedback_applied") == 3
    finally:
        filt.stop(signal.SIGINT)
        ack_sub.undeclare()
        base.close()


def test_scenes_wait_while_the_base_is_away_then_best_first(router, frames_dir, tmp_path):
    base = ProbeBase(router, present=False)
    filt = Service("filter", filter_args(router, tmp_path / "state"), FAST_RESEND)
    try:
        assert filt.wait_for_output("scoring frames", 60), filt.output
        cam = Service("camera", camera_args(router, frames_dir))
        assert cam.proc.wait(30) == 0
        assert base.wait(lambda: base.filter_counter("selected") >= 10, 30), filt.output
        time.sleep(1.5)
        base.pump()
        assert base.received == [] and base.filter_counter("sent") == 0   # nothing into a dead link
        # while it is away the filter asks for its token (filter.inbox_recheck_s): no answer, nothing sent
        assert base.wait(lambda: base.filter_counter("inbox_queries") >= 1, 15), filt.output
        assert base.filter_counter("base_online") == 0 and base.filter_counter("sent") == 0
        base.token = base.session.liveliness().declare_token(KEYS.alive("base", "inbox"))
        assert base.wait(lambda: base.filter_counter("outbox_count") == 0, 60), filt.output
        first = [s.score for s in base.received[:4]]                      # the first in-flight window
        rest = [s.score for s in base.received[4:]]
        assert first == sorted(first, reverse=True) and min(first) >= max(rest), (first, rest)
        assert "base inbox reachable" in filt.output
    finally:
        filt.stop()
        base.close()
