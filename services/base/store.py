"""The base station's durable store: one SQLite database (WAL) and the images as files.

Layout under the data directory (``[base] data_dir``)::

    base.sqlite                      scenes, verdicts, annotations, boxes, classes, robot state,
                                     the per-robot feedback log and its acks
    images/{robot}/{seq:010d}.jpg    the scene JPEGs exactly as the robot sent them
    images/_import/{seq}.{ext}       images that came with ``POST /api/import``

Two processes share it: the inbox writes scenes and robot state, the UI writes verdicts and
annotations. WAL lets readers and one writer work at once; ``busy_timeout`` makes a writer wait
for the other instead of failing. Every change that belongs together is one transaction, so a
crash or a rejected request never leaves half of it behind. A scene's JPEG is written (fsync,
atomic rename) before its row is committed, and the row is committed before the inbox acks it.

One :class:`Store` may be used from several threads (the UI's thread pool): one connection,
one lock.
"""
from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

from shared.wire.protocol import Scene

DB_NAME = "base.sqlite"
SCHEMA_VERSION = 2             # 2: the feedback log (fseq per robot), its acks, meta
IMPORT_ROBOT = "_import"        # the "robot" of imported images (a valid id that no robot uses)
STATUSES = ("pending", "interesting", "uninteresting")

SCHEMA = """
CREATE TABLE IF NOT EXISTS scenes (
    id INTEGER PRIMARY KEY AUTOINCREMENT,  -- arrival order; the API's scene id
    robot TEXT NOT NULL,
    seq INTEGER NOT NULL,                  -- the robot's scene number
    stamp REAL NOT NULL,                   -- when the robot took it (unix s)
    received REAL NOT NULL,                -- when the base stored it
    score REAL NOT NULL,
    memory_score REAL NOT NULL,
    source TEXT NOT NULL,                  -- memory | detector | memory+detector | import
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    image TEXT NOT NULL,                   -- file path relative to the data directory
    boxes TEXT NOT NULL,                   -- the robot detector's boxes, JSON [{box, label, score}]
    head_version INTEGER NOT NULL,
    frame_seq INTEGER NOT NULL,
    status TEXT NOT NULL DEFAULT 'pending' CHECK (status IN ('pending', 'interesting', 'uninteresting')),
    origin TEXT NOT NULL DEFAULT 'robot',  -- robot | import
    copies INTEGER NOT NULL DEFAULT 1,     -- how often it arrived (re-sends are stored once)
    UNIQUE (robot, seq)
);
CREATE INDEX IF NOT EXISTS scenes_queue ON scenes (status, score DESC, stamp, id);
CREATE INDEX IF NOT EXISTS scenes_image ON scenes (image);
CREATE TABLE IF NOT EXISTS verdicts (
    n INTEGER PRIMARY KEY AUTOINCREMENT,   -- decision order (live updates follow it)
    id TEXT NOT NULL UNIQUE,               -- idempotency key; also the Feedback/Annotation id
    scene_id INTEGER NOT NULL UNIQUE REFERENCES scenes (id),
    verdict TEXT NOT NULL CHECK (verdict IN ('interesting', 'uninteresting')),
    stamp REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS feedback (       -- the "uninteresting" verdicts each robot must apply, in order
    robot TEXT NOT NULL,
    fseq INTEGER NOT NULL,                 -- 1, 2, 3, ... per robot, in decision order (Feedback.fseq)
    verdict_id TEXT NOT NULL UNIQUE REFERENCES verdicts (id),
    PRIMARY KEY (robot, fseq)
);
CREATE TABLE IF NOT EXISTS feedback_acks (  -- the highest fseq each robot's filter acknowledged
    robot TEXT PRIMARY KEY,
    acked INTEGER NOT NULL,
    changed REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS classes (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL UNIQUE,
    created REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS annotations (
    id TEXT PRIMARY KEY,
    scene_id INTEGER NOT NULL UNIQUE REFERENCES scenes (id),
    stamp REAL NOT NULL,
    origin TEXT NOT NULL                   -- operator | import
);
CREATE TABLE IF NOT EXISTS boxes (
    n INTEGER PRIMARY KEY AUTOINCREMENT,   -- the COCO annotation id of the export
    annotation_id TEXT NOT NULL REFERENCES annotations (id),
    idx INTEGER NOT NULL,
    class_id INTEGER NOT NULL REFERENCES classes (id),
    x1 REAL NOT NULL, y1 REAL NOT NULL, x2 REAL NOT NULL, y2 REAL NOT NULL,  -- image pixels
    UNIQUE (annotation_id, idx)
);
CREATE TABLE IF NOT EXISTS robots (
    robot TEXT PRIMARY KEY,
    first_seen REAL NOT NULL,
    last_seen REAL NOT NULL                -- last scene or status received from it
);
CREATE TABLE IF NOT EXISTS robot_status (  -- the latest Status of every (robot, service)
    robot TEXT NOT NULL,
    service TEXT NOT NULL,
    stamp REAL NOT NULL,
    received REAL NOT NULL,
    fps REAL NOT NULL,
    counters TEXT NOT NULL,                -- JSON
    PRIMARY KEY (robot, service)
);
CREATE TABLE IF NOT EXISTS liveliness (    -- liveliness tokens as the inbox saw them
    robot TEXT NOT NULL,
    service TEXT NOT NULL,
    alive INTEGER NOT NULL,
    changed REAL NOT NULL,
    PRIMARY KEY (robot, service)
);
CREATE TABLE IF NOT EXISTS services (      -- heartbeats of the base's own processes
    name TEXT PRIMARY KEY,
    pid INTEGER NOT NULL,
    started REAL NOT NULL,
    beat REAL NOT NULL,
    counters TEXT NOT NULL
);
"""


class StoreError(Exception):
    """Base of the store's refusals; the message says what is wrong."""


class SceneNotFound(StoreError):
    pass


class VerdictConflict(StoreError):
    """The scene already has a different verdict (one verdict per scene)."""


# ---------------------------------------------------------------------------------------------
# Records
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StoredScene:
    id: int
    robot: str
    seq: int
    stamp: float
    received: float
    score: float
    memory_score: float
    source: str
    width: int
    height: int
    image: str
    boxes: list
    head_version: int
    frame_seq: int
    status: str
    origin: str
    copies: int


@dataclass(frozen=True)
class LabeledBox:
    box: tuple[float, float, float, float]   # x1, y1, x2, y2 in image pixels
    label: str


@dataclass(frozen=True)
class StoredAnnotation:
    id: str
    scene_id: int
    robot: str
    seq: int
    image: str
    width: int
    height: int
    stamp: float
    origin: str
    boxes: list[LabeledBox]


@dataclass(frozen=True)
class StoredVerdict:
    id: str
    scene_id: int
    verdict: str
    stamp: float


@dataclass(frozen=True)
class Decision:
    verdict: StoredVerdict
    annotation: StoredAnnotation | None
    repeated: bool                            # True: this verdict was already stored


@dataclass(frozen=True)
class ImportItem:
    """One image of an import: an existing scene, or new image bytes; and its boxes."""
    file_name: str
    boxes: list[LabeledBox]
    scene_id: int | None = None               # an already stored scene ...
    data: bytes | None = None                 # ... or a new image file
    ext: str = "jpg"
    width: int = 0
    height: int = 0


@dataclass
class ImportOutcome:
    scenes_created: int = 0
    scenes_matched: int = 0
    annotations: list[StoredAnnotation] = field(default_factory=list)
    classes_created: list[str] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)   # (file_name, reason)


@dataclass(frozen=True)
class Cursor:
    """How far a live view has seen: the last scene id and the last decision number."""
    scene: int = 0
    verdict: int = 0


def same_boxes(a: Sequence[LabeledBox], b: Sequence[LabeledBox], tol: float = 1e-3) -> bool:
    """Equal box lists (same order, labels, coordinates within ``tol``)."""
    return len(a) == len(b) and all(
        x.label == y.label and all(abs(p - q) <= tol for p, q in zip(x.box, y.box)) for x, y in zip(a, b))


def import_seq(data: bytes) -> int:
    """An imported image's seq: from its content, so importing it again finds the same scene."""
    return int(hashlib.sha256(data).hexdigest()[:12], 16)


def import_annotation_id(robot: str, seq: int, boxes: Sequence[LabeledBox]) -> str:
    canon = json.dumps([[round(c, 3) for c in b.box] + [b.label] for b in boxes])
    return "import-" + hashlib.sha256(f"{robot}/{seq}:{canon}".encode()).hexdigest()[:24]


def write_file_durably(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that after return it survives a crash (tmp, fsync, rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


# ---------------------------------------------------------------------------------------------
# The store
# ---------------------------------------------------------------------------------------------
class Store:
    def __init__(self, data_dir: str | os.PathLike, busy_timeout_s: float = 10.0):
        self.root = Path(data_dir)
        self.root.mkdir(parents=True, exist_ok=True)
        self.path = self.root / DB_NAME
        self._lock = threading.RLock()
        self.db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False,
                                  timeout=busy_timeout_s)
        self.db.row_factory = sqlite3.Row
        self.db.execute(f"PRAGMA busy_timeout={int(busy_timeout_s * 1000)}")
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")  # an ack promises the scene survives a power cut
        self.db.execute("PRAGMA foreign_keys=ON")
        with self._lock:
            self.db.executescript(SCHEMA)
            self.db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        with self._tx():
            row = self.db.execute("SELECT value FROM meta WHERE key = 'feedback_epoch'").fetchone()
            if row is None:  # a new verdict log: robots that applied another one's fseqs start over
                self.db.execute("INSERT INTO meta VALUES ('feedback_epoch', ?)", (uuid.uuid4().hex,))
            # verdicts stored before the feedback log existed (schema 1) join it in decision order
            for r in self.db.execute(
                    "SELECT v.id, s.robot FROM verdicts v JOIN scenes s ON s.id = v.scene_id WHERE v.verdict ="
                    " 'uninteresting' AND s.robot != ? AND v.id NOT IN (SELECT verdict_id FROM feedback)"
                    " ORDER BY v.n", (IMPORT_ROBOT,)).fetchall():
                self._append_feedback(r["robot"], r["id"])
            self.feedback_epoch = self.db.execute("SELECT value FROM meta WHERE key = 'feedback_epoch'").fetchone()[0]

    def close(self) -> None:
        with self._lock:
            self.db.close()

    def _tx(self):
        return _Transaction(self.db, self._lock)

    # -- scenes (the inbox) ---------------------------------------------------------------
    def scene_image_path(self, robot: str, seq: int) -> str:
        return f"images/{robot}/{seq:010d}.jpg"

    def add_scene(self, scene: Scene, received: float | None = None) -> tuple[int, bool]:
        """Store a scene (JPEG file, then row). Returns ``(scene id, created)``; a scene already
        stored (same robot and seq: a re-send) is not written again, only counted."""
        received = time.time() if received is None else received
        with self._lock:
            row = self.db.execute("SELECT id FROM scenes WHERE robot = ? AND seq = ?",
                                  (scene.robot, scene.seq)).fetchone()
            if row is not None:
                with self._tx():
                    self.db.execute("UPDATE scenes SET copies = copies + 1 WHERE id = ?", (row["id"],))
                    self._seen(scene.robot, received)
                return int(row["id"]), False
            image = self.scene_image_path(scene.robot, scene.seq)
            write_file_durably(self.root / image, scene.jpeg)
            with self._tx():
                cur = self.db.execute(
                    "INSERT INTO scenes (robot, seq, stamp, received, score, memory_score, source, width,"
                    " height, image, boxes, head_version, frame_seq) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                    (scene.robot, scene.seq, scene.stamp, received, scene.score, scene.memory_score,
                     scene.source, scene.width, scene.height, image, json.dumps(scene.boxes),
                     scene.head_version, scene.frame_seq))
                self._seen(scene.robot, received)
            return int(cur.lastrowid), True

    def keep_conflict(self, robot: str, seq: int, stamp: float, payload: bytes) -> Path:
        """Keep aside, as received, a scene that came under a number already used for another one
        (``conflicts/{robot}/{seq}-{stamp in ms}.scene``, the wire message): the scenes table has
        one row per (robot, seq), and the robot cannot tell the two apart in verdicts."""
        path = self.root / "conflicts" / robot / f"{seq:010d}-{round(stamp * 1000)}.scene"
        if not path.exists():  # a re-send of the kept one
            write_file_durably(path, payload)
        return path

    def _seen(self, robot: str, now: float) -> None:
        self.db.execute("INSERT INTO robots (robot, first_seen, last_seen) VALUES (?, ?, ?) "
                        "ON CONFLICT (robot) DO UPDATE SET last_seen = MAX(last_seen, excluded.last_seen)",
                        (robot, now, now))

    def scene(self, scene_id: int) -> StoredScene | None:
        with self._lock:
            row = self.db.execute("SELECT * FROM scenes WHERE id = ?", (scene_id,)).fetchone()
        return _scene(row) if row else None

    def scenes(self, status: str = "pending", robot: str | None = None, limit: int = 100,
               offset: int = 0) -> tuple[int, list[StoredScene]]:
        """``(total, page)``. Pending: the queue order (score high first, ties oldest first);
        decided: latest decision first; all: newest arrival first."""
        if status not in STATUSES + ("all",):
            raise ValueError(f"status: {status!r} not one of {STATUSES + ('all',)}")
        where, args = [], []
        if status != "all":
            where.append("s.status = ?")
            args.append(status)
        if robot is not None:
            where.append("s.robot = ?")
            args.append(robot)
        cond = f"WHERE {' AND '.join(where)}" if where else ""
        order = {"pending": "s.score DESC, s.stamp ASC, s.id ASC", "all": "s.id DESC"}.get(status, "v.n DESC")
        with self._lock:
            total = self.db.execute(f"SELECT COUNT(*) FROM scenes s {cond}", args).fetchone()[0]
            rows = self.db.execute(
                f"SELECT s.* FROM scenes s LEFT JOIN verdicts v ON v.scene_id = s.id {cond} "
                f"ORDER BY {order} LIMIT ? OFFSET ?", args + [limit, offset]).fetchall()
        return int(total), [_scene(r) for r in rows]

    def pending_counts(self) -> dict[str, int]:
        with self._lock:
            rows = self.db.execute("SELECT robot, COUNT(*) FROM scenes WHERE status = 'pending' GROUP BY robot")
            return {r[0]: int(r[1]) for r in rows}

    # -- verdicts and annotations (the UI) ------------------------------------------------
    def verdict(self, scene_id: int) -> StoredVerdict | None:
        with self._lock:
            row = self.db.execute("SELECT * FROM verdicts WHERE scene_id = ?", (scene_id,)).fetchone()
        return StoredVerdict(row["id"], row["scene_id"], row["verdict"], row["stamp"]) if row else None

    def decide(self, scene_id: int, verdict: str, boxes: Sequence[LabeledBox] = (),
               verdict_id: str | None = None, now: float | None = None) -> Decision:
        """Record the operator's verdict (and boxes, if interesting) in one transaction.

        One verdict per scene: the same verdict again (or the same id) returns the stored one
        with ``repeated=True``; a different one raises :class:`VerdictConflict`. Boxes must
        already be checked against the image (``models.boxes_outside_image``).
        """
        if verdict not in ("interesting", "uninteresting"):
            raise ValueError(f"verdict: {verdict!r}")
        if verdict == "uninteresting" and boxes:
            raise ValueError("boxes: only an interesting verdict carries boxes")
        now = time.time() if now is None else now
        boxes = list(boxes)
        with self._tx():
            scene = self.db.execute("SELECT * FROM scenes WHERE id = ?", (scene_id,)).fetchone()
            if scene is None:
                raise SceneNotFound(f"scene {scene_id} not found")
            old = self.db.execute("SELECT * FROM verdicts WHERE scene_id = ?", (scene_id,)).fetchone()
            if old is not None:
                stored = StoredVerdict(old["id"], scene_id, old["verdict"], old["stamp"])
                ann = self._annotation_of_scene(scene_id)
                same = old["verdict"] == verdict and (verdict == "uninteresting"
                                                      or same_boxes(ann.boxes if ann else [], boxes))
                if old["id"] == verdict_id or same:
                    return Decision(stored, ann, repeated=True)
                raise VerdictConflict(f"scene {scene_id} already has the verdict {old['verdict']!r} "
                                      f"(id {old['id']}); a scene gets one verdict")
            vid = verdict_id or uuid.uuid4().hex
            used = self.db.execute("SELECT scene_id FROM verdicts WHERE id = ?", (vid,)).fetchone()
            if used is not None:
                raise VerdictConflict(f"id: {vid!r} is already the verdict of scene {used[0]}")
            self.db.execute("INSERT INTO verdicts (id, scene_id, verdict, stamp) VALUES (?, ?, ?, ?)",
                            (vid, scene_id, verdict, now))
            self.db.execute("UPDATE scenes SET status = ? WHERE id = ?", (verdict, scene_id))
            if verdict == "interesting":
                self._insert_annotation(vid, scene_id, boxes, now, "operator")
            elif scene["robot"] != IMPORT_ROBOT:
                self._append_feedback(scene["robot"], vid)
        return Decision(StoredVerdict(vid, scene_id, verdict, now), self.annotation(vid), repeated=False)

    def _class_id(self, name: str, now: float, created: list[str] | None = None) -> int:
        row = self.db.execute("SELECT id FROM classes WHERE name = ?", (name,)).fetchone()
        if row:
            return int(row[0])
        if created is not None:
            created.append(name)
        return int(self.db.execute("INSERT INTO classes (name, created) VALUES (?, ?)", (name, now)).lastrowid)

    def _insert_annotation(self, ann_id: str, scene_id: int, boxes: Sequence[LabeledBox], now: float,
                           origin: str, created_classes: list[str] | None = None) -> None:
        self.db.execute("INSERT INTO annotations (id, scene_id, stamp, origin) VALUES (?, ?, ?, ?)",
                        (ann_id, scene_id, now, origin))
        for i, b in enumerate(boxes):
            cid = self._class_id(b.label, now, created_classes)
            self.db.execute("INSERT INTO boxes (annotation_id, idx, class_id, x1, y1, x2, y2) "
                            "VALUES (?, ?, ?, ?, ?, ?, ?)", (ann_id, i, cid, *map(float, b.box)))

    _ANNOTATION_SQL = ("SELECT a.*, s.robot, s.seq, s.image, s.width, s.height FROM annotations a "
                       "JOIN scenes s ON s.id = a.scene_id")

    def _boxes(self, ann_id: str) -> list[LabeledBox]:
        rows = self.db.execute("SELECT b.*, c.name FROM boxes b JOIN classes c ON c.id = b.class_id "
                               "WHERE b.annotation_id = ? ORDER BY b.idx", (ann_id,)).fetchall()
        return [LabeledBox((r["x1"], r["y1"], r["x2"], r["y2"]), r["name"]) for r in rows]

    def _annotation_row(self, row) -> StoredAnnotation:
        return StoredAnnotation(row["id"], row["scene_id"], row["robot"], row["seq"], row["image"], row["width"],
                                row["height"], row["stamp"], row["origin"], self._boxes(row["id"]))

    def _annotation_of_scene(self, scene_id: int) -> StoredAnnotation | None:
        row = self.db.execute(f"{self._ANNOTATION_SQL} WHERE a.scene_id = ?", (scene_id,)).fetchone()
        return self._annotation_row(row) if row else None

    def annotation(self, ann_id: str) -> StoredAnnotation | None:
        with self._lock:
            row = self.db.execute(f"{self._ANNOTATION_SQL} WHERE a.id = ?", (ann_id,)).fetchone()
            return self._annotation_row(row) if row else None

    def annotation_of_scene(self, scene_id: int) -> StoredAnnotation | None:
        with self._lock:
            return self._annotation_of_scene(scene_id)

    def annotations(self, robot: str | None = None, limit: int | None = None, offset: int = 0,
                    newest_first: bool = False) -> list[StoredAnnotation]:
        sql, args = self._ANNOTATION_SQL, []
        if robot is not None:
            sql += " WHERE s.robot = ?"
            args.append(robot)
        sql += f" ORDER BY a.rowid {'DESC' if newest_first else 'ASC'} LIMIT ? OFFSET ?"
        args += [-1 if limit is None else limit, offset]
        with self._lock:
            return [self._annotation_row(r) for r in self.db.execute(sql, args).fetchall()]

    def classes(self) -> list[tuple[int, str, int]]:
        """``(id, name, boxes with it)`` by name."""
        with self._lock:
            rows = self.db.execute("SELECT c.id, c.name, COUNT(b.n) FROM classes c LEFT JOIN boxes b "
                                   "ON b.class_id = c.id GROUP BY c.id ORDER BY c.name").fetchall()
        return [(int(r[0]), r[1], int(r[2])) for r in rows]

    # -- the feedback log: every robot's "uninteresting" verdicts, numbered, until acked ----------
    def _append_feedback(self, robot: str, verdict_id: str) -> int:
        """Number a verdict for its robot (inside the caller's transaction: fseqs stay contiguous)."""
        fseq = self.db.execute("SELECT COALESCE(MAX(fseq), 0) + 1 FROM feedback WHERE robot = ?",
                               (robot,)).fetchone()[0]
        self.db.execute("INSERT INTO feedback (robot, fseq, verdict_id) VALUES (?, ?, ?)", (robot, fseq, verdict_id))
        return int(fseq)

    _FEEDBACK_SQL = ("SELECT f.robot, f.fseq, s.seq, v.id, v.scene_id, v.verdict, v.stamp FROM feedback f "
                     "JOIN verdicts v ON v.id = f.verdict_id JOIN scenes s ON s.id = v.scene_id")

    def feedback_entry(self, verdict_id: str) -> tuple[StoredVerdict, str, int, int] | None:
        """``(verdict, robot, scene seq, fseq)`` of a verdict in the feedback log; None if not in it."""
        with self._lock:
            r = self.db.execute(f"{self._FEEDBACK_SQL} WHERE f.verdict_id = ?", (verdict_id,)).fetchone()
        return (StoredVerdict(r["id"], r["scene_id"], r["verdict"], r["stamp"]), r["robot"], int(r["seq"]),
                int(r["fseq"])) if r else None

    def unacked_feedback(self, robot: str, limit: int) -> list[tuple[StoredVerdict, int, int]]:
        """The robot's verdicts above its acked fseq, oldest first: ``(verdict, scene seq, fseq)``."""
        with self._lock:
            rows = self.db.execute(f"{self._FEEDBACK_SQL} WHERE f.robot = ? AND f.fseq > ? ORDER BY f.fseq LIMIT ?",
                                   (robot, self.feedback_acked(robot), limit)).fetchall()
        return [(StoredVerdict(r["id"], r["scene_id"], r["verdict"], r["stamp"]), int(r["seq"]), int(r["fseq"]))
                for r in rows]

    def robots_with_unacked_feedback(self) -> list[str]:
        with self._lock:
            rows = self.db.execute(
                "SELECT f.robot FROM feedback f LEFT JOIN feedback_acks a ON a.robot = f.robot "
                "GROUP BY f.robot HAVING MAX(f.fseq) > COALESCE(MAX(a.acked), 0) ORDER BY f.robot").fetchall()
        return [r[0] for r in rows]

    def feedback_acked(self, robot: str) -> int:
        with self._lock:
            row = self.db.execute("SELECT acked FROM feedback_acks WHERE robot = ?", (robot,)).fetchone()
        return int(row[0]) if row else 0

    def ack_feedback(self, robot: str, fseq: int, now: float | None = None) -> bool:
        """The robot applied every verdict up to ``fseq``. Only moves forward, never past the log's
        end; returns True if the acked fseq moved."""
        now = time.time() if now is None else now
        with self._tx():
            top = self.db.execute("SELECT COALESCE(MAX(fseq), 0) FROM feedback WHERE robot = ?",
                                  (robot,)).fetchone()[0]
            fseq = min(int(fseq), int(top))
            cur = self.db.execute(
                "INSERT INTO feedback_acks (robot, acked, changed) VALUES (?, ?, ?) ON CONFLICT (robot) DO UPDATE "
                "SET acked = excluded.acked, changed = excluded.changed WHERE excluded.acked > acked",
                (robot, fseq, now)) if fseq > 0 else None
            return bool(cur is not None and cur.rowcount)

    # -- import ----------------------------------------------------------------------------
    def import_annotations(self, items: Iterable[ImportItem], now: float | None = None) -> ImportOutcome:
        """Store imported images and their boxes in one transaction (all or nothing). A scene that
        already has a verdict is left as it is and reported in ``skipped``."""
        now = time.time() if now is None else now
        out, written = ImportOutcome(), []
        try:
            with self._tx():
                for item in items:
                    scene_id = item.scene_id
                    if scene_id is None:
                        seq = import_seq(item.data)
                        row = self.db.execute("SELECT id FROM scenes WHERE robot = ? AND seq = ?",
                                              (IMPORT_ROBOT, seq)).fetchone()
                        if row is None:
                            image = f"images/{IMPORT_ROBOT}/{seq}.{item.ext}"
                            if not (self.root / image).exists():
                                write_file_durably(self.root / image, item.data)
                                written.append(self.root / image)
                            scene_id = int(self.db.execute(
                                "INSERT INTO scenes (robot, seq, stamp, received, score, memory_score, source,"
                                " width, height, image, boxes, head_version, frame_seq, origin) VALUES"
                                " (?, ?, ?, ?, 0, 0, 'import', ?, ?, ?, '[]', 0, 0, 'import')",
                                (IMPORT_ROBOT, seq, now, now, item.width, item.height, image)).lastrowid)
                            out.scenes_created += 1
                        else:
                            scene_id = int(row[0])
                            out.scenes_matched += 1
                    else:
                        out.scenes_matched += 1
                    scene = self.db.execute("SELECT robot, seq, status FROM scenes WHERE id = ?",
                                            (scene_id,)).fetchone()
                    if scene["status"] != "pending":
                        out.skipped.append((item.file_name, f"scene {scene_id} already has the verdict "
                                                            f"{scene['status']!r}"))
                        continue
                    ann_id = import_annotation_id(scene["robot"], scene["seq"], item.boxes)
                    self.db.execute("INSERT INTO verdicts (id, scene_id, verdict, stamp) VALUES "
                                    "(?, ?, 'interesting', ?)", (ann_id, scene_id, now))
                    self.db.execute("UPDATE scenes SET status = 'interesting' WHERE id = ?", (scene_id,))
                    self._insert_annotation(ann_id, scene_id, item.boxes, now, "import", out.classes_created)
                    out.annotations.append(ann_id)
        except BaseException:
            for path in written:
                path.unlink(missing_ok=True)
            raise
        out.annotations = [self.annotation(a) for a in out.annotations]
        return out

    def scene_by_image(self, image: str) -> StoredScene | None:
        with self._lock:
            row = self.db.execute("SELECT * FROM scenes WHERE image = ?", (image,)).fetchone()
        return _scene(row) if row else None

    # -- robot state (the inbox) -------------------------------------------------------------
    def record_status(self, robot: str, service: str, stamp: float, fps: float, counters: dict,
                      received: float | None = None) -> None:
        received = time.time() if received is None else received
        with self._tx():
            self.db.execute("INSERT OR REPLACE INTO robot_status (robot, service, stamp, received, fps, counters)"
                            " VALUES (?, ?, ?, ?, ?, ?)", (robot, service, stamp, received, fps, json.dumps(counters)))
            self._seen(robot, received)

    def set_alive(self, robot: str, service: str, alive: bool, now: float | None = None) -> None:
        now = time.time() if now is None else now
        with self._tx():
            self.db.execute("INSERT OR REPLACE INTO liveliness (robot, service, alive, changed) VALUES (?, ?, ?, ?)",
                            (robot, service, int(alive), now))

    def forget_liveliness(self) -> None:
        """At inbox start: what was alive before is unknown now (the subscriber's history refills it)."""
        with self._tx():
            self.db.execute("UPDATE liveliness SET alive = 0")

    def heartbeat(self, name: str, counters: dict, started: float, now: float | None = None) -> None:
        now = time.time() if now is None else now
        with self._tx():
            self.db.execute("INSERT OR REPLACE INTO services (name, pid, started, beat, counters) "
                            "VALUES (?, ?, ?, ?, ?)", (name, os.getpid(), started, now, json.dumps(counters)))

    def robot_state(self) -> dict:
        """Everything the status panel is made of, as plain rows (``models.build_status`` reads it)."""
        with self._lock:
            q = self.db.execute
            return {
                "robots": [dict(r) for r in q("SELECT * FROM robots ORDER BY robot")],
                "liveliness": [dict(r) for r in q("SELECT * FROM liveliness ORDER BY robot, service")],
                "status": [{**dict(r), "counters": json.loads(r["counters"])}
                           for r in q("SELECT * FROM robot_status ORDER BY robot, service")],
                "services": [{**dict(r), "counters": json.loads(r["counters"])}
                             for r in q("SELECT * FROM services ORDER BY name")],
                "pending": self.pending_counts(),
                "unacked_feedback": {r[0]: int(r[1]) for r in q(
                    "SELECT f.robot, COUNT(*) FROM feedback f LEFT JOIN feedback_acks a ON a.robot = f.robot "
                    "WHERE f.fseq > COALESCE(a.acked, 0) GROUP BY f.robot")},
            }

    # -- live view -------------------------------------------------------------------------
    def cursor(self) -> Cursor:
        with self._lock:
            s = self.db.execute("SELECT COALESCE(MAX(id), 0) FROM scenes").fetchone()[0]
            v = self.db.execute("SELECT COALESCE(MAX(n), 0) FROM verdicts").fetchone()[0]
        return Cursor(int(s), int(v))

    def changes_since(self, cursor: Cursor, limit: int = 200) -> tuple[list[StoredScene], list[StoredVerdict], Cursor]:
        """Scenes that arrived and verdicts given after ``cursor``, and the new cursor."""
        with self._lock:
            srows = self.db.execute("SELECT * FROM scenes WHERE id > ? ORDER BY id LIMIT ?",
                                    (cursor.scene, limit)).fetchall()
            vrows = self.db.execute("SELECT * FROM verdicts WHERE n > ? ORDER BY n LIMIT ?",
                                    (cursor.verdict, limit)).fetchall()
        scenes = [_scene(r) for r in srows]
        verdicts = [StoredVerdict(r["id"], r["scene_id"], r["verdict"], r["stamp"]) for r in vrows]
        new = Cursor(scenes[-1].id if scenes else cursor.scene, int(vrows[-1]["n"]) if vrows else cursor.verdict)
        return scenes, verdicts, new


class _Transaction:
    """``BEGIN IMMEDIATE`` ... ``COMMIT`` (or ``ROLLBACK`` on any exception), under the lock."""

    def __init__(self, db: sqlite3.Connection, lock: threading.RLock):
        self.db, self.lock = db, lock

    def __enter__(self):
        self.lock.acquire()
        try:
            self.db.execute("BEGIN IMMEDIATE")
        except BaseException:
            self.lock.release()
            raise
        return self.db

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is not None:
                self.db.execute("ROLLBACK")
            else:
                try:
                    self.db.execute("COMMIT")
                except BaseException:
                    self.db.execute("ROLLBACK")
                    raise
        finally:
            self.lock.release()
        return False


def _scene(row: sqlite3.Row) -> StoredScene:
    d = dict(row)
    d["boxes"] = json.loads(d["boxes"])
    return StoredScene(**d)
