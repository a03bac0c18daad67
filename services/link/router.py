"""``airint link router``: the base router of the topology (docs/link.md).

The base services are its clients; the robot's services arrive through the link as zenoh peers,
each with one TCP connection per priority band. Nothing here watches or repairs the link: the
peers reconnect on their own (``link.connect_retry_ms``; docs/link.md, "Why peers"), each with its
link guard (``services/link/guard.py``), which looks for this router's liveliness token and asks
it, on ``{prefix}/link/seen/{robot}/{service}``, whether it holds that service's token
(:class:`LinkChecks`). The loop only logs which robot peers are linked and with which bands, the
evidence a chaos test or an operator reads.
"""
from __future__ import annotations

import threading

from shared.logs import setup_logging
from shared.wire.protocol import LinkSeen, ProtocolError


def main(cfg, listen: list[str] | None, link_addr: str | None) -> int:
    import zenoh

    from services.link import topology
    from services.runtime import stop_event
    from shared.wire.protocol import Keys

    log = setup_logging("base-router", cfg.runtime.log_level)
    stop = stop_event()
    conf = topology.base_router_config(cfg, listen, link_addr)
    session = zenoh.open(conf)
    log.info("base router %s: services on %s; link at %s", session.info.zid(),
             ", ".join(listen or [cfg.link.base_router_listen]), topology.base_link_endpoint(cfg, link_addr))
    # The UI lists the router like a service (its liveliness token).
    token = session.liveliness().declare_token(Keys(cfg.bus.prefix).alive("base", "router"))
    checks = LinkChecks(session, Keys(cfg.bus.prefix), log)
    try:
        log_links(session, log, stop)
    finally:
        for entity in (checks, token):
            try:
                entity.undeclare()
            except Exception:
                pass
        try:
            session.close()
        except Exception as e:  # zenoh raises its own error when a close times out
            log.warning("session close: %s", e)
    log.info("base router stopped")
    return 0


class LinkChecks:
    """Answers the robot peers' link guards: a query on ``{prefix}/link/seen/{robot}/{service}`` gets a
    :class:`~shared.wire.protocol.LinkSeen`: whether this router holds that service's liveliness
    token, and which base services' tokens it holds. Only the router can tell a peer that its
    declarations were lost on the way in (docs/link.md, "The link guard"). A query on another key
    gets an error reply, logged once."""

    def __init__(self, session, keys, log):
        import zenoh

        self.keys, self.log = keys, log
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self.counters = {"answered": 0, "bad_keys": 0}
        base = keys.alive("base", "")

        def on_token(sample) -> None:   # zenoh's thread: record and return
            with self._lock:
                (self._alive.add if sample.kind == zenoh.SampleKind.PUT else self._alive.discard)(str(sample.key_expr))

        def on_query(query) -> None:   # answer from what is held: never blocks
            key = str(query.key_expr)
            who = keys.parse_link_seen(key)
            try:
                if who is None:
                    raise ProtocolError(f"{key!r} is not {keys.link_seen('{robot}', '{service}')}")
                with self._lock:
                    seen = keys.alive(*who) in self._alive
                    tokens = sorted(t for t in self._alive if t.startswith(base))
                payload = LinkSeen(robot=who[0], service=who[1], seen=int(seen), tokens=tokens).encode()
            except ProtocolError as e:
                self.counters["bad_keys"] += 1
                if self.counters["bad_keys"] == 1:
                    log.warning("link check on a bad key (logged once): %s", e)
                query.reply_err(f"bad link check: {e}".encode())
                return
            query.reply(key, payload)
            self.counters["answered"] += 1

        self._entities = [session.liveliness().declare_subscriber(keys.alive_all(), on_token, history=True),
                          session.declare_queryable(keys.link_seen_all(), on_query)]

    def undeclare(self) -> None:
        for e in self._entities:
            e.undeclare()


def peer_links(session) -> tuple[set[str], set[tuple]]:
    """The peers this router has a transport with, and their links as (zid, band, src, dst)."""
    import zenoh

    peers = {str(t.zid) for t in session.info.transports() if t.whatami == zenoh.WhatAmI.PEER}
    links = set()
    for ln in session.info.links():
        if str(ln.zid) in peers:
            band = "-".join(map(str, ln.priorities)) if ln.priorities else "all"
            links.add((str(ln.zid), band, str(ln.src), str(ln.dst)))
    return peers, links


def log_links(session, log, stop, period_s: float = 0.25) -> None:
    """Log every robot peer and band link that comes or goes, until ``stop``."""
    peers: set[str] = set()
    links: set[tuple] = set()
    while not stop.wait(period_s):
        now_peers, now_links = peer_links(session)
        for z in sorted(now_peers - peers):
            log.info("link up: peer %s", z)
        for z in sorted(peers - now_peers):
            log.warning("link lost: peer %s gone", z)
        for ln in sorted(now_links - links):
            log.info("link band %s up: %s -> %s", *ln[1:])
        for ln in sorted(links - now_links):
            log.info("link band %s down: %s -> %s", *ln[1:])
        peers, links = now_peers, now_links
