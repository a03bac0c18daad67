"""The UI's typed request and response bodies, and the pure rules behind them.

Validation lives here: a request body that breaks a rule is refused by its model before any
handler runs, with a 422 whose ``loc`` names the field. The one rule a model cannot check alone,
"inside the image", needs the scene's size: :func:`boxes_outside_image` gives errors of the same
shape. :func:`build_status` turns the store's raw robot state into the status panel.
"""
from __future__ import annotations

from typing import Annotated, Any, Literal, Sequence

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator

from services.base.store import StoredAnnotation, StoredScene

MAX_BOXES = 50
MAX_LABEL = 64
ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"


def check_label(value: str) -> str:
    """A class label: 1-64 printable characters (surrounding spaces are dropped)."""
    value = value.strip()
    if not 1 <= len(value) <= MAX_LABEL:
        raise ValueError(f"a label has 1-{MAX_LABEL} characters, this one {len(value)}")
    if not value.isprintable():
        raise ValueError(f"a label has printable characters only, got {value!r}")
    return value


Label = Annotated[str, AfterValidator(check_label),
                  Field(description="class name: 1-64 printable characters", examples=["starfish"])]
Coordinate = Annotated[float, Field(allow_inf_nan=False)]


def check_positive_area(box: Sequence[float]) -> None:
    x1, y1, x2, y2 = box
    if not (x2 > x1 and y2 > y1):
        raise ValueError(f"needs x2 > x1 and y2 > y1 (a positive area), got {list(box)}")


def boxes_outside_image(boxes: Sequence[Sequence[float]], width: int, height: int,
                        loc: Sequence[Any] = ("body", "boxes")) -> list[dict]:
    """FastAPI-style 422 error entries for every box not inside the ``width`` x ``height`` image."""
    errors = []
    for i, (x1, y1, x2, y2) in enumerate(boxes):
        if x1 < 0 or y1 < 0 or x2 > width or y2 > height:
            errors.append({"type": "value_error", "loc": [*loc, i, "box"],
                           "msg": f"box {[x1, y1, x2, y2]} is not inside the {width}x{height} image "
                                  f"(0 <= x1 < x2 <= {width}, 0 <= y1 < y2 <= {height})"})
    return errors


# ---------------------------------------------------------------------------------------------
# Requests
# ---------------------------------------------------------------------------------------------
class BoxIn(BaseModel):
    """One box the operator drew: image pixels, top-left and bottom-right corners."""
    model_config = ConfigDict(extra="forbid")
    box: tuple[Coordinate, Coordinate, Coordinate, Coordinate] = Field(
        description="[x1, y1, x2, y2] in the image's own pixels", examples=[[12, 30, 80, 96]])
    label: Label

    @field_validator("box")
    @classmethod
    def _positive_area(cls, box):
        check_positive_area(box)
        return box


class VerdictIn(BaseModel):
    """The operator's verdict on one scene."""
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"verdict": "uninteresting"},
        {"verdict": "interesting", "boxes": [{"box": [12, 30, 80, 96], "label": "starfish"}]}]})
    verdict: Literal["interesting", "uninteresting"]
    boxes: list[BoxIn] = Field(default_factory=list, max_length=MAX_BOXES,
                               description=f"interesting only: at most {MAX_BOXES} boxes")
    id: str | None = Field(None, pattern=ID_PATTERN, description=(
        "idempotency key, also the id of the Feedback/Annotation message; the server makes one if absent. "
        "Send the same id when retrying."))

    @model_validator(mode="after")
    def _boxes_only_if_interesting(self):
        if self.verdict == "uninteresting" and self.boxes:
            raise ValueError("boxes: only an interesting verdict carries boxes")
        return self


# ---------------------------------------------------------------------------------------------
# Responses
# ---------------------------------------------------------------------------------------------
class DetectorBox(BaseModel):
    box: list[float] = Field(description="[x1, y1, x2, y2] in image pixels")
    label: str
    score: float = 1.0


class BoxOut(BaseModel):
    box: list[float] = Field(description="[x1, y1, x2, y2] in image pixels")
    label: str


class SceneOut(BaseModel):
    id: int = Field(description="the base's scene id (arrival order)")
    robot: str
    seq: int = Field(description="the robot's scene number")
    stamp: float = Field(description="when the robot took it (unix seconds)")
    received: float = Field(description="when the base stored it (unix seconds)")
    score: float
    memory_score: float
    source: str = Field(description="memory | detector | memory+detector | import")
    width: int
    height: int
    boxes: list[DetectorBox] = Field(description="the robot detector's boxes (empty without a detector)")
    head_version: int
    frame_seq: int
    status: Literal["pending", "interesting", "uninteresting"]
    origin: Literal["robot", "import"]
    copies: int = Field(description="how often the scene arrived (re-sends are stored once)")
    image: str = Field(description="image file, relative to the base data directory")
    image_url: str

    @classmethod
    def from_stored(cls, s: StoredScene) -> "SceneOut":
        return cls(id=s.id, robot=s.robot, seq=s.seq, stamp=s.stamp, received=s.received, score=s.score,
                   memory_score=s.memory_score, source=s.source, width=s.width, height=s.height,
                   boxes=[DetectorBox(**b) for b in s.boxes], head_version=s.head_version,
                   frame_seq=s.frame_seq, status=s.status, origin=s.origin, copies=s.copies, image=s.image,
                   image_url=f"/api/scenes/{s.id}/image")


class ScenePage(BaseModel):
    total: int = Field(description="scenes matching the query (all pages)")
    scenes: list[SceneOut]


class AnnotationOut(BaseModel):
    id: str
    scene_id: int
    robot: str
    seq: int
    image: str = Field(description="image file, relative to the base data directory")
    image_url: str
    width: int
    height: int
    stamp: float
    origin: Literal["operator", "import"]
    boxes: list[BoxOut]

    @classmethod
    def from_stored(cls, a: StoredAnnotation) -> "AnnotationOut":
        return cls(id=a.id, scene_id=a.scene_id, robot=a.robot, seq=a.seq, image=a.image,
                   image_url=f"/api/scenes/{a.scene_id}/image", width=a.width, height=a.height, stamp=a.stamp,
                   origin=a.origin, boxes=[BoxOut(box=list(b.box), label=b.label) for b in a.boxes])


class SceneDetail(SceneOut):
    verdict_id: str | None = None
    annotation: AnnotationOut | None = None


class VerdictOut(BaseModel):
    id: str = Field(description="the verdict's id (= the Feedback / Annotation message id)")
    scene_id: int
    verdict: Literal["interesting", "uninteresting"]
    stamp: float
    repeated: bool = Field(description="true: this verdict was stored before; nothing new was written")
    published: bool = Field(description="false: stored, but the bus refused it (it is sent again later)")
    annotation: AnnotationOut | None = None


class ClassOut(BaseModel):
    id: int
    name: str
    count: int = Field(description="boxes with this label")


class Skipped(BaseModel):
    file_name: str
    reason: str


class ImportResult(BaseModel):
    format: Literal["coco", "yolo"]
    scenes_created: int = Field(description="new images stored")
    scenes_matched: int = Field(description="images that were already stored scenes")
    annotations_created: int
    classes_created: list[str]
    skipped: list[Skipped] = Field(description="images left as they were (their scene already has a verdict)")


# ---------------------------------------------------------------------------------------------
# The status panel
# ---------------------------------------------------------------------------------------------
class ServiceState(BaseModel):
    name: str
    alive: bool


class RobotState(BaseModel):
    robot: str
    online: bool = Field(description="at least one of its services holds a liveliness token")
    services: list[ServiceState]
    link: str = Field(description="up | silent | offline | never seen | unknown (no inbox)")
    last_seen_s: float | None = Field(description="seconds since its last scene or status")
    pending: int = Field(description="its scenes waiting for a verdict at the base")
    outbox: int | None = Field(description="scenes waiting in its outbox (from its filter's status)")
    verdicts_unacked: int = Field(0, description="its N verdicts its filter has not acknowledged yet (re-sent until it does)")
    model_version: float | None = Field(description="its detector head version (from its status), if any")
    fps: dict[str, float] = Field(description="rate per service, from their status")


class TrainerState(BaseModel):
    robot: str
    alive: bool
    age_s: float = Field(description="seconds since its last status")
    counters: dict[str, Any]


class InboxState(BaseModel):
    up: bool
    beat_age_s: float | None
    counters: dict[str, Any]


class StatusPanel(BaseModel):
    stamp: float
    bus_connected: bool = Field(description="this UI process reaches the zenoh router")
    inbox: InboxState
    robots: list[RobotState]
    base_services: list[ServiceState] = Field(description="liveliness of the base's own services")
    pending_total: int
    trainer: TrainerState | None = Field(description="null: no trainer has published a status yet")


def link_state(online: bool, last_seen_age: float | None, inbox_up: bool, stale_after_s: float) -> str:
    """One word for how a robot's link looks from the base."""
    if not inbox_up:
        return "unknown"
    if last_seen_age is None:
        return "never seen" if not online else "silent"
    if not online:
        return "offline"
    return "up" if last_seen_age <= stale_after_s else "silent"


NOT_ROBOTS = ("base", "_import")
VERSION_COUNTERS = ("head_version", "model_version")


def build_status(state: dict, now: float, bus_connected: bool, stale_after_s: float = 5.0,
                 inbox_timeout_s: float = 3.0) -> StatusPanel:
    """The status panel from ``Store.robot_state()`` rows, at time ``now``."""
    beats = {s["name"]: s for s in state["services"]}
    inbox = beats.get("inbox")
    beat_age = now - inbox["beat"] if inbox else None
    inbox_up = beat_age is not None and beat_age <= inbox_timeout_s
    alive: dict[str, dict[str, bool]] = {}
    for row in state["liveliness"]:
        alive.setdefault(row["robot"], {})[row["service"]] = bool(row["alive"]) and inbox_up
    status: dict[str, dict[str, dict]] = {}
    for row in state["status"]:
        status.setdefault(row["robot"], {})[row["service"]] = row
    last_seen = {r["robot"]: r["last_seen"] for r in state["robots"]}
    pending = state["pending"]
    names = sorted((set(last_seen) | set(alive) | set(status) | set(pending)) - set(NOT_ROBOTS))
    robots = []
    for name in names:
        services = alive.get(name, {})
        online = any(services.values())
        age = now - last_seen[name] if name in last_seen else None
        st = status.get(name, {})
        outbox = st.get("filter", {}).get("counters", {}).get("outbox_count")
        versions = [s["counters"][k] for s in st.values() for k in VERSION_COUNTERS
                    if isinstance(s["counters"].get(k), (int, float))]
        robots.append(RobotState(
            robot=name, online=online, services=[ServiceState(name=k, alive=v) for k, v in sorted(services.items())],
            link=link_state(online, age, inbox_up, stale_after_s), last_seen_s=None if age is None else round(age, 1),
            pending=pending.get(name, 0), outbox=int(outbox) if isinstance(outbox, (int, float)) else None,
            verdicts_unacked=state.get("unacked_feedback", {}).get(name, 0),
            model_version=max(versions) if versions else None,
            fps={svc: round(s["fps"], 2) for svc, s in sorted(st.items())}))
    trainers = sorted((s for s in state["status"] if s["service"] == "trainer"), key=lambda s: s["received"])
    trainer = None
    if trainers:
        t = trainers[-1]
        trainer = TrainerState(robot=t["robot"], alive=alive.get(t["robot"], {}).get("trainer", False),
                               age_s=round(now - t["received"], 1), counters=t["counters"])
    return StatusPanel(
        stamp=now, bus_connected=bus_connected,
        inbox=InboxState(up=inbox_up, beat_age_s=None if beat_age is None else round(beat_age, 1),
                         counters=inbox["counters"] if inbox else {}),
        robots=robots,
        base_services=[ServiceState(name=k, alive=v) for k, v in sorted(alive.get("base", {}).items())],
        pending_total=sum(v for k, v in pending.items() if k not in NOT_ROBOTS), trainer=trainer)
