"""A robot peer's link guard: when zenoh's session to the base router is in a state zenoh 1.10.2
does not repair, the service closes the session and opens a new one (docs/link.md, "The link
guard").

Why: zenoh keeps a transport alive while any one of its links lives. With one link per priority
band, a band link that dies (a stall longer than the lease on a lossy link) takes the messages
queued on it along, declarations among them, and the link zenoh then re-adds joins the *same*
transport, so nothing is declared again. Seen over the relay with 30 % loss and 100 ms (chaos
scenario 1, relay world, 2026-12-18, before this guard): the filter never saw the base inbox's
token again, so it held its 200 scenes for good, while verdicts still arrived. A transport can
also be left with no link at all, which zenoh neither closes nor reconnects (a peer redials an
endpoint only once its transport has closed): in a clean-clone chaos run (flapping, tun world) the
filter kept the base's tokens and no link for the two minutes to the test's end. Links re-added to
a transport the far end has rebuilt can even deliver samples under the wrong key expression (chaos
scenario 3, tun world, 2026-12-18: feedback arrived as ``scene-ack``, scene acks as
``detections``).

The first remedy tried cut the session's links (socket shutdown) so that zenoh would rebuild the
transport whole; in the chaos runs that cut itself left transports without links. A new session is
what always recovered (a new zenoh id: nothing on either side is reused), so every rule below now
asks for one. The robot services run their loop once per session, their state outside it
(:func:`services.link.topology.service_sessions`).

The guard is pure (:meth:`LinkGuard.observe` gets what the session shows and the clock; it answers
with a :class:`Reopen` or nothing, and after one answers nothing more); :class:`SessionGuard` feeds
it from a session every 0.1 s and sets :attr:`SessionGuard.lost`.

========================  ==========================================================================
state                     the session shows
========================  ==========================================================================
``down``                  no transport to the base router (the link is down; nothing to repair)
``orphaned``              a transport to the base router, but no link in it
``unverified``            links to the base router, but not its liveliness token
                          (``{prefix}/alive/base/router``) since they came up or it vanished
``up``                    links to the base router and its token
========================  ==========================================================================

It asks for a reopen (first match):

1. ``partial-loss``: a link to the base router vanished while another link of it stayed, and
   ``partial_s`` later the transport still lives (with those links, or the lost one re-added): it
   lived on without what the dead link carried. (When the whole link goes down, the other links'
   leases run out too and zenoh closes the transport itself: nothing to repair.)
2. ``orphaned`` for ``orphan_s``: zenoh closes a transport within milliseconds of its last link, so
   one that stays without links will not come back;
3. ``token-unseen``: ``unverified`` for ``token_unseen_s``: a fresh transport brings the base
   router's token within a round trip or two; without it, declarations were lost.
"""
from __future__ import annotations

import enum
import logging
import threading
import time
from dataclasses import dataclass
from typing import Iterable


class State(enum.Enum):
    DOWN = "down"
    ORPHANED = "orphaned"
    UNVERIFIED = "unverified"
    UP = "up"


@dataclass(frozen=True)
class Reopen:
    reason: str      # partial-loss | orphaned | token-unseen
    message: str


@dataclass(frozen=True)
class Thresholds:
    token_unseen_s: float
    orphan_s: float
    partial_s: float

    @classmethod
    def from_lease(cls, lease_s: float) -> "Thresholds":
        """Two leases for the token (what the former robot router's watchdog waited); half a second
        for a transport without links (a closing one lasts milliseconds, looked at every 0.1 s); a
        lease after a partial loss (the other links' leases have run out by then if the link is down)."""
        return cls(token_unseen_s=2.0 * lease_s, orphan_s=min(0.5, lease_s), partial_s=lease_s)


Link = tuple[str, str]   # (src, dst) of a link to the base router


class LinkGuard:
    def __init__(self, thresholds: Thresholds):
        self.t = thresholds
        self.state = State.DOWN
        self.links: frozenset = frozenset()
        self.since: float | None = None   # when the state (orphaned, unverified) began
        self.partial_since: float | None = None   # a link lost while others stayed ...
        self.partial_kept: frozenset = frozenset()   # ... and the ones that stayed
        self.verdict: Reopen | None = None

    def _enter(self, state: State, now: float) -> None:
        if self.state is not state:
            self.state, self.since = state, now

    def observe(self, now: float, links: Iterable[Link], token: bool, transport: bool = False) -> Reopen | None:
        """``links``: the session's links to the base router; ``token``: its liveliness token seen;
        ``transport``: the session has a transport to the base router (with or without links)."""
        if self.verdict is not None:   # the session is being replaced: nothing more to say
            return None
        links = frozenset(links)
        gone, kept = self.links - links, self.links & links
        self.links = links
        if not links:
            self.partial_since = None   # the transport closes (down) or is replaced (orphaned, below)
            self._enter(State.ORPHANED if transport else State.DOWN, now)
            if self.state is State.ORPHANED and now - self.since >= self.t.orphan_s:
                return self._reopen("orphaned", f"a transport to the base router without any link for "
                                                f"{now - self.since:.1f} s: zenoh neither closes nor reconnects it")
            return None
        self._enter(State.UP if token else State.UNVERIFIED, now)
        if gone and kept and self.partial_since is None:
            self.partial_since, self.partial_kept = now, kept
        if self.partial_since is not None and not (links & self.partial_kept):
            self.partial_since = None   # none of the links that stayed is left: a whole new transport
        if self.partial_since is not None and now - self.partial_since >= self.t.partial_s:
            return self._reopen("partial-loss", f"a link to the base router closed {now - self.partial_since:.1f} s ago "
                                                "while another stayed: what the closed one carried is lost")
        if self.state is State.UNVERIFIED and now - self.since >= self.t.token_unseen_s:
            return self._reopen("token-unseen", f"linked to the base router for {now - self.since:.1f} s "
                                                "without its liveliness token: declarations were lost")
        return None

    def _reopen(self, reason: str, message: str) -> Reopen:
        self.verdict = Reopen(reason, message)
        return self.verdict


def _addr(locator: str) -> tuple[str, int]:
    """``tcp/127.0.0.1:7448?prio=0-3`` / ``tls/[::1]:7448`` → ("127.0.0.1", 7448)."""
    text = locator.split("/", 1)[-1].split("?", 1)[0].split("#", 1)[0]
    host, _, port = text.rpartition(":")
    return host.strip("[]"), int(port)


def shutdown_sockets(links: Iterable[Link], abort: bool = False) -> int:
    """Shut down (both ways) every TCP socket of this process whose local and remote addresses are a
    link's src and dst; how many. zenoh's reader then sees the close and drops the link. ``abort``:
    first SO_LINGER 0, so that closing the socket later sends a RST at once instead of waiting for
    a peer that is gone to take the unsent bytes."""
    import os
    import socket
    import struct

    wanted = set()
    for src, dst in links:
        try:
            wanted.add((_addr(src), _addr(dst)))
        except ValueError:
            continue
    n = 0
    try:
        fds = [int(f) for f in os.listdir("/proc/self/fd")]
    except OSError:
        return 0
    for fd in fds:
        if fd <= 2:
            continue
        try:
            s = socket.socket(fileno=fd)
        except OSError:
            continue
        try:
            if s.family in (socket.AF_INET, socket.AF_INET6) and s.type == socket.SOCK_STREAM:
                here, there = s.getsockname()[:2], s.getpeername()[:2]
                if (tuple(here), tuple(there)) in wanted:
                    if abort:
                        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                    s.shutdown(socket.SHUT_RDWR)
                    n += 1
        except OSError:
            pass
        finally:
            s.detach()   # the fd stays zenoh's
    return n


class SessionGuard:
    """Runs a :class:`LinkGuard` on ``session`` (a robot peer) in a thread until :meth:`close`;
    :attr:`lost` is set once it asks for a reopen."""

    PERIOD_S = 0.1

    def __init__(self, session, router_token: str, thresholds: Thresholds, log: logging.Logger):
        import zenoh

        self.session, self.log = session, log
        self.guard = LinkGuard(thresholds)
        self._tokens: set[str] = set()
        self._stop = threading.Event()
        self.lost = threading.Event()

        def on_token(sample) -> None:   # zenoh's callback thread: only record and return
            (self._tokens.add if sample.kind == zenoh.SampleKind.PUT else self._tokens.discard)(str(sample.key_expr))

        self._sub = session.liveliness().declare_subscriber(router_token, on_token, history=True)
        self._thread = threading.Thread(target=self._run, daemon=True, name="link-guard")
        self._thread.start()

    def router_links(self) -> frozenset:
        return self.look()[0]

    def look(self) -> tuple[frozenset, bool]:
        """The session's links to the base router, and whether it has a transport to it at all."""
        import zenoh

        routers = {str(t.zid) for t in self.session.info.transports() if t.whatami == zenoh.WhatAmI.ROUTER}
        links = frozenset((str(ln.src), str(ln.dst)) for ln in self.session.info.links() if str(ln.zid) in routers)
        return links, bool(routers)

    def _run(self) -> None:
        state = self.guard.state
        while not self._stop.wait(self.PERIOD_S):
            try:
                links, transport = self.look()
            except Exception:   # the session is closing
                return
            verdict = self.guard.observe(time.monotonic(), links, bool(self._tokens), transport)
            if self.guard.state is not state:
                self.log.info("link guard: %s -> %s", state.value, self.guard.state.value)
                state = self.guard.state
            if verdict is not None:
                self.log.warning("link guard: the session must be reopened (%s): %s", verdict.reason, verdict.message)
                self.lost.set()
                return

    def close(self) -> None:
        """Stop looking; when the guard asked for a reopen, also shut the session's sockets to the
        base router down, so that closing the session waits for nothing on a dead link."""
        self._stop.set()
        self._thread.join(1.0)
        try:
            self._sub.undeclare()
        except Exception:
            pass
        if self.lost.is_set():
            try:
                shutdown_sockets(self.look()[0], abort=True)
            except Exception:
                pass
