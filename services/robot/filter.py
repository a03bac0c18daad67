"""``airint robot filter``: score frames for interestingness and ship the best to the base.

Frames arrive latest-wins; each is read against and written into the visual memory; selected
scenes go to the durable outbox, which sends them (highest score first) until acked. An
"uninteresting" verdict writes that scene's features into the memory again, so similar scenes
score lower from then on; verdicts are applied in the operator's order and acked cumulatively
(``services/robot/feedback.py``). Every scored frame's scores go out as a :class:`FrameScore` on
the robot-local ``{prefix}/{robot}/score`` (droppable; routed only to a subscriber, which
``airint eval mission`` is).
"""
from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
import zenoh

from shared.wire.bus import LatestSlot, Mailbox, RateMeter, declare_publisher, put, subscribe
from shared.vision.interest import InterestScorer
from shared.wire.protocol import (Detections, Feedback, FeedbackAck, FrameScore, Keys, ProtocolError, Scene, SceneAck,
                                  decode)
from shared.vision.selection import make_selector
from services.robot.feedback import FeedbackOrder
from services.robot.outbox import Outbox, PendingScene
from services.robot.camera import decode_frame
from services.link.topology import service_sessions
from services.runtime import Rejections, StatusReporter, start_service, stop_event

log = logging.getLogger("filter")


class InboxPresence:
    """Whether the base inbox is on the bus, as the filter's session sees it: its liveliness token's
    events, and while it seems gone, a liveliness query every ``recheck_s``.

    The events alone are edge-triggered: a PUT missed or a stale DELETE leaves a filter holding its
    outbox for good although the inbox is there, and no later event would repair it. (Suspected in
    CI's chaos scenario 1 [tun] on 2026-12-25: after the loss was cleared the filter put almost no
    scene for 120 s, 153 puts in all, 46 of them re-sends; its logs were not kept, so this is a
    reading of its counters, not a diagnosis.) The query is the level check. A reply to a query asked before a DELETE
    is older than it and is ignored, so a filter does not go on sending into an inbox that left.

    Pure: :meth:`query_due` says when to ask (and returns the tag to answer with), :meth:`on_event`
    and :meth:`on_reply` what the session delivered; each returns the presence they imply, or None.
    One per session: a closed session's late callbacks feed its own tracker, which nobody reads.
    """

    def __init__(self, recheck_s: float, now: float):
        if not recheck_s > 0:
            raise ValueError(f"filter.inbox_recheck_s must be > 0, got {recheck_s!r}")
        self.recheck_s = float(recheck_s)
        self.losses = 0                    # DELETEs seen: the tag of a query asked after the last one
        self.asked_at = now                # a new session's subscriber reports the token itself (history)
        self.queries = 0

    def query_due(self, online: bool, now: float) -> int | None:
        if online or now - self.asked_at < self.recheck_s:
            return None
        self.asked_at, self.queries = now, self.queries + 1
        return self.losses

    def on_event(self, put: bool) -> bool:
        if not put:
            self.losses += 1
        return put

    def on_reply(self, tag: int) -> bool | None:
        return True if tag == self.losses else None


class RobotFilter:
    """The filter's logic, free of Zenoh: feed it messages, it tells what to publish."""

    def __init__(self, cfg, scorer: InterestScorer, outbox: Outbox, memory_path: Path | None = None):
        f = cfg.filter
        self.robot = cfg.bus.robot_id
        self.scorer, self.outbox = scorer, outbox
        self.select = make_selector(f.threshold_mode, f.threshold, f.target_ratio,
                                    f.ratio_window, f.warmup_frames)
        self.feedback_writes = f.feedback_writes
        self.feedback = FeedbackOrder(outbox, self.robot, self._apply_verdict, f.feedback_buffer)
        self.ack_due = False  # a verdict arrived: publish the cumulative feedback ack
        self.memory_path = memory_path
        self.bad = Rejections(log)
        self.frames_scored = 0
        self.last_score = 0.0
        if memory_path and memory_path.exists():
            self._load_memory(memory_path)
        d = cfg.detector  # fusion with the onboard detector (detector issue)
        self.fuse, self.fuse_thresh, self.fuse_max_lag = d.fuse, d.fuse_thresh, d.fuse_max_lag_frames
        self.recent_detections: dict[int, Detections] = {}  # frame seq -> detections
        self._score: FrameScore | None = None  # the last scored frame's, until taken (frame_score)

    def on_detections(self, key: str, payload: bytes) -> None:
        try:
            det = decode(Detections, payload)
        except ProtocolError as e:
            self.bad.reject("detections", key, e)
            return
        if det.robot == self.robot:
            self.recent_detections[det.seq] = det
            for old in sorted(self.recent_detections)[:-4 * self.fuse_max_lag - 1]:
                del self.recent_detections[old]

    def informed_detection(self, frame_seq: int) -> tuple[float, list, int, dict]:
        """Best confidence of a human-informed class on this frame (or one at most max-lag older), its
        boxes, their head version and the head's calibrated thresholds."""
        near = [d for s, d in self.recent_detections.items() if 0 <= frame_seq - s <= self.fuse_max_lag]
        if not self.fuse or not near:
            return 0.0, [], 0, {}
        det = max(near, key=lambda d: d.seq)
        boxes = [b for b in det.boxes if b["label"] in det.informed]
        return max((b["score"] for b in boxes), default=0.0), boxes, det.head_version, dict(det.thresholds)

    def fused_by_detector(self, boxes: list, thresholds: dict) -> bool:
        """An informed box makes the frame interesting at ``fuse_thresh``, or at its class's calibrated
        threshold where that is lower (the detector boxed it there: shared.detection.calibrate)."""
        return any(b["score"] >= min(self.fuse_thresh, thresholds.get(b["label"], self.fuse_thresh)) for b in boxes)

    def _load_memory(self, path: Path) -> None:
        try:
            self.scorer.memory.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
            log.info("memory restored from %s", path)
        except (ValueError, RuntimeError, OSError) as e:
            log.warning("memory snapshot %s not used (%s); starting from a fresh memory", path, e)

    def save_memory(self) -> None:
        if self.memory_path:
            tmp = self.memory_path.with_suffix(".tmp")
            torch.save(self.scorer.memory.state_dict(), tmp)
            tmp.replace(self.memory_path)  # atomic: a crash mid-save keeps the previous snapshot

    def on_frame(self, key: str, payload: bytes) -> int | None:
        """Score one frame; returns the new scene's seq if it was selected."""
        try:
            frame, img = decode_frame(payload)
        except ProtocolError as e:
            self.bad.reject("frame", key, e)
            return None
        scored = self.scorer.score(img)
        self.frames_scored += 1
        self.last_score = scored.score
        by_memory = self.select(scored.score)
        confidence, boxes, head_version, thresholds = self.informed_detection(frame.seq)
        by_detector = self.fused_by_detector(boxes, thresholds)
        self._score = FrameScore(self.robot, frame.seq, time.time(), float(scored.score),
                                 float(max(scored.score, confidence)), self.frames_scored)
        if not (by_memory or by_detector):
            return None
        source = "memory+detector" if by_memory and by_detector else "memory" if by_memory else "detector"
        seq = self.outbox.next_seq()
        self.outbox.add(PendingScene(seq, frame.seq, frame.stamp, max(scored.score, confidence), scored.raw, source,
                                     frame.width, frame.height, frame.jpeg, boxes, head_version))
        self.outbox.keep_features(seq, scored.features)
        return seq

    def frame_score(self) -> FrameScore | None:
        """What the last :meth:`on_frame` computed, once (None if it scored nothing since)."""
        score, self._score = self._score, None
        return score

    def on_ack(self, key: str, payload: bytes) -> None:
        try:
            ack = decode(SceneAck, payload)
        except ProtocolError as e:
            self.bad.reject("scene_ack", key, e)
            return
        if ack.robot == self.robot:
            self.outbox.ack(ack.seq)

    def on_feedback(self, key: str, payload: bytes) -> bool:
        """Take an "uninteresting" verdict: applied once, in fseq order (later ones wait for the
        gap to fill). True if this message made any verdict take effect."""
        try:
            fb = decode(Feedback, payload)
        except ProtocolError as e:
            self.bad.reject("feedback", key, e)
            return False
        if fb.robot != self.robot:
            return False
        self.ack_due = True  # duplicates too: their ack may have been lost
        return bool(self.feedback.offer(fb))

    def feedback_ack(self) -> FeedbackAck | None:
        self.ack_due = False
        return self.feedback.ack()

    def _apply_verdict(self, fb: Feedback) -> bool:
        features = self.outbox.features(fb.seq)
        if features is None:
            log.warning("feedback %s for scene %d: its features are no longer kept; ignored", fb.id, fb.seq)
            return False
        self.scorer.learn_uninteresting(features, self.feedback_writes)
        log.info("scene %d marked uninteresting (feedback %d): written into memory %d times", fb.seq, fb.fseq,
                 self.feedback_writes)
        return True

    base_online = True  # main() starts it False until the base inbox's liveliness token is seen

    def on_base_alive(self, alive: bool) -> None:
        """The base inbox appeared or vanished (its liveliness token; link loss looks the same).

        While it is gone nothing is sent (re-sending into a dead link only queues stale copies);
        when it is back every unacked scene is due at once, so the highest score arrives first.
        """
        if alive and not self.base_online:
            self.outbox.resend_now()
            log.info("base inbox reachable: sending %d waiting scenes, highest score first", len(self.outbox))
        elif not alive and self.base_online:
            log.warning("base inbox unreachable (link down?): %d scenes wait in the outbox", len(self.outbox))
        self.base_online = alive

    def scenes_to_send(self) -> list[Scene]:
        """Due scenes as messages, marked sent (the caller puts them on the wire)."""
        if not self.base_online:
            return []
        out = []
        for p in self.outbox.due():
            out.append(Scene(self.robot, p.seq, p.stamp, p.score, p.jpeg, p.width, p.height, p.source,
                             p.memory_score, p.boxes, p.head_version, p.frame_seq))
            self.outbox.mark_sent(p.seq)
        return out

    def counters(self) -> dict:
        c = {"frames_scored": self.frames_scored, "outbox_count": len(self.outbox),
             "base_online": int(self.base_online), "outbox_bytes": self.outbox.nbytes,
             "memory_size": self.scorer.memory.n, "last_score": self.last_score, "bad_messages": self.bad.total,
             **{f"bad_{k}": v for k, v in self.bad.counts.items()}, **self.feedback.counters()}
        threshold = getattr(self.select, "threshold", None)
        if threshold is not None and np.isfinite(threshold):
            c["threshold"] = threshold
        for name in ("selected", "evicted", "sent", "resent", "acked", "feedback_applied"):
            c[name] = self.outbox.counter(name)
        return c


def token_events(box: Mailbox):
    """A liveliness subscriber's callback: ``("event", b"+" | b"-")`` into ``box`` (copy and return)."""
    def on_token(sample: zenoh.Sample) -> None:
        box.offer("event", b"+" if sample.kind == zenoh.SampleKind.PUT else b"-")
    return on_token


def token_replies(box: Mailbox, tag: int):
    """A liveliness query's callback: ``("reply", tag)`` into ``box`` for each token that answers."""
    def on_reply(reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            box.offer("reply", str(tag).encode())
    return on_reply


def main(cfg) -> int:
    log_ = start_service("filter", cfg)
    stop = stop_event()
    robot, keys, ob = cfg.bus.robot_id, Keys(cfg.bus.prefix), cfg.outbox
    state = Path(cfg.runtime.state_dir) / robot
    state.mkdir(parents=True, exist_ok=True)
    scorer = InterestScorer.from_config(cfg)
    outbox = Outbox(state / "outbox.sqlite", ob.max_count, ob.max_bytes, ob.in_flight,
                    ob.resend_timeout_s, cfg.filter.feature_store)
    core = RobotFilter(cfg, scorer, outbox, state / "memory.pt")
    if cfg.memory.prefill:
        from services.robot.sources import image_folder
        log_.info("prefilled memory with %d scenes", scorer.prefill(image_folder(Path(cfg.memory.prefill))))
    log_.info("outbox holds %d scenes from before", len(outbox))
    frames, control, detections = LatestSlot(), Mailbox(), Mailbox(1000)
    core.base_online = False
    # Scenes are put from their own thread: a reliable put on a congested or dead link blocks, and
    # the filter must keep scoring (and selecting) frames meanwhile.
    sender, sending = ThreadPoolExecutor(1, thread_name_prefix="scene-sender"), None
    acker, acking = ThreadPoolExecutor(1, thread_name_prefix="feedback-acker"), None  # same reason
    meter, last_snapshot = RateMeter(), time.monotonic()
    for opened in service_sessions(cfg, "filter", log, stop):  # a new session only if the guard asks
        session = opened.session
        core.base_online = False  # until this session sees the inbox's token
        # this session's own: a closed session's late token events must not decide this one's state
        base_alive, presence = Mailbox(1000), InboxPresence(cfg.filter.inbox_recheck_s, time.monotonic())
        subs = [subscribe(session, keys.frame(robot), frames),
                subscribe(session, keys.scene_ack(robot), control),
                subscribe(session, keys.feedback(robot), control),
                subscribe(session, keys.detections(robot), detections),
                session.liveliness().declare_subscriber(keys.alive("base", "inbox"), token_events(base_alive),
                                                        history=True)]

        def put_scenes(batch: list[Scene]) -> None:
            try:
                for scene in batch:
                    put(session, keys.scene(robot, scene.seq), scene.encode(), "scene")
            except Exception as e:  # the outbox re-sends after its timeout; the sender must live on
                log_.warning("sending scenes failed (%s); they will be re-sent", e)

        def put_ack(ack: FeedbackAck) -> None:
            try:
                put(session, keys.feedback_ack(robot), ack.encode(), "control")
            except Exception as e:  # the base re-sends what it has no ack for; the next ack repairs it
                log_.warning("sending the feedback ack failed (%s)", e)

        token = opened.declare_token()  # after its other declarations; the link guard then checks that the base router holds it
        status = StatusReporter(session, keys, robot, "filter", cfg.runtime.status_period_s)
        scores = declare_publisher(session, keys.score(robot), "score")  # DROP: never blocks the loop
        log_.info("scoring frames of %s (memory N=%d)", keys.frame(robot), scorer.memory.n)
        while not stop.is_set() and not opened.lost:
            for key, payload in detections.drain():
                core.on_detections(key, payload)
            for kind, sign in base_alive.drain():
                alive = presence.on_event(sign == b"+") if kind == "event" else presence.on_reply(int(sign))
                if kind == "reply" and alive and not core.base_online:
                    log_.warning("the base inbox's token answered a query while no event had announced it")
                if alive is not None:
                    core.on_base_alive(alive)
            tag = presence.query_due(core.base_online, time.monotonic())
            if tag is not None:   # returns at once; a reply lands in base_alive
                session.liveliness().get(keys.alive("base", "inbox"), token_replies(base_alive, tag),
                                         timeout=presence.recheck_s)
            for key, payload in control.drain():
                (core.on_ack if key.endswith("scene-ack") else core.on_feedback)(key, payload)
            if core.ack_due and (acking is None or acking.done()):
                ack = core.feedback_ack()
                acking = acker.submit(put_ack, ack) if ack else None
            item = frames.take(timeout=0.05)
            if item is not None:
                core.on_frame(*item)
                meter.tick()
                score = core.frame_score()
                if score is not None:
                    scores.put(score.encode())
            if sending is None or sending.done():
                batch = core.scenes_to_send()
                sending = sender.submit(put_scenes, batch) if batch else None
            status.maybe_publish(meter.rate(), {**core.counters(), "frames_skipped": frames.replaced,
                                                "inbox_queries": presence.queries})
            if time.monotonic() - last_snapshot > cfg.filter.snapshot_period_s:
                core.save_memory()
                last_snapshot = time.monotonic()
        core.save_memory()
        if not opened.lost:   # a lost session is closed whole; undeclaring could wait on a dead link
            token.undeclare()
            scores.undeclare()
            for s in subs:
                s.undeclare()
    sender.shutdown(wait=False, cancel_futures=True)
    acker.shutdown(wait=False, cancel_futures=True)
    log_.info("stopped; %d scenes wait in the outbox", len(outbox))
    outbox.close()
    return 0
