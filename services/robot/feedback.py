"""The robot's side of acknowledged feedback: verdicts applied once each, in the operator's order.

The base numbers each robot's verdicts ``fseq`` = 1, 2, 3, ... within its verdict log ``epoch``
and re-sends every verdict above the robot's cumulative ack. :class:`FeedbackOrder` keeps the
last applied ``fseq`` durably (in the outbox database) and

* applies a verdict only when ``fseq == last + 1``, then any buffered successors;
* buffers (bounded) a later one until the gap is filled: the base's re-sends fill it;
* ignores ``fseq <= last`` (a duplicate) but still acks, so a lost ack is repaired;
* on a Feedback from another ``epoch`` (a fresh robot, or the base's store was replaced) adopts
  that log and starts at its ``acked`` floor; within the same log, if its ``acked`` floor is above
  ``last`` (the robot's state was rolled back) it jumps to it. The base never sends a verdict at or
  below its floor again, so waiting for one would stall the robot forever.

Owned by the filter's worker thread (like the outbox). No zenoh here: fed decoded messages, it
says what to ack.
"""
from __future__ import annotations

import logging
from typing import Callable

from shared.wire.protocol import Feedback, FeedbackAck
from services.robot.outbox import Outbox

log = logging.getLogger("filter")


class FeedbackOrder:
    def __init__(self, outbox: Outbox, robot: str, apply: Callable[[Feedback], bool], max_buffered: int = 256):
        if max_buffered < 1:
            raise ValueError("max_buffered must be positive")
        self.outbox, self.robot, self.apply, self.max_buffered = outbox, robot, apply, int(max_buffered)
        self.epoch, self.last = outbox.feedback_position()
        self.buffer: dict[int, Feedback] = {}
        self.duplicates = self.overflowed = self.jumps = 0

    def offer(self, fb: Feedback) -> list[Feedback]:
        """Take one verdict of this robot; returns those applied now, in fseq order."""
        if fb.epoch != self.epoch:
            if self.epoch:
                log.warning("feedback log changed (%s -> %s): continuing after its acked fseq %d",
                            self.epoch, fb.epoch, fb.acked)
            self.jumps += bool(self.epoch)
            self.epoch, self.last, self.buffer = fb.epoch, fb.acked, {}
            self.outbox.set_feedback_position(self.epoch, self.last)
        elif fb.acked > self.last:
            log.warning("the base acked feedback up to %d but this robot has applied only %d (state lost?): "
                        "jumping to %d", fb.acked, self.last, fb.acked)
            self.jumps += 1
            self.last = fb.acked
            self.buffer = {k: v for k, v in self.buffer.items() if k > self.last}
            self.outbox.set_feedback_position(self.epoch, self.last)
        if fb.fseq <= self.last:
            self.duplicates += 1
            return []
        if fb.fseq > self.last + 1:
            self._hold(fb)
            return []
        done, nxt = [], fb
        while nxt is not None:
            if not self.outbox.feedback_applied(nxt.id) and self.apply(nxt):
                done.append(nxt)
            self.outbox.feedback_done(nxt.id, nxt.seq, self.epoch, nxt.fseq)
            self.last = nxt.fseq
            nxt = self.buffer.pop(self.last + 1, None)
        return done

    def _hold(self, fb: Feedback) -> None:
        if fb.fseq in self.buffer:
            self.duplicates += 1
            return
        if len(self.buffer) >= self.max_buffered:
            self.overflowed += 1
            highest = max(self.buffer)
            if fb.fseq > highest:  # keep the ones closest to the gap; the base sends the rest again
                return
            del self.buffer[highest]
        self.buffer[fb.fseq] = fb

    def ack(self) -> FeedbackAck | None:
        """The cumulative ack to publish (None before any verdict arrived)."""
        return FeedbackAck(self.robot, self.last, self.epoch) if self.epoch else None

    def counters(self) -> dict:
        return {"feedback_fseq": self.last, "feedback_buffered": len(self.buffer),
                "feedback_duplicates": self.duplicates, "feedback_jumps": self.jumps,
                "feedback_overflowed": self.overflowed}
