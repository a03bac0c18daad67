"""The robot/base topology: two routers joined only by the link (docs/link.md).

::

  robot services ──▶ robot router ══ link (relay / TUN forwarder / radio) ══▶ base router ◀── base services
                    (zenoh.router_listen)  connects with one TCP           (link.base_link_listen +
                                           connection per priority band     link.base_router_listen)

The robot router connects to the base through the link with one endpoint per zenoh priority band
(``tcp/HOST:PORT?prio=0-3``, ``…?prio=4-7``), so weights, acks and verdicts (priorities 2-3) do not
queue behind scene JPEGs (4) in one TCP stream; both routers admit that many links per session
(``transport/unicast/max_links``). The routers' lease is short (``link.lease_ms``) so a dead link is
noticed in seconds, and the robot router retries every ``link.connect_retry_ms``.

This module only builds configurations; the routers are ``airint link router --side robot|base``.
"""
from __future__ import annotations

import dataclasses
import json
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


def _finish(conf: zenoh.Config, cfg) -> zenoh.Config:
    link = cfg.link
    # One TCP connection per priority band is several links of one session; admit them (+1 spare
    # for a reconnect that overlaps the old link's lease).
    conf.insert_json5("transport/unicast/max_links", str(max(1, len(link.priority_bands)) + 1))
    # A blocked (reliable) message waits this long for room before zenoh closes the transport; on a
    # slow link a scene can wait several seconds behind others, and closing would only lose more.
    conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                      str(int(link.block_close_ms) * 1000))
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


def robot_router_config(cfg, listen: Sequence[str] | None = None, link_to: str | None = None) -> zenoh.Config:
    """The robot router: robot services connect to ``listen``; it connects through the link."""
    link = cfg.link
    connect = link_endpoints(link_to or link.relay_listen, link.priority_bands, link.tls)
    conf = zenoh_config(_link_zenoh(cfg), mode="router", connect=connect,
                        listen=list(listen or cfg.zenoh.router_listen))
    return _finish(conf, cfg)


def base_link_endpoint(cfg, host_port: str | None = None) -> str:
    link = cfg.link
    return f"{'tls' if link.tls else 'tcp'}/{(host_port or link.base_link_listen).removeprefix('tcp/')}"


def base_router_config(cfg, listen: Sequence[str] | None = None, link_listen: str | None = None) -> zenoh.Config:
    """The base router: base services connect to ``listen``; the link arrives at ``link_listen``."""
    endpoints = list(listen or [cfg.link.base_router_listen]) + [base_link_endpoint(cfg, link_listen)]
    conf = zenoh_config(_link_zenoh(cfg), mode="router", connect=[], listen=endpoints)
    return _finish(conf, cfg)
