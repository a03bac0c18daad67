"""The wire contract: round trips, and a precise error for every kind of bad message."""
import time

import msgpack
import pytest

from shared.wire.protocol import (MAX_JPEG_BYTES, MESSAGE_TYPES, Annotation, Feedback, FeedbackAck, Frame, Keys,
                             ProtocolError, Scene, SceneAck, Status, decode)

JPEG = b"\xff\xd8\xff\xe0" + b"\0" * 16 + b"\xff\xd9"


def good_messages():
    now = time.time()
    return [
        Frame("robot1", 3, now, JPEG, 320, 240),
        Scene("robot1", 7, now, 0.8, JPEG, 320, 240, boxes=[{"box": [1, 2, 3, 4], "label": "fish", "score": 0.9}]),
        SceneAck("robot1", 7),
        Feedback("robot1", 7, "uninteresting", "fb-1", 3, 1, "log-a"),
        Status("robot1", "filter", now, 12.5, {"outbox_count": 3, "mode": "adaptive"}),
        Annotation("a-1", "robot1", 7, "robot1/7", 320, 240, [{"box": [0, 0, 10, 10], "label": "starfish"}], now),
        FeedbackAck("robot1", 3, "log-a"),
    ]


@pytest.mark.parametrize("msg", good_messages(), ids=lambda m: m.TYPE)
def test_round_trip(msg):
    back = decode(type(msg), msg.encode())
    assert back == decode(type(msg), back.encode())
    for name in msg.SPEC:
        if name != "boxes":
            assert getattr(back, name) == getattr(msg, name)


def test_every_type_is_registered():
    assert set(MESSAGE_TYPES) == {"frame", "scene", "scene_ack", "feedback", "feedback_ack", "status", "annotation",
                                  "head", "detections", "trainer_status"}


def wire(msg, **changes):
    d = msg.to_wire()
    for k, v in changes.items():
        if v is KeyError:
            d.pop(k)
        else:
            d[k] = v
    return msgpack.packb(d, use_bin_type=True)


FRAME = good_messages()[0]
SCENE = good_messages()[1]


@pytest.mark.parametrize("payload, match", [
    (b"", "not a msgpack"),
    (b"\xc1garbage", "not a msgpack"),
    (FRAME.encode()[:-10], "not a msgpack"),                 # truncated
    (msgpack.packb([1, 2, 3]), "expected a msgpack map"),
    (wire(FRAME, v=2), "schema version 2 not supported"),
    (wire(FRAME, v=KeyError), "schema version None"),
    (wire(FRAME, type="scene"), "type: expected 'frame'"),
    (wire(FRAME, seq=KeyError), "seq: required field missing"),
    (wire(FRAME, seq="7"), "seq: expected an integer"),
    (wire(FRAME, seq=-1), "seq: -1 out of range"),
    (wire(FRAME, seq=True), "seq: expected an integer"),
    (wire(FRAME, stamp=float("nan")), "stamp: nan is not finite"),
    (wire(FRAME, robot="a/b"), "robot: 'a/b' is not an id"),
    (wire(FRAME, robot="alive"), "robot: 'alive' is reserved"),
    (wire(FRAME, robot="x" * 300), "robot: .* is not an id"),
    (wire(FRAME, jpeg=b"\x89PNG\r\n\x1a\n"), "jpeg: not a JPEG"),
    (wire(FRAME, jpeg="text"), "jpeg: expected bytes"),
], ids=lambda x: x if isinstance(x, str) else None)
def test_bad_frames_rejected_with_precise_error(payload, match):
    with pytest.raises(ProtocolError, match=match):
        decode(Frame, payload)


def test_oversized_payload_rejected_before_unpacking():
    big = JPEG[:4] + b"\0" * (MAX_JPEG_BYTES + 1)
    with pytest.raises(ProtocolError, match="jpeg: .* at most|exceeds|not a msgpack"):
        decode(Frame, wire(FRAME, jpeg=big))
    with pytest.raises(ProtocolError, match="exceeds"):
        decode(Frame, b"\0" * (MAX_JPEG_BYTES * 2))


def test_jpeg_size_limit_is_exact():
    decode(Frame, wire(FRAME, jpeg=JPEG[:4] + b"\0" * (MAX_JPEG_BYTES - 4)))
    with pytest.raises(ProtocolError, match="at most"):
        decode(Frame, wire(FRAME, jpeg=JPEG[:4] + b"\0" * (MAX_JPEG_BYTES - 3)))


@pytest.mark.parametrize("boxes, match", [
    ([{"box": [5, 5, 1, 1], "label": "x"}], r"boxes\[0\].box: needs x2 > x1"),
    ([{"box": [0, 0, 1], "label": "x"}], r"boxes\[0\].box: expected"),
    ([{"box": [0, 0, 1, 1], "label": ""}], r"boxes\[0\].label: empty"),
    ([{"box": [0, 0, 1, 1], "label": "x" * 65}], r"boxes\[0\].label: 65 characters"),
    ([{"box": [0, 0, 1, 1]}], r"boxes\[0\].label: expected a string"),
    ("nope", "boxes: expected a list"),
    ([{"box": [0, 0, 1, 1], "label": "x"}] * 101, "at most 100"),
])
def test_bad_boxes(boxes, match):
    with pytest.raises(ProtocolError, match=match):
        decode(Scene, wire(SCENE, boxes=boxes))


def test_strings_are_bounded():
    with pytest.raises(ProtocolError, match="source: 300 characters, at most 256"):
        decode(Scene, wire(SCENE, source="s" * 300))


def test_feedback_verdict_and_id_checked():
    fb = good_messages()[3]
    with pytest.raises(ProtocolError, match="verdict: 'boring' not one of"):
        decode(Feedback, wire(fb, verdict="boring"))
    with pytest.raises(ProtocolError, match="id: empty"):
        decode(Feedback, wire(fb, id=""))


@pytest.mark.parametrize("changes, match", [
    ({"fseq": 0}, "fseq: must be >= 1"),
    ({"fseq": -1}, r"fseq: -1 out of range"),
    ({"fseq": "3"}, "fseq: expected an integer, got str"),
    ({"fseq": KeyError}, "fseq: required field missing"),
    ({"acked": 3}, "acked: 3 must be below fseq 3"),
    ({"acked": KeyError}, "acked: required field missing"),
    ({"epoch": "a/b"}, "epoch: 'a/b' is not an id"),
    ({"epoch": KeyError}, "epoch: required field missing"),
])
def test_feedback_order_fields_checked(changes, match):
    with pytest.raises(ProtocolError, match=match):
        decode(Feedback, wire(good_messages()[3], **changes))


@pytest.mark.parametrize("payload, match", [
    (b"", "not a msgpack"),
    (FeedbackAck("robot1", 3, "log-a").encode()[:-4], "not a msgpack"),           # truncated
    (wire(FeedbackAck("robot1", 3, "log-a"), type="scene_ack"), "type: expected 'feedback_ack'"),
    (SceneAck("robot1", 3).encode(), "type: expected 'feedback_ack'"),              # wrong type
    (wire(FeedbackAck("robot1", 3, "log-a"), fseq=1.5), "fseq: expected an integer, got float"),
    (wire(FeedbackAck("robot1", 3, "log-a"), fseq=True), "fseq: expected an integer, got bool"),
    (wire(FeedbackAck("robot1", 3, "log-a"), robot="base"), "reserved"),
    (wire(FeedbackAck("robot1", 3, "log-a"), epoch=KeyError), "epoch: required field missing"),
    (b"\x92" + b"\xff" * (9 * 1024 * 1024), "exceeds"),                                # oversized
])
def test_bad_feedback_acks(payload, match):
    with pytest.raises(ProtocolError, match=match):
        decode(FeedbackAck, payload)


def test_annotation_boxes_must_be_inside_image():
    ann = good_messages()[5]
    with pytest.raises(ProtocolError, match="not inside the 320x240 image"):
        decode(Annotation, wire(ann, boxes=[{"box": [300, 200, 330, 230], "label": "x"}]))


def test_encode_refuses_what_decode_would_refuse():
    with pytest.raises(ProtocolError):
        Frame("bad/robot", 0, 0.0, JPEG, 1, 1).encode()


def test_optional_fields_default():
    d = SCENE.to_wire()
    for k in ("source", "memory_score", "boxes", "head_version", "frame_seq"):
        d.pop(k)
    s = decode(Scene, msgpack.packb(d, use_bin_type=True))
    assert (s.source, s.boxes, s.head_version, s.frame_seq) == ("memory", [], 0, 0)


def test_keys():
    k = Keys("airint")
    assert k.frame("r1") == "airint/r1/frame"
    assert k.scene("r1", 5) == "airint/r1/scene/5"
    assert k.scenes() == "airint/*/scene/**"
    assert k.scene_ack("r1") == "airint/r1/scene-ack"
    assert k.feedback("r1") == "airint/r1/feedback"
    assert k.feedback_ack("r1") == "airint/r1/feedback-ack"
    assert k.feedback_ack() == "airint/*/feedback-ack"
    assert k.status("r1") == "airint/r1/status"
    assert k.alive("r1", "filter") == "airint/alive/r1/filter"
    assert k.annotation() == "airint/base/annotation"
    assert k.parse_alive("airint/alive/r1/filter") == ("r1", "filter")
    assert k.parse_alive("airint/r1/status") is None
    assert k.parse_scene("airint/r1/scene/12") == ("r1", 12)
    assert k.parse_scene("airint/r1/scene/x") is None
    k2 = Keys("lab/airint")
    assert k2.parse_scene("lab/airint/r2/scene/3") == ("r2", 3)
    assert k2.parse_alive("lab/airint/alive/r2/camera") == ("r2", "camera")
    for bad in ("", "a/*", "/a", "a/"):
        with pytest.raises(ValueError):
            Keys(bad)
