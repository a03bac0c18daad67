"""Detection data sets, YOLO and COCO: one parser for the mission replay, the detector's training and
the operator UI's import, so the three read the same file as the same boxes.

Two layers.  The *parsers* (:func:`parse_data_yaml`, :func:`parse_class_names`,
:func:`parse_yolo_labels`, :func:`parse_coco`) turn file contents into class indices and box
corners and report every problem as a :class:`FormatError` naming the place (``a.txt line 3``,
``annotations[2].bbox``).  What happens to a problem is the caller's choice: by default it is
raised; given ``skip``, the parser hands the error over and goes on without that row, image or
annotation.  The *loader* (:func:`load_dataset`) reads a YOLO folder or a COCO file from disk
with image sizes from the file headers (:func:`shared.data.images.image_size`, nothing is
decoded), skipping bad rows with a warning (``strict=True`` raises instead); the UI import
(``services/annotator_ui/formats.py``) raises, because a bad file there must change nothing.

Rules both sides share: a YOLO row is ``class cx cy w h`` (normalised to 0..1) or a segmentation
polygon ``class x1 y1 x2 y2 x3 y3 ...``, which becomes its bounding box (see
:func:`parse_yolo_labels`); blank lines and ``#`` comments are skipped; the class must be an index
into the class names.  ``data.yaml`` is read by PyYAML (``yaml.safe_load``).
"""
from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import yaml

from shared.data.images import image_size

__all__ = [
    "Box",
    "CocoFile",
    "CocoImage",
    "Dataset",
    "DatasetImage",
    "FormatError",
    "YoloBox",
    "load_dataset",
    "parse_class_names",
    "parse_coco",
    "parse_data_yaml",
    "parse_yolo_labels",
    "yolo_pixels",
]

#: (class index, x1, y1, x2, y2) in source-image pixels (continuous coords: pixel i spans [i, i+1]).
Box = tuple[int, float, float, float, float]

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
_SPLIT_ORDER = ("train", "valid", "val", "test")
_SHOWN = 60  # characters of a bad label line quoted in its error


class FormatError(ValueError):
    """A problem in an annotation file; ``where`` names the place (``a.txt line 2``, ``images[3].file_name``)."""

    def __init__(self, where: str, message: str):
        self.where = where
        self.message = message
        super().__init__(f"{where}: {message}")


#: What a parser does with the problem of one row, image or annotation: ``None`` raises it; a
#: callable receives the error and the parser goes on without that item.
Skip = Callable[[FormatError], None] | None
#: An extra rule for every box (corners ``x1, y1, x2, y2``): raises ``ValueError`` to refuse it.
CheckBox = Callable[[tuple[float, float, float, float]], None] | None


def _report(err: FormatError, skip: Skip) -> None:
    if skip is None:
        raise err
    skip(err)


def _is_id(v: Any) -> bool:
    return isinstance(v, (int, str)) and not isinstance(v, bool)


# ----------------------------------------------------------------------------------------------
# Data set model
# ----------------------------------------------------------------------------------------------
@dataclass
class DatasetImage:
    """One source photo: its path, stored pixel size and boxes ``(cls, x1, y1, x2, y2)`` in pixels."""

    path: Path
    width: int
    height: int
    boxes: list[Box] = field(default_factory=list)
    split: str = ""


@dataclass
class Dataset:
    """A detection data set reduced to what the replay and the training need.

    ``warnings`` lists every problem that was worked around (malformed label lines, unreadable
    images, ...); ``skipped`` counts images left out because they could not be read.
    """

    class_names: list[str]
    images: list[DatasetImage]
    root: Path | None = None
    format: str = ""  # "yolo" | "coco" | "synthetic"
    warnings: list[str] = field(default_factory=list)
    skipped: int = 0
    dropped_boxes: int = 0  # zero-size boxes in the labels (harmless; counted, not warned)
    scenes: list[dict] | None = None  # synthetic only: one render spec per image

    def __len__(self) -> int:
        return len(self.images)

    def summary(self) -> str:
        n_boxes = sum(len(im.boxes) for im in self.images)
        return (f"{self.format or 'data set'} {self.root}: {len(self.images)} images, {n_boxes} boxes, "
                f"{len(self.class_names)} classes, {self.skipped} images skipped, {self.dropped_boxes} empty boxes "
                f"dropped, {len(self.warnings)} warnings")


# ----------------------------------------------------------------------------------------------
# Class names: data.yaml (PyYAML) and one-name-a-line files
# ----------------------------------------------------------------------------------------------
def _class_index(key: Any) -> int | None:
    """A ``names:`` mapping key as a class index: ``0`` or ``'0'``; None for anything else."""
    if isinstance(key, int) and not isinstance(key, bool):
        return key
    if isinstance(key, str) and key.strip().isdigit():
        return int(key)
    return None


def parse_data_yaml(text: str, where: str = "data.yaml", skip: Skip = None) -> tuple[list[str] | None, int | None]:
    """``(names, nc)`` from a YOLO ``data.yaml``; ``(None, nc)`` if it has no ``names``.

    ``names`` is a list (``[a, b]`` or ``- a`` lines) or a mapping from class index to name
    (``{0: a, 1: b}`` or ``0: a`` lines) whose indices are exactly 0..n-1.  Every name must be a
    string: YAML reads ``yes``, ``no``, ``on``, ``null`` or ``1.5`` as other types, which would
    silently rename the class, so such a name is an error asking for quotes.  An ``nc`` that
    disagrees with the names is reported (``skip``: the names are used).
    """
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise FormatError(where, f"not valid YAML{at}: {getattr(e, 'problem', None) or e}") from None
    if doc is None:
        return None, None
    if not isinstance(doc, dict):
        raise FormatError(where, f"expected keys such as 'names:' and 'nc:', got a {type(doc).__name__}")
    nc = doc.get("nc")
    if nc is not None and (isinstance(nc, bool) or not isinstance(nc, int) or nc < 0):
        raise FormatError(f"{where} nc", f"expected a number of classes, got {nc!r}")
    raw = doc.get("names")
    if raw is None:
        return None, nc
    if isinstance(raw, list):
        pairs = list(enumerate(raw))
    elif isinstance(raw, dict):
        index = {_class_index(k): v for k, v in raw.items()}
        if None in index or sorted(index) != list(range(len(raw))):  # type: ignore[type-var]
            raise FormatError(f"{where} names", f"a mapping needs the class indices 0..{len(raw) - 1} as keys, "
                                                f"got {list(raw)}")
        pairs = sorted(index.items())  # type: ignore[arg-type]
    else:
        raise FormatError(f"{where} names", f"expected a list or a mapping of class index to name, "
                                            f"got {type(raw).__name__} {raw!r}")
    if not pairs:
        raise FormatError(f"{where} names", "no class names")
    for k, v in pairs:
        if not isinstance(v, str) or not v.strip():
            raise FormatError(f"{where} names[{k}]", f"expected a class name, got {type(v).__name__} {v!r} "
                                                     f"(write a name YAML reads otherwise in quotes: 'no')")
    names = [v for _, v in pairs]
    if nc is not None and nc != len(names):
        _report(FormatError(f"{where} nc", f"{nc} but names lists {len(names)} classes"), skip)
    return names, nc


def parse_class_names(text: str, where: str = "classes", check_name: Callable[[str], str] | None = None) -> list[str]:
    """A YOLO class-names file (``classes.txt``, ``obj.names``): one name a line, class k = line k+1.

    Trailing blank lines are ignored; a blank line before a name is an error (dropping it would
    shift every later class).  ``check_name`` may refuse (``ValueError``) or normalise a name.
    """
    lines = [line.strip() for line in text.splitlines()]
    while lines and not lines[-1]:
        lines.pop()
    if not lines:
        raise FormatError(where, "no class names")
    names = []
    for i, name in enumerate(lines):
        if not name:
            raise FormatError(f"{where} line {i + 1}", "empty, but line k is class k-1: every line up to the "
                                                       "last name needs a name")
        if check_name is not None:
            try:
                name = check_name(name)
            except ValueError as e:
                raise FormatError(f"{where} line {i + 1}", str(e)) from None
        names.append(name)
    return names


# ----------------------------------------------------------------------------------------------
# YOLO label files
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class YoloBox:
    """One row of a YOLO label file: its class index and box corners ``(x1, y1, x2, y2)`` as
    fractions of the image (not clipped); ``polygon`` if the row was a segmentation polygon."""

    cls: int
    box: tuple[float, float, float, float]
    line: int
    polygon: bool = False


def _yolo_row(line: str, n_classes: int | None, ln: int) -> YoloBox:
    parts = line.split()
    n = len(parts)
    if n != 5 and (n < 7 or n % 2 == 0):
        raise ValueError(f"expected 'class cx cy w h' or a polygon 'class x1 y1 x2 y2 x3 y3 ...', got {n} values")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if not vals or not all(math.isfinite(v) for v in vals):
        raise ValueError("expected an integer class and finite numbers")
    if vals[0] != int(vals[0]) or vals[0] < 0:
        raise ValueError(f"class {parts[0]} is not a class index (0, 1, 2, ...)")
    c = int(vals[0])
    if n_classes is not None and c >= n_classes:
        raise ValueError(f"class {c} is not in the {n_classes} class names")
    if n == 5:
        cx, cy, bw, bh = vals[1:]
        return YoloBox(c, (cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2), ln)
    # A segmentation polygon (Ultralytics' segment labels) becomes its bounding box, as detection
    # training does with such labels: the object is kept, only its outline is not; refusing the
    # row would throw away a label file (or a whole data set) whose objects are all there.
    xs, ys = vals[1::2], vals[2::2]
    return YoloBox(c, (min(xs), min(ys), max(xs), max(ys)), ln, polygon=True)


def parse_yolo_labels(text: str, n_classes: int | None, where: str, skip: Skip = None,
                      check_box: CheckBox = None) -> list[YoloBox]:
    """The rows of a YOLO label file, normalised ``class cx cy w h`` or polygon ``class x1 y1 ... xn yn``
    (n >= 3 points; a polygon becomes its bounding box).

    Blank lines and lines starting with ``#`` are skipped.  A bad row (wrong number of values,
    not a number, a class that is not an index below ``n_classes`` when that is known, or one
    ``check_box`` refuses) is a :class:`FormatError` at ``<where> line <n>``, raised or, with
    ``skip``, handed over and left out.  Zero-size boxes are returned: whether they are an error
    (the UI import) or dropped (the loader) is the caller's rule.
    """
    rows: list[YoloBox] = []
    for ln, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        try:
            row = _yolo_row(line, n_classes, ln)
            if check_box is not None:
                check_box(row.box)
        except ValueError as e:
            problem = str(e)
        else:
            rows.append(row)
            continue
        shown = line if len(line) <= _SHOWN else line[:_SHOWN] + "..."
        _report(FormatError(f"{where} line {ln}", f"{problem}: {shown!r}"), skip)
    return rows


def yolo_pixels(row: YoloBox, width: int, height: int) -> tuple[float, float, float, float]:
    """A row's corners in pixels of a ``width`` x ``height`` image (not clipped)."""
    x1, y1, x2, y2 = row.box
    return x1 * width, y1 * height, x2 * width, y2 * height


# ----------------------------------------------------------------------------------------------
# COCO files
# ----------------------------------------------------------------------------------------------
@dataclass
class CocoImage:
    """One entry of a COCO file's ``images`` with its boxes ``(cls, x1, y1, x2, y2)`` in pixels as the
    file says (not clipped); ``width``/``height`` are None where the file leaves them out."""

    id: int | str
    file_name: str
    where: str
    width: int | None = None
    height: int | None = None
    boxes: list[Box] = field(default_factory=list)


@dataclass
class CocoFile:
    """``class_names[k]``: the category with the k-th smallest id; ``skipped``: images left out (``skip``)."""

    class_names: list[str]
    images: list[CocoImage]
    skipped: int = 0


def _finite(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise FormatError(where, f"expected a finite number, got {v!r}")
    return float(v)


def _list(data: dict, key: str, where: str, required: bool = False) -> list:
    v = data.get(key)
    if v is None and not required:
        return []
    if not isinstance(v, list):
        raise FormatError(where, "missing (a COCO file has a list of images)" if v is None
                          else f"expected a list, got {type(v).__name__}")
    return v


def parse_coco(data: Any, source: str = "", skip: Skip = None, check_name: Callable[[str], str] | None = None,
               check_box: CheckBox = None) -> CocoFile:
    """The categories and images of a COCO detection file (already read as JSON) with their boxes.

    ``images`` must be a list; ``categories`` and ``annotations`` may be absent.  Categories
    need an ``id`` (integer or string, each once) and a string ``name`` (``check_name`` may refuse
    or normalise it); their problems are always raised.  An image needs an ``id`` (integer or
    string, each once), a ``file_name`` and, if given, positive integer ``width``/``height``; an
    annotation needs the ``image_id`` of an image of the file, a ``category_id`` of a category and
    ``bbox = [x, y, w, h]`` of finite numbers (``check_box`` may refuse the corners).  Their
    problems are raised or, with ``skip``, handed over and the item left out (annotations of a
    left-out image go with it).  ``source`` prefixes every place named (the file's path).
    """
    def at(place: str) -> str:
        return f"{source} {place}" if source else place

    if not isinstance(data, dict):
        raise FormatError(source or "coco", f"expected a JSON object, got {type(data).__name__}")
    cats: dict[int | str, str] = {}
    for i, c in enumerate(_list(data, "categories", at("categories"))):
        if not isinstance(c, dict) or not _is_id(c.get("id")):
            raise FormatError(at(f"categories[{i}]"), "expected an object with id and name")
        name = c.get("name")
        if not isinstance(name, str):
            raise FormatError(at(f"categories[{i}].name"), f"expected a string, got {type(name).__name__}")
        if check_name is not None:
            try:
                name = check_name(name)
            except ValueError as e:
                raise FormatError(at(f"categories[{i}].name"), str(e)) from None
        if c["id"] in cats:
            raise FormatError(at(f"categories[{i}].id"), f"{c['id']!r} appears twice")
        cats[c["id"]] = name
    order = sorted(cats, key=lambda k: (isinstance(k, str), k))
    cat_index = {k: i for i, k in enumerate(order)}

    images: dict[int | str, CocoImage] = {}
    left_out: set[int | str] = set()  # ids of images left out (``skip``): their annotations go with them
    n_left_out = 0
    for i, im in enumerate(_list(data, "images", at("images"), required=True)):
        where = at(f"images[{i}]")
        try:
            if not isinstance(im, dict) or not _is_id(im.get("id")):
                raise FormatError(where, "expected an object with id and file_name")
            name = im.get("file_name")
            if not isinstance(name, str) or not name:
                raise FormatError(f"{where}.file_name", f"expected a file name, got {name!r}")
            for k in ("width", "height"):
                v = im.get(k)
                if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v <= 0):
                    raise FormatError(f"{where}.{k}", f"expected a positive integer, got {v!r}")
            if im["id"] in images:
                raise FormatError(f"{where}.id", f"{im['id']!r} appears twice")
        except FormatError as e:
            _report(e, skip)
            n_left_out += 1
            if isinstance(im, dict) and _is_id(im.get("id")) and im["id"] not in images:
                left_out.add(im["id"])
            continue
        images[im["id"]] = CocoImage(im["id"], name, where, im.get("width"), im.get("height"))

    for i, a in enumerate(_list(data, "annotations", at("annotations"))):
        where = at(f"annotations[{i}]")
        try:
            if not isinstance(a, dict):
                raise FormatError(where, "expected an object")
            iid, cid = a.get("image_id"), a.get("category_id")
            if not _is_id(iid) or iid not in images:
                if _is_id(iid) and iid in left_out:
                    continue
                raise FormatError(f"{where}.image_id", f"{iid!r} is no image of the file")
            if not _is_id(cid) or cid not in cats:
                raise FormatError(f"{where}.category_id", f"{cid!r} is no category of the file")
            bbox = a.get("bbox")
            if not isinstance(bbox, list) or len(bbox) != 4:
                raise FormatError(f"{where}.bbox", f"expected [x, y, width, height], got {bbox!r}")
            x, y, bw, bh = (_finite(f"{where}.bbox[{k}]", v) for k, v in enumerate(bbox))
            corners = (x, y, x + bw, y + bh)
            if check_box is not None:
                try:
                    check_box(corners)
                except ValueError as e:
                    raise FormatError(f"{where}.bbox", str(e)) from None
        except FormatError as e:
            _report(e, skip)
            continue
        images[iid].boxes.append((cat_index[cid], *corners))
    return CocoFile([cats[k] for k in order], list(images.values()), n_left_out)


# ----------------------------------------------------------------------------------------------
# Loading from disk
# ----------------------------------------------------------------------------------------------
def load_dataset(path: str | Path, splits: Sequence[str] | None = None, images_dir: str | Path | None = None,
                 strict: bool = False) -> Dataset:
    """Load a YOLO directory or a COCO JSON file (auto-detected).

    ``splits`` (YOLO): which split folders to use, in the given order; default all available in
    the order train, valid (or val), test.  ``images_dir`` (COCO): where ``file_name`` is
    relative to; default the JSON's directory (falling back to its ``images/`` or ``frames/``
    subfolder, which is where :meth:`MissionReplay.write_frames` puts them).

    Malformed label lines / annotations are *skipped* and recorded in ``Dataset.warnings`` (a
    single ``UserWarning`` summarises them) -- one bad line in a 600-image set should not stop a
    demo.  ``strict=True`` turns them into :class:`FormatError` (a ``ValueError``) instead.  A
    missing path raises ``FileNotFoundError``; an unrecognised layout, a bad ``data.yaml`` or
    class-names file raises ``ValueError``; unreadable images are skipped and counted in
    ``Dataset.skipped``.  Boxes are clipped to the image; boxes that are empty then are counted
    in ``Dataset.dropped_boxes``.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"data set not found: {path}")
    if path.is_file():
        if path.suffix.lower() == ".json":
            ds = _load_coco(path, images_dir, strict)
        elif path.name.lower() in ("data.yaml", "data.yml"):
            ds = _load_yolo(path.parent, splits, strict)
        else:
            raise ValueError(f"{path}: not a data set (expected a YOLO directory, data.yaml or a COCO .json)")
    else:
        if _looks_like_yolo(path):
            ds = _load_yolo(path, splits, strict)
        else:
            jsons = sorted(path.glob("*.json"))
            if len(jsons) == 1:
                ds = _load_coco(jsons[0], images_dir, strict)
            else:
                raise ValueError(
                    f"{path}: not a YOLO data set (no data.yaml / split folders with images/) "
                    f"and not a COCO directory ({len(jsons)} .json files; pass the JSON path)")
    if ds.warnings:
        warnings.warn(f"{ds.root}: {len(ds.warnings)} problem(s) worked around, e.g. {ds.warnings[0]}",
                      UserWarning, stacklevel=2)
    if not ds.images:
        raise ValueError(f"{path}: no readable images ({ds.skipped} skipped)")
    return ds


def _skipper(strict: bool, warn: list[str], suffix: str = " (skipped)") -> Skip:
    return None if strict else (lambda e: warn.append(f"{e}{suffix}"))


def _read_text(p: Path) -> str:
    return p.read_text(encoding="utf-8-sig", errors="replace")


def _looks_like_yolo(root: Path) -> bool:
    if (root / "data.yaml").is_file() or (root / "data.yml").is_file():
        return True
    if (root / "images").is_dir():
        return True
    return any((root / s / "images").is_dir() for s in _SPLIT_ORDER)


def _yolo_class_names(root: Path, strict: bool, warn: list[str]) -> tuple[list[str] | None, int | None]:
    """Class names from ``data.yaml`` (or ``data.yml``), else ``classes.txt``/``names``/``obj.names``."""
    nc = None
    for y in (root / "data.yaml", root / "data.yml"):
        if y.is_file():
            names, nc = parse_data_yaml(_read_text(y), str(y), _skipper(strict, warn, "; using the names"))
            if names is not None:
                return names, nc
            break
    for fb in ("classes.txt", "names", "obj.names", "classes.names"):
        p = root / fb
        if p.is_file():
            return parse_class_names(_read_text(p), str(p)), nc
    return None, nc


def _yolo_split_dirs(root: Path, splits: Sequence[str] | None) -> list[tuple[str, Path, Path]]:
    """``(split, images_dir, labels_dir)`` for Roboflow (split/images) and Ultralytics (images/split) layouts."""
    found: dict[str, tuple[Path, Path]] = {}
    for s in _SPLIT_ORDER:
        if (root / s / "images").is_dir():
            found[s] = (root / s / "images", root / s / "labels")
        elif (root / "images" / s).is_dir():
            found[s] = (root / "images" / s, root / "labels" / s)
    if not found and (root / "images").is_dir():
        found[""] = (root / "images", root / "labels")
    if not found:
        raise ValueError(f"{root}: no image folders (expected train/images, valid/images, test/images or images/)")
    if splits is None:
        order = list(found)
    else:
        order = []
        for s in splits:
            key = s if s in found else ("val" if s == "valid" and "val" in found else
                                        "valid" if s == "val" and "valid" in found else None)
            if key is None:
                raise ValueError(f"{root}: split {s!r} not found (available: {', '.join(found) or 'none'})")
            order.append(key)
    return [(s, *found[s]) for s in order]


def _clipped(boxes: Sequence[Box], w: int, h: int, dropped: list[int]) -> list[Box]:
    """Boxes clipped to a ``w`` x ``h`` image; the ones left empty are counted in ``dropped[0]``."""
    out: list[Box] = []
    for c, x1, y1, x2, y2 in boxes:
        x1, x2 = (min(max(v, 0.0), float(w)) for v in (x1, x2))
        y1, y2 = (min(max(v, 0.0), float(h)) for v in (y1, y2))
        if x2 - x1 <= 0 or y2 - y1 <= 0:
            dropped[0] += 1  # e.g. "4 0.58 0.29 0 0" in the aquarium set: not an error
        else:
            out.append((c, x1, y1, x2, y2))
    return out


def _load_yolo(root: Path, splits: Sequence[str] | None, strict: bool) -> Dataset:
    warn: list[str] = []
    names, nc = _yolo_class_names(root, strict, warn)
    n_classes = len(names) if names is not None else nc
    skip = _skipper(strict, warn)
    images: list[DatasetImage] = []
    skipped = 0
    dropped = [0]
    for split, img_dir, lab_dir in _yolo_split_dirs(root, splits):
        files = sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_EXTS and p.is_file())
        for ip in files:
            try:
                w, h = image_size(ip)
            except (OSError, ValueError) as e:
                skipped += 1
                warn.append(f"{ip}: unreadable image skipped ({e})")
                continue
            lp = lab_dir / (ip.stem + ".txt")
            rows = parse_yolo_labels(_read_text(lp), n_classes, str(lp), skip) if lp.is_file() else []
            boxes = _clipped([(r.cls, *yolo_pixels(r, w, h)) for r in rows], w, h, dropped)
            images.append(DatasetImage(ip, w, h, boxes, split))
    if names is None:
        top = max((b[0] for im in images for b in im.boxes), default=-1)
        names = [f"class_{i}" for i in range(max(top + 1, nc or 0))]
        warn.append(f"{root}: no class names (data.yaml/classes.txt); using {names[:3]}...")
    return Dataset(list(names), images, root, "yolo", warn, skipped, dropped[0])


def _load_coco(jp: Path, images_dir: str | Path | None, strict: bool) -> Dataset:
    try:
        data = json.loads(jp.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{jp}: invalid JSON ({e})") from None
    warn: list[str] = []
    coco = parse_coco(data, str(jp), _skipper(strict, warn))
    if images_dir is not None:
        bases = [Path(images_dir)]
        if not bases[0].is_dir():
            raise FileNotFoundError(f"COCO image folder not found: {bases[0]}")
    else:
        bases = [jp.parent, jp.parent / "images", jp.parent / "frames"]
    images: list[DatasetImage] = []
    skipped, dropped = coco.skipped, [0]
    for im in coco.images:
        ip = next((b / im.file_name for b in bases if (b / im.file_name).is_file()), bases[0] / im.file_name)
        try:
            hw = image_size(ip)
        except (OSError, ValueError) as e:
            skipped += 1
            warn.append(f"{ip}: unreadable image skipped ({e})")
            continue  # its annotations go with it
        w, h = im.width or hw[0], im.height or hw[1]
        if (w, h) != hw:
            warn.append(f"{ip}: JSON says {w}x{h}, file is {hw[0]}x{hw[1]}; using the JSON size")
        images.append(DatasetImage(ip, w, h, _clipped(im.boxes, w, h, dropped), ""))
    return Dataset(coco.class_names, images, jp, "coco", warn, skipped, dropped[0])
