"""``airint link router --side robot|base``: the two routers of the topology (docs/link.md).

The robot router watches its links and re-executes itself when zenoh 1.10's routing comes back
stuck: :func:`watch_links` feeds the :class:`~services.link.watchdog.LinkWatchdog`.
"""
from __future__ import annotations

import os
import sys
import time

from shared.logs import setup_logging
from services.link.watchdog import LinkWatchdog, Thresholds


def main(cfg, side: str, listen: list[str] | None, link_addr: str | None) -> int:
    import zenoh

    from services.link import topology
    from services.runtime import stop_event

    log = setup_logging(f"{side}-router", cfg.runtime.log_level)
    stop = stop_event()
    if side == "robot":
        conf = topology.robot_router_config(cfg, listen, link_addr)
        where = f"services on {', '.join(listen or cfg.zenoh.router_listen)}; link to " + \
                ", ".join(topology.link_endpoints(link_addr or cfg.link.relay_listen,
                                                  cfg.link.priority_bands, cfg.link.tls))
    else:
        conf = topology.base_router_config(cfg, listen, link_addr)
        where = f"services on {', '.join(listen or [cfg.link.base_router_listen])}; link at " + \
                topology.base_link_endpoint(cfg, link_addr)
    bands = {"-".join(map(str, r)) for r in topology.check_bands(cfg.link.priority_bands)} if side == "robot" else set()
    bands = bands or ({"all"} if side == "robot" else set())
    from shared.wire.protocol import Keys

    keys = Keys(cfg.bus.prefix)
    session = zenoh.open(conf)
    log.info("%s router %s: %s", side, session.info.zid(), where)
    # Each router shows itself with a liveliness token (the UI lists it like a service); the robot
    # router also watches the base router's token: links up but no token means routing did not
    # come back over the new links (seen with zenoh 1.10 after outages), so it restarts itself.
    me = keys.alive(cfg.bus.robot_id if side == "robot" else "base", "router")
    token = session.liveliness().declare_token(me)
    peer_tokens: set[str] = set()

    def on_peer(sample) -> None:
        (peer_tokens.add if sample.kind == zenoh.SampleKind.PUT else peer_tokens.discard)(str(sample.key_expr))

    watched = session.liveliness().declare_subscriber(keys.alive("base", "router"), on_peer, history=True) \
        if side == "robot" else None
    lease_s = cfg.link.lease_ms / 1000.0
    # The end-to-end probe: the base router answers a query on every priority band; the robot router
    # asks all the time. Links "up" with no answer for a while is the other stuck state seen with
    # zenoh 1.10 after flapping (transports and tokens look fine, nothing is routed).
    ping_key = f"{keys.prefix}/base/router/ping"
    # (a reply travels at its query's priority: the probe's INTERACTIVE_HIGH, the control band)
    pong = session.declare_queryable(ping_key, lambda q: q.reply(ping_key, b"pong", express=True)) \
        if side == "base" else None
    probe = PathProbe(session, ping_key, lease_s, stop) if side == "robot" else None
    # The other direction: the base router puts a beat every 0.5 s on the control band and the robot
    # router subscribes to it. A query's reply retraces the query's path, so the ping cannot see
    # what a link reset did under zenoh 1.10.2 (chaos scenario 6): the robot router's subscriptions
    # never re-declared to the base, every put base -> robot (acks, verdicts, heads) lost, pings
    # still answered.
    beat_key = f"{keys.prefix}/base/router/beat"
    beat = Beat(session, beat_key, stop) if side == "base" else None
    heard = Heard(session, beat_key) if side == "robot" else None
    watchdog = LinkWatchdog(bands, Thresholds.from_lease(lease_s, cfg.link.fresh_answer_ms / 1000.0))
    reopen = watch_links(session, log, stop, watchdog, (lambda: bool(peer_tokens)) if side == "robot" else None,
                         probe, split_link(link_addr or cfg.link.relay_listen) if side == "robot" else None, heard)
    for b in (beat, heard):
        if b is not None:
            b.close()

    def close() -> None:
        for d in (watched, token, pong):
            try:
                if d is not None:
                    d.undeclare()
            except Exception:
                pass
        try:
            session.close()
        except Exception as e:  # zenoh raises its own error when a close times out
            log.warning("session close: %s", e)

    if reopen:
        # A stuck session's close waits out zenoh's 10 s close timeout, and closing a TCP socket
        # whose peer is gone blocks in SO_LINGER (exec too: it closes them, measured 7 s), both
        # delaying the link's return by as much. So cut every TCP socket (RST), give the close
        # only a moment, and exec.
        import threading

        abort_tcp_sockets()
        closer = threading.Thread(target=close, daemon=True, name="close")
        closer.start()
        closer.join(REOPEN_CLOSE_WAIT_S)
    else:
        close()
    if reopen:
        # A fresh process image releases every socket of the stuck session; the clients reconnect.
        log.warning("re-executing the router to rebuild the link")
        sys.stdout.flush()
        sys.stderr.flush()
        os.execv(sys.executable, [sys.executable, *sys.orig_argv[1:]])
    log.info("%s router stopped", side)
    return 0


def split_link(host_port: str) -> tuple[str, int]:
    """``tcp/10.0.0.2:7450`` / ``10.0.0.2:7450`` / ``[::1]:7450`` → (host, port)."""
    text = host_port.split("/", 1)[-1].split("?", 1)[0]
    host, _, port = text.rpartition(":")
    return host.strip("[]"), int(port)


REOPEN_CLOSE_WAIT_S = 1.0  # how long a re-exec waits for the old session's close


def abort_tcp_sockets() -> int:
    """Make every TCP socket of this process close at once with a RST (SO_LINGER 0); how many."""
    import socket
    import struct

    try:
        fds = [int(f) for f in os.listdir("/proc/self/fd")]
    except OSError:  # no /proc: the close then just takes longer
        return 0
    n = 0
    for fd in fds:
        if fd <= 2:
            continue
        try:
            s = socket.socket(fileno=fd)
        except OSError:  # not a socket (or already closed)
            continue
        try:
            if s.family in (socket.AF_INET, socket.AF_INET6) and s.type == socket.SOCK_STREAM:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                n += 1
        except OSError:
            pass
        finally:
            s.detach()  # the fd stays zenoh's
    return n


def wait_reachable(host: str, port: int, stop, attempt_s: float = 1.0) -> bool:
    """Until ``stop``: try a TCP connection to host:port (closed at once); True when one succeeds."""
    import socket

    while not stop.is_set():
        t = time.monotonic()
        try:
            socket.create_connection((host, port), timeout=attempt_s).close()
            return True
        except OSError:
            stop.wait(max(0.0, attempt_s - (time.monotonic() - t)))  # refused at once: do not spin
    return False


def link_view(session) -> tuple[set[str], set[tuple]]:
    """The routers this router has a transport with, and their links as (zid, band, src, dst)."""
    import zenoh

    routers = {str(t.zid) for t in session.info.transports() if t.whatami == zenoh.WhatAmI.ROUTER}
    links = set()
    for ln in session.info.links():
        if str(ln.zid) in routers:
            band = "-".join(map(str, ln.priorities)) if ln.priorities else "all"
            links.add((str(ln.zid), band, str(ln.src), str(ln.dst)))
    return routers, links


class PathProbe:
    """Queries the base router's ping every 0.5 s; remembers when it last got an answer.

    The queries overlap (each waits up to ``timeout_s`` for its answer in a callback), so on a link
    that comes back the next ping leaves within 0.5 s, not after a pending one's timeout.
    """

    # The control band (0-3): weights, acks and verdicts must get through. The data band is not
    # probed: behind a saturated link a scene queue can legitimately delay it for many seconds.
    PRIORITIES = ("INTERACTIVE_HIGH",)
    PERIOD_S = 0.5

    def __init__(self, session, key: str, timeout_s: float, stop):
        import threading

        self.session, self.key, self.timeout_s, self.stop = session, key, timeout_s, stop
        self.last_answer = float("-inf")  # monotonic time of the last answer (the watchdog reads it)
        threading.Thread(target=self._run, daemon=True, name="path-probe").start()

    def _answered(self, name: str):
        def on_reply(reply) -> None:  # zenoh's callback thread: only stamp and return
            if reply.ok is not None:
                self.last_answer = time.monotonic()
        return on_reply

    def _run(self) -> None:
        import zenoh

        while not self.stop.is_set():
            for name in self.PRIORITIES:
                try:
                    self.session.get(self.key, self._answered(name), timeout=self.timeout_s,
                                     priority=getattr(zenoh.Priority, name))
                except Exception:  # a closing session: the watcher is ending anyway
                    return
            self.stop.wait(self.PERIOD_S)


class Beat:
    """The base router's beat: a put on ``key`` every ``PERIOD_S`` on the control band (dropped,
    not queued, when the link is congested: only the latest matters)."""

    PERIOD_S = 0.5

    def __init__(self, session, key: str, stop):
        import threading

        import zenoh

        self.pub = session.declare_publisher(key, priority=zenoh.Priority.INTERACTIVE_HIGH,
                                             congestion_control=zenoh.CongestionControl.DROP, express=True)
        self.stop = stop
        self.thread = threading.Thread(target=self._run, daemon=True, name="beat")
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.wait(self.PERIOD_S):
            try:
                self.pub.put(b"beat")
            except Exception:  # a closing session: the router is ending anyway
                return

    def close(self) -> None:
        try:
            self.pub.undeclare()
        except Exception:
            pass


class Heard:
    """The robot router's ear for the base router's beat: when it last arrived (monotonic)."""

    def __init__(self, session, key: str):
        self.last = float("-inf")
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:  # zenoh's callback thread: only stamp and return
        self.last = time.monotonic()

    def close(self) -> None:
        try:
            self.sub.undeclare()
        except Exception:
            pass


def watch_links(session, log, stop, watchdog: LinkWatchdog, peer_visible=None, probe: PathProbe | None = None,
                reach: tuple[str, int] | None = None, heard: Heard | None = None) -> bool:
    """Log the link's routers and per-band links and feed ``watchdog`` (services/link/watchdog.py)
    until ``stop``; True = reopen the session (the watchdog said restart).

    ``reach``: the link's far end (host, port); a restart for a missing band happens only once a
    TCP connection to it succeeds.
    """
    routers: set[str] = set()
    links: set[tuple] = set()
    state = watchdog.state
    while not stop.wait(0.25):
        now_routers, now_links = link_view(session)
        for z in sorted(now_routers - routers):
            log.info("link up: router %s reachable", z)
        for z in sorted(routers - now_routers):
            log.warning("link lost: router %s gone", z)
        for ln in sorted(now_links - links):
            log.info("link band %s up: %s -> %s", *ln[1:])
        for ln in sorted(links - now_links):
            log.info("link band %s down: %s -> %s", *ln[1:])
        routers, links = now_routers, now_links
        restart = watchdog.observe(time.monotonic(), bool(routers), {ln[1] for ln in links},
                                   probe.last_answer if probe is not None else None,
                                   peer_visible() if peer_visible is not None else None,
                                   heard.last if heard is not None else None, frozenset(links))
        if watchdog.state != state:
            log.info("watchdog: %s -> %s", state.value, watchdog.state.value)
            state = watchdog.state
        if restart is not None:
            log.warning("watchdog: restart (%s): %s", restart.reason, restart.message)
            if restart.wait_reachable and reach is not None:
                log.info("waiting for the link to carry (TCP to %s:%d) before restarting", *reach)
                if not wait_reachable(*reach, stop):
                    return False  # stopped meanwhile
            return True
    return False
