"""The UI's HTTP and WebSocket API: one router per resource, the store and bus injected.

``get_store``, ``get_publisher`` and ``get_settings`` read what :func:`app.create_app` put on
``app.state``; tests swap them by building the app with other objects (or with
``app.dependency_overrides``).
"""
from __future__ import annotations

import asyncio
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, File, HTTPException, Query, UploadFile, WebSocket
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from starlette.requests import HTTPConnection

from shared.data.datasets import FormatError
from shared.wire.protocol import MAX_JPEG_BYTES
from services.annotator_ui import formats
from services.annotator_ui.formats import ParsedImage
from services.annotator_ui.models import (ID_PATTERN, AnnotationOut, ClassOut, ImportResult, SceneDetail,
                                          SceneOut, ScenePage, Skipped, StatusPanel, VerdictIn, VerdictOut,
                                          boxes_outside_image, build_status)
from services.annotator_ui.publisher import Publisher, annotation_message, publish_feedback, publish_safely
from services.base.store import (Cursor, Decision, ImportItem, LabeledBox, SceneNotFound, Store, StoredScene,
                                 VerdictConflict)

log = logging.getLogger("ui")
STATIC = Path(__file__).with_name("static")
IMAGE_TYPES = {"jpg": "image/jpeg", "jpeg": "image/jpeg", "png": "image/png", "bmp": "image/bmp",
               "webp": "image/webp"}


@dataclass(frozen=True)
class LiveSettings:
    poll_s: float = 0.3          # how often a live view looks for new rows
    status_period_s: float = 1.0  # how often it sends the status panel
    stale_after_s: float = 5.0   # a robot silent this long has link "silent"


def get_store(conn: HTTPConnection) -> Store:
    return conn.app.state.store


def get_publisher(conn: HTTPConnection) -> Publisher:
    return conn.app.state.publisher


def get_settings(conn: HTTPConnection) -> LiveSettings:
    return conn.app.state.settings


StoreDep = Annotated[Store, Depends(get_store)]
PublisherDep = Annotated[Publisher, Depends(get_publisher)]
SettingsDep = Annotated[LiveSettings, Depends(get_settings)]


def _scene_or_404(store: Store, scene_id: int) -> StoredScene:
    scene = store.scene(scene_id)
    if scene is None:
        raise HTTPException(404, f"scene {scene_id} not found")
    return scene


def verdict_out(d: Decision, published: bool) -> VerdictOut:
    return VerdictOut(id=d.verdict.id, scene_id=d.verdict.scene_id, verdict=d.verdict.verdict,
                      stamp=d.verdict.stamp, repeated=d.repeated, published=published,
                      annotation=AnnotationOut.from_stored(d.annotation) if d.annotation else None)


# ---------------------------------------------------------------------------------------------
# /api/scenes
# ---------------------------------------------------------------------------------------------
scenes = APIRouter(prefix="/api/scenes", tags=["scenes"])


@scenes.get("", response_model=ScenePage, summary="List scenes")
def list_scenes(store: StoreDep,
                status: Literal["pending", "interesting", "uninteresting", "all"] = "pending",
                robot: Annotated[str | None, Query(pattern=ID_PATTERN)] = None,
                limit: Annotated[int, Query(ge=1, le=1000)] = 100,
                offset: Annotated[int, Query(ge=0)] = 0) -> ScenePage:
    """Pending scenes in queue order (highest score first, ties oldest first; all robots merged,
    or one with ``robot``); decided scenes latest decision first; ``all`` newest arrival first."""
    total, page = store.scenes(status, robot, limit, offset)
    return ScenePage(total=total, scenes=[SceneOut.from_stored(s) for s in page])


@scenes.get("/{scene_id}", response_model=SceneDetail, summary="One scene, with its verdict and boxes")
def get_scene(scene_id: int, store: StoreDep) -> SceneDetail:
    scene = _scene_or_404(store, scene_id)
    verdict, ann = store.verdict(scene_id), store.annotation_of_scene(scene_id)
    return SceneDetail(**SceneOut.from_stored(scene).model_dump(), verdict_id=verdict.id if verdict else None,
                       annotation=AnnotationOut.from_stored(ann) if ann else None)


@scenes.get("/{scene_id}/image", summary="The scene's image file", response_class=FileResponse,
            responses={200: {"content": {"image/jpeg": {}}}, 404: {"description": "no such scene"}})
def get_image(scene_id: int, store: StoreDep) -> FileResponse:
    scene = _scene_or_404(store, scene_id)
    path = store.root / scene.image
    if not path.is_file():
        raise HTTPException(404, f"scene {scene_id}: image file {scene.image} is missing")
    return FileResponse(path, media_type=IMAGE_TYPES.get(path.suffix.lstrip(".").lower(), "image/jpeg"),
                        headers={"Cache-Control": "max-age=86400, immutable"})


@scenes.post("/{scene_id}/verdict", response_model=VerdictOut, summary="Judge a scene",
             responses={404: {"description": "no such scene"},
                        409: {"description": "the scene already has a different verdict"},
                        422: {"description": "a field is wrong; `detail[].loc` names it"}})
def post_verdict(scene_id: int, body: VerdictIn, store: StoreDep, publisher: PublisherDep) -> VerdictOut:
    """``uninteresting`` stores the verdict, then sends a Feedback to the scene's robot (its
    filter writes the scene into its memory). ``interesting`` stores the boxes (image pixels)
    and publishes an Annotation on ``airint/base/annotation`` for the trainer. Stored first, in
    one transaction; then published. The same verdict again (or the same ``id``) returns the
    stored one (``repeated: true``) and publishes the same id again; nothing is duplicated."""
    scene = _scene_or_404(store, scene_id)
    errors = boxes_outside_image([b.box for b in body.boxes], scene.width, scene.height)
    if errors:
        raise HTTPException(422, errors)
    boxes = [LabeledBox(tuple(b.box), b.label) for b in body.boxes]
    try:
        decision = store.decide(scene_id, body.verdict, boxes, body.id)
    except SceneNotFound as e:
        raise HTTPException(404, str(e)) from None
    except VerdictConflict as e:
        raise HTTPException(409, str(e)) from None
    if decision.verdict.verdict == "uninteresting":
        published = publish_feedback(store, publisher, decision.verdict)
    else:
        published = publish_safely(publisher.annotation, annotation_message(decision.annotation))
    if not decision.repeated:
        log.info("scene %s/%d (#%d): %s%s", scene.robot, scene.seq, scene_id, decision.verdict.verdict,
                 f", {len(boxes)} boxes" if boxes else "")
    return verdict_out(decision, published)


# ---------------------------------------------------------------------------------------------
# /api/annotations, /api/classes
# ---------------------------------------------------------------------------------------------
annotations = APIRouter(prefix="/api/annotations", tags=["annotations"])


@annotations.get("", response_model=list[AnnotationOut], summary="All annotations, oldest first")
def list_annotations(store: StoreDep, robot: Annotated[str | None, Query(pattern=ID_PATTERN)] = None,
                     limit: Annotated[int | None, Query(ge=1)] = None,
                     offset: Annotated[int, Query(ge=0)] = 0) -> list[AnnotationOut]:
    """What the trainer learns from: a trainer that starts late catches up here."""
    return [AnnotationOut.from_stored(a) for a in store.annotations(robot, limit, offset)]


classes = APIRouter(prefix="/api/classes", tags=["classes"])


@classes.get("", response_model=list[ClassOut], summary="Known classes (the label autocomplete)")
def list_classes(store: StoreDep) -> list[ClassOut]:
    """Every label used so far; a new label in a verdict or an import creates its class."""
    return [ClassOut(id=i, name=n, count=c) for i, n, c in store.classes()]


# ---------------------------------------------------------------------------------------------
# /api/export, /api/import
# ---------------------------------------------------------------------------------------------
datasets = APIRouter(prefix="/api", tags=["export and import"])


@datasets.get("/export/coco", summary="All annotations as COCO JSON")
def export_coco(store: StoreDep) -> dict:
    """A COCO detection data set: ``images[].id`` is the scene id, ``images[].file_name`` the
    image file relative to the base data directory, ``bbox`` is ``[x, y, w, h]`` in pixels."""
    return formats.to_coco(store.annotations(), store.classes(), time.strftime("%Y-%m-%dT%H:%M:%S%z"))


IMPORT_DOC = """Add annotations made elsewhere, with their images. **multipart/form-data**:

* `annotations` (file, required): either **one COCO JSON** file, or **YOLO label files**
  (`<image stem>.txt`, lines `class cx cy w h` normalised to 0..1, or a segmentation polygon
  `class x1 y1 x2 y2 x3 y3 ...`, which becomes its bounding box), as many as there are images.
* `images` (files): the images (JPEG, PNG, BMP, WebP; at most 8 MB each). A COCO image is matched
  by the file name of its `file_name`; a YOLO label file by its stem. A COCO image that is not
  uploaded may name a scene already stored here by its image path (`images/robot1/0000000042.jpg`,
  as `GET /api/export/coco` writes it), so an export can be imported back without its images.
  With YOLO, an uploaded image without a label file is an image without objects.
* `classes` (file, YOLO only): class names, one a line; line *k* (from 0) is class *k*.

Text files must be UTF-8; an annotation file may have at most 32 MB, the class names 1 MB.

Every box follows the rules of a verdict (inside the image, positive area, at most 50 per image,
labels 1-64 printable characters). Everything is checked first and then written in one
transaction, so a bad file changes nothing (422, the message names the file, line or field).
New images become scenes of robot `_import`, judged interesting; an image whose scene already
has a verdict is left as it is and listed in `skipped`; importing the same files again adds
nothing. Each new annotation is published on `airint/base/annotation` like the operator's."""


def _decode_size(data: bytes) -> tuple[int, int] | None:
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return None if img is None else (int(img.shape[1]), int(img.shape[0]))


def _format_error(field: str, e: Exception) -> HTTPException:
    return HTTPException(422, [{"type": "value_error", "loc": ["body", field], "msg": str(e)}])


def _read_uploads(images: list[UploadFile]) -> dict[str, tuple[bytes, str, tuple[int, int]]]:
    out = {}
    for up in images:
        name = PurePosixPath((up.filename or "").replace("\\", "/")).name
        ext = name.rsplit(".", 1)[-1].lower() if "." in name else ""
        if ext not in IMAGE_TYPES:
            raise FormatError(f"images {name!r}", f"not one of the image types {sorted(IMAGE_TYPES)}")
        data = up.file.read(MAX_JPEG_BYTES + 1)
        if len(data) > MAX_JPEG_BYTES:
            raise FormatError(f"images {name!r}", f"more than {MAX_JPEG_BYTES} bytes")
        size = _decode_size(data)
        if size is None:
            raise FormatError(f"images {name!r}", "cannot be decoded as an image")
        if name in out:
            raise FormatError(f"images {name!r}", "uploaded twice")
        out[name] = (data, ext, size)
    return out


#: Largest annotation file (one COCO JSON of tens of thousands of boxes is a few MB) and class-names file read.
MAX_ANNOTATION_BYTES = 32 * 1024 * 1024
MAX_CLASSES_BYTES = 1024 * 1024


def _read_text(f: UploadFile, field: str, limit: int) -> str:
    """The upload as UTF-8 text, read at most ``limit`` + 1 bytes: a larger or non-UTF-8 file is refused."""
    raw = f.file.read(limit + 1)
    if len(raw) > limit:
        raise FormatError(f"{field} {f.filename!r}", f"more than {limit} bytes")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise FormatError(f"{field} {f.filename!r}", "not UTF-8 text") from None


def _parse_annotation_files(files: list[UploadFile], classes_file: UploadFile | None,
                            uploads: dict) -> tuple[str, list[ParsedImage]]:
    texts = [(f.filename or "annotations", _read_text(f, "annotations", MAX_ANNOTATION_BYTES)) for f in files]
    if len(texts) == 1 and (texts[0][0].lower().endswith(".json") or texts[0][1].lstrip().startswith("{")):
        try:
            data = json.loads(texts[0][1])
        except json.JSONDecodeError as e:
            raise FormatError(f"annotations {texts[0][0]!r}", f"not JSON: {e}") from None
        return "coco", formats.parse_coco(data)
    if not all(name.lower().endswith(".txt") for name, _ in texts):
        raise FormatError("annotations", "expected one COCO .json file or YOLO .txt label files")
    if classes_file is None:
        raise FormatError("classes", "YOLO labels need a class-names file (one name a line)")
    names = formats.parse_names(_read_text(classes_file, "classes", MAX_CLASSES_BYTES))
    parsed, stems = [], set()
    for name, text in texts:
        stem = PurePosixPath(name.replace("\\", "/")).stem
        parsed.append(ParsedImage(stem, name, normalized=formats.parse_yolo(text, names, name)))
        stems.add(stem)
    for up in uploads:
        stem = PurePosixPath(up).stem
        if stem not in stems:  # YOLO: an image without a label file has no objects
            parsed.append(ParsedImage(stem, f"images {up!r}"))
    return "yolo", parsed


def _import_items(kind: str, parsed: list[ParsedImage], uploads: dict, store: Store) -> list[ImportItem]:
    by_stem = {PurePosixPath(n).stem: n for n in uploads}
    items, used = [], set()
    for im in parsed:
        upload = by_stem.get(im.file_name) if kind == "yolo" else PurePosixPath(im.file_name.replace("\\", "/")).name
        if upload in uploads:
            data, ext, (w, h) = uploads[upload]
            used.add(upload)
            scene_id = None
        else:
            scene = store.scene_by_image(im.file_name) if kind == "coco" else None
            if scene is None:
                raise FormatError(f"{im.where}", f"image {im.file_name!r} was not uploaded and is no stored scene")
            data, ext, (w, h), scene_id = None, "jpg", (scene.width, scene.height), scene.id
        if im.width is not None and (im.width, im.height) != (w, h):
            raise FormatError(f"{im.where}.width/height",
                              f"the file says {im.width}x{im.height}, the image is {w}x{h}")
        boxes = im.boxes or [LabeledBox(formats.yolo_to_pixels(n, w, h), label) for label, n in im.normalized]
        formats.check_import_boxes(im, boxes, w, h)
        items.append(ImportItem(im.file_name, boxes, scene_id, data, ext, w, h))
    unused = sorted(set(uploads) - used)
    if unused and kind == "coco":
        raise FormatError("images", f"{unused} are not images of the COCO file")
    return items


@datasets.post("/import", response_model=ImportResult, summary="Import COCO or YOLO annotations with their images",
               description=IMPORT_DOC, responses={422: {"description": "a file is wrong; the message says where"}})
def import_annotations(
        store: StoreDep, publisher: PublisherDep,
        annotations: Annotated[list[UploadFile], File(description="one COCO .json, or YOLO .txt label files")],
        images: Annotated[list[UploadFile], File(description="the images the annotations are about")] = [],
        classes: Annotated[UploadFile | None, File(description="YOLO class names, one a line")] = None,
) -> ImportResult:
    try:
        uploads = _read_uploads(images)
    except FormatError as e:
        raise _format_error("images", e) from None
    try:
        kind, parsed = _parse_annotation_files(annotations, classes, uploads)
        items = _import_items(kind, parsed, uploads, store)
    except FormatError as e:
        raise _format_error("classes" if e.where.startswith("classes") else "annotations", e) from None
    outcome = store.import_annotations(items)
    for a in outcome.annotations:
        publish_safely(publisher.annotation, annotation_message(a))
    log.info("import (%s): %d new images, %d annotations, %d skipped", kind, outcome.scenes_created,
             len(outcome.annotations), len(outcome.skipped))
    return ImportResult(format=kind, scenes_created=outcome.scenes_created, scenes_matched=outcome.scenes_matched,
                        annotations_created=len(outcome.annotations), classes_created=outcome.classes_created,
                        skipped=[Skipped(file_name=f, reason=r) for f, r in outcome.skipped])


# ---------------------------------------------------------------------------------------------
# /api/status and the live view
# ---------------------------------------------------------------------------------------------
status = APIRouter(prefix="/api/status", tags=["status"])


def status_panel(store: Store, publisher: Publisher, settings: LiveSettings) -> StatusPanel:
    return build_status(store.robot_state(), time.time(), publisher.connected(), settings.stale_after_s)


@status.get("", response_model=StatusPanel, summary="Robots, link, pending count, trainer")
def get_status(store: StoreDep, publisher: PublisherDep, settings: SettingsDep) -> StatusPanel:
    """Robots online (liveliness, as the inbox sees it), their link, pending scenes, outbox and
    model version (from their Status messages), the trainer's latest status (null until one
    publishes a Status with service ``trainer``)."""
    return status_panel(store, publisher, settings)


live = APIRouter(tags=["live"])


@live.websocket("/ws")
async def live_updates(ws: WebSocket, store: StoreDep, publisher: PublisherDep, settings: SettingsDep) -> None:
    """Pushes JSON events: ``hello`` (cursor), ``scene`` (a new stored scene), ``decided`` (a
    verdict, from any browser), ``status`` (the status panel, every second). The UI process
    polls the database, which the inbox writes: what appears here is stored and acked."""
    await ws.accept()
    cursor: Cursor = await run_in_threadpool(store.cursor)
    await ws.send_json({"type": "hello", "cursor": {"scene": cursor.scene, "verdict": cursor.verdict}})
    receiving = asyncio.ensure_future(ws.receive())
    last_status = 0.0
    try:
        while True:
            done, _ = await asyncio.wait({receiving}, timeout=settings.poll_s)
            if receiving in done:
                if receiving.result()["type"] == "websocket.disconnect":
                    return
                receiving = asyncio.ensure_future(ws.receive())  # clients may send pings: ignore them
            new_scenes, verdicts, cursor = await run_in_threadpool(store.changes_since, cursor)
            for s in new_scenes:
                await ws.send_json({"type": "scene", "scene": SceneOut.from_stored(s).model_dump()})
            for v in verdicts:
                await ws.send_json({"type": "decided", "scene_id": v.scene_id, "verdict": v.verdict, "id": v.id})
            if new_scenes or verdicts or time.monotonic() - last_status >= settings.status_period_s:
                last_status = time.monotonic()
                panel = await run_in_threadpool(status_panel, store, publisher, settings)
                await ws.send_json({"type": "status", "status": panel.model_dump()})
    except Exception as e:  # the browser went away mid-send (reload, closed tab)
        log.debug("live view closed: %s", e)
    finally:
        receiving.cancel()


# ---------------------------------------------------------------------------------------------
# The page
# ---------------------------------------------------------------------------------------------
pages = APIRouter(include_in_schema=False)


@pages.get("/")
def index() -> FileResponse:
    return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})


ROUTERS = (scenes, annotations, classes, datasets, status, live, pages)
