"""A simulated operator: judges the UI's pending scenes from the mission replay's ground truth.

It does what a person at the page does, through the same REST API (docs/ui.md): take the scene at
the head of the queue (``GET /api/scenes?status=pending&limit=1``), look at it for ``delay_s``
(a human-like pause), then answer (``POST /api/scenes/{id}/verdict``):

* **N** (``uninteresting``) if the scene's camera frame (``frame_seq``) shows no box of an
  interesting class;
* **I** (``interesting``) otherwise, with the ground-truth boxes of that frame's interesting
  classes, but at most ``k`` boxes per class over the whole mission (a few-shot operator: once a
  class has its k boxes, later scenes of it are judged interesting without boxes).

Every decision is logged (when the scene was seen and judged, what was sent, the answer), which is
what ``airint eval mission`` measures annotation-to-detection delays from.
"""
from __future__ import annotations

import json
import logging
import threading
import time
import urllib.error
import urllib.request
from dataclasses import asdict, dataclass, field
from typing import Callable, Sequence

log = logging.getLogger("operator")

#: ``truth(frame_seq)`` -> the frame's interesting boxes as ``[((x1, y1, x2, y2), label), ...]``.
Truth = Callable[[int], Sequence[tuple[Sequence[float], str]]]


@dataclass
class Decision:
    scene_id: int
    robot: str
    seq: int
    frame_seq: int
    score: float
    source: str
    seen: float                  # unix time the operator started looking at it
    verdict: str = ""
    boxes: list[dict] = field(default_factory=list)
    decided: float = 0.0         # unix time the verdict was answered by the UI
    http_status: int = 0
    truth_classes: list[str] = field(default_factory=list)  # interesting classes the frame shows


class FewShotBudget:
    """At most ``k`` boxes per class over the whole mission."""

    def __init__(self, k: int):
        if k < 0:
            raise ValueError(f"k must be >= 0, got {k}")
        self.k = int(k)
        self.used: dict[str, int] = {}

    def take(self, truth: Sequence[tuple[Sequence[float], str]], width: int, height: int) -> list[dict]:
        """The boxes of ``truth`` still within budget, clipped into the image (degenerate ones left out)."""
        out = []
        for box, label in truth:
            if self.used.get(label, 0) >= self.k:
                continue
            x1, y1, x2, y2 = (float(v) for v in box)
            x1, x2 = max(0.0, min(x1, width)), max(0.0, min(x2, width))
            y1, y2 = max(0.0, min(y1, height)), max(0.0, min(y2, height))
            if x2 - x1 < 1.0 or y2 - y1 < 1.0:
                continue
            out.append({"box": [round(x1, 2), round(y1, 2), round(x2, 2), round(y2, 2)], "label": label})
            self.used[label] = self.used.get(label, 0) + 1
        return out


def verdict_body(scene: dict, truth: Truth, budget: FewShotBudget) -> tuple[dict, list[str]]:
    """The verdict the ground truth asks for on ``scene`` (a ``SceneOut`` JSON), and the frame's classes."""
    objects = list(truth(int(scene["frame_seq"])))
    classes = sorted({label for _, label in objects})
    if not objects:
        return {"verdict": "uninteresting", "id": f"sim-{scene['id']}"}, classes
    boxes = budget.take(objects, int(scene["width"]), int(scene["height"]))
    return {"verdict": "interesting", "boxes": boxes, "id": f"sim-{scene['id']}"}, classes


class UiClient:
    """The two REST calls the operator needs (urllib; no dependency)."""

    def __init__(self, base_url: str, timeout: float = 5.0):
        self.base_url, self.timeout = base_url.rstrip("/"), timeout

    def _call(self, method: str, path: str, body: dict | None = None) -> tuple[int, dict]:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base_url + path, data=data, method=method,
                                     headers={"Content-Type": "application/json"} if data else {})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as r:
                return r.status, json.loads(r.read() or b"{}")
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read() or b"{}")

    def next_pending(self) -> tuple[int, dict | None]:
        """(pending total, the scene at the head of the queue or None)."""
        _, page = self._call("GET", "/api/scenes?status=pending&limit=1")
        scenes = page.get("scenes") or []
        return int(page.get("total", 0)), (scenes[0] if scenes else None)

    def verdict(self, scene_id: int, body: dict) -> tuple[int, dict]:
        return self._call("POST", f"/api/scenes/{scene_id}/verdict", body)

    def get(self, path: str) -> dict | list:
        return self._call("GET", path)[1]


class OperatorSim:
    """Judge pending scenes one at a time until ``stop`` is set (run it in a thread)."""

    def __init__(self, client: UiClient, truth: Truth, k: int, delay_s: float = 2.0, poll_s: float = 0.3):
        self.client, self.truth, self.budget = client, truth, FewShotBudget(k)
        self.delay_s, self.poll_s = float(delay_s), float(poll_s)
        self.decisions: list[Decision] = []
        self.pending = 0
        self.errors = 0
        self.busy = False

    def step(self, stop: threading.Event) -> bool:
        """Judge the scene at the head of the queue; False if there was none (or we were stopped)."""
        try:
            self.pending, scene = self.client.next_pending()
        except (OSError, ValueError) as e:  # the UI not up yet / restarting
            self.errors += 1
            log.debug("UI not reachable: %s", e)
            return False
        if scene is None:
            return False
        self.busy = True
        try:
            d = Decision(scene["id"], scene["robot"], scene["seq"], scene["frame_seq"], scene["score"],
                         scene["source"], time.time())
            if stop.wait(self.delay_s):
                return False
            body, d.truth_classes = verdict_body(scene, self.truth, self.budget)
            d.verdict, d.boxes = body["verdict"], body.get("boxes", [])
            for _ in range(3):  # the same id on a retry: the UI never stores it twice
                try:
                    d.http_status, _ = self.client.verdict(scene["id"], body)
                    break
                except OSError as e:
                    self.errors += 1
                    log.warning("verdict on scene %s not answered (%s); retrying", scene["id"], e)
            d.decided = time.time()
            self.decisions.append(d)
            log.info("scene %s (frame %d, score %.3f): %s%s", d.scene_id, d.frame_seq, d.score, d.verdict,
                     f" {[b['label'] for b in d.boxes]}" if d.boxes else "")
            return True
        finally:
            self.busy = False

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            if not self.step(stop):
                stop.wait(self.poll_s)

    def idle(self) -> bool:
        """Nothing pending and not in the middle of a scene."""
        return not self.busy and self.pending == 0

    def records(self) -> list[dict]:
        return [asdict(d) for d in self.decisions]


def replay_truth(replay) -> Truth:
    """Ground truth of a :class:`shared.data.replay.MissionReplay`; frame seqs past its end wrap (camera loop)."""
    interesting = set(replay.interesting_classes)
    n = len(replay)

    def truth(frame_seq: int):
        boxes, cls = replay.boxes(int(frame_seq) % n)
        return [(b, replay.class_names[c]) for b, c in zip(boxes, cls) if replay.class_names[c] in interesting]

    return truth
