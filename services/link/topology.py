"""The robot/base topology: the robot's services are zenoh peers, the base has one router (docs/link.md).

::

  camera ◀─▶ filter ◀─▶ detector      ══ link (relay / TUN forwarder / radio) ══▶ base router ◀── base services
  (zenoh peers on the robot: each       each peer: one TCP connection per          (link.base_link_listen +
   listens at its link.robot_peers       priority band to the base router           link.base_router_listen)
   endpoint, links to the earlier ones)

Every robot service connects through the link to the base router itself, with one endpoint per
zenoh priority band (``tcp/HOST:PORT?prio=0-3``, ``…?prio=4-7``), so weights, acks and verdicts
(priorities 2-3) do not queue behind scene JPEGs (4) in one TCP stream; the base router and the
peers admit that many links per session (``transport/unicast/max_links``). On the robot the peers
link to each other directly (a full mesh on ``link.robot_peers``), so camera → filter → detector
traffic never needs the link and keeps flowing while it is down.

Why no robot router: zenoh 1.10.2's router⇄router sessions came back from link faults with routing
stuck in one direction (docs/link.md, "The alternatives the issue named": 12-19 of 20 runs after
an early reset, whatever the settings); peers of the base router recovered in 60 of 60 runs with
nothing watching them. The lease is short (``link.lease_ms``) so a dead link is noticed in
seconds, and each peer retries every ``link.connect_retry_ms``. Each peer's session also runs a
link guard (``services/link/guard.py``): zenoh leaves some states unrepaired (a band link lost
alone under heavy loss, a transport left without links), and the service then replaces its session
with a new one (:func:`service_sessions`).

This module only builds configurations; the base router is ``airint link router``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from typing import Sequence

import zenoh

from shared.config import ZenohSection
from shared.wire.bus import zenoh_config

# zenoh.Priority values: CONTROL 0, REAL_TIME 1, INTERACTIVE_HIGH 2, INTERACTIVE_LOW 3,
# DATA_HIGH 4, DATA 5, DATA_LOW 6, BACKGROUND 7.


def check_bands(bands: Sequence[str]) -> list[tuple[int, int]]:
    """``["0-3", "4-7"]`` → [(0, 3), (4, 7)]; they must cover 0..7 without overlap."""
    ranges = []
    for b in bands:
        try:
            lo, _, hi = str(b).partition("-")
            lo_i, hi_i = int(lo), int(hi or lo)
        except ValueError:
            raise ValueError(f"link.priority_bands: {b!r} is not a range like 0-3") from None
        if not 0 <= lo_i <= hi_i <= 7:
            raise ValueError(f"link.priority_bands: {b!r} must lie within 0-7")
        ranges.append((lo_i, hi_i))
    covered = sorted(p for lo, hi in ranges for p in range(lo, hi + 1))
    if ranges and covered != list(range(8)):
        raise ValueError(f"link.priority_bands: {list(bands)} must cover priorities 0-7 exactly once")
    return ranges


def link_endpoints(host_port: str, bands: Sequence[str], tls: bool = False) -> list[str]:
    """The robot router's endpoints towards the base: one per priority band (or one)."""
    proto = "tls" if tls else "tcp"
    base = f"{proto}/{host_port.removeprefix('tcp/').removeprefix('tls/')}"
    ranges = check_bands(bands)
    return [f"{base}?prio={lo}-{hi}" for lo, hi in ranges] or [base]


def _link_zenoh(cfg) -> ZenohSection:
    """The ``[zenoh]`` section with the link's lease, keep-alive and retry period."""
    link = cfg.link
    return dataclasses.replace(cfg.zenoh, lease_ms=link.lease_ms, keep_alive=link.keep_alive,
                               connect_retry_ms=link.connect_retry_ms)


def _finish(conf: zenoh.Config, cfg, block_ms: int | None = None) -> zenoh.Config:
    link = cfg.link
    # One TCP connection per priority band is several links of one session; admit them (+1 spare
    # for a reconnect that overlaps the old link's lease).
    conf.insert_json5("transport/unicast/max_links", str(max(1, len(link.priority_bands)) + 1))
    # A blocked (reliable) message waits this long for room, then zenoh drops it (the setting's name
    # says close; zenoh 1.10.2's pipeline drops). While it waits it holds its priority queue, and
    # closing a link or the session takes every queue first (docs/link.md, "Known gaps"), so the
    # robot peers wait briefly (link.robot_block_ms) and the base router long (link.block_close_ms).
    conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                      str(int(link.block_close_ms if block_ms is None else block_ms) * 1000))
    if link.tls:
        for key, name in (("root_ca_certificate", "tls_ca"), ("listen_certificate", "tls_cert"),
                          ("listen_private_key", "tls_key"), ("connect_certificate", "tls_cert"),
                          ("connect_private_key", "tls_key")):
            if not getattr(link, name):
                raise ValueError(f"link.tls is on but link.{name} is empty")
            conf.insert_json5(f"transport/link/tls/{key}", json.dumps(str(getattr(link, name))))
        conf.insert_json5("transport/link/tls/enable_mtls", "true")   # the base checks the robot too
        conf.insert_json5("transport/link/tls/verify_name_on_connect", "true")
    return conf


def robot_peers(cfg) -> list[tuple[str, str]]:
    """``link.robot_peers`` (``"camera=tcp/127.0.0.1:7451"``, …) → [("camera", "tcp/127.0.0.1:7451"), …]."""
    out: list[tuple[str, str]] = []
    for entry in cfg.link.robot_peers:
        name, sep, endpoint = str(entry).partition("=")
        name, endpoint = name.strip(), endpoint.strip()
        if not sep or not name or "/" not in endpoint:
            raise ValueError(f"link.robot_peers: {entry!r} is not NAME=ENDPOINT like camera=tcp/127.0.0.1:7451")
        if name in {n for n, _ in out}:
            raise ValueError(f"link.robot_peers: {name!r} is named twice")
        out.append((name, endpoint))
    return out


def robot_peer_config(cfg, name: str, link_to: str | None = None, through_link: bool = True) -> zenoh.Config:
    """The session of robot service ``name`` as a zenoh peer.

    A service named in ``link.robot_peers`` listens at its endpoint and connects to the ones listed
    before it (every pair has one link, dialled by the later one; a restarted service is found
    again by the other side's retry or its own); any other robot-side session (a probe, a test)
    listens nowhere and connects to all of them. ``through_link``: also connect to the base router
    through the link (``link_to`` or ``link.relay_listen``), one endpoint per priority band.
    """
    link = cfg.link
    peers = robot_peers(cfg)
    names = [n for n, _ in peers]
    listen = [ep for n, ep in peers if n == name]
    local = [ep for _, ep in (peers[: names.index(name)] if name in names else peers)]
    connect = local + (link_endpoints(link_to or link.relay_listen, link.priority_bands, link.tls)
                       if through_link else [])
    conf = zenoh_config(_link_zenoh(cfg), mode="peer", connect=connect, listen=listen)
    # Only the endpoints given: gossip would have the base router tell one robot's peers about every
    # other robot's peers (robot-local addresses among them), and they would dial them.
    conf.insert_json5("scouting/gossip/enabled", "false")
    return _finish(conf, cfg, block_ms=link.robot_block_ms)


class ServiceSession:
    """A robot service's open session and its link guard (None for a client)."""

    def __init__(self, cfg, name: str, log):
        self.log, self.cfg, self.name = log, cfg, name
        self.session = zenoh.open(service_config(cfg, name))
        self.guard = None
        if cfg.zenoh.mode == "peer":
            from services.link.guard import SessionGuard, Thresholds
            from shared.wire.protocol import Keys

            try:
                keys = Keys(cfg.bus.prefix)
                self.guard = SessionGuard(self.session, keys.alive("base", "router"),
                                          Thresholds.from_lease(cfg.link.lease_ms / 1000.0), log,
                                          base_tokens=keys.alive("base", "*"),
                                          check_key=keys.link_seen(cfg.bus.robot_id, name))
            except BaseException:
                self.session.close()
                raise

    def declare_token(self):
        """The service's liveliness token (``{prefix}/alive/{robot}/{name}``), declared once what it
        subscribes to is declared; a peer's link guard then checks that the base router holds it."""
        from shared.wire.protocol import Keys

        token = self.session.liveliness().declare_token(Keys(self.cfg.bus.prefix).alive(self.cfg.bus.robot_id, self.name))
        if self.guard is not None:
            self.guard.start_checks()
        return token

    @property
    def lost(self) -> bool:
        """The guard asked for this session to be replaced by a new one."""
        return self.guard is not None and self.guard.lost.is_set()

    def close(self) -> None:
        if self.guard is not None:
            self.guard.close()   # after a reopen verdict it also shuts the dead links' sockets
        try:
            self.session.close()
        except Exception as e:   # zenoh gives a close up after its timeout ("close operation timed out")
            self.log.warning("closing the zenoh session failed (%s); going on", e)


@contextlib.contextmanager
def service_session(cfg, name: str, log):
    """Open robot service ``name``'s session (:func:`service_config`); a peer's also gets its link
    guard (``services/link/guard.py``). Both are closed on exit."""
    opened = ServiceSession(cfg, name, log)
    try:
        yield opened.session
    finally:
        opened.close()


def service_sessions(cfg, name: str, log, stop):
    """Robot service ``name``'s sessions, one after another, until ``stop`` is set.

    Each is a :class:`ServiceSession`; the service declares what it needs on ``.session`` and runs
    its loop while ``not stop.is_set() and not opened.lost``, keeping its state (outbox, memory,
    head, camera position) outside. When the link guard finds the session in a state zenoh 1.10.2
    does not repair (a band link lost alone, a transport without links, links without the base
    router's token; guard.py), the loop ends, the session is closed (with that transport) and a
    new one opened, which connects and declares everything afresh (a new zenoh id: nothing on either side is reused). The previous
    session is closed before the next one is yielded; a service need not undeclare on a lost one."""
    opened = ServiceSession(cfg, name, log)   # a first open that fails is the caller's error
    while True:
        try:
            yield opened
        finally:
            t0 = time.monotonic()
            opened.close()
        if not opened.lost or stop.is_set():
            return
        log.warning("reopening the zenoh session (the old one closed in %.1f s)", time.monotonic() - t0)
        opened = _reopen(cfg, name, log, stop)
        if opened is None:
            return


REOPEN_RETRY_S = 0.5


def _reopen(cfg, name: str, log, stop) -> "ServiceSession | None":
    """A new session, retried every ``REOPEN_RETRY_S`` until one opens (None once ``stop`` is set):
    an old session whose close timed out may hold the service's listening port a while longer."""
    retry_s, failures = REOPEN_RETRY_S, 0
    while not stop.is_set():
        try:
            opened = ServiceSession(cfg, name, log)
        except Exception as e:
            failures += 1
            if failures == 1:
                log.warning("opening a new zenoh session failed (%s); retrying every %.1f s", e, retry_s)
            stop.wait(retry_s)
            continue
        if failures:
            log.info("a new zenoh session opened after %d failed tries", failures)
        return opened
    return None


def service_config(cfg, name: str) -> zenoh.Config:
    """The session of robot service ``name``: a robot peer (above) when ``zenoh.mode`` is ``peer``,
    else what ``[zenoh]`` says (a client of ``zenoh.connect``: one router for everything)."""
    if cfg.zenoh.mode == "peer":
        return robot_peer_config(cfg, name)
    return zenoh_config(cfg.zenoh)


def base_link_endpoint(cfg, host_port: str | None = None) -> str:
    link = cfg.link
    return f"{'tls' if link.tls else 'tcp'}/{(host_port or link.base_link_listen).removeprefix('tcp/')}"


def base_router_config(cfg, listen: Sequence[str] | None = None, link_listen: str | None = None) -> zenoh.Config:
    """The base router: base services connect to ``listen``; the link arrives at ``link_listen``."""
    endpoints = list(listen or [cfg.link.base_router_listen]) + [base_link_endpoint(cfg, link_listen)]
    conf = zenoh_config(_link_zenoh(cfg), mode="router", connect=[], listen=endpoints)
    # The robot's peers link to each other on the robot; a router that "brokered" between two of
    # them it thought unlinked (a peer restarting) would route robot-local traffic, camera frames
    # among it, over the link and back.
    conf.insert_json5("routing/router/peers_failover_brokering", "false")
    return _finish(conf, cfg)
