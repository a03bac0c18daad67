"""``airint link router --side robot|base``: the two routers of the topology (docs/link.md).

The robot router watches its links and re-executes itself when zenoh 1.10's routing comes back
stuck (see :func:`watch_links`).
"""
from __future__ import annotations

import os
import sys
import time

from shared.logs import setup_logging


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
    reopen = watch_links(session, log, stop, bands, lease_s,
                         (lambda: bool(peer_tokens)) if side == "robot" else None, probe,
                         cfg.link.fresh_answer_ms / 1000.0,
                         split_link(link_addr or cfg.link.relay_listen) if side == "robot" else None)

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
    """Queries the base router's ping every 0.5 s; remembers when each priority last got an answer.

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
        self.last_ok = {p: time.monotonic() for p in self.PRIORITIES}
        self.last_answer = float("-inf")  # monotonic time of the last answer (never re-armed)
        threading.Thread(target=self._run, daemon=True, name="path-probe").start()

    def _answered(self, name: str):
        def on_reply(reply) -> None:  # zenoh's callback thread: only stamp and return
            if reply.ok is not None:
                self.last_ok[name] = self.last_answer = time.monotonic()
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

    def silent_s(self) -> float:
        """Seconds since the least recently answered band last answered."""
        return time.monotonic() - min(self.last_ok.values())

    def answered_since(self, t: float) -> bool:
        return self.last_answer >= t

    def rearm(self) -> None:
        self.last_ok = dict.fromkeys(self.last_ok, time.monotonic())


def watch_links(session, log, stop, bands: set[str], missing_s: float, peer_visible=None,
                probe: PathProbe | None = None, fresh_s: float | None = None,
                reach: tuple[str, int] | None = None) -> bool:
    """Log the link's routers and per-band links until ``stop``; True = reopen the session.

    Seen with zenoh 1.10 after blackouts longer than the lease: the robot router keeps a transport
    to the base router with no link left at all (or without one band's link) and never rebuilds
    it, so weights, acks and verdicts have no path. A band missing for ``missing_s`` while that
    transport exists therefore restarts the router (its clients reconnect within their retry
    period), and so does a link up for ``fresh_s`` (default ``missing_s``) without one ping
    answer, up for ``2 * missing_s`` without the base router's token, or silent for
    ``4 * missing_s``.
    ``bands`` is empty on the base side, which only listens. ``reach``: the link's far end
    (host, port); a missing band restarts only once a TCP connection to it succeeds.
    """
    routers: set[str] = set()
    links: set[tuple] = set()
    missing_since = unseen_since = up_since = None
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
        lacking = bands - {ln[1] for ln in links} if routers and bands else set()
        if lacking:
            missing_since = missing_since or time.monotonic()
            if time.monotonic() - missing_since > missing_s:
                log.warning("link band(s) %s missing for %.1f s while the base is reachable", ",".join(sorted(lacking)),
                            missing_s)
                if reach is not None:
                    # Restart only once the link carries again: a router restarted during the outage
                    # often got its links back without query routing (zenoh 1.10) and had to restart
                    # again, one restarted with the link up never did.
                    log.info("waiting for the link to carry (TCP to %s:%d) before restarting", *reach)
                    if not wait_reachable(*reach, stop):
                        return False  # stopped meanwhile
                return True
        else:
            missing_since = None
        up_since = (up_since or time.monotonic()) if routers and links else None
        if probe is not None:
            if not (routers and links):
                probe.rearm()  # a link that is down is not a stuck link
            elif time.monotonic() - up_since > (fresh_s or missing_s) and not probe.answered_since(up_since):
                # A fresh link answers a ping within milliseconds (a lossy one within a second or so);
                # a router that re-executed during an outage often got links back without query
                # routing (zenoh 1.10), and a second restart with the link up has always fixed it.
                log.warning("link up for %.1f s and the base router never answered: routing did not come back",
                            fresh_s or missing_s)
                return True
            elif probe.silent_s() > 4 * missing_s:
                log.warning("link up but the base router has not answered for %.1f s: routing is stuck",
                            probe.silent_s())
                return True
        if peer_visible is not None and routers and links and not peer_visible():
            unseen_since = unseen_since or time.monotonic()
            if time.monotonic() - unseen_since > 2 * missing_s:
                log.warning("link up for %.1f s but the base router's liveliness token is not seen: routing did "
                            "not come back", 2 * missing_s)
                return True
        else:
            unseen_since = None
    return False
