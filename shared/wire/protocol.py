"""The wire contract between robot and base: key expressions and message types.

Every message is a msgpack map carrying ``v`` (schema version) and ``type``. Each message type is
declared once, as a frozen dataclass whose annotations are wire types (``UInt``, ``Jpeg``,
``Boxes``, ...: a Python type plus the checks that bound it). ``decode`` checks the version, the
type, then every field against its declaration (presence unless it has a default, type, range,
size) and raises :class:`ProtocolError` naming the field, so a service logs and counts a bad
message instead of dying from it. docs/protocol.md is the human-readable version of this module.
"""
from __future__ import annotations

import dataclasses
import math
import re
import typing
from dataclasses import dataclass, field
from typing import Annotated, Any, Callable, ClassVar, TypeVar

import msgpack

SCHEMA_VERSION = 1
MAX_JPEG_BYTES = 8 * 1024 * 1024
MAX_PAYLOAD_BYTES = MAX_JPEG_BYTES + 256 * 1024  # a JPEG plus generous room for the other fields
MAX_STR = 256
MAX_LIST = 256
MAX_BOXES = 100

ID_PATTERN = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
# Second chunks of the key space that are not robots; a robot with such an id would collide.
RESERVED_IDS = frozenset({"alive", "base", "link", "model"})


class ProtocolError(ValueError):
    """A message that does not follow the contract. ``str(e)`` says which field and why."""


def check_id(name: str, value: Any) -> str:
    """Ids become key chunks, so they must not contain ``/``, ``*`` or ``$``."""
    if not isinstance(value, str) or not ID_PATTERN.match(value):
        raise ProtocolError(f"{name}: {value!r} is not an id of 1-64 characters [A-Za-z0-9_-]")
    return value


def check_robot_id(name: str, value: Any) -> str:
    """A robot id is an id that does not collide with the other second chunks of the key space."""
    check_id(name, value)
    if value in RESERVED_IDS:
        raise ProtocolError(f"{name}: {value!r} is reserved (key space: {sorted(RESERVED_IDS)})")
    return value


# ---------------------------------------------------------------------------------------------
# Key expressions
# ---------------------------------------------------------------------------------------------
class Keys:
    """Every key expression of the system, under one configurable prefix."""

    def __init__(self, prefix: str = "airint"):
        if not prefix or any(c in prefix for c in "*$?#") or prefix.startswith("/") or prefix.endswith("/"):
            raise ValueError(f"bad key prefix {prefix!r}")
        self.prefix = prefix

    # robot -> robot services (robot-local)
    def frame(self, robot: str) -> str:
        return f"{self.prefix}/{robot}/frame"

    # robot -> base
    def scene(self, robot: str, seq: int) -> str:
        return f"{self.prefix}/{robot}/scene/{seq}"

    def scenes(self, robot: str = "*") -> str:
        """All scenes of one robot, or of every robot with the default ``*``."""
        return f"{self.prefix}/{robot}/scene/**"

    def status(self, robot: str = "*") -> str:
        return f"{self.prefix}/{robot}/status"

    # base -> robot
    def scene_ack(self, robot: str) -> str:
        return f"{self.prefix}/{robot}/scene-ack"

    def feedback(self, robot: str) -> str:
        return f"{self.prefix}/{robot}/feedback"

    # robot -> base
    def feedback_ack(self, robot: str = "*") -> str:
        """The filter's cumulative ack of applied verdicts; ``*``: every robot's (the UI listens)."""
        return f"{self.prefix}/{robot}/feedback-ack"

    # base -> trainer
    def annotation(self) -> str:
        return f"{self.prefix}/base/annotation"

    # detector weight sync and detections (detector issue)
    def head(self) -> str:
        """The trainer's last layer (put on change, and answered as a query)."""
        return f"{self.prefix}/model/head"

    def detections(self, robot: str) -> str:
        return f"{self.prefix}/{robot}/detections"

    # robot-local: the filter's per-frame scores (what `airint eval mission` records)
    def score(self, robot: str) -> str:
        return f"{self.prefix}/{robot}/score"

    def trainer_status(self) -> str:
        return f"{self.prefix}/base/trainer/status"

    def crossing(self, robot: str) -> dict[str, tuple[str, str]]:
        """What crosses the radio link for ``robot``: name -> (direction, key expression), "up" robot
        -> base, "down" base -> robot. Each expression is one that a service on the far side already
        subscribes to (or lies inside one), so a counter subscribed to it there routes nothing new.
        Not here: liveliness tokens and head query replies (queries, not puts)."""
        return {"scene": ("up", self.scenes(robot)), "status": ("up", self.status(robot)),
                "feedback-ack": ("up", self.feedback_ack(robot)),
                "head": ("down", self.head()), "trainer-status": ("down", self.trainer_status()),
                "scene-ack": ("down", self.scene_ack(robot)), "feedback": ("down", self.feedback(robot))}

    # liveliness tokens
    def alive(self, robot: str, service: str) -> str:
        return f"{self.prefix}/alive/{robot}/{service}"

    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"

    def _robot_service(self, key: str, *branch: str) -> tuple[str, str] | None:
        """``{prefix}/{branch...}/{robot}/{service}`` -> ``(robot, service)``; None if not such a key."""
        parts = str(key).split("/")
        head = [*self.prefix.split("/"), *branch]
        if len(parts) != len(head) + 2 or parts[: len(head)] != head:
            return None
        return parts[-2], parts[-1]

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """``airint/alive/{robot}/{service}`` -> ``(robot, service)``; None if not such a key."""
        return self._robot_service(key, "alive")

    # the base router's answer to a robot peer's link guard: does it hold that service's token?
    def link_seen(self, robot: str, service: str) -> str:
        return f"{self.prefix}/link/seen/{robot}/{service}"

    def link_seen_all(self) -> str:
        return f"{self.prefix}/link/seen/**"

    def parse_link_seen(self, key: str) -> tuple[str, str] | None:
        """``airint/link/seen/{robot}/{service}`` -> ``(robot, service)``; None if not such a key."""
        return self._robot_service(key, "link", "seen")

    def parse_scene(self, key: str) -> tuple[str, int] | None:
        """``airint/{robot}/scene/{seq}`` -> ``(robot, seq)``; None if not such a key."""
        parts = str(key).split("/")
        head = self.prefix.split("/")
        if len(parts) != len(head) + 3 or parts[: len(head)] != head or parts[-2] != "scene":
            return None
        try:
            return parts[-3], int(parts[-1])
        except ValueError:
            return None


# ---------------------------------------------------------------------------------------------
# Field validation
# ---------------------------------------------------------------------------------------------
def _check_str(name: str, v: Any, max_len: int = MAX_STR) -> str:
    if not isinstance(v, str):
        raise ProtocolError(f"{name}: expected a string, got {type(v).__name__}")
    if len(v) > max_len:
        raise ProtocolError(f"{name}: {len(v)} characters, at most {max_len} allowed")
    return v


def _check_int(name: str, v: Any, lo: int | None = 0, hi: int | None = 2**63 - 1) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ProtocolError(f"{name}: expected an integer, got {type(v).__name__}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ProtocolError(f"{name}: {v} out of range [{lo}, {hi}]")
    return v


def _check_float(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ProtocolError(f"{name}: expected a number, got {type(v).__name__}")
    if not math.isfinite(v):
        raise ProtocolError(f"{name}: {v} is not finite")
    return float(v)


def _check_jpeg(name: str, v: Any) -> bytes:
    if not isinstance(v, (bytes, bytearray)):
        raise ProtocolError(f"{name}: expected bytes, got {type(v).__name__}")
    if len(v) > MAX_JPEG_BYTES:
        raise ProtocolError(f"{name}: {len(v)} bytes, at most {MAX_JPEG_BYTES} allowed")
    if len(v) < 4 or v[:2] != b"\xff\xd8":
        raise ProtocolError(f"{name}: not a JPEG (no SOI marker)")
    return bytes(v)


def _check_box(name: str, v: Any) -> dict:
    if not isinstance(v, dict):
        raise ProtocolError(f"{name}: expected a map, got {type(v).__name__}")
    box = v.get("box")
    if not isinstance(box, (list, tuple)) or len(box) != 4:
        raise ProtocolError(f"{name}.box: expected [x1, y1, x2, y2]")
    x1, y1, x2, y2 = (_check_float(f"{name}.box[{i}]", c) for i, c in enumerate(box))
    if not (x2 > x1 and y2 > y1):
        raise ProtocolError(f"{name}.box: needs x2 > x1 and y2 > y1, got {[x1, y1, x2, y2]}")
    out = {"box": [x1, y1, x2, y2], "label": _check_str(f"{name}.label", v.get("label"), 64)}
    if not out["label"]:
        raise ProtocolError(f"{name}.label: empty")
    out["score"] = _check_float(f"{name}.score", v.get("score", 1.0))
    return out


def _check_boxes(name: str, v: Any) -> list:
    if not isinstance(v, (list, tuple)):
        raise ProtocolError(f"{name}: expected a list, got {type(v).__name__}")
    if len(v) > MAX_BOXES:
        raise ProtocolError(f"{name}: {len(v)} boxes, at most {MAX_BOXES} allowed")
    return [_check_box(f"{name}[{i}]", b) for i, b in enumerate(v)]


def _check_counters(name: str, v: Any) -> dict:
    if not isinstance(v, dict):
        raise ProtocolError(f"{name}: expected a map, got {type(v).__name__}")
    if len(v) > MAX_LIST:
        raise ProtocolError(f"{name}: {len(v)} entries, at most {MAX_LIST} allowed")
    out = {}
    for k, x in v.items():
        _check_str(f"{name} key", k, 64)
        if isinstance(x, str):
            out[k] = _check_str(f"{name}.{k}", x)
        else:
            out[k] = _check_float(f"{name}.{k}", x)
    return out


MAX_SLOTS = 1024
MAX_HEAD_TENSOR_BYTES = 4 * 1024 * 1024  # a head of 20 classes is ~0.15 MB; growth has room
TENSOR_DTYPES = {"float16": 2, "float32": 4, "bool": 1, "int64": 8}


def _check_names(name: str, v: Any) -> list:
    """A list of short strings (class names in slot order; ``""`` marks an unused slot)."""
    if not isinstance(v, (list, tuple)):
        raise ProtocolError(f"{name}: expected a list, got {type(v).__name__}")
    if len(v) > MAX_SLOTS:
        raise ProtocolError(f"{name}: {len(v)} entries, at most {MAX_SLOTS} allowed")
    return [_check_str(f"{name}[{i}]", x, 64) for i, x in enumerate(v)]


def _check_tensors(name: str, v: Any) -> dict:
    """``{tensor name: {dtype, shape, data}}`` with data of exactly prod(shape) * itemsize bytes."""
    if not isinstance(v, dict) or not v:
        raise ProtocolError(f"{name}: expected a non-empty map of tensors")
    if len(v) > 64:
        raise ProtocolError(f"{name}: {len(v)} tensors, at most 64 allowed")
    out, total = {}, 0
    for k, t in v.items():
        _check_str(f"{name} key", k, 64)
        where = f"{name}.{k}"
        if not isinstance(t, dict):
            raise ProtocolError(f"{where}: expected a map with dtype, shape, data")
        dtype = t.get("dtype")
        if dtype not in TENSOR_DTYPES:
            raise ProtocolError(f"{where}.dtype: {dtype!r} not one of {sorted(TENSOR_DTYPES)}")
        shape = t.get("shape")
        if not isinstance(shape, (list, tuple)) or len(shape) > 4:
            raise ProtocolError(f"{where}.shape: expected a list of at most 4 sizes")
        shape = [_check_int(f"{where}.shape[{i}]", s, 0, 1 << 24) for i, s in enumerate(shape)]
        data = t.get("data")
        if not isinstance(data, (bytes, bytearray)):
            raise ProtocolError(f"{where}.data: expected bytes, got {type(data).__name__}")
        n = TENSOR_DTYPES[dtype] * math.prod(shape)
        if len(data) != n:
            raise ProtocolError(f"{where}.data: {len(data)} bytes, shape {shape} of {dtype} needs {n}")
        total += n
        if total > MAX_HEAD_TENSOR_BYTES:
            raise ProtocolError(f"{name}: more than {MAX_HEAD_TENSOR_BYTES} bytes of tensors")
        out[k] = {"dtype": dtype, "shape": shape, "data": bytes(data)}
    return out


# ---------------------------------------------------------------------------------------------
# Wire types: a Python type and the checks ``decode`` runs on the field, in order. A check is
# ``check(field name, value) -> value`` (it may normalise: an int into a float) and raises
# ProtocolError naming the field. ``Annotated[UInt, at_least(1)]`` adds a limit to a type.
# ---------------------------------------------------------------------------------------------
Check = Callable[[str, Any], Any]


def at_least(lo: int) -> Check:
    def check(name: str, v: Any) -> Any:
        if v < lo:
            raise ProtocolError(f"{name}: must be >= {lo}")
        return v
    return check


def one_of(choices: tuple) -> Check:
    def check(name: str, v: Any) -> Any:
        if v not in choices:
            raise ProtocolError(f"{name}: {v!r} not one of {list(choices)}")
        return v
    return check


def non_empty(name: str, v: Any) -> Any:
    if not v:
        raise ProtocolError(f"{name}: empty")
    return v


def _background_first(name: str, v: list) -> list:
    if not v or v[0] != "__background__":
        raise ProtocolError(f"{name}: slot 0 must be '__background__'")
    return v


RobotId = Annotated[str, check_robot_id]                      # an id that is not a reserved chunk
Id = Annotated[str, check_id]                                 # [A-Za-z0-9_-]{1,64}: becomes a key chunk
Str = Annotated[str, _check_str]                              # at most MAX_STR characters
UInt = Annotated[int, _check_int]                             # 0 <= n <= 2**63 - 1, not a bool
Float = Annotated[float, _check_float]                        # finite; an int is read as a float
Jpeg = Annotated[bytes, _check_jpeg]                          # SOI marker, at most MAX_JPEG_BYTES
Boxes = Annotated[list[dict], _check_boxes]                   # [{box: [x1, y1, x2, y2], label, score}]
Counters = Annotated[dict[str, float | str], _check_counters]  # name -> number or short string
Names = Annotated[list[str], _check_names]                    # short strings, at most MAX_SLOTS
Tensors = Annotated[dict[str, dict], _check_tensors]          # name -> {dtype, shape, data}


# ---------------------------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Message:
    """Base of all messages; declare one with :func:`message`."""

    TYPE: ClassVar[str] = ""
    # (name, check, has a default) per field in wire order, derived from the annotations by @message
    WIRE_FIELDS: ClassVar[tuple[tuple[str, Check, bool], ...]] = ()

    def to_wire(self) -> dict:
        d = {"v": SCHEMA_VERSION, "type": self.TYPE}
        d.update(dataclasses.asdict(self))
        return d

    def encode(self) -> bytes:
        return encode(self)

    def validate(self) -> None:
        """Rules between fields; each field's own limits are in its annotation and were checked first."""


MESSAGE_TYPES: dict[str, type[Message]] = {}
M = TypeVar("M", bound=Message)


def _chain(checks: tuple[Check, ...]) -> Check:
    if len(checks) == 1:
        return checks[0]

    def check(name: str, v: Any) -> Any:
        for c in checks:
            v = c(name, v)
        return v
    return check


@typing.dataclass_transform(frozen_default=True, field_specifiers=(field,))
def message(type_name: str) -> Callable[[type[M]], type[M]]:
    """Declare the message ``type_name``: a frozen dataclass whose every field has a wire type."""
    def declare(cls: type[M]) -> type[M]:
        cls = dataclass(frozen=True)(cls)
        hints = typing.get_type_hints(cls, include_extras=True)
        wire = []
        for f in dataclasses.fields(cls):
            checks = getattr(hints[f.name], "__metadata__", ())
            if f.name in ("v", "type") or not checks or not all(callable(c) for c in checks):
                # a field decode could not check would pass anything; the envelope names are taken
                raise TypeError(f"{cls.__name__}.{f.name}: annotate it with a wire type (UInt, Str, Jpeg, ...)")
            has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
            wire.append((f.name, _chain(checks), has_default))
        if type_name in MESSAGE_TYPES:
            raise TypeError(f"message type {type_name!r} declared twice")
        cls.TYPE = type_name
        cls.WIRE_FIELDS = tuple(wire)
        MESSAGE_TYPES[type_name] = cls
        return cls
    return declare


@message("frame")
class Frame(Message):
    """A camera frame on ``{p}/{robot}/frame`` (robot-local)."""

    robot: RobotId
    seq: UInt
    stamp: Float
    jpeg: Jpeg
    width: UInt
    height: UInt


@message("scene")
class Scene(Message):
    """A candidate scene on ``{p}/{robot}/scene/{seq}``: what the robot thinks a human should see."""

    robot: RobotId
    seq: UInt                       # scene id: unique per robot, never reused (survives restarts)
    stamp: Float
    score: Float
    jpeg: Jpeg
    width: UInt
    height: UInt
    source: Str = "memory"          # what made it interesting: memory | detector | memory+detector
    memory_score: Float = 0.0       # the visual memory's interestingness alone
    boxes: Boxes = field(default_factory=list)  # detector boxes [{box, label, score}] (detector issue)
    head_version: UInt = 0          # detector head that produced the boxes
    frame_seq: UInt = 0             # the camera frame it was taken from


@message("scene_ack")
class SceneAck(Message):
    """``{p}/{robot}/scene-ack``: the base stored scene ``seq`` durably; the robot may drop it."""

    robot: RobotId
    seq: UInt


VERDICTS = ("uninteresting",)


@message("feedback")
class Feedback(Message):
    """``{p}/{robot}/feedback``: the operator's verdict on scene ``seq``. ``id`` makes it idempotent.

    ``fseq`` numbers the robot's verdicts 1, 2, 3, ... in the order the operator gave them, within
    the base's verdict log ``epoch``; the robot applies them in that order. ``acked`` is the highest
    ``fseq`` the base has an ack for: the base never sends those again, so the robot must not wait
    for them (a robot whose state was lost jumps to it).
    """

    robot: RobotId
    seq: UInt
    verdict: Annotated[Str, one_of(VERDICTS)]
    id: Annotated[Str, non_empty]
    fseq: Annotated[UInt, at_least(1)]
    acked: UInt
    epoch: Id

    def validate(self) -> None:
        if self.acked >= self.fseq:
            raise ProtocolError(f"acked: {self.acked} must be below fseq {self.fseq}")


@message("feedback_ack")
class FeedbackAck(Message):
    """``{p}/{robot}/feedback-ack``: every verdict up to ``fseq`` of log ``epoch`` is applied (cumulative)."""

    robot: RobotId
    fseq: UInt
    epoch: Id


@message("status")
class Status(Message):
    """``{p}/{robot}/status``: a service's periodic health: rates, queue sizes, counters."""

    robot: RobotId
    service: Id
    stamp: Float
    fps: Float = 0.0
    counters: Counters = field(default_factory=dict)  # e.g. outbox_count, memory_size, bad_messages


@message("annotation")
class Annotation(Message):
    """``{p}/base/annotation``: the operator's boxes on an interesting scene, for the trainer.

    ``id`` makes it idempotent; ``image`` references the stored scene image at the base (the
    inbox serves it); boxes are ``{box: [x1, y1, x2, y2] in image pixels, label, score}``.
    """

    id: Annotated[Str, non_empty]
    robot: RobotId
    seq: UInt
    image: Str
    width: UInt
    height: UInt
    boxes: Boxes
    stamp: Float

    def validate(self) -> None:
        for i, b in enumerate(self.boxes):
            x1, y1, x2, y2 = b["box"]
            if x1 < 0 or y1 < 0 or x2 > self.width or y2 > self.height:
                raise ProtocolError(f"boxes[{i}].box: {b['box']} is not inside the {self.width}x{self.height} image")


@message("head")
class HeadUpdate(Message):
    """``{p}/model/head``: the detector's last layer (cosine weights + box regression).

    ``version`` is monotonic per trainer; ``model_id`` is the hash of the frozen model the head
    belongs to (a robot with another model refuses it); ``slot_names`` are the class names in
    slot order (slot 0 background, ``""`` = unused); ``checksum`` is the sha256 of the header and
    tensor bytes (:func:`shared.detection.headsync.head_checksum`).
    """

    version: Annotated[UInt, at_least(1)]
    model_id: Id
    slot_names: Annotated[Names, _background_first]
    scale: Float
    tensors: Tensors
    checksum: Str
    stamp: Float
    iteration: UInt = 0


@message("detections")
class Detections(Message):
    """``{p}/{robot}/detections``: the onboard detector's boxes on frame ``seq`` (frame pixels)."""

    robot: RobotId
    seq: UInt
    stamp: Float
    boxes: Boxes
    head_version: UInt = 0
    model_id: Str = ""
    width: UInt = 0
    height: UInt = 0
    latency_s: Float = 0.0          # frame stamp -> detections published
    informed: Names = field(default_factory=list)  # human-informed (not base) classes of the head
    thresholds: Counters = field(default_factory=dict)  # class -> its calibrated score threshold, where the head gave one


@message("trainer_status")
class TrainerStatus(Message):
    """``{p}/base/trainer/status``: the trainer's progress for the UI."""

    stamp: Float
    state: Str                      # idle | imprinting | training
    iteration: UInt = 0
    loss: Float = 0.0
    head_version: UInt = 0
    model_id: Str = ""
    classes: Counters = field(default_factory=dict)  # class name -> shots (boxes) in the pool
    pool_images: UInt = 0
    it_per_s: Float = 0.0
    annotations: UInt = 0
    bad_messages: UInt = 0          # annotations rejected (undecodable, or their image unreadable)
    thresholds: Counters = field(default_factory=dict)  # taught class -> calibrated score threshold of the latest head
    calibration_images: UInt = 0    # base photos the thresholds are calibrated on (shared.detection.calibrate)


@message("frame_score")
class FrameScore(Message):
    """``{p}/{robot}/score`` (robot-local): what the filter computed for one camera frame it scored.

    ``count`` numbers the scored frames 1, 2, 3, ... since the filter started (its ``frames_scored``):
    a gap in ``count`` is a lost message, a gap in ``seq`` without one a frame the filter skipped.
    """

    robot: RobotId
    seq: UInt                       # the camera frame's seq
    stamp: Float                    # when it was scored, Unix seconds
    memory: Float                   # the visual memory's interestingness
    fused: Float                    # max(memory, confidence of a human-informed class): what selection uses
    count: UInt                     # this is the filter's count-th scored frame


@message("link_seen")
class LinkSeen(Message):
    """Reply of the base router to a query on ``{p}/link/seen/{robot}/{service}`` (a robot peer's
    link guard, services/link/guard.py): whether the router holds that service's liveliness token
    (``seen`` 1 or 0), and the base services' tokens it holds (``{p}/alive/base/*``). A zenoh
    transport the router rebuilt while the peer kept its own carries neither side's declarations
    again; this is how the peer finds out (docs/link.md, "The link guard")."""

    robot: RobotId
    service: Id
    seen: Annotated[UInt, one_of((0, 1))]
    tokens: Names = field(default_factory=list)


def encode(msg: Message) -> bytes:
    """Validate then pack: we never put on the wire what we would refuse to read."""
    wire = {"v": SCHEMA_VERSION, "type": msg.TYPE}
    wire.update((name, getattr(msg, name)) for name, _, _ in msg.WIRE_FIELDS)  # to_wire's deep copy packs the same
    payload = msgpack.packb(wire, use_bin_type=True)
    decode(type(msg), payload)
    return payload


def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
    """Unpack and validate ``payload`` as a ``cls`` message, or raise :class:`ProtocolError`."""
    if MESSAGE_TYPES.get(cls.TYPE) is not cls:
        raise TypeError(f"{cls.__name__} is not declared with @message")  # it would check no field
    payload = bytes(payload)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=MAX_PAYLOAD_BYTES,
                               max_str_len=64 * 1024, max_array_len=4096, max_map_len=1024)
    except Exception as e:  # msgpack raises several unrelated types for truncated/garbage input
        why = str(e) or f"invalid msgpack bytes (the payload starts {payload[:8].hex()})"  # FormatError says nothing
        raise ProtocolError(f"not a msgpack message: {type(e).__name__}: {why}") from None
    if not isinstance(data, dict):
        raise ProtocolError(f"expected a msgpack map, got {type(data).__name__}")
    version = data.get("v")
    if version != SCHEMA_VERSION:
        raise ProtocolError(f"v: schema version {version!r} not supported (this side speaks {SCHEMA_VERSION})")
    if data.get("type") != cls.TYPE:
        raise ProtocolError(f"type: expected {cls.TYPE!r}, got {data.get('type')!r}")
    kwargs = {}
    for name, check, has_default in cls.WIRE_FIELDS:
        if name in data:
            kwargs[name] = check(name, data[name])
        elif not has_default:
            raise ProtocolError(f"{name}: required field missing")
    msg = cls(**kwargs)
    msg.validate()
    return msg
