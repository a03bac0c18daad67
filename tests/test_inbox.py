"""The base inbox without Zenoh: validation, durable storage before the ack, re-sends, robot state.

Also the store's queue order and the pure status-panel rules the UI shows.
"""
from __future__ import annotations

import sqlite3
import time

import msgpack
import pytest

from shared.wire.protocol import Keys, Scene, SceneAck, Status, decode
from services.annotator_ui.models import build_status, link_state
from services.base.inbox import Inbox, check_scene, jpeg_size
from services.base.store import LabeledBox, Store
from tests.basestation import make_jpeg, make_scene

KEYS = Keys("airint")


@pytest.fixture
def store(tmp_path):
    s = Store(tmp_path / "base")
    yield s
    s.close()


def scene_key(robot: str, seq: int) -> str:
    return KEYS.scene(robot, seq)


# ---------------------------------------------------------------------------------------------
# Pure checks
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("size", [(320, 240), (17, 5), (1280, 720)])
def test_jpeg_size_reads_the_frame_header(size):
    assert jpeg_size(make_jpeg(*size)) == size


@pytest.mark.parametrize("data", [b"", b"\xff\xd8", b"\xff\xd8\xff\xd9", b"GIF89a....", b"\xff\xd8\x00\x00garbage"])
def test_jpeg_size_of_garbage_is_none(data):
    assert jpeg_size(data) is None


def test_check_scene_rejects_a_key_that_disagrees_with_the_message():
    scene = make_scene("robot1", 5)
    check_scene(scene_key("robot1", 5), scene, KEYS)
    with pytest.raises(ValueError, match="robot/seq: the key says robot1/6"):
        check_scene(scene_key("robot1", 6), scene, KEYS)
    with pytest.raises(ValueError, match="robot/seq: the key says robot2/5"):
        check_scene(scene_key("robot2", 5), scene, KEYS)
    with pytest.raises(ValueError, match="key: "):
        check_scene("airint/robot1/scene/x", scene, KEYS)


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------
def test_a_scene_is_stored_with_its_jpeg_before_the_ack(store):
    inbox = Inbox(store, KEYS)
    scene = make_scene("robot1", 7, score=0.8, boxes=[{"box": [1, 2, 30, 40], "label": "fish", "score": 0.9}])
    ack = inbox.on_scene(scene_key("robot1", 7), scene.encode())
    assert ack == SceneAck("robot1", 7)
    # the ack is returned only after the commit: another connection sees the row and the file
    other = sqlite3.connect(store.path)
    row = other.execute("SELECT robot, seq, score, width, height, image, status FROM scenes").fetchone()
    other.close()
    assert row == ("robot1", 7, 0.8, 320, 240, "images/robot1/0000000007.jpg", "pending")
    assert (store.root / row[5]).read_bytes() == scene.jpeg
    stored = store.scenes("pending")[1][0]
    assert stored.boxes == [{"box": [1.0, 2.0, 30.0, 40.0], "label": "fish", "score": 0.9}]
    assert stored.frame_seq == 70


def test_a_resent_scene_is_stored_once_and_acked_again(store):
    inbox = Inbox(store, KEYS)
    payload = make_scene("robot1", 3).encode()
    acks = [inbox.on_scene(scene_key("robot1", 3), payload) for _ in range(3)]
    assert acks == [SceneAck("robot1", 3)] * 3
    total, scenes = store.scenes("all")
    assert total == 1 and scenes[0].copies == 3
    assert inbox.counters()["scenes_stored"] == 1 and inbox.counters()["scenes_again"] == 2
    assert len(list((store.root / "images" / "robot1").iterdir())) == 1


def test_another_scene_under_a_used_number_is_counted_not_taken_for_a_resend(store):
    inbox = Inbox(store, KEYS)
    inbox.on_scene(scene_key("robot1", 5), make_scene("robot1", 5, stamp=1000.0).encode())
    inbox.on_scene(scene_key("robot1", 5), make_scene("robot1", 5, stamp=1000.0).encode())   # a re-send
    assert inbox.counters()["seq_conflicts"] == 0
    other = make_scene("robot1", 5, stamp=2000.0).encode()                                   # a wiped robot
    assert inbox.on_scene(scene_key("robot1", 5), other) == SceneAck("robot1", 5)
    assert inbox.counters()["seq_conflicts"] == 1
    # nothing is lost: the other scene is kept aside as received (once, however often it is re-sent)
    assert inbox.on_scene(scene_key("robot1", 5), other) == SceneAck("robot1", 5)
    kept = list((store.root / "conflicts" / "robot1").iterdir())
    assert [p.read_bytes() for p in kept] == [other]
    assert decode(Scene, kept[0].read_bytes()).stamp == 2000.0
    assert store.scenes("all")[0] == 1 and store.scene(store.scenes("all")[1][0].id).stamp == 1000.0


def test_same_seq_of_two_robots_are_two_scenes(store):
    inbox = Inbox(store, KEYS)
    inbox.on_scene(scene_key("robot1", 1), make_scene("robot1", 1).encode())
    inbox.on_scene(scene_key("robot2", 1), make_scene("robot2", 1).encode())
    assert store.scenes("all")[0] == 2


@pytest.mark.parametrize("payload, why", [
    (b"", "not a msgpack"),
    (msgpack.packb([1, 2, 3]), "expected a msgpack map"),
    (msgpack.packb({"v": 99, "type": "scene"}), "schema version"),
    (msgpack.packb({"v": 1, "type": "status"}), "type"),
    (msgpack.packb({"v": 1, "type": "scene", "robot": "robot1", "seq": 1}), "required field missing"),
])
def test_malformed_scenes_are_counted_not_stored(store, payload, why, caplog):
    inbox = Inbox(store, KEYS)
    assert inbox.on_scene(scene_key("robot1", 1), payload) is None
    assert inbox.counters()["bad_scene"] == 1
    assert why in caplog.text
    assert store.scenes("all")[0] == 0
    # and the next good one is stored
    assert inbox.on_scene(scene_key("robot1", 2), make_scene("robot1", 2).encode()) is not None


def test_a_scene_whose_jpeg_has_another_size_is_rejected(store):
    inbox = Inbox(store, KEYS)
    good = make_scene("robot1", 1)
    lying = type(good)(**{**good.__dict__, "width": 640, "height": 480})
    assert inbox.on_scene(scene_key("robot1", 1), lying.encode()) is None
    assert "bad_scene" in inbox.counters()


def test_a_storage_failure_is_not_acked(store, monkeypatch):
    inbox = Inbox(store, KEYS)

    def disk_full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("services.base.store.write_file_durably", disk_full)
    assert inbox.on_scene(scene_key("robot1", 1), make_scene("robot1", 1).encode()) is None
    assert inbox.counters()["store_errors"] == 1 and store.scenes("all")[0] == 0
    monkeypatch.undo()
    assert inbox.on_scene(scene_key("robot1", 1), make_scene("robot1", 1).encode()) == SceneAck("robot1", 1)


def test_pending_queue_is_by_score_then_oldest_first_per_robot_and_merged(store):
    t = 1000.0
    for robot, seq, score, stamp in [("r1", 1, 0.5, t + 1), ("r2", 1, 0.9, t + 2), ("r1", 2, 0.5, t),
                                     ("r2", 2, 0.1, t), ("r1", 3, 0.7, t + 5)]:
        store.add_scene(make_scene(robot, seq, score=score, stamp=stamp))
    merged = [(s.robot, s.seq) for s in store.scenes("pending")[1]]
    assert merged == [("r2", 1), ("r1", 3), ("r1", 2), ("r1", 1), ("r2", 2)]
    assert [(s.robot, s.seq) for s in store.scenes("pending", robot="r1")[1]] == [("r1", 3), ("r1", 2), ("r1", 1)]
    first = store.scenes("pending")[1][0]
    store.decide(first.id, "uninteresting")
    assert [(s.robot, s.seq) for s in store.scenes("pending")[1]][0] == ("r1", 3)
    assert store.pending_counts() == {"r1": 3, "r2": 1}


def test_everything_survives_a_restart_of_the_inbox(tmp_path):
    store = Store(tmp_path / "base")
    inbox = Inbox(store, KEYS)
    for seq in range(3):
        inbox.on_scene(scene_key("robot1", seq), make_scene("robot1", seq, score=seq / 10).encode())
    first = store.scenes("all")[1][-1]
    store.decide(first.id, "interesting", [LabeledBox((1, 1, 9, 9), "crab")])
    store.close()

    store = Store(tmp_path / "base")   # a new process on the same data directory
    inbox = Inbox(store, KEYS)
    assert inbox.on_scene(scene_key("robot1", 2), make_scene("robot1", 2).encode()) == SceneAck("robot1", 2)
    assert store.scenes("all")[0] == 3
    assert [s.seq for s in store.scenes("pending")[1]] == [2, 1]
    assert [a.boxes for a in store.annotations()] == [[LabeledBox((1.0, 1.0, 9.0, 9.0), "crab")]]
    store.close()


# ---------------------------------------------------------------------------------------------
# Status and liveliness
# ---------------------------------------------------------------------------------------------
def test_status_and_liveliness_are_kept_per_robot_and_service(store):
    inbox = Inbox(store, KEYS)
    st = Status("robot1", "filter", time.time(), 4.5, {"outbox_count": 3, "head_version": 2})
    assert inbox.on_status(KEYS.status("robot1"), st.encode())
    newer = Status("robot1", "filter", time.time(), 5.0, {"outbox_count": 1})
    assert inbox.on_status(KEYS.status("robot1"), newer.encode())
    assert inbox.on_alive(KEYS.alive("robot1", "filter"), True)
    assert inbox.on_alive(KEYS.alive("robot1", "camera"), True)
    assert inbox.on_alive(KEYS.alive("robot1", "camera"), False)
    state = store.robot_state()
    assert [(r["service"], r["fps"], r["counters"]) for r in state["status"]] == [
        ("filter", 5.0, {"outbox_count": 1.0})]
    assert {(r["service"], r["alive"]) for r in state["liveliness"]} == {("filter", 1), ("camera", 0)}
    store.forget_liveliness()
    assert {r["alive"] for r in store.robot_state()["liveliness"]} == {0}


def test_malformed_status_and_tokens_are_counted(store):
    inbox = Inbox(store, KEYS)
    assert not inbox.on_status(KEYS.status("robot1"), b"\x01\x02")
    other = Status("robot2", "filter", time.time(), 1.0, {}).encode()
    assert not inbox.on_status(KEYS.status("robot1"), other)          # key and message disagree
    assert not inbox.on_alive("airint/alive/robot1", True)             # not {robot}/{service}
    assert not inbox.on_alive("airint/alive/a/b/c", True)
    c = inbox.counters()
    assert c["bad_status"] == 2 and c["bad_liveliness"] == 2 and c["bad_messages"] == 4
    assert store.robot_state()["status"] == [] and store.robot_state()["liveliness"] == []


def test_trainer_status_is_kept_as_the_trainer_service_of_the_base(store):
    from shared.wire import protocol

    if not hasattr(protocol, "TrainerStatus"):
        pytest.skip("protocol without TrainerStatus")
    inbox = Inbox(store, KEYS)
    ts = protocol.TrainerStatus(time.time(), "training", iteration=40, loss=0.25, head_version=3,
                                classes={"starfish": 2}, pool_images=5, it_per_s=12.0, annotations=2)
    assert inbox.on_trainer_status(KEYS.trainer_status(), ts.encode())
    assert not inbox.on_trainer_status(KEYS.trainer_status(), b"junk")
    row = store.robot_state()["status"][0]
    assert (row["robot"], row["service"], row["fps"]) == ("base", "trainer", 12.0)
    assert row["counters"]["state"] == "training" and row["counters"]["classes"] == {"starfish": 2}


@pytest.mark.parametrize("online, age, inbox_up, expected", [
    (True, 1.0, True, "up"), (True, 30.0, True, "silent"), (True, None, True, "silent"),
    (False, 2.0, True, "offline"), (False, None, True, "never seen"), (True, 1.0, False, "unknown"),
])
def test_link_state(online, age, inbox_up, expected):
    assert link_state(online, age, inbox_up, stale_after_s=5.0) == expected


def test_status_panel_from_the_store(store):
    now = time.time()
    store.heartbeat("inbox", {"scenes_stored": 2}, started=now - 10, now=now)
    store.add_scene(make_scene("robot1", 1), received=now - 1)
    store.record_status("robot1", "filter", now, 5.0, {"outbox_count": 4}, received=now - 1)
    store.record_status("robot1", "detector", now, 2.0, {"head_version": 3}, received=now - 1)
    store.set_alive("robot1", "filter", True)
    store.set_alive("robot2", "camera", False)
    store.set_alive("base", "ui", True)
    panel = build_status(store.robot_state(), now, bus_connected=True)
    r1, r2 = panel.robots
    assert (r1.robot, r1.online, r1.link, r1.pending, r1.outbox, r1.model_version) == ("robot1", True, "up", 1, 4, 3)
    assert r1.fps == {"detector": 2.0, "filter": 5.0}
    assert (r2.robot, r2.online, r2.link, r2.outbox, r2.model_version) == ("robot2", False, "never seen", None, None)
    assert panel.trainer is None and panel.inbox.up and panel.pending_total == 1
    assert [(s.name, s.alive) for s in panel.base_services] == [("ui", True)]
    # the inbox stopped beating: nobody knows what is online
    later = build_status(store.robot_state(), now + 60, bus_connected=False)
    assert not later.inbox.up and later.robots[0].link == "unknown" and not later.robots[0].online
    store.record_status("base", "trainer", now, 9.0, {"state": "training", "iteration": 7}, received=now)
    assert build_status(store.robot_state(), now, True).trainer.counters == {"state": "training", "iteration": 7}
    # N verdicts count as unacked until the robot's filter acknowledges them
    assert r1.verdicts_unacked == 0
    sid = store.scenes("pending", "robot1")[1][0].id
    store.decide(sid, "uninteresting", verdict_id="v1")
    assert build_status(store.robot_state(), now, True).robots[0].verdicts_unacked == 1
    store.ack_feedback("robot1", 1)
    assert build_status(store.robot_state(), now, True).robots[0].verdicts_unacked == 0
