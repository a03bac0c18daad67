"""``airint robot detector``: the robot's mirror of the base detector, following the trainer's head.

Base checkpoint + the latest head, one thread, latest frame only (never a backlog). A head from
``{p}/model/head`` is applied between frames, whole, and only if its model id is ours and its
version is newer; otherwise the reason is logged. The head key is queried at start, on every
reappearance of the trainer's token, as soon as ``{p}/base/trainer/status`` announces a newer
head_version than the applied one (``detector.head_put_grace_s`` later: the put is usually on
its way), and every ``detector.head_requery_s`` while it stays behind:
after an outage the trainer's token does not always reappear on the robot side, and a put sent
into a dead link is lost. Detections go to ``{p}/{robot}/detections``.
"""
from __future__ import annotations

import copy
import logging
import time

import zenoh

from shared.wire.bus import LatestSlot, Mailbox, RateMeter, declare_publisher, subscribe
from shared.detection.model import (detect, fold_batchnorm, last_layer, load_checkpoint, model_id, set_test_proposals,
                                    sync_crop_need)
from shared.detection.headsync import HeadRejected, apply_head
from shared.wire.protocol import Detections, HeadUpdate, Keys, ProtocolError, TrainerStatus, decode
from services.robot.camera import decode_frame
from services.link.topology import service_sessions
from services.runtime import Rejections, StatusReporter, start_service, stop_event

log = logging.getLogger("detector")


class OnboardDetector:
    """The detector's logic, free of Zenoh: heads in, frames in, Detections out."""

    def __init__(self, model, robot: str, score_thresh: float = 0.5, proposals: int = 0):
        self.model = model.eval()
        self.proposals = set_test_proposals(self.model, proposals)
        self.robot = robot
        self.model_id = model_id(model)
        self.reference = copy.deepcopy(last_layer(model))  # the checkpoint's layer: heads carry what differs
        # frozen features: their BatchNorms fold into the convs, about 6 % off every frame; the
        # model id stays, so the trainer's heads still apply (shared.detection.model.fold_batchnorm)
        fold_batchnorm(self.model)
        # a crop model embeds crops only while a taught class reads them: none before the first head
        self.crops = sync_crop_need(self.model)
        self.base_classes = set(last_layer(model).class_names)
        self.score_thresh = score_thresh
        self.head_version = 0
        self.head_applied_at = 0.0  # Unix time the current head was applied (0: none yet)
        self.frames = self.heads_applied = self.heads_rejected = 0
        self.head_bytes = 0         # payload bytes of every head taken (puts and query replies)
        self.bad = Rejections(log)
        self.last_reject = ""

    @property
    def informed(self) -> list[str]:
        """Classes the operator taught (in the head, not in the base model)."""
        return [c for c in last_layer(self.model).class_names if c not in self.base_classes]

    @property
    def thresholds(self) -> dict[str, float]:
        """The taught classes' calibrated score thresholds that the head carried (used in place of
        ``score_thresh`` for them: shared.detection.calibrate)."""
        return dict(getattr(last_layer(self.model), "score_thresholds", {}))

    def on_head(self, key: str, payload: bytes) -> bool:
        self.head_bytes += len(payload)
        try:
            msg = decode(HeadUpdate, payload)
        except ProtocolError as e:  # not a head at all: bad input, counted in bad_messages
            self.heads_rejected += 1
            self.bad.reject("head", key, e)
            return False
        try:
            apply_head(self.model, msg, self.model_id, self.head_version, self.reference)
        except HeadRejected as e:  # a head, but not for us (another model, stale, bad checksum)
            self.heads_rejected += 1
            if str(e) != self.last_reject:  # the same stale head arrives on every query: log once
                log.info("head on %s not applied: %s", key, e)
            self.last_reject = str(e)
            return False
        self.head_version = msg.version
        self.crops = sync_crop_need(self.model)
        self.head_applied_at = time.time()
        self.heads_applied += 1
        log.info("head v%d applied: classes %s%s", msg.version, last_layer(self.model).class_names,
                 f"; thresholds {', '.join(f'{c} {t:.2f}' for c, t in self.thresholds.items())}" if self.thresholds else "")
        return True

    def on_frame(self, key: str, payload: bytes) -> Detections | None:
        try:
            frame, img = decode_frame(payload)
        except ProtocolError as e:
            self.bad.reject("frame", key, e)
            return None
        dets = detect(self.model, img, self.score_thresh)
        self.frames += 1
        h, w = img.shape[:2]
        boxes = []
        for d in dets[:100]:
            x1, y1, x2, y2 = (min(max(c, 0.0), float(lim)) for c, lim in zip(d.box, (w, h, w, h)))
            if x2 > x1 and y2 > y1:
                boxes.append({"box": [x1, y1, x2, y2], "label": d.label, "score": d.score})
        return Detections(self.robot, frame.seq, time.time(), boxes, self.head_version, self.model_id, w, h,
                          max(0.0, time.time() - frame.stamp), self.informed, self.thresholds)

    def counters(self) -> dict:
        return {"frames_detected": self.frames, "head_version": self.head_version,
                "head_applied_at": self.head_applied_at, "heads_applied": self.heads_applied,
                "heads_rejected": self.heads_rejected, "head_bytes": self.head_bytes, "proposals": self.proposals,
                "crops": int(self.crops), "bad_messages": self.bad.total, "model_id": self.model_id,
                **{f"bad_{k}": v for k, v in self.bad.counts.items()}}


class HeadFollower:
    """When to query the trainer's head, from its announced status (pure: clock passed in).

    ``on_status`` records the trainer's latest head_version (ignored for another model: its heads
    would be refused); ``due`` says whether to ask now: ``grace_s`` after a version was first
    announced (the trainer puts each head as it announces it, so the put is usually on its way:
    a query then would bring the same head across the link a second time), then every
    ``requery_s`` while the applied version is still behind.
    """

    def __init__(self, core: OnboardDetector, requery_s: float, grace_s: float = 0.0):
        self.core, self.requery_s, self.grace_s = core, requery_s, grace_s
        self.announced = 0          # newest head_version the trainer's status announced
        self.announced_at = float("-inf")  # when it was first announced
        self.asked_for = 0          # the announced version the last query was sent for
        self.last_query = float("-inf")
        self.queries = 0

    def on_status(self, key: str, payload: bytes, now: float) -> None:
        try:
            st = decode(TrainerStatus, payload)
        except ProtocolError as e:
            self.core.bad.reject("trainer_status", key, e)
            return
        if st.model_id and st.model_id != self.core.model_id:
            return
        if st.head_version > self.announced:
            self.announced, self.announced_at = st.head_version, now

    @property
    def behind(self) -> bool:
        return self.announced > self.core.head_version

    def due(self, now: float) -> bool:
        if not self.behind:
            return False
        if self.announced > self.asked_for:
            return now - self.announced_at >= self.grace_s
        return now - self.last_query >= self.requery_s

    def asked(self, now: float) -> None:
        self.asked_for, self.last_query = max(self.asked_for, self.announced), now
        self.queries += 1


def core_from_config(cfg) -> OnboardDetector:
    from shared.paths import base_checkpoint

    model = load_checkpoint(base_checkpoint(cfg.detector.checkpoint), cfg.backbone.weights)
    return OnboardDetector(model, cfg.bus.robot_id, cfg.detector.score_thresh, cfg.detector.proposals)


def run(cfg, stop, core: OnboardDetector | None = None) -> int:
    robot, keys = cfg.bus.robot_id, Keys(cfg.bus.prefix)
    core = core or core_from_config(cfg)
    frames, heads, trainer_up, trainer_status = LatestSlot(), Mailbox(100), Mailbox(100), LatestSlot()
    follower = HeadFollower(core, cfg.detector.head_requery_s, cfg.detector.head_put_grace_s)

    query_errors = [0]  # error replies to head queries (counted; a later query or put brings the head)
    reply_bytes = [0]   # payload bytes of the heads that came as query replies (the link's budget)

    def on_reply(reply: zenoh.Reply) -> None:  # copy and return
        if reply.ok is not None:
            payload = reply.ok.payload.to_bytes()
            reply_bytes[0] += len(payload)
            heads.offer(str(reply.ok.key_expr), payload)
        else:
            query_errors[0] += 1

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            trainer_up.offer(str(sample.key_expr), b"")

    meter = RateMeter()
    for opened in service_sessions(cfg, "detector", log, stop):  # a new session only if the guard asks
        session = opened.session
        subs = [subscribe(session, keys.frame(robot), frames), subscribe(session, keys.head(), heads),
                subscribe(session, keys.trainer_status(), trainer_status),
                session.liveliness().declare_subscriber(keys.alive("base", "trainer"), on_token, history=True)]
        pub = declare_publisher(session, keys.detections(robot), "status")
        token = opened.declare_token()  # after its other declarations; the link guard then checks that the base router holds it
        status = StatusReporter(session, keys, robot, "detector", cfg.runtime.status_period_s)
        timeout = cfg.detector.head_query_timeout_s
        session.get(keys.head(), on_reply, timeout=timeout)
        follower.asked(time.monotonic())
        log.info("model %s; frames of %s; head from %s", core.model_id, keys.frame(robot), keys.head())
        while not stop.is_set() and not opened.lost:
            now = time.monotonic()
            st = trainer_status.take()
            if st is not None:
                follower.on_status(*st, now)
            for key, payload in heads.drain():  # between frames: a frame never sees half a head
                core.on_head(key, payload)      # (before `due`: a put that has arrived needs no query)
            reappeared, due = bool(trainer_up.drain()), follower.due(now)
            if reappeared or due:  # the trainer (re)appeared or announces a newer head: pull its latest
                if reappeared:
                    log.info("trainer token seen: querying its head (applied v%d)", core.head_version)
                elif follower.announced > follower.asked_for:
                    log.info("trainer announces head v%d (applied v%d): querying it", follower.announced,
                             core.head_version)
                session.get(keys.head(), on_reply, timeout=timeout)  # returns at once; replies go to `heads`
                follower.asked(now)
            item = frames.take(timeout=0.05)
            if item is not None:
                det = core.on_frame(*item)
                if det is not None:
                    pub.put(det.encode())
                    meter.tick()
            status.maybe_publish(meter.rate(), {**core.counters(), "frames_skipped": frames.replaced,
                                                "head_announced": follower.announced, "head_queries": follower.queries,
                                                "head_query_errors": query_errors[0],
                                                "head_reply_bytes": reply_bytes[0]})
        if not opened.lost:   # a lost session is closed whole; undeclaring could wait on a dead link
            token.undeclare()
            pub.undeclare()
            for s in subs:
                s.undeclare()
    log.info("stopped at head version %d", core.head_version)
    return 0


def main(cfg) -> int:
    start_service("detector", cfg)
    return run(cfg, stop_event())
