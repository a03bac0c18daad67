"""The wire contract: round trips, and a precise error for every kind of bad message."""
import dataclasses
import struct
import time

import msgpack
import pytest

from shared.wire.protocol import (MAX_JPEG_BYTES, MESSAGE_TYPES, Annotation, Detections, Feedback, FeedbackAck, Frame,
                                  FrameScore, HeadUpdate, Keys, LinkSeen, Message, ProtocolError, Scene, SceneAck,
                                  Status, TrainerStatus, UInt, decode, message)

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
        FrameScore("robot1", 3, now, 0.25, 0.75, 1),
        LinkSeen("robot1", "filter", 1, ["airint/alive/base/inbox"]),
    ]


@pytest.mark.parametrize("msg", good_messages(), ids=lambda m: m.TYPE)
def test_round_trip(msg):
    back = decode(type(msg), msg.encode())
    assert back == decode(type(msg), back.encode())
    for f in dataclasses.fields(msg):
        if f.name != "boxes":
            assert getattr(back, f.name) == getattr(msg, f.name)


def test_every_type_is_registered():
    assert set(MESSAGE_TYPES) == {"frame", "scene", "scene_ack", "feedback", "feedback_ack", "status", "annotation",
                                  "head", "detections", "trainer_status", "frame_score", "link_seen"}



# The wire format is frozen: each message type encoded as the hand-written checks did before the
# messages were declared once. A change here is a change of the contract (docs/protocol.md).
GOLDEN_JPEG = b"\xff\xd8\xff\xe0" + bytes(range(16)) + b"\xff\xd9"
GOLDEN_T = 1700000000.25


def golden_messages():
    j, t = GOLDEN_JPEG, GOLDEN_T
    return {
        "frame": Frame("robot1", 3, t, j, 320, 240),
        "frame_int_stamp": Frame("r-2", 0, 5, j, 1, 1),           # an int in a float field stays an int
        "scene_defaults": Scene("robot1", 1700000000123, t, 0.8, j, 320, 240),
        "scene_full": Scene("robot1", 7, t, 0.75, j, 640, 480, source="memory+detector", memory_score=0.5,
                            boxes=[{"box": [1, 2, 3, 4], "label": "fish", "score": 0.9},
                                   {"box": [10.5, 20.0, 30.25, 40.0], "label": "starfish"}],
                            head_version=4, frame_seq=99),
        "scene_ack": SceneAck("robot1", 7),
        "feedback": Feedback("robot1", 7, "uninteresting", "fb-1", 3, 1, "log-a"),
        "feedback_ack": FeedbackAck("robot1", 3, "log-a"),
        "status": Status("robot1", "filter", t, 12.5, {"outbox_count": 3, "mode": "adaptive", "last_score": 0.25}),
        "status_defaults": Status("robot1", "camera", t),
        "annotation": Annotation("a-1", "robot1", 7, "robot1/7", 320, 240,
                                 [{"box": [0, 0, 10, 10], "label": "starfish", "score": 1.0}], t),
        "head": HeadUpdate(3, "model-abc", ["__background__", "fish", ""], 20.0,
                           {"cls_weight": {"dtype": "float16", "shape": [3, 2], "data": struct.pack("<6e", *[0.5] * 6)},
                            "active": {"dtype": "bool", "shape": [3], "data": b"\x00\x01\x00"}},
                           "ab" * 32, t, 17),
        "detections": Detections("robot1", 12, t, [{"box": [1.0, 2.0, 3.0, 4.0], "label": "fish", "score": 0.5}],
                                 head_version=2, model_id="model-abc", width=320, height=240, latency_s=0.03,
                                 informed=["fish"]),
        "detections_defaults": Detections("robot1", 12, t, []),
        "trainer_status": TrainerStatus(t, "training", iteration=40, loss=0.125, head_version=2, model_id="model-abc",
                                        classes={"fish": 3}, pool_images=5, it_per_s=11.5, annotations=6,
                                        bad_messages=1),
        "trainer_status_defaults": TrainerStatus(t, "idle"),
        "frame_score": FrameScore("robot1", 42, t, 0.5, 0.75, 7),
        "frame_score_ints": FrameScore("r2", 0, 3, 0, 1, 1),
        "link_seen": LinkSeen("robot1", "filter", 1, ["airint/alive/base/inbox", "airint/alive/base/router"]),
        "link_seen_defaults": LinkSeen("robot1", "ghost", 0),
    }


GOLDEN = {  # encode().hex() by the hand-written SPEC checks of cf9c14a (frame_score: by its first, SPEC-style code)
    "frame": (
        "88a17601a474797065a56672616d65a5726f626f74a6726f626f7431a373657103a57374616d70cb41d954fc40100000a46a"
        "706567c416ffd8ffe0000102030405060708090a0b0c0d0e0fffd9a57769647468cd0140a6686569676874ccf0"
    ),
    "frame_int_stamp": (
        "88a17601a474797065a56672616d65a5726f626f74a3722d32a373657100a57374616d7005a46a706567c416ffd8ffe00001"
        "02030405060708090a0b0c0d0e0fffd9a5776964746801a668656967687401"
    ),
    "scene_defaults": (
        "8ea17601a474797065a57363656e65a5726f626f74a6726f626f7431a3736571cf0000018bcfe5687ba57374616d70cb41d9"
        "54fc40100000a573636f7265cb3fe999999999999aa46a706567c416ffd8ffe0000102030405060708090a0b0c0d0e0fffd9"
        "a57769647468cd0140a6686569676874ccf0a6736f75726365a66d656d6f7279ac6d656d6f72795f73636f7265cb00000000"
        "00000000a5626f78657390ac686561645f76657273696f6e00a96672616d655f73657100"
    ),
    "scene_full": (
        "8ea17601a474797065a57363656e65a5726f626f74a6726f626f7431a373657107a57374616d70cb41d954fc40100000a573"
        "636f7265cb3fe8000000000000a46a706567c416ffd8ffe0000102030405060708090a0b0c0d0e0fffd9a57769647468cd02"
        "80a6686569676874cd01e0a6736f75726365af6d656d6f72792b6465746563746f72ac6d656d6f72795f73636f7265cb3fe0"
        "000000000000a5626f7865739283a3626f789401020304a56c6162656ca466697368a573636f7265cb3feccccccccccccd82"
        "a3626f7894cb4025000000000000cb4034000000000000cb403e400000000000cb4044000000000000a56c6162656ca87374"
        "617266697368ac686561645f76657273696f6e04a96672616d655f73657163"
    ),
    "scene_ack": "84a17601a474797065a97363656e655f61636ba5726f626f74a6726f626f7431a373657107",
    "feedback": (
        "89a17601a474797065a8666565646261636ba5726f626f74a6726f626f7431a373657107a776657264696374ad756e696e74"
        "6572657374696e67a26964a466622d31a46673657103a561636b656401a565706f6368a56c6f672d61"
    ),
    "feedback_ack": (
        "85a17601a474797065ac666565646261636b5f61636ba5726f626f74a6726f626f7431a46673657103a565706f6368a56c6f"
        "672d61"
    ),
    "status": (
        "87a17601a474797065a6737461747573a5726f626f74a6726f626f7431a773657276696365a666696c746572a57374616d70"
        "cb41d954fc40100000a3667073cb4029000000000000a8636f756e7465727383ac6f7574626f785f636f756e7403a46d6f64"
        "65a86164617074697665aa6c6173745f73636f7265cb3fd0000000000000"
    ),
    "status_defaults": (
        "87a17601a474797065a6737461747573a5726f626f74a6726f626f7431a773657276696365a663616d657261a57374616d70"
        "cb41d954fc40100000a3667073cb0000000000000000a8636f756e7465727380"
    ),
    "annotation": (
        "8aa17601a474797065aa616e6e6f746174696f6ea26964a3612d31a5726f626f74a6726f626f7431a373657107a5696d6167"
        "65a8726f626f74312f37a57769647468cd0140a6686569676874ccf0a5626f7865739183a3626f789400000a0aa56c616265"
        "6ca87374617266697368a573636f7265cb3ff0000000000000a57374616d70cb41d954fc40100000"
    ),
    "head": (
        "8aa17601a474797065a468656164a776657273696f6e03a86d6f64656c5f6964a96d6f64656c2d616263aa736c6f745f6e61"
        "6d657393ae5f5f6261636b67726f756e645f5fa466697368a0a57363616c65cb4034000000000000a774656e736f727382aa"
        "636c735f77656967687483a56474797065a7666c6f61743136a57368617065920302a464617461c40c003800380038003800"
        "380038a661637469766583a56474797065a4626f6f6ca573686170659103a464617461c403000100a8636865636b73756dd9"
        "4061626162616261626162616261626162616261626162616261626162616261626162616261626162616261626162616261"
        "626162616261626162616261626162a57374616d70cb41d954fc40100000a9697465726174696f6e11"
    ),
    "detections": (  # thresholds added 2026-12-22; the bytes before: BEFORE_THRESHOLDS
        "8da17601a474797065aa646574656374696f6e73a5726f626f74a6726f626f7431a37365710ca57374616d70cb41d954fc40"
        "100000a5626f7865739183a3626f7894cb3ff0000000000000cb4000000000000000cb4008000000000000cb401000000000"
        "0000a56c6162656ca466697368a573636f7265cb3fe0000000000000ac686561645f76657273696f6e02a86d6f64656c5f69"
        "64a96d6f64656c2d616263a57769647468cd0140a6686569676874ccf0a96c6174656e63795f73cb3f9eb851eb851eb8a869"
        "6e666f726d656491a466697368aa7468726573686f6c647380"
    ),
    "detections_defaults": (  # thresholds added 2026-12-22; the bytes before: BEFORE_THRESHOLDS
        "8da17601a474797065aa646574656374696f6e73a5726f626f74a6726f626f7431a37365710ca57374616d70cb41d954fc40"
        "100000a5626f78657390ac686561645f76657273696f6e00a86d6f64656c5f6964a0a5776964746800a668656967687400a9"
        "6c6174656e63795f73cb0000000000000000a8696e666f726d656490aa7468726573686f6c647380"
    ),
    "trainer_status": (  # thresholds added 2026-12-22; the bytes before: BEFORE_THRESHOLDS
        "8fa17601a474797065ae747261696e65725f737461747573a57374616d70cb41d954fc40100000a57374617465a874726169"
        "6e696e67a9697465726174696f6e28a46c6f7373cb3fc0000000000000ac686561645f76657273696f6e02a86d6f64656c5f"
        "6964a96d6f64656c2d616263a7636c617373657381a46669736803ab706f6f6c5f696d6167657305a869745f7065725f73cb"
        "4027000000000000ab616e6e6f746174696f6e7306ac6261645f6d6573736167657301aa7468726573686f6c647380b26361"
        "6c6962726174696f6e5f696d6167657300"
    ),
    "trainer_status_defaults": (  # thresholds added 2026-12-22; the bytes before: BEFORE_THRESHOLDS
        "8fa17601a474797065ae747261696e65725f737461747573a57374616d70cb41d954fc40100000a57374617465a469646c65"
        "a9697465726174696f6e00a46c6f7373cb0000000000000000ac686561645f76657273696f6e00a86d6f64656c5f6964a0a7"
        "636c617373657380ab706f6f6c5f696d6167657300a869745f7065725f73cb0000000000000000ab616e6e6f746174696f6e"
        "7300ac6261645f6d6573736167657300aa7468726573686f6c647380b263616c6962726174696f6e5f696d6167657300"
    ),
    "frame_score": (
        "88a17601a474797065ab6672616d655f73636f7265a5726f626f74a6726f626f7431a37365712aa57374616d70cb41d954fc"
        "40100000a66d656d6f7279cb3fe0000000000000a56675736564cb3fe8000000000000a5636f756e7407"
    ),
    "frame_score_ints": (
        "88a17601a474797065ab6672616d655f73636f7265a5726f626f74a27232a373657100a57374616d7003a66d656d6f727900"
        "a5667573656401a5636f756e7401"
    ),
    "link_seen": (  # added 2026-12-20 (the link guard's check); its own first bytes
        "86a17601a474797065a96c696e6b5f7365656ea5726f626f74a6726f626f7431a773657276696365a666696c746572a47365"
        "656e01a6746f6b656e7392b7616972696e742f616c6976652f626173652f696e626f78b8616972696e742f616c6976652f62"
        "6173652f726f75746572"
    ),
    "link_seen_defaults": (
        "86a17601a474797065a96c696e6b5f7365656ea5726f626f74a6726f626f7431a773657276696365a567686f7374a47365656e"
        "00a6746f6b656e7390"
    ),
}


BEFORE_THRESHOLDS = {  # the golden bytes before Detections and TrainerStatus gained `thresholds` (2026-12-22)
    "detections": (
        "8ca17601a474797065aa646574656374696f6e73a5726f626f74a6726f626f7431a37365710ca57374616d70cb41d954fc40"
        "100000a5626f7865739183a3626f7894cb3ff0000000000000cb4000000000000000cb4008000000000000cb401000000000"
        "0000a56c6162656ca466697368a573636f7265cb3fe0000000000000ac686561645f76657273696f6e02a86d6f64656c5f69"
        "64a96d6f64656c2d616263a57769647468cd0140a6686569676874ccf0a96c6174656e63795f73cb3f9eb851eb851eb8a869"
        "6e666f726d656491a466697368"
    ),
    "detections_defaults": (
        "8ca17601a474797065aa646574656374696f6e73a5726f626f74a6726f626f7431a37365710ca57374616d70cb41d954fc40"
        "100000a5626f78657390ac686561645f76657273696f6e00a86d6f64656c5f6964a0a5776964746800a668656967687400a9"
        "6c6174656e63795f73cb0000000000000000a8696e666f726d656490"
    ),
    "trainer_status": (
        "8da17601a474797065ae747261696e65725f737461747573a57374616d70cb41d954fc40100000a57374617465a874726169"
        "6e696e67a9697465726174696f6e28a46c6f7373cb3fc0000000000000ac686561645f76657273696f6e02a86d6f64656c5f"
        "6964a96d6f64656c2d616263a7636c617373657381a46669736803ab706f6f6c5f696d6167657305a869745f7065725f73cb"
        "4027000000000000ab616e6e6f746174696f6e7306ac6261645f6d6573736167657301"
    ),
    "trainer_status_defaults": (
        "8da17601a474797065ae747261696e65725f737461747573a57374616d70cb41d954fc40100000a57374617465a469646c65"
        "a9697465726174696f6e00a46c6f7373cb0000000000000000ac686561645f76657273696f6e00a86d6f64656c5f6964a0a7"
        "636c617373657380ab706f6f6c5f696d6167657300a869745f7065725f73cb0000000000000000ab616e6e6f746174696f6e"
        "7300ac6261645f6d6573736167657300"
    ),
}


@pytest.mark.parametrize("name", list(golden_messages()))
def test_wire_bytes_are_unchanged(name):
    msg = golden_messages()[name]
    assert msg.encode().hex() == GOLDEN[name]  # encode() also decodes: the old bytes still read


@pytest.mark.parametrize("name", list(BEFORE_THRESHOLDS))
def test_bytes_from_before_a_field_was_added_still_read(name):
    """A peer that predates an optional field sends messages without it: they read, the field at its default."""
    assert decode(type(golden_messages()[name]), bytes.fromhex(BEFORE_THRESHOLDS[name])) == golden_messages()[name]


def test_every_type_has_golden_bytes():
    assert {m.TYPE for m in golden_messages().values()} == set(MESSAGE_TYPES)


def test_a_field_without_a_wire_type_is_refused_at_declaration():
    with pytest.raises(TypeError, match="Untyped.count: annotate it with a wire type"):
        @message("untyped")
        class Untyped(Message):
            count: int
    with pytest.raises(TypeError, match="declared twice"):
        @message("frame")
        class Frame2(Message):
            n: UInt
    assert "untyped" not in MESSAGE_TYPES and MESSAGE_TYPES["frame"] is Frame


def test_decode_refuses_a_class_that_is_not_declared():
    @dataclasses.dataclass(frozen=True)
    class Loose(Message):
        TYPE = "frame"
        robot: str
    with pytest.raises(TypeError, match="not declared"):
        decode(Loose, golden_messages()["frame"].encode())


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


@pytest.mark.parametrize("payload, match", [
    (LinkSeen("robot1", "filter", 1).encode()[:-3], "not a msgpack"),                 # truncated
    (wire(LinkSeen("robot1", "filter", 1), v=99), "schema version 99"),
    (wire(LinkSeen("robot1", "filter", 1), seen=2), "seen: 2 not one of"),
    (wire(LinkSeen("robot1", "filter", 1), service="a/b"), "service: 'a/b' is not an id"),
    (wire(LinkSeen("robot1", "filter", 1), tokens="x"), "tokens"),
    (wire(LinkSeen("robot1", "filter", 1), robot="link"), "reserved"),                 # the key's own chunk
])
def test_bad_link_checks(payload, match):
    with pytest.raises(ProtocolError, match=match):
        decode(LinkSeen, payload)


def test_link_check_keys():
    k = Keys("airint")
    assert k.link_seen("robot1", "filter") == "airint/link/seen/robot1/filter"
    assert k.parse_link_seen("airint/link/seen/robot1/filter") == ("robot1", "filter")
    for bad in ("airint/link/seen/robot1", "airint/alive/robot1/filter", "other/link/seen/r/f", "airint/link/seen/r/f/x"):
        assert k.parse_link_seen(bad) is None, bad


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
    assert k.score("r1") == "airint/r1/score"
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
