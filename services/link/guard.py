"""A robot peer's link guard: when zenoh's session to the base router may have lost messages it will
never send again, cut the session's links so that zenoh builds a fresh one (docs/link.md, "The
link guard").

Why: zenoh 1.10.2 keeps a transport alive while any one of its links lives. With one link per
priority band, a band link that dies (a stall longer than the lease on a lossy link) takes the
messages queued on it along, declarations among them, and the link zenoh then re-adds joins the
*same* transport, so nothing is declared again; a transport the far end still holds can likewise
take a reconnecting peer's new links without declaring anything to it. Seen over the relay with
30 % loss and 100 ms (chaos scenario 1, relay world, 2026-12-18, before this guard): the filter
never saw the base inbox's token again, so it held its 200 scenes for good, while verdicts still
arrived; in a bare repetition (one peer, 60 s of that loss, then a clean link) the base router's
token stayed gone and the data band delivered nothing while control pings crossed both ways. A
transport that closes whole is rebuilt with every declaration, as after a blackout, which
recovered in every run.

The guard is pure (:meth:`LinkGuard.observe` gets what the session shows and the clock; it answers
with a :class:`Cut` or nothing); :class:`SessionGuard` feeds it from a session every 0.1 s and
carries out a cut by shutting down the TCP sockets of the session's links to the base router
(their far ends see the close at once; zenoh drops the transport and reconnects every endpoint).

========================  ==========================================================================
state                     the session shows
========================  ==========================================================================
``down``                  no link to the base router (the link is down; nothing to repair)
``orphaned``              a transport to the base router, but no link in it
``unverified``            links to the base router, but not its liveliness token
                          (``{prefix}/alive/base/router``) since they came up or it vanished
``up``                    links to the base router and its token
========================  ==========================================================================

It cuts (first match), never twice within ``holdoff_s``:

1. ``partial-loss``: a link to the base router vanished while another link of it stayed: the
   transport lived on without what the dead link carried;
2. ``token-unseen``: ``unverified`` for ``token_unseen_s``: a fresh transport brings the base
   router's token within a round trip or two; without it, declarations were lost.

and it asks for the session to be **reopened** (``orphaned``, :attr:`Cut.reopen`) when the session
has kept a transport to the base router without any link for ``orphan_s``. zenoh 1.10.2 closes a
transport when its last link closes, but one clean-clone chaos run (flapping, tun world,
2026-12-18) left the filter's session with the base router's transport and its declarations and no
link for two minutes: zenoh neither reconnected (a peer dials an endpoint again only once its
transport closed) nor dropped the base's tokens. There is no socket left to cut and the Python API
cannot close one transport, so the service closes its session and opens a new one (the robot
services run their loop per session: :func:`services.link.topology.service_sessions`).
"""
from __future__ import annotations

import enum
import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable


class State(enum.Enum):
    DOWN = "down"
    ORPHANED = "orphaned"
    UNVERIFIED = "unverified"
    UP = "up"


@dataclass(frozen=True)
class Cut:
    reason: str      # partial-loss | token-unseen | orphaned
    message: str
    reopen: bool = False   # no socket to cut: the session itself must be closed and opened again


@dataclass(frozen=True)
class Thresholds:
    token_unseen_s: float
    holdoff_s: float
    orphan_s: float

    @classmethod
    def from_lease(cls, lease_s: float) -> "Thresholds":
        """Two leases for the token (what the former robot router's watchdog waited), one lease +
        1 s between cuts (the far end's old transport has expired by then), one lease for a
        transport without links (zenoh closes one as its last link closes: it lasts milliseconds)."""
        return cls(token_unseen_s=2.0 * lease_s, holdoff_s=lease_s + 1.0, orphan_s=lease_s)


Link = tuple[str, str]   # (src, dst) of a link to the base router


class LinkGuard:
    def __init__(self, thresholds: Thresholds):
        self.t = thresholds
        self.state = State.DOWN
        self.links: frozenset = frozenset()
        self.unverified_since: float | None = None
        self.orphaned_since: float | None = None
        self.last_cut = float("-inf")
        self.cut_links: frozenset = frozenset()   # what the last cut shut down: their loss is expected
        self.partial_pending = False               # a partial loss seen during the hold-off
        self.cuts = 0

    def observe(self, now: float, links: Iterable[Link], token: bool, transport: bool = False) -> Cut | None:
        """``links``: the session's links to the base router; ``token``: its liveliness token seen;
        ``transport``: the session has a transport to the base router (with or without links)."""
        links = frozenset(links)
        gone = self.links - links - self.cut_links
        kept = self.links & links
        self.links = links
        if not links:
            self.unverified_since, self.partial_pending = None, False
            if not transport:
                self.state, self.orphaned_since = State.DOWN, None
                return None
            if self.state is not State.ORPHANED:
                self.state, self.orphaned_since = State.ORPHANED, now
            if now - self.orphaned_since < self.t.orphan_s:
                return None
            self.orphaned_since = now   # asked again only after another orphan_s
            self.cuts += 1
            return Cut("orphaned", f"a transport to the base router without any link for {self.t.orphan_s:.1f} s: "
                                   "zenoh will not reconnect it", reopen=True)
        self.orphaned_since = None
        if token:
            self.state, self.unverified_since = State.UP, None
        elif self.state is not State.UNVERIFIED:
            self.state, self.unverified_since = State.UNVERIFIED, now
        if gone and kept:
            self.partial_pending = True
        if now - self.last_cut < self.t.holdoff_s:
            return None
        if self.partial_pending:
            return self._cut(now, "partial-loss", "a link to the base router closed while another stayed: "
                                                  "what the closed one carried is lost")
        if self.state is State.UNVERIFIED and now - self.unverified_since >= self.t.token_unseen_s:
            return self._cut(now, "token-unseen", f"linked to the base router for {now - self.unverified_since:.1f} s "
                                                  "without its liveliness token: declarations were lost")
        return None

    def _cut(self, now: float, reason: str, message: str) -> Cut:
        self.last_cut, self.cut_links, self.cuts = now, self.links, self.cuts + 1
        self.partial_pending = False
        self.unverified_since = now   # the new transport gets its own token_unseen_s
        return Cut(reason, message)


def _addr(locator: str) -> tuple[str, int]:
    """``tcp/127.0.0.1:7448?prio=0-3`` / ``tls/[::1]:7448`` → ("127.0.0.1", 7448)."""
    text = locator.split("/", 1)[-1].split("?", 1)[0].split("#", 1)[0]
    host, _, port = text.rpartition(":")
    return host.strip("[]"), int(port)


def shutdown_sockets(links: Iterable[Link]) -> int:
    """Shut down (both ways) every TCP socket of this process whose local and remote addresses are a
    link's src and dst; how many. zenoh's reader then sees the close and drops the link."""
    import os
    import socket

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
                    s.shutdown(socket.SHUT_RDWR)
                    n += 1
        except OSError:
            pass
        finally:
            s.detach()   # the fd stays zenoh's
    return n


class SessionGuard:
    """Runs a :class:`LinkGuard` on ``session`` (a robot peer) in a thread until :meth:`close`."""

    PERIOD_S = 0.1

    def __init__(self, session, router_token: str, thresholds: Thresholds, log: logging.Logger,
                 cut: Callable[[Iterable[Link]], int] = shutdown_sockets):
        import zenoh

        self.session, self.log, self.cut = session, log, cut
        self.guard = LinkGuard(thresholds)
        self._tokens: set[str] = set()
        self._stop = threading.Event()
        self.lost = threading.Event()   # set once the session must be closed and opened again (orphaned)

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
            cut = self.guard.observe(time.monotonic(), links, bool(self._tokens), transport)
            if self.guard.state is not state:
                self.log.info("link guard: %s -> %s", state.value, self.guard.state.value)
                state = self.guard.state
            if cut is not None and cut.reopen:
                self.log.warning("link guard: the session must be reopened (%s): %s", cut.reason, cut.message)
                self.lost.set()
                return
            if cut is not None:
                n = self.cut(links)
                self.log.warning("link guard: cut %d link(s) to the base router (%s): %s", n, cut.reason, cut.message)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        try:
            self._sub.undeclare()
        except Exception:
            pass
