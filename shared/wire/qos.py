"""The QoS table: one place that says how each kind of traffic travels.

Control (acks, feedback) and weight sync must overtake bulk traffic on a weak link, so they get
the interactive priorities; scenes are precious but bulky (reliable, and BLOCK so a full queue
slows the sender instead of silently dropping a scene); frames and the filter's per-frame scores
are robot-local and stale ones are worthless (DROP; a lost score is counted by whoever records
them). Kept as plain names so this module does not import zenoh; ``shared.wire.bus``
maps them to zenoh's enums.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class QoS:
    priority: str            # zenoh.Priority member name
    congestion: str          # zenoh.CongestionControl member name: BLOCK | DROP
    reliable: bool = True
    express: bool = False    # send at once, do not batch (small, latency-critical messages)


QOS: dict[str, QoS] = {
    "weights": QoS("INTERACTIVE_HIGH", "BLOCK", True, True),     # detector head sync (detector issue)
    "control": QoS("INTERACTIVE_LOW", "BLOCK", True, True),      # scene-ack, feedback, feedback-ack, annotations
    "scene": QoS("DATA_HIGH", "BLOCK", True, False),             # candidate scenes with JPEG
    "status": QoS("DATA", "DROP", True, False),                  # periodic status: the next one replaces it
    "frame": QoS("DATA_LOW", "DROP", False, False),              # camera frames: latest wins
    "score": QoS("DATA_LOW", "DROP", False, False),              # per-frame scores (robot-local, for the evaluation)
}
