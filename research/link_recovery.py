"""Research probe: how often two bare zenoh routers route again after a link fault, by topology.

Not part of the product (docs/link.md, "Why peers": the rates behind the product's topology). Each
run builds two routers with no watchdog (``Routers``: the base router of ``services.link.topology``
and the robot router the product ran until 2026-12-18, :func:`robot_router_config`, or one variant
of them, in this process, joined by the TCP relay on loopback), waits until a counter published on the robot side every
50 ms (control QoS) reaches a subscriber on the base side and one published on the base side
reaches the robot side, lets them flow ``--warmup`` seconds, applies one fault and measures when
each counter arrives again after the link's return. A run in which either direction stays silent
for ``--give-up`` seconds after the return counts as *stuck*: the state the former robot router's
watchdog existed to repair. ``peers-of-base`` is the topology the product runs now.

Faults (the chaos suite's profiles): ``blackout`` (the link down for 6 s, longer than the 3-s lease),
``flapping`` (2 s down / 2 s up, 5 times; measured from the last return), ``reset`` (every TCP
connection cut at once).
Topologies (``VARIANTS``; all but the two ``-of-base`` ones keep a robot router, so robot-local
traffic has a path while the link is down, which ``local_in_outage`` counts during a blackout):

- ``bands``: the former product's configs, one link per priority band, the robot router connects;
- ``one-link``: one TCP link for every priority;
- ``base-connects``: the other side dials: the robot router listens for the link, the base router
  connects through it (bands);
- ``clients-of-base``: no robot router: the robot's sessions are clients of the base router through
  the link (bands), as a robot with no router of its own would be;
- ``peers-of-base``: no robot router: the robot's sessions are peers, linked to each other on the
  robot and to the base router through the link (bands);
- ``lease-1s`` / ``lease-10s``: the link's lease 1 s or 10 s instead of 3 s (keep-alive 4 per lease);
- ``retry-backoff``: zenoh's growing connect retry (0.5 s doubling to 4 s) instead of a flat 0.5 s;
- ``max-links-exact``: ``transport/unicast/max_links`` = the band count, without the spare link.

``connect/exit_on_failure`` is not a variant: it only decides whether a session whose first
connect fails exits; every config here sets it false so a router started before its link retries.

    .venv/bin/python -m research.link_recovery --runs 20 --json bench/link_recovery/runs.json

It needs no root (the relay is user space). Figures are this machine's, loopback; the relay cannot
drop packets, so loss is not among the faults.
"""
from __future__ import annotations

import argparse
import json
import statistics
import threading
import time
from dataclasses import dataclass
from pathlib import Path

FAULTS = ("blackout", "flapping", "reset")
BANDS = ("0-3", "4-7")


@dataclass(frozen=True)
class Variant:
    """One topology or setting to measure; everything else is the product's config."""

    bands: tuple = BANDS
    base_connects: bool = False     # the base router dials through the link (else the robot router does)
    robot_router: bool = True       # False: robot sessions join the base router via the link directly ...
    robot_mode: str = "client"      # ... as "client"s, or as "peer"s (which also link to each other locally)
    link: tuple = ()                # ``[link]`` overrides: (("lease_ms", 1000), ...)
    zenoh: tuple = ()               # json5 inserts on both routers' configs after the product's


VARIANTS = {
    "bands": Variant(),
    "one-link": Variant(bands=()),
    "base-connects": Variant(base_connects=True),
    "clients-of-base": Variant(robot_router=False),
    "peers-of-base": Variant(robot_router=False, robot_mode="peer"),
    "lease-1s": Variant(link=(("lease_ms", 1000),)),
    "lease-10s": Variant(link=(("lease_ms", 10000),)),
    "retry-backoff": Variant(zenoh=(("connect/retry", json.dumps({"period_init_ms": 500, "period_max_ms": 4000,
                                                                   "period_increase_factor": 2.0})),)),
    "max-links-exact": Variant(zenoh=(("transport/unicast/max_links", "2"),)),
}


def robot_router_config(cfg, listen, link_to: str):
    """The robot router the product ran until the peers replaced it (the topology the stuck states
    were seen in): robot services connect to ``listen``; it dials the link, one endpoint per band."""
    from services.link import topology
    from shared.wire.bus import zenoh_config

    connect = topology.link_endpoints(link_to, cfg.link.priority_bands, cfg.link.tls)
    conf = zenoh_config(topology._link_zenoh(cfg), mode="router", connect=connect, listen=list(listen))
    return topology._finish(conf, cfg)


class Routers:
    """The two sides of one variant joined by the TCP relay, in this process (sessions, not processes).

    ``robot_connect``/``base_connect``: where the robot's and the base's services connect;
    ``robot_extra``: json5 inserts those robot sessions need (a client of the base router over
    several band links must admit them).
    """

    def __init__(self, v: Variant, settings=None):
        import zenoh

        from services.link import topology
        from tests.chaos_helpers import RelayThread, link_cfg
        from tests.procs import free_port

        cfg = link_cfg(priority_bands=list(v.bands), **dict(v.link))
        base_port, link_port, robot_port = free_port(), free_port(), free_port()
        self.base_connect = [f"tcp/127.0.0.1:{base_port}"]
        self.robot_extra: tuple = ()
        self.robot_zcfg = None          # the robot sessions' [zenoh] section (None: the default)
        self.robot_mode, self.robot_local = "client", None
        self.robot = None
        if not v.base_connects:     # the base router takes the link, as in the product
            self.base = zenoh.open(self._tune(topology.base_router_config(cfg, self.base_connect,
                                                                          f"127.0.0.1:{link_port}"), v))
            self.relay = RelayThread(("127.0.0.1", link_port), settings, control_api=False)
        if not v.robot_router:
            self.robot_connect = topology.link_endpoints(self.relay.endpoint, v.bands)
            self.robot_extra = (("transport/unicast/max_links", str(len(v.bands) + 1)), *v.zenoh)
            self.robot_mode = v.robot_mode
            self.robot_local = f"tcp/127.0.0.1:{robot_port}"   # peers: the first listens, the others connect
            self.robot_zcfg = topology._link_zenoh(cfg)     # the link's lease, keep-alive and retry
            return
        self.robot_connect = [f"tcp/127.0.0.1:{robot_port}"]
        if not v.base_connects:
            self.robot = zenoh.open(self._tune(robot_router_config(cfg, self.robot_connect,
                                                                            self.relay.endpoint), v))
            return
        # The same two product configs with the dialling turned round: the robot router also
        # listens at the link port, the base router connects to it through the relay.
        robot = robot_router_config(cfg, self.robot_connect, "127.0.0.1:1")
        robot.insert_json5("connect/endpoints", "[]")
        robot.insert_json5("listen/endpoints", json.dumps(self.robot_connect + [f"tcp/127.0.0.1:{link_port}"]))
        self.robot = zenoh.open(self._tune(robot, v))
        self.relay = RelayThread(("127.0.0.1", link_port), settings, control_api=False)
        base = topology.base_router_config(cfg, self.base_connect, "127.0.0.1:1")
        base.insert_json5("listen/endpoints", json.dumps(self.base_connect))
        base.insert_json5("connect/endpoints", json.dumps(topology.link_endpoints(self.relay.endpoint, v.bands)))
        self.base = zenoh.open(self._tune(base, v))

    @staticmethod
    def _tune(conf, v: Variant):
        for key, value in v.zenoh:
            conf.insert_json5(key, value)
        return conf

    def close(self) -> None:
        for s in (self.robot, self.base):
            try:
                if s is not None:
                    s.close()
            except Exception:
                pass
        self.relay.close()


def robot_session(routers: Routers, first: bool = True):
    """A robot service's session in this topology (peers: the first listens on the robot, the others
    connect to it as well as through the link)."""
    import zenoh

    from shared.config import load_config
    from shared.wire.bus import zenoh_config

    zcfg = routers.robot_zcfg or load_config(env={}).zenoh
    if routers.robot_mode == "peer":
        local = dict(listen=[routers.robot_local]) if first else dict(connect=[routers.robot_local])
        conf = zenoh_config(zcfg, mode="peer", listen=local.get("listen", []),
                            connect=routers.robot_connect + local.get("connect", []))
    else:
        conf = zenoh_config(zcfg, connect=routers.robot_connect)
    for key, value in routers.robot_extra:
        conf.insert_json5(key, value)
    return zenoh.open(conf)


class Counters:
    """A counter each way every 50 ms, and one between two robot sessions; arrival times per direction."""

    def __init__(self, routers: Routers):
        import zenoh

        from shared.config import load_config
        from shared.wire.bus import qos_kwargs, zenoh_config

        zcfg = load_config(env={}).zenoh
        self.robot, self.robot2 = robot_session(routers, True), robot_session(routers, False)
        self.base = zenoh.open(zenoh_config(zcfg, connect=routers.base_connect))
        self.got = {"up": [], "down": [], "local": []}
        self.subs = [self.base.declare_subscriber("probe/up", lambda s: self.got["up"].append(time.monotonic())),
                     self.robot.declare_subscriber("probe/down", lambda s: self.got["down"].append(time.monotonic())),
                     self.robot2.declare_subscriber("probe/local",
                                                    lambda s: self.got["local"].append(time.monotonic()))]
        self.stop = threading.Event()
        self.kw = qos_kwargs("control")
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            for session, key in ((self.robot, "probe/up"), (self.base, "probe/down"), (self.robot, "probe/local")):
                try:
                    session.put(key, b"1", **self.kw)
                except Exception:  # closing
                    return
            time.sleep(0.05)

    def first_since(self, direction: str, t: float) -> float | None:
        return next((g for g in self.got[direction] if g > t), None)

    def count_between(self, direction: str, a: float, b: float) -> int:
        return sum(a < g <= b for g in self.got[direction])

    def both_since(self, t: float) -> float | None:
        """When both directions had a message after ``t`` (monotonic), or None."""
        firsts = [self.first_since(d, t) for d in ("up", "down")]
        return None if None in firsts else max(firsts)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        for s in self.subs:
            s.undeclare()
        for session in (self.robot, self.robot2, self.base):
            session.close()


def wait(pred, timeout: float, period: float = 0.05):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(period)
    return None


def one_run(topology: str, fault: str, give_up_s: float, warmup_s: float = 3.0) -> dict:
    routers = Routers(VARIANTS[topology])
    counters = None
    local = None
    try:
        counters = Counters(routers)
        t0 = time.monotonic()
        if wait(lambda: counters.both_since(t0), 15.0) is None:
            return {"topology": topology, "fault": fault, "result": "never-routed", "recovered_s": None}
        time.sleep(warmup_s)   # both ways flowing this long before the fault
        control = routers.relay.control
        if fault == "blackout":
            control.set({"up": False})
            t_down = time.monotonic()
            time.sleep(6.0)
            control.set({"up": True})
            # robot session to robot session while the link was down (after the lease could notice)
            local = counters.count_between("local", t_down + 4.0, time.monotonic())
        elif fault == "flapping":       # measured from the last return
            for i in range(5):
                if i:
                    time.sleep(2.0)
                control.set({"up": False})
                time.sleep(2.0)
                control.set({"up": True})
        else:
            control.reset()
        t_back = time.monotonic()
        at = wait(lambda: counters.both_since(t_back), give_up_s)
        each = {d: counters.first_since(d, t_back) for d in ("up", "down")}
        return {"topology": topology, "fault": fault, "result": "stuck" if at is None else "recovered",
                "recovered_s": None if at is None else round(at - t_back, 3), "local_in_outage": local,
                **{f"{d}_again_s": None if v is None else round(v - t_back, 3) for d, v in each.items()}}
    finally:
        if counters is not None:
            counters.close()
        routers.close()


def priority_run(topology: str, seconds: float = 10.0) -> dict:
    """Control-band pings both ways while the robot saturates a 1 Mbit/s link with scene-sized puts
    (``tests.chaos_helpers.control_latency``, as the priority test runs it): does this topology
    keep control messages ahead of scenes?"""
    from services.link.emulator import LinkSettings
    from tests.chaos_helpers import control_latency

    routers = Routers(VARIANTS[topology], LinkSettings(rate_kbit=1000))
    conns = []

    def open_robot():
        session = robot_session(routers)
        time.sleep(1.0)     # its links are up: count the TCP connections across the link
        conns.append(len(routers.relay.control.status()["connections"]))
        return session

    try:
        time.sleep(1.0)
        figures = control_latency("", routers.base_connect[0], seconds=seconds, open_robot=open_robot)
        return {"topology": topology, **figures, "tcp_connections": conns[0]}
    finally:
        routers.close()


def summarise(runs: list[dict]) -> list[dict]:
    rows = []
    for topology in VARIANTS:
        for fault in FAULTS:
            rs = [r for r in runs if r["topology"] == topology and r["fault"] == fault]
            if not rs:
                continue
            ok = sorted(r["recovered_s"] for r in rs if r["result"] == "recovered")
            rows.append({"topology": topology, "fault": fault, "runs": len(rs), "recovered": len(ok),
                         "stuck": sum(r["result"] == "stuck" for r in rs),
                         "never_routed": sum(r["result"] == "never-routed" for r in rs),
                         "recovered_p50_s": round(statistics.median(ok), 2) if ok else None,
                         "recovered_max_s": round(ok[-1], 2) if ok else None,
                         "local_in_outage_min": min((r["local_in_outage"] for r in rs
                                                     if r.get("local_in_outage") is not None), default=None)})
    return rows


def markdown(rows: list[dict], give_up_s: float) -> str:
    lines = [f"| topology | fault | runs | routed again | stuck ({give_up_s:g} s) | never routed at start "
             "| recovery p50 / max (s) | robot-local messages in the outage (min) |", "|---|---|---:|---:|---:|---:|---|---:|"]
    for r in rows:
        rec = "–" if r["recovered_p50_s"] is None else f"{r['recovered_p50_s']:.2f} / {r['recovered_max_s']:.2f}"
        lines.append(f"| {r['topology']} | {r['fault']} | {r['runs']} | {r['recovered']} | {r['stuck']} "
                     f"| {r['never_routed']} | {rec} | {'–' if r.get('local_in_outage_min') is None else r['local_in_outage_min']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from shared.logs import setup_logging

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=20, help="runs per topology and fault")
    ap.add_argument("--faults", nargs="+", choices=FAULTS, default=list(FAULTS))
    ap.add_argument("--topologies", nargs="+", choices=list(VARIANTS), default=["bands", "one-link"])
    ap.add_argument("--give-up", type=float, default=15.0, help="seconds after the return that count as stuck")
    ap.add_argument("--warmup", type=float, default=3.0,
                    help="seconds of traffic both ways before the fault (0: at the first message each way)")
    ap.add_argument("--priority", action="store_true",
                    help="instead of faults: control latency behind scenes on a saturated 1 Mbit/s link, per topology")
    ap.add_argument("--json", help="write every run and the summary here")
    args = ap.parse_args(argv)
    setup_logging("link-recovery", "WARNING")
    if args.priority:
        rows = []
        for i in range(args.runs):
            for topology in args.topologies:
                r = priority_run(topology)
                rows.append({"run": i, **r})
                print(f"run {i + 1}/{args.runs} {topology:16s} up p50 {r['up'].get('p50')} p99 {r['up'].get('p99')} "
                      f"lost {r['up']['lost']}; down p50 {r['down'].get('p50')} lost {r['down']['lost']}; "
                      f"{r['bulk_messages']} scenes, {r['tcp_connections']} TCP", flush=True)
                if args.json:
                    Path(args.json).write_text(json.dumps({"priority": rows}, indent=1))
        return 0
    runs: list[dict] = []
    started = time.time()
    for i in range(args.runs):           # interleaved, so a slow spell of the machine hits every cell
        for topology in args.topologies:
            for fault in args.faults:
                r = one_run(topology, fault, args.give_up, args.warmup)
                runs.append({"run": i, **r})
                print(f"run {i + 1}/{args.runs} {topology:8s} {fault:8s} {r['result']:12s} {r['recovered_s']}",
                      flush=True)
                if args.json:   # as it goes: an interrupted study keeps what it measured
                    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
                    Path(args.json).write_text(json.dumps({"give_up_s": args.give_up, "warmup_s": args.warmup, "runs": runs,
                                                           "summary": summarise(runs)}, indent=1))
    print(markdown(summarise(runs), args.give_up))
    print(f"{len(runs)} runs in {time.time() - started:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
