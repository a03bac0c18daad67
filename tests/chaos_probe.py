"""Latency probe processes for the chaos tests (run inside a network namespace).

``python -m tests.chaos_probe ping --connect EP --key K --hz 5 --seconds 20`` puts its send time
(Unix seconds) on K with the ``control`` QoS; ``… listen --connect EP --key K --out FILE`` writes
``sent received`` per sample. Both sides are on one host, so one clock. On the robot side
``--peer --link HOST:PORT --peers NAME=EP ...`` instead of ``--connect``: a zenoh peer of the robot
services and, through the link, of the base router, as a robot service is.
"""
from __future__ import annotations

import argparse
import time

import zenoh

from shared.wire.bus import qos_kwargs, zenoh_config
from shared.config import load_config


def run(a, s, end: float, lost) -> None:
    """Ping or listen on session ``s`` until ``end`` or until ``lost()``."""
    if a.mode == "ping":
        pub = s.declare_publisher(a.key, **qos_kwargs(a.qos))
        n = 0
        while time.time() < end and not lost():
            pub.put(repr(time.time()).encode())
            n += 1
            time.sleep(1.0 / a.hz)
        print(f"sent {n}", flush=True)
    else:
        with open(a.out, "a", buffering=1) as f:
            s.declare_subscriber(a.key, lambda smp: f.write(f"{smp.payload.to_bytes().decode()} {time.time()!r}\n"))
            print("listening", flush=True)
            while time.time() < end and not lost():
                time.sleep(0.2)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=["ping", "listen"])
    p.add_argument("--connect")
    p.add_argument("--peer", action="store_true")
    p.add_argument("--link")
    p.add_argument("--peers", nargs="+", default=[])
    p.add_argument("--key", required=True)
    p.add_argument("--hz", type=float, default=5.0)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--qos", default="control")
    p.add_argument("--out")
    a = p.parse_args()
    cfg = load_config(env=None if a.peer else {})   # a peer takes the world's link settings (bands)
    end = time.time() + a.seconds
    if a.peer:   # as a robot service is: a peer with its link guard, a new session when it asks
        import logging
        import threading

        from services.link.topology import service_sessions

        logging.basicConfig(level=logging.INFO, format="%(asctime)s [probe] %(levelname)s %(message)s")
        cfg = cfg.override({("zenoh", "mode"): "peer", ("link", "robot_peers"): a.peers, ("link", "relay_listen"): a.link})
        for opened in service_sessions(cfg, "probe", logging.getLogger("probe"), threading.Event()):
            run(a, opened.session, end, lambda: opened.lost)
            if time.time() >= end:
                break
    else:
        with zenoh.open(zenoh_config(cfg.zenoh, connect=[a.connect])) as s:
            run(a, s, end, lambda: False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
