"""The robot router's link watchdog: when zenoh's routing over the link is stuck and the router must
restart itself (a work-around for zenoh 1.10.2's router⇄router reconnection gaps; docs/link.md,
"Known gaps" and "The watchdog").

Pure: the router's loop (``services.link.router.watch_links``) feeds :meth:`LinkWatchdog.observe`
what it sees every 0.25 s, with the clock, and acts on the :class:`Restart` it may return. The
states and thresholds are the whole behaviour:

========================  ==========================================================================
state                     the robot router sees
========================  ==========================================================================
``down``                  no base router: the link is down; nothing to repair, nothing to restart
``bands-missing``         the base router, but a priority band without its link
``unverified``            every band linked, no ping answered since the links came up
``up``                    every band linked, the base router answers and is heard
========================  ==========================================================================

"Since the links came up" restarts whenever a link the router did not have appears (a reconnection
may bring the new links before the old ones are gone). It restarts the router when (first match):

1. ``band-missing``: a band is missing for ``band_missing_s`` while the base router is reachable
   (zenoh kept a transport without that band's link and never rebuilt it). Only once a TCP
   connection to the link's far end succeeds (``wait_reachable``): a router restarted during the
   outage often got its links back without query routing.
2. ``never-answered``: links up for ``fresh_answer_s`` without one ping answer (a fresh link answers
   within milliseconds; a lossy one within a ping period and a stall or two).
3. ``silent``: links up, but no answer for ``silent_s`` since the last answer or the link's last
   return (routing that stopped while the links stayed up).
4. ``never-heard`` / 5. ``unheard``: the same two rules for the base router's *beat*, a put it
   sends every 0.5 s that the robot router subscribes to. A ping's reply retraces its query's
   path, so only the beat shows that puts base -> robot are routed: after a link reset zenoh
   1.10.2 kept answering pings while no subscription of the robot side was declared to the base
   any more (chaos scenario 6; bare routers after an early reset: ``research/link_recovery.py``).
6. ``token-unseen``: links up for ``token_unseen_s`` without the base router's liveliness token.

Checks 2-3 need the ping probe (``last_answer`` given), 4-5 the beat (``last_heard``), 6 the
token (``peer_visible``); the base side watches nothing and never restarts.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass


class State(str, enum.Enum):
    DOWN = "down"
    BANDS_MISSING = "bands-missing"
    UNVERIFIED = "unverified"
    UP = "up"


@dataclass(frozen=True)
class Thresholds:
    band_missing_s: float
    fresh_answer_s: float
    silent_s: float
    token_unseen_s: float

    @classmethod
    def from_lease(cls, lease_s: float, fresh_answer_s: float | None = None) -> "Thresholds":
        """The router's defaults: a band missing for a lease, no first answer for ``fresh_answer_s``
        (``link.fresh_answer_ms``), silence for 4 leases, no token for 2."""
        return cls(lease_s, fresh_answer_s or lease_s, 4 * lease_s, 2 * lease_s)


@dataclass(frozen=True)
class Restart:
    reason: str            # band-missing | never-answered | silent | never-heard | unheard | token-unseen
    message: str
    wait_reachable: bool   # restart only once the link's far end accepts a TCP connection


class LinkWatchdog:
    """``observe`` → None, or the :class:`Restart` the robot router should do now."""

    def __init__(self, bands: set[str], thresholds: Thresholds):
        self.bands, self.t = set(bands), thresholds
        self.state = State.DOWN
        self.missing_since: float | None = None   # a band missing while the base is reachable, since
        self.up_since: float | None = None        # some band linked to the base router, since
        self.unseen_since: float | None = None    # links up without the base router's token, since
        self.last_down: float | None = None       # the last observation with no link (or the first one):
        #                                           silence counts from the link's return
        self.links: frozenset = frozenset()       # the links last seen (their identities)

    def observe(self, now: float, base_reachable: bool, bands_up: set[str], last_answer: float | None = None,
                peer_visible: bool | None = None, last_heard: float | None = None,
                links: frozenset | None = None) -> Restart | None:
        """``bands_up``: the bands with a link to the base router; ``last_answer``: when the base
        router last answered a ping (``float("-inf")`` never; None: no probe); ``peer_visible``:
        whether its liveliness token is seen (None: not watched); ``last_heard``: when its beat
        last arrived (None: not watched); ``links``: the links' identities (a new one is a
        reconnection: the links count as up since then)."""
        up = base_reachable and bool(bands_up)
        lacking = self.bands - set(bands_up) if base_reachable and self.bands else set()
        fresh = links is not None and bool(links - self.links)
        if links is not None:
            self.links = links
        self.up_since = (self.up_since if self.up_since is not None and not fresh else now) if up else None
        if not up or self.last_down is None:
            self.last_down = now
        since = self.up_since
        answered = last_answer is not None and since is not None and last_answer >= since
        heard = last_heard is not None and since is not None and last_heard >= since
        verified = (answered or last_answer is None) and (heard or last_heard is None)
        self.state = (State.DOWN if not base_reachable else State.BANDS_MISSING if lacking
                      else State.UP if verified and up else State.UNVERIFIED)

        if lacking:
            self.missing_since = self.missing_since if self.missing_since is not None else now
            if now - self.missing_since > self.t.band_missing_s:
                return Restart("band-missing", f"link band(s) {','.join(sorted(lacking))} missing for "
                               f"{self.t.band_missing_s:.1f} s while the base is reachable", True)
        else:
            self.missing_since = None
        for last, got, never, quiet, what in (
                (last_answer, answered, "never-answered", "silent", "answered (ping): routing did not come back"),
                (last_heard, heard, "never-heard", "unheard", "been heard (beat): puts base -> robot are not routed")):
            if last is None or not up:   # not watched, or nothing up to verify
                continue
            if now - self.up_since > self.t.fresh_answer_s and not got:
                return Restart(never, f"link up for {self.t.fresh_answer_s:.1f} s and the base router has never {what}",
                               False)
            silent = now - max(last, self.last_down)
            if silent > self.t.silent_s:
                return Restart(quiet, f"link up but the base router has not {what} for {silent:.1f} s", False)
        if peer_visible is not None and up and not peer_visible:
            self.unseen_since = self.unseen_since if self.unseen_since is not None else now
            if now - self.unseen_since > self.t.token_unseen_s:
                return Restart("token-unseen", f"link up for {self.t.token_unseen_s:.1f} s but the base router's "
                               "liveliness token is not seen: routing did not come back", False)
        else:
            self.unseen_since = None
        return None
