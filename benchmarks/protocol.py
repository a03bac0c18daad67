"""Wire messages: encode and decode cost of a Scene and a Frame, and how a bad field is named.

``shared/wire/protocol.py`` declares each message once (dataclass fields whose annotations carry
their checks). This measures that declaration beside the same two messages declared with msgspec
(when installed) and with pydantic (a FastAPI dependency), each as strict as the library can say
it. ``python -m benchmarks.protocol --baseline-rev cf9c14a`` adds the module as it was at a git
revision (cf9c14a: the hand-written checks of each field's ``SPEC`` entry, before the
declaration); docs/protocol.md ("Why this declaration") has the figures that chose it.

Decode is payload -> checked message; encode is field values -> checked payload (what a sender
does: the protocol packs, then decodes to refuse what a receiver would refuse).
"""

# no `from __future__ import annotations`: the candidates below declare their types in local scope
import argparse
import datetime
import importlib.util
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Callable

import msgpack

from shared.wire import protocol as proto

T = 1700000000.25
BAD_FIELDS = {  # scene field -> bad value, each refused by every candidate
    "seq": -1,
    "robot": "a/b",
    "boxes": [{"box": [0, 0, 10, 10], "label": ""}],
}


def _jpeg() -> bytes:
    """A 320x240 JPEG of about 30 KB (a scene's size at the filter's resolution), deterministic."""
    import cv2
    import numpy as np

    small = np.random.default_rng(0).integers(0, 256, (45, 60, 3), dtype=np.uint8)
    img = cv2.resize(small, (320, 240), interpolation=cv2.INTER_CUBIC)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


def _values(jpeg: bytes) -> dict[str, dict]:
    boxes = [{"box": [10.0 + i, 20.0, 110.0, 140.5], "label": f"class{i}", "score": 0.5 + i / 10} for i in range(3)]
    return {"frame": dict(robot="robot1", seq=123456, stamp=T, jpeg=jpeg, width=320, height=240),
            "scene": dict(robot="robot1", seq=1700000000123, stamp=T, score=0.81, jpeg=jpeg, width=320, height=240,
                          source="memory+detector", memory_score=0.62, boxes=boxes, head_version=3, frame_seq=123456)}


@dataclass
class _Candidate:
    """One way to declare Frame and Scene; ``kind`` is "frame" or "scene"."""

    name: str
    encode: Callable[[str, dict], bytes]      # (kind, field values) -> checked payload
    decode: Callable[[str, bytes], Any]       # (kind, payload) -> checked message
    error: type[Exception] | tuple            # what decode raises for a bad message
    note: str = ""


def _module_candidate(mod, name: str) -> _Candidate:
    classes = {"frame": mod.Frame, "scene": mod.Scene}
    return _Candidate(name, lambda kind, v: classes[kind](**v).encode(),
                      lambda kind, p: mod.decode(classes[kind], p), mod.ProtocolError)


def _msgspec_candidate() -> _Candidate | None:
    try:
        import msgspec
    except ImportError:
        return None
    from msgspec import Meta

    class TooBig(ValueError):
        pass

    def finite(name, x):
        if not math.isfinite(x):
            raise ValueError(f"{name}: {x} is not finite")  # msgspec reports it as a ValidationError

    UInt = Annotated[int, Meta(ge=0, le=2**63 - 1)]
    RobotId = Annotated[str, Meta(pattern=proto.ID_PATTERN.pattern)]
    Jpeg = Annotated[bytes, Meta(max_length=proto.MAX_JPEG_BYTES)]

    class Box(msgspec.Struct, frozen=True):
        box: Annotated[list[float], Meta(min_length=4, max_length=4)]
        label: Annotated[str, Meta(min_length=1, max_length=64)]
        score: float = 1.0

        def __post_init__(self):
            for x in (*self.box, self.score):
                finite("box", x)
            x1, y1, x2, y2 = self.box
            if not (x2 > x1 and y2 > y1):
                raise ValueError("box: needs x2 > x1 and y2 > y1")

    def envelope(m, tag):
        if m.v != proto.SCHEMA_VERSION or m.type != tag:
            raise ValueError(f"v/type: {m.v!r}/{m.type!r}")
        if m.robot in proto.RESERVED_IDS:
            raise ValueError(f"robot: {m.robot!r} is reserved")
        finite("stamp", m.stamp)
        if len(m.jpeg) < 4 or m.jpeg[:2] != b"\xff\xd8":
            raise ValueError("jpeg: not a JPEG (no SOI marker)")

    # kw_only: the envelope fields come first on the wire (as in the protocol) and have defaults
    class Frame(msgspec.Struct, frozen=True, kw_only=True):
        v: int = proto.SCHEMA_VERSION
        type: str = "frame"
        robot: RobotId
        seq: UInt
        stamp: float
        jpeg: Jpeg
        width: UInt
        height: UInt

        def __post_init__(self):
            envelope(self, "frame")

    class Scene(msgspec.Struct, frozen=True, kw_only=True):
        v: int = proto.SCHEMA_VERSION
        type: str = "scene"
        robot: RobotId
        seq: UInt
        stamp: float
        score: float
        jpeg: Jpeg
        width: UInt
        height: UInt
        source: Annotated[str, Meta(max_length=proto.MAX_STR)] = "memory"
        memory_score: float = 0.0
        boxes: Annotated[list[Box], Meta(max_length=proto.MAX_BOXES)] = []
        head_version: UInt = 0
        frame_seq: UInt = 0

        def __post_init__(self):
            envelope(self, "scene")
            finite("score", self.score)
            finite("memory_score", self.memory_score)

    decoders = {"frame": msgspec.msgpack.Decoder(Frame), "scene": msgspec.msgpack.Decoder(Scene)}
    classes = {"frame": Frame, "scene": Scene}
    enc = msgspec.msgpack.Encoder()

    def decode(kind, p):
        if len(p) > proto.MAX_PAYLOAD_BYTES:  # before unpacking, as the protocol does
            raise TooBig(f"payload of {len(p)} bytes")
        return decoders[kind].decode(p)

    def encode(kind, v):
        payload = enc.encode(classes[kind](**v))  # msgspec checks nothing on construction:
        decode(kind, payload)                     # decode to refuse what a receiver would
        return payload

    return _Candidate(f"msgspec {msgspec.__version__}", encode, decode, (msgspec.ValidationError, TooBig),
                      "boxes decode to Box structs, not dicts")


def _pydantic_candidate() -> _Candidate:
    import pydantic
    from typing import Literal

    from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

    def not_reserved(v):
        if v in proto.RESERVED_IDS:
            raise ValueError(f"{v!r} is reserved")
        return v

    def soi(v):
        if len(v) < 4 or v[:2] != b"\xff\xd8":
            raise ValueError("not a JPEG (no SOI marker)")
        return v

    Finite = Annotated[float, Field(allow_inf_nan=False)]
    UInt = Annotated[int, Field(ge=0, le=2**63 - 1)]
    RobotId = Annotated[str, Field(pattern=proto.ID_PATTERN.pattern), AfterValidator(not_reserved)]
    Jpeg = Annotated[bytes, Field(max_length=proto.MAX_JPEG_BYTES), AfterValidator(soi)]
    strict = ConfigDict(frozen=True, strict=True)  # strict: no "7" -> 7, no True -> 1

    class Box(BaseModel):
        model_config = strict
        box: Annotated[list[Finite], Field(min_length=4, max_length=4)]
        label: Annotated[str, Field(min_length=1, max_length=64)]
        score: Finite = 1.0

        @model_validator(mode="after")
        def positive_area(self):
            x1, y1, x2, y2 = self.box
            if not (x2 > x1 and y2 > y1):
                raise ValueError("box: needs x2 > x1 and y2 > y1")
            return self

    class Frame(BaseModel):
        model_config = strict
        v: Literal[1] = 1
        type: Literal["frame"] = "frame"
        robot: RobotId
        seq: UInt
        stamp: Finite
        jpeg: Jpeg
        width: UInt
        height: UInt

    class Scene(BaseModel):
        model_config = strict
        v: Literal[1] = 1
        type: Literal["scene"] = "scene"
        robot: RobotId
        seq: UInt
        stamp: Finite
        score: Finite
        jpeg: Jpeg
        width: UInt
        height: UInt
        source: Annotated[str, Field(max_length=proto.MAX_STR)] = "memory"
        memory_score: Finite = 0.0
        boxes: Annotated[list[Box], Field(max_length=proto.MAX_BOXES)] = []
        head_version: UInt = 0
        frame_seq: UInt = 0

    classes = {"frame": Frame, "scene": Scene}

    def decode(kind, p):
        if len(p) > proto.MAX_PAYLOAD_BYTES:
            raise ValueError(f"payload of {len(p)} bytes")
        data = msgpack.unpackb(p, raw=False, strict_map_key=True, max_bin_len=proto.MAX_PAYLOAD_BYTES)
        return classes[kind].model_validate(data)

    def encode(kind, v):  # construction validates (strict); model_dump gives plain dicts and lists
        return msgpack.packb(classes[kind](**v).model_dump(), use_bin_type=True)

    return _Candidate(f"pydantic {pydantic.VERSION}", encode, decode, (pydantic.ValidationError, ValueError),
                      "boxes decode to Box models, not dicts")


def _time_us(fns: dict[Any, Callable[[], Any]], budget_s: float, rounds: int = 7) -> dict[Any, float]:
    """Microseconds per call of each function: the best of ``rounds`` rounds taken in turns.

    In turns, so a busy spell of a shared machine hits every candidate alike; the best round,
    because interference only ever adds time.
    """
    sizes = {}
    for k, fn in fns.items():
        t0 = time.perf_counter()
        fn()
        sizes[k] = max(10, int(budget_s / len(fns) / rounds / max(time.perf_counter() - t0, 1e-7)))
    best = dict.fromkeys(fns, math.inf)
    for _ in range(rounds):
        for k, fn in fns.items():
            n = sizes[k]
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            best[k] = min(best[k], (time.perf_counter() - t0) / n * 1e6)
    return best


def _error(c: _Candidate, payload: bytes) -> str:
    try:
        c.decode("scene", payload)
    except c.error as e:
        return "; ".join(line.strip() for line in str(e).splitlines() if line.strip())
    return "ACCEPTED"


def bench_protocol(budget_s: float = 2.5, baseline: Any = None) -> dict:
    """Per candidate: encode/decode microseconds of a Scene and a Frame, byte identity, errors.

    ``budget_s`` is split over the timings (make bench: well under 5 s in all). ``baseline``: an
    older protocol module to measure beside (``--baseline-rev``).
    """
    jpeg = _jpeg()
    values = _values(jpeg)
    cands = [_module_candidate(proto, "declared (shared/wire/protocol.py)")]
    if baseline is not None:
        cands.insert(0, _module_candidate(baseline, "hand-written (baseline)"))
    cands += [c for c in (_msgspec_candidate(), _pydantic_candidate()) if c is not None]
    wire = {k: proto.encode(getattr(proto, k.capitalize())(**v)) for k, v in values.items()}
    bad = {}
    for f, x in BAD_FIELDS.items():
        d = msgpack.unpackb(wire["scene"], raw=False)
        d[f] = x
        bad[f] = msgpack.packb(d, use_bin_type=True)
    out = {"jpeg_bytes": len(jpeg), "scene_payload_bytes": len(wire["scene"]),
           "frame_payload_bytes": len(wire["frame"]), "scene_boxes": len(values["scene"]["boxes"]), "candidates": {}}
    fns = {}
    for c in cands:
        for kind in ("scene", "frame"):
            fns[c.name, f"{kind}_decode_us"] = lambda c=c, kind=kind: c.decode(kind, wire[kind])
            fns[c.name, f"{kind}_encode_us"] = lambda c=c, kind=kind: c.encode(kind, values[kind])
    times = _time_us(fns, budget_s)
    for c in cands:
        row = {"note": c.note, **{k: us for (name, k), us in times.items() if name == c.name}}
        for kind in ("scene", "frame"):
            row[f"{kind}_bytes_identical"] = c.encode(kind, values[kind]) == wire[kind]
        row["errors"] = {f: _error(c, p) for f, p in bad.items()}
        out["candidates"][c.name] = row
    ref = out["candidates"][cands[0].name]
    for row in out["candidates"].values():
        for k in ("scene_decode_us", "frame_decode_us", "scene_encode_us", "frame_encode_us"):
            row[k.replace("_us", "_ratio")] = row[k] / ref[k]
    out["ratios_to"] = cands[0].name
    return out


def markdown_table(r: dict) -> list[str]:
    """The figures as a markdown table: microseconds and, in brackets, the ratio to the first row."""
    lines = [f"Scene: {r['scene_payload_bytes']} bytes on the wire ({r['jpeg_bytes']}-byte JPEG, "
             f"{r['scene_boxes']} boxes); Frame: {r['frame_payload_bytes']} bytes. Microseconds per message "
             f"(ratio to {r['ratios_to']}); encode includes the check.", "",
             "| declaration | scene decode | frame decode | scene encode | frame encode | same bytes | "
             "error for `seq: -1` | error for a box with an empty label |", "|---|---|---|---|---|---|---|---|"]
    for name, row in r["candidates"].items():
        cells = [f"{row[f'{k}_us']:.1f} ({row[f'{k}_ratio']:.2f})" for k in
                 ("scene_decode", "frame_decode", "scene_encode", "frame_encode")]
        same = "yes" if row["scene_bytes_identical"] and row["frame_bytes_identical"] else "no"
        errs = [_code(row["errors"][f], 110) for f in ("seq", "boxes")]
        lines.append(f"| {name}{' (' + row['note'] + ')' if row['note'] else ''} | " + " | ".join(cells)
                     + f" | {same} | " + " | ".join(errs) + " |")
    return lines


def _code(text: str, width: int) -> str:
    """``text`` as a markdown code span in a table cell (it may hold backticks), cut to ``width``."""
    text = text if len(text) <= width else text[:width - 1] + "…"
    return "`` " + text.replace("|", "\\|") + " ``"


def _module_at(rev: str):
    """``shared/wire/protocol.py`` as it was at git revision ``rev``, imported under another name."""
    src = subprocess.run(["git", "show", f"{rev}:shared/wire/protocol.py"], check=True, capture_output=True,
                         text=True, cwd=Path(__file__).resolve().parents[1]).stdout
    path = Path(tempfile.mkdtemp()) / "protocol_baseline.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("protocol_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline-rev", help="also measure shared/wire/protocol.py at this git revision")
    ap.add_argument("--budget-s", type=float, default=2.5)
    ap.add_argument("--json", action="store_true", help="print every figure as JSON instead of the table")
    ap.add_argument("--out", help="also write the table to this markdown file (bench/protocol_decode.md)")
    args = ap.parse_args(argv)
    r = bench_protocol(args.budget_s, _module_at(args.baseline_rev) if args.baseline_rev else None)
    table = markdown_table(r)
    print(json.dumps(r, indent=2) if args.json else "\n".join(table))
    if args.out:
        cmd = " ".join(["python -m benchmarks.protocol", *(argv if argv is not None else sys.argv[1:])])
        Path(args.out).write_text("\n".join([
            "# Wire messages: encode and decode", "",
            f"Written by `{cmd}` on {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
            f"Python {platform.python_version()}, {datetime.date.today().isoformat()}: one run, every candidate "
            "timed in turns, best of 7 rounds. docs/protocol.md (\"Why this declaration\") says what was chosen "
            "and why.",
            "", *table, ""]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
