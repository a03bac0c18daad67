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
4. ``declarations-lost``: ``up``, but the base router's answer to the guard's check (a query on
   ``{prefix}/link/seen/{robot}/{service}``, :class:`shared.wire.protocol.LinkSeen`) says, in
   ``check_misses`` answers in a row, that the router lacks this service's token or holds a base
   service's token this session has not seen. The router can rebuild its transport to a peer while
   the peer keeps its own (same zenoh id, links re-added): neither side declares anything again, so
   the base never routes the peer's subscriptions (its acks stop) and the peer's look stays ``up``
   (clean-clone chaos runs, 2026-12-20: scenario 3 [tun], 68 scenes re-sent for two minutes, their
   acks never routed back; scenario 2 [relay], at the very start, the filter and the inbox never
   saw each other's tokens). The check runs ``check_after_s`` after the links change, then every
   ``check_period_s``; an unanswered check (a plain router, a link going down) is no evidence.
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
    check_after_s: float = 3.0
    check_period_s: float = 15.0
    check_misses: int = 2

    @classmethod
    def from_lease(cls, lease_s: float) -> "Thresholds":
        """Two leases for the token (what the former robot router's watchdog waited); half a second
        for a transport without links (a closing one lasts milliseconds, looked at every 0.1 s); a
        lease after a partial loss (the other links' leases have run out by then if the link is down).
        The router's check a lease after the links change (declarations cross in a round trip or two),
        then every five leases (about 0.2 kB each way per check, on the radio link's budget), and
        a reopen only after two answers in a row said declarations were lost."""
        return cls(token_unseen_s=2.0 * lease_s, orphan_s=min(0.5, lease_s), partial_s=lease_s,
                   check_after_s=lease_s, check_period_s=5.0 * lease_s, check_misses=2)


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
        self.next_check: float | None = None   # when the router's check is due (links up)
        self.misses = 0                        # its answers in a row that found declarations lost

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
        if links != self.links:   # a new or changed transport: check it once declarations had time
            self.next_check = now + self.t.check_after_s if links else None
            self.misses = 0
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

    def check_due(self, now: float) -> bool:
        """Whether to ask the base router now if it holds this service's declarations (``up`` only:
        the other states have their own rules)."""
        return (self.verdict is None and self.state is State.UP and self.next_check is not None
                and now >= self.next_check)

    def checked(self, now: float, seen: bool, missing: Iterable[str] = ()) -> Reopen | None:
        """The router's answer: ``seen``, it holds this service's token; ``missing``, the base tokens
        it holds that this session has not seen."""
        if self.verdict is not None or self.state is not State.UP:
            return None   # the links changed while the check was out: a new one is scheduled
        missing = sorted(missing)
        if seen and not missing:
            self.misses, self.next_check = 0, now + self.t.check_period_s
            return None
        self.misses += 1
        self.next_check = now + self.t.check_after_s
        if self.misses < self.t.check_misses:
            return None
        why = [] if seen else ["the base router lacks this service's token"]
        if missing:
            why.append(f"this session lacks the base tokens {missing}")
        return self._reopen("declarations-lost", f"{' and '.join(why)} ({self.misses} checks in a row): "
                                                 "a transport rebuilt on one side only")

    def defer_check(self, now: float) -> None:
        """Give declarations just made (the service's token) ``check_after_s`` to reach the router."""
        if self.next_check is not None:
            self.next_check = max(self.next_check, now + self.t.check_after_s)

    def unanswered(self, now: float) -> None:
        """No answer to the check (a router without the check, a link going down): no evidence."""
        if self.verdict is None and self.next_check is not None:
            self.next_check = now + self.t.check_after_s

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
    :attr:`lost` is set once it asks for a reopen.

    ``router_token``: the base router's liveliness token; ``base_tokens``: the key expression of the
    base services' tokens it compares with the router's answer (default: the router's token alone);
    ``check_key``: where the base router answers the check (``{prefix}/link/seen/{robot}/{service}``;
    None: no check). Checks begin once :meth:`start_checks` says the service's token is declared."""

    PERIOD_S = 0.1
    CHECK_TIMEOUT_S = 2.0

    def __init__(self, session, router_token: str, thresholds: Thresholds, log: logging.Logger,
                 base_tokens: str | None = None, check_key: str | None = None):
        import zenoh

        self.session, self.log = session, log
        self.router_token, self.check_key = router_token, check_key
        self.guard = LinkGuard(thresholds)
        self._tokens: set[str] = set()
        self._stop = threading.Event()
        self.lost = threading.Event()
        self._answers: list = []             # (payload or None) from zenoh's thread, read by ours
        self._check_sent: float | None = None
        self._checking = threading.Event()   # the service's token is declared: the check may ask for it
        self._deferred = False
        self.checks = {"sent": 0, "answered": 0, "unanswered": 0, "bad": 0}

        def on_token(sample) -> None:   # zenoh's callback thread: only record and return
            (self._tokens.add if sample.kind == zenoh.SampleKind.PUT else self._tokens.discard)(str(sample.key_expr))

        self._sub = session.liveliness().declare_subscriber(base_tokens or router_token, on_token, history=True)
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

    def start_checks(self) -> None:
        """The service has declared its liveliness token: from now on the router must hold it."""
        self._checking.set()

    def _ask(self, now: float) -> None:
        """Send the check; its reply (or none, at the timeout) is read by :meth:`_check_answer`."""
        def on_reply(reply) -> None:   # zenoh's thread: copy and return
            self._answers.append(reply.ok.payload.to_bytes() if reply.ok is not None else None)

        self._answers.clear()
        self._check_sent = now
        self.checks["sent"] += 1
        self.session.get(self.check_key, on_reply, timeout=self.CHECK_TIMEOUT_S)

    def _check_answer(self, now: float) -> Reopen | None:
        from shared.wire.protocol import LinkSeen, ProtocolError, decode

        if self._answers:
            payload, self._check_sent = self._answers[0], None
            if payload is None:   # an error reply: zenoh's own at the timeout (a lossy link), or a bad key
                self.checks["unanswered"] += 1
                self.guard.unanswered(now)
                return None
            try:
                ans = decode(LinkSeen, payload)
            except ProtocolError as e:
                self.checks["bad"] += 1
                if self.checks["bad"] == 1:   # once: a router of another version would say so every check
                    self.log.warning("link guard: the base router's check answer is unusable (%s)", e)
                self.guard.unanswered(now)
                return None
            self.checks["answered"] += 1
            missing = [t for t in ans.tokens if t not in self._tokens]
            return self.guard.checked(now, bool(ans.seen), missing)
        if now - self._check_sent > self.CHECK_TIMEOUT_S + 0.5:
            self._check_sent = None
            self.checks["unanswered"] += 1
            self.guard.unanswered(now)
        return None

    def _run(self) -> None:
        state = self.guard.state
        while not self._stop.wait(self.PERIOD_S):
            try:
                links, transport = self.look()
            except Exception:   # the session is closing
                return
            now = time.monotonic()
            verdict = self.guard.observe(now, links, self.router_token in self._tokens, transport)
            if self._checking.is_set() and not self._deferred:
                self._deferred = True
                self.guard.defer_check(now)
            try:
                if verdict is None and self._check_sent is not None:
                    verdict = self._check_answer(now)
                elif verdict is None and self.check_key and self._deferred and self.guard.check_due(now):
                    self._ask(now)
            except Exception as e:   # the session is closing, or zenoh refused the query: no evidence
                self._check_sent = None
                self.guard.unanswered(now)
                self.log.debug("link guard: check not sent (%s)", e)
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
