"""``airint link router``: the base router of the topology (docs/link.md).

The base services are its clients; the robot's services arrive through the link as zenoh peers,
each with one TCP connection per priority band. Nothing here watches or repairs the link: the
peers reconnect on their own (``link.connect_retry_ms``; docs/link.md, "Why peers"), each with its
link guard (``services/link/guard.py``), which looks for this router's liveliness token. The loop
only logs which robot peers are linked and with which bands, the evidence a chaos test or an
operator reads.
"""
from __future__ import annotations

from shared.logs import setup_logging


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
    try:
        log_links(session, log, stop)
    finally:
        try:
            token.undeclare()
        except Exception:
            pass
        try:
            session.close()
        except Exception as e:  # zenoh raises its own error when a close times out
            log.warning("session close: %s", e)
    log.info("base router stopped")
    return 0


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
