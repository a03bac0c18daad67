"""``airint base inbox``: receive every robot's scenes, store them durably, then acknowledge.

A scene is acked on ``{p}/{robot}/scene-ack`` only after its JPEG and its row are on disk, so a
robot drops a scene from its outbox only when the base really has it; a re-sent scene (same
robot and seq) is stored once and acked again. The inbox also keeps the robots' latest Status
messages and their liveliness tokens in the database, where the UI reads them. A malformed
message on any key is logged, counted and dropped; it never stops the inbox.
"""
from __future__ import annotations

import logging
import sqlite3
import time

import zenoh

from shared.wire.bus import Mailbox, open_session, put, subscribe
from shared.wire.protocol import Keys, ProtocolError, Scene, SceneAck, Status, check_id, decode
from services.base.store import Store

try:  # the trainer's own status message (detector issue); without it, trainers publish a Status
    from shared.wire.protocol import TrainerStatus
except ImportError:  # pragma: no cover
    TrainerStatus = None
from services.runtime import Rejections, start_service, stop_event

log = logging.getLogger("inbox")

# JPEG start-of-frame markers (baseline, progressive, lossless ...); C4, C8, CC are not frames.
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from a JPEG's frame header, or None if there is none to be found."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:                      # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
            continue
        if marker in (0xD9, 0xDA):              # end of image / start of scan before any frame
            return None
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if marker in _SOF_MARKERS:
            if i + 9 > len(data):
                return None
            height = int.from_bytes(data[i + 5:i + 7], "big")
            width = int.from_bytes(data[i + 7:i + 9], "big")
            return width, height
        i += 2 + length
    return None


def check_scene(key: str, scene: Scene, keys: Keys) -> None:
    """What ``decode`` cannot know: the key matches the message, the JPEG has the stated size."""
    where = keys.parse_scene(key)
    if where is None:
        raise ProtocolError(f"key: {key!r} is not {keys.prefix}/{{robot}}/scene/{{seq}}")
    if where != (scene.robot, scene.seq):
        raise ProtocolError(f"robot/seq: the key says {where[0]}/{where[1]}, the message {scene.robot}/{scene.seq}")
    size = jpeg_size(scene.jpeg)
    if size is None:
        raise ProtocolError("jpeg: no frame header (truncated or not a JPEG)")
    if size != (scene.width, scene.height):
        raise ProtocolError(f"width/height: the message says {scene.width}x{scene.height}, "
                            f"the JPEG is {size[0]}x{size[1]}")


class Inbox:
    """The inbox's logic, free of Zenoh: feed it samples, it says which acks to publish."""

    def __init__(self, store: Store, keys: Keys):
        self.store, self.keys = store, keys
        self.bad = Rejections(log)
        self.stored = self.duplicates = self.acks = self.store_errors = self.seq_conflicts = 0

    def on_scene(self, key: str, payload: bytes) -> SceneAck | None:
        """Store the scene; returns the ack to publish once it is durable (None: not stored)."""
        try:
            scene = decode(Scene, payload)
            check_scene(key, scene, self.keys)
        except ProtocolError as e:
            self.bad.reject("scene", key, e)
            return None
        try:
            scene_id, created = self.store.add_scene(scene)
        except (sqlite3.Error, OSError) as e:  # disk full, database locked too long: the robot re-sends
            self.store_errors += 1
            log.error("scene %s/%d not stored (%s); no ack, the robot will send it again", scene.robot, scene.seq, e)
            return None
        if created:
            self.stored += 1
            log.info("scene %s/%d stored as #%d (score %.3f)", scene.robot, scene.seq, scene_id, scene.score)
        else:
            self.duplicates += 1
            log.debug("scene %s/%d again (#%d): acked again", scene.robot, scene.seq, scene_id)
            stored = self.store.scene(scene_id)
            if stored is not None and stored.origin == "robot" and abs(stored.stamp - scene.stamp) > 1e-3:
                # Not a re-send: another scene under a used number. A fresh outbox numbers from the
                # clock in ms (services/robot/outbox.py), so only a robot whose clock went back gets here.
                try:
                    kept = self.store.keep_conflict(scene.robot, scene.seq, scene.stamp, payload)
                except OSError as e:
                    self.store_errors += 1
                    log.error("scene %s/%d (another scene under a used number) not kept (%s); no ack",
                              scene.robot, scene.seq, e)
                    return None
                self.seq_conflicts += 1
                log.error("scene %s/%d: the robot re-used this number for another scene (taken %.3f, the stored "
                          "one %.3f): its data dir was lost and its clock is behind; kept aside in %s, not queued",
                          scene.robot, scene.seq, scene.stamp, stored.stamp, kept)
        self.acks += 1
        return SceneAck(scene.robot, scene.seq)

    def on_status(self, key: str, payload: bytes) -> bool:
        try:
            status = decode(Status, payload)
            key_robot = key.split("/")[-2] if key.count("/") >= 1 else ""
            if key_robot != status.robot:
                raise ProtocolError(f"robot: the key says {key_robot!r}, the message {status.robot!r}")
        except ProtocolError as e:
            self.bad.reject("status", key, e)
            return False
        try:
            self.store.record_status(status.robot, status.service, status.stamp, status.fps, status.counters)
        except sqlite3.Error as e:
            self.store_errors += 1
            log.error("status of %s/%s not stored: %s", status.robot, status.service, e)
            return False
        return True

    def on_trainer_status(self, key: str, payload: bytes) -> bool:
        """The trainer's progress, kept like a Status of service "trainer" of robot "base"."""
        try:
            ts = decode(TrainerStatus, payload)
        except ProtocolError as e:
            self.bad.reject("trainer_status", key, e)
            return False
        counters = {k: v for k, v in ts.to_wire().items() if k not in ("v", "type", "stamp")}
        try:
            self.store.record_status("base", "trainer", ts.stamp, ts.it_per_s, counters)
        except sqlite3.Error as e:
            self.store_errors += 1
            log.error("trainer status not stored: %s", e)
            return False
        return True

    def on_alive(self, key: str, alive: bool) -> bool:
        where = self.keys.parse_alive(key)
        try:
            if where is None:
                raise ProtocolError(f"key: {key!r} is not {self.keys.alive('{robot}', '{service}')}")
            check_id("robot", where[0])
            check_id("service", where[1])
        except ProtocolError as e:
            self.bad.reject("liveliness", key, e)
            return False
        try:
            self.store.set_alive(where[0], where[1], alive)
        except sqlite3.Error as e:
            self.store_errors += 1
            log.error("liveliness of %s not stored: %s", key, e)
            return False
        log.info("%s/%s %s", where[0], where[1], "alive" if alive else "gone")
        return True

    def counters(self) -> dict:
        return {"scenes_stored": self.stored, "scenes_again": self.duplicates, "acks": self.acks,
                "store_errors": self.store_errors, "seq_conflicts": self.seq_conflicts, "bad_messages": self.bad.total,
                **{f"bad_{k}": v for k, v in self.bad.counts.items()}}


def run(cfg, stop) -> int:
    """The inbox until ``stop`` is set (tests pass their own event; ``main`` a signal one)."""
    keys, base = Keys(cfg.bus.prefix), cfg.base
    store = Store(base.data_dir)
    store.forget_liveliness()
    inbox = Inbox(store, keys)
    scenes, statuses, tokens = Mailbox(base.scene_queue), Mailbox(), Mailbox()

    def on_token(sample: zenoh.Sample) -> None:  # copy and return: never block a zenoh callback
        tokens.offer(str(sample.key_expr), b"+" if sample.kind == zenoh.SampleKind.PUT else b"-")

    started, last_beat = time.time(), 0.0
    try:
        with open_session(cfg.zenoh) as session:
            subs = [subscribe(session, keys.scenes("*"), scenes),
                    subscribe(session, keys.status("*"), statuses),
                    session.liveliness().declare_subscriber(keys.alive_all(), on_token, history=True)]
            if TrainerStatus is not None:
                subs.append(subscribe(session, keys.trainer_status(), statuses))
            token = session.liveliness().declare_token(keys.alive("base", "inbox"))
            log.info("storing scenes of %s in %s", keys.scenes("*"), store.root)
            while not stop.is_set():
                scenes.wait(0.1)
                arrived = scenes.drain()
                for key, payload in arrived:
                    ack = inbox.on_scene(key, payload)
                    if ack is not None:
                        put(session, keys.scene_ack(ack.robot), ack.encode(), "control")
                for key, payload in statuses.drain():
                    if TrainerStatus is not None and key == keys.trainer_status():
                        inbox.on_trainer_status(key, payload)
                    else:
                        inbox.on_status(key, payload)
                for key, sign in tokens.drain():
                    inbox.on_alive(key, sign == b"+")
                if arrived or time.monotonic() - last_beat >= 1.0:  # the UI's counts follow the scenes
                    last_beat = time.monotonic()
                    try:
                        store.heartbeat("inbox", {**inbox.counters(), "scenes_overflowed": scenes.overflowed}, started)
                    except sqlite3.Error as e:
                        log.warning("heartbeat not written: %s", e)
            token.undeclare()
            for s in subs:
                s.undeclare()
    finally:
        store.close()
    log.info("stopped: %s", inbox.counters())
    return 0


def main(cfg) -> int:
    start_service("inbox", cfg, uses_torch=False)
    return run(cfg, stop_event())
