"""The robot's durable outbox: selected scenes wait here until the base acknowledges them.

Bounded by count and bytes; when full it evicts the lowest score (so the most interesting scenes
survive a long outage); sends the highest score first, at most ``in_flight`` unacked at a time;
re-sends a scene whose ack did not come within ``resend_timeout_s``. It lives in SQLite (WAL), so
a robot restart loses nothing. The same database keeps the features of recently sent scenes (a
verdict may come long after the ack), the ids of applied verdicts (a re-sent verdict is
applied once) and the feedback position: the base's verdict log (epoch) and the last fseq
applied from it (verdicts are applied in fseq order, services/robot/feedback.py).

Owned by one thread: the filter's worker. Not thread-safe by design.
"""
from __future__ import annotations

import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import torch

SCHEMA = """
CREATE TABLE IF NOT EXISTS outbox (
    seq INTEGER PRIMARY KEY,
    frame_seq INTEGER NOT NULL,
    stamp REAL NOT NULL,
    score REAL NOT NULL,
    memory_score REAL NOT NULL,
    source TEXT NOT NULL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    jpeg BLOB NOT NULL,
    boxes BLOB NOT NULL,
    head_version INTEGER NOT NULL,
    enqueued REAL NOT NULL,
    last_sent REAL,
    attempts INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS outbox_by_score ON outbox (score DESC, seq ASC);
CREATE TABLE IF NOT EXISTS features (
    seq INTEGER PRIMARY KEY, shape TEXT NOT NULL, data BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS applied_feedback (id TEXT PRIMARY KEY, seq INTEGER NOT NULL, applied REAL NOT NULL);
CREATE TABLE IF NOT EXISTS counters (name TEXT PRIMARY KEY, value INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS feedback_position (
    one INTEGER PRIMARY KEY CHECK (one = 1), epoch TEXT NOT NULL, fseq INTEGER NOT NULL);
"""


@dataclass
class PendingScene:
    seq: int
    frame_seq: int
    stamp: float
    score: float
    memory_score: float
    source: str
    width: int
    height: int
    jpeg: bytes
    boxes: list
    head_version: int
    attempts: int = 0


class Outbox:
    def __init__(self, path: str | Path, max_count: int = 200, max_bytes: int = 50_000_000,
                 in_flight: int = 4, resend_timeout_s: float = 5.0, feature_store: int = 200,
                 first_seq: int | None = None):
        if max_count < 1 or max_bytes < 1 or in_flight < 1 or resend_timeout_s <= 0:
            raise ValueError("outbox limits must be positive")
        self.max_count, self.max_bytes = int(max_count), int(max_bytes)
        self.in_flight, self.resend_timeout_s = int(in_flight), float(resend_timeout_s)
        self.feature_capacity = int(feature_store)
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.db = sqlite3.connect(str(path), isolation_level=None)  # autocommit; explicit transactions
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: durable across process crashes
        self.db.executescript(SCHEMA)
        # A fresh outbox (a new robot, or one whose data dir was wiped) numbers its scenes from the
        # Unix time in ms: the base de-duplicates by (robot, seq), so a wiped robot counting from 0
        # again would have its new scenes acked as re-sends of old ones and dropped.
        start = int(time.time() * 1000) if first_seq is None else int(first_seq)
        self.db.execute("INSERT OR IGNORE INTO counters VALUES ('next_seq', ?)", (start,))

    def close(self) -> None:
        self.db.close()

    # -- counters (persist across restarts: they are the chaos tests' evidence) ---------------
    def _bump(self, name: str, by: int = 1) -> None:
        self.db.execute("INSERT INTO counters VALUES (?, ?) ON CONFLICT(name) DO UPDATE SET value = value + ?",
                        (name, by, by))

    def counter(self, name: str) -> int:
        row = self.db.execute("SELECT value FROM counters WHERE name = ?", (name,)).fetchone()
        return row[0] if row else 0

    def counters(self) -> dict[str, int]:
        return dict(self.db.execute("SELECT name, value FROM counters").fetchall())

    def next_seq(self) -> int:
        """Scene ids never repeat, even across restarts: the base de-duplicates by (robot, seq)."""
        self._bump("next_seq")
        return self.counter("next_seq") - 1

    # -- queue --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.db.execute("SELECT COUNT(*) FROM outbox").fetchone()[0]

    @property
    def nbytes(self) -> int:
        return self.db.execute("SELECT COALESCE(SUM(LENGTH(jpeg)), 0) FROM outbox").fetchone()[0]

    def add(self, scene: PendingScene, now: float | None = None) -> list[int]:
        """Enqueue ``scene``; returns the seqs evicted to stay within bounds (may include it)."""
        now = time.time() if now is None else now
        self.db.execute("BEGIN")
        try:
            self.db.execute(
                "INSERT INTO outbox (seq, frame_seq, stamp, score, memory_score, source, width, height, jpeg,"
                " boxes, head_version, enqueued) VALUES (?,?,?,?,?,?,?,?,?,?,?,?)",
                (scene.seq, scene.frame_seq, scene.stamp, scene.score, scene.memory_score, scene.source,
                 scene.width, scene.height, scene.jpeg, msgpack.packb(scene.boxes), scene.head_version, now))
            self._bump("selected")
            evicted = self._evict_to_bounds()
            self.db.execute("COMMIT")
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        return evicted

    def _evict_to_bounds(self) -> list[int]:
        evicted = []
        while True:
            count, nbytes = self.db.execute("SELECT COUNT(*), COALESCE(SUM(LENGTH(jpeg)), 0) FROM outbox").fetchone()
            if count <= self.max_count and (nbytes <= self.max_bytes or count <= 1):
                return evicted
            evicted.append(self.evict_lowest())

    def evict_lowest(self) -> int:
        """Drop the least interesting scene (ties: the newest, so older evidence is kept)."""
        seq = self.db.execute("SELECT seq FROM outbox ORDER BY score ASC, seq DESC LIMIT 1").fetchone()[0]
        self.db.execute("DELETE FROM outbox WHERE seq = ?", (seq,))
        self._bump("evicted")
        return seq

    def due(self, now: float | None = None) -> list[PendingScene]:
        """Scenes to (re)send now, highest score first, keeping at most ``in_flight`` unacked."""
        now = time.time() if now is None else now
        cutoff = now - self.resend_timeout_s
        waiting = self.db.execute("SELECT COUNT(*) FROM outbox WHERE last_sent IS NOT NULL AND last_sent > ?",
                                  (cutoff,)).fetchone()[0]
        room = self.in_flight - waiting
        if room <= 0:
            return []
        rows = self.db.execute(
            "SELECT seq, frame_seq, stamp, score, memory_score, source, width, height, jpeg, boxes, head_version,"
            " attempts FROM outbox WHERE last_sent IS NULL OR last_sent <= ? ORDER BY score DESC, seq ASC LIMIT ?",
            (cutoff, room)).fetchall()
        return [PendingScene(*r[:9], msgpack.unpackb(r[9]), r[10], r[11]) for r in rows]

    def mark_sent(self, seq: int, now: float | None = None) -> None:
        now = time.time() if now is None else now
        cur = self.db.execute("UPDATE outbox SET last_sent = ?, attempts = attempts + 1 WHERE seq = ?", (now, seq))
        if cur.rowcount:
            attempts = self.db.execute("SELECT attempts FROM outbox WHERE seq = ?", (seq,)).fetchone()[0]
            self._bump("sent")
            if attempts > 1:
                self._bump("resent")

    def resend_now(self) -> int:
        """Make every unacked scene due at once (the base came back): highest score goes first."""
        return self.db.execute("UPDATE outbox SET last_sent = NULL WHERE last_sent IS NOT NULL").rowcount

    def ack(self, seq: int) -> bool:
        """The base stored ``seq``: forget it. False if unknown (already acked or evicted)."""
        cur = self.db.execute("DELETE FROM outbox WHERE seq = ?", (seq,))
        if cur.rowcount:
            self._bump("acked")
        return bool(cur.rowcount)

    def seqs(self) -> list[int]:
        return [r[0] for r in self.db.execute("SELECT seq FROM outbox ORDER BY score DESC, seq ASC")]

    # -- features of sent scenes, for verdicts ------------------------------------------------
    def keep_features(self, seq: int, features: torch.Tensor) -> None:
        arr = features.detach().to(torch.float16).contiguous().numpy()
        self.db.execute("INSERT OR REPLACE INTO features VALUES (?, ?, ?)",
                        (seq, ",".join(map(str, arr.shape)), arr.tobytes()))
        self.db.execute("DELETE FROM features WHERE seq NOT IN (SELECT seq FROM features ORDER BY seq DESC LIMIT ?)",
                        (self.feature_capacity,))

    def features(self, seq: int) -> torch.Tensor | None:
        row = self.db.execute("SELECT shape, data FROM features WHERE seq = ?", (seq,)).fetchone()
        if row is None:
            return None
        shape = tuple(int(s) for s in row[0].split(","))
        return torch.from_numpy(np.frombuffer(row[1], dtype=np.float16).reshape(shape).astype(np.float32))

    def feedback_applied(self, feedback_id: str) -> bool:
        return self.db.execute("SELECT 1 FROM applied_feedback WHERE id = ?", (feedback_id,)).fetchone() is not None

    def record_feedback(self, feedback_id: str, seq: int) -> bool:
        """Remember an applied verdict id; False if it was already known."""
        cur = self.db.execute("INSERT OR IGNORE INTO applied_feedback VALUES (?, ?, ?)", (feedback_id, seq, time.time()))
        if cur.rowcount:
            self._bump("feedback_applied")
        return bool(cur.rowcount)

    # -- feedback position: the base's verdict log and the last fseq applied from it ----------------
    def feedback_position(self) -> tuple[str, int]:
        """``(epoch, fseq)``; ``("", 0)`` before the first verdict."""
        row = self.db.execute("SELECT epoch, fseq FROM feedback_position WHERE one = 1").fetchone()
        return (row[0], int(row[1])) if row else ("", 0)

    def set_feedback_position(self, epoch: str, fseq: int) -> None:
        self.db.execute("INSERT OR REPLACE INTO feedback_position VALUES (1, ?, ?)", (epoch, int(fseq)))

    def feedback_done(self, feedback_id: str, seq: int, epoch: str, fseq: int) -> bool:
        """Record verdict ``feedback_id`` and move the position to ``fseq``, in one transaction."""
        self.db.execute("BEGIN")
        try:
            new = self.record_feedback(feedback_id, seq)
            self.set_feedback_position(epoch, fseq)
            self.db.execute("COMMIT")
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        return new
