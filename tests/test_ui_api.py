"""The UI's REST and WebSocket API through FastAPI's TestClient, with a recording publisher.

Every endpoint, every validation error (4xx naming the field, nothing written, nothing
published), idempotent verdicts, import/export, and persistence across a restart of the UI.
"""
from __future__ import annotations

import contextlib
import json
import sqlite3
import time

import anyio
import pytest
from fastapi.testclient import TestClient

from shared.data.datasets import FormatError, load_dataset
from shared.wire.protocol import Keys
from services.annotator_ui.app import create_app
from services.annotator_ui.publisher import redeliver
from services.annotator_ui.routers import LiveSettings
from services.base.inbox import Inbox
from services.base.store import IMPORT_ROBOT, Store
from tests.basestation import RecordingPublisher, make_jpeg, make_scene

KEYS = Keys("airint")
W, H = 320, 240


@pytest.fixture
def data_dir(tmp_path):
    return tmp_path / "base"


@pytest.fixture
def store(data_dir):
    s = Store(data_dir)
    yield s
    s.close()


@pytest.fixture
def publisher():
    return RecordingPublisher()


@pytest.fixture
def client(store, publisher):
    with TestClient(create_app(store, publisher, LiveSettings(poll_s=0.05, status_period_s=0.2))) as c:
        yield c


WS_RECEIVE_TIMEOUT_S = 10.0


@contextlib.contextmanager
def live_socket(client, path="/ws", timeout=WS_RECEIVE_TIMEOUT_S):
    """``client.websocket_connect(path)`` whose every receive fails after ``timeout`` seconds.

    Starlette's test session waits on its queue forever, so a push that never comes would hang
    the test until the suite's per-test timeout; this names the wait instead (TimeoutError).
    """
    with client.websocket_connect(path) as ws:
        queue = ws._send_rx  # starlette.testclient: the app's outgoing messages

        async def one():
            with anyio.fail_after(timeout):
                return await queue.receive()

        ws.receive = lambda: ws.portal.call(one)
        yield ws


def add_scenes(store, n=3, robot="robot1", start=1):
    inbox = Inbox(store, KEYS)
    for seq in range(start, start + n):
        assert inbox.on_scene(KEYS.scene(robot, seq), make_scene(robot, seq, score=seq / 10).encode())
    return {s.seq: s.id for s in store.scenes("all", robot=robot, limit=1000)[1]}


def counts(store) -> dict:
    db = sqlite3.connect(store.path)
    try:
        return {t: db.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]
                for t in ("scenes", "verdicts", "annotations", "boxes", "classes")}
    finally:
        db.close()


def box(x1, y1, x2, y2, label="starfish"):
    return {"box": [x1, y1, x2, y2], "label": label}


# ---------------------------------------------------------------------------------------------
# Page, docs
# ---------------------------------------------------------------------------------------------
def test_page_static_files_and_api_docs_are_served(client):
    page = client.get("/")
    assert page.status_code == 200 and "/static/app.js" in page.text and 'id="scene-img"' in page.text
    for name, kind in (("app.js", "javascript"), ("style.css", "css")):
        r = client.get(f"/static/{name}")
        assert r.status_code == 200 and kind in r.headers["content-type"]
    assert client.get("/docs").status_code == 200
    spec = client.get("/openapi.json").json()
    for path in ("/api/scenes", "/api/scenes/{scene_id}", "/api/scenes/{scene_id}/image",
                 "/api/scenes/{scene_id}/verdict", "/api/annotations", "/api/classes", "/api/export/coco",
                 "/api/import", "/api/status"):
        assert path in spec["paths"], path
    assert "multipart/form-data" in spec["paths"]["/api/import"]["post"]["description"]


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------
def test_list_scenes_by_status_robot_and_page(client, store):
    ids = add_scenes(store, 3)
    add_scenes(store, 1, robot="robot2", start=1)
    page = client.get("/api/scenes").json()
    assert page["total"] == 4 and [(s["robot"], s["seq"]) for s in page["scenes"]] == [
        ("robot1", 3), ("robot1", 2), ("robot1", 1), ("robot2", 1)]
    first = page["scenes"][0]
    assert first["image_url"] == f"/api/scenes/{ids[3]}/image" and first["status"] == "pending"
    assert (first["width"], first["height"], first["origin"], first["copies"]) == (W, H, "robot", 1)
    assert [s["seq"] for s in client.get("/api/scenes?robot=robot1&limit=2&offset=1").json()["scenes"]] == [2, 1]
    client.post(f"/api/scenes/{ids[1]}/verdict", json={"verdict": "uninteresting"})
    client.post(f"/api/scenes/{ids[2]}/verdict", json={"verdict": "interesting", "boxes": [box(1, 1, 5, 5)]})
    by = {st: [s["seq"] for s in client.get(f"/api/scenes?status={st}&robot=robot1").json()["scenes"]]
          for st in ("pending", "interesting", "uninteresting", "all")}
    assert by == {"pending": [3], "interesting": [2], "uninteresting": [1], "all": [3, 2, 1]}


@pytest.mark.parametrize("query, field", [("status=maybe", "status"), ("robot=a/b", "robot"),
                                          ("limit=0", "limit"), ("limit=5000", "limit"), ("offset=-1", "offset")])
def test_bad_scene_queries_name_the_parameter(client, query, field):
    r = client.get(f"/api/scenes?{query}")
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", field]


def test_one_scene_and_its_image(client, store):
    ids = add_scenes(store, 1)
    detail = client.get(f"/api/scenes/{ids[1]}").json()
    assert (detail["robot"], detail["seq"], detail["verdict_id"], detail["annotation"]) == ("robot1", 1, None, None)
    image = client.get(f"/api/scenes/{ids[1]}/image")
    assert image.status_code == 200 and image.headers["content-type"] == "image/jpeg"
    assert image.content == (store.root / detail["image"]).read_bytes()
    assert client.get("/api/scenes/999").status_code == 404
    assert client.get("/api/scenes/999/image").status_code == 404
    assert client.get("/api/scenes/abc").status_code == 422
    (store.root / detail["image"]).unlink()
    r = client.get(f"/api/scenes/{ids[1]}/image")
    assert r.status_code == 404 and "missing" in r.json()["detail"]


# ---------------------------------------------------------------------------------------------
# Verdicts
# ---------------------------------------------------------------------------------------------
def test_uninteresting_is_stored_then_sent_to_the_robot(client, store, publisher):
    ids = add_scenes(store, 2)
    r = client.post(f"/api/scenes/{ids[2]}/verdict", json={"verdict": "uninteresting"})
    assert r.status_code == 200
    v = r.json()
    assert (v["verdict"], v["repeated"], v["published"], v["annotation"]) == ("uninteresting", False, True, None)
    [fb] = publisher.feedback_sent
    assert (fb.robot, fb.seq, fb.verdict, fb.id) == ("robot1", 2, "uninteresting", v["id"])
    assert (fb.fseq, fb.acked, fb.epoch) == (1, 0, store.feedback_epoch)   # the robot's first verdict
    assert store.scene(ids[2]).status == "uninteresting"
    assert client.get(f"/api/scenes/{ids[2]}").json()["verdict_id"] == v["id"]
    assert [s["seq"] for s in client.get("/api/scenes").json()["scenes"]] == [1]
    assert publisher.annotations_sent == []


def test_a_repeated_verdict_returns_the_stored_one_and_never_duplicates(client, store, publisher):
    ids = add_scenes(store, 3)
    first = client.post(f"/api/scenes/{ids[1]}/verdict", json={"verdict": "uninteresting"}).json()
    again = client.post(f"/api/scenes/{ids[1]}/verdict", json={"verdict": "uninteresting"}).json()
    assert again == {**first, "repeated": True}
    with_id = client.post(f"/api/scenes/{ids[1]}/verdict", json={"verdict": "uninteresting", "id": first["id"]}).json()
    assert with_id["id"] == first["id"] and with_id["repeated"]
    assert [f.id for f in publisher.feedback_sent] == [first["id"]] * 3   # same id again: receivers dedupe

    body = {"verdict": "interesting", "boxes": [box(10, 20, 30, 40)], "id": "browser-attempt-1"}
    a1 = client.post(f"/api/scenes/{ids[2]}/verdict", json=body).json()
    a2 = client.post(f"/api/scenes/{ids[2]}/verdict", json=body).json()
    a3 = client.post(f"/api/scenes/{ids[2]}/verdict", json={**body, "id": None}).json()  # same boxes, no id
    assert a1["id"] == a2["id"] == a3["id"] == "browser-attempt-1" and a2["repeated"] and a3["repeated"]
    assert [a.id for a in publisher.annotations_sent] == ["browser-attempt-1"] * 3
    assert counts(store) == {"scenes": 3, "verdicts": 2, "annotations": 1, "boxes": 1, "classes": 1}

    conflicts = [(ids[1], {"verdict": "interesting", "boxes": [box(1, 1, 5, 5)]}),
                 (ids[2], {"verdict": "uninteresting"}),
                 (ids[2], {"verdict": "interesting", "boxes": [box(1, 1, 5, 5)]}),
                 (ids[3], {"verdict": "uninteresting", "id": "browser-attempt-1"})]   # an id of another scene
    for scene_id, b in conflicts:
        r = client.post(f"/api/scenes/{scene_id}/verdict", json=b)
        assert r.status_code == 409, b
        assert "verdict" in r.json()["detail"]
    assert counts(store) == {"scenes": 3, "verdicts": 2, "annotations": 1, "boxes": 1, "classes": 1}


def test_interesting_stores_boxes_in_pixels_and_sends_the_annotation(client, store, publisher):
    ids = add_scenes(store, 2)
    boxes = [box(10.5, 20, 110, 90.25, "starfish"), box(200, 100, 320, 240, "shark")]
    r = client.post(f"/api/scenes/{ids[1]}/verdict", json={"verdict": "interesting", "boxes": boxes})
    assert r.status_code == 200
    ann = r.json()["annotation"]
    assert ann["boxes"] == [{"box": [10.5, 20.0, 110.0, 90.25], "label": "starfish"},
                            {"box": [200.0, 100.0, 320.0, 240.0], "label": "shark"}]
    assert (ann["robot"], ann["seq"], ann["width"], ann["height"]) == ("robot1", 1, W, H)
    [msg] = publisher.annotations_sent
    assert (msg.id, msg.robot, msg.seq, msg.image, msg.width, msg.height) == (
        ann["id"], "robot1", 1, "images/robot1/0000000001.jpg", W, H)
    assert (store.root / msg.image).is_file()          # the trainer finds the image under the data dir
    assert [(b["box"], b["label"]) for b in msg.boxes] == [(b["box"], b["label"]) for b in ann["boxes"]]
    assert client.get("/api/annotations").json() == [ann]
    assert client.get("/api/annotations?robot=robot2").json() == []
    assert client.get(f"/api/scenes/{ids[1]}").json()["annotation"] == ann
    client.post(f"/api/scenes/{ids[2]}/verdict",
                json={"verdict": "interesting", "boxes": [box(1, 1, 9, 9, " starfish ")]})
    assert client.get("/api/classes").json() == [{"id": 2, "name": "shark", "count": 1},
                                                 {"id": 1, "name": "starfish", "count": 2}]


def test_interesting_without_boxes_is_a_verdict_without_objects(client, store, publisher):
    ids = add_scenes(store, 1)
    r = client.post(f"/api/scenes/{ids[1]}/verdict", json={"verdict": "interesting"})
    assert r.status_code == 200 and r.json()["annotation"]["boxes"] == []
    assert publisher.annotations_sent[0].boxes == []


def nan_body(_):
    return '{"verdict": "interesting", "boxes": [{"box": [NaN, 1, 5, 5], "label": "a"}]}'


def interesting(*boxes):
    return {"verdict": "interesting", "boxes": list(boxes)}


BAD_VERDICTS = [
    # body, loc, words of the message
    (interesting(box(0, 0, W + 1, 10)), ["body", "boxes", 0, "box"], "not inside the 320x240"),
    ({"verdict": "interesting", "boxes": [box(-1, 0, 10, 10)]}, ["body", "boxes", 0, "box"], "not inside"),
    ({"verdict": "interesting", "boxes": [box(0, 0, 10, H + 0.5)]}, ["body", "boxes", 0, "box"], "not inside"),
    (interesting(box(1, 1, 5, 5), box(5, 5, 400, 6)), ["body", "boxes", 1, "box"], "not inside"),
    ({"verdict": "interesting", "boxes": [box(5, 5, 5, 10)]}, ["body", "boxes", 0, "box"], "positive area"),
    ({"verdict": "interesting", "boxes": [box(10, 10, 5, 5)]}, ["body", "boxes", 0, "box"], "positive area"),
    (interesting({"box": [1, 2, 3], "label": "a"}), ["body", "boxes", 0, "box", 3], "required"),
    (interesting({"box": ["a", 2, 3, 4], "label": "a"}), ["body", "boxes", 0, "box", 0], "number"),
    (nan_body, ["body", "boxes", 0, "box", 0], "finite"),
    ({"verdict": "interesting", "boxes": [box(1, 1, 5, 5)] * 51}, ["body", "boxes"], "at most 50"),
    ({"verdict": "interesting", "boxes": [box(1, 1, 5, 5, "")]}, ["body", "boxes", 0, "label"], "1-64 characters"),
    ({"verdict": "interesting", "boxes": [box(1, 1, 5, 5, "   ")]}, ["body", "boxes", 0, "label"], "1-64 characters"),
    (interesting(box(1, 1, 5, 5, "x" * 65)), ["body", "boxes", 0, "label"], "1-64 characters"),
    ({"verdict": "interesting", "boxes": [box(1, 1, 5, 5, "bell\x07")]}, ["body", "boxes", 0, "label"], "printable"),
    ({"verdict": "interesting", "boxes": [box(1, 1, 5, 5, "tab\there")]}, ["body", "boxes", 0, "label"], "printable"),
    ({"verdict": "interesting", "boxes": [{"box": [1, 1, 5, 5]}]}, ["body", "boxes", 0, "label"], "required"),
    ({"verdict": "uninteresting", "boxes": [box(1, 1, 5, 5)]}, ["body"], "only an interesting verdict carries boxes"),
    ({"verdict": "maybe"}, ["body", "verdict"], "interesting"),
    ({}, ["body", "verdict"], "required"),
    ({"verdict": "uninteresting", "note": "x"}, ["body", "note"], "not permitted"),
    ({"verdict": "uninteresting", "id": "a/b"}, ["body", "id"], "pattern"),
    (lambda _: "not json", ["body", 0], "JSON"),
]


@pytest.mark.parametrize("body, loc, words", BAD_VERDICTS)
def test_a_bad_verdict_is_refused_naming_the_field_and_writes_nothing(client, store, publisher, body, loc, words):
    ids = add_scenes(store, 1)
    before = counts(store)
    url = f"/api/scenes/{ids[1]}/verdict"
    if callable(body):
        r = client.post(url, content=body(None), headers={"Content-Type": "application/json"})
    else:
        r = client.post(url, json=body)
    assert r.status_code == 422, r.text
    errors = r.json()["detail"]
    assert any(e["loc"] == loc and words.lower() in e["msg"].lower() for e in errors), errors
    assert counts(store) == before and store.scene(ids[1]).status == "pending"
    assert publisher.feedback_sent == [] and publisher.annotations_sent == []


def test_a_verdict_on_an_unknown_scene_is_404(client):
    r = client.post("/api/scenes/42/verdict", json={"verdict": "uninteresting"})
    assert r.status_code == 404 and "scene 42" in r.json()["detail"]


def test_a_bus_failure_keeps_the_verdict_and_a_retry_sends_it(store):
    ids = add_scenes(store, 1)
    down = RecordingPublisher(fail=True)
    with TestClient(create_app(store, down)) as c:
        v = c.post(f"/api/scenes/{ids[1]}/verdict", json={"verdict": "uninteresting"}).json()
    assert v["published"] is False and store.scene(ids[1]).status == "uninteresting"
    up = RecordingPublisher()
    with TestClient(create_app(store, up)) as c:
        again = c.post(f"/api/scenes/{ids[1]}/verdict", json={"verdict": "uninteresting", "id": v["id"]}).json()
    assert again["published"] and again["repeated"] and [f.id for f in up.feedback_sent] == [v["id"]]


def test_redelivery_when_a_robot_or_the_trainer_appears(client, store, publisher):
    ids = add_scenes(store, 3)
    add_scenes(store, 1, robot="robot2")
    for seq in (1, 2):
        client.post(f"/api/scenes/{ids[seq]}/verdict", json={"verdict": "uninteresting"})
    client.post(f"/api/scenes/{ids[3]}/verdict", json={"verdict": "interesting", "boxes": [box(1, 1, 5, 5)]})
    fresh = RecordingPublisher()
    assert redeliver(store, fresh, "robot1", "filter", feedback_limit=1) == 1
    assert [(f.robot, f.seq, f.fseq) for f in fresh.feedback_sent] == [("robot1", 1, 1)]   # unacked, oldest first
    assert redeliver(store, fresh, "robot1", "filter", feedback_limit=100) == 2
    store.ack_feedback("robot1", 1)                                                   # the robot acked the first
    assert redeliver(store, fresh, "robot1", "filter", feedback_limit=100) == 1
    assert [(f.seq, f.fseq, f.acked) for f in fresh.feedback_sent[-1:]] == [(2, 2, 1)]
    assert redeliver(store, fresh, "robot2", "filter", feedback_limit=100) == 0
    assert redeliver(store, fresh, "robot1", "camera", feedback_limit=100) == 0
    assert redeliver(store, fresh, "base", "trainer", feedback_limit=1) == 1
    assert fresh.annotations_sent[0].seq == 3


# ---------------------------------------------------------------------------------------------
# Export and import
# ---------------------------------------------------------------------------------------------
def annotate(client, store):
    ids = add_scenes(store, 3)
    client.post(f"/api/scenes/{ids[1]}/verdict",
                json={"verdict": "interesting", "boxes": [box(10, 20, 110, 90, "starfish"), box(5, 5, 15, 25, "crab")]})
    client.post(f"/api/scenes/{ids[2]}/verdict", json={"verdict": "interesting", "boxes": [box(0, 0, W, H, "crab")]})
    client.post(f"/api/scenes/{ids[3]}/verdict", json={"verdict": "uninteresting"})
    return ids


def test_export_coco(client, store):
    ids = annotate(client, store)
    coco = client.get("/api/export/coco").json()
    cats = {c["name"]: c["id"] for c in coco["categories"]}
    assert set(cats) == {"starfish", "crab"}
    assert [(im["id"], im["file_name"], im["width"], im["height"]) for im in coco["images"]] == [
        (ids[1], "images/robot1/0000000001.jpg", W, H), (ids[2], "images/robot1/0000000002.jpg", W, H)]
    assert [(a["image_id"], a["category_id"], a["bbox"], a["area"]) for a in coco["annotations"]] == [
        (ids[1], cats["starfish"], [10, 20, 100, 70], 7000), (ids[1], cats["crab"], [5, 5, 10, 20], 200),
        (ids[2], cats["crab"], [0, 0, W, H], W * H)]
    assert len({a["id"] for a in coco["annotations"]}) == 3


def upload(name, data, kind="application/octet-stream"):
    return (name, data, kind)


def test_import_coco_with_images_then_again_adds_nothing(client, store, publisher):
    a, b = make_jpeg(200, 100, seed=5), make_jpeg(64, 48, seed=6)
    coco = {"images": [{"id": 7, "file_name": "dir/a.jpg", "width": 200, "height": 100},
                       {"id": "b", "file_name": "b.jpg"}],
            "categories": [{"id": 3, "name": "stingray"}, {"id": 4, "name": "crab"}],
            "annotations": [{"image_id": 7, "category_id": 3, "bbox": [10, 10, 50, 20]},
                            {"image_id": 7, "category_id": 4, "bbox": [100, 50, 100, 50]},
                            {"image_id": "b", "category_id": 4, "bbox": [0, 0, 64, 48]}]}
    files = [("annotations", upload("coco.json", json.dumps(coco).encode(), "application/json")),
             ("images", upload("a.jpg", a, "image/jpeg")), ("images", upload("b.jpg", b, "image/jpeg"))]
    r = client.post("/api/import", files=files)
    assert r.status_code == 200, r.text
    assert r.json() == {"format": "coco", "scenes_created": 2, "scenes_matched": 0, "annotations_created": 2,
                        "classes_created": ["stingray", "crab"], "skipped": []}
    anns = client.get("/api/annotations").json()
    assert [(x["robot"], x["origin"], x["width"], x["height"]) for x in anns] == [
        (IMPORT_ROBOT, "import", 200, 100), (IMPORT_ROBOT, "import", 64, 48)]
    assert anns[0]["boxes"] == [{"box": [10, 10, 60, 30], "label": "stingray"},
                                {"box": [100, 50, 200, 100], "label": "crab"}]
    assert client.get(anns[0]["image_url"]).content == a
    assert client.get("/api/scenes?status=interesting").json()["total"] == 2
    assert client.get("/api/scenes").json()["total"] == 0         # imports do not enter the queue
    assert [m.id for m in publisher.annotations_sent] == [x["id"] for x in anns]
    before = counts(store)
    r2 = client.post("/api/import", files=files).json()
    assert (r2["scenes_created"], r2["scenes_matched"], r2["annotations_created"], len(r2["skipped"])) == (0, 2, 0, 2)
    assert counts(store) == before


def test_import_coco_onto_stored_scenes_by_their_image_path(client, store):
    ids = add_scenes(store, 2)
    coco = {"images": [{"id": 1, "file_name": "images/robot1/0000000002.jpg", "width": W, "height": H}],
            "categories": [{"id": 1, "name": "eel"}],
            "annotations": [{"image_id": 1, "category_id": 1, "bbox": [1, 2, 3, 4]}]}
    r = client.post("/api/import", files=[("annotations", upload("x.json", json.dumps(coco).encode()))])
    assert r.status_code == 200 and r.json()["scenes_matched"] == 1 and r.json()["scenes_created"] == 0
    detail = client.get(f"/api/scenes/{ids[2]}").json()
    assert detail["status"] == "interesting"
    assert detail["annotation"]["boxes"] == [{"box": [1, 2, 4, 6], "label": "eel"}]
    assert [s["seq"] for s in client.get("/api/scenes").json()["scenes"]] == [1]


def test_export_then_import_into_another_base(client, store, tmp_path):
    annotate(client, store)
    coco = client.get("/api/export/coco").content
    images = [("images", upload(im["file_name"].split("/")[-1], (store.root / im["file_name"]).read_bytes()))
              for im in json.loads(coco)["images"]]
    other = Store(tmp_path / "other")
    try:
        with TestClient(create_app(other, RecordingPublisher())) as c2:
            r = c2.post("/api/import", files=[("annotations", upload("export.json", coco))] + images)
            assert r.status_code == 200 and r.json()["annotations_created"] == 2
            mine = client.get("/api/export/coco").json()
            theirs = c2.get("/api/export/coco").json()
        strip = lambda c: sorted((a["bbox"], next(k["name"] for k in c["categories"] if k["id"] == a["category_id"]))
                                 for a in c["annotations"])
        assert strip(mine) == strip(theirs)
    finally:
        other.close()


def test_import_yolo_with_class_names(client, store):
    a, b = make_jpeg(200, 100, seed=1), make_jpeg(100, 100, seed=2)
    files = [("annotations", upload("a.txt", b"0 0.5 0.5 0.5 0.2\n1 0.25 0.75 0.5 0.5\n")),
             ("classes", upload("classes.txt", b"jellyfish\npuffin\n")),
             ("images", upload("a.png", a)), ("images", upload("b.jpg", b))]  # b: no label file = no objects
    r = client.post("/api/import", files=files)
    assert r.status_code == 200, r.text
    assert (r.json()["format"], r.json()["scenes_created"], r.json()["annotations_created"]) == ("yolo", 2, 2)
    anns = {x["width"]: x for x in client.get("/api/annotations").json()}
    assert anns[200]["boxes"] == [{"box": [50, 40, 150, 60], "label": "jellyfish"},
                                  {"box": [0, 50, 100, 100], "label": "puffin"}]
    assert anns[100]["boxes"] == []
    assert client.get(anns[200]["image_url"]).headers["content-type"] == "image/png"


#: Boxes, a class on its own line, a comment, and a segmentation polygon (a triangle) whose
#: bounding box is x 0.1..0.4, y 0.2..0.6.
YOLO_LABELS = (b"0 0.5 0.5 0.5 0.2\n# a comment\n1 0.25 0.75 0.5 0.5\n"
               b"1 0.1 0.2 0.4 0.2 0.25 0.6\n0 0.7 0.3 0.125 0.25\n")


def test_the_import_and_the_replay_read_a_yolo_file_as_the_same_boxes(client, tmp_path):
    jpg = make_jpeg(200, 100, seed=3)
    r = client.post("/api/import", files=[("annotations", upload("a.txt", YOLO_LABELS)),
                                          ("classes", upload("classes.txt", b"jellyfish\npuffin\n")),
                                          ("images", upload("a.jpg", jpg))])
    assert r.status_code == 200, r.text
    imported = [(b["label"], b["box"]) for b in client.get("/api/annotations").json()[0]["boxes"]]
    root = tmp_path / "yolo"
    for sub in ("images", "labels"):
        (root / "train" / sub).mkdir(parents=True)
    (root / "train" / "images" / "a.jpg").write_bytes(jpg)
    (root / "train" / "labels" / "a.txt").write_bytes(YOLO_LABELS)
    (root / "data.yaml").write_text("names: [jellyfish, puffin]\n")
    ds = load_dataset(root)
    assert not ds.warnings and ds.dropped_boxes == 0
    replayed = [(ds.class_names[c], [round(v, 4) for v in box]) for c, *box in ds.images[0].boxes]
    assert imported == replayed                             # the import stores pixels to 4 decimals
    # the polygon row became its bounding box on both sides
    assert imported[2] == ("puffin", [20, 20, 80, 60])


@pytest.mark.parametrize("row, words", [("1 0.1 0.2 0.4 0.2 0.25", "got 6 values"),
                                        ("1 0.1 0.2 0.4 0.2 nan 0.6", "finite numbers"),
                                        ("2 0.1 0.2 0.4 0.2 0.25 0.6", "class 2 is not in the 2 class names")])
def test_the_import_and_the_replay_refuse_a_bad_row_alike(client, tmp_path, row, words):
    label = b"0 0.5 0.5 0.5 0.2\n" + row.encode() + b"\n"
    r = client.post("/api/import", files=[("annotations", upload("a.txt", label)),
                                          ("classes", upload("classes.txt", b"jellyfish\npuffin\n")),
                                          ("images", upload("a.jpg", make_jpeg(200, 100)))])
    assert r.status_code == 422
    msg = r.json()["detail"][0]["msg"]
    assert msg.startswith("a.txt line 2: ") and words in msg
    root = tmp_path / "yolo"
    for sub in ("images", "labels"):
        (root / sub).mkdir(parents=True)
    (root / "images" / "a.jpg").write_bytes(make_jpeg(200, 100))
    (root / "labels" / "a.txt").write_bytes(label)
    (root / "classes.txt").write_text("jellyfish\npuffin\n")
    with pytest.raises(FormatError) as e:
        load_dataset(root, strict=True)
    assert str(e.value) == f"{root / 'labels' / 'a.txt'}{msg[len('a.txt'):]}"   # the same message
    with pytest.warns(UserWarning, match="problem"):
        assert len(load_dataset(root).images[0].boxes) == 1  # not strict: the row is left out, with a warning


def coco_file(**over):
    coco = {"images": [{"id": 1, "file_name": "a.jpg", "width": 200, "height": 100}],
            "categories": [{"id": 1, "name": "crab"}],
            "annotations": [{"image_id": 1, "category_id": 1, "bbox": [1, 1, 10, 10]}]}
    coco.update(over)
    return ("annotations", upload("c.json", json.dumps(coco).encode()))


A_JPG = ("images", upload("a.jpg", make_jpeg(200, 100, seed=9)))
BAD_IMPORTS = [
    ([("annotations", upload("c.json", b"{not json"))], "annotations", "not JSON"),
    ([coco_file(categories=[{"id": 1, "name": "x" * 65}]), A_JPG], "annotations", "categories[0].name"),
    ([coco_file(annotations=[{"image_id": 1, "category_id": 9, "bbox": [1, 1, 2, 2]}]), A_JPG], "annotations",
     "annotations[0].category_id"),
    ([coco_file(annotations=[{"image_id": 5, "category_id": 1, "bbox": [1, 1, 2, 2]}]), A_JPG], "annotations",
     "annotations[0].image_id"),
    ([coco_file(annotations=[{"image_id": 1, "category_id": 1, "bbox": [1, 1, 0, 2]}]), A_JPG], "annotations",
     "positive area"),
    ([coco_file(annotations=[{"image_id": 1, "category_id": 1, "bbox": [150, 1, 60, 2]}]), A_JPG], "annotations",
     "not inside the 200x100 image"),
    ([coco_file(annotations=[{"image_id": 1, "category_id": 1, "bbox": [1, 1, 2, 2]}] * 51), A_JPG], "annotations",
     "at most 50"),
    ([coco_file()], "annotations", "was not uploaded and is no stored scene"),
    ([coco_file(images=[{"id": 1, "file_name": "a.jpg", "width": 640, "height": 480}]), A_JPG], "annotations",
     "the file says 640x480, the image is 200x100"),
    ([coco_file(), A_JPG, ("images", upload("extra.jpg", make_jpeg(10, 10)))], "annotations", "extra.jpg"),
    ([coco_file(), ("images", upload("a.jpg", b"not an image"))], "images", "cannot be decoded"),
    ([coco_file(), ("images", upload("a.gif", b"GIF89a"))], "images", "not one of the image types"),
    ([("annotations", upload("a.txt", b"0 0.5 0.5 0.1 0.1")), A_JPG], "classes", "class-names file"),
    ([("annotations", upload("a.txt", b"3 0.5 0.5 0.1 0.1")), ("classes", upload("n.txt", b"crab")), A_JPG],
     "annotations", "class 3 is not in the 1 class names"),
    ([("annotations", upload("a.txt", b"0 0.5 0.5")), ("classes", upload("n.txt", b"crab")), A_JPG],
     "annotations", "a.txt line 1"),
    ([("annotations", upload("a.txt", b"0 0.9 0.5 0.4 0.1")), ("classes", upload("n.txt", b"crab")), A_JPG],
     "annotations", "not inside"),
    ([("annotations", upload("a.txt", b"0 0.5 0.5 0.1 0.1")), ("classes", upload("n.txt", b"")), A_JPG],
     "classes", "no class names"),
    ([("annotations", upload("a.xml", b"<x/>")), A_JPG], "annotations", "COCO .json file or YOLO .txt"),
    ([A_JPG], "annotations", "required"),
    ([("annotations", upload("a.txt", b"0 0.5 0.5 0.1 0.1 \xff")), ("classes", upload("n.txt", b"crab")), A_JPG],
     "annotations", "not UTF-8"),
    ([("annotations", upload("a.txt", b"0 0.5 0.5 0.1 0.1")), ("classes", upload("n.txt", b"cr\xffab")), A_JPG],
     "classes", "not UTF-8"),
    ([("annotations", upload("a.txt", b"0 0.5 0.5 0.1 0.1")), ("classes", upload("n.txt", b"crab\n" * 300_000)),
      A_JPG], "classes", "more than 1048576 bytes"),
    ([coco_file(), ("images", upload("a.jpg", make_jpeg(200, 100, seed=9))), ("images", upload("a.jpg", make_jpeg(200, 100, seed=9)))],
     "images", "uploaded twice"),
]


@pytest.mark.parametrize("files, field, words", BAD_IMPORTS)
def test_a_bad_import_is_refused_naming_the_place_and_writes_nothing(client, store, publisher, files, field, words):
    add_scenes(store, 1)
    before = counts(store)
    r = client.post("/api/import", files=files)
    assert r.status_code == 422, r.text
    errors = r.json()["detail"]
    assert any(e["loc"][:2] == ["body", field] and words in e["msg"] for e in errors), errors
    assert counts(store) == before and publisher.annotations_sent == []
    imported = store.root / "images" / IMPORT_ROBOT
    assert not imported.exists() or not any(imported.iterdir())       # no image file left behind


@pytest.mark.parametrize("limit, files, field", [
    ("MAX_ANNOTATION_BYTES", lambda: [coco_file(), A_JPG], "annotations"),
    ("MAX_JPEG_BYTES", lambda: [coco_file(), A_JPG], "images"),
])
def test_an_oversized_import_file_is_refused_unread(client, store, publisher, monkeypatch, limit, files, field):
    """The caps (32 MB an annotation file, 8 MB an image), lowered here so that the test stays small."""
    from services.annotator_ui import routers

    monkeypatch.setattr(routers, limit, 100)
    before = counts(store)
    r = client.post("/api/import", files=files())
    assert r.status_code == 422, r.text
    assert any(e["loc"][:2] == ["body", field] and "more than 100 bytes" in e["msg"] for e in r.json()["detail"])
    assert counts(store) == before and publisher.annotations_sent == []


# ---------------------------------------------------------------------------------------------
# Status and live updates
# ---------------------------------------------------------------------------------------------
def test_status_panel(client, store):
    st = client.get("/api/status").json()
    assert st["robots"] == [] and st["trainer"] is None and st["bus_connected"] and not st["inbox"]["up"]
    add_scenes(store, 2)
    now = time.time()
    store.heartbeat("inbox", {"scenes_stored": 2}, now)
    store.set_alive("robot1", "filter", True)
    store.record_status("robot1", "filter", now, 5.0, {"outbox_count": 7})
    st = client.get("/api/status").json()
    [r] = st["robots"]
    assert (r["robot"], r["online"], r["link"], r["pending"], r["outbox"], r["model_version"]) == (
        "robot1", True, "up", 2, 7, None)
    assert st["pending_total"] == 2 and st["inbox"]["up"] and st["inbox"]["counters"] == {"scenes_stored": 2}
    store.record_status("base", "trainer", now, 3.0, {"state": "training", "head_version": 4})
    assert client.get("/api/status").json()["trainer"]["counters"] == {"state": "training", "head_version": 4}


def test_the_websocket_pushes_new_scenes_verdicts_and_status(client, store):
    add_scenes(store, 1)
    with live_socket(client) as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello" and hello["cursor"]["scene"] == 1
        ids = add_scenes(store, 1, start=2)
        events = {}
        while "scene" not in events or "status" not in events:
            m = ws.receive_json()
            events.setdefault(m["type"], m)
        assert events["scene"]["scene"]["seq"] == 2 and events["status"]["status"]["pending_total"] == 2
        client.post(f"/api/scenes/{ids[2]}/verdict", json={"verdict": "uninteresting"})
        m = ws.receive_json()
        while m["type"] != "decided":
            m = ws.receive_json()
        assert (m["scene_id"], m["verdict"]) == (ids[2], "uninteresting")


def test_the_websocket_ignores_whatever_a_client_sends_and_keeps_pushing(client, store):
    """The live view only pushes; client messages (pings, garbage, binary, large) are read and dropped."""
    add_scenes(store, 1)
    with live_socket(client) as ws:
        assert ws.receive_json()["type"] == "hello"
        ws.send_text("not json {")
        ws.send_bytes(b"\xff\x00" * 1000)
        ws.send_json({"type": "verdict", "scene_id": "nope", "verdict": "interesting"})  # no commands here
        ws.send_text("x" * 200_000)
        add_scenes(store, 1, start=2)
        seen = set()
        while "scene" not in seen or "status" not in seen:
            seen.add(ws.receive_json()["type"])
    assert counts(store)["verdicts"] == 0  # the JSON that looked like a verdict did nothing


def test_a_websocket_receive_in_these_tests_fails_instead_of_hanging(store, publisher):
    """The bound the websocket tests rely on: a receive with nothing to receive raises in time."""
    quiet = LiveSettings(poll_s=30.0, status_period_s=30.0)
    with TestClient(create_app(store, publisher, quiet)) as c, live_socket(c, timeout=0.5) as ws:
        assert ws.receive_json()["type"] == "hello"
        t0 = time.monotonic()
        with pytest.raises(TimeoutError):
            ws.receive_json()
        assert time.monotonic() - t0 < 5.0


# ---------------------------------------------------------------------------------------------
# Restart
# ---------------------------------------------------------------------------------------------
def test_everything_survives_a_restart_of_the_ui(data_dir):
    store = Store(data_dir)
    ids = add_scenes(store, 3)
    with TestClient(create_app(store, RecordingPublisher())) as c:
        v = c.post(f"/api/scenes/{ids[1]}/verdict", json={"verdict": "uninteresting"}).json()
        a = c.post(f"/api/scenes/{ids[2]}/verdict", json=interesting(box(3, 4, 50, 60))).json()
        before = {path: c.get(path).json() for path in ("/api/scenes?status=all", "/api/annotations", "/api/classes",
                                                       "/api/export/coco")}
    store.close()

    store = Store(data_dir)   # a new UI process on the same data directory
    pub = RecordingPublisher()
    try:
        with TestClient(create_app(store, pub)) as c:
            after = {path: c.get(path).json() for path in before}
            assert {k: v_ for k, v_ in after.items() if k != "/api/export/coco"} == \
                   {k: v_ for k, v_ in before.items() if k != "/api/export/coco"}
            assert after["/api/export/coco"]["annotations"] == before["/api/export/coco"]["annotations"]
            assert [s["seq"] for s in c.get("/api/scenes").json()["scenes"]] == [3]
            again = c.post(f"/api/scenes/{ids[1]}/verdict", json={"verdict": "uninteresting"}).json()
            assert again["id"] == v["id"] and again["repeated"]
            again = c.post(f"/api/scenes/{ids[2]}/verdict", json=interesting(box(3, 4, 50, 60))).json()
            assert again["id"] == a["id"] and again["repeated"]
        assert counts(store)["verdicts"] == 2 and counts(store)["boxes"] == 1
    finally:
        store.close()


# ---------------------------------------------------------------------------------------------
# Wiring
# ---------------------------------------------------------------------------------------------
def test_cli_and_launcher_know_the_base_services():
    from cli.main import build_parser, overrides
    from services.launcher import service_commands

    args = build_parser().parse_args(["ui", "--port", "8123", "--host", "0.0.0.0", "--data-dir", "/tmp/x",
                                      "--connect", "tcp/127.0.0.1:1"])
    assert overrides(args) == {("ui", "port"): 8123, ("ui", "host"): "0.0.0.0", ("base", "data_dir"): "/tmp/x",
                               ("zenoh", "connect"): ["tcp/127.0.0.1:1"]}
    args = build_parser().parse_args(["base", "inbox", "--data-dir", "/tmp/y"])
    assert overrides(args) == {("base", "data_dir"): "/tmp/y"}
    names = [name for name, _ in service_commands(None)]
    assert names[:1] == ["router"] and {"camera", "filter", "inbox", "ui"} <= set(names)
    assert dict(service_commands(None))["inbox"][-2:] == ["base", "inbox"]
