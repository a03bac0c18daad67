"""COCO and YOLO, the formats of ``GET /api/export/coco`` and ``POST /api/import``. Pure functions.

Export: every annotated scene is a COCO image whose ``file_name`` is the scene's image file
relative to the base data directory (``images/robot1/0000000042.jpg``), ``id`` the scene id;
each box is a COCO annotation (``bbox = [x, y, w, h]`` in pixels); every class is a category.
Import reads the same (COCO from any tool), or YOLO label files (``class cx cy w h``, normalised)
with a class-names file. Errors are :class:`FormatError` naming the place (``annotations[3].bbox``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

from services.base.store import LabeledBox, StoredAnnotation
from services.annotator_ui.models import MAX_BOXES, check_label, check_positive_area


class FormatError(ValueError):
    def __init__(self, where: str, message: str):
        self.where = where
        super().__init__(f"{where}: {message}")


@dataclass
class ParsedImage:
    """One image of an annotation file, before it is matched with its image data."""
    file_name: str
    where: str                               # e.g. "images[2]" or "labels/img7.txt", for error messages
    width: int | None = None                 # as the file says (COCO); None: take the image's
    height: int | None = None
    boxes: list[LabeledBox] = field(default_factory=list)           # pixels (COCO)
    normalized: list[tuple[str, tuple[float, float, float, float]]] = field(default_factory=list)  # YOLO


# ---------------------------------------------------------------------------------------------
# Export
# ---------------------------------------------------------------------------------------------
def to_coco(annotations: Sequence[StoredAnnotation], classes: Sequence[tuple[int, str, int]],
            created: str = "") -> dict:
    """All annotations as one COCO detection data set."""
    by_name = {name: cid for cid, name, _ in classes}
    images, boxes = [], []
    for a in annotations:
        images.append({"id": a.scene_id, "file_name": a.image, "width": a.width, "height": a.height,
                       "robot": a.robot, "seq": a.seq, "annotation_id": a.id})
        for b in a.boxes:
            x1, y1, x2, y2 = b.box
            boxes.append({"id": len(boxes) + 1, "image_id": a.scene_id, "category_id": by_name[b.label],
                          "bbox": [x1, y1, x2 - x1, y2 - y1], "area": (x2 - x1) * (y2 - y1), "iscrowd": 0})
    return {"info": {"description": "AirInteraction base station annotations", "date_created": created},
            "licenses": [], "images": images, "annotations": boxes,
            "categories": [{"id": cid, "name": name, "supercategory": ""} for cid, name, _ in classes]}


# ---------------------------------------------------------------------------------------------
# Import
# ---------------------------------------------------------------------------------------------
def _number(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise FormatError(where, f"expected a finite number, got {v!r}")
    return float(v)


def _label(where: str, v: Any) -> str:
    if not isinstance(v, str):
        raise FormatError(where, f"expected a string, got {type(v).__name__}")
    try:
        return check_label(v)
    except ValueError as e:
        raise FormatError(where, str(e)) from None


def _list(where: str, data: dict, key: str) -> list:
    v = data.get(key, [])
    if not isinstance(v, list):
        raise FormatError(f"{where}{key}", f"expected a list, got {type(v).__name__}")
    return v


def parse_coco(data: Any) -> list[ParsedImage]:
    """The images of a COCO detection file with their boxes (pixels, ``[x1, y1, x2, y2]``)."""
    if not isinstance(data, dict):
        raise FormatError("coco", f"expected a JSON object, got {type(data).__name__}")
    categories: dict[Any, str] = {}
    for i, c in enumerate(_list("", data, "categories")):
        if not isinstance(c, dict) or "id" not in c:
            raise FormatError(f"categories[{i}]", "expected an object with id and name")
        categories[c["id"]] = _label(f"categories[{i}].name", c.get("name"))
    images: dict[Any, ParsedImage] = {}
    for i, im in enumerate(_list("", data, "images")):
        where = f"images[{i}]"
        if not isinstance(im, dict) or "id" not in im:
            raise FormatError(where, "expected an object with id and file_name")
        name = im.get("file_name")
        if not isinstance(name, str) or not name:
            raise FormatError(f"{where}.file_name", f"expected a file name, got {name!r}")
        w, h = im.get("width"), im.get("height")
        for k, v in (("width", w), ("height", h)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v <= 0):
                raise FormatError(f"{where}.{k}", f"expected a positive integer, got {v!r}")
        if im["id"] in images:
            raise FormatError(f"{where}.id", f"{im['id']!r} appears twice")
        images[im["id"]] = ParsedImage(name, where, w, h)
    for i, a in enumerate(_list("", data, "annotations")):
        where = f"annotations[{i}]"
        if not isinstance(a, dict):
            raise FormatError(where, "expected an object")
        if a.get("image_id") not in images:
            raise FormatError(f"{where}.image_id", f"{a.get('image_id')!r} is no image of the file")
        if a.get("category_id") not in categories:
            raise FormatError(f"{where}.category_id", f"{a.get('category_id')!r} is no category of the file")
        bbox = a.get("bbox")
        if not isinstance(bbox, list) or len(bbox) != 4:
            raise FormatError(f"{where}.bbox", f"expected [x, y, width, height], got {bbox!r}")
        x, y, bw, bh = (_number(f"{where}.bbox[{k}]", v) for k, v in enumerate(bbox))
        box = (x, y, x + bw, y + bh)
        try:
            check_positive_area(box)
        except ValueError as e:
            raise FormatError(f"{where}.bbox", str(e)) from None
        images[a["image_id"]].boxes.append(LabeledBox(box, categories[a["category_id"]]))
    return list(images.values())


def parse_names(text: str) -> list[str]:
    """A YOLO class-names file (``classes.txt``, ``obj.names``): one name a line, index = line."""
    names = [line.strip() for line in text.splitlines()]
    while names and not names[-1]:
        names.pop()
    if not names:
        raise FormatError("classes", "no class names")
    return [_label(f"classes line {i + 1}", n) for i, n in enumerate(names)]


def parse_yolo(text: str, names: Sequence[str], where: str) -> list[tuple[str, tuple[float, float, float, float]]]:
    """A YOLO label file: ``class cx cy w h`` a line, normalised to [0, 1]."""
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        at = f"{where} line {n}"
        if len(parts) != 5:
            raise FormatError(at, f"expected 'class cx cy w h', got {line.strip()!r}")
        try:
            cls = int(parts[0])
            cx, cy, w, h = (float(p) for p in parts[1:])
        except ValueError:
            raise FormatError(at, f"expected an integer class and four numbers, got {line.strip()!r}") from None
        if not 0 <= cls < len(names):
            raise FormatError(at, f"class {cls} is not in the {len(names)} class names")
        if not all(math.isfinite(v) for v in (cx, cy, w, h)) or w <= 0 or h <= 0:
            raise FormatError(at, f"needs finite numbers and a positive width and height, got {line.strip()!r}")
        out.append((names[cls], (cx, cy, w, h)))
    return out


def yolo_to_pixels(cxcywh: tuple[float, float, float, float], width: int, height: int) -> tuple[float, ...]:
    cx, cy, w, h = cxcywh
    corners = ((cx - w / 2) * width, (cy - h / 2) * height, (cx + w / 2) * width, (cy + h / 2) * height)
    return tuple(round(c, 4) for c in corners)  # 0.5 - 1.0 / 2 must give 0, not -1e-17


def check_import_boxes(image: ParsedImage, boxes: Sequence[LabeledBox], width: int, height: int) -> None:
    """The same rules as the operator's boxes: at most 50, inside the image."""
    if len(boxes) > MAX_BOXES:
        raise FormatError(image.where, f"{len(boxes)} boxes, at most {MAX_BOXES} per image")
    for i, b in enumerate(boxes):
        x1, y1, x2, y2 = b.box
        if x1 < 0 or y1 < 0 or x2 > width or y2 > height:
            raise FormatError(f"{image.where} box {i}", f"{[round(c, 2) for c in b.box]} is not inside "
                                                        f"the {width}x{height} image {image.file_name!r}")
