"""The link emulator's logic, free of I/O: link settings, impairment decisions, token bucket, schedules.

Both emulators (``services/link/relay.py``, a TCP relay between the robot peers and the base router, and
``services/link/tun.py``, a TUN forwarder between two network namespaces) ask the same
:class:`Impairment` what to do with each unit they carry: a chunk of a TCP byte stream for the
relay, an IP packet for the forwarder.

Models
------
- **down** (blackhole): everything vanishes silently, both ways, the way a radio drops; nothing
  is closed. New TCP connections to the relay are accepted and held, their bytes dropped.
- **reset**: every connection is cut (an event, not a state).
- **loss** (percent): a packet is dropped with probability ``p`` (TUN forwarder: the kernel's
  TCP then retransmits). A byte stream cannot lose bytes without breaking, so the relay models
  loss the way TCP experiences it: each chunk is *stalled* by a retransmission timeout with
  probability ``p``; if the retransmission is lost too (probability ``p`` again), the stall
  doubles, as TCP's RTO backoff does: stall = rto·(2^k − 1) for k lost attempts, k ~ geometric.
  ``rto_ms`` defaults to 200 ms (Linux's minimum RTO) plus twice the one-way delay.
- **delay + jitter** (ms): each unit is held ``delay ± uniform(jitter)``; order is kept (a unit
  never overtakes the one before it: a TCP stream, and a radio queue, are FIFO).
- **rate** (kbit/s): a token bucket per direction, shared by every connection (it is one radio).

All random decisions come from a seeded ``random.Random``, so a run is reproducible.
"""
from __future__ import annotations

import json
import random
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Iterable


class LinkError(ValueError):
    """A link setting or schedule is wrong; the message names it."""


@dataclass(frozen=True)
class LinkSettings:
    """What the link does now. ``LinkSettings()`` is a perfect link."""

    up: bool = True
    loss_pct: float = 0.0      # 0..100
    delay_ms: float = 0.0      # one way
    jitter_ms: float = 0.0     # ± uniform, one way
    rate_kbit: float = 0.0     # 0 = unlimited, per direction
    rto_ms: float = 0.0        # relay's loss stall; 0 = 200 ms + 2 x delay

    def __post_init__(self):
        for name in ("loss_pct", "delay_ms", "jitter_ms", "rate_kbit", "rto_ms"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v != v or v < 0 or v == float("inf"):
                raise LinkError(f"{name}: expected a finite number >= 0, got {v!r}")
        if self.loss_pct > 100:
            raise LinkError(f"loss_pct: at most 100, got {self.loss_pct}")
        if not isinstance(self.up, bool):
            raise LinkError(f"up: expected true/false, got {self.up!r}")

    def updated(self, changes: dict[str, Any]) -> "LinkSettings":
        """A copy with ``changes`` applied; unknown names are refused."""
        known = {f.name for f in fields(self)}
        unknown = set(changes) - known
        if unknown:
            raise LinkError(f"unknown link setting(s) {sorted(unknown)} (known: {sorted(known)})")
        values = {k: (float(v) if k != "up" and isinstance(v, int) and not isinstance(v, bool) else v)
                  for k, v in changes.items()}
        return replace(self, **values)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def effective_rto_s(self) -> float:
        return (self.rto_ms or 200.0 + 2 * self.delay_ms) / 1000.0


class TokenBucket:
    """Rate limiter in virtual time: ``reserve(n, now)`` says how long to wait before sending n bytes.

    Reservations may run the bucket negative, so concurrent senders queue fairly in the order
    they ask and each waits for its own bytes only. ``burst_bytes`` caps what an idle link saves up.
    """

    def __init__(self, rate_kbit: float, burst_bytes: int = 4096):
        self.burst = float(burst_bytes)
        self.set_rate(rate_kbit)
        self._tokens = self.burst
        self._stamp: float | None = None

    def set_rate(self, rate_kbit: float) -> None:
        if rate_kbit < 0:
            raise LinkError(f"rate_kbit: expected >= 0, got {rate_kbit}")
        self.rate_bps = rate_kbit * 1000.0 / 8.0  # bytes per second; 0 = unlimited

    def reserve(self, nbytes: int, now: float) -> float:
        """Take ``nbytes``; returns the seconds to wait before they may go (0 = at once)."""
        if self.rate_bps <= 0:
            return 0.0
        if self._stamp is not None:
            self._tokens = min(self.burst, self._tokens + max(0.0, now - self._stamp) * self.rate_bps)
        self._stamp = max(now, self._stamp or now)
        self._tokens -= nbytes
        return 0.0 if self._tokens >= 0 else -self._tokens / self.rate_bps


@dataclass
class Verdict:
    """What to do with one unit: drop it, or deliver it at ``release`` (seconds, same clock as ``now``)."""

    drop: bool
    release: float = 0.0
    stalled: bool = False      # relay: a loss stall was added


class Impairment:
    """Decides, unit by unit and per direction, what the link does (seeded, reproducible)."""

    def __init__(self, settings: LinkSettings | None = None, seed: int = 0):
        self.settings = settings or LinkSettings()
        self.rng = random.Random(seed)
        self._last_release: dict[str, float] = {}
        # bytes_up / bytes_down: delivered robot -> base / base -> robot (streams "CID:up", "CID:down")
        self.counters = {"delivered": 0, "dropped_down": 0, "dropped_loss": 0, "stalled_loss": 0,
                         "bytes_delivered": 0, "bytes_dropped": 0, "bytes_up": 0, "bytes_down": 0}

    def set(self, settings: LinkSettings) -> None:
        self.settings = settings

    def forget(self, direction: str) -> None:
        """A stream ended: drop its ordering state."""
        self._last_release.pop(direction, None)

    def _delay(self) -> float:
        s = self.settings
        d = s.delay_ms + (self.rng.uniform(-s.jitter_ms, s.jitter_ms) if s.jitter_ms else 0.0)
        return max(0.0, d) / 1000.0

    def _in_order(self, direction: str, release: float) -> float:
        release = max(release, self._last_release.get(direction, 0.0))
        self._last_release[direction] = release
        return release

    def packet(self, direction: str, nbytes: int, now: float) -> Verdict:
        """A datagram (TUN forwarder): lost with probability loss, else delayed in order."""
        s = self.settings
        if not s.up:
            return self._drop("dropped_down", nbytes)
        if s.loss_pct and self.rng.random() * 100.0 < s.loss_pct:
            return self._drop("dropped_loss", nbytes)
        return self._deliver(Verdict(False, self._in_order(direction, now + self._delay())), nbytes, direction)

    def chunk(self, direction: str, nbytes: int, now: float) -> Verdict:
        """A piece of a TCP byte stream (relay): dropped only when down; loss becomes a stall."""
        s = self.settings
        if not s.up:
            return self._drop("dropped_down", nbytes)
        stall, rto = 0.0, s.effective_rto_s
        while s.loss_pct and self.rng.random() * 100.0 < s.loss_pct and stall < 60.0:
            stall += rto
            rto *= 2
        verdict = Verdict(False, self._in_order(direction, now + self._delay() + stall), stall > 0)
        if verdict.stalled:
            self.counters["stalled_loss"] += 1
        return self._deliver(verdict, nbytes, direction)

    def _drop(self, counter: str, nbytes: int) -> Verdict:
        self.counters[counter] += 1
        self.counters["bytes_dropped"] += nbytes
        return Verdict(True)

    def _deliver(self, verdict: Verdict, nbytes: int, direction: str) -> Verdict:
        self.counters["delivered"] += 1
        self.counters["bytes_delivered"] += nbytes
        side = direction.rsplit(":", 1)[-1]
        if side in ("up", "down"):
            self.counters[f"bytes_{side}"] += nbytes
        return verdict


# ---------------------------------------------------------------- schedules

@dataclass(frozen=True)
class Step:
    at_s: float                          # seconds after the schedule starts
    changes: dict[str, Any] = field(default_factory=dict)
    reset: bool = False                  # cut every connection at this moment


def _step(item: Any, where: str) -> Step:
    if not isinstance(item, dict) or "at" not in item:
        raise LinkError(f"{where}: expected a table with 'at' (seconds) and settings, got {item!r}")
    at = item["at"]
    if isinstance(at, bool) or not isinstance(at, (int, float)) or at < 0:
        raise LinkError(f"{where}.at: expected seconds >= 0, got {at!r}")
    changes = {k: v for k, v in item.items() if k not in ("at", "reset")}
    try:
        LinkSettings().updated(changes)
    except (LinkError, TypeError) as e:
        raise LinkError(f"{where}: {e}") from None
    return Step(float(at), changes, bool(item.get("reset", False)))


def _flap(item: Any, where: str) -> list[Step]:
    if not isinstance(item, dict):
        raise LinkError(f"{where}: expected a table, got {item!r}")
    try:
        down, up, count = float(item["down_s"]), float(item["up_s"]), int(item["count"])
        start = float(item.get("at", 0.0))
    except (KeyError, TypeError, ValueError):
        raise LinkError(f"{where}: flap needs down_s, up_s, count (and optional at)") from None
    if down <= 0 or up <= 0 or count < 1:
        raise LinkError(f"{where}: down_s and up_s must be > 0 and count >= 1")
    steps = []
    for i in range(count):
        t = start + i * (down + up)
        steps += [Step(t, {"up": False}), Step(t + down, {"up": True})]
    return steps


def parse_schedule(obj: Any) -> list[Step]:
    """A schedule from its JSON/TOML form, as time-ordered steps.

    ``{"steps": [{"at": 0, "loss_pct": 30, "delay_ms": 100}, {"at": 20, "up": false},
    {"at": 30, "up": true}, {"at": 31, "reset": true}], "flap": {"at": 40, "down_s": 2,
    "up_s": 2, "count": 10}}`` — steps and flaps may be mixed; ``flap`` may be a list.
    """
    if isinstance(obj, list):
        obj = {"steps": obj}
    if not isinstance(obj, dict):
        raise LinkError(f"schedule: expected a table or a list of steps, got {type(obj).__name__}")
    unknown = set(obj) - {"steps", "flap"}
    if unknown:
        raise LinkError(f"schedule: unknown key(s) {sorted(unknown)} (known: flap, steps)")
    steps = [_step(s, f"steps[{i}]") for i, s in enumerate(obj.get("steps", []))]
    flaps = obj.get("flap", [])
    for i, f in enumerate(flaps if isinstance(flaps, list) else [flaps]):
        steps += _flap(f, f"flap[{i}]")
    return sorted(steps, key=lambda s: s.at_s)


def load_schedule(path: str | Path) -> list[Step]:
    """A schedule file: ``.toml`` or ``.json``."""
    path = Path(path)
    text = path.read_text()
    try:
        obj = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise LinkError(f"{path}: {e}") from None
    return parse_schedule(obj)


def settings_at(steps: Iterable[Step], t: float, start: LinkSettings | None = None) -> LinkSettings:
    """The settings a schedule has reached ``t`` seconds after it started."""
    s = start or LinkSettings()
    for step in steps:
        if step.at_s > t:
            break
        s = s.updated(step.changes)
    return s


def schedule_to_wire(steps: Iterable[Step]) -> dict:
    """The JSON form the control API accepts (what ``airint link schedule FILE`` posts)."""
    return {"steps": [{"at": s.at_s, **s.changes, **({"reset": True} if s.reset else {})} for s in steps]}


def settings_from_config(cfg) -> LinkSettings:
    """The impairment a link emulator starts with: config ``link.loss_pct``, ``delay_ms``, … ."""
    link = cfg.link
    return LinkSettings(loss_pct=link.loss_pct, delay_ms=link.delay_ms, jitter_ms=link.jitter_ms,
                        rate_kbit=link.rate_kbit)
