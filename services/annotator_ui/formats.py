"""COCO and YOLO, the formats of ``GET /api/export/coco`` and ``POST /api/import``. Pure functions.

Export: every annotated scene is a COCO image whose ``file_name`` is the scene's image file
relative to the base data directory (``images/robot1/0000000042.jpg``), ``id`` the scene id;
each box is a COCO annotation (``bbox = [x, y, w, h]`` in pixels); every class is a category.
Import reads the same (COCO from any tool), or YOLO label files (``class cx cy w h``, normalised,
or a segmentation polygon ``class x1 y1 x2 y2 x3 y3 ...``, which becomes its bounding box) with a
class-names file.  The files are parsed by :mod:`shared.data.datasets`, the parser the mission
replay and the detector's training read data sets with, so an imported file gives the boxes they
would; on top, the import applies the operator's rules (labels, a positive area, inside the
image, at most 50 boxes) and refuses a file at its first problem.  Errors are
:class:`~shared.data.datasets.FormatError` naming the place (``annotations[3].bbox``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

from services.base.store import LabeledBox, StoredAnnotation
from services.annotator_ui.models import MAX_BOXES, check_label, check_positive_area
from shared.data.datasets import FormatError, YoloBox, parse_class_names, parse_yolo_labels, yolo_pixels
from shared.data.datasets import parse_coco as parse_coco_file


@dataclass
class ParsedImage:
    """One image of an annotation file, before it is matched with its image data."""
    file_name: str
    where: str                               # e.g. "images[2]" or "labels/img7.txt", for error messages
    width: int | None = None                 # as the file says (COCO); None: take the image's
    height: int | None = None
    boxes: list[LabeledBox] = field(default_factory=list)           # pixels (COCO)
    normalized: list[tuple[str, YoloBox]] = field(default_factory=list)  # YOLO: label, row (fractions of the image)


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
def parse_coco(data: Any) -> list[ParsedImage]:
    """The images of a COCO detection file with their boxes (pixels, ``[x1, y1, x2, y2]``)."""
    coco = parse_coco_file(data, check_name=check_label, check_box=check_positive_area)
    return [ParsedImage(im.file_name, im.where, im.width, im.height,
                        [LabeledBox((x1, y1, x2, y2), coco.class_names[c]) for c, x1, y1, x2, y2 in im.boxes])
            for im in coco.images]


def parse_names(text: str) -> list[str]:
    """A YOLO class-names file (``classes.txt``, ``obj.names``): one name a line, index = line."""
    return parse_class_names(text, "classes", check_name=check_label)


def parse_yolo(text: str, names: Sequence[str], where: str) -> list[tuple[str, YoloBox]]:
    """A YOLO label file: ``class cx cy w h`` (normalised to [0, 1]) or a polygon a line, with each row's label."""
    return [(names[r.cls], r) for r in parse_yolo_labels(text, len(names), where, check_box=check_positive_area)]


def yolo_to_pixels(row: YoloBox, width: int, height: int) -> tuple[float, ...]:
    return tuple(round(c, 4) for c in yolo_pixels(row, width, height))  # 0.5 - 1.0 / 2 must give 0, not -1e-17


def check_import_boxes(image: ParsedImage, boxes: Sequence[LabeledBox], width: int, height: int) -> None:
    """The same rules as the operator's boxes: at most 50, inside the image."""
    if len(boxes) > MAX_BOXES:
        raise FormatError(image.where, f"{len(boxes)} boxes, at most {MAX_BOXES} per image")
    for i, b in enumerate(boxes):
        x1, y1, x2, y2 = b.box
        if x1 < 0 or y1 < 0 or x2 > width or y2 > height:
            raise FormatError(f"{image.where} box {i}", f"{[round(c, 2) for c in b.box]} is not inside "
                                                        f"the {width}x{height} image {image.file_name!r}")
