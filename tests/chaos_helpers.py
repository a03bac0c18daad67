"""Helpers of the link and chaos tests: an in-process relay, the product's link topology, latency probes."""
from __future__ import annotations

import asyncio
import logging
import statistics
import threading
import time

import zenoh

from shared.wire.bus import open_session, qos_kwargs
from shared.config import load_config
from services.link.emulator import LinkSettings
from services.link import topology
from services.link.control import LinkControl, serve_control
from services.link.relay import Relay
from services.link.router import LinkChecks
from shared.wire.protocol import Keys
from tests.procs import free_port


class RelayThread:
    """``services.link.relay.Relay`` on its own event loop thread, with its control API."""

    def __init__(self, upstream: tuple[str, int], settings: LinkSettings | None = None, seed: int = 0,
                 control_api: bool = True):
        self.control = LinkControl(settings, seed)
        self.listen = ("127.0.0.1", free_port())
        self.relay = Relay(self.control, self.listen, upstream)
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.thread = threading.Thread(target=self._run, daemon=True, name="relay")
        self.thread.start()
        assert self._ready.wait(10), "relay did not start"
        self.server = None
        if control_api:
            port = free_port()
            self.server = serve_control(self.control, "127.0.0.1", port)
            self.control_addr = f"127.0.0.1:{port}"

    def _run(self) -> None:
        async def main():
            self.loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            await self.relay.serve(self._stop, ready=self._ready.set)

        asyncio.run(main())

    @property
    def endpoint(self) -> str:
        return f"{self.listen[0]}:{self.listen[1]}"

    def close(self) -> None:
        if self.server is not None:
            self.server.shutdown()
        self.control.stop_schedule()
        if self.loop is not None and self._stop is not None:
            self.loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(5)


def link_cfg(**link):
    """The default config with ``[link]`` values replaced (and fast status for tests)."""
    cfg = load_config(env={})
    return cfg.override({("link", k): v for k, v in link.items()})


class PeerLink:
    """Robot peers ══ relay ══ base router, all in this process on loopback (sessions, not processes):
    the product's topology, built by ``services.link.topology``. The base router is open from the
    start; :meth:`robot_peer` opens a robot service's session (``camera``, ``filter``: they listen on
    free ports; any other name links to both) through the relay."""

    def __init__(self, settings: LinkSettings | None = None, bands=("0-3", "4-7"), tls_files: dict | None = None,
                 robot_tls_files: dict | None = None):
        self.base_port, self.link_port = free_port(), free_port()
        base_cfg = link_cfg(priority_bands=list(bands), **(tls_files or {}))
        self.base_endpoint = f"tcp/127.0.0.1:{self.base_port}"
        self.base = zenoh.open(topology.base_router_config(base_cfg, [self.base_endpoint], f"127.0.0.1:{self.link_port}"))
        # what the base router process shows (services/link/router.py); the robot peers' guard looks for it
        self.token = self.base.liveliness().declare_token(Keys(base_cfg.bus.prefix).alive("base", "router"))
        self.checks = LinkChecks(self.base, Keys(base_cfg.bus.prefix), logging.getLogger("base-router"))
        self.relay = RelayThread(("127.0.0.1", self.link_port), settings)
        peers = [f"{n}=tcp/127.0.0.1:{free_port()}" for n in ("camera", "filter")]
        self.robot_cfg = link_cfg(priority_bands=list(bands), relay_listen=self.relay.endpoint, robot_peers=peers,
                                  **(robot_tls_files or tls_files or {}))
        self.sessions: list = []

    def robot_peer(self, name: str = "filter"):
        session = zenoh.open(topology.robot_peer_config(self.robot_cfg, name))
        self.sessions.append(session)
        return session

    def linked(self) -> bool:
        """The base router has a transport to a robot peer with at least one link (zenoh may keep a
        transport whose links are all gone; that one does not count)."""
        from services.link.router import peer_links
        peers, links = peer_links(self.base)
        return bool(peers and links)

    def close(self) -> None:
        for s in (*self.sessions, self.base):
            try:
                s.close()
            except Exception:
                pass
        self.relay.close()


def percentiles(values: list[float]) -> dict:
    if not values:
        return {"n": 0}
    v = sorted(values)
    pick = lambda q: v[min(len(v) - 1, int(round(q * (len(v) - 1))))]
    return {"n": len(v), "p50": round(pick(0.5), 4), "p90": round(pick(0.9), 4), "p99": round(pick(0.99), 4),
            "max": round(v[-1], 4), "mean": round(statistics.fmean(v), 4)}


def control_latency(robot_ep: str, base_ep: str, seconds: float = 8.0, bulk_bytes: int = 30_000, window: int = 4,
                    pings_per_s: float = 5.0, warmup_s: float = 2.0, qos: str = "weights", open_robot=None) -> dict:
    """Small high-priority pings both ways while the robot saturates robot → base with scene-sized puts.

    The bulk sender keeps ``window`` scenes in flight, as the outbox does (``outbox.in_flight``),
    so the link is always busy and its queue holds about ``window`` scenes.

    ``up`` is robot → base (the saturated direction: what an ack or a status behind JPEGs sees),
    ``down`` base → robot (weights, verdicts). Latency percentiles in seconds of the pings sent
    after ``warmup_s``; ``lost`` counts pings that never arrived. ``open_robot``: opens the robot
    side's session instead of a client of ``robot_ep`` (research/link_recovery's topologies).
    """
    zcfg = load_config(env={}).zenoh
    robot = open_robot() if open_robot else open_session(zcfg, connect=[robot_ep])
    base = open_session(zcfg, connect=[base_ep])
    seen = {"up": [], "down": []}
    bulk_got = threading.Semaphore(window)

    def on(direction):
        def cb(sample):
            seen[direction].append((float(sample.payload.to_bytes().decode()), time.time()))
        return cb

    subs = [base.declare_subscriber("probe/ping/up", on("up")), robot.declare_subscriber("probe/ping/down", on("down")),
            base.declare_subscriber("probe/bulk/**", lambda s: bulk_got.release())]
    stop = threading.Event()
    bulk_sent = [0]

    def bulk():
        payload = bytes(bulk_bytes)
        pub = robot.declare_publisher("probe/bulk/scene", **qos_kwargs("scene"))
        while not stop.is_set():
            if bulk_got.acquire(timeout=0.2):   # one arrived (or the initial window): send the next
                pub.put(payload)
                bulk_sent[0] += 1

    time.sleep(1.5)                      # subscriptions propagate across the link
    bulk_thread = threading.Thread(target=bulk, daemon=True)
    bulk_thread.start()
    t0 = time.time()
    sent = {"up": 0, "down": 0}
    while time.time() - t0 < seconds:
        stamp = time.time()
        if stamp - t0 >= warmup_s:
            sent["up"] += 1
            sent["down"] += 1
        robot.put("probe/ping/up", repr(stamp).encode(), **qos_kwargs(qos))
        base.put("probe/ping/down", repr(stamp).encode(), **qos_kwargs(qos))
        time.sleep(1.0 / pings_per_s)
    time.sleep(3.0)                      # late pings
    stop.set()
    out = {"bulk_messages": bulk_sent[0], "seconds": seconds}
    for d in ("up", "down"):
        lat = [r - s for s, r in seen[d] if s - t0 >= warmup_s]
        out[d] = {**percentiles(lat), "lost": sent[d] - len(lat)}
    for s in subs:
        s.undeclare()
    base.close()
    robot.close()     # may wait for the bulk publisher's last blocked put
    return out


def write_link_report(name: str, figures: dict) -> None:
    """Merge measured figures into test-artifacts/link-report.json (the closing note quotes them)."""
    from tests.procs import REPO, merge_report

    merge_report(REPO / "test-artifacts" / "link-report.json", name, figures)
