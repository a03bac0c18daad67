"""The bad payloads every test of a subscribed key sends (issue 5's kinds, issue 17's list)."""
from __future__ import annotations

import msgpack

from shared.wire.protocol import SceneAck

OVERSIZED = b"\x92" + b"\xff" * (9 * 1024 * 1024)     # > MAX_PAYLOAD_BYTES, refused before unpacking


def bad_payloads(good: bytes, robot: str = "robot1") -> dict[str, bytes]:
    """Six bad payloads for a key whose valid message is ``good``: empty, msgpack garbage, ``good``
    truncated, a valid message of another type (``scene_ack``; pass a ``good`` of another type for
    the scene-ack key itself), ``good`` with schema version 99, and 9 MiB."""
    return {"empty": b"", "garbage": b"\xc1", "truncated": good[:-7], "wrong_type": SceneAck(robot, 1).encode(),
            "version_99": msgpack.packb({**msgpack.unpackb(good), "v": 99}, use_bin_type=True),
            "oversized": OVERSIZED}
