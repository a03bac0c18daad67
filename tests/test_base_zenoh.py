"""The base over real Zenoh on loopback: a router, the inbox in a thread, the UI app with a real
session, and a robot-side test session that publishes scenes and listens for acks and feedback."""
from __future__ import annotations

import sqlite3
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh
from fastapi.testclient import TestClient

from shared.wire import protocol
from shared.wire.bus import Mailbox, open_session, put, subscribe, wait_until
from shared.wire.protocol import Annotation, Feedback, FeedbackAck, Keys, SceneAck, Status, decode
from services.annotator_ui.app import create_app
from services.annotator_ui.publisher import FeedbackSync, Redelivery, ZenohPublisher
from services.annotator_ui.routers import LiveSettings
from services.base import inbox
from services.base.store import Store
from tests.badinput import OVERSIZED, bad_payloads
from tests.basestation import base_cfg, make_scene

pytestmark = pytest.mark.zenoh
KEYS = Keys("airint")
ROBOT = "robot1"


class Base:
    """Inbox thread + UI app (TestClient, real ZenohPublisher) + a robot-side session."""

    def __init__(self, endpoint: str, tmp_path):
        self.cfg = base_cfg(tmp_path, endpoint)
        self.db_path = tmp_path / "base" / "base.sqlite"
        self.stop = threading.Event()
        self.inbox = threading.Thread(target=inbox.run, args=(self.cfg, self.stop), daemon=True)
        self.inbox.start()
        self.robot = open_session(self.cfg.zenoh)
        self.acks, self.feedback, self.annotations = [], Mailbox(), Mailbox()
        self.subs = [self.robot.declare_subscriber(KEYS.scene_ack(ROBOT), self._on_ack),
                     subscribe(self.robot, KEYS.feedback(ROBOT), self.feedback),
                     subscribe(self.robot, KEYS.annotation(), self.annotations)]
        self.tokens: set[str] = set()
        self.subs.append(self.robot.liveliness().declare_subscriber(KEYS.alive_all(), self._on_token, history=True))
        assert wait_until(lambda: KEYS.alive("base", "inbox") in self.tokens, 10), "inbox did not come up"
        self.store = Store(self.cfg.base.data_dir)
        self.ui_session = open_session(self.cfg.zenoh)
        self.publisher = ZenohPublisher(self.ui_session, KEYS)
        self.client = TestClient(create_app(self.store, self.publisher, LiveSettings(poll_s=0.05)))
        assert wait_until(self.publisher.connected, 5)

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        (self.tokens.add if sample.kind == zenoh.SampleKind.PUT else self.tokens.discard)(key)

    def _on_ack(self, sample: zenoh.Sample) -> None:
        # Test probe (not a service): at the moment the ack arrives, is the scene on disk already?
        ack = decode(SceneAck, sample.payload.to_bytes())
        db = sqlite3.connect(self.db_path)
        try:
            row = db.execute("SELECT image FROM scenes WHERE robot = ? AND seq = ?", (ack.robot, ack.seq)).fetchone()
        finally:
            db.close()
        self.acks.append((ack.seq, row is not None))

    def send(self, scene) -> None:
        put(self.robot, KEYS.scene(scene.robot, scene.seq), scene.encode(), "scene")

    def inbox_counters(self) -> dict:
        for s in self.store.robot_state()["services"]:
            if s["name"] == "inbox":
                return s["counters"]
        return {}

    def close(self) -> None:
        self.stop.set()
        self.inbox.join(15)
        for s in self.subs:
            s.undeclare()
        self.client.close()
        self.ui_session.close()
        self.robot.close()
        self.store.close()
        assert not self.inbox.is_alive()


@pytest.fixture
def base(zenoh_router, tmp_path):
    b = Base(zenoh_router, tmp_path)
    yield b
    b.close()


def test_scenes_are_stored_then_acked_and_listed(base, monkeypatch):
    from services.base import store as store_module

    write = store_module.write_file_durably

    def slow_write(path, data):  # a slow disk: an ack sent before the commit could not hide
        time.sleep(0.2)
        write(path, data)

    monkeypatch.setattr(store_module, "write_file_durably", slow_write)
    for seq, score in ((1, 0.3), (2, 0.9), (3, 0.5)):
        base.send(make_scene(ROBOT, seq, score=score))
    assert wait_until(lambda: len(base.acks) >= 3, 10), base.acks
    assert sorted(base.acks) == [(1, True), (2, True), (3, True)]     # every ack came after the commit
    page = base.client.get("/api/scenes").json()
    assert [s["seq"] for s in page["scenes"]] == [2, 3, 1]
    base.send(make_scene(ROBOT, 1, score=0.3))                          # the robot re-sends (ack lost)
    assert wait_until(lambda: len(base.acks) >= 4, 10)
    assert base.acks[-1] == (1, True)
    assert base.client.get("/api/scenes?status=all").json()["total"] == 3
    assert [s["copies"] for s in base.client.get("/api/scenes?status=all").json()["scenes"] if s["seq"] == 1] == [2]


def test_verdicts_reach_the_robot_and_the_trainer(base):
    base.send(make_scene(ROBOT, 1, score=0.9))
    base.send(make_scene(ROBOT, 2, score=0.1))
    assert wait_until(lambda: len(base.acks) >= 2, 10)
    ids = {s["seq"]: s["id"] for s in base.client.get("/api/scenes").json()["scenes"]}

    v = base.client.post(f"/api/scenes/{ids[1]}/verdict", json={"verdict": "uninteresting"}).json()
    assert v["published"]
    assert base.feedback.wait(5)
    [(key, payload)] = base.feedback.drain()
    assert key == KEYS.feedback(ROBOT)
    assert decode(Feedback, payload) == Feedback(ROBOT, 1, "uninteresting", v["id"], 1, 0, base.store.feedback_epoch)

    boxes = [{"box": [10, 20, 100, 120], "label": "starfish"}]
    a = base.client.post(f"/api/scenes/{ids[2]}/verdict", json={"verdict": "interesting", "boxes": boxes}).json()
    assert a["published"]
    assert base.annotations.wait(5)
    [(key, payload)] = base.annotations.drain()
    msg = decode(Annotation, payload)
    assert key == "airint/base/annotation"
    assert (msg.id, msg.robot, msg.seq, msg.image, msg.width, msg.height) == (
        a["id"], ROBOT, 2, "images/robot1/0000000002.jpg", 320, 240)
    assert [(b["box"], b["label"]) for b in msg.boxes] == [([10.0, 20.0, 100.0, 120.0], "starfish")]


def test_robot_status_and_liveliness_reach_the_status_panel(base):
    token = base.robot.liveliness().declare_token(KEYS.alive(ROBOT, "filter"))
    try:
        put(base.robot, KEYS.status(ROBOT), Status(ROBOT, "filter", time.time(), 4.0,
                                                   {"outbox_count": 5, "head_version": 2}).encode(), "status")

        def robot_row():
            robots = base.client.get("/api/status").json()["robots"]
            return robots[0] if robots and robots[0]["online"] and robots[0]["outbox"] == 5 else None

        assert wait_until(lambda: robot_row() is not None, 10)
        r = robot_row()
        assert (r["robot"], r["link"], r["model_version"], r["services"]) == (
            ROBOT, "up", 2, [{"name": "filter", "alive": True}])
        st = base.client.get("/api/status").json()
        assert st["inbox"]["up"] and st["bus_connected"] and st["trainer"] is None
    finally:
        token.undeclare()
    assert wait_until(lambda: not base.client.get("/api/status").json()["robots"][0]["online"], 10)


def test_malformed_messages_on_every_key_are_survived(base):
    """Every kind of bad payload on the scene, status and trainer-status keys: each counted once, the
    inbox lives, nothing half is stored, and a good scene afterwards is stored and acked."""
    bad_token = base.robot.liveliness().declare_token("airint/alive/not-a-service-key")
    scene_key_bad = {"incomplete": msgpack.packb({"v": 1, "type": "scene", "robot": ROBOT}),
                     **bad_payloads(make_scene(ROBOT, 1).encode())}
    status_bad = bad_payloads(Status(ROBOT, "filter", time.time(), 1.0, {"sent": 1}).encode())
    trainer_bad = bad_payloads(protocol.TrainerStatus(time.time(), "idle").encode())
    for payload in scene_key_bad.values():
        put(base.robot, KEYS.scene(ROBOT, 1), payload, "scene")
    # The status keys' QoS is DROP: zenoh may drop such a put while its priority's queue is full, and
    # a 9 MiB put fills it for a while. Put back to back, the small bad statuses behind it were lost
    # under load (2026-12-20: reproduced 1 run in 8 beside two busy cores: bad_status 5 of 6, no
    # bad_trainer_status at all, the scenes all there). So each key's small bad payloads go first and
    # are counted, then its 9 MiB one goes reliably (BLOCK, the same priority) and is counted.
    counted = {}
    for key, name, bad in ((KEYS.status(ROBOT), "bad_status", status_bad),
                           (KEYS.trainer_status(), "bad_trainer_status", trainer_bad)):
        small = [b for b in bad.values() if b is not OVERSIZED]
        assert len(small) == len(bad) - 1
        for payload in small:
            put(base.robot, key, payload, "status")
        counted[name] = len(small)
        assert wait_until(lambda: base.inbox_counters().get(name) == counted[name], 10), (name, base.inbox_counters())
        base.robot.put(key, OVERSIZED, priority=zenoh.Priority.DATA, congestion_control=zenoh.CongestionControl.BLOCK)
        counted[name] += 1
        assert wait_until(lambda: base.inbox_counters().get(name) == counted[name], 10), (name, base.inbox_counters())
    put(base.robot, "airint/robot1/scene/not-a-number", make_scene(ROBOT, 1).encode(), "scene")
    put(base.robot, KEYS.scene(ROBOT, 99), make_scene(ROBOT, 1).encode(), "scene")   # key and message disagree
    base.send(make_scene(ROBOT, 7))                                                     # and then a good one
    assert wait_until(lambda: (7, True) in base.acks, 10), base.acks
    assert base.acks == [(7, True)]
    expected = {"bad_scene": len(scene_key_bad) + 2, "bad_status": len(status_bad),
                "bad_trainer_status": len(trainer_bad), "bad_liveliness": 1}
    assert wait_until(lambda: all(base.inbox_counters().get(k) == v for k, v in expected.items()), 10), \
        ({k: base.inbox_counters().get(k) for k in (*expected, "scenes_overflowed")}, expected)
    assert base.inbox.is_alive()
    assert [s["seq"] for s in base.client.get("/api/scenes").json()["scenes"]] == [7]
    assert not list(Path(base.cfg.base.data_dir).rglob("*.tmp"))    # nothing half-written
    bad_token.undeclare()


def test_stored_feedback_is_sent_again_when_the_robot_appears(base):
    base.send(make_scene(ROBOT, 1))
    assert wait_until(lambda: base.acks, 10)
    scene_id = base.client.get("/api/scenes").json()["scenes"][0]["id"]
    v = base.client.post(f"/api/scenes/{scene_id}/verdict", json={"verdict": "uninteresting"}).json()
    assert base.feedback.wait(5)
    base.feedback.drain()
    redelivery = Redelivery(base.ui_session, KEYS, base.store, base.publisher, feedback_limit=10)
    bad_tokens = [base.robot.liveliness().declare_token(k) for k in ("airint/alive/not-a-service-key",
                                                                       "airint/alive/a/b/c")]
    try:
        assert wait_until(lambda: redelivery.bad.counts.get("liveliness") == 2, 5)   # counted, nothing sent
        assert base.feedback.drain() == []
        token = base.robot.liveliness().declare_token(KEYS.alive(ROBOT, "filter"))   # the robot comes back
        assert base.feedback.wait(5)
        assert [decode(Feedback, p).id for _, p in base.feedback.drain()] == [v["id"]]
        assert redelivery._thread.is_alive()
        token.undeclare()
    finally:
        for t in bad_tokens:
            t.undeclare()
        redelivery.close()


def test_unacked_feedback_is_resent_oldest_first_until_acked(base):
    for seq in (1, 2, 3):
        base.send(make_scene(ROBOT, seq))
    assert wait_until(lambda: len(base.acks) >= 3, 10)
    ids = {s["seq"]: s["id"] for s in base.client.get("/api/scenes").json()["scenes"]}
    sync = FeedbackSync(base.ui_session, KEYS, base.store, base.publisher, period=0.3, limit=10)
    try:
        for seq in (1, 2, 3):
            base.client.post(f"/api/scenes/{ids[seq]}/verdict", json={"verdict": "uninteresting", "id": f"v{seq}"})
        got: list[Feedback] = []

        def collect(n: int) -> bool:
            got.extend(decode(Feedback, p) for _, p in base.feedback.drain())
            return len(got) >= n

        assert wait_until(lambda: collect(0) and all([f.fseq for f in got].count(n) >= 2 for n in (1, 2, 3)), 10)
        assert {f.id: f.fseq for f in got} == {"v1": 1, "v2": 2, "v3": 3}   # live, then re-sent until acked
        epoch = base.store.feedback_epoch
        garbage = list(bad_payloads(FeedbackAck(ROBOT, 2, epoch).encode()).values())
        for g in garbage:
            put(base.robot, KEYS.feedback_ack(ROBOT), g, "control")
        put(base.robot, KEYS.feedback_ack(ROBOT), FeedbackAck(ROBOT, 3, "another-log").encode(), "control")
        put(base.robot, KEYS.feedback_ack(ROBOT), FeedbackAck(ROBOT, 2, epoch).encode(), "control")
        assert wait_until(lambda: base.store.feedback_acked(ROBOT) == 2, 10), sync.counters()
        assert wait_until(lambda: sync.bad.counts.get("feedback_ack") == len(garbage), 5), sync.counters()
        assert sync.stale_acks == 1 and base.store.feedback_acked(ROBOT) == 2   # another log's ack changes nothing
        time.sleep(0.5)
        base.feedback.drain()
        got.clear()
        assert wait_until(lambda: collect(2), 5)
        assert {f.fseq for f in got} == {3} and all(f.acked == 2 for f in got)   # only what is above the ack
        put(base.robot, KEYS.feedback_ack(ROBOT), FeedbackAck(ROBOT, 3, epoch).encode(), "control")
        assert wait_until(lambda: base.store.feedback_acked(ROBOT) == 3, 10)
        time.sleep(0.5)
        base.feedback.drain()
        time.sleep(1.0)
        assert base.feedback.drain() == []                           # all acked: the re-sends stopped
        assert sync._thread.is_alive()
    finally:
        sync.close()
